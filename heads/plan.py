"""Planning: UniAD's planning head in miniature, its training loss, its open-loop metrics (L2 and collision
rate, under UniAD's and ST-P3's definitions) and the ego-status shortcut baseline.

Frame: the current ego frame, x forward, y left, metres. Waypoints are the ego's positions at t + 0.5 j,
j = 1..6, as cumulated per-step offsets (UniAD planning_head.py:190-191). Grids follow bev.py: cell (r, c)
has its centre at (x_min + (c + 0.5) dx, y_min + (r + 0.5) dy), row = y, column = x.

UniAD's metric (planning_metrics.py) works in the nuScenes LiDAR frame (x right, y forward) on a 0.5 m grid
whose rows run forward and columns run right. The functions below reproduce its cells on our grid for the
same physical scene: our columns are its rows, our rows its columns mirrored.
"""
import math

import numpy as np
import torch
import torch.nn as nn

EGO_SIZE = (4.084, 1.85)      # m, length along x, width along y (planning_metrics.py:32-33)
EGO_OFFSET = 0.5              # m, the footprint's centre ahead of the origin (planning_metrics.py:50-53)
REPORT_STEPS = (1, 3, 5)      # 1 s, 2 s, 3 s at 2 Hz
DEFINITIONS = {"uniad": "uniad: value at t", "stp3": "stp3: mean up to t"}
COL_DELTAS = (0.0, 0.5, 1.0)  # m the ego box grows by, and the weights of the three terms (base_e2e.py:448-450)
COL_WEIGHTS = (2.5, 1.0, 0.25)


def _check_finite(name, t):
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: expected finite values, got NaN or inf")


def _check_command(command, batch, n_commands):
    if command.shape != (batch,) or command.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"command: expected an int64 ({batch},) tensor, got {command.dtype} "
                         f"{tuple(command.shape)}")
    if ((command < 0) | (command >= n_commands)).any():
        raise ValueError(f"command: expected indices in [0, {n_commands}), got {command.tolist()}")


def _mlp(cin, hidden, cout):
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, cout))


