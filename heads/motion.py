"""Motion forecasting: UniAD's MotionFormer in miniature, its training loss, a constant-velocity baseline, and
UniAD's motion metrics (minADE, minFDE, MR, EPA) exactly as its evaluation code computes them.

    agents (tracker / detector boxes + their BEV features) --> MotionHead --> K trajectories of 12 steps (6 s at
    2 Hz) per agent, absolute (x, y) in the current ego frame, and K mode logits
    --> motion_loss (training) / evaluate_motion (UniAD's three tables; MotionMatches: the same on any
        resample of the samples)

Frames and units as data.py: current ego frame, x forward, y left, metres; boxes (.., 9) = x, y, z, l, w, h, yaw,
vx, vy. UniAD's code and line numbers cited below are OpenDriveLab/UniAD @dd161b2 under projects/mmdet3d_plugin/.
"""
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from heads.detect import bev_at

from heads.nuscenes_eval import N_RECALL, calc_tp, cummean, devkit_order, point_counts
from targets import MOTION_STEPS

MOTION_DT = 0.5                       # s between future steps (2 Hz)
N_MODES = 6                           # UniAD cfg2: 6 modes
# UniAD merges car, truck, bus, trailer, construction vehicle, motorcycle, bicycle into "car"
# (eval_utils.py:18-70): our car, truck, cyclist; pedestrian alone
MOTION_GROUPS = {"car": (0, 1, 3), "pedestrian": (2,)}
MOTION_MAP_DIST_TH = 1.0              # nuscenes_eval_motion.py:583-585: centre < 1 m and FDE < 2 m
TRAJ_DIST_TH = 2.0                    # the FDE gate of the "motion_map" and "epa" matchings
EPA_FP_WEIGHT = 0.5                   # nuscenes_eval_motion.py:666
# evaluation range per group, m: MotionEval filters predictions and GT alike (nuscenes_eval_motion.py:449-454,
# the devkit's filter_eval_boxes: BEV distance to the ego < range, then GT with num_pts == 0 dropped) with the
# class_range of UniAD's eval_detection_configs (nuscenes_e2e_dataset.py:1198-1200; mmdet3d's NuScenesDataset
# default, the devkit's detection_cvpr_2019) looked up by the MOTION name (load_gt / load_prediction with
# category_convert_type='motion_category', eval_utils.py:387-390, 482-483): every vehicle is "car" there, so a
# bicycle counts to 50 m, not the detection's 40 m; and no box is named bicycle or motorcycle, so the bike-rack
# filter never applies
MOTION_RANGE = {"car": 50.0, "pedestrian": 40.0}


def _finite(name, t):
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")


def agent_state(boxes):
    """boxes (B, A, 9) -> the box-derived agent state (B, A, 8) = x, y, vx, vy, sin yaw, cos yaw, l, w."""
    if boxes.dim() != 3 or boxes.shape[-1] != 9:
        raise ValueError(f"agent_state: expected boxes (B, A, 9), got {tuple(boxes.shape)}")
    _finite("agent_state boxes", boxes)
    b = boxes
    return torch.stack([b[..., 0], b[..., 1], b[..., 7], b[..., 8], b[..., 6].sin(), b[..., 6].cos(),
                        b[..., 3], b[..., 4]], -1)


def _mlp(cin, hidden, cout):
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, cout))


