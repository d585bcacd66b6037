"""CRISP's future prediction decoder (ViDAR's, Eq. (16)-(17)) and occupancy-volume ray utilities.

The ray utilities turn an occupancy volume into a forecast point set (ViDAR's protocol) and back;
the decoder rolls the backbone's B_t^fused forward in time, one future frame per step.
"""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.utils.checkpoint

from bev import DeformAttn, bev_cell_centres, bev_ref_points


# ---- occupancy volume <-> rays ----
# An occupancy volume holds the logits O of Eq. (17) for one sample, stored as (Z, H, W):
# bin k along z, row h along y, column w along x, over
# pc_range = [x_min, y_min, z_min, x_max, y_max, z_max] (metres, ego frame).
# Rays are origin + t * unit direction, t in metres.

_CHUNK_SAMPLES = 1 << 22  # ray samples evaluated at once (~50 MB of float32 xyz)


def _occ_shape(occ_shape):
    if len(occ_shape) != 3:
        raise ValueError(f"occ_shape must be (Z, H, W), got {tuple(occ_shape)}")
    return tuple(int(s) for s in occ_shape)


def _range(pc_range):
    r = [float(v) for v in torch.as_tensor(pc_range).flatten().tolist()]
    if len(r) != 6 or not all(r[i + 3] > r[i] for i in range(3)):
        raise ValueError(f"pc_range must be [x_min, y_min, z_min, x_max, y_max, z_max] with max > min, got {r}")
    return r


def _check_volume(logits):
    if logits.dim() != 3:
        raise ValueError(f"logits must be (Z, H, W), got {tuple(logits.shape)}")