class PlanHead(nn.Module):
    """UniAD's planner in miniature. The query is the ego's own: UniAD's planner reads the ego's track query
    (the SDC query, supervised with the ego's box and velocity; the CAN bus enters its BEV) and fuses it with
    the command's embedding by concatenation and Linear-LayerNorm-ReLU (planning_head.py:66-70,160-170). Here
    the ego's query is built from the ego state itself: an MLP of the current (vx, vy, ax, ay, yaw_rate)
    (data.py's ego_state at the current frame), concatenated with the command's embedding (navi_embed,
    :51,166) and fused the same way. It attends over the BEV cells (UniAD: a 3-layer transformer decoder over
    the BEV plus its positional encoding, :63-64,173-188) and, when given, over the agents (UniAD reaches them
    through its motion queries); an MLP gives steps x 2 offsets that are cumulated (:190-191). A learned null
    agent is always attendable, so a sample without agents is well defined.
    The offsets are the ego-status path (EgoStatusMLP's form, on the same ego state and command) plus the
    correction that the query regresses after reading the sensors; the correction's last layer starts at
    zero, so the planner starts as the ego-status shortcut and the BEV and the agents add what they can. UniAD
    has no such path: its ego query carries the CAN bus state inside a 256-d feature (docs/differences.md).
    EgoStatusMLP below reads the same ego state and command without the sensors: the shortcut baseline.

    forward(bev (B, dim, H, W), command (B,) int64, ego_state (B, state_dim), agent_feat (B, A, dim) or None,
    agent_mask (B, A) bool or None (all real)) -> waypoints (B, steps, 2)."""

    def __init__(self, dim, steps=6, n_commands=3, state_dim=5, hidden=64, layers=2, heads=4):
        super().__init__()
        if steps < 1 or n_commands < 1 or dim < 1 or state_dim < 1 or hidden % heads:
            raise ValueError(f"PlanHead: expected steps, n_commands, dim, state_dim >= 1 and hidden divisible by "
                             f"heads, got steps={steps}, n_commands={n_commands}, dim={dim}, state_dim={state_dim}, "
                             f"hidden={hidden}, heads={heads}")
        self.dim, self.steps, self.n_commands, self.state_dim = dim, steps, n_commands, state_dim
        self.ego_embed = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.navi_embed = nn.Embedding(n_commands, hidden)
        self.fuser = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.LayerNorm(hidden), nn.ReLU())
        self.bev_proj = nn.Linear(dim, hidden)
        self.bev_pos = nn.Sequential(nn.Linear(2, hidden), nn.ReLU(), nn.Linear(hidden, hidden))
        self.agent_proj = nn.Linear(dim, hidden)
        self.null_agent = nn.Parameter(torch.zeros(1, 1, hidden))
        self.bev_attn = nn.ModuleList(nn.MultiheadAttention(hidden, heads, batch_first=True) for _ in range(layers))
        self.agent_attn = nn.ModuleList(nn.MultiheadAttention(hidden, heads, batch_first=True) for _ in range(layers))
        self.ffn = nn.ModuleList(nn.Sequential(nn.Linear(hidden, 2 * hidden), nn.ReLU(), nn.Linear(2 * hidden, hidden))
                                 for _ in range(layers))
        self.norms = nn.ModuleList(nn.LayerNorm(hidden) for _ in range(3 * layers))
        self.reg = _mlp(hidden, hidden, steps * 2)
        nn.init.zeros_(self.reg[-1].weight)                # the correction starts at zero
        nn.init.zeros_(self.reg[-1].bias)
        self.ego_path = EgoStatusMLP(state_dim, steps, n_commands, hidden)

    def forward(self, bev, command, ego_state, agent_feat=None, agent_mask=None):
        if bev.dim() != 4 or bev.shape[1] != self.dim:
            raise ValueError(f"bev: expected (B, {self.dim}, H, W), got {tuple(bev.shape)}")
        B, _, H, W = bev.shape
        _check_finite("bev", bev)
        _check_command(command, B, self.n_commands)
        if not torch.is_tensor(ego_state) or ego_state.shape != (B, self.state_dim):
            raise ValueError(f"ego_state: expected ({B}, {self.state_dim}) (vx, vy, ax, ay, yaw_rate), got "
                             f"{tuple(ego_state.shape) if torch.is_tensor(ego_state) else type(ego_state).__name__}")
        _check_finite("ego_state", ego_state)
        if agent_feat is None and agent_mask is not None:
            raise ValueError("agent_mask given without agent_feat")
        if agent_feat is not None:
            if agent_feat.dim() != 3 or agent_feat.shape[0] != B or agent_feat.shape[2] != self.dim:
                raise ValueError(f"agent_feat: expected ({B}, A, {self.dim}), got {tuple(agent_feat.shape)}")
            _check_finite("agent_feat", agent_feat)
            A = agent_feat.shape[1]
            if agent_mask is None:
                agent_mask = torch.ones(B, A, dtype=torch.bool, device=bev.device)
            if agent_mask.shape != (B, A) or agent_mask.dtype != torch.bool:
                raise ValueError(f"agent_mask: expected bool ({B}, {A}), got {agent_mask.dtype} "
                                 f"{tuple(agent_mask.shape)}")
        # BEV tokens plus an encoding of the cell centres, normalised to [-1, 1] (x, y)
        xs = (torch.arange(W, device=bev.device, dtype=bev.dtype) + 0.5) / W * 2 - 1
        ys = (torch.arange(H, device=bev.device, dtype=bev.dtype) + 0.5) / H * 2 - 1
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        pos = self.bev_pos(torch.stack([xx, yy], -1).reshape(H * W, 2))               # (HW, hidden)
        tokens = self.bev_proj(bev.flatten(2).transpose(1, 2)) + pos                   # (B, HW, hidden)
        if agent_feat is not None:
            agents = torch.cat([self.null_agent.expand(B, 1, -1), self.agent_proj(agent_feat)], 1)  # (B, 1+A, hidden)
            pad = torch.cat([torch.zeros(B, 1, dtype=torch.bool, device=bev.device), ~agent_mask], 1)
        # the ego query: [ego state embedding, command embedding] -> Linear-LayerNorm-ReLU (UniAD's mlp_fuser)
        ego = self.ego_embed(ego_state.to(bev.dtype))                                    # (B, hidden)
        q = self.fuser(torch.cat([ego, self.navi_embed(command)], -1))[:, None]          # (B, 1, hidden)
        # pre-norm residual layers: the ego query itself reaches the regression unnormalised, so the head can
        # plan from the ego state as the ego-status MLP does and add what the BEV and the agents say
        for i, attn in enumerate(self.bev_attn):
            h = self.norms[3 * i](q)
            q = q + attn(h, tokens, tokens, need_weights=False)[0]
            if agent_feat is not None:
                h = self.norms[3 * i + 1](q)
                q = q + self.agent_attn[i](h, agents, agents, key_padding_mask=pad, need_weights=False)[0]
            q = q + self.ffn[i](self.norms[3 * i + 2](q))
        # offsets = the ego-status path + the sensors' correction; UniAD planning_head.py:190-191: per-step
        # offsets, cumulated into waypoints
        off = self.ego_path.offsets(ego_state.to(bev.dtype), command) + self.reg(q[:, 0]).view(B, self.steps, 2)
        return torch.cumsum(off, dim=1)                                                 # (B, steps, 2)


