"""Generated subgoals vs the oracle's keyframes, and the planner's sampler latency.

    python -m eval.subgoal_quality --policy runs/small/policy --data data/heldout --samples 32 \\
        --samplers ddim:50 ddim:10 dpm++:10 dpm++:20 --out outputs/subgoal_quality \\
        [--fid-weights inception_v3.pth] [--clip clip-vit-base-patch32/] [--seed 0] [--threads N] [--device cpu]

What is measured, exactly:

- Samples: K samples of the `KeyframeDataset` of --data (pass demonstrations the policy was not
  trained on), at dataset indices linspace(0, N-1, K) rounded (duplicates dropped when K > N).
  Each sample is one step i of an episode: x_0, x_{i-1} (the current frame), the true next
  keyframe x_i and their segmentations. The data must have the policy's image size and views.
- Subgoal: for each sampler setting NAME:STEPS (`agents.samplers.SAMPLERS`), the next subgoal is
  generated from x_{i-1} of each sample on its own (a batch of one, as in the closed loop) with
  the planner the policy acts with (the EMA copy when `inference.use_ema`), its guidance scale
  (`planner.guidance_scale`), and the condition of `CoTDiffusionPolicy.frozen_condition` (prompt
  tokens + z_align of S(x_0, x_{i-1}, P)) on the observations as `CoTDiffusionPolicy.act` builds
  them. The noise generator is seeded with --seed (default `inference.seed`) + the sample's
  dataset index for each subgoal, so every setting starts from the same x_T for a sample and a
  rerun reproduces the images. The baseline `copy x_(i-1)` takes x_{i-1} as the subgoal.
- Latency: wall time per subgoal of building the observations and the condition and sampling
  (CUDA synchronised before the clock stops), mean and median over the samples; `x DDIM-50`
  is the mean over DDIM-50's mean when that setting is run. One untimed 2-step subgoal per
  sampler warms up first.
- MSE: mean over pixels, channels and views of (subgoal - x_i)^2, images scaled to [0, 1]; PSNR
  = 10 log10(1 / MSE) dB (MSE floored at 1e-10, i.e. at most 100 dB); both per subgoal, then
  averaged over the samples.
- SSIM: gaussian-window SSIM (11 x 11, sigma 1.5, K1 = 0.01, K2 = 0.03, data range 1, valid
  positions only; `eval.image_metrics.ssim`) per view and channel, averaged over channels and
  views, then over the samples.
- Placement error (top view only): the moved objects of a sample are the object ids (keys of
  the sample's `objects`) visible in both the top-view segmentations of x_{i-1} and x_i whose
  pixel set differs and gained pixels (an object merely covered by another, e.g. a block put
  on it, only loses pixels and does not count). The oracle's placement of such an object = the
  centroid of its pixels in x_i's segmentation; the generated placement = the centroid of the
  region that appeared in the subgoal: of the top-view pixels where the subgoal differs from
  x_{i-1} (some rgb channel by more than `data.residual_threshold`, the dataset's residual rule)
  outside the object's mask in x_{i-1}'s segmentation, the 4-connected component with the largest
  total change (so that a sampler's scattered noise pixels do not pull the centroid towards the
  image centre); if no such pixel changed, the subgoal did not move the object and its placement
  is its old centroid (so the copy baseline scores the true displacement). Error = the distance
  between the two, in pixels and in metres (x `top_metres_per_pixel` of
  `cotd_maniskill.tabletop_env`, the table plane; the top camera is near-orthographic), averaged
  over all (sample, moved object) pairs. When several objects move at once, each one's estimate
  also sees the others' changes; when an object's old and new footprints overlap, even the true
  x_i scores > 0 (only the part outside the old footprint is seen). `placement_floor_*` in the
  run facts is x_i's own score: the estimator's floor on these samples.
- Condition effect (run facts, `condition_effect`): how much the planner's prediction depends on
  its cross-attention condition. For each sample, the acting planner's first prediction of the
  sampling loop (t = T-1, from the sample's seeded x_T, forward direction) with the prompt
  tokens + z_align and with the null condition of classifier-free guidance; the effect is
  sum |cond - null| / sum |cond| over all samples and pixels. Near 0, the subgoal is drawn from
  x_{i-1} alone: the planner cannot know which object goes where.
- FID (only with --fid-weights, a local torchvision Inception-v3 state dict; needs torchvision):
  the Fréchet distance between Gaussians fitted to the 2048-d pool features of the generated
  and of the true x_i, every view of every sample one image (`eval.image_metrics`). With few
  samples it is dominated by estimation noise; these are torchvision features, not those of the
  published FID, so compare values only with each other.
- CLIPScore (only with --clip, a local `transformers` CLIP directory): 100 * max(cos(image,
  text), 0) of each view of each subgoal against the prompt's text with its image
  placeholders removed, averaged; the run facts hold the true x_i's score for reference.

Writes subgoal_quality.json (rows + run facts), subgoal_quality.csv, subgoal_quality.md (the
table) and subgoals.png (a few samples: x_(i-1), the true x_i and each setting's subgoal, every
view) into --out, and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import re
import statistics
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from agents.planner import images_to_model
from agents.policy import CoTDiffusionPolicy
from agents.runs import run_method
from agents.samplers import SAMPLERS
from cotd_maniskill.dataset import KeyframeDataset, residual_mask
from cotd_maniskill.demo_format import DemoFileError
from cotd_maniskill.inspect import scan
from cotd_maniskill.top_view import top_metres_per_pixel
from eval.media import label_font, view_tile
from eval.policies import PolicyError, check_checkpoint
from eval.image_metrics import CLIPScorer, InceptionFeatures, fid, mse, psnr, ssim

DEFAULT_SAMPLERS = ("ddim:50", "ddim:10", "dpm++:10", "dpm++:20")
LABELS = {"ddim": "DDIM", "dpm++": "DPM++"}
COPY = "copy x_(i-1)"
REFERENCE = "DDIM-50"
SHEET_SAMPLES = 4
COLUMNS = ("setting", "sampler", "steps", "samples", "latency_mean_s", "latency_median_s", "latency_ratio",
           "mse", "psnr_db", "ssim", "placement_m", "placement_px", "placements", "fid", "clip_score")


class DataMismatchError(ValueError):
    """The data's images are not what the policy takes (size or views)."""


