"""Train CoTDiffusion on keyframe demonstrations: the three stages of the reference's Algorithm 1.

    python -m agents.train --low-level dp         # data/demos (gen_demos' output) -> runs/cotd-<time>
    python -m agents.train --data data/demos --out runs/tiny --preset cpu-tiny --stage all --steps 200
    python -m agents.train --data data/demos --out runs/small --preset cpu-small --stage all   # its recipe
    python -m agents.train --data data/demos --out runs/small --preset cpu-small --stage planner \\
        --steps 2000 --resume --set planner.guidance_scale=3.0         # continues the same run
    accelerate launch --num_processes 8 -m agents.train --data ... --preset paper --stage planner ...

Defaults: `--data data/demos` (where `python -m cotd_maniskill.gen_demos` writes), `--out` a new
run directory `runs/<method>-<YYYYmmdd-HHMMSS>` (`agents.runs`; `python -m eval.horizon_sweep`
finds the latest), `--method cotd` (`agents.methods.METHODS`), `--preset cpu-tiny`; the
defaults taken are printed in one line. `--resume` needs the run named with `--out`.

Stages: `align` (encoder + semantic alignment module with its mask decoder and progress head),
`planner` (the visual planner on the frozen alignment module; its EMA copy is updated every
step), `low-level` (the low-level head; the action normaliser is fitted on the training data's
actions first); `all` runs the three in that order. `--steps N` is each stage's number of
optimiser steps (its `<part>.optim.total_steps`); `--batch-size B` the per-process batch of
every stage run (default: each stage's `optim.batch_size` from the preset). `--low-level-from
RUN` takes RUN's trained low-level head (weights, action normaliser, its config part) instead of
training one, so that methods compared on one head differ only above it; RUN's training seeds
join this run's `data.json`, and its path is kept there as `low_level_from`.

The run directory:

    RUN/config.json         the model's CoTDiffusionConfig (as saved with every checkpoint)
    RUN/metrics.jsonl       one JSON record per step: stage, step, epoch, loss and its terms, lr,
                            grad_norm, samples_per_s (data wait included), compute_s, data_wait_s
                            (the wait for the DataLoader's next batch), step_s (that wait + compute) and
                            batch (the step's global batch)
    RUN/tensorboard/        the same scalars, for TensorBoard
    RUN/checkpoint/         the latest checkpoint: a `CoTDiffusionPolicy.save_pretrained` directory
                            + training_state.pt (stage, step, optimiser, LR scheduler, data order)
                            + rng_state_<rank>.pt; written every --save-every steps and at the end
                            of each stage, atomically (a temporary directory renamed)
    RUN/policy/             the trained policy after the last stage (`CoTDiffusionPolicy.from_pretrained`)
                            and trained_steps.json, {stage: optimiser steps} of the stages trained
    RUN/tokenizer/          the prompt tokenizer, built from the training data's prompts (`agents.tokenizer`)
                            at the run's start (a resumed run keeps its checkpoint's); every checkpoint
                            holds a copy
    RUN/data.json           the method and the training data: paths, episode and sample counts,
                            {task: {level: seeds}}

`--resume` continues from RUN/checkpoint: weights, EMA, optimiser, scheduler, RNG and the data
position are restored, so on CPU a resumed run gives the same losses, bit for bit, as one that
was never interrupted. The data order is a permutation seeded by (seed, stage, epoch)
(`ResumableBatches`), and the checkpoint stores the epoch and the position within it. The model config requested (preset, --set,
--low-level) must equal the checkpoint's: a mismatch is refused, naming the fields; a stage's
`optim.total_steps` may grow (train further). Stages already trained to --steps are skipped,
so `--stage align` then `--stage planner --resume` is the same as `--stage all`. The alignment
module cannot be trained further once the planner has been trained on it; the low-level head
depends on neither and may be trained before the planner. A stage not
trained yet may be reconfigured on --resume (its part of the config, e.g. `--set
planner.target=residual` before the planner's first step): its weights are then initialised anew
and only the trained stages' weights are loaded.

Runs unchanged under `accelerate launch` on many GPUs (each process reads its own slice of
every global batch; `--batch-size` is per process) and on CPU as a plain process (one torch
thread by default: `--threads`).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from accelerate import Accelerator
from accelerate.utils import DistributedDataParallelKwargs, broadcast_object_list, set_seed
from safetensors.torch import load_file, load_model
from torch.utils.data import DataLoader, Sampler
from tqdm.auto import tqdm

from agents.config import PRESETS, CoTDiffusionConfig, config_diff, head_names, parse_overrides
from agents.methods import METHODS, get_method
from agents.planner import make_lr_scheduler, make_optimizer
from agents.methods import ALL_STAGES, STAGE_PART
from agents.policy import STAGES, TOKENIZER_DIR, WEIGHTS_NAME, CoTDiffusionPolicy
from agents.runs import DATA_MANIFEST, POLICY_DIR, RUNS_DIR, TRAINED_STEPS, new_run_dir, run_method, trained_steps
from agents.tokenizer import build_prompt_tokenizer, corpus_lines
from cotd_maniskill.dataset import KeyframeDataset, collate
from cotd_maniskill.demo_format import DemoFileError

CHECKPOINT_DIR = "checkpoint"
STATE_NAME = "training_state.pt"
#: Where `python -m cotd_maniskill.gen_demos` writes by default: the default --data.
DEFAULT_DATA = Path("data/demos")
DEFAULT_METHOD = "cotd"
DEFAULT_PRESET = "cpu-tiny"
#: Config fields that may differ between a checkpoint and the run that resumes it: where the
#: tokenizer was read from, how the closed loop samples (the guidance scale included) and the
#: planner's per-pixel loss weight and its schedule (a fine-tune may lower it: it weighs the loss, it is not part
#: of the model); the optimisers are checked per stage (`check_resume_config`).
RESUME_FREE = ("prompt_encoder.tokenizer_path", "inference.", "planner.guidance_scale", "planner.change_weight")


class TrainError(RuntimeError):
    """A run that cannot start or go on; the message says why and what to do."""


# ---------------------------------------------------------------------------------- data order
def epoch_permutation(n: int, seed: int, stage: str, epoch: int, groups: np.ndarray | None = None) -> np.ndarray:
    """The order of the samples in one epoch of one stage, seeded by (seed, stage, epoch) only,
    so any run (and any process) can rebuild it. Without `groups`: a permutation of the n
    samples (each task keeps its share of the data). With `groups` (each sample's task, for
    `data.task_mix="equal"`): every task contributes as many samples as the largest one, its
    own samples each used once or more (whole reshuffled passes, then a random part of one)."""
    rng = np.random.default_rng([seed, ALL_STAGES.index(stage), epoch])
    if groups is None:
        return rng.permutation(n)
    members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
    size = max(len(m) for m in members)
    drawn = []
    for m in members:
        passes = -(-size // len(m))
        drawn.append(np.concatenate([rng.permutation(m) for _ in range(passes)])[:size])
    return rng.permutation(np.concatenate(drawn))


def epoch_length(n: int, groups: np.ndarray | None) -> int:
    """How many samples one epoch of `epoch_permutation` holds."""
    if groups is None:
        return n
    return len(np.unique(groups)) * int(np.bincount(groups).max())


def advance(epoch: int, position: int, n: int, global_batch: int) -> tuple[int, int]:
    """The data position after one global batch: the next epoch starts once the permutation
    (of n entries, `epoch_length`) is used up."""
    position += global_batch
    return (epoch + 1, 0) if position >= n else (epoch, position)


class ResumableBatches(Sampler):
    """An endless stream of batches from (epoch, position) on, epoch after epoch: global batches
    of `batch_size * world` consecutive entries of each epoch's permutation (`epoch_permutation`,
    over the n samples, weighted by task when `groups` is given), of which process `rank` takes
    its slice; an epoch's last global batch may be shorter. The training loop follows the
    position with `advance` (the loader's workers read ahead), so a checkpoint stores where the
    next batch starts."""

    def __init__(self, n: int, batch_size: int, seed: int, stage: str, epoch: int = 0, position: int = 0,
                 rank: int = 0, world: int = 1, groups: np.ndarray | None = None):
        self.n, self.batch_size, self.seed, self.stage = n, batch_size, seed, stage
        self.epoch, self.position, self.rank, self.world = epoch, position, rank, world
        self.groups = groups
        self.epoch_length = epoch_length(n, groups)

    def __iter__(self):
        epoch, position, order = self.epoch, self.position, None
        glob_size = self.batch_size * self.world
        while True:
            if order is None:
                order = epoch_permutation(self.n, self.seed, self.stage, epoch, self.groups)
            glob = order[position:position + glob_size]
            mine = glob[self.rank * self.batch_size:(self.rank + 1) * self.batch_size]
            if len(mine) == 0:  # a short last global batch: this process repeats a sample, not nothing
                mine = glob[-1:]
            yield [int(i) for i in mine]
            new_epoch, position = advance(epoch, position, self.epoch_length, glob_size)
            if new_epoch != epoch:
                epoch, order = new_epoch, None


# ---------------------------------------------------------------------------------- RNG state
def rng_state() -> dict[str, Any]:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def stage_seed(seed: int, stage: str, rank: int) -> int:
    """The seed of a stage's model randomness (noise, timesteps, CFG drop) in one process."""
    return int(np.random.SeedSequence([seed, ALL_STAGES.index(stage), rank]).generate_state(1)[0])


# ---------------------------------------------------------------------------------- logging
class MetricsLog:
    """metrics.jsonl (and TensorBoard scalars when the package is installed), main process only."""

    def __init__(self, run: Path, enabled: bool, keep: dict[str, int] | None = None):
        self.enabled = enabled
        self.path = run / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        if keep is not None:
            self._truncate(keep)
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(run / "tensorboard"))
        self.fh = open(self.path, "a")

    def _truncate(self, progress: dict[str, int]):
        """On resume: keep only the records the checkpoint holds ({stage: steps}); the rest, of any
        stage (stages need not run in STAGES order), will be redone."""
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            rec = json.loads(line)
            if rec["step"] <= progress.get(rec["stage"], 0):
                kept.append(line)
        self.path.write_text("".join(line + "\n" for line in kept))

    def log(self, record: dict[str, Any]):
        if not self.enabled:
            return
        self.fh.write(json.dumps(record) + "\n")
        self.fh.flush()
        if self.writer is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)) and key not in ("step", "epoch"):
                    self.writer.add_scalar(f"{record['stage']}/{key}", value, record["step"])

    def close(self):
        if self.enabled:
            self.fh.close()
            if self.writer is not None:
                self.writer.close()


