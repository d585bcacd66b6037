"""Downstream BEV 3D detection on B_t^fused: a CenterPoint-style head, its targets, loss and decoding. What a
user copies into another codebase (it imports torch, numpy and targets.py); the official metrics and the
submission writer are heads/nuscenes_eval.py, the wrapper around the backbone is e2e.CRISPDetector, the
finetuning loop finetune.py.

    B_t^fused (B, C, H, W) from any BEV backbone
          --> CenterHead --> heatmap (B, n_cls, H, W), offset 2, z 1, size 3 (log l, w, h), rot 2 (sin, cos), vel 2,
                             attr 8 (logits over ATTRIBUTE_NAMES)
          --> decode: sigmoid, 3x3 max-pool peaks, top-k --> boxes (K, 9) = x, y, z, l, w, h, yaw, vx, vy,
                      attributes (K,) (the best of the class's allowed attributes, -1 for none)

Frames and units (as data.py's batches): boxes in the current ego frame (x forward, y left, z up), metres,
radians, m/s (absolute velocity rotated into the ego frame). Grid convention of bev.py: column w along x,
row h along y, cell centre x = x_min + (w + 0.5) * dx; a box centre is encoded as its cell (w, h) plus a
sub-cell offset, x = x_min + (w + 0.5 + offset_x) * dx.

The label set is an argument (`class_names`, default the 10 nuScenes detection classes); labels index into it.
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

from targets import ATTRIBUTE_NAMES, CLASS_ATTRIBUTES, NUSCENES_CLASSES, nuscenes_name

HM_BIAS = -2.19          # CenterPoint: sigmoid(-2.19) ~ 0.1 initial foreground probability
REG_DIMS = {"offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2}
# L1 weights per regression term, CenterPoint's code weights (1 for every box term, 0.2 for velocity:
# velocity is the noisiest target and would otherwise dominate early training), times an overall 0.25.
REG_WEIGHTS = {"offset": 1.0, "z": 1.0, "size": 1.0, "rot": 1.0, "vel": 0.2}
REG_LOSS_WEIGHT = 0.25
# attribute cross-entropy at the GT centre cells, FCOS3D's attribute loss weight (mmdet3d fcos3d: 1.0)
ATTR_LOSS_WEIGHT = 1.0


# --------------------------------------------------------------------------- head

def _conv_bn_relu(cin, cout):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class CenterHead(nn.Module):
    """CenterPoint-style dense head: a shared 3x3 conv, then per output a 3x3 conv + 1x1 conv branch.

    forward(x (B, dim, H, W)) -> dict: heatmap (B, n_classes, H, W) logits, offset (B, 2, H, W) sub-cell
    (x, y) in cells, z (B, 1, H, W) centre height (m), size (B, 3, H, W) log(l, w, h), rot (B, 2, H, W)
    (sin, cos) of yaw, vel (B, 2, H, W) (vx, vy) m/s, attr (B, 8, H, W) logits over ATTRIBUTE_NAMES.
    """

    def __init__(self, dim, n_classes, head_dim=64, hm_bias=HM_BIAS):
        super().__init__()
        self.n_classes = n_classes
        self.shared = _conv_bn_relu(dim, head_dim)
        outs = {"heatmap": n_classes, **REG_DIMS, "attr": len(ATTRIBUTE_NAMES)}
        self.branches = nn.ModuleDict({name: nn.Sequential(_conv_bn_relu(head_dim, head_dim),
                                                           nn.Conv2d(head_dim, k, 1)) for name, k in outs.items()})
        nn.init.constant_(self.branches["heatmap"][-1].bias, hm_bias)

    def forward(self, x):
        if x.dim() != 4:
            raise ValueError(f"CenterHead: expected B_t^fused of shape (B, C, H, W), got {tuple(x.shape)}")
        h = self.shared(x)
        return {name: branch(h) for name, branch in self.branches.items()}


# --------------------------------------------------------------------------- targets

def _cell_size(pc_range, bev_hw):
    H, W = bev_hw
    return (pc_range[3] - pc_range[0]) / W, (pc_range[4] - pc_range[1]) / H


def gaussian_radius(h, w, min_overlap=0.1):
    """Largest corner displacement r (cells) such that a box of h x w cells displaced by r still has
    IoU >= min_overlap with the original, for the three CenterNet cases (shifted, shrunk, grown by r);
    h, w (K,) tensors -> r (K,). Derived here as the relevant root of each case's quadratic."""
    o, s, p = min_overlap, h + w, h * w
    r_shift = (s - torch.sqrt((s ** 2 - 4 * p * (1 - o) / (1 + o)).clamp(min=0))) / 2   # (h-r)(w-r) >= 2o hw/(1+o)
    r_shrink = (2 * s - torch.sqrt((4 * s ** 2 - 16 * p * (1 - o)).clamp(min=0))) / 8    # (h-2r)(w-2r) >= o hw
    r_grow = (-2 * o * s + torch.sqrt(4 * o ** 2 * s ** 2 + 16 * o * (1 - o) * p)) / (8 * o)  # hw >= o (h+2r)(w+2r)
    return torch.minimum(torch.minimum(r_shift, r_shrink), r_grow)