class MotionHead(nn.Module):
    """MotionFormer in miniature. Per agent: an embedding of its BEV feature and state; one agent-agent
    self-attention (UniAD's agent-agent interaction); K learned mode queries added to it (UniAD's mode queries,
    without its k-means anchors); a first trajectory from the mode embeddings, then `rounds` refinements, each
    reading the BEV (and the map head's probabilities) at the current end-point of every mode's trajectory
    (UniAD's agent-goal deformable attention, one sampling point, and its agent-map interaction) and updating the
    mode embedding by a residual MLP, as UniAD's layers refine the previous layer's trajectory.

    forward(agent_feat (B, A, C), agent_state (B, A, state_dim) with (x, y) first, bev (B, C, H, W), pc_range,
    agent_mask (B, A) bool or None (all real), map_probs (B, map_dim, Hm, Wm) over the same pc_range or None)
    -> dict(traj (B, A, K, T, 2): traj[..., t, :] = (x, y) + sum_{s <= t} offset_s, absolute positions in the
    current ego frame; logits (B, A, K) mode scores; query (B, A, K, hidden): the final mode embeddings, which
    the occupancy head reads as UniAD's OccFormer reads the motion queries). Padded agents (mask False) get
    zeros and influence nothing.
    """

    def __init__(self, dim, n_modes=N_MODES, steps=MOTION_STEPS, state_dim=8, map_dim=0, hidden=64, heads=4,
                 rounds=2):
        super().__init__()
        self.dim, self.n_modes, self.steps, self.state_dim, self.map_dim = dim, n_modes, steps, state_dim, map_dim
        self.hidden = hidden
        self.feat_in, self.state_in = nn.Linear(dim, hidden), _mlp(state_dim, hidden, hidden)
        self.agent_attn = nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.norm = nn.LayerNorm(hidden)
        self.modes = nn.Parameter(torch.randn(n_modes, hidden) * 0.1)
        self.ctx_in = nn.Linear(dim + map_dim, hidden)
        self.refine = nn.ModuleList([_mlp(2 * hidden, hidden, hidden) for _ in range(rounds)])
        self.traj_out, self.score_out = _mlp(hidden, hidden, 2 * steps), _mlp(hidden, hidden, 1)

    def _traj(self, h, xy):
        B, A, K = h.shape[:3]
        off = self.traj_out(h).view(B, A, K, self.steps, 2)                      # per-step offsets, m
        return xy[:, :, None, None] + off.cumsum(3)                               # (B, A, K, T, 2)

    def forward(self, agent_feat, agent_state, bev, pc_range, agent_mask=None, map_probs=None):
        if agent_feat.dim() != 3:
            raise ValueError(f"MotionHead: expected agent_feat (B, A, {self.dim}), got {tuple(agent_feat.shape)}")
        B, A = agent_feat.shape[:2]
        if agent_feat.shape != (B, A, self.dim) or agent_state.shape != (B, A, self.state_dim):
            raise ValueError(f"MotionHead: expected agent_feat (B, A, {self.dim}) and agent_state "
                             f"(B, A, {self.state_dim}), got {tuple(agent_feat.shape)} and {tuple(agent_state.shape)}")
        if bev.dim() != 4 or bev.shape[:2] != (B, self.dim):
            raise ValueError(f"MotionHead: expected bev ({B}, {self.dim}, H, W), got {tuple(bev.shape)}")
        if (map_probs is None) != (self.map_dim == 0):
            raise ValueError(f"MotionHead: map_dim = {self.map_dim}: expected map_probs "
                             f"{'None' if self.map_dim == 0 else f'({B}, {self.map_dim}, Hm, Wm)'}, got "
                             f"{None if map_probs is None else tuple(map_probs.shape)}")
        if map_probs is not None and (map_probs.dim() != 4 or map_probs.shape[:2] != (B, self.map_dim)):
            raise ValueError(f"MotionHead: expected map_probs ({B}, {self.map_dim}, Hm, Wm), got "
                             f"{tuple(map_probs.shape)}")
        mask = torch.ones(B, A, dtype=torch.bool, device=bev.device) if agent_mask is None else agent_mask.bool()
        if mask.shape != (B, A):
            raise ValueError(f"MotionHead: expected agent_mask ({B}, {A}), got {tuple(mask.shape)}")
        inputs = (("agent_feat", agent_feat), ("agent_state", agent_state), ("bev", bev), ("map_probs", map_probs))
        for name, t in inputs:
            if t is not None:
                _finite(f"MotionHead {name}", t)
        m = mask[..., None].to(agent_feat.dtype)
        feat, state = agent_feat * m, agent_state * m                             # padded agents read as zeros
        xy = state[..., :2]
        half = state.new_tensor([(pc_range[3] - pc_range[0]) / 2, (pc_range[4] - pc_range[1]) / 2])
        # (x, y) scaled to about [-1, 1]; the other state entries (m/s, unit, m) are already O(1 .. 10)
        q = self.feat_in(feat) + self.state_in(torch.cat([xy / half, state[..., 2:]], -1))      # (B, A, hid)
        # agent-agent interaction; a sample without any real agent attends to all (its outputs are zeroed)
        keys_off = ~mask & mask.any(1, keepdim=True)
        q = self.norm(q + self.agent_attn(q, q, q, key_padding_mask=keys_off, need_weights=False)[0])
        h = q[:, :, None] + self.modes                                            # (B, A, K, hid)
        traj = self._traj(h, xy)
        K = self.n_modes
        for refine in self.refine:
            end = traj[..., -1, :].reshape(B, A * K, 2)                           # current goal of each mode
            ctx = bev_at(bev, end, pc_range)                                      # (B, A*K, C)
            if map_probs is not None:
                ctx = torch.cat([ctx, bev_at(map_probs, end, pc_range)], -1)      # (B, A*K, C + map_dim)
            ctx = self.ctx_in(ctx).view(B, A, K, -1)
            h = h + refine(torch.cat([h, ctx], -1))
            traj = self._traj(h, xy)
        logits = self.score_out(h).squeeze(-1)                                    # (B, A, K)
        return {"traj": traj * m[..., None, None], "logits": logits * m, "query": h * m[..., None]}


