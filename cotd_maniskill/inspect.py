"""What a demonstration dataset holds, and a contact sheet of one of its episodes.

    python -m cotd_maniskill.inspect data/demos
    python -m cotd_maniskill.inspect data/demos/rearrange --file L1.size-default.seeds-0000000-0000009 \\
        --episode traj_3 --out sheet.png
    python -m cotd_maniskill.inspect data/demos --verify --no-sheet    # decompress everything

Prints the files, tasks, levels, task sizes, bytes, episode count, the distribution of the
number of keyframes K, the control steps per episode and the image format (or "no images"),
then writes a PNG of one episode (default: the first of the first file): the prompt, its
image assets and every keyframe in every view, each captioned with the primitive that led to
it. `--episode` takes an episode id (N or traj_N) of the file chosen with `--file` (a path,
a file name or stem, or its number in the listing; default the first file).

A broken file is reported with its name and episode, and the exit status is 1.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import textwrap
from collections import Counter
from pathlib import Path

import h5py
import numpy as np

from cotd_maniskill.demo_format import DemoFileError, check_episode, demo_files, open_demo_file, read_array


# ---------------------------------------------------------------------------------- summary
def scan(path) -> tuple[list[dict], list[str]]:
    """One row per readable file (from its JSON and HDF5 metadata) and the errors of the others."""
    rows, errors = [], []
    for f in demo_files(path):
        try:
            h5, meta = open_demo_file(f)
        except DemoFileError as err:
            errors.append(str(err))
            continue
        try:
            cotd = meta["cotd"]
            images, views = bool(cotd.get("images")), list(cotd.get("views", []))
            eps = []
            for e in meta.get("episodes", []):
                traj = f"traj_{e['episode_id']}"
                g = check_episode(f, h5, traj, images, views)
                eps.append({"traj": traj, "k": int(g["keyframe_steps"].shape[0]) - 1,
                            "steps": int(e.get("elapsed_steps", g["actions"].shape[0])),
                            "seed": e.get("episode_seed")})
            rows.append({"path": f, "task": cotd["task"], "level": cotd["level"], "size": cotd.get("size"),
                         "images": images, "views": views, "obs_res": cotd.get("obs_res"),
                         "episodes": eps, "failed": len(cotd.get("failed", {})),
                         "bytes": f.stat().st_size + f.with_suffix(".json").stat().st_size})
        except DemoFileError as err:
            errors.append(str(err))
        except (KeyError, TypeError, ValueError) as err:
            errors.append(str(DemoFileError(f, f"its JSON is malformed ({type(err).__name__}: {err})")))
        finally:
            h5.close()
    return rows, errors


def verify(path: Path) -> list[str]:
    """Read (decompress) every dataset of every episode of one file; the errors found."""
    errors = []
    try:
        h5, meta = open_demo_file(path)
    except DemoFileError as err:
        return [str(err)]
    with h5:
        for e in meta.get("episodes", []):
            traj = f"traj_{e['episode_id']}"
            datasets: list[h5py.Dataset] = []
            try:
                h5[traj].visititems(lambda _, obj: datasets.append(obj) if isinstance(obj, h5py.Dataset) else None)
                for ds in datasets:
                    read_array(path, ds, ())
            except DemoFileError as err:
                errors.append(str(err))
            except (KeyError, OSError, RuntimeError) as err:
                errors.append(str(DemoFileError(path, f"unreadable ({err})", traj)))
    return errors


def _fmt_bytes(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def _counts(counter: Counter) -> str:
    return ", ".join(f"{k}: {v}" for k, v in sorted(counter.items(), key=lambda kv: str(kv[0])))


def print_summary(root, rows: list[dict], out=None) -> None:
    episodes = [e for r in rows for e in r["episodes"]]
    p = lambda *a: print(*a, file=out or sys.stdout)  # noqa: E731
    p(f"{root}: {len(rows)} files, {len(episodes)} episodes, "
      f"{sum(e['k'] for e in episodes)} keyframe steps, {_fmt_bytes(sum(r['bytes'] for r in rows))}")
    if not rows:
        return
    width = max(len(str(r["path"])) for r in rows)
    p(f"  {'file':{width}s}  {'task':26s} {'level':5s} {'size':>7s} {'episodes':>8s} {'failed':>6s} "
      f"{'images':>14s} {'bytes':>9s}")
    for r in rows:
        img = f"{r['obs_res']}px {'+'.join(r['views'])}" if r["images"] else "no images"
        size = "default" if r["size"] is None else str(r["size"])
        p(f"  {str(r['path']):{width}s}  {r['task']:26s} {r['level']:5s} {size:>7s} {len(r['episodes']):8d} "
          f"{r['failed']:6d} {img:>14s} {_fmt_bytes(r['bytes']):>9s}")
    per_episode = lambda key: _counts(Counter(key(r) for r in rows for _ in r["episodes"]))  # noqa: E731
    p(f"tasks:   {per_episode(lambda r: r['task'])}  (episodes)")
    p(f"levels:  {per_episode(lambda r: r['level'])}")
    p(f"sizes:   {per_episode(lambda r: 'default' if r['size'] is None else r['size'])}")
    p(f"episodes: {len(episodes)}  (failed seeds, not stored: {sum(r['failed'] for r in rows)})")
    if episodes:
        p(f"horizon (keyframes K per episode): {_counts(Counter(e['k'] for e in episodes))}")
        steps = [e["steps"] for e in episodes]
        p(f"control steps per episode: min {min(steps)}, median {statistics.median(steps):g}, max {max(steps)}, "
          f"total {sum(steps)}")
    formats = Counter((r["obs_res"], tuple(r["views"])) if r["images"] else None for r in rows)
    parts = [f"{res}x{res} px, views {', '.join(views)} ({n} files)" if key else f"no images ({n} files)"
             for key, n in formats.items() for res, views in [key or (None, ())]]
    p(f"images:  {'; '.join(parts)}")


# ---------------------------------------------------------------------------------- sheet
def pick_file(rows: list[dict], spec: str | None) -> dict:
    if spec is None:
        return rows[0]
    for r in rows:
        p = Path(r["path"])
        if spec in (str(p), p.name, p.stem) or Path(spec).resolve() == p.resolve():
            return r
    if spec.isdigit() and int(spec) < len(rows):
        return rows[int(spec)]
    raise SystemExit(f"error: no file {spec!r} here; files: {[Path(r['path']).name for r in rows]}")


def pick_episode(row: dict, spec: str | None) -> str:
    if spec is None:
        return row["episodes"][0]["traj"]
    traj = spec if spec.startswith("traj_") else f"traj_{spec}"
    names = [e["traj"] for e in row["episodes"]]
    if traj not in names:
        raise SystemExit(f"error: {row['path']} has no episode {spec!r}; episodes: {names}")
    return traj


def describe_action(action, end_effector: int) -> str:
    x0, y0, a0, x1, y1, a1 = (float(v) for v in action)
    verb = ("push", "to") if end_effector == 1 else ("pick", "place")
    return (f"{verb[0]} ({x0:+.2f},{y0:+.2f},{math.degrees(a0):+.0f}°)\n"
            f"{verb[1]} ({x1:+.2f},{y1:+.2f},{math.degrees(a1):+.0f}°)")


def write_sheet(path, traj: str, out: Path, residual: bool = False, max_cols: int = 8) -> dict:
    """A contact sheet of one episode; returns what it showed (prompt, K, actions)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cotd_maniskill.dataset import KeyframeDataset

    ds = KeyframeDataset(path)
    samples = [ds[i] for i in ds.episode_samples(ds.files[0].path, traj)]
    ds.close()
    first = samples[0]
    views = ds.views
    k = len(samples)
    frames = [first["x_prev"]] + [s["x_cur"] for s in samples]
    masks = [None] + [s["residual_mask"] for s in samples]
    assets = first["prompt_assets"]
    ncols = max(min(k + 1, max_cols), len(assets) * len(views), 1)
    blocks = math.ceil((k + 1) / ncols)
    nrows = (1 if assets else 0) + blocks * len(views)
    fig, axes = plt.subplots(nrows, ncols, figsize=(1.9 * ncols, 2.3 * nrows + 0.6), squeeze=False,
                             layout="constrained")
    for ax in axes.flat:
        ax.axis("off")
    ee = int(first["end_effector"])
    title = (f"{first['task']}  level {first['level']}  seed {first['seed']}  {Path(first['file']).name} {traj}  "
             f"K={k}  {'spatula' if ee == 1 else 'gripper'}")
    prompt = "\n".join(textwrap.wrap("prompt: " + first["prompt_text"], width=16 * ncols))
    fig.suptitle(f"{title}\n{prompt}", fontsize=9)
    row = 0
    if assets:
        col = 0
        for name, a in assets.items():
            for vi, view in enumerate(views):
                ax = axes[row, col]
                ax.imshow(a["rgb"][vi].permute(1, 2, 0).numpy())
                objs = ", ".join(o.get("name", "?") for o in a["objects"])
                ax.set_title(f"{{{name}}} {a['kind']} ({view})\n{objs}", fontsize=6)
                col += 1
        row += 1
    for i, frame in enumerate(frames):
        block, col = divmod(i, ncols)
        for vi, view in enumerate(views):
            ax = axes[row + block * len(views) + vi, col]
            ax.imshow(frame[vi].permute(1, 2, 0).numpy())
            if residual and masks[i] is not None:
                m = masks[i][vi].numpy()
                overlay = np.zeros(m.shape + (4,), dtype=np.float32)
                overlay[m] = (0.0, 1.0, 1.0, 0.6)
                ax.imshow(overlay)
            if vi == 0:
                cap = "x0: initial scene" if i == 0 else f"x{i}: " + describe_action(samples[i - 1]["action"], ee)
                if i > 0 and int(samples[i - 1]["attempts"]) > 1:
                    cap += f"\n({int(samples[i - 1]['attempts']) - 1} refused before)"
                ax.set_title(f"{cap}\n[{view}]", fontsize=6)
            else:
                ax.set_title(f"[{view}]", fontsize=6)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return {"prompt": first["prompt_text"], "k": k, "actions": [s["action"].tolist() for s in samples],
            "end_effector": ee}