def encode_boxes(boxes, pc_range, bev_hw):
    """boxes (K, 9) -> cell column w (K,), row h (K,) int64 (clamped into the grid), inside (K,) bool,
    and regression targets dict of (K, d): offset (sub-cell x, y), z, size (log l, w, h), rot (sin, cos), vel."""
    H, W = bev_hw
    dx, dy = _cell_size(pc_range, bev_hw)
    fx, fy = (boxes[:, 0] - pc_range[0]) / dx, (boxes[:, 1] - pc_range[1]) / dy      # continuous cell coords
    inside = (fx >= 0) & (fx <= W) & (fy >= 0) & (fy <= H)                           # edge x = x_max allowed
    cw, ch = fx.floor().long().clamp(0, W - 1), fy.floor().long().clamp(0, H - 1)
    reg = {"offset": torch.stack([fx - cw - 0.5, fy - ch - 0.5], 1),                 # in [-0.5, 0.5)
           "z": boxes[:, 2:3],
           "size": boxes[:, 3:6].clamp(min=1e-3).log(),
           "rot": torch.stack([boxes[:, 6].sin(), boxes[:, 6].cos()], 1),
           "vel": boxes[:, 7:9]}
    return cw, ch, inside, reg


def detection_targets(boxes, labels, pc_range, bev_hw, n_classes, min_radius=1, min_overlap=0.1, attributes=None):
    """CenterPoint targets for a batch.

    boxes: list (B) of (K_b, 9) x, y, z, l, w, h, yaw, vx, vy in the ego frame; labels: list (B) of (K_b,).
    Returns dict: heatmap (B, n_classes, H, W) in [0, 1] (a Gaussian per box at its centre cell, peak 1,
    radius max(min_radius, floor(gaussian_radius(l, w in cells))), sigma = (2 r + 1) / 6, square window,
    max over boxes of a class); ind (B, M) flat centre index h * W + w; mask (B, M) bool (real box, centre
    inside the grid); cls (B, M); attr (B, M) attribute index, -1 = none / padding (attributes: list (B)
    of (K_b,), None = none); and the regression targets of encode_boxes padded to (B, M, d).
    M = the largest K_b (at least 1)."""
    if len(boxes) != len(labels):
        raise ValueError(f"boxes and labels: expected lists of the same length B, got {len(boxes)} and {len(labels)}")
    H, W = bev_hw
    B, M = len(boxes), max([1] + [len(b) for b in boxes])
    dev = boxes[0].device if B else torch.device("cpu")
    dx, dy = _cell_size(pc_range, bev_hw)
    out = {"heatmap": torch.zeros(B, n_classes, H, W, device=dev), "ind": torch.zeros(B, M, dtype=torch.long, device=dev),
           "mask": torch.zeros(B, M, dtype=torch.bool, device=dev), "cls": torch.zeros(B, M, dtype=torch.long, device=dev),
           "attr": torch.full((B, M), -1, dtype=torch.long, device=dev)}
    out.update({k: torch.zeros(B, M, d, device=dev) for k, d in REG_DIMS.items()})
    ww, hh = torch.arange(W, device=dev).float(), torch.arange(H, device=dev).float()
    for b, (bx, lab) in enumerate(zip(boxes, labels)):
        if bx.dim() != 2 or bx.shape[1] != 9 or lab.shape != bx.shape[:1]:
            raise ValueError(f"sample {b}: expected boxes (K, 9) and labels (K,), got {tuple(bx.shape)}, {tuple(lab.shape)}")
        if len(bx) == 0:
            continue
        if not bool(torch.isfinite(bx).all()):
            raise ValueError(f"boxes: sample {b}: expected finite values, got NaN or inf")
        if lab.min() < 0 or lab.max() >= n_classes:
            raise ValueError(f"sample {b}: labels must lie in [0, {n_classes}), got {lab.tolist()}")
        bx = bx.float()
        cw, ch, inside, reg = encode_boxes(bx, pc_range, bev_hw)
        K = len(bx)
        r = gaussian_radius(bx[:, 3] / dx, bx[:, 4] / dy, min_overlap).floor().clamp(min=min_radius)  # (K,)
        sigma = (2 * r + 1) / 6
        ddx, ddy = ww[None] - cw[:, None], hh[None] - ch[:, None]                      # (K, W), (K, H)
        g = torch.exp(-(ddy[:, :, None] ** 2 + ddx[:, None, :] ** 2) / (2 * sigma[:, None, None] ** 2))  # (K, H, W)
        window = (ddy.abs() <= r[:, None])[:, :, None] & (ddx.abs() <= r[:, None])[:, None, :]
        g = torch.where(window & inside[:, None, None], g, torch.zeros_like(g))
        hm = out["heatmap"][b].view(n_classes, H * W)
        hm.scatter_reduce_(0, lab[:, None].expand(K, H * W), g.view(K, H * W), reduce="amax")
        out["ind"][b, :K], out["mask"][b, :K], out["cls"][b, :K] = ch * W + cw, inside, lab
        if attributes is not None:
            att = attributes[b]
            if att.shape != lab.shape or (len(att) and (att.min() < -1 or att.max() >= len(ATTRIBUTE_NAMES))):
                raise ValueError(f"sample {b}: expected attributes (K,) in [-1, {len(ATTRIBUTE_NAMES)}), got "
                                 f"{tuple(att.shape)} {att.tolist()}")
            out["attr"][b, :K] = att
        for k in REG_DIMS:
            out[k][b, :K] = reg[k]
    return out


