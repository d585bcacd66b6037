"""Downstream BEV 3D detection on B_t^fused: a CenterPoint-style head, its targets, loss and decoding,
the official nuScenes detection metrics, and a nuScenes submission writer. What a user copies into
another codebase (it imports torch, numpy and crisp.py); the finetuning loop is finetune.py.

    batch --> CRISP.backbone (camera + radar + BEV encoder; no decoder, never LiDAR) --> B_t^fused (B, C, H, W)
          --> CenterHead --> heatmap (B, n_cls, H, W), offset 2, z 1, size 3 (log l, w, h), rot 2 (sin, cos), vel 2,
                             attr 8 (logits over ATTRIBUTE_NAMES)
          --> decode: sigmoid, 3x3 max-pool peaks, top-k --> boxes (K, 9) = x, y, z, l, w, h, yaw, vx, vy,
                      attributes (K,) (the best of the class's allowed attributes, -1 for none)

Frames and units (as data.py's batches): boxes in the current ego frame (x forward, y left, z up), metres,
radians, m/s (absolute velocity rotated into the ego frame). Grid convention of bev.py: column w along x,
row h along y, cell centre x = x_min + (w + 0.5) * dx; a box centre is encoded as its cell (w, h) plus a
sub-cell offset, x = x_min + (w + 0.5 + offset_x) * dx.

Entry points: `CRISPDetector`, `evaluate_detections`, `nuscenes_submission`. The label set is an argument
(`class_names`, default the 10 nuScenes detection classes); labels index into it.
"""
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from crisp import CRISP, CRISPConfig

# the nuScenes detection classes and attributes, in the devkit's order (eval/detection)
NUSCENES_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
                    "pedestrian", "traffic_cone")
ATTRIBUTE_NAMES = ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing", "cycle.with_rider",
                   "cycle.without_rider", "vehicle.moving", "vehicle.parked", "vehicle.stopped")

