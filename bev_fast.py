"""The CPU-tuned path of bev.py's deformable attention: the same modules, parameters and values (to float
rounding), computed faster. Depends on torch and bev.py.

    model = bev_fast.use_fast(model)     # every DeformAttn, TemporalSelfAttention, SpatialCrossAttention in it

`use_fast` swaps each such module's class, in place, for its subclass below, which overrides `forward` alone
(as torch.nn.utils.parametrize swaps a module's class): parameters, buffers and state-dict keys stay as they
are, so checkpoints load either way. crisp.CRISP does this by default (`CRISP(cfg, fast=False)` keeps the
plain path); bev.py alone is the reading of the equations, and tests/test_bev_fast.py pins the two together.

What is tuned, each against the plain path (docs/performance.md has the measurements):
- `ms_deform_attn`: levels accumulated one by one instead of stacking (B*heads, d, Nq, L*P) samples of every
  level (half the peak memory), and the value copied once to a channels-last layout, so that grid_sample
  reads a pixel's d channels from one cache line (about 2x faster on CPU).
- `softmax_last`: torch's CPU softmax takes a slow scalar path for rows shorter than a vector register.
- `offset_locations`: ref + offsets / scale broadcast over contiguous trailing blocks, not one 7-D broadcast.
- `reordered_linear`: the linears' rows, stored in BEVFormer's layout, computed in the order the sampling
  wants them (SCA: anchors outer; TSA: queue outer, the two entries run as one batch of 2B).
- SCA attends only the queries that hit each camera (BEVFormer's rebatching), not every query.
"""
import torch
import torch.nn.functional as F

from bev import DeformAttn, SpatialCrossAttention, TemporalSelfAttention, level_sizes


def softmax_last(x):
    """softmax over the last dim, for the short rows of attention weights (4-16 points). Same value as
    x.softmax(-1) (to float rounding); on CPU torch's softmax takes a slow scalar path for rows shorter
    than a vector register, about 2x the time of these three vectorised ops, forward and backward."""
    e = (x - x.detach().amax(-1, keepdim=True)).exp()
    return e / e.sum(-1, keepdim=True)


def offset_locations(ref, offsets, scale):
    """Sampling locations ref + offsets / scale of deformable attention, with the broadcasting done over
    contiguous trailing blocks (one 7-D broadcast with a last dim of 2 runs ~8x slower on CPU).

    ref (B, Nq, A, 2); offsets (B, Nq, G, L, A, P_a, 2) for G groups (heads, queue entries) broadcasting
    ref; scale (L, 2) as (x, y), e.g. each level's (W_l, H_l). Returns (B, Nq, G, L, A, P_a, 2)."""
    B, Nq, G, L, A, Pa, _ = offsets.shape
    scale = scale[:, None, None, :].expand(L, A, Pa, 2).reshape(-1)          # (L*A*Pa*2,)
    # (B, Nq, A, 2) -> (B*Nq, 1, L*A*Pa*2), broadcast over G
    ref = ref[:, :, None, :, None, :].expand(B, Nq, L, A, Pa, 2).reshape(B * Nq, 1, -1)
    return (offsets.reshape(B * Nq, G, -1) / scale + ref).view(offsets.shape)


def reordered_linear(x, lin, rows, perm):
    """lin(x) with its output rows, viewed as `rows`, permuted by `perm`, the product itself taken over
    the permuted rows: a linear stored in one row layout (a checkpoint's) and computed in another,
    bit for bit as if stored in the computed one (the gradient w.r.t. x sums the rows in that order)."""
    k = len(rows)
    w = lin.weight.view(*rows, -1).permute(*perm, k).reshape(lin.weight.shape)
    return F.linear(x, w, lin.bias.view(rows).permute(perm).flatten())


