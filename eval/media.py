"""A contact sheet (PNG) and an animation (GIF) of one closed-loop episode.

    python -m eval.media --policy cotd --run runs/seed0 --task reasoning --level L1 --seed 1000000 --out media/
    python -m eval.media --policy oracle-subgoal --low-level oracle --task constraints --level L2 --size 2 \\
        --seed 1000003 --out media/                       # no trained run needed

Runs one episode with `eval.runner.run_episode` (the same loop as the benchmark), recording
through its `on_step` the observation before each primitive, the subgoal the agent drew for it
and the primitive it sent, then the final observation (the runner's final frame, or observed
after the loop). Writes, under DIR, NAME.png, NAME.gif and NAME.json (the episode record), NAME =
POLICY_TASK_LEVEL_sizeN_seedS:

- PNG: a title (policy, task, level, size, seed, horizon, result), the prompt text and its image
  assets (every view); then one row per step t = 0 .. T-1: the observation views, the subgoal
  views beside them (none for random) and the primitive executed; a last row with the final
  observation labelled SUCCESS or FAILURE (with the reason);
- GIF: one frame per step, observation | subgoal side by side (views stacked), captioned with
  the step, and the final observation with the result: T + 1 frames for T primitives.

Views are the policy's (`agent.views`); images are upscaled (nearest) to at least 128 px.
"""

from __future__ import annotations

import json
import re
import sys
import textwrap
import traceback
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from cotd_maniskill.inspect import describe_action
from eval import cli_common as cc
from eval.interface import end_effector_of, observe, prompt_sample
from eval.policies import (LOW_LEVELS, POLICY_KINDS, PolicySpec, image_spec, make_agent, prompt_assets_of,
                           training_seeds)
from eval.runner import DEFAULT_EVAL_SEED, EvalSetting, check_setting, run_episode

GREEN, RED, BLACK, WHITE = (20, 130, 40), (190, 30, 30), (0, 0, 0), (255, 255, 255)
PAD = 6


def label_font(size: int = 12):
    """PIL's default font at `size` (the bitmap font where Pillow cannot size it)."""
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType sizes
        return ImageFont.load_default()


def view_tile(rgb: torch.Tensor | np.ndarray, side: int) -> Image.Image:
    """One (3, H, W) uint8 view as a PIL image, upscaled (nearest) to `side` px."""
    a = rgb.numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    img = Image.fromarray(np.ascontiguousarray(a.transpose(1, 2, 0)).astype(np.uint8))
    return img.resize((side, side), Image.NEAREST) if img.width != side else img