HM_BIAS = -2.19          # CenterPoint: sigmoid(-2.19) ~ 0.1 initial foreground probability
REG_DIMS = {"offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2}
# L1 weights per regression term, CenterPoint's code weights (1 for every box term, 0.2 for velocity:
# velocity is the noisiest target and would otherwise dominate early training), times an overall 0.25.
REG_WEIGHTS = {"offset": 1.0, "z": 1.0, "size": 1.0, "rot": 1.0, "vel": 0.2}
REG_LOSS_WEIGHT = 0.25
# attribute cross-entropy at the GT centre cells, FCOS3D's attribute loss weight (mmdet3d fcos3d: 1.0)
ATTR_LOSS_WEIGHT = 1.0
# CRISPConfig fields that determine backbone weights or the meaning of the BEV grid: a checkpoint
# that differs in any of them cannot initialise the detector. Input-side fields (image size, cameras,
# history, radar sweeps) may differ, as in any finetuning; load_pretrained reports them.
BACKBONE_FIELDS = ("pc_range", "bev_h", "bev_w", "dim", "heads", "layers", "n_levels", "n_heights",
                   "tsa_points", "sca_points", "rca_points", "ffn_dim", "modality", "radar_prime",
                   "temporal_gate", "rendering", "fusion", "mig_groups", "latent_bins", "ego_aware", "calibrate",
                   "radar_pfn_dim", "radar_max_points", "img_backbone", "render_layer")
INPUT_FIELDS = ("img_h", "img_w", "n_cam", "history", "n_sweeps")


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
    unknown = [n for n in class_names if NUSCENES_NAME.get(n, n) not in CLASS_ATTRIBUTES]
    if unknown:
        raise ValueError(f"no attribute set for classes {unknown}; known: {sorted(CLASS_ATTRIBUTES)}")
    return torch.tensor([[a in CLASS_ATTRIBUTES[NUSCENES_NAME.get(n, n)] for a in ATTRIBUTE_NAMES] for n in class_names])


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


# --------------------------------------------------------------------------- the detector

class CRISPDetector(nn.Module):
    """CRISP backbone (camera branch, radar encoder, BEV encoder; no decoder) + CenterHead.
    forward(batch) -> head outputs on B_t^fused; LiDAR is never read (the batch may omit it)."""

    def __init__(self, cfg: CRISPConfig, n_classes=None, head_dim=64, class_names=NUSCENES_CLASSES):
        super().__init__()
        n_classes = len(class_names) if n_classes is None else n_classes
        if n_classes != len(class_names):
            raise ValueError(f"n_classes {n_classes} != len(class_names) {len(class_names)} ({class_names})")
        attribute_mask(class_names)                                       # fail early on an unknown class
        self.cfg, self.class_names = cfg, tuple(class_names)
        self.crisp = CRISP(cfg, with_decoder=False)
        self.head = CenterHead(cfg.dim, n_classes, head_dim)

    def forward(self, batch):
        return self.head(self.crisp.backbone(batch))

    def loss(self, batch, pred=None):
        pred = self(batch) if pred is None else pred
        t = detection_targets(batch["boxes"], batch["labels"], self.cfg.pc_range, (self.cfg.bev_h, self.cfg.bev_w),
                              self.head.n_classes, attributes=batch.get("attributes"))
        return detection_loss(pred, t)

    @torch.no_grad()
    def predict(self, batch, score_thresh=0.05, top_k=100):
        return decode(self(batch), self.cfg.pc_range, score_thresh, top_k, self.class_names)

    def load_pretrained(self, path):
        """Initialise self.crisp from a pretraining checkpoint (train.py's save_checkpoint: key "model" =
        CRISP state dict, "config" = CRISPConfig dict). Loads every key starting with CRISP.BACKBONE_PREFIXES,
        strictly: each backbone weight of the detector must be in the checkpoint with the same shape, and
        the checkpoint may hold no backbone weight the detector lacks. Decoder keys are skipped. Raises
        ValueError on a config that differs in BACKBONE_FIELDS or on any key / shape mismatch.
        Returns dict(loaded, skipped_decoder, skipped_other, loaded_keys, input_differences)."""
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
            raise ValueError(f"{path}: expected a pretraining checkpoint with keys 'model' and 'config'")
        pre = CRISPConfig.from_dict(ckpt["config"])
        diff = {f: (getattr(pre, f), getattr(self.cfg, f)) for f in BACKBONE_FIELDS
                if getattr(pre, f) != getattr(self.cfg, f)}
        if diff:
            raise ValueError(f"{path}: backbone config differs from the detector's (checkpoint vs detector): " +
                             ", ".join(f"{k}: {a!r} vs {b!r}" for k, (a, b) in diff.items()))
        state = ckpt["model"]
        back = {k: v for k, v in state.items() if k.startswith(CRISP.BACKBONE_PREFIXES)}
        own = self.crisp.state_dict()
        missing, unexpected = sorted(set(own) - set(back)), sorted(set(back) - set(own))
        bad = [k for k in own if k in back and back[k].shape != own[k].shape]
        if missing or unexpected or bad:
            raise ValueError(f"{path}: backbone weights do not match the detector: missing {missing[:5]} "
                             f"({len(missing)}), unexpected {unexpected[:5]} ({len(unexpected)}), "
                             f"shape mismatch {bad[:5]} ({len(bad)})")
        self.crisp.load_state_dict(back, strict=True)
        n_dec = sum(k.startswith("decoder.") for k in state)
        return {"loaded": len(back), "skipped_decoder": n_dec, "skipped_other": len(state) - len(back) - n_dec,
                "loaded_keys": sorted(back),
                "input_differences": {f: (getattr(pre, f), getattr(self.cfg, f)) for f in INPUT_FIELDS
                                      if getattr(pre, f) != getattr(self.cfg, f)}}


# --------------------------------------------------------------------------- nuScenes detection metrics
# The official nuScenes detection evaluation (nuscenes-devkit 1.2.0, eval/detection: DetectionEval with
# the detection_cvpr_2019 config; algo.accumulate / calc_ap / calc_tp), step by step in our own words.
# Verified against the devkit to 1e-6 on random box sets (README, "Downstream").

DIST_THS = (0.5, 1.0, 2.0, 4.0)  # centre-distance matching thresholds, m
DIST_TH_TP = 2.0                 # true-positive errors are measured at this threshold
MIN_RECALL = MIN_PRECISION = 0.1
MEAN_AP_WEIGHT = 5
N_RECALL = 101                   # recall sampled at 0, 0.01, ..., 1
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_FLAT = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}
# not a devkit metric: the velocity error the same matched boxes would have with every predicted velocity 0
# (|GT velocity|), the floor a detector that learned no velocity reaches (matching never reads velocity)
VEL_ZERO = "vel_err_zero"
ERRORS = TP_METRICS + (VEL_ZERO,)                # what accumulate interpolates
# evaluation range per class: boxes with BEV distance to the ego >= range are dropped, GT and predictions
CLASS_RANGE = {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50, "pedestrian": 40,
               "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30}
# TP errors the devkit does not define for a class (reported NaN, left out of the class means)
UNDEFINED_TP = {"traffic_cone": ("orient_err", "vel_err", "attr_err"), "barrier": ("vel_err", "attr_err")}
NUSCENES_NAME = {"cyclist": "bicycle"}   # the synthetic classes' nuScenes counterparts for the class rules
# the attributes (ATTRIBUTE_NAMES) each detection class may take (the devkit's detection README);
# barrier and traffic_cone take none
_VEHICLE, _CYCLE = ("vehicle.moving", "vehicle.parked", "vehicle.stopped"), ("cycle.with_rider", "cycle.without_rider")
CLASS_ATTRIBUTES = {"car": _VEHICLE, "truck": _VEHICLE, "bus": _VEHICLE, "trailer": _VEHICLE,
                    "construction_vehicle": _VEHICLE, "motorcycle": _CYCLE, "bicycle": _CYCLE,
                    "pedestrian": ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"),
                    "barrier": (), "traffic_cone": ()}


def _np(x):
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def yaw_diff(a, b, period=2 * np.pi):
    """|smallest angle from b to a| with the given period (the devkit's angle_diff):
    d = (a - b + period / 2) mod period - period / 2, shifted by -2 pi where above pi; in [0, pi]."""
    d = (a - b + period / 2) % period - period / 2
    return np.abs(np.where(d > np.pi, d - 2 * np.pi, d))


def scale_iou(sa, sb):
    """IoU of boxes with sizes sa, sb (N, 3) aligned at one centre and orientation:
    prod(min(sa, sb)) / (prod(sa) + prod(sb) - prod(min(sa, sb)))."""
    inter = np.prod(np.minimum(sa, sb), 1)
    return inter / (np.prod(sa, 1) + np.prod(sb, 1) - inter)


def cummean(x):
    """NaN-aware running mean of x (T,): mean of the non-NaN values up to each position (0 before the
    first one); all NaN -> ones (the devkit: an error never defined counts as 1)."""
    if np.isnan(x).all():
        return np.ones(len(x))
    s, n = np.nancumsum(x.astype(np.float64)), np.cumsum(~np.isnan(x))
    return np.divide(s, n, out=np.zeros_like(s), where=n != 0)


def devkit_order(scores):
    """Processing order of predictions: descending score; among equal scores the later-listed first.
    The devkit sorts (score, index) pairs ascending and reverses the list; a stable ascending argsort,
    reversed, is the same permutation."""
    return np.argsort(scores, kind="stable")[::-1]


def _no_predictions():
    """The devkit's DetectionMetricData.no_predictions(): precision and confidence 0, every TP error 1."""
    z, one = np.zeros(N_RECALL), np.ones(N_RECALL)
    return {"precision": z, "confidence": z, **{k: one for k in ERRORS}}


def match_sample(p, g, c, dist_th, period=2 * np.pi):
    """One sample's part of the devkit's accumulate for class c at one threshold: its predictions of class c
    visited in devkit_order, each taking the nearest (BEV centre distance; the first GT on a tie) GT of the
    sample and class not yet taken, a TP if that distance < dist_th. A GT can only match a prediction of its
    own sample, so this equals the devkit's global visit restricted to the sample.
    -> (scores (P_c,), tp (P_c,) bool, {error: (P_c,)} against the matched GT, n_gt of class c)."""
    pm, gm = np.flatnonzero(p["labels"] == c), np.flatnonzero(g["labels"] == c)
    order = devkit_order(p["scores"][pm])
    match = np.full(len(pm), -1)                              # matched GT (index into gm), -1 = FP
    if len(gm) and len(pm):
        dist = np.linalg.norm(p["boxes"][pm, None, :2] - g["boxes"][None, gm, :2], axis=-1)  # (P_c, G_c)
        free = np.ones(len(gm), bool)
        for n in order:
            d = np.where(free, dist[n], np.inf)
            j = int(np.argmin(d))                             # the first minimum, as the devkit's strict <
            if d[j] < dist_th:
                match[n], free[j] = j, False
    # errors against the matched GT; a FP gets a placeholder partner (its errors are never read: only the
    # TPs enter the running means of pool_matches)
    q, gb = p["boxes"][pm], g["boxes"][gm][np.maximum(match, 0)] if len(gm) else p["boxes"][pm]
    e = {"trans_err": np.linalg.norm(q[:, :2] - gb[:, :2], axis=1),
         "scale_err": 1 - scale_iou(gb[:, 3:6], q[:, 3:6]),
         "orient_err": yaw_diff(gb[:, 6], q[:, 6], period),
         "vel_err": np.linalg.norm(q[:, 7:9] - gb[:, 7:9], axis=1), VEL_ZERO: np.linalg.norm(gb[:, 7:9], axis=1)}
    if len(gm):
        e.update({k: np.where(g["velocity_valid"][gm][np.maximum(match, 0)], e[k], np.nan)
                  for k in ("vel_err", VEL_ZERO)})
        ga = g["attributes"][gm][np.maximum(match, 0)]        # GT without attribute: NaN (devkit's '')
        e["attr_err"] = np.where(ga < 0, np.nan, (ga != p["attributes"][pm]).astype(np.float64))
    else:
        e["attr_err"] = np.zeros(len(pm))
    return p["scores"][pm], match >= 0, e, len(gm)


def pool_matches(matches):
    """The rest of the devkit's accumulate: the samples' match_sample results, pooled in sample order and
    visited in devkit_order; precision = cum TP / (cum TP + cum FP) and recall = cum TP / n_gt, precision
    and score (confidence) sampled at recall r = 0, 0.01, ..., 1 by linear interpolation (np.interp, 0
    beyond the highest recall). Each TP error: the cummean over the TPs in order, interpolated over the
    confidence, err(r) = interp(conf(r); TP scores, running means). No GT, or no TP: _no_predictions().
    Returns dict(precision, confidence, the TP_METRICS and VEL_ZERO) of (101,)."""
    n_gt = sum(m[3] for m in matches)
    if n_gt == 0:
        return _no_predictions()
    scores = np.concatenate([m[0] for m in matches]).astype(np.float64)
    order = devkit_order(scores)
    tp, conf = np.concatenate([m[1] for m in matches])[order], scores[order]
    if not tp.any():
        return _no_predictions()
    ctp = np.cumsum(tp).astype(np.float64)
    cfp = np.cumsum(~tp).astype(np.float64)
    prec, rec = ctp / (ctp + cfp), ctp / n_gt
    r = np.linspace(0, 1, N_RECALL)
    out = {"precision": np.interp(r, rec, prec, right=0), "confidence": np.interp(r, rec, conf, right=0)}
    tp_conf = conf[tp]
    for k in ERRORS:
        run = cummean(np.concatenate([m[2][k] for m in matches])[order][tp])
        # np.interp needs increasing x: both confidence axes reversed, and the result back
        out[k] = np.interp(out["confidence"][::-1], tp_conf[::-1], run[::-1])[::-1]
    return out


def accumulate(P, G, c, dist_th, period=2 * np.pi):
    """The devkit's accumulate for class c and one threshold on samples P / G (evaluate_detections'
    normalised form): match_sample per sample, then pool_matches."""
    return pool_matches([match_sample(p, g, c, dist_th, period) for p, g in zip(P, G)])


def calc_ap(md):
    """AP = mean over the recall samples above MIN_RECALL (r = 0.11 ... 1: 90 of them) of
    max(0, precision - MIN_PRECISION), divided by (1 - MIN_PRECISION)."""
    prec = md["precision"][round(100 * MIN_RECALL) + 1:] - MIN_PRECISION
    return float(np.mean(np.clip(prec, 0, None))) / (1.0 - MIN_PRECISION)


def calc_tp(md, metric):
    """TP error = mean of the interpolated error over the recall samples from the first above
    MIN_RECALL to the highest recall reached (the last sample with non-zero confidence); 1 when the
    highest recall reached is not above MIN_RECALL."""
    first = round(100 * MIN_RECALL) + 1
    nz = np.flatnonzero(md["confidence"])
    last = nz[-1] if len(nz) else 0
    return 1.0 if last < first else float(np.mean(md[metric][first:last + 1]))


def _nanmean(v):
    v = [x for x in v if not np.isnan(x)]
    return float(np.mean(v)) if v else float("nan")


def _normalise(items, what, n_classes, keys, racks=None):
    out, racks = [], [] if racks is None else racks
    for i, d in enumerate(items):
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"{what}[{i}]: missing {missing} (expected keys {keys})")
        b = _np(d["boxes"]).astype(np.float64).reshape(-1, 9) if _np(d["boxes"]).size else np.zeros((0, 9))
        lab = _np(d["labels"]).astype(np.int64).reshape(-1)
        if len(b) != len(lab) or (len(lab) and (lab.min() < 0 or lab.max() >= n_classes)):
            raise ValueError(f"{what}[{i}]: expected boxes (K, 9) and labels (K,) in [0, {n_classes}), got "
                             f"{tuple(_np(d['boxes']).shape)} and {lab.tolist()}")
        if len(b) and not (b[:, 3:6] > 0).all():
            raise ValueError(f"{what}[{i}]: box sizes (l, w, h) must be > 0 (the devkit asserts it)")
        K = len(b)
        e = {"boxes": b, "labels": lab,
             "attributes": _np(d["attributes"]).astype(np.int64).reshape(K) if "attributes" in d else np.full(K, -1),
             "velocity_valid": _np(d["velocity_valid"]).astype(bool).reshape(K) if "velocity_valid" in d
             else np.ones(K, bool)}
        if "scores" in keys:
            e["scores"] = _np(d["scores"]).astype(np.float64).reshape(K)
            if not np.isfinite(e["scores"]).all():
                raise ValueError(f"{what}[{i}]: scores must be finite")
        if "num_pts" in d:
            e["num_pts"] = _np(d["num_pts"]).astype(np.int64).reshape(K)
        out.append(e)
        if "bike_racks" in d:                                   # per sample, not per box: kept aside
            racks.append(_np(d["bike_racks"]).astype(np.float64).reshape(-1, 7))
    return out


