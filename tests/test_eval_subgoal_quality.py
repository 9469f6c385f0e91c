"""`python -m eval.subgoal_quality` and its metrics: SSIM, the placement error, the Fréchet
distance and CLIPScore (a tiny random CLIP saved here), and the CLI on a tiny trained policy
(cpu-tiny, 2 steps per stage) on the session's 32 px sweep demonstrations."""

from __future__ import annotations

import csv
import importlib.util
import json
import shutil
import math
import os

import numpy as np
import pytest
import torch
from PIL import Image

from agents.planner import planner_condition
from agents.policy import CoTDiffusionPolicy
from cotd_maniskill import gen_demos
from cotd_maniskill.dataset import KeyframeDataset
from cotd_maniskill.top_view import top_metres_per_pixel
from cotd_maniskill.workspace import WORKSPACE
from eval import image_metrics as im
from eval import subgoal_quality as sq


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread):
    """Every test here runs on one torch thread (see conftest)."""


@pytest.fixture(scope="module")
def trained(sweep_demos, tiny_sweep_run):
    return sweep_demos, tiny_sweep_run / "policy"


def tiny_clip(path):
    """A randomly initialised CLIPModel and its processor (a character-level BPE tokenizer, 32 px
    images), saved with save_pretrained to `path`: nothing is downloaded."""
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor, CLIPTokenizer

    os.makedirs(path, exist_ok=True)
    chars = list("abcdefghijklmnopqrstuvwxyz0123456789.,;:!?'-()")
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    bos, eos = len(vocab), len(vocab) + 1
    vocab.update({"<|startoftext|>": bos, "<|endoftext|>": eos})
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt"), model_max_length=32)
    processor = CLIPProcessor(image_processor=CLIPImageProcessor(size={"shortest_edge": 32},
                                                                 crop_size={"height": 32, "width": 32}),
                              tokenizer=tokenizer)
    torch.manual_seed(0)
    small = dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2)
    model = CLIPModel(CLIPConfig(text_config=dict(vocab_size=len(vocab), max_position_embeddings=32, bos_token_id=bos,
                                                  eos_token_id=eos, pad_token_id=eos, **small),
                                 vision_config=dict(image_size=32, patch_size=8, **small), projection_dim=8))
    model.save_pretrained(path)
    processor.save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    return tiny_clip(tmp_path_factory.mktemp("clip") / "tiny-clip")


# ---------------------------------------------------------------------------------- SSIM, MSE
def test_ssim_properties():
    g = torch.Generator().manual_seed(0)
    a = torch.randint(0, 256, (2, 3, 32, 32), generator=g, dtype=torch.uint8)
    assert im.ssim(a, a).shape == (2,)
    assert torch.allclose(im.ssim(a, a), torch.ones(2))
    def noise(std):
        return (a.float() + std * torch.randn(a.shape, generator=g)).clamp(0, 255).round().to(torch.uint8)

    small, large = noise(10.0), noise(60.0)
    s_small, s_large = float(im.ssim(a, small).mean()), float(im.ssim(a, large).mean())
    assert 0 < s_large < s_small < 1
    assert torch.allclose(im.ssim(a, large), im.ssim(large, a))
    # constant images: no variance, SSIM = (2 m1 m2 + C1) / (m1^2 + m2^2 + C1) (the contrast term is C2 / C2)
    c1 = 0.01 ** 2
    x, y = torch.full((1, 3, 16, 16), 0.2), torch.full((1, 3, 16, 16), 0.6)
    assert float(im.ssim(x, y)) == pytest.approx((2 * 0.2 * 0.6 + c1) / (0.2 ** 2 + 0.6 ** 2 + c1), rel=1e-5)
    # images smaller than the window: the window shrinks
    assert float(im.ssim(a[..., :7, :7], a[..., :7, :7]).mean()) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        im.ssim(a, a[0])


def test_ssim_matches_scikit_image():
    """Reference values computed once with scikit-image 0.26.0 on these images:
    `skimage.metrics.structural_similarity(a, y, data_range=1.0, channel_axis=0,
    gaussian_weights=True, sigma=1.5, use_sample_covariance=False)` (Wang et al.'s setting)."""
    rng = np.random.default_rng(0)
    a = rng.random((3, 24, 24))
    smooth = (a + np.roll(a, 1, axis=-1) + np.roll(a, 1, axis=-2)) / 3
    b = np.clip(0.7 * smooth + 0.2 + 0.05 * rng.standard_normal(a.shape), 0, 1)
    c = np.clip(a + 0.3 * rng.standard_normal(a.shape), 0, 1)
    for y, reference in ((b, 0.34999912117166376), (c, 0.6854190821137721)):
        assert float(im.ssim(torch.tensor(a), torch.tensor(y))) == pytest.approx(reference, abs=1e-6)


