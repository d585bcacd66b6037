"""Naive float64 references shared by several test files: small transcriptions of operators and
equations, written from the papers with explicit loops and corner gathers. A reference reads a module's
parameters and switches, never its forward, and calls nothing of the code under test (no grid_sample,
no bev.ms_deform_attn, no bev.py grid helper). Not a test module: nothing here is collected by pytest.

A reference that one test file alone uses stays in that file: test_equations.py (Eq. 1, 2, 3-4, 11-15,
the backbone), test_baselines.py (ViDAR's latent rendering and future decoder), test_bevformer.py
(BEVFormer's own modules, which reuse the sampler, linear and LayerNorm here), test_backbone.py (DCNv2).
"""
import math

import torch

DT = torch.float64


# --------------------------------------------------------------------------- fixtures

def se2(yaw, x, y, z=0.0):
    """4 x 4 pose of a planar motion, yaw about z then translation. Used by test_equations, test_baselines,
    test_crisp.

        T = [[cos yaw, -sin yaw, 0, x], [sin yaw, cos yaw, 0, y], [0, 0, 1, z], [0, 0, 0, 1]]
    """
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]], dtype=DT)


def camera(yaw, fx, fy, cx, cy, height):
    """lidar2img of a pinhole camera at c = (0, 0, height) looking along yaw, OpenCV axes (x right, y down,
    z forward). Used by test_equations, test_baselines, test_crisp.

        lidar2img = K [R | -R c]

        R = [[sin yaw, -cos yaw, 0], [0, 0, -1], [cos yaw, sin yaw, 0]],  K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    """
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]], dtype=DT)
    E = torch.eye(4, dtype=DT)
    E[:3, :3] = R
    E[:3, 3] = -R @ torch.tensor([0.0, 0.0, height], dtype=DT)
    K = torch.eye(4, dtype=DT)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx, cy
    return K @ E


