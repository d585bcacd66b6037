"""Future instance occupancy: UniAD's OccFormer task in miniature, its targets, loss, decoding, a
constant-velocity baseline and UniAD's metrics (IoU and VPQ, near and far).

    bev (B, C, H, W), agent_feat (B, A, C) (detect.bev_at at each track's centre), agent_pos (B, A, 2) (grid_pos)
        --> OccHead --> mask logits (B, A, F, Ho, Wo), F = OCC_FRAMES (the current frame + 4 future, 0 to 2 s)
        --> decode_occupancy: sigmoid x track score, max over agents > 0.1, argmax agent's id --> (F, Ho, Wo)
        --> OccMetrics: IoU and VPQ in percent over the near (central 30 %) and far (whole grid) regions

Instance maps are int64 (F, H, W): a vehicle's instance id (>= 0, stable over frames) in the cells of its
footprint, -1 where empty (UniAD uses 0 for empty and ids from 1). Grid convention of targets.py: row = y,
column = x over pc_range, cell (r, c) centred at (x_min + (c + 1/2) dx, y_min + (r + 1/2) dy).
"""
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from targets import OCC_FRAMES, rasterize_polygons

OCC_THRESH = 0.1          # UniAD test_seg_thresh (cfg2:396): occupied where max_a sigmoid x score > 0.1
MATCH_IOU = 0.5           # VPQ: a predicted and a GT instance match when their IoU > 0.5 (metrics.py:187)
NEAR_FRAC = 0.3           # UniAD's near region: cells 70:130 of 200 per axis (test.py:63)
MASK_WEIGHT = 5.0         # UniAD loss_mask (FieryBinarySegmentationLoss) loss_weight 5.0 (cfg2:376-383)
DICE_WEIGHT = 1.0         # UniAD loss_dice (DiceLossWithMasks) loss_weight 1.0, naive dice, eps 1.0 (cfg2:384-392)
DICE_EPS = 1.0
TOP_K_RATIO = 0.25        # UniAD's mask loss keeps the 25 % hardest pixels per (agent, frame)
FUTURE_DISCOUNT = 0.95    # and weights frame f by 0.95^f (occflow_loss.py:52-61)
MASK_BIAS = -2.19         # ours: sigmoid(-2.19) ~ 0.1 initial occupancy probability


# --------------------------------------------------------------------------- targets

def _check_frames(occ_boxes, occ_ids):
    if len(occ_boxes) != len(occ_ids):
        raise ValueError(f"occupancy: expected as many id arrays as box frames, got {len(occ_ids)} and "
                         f"{len(occ_boxes)}")
    out = []
    for f, (b, i) in enumerate(zip(occ_boxes, occ_ids)):
        b, i = np.asarray(b, np.float64), np.asarray(i)
        b = b.reshape(0, 7) if b.size == 0 else b
        if b.ndim != 2 or b.shape[1] < 7 or i.shape != (len(b),) or not np.isfinite(b).all():
            raise ValueError(f"occupancy frame {f}: expected finite boxes (K, 7) x, y, z, l, w, h, yaw and ids "
                             f"(K,), got {b.shape} and {i.shape}")
        if len(i) and (not np.issubdtype(i.dtype, np.integer) or i.min() < 0):
            raise ValueError(f"occupancy frame {f}: expected integer instance ids >= 0, got {i}")
        out.append((b, i.astype(np.int64)))
    return out


def box_corners(boxes):
    """boxes (K, >= 7) x, y, z, l, w, h, yaw -> footprint corners (K, 4, 2), in order around the box:
    centre + R(yaw) (+-l/2 along the heading, +-w/2 across it)."""
    x, y, l, w, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    u = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64) / 2            # (4, 2)
    dx, dy = u[None, :, 0] * l[:, None], u[None, :, 1] * w[:, None]                # (K, 4)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([x[:, None] + c * dx - s * dy, y[:, None] + s * dx + c * dy], -1)


def instance_map(occ_boxes, occ_ids, pc_range, hw):
    """Frames of vehicle boxes -> int64 (F, H, W): each box's filled footprint (targets.rasterize_polygons, the
    cv2.fillPoly of UniAD's occflow_label.py:146-158) holds its id, -1 elsewhere. Boxes are drawn in the given
    order, so where footprints overlap the later box wins, as UniAD fills them one after the other."""
    frames = _check_frames(occ_boxes, occ_ids)
    out = np.full((len(frames),) + tuple(hw), -1, np.int64)
    for f, (b, ids) in enumerate(frames):
        for corners, k in zip(box_corners(b), ids):
            out[f][rasterize_polygons([corners], pc_range, hw)] = k
    return out