def _forecast_dists(traj, future):
    """traj (.., K, T, 2), future (.., T, 2) -> L2 per mode and step (.., K, T)."""
    return torch.linalg.vector_norm(traj - future[..., None, :, :], dim=-1)


def motion_loss(pred, gt_future, gt_valid, agent_mask, w_reg=0.5, w_cls=0.5, w_fde=0.25):
    """UniAD's TrajLoss (losses/traj_loss.py:60-94) for pred = MotionHead's output, GT gt_future (B, A, T, 2),
    gt_valid (B, A, T) bool, agent_mask (B, A) bool.

    best mode k* = argmin_k ADE_k, ADE_k = mean over valid steps of ||traj_k,t - gt_t||_2;
    ade = ADE_{k*} (regression, weight w_reg = 0.5: UniAD's NLL weight, cfg2:411); UniAD regresses a bivariate
    Gaussian per step; this miniature predicts no variances and so regresses the best mode's mean Euclidean
    displacement, UniAD's own regression when use_variance=False (traj_loss.py:84): its gradient has unit norm
    per step, so a far-off early mode does not dominate as a squared error would;
    cls = cross-entropy of the mode logits to k* (w_cls = 0.5, cfg2:410);
    fde = min_k ||traj_k,T* - gt_T*||_2 at the last valid step T* (w_fde = 0.25, cfg2:413).
    Each term is the mean over the agents with a valid step (mask True and any gt_valid; UniAD divides by all its
    matched agents); others contribute nothing. loss = w_reg ade + w_cls cls + w_fde fde.
    -> dict(loss, ade, cls, fde) scalars."""
    traj, logits = pred["traj"], pred["logits"]
    if traj.dim() != 5 or traj.shape[-1] != 2 or logits.shape != traj.shape[:3]:
        raise ValueError(f"motion_loss: expected traj (B, A, K, T, 2) and logits (B, A, K), got "
                         f"{tuple(traj.shape)} and {tuple(logits.shape)}")
    B, A, K, T = traj.shape[:4]
    if gt_future.shape != (B, A, T, 2) or gt_valid.shape != (B, A, T) or agent_mask.shape != (B, A):
        raise ValueError(f"motion_loss: expected gt_future {(B, A, T, 2)}, gt_valid {(B, A, T)}, agent_mask {(B, A)}, "
                         f"got {tuple(gt_future.shape)}, {tuple(gt_valid.shape)}, {tuple(agent_mask.shape)}")
    for name, t in (("traj", traj), ("logits", logits), ("gt_future", gt_future)):
        _finite(f"motion_loss {name}", t)
    valid = gt_valid.bool() & agent_mask.bool()[..., None]                        # (B, A, T)
    n_valid = valid.sum(-1)                                                       # (B, A)
    has = n_valid > 0
    w = has.to(traj.dtype) / has.sum().clamp(min=1)                               # per-agent weight, sums to 1
    d = _forecast_dists(traj, gt_future) * valid[:, :, None]               # (B, A, K, T)
    # traj_loss.py:97-121 (min_ade): mean L2 over valid steps, argmin over modes
    ade_k = d.sum(-1) / n_valid[..., None].clamp(min=1)                           # (B, A, K)
    ade, best = ade_k.min(-1)                                                     # (B, A)
    # min_fde at the last valid step (UniAD: the (count - 1)-th step; its GT valid steps are a prefix)
    last = (T - 1 - valid.flip(-1).int().argmax(-1)).clamp(min=0)                 # (B, A)
    fde = d.gather(3, last[:, :, None, None].expand(B, A, K, 1)).squeeze(-1).min(-1).values   # (B, A)
    # traj_loss.py:87: negative log-probability of the best mode
    cls = F.cross_entropy(logits.reshape(-1, K), best.reshape(-1), reduction="none").view(B, A)
    ade, cls, fde = (ade * w).sum(), (cls * w).sum(), (fde * w).sum()
    return {"loss": w_reg * ade + w_cls * cls + w_fde * fde, "ade": ade, "cls": cls, "fde": fde}