@dataclass(frozen=True)
class SamplerSetting:
    sampler: str
    steps: int

    @property
    def name(self) -> str:
        return f"{LABELS.get(self.sampler, self.sampler)}-{self.steps}"


def parse_setting(text: str) -> SamplerSetting:
    """'NAME:STEPS' (e.g. 'ddim:50', 'dpm++:10') -> SamplerSetting; ValueError naming the valid
    samplers otherwise."""
    name, sep, steps = str(text).strip().rpartition(":")
    valid = ", ".join(SAMPLERS)
    if not sep or not name:
        raise ValueError(f"a sampler setting is NAME:STEPS (e.g. ddim:50), got {text!r}; samplers: {valid}")
    if name.lower() not in SAMPLERS:
        raise ValueError(f"unknown sampler {name!r} in {text!r}; valid samplers: {valid}")
    try:
        n = int(steps)
    except ValueError:
        n = 0
    if n <= 0:
        raise ValueError(f"the steps of {text!r} must be a positive integer")
    return SamplerSetting(name.lower(), n)


# ---------------------------------------------------------------------------------- data
def sample_indices(n: int, k: int) -> list[int]:
    """`k` dataset indices spread evenly over 0..n-1 (fewer if k > n)."""
    if n <= 0:
        raise ValueError("no samples")
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, num=min(k, n))})