def _check_xyz(points, name="points"):
    if points.dim() < 1 or points.shape[-1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {tuple(points.shape)}")


def voxel_size(pc_range, occ_shape):
    """Voxel edges (dx, dy, dz) in metres of a (Z, H, W) volume over pc_range."""
    x0, y0, z0, x1, y1, z1 = _range(pc_range)
    Z, H, W = _occ_shape(occ_shape)
    return (x1 - x0) / W, (y1 - y0) / H, (z1 - z0) / Z


def voxel_index(points, pc_range, occ_shape):
    """Flat voxel index k * H * W + h * W + w of points (..., 3) -> (index (...,) int64, inside (...,) bool).

    Inside is the closed box [x_min, x_max] x [y_min, y_max] x [z_min, z_max]; points on a max face
    go to the last voxel. The index of an outside point is clamped and meaningless.
    """
    _check_xyz(points)
    Z, H, W = _occ_shape(occ_shape)
    r = _range(pc_range)
    lo = points.new_tensor(r[:3])
    hi = points.new_tensor(r[3:])
    inside = ((points >= lo) & (points <= hi)).all(-1)
    n = points.new_tensor([W, H, Z])
    ijk = ((points - lo) / (hi - lo) * n).floor().long()             # (..., 3) as (w, h, k)
    ijk = torch.minimum(ijk.clamp_min(0), n.long() - 1)
    return (ijk[..., 2] * H + ijk[..., 1]) * W + ijk[..., 0], inside


def sample_volume(logits, points, pc_range):
    """Trilinear logit at points (..., 3) (ego frame, metres) of a (Z, H, W) volume -> (...,).

    F.grid_sample, align_corners=False, zero padding; points outside the volume (any normalised
    |g| > 1) get -inf. masked_fill keeps values and gradients finite (no inf * 0).
    """
    _check_volume(logits)
    _check_xyz(points)
    r = _range(pc_range)
    lo = logits.new_tensor(r[:3])
    hi = logits.new_tensor(r[3:])
    g = 2 * (points.to(logits.dtype) - lo) / (hi - lo) - 1           # (..., 3) ordered (x, y, z)
    vals = F.grid_sample(logits[None, None], g.reshape(1, 1, 1, -1, 3), mode="bilinear",
                         padding_mode="zeros", align_corners=False)  # (1, 1, 1, 1, N)
    outside = (g.abs() > 1).any(-1)
    return vals.reshape(points.shape[:-1]).masked_fill(outside, float("-inf"))


def ray_depths(pc_range, occ_shape, step=None, n_samples=None, device=None, dtype=torch.float32):
    """Fixed sample depths t_k = (k + 0.5) * step, k = 0..K-1 -> (K,) metres.

    Defaults: step = the smallest voxel edge; K = ceil(distance from the ego origin to the farthest
    corner of the volume / step): sensors sit near the ego origin, so every ray is sampled until it
    has left the volume, and no samples are wasted beyond it.
    """
    if step is None:
        step = min(voxel_size(pc_range, occ_shape))
    if step <= 0:
        raise ValueError(f"step must be > 0, got {step}")
    if n_samples is None:
        x0, y0, z0, x1, y1, z1 = _range(pc_range)
        far = math.sqrt(max(x0 * x0, x1 * x1) + max(y0 * y0, y1 * y1) + max(z0 * z0, z1 * z1))
        n_samples = math.ceil(far / step)
    return ((torch.arange(n_samples, dtype=torch.float64) + 0.5) * step).to(device=device, dtype=dtype)


@torch.no_grad()
def occupancy_to_points(logits, origins, directions, pc_range, step=None, n_samples=None):
    """ViDAR's occupancy -> point set conversion (not differentiable: argmax).

    logits (Z, H, W); origins (3,) or (N, 3) and directions (N, 3) in the ego frame (directions
    are normalised here). Each ray is sampled at the fixed depths of ray_depths; depth = t at the
    argmax of the sampled logits; point = origin + unit direction * depth.
    Returns points (N, 3) and depths (N,). A ray that never enters the volume gets t_0.
    """
    _check_volume(logits)
    if directions.dim() != 2 or directions.shape[1] != 3:
        raise ValueError(f"directions must be (N, 3), got {tuple(directions.shape)}")
    N = directions.shape[0]
    if origins.shape not in ((3,), (N, 3)):
        raise ValueError(f"origins must be (3,) or (N, 3) = ({N}, 3), got {tuple(origins.shape)}")
    t = ray_depths(pc_range, logits.shape, step, n_samples, logits.device, logits.dtype)  # (K,)
    o = origins.to(logits.dtype).expand(N, 3)
    u = F.normalize(directions.to(logits.dtype), dim=-1)
    depths = logits.new_empty(N)
    chunk = max(1, _CHUNK_SAMPLES // t.numel())
    for s in range(0, N, chunk):
        pts = o[s:s + chunk, None] + u[s:s + chunk, None] * t[:, None]  # (n, K, 3)
        depths[s:s + chunk] = t[sample_volume(logits, pts, pc_range).argmax(-1)]
    return o + u * depths[:, None], depths


def points_to_occupancy(points, pc_range, occ_shape, occupied_logit=10.0, free_logit=-10.0):
    """Voxelise points (N, 3) into an occupancy-logit volume (Z, H, W).

    Voxels holding at least one point get occupied_logit, all others free_logit; points outside
    pc_range are dropped. Used by the static-world baseline.
    """
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    Z, H, W = _occ_shape(occ_shape)
    dtype = points.dtype if points.is_floating_point() else torch.float32
    idx, inside = voxel_index(points.to(dtype), pc_range, occ_shape)
    vol = torch.full((Z * H * W,), free_logit, dtype=dtype, device=points.device)
    vol[idx[inside]] = occupied_logit
    return vol.view(Z, H, W)


# ---- future prediction decoder (Eq. 16-17) ----

def ego_motion_vector(cur_to_prev):
    """e_ego input of Eq. (16): [dx, dy, dz, dyaw] of frame b's origin and heading in frame a,
    (B, 4), from cur_to_prev (B, 4, 4) mapping frame b into frame a (the decoder passes dT_{t -> t+tau},
    b = t + tau, a = t)."""
    t = cur_to_prev[:, :3, 3]
    dyaw = torch.atan2(cur_to_prev[:, 1, 0], cur_to_prev[:, 0, 0])
    return torch.cat([t, dyaw[:, None]], -1)


class FutureDecoderLayer(nn.Module):
    """Deformable self-attention over the future queries -> LN -> deformable cross-attention over
    the previous BEV state -> LN -> FFN -> LN (ViDAR's layer; post-norm like BEVFormer). As in
    ViDAR, the BEV positional encoding `query_pos` is added to the query that predicts the offsets
    and weights of both attentions; values and residuals are taken without it."""

    def __init__(self, dim, heads, points=4, ffn_dim=None, dropout=0.1):
        super().__init__()
        self.self_attn, self.self_proj = DeformAttn(dim, heads, 1, points), nn.Linear(dim, dim)
        self.cross_attn, self.cross_proj = DeformAttn(dim, heads, 1, points), nn.Linear(dim, dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim or 2 * dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(ffn_dim or 2 * dim, dim))
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(3)])
        self.dropout = nn.Dropout(dropout)

    def forward(self, query, prev, query_pos, shapes, ref_self, ref_cross):
        """query (B, N, C); prev (B, N, C); query_pos (1|B, N, C); ref_self (B, N, 1, 2),
        ref_cross (B, N, 1, 2) in [0, 1]."""
        q = self.norms[0](query + self.dropout(self.self_proj(
            self.self_attn(query + query_pos, query, shapes, ref_self))))
        q = self.norms[1](q + self.dropout(self.cross_proj(self.cross_attn(q + query_pos, prev, shapes, ref_cross))))
        return self.norms[2](q + self.dropout(self.ffn(q)))