# ---------------------------------------------------------------------------------- config
def requested_config(args, overrides: dict[str, Any], dataset: KeyframeDataset,
                     stages: list[str]) -> CoTDiffusionConfig:
    """Preset + --low-level + --steps / --batch-size (of the stages run) + --set, adapted to the
    data's image size and views (unless --set gives them: then a disagreement is an error)."""
    derived: dict[str, Any] = {"low_level.head": args.low_level}
    for stage in stages:
        part = STAGE_PART[stage]
        if args.steps is not None:
            derived[f"{part}.optim.total_steps"] = args.steps
        if args.batch_size is not None:
            derived[f"{part}.optim.batch_size"] = args.batch_size
    for key in overrides:
        if key in derived and key != "low_level.head":
            raise TrainError(f"--set {key} conflicts with the command-line flag that sets it; give one of them")
    if "low_level.head" in overrides and overrides["low_level.head"] != args.low_level:
        raise TrainError(f"--set low_level.head={overrides['low_level.head']} conflicts with "
                         f"--low-level {args.low_level}")
    try:
        cfg = get_method(args.method).config_class.from_preset(args.preset, **{**derived, **overrides})
        return cfg.for_data(dataset.files[0].obs_res, dataset.views, keep=overrides,
                            prompt_assets=dataset.files[0].prompt_assets)
    except ValueError as err:
        raise TrainError(f"invalid config: {err}") from None