def _keep(d, m):
    return {k: v[m] for k, v in d.items()}


def in_boxes(xyz, boxes):
    """(N,) bool: point xyz (N, 3) inside (boundary included) any box (R, 7) x, y, z, l, w, h, yaw: in the
    box frame |dx| <= l / 2, |dy| <= w / 2, |dz| <= h / 2 (the devkit's points_in_box for a yaw-only box)."""
    if len(boxes) == 0 or len(xyz) == 0:
        return np.zeros(len(xyz), bool)
    d = xyz[:, None] - boxes[None, :, :3]                                  # (N, R, 3)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    inside = (np.abs(lx) <= boxes[:, 3] / 2) & (np.abs(ly) <= boxes[:, 4] / 2) & (np.abs(d[..., 2]) <= boxes[:, 5] / 2)
    return inside.any(1)


def evaluate_detections(preds, gts, class_names=NUSCENES_CLASSES, class_range=None):
    """The nuScenes detection metrics (DetectionEval, detection_cvpr_2019 config).

    preds: list (N samples) of dict(boxes (K, 9), scores (K,), labels (K,), attributes (K,) optional);
    gts: list (N) of dict(boxes (G, 9), labels (G,), and optional attributes (G,), num_pts (G,),
    velocity_valid (G,)); boxes as data.py's (ego frame x, y, z, l, w, h, yaw, vx, vy; m, rad, m/s),
    labels index class_names, attributes index ATTRIBUTE_NAMES (-1 = none). Missing attributes
    count as none (GT: no attribute error; prediction: wrong), missing velocity_valid as valid.
    Before matching, as the devkit's filter_eval_boxes: GT and predictions at BEV distance from the ego
    >= class_range[class] are dropped (default CLASS_RANGE, "cyclist" as "bicycle"), and where the GT
    carries num_pts (LiDAR + radar points; the nuScenes reader does), GT boxes with num_pts == 0, and
    where it carries bike_racks (per sample (R, 7), boxes as above without velocity), bicycle and
    motorcycle GT and predictions whose centre lies in a rack (in_boxes).
    Per class: accumulate at each threshold in DIST_THS, AP = calc_ap; TP errors (calc_tp) at 2 m:
    trans_err = BEV centre distance (m), scale_err = 1 - scale_iou, orient_err = yaw_diff (period pi
    for barrier, else 2 pi; rad), vel_err = L2 of (vx, vy) (m/s), attr_err = 1 - attribute accuracy;
    NaN where UNDEFINED_TP. A class without GT gets AP 0 and TP errors 1 (the devkit's no_predictions)
    and enters every mean. mAP = mean over classes of the mean AP over thresholds; each mTP = mean over
    classes, NaNs left out; tp_score = max(0, 1 - mTP);
        NDS = (MEAN_AP_WEIGHT mAP + sum over the 5 TP metrics of tp_score) / (MEAN_AP_WEIGHT + 5).
    Returns the devkit's metrics_summary (label_aps {class: {dist: AP}}, mean_dist_aps, mean_ap,
    label_tp_errors, tp_errors, tp_scores, nd_score), flat mAP, mATE, mASE, mAOE, mAVE, mAAE, NDS, the
    extra nd_score_without_attr / NDS_without_attr = (5 mAP + the 4 scores other than attr) / 9 (a
    detector without attributes), the extra mAVE_zero (mAVE of the same matched boxes with every predicted
    velocity 0: vel_err = |GT velocity|; set beside mAVE it shows how much velocity was learned), and
    n_gt / n_pred {class: count after filtering}."""
    return DetectionMatches(preds, gts, class_names, class_range).metrics()


