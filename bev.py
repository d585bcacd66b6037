"""The camera-radar spatiotemporal BEV backbone of CRISP (paper Sec. 3.3), Eq. (1), (2), (5)-(15).

Grid convention (the one used everywhere in this repo)
-------------------------------------------------------
- Ego frame: x forward, y left, z up (nuScenes). pc_range = [x_min, y_min, z_min, x_max, y_max, z_max].
- A BEV tensor is (B, C, H, W): row h runs along y, column w along x. Cell centres:
      x = x_min + (w + 0.5) * (x_max - x_min) / W,   y = y_min + (h + 0.5) * (y_max - y_min) / H.
- Flattened query index = h * W + w, so a query tensor is (B, N = H * W, C).
- Normalised BEV coordinates in [0, 1] are ((w + 0.5) / W, (h + 0.5) / H), ordered (x, y), which is
  what `ms_deform_attn` and `F.grid_sample(align_corners=False)` expect.

One encoder layer (Sec. 3.3): radar-enhanced TSA (Eq. 5-10) -> multimodal feature rendering
(SCA Eq. 1/11, RCA Eq. 12, MIG Eq. 13-14) -> FFN + LN (Eq. 15). With `modality="camera"` and
`rendering="latent"` the layer is BEVFormer's (TSA -> SCA -> FFN) with ViDAR's latent rendering in
layer `render_layer`: the ViDAR baseline.

The attention here is the plain reading (Deformable-DETR's `ms_deform_attn_core_pytorch`). bev_fast.py
holds a CPU-tuned forward of DeformAttn, TSA and SCA, same parameters and values (to float rounding):
`bev_fast.use_fast(model)` switches a model to it, as crisp.CRISP does by default.
"""
import math
import re

import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.utils.checkpoint


# --------------------------------------------------------------------------- grid helpers

def bev_cell_centres(pc_range, H, W, device=None, dtype=torch.float32):
    """Metric cell centres (H, W, 2) as (x, y), following the grid convention above."""
    x_min, y_min, _, x_max, y_max, _ = pc_range
    xs = x_min + (torch.arange(W, device=device, dtype=dtype) + 0.5) * (x_max - x_min) / W
    ys = y_min + (torch.arange(H, device=device, dtype=dtype) + 0.5) * (y_max - y_min) / H
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([xx, yy], dim=-1)


def bev_ref_points(H, W, device=None, dtype=torch.float32):
    """Normalised 2-D reference points (H * W, 2) in [0, 1], ordered (x, y), index h * W + w."""
    xs = (torch.arange(W, device=device, dtype=dtype) + 0.5) / W
    ys = (torch.arange(H, device=device, dtype=dtype) + 0.5) / H
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([xx, yy], dim=-1).reshape(H * W, 2)


def check_shape(name, t, shape):
    """Raise ValueError naming the expected shape; None in `shape` matches any size."""
    if not torch.is_tensor(t) or t.dim() != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, t.shape)):
        got = tuple(t.shape) if torch.is_tensor(t) else type(t).__name__
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {got}")


# --------------------------------------------------------------------------- deformable attention core

def level_sizes(value, spatial_shapes, levels):
    """[H_l * W_l] of each level; ValueError unless spatial_shapes is (levels, 2) and sums to value's S."""
    if spatial_shapes.shape != (levels, 2):
        raise ValueError(f"spatial_shapes: expected shape ({levels}, 2), got {tuple(spatial_shapes.shape)}")
    sizes = [int(h) * int(w) for h, w in spatial_shapes.tolist()]
    if sum(sizes) != value.shape[1]:
        raise ValueError(f"value: expected S = sum(H_l * W_l) = {sum(sizes)}, got {value.shape[1]}")
    return sizes


def ms_deform_attn(value, spatial_shapes, sampling_locations, attention_weights):
    """Multi-scale deformable attention (Deformable-DETR's `ms_deform_attn_core_pytorch`, mmcv's
    `multi_scale_deformable_attn_pytorch`), same signature, so a fused kernel can be swapped in:

        out_q = sum_l sum_p  A_{q,l,p} * bilinear(V_l, loc_{q,l,p})

    value (B, S, heads, d), S = sum_l H_l * W_l, levels concatenated in order; spatial_shapes (L, 2) long,
    rows (H_l, W_l); sampling_locations (B, Nq, heads, L, P, 2), (x, y) normalised to [0, 1];
    attention_weights (B, Nq, heads, L, P). Returns (B, Nq, heads * d). bilinear: grid_sample at
    2 * loc - 1, zeros padding, align_corners=False (pixel centres at (i + 0.5) / size).
    """
    B, S, heads, d = value.shape
    _, Nq, _, L, P, _ = sampling_locations.shape
    sizes = level_sizes(value, spatial_shapes, L)
    grids = 2 * sampling_locations - 1                                      # (B, Nq, heads, L, P, 2)
    samples = []
    for lvl, (value_l, (H_l, W_l)) in enumerate(zip(value.split(sizes, dim=1), spatial_shapes.tolist())):
        # (B, H_l * W_l, heads, d) -> (B * heads, d, H_l, W_l)
        value_l = value_l.flatten(2).transpose(1, 2).reshape(B * heads, d, H_l, W_l)
        # (B, Nq, heads, P, 2) -> (B * heads, Nq, P, 2)
        grid_l = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)
        samples.append(F.grid_sample(value_l, grid_l, mode="bilinear", padding_mode="zeros",
                                     align_corners=False))                  # (B * heads, d, Nq, P)
    # (B, Nq, heads, L, P) -> (B * heads, 1, Nq, L * P)
    weights = attention_weights.transpose(1, 2).reshape(B * heads, 1, Nq, L * P)
    out = (torch.stack(samples, dim=-2).flatten(-2) * weights).sum(-1)       # (B * heads, d, Nq)
    return out.view(B, heads * d, Nq).transpose(1, 2).contiguous()