class EgoStatusMLP(nn.Module):
    """The ego-status shortcut: waypoints from the current (vx, vy, ax, ay, yaw_rate) and the command alone,
    never the sensors (on nuScenes an MLP on ego status alone is competitive with planners that see them)."""

    def __init__(self, state_dim=5, steps=6, n_commands=3, hidden=64):
        super().__init__()
        if steps < 1 or n_commands < 1 or state_dim < 1:
            raise ValueError(f"EgoStatusMLP: expected steps, n_commands, state_dim >= 1, got {steps}, {n_commands}, "
                             f"{state_dim}")
        self.state_dim, self.steps, self.n_commands = state_dim, steps, n_commands
        self.inp = nn.Linear(state_dim, hidden)
        self.navi_embed = nn.Embedding(n_commands, hidden)
        self.reg = nn.Sequential(nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, steps * 2))

    def offsets(self, ego_state, command):
        """The per-step offsets (B, steps, 2) that forward cumulates (PlanHead's ego-status path)."""
        if ego_state.dim() != 2 or ego_state.shape[1] != self.state_dim:
            raise ValueError(f"ego_state: expected (B, {self.state_dim}), got {tuple(ego_state.shape)}")
        _check_finite("ego_state", ego_state)
        _check_command(command, ego_state.shape[0], self.n_commands)
        return self.reg(self.inp(ego_state) + self.navi_embed(command)).view(-1, self.steps, 2)

    def forward(self, ego_state, command):
        return torch.cumsum(self.offsets(ego_state, command), dim=1)                 # (B, steps, 2)


def _check_traj(pred, gt, valid):
    if pred.ndim != 3 or pred.shape[-1] != 2 or gt.shape != pred.shape:
        raise ValueError(f"pred, gt: expected equal (B, T, 2), got {tuple(pred.shape)} and {tuple(gt.shape)}")
    is_bool = valid.dtype == torch.bool if torch.is_tensor(valid) else valid.dtype == np.bool_
    if valid.shape != pred.shape[:2] or not is_bool:
        raise ValueError(f"valid: expected bool {tuple(pred.shape[:2])}, got {valid.dtype} {tuple(valid.shape)}")
    if pred.shape[0] == 0:
        raise ValueError("pred: expected at least one sample, got none")
    for name, t in (("pred", pred), ("gt", gt)):
        if not (torch.isfinite(t).all() if torch.is_tensor(t) else np.isfinite(t).all()):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")


def plan_loss(pred, gt, valid, boxes=None, box_mask=None, gt_yaw=None, col_weight=0.0,
              deltas=COL_DELTAS, weights=COL_WEIGHTS):
    """pred, gt (B, T, 2), valid (B, T) bool -> dict(loss, l2, col).

    l2: UniAD's PlanningLoss (planning_loss.py:21-26): the per-step Euclidean norm of the error (not its
    square), averaged over the valid steps, sum(|e| m) / (sum(m) + 1e-5), for each sample (UniAD trains one
    sample per GPU), then the mean over the batch.
    col: UniAD's CollisionLoss (planning_loss.py:29-77, weights base_e2e.py:448-450): for each future frame
    t + 1 and GT box, the overlap area of the axis-aligned hulls of the ego box (EGO_SIZE grown by delta,
    centred at the waypoint, heading gt_yaw (B, T), default 0) and of the box; summed over frames, boxes and
    the three deltas with their weights, mean over the batch; steps are not masked (UniAD passes the mask
    and ignores it). boxes (B, T, K, 5) = x, y, l, w, yaw at frames 1..T in the current ego frame,
    box_mask (B, T, K) bool. Unlike UniAD's, this term is differentiable in pred: UniAD builds its ego
    corners with torch.tensor() (:69-76), which detaches them, so its term carries no gradient. To train as
    UniAD does, keep col_weight = 0 (the default): loss = l2 + col_weight * col, col is reported either way
    (0 without boxes)."""
    _check_traj(pred, gt, valid)
    B, T, _ = pred.shape
    err = torch.linalg.vector_norm(pred - gt, dim=-1)      # (B, T); its gradient at a zero error is 0, not NaN
    m = valid.to(pred.dtype)
    l2 = ((err * m).sum(1) / (m.sum(1) + 1e-5)).mean()
    col = pred.new_zeros(())
    if boxes is not None:
        if boxes.dim() != 4 or boxes.shape[:2] != (B, T) or boxes.shape[-1] != 5:
            raise ValueError(f"boxes: expected ({B}, {T}, K, 5) x, y, l, w, yaw, got {tuple(boxes.shape)}")
        if box_mask is None or box_mask.shape != boxes.shape[:3] or box_mask.dtype != torch.bool:
            raise ValueError(f"box_mask: expected bool {tuple(boxes.shape[:3])}, got "
                             f"{None if box_mask is None else (box_mask.dtype, tuple(box_mask.shape))}")
        _check_finite("boxes", boxes)
        yaw = pred.new_zeros(B, T) if gt_yaw is None else gt_yaw
        if yaw.shape != (B, T):
            raise ValueError(f"gt_yaw: expected ({B}, {T}), got {tuple(yaw.shape)}")
        _check_finite("gt_yaw", yaw)
        if len(deltas) != len(weights):
            raise ValueError(f"deltas, weights: expected equal lengths, got {len(deltas)} and {len(weights)}")

        def half(l, w, a):      # half extents (..., 2) of the axis-aligned hull of an l x w box at heading a
            c, s = torch.cos(a).abs(), torch.sin(a).abs()
            return torch.stack([c * l + s * w, s * l + c * w], -1) / 2

        b_half = half(boxes[..., 2], boxes[..., 3], boxes[..., 4])                   # (B, T, K, 2)
        b_lo, b_hi = boxes[..., :2] - b_half, boxes[..., :2] + b_half
        for d, wgt in zip(deltas, weights):
            e_half = half(EGO_SIZE[0] + d, EGO_SIZE[1] + d, yaw)[:, :, None]          # (B, T, 1, 2)
            c = pred[:, :, None]
            side = (torch.minimum(c + e_half, b_hi) - torch.maximum(c - e_half, b_lo)).clamp(min=0)
            col = col + wgt * (side.prod(-1) * box_mask).sum() / B
    return {"loss": l2 + col_weight * col, "l2": l2, "col": col}


