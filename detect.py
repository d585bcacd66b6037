"""Downstream BEV 3D detection on B_t^fused: a CenterPoint-style head, its targets, loss, decoding,
nuScenes-style metrics, finetuning from a CRISP pretraining checkpoint and the label-efficiency
experiment in miniature.

    batch --> CRISP.backbone (camera + radar + BEV encoder; no decoder, never LiDAR) --> B_t^fused (B, C, H, W)
          --> CenterHead --> heatmap (B, n_cls, H, W), offset 2, z 1, size 3 (log l, w, h), rot 2 (sin, cos), vel 2
          --> decode: sigmoid, 3x3 max-pool peaks, top-k --> boxes (K, 9) = x, y, z, l, w, h, yaw, vx, vy

Frames and units follow data.py: boxes in the current ego frame (x forward, y left, z up), metres,
radians, m/s (absolute velocity rotated into the ego frame). Grid convention of bev.py: column w along x,
row h along y, cell centre x = x_min + (w + 0.5) * dx; a box centre is encoded as its cell (w, h) plus a
sub-cell offset, x = x_min + (w + 0.5 + offset_x) * dx.

Entry points for train.py: `train_detector`, `evaluate_detector`, `label_efficiency`.
"""
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from crisp import CRISP, CRISPConfig, param_count
from data import CLASSES, collate
from train import batch_indices, lr_at, to_device   # the same batch order and schedule as pretraining

