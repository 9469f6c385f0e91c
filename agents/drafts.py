"""A drawn draft of the next subgoal, read off the grounding maps (`agents.grounding`): the top
view of the current image with the object under the source map's most likely pixel moved to
where the destination map points. Its pixels are pasted there, shifted, and the place it left
is filled with the median colour around it. The other views are copied unchanged.

The planner can read the draft as input channels (`planner.grounded_draft`): the change the
draft makes is then given to the UNet in the appearance of the object itself, however unseen
its texture, where without it the planner draws the object from what it learned. The closed
loop can also take the draft itself as the subgoal (`inference.subgoal_from="draft"`), the
ablation that says what the diffusion adds (measured:
docs/results.md#a-drawn-draft-of-the-subgoal-from-the-grounding-maps; on rearrange the draft
alone is ahead of the planner at L1 / L2, on pick-in-order behind it).

A draft moves one object by a shift. It does not turn it, and it does not draw what the object
uncovers. The source object comes from the observation's segmentation, which the closed loop
has, like VIMA's object tokens.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

#: Pixels around the destination map's peak whose mass gives the landing point (the map is
#: spread over the object's footprint where it lands; its peak is one pixel of it).
LANDING_RADIUS_PX = 4
#: Width of the ring around the object whose median colour fills the place it leaves.
FILL_RING_PX = 2
#: Input channels the draft adds to the planner (`draft_channels`).
DRAFT_CHANNELS = 3


def _landing_point(destination: torch.Tensor) -> torch.Tensor:
    """The mass-weighted centre (row, col) of the destination map (H, W) within
    `LANDING_RADIUS_PX` of its peak."""
    h, w = destination.shape
    peak = int(destination.flatten().argmax())
    rows = torch.arange(h, device=destination.device, dtype=torch.float32)[:, None].expand(h, w)
    cols = torch.arange(w, device=destination.device, dtype=torch.float32)[None, :].expand(h, w)
    near = ((rows - peak // w).abs() <= LANDING_RADIUS_PX) & ((cols - peak % w).abs() <= LANDING_RADIUS_PX)
    weight = torch.where(near, destination.float().clamp_min(0), torch.zeros_like(rows))
    total = weight.sum()
    if total <= 0:
        return torch.tensor([peak // w, peak % w], dtype=torch.float32, device=destination.device)
    return torch.stack([(weight * rows).sum() / total, (weight * cols).sum() / total])


def draft_top_view(top: torch.Tensor, seg: torch.Tensor, maps: torch.Tensor,
                   object_ids: Sequence[int] | None) -> torch.Tensor | None:
    """One sample's drafted top view: `top` uint8 (3, H, W), `seg` (H, W) segmentation ids,
    `maps` (2, H, W) = (source, destination) as `agents.grounding.planner_maps` gives them,
    `object_ids` the ids that are objects (None: every id but 0). None when the source map's
    peak lies on no object (nothing to move)."""
    _, h, w = top.shape
    source_id = int(seg.flatten()[maps[0].flatten().argmax()])
    is_object = source_id != 0 if object_ids is None else source_id in {int(i) for i in object_ids}
    if not is_object:
        return None
    mask = seg == source_id
    rows, cols = mask.nonzero(as_tuple=True)
    centre = torch.stack([rows.float().mean(), cols.float().mean()])
    shift = (_landing_point(maps[1]) - centre).round().long()
    ring = F.max_pool2d(mask[None, None].float(), 2 * FILL_RING_PX + 1, stride=1, padding=FILL_RING_PX)[0, 0] > 0
    ring &= ~mask
    draft = top.clone()
    if ring.any():
        draft[:, mask] = top[:, ring].median(dim=1).values[:, None]
    to_rows, to_cols = rows + shift[0], cols + shift[1]
    inside = (to_rows >= 0) & (to_rows < h) & (to_cols >= 0) & (to_cols < w)
    draft[:, to_rows[inside], to_cols[inside]] = top[:, rows[inside], cols[inside]]
    return draft


def draft_subgoal(rgb: torch.Tensor, seg: torch.Tensor, maps: torch.Tensor,
                  object_ids: Sequence[Sequence[int]] | None, top_view_index: int) -> torch.Tensor:
    """The drafted subgoal images uint8 (B, V, 3, H, W) of a batch: `rgb` (B, V, 3, H, W) uint8,
    `seg` (B, V, H, W), `maps` (B, 2, H, W), `object_ids` per sample (or None). The top view
    (`top_view_index`) is drafted (`draft_top_view`); a sample without a draft, and every
    other view, is a copy of `rgb`."""
    if rgb.dtype != torch.uint8 or rgb.ndim != 5:
        raise ValueError(f"rgb must be uint8 (B, V, 3, H, W), got {rgb.dtype} {tuple(rgb.shape)}")
    if maps.shape != (rgb.shape[0], 2, *rgb.shape[-2:]):
        raise ValueError(f"maps must be {(rgb.shape[0], 2, *rgb.shape[-2:])}, got {tuple(maps.shape)}")
    out = rgb.clone()
    for b in range(rgb.shape[0]):
        ids = None if object_ids is None else object_ids[b]
        top = draft_top_view(rgb[b, top_view_index], seg[b, top_view_index], maps[b], ids)
        if top is not None:
            out[b, top_view_index] = top
    return out


def draft_channels(rgb: torch.Tensor, draft: torch.Tensor, top_view_index: int) -> torch.Tensor:
    """The planner's draft input (B, 3, H, W): the drafted change of the top view,
    (draft - rgb) / 2 in the model's range (as the residual target, `agents.planner`)."""
    change = draft[:, top_view_index].float() - rgb[:, top_view_index].float()
    return change / 255.0


__all__ = ["DRAFT_CHANNELS", "draft_channels", "draft_subgoal", "draft_top_view"]