def _np(x):
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def _grid(pc_range, hw):
    if len(pc_range) != 6 or len(hw) != 2 or min(hw) < 1 or pc_range[3] <= pc_range[0] or pc_range[4] <= pc_range[1]:
        raise ValueError(f"pc_range, hw: expected (x0, y0, z0, x1, y1, z1) with x1 > x0, y1 > y0 and (H, W) >= 1, "
                         f"got {pc_range} and {hw}")
    H, W = int(hw[0]), int(hw[1])
    return H, W, (pc_range[3] - pc_range[0]) / W, (pc_range[4] - pc_range[1]) / H


def ego_template(pc_range, hw):
    """The cells (n, 2) int64 (row, column) of the ego footprint with the ego at the origin, as UniAD builds
    its 8 x 4 template at 0.5 m (planning_metrics.py:49-58): the cells whose centre lies inside the
    axis-aligned EGO_SIZE box centred EGO_OFFSET ahead, edges included (skimage 0.19.3's
    point_in_polygon counts a point on an edge or a vertex as inside)."""
    H, W, dx, dy = _grid(pc_range, hw)
    L, Wd = EGO_SIZE
    # continuous pixel coordinates of the box's edges, cell centres at integers
    c_lo, c_hi = (np.array([-L / 2, L / 2]) + EGO_OFFSET - pc_range[0]) / dx - 0.5
    r_lo, r_hi = (np.array([-Wd / 2, Wd / 2]) - pc_range[1]) / dy - 0.5
    cols = np.arange(math.ceil(c_lo), math.floor(c_hi) + 1)
    rows = np.arange(math.ceil(r_lo), math.floor(r_hi) + 1)
    if not len(cols) or not len(rows) or cols[0] < 0 or rows[0] < 0 or cols[-1] >= W or rows[-1] >= H:
        raise ValueError(f"ego_template: expected the ego footprint to cover cells inside the {H} x {W} grid "
                         f"over {pc_range}, got rows {rows.tolist()} and columns {cols.tolist()}")
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], 1).astype(np.int64)