def cv_forecast(boxes, steps=MOTION_STEPS, dt=MOTION_DT):
    """Constant-velocity baseline: boxes (A, 9) or (B, A, 9) -> traj (.., A, 1, steps, 2),
    traj[.., t, :] = (x, y) + (t + 1) dt (vx, vy): one mode from the box's (tracker's) velocity."""
    if boxes.dim() not in (2, 3) or boxes.shape[-1] != 9:
        raise ValueError(f"cv_forecast: expected boxes (A, 9) or (B, A, 9), got {tuple(boxes.shape)}")
    _finite("cv_forecast boxes", boxes)
    t = dt * torch.arange(1, steps + 1, dtype=boxes.dtype, device=boxes.device)   # (steps,)
    return (boxes[..., None, :2] + t[:, None] * boxes[..., None, 7:9])[..., None, :, :]


# --------------------------------------------------------------------------- metrics (UniAD's motion eval)

def _np(x):
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def forecast_errors(traj, future, valid, miss_th=2.0):
    """UniAD's prediction_metrics (eval_utils.py:536-554, metric_utils.py:6-94) for M matched pairs:
    traj (M, K, T, 2), future (M, T, 2), valid (M, T) -> minADE, minFDE, miss (M,) float64:
    minADE = min_k mean over valid steps of L2; minFDE = min_k L2 at the last valid step; miss = 1 if
    min_k max over valid steps of L2 > miss_th. A GT without any valid step: 0, 0, 0 (eval_utils.py:540-541)."""
    traj, future, valid = _np(traj).astype(np.float64), _np(future).astype(np.float64), _np(valid).astype(bool)
    if traj.ndim != 4 or traj.shape[-1] != 2 or future.shape != (len(traj),) + traj.shape[2:] or \
            valid.shape != future.shape[:2]:
        raise ValueError(f"forecast_errors: expected traj (M, K, T, 2), future (M, T, 2), valid (M, T), got "
                         f"{traj.shape}, {future.shape}, {valid.shape}")
    if not (np.isfinite(traj).all() and np.isfinite(future).all()):
        raise ValueError("forecast_errors: expected finite traj and future, got NaN or inf")
    M, T = valid.shape
    d = np.linalg.norm(traj - future[:, None], axis=-1)                           # (M, K, T)
    n = valid.sum(1)                                                              # (M,)
    ade = (np.where(valid[:, None], d, 0).sum(-1) / np.maximum(n, 1)[:, None]).min(1)
    last = T - 1 - np.argmax(valid[:, ::-1], 1)                                   # last valid step
    fde = d[np.arange(M), :, last].min(1)
    miss = (np.where(valid[:, None], d, -np.inf).max(-1).min(1) > miss_th).astype(np.float64)
    none = n == 0
    return np.where(none, 0.0, ade), np.where(none, 0.0, fde), np.where(none, 0.0, miss)