def check_data(data: Sequence[str], cfg, policy_dir) -> None:
    """DataMismatchError naming both if a file's resolution or views are not the policy's."""
    views, size = list(cfg.data.views), int(cfg.data.image_size)
    for root in data:
        rows, _ = scan(root)  # unreadable files: KeyframeDataset reports them
        for r in rows:
            if not r["images"]:
                continue
            missing = [v for v in views if v not in r["views"]]
            if r["obs_res"] != size or missing:
                raise DataMismatchError(
                    f"{r['path']} has {r['obs_res']} px images of views {r['views']}, but the policy {policy_dir} "
                    f"takes {size} px images of views {views}: pass demonstrations made with --obs-res {size}")


def observation(s: dict[str, Any], which: str) -> dict[str, Any]:
    """The obs dict of `CoTDiffusionPolicy.act` for frame x_0 ('0') or x_{i-1} ('prev') of a sample."""
    rgb, seg = {"0": ("x0", "seg0"), "prev": ("x_prev", "seg_prev")}[which]
    return {"rgb": s[rgb], "segmentation": s[seg], "end_effector": int(s["end_effector"]), "objects": s["objects"]}


def prompt_words(s: dict[str, Any]) -> str:
    """The prompt's text with its image placeholders removed (whitespace tidied)."""
    text = "".join(piece for kind, piece in s["prompt_segments"] if kind == "text")
    return re.sub(r"\s+([.,;:!?])", r"\1", re.sub(r"\s+", " ", text)).strip()


# ---------------------------------------------------------------------------------- subgoals
def acting_planner(policy: CoTDiffusionPolicy):
    """The planner `act` samples with (`CoTDiffusionPolicy.acting_planner`)."""
    return policy.acting_planner


def sample_condition(policy: CoTDiffusionPolicy, s: dict[str, Any]):
    """(the observation x_{i-1} as `act` builds it, prompt tokens + z_align, their mask, the
    grounding maps or None) of sample `s` (i - 1 subgoals drawn before x_{i-1})."""
    o0, o = policy._observation(observation(s, "0")), policy._observation(observation(s, "prev"))
    cond, cond_mask = policy.frozen_condition(o0["rgb"], o0["seg"], o["rgb"], o["seg"], o["end_effector"],
                                              [s["prompt"]], o["object_ids"])
    spatial = None
    if policy.cfg.planner.grounding_maps:
        frame = torch.tensor([int(s["step"]) - 1])
        phase = None if policy.cfg.grounding.progress != "phase" else \
            policy.demonstrated_phase({"episode_seg": [s["episode_seg"]], "objects": [s["objects"]]}, frame)
        spatial, _ = policy.grounding_maps(o0["rgb"], o["rgb"], frame, [s["prompt"]], phase=phase)
        if policy.cfg.planner.grounded_draft:
            spatial = policy.with_draft(spatial, o["rgb"], o["seg"], o["object_ids"])
    return o, cond, cond_mask, spatial


@torch.no_grad()
def next_subgoal(policy: CoTDiffusionPolicy, s: dict[str, Any], sampler: str, steps: int, seed: int) -> torch.Tensor:
    """The subgoal the policy generates from x_{i-1} of sample `s` (uint8 (V, 3, H, W), on the
    policy's device), the noise generator seeded with `seed`, as `act` samples it (the checkpoint's
    scheduler config of `sampler`)."""
    o, cond, cond_mask, spatial = sample_condition(policy, s)
    generator = torch.Generator(device=policy.device).manual_seed(int(seed))
    return policy.subgoal(o["rgb"], cond, cond_mask, generator=generator, sampler=sampler, steps=steps,
                          spatial=spatial)[0]