def agent_masks(occ_boxes, occ_ids, agent_ids, pc_range, hw):
    """Each agent's GT occupancy: bool (A, F, H, W), instance_map == the agent's id (UniAD's target
    ins_seg_targets == ins_id, occ_head.py:364: cells a later box covers are that box's). Empty in the frames
    where the id is absent, and everywhere for an id < 0 (an agent without GT)."""
    agent_ids = np.asarray(agent_ids)
    if agent_ids.ndim != 1 or (len(agent_ids) and not np.issubdtype(agent_ids.dtype, np.integer)):
        raise ValueError(f"agent_masks: expected integer agent ids (A,), got {agent_ids.shape} {agent_ids.dtype}")
    inst = instance_map(occ_boxes, occ_ids, pc_range, hw)                          # (F, H, W)
    return (inst[None] == agent_ids[:, None, None, None]) & (agent_ids[:, None, None, None] >= 0)


def cv_occupancy(boxes, ids, n_frames, dt, pc_range, hw):
    """Constant-velocity baseline: boxes (K, 9) x, y, z, l, w, h, yaw, vx, vy (vehicles, current frame), ids
    (K,) -> int64 (n_frames, H, W): frame f has every box moved by (vx, vy) f dt, yaw kept, rasterised as
    instance_map draws it."""
    boxes = np.asarray(boxes, np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 9 or not np.isfinite(boxes).all():
        raise ValueError(f"cv_occupancy: expected finite boxes (K, 9), got {boxes.shape}")
    if n_frames < 1 or not dt > 0:
        raise ValueError(f"cv_occupancy: expected n_frames >= 1 and dt > 0, got {n_frames} and {dt}")
    frames = []
    for f in range(n_frames):
        b = boxes[:, :7].copy()
        b[:, :2] += boxes[:, 7:9] * f * dt                                         # x + v f dt
        frames.append(b)
    return instance_map(frames, [ids] * n_frames, pc_range, hw)


# --------------------------------------------------------------------------- head

def grid_pos(xy, pc_range):
    """Ego-frame points (..., 2) metres -> grid coordinates in [-1, 1] (x along columns, y along rows, -1 and
    1 at the grid's outer edges: grid_sample's align_corners=False, as detect.bev_at reads them)."""
    x0, y0, _, x1, y1, _ = pc_range
    lo, span = xy.new_tensor([x0, y0]), xy.new_tensor([x1 - x0, y1 - y0])
    return 2 * (xy - lo) / span - 1


def fourier(u, n_freq):
    """u (..., 2) in [-1, 1] -> (..., 4 n_freq): sin, cos of pi 2^k u, k < n_freq. A dot product of two such
    codes is a sum of cos(pi 2^k (u - u')), a bump at u = u': what lets a query-pixel product localise."""
    w = math.pi * 2.0 ** torch.arange(n_freq, dtype=u.dtype, device=u.device)      # (n_freq,)
    a = (u[..., None] * w).flatten(-2)                                             # (..., 2 n_freq)
    return torch.cat([a.sin(), a.cos()], -1)


def _mlp(c_in, hidden, c_out):
    return nn.Sequential(nn.Linear(c_in, hidden), nn.ReLU(True), nn.Linear(hidden, c_out))


def _conv_bn_relu(c_in, c_out):
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(True))