def ms_deform_attn(value, spatial_shapes, sampling_locations, attention_weights):
    """bev.ms_deform_attn (same signature and value), levels accumulated one by one on a channels-last value.

    Queries stay the outer sampling dimension, as in mmcv: a points-outer layout sums faster over small
    maps, but scatters the backward's value gradient with poor locality over large ones (24% slower than
    mmcv's algorithm at the paper's RCA, forward + backward).
    """
    B, S, heads, d = value.shape
    _, Nq, _, L, P, _ = sampling_locations.shape
    sizes = level_sizes(value, spatial_shapes, L)
    grids = 2 * sampling_locations - 1                                      # (B, Nq, heads, L, P, 2)
    # (B, Nq, heads, L, P) -> (B * heads, 1, Nq, L, P): one weight row per sampled point
    weights = attention_weights.transpose(1, 2).reshape(B * heads, 1, Nq, L, P)
    # (B, S, heads, d) -> (B*heads, S, d): one copy, so that each level below is a channels-last view
    # and grid_sample reads a pixel's d channels from one cache line (about 2x faster on CPU)
    value = value.transpose(1, 2).reshape(B * heads, S, d)
    out = value.new_zeros(B * heads, d, Nq)
    for lvl, (value_l, (H_l, W_l)) in enumerate(zip(value.split(sizes, dim=1), spatial_shapes.tolist())):
        # (B*heads, H_l*W_l, d) -> (B*heads, d, H_l, W_l), a view with channels-last strides
        value_l = value_l.unflatten(1, (H_l, W_l)).permute(0, 3, 1, 2)
        # (B, Nq, heads, P, 2) -> (B*heads, Nq, P, 2)
        grid_l = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)
        sampled = F.grid_sample(value_l, grid_l, mode="bilinear", padding_mode="zeros",
                                align_corners=False)                        # (B*heads, d, Nq, P)
        out = out + (sampled * weights[:, :, :, lvl]).sum(-1)
    return out.view(B, heads * d, Nq).transpose(1, 2).contiguous()          # (B, Nq, heads*d)