@torch.no_grad()
def condition_effect(policy: CoTDiffusionPolicy, s: dict[str, Any], seed: int) -> tuple[float, float]:
    """(mean |E(x_T, cond) - E(x_T, null)|, mean |E(x_T, cond)|): the planner's first prediction
    of the next subgoal from x_{i-1} of sample `s` at t = T-1 from the seeded noise x_T, with the
    prompt tokens + z_align and with the null condition (what classifier-free guidance drops)."""
    planner = acting_planner(policy)
    o, cond, cond_mask, spatial = sample_condition(policy, s)
    device = policy.device
    xc = images_to_model(o["rgb"]).to(device)
    generator = torch.Generator(device=device).manual_seed(int(seed))
    x_t = torch.randn(xc.shape, generator=generator, device=device)
    t = torch.tensor([planner.cfg.num_train_timesteps - 1], device=device)
    direction = torch.full((1,), planner.FORWARD, dtype=torch.long, device=device)
    hidden, mask = planner.encode_condition(cond, cond_mask)
    null, null_mask = planner.encode_condition(cond, cond_mask, drop=torch.ones(1, dtype=torch.bool, device=device))
    with_cond = planner.predict(x_t, t, xc, hidden, mask, direction, spatial)
    without = planner.predict(x_t, t, xc, null, null_mask, direction, spatial)
    return (with_cond - without).abs().mean().item(), with_cond.abs().mean().item()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# ---------------------------------------------------------------------------------- placement
def centroid(mask: torch.Tensor) -> torch.Tensor | None:
    """(row, col) mean of the True pixels of a (H, W) mask, float64; None if there are none."""
    rc = mask.nonzero()
    return rc.double().mean(dim=0) if len(rc) else None


def moved_objects(seg_prev: torch.Tensor, seg_cur: torch.Tensor, object_ids) -> list[int]:
    """Object ids visible in both (H, W) segmentations whose pixel set differs and gained pixels."""
    out = []
    for oid in sorted(int(i) for i in object_ids):
        old, new = seg_prev == oid, seg_cur == oid
        if old.any() and new.any() and (new & ~old).any():
            out.append(oid)
    return out


def appeared_region(x_prev: torch.Tensor, subgoal: torch.Tensor, seg_prev: torch.Tensor, exclude: torch.Tensor,
                    threshold: int) -> torch.Tensor:
    """Where something appeared in `subgoal`: of the pixels that differ from `x_prev` (rgb change
    > `threshold`) outside `exclude`, the 4-connected component with the largest total change
    (an (H, W) mask, all False if nothing changed). Taking one component keeps a sampler's
    scattered noise pixels (each changed, but isolated) from pulling the estimate to the image
    centre."""
    from scipy import ndimage

    changed = residual_mask(x_prev, subgoal, seg_prev, seg_prev, threshold) & ~exclude
    if not changed.any():
        return changed
    labels, n = ndimage.label(changed.cpu().numpy())
    amount = (subgoal.int() - x_prev.int()).abs().amax(0).cpu().numpy()
    mass = ndimage.sum_labels(amount, labels, index=np.arange(1, n + 1))
    return torch.from_numpy(labels == 1 + int(np.argmax(mass))).to(changed.device)


def placement_errors(x_prev: torch.Tensor, subgoal: torch.Tensor, seg_prev: torch.Tensor, seg_cur: torch.Tensor,
                     moved: Sequence[int], threshold: int) -> list[float]:
    """Pixel distance, per moved object, between its centroid in `seg_cur` and its placement in
    `subgoal`: the centroid of `appeared_region` outside the object's mask in `seg_prev` (its old
    centroid if nothing appeared). One view: rgb (3, H, W) uint8, segmentations (H, W)."""
    errors = []
    for oid in moved:
        old = seg_prev == oid
        truth = centroid(seg_cur == oid)
        placed = centroid(appeared_region(x_prev, subgoal, seg_prev, old, threshold))
        if placed is None:
            placed = centroid(old)
        errors.append(float(torch.linalg.vector_norm(placed - truth)))
    return errors


# ---------------------------------------------------------------------------------- run
@dataclass
class Setup:
    policy_dir: Path
    data: list[str]
    policy: CoTDiffusionPolicy
    dataset: KeyframeDataset
    indices: list[int]
    settings: list[SamplerSetting]
    seed: int
    metres_per_pixel: float | None
    inception: InceptionFeatures | None = None
    clip: CLIPScorer | None = None
    fid_weights: str | None = None
    clip_path: str | None = None