# ---------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m cotd_maniskill.inspect", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", type=Path, help="a demonstration file (.h5) or a directory of them")
    p.add_argument("--file", default=None, help="the file of the contact sheet (path, name, stem or number)")
    p.add_argument("--episode", default=None, help="the episode of the contact sheet: N or traj_N")
    p.add_argument("--out", type=Path, default=Path("sheet.png"), help="contact sheet PNG (default sheet.png)")
    p.add_argument("--no-sheet", action="store_true", help="print the summary only")
    p.add_argument("--residual", action="store_true", help="shade each keyframe's residual mask (cyan)")
    p.add_argument("--verify", action="store_true", help="also decompress every dataset (slow; finds damaged data)")
    args = p.parse_args(argv)
    try:
        rows, errors = scan(args.path)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    if not rows and not errors:
        print(f"error: {args.path}: no demonstration files here (an .h5 with its .json)", file=sys.stderr)
        return 1
    print_summary(args.path, rows)
    if args.verify:
        for r in rows:
            errors += verify(r["path"])
    for err in errors:
        print(f"error: {err}", file=sys.stderr)
    if args.no_sheet or not rows:
        return 1 if errors else 0
    row = pick_file(rows, args.file)
    if not row["episodes"]:
        print(f"no contact sheet: {row['path']} holds no episodes")
    elif not row["images"]:
        print(f"no contact sheet: {row['path']} stores no images (made with --no-images)")
    else:
        traj = pick_episode(row, args.episode)
        try:
            shown = write_sheet(row["path"], traj, args.out, residual=args.residual)
        except DemoFileError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        print(f"episode {Path(row['path']).name} {traj}: K={shown['k']}, prompt: {shown['prompt']}")
        for i, a in enumerate(shown["actions"], start=1):
            print(f"  x{i}: " + describe_action(a, shown["end_effector"]).replace("\n", " -> "))
        print(f"contact sheet: {args.out}")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