class DetectionMatches:
    """evaluate_detections in two steps: the per-sample work (the devkit's filters and each sample's matches
    at every class and threshold, match_sample) once, at construction; then metrics(indices) scores any
    list of those samples (a bootstrap resample; a sample drawn twice counts twice, in the list's order).
    metrics(range(N)) is evaluate_detections(preds, gts)."""

    def __init__(self, preds, gts, class_names=NUSCENES_CLASSES, class_range=None):
        if len(preds) != len(gts):
            raise ValueError(f"preds and gts: expected one entry per sample, got {len(preds)} and {len(gts)}")
        self.class_names = tuple(class_names)
        P, G = _filtered(preds, gts, self.class_names, class_range)
        self.rules = [NUSCENES_NAME.get(n, n) for n in self.class_names]
        self.n = len(G)
        # matches[i][c][t]: sample i, class c, threshold t (DIST_THS order)
        self.matches = [[[match_sample(p, g, c, t, np.pi if rule == "barrier" else 2 * np.pi) for t in DIST_THS]
                         for c, rule in enumerate(self.rules)] for p, g in zip(P, G)]
        self.n_pred = [[int((p["labels"] == c).sum()) for c in range(len(self.rules))] for p in P]

    def metrics(self, indices=None):
        """The metrics of evaluate_detections on the samples `indices` (default all, in order)."""
        idx = range(self.n) if indices is None else indices
        names, tp_at = self.class_names, DIST_THS.index(DIST_TH_TP)
        label_aps, label_tp, vel_zero = {}, {}, []
        for c, (name, rule) in enumerate(zip(names, self.rules)):
            mds = [pool_matches([self.matches[i][c][t] for i in idx]) for t in range(len(DIST_THS))]
            label_aps[name] = {t: calc_ap(md) for t, md in zip(DIST_THS, mds)}
            label_tp[name] = {k: float("nan") if k in UNDEFINED_TP.get(rule, ()) else calc_tp(mds[tp_at], k)
                              for k in TP_METRICS}
            vel_zero.append(float("nan") if "vel_err" in UNDEFINED_TP.get(rule, ()) else calc_tp(mds[tp_at], VEL_ZERO))
        mean_dist_aps = {n: float(np.mean(list(v.values()))) for n, v in label_aps.items()}
        mean_ap = float(np.mean(list(mean_dist_aps.values())))
        tp_errors = {k: _nanmean([label_tp[n][k] for n in names]) for k in TP_METRICS}
        tp_scores = {k: max(0.0, 1.0 - e) for k, e in tp_errors.items()}     # a NaN error scores 0, as the devkit
        nds = (MEAN_AP_WEIGHT * mean_ap + sum(tp_scores.values())) / (MEAN_AP_WEIGHT + len(tp_scores))
        nds_na = (MEAN_AP_WEIGHT * mean_ap + sum(v for k, v in tp_scores.items() if k != "attr_err")) / (MEAN_AP_WEIGHT + 4)
        res = {"label_aps": label_aps, "mean_dist_aps": mean_dist_aps, "mean_ap": mean_ap, "label_tp_errors": label_tp,
               "tp_errors": tp_errors, "tp_scores": tp_scores, "nd_score": float(nds),
               "nd_score_without_attr": float(nds_na),
               "n_gt": {n: sum(self.matches[i][c][0][3] for i in idx) for c, n in enumerate(names)},
               "n_pred": {n: sum(self.n_pred[i][c] for i in idx) for c, n in enumerate(names)}}
        res.update(mAP=mean_ap, NDS=float(nds), NDS_without_attr=float(nds_na), mAVE_zero=_nanmean(vel_zero),
                   **{TP_FLAT[k]: v for k, v in tp_errors.items()})
        return res