def prompt_texts(dataset: KeyframeDataset) -> list[str]:
    """The distinct prompt texts of the dataset's episodes (each template with its words filled
    in, image placeholders kept as {name}), in index order, then their sub-prompts: the prompt
    tokenizer's training text."""
    first_frames = dataset.with_fields(frames=("x0",), segmentation=False, prompt=True)
    texts, start = {}, 0
    for _, _, k in dataset.episodes():
        texts.setdefault(first_frames[start]["prompt_text"], None)
        start += k
    first_frames.close()
    return list(texts) + dataset.subprompts()[0]


def with_run_tokenizer(accelerator: Accelerator, cfg: CoTDiffusionConfig, run: Path, dataset: KeyframeDataset,
                       ckpt: Path | None) -> CoTDiffusionConfig:
    """`cfg` reading the run's prompt tokenizer, RUN/tokenizer: on a new run built from the
    training data's prompts (plus `prompt_encoder.vocab_file`), on a resumed one the checkpoint's.
    A tokenizer the config already names (`tokenizer_path`, a pretrained T5's) is kept."""
    pe = cfg.prompt_encoder
    if pe.tokenizer_path is not None or pe.text_encoder_path is not None:
        return cfg
    path = run / TOKENIZER_DIR
    if accelerator.is_main_process:
        shutil.rmtree(path, ignore_errors=True)
        if ckpt is not None:
            shutil.copytree(ckpt / TOKENIZER_DIR, path)
        else:
            texts = prompt_texts(dataset)
            tokenizer = build_prompt_tokenizer(corpus_lines(texts, pe.vocab_file), pe.max_vocab_size)
            tokenizer.save_pretrained(path)
            print(f"agents.train: prompt tokenizer of {len(tokenizer)} tokens from {len(texts)} distinct prompt and sub-prompt texts "
                  f"of {dataset.num_episodes} episodes: {path}", file=sys.stderr)
    accelerator.wait_for_everyone()
    return cfg.with_overrides(**{"prompt_encoder.tokenizer_path": str(path.resolve())})