def concat_targets(targets):
    """detection_targets of several batches (e.g. one sample each, built once per sample) -> those of their
    concatenation, as detection_targets builds them in one call: heat maps concatenated, the per-object rows
    padded to the largest M with detection_targets' padding (attr -1, every other field 0 / False)."""
    if not targets:
        raise ValueError("concat_targets: expected at least one batch of detection targets")
    M = max(t["ind"].shape[1] for t in targets)

    def pad(v, fill):                                                   # (B_i, M_i, ...) -> (B_i, M, ...)
        return torch.cat([v, v.new_full((v.shape[0], M - v.shape[1]) + v.shape[2:], fill)], 1)
    return {k: torch.cat([t[k] if k == "heatmap" else pad(t[k], -1 if k == "attr" else 0) for t in targets])
            for k in targets[0]}


# --------------------------------------------------------------------------- loss

def gaussian_focal_loss(logits, target, alpha=2.0, beta=4.0):
    """CenterNet's penalty-reduced focal loss, summed (normalise outside). logits/target (B, n_cls, H, W);
    cells with target == 1 are positives. log p and log(1 - p) come from logsigmoid: finite for any logit."""
    pos = target.eq(1).float()
    log_p, log_1p = F.logsigmoid(logits), F.logsigmoid(-logits)
    p = torch.sigmoid(logits)
    pos_loss = -(log_p * (1 - p) ** alpha * pos).sum()
    neg_loss = -(log_1p * p ** alpha * (1 - target) ** beta * (1 - pos)).sum()
    return pos_loss + neg_loss


def gather_at(maps, ind):
    """maps (B, d, H, W), ind (B, M) flat cell indices -> (B, M, d)."""
    B, d = maps.shape[:2]
    flat = maps.reshape(B, d, -1)                                          # (B, d, H*W); any memory layout
    return flat.gather(2, ind[:, None].expand(B, d, ind.shape[1])).transpose(1, 2)


def bev_at(bev, xy, pc_range):
    """Bilinear read of a BEV map at metric points: bev (B, C, H, W), xy (B, A, 2) ego-frame (x, y) in metres
    -> (B, A, C). bev.py's grid convention (cell centre x = x_min + (w + 0.5) dx), so grid_sample with
    align_corners=False; points outside the grid read zeros. The downstream heads' agent feature: an agent's
    BEV feature at its centre, as CenterPoint reads its second-stage features at box centres."""
    if bev.dim() != 4 or xy.dim() != 3 or xy.shape[-1] != 2 or xy.shape[0] != bev.shape[0]:
        raise ValueError(f"bev_at: expected bev (B, C, H, W) and xy (B, A, 2), got {tuple(bev.shape)} and "
                         f"{tuple(xy.shape)}")
    x0, y0, _, x1, y1, _ = pc_range
    lo, span = xy.new_tensor([x0, y0]), xy.new_tensor([x1 - x0, y1 - y0])
    grid = (2 * (xy - lo) / span - 1).to(bev.dtype)[:, :, None]                     # (B, A, 1, 2) in [-1, 1]
    return F.grid_sample(bev, grid, align_corners=False).squeeze(-1).transpose(1, 2)   # (B, A, C)