def traj_fde(traj, future, valid):
    """UniAD's traj_fde (metric_utils.py:96-104) for every pred-GT pair: traj (P, K, T, 2), future (G, T, 2),
    valid (G, T) -> (P, G): min_k L2 at the GT's last valid step; inf for a GT without any future."""
    G, T = valid.shape
    last = T - 1 - np.argmax(valid[:, ::-1], 1)                                   # (G,)
    gt_last = future[np.arange(G), last]                                          # (G, 2)
    d = np.linalg.norm(traj[:, :, last] - gt_last, axis=-1).min(1)                # (P, K, G) -> (P, G)
    return np.where(valid.any(1)[None], d, np.inf)


def _check(items, what, keys, T):
    """Each sample's dict as float64 / int64 / bool numpy arrays, shapes and values checked; T None: the first
    sample's future sets it. -> (list of dicts, T)."""
    out = []
    for i, d in enumerate(items):
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"{what}[{i}]: missing {missing} (expected keys {keys})")
        e = {k: _np(d[k]) for k in keys + ("mode_scores",) if k in d}
        lab = e["labels"].reshape(-1)
        if not np.array_equal(lab, lab.astype(np.int64)):
            raise ValueError(f"{what}[{i}]['labels']: expected integer labels, got {lab.tolist()}")
        e["labels"], N = lab.astype(np.int64), len(lab)
        if T is None:
            T = e["future"].shape[1] if e["future"].ndim == 3 else "T"
        for k in e:
            if k == "future_valid":
                e[k] = e[k].astype(bool)
            elif k != "labels":
                e[k] = e[k].astype(np.float64)
                if not np.isfinite(e[k]).all():
                    raise ValueError(f"{what}[{i}]['{k}']: expected finite values, got NaN or inf")
        if N == 0:                                     # an empty sample may come as any empty arrays
            e["boxes"] = e["boxes"].reshape(0, 9) if e["boxes"].size == 0 else e["boxes"]
            if "traj" in e and e["traj"].size == 0 and e["traj"].ndim != 4:
                e["traj"] = e["traj"].reshape(0, 1, T, 2)
        shapes = {"boxes": (N, 9), "scores": (N,)}
        if "traj" in e:
            K = e["traj"].shape[1] if e["traj"].ndim == 4 and e["traj"].shape[1] > 0 else "K >= 1"
            shapes.update(traj=(N, K, T, 2), mode_scores=(N, K))
        else:
            shapes.update(future=(N, T, 2), future_valid=(N, T))
        for k, s in shapes.items():
            if k in e and e[k].shape != s:
                raise ValueError(f"{what}[{i}]['{k}']: expected shape {s} (N = {N} labels, T = {T} GT steps"
                                 f"{', K = the modes of traj' if k == 'mode_scores' else ''}), got {e[k].shape}")
        out.append(e)
    return out, T