def check_resume_config(saved: CoTDiffusionConfig, wanted: CoTDiffusionConfig, resumed_stage: str | None,
                        path: Path, untrained: tuple[str, ...] = (),
                        policy_class: type[CoTDiffusionPolicy] = CoTDiffusionPolicy) -> None:
    """Refuse a checkpoint whose model differs from the one requested, naming the fields. The
    optimiser of the stage that goes on from the checkpoint (`resumed_stage`) must match too,
    but for its total_steps (a stage may be trained further). The parts of the `untrained` stages
    (`policy_class.STAGE_CONFIG_PARTS`) may differ: nothing of them has been learnt yet."""
    free = RESUME_FREE + tuple(f"{part}." for stage in untrained for part in policy_class.STAGE_CONFIG_PARTS[stage])
    diffs = []
    for key, a, b in config_diff(saved.to_dict(), wanted.to_dict()):
        if key.startswith(free):
            continue
        if ".optim." in key:
            part = key.split(".optim.")[0]
            if resumed_stage is None or part != STAGE_PART[resumed_stage] or key.endswith(".total_steps"):
                continue
        diffs.append(f"{key}: checkpoint {a!r}, requested {b!r}")
    if diffs:
        shown = diffs[:12] + ([f"... and {len(diffs) - 12} more"] if len(diffs) > 12 else [])
        raise TrainError(f"the checkpoint {path} does not match the requested model "
                         f"({len(diffs)} field(s) differ):\n  " + "\n  ".join(shown) +
                         "\nresume with the same --preset / --low-level / --set, or train into a new --out")


# ---------------------------------------------------------------------------------- checkpoints
def untrained_stages(state: dict[str, Any], stages: tuple[str, ...] = STAGES) -> tuple[str, ...]:
    """The stages (of a method's `stages`) of which a checkpoint holds no trained step."""
    progress = {**state["stages_done"], state["stage"]: state["step"]}
    return tuple(s for s in stages if progress.get(s, 0) == 0)


def load_trained_weights(policy: CoTDiffusionPolicy, path: Path, untrained: tuple[str, ...]) -> None:
    """Load a checkpoint's weights into `policy`, but for those of the `untrained` stages, which
    keep their fresh initialisation (their config may have changed since the checkpoint)."""
    if not untrained:
        load_model(policy, str(path))
        return
    skip = tuple(prefix for stage in untrained for prefix in policy.STAGE_WEIGHTS[stage])
    kept = {k: v for k, v in load_file(str(path)).items() if not k.startswith(skip)}
    missing, unexpected = policy.load_state_dict(kept, strict=False)
    # the checkpoint stores a tensor shared by two modules once (safetensors' save_model)
    loaded = {t.data_ptr() for k, t in policy.state_dict().items() if k in kept}
    own = policy.state_dict()
    missing = [k for k in missing if not k.startswith(skip) and own[k].data_ptr() not in loaded]
    if missing or unexpected:
        raise TrainError(f"{path}: weights do not fit the model: missing {missing[:5]}, unexpected {unexpected[:5]}")


def save_checkpoint(accelerator: Accelerator, run: Path, policy: CoTDiffusionPolicy, state: dict[str, Any]):
    """Write RUN/checkpoint atomically (RUN/checkpoint.tmp renamed)."""
    tmp, final, old = run / f"{CHECKPOINT_DIR}.tmp", run / CHECKPOINT_DIR, run / f"{CHECKPOINT_DIR}.old"
    if accelerator.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
        policy.save_pretrained(tmp)
        torch.save(state, tmp / STATE_NAME)
    accelerator.wait_for_everyone()
    torch.save(rng_state(), tmp / f"rng_state_{accelerator.process_index}.pt")
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        if final.exists():
            shutil.rmtree(old, ignore_errors=True)
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    accelerator.wait_for_everyone()


def load_training_state(path: Path) -> dict[str, Any]:
    return torch.load(path / STATE_NAME, weights_only=False)