class OccHead(nn.Module):
    """OccFormer in miniature (UniAD occ_head.py:198-269): masks as query-pixel dot products, as Mask2Former.

    pixels: conv3x3 on the BEV -> one residual conv3x3 block per frame, each on the last frame's state (as
            OccFormer's future blocks, :215-255) -> bilinear resize to out_hw -> with the pixel's Fourier
            position code, conv1x1 -> pixel embeddings (B, F, hidden, Ho, Wo);
    agents: MLP of [agent_feat, Fourier code of agent_pos, and with motion_dim the motion query] (UniAD's
            merge_queries fuses the track query, its position query and the motion head's mode queries, each
            mode through Linear-LayerNorm-ReLU and max-pooled over the modes, :271-283) -> one MLP per frame on
            that query (temporal_mlps, :221) -> a shared output MLP (query_to_occ_feat, :264) -> embeddings
            (B, A, F, hidden);
    mask logit[b, a, f] = <agent embed[b, a, f], pixel embed[b, f]> + bias  (:267, einsum bqc,bchw).

    forward(agent_feat (B, A, dim), bev (B, dim, H, W), agent_pos (B, A, 2) or per frame (B, A, F, 2),
    motion_query (B, A, K, motion_dim) if motion_dim else None) -> (B, A, F, Ho, Wo).
    agent_pos: the agents' centres in grid coordinates (grid_pos), now (B, A, 2: the same in every frame) or
    in each frame (B, A, F, 2: CRISPStack passes the motion head's best mode). Required: the BEV feature at an
    agent does not say where the agent is, so without it every agent's mask would be placed alike. The query
    reads frame 0's; frame f's embedding adds a linear map of frame f's Fourier code (frame_pos, zero at
    initialisation: the head starts static). motion_query: the motion head's final mode embeddings
    (MotionHead's "query"): what the agent will do, which the future frames' masks need.
    """

    def __init__(self, dim, out_hw, n_frames=OCC_FRAMES, hidden=32, n_freq=5, motion_dim=0):
        super().__init__()
        if len(out_hw) != 2 or min(out_hw) < 1 or n_frames < 1:
            raise ValueError(f"OccHead: expected out_hw (Ho, Wo) >= 1 and n_frames >= 1, got {out_hw}, {n_frames}")
        self.dim, self.out_hw, self.n_frames, self.n_freq = dim, tuple(int(s) for s in out_hw), n_frames, n_freq
        self.base = _conv_bn_relu(dim, hidden)
        self.blocks = nn.ModuleList([_conv_bn_relu(hidden, hidden) for _ in range(n_frames)])
        self.pixel = nn.Conv2d(hidden + 4 * n_freq, hidden, 1)
        self.motion_dim = motion_dim
        if motion_dim:
            self.mode_fuser = nn.Sequential(nn.Linear(motion_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(True))
        self.query = _mlp(dim + 4 * n_freq + (hidden if motion_dim else 0), hidden, hidden)
        self.frame_pos = nn.Linear(4 * n_freq, hidden)
        nn.init.zeros_(self.frame_pos.weight)
        nn.init.zeros_(self.frame_pos.bias)
        self.temporal = nn.ModuleList([_mlp(hidden, hidden, hidden) for _ in range(n_frames)])
        self.embed = _mlp(hidden, hidden, hidden)
        self.bias = nn.Parameter(torch.tensor(MASK_BIAS))
        Ho, Wo = self.out_hw
        ys, xs = torch.meshgrid((2 * torch.arange(Ho) + 1) / Ho - 1, (2 * torch.arange(Wo) + 1) / Wo - 1,
                                indexing="ij")
        self.register_buffer("pix_code", fourier(torch.stack([xs, ys], -1), n_freq).permute(2, 0, 1),
                             persistent=False)                                     # (4 n_freq, Ho, Wo)

    def forward(self, agent_feat, bev, agent_pos, motion_query=None):
        B, A = agent_feat.shape[:2]
        if bev.dim() != 4 or bev.shape[1] != self.dim or agent_feat.shape != (bev.shape[0], A, self.dim):
            raise ValueError(f"OccHead: expected agent_feat (B, A, {self.dim}) and bev (B, {self.dim}, H, W), got "
                             f"{tuple(agent_feat.shape)} and {tuple(bev.shape)}")
        if torch.is_tensor(agent_pos) and agent_pos.shape == (B, A, 2):
            agent_pos = agent_pos[:, :, None].expand(B, A, self.n_frames, 2)
        if not torch.is_tensor(agent_pos) or agent_pos.shape != (B, A, self.n_frames, 2):
            raise ValueError(f"OccHead: expected agent_pos (B, A, 2) = ({B}, {A}, 2) or per frame ({B}, {A}, "
                             f"{self.n_frames}, 2), got "
                             f"{tuple(agent_pos.shape) if torch.is_tensor(agent_pos) else type(agent_pos).__name__}")
        if (motion_query is None) != (self.motion_dim == 0) or (motion_query is not None and (
                motion_query.dim() != 4 or motion_query.shape[:2] != (B, A) or motion_query.shape[3] != self.motion_dim)):
            raise ValueError(f"OccHead: motion_dim = {self.motion_dim}: expected motion_query "
                             f"{'None' if self.motion_dim == 0 else f'({B}, {A}, K, {self.motion_dim})'}, got "
                             f"{None if motion_query is None else tuple(motion_query.shape)}")
        state, states = self.base(bev), []
        for block in self.blocks:
            state = state + block(state)                                           # (B, hidden, H, W)
            states.append(state)
        s = torch.stack(states, 1).flatten(0, 1)                                   # (B F, hidden, H, W)
        s = F.interpolate(s, size=self.out_hw, mode="bilinear", align_corners=False)
        code = self.pix_code.to(s.dtype).expand(len(s), -1, -1, -1)
        pix = self.pixel(torch.cat([s, code], 1)).unflatten(0, (B, self.n_frames))  # (B, F, hidden, Ho, Wo)
        pos_code = fourier(agent_pos.to(agent_feat.dtype), self.n_freq)            # (B, A, F, 4 n_freq)
        parts = [agent_feat, pos_code[:, :, 0]]
        if motion_query is not None:                                               # max over the K modes
            parts.append(self.mode_fuser(motion_query.to(agent_feat.dtype)).amax(2))
        q = self.query(torch.cat(parts, -1))
        at = self.frame_pos(pos_code)                                              # (B, A, F, hidden)
        q = torch.stack([self.embed(t(q) + at[:, :, f]) for f, t in enumerate(self.temporal)], 2)   # (B, A, F, hid)
        return torch.einsum("bafc,bfchw->bafhw", q, pix) + self.bias               # (B, A, F, Ho, Wo)


# --------------------------------------------------------------------------- loss and decoding

def occ_loss(logits, target, agent_mask, frame_valid):
    """UniAD's occupancy mask losses (occ_head.py:376-399, losses/occflow_loss.py), over the real agents
    (agent_mask) of the batch; frames with frame_valid False are zeroed, as UniAD's frame_mask does.

    bce  = mean over agents a, frames f, and the k = int(0.25 H W) largest of 0.95^f BCE(logit, t) valid_f
           (FieryBinarySegmentationLoss, top-k 0.25, discount 0.95; invalid frames count as zeros)
    dice = mean over agents of 1 - (2 sum(p t) + 1) / (sum(p) + sum(t) + 1), sums over the agent's valid
           frames and cells, p = sigmoid(logit) (DiceLossWithMasks, naive dice, eps 1)
    loss = 5 bce + 1 dice;  no agent -> all three are 0 (still attached to the graph).
    """
    if logits.dim() != 5 or target.shape != logits.shape:
        raise ValueError(f"occ_loss: expected logits and target (B, A, F, H, W) of one shape, got "
                         f"{tuple(logits.shape)} and {tuple(target.shape)}")
    B, A, Fr, H, W = logits.shape
    if agent_mask.shape != (B, A) or frame_valid.shape != (B, Fr):
        raise ValueError(f"occ_loss: expected agent_mask (B, A) = ({B}, {A}) and frame_valid (B, F) = ({B}, {Fr}), "
                         f"got {tuple(agent_mask.shape)} and {tuple(frame_valid.shape)}")
    if not torch.isfinite(logits).all():
        raise ValueError("occ_loss: logits contain NaN or inf")
    real = agent_mask.bool()                                                       # (B, A)
    zero = logits.sum() * 0.0
    if not real.any():
        return {"loss": zero, "bce": zero, "dice": zero}
    x, t = logits[real], target[real].to(logits.dtype)                             # (N, F, H, W)
    valid = frame_valid.bool()[:, None].expand(B, A, Fr)[real].to(logits.dtype)    # (N, F)
    disc = FUTURE_DISCOUNT ** torch.arange(Fr, dtype=logits.dtype, device=logits.device)
    bce = F.binary_cross_entropy_with_logits(x, t, reduction="none") * (valid * disc)[..., None, None]
    k = max(1, int(TOP_K_RATIO * H * W))
    bce = bce.flatten(2).topk(k, dim=2).values.mean()
    p = x.sigmoid() * valid[..., None, None]
    t = t * valid[..., None, None]
    d = (2 * (p * t).flatten(1).sum(1) + DICE_EPS) / (p.flatten(1).sum(1) + t.flatten(1).sum(1) + DICE_EPS)
    dice = (1 - d).mean()
    return {"loss": MASK_WEIGHT * bce + DICE_WEIGHT * dice, "bce": bce, "dice": dice}


@torch.no_grad()
def decode_occupancy(logits, scores, ids, thresh=OCC_THRESH):
    """logits (A, F, H, W), track scores (A,), track ids (A,) >= 0 -> int64 (F, H, W) instance map
    (occ_head.py:434-451): prob = sigmoid(logit) x score; a cell is occupied where max_a prob > thresh, and holds
    the id of the argmax agent; -1 elsewhere (and everywhere when A = 0)."""
    if logits.dim() != 4 or scores.shape != logits.shape[:1] or ids.shape != logits.shape[:1]:
        raise ValueError(f"decode_occupancy: expected logits (A, F, H, W), scores (A,) and ids (A,), got "
                         f"{tuple(logits.shape)}, {tuple(scores.shape)} and {tuple(ids.shape)}")
    if len(ids) and (ids.dtype.is_floating_point or ids.min() < 0):
        raise ValueError(f"decode_occupancy: expected integer ids >= 0, got {ids}")
    if not torch.isfinite(logits).all() or not torch.isfinite(scores).all():
        raise ValueError("decode_occupancy: logits or scores contain NaN or inf")
    if len(ids) == 0:
        return torch.full(logits.shape[1:], -1, dtype=torch.long, device=logits.device)
    prob = logits.sigmoid() * scores[:, None, None, None].to(logits.dtype)        # (A, F, H, W)
    best, arg = prob.max(0)                                                        # (F, H, W)
    return torch.where(best > thresh, ids.long()[arg], torch.full_like(arg, -1))


# --------------------------------------------------------------------------- metrics

def near_region(hw, near_frac=NEAR_FRAC):
    """The central region (r0, r1, c0, c1) of a grid: per axis, start = floor((1 - near_frac) side / 2 + 1/2),
    stop = side - start, so it is symmetric. UniAD: 70:130 of 200 (test.py:63); 64 cells -> 22:42 (20 cells)."""
    if not 0.0 < near_frac <= 1.0:
        raise ValueError(f"near_region: expected 0 < near_frac <= 1, got {near_frac}")
    (r0, c0) = (int(math.floor((1 - near_frac) * s / 2 + 0.5)) for s in hw)
    return r0, hw[0] - r0, c0, hw[1] - c0


def _as_instances(x, name):
    x = x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)
    if not np.issubdtype(x.dtype, np.integer) or x.dtype == bool:
        raise ValueError(f"{name}: expected an integer instance map (F, H, W), got dtype {x.dtype}")
    if x.ndim != 3:
        raise ValueError(f"{name}: expected an instance map (F, H, W), got shape {x.shape}")
    if x.size and x.min() < -1:
        raise ValueError(f"{name}: expected ids >= 0 and -1 for empty, got {x.min()}")
    return x.astype(np.int64)


