"""Anchor-free box detection, CenterNet-style (Zhou et al. 2019, "Objects as Points"), in plain torch.

Used by the ``yolopv2`` scheme's detection head. On an output grid of ``h x w`` cells (the neck's
stride), every box is a peak at the cell holding its centre:

* ``heatmap`` ``(B, K, h, w)``: per class, a Gaussian around each centre cell (sigma = box size / 6 in
  each axis, as TTFNet does; the centre cell is exactly 1), trained with the penalty-reduced focal loss
  (alpha 2, beta 4) normalised by the number of boxes;
* ``size`` ``(B, 2, h, w)``: ``log`` of the box width and height in cells, L1 at centre cells (logs keep
  small and large boxes on one scale, so no CenterNet-style 0.1 weight is needed);
* ``offset`` ``(B, 2, h, w)``: the centre's sub-cell position in [0, 1), L1 at centre cells.

Boxes come as the labelled batch gives them: ``(B, M, 5)`` rows ``class, cx, cy, w, h`` with coordinates
in [0, 1] of the image and ``class = -1`` for padding. :func:`decode` turns head outputs back into such
rows (plus a score). Two boxes whose centres fall in one cell share its regression target (the last
wins); the heatmap keeps both peaks' maximum.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

#: Heatmap bias at init: sigmoid(-2.19) = 0.1, so the focal loss starts small (CenterNet / RetinaNet).
HEATMAP_PRIOR_BIAS = -2.19


@dataclass
class CenterTargets:
    """Dense training targets of one batch on an ``h x w`` grid (see the module docstring)."""

    heatmap: torch.Tensor  # (B, K, h, w) float in [0, 1]
    size: torch.Tensor  # (B, 2, h, w) log width, log height in cells
    offset: torch.Tensor  # (B, 2, h, w) sub-cell centre in [0, 1)
    mask: torch.Tensor  # (B, h, w) bool: cells that hold a box centre


def check_boxes(boxes: torch.Tensor, num_classes: int) -> None:
    """Raise ``ValueError`` naming the problem when ``boxes`` is not ``(B, M, 5)`` with valid classes."""
    if boxes.dim() != 3 or boxes.shape[2] != 5:
        raise ValueError(
            f"batch['boxes'] must be (B, M, 5) rows class, cx, cy, w, h; got {tuple(boxes.shape)}"
        )
    classes = boxes[..., 0]
    valid = classes >= 0
    if valid.any() and int(classes[valid].max()) >= num_classes:
        raise ValueError(
            f"batch['boxes'] has class {int(classes[valid].max())} but the detection head has num_classes="
            f"{num_classes}: set the yolopv2 option 'num_classes' to at least {int(classes[valid].max()) + 1}"
        )


def encode(boxes: torch.Tensor, num_classes: int, height: int, width: int) -> CenterTargets:
    """CenterNet targets on a ``height x width`` grid for ``boxes (B, M, 5)`` (padding rows ignored)."""
    check_boxes(boxes, num_classes)
    boxes = boxes.float()
    b, m = boxes.shape[:2]
    device = boxes.device
    real = boxes[..., 0] >= 0  # (B, M)
    gx, gy = boxes[..., 1] * width, boxes[..., 2] * height
    ix = gx.long().clamp(0, width - 1)
    iy = gy.long().clamp(0, height - 1)
    w_cells = (boxes[..., 3] * width).clamp(min=1e-3)
    h_cells = (boxes[..., 4] * height).clamp(min=1e-3)
    # A floor on sigma keeps a box smaller than a cell from making a one-pixel, unlearnable peak.
    sx, sy = (w_cells / 6).clamp(min=0.3), (h_cells / 6).clamp(min=0.3)
    xs = torch.arange(width, device=device, dtype=torch.float32).view(1, 1, 1, -1)
    ys = torch.arange(height, device=device, dtype=torch.float32).view(1, 1, -1, 1)
    gauss = torch.exp(
        -((xs - ix[..., None, None]) ** 2) / (2 * sx[..., None, None] ** 2)
        - ((ys - iy[..., None, None]) ** 2) / (2 * sy[..., None, None] ** 2)
    )  # (B, M, h, w); exactly 1 at the centre cell
    onehot = F.one_hot(boxes[..., 0].long().clamp(min=0), num_classes).float() * real[..., None]  # (B, M, K)
    heatmap = (
        (gauss[:, :, None] * onehot[..., None, None]).amax(dim=1)
        if m
        else torch.zeros(b, num_classes, height, width, device=device)
    )
    size = torch.zeros(b, 2, height, width, device=device)
    offset = torch.zeros(b, 2, height, width, device=device)
    mask = torch.zeros(b, height, width, dtype=torch.bool, device=device)
    item, row = real.nonzero(as_tuple=True)
    cy, cx = iy[item, row], ix[item, row]
    size[item, :, cy, cx] = torch.stack([w_cells[item, row], h_cells[item, row]], dim=1).log()
    offset[item, :, cy, cx] = torch.stack([gx[item, row] - cx, gy[item, row] - cy], dim=1)
    mask[item, cy, cx] = True
    return CenterTargets(heatmap, size, offset, mask)


def focal_loss(
    logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0
) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, summed and divided by the number of peaks (at least 1)."""
    logits, target = logits.float(), target.float()
    prob = torch.sigmoid(logits)
    positive = target >= 1.0 - 1e-6
    # logsigmoid is the stable log(p) and log(1 - p) = logsigmoid(-x).
    pos = -((1 - prob) ** alpha) * F.logsigmoid(logits)
    neg = -((1 - target) ** beta) * prob**alpha * F.logsigmoid(-logits)
    total = torch.where(positive, pos, neg).sum()
    return total / positive.sum().clamp(min=1)