def detection_loss(pred, targets, reg_weights=None, reg_loss_weight=REG_LOSS_WEIGHT, attr_loss_weight=ATTR_LOSS_WEIGHT):
    """Focal heatmap loss + weighted L1 regression at the centre cells, both normalised by the number of
    objects in the batch, + attribute cross-entropy at the centre cells of the objects that have one,
    averaged over them (0 when none has). loss = hm + reg_loss_weight reg + attr_loss_weight attr.
    Returns dict(hm, reg, attr, loss, and reg_<term> per regression term)."""
    reg_weights = reg_weights or REG_WEIGHTS
    if pred["heatmap"].shape != targets["heatmap"].shape:
        raise ValueError(f"heatmap: prediction {tuple(pred['heatmap'].shape)} and target "
                         f"{tuple(targets['heatmap'].shape)} must match (B, n_cls, H, W)")
    mask = targets["mask"].float()                                         # (B, M)
    n_obj = mask.sum().clamp(min=1.0)
    out = {"hm": gaussian_focal_loss(pred["heatmap"], targets["heatmap"]) / n_obj}
    reg = 0.0
    for k, w in reg_weights.items():
        err = (gather_at(pred[k], targets["ind"]) - targets[k]).abs() * mask[..., None]   # (B, M, d)
        out[f"reg_{k}"] = err.sum() / n_obj
        reg = reg + w * out[f"reg_{k}"]
    out["reg"] = reg
    has = targets["mask"] & (targets["attr"] >= 0)                        # (B, M)
    logits = gather_at(pred["attr"], targets["ind"])[has]                  # (n_attr_obj, 8)
    out["attr"] = F.cross_entropy(logits, targets["attr"][has], reduction="sum") / has.sum().clamp(min=1)
    out["loss"] = out["hm"] + reg_loss_weight * reg + attr_loss_weight * out["attr"]
    return out


# --------------------------------------------------------------------------- decoding

def attribute_mask(class_names):
    """(n_classes, 8) bool: the attributes (ATTRIBUTE_NAMES) each class may take; "cyclist" as "bicycle"."""
    unknown = [n for n in class_names if nuscenes_name(n) not in CLASS_ATTRIBUTES]
    if unknown:
        raise ValueError(f"no attribute set for classes {unknown}; known: {sorted(CLASS_ATTRIBUTES)}")
    return torch.tensor([[a in CLASS_ATTRIBUTES[nuscenes_name(n)] for a in ATTRIBUTE_NAMES] for n in class_names])


@torch.no_grad()
def decode(pred, pc_range, score_thresh=0.1, top_k=100, class_names=NUSCENES_CLASSES):
    """Head outputs -> per sample dict(boxes (K, 9) x, y, z, l, w, h, yaw, vx, vy, scores (K,), labels (K,),
    attributes (K,)), sorted by score. Peaks = cells equal to the 3x3 max-pool of the sigmoid heatmap
    (CenterPoint's NMS-free decoding), best top_k over classes and cells, then score >= score_thresh.
    attributes: argmax of the attr logits over the box class's allowed attributes (attribute_mask), -1
    for a class without any; 0 .. 7 when pred has no attr output and the class has some, its first."""
    hm = torch.sigmoid(pred["heatmap"])
    B, C, H, W = hm.shape
    dx, dy = _cell_size(pc_range, (H, W))
    peaks = hm * (F.max_pool2d(hm, 3, 1, 1) == hm)
    scores, idx = peaks.reshape(B, C * H * W).topk(min(top_k, C * H * W), dim=1)          # (B, k)
    cls, cell = idx // (H * W), idx % (H * W)
    reg = {k: gather_at(pred[k], cell) for k in REG_DIMS}                              # (B, k, d)
    ch, cw = (cell // W).float(), (cell % W).float()
    x = pc_range[0] + (cw + 0.5 + reg["offset"][..., 0]) * dx
    y = pc_range[1] + (ch + 0.5 + reg["offset"][..., 1]) * dy
    yaw = torch.atan2(reg["rot"][..., 0], reg["rot"][..., 1])
    boxes = torch.cat([x[..., None], y[..., None], reg["z"], reg["size"].exp(), yaw[..., None], reg["vel"]], -1)
    allowed = attribute_mask(class_names).to(hm.device)[cls]                             # (B, k, 8)
    logits = gather_at(pred["attr"], cell) if "attr" in pred else torch.zeros(allowed.shape, device=hm.device)
    attr = logits.masked_fill(~allowed, float("-inf")).argmax(-1)
    attr = torch.where(allowed.any(-1), attr, torch.full_like(attr, -1))
    out = []
    for b in range(B):
        keep = scores[b] >= score_thresh
        out.append({"boxes": boxes[b, keep], "scores": scores[b, keep], "labels": cls[b, keep],
                    "attributes": attr[b, keep]})
    return out