def _match(p, g, gp, gg, center_th, fde_th):
    """One sample's greedy matching for one group (UniAD's accumulate, eval_utils.py:619-668, or with fde_th its
    accumulate_motion, :804-853): predictions in devkit_order, each takes the nearest (first on a tie) GT of the
    group not yet taken; a match if that distance < center_th and (with fde_th) its traj_fde < fde_th, else a
    FP. -> pred indices of the group (P_g,), matched GT index into g (P_g,) (-1 = FP)."""
    pi, gi = np.flatnonzero(gp), np.flatnonzero(gg)
    match = np.full(len(pi), -1)
    if len(pi) and len(gi):
        dist = np.linalg.norm(p["boxes"][pi, None, :2] - g["boxes"][None, gi, :2], axis=-1)    # (P_g, G_g)
        fde = None if fde_th is None else traj_fde(p["traj"][pi], g["future"][gi], g["future_valid"][gi])
        free = np.ones(len(gi), bool)
        for n in devkit_order(p["scores"][pi]):
            j = int(np.argmin(np.where(free, dist[n], np.inf)))
            # eval_utils.py:820: the FDE gate reads the nearest free GT only, no second choice
            if free[j] and dist[n, j] < center_th and (fde is None or fde[n, j] < fde_th):
                match[n], free[j] = gi[j], False
    return pi, match


def _curve(scores, tp, errs, n_gt):
    """The rest of accumulate (eval_utils.py:678-708) and calc_tp (devkit algo.py:181-189). scores (P,), tp (P,)
    bool of the pooled predictions (samples in order); errs {key: (P,)} each TP's error. Precision / recall over
    the predictions in devkit_order, confidence sampled at recall 0, 0.01, .., 1; each error's running mean over
    the TPs interpolated on that confidence; calc_tp = its mean over recall 0.11 .. the highest recall reached
    (1 if that is not above MIN_RECALL). No match: 1 (the devkit's no_predictions)."""
    if not tp.any():
        return {k: 1.0 for k in errs}
    order = devkit_order(scores)
    tp_o, conf = tp[order], scores[order]
    rec = np.cumsum(tp_o) / float(n_gt)
    conf_r = np.interp(np.linspace(0, 1, N_RECALL), rec, conf, right=0)           # (101,)
    md = {"confidence": conf_r}
    for k, v in errs.items():
        run = cummean(v[order][tp_o])
        # np.interp needs increasing x: both confidence axes reversed, and the result back
        md[k] = np.interp(conf_r[::-1], conf[tp_o][::-1], run[::-1])[::-1]
    return {k: calc_tp(md, k) for k in errs}


def _keep(e, m):
    return {k: v[m] for k, v in e.items()}


def _group_ranges(groups, group_range=None):
    """{group: evaluation range (m)}: group_range, else MOTION_RANGE by group name; a group in neither, or a range
    that is not a positive number, is refused."""
    table = dict(MOTION_RANGE if group_range is None else group_range)
    missing = [n for n in groups if n not in table]
    if missing:
        raise ValueError(f"no motion evaluation range for groups {missing} (known: {sorted(table)}): pass "
                         f"group_range {{group: metres}}")
    bad = {n: table[n] for n in groups if not (np.isscalar(table[n]) and float(table[n]) > 0)}
    if bad:
        raise ValueError(f"group_range: expected ranges > 0 m, got {bad}")
    return {n: float(table[n]) for n in groups}