COUNT_KEYS = ("tp", "fp", "fn", "pq_iou", "pq_tp", "pq_fp", "pq_fn")


def occ_counts(pred, gt, region=None):
    """One sample's additive counts: pred, gt int64 (F, H, W) instance maps, region (r0, r1, c0, c1) or None
    (the whole grid); both maps are cropped before matching, as UniAD slices them (test.py:110-115).
    -> dict(tp, fp, fn: occupied-cell counts over frames (metrics.py:36-42, IoU of class 1);
            pq_iou, pq_tp, pq_fp, pq_fn: VPQ's sums over frames (metrics.py:142-228))."""
    pred, gt = _as_instances(pred, "occ pred"), _as_instances(gt, "occ gt")
    if pred.shape != gt.shape:
        raise ValueError(f"occ_counts: expected pred and gt of one shape (F, H, W), got {pred.shape} and {gt.shape}")
    if region is not None:
        r0, r1, c0, c1 = region
        if not (0 <= r0 < r1 <= gt.shape[1] and 0 <= c0 < c1 <= gt.shape[2]):
            raise ValueError(f"occ_counts: expected a region (r0, r1, c0, c1) inside {gt.shape[1:]}, got {region}")
        pred, gt = pred[:, r0:r1, c0:c1], gt[:, r0:r1, c0:c1]
    po, go = pred >= 0, gt >= 0
    out = dict(tp=int((po & go).sum()), fp=int((po & ~go).sum()), fn=int((~po & go).sum()),
               pq_iou=0.0, pq_tp=0, pq_fp=0, pq_fn=0)
    mapping = {}                                                   # GT id -> pred id, afresh per sample (:111)
    for p, g in zip(pred.reshape(len(pred), -1), gt.reshape(len(gt), -1)):
        pu, pa = np.unique(p[p >= 0], return_counts=True)
        gu, ga = np.unique(g[g >= 0], return_counts=True)
        both = (p >= 0) & (g >= 0)
        pairs, inter = np.unique(np.stack([g[both], p[both]], 1), axis=0, return_counts=True)
        pairs = pairs.reshape(-1, 2)
        union = ga[np.searchsorted(gu, pairs[:, 0])] + pa[np.searchsorted(pu, pairs[:, 1])] - inter
        # a match: IoU > 0.5, i.e. 2 inter > union; such matches are one-to-one (metrics.py:183-191)
        hit = 2 * inter > union
        n_switch = 0
        for (gi, pi), i, u in zip(pairs[hit], inter[hit], union[hit]):
            # an id switch: the GT was matched to another prediction before -> one FP and one FN, and the
            # mapping follows the new prediction (metrics.py:200-206)
            if gi in mapping and mapping[gi] != pi:
                n_switch += 1
            else:
                out["pq_tp"] += 1
                out["pq_iou"] += float(i / u)
            mapping[gi] = pi
        n_hit = int(hit.sum())
        # unmatched GT instances are FN, unmatched predicted ones FP (metrics.py:212-226)
        out["pq_fn"] += len(gu) - n_hit + n_switch
        out["pq_fp"] += len(pu) - n_hit + n_switch
    return out