def test_mse_and_psnr():
    a = torch.zeros(1, 3, 4, 4, dtype=torch.uint8)
    b = torch.full((1, 3, 4, 4), 51, dtype=torch.uint8)  # 0.2 on [0, 1]
    assert im.mse(a, b) == pytest.approx(0.04)
    assert im.psnr(a, b) == pytest.approx(10 * math.log10(1 / 0.04))
    assert im.psnr(a, a) == pytest.approx(100.0)  # the MSE floor


# ---------------------------------------------------------------------------------- placement
def _scene(obj_rc, size=32, static_rc=(24, 24)):
    """One view: grey table, a red 3x3 object (id 5) with its top-left corner at `obj_rc`, a
    blue static object (id 7), background id 1."""
    rgb = torch.full((3, size, size), 100, dtype=torch.uint8)
    seg = torch.ones((size, size), dtype=torch.long)
    for oid, (r, c), colour in ((7, static_rc, (0, 0, 200)), (5, obj_rc, (200, 0, 0))):
        seg[r:r + 3, c:c + 3] = oid
        rgb[:, r:r + 3, c:c + 3] = torch.tensor(colour, dtype=torch.uint8).view(3, 1, 1)
    return rgb, seg


@pytest.mark.parametrize("shift, expected", [((0, 10), 10.0), ((3, 4), 5.0)])
def test_placement_error_copy_vs_truth(shift, expected):
    x_prev, seg_prev = _scene((4, 4))
    x_cur, seg_cur = _scene((4 + shift[0], 4 + shift[1]))
    moved = sq.moved_objects(seg_prev, seg_cur, {5: {}, 7: {}})
    assert moved == [5]  # the static object is not moved
    copy = sq.placement_errors(x_prev, x_prev, seg_prev, seg_cur, moved, threshold=8)
    truth = sq.placement_errors(x_prev, x_cur, seg_prev, seg_cur, moved, threshold=8)
    assert copy == [pytest.approx(expected)]
    assert truth == [pytest.approx(0.0, abs=1e-9)]
    # in metres: the top camera's metres per pixel
    assert copy[0] * top_metres_per_pixel(32) == pytest.approx(expected * top_metres_per_pixel(32))


def test_placement_ignores_scattered_noise():
    """A subgoal with the object in the right place plus isolated noise pixels far from it scores
    ~0; taking the centroid of every changed pixel would put it in the middle of the noise."""
    x_prev, seg_prev = _scene((4, 4))
    x_cur, seg_cur = _scene((4, 14))
    noisy = x_cur.clone()
    for r in range(18, 32, 3):
        for c in range(0, 32, 3):
            noisy[:, r, c] = 255  # isolated pixels, none touching another
    (err,) = sq.placement_errors(x_prev, noisy, seg_prev, seg_cur, [5], threshold=8)
    assert err == pytest.approx(0.0, abs=1e-9)
    changed = (noisy.int() - x_prev.int()).abs().amax(0) > 8
    naive = sq.centroid(changed & (seg_prev != 5))
    assert float(torch.linalg.vector_norm(naive - sq.centroid(seg_cur == 5))) > 5


def test_covered_object_is_not_moved():
    """A block put on another (which only loses pixels) moves; the one under it does not."""
    x_prev, seg_prev = _scene((4, 4))
    seg_cur = seg_prev.clone()
    seg_cur[seg_prev == 5] = 1
    seg_cur[24:27, 24:26] = 5  # on the static object, covering two of its columns
    assert sq.moved_objects(seg_prev, seg_cur, [5, 7]) == [5]


def test_top_metres_per_pixel():
    """The top image spans the workspace's long side plus the 4 cm margins; it halves with 2x pixels."""
    assert top_metres_per_pixel(32) * 32 == pytest.approx(max(WORKSPACE.size) + 0.08)
    assert top_metres_per_pixel(64) == pytest.approx(top_metres_per_pixel(32) / 2)
    assert top_metres_per_pixel(32, z=0.03) < top_metres_per_pixel(32)