class FastDeformAttn(DeformAttn):
    """bev.DeformAttn's forward, the linears' rows computed anchors outer (stored anchors inner)."""

    def forward(self, query, value, spatial_shapes, ref):
        B, Nq, _ = query.shape
        h, L, P, A = self.heads, self.levels, self.points, self.n_anchors
        v = self.value_proj(value).view(B, value.shape[1], h, -1)            # (B, S, heads, d)
        # stored anchors inner (BEVFormer's), computed anchors outer: each anchor's points are one
        # contiguous block for offset_locations. (B, Nq, heads, L, A, P // A, 2)
        off = reordered_linear(query, self.sampling_offsets, (h, L, P // A, A, 2), (0, 1, 3, 2, 4))
        off = off.view(B, Nq, h, L, A, P // A, 2)
        attn = reordered_linear(query, self.attention_weights, (h, L, P // A, A), (0, 1, 3, 2))
        attn = softmax_last(attn.view(B, Nq, h, L * P)).view(B, Nq, h, L, P)
        norm = spatial_shapes.flip(-1).to(query.dtype)                      # (L, 2) as (W_l, H_l)
        # loc = ref + off / (W_l, H_l), ref broadcast over heads, levels and the points of each anchor
        loc = offset_locations(ref, off, norm).view(B, Nq, h, L, P, 2)
        return ms_deform_attn(v, spatial_shapes, loc, attn)


class FastTemporalSelfAttention(TemporalSelfAttention):
    """bev.TemporalSelfAttention's forward, the two queue entries run as one batch of 2B."""

    def forward(self, query, bev_pos, hist, radar_bev, bev_hw, ref_2d, cur_value=None):
        self.check_inputs(hist, radar_bev, cur_value)
        B, N, C = query.shape
        h, P = self.heads, self.points
        if self.radar_prime:
            r = self.radar_proj(radar_bev)                                   # Eq. (5)
            g_q = torch.sigmoid(self.radar_gate(query))                      # Eq. (5)
            query = query + g_q * r                                          # Eq. (6): Q^
        q_pos = query + bev_pos                                              # Eq. (7): Q_p
        hist = query if hist is None else hist
        z = torch.cat([hist, q_pos], -1)                                     # (B, N, 2C)
        # stored heads outer (BEVFormer's), computed queue outer, the order the queue is batched in
        # below: (B, N, heads*2*P*2) -> (B, N, queue=2, heads, 1 level, P, 2)
        off = reordered_linear(z, self.sampling_offsets, (h, 2, P * 2), (1, 0, 2)).view(B, N, 2, h, 1, P, 2)
        attn = reordered_linear(z, self.attention_weights, (h, 2, P), (1, 0, 2)).view(B, N, 2, h, 1, P)
        attn = softmax_last(attn)                                            # softmax per entry
        H, W = bev_hw
        # loc = ref + off / (W, H): (B, N, queue, heads, 1, P, 2), ref broadcast over queue, heads, points
        loc = offset_locations(ref_2d.view(1, N, 1, 2).expand(B, -1, -1, -1), off.view(B, N, 2 * h, 1, 1, P, 2),
                               off.new_tensor([[W, H]])).view(B, N, 2, h, 1, P, 2)
        shapes = torch.tensor([[H, W]], device=query.device)
        # the two queue entries run as one batch of 2B: (2, B, N, C) -> (2B, N, heads, d)
        cur = query if cur_value is None else cur_value
        v = self.value_proj(torch.stack([hist, cur])).view(2 * B, N, h, C // h)
        loc = loc.permute(2, 0, 1, 3, 4, 5, 6).reshape(2 * B, N, h, 1, P, 2)
        attn = attn.permute(2, 0, 1, 3, 4, 5).reshape(2 * B, N, h, 1, P)
        o_hist, o_cur = ms_deform_attn(v, shapes, loc, attn).view(2, B, N, C)
        if self.temporal_gate:
            g_temp = torch.sigmoid(self.temporal_gate_mlp(q_pos))             # Eq. (8)
        else:
            g_temp = 0.5                                                     # Eq. (2) fixed average
        o_temp = g_temp * o_cur + (1 - g_temp) * o_hist                      # Eq. (9)
        return self.norm(query + self.dropout(self.output_proj(o_temp)))     # Eq. (10)


class FastSpatialCrossAttention(SpatialCrossAttention):
    """bev.SpatialCrossAttention's forward with BEVFormer's rebatching: for every (sample, camera) only the
    queries that hit that camera are gathered (padded to the largest hit count), attended, and scattered
    back."""

    def forward(self, query, cam_value, uv, valid):
        B, N, C = query.shape
        n_cam = valid.shape[1]
        hit = valid.any(-1)                                                  # (B, N_cam, N): V_hit
        max_len = max(int(hit.sum(-1).max()), 1)
        # indices of hit queries first (stable sort keeps query order), padded to max_len
        idx = torch.argsort((~hit).to(torch.int8), dim=-1, stable=True)[..., :max_len]  # (B, N_cam, M)
        keep = torch.gather(hit, 2, idx)                                     # (B, N_cam, M) not padding
        q = torch.gather(query[:, None].expand(-1, n_cam, -1, -1), 2,
                         idx[..., None].expand(-1, -1, -1, C))              # (B, N_cam, M, C)
        ref = torch.gather(uv, 2, idx[..., None, None].expand(-1, -1, -1, *uv.shape[-2:]))
        value, shapes = cam_value                                            # (B*N_cam, S, C), (L, 2)
        out = self.attn(q.flatten(0, 1), value, shapes, ref.flatten(0, 1))   # (B*N_cam, M, C)
        out = out.view(B, n_cam, max_len, C) * keep[..., None]
        # scatter back: (B, N_cam*M) indices into N query slots, summed over cameras
        acc = query.new_zeros(B, N, C).scatter_add_(
            1, idx.flatten(1)[..., None].expand(-1, -1, C), out.flatten(1, 2))
        count = hit.sum(1).clamp(min=1).to(query.dtype)                     # (B, N): |V_hit|
        return self.dropout(self.output_proj(acc / count[..., None]))        # dQ_cam


FAST = {DeformAttn: FastDeformAttn, TemporalSelfAttention: FastTemporalSelfAttention,
        SpatialCrossAttention: FastSpatialCrossAttention}


def use_fast(model):
    """Switch every plain DeformAttn, TemporalSelfAttention and SpatialCrossAttention in `model` (itself
    included) to the fast forward, in place; returns `model`. Nothing else changes: parameters, buffers,
    state-dict keys, isinstance checks against the bev.py classes."""
    for m in model.modules():
        if type(m) in FAST:
            m.__class__ = FAST[type(m)]
    return model
