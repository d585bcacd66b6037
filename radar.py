"""The enhanced radar encoder of CRISP (paper Sec. 3.2): PointPillars + Eq. (3) + Eq. (4).

Input per sample: radar points (N_i, 7) = x, y, z, rcs, vx_comp, vy_comp, dt, in the current ego
frame (x forward, y left, z up), aggregated over n_sweeps sweeps (dt = time lag of the sweep, s).
Any N_i >= 0 works; points outside pc_range are dropped; NaN/Inf points raise ValueError.

Ego-state vector c_t (what the data must provide, shape (B, 5)):
    c_t = (v_x, v_y, a_x, a_y, yaw_rate) of the ego vehicle in its own frame at time t,
          in m/s, m/s^2, rad/s.
Doppler is measured relative to the ego vehicle, so the same vx_comp/vy_comp pattern means
different things at different ego speeds and yaw rates; Eq. (3) lets the encoder condition on c_t.

Output F_rad: (B, C, H_r, W_r) on the radar pillar grid `radar_hw` = (H_r, W_r) over pc_range, with
bev.py's grid convention. The paper's pillars are 0.512 x 0.512 x 8 m over [-51.2, 51.2]^2 x [-5, 3]:
200 x 200, one per cell of the paper's BEV, but not of the ablation setting's 160 x 160 BEV
(CRISPConfig.radar_hw; bev.py reads F_rad on either grid).
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

POINT_DIM = 7          # x, y, z, rcs, vx_comp, vy_comp, dt
EGO_DIM = 5            # c_t = (v_x, v_y, a_x, a_y, yaw_rate)


def pillarize(points, pc_range, radar_hw, max_points=10):
    """Vectorised PointPillars grouping (no Python loop over pillars).

    points: list (B) of (N_i, 7). Returns a dict with
        feats   (P, 7 + 3 + 3): point features decorated with offsets to the pillar's point mean and
                to the pillar centre (PointPillars), P = kept points over the whole batch
        pillar  (P,) long: pillar slot of each point, in [0, n_pillars)
        cells   (n_pillars,) long: flat canvas index b * H * W + h * W + w of each pillar
        n_dropped_range, n_dropped_full: points outside the range / beyond max_points per pillar
    When a pillar has more than `max_points` points the newest (smallest dt) are kept, ties broken
    by position, so the result does not depend on the order of the input points.
    """
    H, W = radar_hw
    x_min, y_min, z_min, x_max, y_max, z_max = pc_range
    dev = points[0].device if len(points) else torch.device("cpu")
    for i, p in enumerate(points):
        if not torch.is_tensor(p) or p.dim() != 2 or p.shape[1] != POINT_DIM:
            got = tuple(p.shape) if torch.is_tensor(p) else type(p).__name__
            raise ValueError(f"radar[{i}]: expected shape (N, {POINT_DIM}) = x, y, z, rcs, vx_comp, "
                             f"vy_comp, dt; got {got}")
        bad = ~torch.isfinite(p).all(1)
        if bad.any():
            raise ValueError(f"radar[{i}]: {int(bad.sum())} of {len(p)} points contain NaN/Inf")
    # float64 input stays float64 (the reference tests run the encoder in float64)
    dtype = torch.float64 if any(p.dtype == torch.float64 for p in points) else torch.float32
    pts = torch.cat([p.to(dtype) for p in points]) if points else torch.zeros(0, POINT_DIM)
    bidx = torch.cat([torch.full((len(p),), i, dtype=torch.long, device=dev) for i, p in enumerate(points)]) \
        if points else torch.zeros(0, dtype=torch.long)
    dx, dy = (x_max - x_min) / W, (y_max - y_min) / H
    ix = torch.floor((pts[:, 0] - x_min) / dx).long()
    iy = torch.floor((pts[:, 1] - y_min) / dy).long()
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H) & (pts[:, 2] >= z_min) & (pts[:, 2] <= z_max)
    n_range = int((~inside).sum())
    pts, bidx, ix, iy = pts[inside], bidx[inside], ix[inside], iy[inside]
    cell = bidx * (H * W) + iy * W + ix
    # order-independent ranking inside each pillar: stable sorts from the least significant key
    order = torch.arange(len(pts), device=pts.device)
    for key in (pts[:, 1], pts[:, 0], pts[:, 6], cell):
        order = order[torch.sort(key[order], stable=True)[1]]
    pts, cell = pts[order], cell[order]
    cells, pillar, counts = torch.unique_consecutive(cell, return_inverse=True, return_counts=True)
    first = torch.cumsum(counts, 0) - counts                               # first index of each pillar
    rank = torch.arange(len(pts), device=pts.device) - first[pillar]
    keep = rank < max_points
    n_full = int((~keep).sum())
    pts, pillar = pts[keep], pillar[keep]
    n = pts.new_zeros(len(cells)).index_add_(0, pillar, pts.new_ones(len(pts)))
    mean = pts.new_zeros(len(cells), 3).index_add_(0, pillar, pts[:, :3]) / n.clamp(min=1)[:, None]
    hw = cells % (H * W)
    col, row = (hw % W).to(pts.dtype), (hw // W).to(pts.dtype)
    centre = torch.stack([x_min + (col + 0.5) * dx, y_min + (row + 0.5) * dy,
                          torch.full_like(col, 0.5 * (z_min + z_max))], -1)
    feats = torch.cat([pts, pts[:, :3] - mean[pillar], pts[:, :3] - centre[pillar]], -1)   # (P, 13)
    return {"feats": feats, "pillar": pillar, "cells": cells, "n_dropped_range": n_range,
            "n_dropped_full": n_full}


class PillarFeatureNet(nn.Module):
    """PFN: Linear (no bias) -> BatchNorm1d (eps 1e-3, momentum 0.01) -> ReLU -> max over points."""

    def __init__(self, in_dim, out_dim):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=False)
        self.norm = nn.BatchNorm1d(out_dim, eps=1e-3, momentum=0.01)

    def forward(self, feats, pillar, n_pillars):
        x = self.linear(feats)                                               # (P, C)
        if self.training and len(x) < 2 and isinstance(self.norm, nn.BatchNorm1d):
            # batch statistics need >= 2 points: with fewer, normalise with the running statistics
            x = F.batch_norm(x, self.norm.running_mean, self.norm.running_var, self.norm.weight,
                             self.norm.bias, False, 0.0, self.norm.eps)
        else:
            x = self.norm(x)        # may be swapped for a cross-rank BatchNorm under DDP (train.py)
        x = F.relu(x)
        # max over the points of each pillar; ReLU output >= 0 so a zero init is the identity
        return x.new_zeros(n_pillars, x.shape[1]).scatter_reduce(
            0, pillar[:, None].expand(-1, x.shape[1]), x, reduce="amax", include_self=True)


class RadarEncoder(nn.Module):
    """PointPillars radar encoder with ego-motion awareness (Eq. 3) and residual spatial
    calibration (Eq. 4). `ego_aware=False, calibrate=False` is plain PointPillars.

    Eq. (3)  F~_rad = F_pill + Broadcast(MLP(c_t))
    Eq. (4)  F_rad  = F~_rad + psi(Proj(F~_rad) (+) P_bev)     ((+) = channel concatenation)

    Broadcast adds MLP(c_t) to every cell of the radar map, the empty ones included (the paper). The
    MLP has PyTorch's default init (the paper gives none).
    """

    def __init__(self, dim, pc_range, radar_hw, pfn_dim=64, max_points=10, ego_aware=True,
                 calibrate=True, calib_dim=None, pos_dim=None):
        super().__init__()
        self.pc_range, self.radar_hw, self.max_points = list(pc_range), tuple(radar_hw), max_points
        self.ego_aware, self.calibrate = ego_aware, calibrate
        self.pfn = PillarFeatureNet(POINT_DIM + 6, pfn_dim)
        # a small 2-D BEV backbone after the scatter (PointPillars has one), to spread sparse returns
        self.bev_net = nn.Sequential(
            nn.Conv2d(pfn_dim, dim, 3, padding=1, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True),
            nn.Conv2d(dim, dim, 3, padding=1, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True))
        if ego_aware:
            self.ego_mlp = nn.Sequential(nn.Linear(EGO_DIM, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        if calibrate:
            calib_dim = calib_dim or dim // 4
            pos_dim = pos_dim or dim
            self.proj = nn.Conv2d(dim, calib_dim, 1)                         # Proj
            self.psi = nn.Sequential(nn.Conv2d(calib_dim + pos_dim, dim, 3, padding=1),
                                     nn.ReLU(inplace=True), nn.Conv2d(dim, dim, 1))   # psi
            nn.init.zeros_(self.psi[-1].weight)                              # starts as the identity
            nn.init.zeros_(self.psi[-1].bias)

    def forward(self, points, ego_state=None, bev_pos=None):
        """points: list (B) of (N_i, 7); ego_state (B, 5) = c_t; bev_pos (1|B, C_pos, H_r, W_r) = P_bev on
        the radar grid. Returns F_rad (B, C, H_r, W_r)."""
        B = len(points)
        H, W = self.radar_hw
        g = pillarize(points, self.pc_range, self.radar_hw, self.max_points)
        pillars = self.pfn(g["feats"], g["pillar"], len(g["cells"]))         # (n_pillars, pfn_dim)
        canvas = pillars.new_zeros(B * H * W, pillars.shape[1]).index_copy(0, g["cells"], pillars)
        f_pill = self.bev_net(canvas.view(B, H, W, -1).permute(0, 3, 1, 2))  # (B, C, H, W)
        f = f_pill
        if self.ego_aware:
            if ego_state is None or ego_state.shape != (B, EGO_DIM):
                raise ValueError(f"ego_aware=True needs ego_state c_t of shape ({B}, {EGO_DIM})")
            f = f + self.ego_mlp(ego_state)[:, :, None, None]               # Eq. (3), (B, C, 1, 1) broadcast
        if self.calibrate:
            if bev_pos is None or bev_pos.dim() != 4 or bev_pos.shape[-2:] != (H, W):
                raise ValueError(f"calibrate=True needs bev_pos P_bev of shape (1|B, C_pos, {H}, {W})")
            pos = bev_pos.expand(B, -1, -1, -1)
            f = f + self.psi(torch.cat([self.proj(f), pos], 1))             # Eq. (4)
        return f
