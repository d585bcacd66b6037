"""Online mapping on the BEV: a dense per-class segmentation head, its loss, decoding and UniAD's map IoU.

    bev (B, C, H, W) --> MapHead --> logits (B, 4, Ho, Wo) over targets.MAP_CLASSES
                         (drivable, divider, crossing, contour) on the dense downstream grid
                     --> decode_map: sigmoid > 0.5 --> bool (B, 4, Ho, Wo)
                     --> MapIoU: drivable, divider, crossing, contour and "lanes" IoU over the validation set

UniAD maps with Panoptic SegFormer (300 queries, thing masks for divider / crossing / contour lines and a stuff
mask for drivable, cfg2:246-333). Here one dense sigmoid map per class replaces the queries, as BEVFusion and
ST-P3 segment their maps: a CPU-sized model, and UniAD's map metric is a dense per-class IoU of the union of
the masks anyway (panseg_head.py:1024-1038), so instances are not needed to score it.

Grid convention of targets.py / bev.py: row = y, column = x, both over pc_range. Masks are the MAP_CLASSES
channels of targets.map_masks (its "lanes" layer is recomputed here as the union of the three line classes).
"""
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from targets import MAP_CLASSES, MAP_LAYERS

MAP_BIAS = -2.19          # sigmoid(-2.19) ~ 0.1 initial foreground probability (CenterPoint / focal-loss prior)
FOCAL_WEIGHT = 2.0        # UniAD's map head: FocalLoss, loss_weight 2.0, gamma 2.0 (cfg2:305-310)
FOCAL_GAMMA = 2.0
DICE_WEIGHT = 2.0         # UniAD's mask loss: DiceLoss, loss_weight 2.0 (cfg2:313)
DICE_EPS = 1e-6           # UniAD's DiceLoss default eps (losses/dice_loss.py:27)
MAP_THRESH = 0.5          # UniAD's drivable rule, mask prob > 0.5 (panseg_head.py:1220)
IOU_KEYS = MAP_LAYERS     # (drivable, divider, crossing, contour, lanes): the columns of map_iou_per_sample


def _conv_bn_relu(c_in, c_out):
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(True))


class MapHead(nn.Module):
    """Dense per-class map segmentation (BEVFusion / ST-P3 style) in place of UniAD's Panoptic SegFormer queries:
    conv3x3 at the BEV resolution -> bilinear resize to out_hw (any ratio, per axis) -> conv3x3 ->
    conv1x1 to n_classes logits. forward(bev (B, dim, H, W)) -> (B, n_classes, Ho, Wo)."""

    def __init__(self, dim, out_hw, n_classes=len(MAP_CLASSES), hidden=32):
        super().__init__()
        if len(out_hw) != 2 or min(out_hw) < 1:
            raise ValueError(f"MapHead: expected out_hw (Ho, Wo) >= 1, got {out_hw}")
        self.dim, self.out_hw, self.n_classes = dim, tuple(int(s) for s in out_hw), n_classes
        self.pre = _conv_bn_relu(dim, hidden)
        self.post = _conv_bn_relu(hidden, hidden)
        self.out = nn.Conv2d(hidden, n_classes, 1)
        nn.init.constant_(self.out.bias, MAP_BIAS)

    def forward(self, bev):
        if bev.dim() != 4 or bev.shape[1] != self.dim:
            raise ValueError(f"MapHead: expected bev (B, {self.dim}, H, W), got {tuple(bev.shape)}")
        h = self.pre(bev)                                                          # (B, hidden, H, W)
        h = F.interpolate(h, size=self.out_hw, mode="bilinear", align_corners=False)  # (B, hidden, Ho, Wo)
        return self.out(self.post(h))                                              # (B, n_classes, Ho, Wo)


def _check_masks(x, name, n_classes=len(MAP_CLASSES)):
    if x.dim() != 4 or x.shape[1] != n_classes:
        raise ValueError(f"{name}: expected (B, {n_classes}, H, W) over {MAP_CLASSES}, got {tuple(x.shape)}")


def map_loss(logits, masks):
    """logits (B, 4, H, W), masks (B, 4, H, W) bool -> dict(loss, focal, dice). Panoptic SegFormer's terms
    (UniAD cfg2:305-313): focal 2.0 and Dice 2.0, on dense per-class masks instead of matched queries.

    focal = sum over classes c of the mean over b and pixels of (1 - p_t)^2 BCE(logit, t),
            p_t = p where t else 1 - p, p = sigmoid(logit)
            (BEVFusion's dense map loss, heads/segm/vanilla.py: gamma 2, no alpha, per-class mean, summed.
            UniAD's focal scores its queries' classes, with alpha 0.25 and over the matched positives; per
            pixel, an alpha of 0.25 would weight the rare line pixels 1/3 as much as the background)
    dice  = mean over the (b, c) with a non-empty mask of 1 - 2 sum(p t) / (sum(p^2) + eps + sum(t^2) + eps)
            (UniAD's DiceLoss, losses/dice_loss.py:9-22, averaged over the GT masks, avg_factor = their count,
            panseg_head.py:900-917; 0 when no mask is non-empty)
    loss  = FOCAL_WEIGHT focal + DICE_WEIGHT dice = 2 focal + 2 dice
    """
    _check_masks(logits, "map_loss logits")
    if masks.shape != logits.shape:
        raise ValueError(f"map_loss: expected masks of the logits' shape {tuple(logits.shape)}, got "
                         f"{tuple(masks.shape)}")
    if not torch.isfinite(logits).all():
        raise ValueError("map_loss: logits contain NaN or inf")
    t = masks.to(logits.dtype)
    p = logits.sigmoid()
    p_t = p * t + (1 - p) * (1 - t)
    bce = F.binary_cross_entropy_with_logits(logits, t, reduction="none")
    focal = ((1 - p_t) ** FOCAL_GAMMA * bce).mean((0, 2, 3)).sum()
    p, t = p.flatten(2), t.flatten(2)                                              # (B, 4, H W)
    # UniAD's DiceLoss (losses/dice_loss.py:9-22): V-Net form, squared sums in the denominator
    d = 2 * (p * t).sum(-1) / ((p * p).sum(-1) + DICE_EPS + (t * t).sum(-1) + DICE_EPS)   # (B, 4)
    present = masks.flatten(2).any(-1)                                             # (B, 4): the GT masks
    dice = (1 - d)[present].sum() / present.sum().clamp(min=1)
    return {"loss": FOCAL_WEIGHT * focal + DICE_WEIGHT * dice, "focal": focal, "dice": dice}