# ---------------------------------------------------------------------------------- training
def parse_args(argv=None) -> argparse.Namespace:
    paragraphs = __doc__.split("\n\n")
    p = argparse.ArgumentParser(prog="python -m agents.train", description=paragraphs[0],
                                epilog="examples:\n" + paragraphs[1] + "\n\n" + paragraphs[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", default=None,
                   help=f"demonstration files or directories (default {DEFAULT_DATA}, where "
                        f"python -m cotd_maniskill.gen_demos writes)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"run directory (default: a new {RUNS_DIR}/<method>-<YYYYmmdd-HHMMSS>)")
    p.add_argument("--method", default=None, choices=METHODS.names(),
                   help=f"what to train (default {DEFAULT_METHOD}): " +
                        "; ".join(f"{name} = {METHODS.get(name).summary}" for name in METHODS))
    p.add_argument("--low-level", default="gcbc", choices=head_names(), help="low-level head (agents.heads)")
    p.add_argument("--low-level-from", type=Path, default=None, metavar="RUN",
                   help="take RUN's trained low-level head (its weights, normaliser and config part) "
                        "instead of training one: methods compared on one head differ only above it")
    p.add_argument("--stage", default="all",
                   choices=(*dict.fromkeys(s for name in METHODS for s in METHODS.get(name).stages), "all"),
                   help="the stage to train, or all of the method's in order (default all)")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS), help=f"config preset (default {DEFAULT_PRESET})")
    p.add_argument("--steps", type=int, default=None,
                   help="optimiser steps of each stage run (default: the preset's <part>.optim.total_steps)")
    p.add_argument("--batch-size", type=int, default=None, help="per-process batch (default: the preset's)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue RUN/checkpoint (start fresh if there is none)")
    p.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                   help="config overrides by dotted path, e.g. planner.guidance_scale=3.0 low_level.dp_layers=4 "
                        "(repeatable: every --set adds to the list)")
    p.add_argument("--save-every", type=int, default=500, help="checkpoint every N steps (and at each stage's end)")
    p.add_argument("--log-every", type=int, default=1, help="write metrics every N steps")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: 1 on CPU, torch's on GPU)")
    p.add_argument("--mixed-precision", default=None, choices=("no", "bf16", "fp16"),
                   help="autocast the forward passes (default: accelerate's setting, normally no); bf16 "
                        "pays on CPUs with AVX512-BF16/AMX too (the cpu-small planner step: 1.8x faster on "
                        "one), but is emulated and several times slower without them (a warning says so)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    args = p.parse_args(argv)
    for name in ("steps", "batch_size", "save_every", "log_every", "threads"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            p.error(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if args.workers < 0:
        p.error(f"--workers must be >= 0, got {args.workers}")
    if args.resume and args.out is None:
        p.error("--resume needs --out RUN, the run to continue")
    defaults = {"method": DEFAULT_METHOD, "preset": DEFAULT_PRESET, "data": [str(DEFAULT_DATA)]}
    chosen = [name for name, value in defaults.items() if getattr(args, name) is None]
    for name in chosen:
        setattr(args, name, defaults[name])
    args.defaults_chosen = chosen  # --out's default is named in main, once for all processes
    return args


def warn_if_bf16_is_emulated(accelerator: Accelerator):
    """bf16 autocast on a CPU without AVX512-BF16 or AMX runs emulated, several times slower than
    fp32 (measured: the cpu-small low-level step 6.8 s vs 0.92 s on an AVX2-only EPYC)."""
    if accelerator.device.type != "cpu" or accelerator.mixed_precision != "bf16":
        return
    if not (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()):
        print("warning: --mixed-precision bf16 on a CPU without AVX512-BF16 or AMX is emulated and several "
              "times slower than fp32 here; use --mixed-precision no", file=sys.stderr, flush=True)


def main(argv=None) -> dict[str, Any]:
    """Run the training; returns a summary {stage: {steps, loss, samples_per_s, seconds}, "run": path}.
    Raises TrainError (and DemoFileError for damaged data) with a message saying what is wrong."""
    args = parse_args(argv)
    accelerator = Accelerator(mixed_precision=args.mixed_precision,
                              kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    elif accelerator.device.type == "cpu":
        torch.set_num_threads(1)
    warn_if_bf16_is_emulated(accelerator)
    if args.out is None:  # the main process names the new run; the others take its name
        args.out = Path(broadcast_object_list([str(new_run_dir(args.method))])[0])
        args.defaults_chosen.append("out")
    if args.defaults_chosen and accelerator.is_main_process:
        print("agents.train: defaults: " + " ".join(
            f"--{name} {' '.join(map(str, value)) if isinstance(value, list) else value}"
            for name in args.defaults_chosen for value in [getattr(args, name)]), file=sys.stderr, flush=True)
    method = get_method(args.method)
    if args.stage != "all" and args.stage not in method.stages:
        raise TrainError(f"--method {args.method} has no stage {args.stage!r}; its stages: {list(method.stages)}")
    stages = list(method.stages) if args.stage == "all" else [args.stage]
    run: Path = args.out
    try:
        overrides = parse_overrides(args.set or [], get_method(args.method).config_class)
    except ValueError as err:
        raise TrainError(f"--set: {err}") from None
    try:
        dataset = KeyframeDataset(args.data, views=overrides.get("data.views"))
    except (DemoFileError, FileNotFoundError) as err:
        hint = " (make demonstrations with python -m cotd_maniskill.gen_demos)" if "data" in args.defaults_chosen \
            else ""
        raise TrainError(f"--data {' '.join(map(str, args.data))}: {err}{hint}") from None
    cfg = requested_config(args, overrides, dataset, stages)
    head_from = None
    if args.low_level_from is not None:
        head_from = trained_head(args.low_level_from, method, args.stage, cfg)
        cfg = cfg.with_overrides(low_level=head_from["policy"].cfg.low_level.to_dict())
        stages = [s for s in stages if s != "low-level"]

    # ---- resume: the checkpoint's stage progress, and its config checked against the request
    ckpt = run / CHECKPOINT_DIR
    if not ckpt.exists() and (run / f"{CHECKPOINT_DIR}.old").exists() and accelerator.is_main_process:
        (run / f"{CHECKPOINT_DIR}.old").rename(ckpt)  # a run killed while replacing its checkpoint
    accelerator.wait_for_everyone()
    state: dict[str, Any] | None = None
    if ckpt.exists() and not args.resume:
        raise TrainError(f"{run} already has a checkpoint ({ckpt}); pass --resume to continue it, "
                         f"or train into a new --out")
    done: dict[str, int] = {}  # stage -> steps of the stages completed
    if args.resume and ckpt.exists():
        recorded = run_method(run)
        if recorded != args.method:
            raise TrainError(f"{run} was trained with --method {recorded}; resume it with the same method")
        state = load_training_state(ckpt)
        done = dict(state["stages_done"])
        saved = method.config_class.load(ckpt / "config.json")
        # the stages not run now keep the optimiser they were trained with
        cfg = cfg.with_overrides(**{f"{STAGE_PART[s]}.optim": saved.get(f"{STAGE_PART[s]}.optim").to_dict()
                                    for s in method.stages if s not in stages})
        goes_on = state["stage"] in stages and state["step"] < cfg.get(f"{STAGE_PART[state['stage']]}.optim.total_steps")
        check_resume_config(saved, cfg, state["stage"] if goes_on else None, ckpt,
                            untrained_stages(state, method.stages), method.policy_class)
        if goes_on and state["seed"] != args.seed:
            raise TrainError(f"{ckpt} was trained with --seed {state['seed']}; resume it with the same seed")
        if goes_on and state["world_size"] != accelerator.num_processes:
            raise TrainError(f"{ckpt} was written by {state['world_size']} processes, this run has "
                             f"{accelerator.num_processes}: resume a stage with the same number of processes")
    elif args.resume and accelerator.is_main_process:
        print(f"agents.train: no checkpoint in {run}; starting a new run", file=sys.stderr)
    progress = dict(done)
    if state is not None:
        progress[state["stage"]] = state["step"]
    for stage in stages:  # a stage trained further after a stage built on it was trained: refused
        if progress.get(stage, 0) < cfg.get(f"{STAGE_PART[stage]}.optim.total_steps"):
            later = [s for s in method.stages if stage in method.policy_class.BUILT_ON[s] and progress.get(s, 0) > 0]
            if later:
                raise TrainError(f"{run}: cannot train {stage} further ({progress.get(stage, 0)} steps) after "
                                 f"{', '.join(later)} was trained on it; train into a new --out")

    cfg = with_run_tokenizer(accelerator, cfg, run, dataset, ckpt if state is not None else None)
    set_seed(args.seed)  # the initial weights: the same in every process and every run of this seed
    policy = method.policy_class(cfg)
    if state is not None:
        load_trained_weights(policy, ckpt / WEIGHTS_NAME, untrained_stages(state, method.stages))
        policy.load_scheduler_configs(ckpt)  # the run samples as its checkpoint does
    if head_from is not None and "low-level" not in done:  # (a resumed run has it in its checkpoint)
        policy.low_level.load_state_dict(head_from["policy"].low_level.state_dict())
        done["low-level"] = head_from["steps"]
    policy.to(accelerator.device)
    if accelerator.is_main_process:
        run.mkdir(parents=True, exist_ok=True)
        cfg.save(run / "config.json")
        write_data_manifest(run, args.data, dataset, args.method, head_from)
    log = MetricsLog(run, accelerator.is_main_process, progress if state is not None else None)
    summary: dict[str, Any] = {"run": str(run)}
    try:
        for stage in stages:
            resume = state if state is not None and state["stage"] == stage else None
            summary[stage] = train_stage(accelerator, args, cfg, policy, dataset, stage, done, resume, log, run)
            done[stage] = summary[stage]["steps"]
    finally:
        log.close()
    if accelerator.is_main_process:
        shutil.rmtree(run / POLICY_DIR, ignore_errors=True)
        accelerator.unwrap_model(policy).save_pretrained(run / POLICY_DIR)
        # which parts are trained: an evaluation does not score an untrained planner as the method
        (run / POLICY_DIR / TRAINED_STEPS).write_text(json.dumps(done, indent=1) + "\n")
    accelerator.wait_for_everyone()
    return summary


def trained_head(source: Path, method, stage: str, cfg: CoTDiffusionConfig) -> dict[str, Any]:
    """--low-level-from: {policy, steps, manifest} of the run `source`, whose trained low-level
    head this run takes (checked: this method has a head, the head was trained, on images like
    this run's)."""
    if "low-level" not in method.stages:
        raise TrainError(f"--low-level-from: the method's stages {list(method.stages)} have no low-level head")
    if stage == "low-level":
        raise TrainError("--low-level-from takes the head instead of training it: not with --stage low-level")
    steps = trained_steps(source / POLICY_DIR)
    if not (source / POLICY_DIR / "config.json").exists() or not steps or not steps.get("low-level"):
        raise TrainError(f"--low-level-from {source}: no trained low-level head there "
                         f"({source / POLICY_DIR / TRAINED_STEPS} lists {steps})")
    policy = get_method(run_method(source)).load(source / POLICY_DIR)
    theirs, ours = policy.cfg.data, cfg.data
    if (theirs.image_size, tuple(theirs.views)) != (ours.image_size, tuple(ours.views)):
        raise TrainError(f"--low-level-from {source}: its head reads {theirs.image_size} px {list(theirs.views)}, "
                         f"this run's data is {ours.image_size} px {list(ours.views)}")
    return {"policy": policy, "steps": int(steps["low-level"]), "run": source,
            "manifest": json.loads((source / DATA_MANIFEST).read_text())}


def write_data_manifest(run: Path, paths, dataset: KeyframeDataset, method: str,
                        head_from: dict[str, Any] | None = None):
    """RUN/data.json: the method and the training data (paths, episodes, samples, {task: {level:
    seeds}}), so that an evaluation can load the run through its method and refuse the seeds
    the model was trained on. A resumed run on other data adds to it: every seed ever trained on
    stays listed, and so are those of the run a head was taken from (`low_level_from`)."""
    path = run / DATA_MANIFEST
    seeds = dataset.seeds()
    old = json.loads(path.read_text()) if path.exists() else {}
    merged_from = [old] + ([head_from["manifest"]] if head_from is not None else [])
    for other in merged_from:
        for task, levels in other.get("seeds", {}).items():
            for level, got in levels.items():
                seeds.setdefault(task, {})[level] = sorted(set(seeds[task].get(level, [])) | set(got))
    manifest = {"method": method,
                "paths": sorted(set(old.get("paths", [])) | {str(Path(p).resolve()) for p in paths}),
                "episodes": dataset.num_episodes, "samples": len(dataset), "seeds": seeds}
    head_run = str(Path(head_from["run"]).resolve()) if head_from is not None else old.get("low_level_from")
    if head_run is not None:
        manifest["low_level_from"] = head_run
    path.write_text(json.dumps(manifest, indent=1) + "\n")


def train_stage(accelerator: Accelerator, args, cfg: CoTDiffusionConfig, policy: CoTDiffusionPolicy,
                dataset: KeyframeDataset, stage: str, done: dict[str, int], resume: dict[str, Any] | None,
                log: MetricsLog, run: Path) -> dict[str, Any]:
    optim = cfg.get(f"{STAGE_PART[stage]}.optim")
    total, batch_size = optim.total_steps, optim.batch_size
    step = resume["step"] if resume is not None else done.get(stage, 0)
    if step >= total:
        if accelerator.is_main_process:
            print(f"agents.train: {stage} already has {step} steps (>= --steps {total}); skipped", file=sys.stderr)
        return {"steps": step, "skipped": True}
    if (stage == "planner" and "align" in get_method(args.method).stages and not done.get("align") and step == 0
            and accelerator.is_main_process):
        warnings.warn("training the planner on an untrained alignment module: run --stage align first "
                      "(then --stage planner --resume), or --stage all", stacklevel=2)

    module = policy.set_stage(stage)
    if step == 0:
        policy.prepare_stage(stage, dataset)
    optimizer = make_optimizer(module, optim)
    scheduler = make_lr_scheduler(optimizer, optim)
    epoch, position = 0, 0
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
        epoch, position = resume["epoch"], resume["position"]
        set_rng_state(torch.load(run / CHECKPOINT_DIR / f"rng_state_{accelerator.process_index}.pt",
                                 weights_only=False))
    else:
        seed = stage_seed(args.seed, stage, accelerator.process_index)
        random.seed(seed)
        np.random.seed(seed % 2 ** 32)
        torch.manual_seed(seed)
    # the scheduler is stepped here once per optimiser step (not through accelerate, which would
    # step it once per process), so the LR schedule counts optimiser steps on any number of GPUs
    model, optimizer = accelerator.prepare(policy, optimizer)
    model.train()
    # the frozen alignment module is evaluated in eval mode by the planner stage (frozen_condition)

    n, world, rank = len(dataset), accelerator.num_processes, accelerator.process_index
    bar = tqdm(total=total, initial=step, desc=stage, disable=args.no_progress or not accelerator.is_main_process,
               dynamic_ncols=True)
    last: dict[str, Any] = {}
    samples, t_start = 0, time.perf_counter()

    def checkpoint(stage_done: bool):
        state = {"stage": stage, "step": step, "stage_done": stage_done, "epoch": epoch, "position": position,
                 "stages_done": {**{k: v for k, v in done.items() if k != stage}, **({stage: step} if stage_done else {})},
                 "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                 "seed": args.seed, "world_size": world, "batch_size": batch_size}
        save_checkpoint(accelerator, run, accelerator.unwrap_model(model), state)

    # data.task_mix: "equal" weights the tasks of a mixed demo set alike, "proportional" by their samples
    groups = dataset.sample_tasks()[1] if cfg.data.task_mix == "equal" else None
    sampler = ResumableBatches(n, batch_size, args.seed, stage, epoch, position, rank, world, groups)
    # the loader draws its workers' base seed from its own generator, not from the global RNG that
    # the model's noise uses, so that making it anew on resume changes nothing
    # each stage reads only the images it uses (the low-level head: two, no prompt)
    loader = DataLoader(dataset.with_fields(**policy.stage_fields(stage)), batch_sampler=sampler, collate_fn=collate, num_workers=args.workers,
                        generator=torch.Generator().manual_seed(stage_seed(args.seed, stage, rank)))
    batches = iter(loader)
    t_last = time.perf_counter()
    wait_total, step_total, timed_steps = 0.0, 0.0, 0
    while step < total:
        t_fetch = time.perf_counter()
        batch = next(batches)
        t0 = time.perf_counter()
        data_wait = t0 - t_fetch
        if stage == "planner":  # where the planner's loss-weight schedule is (`change_weight_now`)
            policy.planner.training_progress = step / max(total - 1, 1)
        loss, info = model(batch, stage)
        mean_loss = accelerator.reduce(loss.detach(), "mean").item()
        if not math.isfinite(mean_loss):
            raise TrainError(f"stage {stage}, step {step + 1}: the loss is {mean_loss} (not finite); "
                             f"lower the learning rate ({STAGE_PART[stage]}.optim.lr = {optim.lr}) or check "
                             f"the data; the last checkpoint is in {run / CHECKPOINT_DIR}")
        accelerator.backward(loss)
        grad_norm = None
        if optim.max_grad_norm is not None:
            grad_norm = accelerator.clip_grad_norm_([p for p in module.parameters() if p.requires_grad],
                                                    optim.max_grad_norm)
        lr = scheduler.get_last_lr()[0]  # the rate of this step
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        if stage == "planner":
            accelerator.unwrap_model(model).update_ema()
        step += 1
        epoch, position = advance(epoch, position, sampler.epoch_length, batch_size * world)
        this_batch = len(batch["index"]) * world
        samples += this_batch
        now = time.perf_counter()
        step_s = now - t_fetch  # the wait for this batch + its compute (logging and checkpoints not included)
        wait_total, step_total, timed_steps = wait_total + data_wait, step_total + step_s, timed_steps + 1
        last = {"stage": stage, "step": step, "epoch": epoch, "loss": mean_loss,
                **{k: v for k, v in info.items() if k != "loss" and isinstance(v, (int, float))},
                "lr": lr, "grad_norm": None if grad_norm is None else float(grad_norm),
                # samples_per_s counts the wait for data too; compute_s is the model's share
                "samples_per_s": this_batch / (now - t_last), "compute_s": now - t0,
                "data_wait_s": data_wait, "step_s": step_s, "batch": this_batch, "time": time.time()}
        t_last = now
        if step % args.log_every == 0 or step == total:
            log.log(last)
        bar.update(1)
        bar.set_postfix(loss=f"{mean_loss:.4f}")
        if step % args.save_every == 0 and step < total:
            checkpoint(stage_done=False)
    del batches  # stops the loader's workers
    bar.close()
    checkpoint(stage_done=True)
    elapsed = time.perf_counter() - t_start
    wait_fraction = wait_total / step_total if step_total > 0 else None
    if accelerator.is_main_process and timed_steps:
        print(f"agents.train: {stage}: data wait {100 * wait_fraction:.1f}% of step time "
              f"({wait_total / timed_steps:.4f} s of {step_total / timed_steps:.4f} s per step over "
              f"{timed_steps} steps, {args.workers} DataLoader workers)", file=sys.stderr)
    return {"steps": step, "loss": last.get("loss"), "samples_per_s": samples / elapsed if elapsed else None,
            "seconds": elapsed, "data_wait_fraction": wait_fraction,
            "step_s": step_total / timed_steps if timed_steps else None}


def cli(argv=None) -> int:
    try:
        summary = main(argv)
    except (TrainError, DemoFileError) as err:
        print(f"agents.train: error: {err}", file=sys.stderr)
        return 2
    for stage in ALL_STAGES:
        if stage in summary and not summary[stage].get("skipped"):
            s = summary[stage]
            print(f"{stage}: {s['steps']} steps, last loss {s['loss']:.4f}, {s['samples_per_s']:.1f} samples/s")
    print(f"policy: {Path(summary['run']) / POLICY_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