def prepare(policy_dir, data: Sequence[str], k: int, settings: Sequence[SamplerSetting], seed: int | None = None,
            device: str = "cpu", fid_weights=None, clip=None) -> Setup:
    """Load and check everything before the first subgoal: the policy (`from_pretrained`'s error
    if it is not a checkpoint, `PolicyError` naming a damaged config or weights file), the data (DataMismatchError if not the policy's size / views) and
    the optional FID / CLIP models."""
    if k <= 0:
        raise ValueError(f"k must be > 0, got {k}")
    inception = InceptionFeatures(fid_weights, device) if fid_weights is not None else None
    if (Path(policy_dir) / "config.json").is_file():
        check_checkpoint(Path(policy_dir))  # a damaged file is named before anything is sampled
    method = run_method(policy_dir)
    if method != "cotd":  # the condition built here is CoTDiffusion's (frozen_condition, grounding maps)
        raise PolicyError(f"{policy_dir}: a {method} run; eval.subgoal_quality measures CoTDiffusion's subgoals "
                          f"(end-to-end methods draw none; SuSIE's are not measured here yet)")
    policy = CoTDiffusionPolicy.from_pretrained(policy_dir, device=device)
    policy.eval()
    cfg = policy.cfg
    data = [str(d) for d in data]
    check_data(data, cfg, policy_dir)
    dataset = KeyframeDataset(data, views=list(cfg.data.views), residual_threshold=cfg.data.residual_threshold)
    mpp = top_metres_per_pixel(cfg.data.image_size) if "top" in cfg.data.views else None
    scorer = CLIPScorer(clip, device) if clip is not None else None
    unique = list(dict.fromkeys(settings))
    return Setup(Path(policy_dir), data, policy, dataset, sample_indices(len(dataset), k), unique,
                 cfg.inference.seed if seed is None else int(seed), mpp, inception, scorer,
                 None if fid_weights is None else str(fid_weights), None if clip is None else str(clip))


def _mean(values) -> float | None:
    values = list(values)
    return statistics.fmean(values) if values else None