@torch.no_grad()
def decode_map(logits, thresh=MAP_THRESH):
    """logits (B, 4, H, W) -> bool (B, 4, H, W): sigmoid > thresh. UniAD's rule for drivable (mask > 0.5);
    the line classes use it too here, where UniAD keeps thing masks by score (mean prob)^2 >= 0.1 and drops
    masks already 40 % covered (panseg_head.py:1212-1287)."""
    _check_masks(logits, "decode_map logits")
    if not 0.0 < thresh < 1.0:
        raise ValueError(f"decode_map: expected 0 < thresh < 1, got {thresh}")
    return logits.sigmoid() > thresh


def _as_bool(x, name):
    x = x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)
    if x.dtype != bool:
        raise ValueError(f"{name}: expected a bool array, got dtype {x.dtype}")
    return x


def map_iou_per_sample(pred, gt):
    """pred, gt bool (B, 4, H, W) over MAP_CLASSES -> (inter, union), each int64 (B, 5) with columns IOU_KEYS
    (drivable, divider, crossing, contour, lanes). Additive: a set's IoU is inter.sum(0) / union.sum(0)."""
    pred, gt = _as_bool(pred, "map IoU pred"), _as_bool(gt, "map IoU gt")
    if pred.ndim != 4 or pred.shape[1] != len(MAP_CLASSES) or pred.shape != gt.shape:
        raise ValueError(f"map IoU: expected pred and gt of one shape (B, {len(MAP_CLASSES)}, H, W) over "
                         f"{MAP_CLASSES}, got {pred.shape} and {gt.shape}")
    # "lanes": the union of the three predicted line channels against the union of the GT line masks
    # (panseg_head.py:1029-1030)
    pred = np.concatenate([pred, pred[:, 1:].any(1, keepdims=True)], 1)           # (B, 5, H, W)
    gt = np.concatenate([gt, gt[:, 1:].any(1, keepdims=True)], 1)
    inter = (pred & gt).sum((2, 3)).astype(np.int64)
    union = (pred | gt).sum((2, 3)).astype(np.int64)
    return inter, union


def iou_from_counts(inter, union):
    """Summed map_iou_per_sample counts (5,) -> {lanes, drivable, divider, crossing, contour}: Sigma inter /
    Sigma union, None for a class with Sigma union = 0 (absent from GT and prediction alike)."""
    out = {k: (float(inter[i] / union[i]) if union[i] > 0 else None) for i, k in enumerate(IOU_KEYS)}
    return {k: out[k] for k in ("lanes",) + MAP_CLASSES}


class MapIoU:
    """UniAD's map IoU over a validation set (panseg_head.py:1024-1038, nuscenes_e2e_dataset.py:1064-1090):
    per class, sum of intersections / sum of unions over all samples (not a mean of per-sample IoUs), as a
    fraction. update(pred, gt) bool (B, 4, H, W); compute() -> dict(lanes, drivable, divider, crossing,
    contour: float or None, absent: [classes with sum(union) == 0, never predicted nor in the GT: None, where
    UniAD would divide 0 by 0], gt_absent: [classes never in the GT: their IoU is 0.0 when predicted, as
    UniAD computes it, and None when not]). No update -> ValueError."""

    def __init__(self):
        self.inter = np.zeros(len(IOU_KEYS), np.int64)
        self.union = np.zeros(len(IOU_KEYS), np.int64)
        self.gt_count = np.zeros(len(IOU_KEYS), np.int64)
        self.n = 0

    def update(self, pred, gt):
        inter, union = map_iou_per_sample(pred, gt)
        g = _as_bool(gt, "map IoU gt")
        self.inter += inter.sum(0)
        self.union += union.sum(0)
        self.gt_count += np.concatenate([g.sum((0, 2, 3)), [g[:, 1:].any(1).sum()]]).astype(np.int64)
        self.n += len(inter)

    def compute(self):
        if self.n == 0:
            raise ValueError("MapIoU.compute: expected at least one sample, got an empty validation set")
        out = iou_from_counts(self.inter, self.union)
        out["absent"] = [k for i, k in enumerate(IOU_KEYS) if self.union[i] == 0]
        out["gt_absent"] = [k for i, k in enumerate(IOU_KEYS) if self.gt_count[i] == 0]
        return out