HM_BIAS = -2.19          # CenterPoint: sigmoid(-2.19) ~ 0.1 initial foreground probability
REG_DIMS = {"offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2}
# L1 weights per regression term, CenterPoint's code weights (1 for every box term, 0.2 for velocity:
# velocity is the noisiest target and would otherwise dominate early training), times an overall 0.25.
REG_WEIGHTS = {"offset": 1.0, "z": 1.0, "size": 1.0, "rot": 1.0, "vel": 0.2}
REG_LOSS_WEIGHT = 0.25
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
    (sin, cos) of yaw, vel (B, 2, H, W) (vx, vy) m/s.
    """

    def __init__(self, dim, n_classes, head_dim=64, hm_bias=HM_BIAS):
        super().__init__()
        self.n_classes = n_classes
        self.shared = _conv_bn_relu(dim, head_dim)
        outs = {"heatmap": n_classes, **REG_DIMS}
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


def detection_targets(boxes, labels, pc_range, bev_hw, n_classes, min_radius=1, min_overlap=0.1):
    """CenterPoint targets for a batch.

    boxes: list (B) of (K_b, 9) x, y, z, l, w, h, yaw, vx, vy in the ego frame; labels: list (B) of (K_b,).
    Returns dict: heatmap (B, n_classes, H, W) in [0, 1] (a Gaussian per box at its centre cell, peak 1,
    radius max(min_radius, floor(gaussian_radius(l, w in cells))), sigma = (2 r + 1) / 6, square window,
    max over boxes of a class); ind (B, M) flat centre index h * W + w; mask (B, M) bool (real box, centre
    inside the grid); cls (B, M); and the regression targets of encode_boxes padded to (B, M, d).
    M = the largest K_b (at least 1)."""
    if len(boxes) != len(labels):
        raise ValueError(f"boxes and labels: expected lists of the same length B, got {len(boxes)} and {len(labels)}")
    H, W = bev_hw
    B, M = len(boxes), max([1] + [len(b) for b in boxes])
    dev = boxes[0].device if B else torch.device("cpu")
    dx, dy = _cell_size(pc_range, bev_hw)
    out = {"heatmap": torch.zeros(B, n_classes, H, W, device=dev), "ind": torch.zeros(B, M, dtype=torch.long, device=dev),
           "mask": torch.zeros(B, M, dtype=torch.bool, device=dev), "cls": torch.zeros(B, M, dtype=torch.long, device=dev)}
    out.update({k: torch.zeros(B, M, d, device=dev) for k, d in REG_DIMS.items()})
    ww, hh = torch.arange(W, device=dev).float(), torch.arange(H, device=dev).float()
    for b, (bx, lab) in enumerate(zip(boxes, labels)):
        if bx.dim() != 2 or bx.shape[1] != 9 or lab.shape != bx.shape[:1]:
            raise ValueError(f"sample {b}: expected boxes (K, 9) and labels (K,), got {tuple(bx.shape)}, {tuple(lab.shape)}")
        if len(bx) == 0:
            continue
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


def detection_loss(pred, targets, reg_weights=None, reg_loss_weight=REG_LOSS_WEIGHT):
    """Focal heatmap loss + weighted L1 regression at the centre cells, both normalised by the number of
    objects in the batch. Returns dict(hm, reg, loss, and reg_<term> per regression term)."""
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
    out["loss"] = out["hm"] + reg_loss_weight * reg
    return out


# --------------------------------------------------------------------------- decoding

@torch.no_grad()
def decode(pred, pc_range, score_thresh=0.1, top_k=100):
    """Head outputs -> per sample dict(boxes (K, 9) x, y, z, l, w, h, yaw, vx, vy, scores (K,), labels (K,)),
    sorted by score. Peaks = cells equal to the 3x3 max-pool of the sigmoid heatmap (CenterPoint's
    NMS-free decoding), best top_k over classes and cells, then score >= score_thresh."""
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
    out = []
    for b in range(B):
        keep = scores[b] >= score_thresh
        out.append({"boxes": boxes[b, keep], "scores": scores[b, keep], "labels": cls[b, keep]})
    return out


# --------------------------------------------------------------------------- the detector

class CRISPDetector(nn.Module):
    """CRISP backbone (camera branch, radar encoder, BEV encoder; no decoder) + CenterHead.
    forward(batch) -> head outputs on B_t^fused; LiDAR is never read (the batch may omit it)."""

    def __init__(self, cfg: CRISPConfig, n_classes=len(CLASSES), head_dim=64):
        super().__init__()
        self.cfg = cfg
        self.crisp = CRISP(cfg, with_decoder=False)
        self.head = CenterHead(cfg.dim, n_classes, head_dim)

    def forward(self, batch):
        return self.head(self.crisp.backbone(batch))

    def loss(self, batch, pred=None):
        pred = self(batch) if pred is None else pred
        t = detection_targets(batch["boxes"], batch["labels"], self.cfg.pc_range, (self.cfg.bev_h, self.cfg.bev_w),
                              self.head.n_classes)
        return detection_loss(pred, t)

    @torch.no_grad()
    def predict(self, batch, score_thresh=0.05, top_k=100):
        return decode(self(batch), self.cfg.pc_range, score_thresh, top_k)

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


# --------------------------------------------------------------------------- nuScenes-style metrics

def _np(x):
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def _yaw_diff(a, b):
    """Smallest absolute angle between yaws, in [0, pi]."""
    d = np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)
    return np.minimum(d, 2 * np.pi - d)


def _scale_iou(sa, sb):
    """IoU of boxes with sizes sa, sb (N, 3) aligned at the same centre and orientation."""
    inter = np.prod(np.minimum(sa, sb), 1)
    return inter / (np.prod(sa, 1) + np.prod(sb, 1) - inter)


N_RECALL = 101           # recall sampled at 0, 0.01, ..., 1 (nuScenes)
MIN_RECALL = MIN_PRECISION = 0.1
TP_THRESHOLD = 2.0       # true-positive errors are measured at the 2 m matching threshold (nuScenes)


def _match(pred_xy, gt_xy, order, thr):
    """Greedy matching of one sample and class: predictions in score order take the nearest unmatched
    GT with BEV centre distance < thr. Returns the matched GT index per prediction (-1 = false positive)."""
    match = np.full(len(pred_xy), -1)
    if len(gt_xy) == 0:
        return match
    dist = np.linalg.norm(pred_xy[:, None] - gt_xy[None], axis=-1)        # (P, G)
    taken = np.zeros(len(gt_xy), bool)
    for p in order:
        d = np.where(taken, np.inf, dist[p])
        j = int(d.argmin())
        if d[j] < thr:
            match[p], taken[j] = j, True
    return match


def _recall_curve(tp, n_gt):
    """tp (P,) bool in score order -> precision, recall (P,)."""
    ctp, cfp = np.cumsum(tp), np.cumsum(~tp)
    return ctp / np.maximum(ctp + cfp, 1), ctp / n_gt


def _average_precision(tp, n_gt):
    """Interpolated precision (the monotone envelope max_{r' >= r} p(r'), as VOC/COCO; nuScenes
    interpolates linearly, which differs only where precision rises with recall) at recall
    0, 0.01, ..., 1 (0 beyond the highest recall reached); nuScenes' convention then drops the recall
    bins <= MIN_RECALL, subtracts MIN_PRECISION (floored at 0) and rescales by 1 / (1 - MIN_PRECISION)."""
    if len(tp) == 0:
        return 0.0
    prec, rec = _recall_curve(tp, n_gt)
    env = np.maximum.accumulate(prec[::-1])[::-1]
    r = np.linspace(0, 1, N_RECALL)
    i = np.searchsorted(rec, r - 1e-12, side="left")                      # first prediction reaching recall r
    p = np.where(i < len(rec), env[np.minimum(i, len(rec) - 1)], 0.0)
    p = p[round(100 * MIN_RECALL) + 1:]
    return float(np.clip(p - MIN_PRECISION, 0, None).mean() / (1 - MIN_PRECISION))


def _tp_error(tp, err, n_gt):
    """nuScenes-style TP error of one class: the running mean of the error over the true positives (score
    order), read at each recall bin from MIN_RECALL to the highest recall reached, averaged; 1 when the
    recall never exceeds MIN_RECALL (nuScenes' convention)."""
    if tp.sum() == 0:
        return 1.0
    rec_tp = np.cumsum(tp)[tp] / n_gt                                      # recall at each TP
    run = np.cumsum(err) / np.arange(1, len(err) + 1)                      # running mean over TPs
    r = np.linspace(0, 1, N_RECALL)
    first, last = round(100 * MIN_RECALL) + 1, int(np.floor(100 * rec_tp[-1] + 1e-9))
    if last < first:
        return 1.0
    i = np.searchsorted(rec_tp, r[first:last + 1] - 1e-12, side="left")
    return float(run[np.minimum(i, len(run) - 1)].mean())


def evaluate_detections(preds, gts, thresholds=(0.5, 1.0, 2.0, 4.0), class_names=CLASSES):
    """nuScenes-style detection metrics.

    preds: list (N samples) of dict(boxes (K, 9), scores (K,), labels (K,)); gts: list (N) of
    dict(boxes (G, 9), labels (G,)); boxes as in data.py (ego frame, m, rad, m/s).
    Per class, predictions are matched to GT by BEV centre distance, greedily in score order (all
    samples pooled for the PR curve). AP per class and threshold: see _average_precision; mAP = mean
    over classes and thresholds. TP errors at the 2 m threshold (see _tp_error): ATE = BEV centre
    distance (m), ASE = 1 - IoU of the sizes aligned at one centre and yaw, AOE = smallest yaw
    difference (rad, full 2 pi period for every synthetic class), AVE = L2 velocity error (m/s).
    NDS-style summary, without attribute error (no attributes in the synthetic world):
        NDS = (5 mAP + sum over ATE, ASE, AOE, AVE of (1 - min(1, mTP))) / 9.
    Classes without GT in the evaluation set are excluded from every mean (reported as None).
    Returns dict(mAP, mATE, mASE, mAOE, mAVE, NDS, AP {class: {thr: AP}}, per_class {class: {...}}, n_gt)."""
    if len(preds) != len(gts):
        raise ValueError(f"preds and gts: expected one entry per sample, got {len(preds)} and {len(gts)}")
    thresholds = tuple(float(t) for t in thresholds)
    if TP_THRESHOLD not in thresholds:
        raise ValueError(f"thresholds must include the TP-error threshold {TP_THRESHOLD} m, got {thresholds}")
    P = [{k: _np(p[k]) for k in ("boxes", "scores", "labels")} for p in preds]
    G = [{k: _np(g[k]) for k in ("boxes", "labels")} for g in gts]
    res = {"AP": {}, "per_class": {}, "n_gt": {}}
    for c, name in enumerate(class_names):
        n_gt = int(sum((g["labels"] == c).sum() for g in G))
        res["n_gt"][name] = n_gt
        if n_gt == 0:
            res["AP"][name], res["per_class"][name] = None, None
            continue
        scores, tp = [], {t: [] for t in thresholds}
        errs = {k: [] for k in ("ATE", "ASE", "AOE", "AVE")}
        for p, g in zip(P, G):
            pm, gm = p["labels"] == c, g["labels"] == c
            pb, gb, ps = p["boxes"][pm].reshape(-1, 9), g["boxes"][gm].reshape(-1, 9), p["scores"][pm]
            order = np.argsort(-ps, kind="stable")
            scores.append(ps)
            for t in thresholds:
                m = _match(pb[:, :2], gb[:, :2], order, t)
                tp[t].append(m >= 0)
                if t == TP_THRESHOLD:                                       # errors per prediction (TPs only used)
                    q, gg = pb, gb[np.maximum(m, 0)] if len(gb) else np.zeros_like(pb)
                    errs["ATE"].append(np.linalg.norm(q[:, :2] - gg[:, :2], axis=1))
                    errs["ASE"].append(1 - _scale_iou(q[:, 3:6], gg[:, 3:6]))
                    errs["AOE"].append(_yaw_diff(q[:, 6], gg[:, 6]))
                    errs["AVE"].append(np.linalg.norm(q[:, 7:9] - gg[:, 7:9], axis=1))
        order = np.argsort(-np.concatenate(scores), kind="stable")         # pooled score order
        ap = {t: _average_precision(np.concatenate(tp[t])[order], n_gt) for t in thresholds}
        tp2 = np.concatenate(tp[TP_THRESHOLD])[order]
        tp_err = {k: _tp_error(tp2, np.concatenate(v)[order][tp2], n_gt) for k, v in errs.items()}
        res["AP"][name] = {str(t): ap[t] for t in thresholds}
        res["per_class"][name] = {"AP": float(np.mean(list(ap.values()))), **tp_err}
    present = [v for v in res["per_class"].values() if v is not None]
    if not present:
        raise ValueError("evaluate_detections: no ground-truth box of any class in the evaluation set")
    res["mAP"] = float(np.mean([v["AP"] for v in present]))
    for k in ("ATE", "ASE", "AOE", "AVE"):
        res[f"m{k}"] = float(np.mean([v[k] for v in present]))
    res["NDS"] = float((5 * res["mAP"] + sum(1 - min(1.0, res[f"m{k}"]) for k in ("ATE", "ASE", "AOE", "AVE"))) / 9)
    return res


# --------------------------------------------------------------------------- finetuning

def _without_lidar(batch):
    """The detector's inputs: LiDAR and future poses are dropped, so finetuning and evaluation provably
    never see them."""
    return {k: v for k, v in batch.items() if k not in ("lidar_points", "lidar_origin", "fut_cur_to_prev")}


def train_detector(cfg, tc, pool, val_pool, init="", label_fraction=1.0, log=print, backbone_lr_mult=1.0,
                   name=None, class_names=CLASSES):
    """Finetune CRISPDetector for tc.steps steps (AdamW, tc.lr with train.py's warm-up + cosine schedule,
    tc.weight_decay, tc.grad_clip, tc.batch_size), then evaluate on val_pool.

    label_fraction f: only the first round(f * len(pool)) scenes are labelled and used, so smaller
    fractions are subsets of larger ones; the step count is the same for every f. Batches come from
    batch_indices over the labelled subset, and the model is built after torch.manual_seed(tc.seed), so a
    run is deterministic and scratch / pretrained runs share the head's initialisation.
    init: a pretraining checkpoint ("" = scratch). backbone_lr_mult: lr multiplier of the backbone
    parameters (the new head always gets 1). pool / val_pool: anything indexable by int that yields
    samples (a list of rendered scenes, a dataset). class_names: the label set (data.CLASSES).
    Single process, fp32 (no DDP / autocast).
    Returns (model, result) with result = dict(task, metrics (evaluate_detections), label_fraction, init,
    labelled_scenes, steps, backbone_lr_mult, train_seconds, load)."""
    if not 0 < label_fraction <= 1:
        raise ValueError(f"label_fraction: expected 0 < f <= 1, got {label_fraction}")
    n_lab = max(1, round(label_fraction * len(pool)))                  # scenes 0 .. n_lab - 1 are labelled
    name = name or f"detect {'pretrained' if init else 'scratch'} f={label_fraction:g}"
    device = torch.device(tc.device)
    torch.manual_seed(tc.seed)
    model = CRISPDetector(cfg, n_classes=len(class_names))
    load = None
    if init:
        load = model.load_pretrained(init)
        load.pop("loaded_keys")
        log(f"[{name}] loaded {load['loaded']} backbone tensors from {init}; skipped {load['skipped_decoder']} "
            f"decoder and {load['skipped_other']} other tensors"
            + (f"; input settings differ: {load['input_differences']}" if load["input_differences"] else ""))
    model.to(device)
    groups = [{"params": list(model.crisp.parameters()), "lr_mult": backbone_lr_mult},
              {"params": list(model.head.parameters()), "lr_mult": 1.0}]
    opt = torch.optim.AdamW(groups, lr=tc.lr, weight_decay=tc.weight_decay)
    log(f"[{name}] {param_count(model) / 1e6:.2f} M parameters, {tc.steps} steps x batch {tc.batch_size} "
        f"on {n_lab}/{len(pool)} labelled scenes, backbone lr x {backbone_lr_mult:g}")
    model.train()
    t0 = time.time()
    for step in range(tc.steps):
        f = lr_at(step, tc) / tc.lr
        for g in opt.param_groups:
            g["lr"] = tc.lr * g["lr_mult"] * f
        idx = batch_indices(n_lab, tc.batch_size, tc.seed, step)
        terms = {}
        for micro in range(tc.grad_accum):
            batch = to_device(_without_lidar(collate([pool[i] for i in idx[micro::tc.grad_accum]])), device)
            out = model.loss(batch)
            (out["loss"] / tc.grad_accum).backward()
            for k, v in out.items():
                terms[k] = terms.get(k, 0.0) + float(v.detach()) / tc.grad_accum
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if step % tc.log_every == 0 or step == tc.steps - 1:
            ms = 1000 * (time.time() - t0) / (step + 1)
            log(f"[{name}] step {step:4d} | loss {terms['loss']:.4f} | hm {terms['hm']:.3f} reg {terms['reg']:.3f} "
                f"(vel {terms['reg_vel']:.3f}) | lr {tc.lr * f:.2e} | {ms:.0f} ms/step")
    train_s = time.time() - t0
    metrics = evaluate_detector(model, val_pool, cfg, log, batch_size=tc.batch_size, class_names=class_names)
    return model, {"task": "detect", "metrics": metrics, "label_fraction": label_fraction, "init": init or None,
                   "labelled_scenes": n_lab, "steps": tc.steps, "backbone_lr_mult": backbone_lr_mult,
                   "train_seconds": train_s, "load": load}


@torch.no_grad()
def evaluate_detector(model, val_pool, cfg, log=print, batch_size=4, score_thresh=0.05, top_k=100,
                      class_names=CLASSES):
    """Decode the detector on held-out scenes (score >= score_thresh, at most top_k per scene) and score
    with evaluate_detections; logs a summary line and returns the metrics dict."""
    model.eval()
    device = next(model.parameters()).device
    preds, gts = [], []
    t0 = time.time()
    for s in range(0, len(val_pool), batch_size):
        batch = _without_lidar(collate([val_pool[i] for i in range(s, min(s + batch_size, len(val_pool)))]))
        preds += [{k: v.cpu() for k, v in p.items()} for p in
                  model.predict(to_device(batch, device), score_thresh, top_k)]
        gts += [{"boxes": b, "labels": l} for b, l in zip(batch["boxes"], batch["labels"])]
    m = evaluate_detections(preds, gts, class_names=class_names)
    log(f"evaluated detection on {len(val_pool)} held-out scenes in {time.time() - t0:.1f} s: mAP {m['mAP']:.4f} "
        f"mATE {m['mATE']:.3f} mASE {m['mASE']:.3f} mAOE {m['mAOE']:.3f} mAVE {m['mAVE']:.3f} NDS {m['NDS']:.4f}")
    model.train()
    return m


def label_efficiency(cfg, tc, pool, val_pool, ckpt, log=print, fractions=(0.25, 0.5, 1.0), backbone_lr_mult=1.0,
                     class_names=CLASSES):
    """Scratch vs CRISP-pretrained initialisation at each label fraction, tc.steps steps each (same seed,
    same batches, same head initialisation). backbone_lr_mult applies to the pretrained runs only (a
    randomly initialised backbone has nothing to preserve; scratch always uses 1). Prints the table and
    returns dict(task, init, steps, backbone_lr_mult, fractions, rows {f: {scratch: ..., pretrained: ...}})."""
    rows = {}
    for f in fractions:
        rows[f] = {}
        for init_name, init, mult in (("scratch", "", 1.0), ("pretrained", ckpt, backbone_lr_mult)):
            _, r = train_detector(cfg, tc, pool, val_pool, init, f, log, mult, class_names=class_names)
            m = r["metrics"]
            rows[f][init_name] = {k: m[k] for k in ("mAP", "mATE", "mASE", "mAOE", "mAVE", "NDS")}
            rows[f][init_name]["labelled_scenes"] = r["labelled_scenes"]
    head = f"{'labels':>14s} | {'scratch mAP':>11s} {'mAVE':>6s} {'NDS':>6s} | {'CRISP mAP':>11s} {'mAVE':>6s} {'NDS':>6s}"
    log(f"Label efficiency: {tc.steps} finetuning steps x batch {tc.batch_size} each, {len(val_pool)} held-out "
        f"scenes; CRISP = init from {ckpt}, backbone lr x {backbone_lr_mult:g}")
    log(head)
    log("-" * len(head))
    for f, r in rows.items():
        s, p = r["scratch"], r["pretrained"]
        log(f"{f:>5g} ({s['labelled_scenes']:3d} sc) | {s['mAP']:11.4f} {s['mAVE']:6.3f} {s['NDS']:6.4f} | "
            f"{p['mAP']:11.4f} {p['mAVE']:6.3f} {p['NDS']:6.4f}")
    return {"task": "detect_label_efficiency", "init": ckpt, "steps": tc.steps, "backbone_lr_mult": backbone_lr_mult,
            "fractions": list(fractions), "rows": {str(f): r for f, r in rows.items()}}