def evaluate(setup: Setup, progress: bool = True,
             sheet_samples: int = SHEET_SAMPLES) -> tuple[list[dict[str, Any]], dict[str, Any], list[dict[str, Any]]]:
    """(rows: the copy baseline, then one per setting; run facts; the contact sheet's entries)."""
    from tqdm import tqdm

    policy, cfg, ds = setup.policy, setup.policy.cfg, setup.dataset
    views = list(cfg.data.views)
    top = views.index("top") if "top" in views else None
    threshold = int(cfg.data.residual_threshold)
    names = [COPY] + [st.name for st in setup.settings]
    keep_images = setup.inception is not None or setup.clip is not None
    stats = {n: {"latency": [], "mse": [], "psnr": [], "ssim": [], "placement_px": []} for n in names}
    generated: dict[str, list[torch.Tensor]] = {n: [] for n in names}
    truths, texts, floor_px, effects, magnitudes = [], [], [], [], []
    pick = set(setup.indices[j] for j in sample_indices(len(setup.indices), sheet_samples))
    sheet = []

    # untimed warm-up: one short subgoal per sampler (first-call allocations, kernels)
    first = ds[setup.indices[0]]
    for sampler in dict.fromkeys(st.sampler for st in setup.settings):
        next_subgoal(policy, first, sampler, 2, setup.seed)

    def score(name: str, subgoal: torch.Tensor, s: dict[str, Any], moved: list[int]) -> None:
        st = stats[name]
        st["mse"].append(mse(subgoal, s["x_cur"]))
        st["psnr"].append(psnr(subgoal, s["x_cur"]))
        st["ssim"].append(float(ssim(subgoal, s["x_cur"]).mean()))
        if top is not None:
            st["placement_px"] += placement_errors(s["x_prev"][top], subgoal[top], s["seg_prev"][top],
                                                   s["seg_cur"][top], moved, threshold)
        if keep_images:
            generated[name].append(subgoal)

    bar = tqdm(total=len(setup.indices) * len(setup.settings), desc="subgoals", unit="subgoal",
               disable=not progress, file=sys.stderr)
    for idx in setup.indices:
        s = ds[idx]
        moved = moved_objects(s["seg_prev"][top], s["seg_cur"][top], s["objects"]) if top is not None else []
        if top is not None:
            floor_px += placement_errors(s["x_prev"][top], s["x_cur"][top], s["seg_prev"][top], s["seg_cur"][top],
                                         moved, threshold)
        if keep_images:
            truths.append(s["x_cur"])
            texts.append(prompt_words(s))
        score(COPY, s["x_prev"], s, moved)
        effect, magnitude = condition_effect(policy, s, setup.seed + idx)
        effects.append(effect)
        magnitudes.append(magnitude)
        shown = {}
        for st in setup.settings:
            _sync(policy.device)
            t0 = time.perf_counter()
            subgoal = next_subgoal(policy, s, st.sampler, st.steps, setup.seed + idx)
            _sync(policy.device)
            stats[st.name]["latency"].append(time.perf_counter() - t0)
            subgoal = subgoal.cpu()
            score(st.name, subgoal, s, moved)
            shown[st.name] = subgoal
            bar.update()
        if idx in pick:
            sheet.append({"index": idx, "task": s["task"], "level": s["level"], "step": int(s["step"]),
                          "horizon": int(s["horizon"]), "x_prev": s["x_prev"], "x_cur": s["x_cur"], "subgoals": shown})
    bar.close()

    def flat(images: list[torch.Tensor]) -> torch.Tensor:  # (N, V, 3, H, W) -> (N * V, 3, H, W)
        return torch.stack(images).flatten(0, 1)

    true_features = setup.inception(flat(truths)) if setup.inception is not None else None
    view_texts = [t for t in texts for _ in views]
    clip_true = _mean(setup.clip(list(flat(truths)), view_texts)) if setup.clip is not None else None

    mpp = setup.metres_per_pixel
    ref = next((st.name for st in setup.settings if (st.sampler, st.steps) == ("ddim", 50)), None)
    ref_latency = _mean(stats[ref]["latency"]) if ref else None
    rows = []
    for st_obj, name in zip([None, *setup.settings], names):
        st = stats[name]
        lat = _mean(st["latency"])
        place = _mean(st["placement_px"])
        row = {"setting": name, "sampler": st_obj.sampler if st_obj else "copy", "steps": st_obj.steps if st_obj else 0,
               "samples": len(st["mse"]), "latency_mean_s": lat,
               "latency_median_s": statistics.median(st["latency"]) if st["latency"] else None,
               "latency_ratio": lat / ref_latency if lat is not None and ref_latency else None,
               "mse": _mean(st["mse"]), "psnr_db": _mean(st["psnr"]), "ssim": _mean(st["ssim"]),
               "placement_m": place * mpp if place is not None and mpp is not None else None,
               "placement_px": place, "placements": len(st["placement_px"]), "fid": None, "clip_score": None}
        if true_features is not None:
            row["fid"] = fid(setup.inception(flat(generated[name])), true_features)
        if setup.clip is not None:
            row["clip_score"] = _mean(setup.clip(list(flat(generated[name])), view_texts))
        rows.append(row)

    floor = _mean(floor_px)
    facts = {
        "policy": str(setup.policy_dir), "data": setup.data, "samples": len(setup.indices),
        "sample_indices": setup.indices, "dataset_size": len(ds),
        "settings": [f"{st.sampler}:{st.steps}" for st in setup.settings],
        "guidance_scale": cfg.planner.guidance_scale, "use_ema": cfg.inference.use_ema,
        "image_size": cfg.data.image_size, "views": views, "torch_threads": torch.get_num_threads(),
        "device": str(policy.device), "seed": setup.seed, "seed_rule": "seed + dataset index, per subgoal",
        "residual_threshold": threshold, "top_metres_per_pixel": mpp, "reference": ref,
        "condition_effect": sum(effects) / sum(magnitudes) if sum(magnitudes) > 0 else None,
        "placement_floor_px": floor, "placement_floor_m": floor * mpp if floor is not None and mpp else None,
        "fid_weights": setup.fid_weights, "clip": setup.clip_path, "clip_score_true": clip_true,
        "torch": torch.__version__,
    }
    return rows, facts, sheet