def _filtered(preds, gts, groups, group_range):
    """The inputs checked and filtered as MotionEval's filter_eval_boxes (see evaluate_motion): -> (P, G)."""
    if len(preds) != len(gts) or not len(gts):
        raise ValueError(f"preds and gts: expected one entry per sample, at least one, got {len(preds)} and {len(gts)}")
    label_group = {}
    for name, labs in groups.items():
        for lab in labs:
            if lab in label_group:
                raise ValueError(f"groups: label {lab} in both {label_group[lab]!r} and {name!r}")
            label_group[int(lab)] = name
    rng = _group_ranges(groups, group_range)
    G_, T = _check(gts, "gts", ("boxes", "labels", "future", "future_valid"), None)
    P_, _ = _check(preds, "preds", ("boxes", "scores", "labels", "traj"), T)
    for what, items in (("preds", P_), ("gts", G_)):
        for i, e in enumerate(items):
            bad = sorted(set(e["labels"].tolist()) - set(label_group))
            if bad:
                raise ValueError(f"{what}[{i}]: labels {bad} belong to no group (groups: {groups})")
    counts = [point_counts(d["num_pts"], len(e["labels"]), f"gts[{i}]") if "num_pts" in d else None
              for i, (d, e) in enumerate(zip(gts, G_))]

    def near(e):                                        # filter_eval_boxes: ego_dist < range of the group
        r = np.array([rng[label_group[int(lab)]] for lab in e["labels"]], np.float64)
        return np.hypot(e["boxes"][:, 0], e["boxes"][:, 1]) < r
    P_ = [_keep(p, near(p)) for p in P_]
    G_ = [_keep(g, near(g) & (True if c is None else c != 0)) for g, c in zip(G_, counts)]
    return P_, G_


class MotionMatches:
    """evaluate_motion in two steps: the per-sample work (the range filter, each sample's matching _match and its
    matches' forecast_errors, per group and matching) once, at construction; then metrics(indices) pools any list
    of those samples (a bootstrap resample; a sample drawn twice counts twice, in the list's order) into the recall
    curve (_curve) and EPA. metrics() is evaluate_motion(preds, gts, ...); its docstring says what is computed."""

    def __init__(self, preds, gts, groups=None, dist_th=2.0, miss_th=2.0, group_range=None):
        self.groups = dict(MOTION_GROUPS if groups is None else groups)
        P_, G_ = _filtered(preds, gts, self.groups, group_range)
        self.n = len(G_)
        self.variants = {"standard": (dist_th, None), "motion_map": (MOTION_MAP_DIST_TH, TRAJ_DIST_TH),
                         "epa": (dist_th, TRAJ_DIST_TH)}
        self.n_gt = {name: [int(np.isin(g["labels"], labs).sum()) for g in G_] for name, labs in self.groups.items()}
        # matches[group][variant][i]: sample i's (scores (P_g,), tp (P_g,) bool, errors (3, P_g): minADE, minFDE,
        # miss of each TP, 0 for a FP)
        self.matches = {name: {v: [] for v in self.variants} for name in self.groups}
        for name, labs in self.groups.items():
            for v, (cth, fth) in self.variants.items():
                for p, g in zip(P_, G_):
                    pi, match = _match(p, g, np.isin(p["labels"], labs), np.isin(g["labels"], labs), cth, fth)
                    ok, e = match >= 0, np.zeros((3, len(pi)))
                    e[:, ok] = forecast_errors(p["traj"][pi[ok]], g["future"][match[ok]],
                                               g["future_valid"][match[ok]], miss_th)
                    self.matches[name][v].append((p["scores"][pi], ok, e))

    def metrics(self, indices=None):
        """The metrics of evaluate_motion on the samples `indices` (default all, in order)."""
        idx = list(range(self.n) if indices is None else indices)
        if not idx or any(not isinstance(i, (int, np.integer)) or not 0 <= i < self.n for i in idx):
            raise ValueError(f"indices: expected at least one integer sample index in [0, {self.n}), got {idx}")
        out = {v: {} for v in self.variants}
        for name in self.groups:
            n_gt = sum(self.n_gt[name][i] for i in idx)
            res = {}
            for v in self.variants:
                per = [self.matches[name][v][i] for i in idx]
                scores, tp = np.concatenate([m[0] for m in per]), np.concatenate([m[1] for m in per])
                errs = np.concatenate([m[2] for m in per], 1)
                curve = _curve(scores, tp, dict(zip(("minADE", "minFDE", "MR"), errs)), n_gt) if n_gt else {}
                res[v] = dict(curve, n_gt=n_gt, n_match=int(tp.sum()), n_fp=int((~tp).sum()))
            if n_gt == 0:
                for v in self.variants:
                    out[v][name] = None
                continue
            # eval_utils.py:671-672: a detection matching without any match returns 0 FP
            det_fp = res["standard"]["n_fp"] if res["standard"]["n_match"] else 0
            # nuscenes_eval_motion.py:666: EPA = (forecast hits - 0.5 detection FP) / (N_GT + 1e-5)
            epa = (res["epa"]["n_match"] - EPA_FP_WEIGHT * det_fp) / (n_gt + 1e-5)
            for v in self.variants:
                out[v][name] = {"minADE": res[v]["minADE"], "minFDE": res[v]["minFDE"], "MR": res[v]["MR"],
                                "EPA": float(epa), "n_gt": n_gt, "n_match": res[v]["n_match"], "n_fp": res[v]["n_fp"]}
        return out