# ---------------------------------------------------------------------------------- FID, CLIP
def test_frechet_distance():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(500, 6)) @ rng.normal(size=(6, 6))
    assert im.fid(f, f) == pytest.approx(0.0, abs=1e-6)
    shift = np.array([1.0, -2.0, 0.5, 0.0, 3.0, 1.0])
    assert im.fid(f, f + shift) == pytest.approx(float(shift @ shift), rel=1e-6)
    # 1-D Gaussians: (m1 - m2)^2 + (s1 - s2)^2
    assert im.frechet_distance([0.0], [[4.0]], [1.0], [[1.0]]) == pytest.approx(2.0)
    # fewer samples than dimensions (singular covariances) still gives a finite value
    assert math.isfinite(im.fid(f[:4], f[4:8]))
    with pytest.raises(ValueError):
        im.frechet_distance([0.0, 1.0], np.eye(2), [0.0], [[1.0]])


def test_clip_score_tiny_local_model(clip_dir):
    from transformers import CLIPModel, CLIPProcessor

    scorer = im.CLIPScorer(clip_dir)
    g = torch.Generator().manual_seed(0)
    images = [torch.randint(0, 256, (3, 32, 32), generator=g, dtype=torch.uint8) for _ in range(3)]
    texts = ["sweep one into without exceeding.", "put the block into the bowl.", "stack"]
    scores = scorer(images, texts)
    assert len(scores) == 3 and all(0.0 <= s <= 100.0 for s in scores)
    assert scorer(images, texts) == pytest.approx(scores)  # deterministic
    # by hand: 100 * max(cos(projected image embedding, projected text embedding), 0)
    model = CLIPModel.from_pretrained(clip_dir, local_files_only=True).eval()
    processor = CLIPProcessor.from_pretrained(clip_dir, local_files_only=True)
    with torch.no_grad():
        for image, text, score in zip(images, texts, scores):
            px = processor(images=[image.permute(1, 2, 0).numpy()], return_tensors="pt")["pixel_values"]
            tok = processor(text=[text], return_tensors="pt")
            e_img = model.visual_projection(model.vision_model(pixel_values=px).pooler_output)
            e_txt = model.text_projection(model.text_model(**tok).pooler_output)
            cos = float(torch.nn.functional.cosine_similarity(e_img, e_txt))
            assert score == pytest.approx(100 * max(cos, 0.0), abs=1e-4)
    with pytest.raises(ValueError):
        scorer(images, texts[:2])


# ---------------------------------------------------------------------------------- settings
def test_parse_setting():
    assert sq.parse_setting("dpm++:10") == sq.SamplerSetting("dpm++", 10)
    assert sq.parse_setting("DDIM:50").name == "DDIM-50"
    for bad in ("euler:10", "ddim", "ddim:0", "ddim:x", ":5"):
        with pytest.raises(ValueError, match="ddim"):
            sq.parse_setting(bad)
    assert sq.sample_indices(10, 3) == [0, 4, 9]
    assert sq.sample_indices(2, 5) == [0, 1]


def test_bad_sampler_name_lists_the_valid_ones(trained, tmp_path, capsys):
    data, policy = trained
    with pytest.raises(SystemExit) as err:
        sq.main(["--policy", str(policy), "--data", str(data), "--out", str(tmp_path), "--samplers", "euler:10"])
    assert err.value.code == 2
    msg = capsys.readouterr().err
    assert "unknown sampler 'euler'" in msg and "ddim, dpm++" in msg


@pytest.mark.parametrize("k", ["0", "-3"])
def test_nonpositive_samples_is_an_argparse_error(trained, tmp_path, capsys, k):
    data, policy = trained
    with pytest.raises(SystemExit) as err:
        sq.main(["--policy", str(policy), "--data", str(data), "--out", str(tmp_path), "--samples", k])
    assert err.value.code == 2 and "--samples" in capsys.readouterr().err


def test_not_a_checkpoint(trained, tmp_path, capsys):
    data, _ = trained
    with pytest.raises(SystemExit) as err:
        sq.main(["--policy", str(tmp_path), "--data", str(data), "--out", str(tmp_path / "out")])
    assert err.value.code == 1
    assert "not a CoTDiffusionPolicy checkpoint" in capsys.readouterr().err