def class_ranges(class_names, table, class_range=None, what="evaluation"):
    """(C,) evaluation range per class (m): class_range {name: metres}, else the devkit's `table` by nuScenes
    name ("cyclist" as "bicycle"); a class in neither is refused."""
    if class_range is None:
        unknown = [n for n in class_names if NUSCENES_NAME.get(n, n) not in table]
        if unknown:
            raise ValueError(f"no {what} range for classes {unknown}: pass class_range {{name: metres}}")
        class_range = {n: table[NUSCENES_NAME.get(n, n)] for n in class_names}
    missing = [n for n in class_names if n not in class_range]
    if missing:
        raise ValueError(f"class_range: expected a range for every class, missing {missing}")
    return np.array([float(class_range[n]) for n in class_names])


def _filtered(preds, gts, class_names, class_range):
    """The inputs normalised and filtered as the devkit's filter_eval_boxes (see evaluate_detections)."""
    C = len(class_names)
    P = _normalise(preds, "preds", C, ("boxes", "scores", "labels"))
    racks = []
    G = _normalise(gts, "gts", C, ("boxes", "labels"), racks)
    if racks and len(racks) != len(G):
        raise ValueError(f"gts: bike_racks given for {len(racks)} of {len(G)} samples (all or none)")
    rng = class_ranges(class_names, CLASS_RANGE, class_range)
    P = [_keep(p, np.hypot(p["boxes"][:, 0], p["boxes"][:, 1]) < rng[p["labels"]]) for p in P]
    G = [_keep(g, (np.hypot(g["boxes"][:, 0], g["boxes"][:, 1]) < rng[g["labels"]]) &
               (g["num_pts"] != 0 if "num_pts" in g else True)) for g in G]
    if racks:                                           # bicycles / motorcycles centred in a bike rack
        cyc = np.array([NUSCENES_NAME.get(n, n) in ("bicycle", "motorcycle") for n in class_names])
        P = [_keep(p, ~(cyc[p["labels"]] & in_boxes(p["boxes"][:, :3], r))) for p, r in zip(P, racks)]
        G = [_keep(g, ~(cyc[g["labels"]] & in_boxes(g["boxes"][:, :3], r))) for g, r in zip(G, racks)]
    return P, G