class FutureDecoder(nn.Module):
    """ViDAR-style autoregressive future decoder, Eq. (16)-(17).

    Eq. (16)  B^_{t+tau} = Psi_pred(B_{t+tau-1}, e_ego(dT_{t -> t+tau})),  tau = 1..T_fut
    Eq. (17)  O^_{t+tau} in R^{H x W x Z}  (stored as logits (B, Z, H, W))

    Step 1 reads the backbone's B_t^fused, each later step the previous step's prediction (plus a
    learned "previous frame" embedding). Queries are a learned BEV embedding plus an MLP of the
    ego motion e_ego = [dx, dy, dz, dyaw] of dT_{t -> t+tau}, the cumulative motion from the current
    frame t to the future frame, as Eq. (16) writes (ViDAR feeds the one-step motion instead; see
    README). The BEV handed from step to step is the previous frame's, so the cross-attention
    reference points are the future frame's cell centres mapped into frame t+tau-1 by the one-step
    motion dT_{t+tau-1 -> t+tau} (ViDAR): the decoder reasons in each future ego frame. A learned
    row/column positional encoding is the query_pos of both attentions (ViDAR). One occupancy head
    Linear(C, Z) serves every frame, tau = 0 (the auxiliary current frame, on B_t^fused) included,
    as ViDAR's.
    """

    def __init__(self, dim, heads, pc_range, bev_hw, n_bins=16, layers=3, points=4, ffn_dim=None,
                 dropout=0.1):
        super().__init__()
        H, W = bev_hw
        self.pc_range, self.bev_hw, self.n_bins = list(pc_range), (H, W), n_bins
        self.query_embed = nn.Embedding(H * W, dim)
        self.row_embed = nn.Embedding(H, dim // 2)                          # query_pos (ViDAR's
        self.col_embed = nn.Embedding(W, dim - dim // 2)                    # learned encoding)
        self.prev_embed = nn.Parameter(torch.zeros(dim))
        self.ego_mlp = nn.Sequential(nn.Linear(4, 128), nn.ReLU(inplace=True), nn.Linear(128, dim),
                                     nn.ReLU(inplace=True), nn.LayerNorm(dim))
        self.layers = nn.ModuleList([FutureDecoderLayer(dim, heads, points, ffn_dim, dropout)
                                     for _ in range(layers)])
        self.occ_head = nn.Linear(dim, n_bins)                              # every frame, tau = 0..T
        self.register_buffer("ref_2d", bev_ref_points(H, W), persistent=False)
        self.grad_checkpoint = False      # recompute each layer in backward (the paper preset's 40k queries
                                          # x 3 layers x 3 steps of attention samples are GBs of activations)
        # float64 (cast at use): the reference points of a float64 model are exact, not float32-rounded
        self.register_buffer("centres", bev_cell_centres(pc_range, H, W, dtype=torch.float64).view(H * W, 2),
                             persistent=False)

    def query_pos(self):
        """query_pos (1, N, C): concat(row_embed[h], col_embed[w]) at index h * W + w."""
        H, W = self.bev_hw
        pos = torch.cat([self.row_embed.weight[:, None].expand(H, W, -1),
                         self.col_embed.weight[None].expand(H, W, -1)], -1)  # (H, W, C)
        return pos.view(1, H * W, -1)

    def cross_ref_points(self, cur_to_prev):
        """Cross-attention reference points (B, N, 1, 2) in [0, 1]: the cell centres of frame k
        mapped into frame k-1 by cur_to_prev (B, 4, 4) (frame k -> frame k-1), normalised."""
        x_min, y_min, _, x_max, y_max, _ = self.pc_range
        T = cur_to_prev.to(torch.float64)
        xy_prev = torch.einsum("bij,nj->bni", T[:, :2, :2], self.centres.to(T)) + T[:, None, :2, 3]
        lo, span = T.new_tensor([x_min, y_min]), T.new_tensor([x_max - x_min, y_max - y_min])
        return ((xy_prev - lo) / span)[:, :, None].to(cur_to_prev.dtype)     # (B, N, 1, 2)

    def _to_logits(self, x):
        B, N, _ = x.shape
        H, W = self.bev_hw
        return self.occ_head(x).transpose(1, 2).reshape(B, self.n_bins, H, W)   # (B, Z, H, W)

    def forward(self, bev, fut_cur_to_prev, n_future):
        """bev (B, C, H, W) = B_t^fused; fut_cur_to_prev (B, >= n_future, 4, 4), entry k maps frame
        t+k+1 into frame t+k. Returns a list of n_future + 1 occupancy logits (B, Z, H, W), tau = 0..n_future."""
        B, C, H, W = bev.shape
        if (H, W) != self.bev_hw:
            raise ValueError(f"bev: expected (B, C, {self.bev_hw[0]}, {self.bev_hw[1]}), got {tuple(bev.shape)}")
        if fut_cur_to_prev.dim() != 4 or fut_cur_to_prev.shape[0] != B or fut_cur_to_prev.shape[1] < n_future \
                or fut_cur_to_prev.shape[2:] != (4, 4):
            raise ValueError(f"fut_cur_to_prev: expected shape ({B}, >= {n_future}, 4, 4), "
                             f"got {tuple(fut_cur_to_prev.shape)}")
        state = bev.flatten(2).transpose(1, 2)                               # (B, N, C)
        logits = [self._to_logits(state)]                                    # tau = 0, same head
        shapes = torch.tensor([[H, W]], device=bev.device)
        ref_self = self.ref_2d[None, :, None].to(bev.dtype).expand(B, -1, -1, -1)   # (B, N, 1, 2)
        pos = self.query_pos()
        cum = torch.eye(4, dtype=bev.dtype, device=bev.device).expand(B, 4, 4)   # frame t -> t
        for tau in range(n_future):
            step = fut_cur_to_prev[:, tau].to(bev.dtype)                     # frame t+tau+1 -> t+tau
            cum = cum @ step                                                 # frame t+tau+1 -> t
            ref_cross = self.cross_ref_points(step)
            query = self.query_embed.weight[None] + self.ego_mlp(ego_motion_vector(cum))[:, None]
            prev = state + self.prev_embed
            for layer in self.layers:
                if self.grad_checkpoint and torch.is_grad_enabled():         # CRISPConfig.grad_checkpoint
                    query = torch.utils.checkpoint.checkpoint(layer, query, prev, pos, shapes, ref_self,
                                                              ref_cross, use_reentrant=False)
                else:
                    query = layer(query, prev, pos, shapes, ref_self, ref_cross)
            state = query                                                    # Eq. (16): B^_{t+tau}
            logits.append(self._to_logits(state))                           # Eq. (17)
        return logits