def test_a_damaged_checkpoint_is_named(trained, tmp_path, capsys):
    import shutil

    data, policy = trained
    broken = tmp_path / "policy"
    shutil.copytree(policy, broken)
    weights = broken / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:64])
    with pytest.raises(SystemExit) as err:
        sq.main(["--policy", str(broken), "--data", str(data), "--out", str(tmp_path / "out")])
    assert err.value.code == 1
    assert f"{weights}: damaged weights file" in capsys.readouterr().err


def test_a_run_of_another_method_is_refused_naming_it(trained, tmp_path, capsys):
    data, policy = trained
    other = tmp_path / "run"
    shutil.copytree(policy.parent, other)
    manifest = json.loads((other / "data.json").read_text())
    (other / "data.json").write_text(json.dumps({**manifest, "method": "vima"}))
    with pytest.raises(SystemExit) as err:
        sq.main(["--policy", str(other / "policy"), "--data", str(data), "--out", str(tmp_path / "out")])
    assert err.value.code == 1 and "a vima run; eval.subgoal_quality measures CoTDiffusion's subgoals" in capsys.readouterr().err


def test_mismatched_resolution(trained, tmp_path, capsys):
    data, policy = trained
    other = tmp_path / "demos16"
    gen_demos.main(["--task", "constraints", "--num-episodes", "1", "--obs-res", "16", "--out", str(other)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        sq.main(["--policy", str(policy), "--data", str(other), "--out", str(tmp_path / "out")])
    msg = capsys.readouterr().err
    assert err.value.code == 1
    assert "16 px" in msg and "32 px" in msg and str(policy) in msg, msg


@pytest.mark.skipif(importlib.util.find_spec("torchvision") is not None, reason="torchvision is installed")
def test_fid_without_torchvision_is_a_clear_error(trained, tmp_path, capsys):
    data, policy = trained
    with pytest.raises(SystemExit):
        sq.main(["--policy", str(policy), "--data", str(data), "--out", str(tmp_path),
                 "--fid-weights", str(tmp_path / "inception.pth")])
    assert "torchvision" in capsys.readouterr().err


# ---------------------------------------------------------------------------------- subgoals
def test_condition_is_the_closed_loops(trained):
    """The condition the subgoals are sampled with equals the one `act` builds from the same observations."""
    data, policy_dir = trained
    policy = CoTDiffusionPolicy.from_pretrained(policy_dir)
    s = KeyframeDataset(str(data))[0]
    policy.reset(s["prompt"], sq.observation(s, "0"))
    o0 = policy._observation(sq.observation(s, "0"))
    o = policy._observation(sq.observation(s, "prev"))
    cond, mask = policy.frozen_condition(o0["rgb"], o0["seg"], o["rgb"], o["seg"], o["end_effector"],
                                         [s["prompt"]], o["object_ids"])
    loop = policy._loop
    tokens, tmask = policy._observation_tokens(o)
    with torch.no_grad():
        z = policy.alignment.alignment(*loop["obs0"], tokens, tmask, loop["prompt_tokens"], loop["prompt_mask"])
    ref, ref_mask = planner_condition(loop["prompt_tokens"], loop["prompt_mask"], z)
    assert torch.allclose(cond, ref, atol=1e-5) and torch.equal(mask, ref_mask)
    # seeded per subgoal: the same seed gives the same image, another seed another
    a = sq.next_subgoal(policy, s, "ddim", 2, seed=3)
    assert a.dtype == torch.uint8 and a.shape == s["x_cur"].shape
    assert torch.equal(a, sq.next_subgoal(policy, s, "ddim", 2, seed=3))
    assert not torch.equal(a, sq.next_subgoal(policy, s, "ddim", 2, seed=4))


def test_condition_effect_is_zero_for_a_planner_blind_to_its_condition(trained):
    """The condition effect compares the planner's first prediction with and without prompt + z_align:
    > 0 for the trained planner; exactly 0 once the condition and the null token are both zero."""
    data, policy_dir = trained
    policy = CoTDiffusionPolicy.from_pretrained(policy_dir)
    s = KeyframeDataset(str(data))[0]
    effect, magnitude = sq.condition_effect(policy, s, seed=3)
    assert effect > 1e-4 * magnitude and magnitude > 0
    assert sq.condition_effect(policy, s, seed=3) == (effect, magnitude)
    planner = sq.acting_planner(policy)
    with torch.no_grad():
        planner.cond_proj.weight.zero_()
        planner.cond_proj.bias.zero_()
        planner.null_token.zero_()
    blind, magnitude = sq.condition_effect(policy, s, seed=3)
    assert blind == 0.0 and magnitude > 0


def test_cli_writes_the_report(trained, clip_dir, tmp_path, capsys):
    data, policy = trained
    out = tmp_path / "report"
    rows = sq.main(["--policy", str(policy), "--data", str(data), "--samples", "2", "--samplers", "ddim:50", "ddim:2",
                    "dpm++:3", "--out", str(out), "--clip", str(clip_dir), "--threads", "1", "--no-progress"])
    printed = capsys.readouterr().out
    names = ["copy x_(i-1)", "DDIM-50", "DDIM-2", "DPM++-3"]
    assert [r["setting"] for r in rows] == names

    report = json.loads((out / "subgoal_quality.json").read_text())
    facts = report["facts"]
    assert [r["setting"] for r in report["rows"]] == names
    assert facts["samples"] == 2 and facts["image_size"] == 32 and facts["views"] == ["front", "top"]
    assert facts["use_ema"] is True and facts["guidance_scale"] == 2.0 and facts["torch_threads"] == 1
    assert facts["device"] == "cpu" and facts["policy"] == str(policy)
    assert facts["top_metres_per_pixel"] == pytest.approx(top_metres_per_pixel(32))
    assert facts["placement_floor_px"] is not None and 0 <= facts["clip_score_true"] <= 100
    assert facts["condition_effect"] > 0
    copy, ddim50, *rest = report["rows"]
    assert copy["latency_mean_s"] is None and copy["sampler"] == "copy"
    assert ddim50["latency_ratio"] == pytest.approx(1.0)
    for r in report["rows"]:
        assert r["samples"] == 2 and 0 <= r["mse"] <= 1 and -1 <= r["ssim"] <= 1 and r["psnr_db"] > 0
        assert r["placements"] >= 1
        assert r["placement_m"] == pytest.approx(r["placement_px"] * facts["top_metres_per_pixel"])
        assert 0 <= r["clip_score"] <= 100 and r["fid"] is None
    for r in [ddim50, *rest]:
        assert r["latency_mean_s"] > 0 and r["latency_median_s"] > 0 and r["steps"] in (50, 2, 3)
    assert all(r["latency_ratio"] < 1 for r in rest)  # 2 and 3 steps vs 50
    assert copy["placement_px"] > facts["placement_floor_px"]  # copying scores the true displacement

    with (out / "subgoal_quality.csv").open() as f:
        table = list(csv.DictReader(f))
    assert [r["setting"] for r in table] == names and float(table[1]["latency_ratio"]) == pytest.approx(1.0)
    md = (out / "subgoal_quality.md").read_text()
    body = [line for line in md.splitlines() if line.startswith("| ")]
    assert body[0].startswith("| setting | steps |") and "CLIPScore" in body[0] and "FID" not in body[0]
    assert [line.split(" | ")[0][2:] for line in body[1:]] == names
    assert md.split("\n\n")[-1].strip() in printed  # the table is printed
    with Image.open(out / "subgoals.png") as png:
        assert png.format == "PNG" and png.width > 5 * 96 and png.height > 2 * 96
    assert str(out / "subgoals.png") in printed


def test_fid_column_with_a_stand_in_feature_extractor(trained, tmp_path):
    """The FID path of `evaluate` (torchvision's Inception is not needed): features = per-channel
    means and stds of each view image."""
    data, policy = trained
    setup = sq.prepare(policy, [str(data)], 2, [sq.parse_setting("ddim:2")])

    def features(images):
        x = im.to_unit(images)
        return torch.cat([x.mean(dim=(-1, -2)), x.std(dim=(-1, -2))], dim=1).double().numpy()

    setup.inception = features
    rows, facts, sheet = sq.evaluate(setup, progress=False)
    assert [r["setting"] for r in rows] == ["copy x_(i-1)", "DDIM-2"]
    assert all(r["fid"] is not None and math.isfinite(r["fid"]) for r in rows)
    assert rows[1]["fid"] > rows[0]["fid"]  # noise from an untrained planner vs the copied frame
    paths = sq.write_outputs(tmp_path, rows, facts, sheet)
    assert "| FID |" in paths["md"].read_text()