def matrix_to_quat(r):
    """(3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0. P[i, j] = 4 q_i q_j; the row of
    the largest diagonal entry gives q without cancellation."""
    p = np.array([[1 + r[0, 0] + r[1, 1] + r[2, 2], r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]],
                  [r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]],
                  [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]],
                  [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 - r[0, 0] - r[1, 1] + r[2, 2]]])
    k = int(np.argmax(np.diag(p)))
    q = p[k] / (2 * math.sqrt(p[k, k]))
    return q if q[0] >= 0 else -q


def nuscenes_submission(preds, sample_tokens, ego_to_global, class_names, meta):
    """Predictions (ego frame, as evaluate_detections') -> a nuScenes detection submission dict:
    {"meta": meta, "results": {sample_token: [box, ...]}}, each box in the GLOBAL frame: translation
    (x, y, z centre), size (w, l, h), rotation (w, x, y, z quaternion), velocity (vx, vy), detection_name,
    detection_score, attribute_name (the predicted one; '' where there is none or the class has none: the
    devkit then counts it wrong, as evaluate_detections). ego_to_global: per sample (4, 4) global_from_ego."""
    if not len(preds) == len(sample_tokens) == len(ego_to_global):
        raise ValueError(f"preds, sample_tokens, ego_to_global: expected one per sample, got "
                         f"{len(preds)}, {len(sample_tokens)}, {len(ego_to_global)}")
    results = {}
    for p, tok, T in zip(_normalise(preds, "preds", len(class_names), ("boxes", "scores", "labels")),
                         sample_tokens, ego_to_global):
        T = _np(T).astype(np.float64)
        boxes = []
        for b, s, c, a in zip(p["boxes"], p["scores"], p["labels"], p["attributes"]):
            name = class_names[c]
            allowed = CLASS_ATTRIBUTES[NUSCENES_NAME.get(name, name)]
            attr = ATTRIBUTE_NAMES[a] if a >= 0 and ATTRIBUTE_NAMES[a] in allowed else ""
            cy, sy = math.cos(b[6]), math.sin(b[6])
            rot = T[:3, :3] @ np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
            boxes.append({"sample_token": tok, "translation": (T[:3, :3] @ b[:3] + T[:3, 3]).tolist(),
                          "size": [float(b[4]), float(b[3]), float(b[5])],
                          "rotation": [float(v) for v in matrix_to_quat(rot)],
                          "velocity": (T[:3, :3] @ [b[7], b[8], 0.0])[:2].tolist(), "detection_name": NUSCENES_NAME.get(name, name),
                          "detection_score": float(s), "attribute_name": attr})
        results[tok] = boxes
    return {"meta": meta, "results": results}