def _direction_grid_bias(heads, levels, points):
    """BEVFormer/Deformable-DETR offset init: head k looks along angle 2*pi*k/heads, point i at i+1."""
    theta = torch.arange(heads, dtype=torch.float32) * (2.0 * math.pi / heads)
    grid = torch.stack([theta.cos(), theta.sin()], -1)
    grid = grid / grid.abs().max(-1, keepdim=True)[0]                       # (heads, 2)
    grid = grid.view(heads, 1, 1, 2).repeat(1, levels, points, 1)
    grid = grid * torch.arange(1, points + 1, dtype=torch.float32).view(1, 1, points, 1)
    return grid.flatten()                                                   # (heads*levels*points*2,)


class DeformAttn(nn.Module):
    """Deformable attention (Deformable-DETR) over a flattened multi-level value map.

    Offsets and softmax weights are predicted from the query; `n_anchors` > 1 splits the P points
    of every head across several reference points per query (BEVFormer's SCA: 4 pillar heights,
    2 points each). Offsets are in units of each level's cells (divided by (W_l, H_l)).
    No output projection: callers own theirs (W_cam, W_rad, Linear_o).

    Output rows of the linears, laid out as in BEVFormer's checkpoints:
        sampling_offsets   (heads, levels, P // A, A, 2)   anchors inner (MSDeformableAttention3D)
        attention_weights  (heads, levels, P // A, A)      softmax over levels x points per head
    With A = n_anchors = 1 this is Deformable-DETR's MSDeformAttn (heads, levels, P, 2).
    Init: Deformable-DETR's direction grid, head k along angle 2*pi*k/heads, point i of anchor a at
    a*(P/A) + i + 1 cells; MSDeformableAttention3D's own init puts it at i*A + a + 1 (same for A = 1).
    """

    def __init__(self, dim, heads, levels=1, points=4, n_anchors=1):
        super().__init__()
        if dim % heads or points % n_anchors:
            raise ValueError(f"need dim % heads == 0 and points % n_anchors == 0, got {dim}, {heads}, "
                             f"{points}, {n_anchors}")
        self.heads, self.levels, self.points, self.n_anchors = heads, levels, points, n_anchors
        self.sampling_offsets = nn.Linear(dim, heads * levels * points * 2)
        self.attention_weights = nn.Linear(dim, heads * levels * points)
        self.value_proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.sampling_offsets.weight)
        # the grid in (heads, levels, A, P // A) order, stored anchors inner
        grid = _direction_grid_bias(heads, levels, points).view(heads, levels, n_anchors, -1, 2)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.transpose(2, 3).flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def forward(self, query, value, spatial_shapes, ref):
        """query (B, Nq, C); value (B, S, C); spatial_shapes (L, 2); ref (B, Nq, n_anchors, 2) in [0, 1]
        as (x, y). Returns (B, Nq, C)."""
        B, Nq, _ = query.shape
        h, L, P, A = self.heads, self.levels, self.points, self.n_anchors
        v = self.value_proj(value).view(B, value.shape[1], h, -1)            # (B, S, heads, d)
        # Delta p, in cells of each level: (B, Nq, heads, L, P // A, A, 2)
        off = self.sampling_offsets(query).view(B, Nq, h, L, P // A, A, 2)
        # A_{h,l,p}: softmax over the levels and points of each head
        attn = self.attention_weights(query).view(B, Nq, h, L * P).softmax(-1).view(B, Nq, h, L, P)
        # loc = ref_a + Delta p / (W_l, H_l), point p = i * A + a of anchor a
        norm = spatial_shapes.flip(-1).to(query.dtype)                      # (L, 2) as (W_l, H_l)
        loc = ref[:, :, None, None, None] + off / norm[:, None, None]
        return ms_deform_attn(v, spatial_shapes, loc.reshape(B, Nq, h, L, P, 2), attn)


def flatten_levels(feats):
    """List of (B', C, H_l, W_l) -> value (B', S, C) and spatial_shapes (L, 2) long."""
    shapes = torch.tensor([f.shape[-2:] for f in feats], dtype=torch.long, device=feats[0].device)
    value = torch.cat([f.flatten(2).transpose(1, 2) for f in feats], dim=1)  # (B', S, C)
    return value, shapes


# --------------------------------------------------------------------------- ego alignment (Eq. 2)

def ego_align(prev_bev, cur_to_prev, pc_range):
    """B_{t-1}^ego of Eq. (2): warp the previous BEV map into the current ego frame.

    prev_bev (B, C, H, W) in the previous ego frame; cur_to_prev (B, 4, 4) maps a point of the
    current ego frame into the previous one. For every current cell centre p (on z = 0) we read
    prev_bev at cur_to_prev @ p with bilinear sampling; cells with no history read zeros.
    Full SE(2) motion (yaw + translation) around the ego origin, for any grid size.
    """
    check_shape("prev_bev", prev_bev, (None, None, None, None))
    B, C, H, W = prev_bev.shape
    check_shape("cur_to_prev", cur_to_prev, (B, 4, 4))
    x_min, y_min, _, x_max, y_max, _ = pc_range
    xy = bev_cell_centres(pc_range, H, W, prev_bev.device).to(prev_bev.dtype)  # (H, W, 2)
    R = cur_to_prev[:, :2, :2].to(prev_bev.dtype)                           # (B, 2, 2)
    t = cur_to_prev[:, :2, 3].to(prev_bev.dtype)                            # (B, 2)
    xy_prev = torch.einsum("bij,hwj->bhwi", R, xy) + t[:, None, None, :]    # (B, H, W, 2)
    lo = xy.new_tensor([x_min, y_min])
    span = xy.new_tensor([x_max - x_min, y_max - y_min])
    grid = 2 * (xy_prev - lo) / span - 1                                    # grid[..., 0] = x -> width
    return F.grid_sample(prev_bev, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


# --------------------------------------------------------------------------- temporal self-attention

class TemporalSelfAttention(nn.Module):
    """Standard TSA (Eq. 2: radar_prime=False, temporal_gate=False) and radar-enhanced TSA (Eq. 5-10).

    The current queue entry's value: with radar priming it is this layer's primed query Q^ (the
    paper). Without it (standard TSA) the encoder passes `cur_value` = Q^(0), the initial query,
    as BEVFormer and ViDAR stack the queue [B_{t-1}^ego, Q^(0)] once before the layer loop; with no
    history both entries are this layer's query, as in BEVFormer.

    f_tsa's output rows are laid out as BEVFormer's TemporalSelfAttention (1 level), heads outer:
        sampling_offsets   (heads, queue=2, 1, P, 2),   attention_weights  (heads, queue=2, 1, P)
    queue entry 0 = history, 1 = current; softmax over the P points of each (head, entry).
    """

    def __init__(self, dim, heads=8, points=4, dropout=0.1, radar_prime=True, temporal_gate=True):
        super().__init__()
        self.heads, self.points = heads, points
        self.radar_prime, self.temporal_gate = radar_prime, temporal_gate
        if radar_prime:
            self.radar_proj = nn.Linear(dim, dim)                            # Linear_r
            self.radar_gate = nn.Linear(dim, dim)                            # Linear_q
        if temporal_gate:
            self.temporal_gate_mlp = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True),
                                                   nn.Linear(dim, dim))      # phi_temp
        # f_tsa: offsets and weights for both queue entries from concat(history, query + pos) (2C)
        self.sampling_offsets = nn.Linear(2 * dim, 2 * heads * points * 2)
        self.attention_weights = nn.Linear(2 * dim, 2 * heads * points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)                              # Linear_o
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)
        nn.init.zeros_(self.sampling_offsets.weight)
        with torch.no_grad():   # the direction grid repeated over the queue, as BEVFormer's init
            self.sampling_offsets.bias.copy_(_direction_grid_bias(heads, 2, points))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def check_inputs(self, hist, radar_bev, cur_value):
        """ValueError for an input the switches do not take, or lack."""
        if cur_value is not None and (self.radar_prime or hist is None):
            raise ValueError("cur_value: only the standard TSA with history takes the current value "
                             "(radar-enhanced TSA attends over its own primed query Q^)")
        if self.radar_prime and radar_bev is None:
            raise ValueError("radar_prime=True needs the radar BEV feature F_rad (B, N, C)")

    def forward(self, query, bev_pos, hist, radar_bev, bev_hw, ref_2d, cur_value=None):
        """query (B, N, C) = Q^(l-1); bev_pos (1|B, N, C) = P_bev; hist (B, N, C) = B_{t-1}^ego or
        None (then the current query stands in, as in BEVFormer); radar_bev (B, N, C) = F_rad on the
        BEV grid or None; bev_hw (H, W); ref_2d (N, 2) in [0, 1]; cur_value (B, N, C): the current
        entry's value (standard TSA only), None = this layer's query. Returns Q_tsa (B, N, C)."""
        self.check_inputs(hist, radar_bev, cur_value)
        B, N, C = query.shape
        h, P = self.heads, self.points
        H, W = bev_hw
        if self.radar_prime:
            # Eq. (5): r = Linear_r(F_rad), g_q = sigmoid(Linear_q(Q^(l-1)))
            r, g_q = self.radar_proj(radar_bev), torch.sigmoid(self.radar_gate(query))
            # Eq. (6): Q^ = Q^(l-1) + g_q * r      (without radar priming Q^ = Q^(l-1))
            query = query + g_q * r
        # Eq. (7): Q_p = Q^ + P_bev
        q_pos = query + bev_pos
        # Eq. (2): the queue V = [B_{t-1}^ego, Q^]; Delta p, A = f_tsa(concat(B_{t-1}^ego, Q_p)), rows
        # (heads, queue, 1 level, P, 2), softmax over the P points of each entry
        hist = query if hist is None else hist
        cur = query if cur_value is None else cur_value
        z = torch.cat([hist, q_pos], -1)                                     # (B, N, 2C)
        off = self.sampling_offsets(z).view(B, N, h, 2, 1, P, 2)
        attn = self.attention_weights(z).view(B, N, h, 2, 1, P).softmax(-1)
        loc = ref_2d[None, :, None, None, None, None] + off / off.new_tensor([W, H])
        shapes = torch.tensor([[H, W]], device=query.device)
        # O_e = DA(Q_p, V_e) for e = hist, cur: entry e of loc and attn as the one level
        o_hist, o_cur = (ms_deform_attn(self.value_proj(v).view(B, N, h, C // h), shapes, loc[:, :, :, e],
                                        attn[:, :, :, e]) for e, v in enumerate((hist, cur)))
        # Eq. (8): g_temp = sigmoid(phi_temp(Q_p))      (without the gate: 1/2, the fixed average of Eq. 2)
        g_temp = torch.sigmoid(self.temporal_gate_mlp(q_pos)) if self.temporal_gate else 0.5
        # Eq. (9): O_temp = g_temp * O_cur + (1 - g_temp) * O_hist
        o_temp = g_temp * o_cur + (1 - g_temp) * o_hist
        # Eq. (10): Q_tsa = LN(Q^ + Dropout(Linear_o(O_temp)))
        return self.norm(query + self.dropout(self.output_proj(o_temp)))


# --------------------------------------------------------------------------- spatial cross-attention

def pillar_points(pc_range, H, W, n_heights, device=None):
    """3-D reference points (N, n_heights, 3): each BEV cell centre at BEVFormer's pillar heights

        z_k = z_min + linspace(0.5, Z_r - 0.5, n_heights)_k / Z_r * (z_max - z_min),  Z_r = z_max - z_min (m)

    i.e. from 0.5 m above z_min to 0.5 m below z_max (-4.5, -2.17, 0.17, 2.5 m for 4 over [-5, 3])."""
    z_min, z_max = float(pc_range[2]), float(pc_range[5])
    z_r = z_max - z_min
    if z_r <= 1.0:
        raise ValueError(f"pc_range: BEVFormer's pillar heights need z_max - z_min > 1 m, got {z_r}")
    xy = bev_cell_centres(pc_range, H, W, device).view(H * W, 1, 2).expand(-1, n_heights, -1)
    z = z_min + torch.linspace(0.5, z_r - 0.5, n_heights, dtype=torch.float64) / z_r * (z_max - z_min)
    z = z.to(device=device, dtype=torch.float32)
    return torch.cat([xy, z.view(1, n_heights, 1).expand(H * W, -1, -1)], -1)


def project_to_cameras(points, lidar2img, img_hw, eps=1e-5):
    """points (N, Z, 3) in the ego frame; lidar2img (B, N_cam, 4, 4); img_hw (H_img, W_img).
    Returns normalised pixel coordinates uv (B, N_cam, N, Z, 2) in [0, 1] (u along the width) and
    valid (B, N_cam, N, Z): depth > eps and strictly inside the image."""
    pts = torch.cat([points, torch.ones_like(points[..., :1])], -1)          # (N, Z, 4)
    cam = torch.einsum("bcij,nzj->bcnzi", lidar2img.to(pts.dtype), pts)      # (B, N_cam, N, Z, 4)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp(min=eps)[..., None]
    uv = uv / uv.new_tensor([img_hw[1], img_hw[0]])
    valid = (depth > eps) & (uv > 0).all(-1) & (uv < 1).all(-1)
    return uv, valid


class SpatialCrossAttention(nn.Module):
    """SCA, Eq. (1) and the camera branch of Eq. (11). Every query attends to every camera, the views it
    does not hit masked out; |V_hit| is clamped to >= 1, so a query no camera sees gets exactly zero, never
    NaN. BEVFormer attends only each camera's hit queries (rebatching), as bev_fast.py does: same values.
    `dropout` is BEVFormer's on the SCA output, used only in the BEVFormer/ViDAR layer (rendering="latent");
    CRISP's Eq. (11) has none, so the multimodal layer builds it with 0.
    """

    def __init__(self, dim, heads=8, levels=4, points=8, n_heights=4, dropout=0.0):
        super().__init__()
        self.attn = DeformAttn(dim, heads, levels, points, n_anchors=n_heights)
        self.output_proj = nn.Linear(dim, dim)                              # W_cam
        self.dropout = nn.Dropout(dropout)

    def forward(self, query, cam_value, uv, valid):
        """query (B, N, C); cam_value = `flatten_levels` of the (B * N_cam)-batched image levels, i.e.
        (value (B*N_cam, S, C), spatial_shapes (L, 2)), flattened once per frame and shared by all
        layers; uv (B, N_cam, N, Z, 2) and valid (B, N_cam, N, Z) from `project_to_cameras`.
        Returns dQ_cam (B, N, C)."""
        B, N, C = query.shape
        n_cam = valid.shape[1]
        hit = valid.any(-1)                                                  # (B, N_cam, N): V_hit
        value, shapes = cam_value                                            # (B*N_cam, S, C), (L, 2)
        # DA(Q_p, P_p^i, F^i) of every camera i, at its projected pillar points: (B*N_cam, N, C)
        out = self.attn(query[:, None].expand(-1, n_cam, -1, -1).flatten(0, 1), value, shapes, uv.flatten(0, 1))
        # Eq. (1): SCA(Q_p, F) = 1/|V_hit| * sum_{i in V_hit} DA(Q_p, P_p^i, F^i)
        acc = (out.view(B, n_cam, N, C) * hit[..., None]).sum(1)
        o_cam = acc / hit.sum(1).clamp(min=1).to(query.dtype)[..., None]
        # Eq. (11): O_cam = SCA(Q_pre, F_cam), dQ_cam = W_cam O_cam
        return self.dropout(self.output_proj(o_cam))


class RadarCrossAttention(nn.Module):
    """RCA, Eq. (12): O_rad = RCA(Q_pre, F_rad), dQ_rad = W_rad O_rad. BEV-to-BEV deformable
    attention over the radar BEV map with 2-D reference points (no projection or visibility). The radar
    map may have its own grid (H_r, W_r) over the same pc_range: the reference point of query (h, w) is
    its normalised cell centre, the same metric (x, y) on either grid; offsets are in radar cells.
    No dropout: Eq. (12) has none."""

    def __init__(self, dim, heads=8, points=4):
        super().__init__()
        self.attn = DeformAttn(dim, heads, 1, points)
        self.output_proj = nn.Linear(dim, dim)                              # W_rad

    def forward(self, query, radar_map, ref_2d):
        """query (B, N, C); radar_map (B, C, H_r, W_r) = F_rad; ref_2d (N, 2); returns dQ_rad (B, N, C)."""
        shapes = torch.tensor([list(radar_map.shape[-2:])], device=query.device)
        value = radar_map.flatten(2).transpose(1, 2)                         # (B, H_r * W_r, C)
        ref = ref_2d[None, :, None, :].expand(query.shape[0], -1, -1, -1)    # (B, N, 1, 2)
        return self.output_proj(self.attn(query, value, shapes, ref))


def radar_on_bev_grid(radar_map, bev_hw):
    """F_rad (B, C, H_r, W_r) on its pillar grid -> (B, C, H, W) on the BEV grid (same pc_range), for the
    per-query radar feature of Eq. (5), r = Linear_r(F_rad): bilinear resampling with
    align_corners=False, so BEV cell centre (x, y) reads the radar map at the same metric (x, y)
    (cells outside the radar centres clamp to the border). The identity when the grids agree."""
    if tuple(radar_map.shape[-2:]) == tuple(bev_hw):
        return radar_map
    return F.interpolate(radar_map, size=tuple(bev_hw), mode="bilinear", align_corners=False)


# --------------------------------------------------------------------------- modality innovation gate

class ModalityInnovationGate(nn.Module):
    """MIG, Eq. (13)-(14), and the two alternatives of the rendering ablation table.

    innovation (Eq. 13-14):  g_m = sigmoid(phi_m(Q_pre)), one gate per channel group, broadcast
                             inside the group; Q_rend = Q_pre + g_cam * dQ_cam + g_rad * dQ_rad.
                             The gates are independent sigmoids, not a softmax.
    scalar:                  one adaptive scalar weight per modality (softmax over two learned
                             scalars): Q_rend = Q_pre + a_cam dQ_cam + a_rad dQ_rad.
    full:                    our reading of "gates on the whole modality features": the gates act
                             on each modality's updated feature instead of its innovation,
                             Q_rend = g_cam * (Q_pre + dQ_cam) + g_rad * (Q_pre + dQ_rad).
    """

    def __init__(self, dim, groups=8, fusion="innovation", modalities=("cam", "rad")):
        super().__init__()
        if fusion not in ("innovation", "scalar", "full"):
            raise ValueError(f"fusion: expected 'innovation', 'scalar' or 'full', got {fusion!r}")
        if dim % groups:
            raise ValueError(f"MIG groups must divide dim, got dim={dim}, groups={groups}")
        self.fusion, self.groups, self.modalities = fusion, groups, tuple(modalities)
        if fusion == "scalar":
            self.scalar_logits = nn.Parameter(torch.zeros(len(self.modalities)))
        else:
            # phi_cam, phi_rad: lightweight MLPs predicting one gate per group
            self.phi = nn.ModuleDict({m: nn.Sequential(nn.Linear(dim, dim // 4), nn.ReLU(inplace=True),
                                                       nn.Linear(dim // 4, groups))
                                      for m in self.modalities})

    def gates(self, q_pre):
        """Per-modality gates (B, N, C), broadcast within each of the `groups` channel groups."""
        B, N, C = q_pre.shape
        if self.fusion == "scalar":
            w = self.scalar_logits.softmax(0)
            return {m: w[i].expand(B, N, C) for i, m in enumerate(self.modalities)}
        # Eq. (13): (B, N, groups) -> (B, N, groups, C/groups) -> (B, N, C)
        return {m: torch.sigmoid(self.phi[m](q_pre))[..., None].expand(B, N, self.groups, C // self.groups)
                .reshape(B, N, C) for m in self.modalities}

    def forward(self, q_pre, innovations, gates=None):
        """q_pre (B, N, C); innovations {"cam": dQ_cam, "rad": dQ_rad} (B, N, C) each; `gates`
        overrides the predicted ones (for tests/analysis). Returns Q_rend (B, N, C)."""
        gates = self.gates(q_pre) if gates is None else gates
        if self.fusion == "full":
            return sum(gates[m] * (q_pre + innovations[m]) for m in self.modalities)
        return q_pre + sum(gates[m] * innovations[m] for m in self.modalities)   # Eq. (14)


# --------------------------------------------------------------------------- ViDAR latent rendering

class LatentRendering(nn.Module):
    """ViDAR's latent rendering, the operator of the camera-only (ViDAR) baseline that CRISP replaces.

    Facts from ViDAR's released operator and configs (no code copied). Normalised BEV coordinates
    c_q in [0, 1] (the grid convention above); per cell q the ray from the centre through q has the
    unit direction u_q = (c_q - 0.5) / |c_q - 0.5| and K = 256 samples

        s_k = 0.5 + u_q * t_k,   t_k = (k + 0.5) * d,   d = grid_step / (min(H, W) // 2),  grid_step 0.5

    stepping outward, past q, to the grid boundary. With Z height bins and p = sigmoid(sigma),
    sigma = Linear(C, Z) logits read by bilinear interpolation (grid_sample, zeros outside):

        first hit      P_z(q) = p_z(q) * prod_{k: t_k < |c_q - 0.5|} (1 - p_z(s_k))
        pooling        w_z(q, k) = m_qk P_z(s_k) / (sum_k m_qk P_z(s_k) + 1e-3),   m_qk = [t_k < b_q]
                       (P_z(s_k): the P map resampled bilinearly; b_q = 0.5 min(1/|u_x|, 1/|u_y|) is
                       where the ray leaves the BEV square)
        ray feature    r_g(q) = sum_k w_z(q, k) f_g(s_k),  f = Linear(C, 16) F, channel g in group
                       z = g // (16 / Z)
        output         out(q) = Linear(16, C)(r(q)), channel group z (of C / Z) times P_z(q); no
                       residual (the layer's FFN follows).

    Weights are xavier-uniform, biases PyTorch's default, as ViDAR's transformer initialises them.
    Samples past every cell's boundary are never used, so only the first K_eff <= K are computed
    (same result). The centre cell of an odd x odd grid has u = 0 (ViDAR's nan_to_num): its K
    samples all sit on the centre, kept as one sample of multiplicity K.
    """

    def __init__(self, dim, bev_hw, n_bins=16, latent=16, grid_num=256, grid_step=0.5, eps=1e-3):
        super().__init__()
        if latent % n_bins or dim % n_bins:
            raise ValueError(f"latent rendering: the height bins Z must divide the {latent}-channel "
                             f"projection and dim, got Z={n_bins}, dim={dim}")
        H, W = bev_hw
        if min(H, W) < 2:
            raise ValueError(f"latent rendering: needs a BEV grid of at least 2 x 2, got {H} x {W}")
        self.sigma = nn.Linear(dim, n_bins)                                  # height-bin logits
        self.latent = nn.Linear(dim, latent)                                 # C -> 16
        self.back = nn.Linear(latent, dim)                                   # 16 -> C
        for lin in (self.sigma, self.latent, self.back):
            nn.init.xavier_uniform_(lin.weight)
        self.n_bins, self.eps, self.bev_hw = n_bins, eps, (H, W)
        # ray geometry in float64 (ties such as t_k == |c_q - 0.5| decided once, not per dtype)
        c = bev_ref_points(H, W, dtype=torch.float64)                        # (N, 2)
        rel = c - 0.5
        r = rel.norm(dim=-1)                                                 # (N,) |c_q - 0.5|
        u = torch.nan_to_num(rel / r[:, None])                               # (N, 2), 0 at the centre
        t = (torch.arange(grid_num, dtype=torch.float64) + 0.5) * (grid_step / (min(H, W) // 2))
        b = 0.5 * torch.minimum(1 / u[:, 0].abs(), 1 / u[:, 1].abs())        # (N,), inf at the centre
        pool = (t[None] < b[:, None]).double()                               # (N, K) m_qk
        centre = torch.isinf(b)
        k_eff = max(int(pool[~centre].sum(-1).max()) if (~centre).any() else 1, 1)
        pool = pool[:, :k_eff]
        pool[centre] = 0.0
        pool[centre, 0] = float(grid_num)                                    # K coincident samples
        t = t[:k_eff]
        self.register_buffer("grid", (2 * (0.5 + u[:, None, :] * t[None, :, None]) - 1), persistent=False)
        self.register_buffer("nearer", (t[None] < r[:, None]).double(), persistent=False)  # (N, K_eff)
        self.register_buffer("pool", pool, persistent=False)                 # (N, K_eff)

    def forward(self, query):
        """query (B, N, C) -> rendered (B, N, C)."""
        B, N, C = query.shape
        H, W = self.bev_hw
        Z = self.n_bins
        check_shape("query", query, (None, H * W, None))
        grid = self.grid.to(query.dtype)[None].expand(B, -1, -1, -1)         # (B, N, K, 2) in [-1, 1]
        sigma = self.sigma(query)                                            # (B, N, Z)
        # (B, N, Z + 16) -> (B, Z + 16, H, W): logits and the 16-channel projection, sampled together
        maps = torch.cat([sigma, self.latent(query)], -1).transpose(1, 2).reshape(B, -1, H, W)
        samp = F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros",
                             align_corners=False)                            # (B, Z + 16, N, K)
        # log(1 - p) = logsigmoid(-sigma): finite values and gradients for any logit
        log_free = (F.logsigmoid(-samp[:, :Z]) * self.nearer.to(query.dtype)).sum(-1)   # (B, Z, N)
        P = torch.sigmoid(sigma).transpose(1, 2) * log_free.exp()            # (B, Z, N): P_z(q)
        P_ray = F.grid_sample(P.reshape(B, Z, H, W), grid, mode="bilinear", padding_mode="zeros",
                              align_corners=False) * self.pool.to(query.dtype)   # (B, Z, N, K)
        w = P_ray / (P_ray.sum(-1, keepdim=True) + self.eps)
        feat = samp[:, Z:]                                                   # (B, 16, N, K)
        # (B, 16, N, K) -> (B, Z, 16 / Z, N, K): channel group z pooled with bin z's weights
        ray = (feat.unflatten(1, (Z, -1)) * w[:, :, None]).sum(-1).flatten(1, 2)   # (B, 16, N)
        out = self.back(ray.transpose(1, 2))                                 # (B, N, C)
        # (B, N, C) -> (B, N, Z, C / Z): group z scaled by the cell's own P_z(q)
        return (out.view(B, N, Z, C // Z) * P.transpose(1, 2)[..., None]).view(B, N, C)


# --------------------------------------------------------------------------- encoder layer and encoder

class FFN(nn.Module):
    def __init__(self, dim, hidden, dropout=0.1):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(hidden, dim), nn.Dropout(dropout))

    def forward(self, x):
        return self.net(x)


class EncoderLayer(nn.Module):
    """One backbone layer, each with its own parameters.

    multimodal rendering (CRISP):  Q_tsa (Eq. 5-10) -> Q_rend = MIG(Q_pre, dQ_cam, dQ_rad)
                                   (Eq. 11-14) -> Q^(l) = LN(Q_rend + FFN(Q_rend))   (Eq. 15)
    latent rendering (ViDAR):      Q_tsa -> LN(Q_pre + Dropout(dQ_cam)) [-> latent rendering]
                                   -> LN(. + FFN(.))   (BEVFormer's layer; its SCA dropout 0.1)
    """

    def __init__(self, dim, heads, pc_range, bev_hw, n_levels, n_heights, tsa_points=4, sca_points=8,
                 rca_points=4, ffn_dim=None, dropout=0.1, use_radar=True, radar_prime=True,
                 temporal_gate=True, rendering="multimodal", fusion="innovation", mig_groups=8,
                 latent_render=False, latent_bins=16):
        super().__init__()
        if rendering not in ("multimodal", "latent"):
            raise ValueError(f"rendering: expected 'multimodal' or 'latent', got {rendering!r}")
        self.rendering, self.use_radar = rendering, use_radar
        self.tsa = TemporalSelfAttention(dim, heads, tsa_points, dropout, radar_prime and use_radar,
                                         temporal_gate)
        # Eq. (11)-(12) carry no dropout; BEVFormer's SCA output does
        self.sca = SpatialCrossAttention(dim, heads, n_levels, sca_points, n_heights,
                                         dropout if rendering == "latent" else 0.0)
        if rendering == "multimodal":
            mods = ("cam", "rad") if use_radar else ("cam",)
            if use_radar:
                self.rca = RadarCrossAttention(dim, heads, rca_points)
            self.mig = ModalityInnovationGate(dim, mig_groups, fusion, mods)
        else:
            # ablation row 2 (radar-enhanced TSA, latent rendering): radar enters through TSA only
            self.cross_norm = nn.LayerNorm(dim)
            self.latent = LatentRendering(dim, bev_hw, latent_bins) if latent_render else None
        self.ffn = FFN(dim, ffn_dim or 2 * dim, dropout)
        self.norm = nn.LayerNorm(dim)
        self.bev_hw = tuple(bev_hw)

    def forward(self, query, bev_pos, hist, radar_bev, cam_value, uv, valid, ref_2d, radar_map=None,
                cur_value=None):
        """query (B, N, C) = Q^(l-1); radar_bev (B, N, C): F_rad on the BEV grid (Eq. 5); radar_map
        (B, C, H_r, W_r): F_rad on its own pillar grid (RCA, Eq. 12), None: radar_bev as a map;
        cur_value (B, N, C): standard TSA's current entry (BEVFormer's Q^(0)). Returns Q^(l) (B, N, C)."""
        q_pre = self.tsa(query, bev_pos, hist, radar_bev, self.bev_hw, ref_2d, cur_value)   # Eq. (5)-(10)
        dq_cam = self.sca(q_pre, cam_value, uv, valid)                       # Eq. (1), (11)
        if self.rendering == "multimodal":
            innov = {"cam": dq_cam}
            if self.use_radar:
                if radar_map is None:                                        # F_rad given on the BEV grid only
                    radar_map = radar_bev.transpose(1, 2).unflatten(2, self.bev_hw)   # (B, N, C) -> (B, C, H, W)
                innov["rad"] = self.rca(q_pre, radar_map, ref_2d)            # Eq. (12)
            q = self.mig(q_pre, innov)                                       # Eq. (13)-(14)
        else:
            q = self.cross_norm(q_pre + dq_cam)                              # BEVFormer residual + LN
            if self.latent is not None:
                q = self.latent(q)
        return self.norm(q + self.ffn(q))                                    # Eq. (15)


class BEVEncoder(nn.Module):
    """L encoder layers over one frame: Q^(0) -> Q^(L) = B_t^fused.

    The initial query Q^(0) is a learned BEV embedding plus BEVFormer's ego-state MLP; P_bev is a
    learned row/column embedding. History enters as `hist` = ego_align(B_{t-1}^fused).
    Standard TSA (no radar priming) with history attends over [B_{t-1}^ego, Q^(0)] in every layer
    (BEVFormer stacks the queue once, before the loop); with latent rendering at layer
    `render_layer`, that layer's output replaces Q^(0) for the layers after it (ViDAR's encoder).
    """

    def __init__(self, dim, heads, layers, pc_range, bev_hw, n_levels, n_heights, ego_dim=5,
                 rendering="multimodal", render_layer=2, **layer_kw):
        super().__init__()
        H, W = bev_hw
        if rendering == "latent" and not 0 <= render_layer < layers:
            raise ValueError(f"render_layer: expected an encoder layer index in [0, {layers}), got {render_layer}")
        self.pc_range, self.bev_hw, self.n_heights = list(pc_range), (H, W), n_heights
        self.bev_embedding = nn.Embedding(H * W, dim)
        self.row_embed = nn.Embedding(H, dim // 2)
        self.col_embed = nn.Embedding(W, dim - dim // 2)
        self.ego_mlp = nn.Sequential(nn.Linear(ego_dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim),
                                     nn.ReLU(inplace=True), nn.LayerNorm(dim))
        self.render_layer = render_layer if rendering == "latent" else -1   # ViDAR: one layer
        self.layers = nn.ModuleList([
            EncoderLayer(dim, heads, pc_range, bev_hw, n_levels, n_heights, rendering=rendering,
                         latent_render=(i == self.render_layer), **layer_kw) for i in range(layers)])
        self.register_buffer("ref_2d", bev_ref_points(H, W), persistent=False)
        self.register_buffer("ref_3d", pillar_points(pc_range, H, W, n_heights), persistent=False)
        self.grad_checkpoint = False                                          # CRISPConfig.grad_checkpoint

    def bev_pos(self):
        """P_bev (1, N, C): concat(row_embed[h], col_embed[w]) at index h * W + w."""
        H, W = self.bev_hw
        pos = torch.cat([self.row_embed.weight[:, None].expand(H, W, -1),
                         self.col_embed.weight[None].expand(H, W, -1)], -1)  # (H, W, C)
        return pos.view(1, H * W, -1)

    def forward(self, img_feats, lidar2img, img_hw, ego_state, hist=None, radar_map=None):
        """img_feats: list of (B, N_cam, C, H_l, W_l); lidar2img (B, N_cam, 4, 4); ego_state (B, 5);
        hist (B, C, H, W) already ego-aligned or None; radar_map (B, C, H_r, W_r) = F_rad or None, on its
        pillar grid over the same pc_range (RCA reads it there, Eq. 5 on the BEV grid).
        Returns B_t^fused (B, C, H, W)."""
        B = lidar2img.shape[0]
        H, W = self.bev_hw
        check_shape("lidar2img", lidar2img, (B, img_feats[0].shape[1], 4, 4))
        query = self.bev_embedding.weight[None] + self.ego_mlp(ego_state)[:, None]   # (B, N, C)
        bev_pos = self.bev_pos()
        # (B, C, H, W) -> (B, N, C)
        hist = None if hist is None else hist.flatten(2).transpose(1, 2)
        # F_rad read at the BEV cells, the per-query radar feature of Eq. (5): (B, N, C)
        radar_bev = None if radar_map is None else radar_on_bev_grid(radar_map, self.bev_hw).flatten(2).transpose(1, 2)
        uv, valid = project_to_cameras(self.ref_3d, lidar2img, img_hw)       # shared by all layers
        cam_value = flatten_levels([f.flatten(0, 1) for f in img_feats])    # once per frame, not per layer
        # standard TSA: the current entry's value is Q^(0) in every layer (BEVFormer, ViDAR)
        cur_value = query if hist is not None and not self.layers[0].tsa.radar_prime else None
        for i, layer in enumerate(self.layers):
            args = (query, bev_pos, hist, radar_bev, cam_value, uv, valid, self.ref_2d, radar_map, cur_value)
            if self.grad_checkpoint and torch.is_grad_enabled():             # with_cp: recompute in backward
                query = torch.utils.checkpoint.checkpoint(layer, *args, use_reentrant=False)
            else:
                query = layer(*args)
            if cur_value is not None and i == self.render_layer:
                cur_value = query                                            # ViDAR: the rendered layer's output
        return query.transpose(1, 2).reshape(B, -1, H, W)                    # B_t^fused


# --------------------------------------------------------------------------- BEVFormer checkpoints

# BEVFormer's encoder names -> ours (BEVFormerLayer: self_attn, norm, cross_attn, norm, ffn, norm)
_BEVFORMER_KEYS = [
    (r"encoder\.layers\.(\d+)\.attentions\.0\.", r"layers.\1.tsa."),                   # TSA
    (r"encoder\.layers\.(\d+)\.norms\.0\.", r"layers.\1.tsa.norm."),                   # our TSA owns its LN
    (r"encoder\.layers\.(\d+)\.attentions\.1\.deformable_attention\.", r"layers.\1.sca.attn."),
    (r"encoder\.layers\.(\d+)\.attentions\.1\.output_proj\.", r"layers.\1.sca.output_proj."),
    (r"encoder\.layers\.(\d+)\.norms\.1\.", r"layers.\1.cross_norm."),                 # latent layers only
    (r"encoder\.layers\.(\d+)\.ffns\.0\.layers\.0\.0\.", r"layers.\1.ffn.net.0."),
    (r"encoder\.layers\.(\d+)\.ffns\.0\.layers\.1\.", r"layers.\1.ffn.net.3."),
    (r"encoder\.layers\.(\d+)\.norms\.2\.", r"layers.\1.norm."),
    (r"bev_embedding\.", "bev_embedding."),                  # Q^(0) = this + can_bus_mlp there, + ego_mlp here
]


def load_bevformer_state_dict(encoder, state_dict):
    """Load the encoder of a BEVFormer checkpoint into our `BEVEncoder`.

    Keys are BEVFormer's (`pts_bbox_head.transformer.encoder.layers.{i}...`, the BEV embedding at
    `pts_bbox_head.bev_embedding`), with or without the `module.` and `pts_bbox_head.[transformer.]`
    prefixes. TSA and SCA share BEVFormer's row layouts, so tensors are copied as they are; shapes are
    checked (ValueError naming the key and both shapes). Not mapped, as ours differ: the positional
    encoding (BEVFormer: concat(col_embed[w], row_embed[h]); ours concat(row_embed[h], col_embed[w]),
    so no copy reproduces it), can_bus_mlp (18 CAN-bus inputs; our ego MLP takes 5), cams_embeds /
    level_embeds (our SCA value has none). Our parameters BEVFormer lacks (radar priming, temporal
    gate, RCA, MIG, latent rendering) keep their values.

    Returns {"loaded": our keys set from the file, "missing": our keys the file did not set,
    "unused": file keys that went nowhere}.
    """
    ours = encoder.state_dict()
    loaded, unused = {}, []
    for key, t in state_dict.items():
        short = re.sub(r"^(module\.)?(pts_bbox_head\.)?(transformer\.)?", "", key)
        name = next((re.sub(p, r, short, count=1) for p, r in _BEVFORMER_KEYS if re.match(p, short)), None)
        if name not in ours:
            unused.append(key)
            continue
        if tuple(t.shape) != tuple(ours[name].shape):
            raise ValueError(f"{key} -> {name}: checkpoint shape {tuple(t.shape)}, ours {tuple(ours[name].shape)}")
        loaded[name] = t
    encoder.load_state_dict(loaded, strict=False)
    return {"loaded": sorted(loaded), "missing": sorted(set(ours) - set(loaded)), "unused": unused}