def occ_from_counts(counts):
    """Counts (a dict of COUNT_KEYS, or a list of them, summed) -> dict(iou, vpq) in percent (test.py:170-177):
    iou = 100 tp / (tp + fp + fn), 0 when nothing is occupied in pred nor GT (UniAD's absent_score,
    metrics.py:56-60); vpq = 100 sum(matched IoU) / max(TP + FP / 2 + FN / 2, 1) (metrics.py:127-131)."""
    if isinstance(counts, (list, tuple)):
        if not counts:
            raise ValueError("occ_from_counts: expected at least one sample's counts, got an empty list")
        counts = {k: sum(c[k] for c in counts) for k in COUNT_KEYS}
    missing = [k for k in COUNT_KEYS if k not in counts]
    if missing:
        raise ValueError(f"occ_from_counts: expected the keys {COUNT_KEYS}, missing {missing}")
    den = counts["tp"] + counts["fp"] + counts["fn"]
    iou = 100.0 * counts["tp"] / den if den > 0 else 0.0
    vpq = 100.0 * counts["pq_iou"] / max(counts["pq_tp"] + counts["pq_fp"] / 2 + counts["pq_fn"] / 2, 1.0)
    return {"iou": float(iou), "vpq": float(vpq)}


class OccMetrics:
    """UniAD's occupancy evaluation (test.py:58-71,104-115,168-178): IoU and VPQ in percent, for the near region
    (near_region(hw, near_frac), UniAD's 30 x 30 m) and the far one (the whole grid, UniAD's 100 x 100 m).
    update(pred, gt) int64 (n_frames, H, W); compute() -> dict(near=dict(iou, vpq), far=dict(iou, vpq)).
    self.samples[region] keeps each sample's counts (occ_counts), so a bootstrap can resample them."""

    def __init__(self, pc_range, hw, near_frac=NEAR_FRAC, n_frames=OCC_FRAMES):
        if len(pc_range) != 6 or not (pc_range[3] > pc_range[0] and pc_range[4] > pc_range[1]) or len(hw) != 2:
            raise ValueError(f"OccMetrics: expected pc_range (x0, y0, z0, x1, y1, z1) and hw (H, W), got "
                             f"{pc_range} and {hw}")
        self.hw, self.n_frames = tuple(int(s) for s in hw), n_frames
        self.regions = {"near": near_region(self.hw, near_frac), "far": (0, self.hw[0], 0, self.hw[1])}
        r0, r1, c0, c1 = self.regions["near"]
        self.near_extent_m = ((c1 - c0) * (pc_range[3] - pc_range[0]) / hw[1],
                              (r1 - r0) * (pc_range[4] - pc_range[1]) / hw[0])   # (x, y) metres
        self.samples = {k: [] for k in self.regions}

    def update(self, pred, gt):
        want = (self.n_frames,) + self.hw
        for name, x in (("pred", pred), ("gt", gt)):
            if tuple(x.shape) != want:
                raise ValueError(f"OccMetrics.update: expected {name} of shape {want}, got {tuple(x.shape)}")
        for k, region in self.regions.items():
            self.samples[k].append(occ_counts(pred, gt, region))

    def compute(self):
        if not self.samples["far"]:
            raise ValueError("OccMetrics.compute: expected at least one sample, got an empty validation set")
        return {k: occ_from_counts(v) for k, v in self.samples.items()}