def _blank(side: int, text: str) -> Image.Image:
    img = Image.new("RGB", (side, side), (235, 235, 235))
    ImageDraw.Draw(img).text((side // 2, side // 2), text, fill=(120, 120, 120), font=label_font(11), anchor="mm")
    return img


def _views_strip(rgb, side: int, n_views: int, empty: str = "no subgoal") -> Image.Image:
    """The V views side by side (a grey placeholder when `rgb` is None)."""
    tiles = [_blank(side, empty)] * n_views if rgb is None else [view_tile(v, side) for v in rgb]
    strip = Image.new("RGB", (n_views * side + (n_views - 1) * 2, side), WHITE)
    for i, t in enumerate(tiles):
        strip.paste(t, (i * (side + 2), 0))
    return strip


def _text_height(lines: Sequence[str], font) -> int:
    return sum(font.getbbox(line or " ")[3] + 3 for line in lines)


def _draw_lines(draw: ImageDraw.ImageDraw, xy, lines: Sequence[str], font, fill=BLACK) -> None:
    x, y = xy
    for line in lines:
        draw.text((x, y), line, fill=fill, font=font)
        y += font.getbbox(line or " ")[3] + 3


# ---------------------------------------------------------------------------------- recording
def record_episode(spec: PolicySpec, task: str, level: str, size: int | None, seed: int,
                   camera_size: int | None = None) -> dict[str, Any]:
    """Run one episode and keep its frames: {"record", "frames": [{"obs", "subgoal", "action",
    "caption"}], "prompt", "views", "end_effector"}; an exception inside the episode becomes a
    failed record (with the frames so far), as in the runner."""
    task, level, size = check_setting(task, level, size)
    res, _ = image_spec(spec)
    if camera_size is not None and res is not None and camera_size != res:
        raise ValueError(f"camera_size {camera_size} differs from the policy's image size {res}")
    setting = EvalSetting(task, level, size, int(camera_size or res or 64), prompt_assets_of(spec))
    trained = training_seeds(spec.run) if spec.run else None
    if trained and any(int(seed) in s for s in trained.get(task, {}).values()):
        print(f"note: seed {seed} is a training seed of {spec.run} for {task}", file=sys.stderr)
    env = setting.make_env()
    agent = make_agent(spec, setting.make_env)
    frames: list[dict[str, Any]] = []
    state: dict[str, Any] = {"prompt": None}

    def on_step(frame):
        if state["prompt"] is None:
            state["prompt"] = prompt_sample(env.unwrapped, agent.views)
        frames.append({k: frame[k] for k in ("obs", "subgoal", "action", "info", "final")})

    try:
        try:
            rec = run_episode(env, agent, spec, setting, seed, on_step=on_step)
        except Exception as err:
            tb = traceback.format_exc().strip().splitlines()
            rec = {"policy": spec.label, "task": task, "level": level, "size": size, "seed": int(seed),
                   "success": False, "failure": f"error: {type(err).__name__}: {err}", "primitives": len(frames),
                   "horizon": getattr(env.unwrapped, "horizon", None), "error": "\n".join(tb[-6:])}
        base = env.unwrapped
        if state["prompt"] is None:
            state["prompt"] = prompt_sample(base, agent.views)
        if not (frames and frames[-1]["final"]):  # the episode raised before its final frame
            frames.append({"obs": observe(base, agent.views)["rgb"], "subgoal": None, "action": None, "info": {},
                           "final": True})
        ee = end_effector_of(base)
    finally:
        env.close()
        twin = getattr(agent, "twin", None)
        if twin is not None:
            twin.close()
    result = "SUCCESS" if rec["success"] else f"FAILURE: {rec['failure']}"
    for t, f in enumerate(frames):
        f["caption"] = f"final: {result}" if f.get("final") else f"step {t}"
    return {"record": rec, "frames": frames, "prompt": state["prompt"], "views": tuple(agent.views),
            "end_effector": ee}


# ---------------------------------------------------------------------------------- drawing
def contact_sheet(ep: dict[str, Any], side: int | None = None) -> Image.Image:
    """The PNG of a recorded episode (see the module docstring)."""
    rec, frames, views, prompt = ep["record"], ep["frames"], ep["views"], ep["prompt"]
    nv = len(views)
    side = side or max(128, int(frames[0]["obs"].shape[-1]))
    font, small, big = label_font(13), label_font(11), label_font(15)
    strip_w = nv * side + (nv - 1) * 2
    label_w, gap, cap_w = 150, 24, 230
    width = max(label_w + 2 * strip_w + gap + cap_w + 2 * PAD, 900)
    ok = bool(rec["success"])
    title = (f"{rec['policy']}  {rec['task']}  level {rec['level']}  size "
             f"{'default' if rec['size'] is None else rec['size']}  seed {rec['seed']}  horizon {rec.get('horizon')}  "
             f"primitives {rec.get('primitives')}: " + ("SUCCESS" if ok else f"FAILURE ({rec['failure']})"))
    wrap = max(40, (width - 2 * PAD) // 7)
    prompt_lines = textwrap.wrap("prompt: " + prompt["text"], width=wrap)
    assets = list(prompt["assets"].items())
    asset_side = max(96, side * 3 // 4)
    asset_cap = 2 * (small.getbbox("Ag")[3] + 3)
    per_row = max(1, (width - 2 * PAD) // (asset_side * nv + 2 * (nv - 1) + 12))
    asset_rows = -(-len(assets) // per_row) if assets else 0
    head_h = PAD + _text_height([title], big) + _text_height(prompt_lines, font) + PAD
    assets_h = asset_rows * (asset_side + asset_cap + PAD)
    header_h = _text_height(["Ag"], small) + 2
    row_h = side + PAD
    height = head_h + assets_h + header_h + len(frames) * row_h + PAD
    sheet = Image.new("RGB", (width, height), WHITE)
    d = ImageDraw.Draw(sheet)
    _draw_lines(d, (PAD, PAD), [title], big, GREEN if ok else RED)
    _draw_lines(d, (PAD, PAD + _text_height([title], big)), prompt_lines, font)
    y = head_h
    for i, (name, a) in enumerate(assets):
        r, c = divmod(i, per_row)
        x0, y0 = PAD + c * (asset_side * nv + 2 * (nv - 1) + 12), y + r * (asset_side + asset_cap + PAD)
        objs = ", ".join(o.get("name", "?") for o in a.get("objects", []))
        _draw_lines(d, (x0, y0), [f"{{{name}}} {a.get('kind', '')}", objs[:40]], small)
        sheet.paste(_views_strip(a["rgb"], asset_side, nv), (x0, y0 + asset_cap))
    y += assets_h
    x_obs, x_sub = PAD + label_w, PAD + label_w + strip_w + gap
    d.text((x_obs, y), "observation (" + " | ".join(views) + ")", fill=BLACK, font=small)
    d.text((x_sub, y), "subgoal (" + " | ".join(views) + ")", fill=BLACK, font=small)
    d.text((x_sub + strip_w + PAD, y), "primitive", fill=BLACK, font=small)
    y += header_h
    ee = ep["end_effector"]
    for f in frames:
        final = f.get("final", False)
        colour = (GREEN if ok else RED) if final else BLACK
        caption = f["caption"]
        lines = textwrap.wrap(caption, 18) if final else [caption]
        _draw_lines(d, (PAD, y + 4), lines, font, colour)
        if final:
            d.rectangle([x_obs - 3, y - 3, x_obs + strip_w + 2, y + side + 2], outline=colour, width=3)
        sheet.paste(_views_strip(f["obs"], side, nv), (x_obs, y))
        if not final:
            sheet.paste(_views_strip(f["subgoal"], side, nv), (x_sub, y))
            if f["action"] is not None:
                _draw_lines(d, (x_sub + strip_w + PAD, y + 4), describe_action(f["action"], ee).splitlines(), small)
        y += row_h
    return sheet


def gif_frames(ep: dict[str, Any], side: int | None = None) -> list[Image.Image]:
    """One image per recorded frame: observation | subgoal (views stacked), captioned."""
    frames, nv = ep["frames"], len(ep["views"])
    side = side or max(128, int(frames[0]["obs"].shape[-1]))
    font = label_font(12)
    cap_h = 2 * (font.getbbox("Ag")[3] + 3) + 4
    col_h = nv * side + (nv - 1) * 2
    out = []
    ok = bool(ep["record"]["success"])
    n = len(frames)
    for t, f in enumerate(frames):
        img = Image.new("RGB", (2 * side + 8, cap_h + col_h), WHITE)
        d = ImageDraw.Draw(img)
        final = f.get("final", False)
        head = (f"{f['caption']}" if final else f"step {t}/{n - 1}: observation | subgoal")
        colour = (GREEN if ok else RED) if final else BLACK
        _draw_lines(d, (4, 2), textwrap.wrap(head, 2 * side // 7)[:2], font, colour)
        for vi in range(nv):
            img.paste(view_tile(f["obs"][vi], side), (0, cap_h + vi * (side + 2)))
            sub = (_blank(side, "final" if final else "no subgoal") if f["subgoal"] is None
                   else view_tile(f["subgoal"][vi], side))
            img.paste(sub, (side + 8, cap_h + vi * (side + 2)))
        out.append(img)
    return out


def write_media(ep: dict[str, Any], out_dir: str | Path, name: str | None = None,
                frame_ms: int = 900) -> dict[str, Path]:
    """NAME.png, NAME.gif and NAME.json of a recorded episode under `out_dir`."""
    rec = ep["record"]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = name or re.sub(r"[^A-Za-z0-9_.+-]+", "-", f"{rec['policy']}_{rec['task']}_{rec['level']}_size"
                          f"{'default' if rec['size'] is None else rec['size']}_seed{rec['seed']}")
    paths = {"png": out_dir / f"{name}.png", "gif": out_dir / f"{name}.gif", "json": out_dir / f"{name}.json"}
    contact_sheet(ep).save(paths["png"])
    frames = gif_frames(ep)
    durations = [frame_ms] * (len(frames) - 1) + [3 * frame_ms]
    frames[0].save(paths["gif"], save_all=True, append_images=frames[1:], duration=durations, loop=0,
                   disposal=1, optimize=False)
    paths["json"].write_text(json.dumps(cc.json_safe({**rec, "prompt": ep["prompt"]["text"], "views": ep["views"],
                                                      "frames": len(frames)}), indent=1) + "\n")
    return paths


# ---------------------------------------------------------------------------------- main
def build_parser():
    p = cc.parser("python -m eval.media", __doc__)
    p.add_argument("--policy", required=True, choices=POLICY_KINDS.names(),
                   help="; ".join(f"{name} = {POLICY_KINDS.get(name).summary}" for name in POLICY_KINDS))
    p.add_argument("--run", default=None, help="training run directory (RUN/policy holds the checkpoint)")
    p.add_argument("--low-level", default="learned", choices=LOW_LEVELS,
                   help="oracle-subgoal's low level (default learned: the run's head)")
    p.add_argument("--sampler", default=None, choices=cc.SAMPLERS.names(), help="override the run's subgoal sampler")
    p.add_argument("--sampling-steps", type=int, default=None, help="override the run's sampling steps")
    p.add_argument("--task", required=True, help="task id or alias (rearrange, reasoning, constraints)")
    p.add_argument("--level", required=True, help="train, L1, L2 or L3")
    p.add_argument("--size", type=int, default=None, help="task size (default: the task's own)")
    p.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED, help=f"episode seed (default {DEFAULT_EVAL_SEED})")
    p.add_argument("--camera-size", type=int, default=None,
                   help="render size (default: the run's image size, else 64)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Record one episode and write its media; returns {"record", "paths", "frames"}."""
    args = build_parser().parse_args(argv)
    check_setting(args.task, args.level, args.size)
    kind = POLICY_KINDS.get(args.policy)
    run = args.run if kind.needs_run(args.low_level) else None
    if args.run and run is None:
        print(f"note: --run is not used by --policy {args.policy}" +
              (f" --low-level {args.low_level}" if kind.takes_low_level else ""), file=sys.stderr)
    spec = cc.make_spec(kind=args.policy, run=run, low_level=args.low_level,
                        sampler=args.sampler if kind.evaluates_runs else None,
                        sampling_steps=args.sampling_steps if kind.evaluates_runs else None)
    ep = record_episode(spec, args.task, args.level, args.size, args.seed, camera_size=args.camera_size)
    paths = write_media(ep, args.out)
    rec = ep["record"]
    print(f"{rec['policy']} {rec['task']} {rec['level']} size {rec['size']} seed {rec['seed']}: "
          f"{'success' if rec['success'] else 'failure (' + str(rec['failure']) + ')'}, "
          f"{rec['primitives']} primitives, horizon {rec.get('horizon')}, {len(ep['frames'])} frames")
    for k, v in paths.items():
        print(f"{k}: {v}")
    return {"record": rec, "paths": paths, "frames": len(ep["frames"])}


if __name__ == "__main__":
    sys.exit(cc.run_cli(main))