def randomize(module, seed):
    """Random non-trivial weights, so that no path is zero and no gate sits at 0.5. Used by test_equations,
    test_baselines, test_backbone, test_detect.

    Every parameter random normal: matrices scaled by 1 / sqrt(fan_in), norms' affine scale around 1,
    biases around 0; BatchNorm running mean and variance random."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            r = torch.randn(p.shape, generator=g, dtype=DT)
            if p.dim() >= 2:
                p.copy_(r / math.sqrt(p[0].numel()))
            elif name.endswith("weight"):                                   # LN / BN affine scale
                p.copy_(1 + 0.3 * r)
            else:
                p.copy_(0.5 * r)
        for name, b in module.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(0.3 * torch.randn(b.shape, generator=g, dtype=DT))
            elif name.endswith("running_var"):
                b.copy_(0.5 + torch.rand(b.shape, generator=g, dtype=DT))
    return module


# --------------------------------------------------------------------------- building blocks

def lin(x, m):
    """Linear layer with m's weight W and bias b. Used by test_equations, test_baselines, test_bevformer.

        y = x W^T + b
    """
    return x @ m.weight.T + (0 if m.bias is None else m.bias)


def layer_norm(x, m):
    """LayerNorm over the last dim with m's gamma, beta, eps. Used by test_equations, test_baselines,
    test_bevformer, ego_mlp_ref, tsa_ref.

        LN(x) = (x - mu) / sqrt(sigma^2 + eps) * gamma + beta,  mu, sigma^2 the mean and biased variance
    """
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + m.eps) * m.weight + m.bias


def batch_norm_eval(x, m, dim):
    """BatchNorm in eval mode along the channel axis dim, with m's running statistics and affine. Used by
    test_equations, test_backbone, test_detect.

        BN(x) = (x - running_mean) / sqrt(running_var + eps) * gamma + beta
    """
    shape = [1] * x.dim()
    shape[dim] = -1
    v = lambda t: t.view(shape)
    return (x - v(m.running_mean)) / torch.sqrt(v(m.running_var) + m.eps) * v(m.weight) + v(m.bias)


def softmax(x):
    """Softmax over the last dim. Used by deform_attn_ref, tsa_ref.

        softmax(x)_i = exp(x_i - max x) / sum_j exp(x_j - max x)
    """
    e = torch.exp(x - x.max(-1, keepdim=True)[0])
    return e / e.sum(-1, keepdim=True)


def ego_mlp_ref(mlp, e):
    """Ego-state MLP (BEVFormer's can_bus_mlp: Linear, ReLU, Linear, ReLU, LayerNorm) of the encoder's
    Q^(0) = bev_embedding + MLP(ego state) and of the decoder's e_ego. Used by test_equations, test_baselines.

        MLP(e) = LN(ReLU(W_2 ReLU(W_1 e + b_1) + b_2))
    """
    return layer_norm(torch.relu(lin(torch.relu(lin(e, mlp[0])), mlp[2])), mlp[4])


# --------------------------------------------------------------------------- the BEV grid

def cell_centres(pc, H, W):
    """Metric cell centres (H * W, 2) as (x, y), cell h * W + w, x along the width. Used by test_equations,
    test_baselines.

        x_w = x_min + (w + 0.5) (x_max - x_min) / W,  y_h = y_min + (h + 0.5) (y_max - y_min) / H
    """
    dx, dy = (pc[3] - pc[0]) / W, (pc[4] - pc[1]) / H
    return torch.tensor([[pc[0] + (w + 0.5) * dx, pc[1] + (h + 0.5) * dy] for h in range(H) for w in range(W)],
                        dtype=DT)


def ref_2d(H, W):
    """Normalised reference points (H * W, 2) as (x, y), cell h * W + w. Used by test_equations,
    test_baselines, test_bevformer, tsa_ref.

        ref_{h * W + w} = ((w + 0.5) / W, (h + 0.5) / H)
    """
    return torch.tensor([[(w + 0.5) / W, (h + 0.5) / H] for h in range(H) for w in range(W)], dtype=DT)


def learned_pos_ref(row_embed, col_embed):
    """Learned positional encoding (1, H * W, C) (BEVFormer's LearnedPositionalEncoding): the encoder's
    P_bev, the decoder's query_pos. Used by test_equations, test_baselines.

        P_{h * W + w} = concat(row_embed[h], col_embed[w])
    """
    rows, cols = row_embed.weight, col_embed.weight
    return torch.stack([torch.cat([rows[h], cols[w]]) for h in range(len(rows)) for w in range(len(cols))])[None]


# --------------------------------------------------------------------------- sampling and attention

def bilinear(img, xy):
    """Bilinear sampling, zeros outside (grid_sample's with align_corners=False, zeros padding), by corner
    gathers. Used by test_equations, test_baselines, test_bevformer, test_backbone, ms_deform_attn_ref.

        p = (x W - 0.5, y H - 0.5)                                      pixel i's centre at (i + 0.5) / size
        out = sum over the corners (i, j) of floor(p) + {0, 1}^2 inside the image of
              (1 - |p_x - i|) (1 - |p_y - j|) img[:, j, i]

    img (d, H, W); xy (..., 2) normalised (x, y). Returns (..., d).
    """
    d, H, W = img.shape
    px, py = xy[..., 0] * W - 0.5, xy[..., 1] * H - 0.5
    x0, y0 = torch.floor(px), torch.floor(py)
    out = torch.zeros(*xy.shape[:-1], d, dtype=img.dtype)
    for xi in (x0, x0 + 1):
        for yi in (y0, y0 + 1):
            w = (1 - (px - xi).abs()) * (1 - (py - yi).abs())
            ok = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            v = img[:, yi.long().clamp(0, H - 1), xi.long().clamp(0, W - 1)]   # (d, ...)
            out += v.movedim(0, -1) * (w * ok)[..., None]
    return out


def ms_deform_attn_ref(value, shapes, loc, attn):
    """Multi-scale deformable attention's sampling core MSDA (Deformable-DETR), per sample, level and head.
    Used by test_crisp, deform_attn_ref, tsa_ref.

        out_{q,h} = sum_l sum_p A_{q,h,l,p} bilinear(V_{l,h}, loc_{q,h,l,p})

    value (B, S, heads, d), levels concatenated; shapes (L, 2) rows (H_l, W_l); loc (B, Nq, heads, L, P, 2)
    normalised (x, y); attn (B, Nq, heads, L, P). Returns (B, Nq, heads * d).
    """
    B, S, heads, d = value.shape
    Nq = loc.shape[1]
    out = torch.zeros(B, Nq, heads, d, dtype=value.dtype)
    start = 0
    for lvl, (H, W) in enumerate(torch.as_tensor(shapes).tolist()):
        for b in range(B):
            for h in range(heads):
                img = value[b, start:start + H * W, h].T.reshape(d, H, W)     # V_{l,h}, pixel h' * W + w'
                out[b, :, h] += (attn[b, :, h, lvl, :, None] * bilinear(img, loc[b, :, h, lvl])).sum(1)
        start += H * W
    return out.reshape(B, Nq, heads * d)


def deform_attn_ref(da, query, maps, ref):
    """Deformable attention DA (Deformable-DETR; with A > 1 anchors BEVFormer's MSDeformableAttention3D),
    without output projection, with da's linears. Used by test_equations (SCA, RCA), test_baselines (the
    future decoder).

        Delta p = Linear_off(q) viewed (heads, levels, P / A, A, 2), anchors inner, in cells of each level
        A_{h,l,p} = softmax over (l, p) of Linear_w(q) viewed (heads, levels * P)
        DA(q, V) = MSDA(value_proj(V), loc = ref_a + Delta p / (W_l, H_l), A)

    query (B, N, C); maps: per level the value map (B, C, H_l, W_l); ref (B, N, A, 2) normalised (x, y).
    Returns (B, N, C).
    """
    B, N, C = query.shape
    h, L, P, A = da.heads, da.levels, da.points, da.n_anchors
    off = lin(query, da.sampling_offsets).view(B, N, h, L, P // A, A, 2)
    w = softmax(lin(query, da.attention_weights).view(B, N, h, L * P)).view(B, N, h, L, P)
    cells = torch.tensor([[m.shape[-1], m.shape[-2]] for m in maps], dtype=DT)   # (L, 2) as (W_l, H_l)
    loc = ref[:, :, None, None, None] + off / cells[:, None, None]             # (B, N, h, L, P / A, A, 2)
    value = lin(torch.cat([m.flatten(2).transpose(1, 2) for m in maps], 1), da.value_proj)   # (B, S, C)
    return ms_deform_attn_ref(value.reshape(B, -1, h, C // h), [m.shape[-2:] for m in maps],
                              loc.reshape(B, N, h, L, P, 2), w)


def tsa_ref(tsa, q_prev, P_bev, hist, radar, H, W, cur=None, ref=None):
    """Temporal self-attention: BEVFormer's standard TSA (Eq. 2) and the radar-enhanced TSA (Eq. 5-10), as
    tsa's switches radar_prime and temporal_gate say. Used by test_equations, test_baselines.

        Eq. (5)  r = Linear_r(F_rad),  g_q = sigmoid(Linear_q(Q^(l-1)))
        Eq. (6)  Q^ = Q^(l-1) + g_q * r                                  (no radar priming: Q^ = Q^(l-1))
        Eq. (7)  Q_p = Q^ + P_bev
        Eq. (2)  Delta p, A = f_tsa(concat(B_{t-1}^ego, Q_p)), rows (heads, queue = 2, P); softmax over P
                 O_e = MSDA(value_proj(V_e), ref_2d + Delta p_e / (W, H), A_e),  V = [B_{t-1}^ego, cur]
        Eq. (8)  g_temp = sigmoid(phi_temp(Q_p))                         (no temporal gate: g_temp = 1/2)
        Eq. (9)  O_temp = g_temp * O_cur + (1 - g_temp) * O_hist
        Eq. (10) Q_tsa = LN(Q^ + Linear_o(O_temp))

    q_prev (B, N, C) = Q^(l-1); P_bev (1|B, N, C); hist (B, N, C) = B_{t-1}^ego, None: Q^ stands in;
    radar (B, N, C) = F_rad; cur (B, N, C) the current entry's value, None: Q^ (the standard TSA is given
    the encoder's Q^(0)); ref (N, 2) the reference points the module is given, None: ref_2d(H, W).
    """
    B, N, C = q_prev.shape
    h, P = tsa.heads, tsa.points
    q_hat = q_prev
    if tsa.radar_prime:
        r = lin(radar, tsa.radar_proj)                                       # Eq. (5)
        g_q = torch.sigmoid(lin(q_prev, tsa.radar_gate))                     # Eq. (5)
        q_hat = q_prev + g_q * r                                             # Eq. (6)
    q_p = q_hat + P_bev                                                      # Eq. (7)
    hist = q_hat if hist is None else hist
    cur = q_hat if cur is None else cur
    z = torch.cat([hist, q_p], -1)
    off = lin(z, tsa.sampling_offsets).view(B, N, h, 2, P, 2)               # BEVFormer: heads, queue, points
    w = softmax(lin(z, tsa.attention_weights).view(B, N, h, 2, P))
    ref = ref_2d(H, W) if ref is None else ref
    loc = ref[None, :, None, None, None] + off / torch.tensor([W, H], dtype=DT)
    # queue entry e (0: history, 1: current) as one level: loc (B, N, heads, 1, P, 2)
    o_hist, o_cur = (ms_deform_attn_ref(lin(v, tsa.value_proj).reshape(B, N, h, C // h), [(H, W)],
                                        loc[:, :, :, e, None], w[:, :, :, e, None])
                     for e, v in enumerate((hist, cur)))
    if tsa.temporal_gate:
        mlp = tsa.temporal_gate_mlp
        g_t = torch.sigmoid(lin(torch.relu(lin(q_p, mlp[0])), mlp[2]))       # Eq. (8)
    else:
        g_t = 0.5
    o_temp = g_t * o_cur + (1 - g_t) * o_hist                                # Eq. (9)
    return layer_norm(q_hat + lin(o_temp, tsa.output_proj), tsa.norm)        # Eq. (10)

