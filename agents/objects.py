"""Objects of an image from its segmentation: the simulator is the detector (where VIMA and
the reference run a fine-tuned Mask R-CNN). Each segmentation id present gives a bounding box
and a square crop of the rgb around it, resized to a fixed size.

Id 0 is background. The world's own rendered segmentation also has ids for the table, the
ground and the workspace mat: pass `object_ids` (e.g. the keys of a sample's `objects`, or a
prompt asset's `segmentation_ids`) to keep only the objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import torch
import torch.nn.functional as F


@dataclass
class Objects:
    """The objects of one or more images, in order: view by view, ascending id in a view.

    crops (N, 3, S, S) float in [0, 1]; boxes (N, 4) float (centre x, centre y, width, height)
    as fractions of the image width / height; views (N,) int64 view index; ids (N,) int64."""

    crops: torch.Tensor
    boxes: torch.Tensor
    views: torch.Tensor
    ids: torch.Tensor

    def __len__(self) -> int:
        return self.ids.shape[0]

    @staticmethod
    def cat(parts: list["Objects"]) -> "Objects":
        return Objects(*(torch.cat([getattr(p, k) for p in parts]) for k in ("crops", "boxes", "views", "ids")))


#: The box of an `object` prompt image (one object alone): the reference's "dummy bounding box".
DUMMY_BOX = (0.5, 0.5, 1.0, 1.0)


def find_objects(rgb: torch.Tensor, seg: torch.Tensor, crop_size: int, object_ids: Iterable[int] | None = None,
                 dummy_box: bool = False) -> Objects:
    """The objects of one multi-view image: rgb (V, 3, H, W) uint8, seg (V, H, W) int.

    Every nonzero id present (or only those in `object_ids`) gives one object per view it is
    seen in; `dummy_box` replaces the boxes by `DUMMY_BOX`."""
    v_count, _, h, w = rgb.shape
    keep = None if object_ids is None else torch.as_tensor(sorted(int(i) for i in object_ids), dtype=torch.long)
    image = rgb.float() / 255.0
    parts = []
    for v in range(v_count):
        ids = torch.unique(seg[v])
        ids = ids[ids != 0]
        if keep is not None:
            ids = ids[torch.isin(ids, keep.to(ids.device))]
        masks = seg[v][None] == ids[:, None, None]  # (n, H, W)
        rows, cols = masks.any(2), masks.any(1)  # (n, H), (n, W)
        y0 = rows.int().argmax(1)
        y1 = h - 1 - rows.flip(1).int().argmax(1)
        x0 = cols.int().argmax(1)
        x1 = w - 1 - cols.flip(1).int().argmax(1)
        bw, bh = (x1 - x0 + 1).float(), (y1 - y0 + 1).float()
        cx, cy = (x0 + x1 + 1).float() / 2, (y0 + y1 + 1).float() / 2
        crops = _square_crops(image[v], cx, cy, torch.maximum(bw, bh), crop_size)
        boxes = torch.stack([cx / w, cy / h, bw / w, bh / h], dim=1)
        parts.append(Objects(crops, boxes, torch.full_like(ids, v), ids))
    objs = Objects.cat(parts)
    if dummy_box:
        objs.boxes = torch.tensor(DUMMY_BOX, dtype=objs.boxes.dtype, device=objs.boxes.device).expand_as(objs.boxes)
    return objs


def _square_crops(image: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor, side: torch.Tensor, size: int):
    """Bilinear crops (n, 3, size, size) of the squares centred at (cx, cy) (pixels, continuous
    coordinates: pixel i covers [i, i+1)) with sides `side`; outside the image is black."""
    _, h, w = image.shape
    steps = (torch.arange(size, dtype=image.dtype, device=image.device) + 0.5) / size - 0.5  # (S,)
    xs = cx[:, None] + side[:, None] * steps  # (n, S) pixel coordinates
    ys = cy[:, None] + side[:, None] * steps
    gx = (xs / w * 2 - 1)[:, None, :].expand(-1, size, -1)  # normalised, align_corners=False
    gy = (ys / h * 2 - 1)[:, :, None].expand(-1, -1, size)
    grid = torch.stack([gx, gy], dim=-1)  # (n, S, S, 2)
    src = image[None].expand(len(cx), -1, -1, -1)
    return F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