# ---------------------------------------------------------------------------------- output
def _fmt(value, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    fid_col = any(r["fid"] is not None for r in rows)
    clip_col = any(r["clip_score"] is not None for r in rows)
    head = ["setting", "steps", "s/subgoal (mean)", "s/subgoal (median)", f"x {REFERENCE}", "MSE", "PSNR dB",
            "SSIM", "placement m", "placement px"] + (["FID"] if fid_col else []) + (["CLIPScore"] if clip_col else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in rows:
        cells = [r["setting"], str(r["steps"]) if r["steps"] else "-", _fmt(r["latency_mean_s"], ".4f"),
                 _fmt(r["latency_median_s"], ".4f"), _fmt(r["latency_ratio"], ".2f"), _fmt(r["mse"], ".5f"),
                 _fmt(r["psnr_db"], ".2f"), _fmt(r["ssim"], ".4f"), _fmt(r["placement_m"], ".4f"),
                 _fmt(r["placement_px"], ".2f")]
        cells += [_fmt(r["fid"], ".2f")] if fid_col else []
        cells += [_fmt(r["clip_score"], ".2f")] if clip_col else []
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def describe(facts: dict[str, Any]) -> str:
    """The run facts in two lines, for the table's reader."""
    mpp, floor = facts["top_metres_per_pixel"], facts["placement_floor_px"]
    place = ("no top view: no placement error" if mpp is None else
             f"placement = top-view centroid of the moved objects, {mpp:.5f} m/px; the true x_i scores "
             f"{_fmt(floor, '.2f')} px (the estimator's floor)")
    effect = facts.get("condition_effect")
    extras = "" if effect is None else (f" Condition effect on the planner's first prediction: {effect:.3f} "
                                        f"(0: prompt and z_align are ignored).")
    if facts["clip_score_true"] is not None:
        extras += f" CLIPScore of the true x_i: {facts['clip_score_true']:.2f}."
    return (f"Next subgoal from x_(i-1): policy {facts['policy']}, {facts['samples']} samples, guidance "
            f"{facts['guidance_scale']}, {'EMA' if facts['use_ema'] else 'raw'} planner, {facts['image_size']} px x "
            f"{len(facts['views'])} views ({', '.join(facts['views'])}), {facts['torch_threads']} torch threads on "
            f"{facts['device']}, noise seed {facts['seed']} + sample index.\n"
            f"Pixels in [0, 1]; SSIM gaussian 11x11, sigma 1.5; {place}.{extras}")


def contact_sheet(sheet: list[dict[str, Any]], names: Sequence[str], views: Sequence[str], path: Path,
                  min_side: int = 96) -> Path:
    """A PNG: one row per sample (x_(i-1), the true x_i, each setting's subgoal), every view of
    an image stacked in its cell, columns and views labelled."""
    from PIL import Image, ImageDraw

    columns = ["x_(i-1)", "true x_i", *names]
    h, w = sheet[0]["x_prev"].shape[-2:]
    scale = max(1, math.ceil(min_side / max(h, w)))
    cw, ch = w * scale, h * scale
    pad, label_w, head_h, font = 6, 110, 22, label_font(12)
    row_h = len(views) * (ch + pad) + pad
    canvas = Image.new("RGB", (label_w + len(columns) * (cw + pad) + pad, head_h + len(sheet) * row_h), "white")
    draw = ImageDraw.Draw(canvas)
    for c, name in enumerate(columns):
        draw.text((label_w + pad + c * (cw + pad), 4), name, fill="black", font=font)
    for r, entry in enumerate(sheet):
        y0 = head_h + r * row_h
        draw.line([(0, y0), (canvas.width, y0)], fill=(200, 200, 200))
        label = "\n".join([*textwrap.wrap(f"#{entry['index']} {entry['task']}", 17)[:3],
                           f"{entry['level']} step {entry['step']}/{entry['horizon']}"])
        draw.multiline_text((4, y0 + pad), label, fill="black", font=label_font(10))
        images = [entry["x_prev"], entry["x_cur"], *(entry["subgoals"][n] for n in names)]
        for v, view in enumerate(views):
            y = y0 + pad + v * (ch + pad)
            draw.text((4, y + ch // 2 + 8), f"[{view}]", fill=(80, 80, 80), font=label_font(10))
            for c, img in enumerate(images):
                canvas.paste(view_tile(img[v], cw), (label_w + pad + c * (cw + pad), y))
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path


def write_outputs(out: Path, rows: list[dict[str, Any]], facts: dict[str, Any], sheet: list[dict[str, Any]]) -> dict:
    """subgoal_quality.json / .csv / .md and subgoals.png in `out`; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "subgoal_quality.json", "csv": out / "subgoal_quality.csv",
             "md": out / "subgoal_quality.md", "png": out / "subgoals.png"}
    paths["json"].write_text(json.dumps({"facts": facts, "rows": rows}, indent=2) + "\n")
    with paths["csv"].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows({k: ("" if r[k] is None else r[k]) for k in COLUMNS} for r in rows)
    paths["md"].write_text(f"# Subgoal quality\n\n{describe(facts)}\n\n{markdown_table(rows)}\n")
    contact_sheet(sheet, [r["setting"] for r in rows[1:]], facts["views"], paths["png"])
    return paths


# ---------------------------------------------------------------------------------- CLI
def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if n <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {n}")
    return n


def _setting(text: str) -> SamplerSetting:
    try:
        return parse_setting(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def main(argv=None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(prog="python -m eval.subgoal_quality", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, type=Path, help="a save_pretrained directory (RUN/policy)")
    parser.add_argument("--data", required=True, nargs="+", help="held-out demonstration files or directories")
    parser.add_argument("--samples", type=_positive, default=16, help="K samples, spread evenly over the data")
    parser.add_argument("--samplers", nargs="+", type=_setting, default=[parse_setting(s) for s in DEFAULT_SAMPLERS],
                        metavar="NAME:STEPS", help=f"sampler settings, NAME one of {', '.join(SAMPLERS)} "
                                                   f"(default: {' '.join(DEFAULT_SAMPLERS)})")
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--fid-weights", type=Path, default=None, help="a local torchvision Inception-v3 state dict")
    parser.add_argument("--clip", type=Path, default=None, help="a local transformers CLIP directory")
    parser.add_argument("--seed", type=int, default=None, help="noise seed base (default: the policy's inference.seed)")
    parser.add_argument("--threads", type=_positive, default=None,
                        help="torch threads (default: 1 on CPU, where more threads measured ~25x slower per "
                             "subgoal on a busy 2-core machine; torch's on a GPU)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    args = parser.parse_args(argv)
    if args.fid_weights is not None and importlib.util.find_spec("torchvision") is None:
        parser.error("--fid-weights needs torchvision (its Inception-v3), which is not installed in this "
                     "environment; install the torchvision build that matches torch, or leave out --fid-weights")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    elif str(args.device).startswith("cpu"):
        torch.set_num_threads(1)
    try:
        setup = prepare(args.policy, args.data, args.samples, args.samplers, args.seed, args.device,
                        args.fid_weights, args.clip)
    except (FileNotFoundError, DemoFileError, DataMismatchError, PolicyError) as err:
        parser.exit(1, f"error: {err}\n")
    rows, facts, sheet = evaluate(setup, progress=not args.no_progress)
    paths = write_outputs(args.out, rows, facts, sheet)
    sys.stderr.flush()
    print(describe(facts))
    print(markdown_table(rows))
    print(f"wrote {paths['json']}, {paths['csv']}, {paths['md']} and the contact sheet {paths['png']}")
    return rows


if __name__ == "__main__":
    main()