def regression_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean L1 over the centre cells (``mask``) of ``(B, 2, h, w)`` maps; 0 when there are no boxes."""
    cells = mask.unsqueeze(1).expand_as(pred)
    if not cells.any():
        return pred.sum() * 0.0  # keeps the graph (and DDP-style unused-parameter checks) intact
    return F.l1_loss(pred.float()[cells], target[cells], reduction="sum") / mask.sum()


def decode(
    heatmap_logits: torch.Tensor,
    size: torch.Tensor,
    offset: torch.Tensor,
    threshold: float = 0.3,
    max_boxes: int = 50,
) -> list[torch.Tensor]:
    """Head outputs -> per image a ``(n, 6)`` tensor of ``class, score, cx, cy, w, h`` (coords in [0, 1]).

    A detection is a cell whose score is the maximum of its 3x3 neighbourhood (CenterNet's max-pool
    "NMS") and at least ``threshold``; at most ``max_boxes`` per image, best first.
    """
    b, _, h, w = heatmap_logits.shape
    heat = torch.sigmoid(heatmap_logits.float())
    peaks = heat * (heat == F.max_pool2d(heat, 3, stride=1, padding=1))
    scores, index = peaks.flatten(1).topk(min(max_boxes, peaks[0].numel()), dim=1)
    results = []
    for item in range(b):
        keep = scores[item] >= threshold
        idx = index[item][keep]
        cls, cell = idx // (h * w), idx % (h * w)
        iy, ix = cell // w, cell % w
        off = offset[item].flatten(1)[:, cell].float()
        wh = size[item].flatten(1)[:, cell].float().exp()
        cx = (ix.float() + off[0]) / w
        cy = (iy.float() + off[1]) / h
        rows = torch.stack([cls.float(), scores[item][keep], cx, cy, wh[0] / w, wh[1] / h], dim=1)
        results.append(rows)
    return results


def mirror_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """Boxes of the horizontally flipped image: ``cx -> 1 - cx`` on real rows, padding rows untouched."""
    out = boxes.clone()
    real = out[..., 0] >= 0
    out[..., 1] = torch.where(real, 1.0 - out[..., 1], out[..., 1])
    return out


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU matrix ``(n, m)`` of centre-format boxes ``(n, 4)`` and ``(m, 4)`` (cx, cy, w, h)."""

    def corners(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[:, :2] - x[:, 2:] / 2, x[:, :2] + x[:, 2:] / 2], dim=1)

    ca, cb = corners(a), corners(b)
    low = torch.maximum(ca[:, None, :2], cb[None, :, :2])
    high = torch.minimum(ca[:, None, 2:], cb[None, :, 2:])
    inter = (high - low).clamp(min=0).prod(dim=2)
    area_a, area_b = a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-9)