def collisions(traj, occ, pc_range, hw):
    """traj (N, T, 2) waypoints, occ (N, T, H, W) bool (occ[:, t]: the GT vehicle occupancy at future frame
    t + 1) -> (N, T) bool: does the ego footprint at the waypoint cover an occupied cell (UniAD's
    evaluate_single_coll, planning_metrics.py:43-82; no yaw)."""
    H, W, dx, dy = _grid(pc_range, hw)
    traj, occ = _np(traj).astype(np.float64), _np(occ)
    if traj.ndim != 3 or traj.shape[-1] != 2 or occ.shape != traj.shape[:2] + (H, W) or occ.dtype != np.bool_:
        raise ValueError(f"traj, occ: expected (N, T, 2) and bool (N, T, {H}, {W}), got {traj.shape} and "
                         f"{occ.dtype} {occ.shape}")
    if not np.isfinite(traj).all():
        raise ValueError("traj: expected finite values, got NaN or inf")
    tpl = ego_template(pc_range, hw)                                                # (n, 2)
    # :61-70: template cells + waypoint / cell, cast to int32 (the sum is positive, so a floor along UniAD's
    # axes, forward = our +x and right = our -y: a floor of x / dx, a ceil of y / dy), clipped to the grid
    c = np.clip(tpl[:, 1] + np.floor(traj[..., :1] / dx).astype(np.int64), 0, W - 1)   # (N, T, n)
    r = np.clip(tpl[:, 0] + np.ceil(traj[..., 1:] / dy).astype(np.int64), 0, H - 1)
    n, t = np.ogrid[:traj.shape[0], :traj.shape[1]]
    return occ[n[..., None], t[..., None], r, c].any(-1)


def plan_counts(pred, gt, valid, occ, pc_range, hw):
    """Per-sample additive counts: dict(l2 (N, T) float64, col (N, T) bool), summed over samples by
    plan_from_counts (so a bootstrap can resample the rows).
    l2: planning_metrics.py:124, sqrt(sum over x, y of err^2 * mask), 0 at masked steps.
    col: :113-115, the prediction collides where the GT path does not (GT-colliding steps add 0). Like
    UniAD, the collision test ignores valid: UniAD's GT is (0, 0) at the invalid steps (trajectory_api.py:
    262-268), as data.py's ego_future is."""
    pred, gt, valid = _np(pred).astype(np.float64), _np(gt).astype(np.float64), _np(valid)
    _check_traj(pred, gt, valid)
    l2 = np.sqrt(((pred - gt) ** 2 * valid[..., None]).sum(-1))
    col = collisions(pred, occ, pc_range, hw) & ~collisions(gt, occ, pc_range, hw)
    return {"l2": l2, "col": col}


def plan_from_counts(counts, definition="uniad"):
    """Counts of plan_counts -> dict(L2_1s, L2_2s, L2_3s, L2_avg, col_1s, col_2s, col_3s, col_avg,
    definition, n). Per step: sum over samples / all samples (planning_metrics.py:140-147), collision x100.
    "uniad": the value at t; "stp3": the mean of the per-step values over steps 1..t
    (nuscenes_e2e_dataset.py:1037-1040). 1/2/3 s = steps 2/4/6; avg = the mean of the three."""
    if definition not in DEFINITIONS:
        raise ValueError(f"definition: expected one of {tuple(DEFINITIONS)}, got {definition!r}")
    l2, col = np.asarray(counts["l2"], np.float64), np.asarray(counts["col"])
    if l2.ndim != 2 or col.shape != l2.shape or l2.shape[1] <= max(REPORT_STEPS):
        raise ValueError(f"counts: expected l2 and col (N, T >= {max(REPORT_STEPS) + 1}), got {l2.shape} and "
                         f"{col.shape}")
    if not len(l2):
        raise ValueError("counts: expected at least one sample, got none")
    out = {"definition": DEFINITIONS[definition], "n": len(l2)}
    for key, per_step in (("L2", l2.sum(0) / len(l2)), ("col", 100.0 * col.sum(0) / len(l2))):
        if definition == "stp3":
            per_step = np.cumsum(per_step) / np.arange(1, len(per_step) + 1)
        vals = [float(per_step[t]) for t in REPORT_STEPS]
        out.update({f"{key}_{s}s": v for s, v in zip((1, 2, 3), vals)})
        out[f"{key}_avg"] = float(np.mean(vals))
    return out


class PlanningMetrics:
    """Accumulates plan_counts over batches; compute() gives plan_from_counts over all samples seen."""

    def __init__(self, pc_range, hw, definition="uniad"):
        if definition not in DEFINITIONS:
            raise ValueError(f"definition: expected one of {tuple(DEFINITIONS)}, got {definition!r}")
        ego_template(pc_range, hw)                       # checks the grid
        self.pc_range, self.hw, self.definition = pc_range, hw, definition
        self.counts = []

    def update(self, pred, gt, valid, occ):
        self.counts.append(plan_counts(pred, gt, valid, occ, self.pc_range, self.hw))

    def compute(self):
        if not self.counts:
            raise ValueError("PlanningMetrics.compute: expected at least one update, got none")
        return plan_from_counts({k: np.concatenate([c[k] for c in self.counts]) for k in ("l2", "col")},
                                self.definition)
