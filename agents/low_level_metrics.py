"""Per-primitive errors of a low-level head against demonstrated primitives (held-out samples):
how far its pick / push-start and place / push-end land from the demonstrated ones, and how far
its object turn (yaw1 - yaw0) is from the demonstrated turn modulo the picked object's yaw
symmetry (a star turned by 72 degrees is the same star; the object is the one the segmentation
shows at the demonstrated pick in the top view; pick-and-place primitives only, a push has no
turn).

    errors = primitive_errors(policy.low_level, dataset)      # a KeyframeDataset
    summary = summarize(errors)  # medians, shares within 1 / 2 cm, ...

Used by `agents.train --val-data` (logged as `val_*` metrics) and `python -m agents.bench
low-level` (a printed table).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import DataLoader

from cotd_maniskill.assets.shapes import ALL_SHAPES
from cotd_maniskill.dataset import END_EFFECTORS, collate
from cotd_maniskill.top_view import table_to_pixel

SPATULA = END_EFFECTORS["spatula"]  # the end effector of pushes


@torch.no_grad()
def primitive_errors(low_level, dataset, batch_size: int = 32, seed: int = 0, max_samples: int | None = None
                     ) -> dict[str, np.ndarray]:
    """{pick_cm, place_cm, turn_deg, is_push}: one entry per sample (turn_deg is NaN for pushes)."""
    was_training = low_level.training
    low_level.eval()
    data = dataset.with_fields(frames=("x_prev", "x_cur"), segmentation=True, prompt=False)
    top = getattr(low_level.cfg, "top_view_index", 1)
    indices = range(len(data)) if max_samples is None else range(min(max_samples, len(data)))
    loader = DataLoader(torch.utils.data.Subset(data, list(indices)), batch_size=batch_size, collate_fn=collate)
    device = next(low_level.parameters()).device
    generator = torch.Generator(device=device).manual_seed(seed)
    out = {"pick_cm": [], "place_cm": [], "turn_deg": [], "is_push": []}
    try:
        for batch in loader:
            action = batch["action"].to(device).float()
            pred = low_level.act(batch["x_prev"].to(device), batch["x_cur"].to(device),
                                 batch["end_effector"].to(device), generator=generator).float()
            out["pick_cm"].append(100 * (pred[:, 0:2] - action[:, 0:2]).norm(dim=1))
            out["place_cm"].append(100 * (pred[:, 3:5] - action[:, 3:5]).norm(dim=1))
            turn = turn_error_deg(pred, action, picked_symmetry(batch, action, top).to(device))
            push = batch["end_effector"].to(device) == SPATULA
            out["turn_deg"].append(torch.where(push, torch.nan, turn))
            out["is_push"].append(push)
    finally:
        low_level.train(was_training)
    return {k: torch.cat(v).cpu().numpy() for k, v in out.items()}


def turn_error_deg(pred: torch.Tensor, action: torch.Tensor, symmetry: torch.Tensor) -> torch.Tensor:
    """(B,) |(yaw1 - yaw0) of pred - that of action| in degrees, modulo the n-fold `symmetry` (B,)
    (0: no turn error at all)."""
    period = 2 * math.pi / symmetry.clamp_min(1)
    turn = torch.remainder((pred[:, 5] - pred[:, 2]) - (action[:, 5] - action[:, 2]), period)
    turn = torch.where(symmetry > 0, torch.minimum(turn, period - turn), torch.zeros_like(turn))
    return turn * 180 / math.pi


def picked_symmetry(batch: dict, action: torch.Tensor, top: int) -> torch.Tensor:
    """(B,) the n-fold yaw symmetry of the object under each demonstrated pick in the top view's
    segmentation (0: any turn is the same, as a bowl; 1 where no known object is there)."""
    seg = batch["seg_prev"][:, top]  # (B, H, W)
    rc = table_to_pixel(action[:, 0:2].double().cpu(), seg.shape[-2], seg.shape[-1]).round().long()
    rc[:, 0].clamp_(0, seg.shape[-2] - 1)
    rc[:, 1].clamp_(0, seg.shape[-1] - 1)
    out = []
    for i, objects in enumerate(batch["objects"]):
        shape = objects.get(int(seg[i, rc[i, 0], rc[i, 1]]), {}).get("shape")
        out.append(ALL_SHAPES[shape].yaw_symmetry if shape in ALL_SHAPES else 1)
    return torch.tensor(out, dtype=torch.float64).to(action.dtype)


def summarize(errors: dict[str, np.ndarray]) -> dict[str, float]:
    """Medians (cm, degrees), shares of samples within 1 and 2 cm (pick and place each, and
    both together), and the sample counts."""
    pick, place, turn = errors["pick_cm"], errors["place_cm"], errors["turn_deg"]
    both = np.maximum(pick, place)
    turns = turn[~np.isnan(turn)]
    return {
        "samples": int(len(pick)), "pushes": int(errors["is_push"].sum()),
        "pick_median_cm": float(np.median(pick)), "place_median_cm": float(np.median(place)),
        "pick_within_1cm": float(np.mean(pick <= 1)), "place_within_1cm": float(np.mean(place <= 1)),
        "pick_within_2cm": float(np.mean(pick <= 2)), "place_within_2cm": float(np.mean(place <= 2)),
        "both_within_2cm": float(np.mean(both <= 2)),
        "turn_median_deg": float(np.median(turns)) if len(turns) else float("nan"),
    }