def evaluate_motion(preds, gts, groups=None, dist_th=2.0, miss_th=2.0, group_range=None):
    """UniAD's motion metrics (datasets/eval_utils/nuscenes_eval_motion.py MotionEval, eval_utils.py accumulate /
    accumulate_motion, metric_utils.py), per class group.

    preds: list over samples of dict(boxes (N, 9) (x, y used), scores (N,), labels (N,), traj (N, K, T, 2)
    absolute ego-frame positions, mode_scores (N, K) optional, unused by the metrics: UniAD takes the min over
    modes); gts: list of dict(boxes (G, 9), labels (G,), future (G, T, 2), future_valid (G, T), and optional
    num_pts (G,) LiDAR + radar points per box, as the nuScenes reader gives); T equal throughout. groups {name:
    labels}, default MOTION_GROUPS; every label must belong to one group.
    First, as MotionEval's filter_eval_boxes (MOTION_RANGE): predictions and GT at BEV distance from the ego >=
    their group's range are dropped (group_range {group: metres}, default MOTION_RANGE by group name), and, where
    the GT carries num_pts, GT boxes with num_pts == 0. Everything below counts the boxes that remain.
    Per group and for each of UniAD's three matchings (nuscenes_e2e_dataset.py:1213-1226):
      "standard":   centre distance < dist_th (2 m, the detection config's dist_th_tp);
      "motion_map": centre < 1 m and traj_fde < 2 m (evaluate_motion, nuscenes_eval_motion.py:575-638);
      "epa":        centre < dist_th and traj_fde < 2 m (evaluate_epa, :640-708);
    greedy score-ordered matching within a sample (_match); per match forecast_errors (a GT without future: 0
    error; it fails the traj_fde gate, so it is never an EPA hit); minADE, minFDE, MR = calc_tp of their running
    means on the recall curve (_curve); as in UniAD, 1 where the matching has no match or never reaches recall 0.1.
      EPA = (hits - 0.5 FP) / (N_GT + 1e-5) (nuscenes_eval_motion.py:666): hits = the "epa" matches, FP = the
    unmatched predictions of the group in the "standard" (plain detection) matching at dist_th, all scores
    counted; FP = 0 where that matching has no match at all (eval_utils.py:671-672 returns 0 counts), so a group
    without any match gets 0, never below. EPA is one number per group, repeated in each table.
    The headline table is "standard" (which of the three a paper quotes is not established): its matching is the
    plain 2 m detection matching, independent of the forecast, and it is the first table UniAD's evaluation
    prints; "motion_map" and "epa" admit only matches whose forecast already has FDE < 2 m, so their minADE /
    minFDE / MR average over the good forecasts alone and flatter a poor forecaster. Returns dict(standard={group: dict(minADE, minFDE, MR, EPA, n_gt,
    n_match, n_fp)}, motion_map=..., epa=...); a group without GT is None."""
    return MotionMatches(preds, gts, groups, dist_th, miss_th, group_range).metrics()
