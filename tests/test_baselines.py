"""The baselines as their authors built them: ViDAR's latent rendering, BEVFormer's standard TSA and
pillar heights, ViDAR's future decoder (Eq. 16-17), and the dropout-free Eq. (11)-(12).

Each operator is compared by value with a naive float64 transcription (loops over cells, ray samples
and sampling points, the gather-based bilinear sampler): the latent rendering and the decoder are
written here, the standard TSA and deformable attention are naive.py's, on non-square grids, batch 2,
random non-trivial weights, and ego motion that differs per step and per sample."""
import math

import pytest
import torch

from bev import BEVEncoder, EncoderLayer, LatentRendering, RadarCrossAttention, bev_ref_points, pillar_points
from crisp import CRISPConfig
from decoder import FutureDecoder
from naive import DT, bilinear, camera, cell_centres, deform_attn_ref, ego_mlp_ref, layer_norm, learned_pos_ref, \
    lin, randomize, ref_2d, se2, tsa_ref
from test_equations import sca_ref


# ---- ViDAR latent rendering ----
def test_latent_rendering_hand_made_rays():
    """2 x 4 grid: d = 0.5 / (2 // 2) = 0.5, t_k = 0.25, 0.75, ...; every cell is at radius sqrt(5)/8
    or sqrt(13)/8 (0.28, 0.45) with its ray leaving the square at 0.56 or 0.60, so each ray has exactly
    one sample s_q = 0.5 + 0.25 u_q, both nearer than q and inside the square. With constant bin logits
    (p_z = c_z): P_z = c_z (1 - c_z) in every cell, the P map is constant at s_q, the pooling weight is
    P_z / (P_z + 1e-3), and the ray feature is that weight times the 16-channel projection at s_q."""
    H, W, C, Z = 2, 4, 8, 2
    g = torch.Generator().manual_seed(0)
    m = randomize(LatentRendering(C, (H, W), n_bins=Z).double(), 0)
    with torch.no_grad():
        m.sigma.weight.zero_()
        m.sigma.bias.copy_(torch.tensor([0.7, -1.3], dtype=DT))
    q = torch.randn(2, H * W, C, generator=g, dtype=DT)
    with torch.no_grad():
        out = m(q)
        c = torch.sigmoid(torch.tensor([0.7, -1.3], dtype=DT))
        P = c * (1 - c)                                                      # (Z,)
        w = P / (P + 1e-3)
        lat = lin(q, m.latent).transpose(1, 2).reshape(2, 16, H, W)          # (B, 16, H, W)
        for b in range(2):
            for h in range(H):
                for x in range(W):
                    rx, ry = (x + 0.5) / W - 0.5, (h + 0.5) / H - 0.5
                    r = math.hypot(rx, ry)
                    assert 0.25 < r < 0.75 and 0.25 < 0.5 * min(r / abs(rx), r / abs(ry)) < 0.75
                    s = torch.tensor([0.5 + 0.25 * rx / r, 0.5 + 0.25 * ry / r], dtype=DT)
                    ray = w.repeat_interleave(16 // Z) * bilinear(lat[b], s)   # channel g in bin g // 8
                    expect = lin(ray, m.back) * P.repeat_interleave(C // Z)
                    torch.testing.assert_close(out[b, h * W + x], expect, rtol=1e-10, atol=1e-12)


def naive_latent_rendering(m, query, H, W, grid_num=256, grid_step=0.5, eps=1e-3):
    """ViDAR's latent rendering with loops over cells and all 256 ray samples."""
    B, N, C = query.shape
    Z = m.n_bins
    sig = lin(query, m.sigma).transpose(1, 2).reshape(B, Z, H, W)
    lat = lin(query, m.latent).transpose(1, 2).reshape(B, -1, H, W)
    L = lat.shape[1]
    d = grid_step / (min(H, W) // 2)
    ts = [(k + 0.5) * d for k in range(grid_num)]
    at = lambda ux, uy, t: torch.tensor([0.5 + ux * t, 0.5 + uy * t], dtype=DT)

    def ray(h, x):
        rx, ry = (x + 0.5) / W - 0.5, (h + 0.5) / H - 0.5
        r = math.hypot(rx, ry)
        ux, uy = (rx / r, ry / r) if r > 0 else (0.0, 0.0)
        bound = 0.5 * min(1 / abs(ux) if ux else math.inf, 1 / abs(uy) if uy else math.inf)
        return r, ux, uy, bound

    P = torch.zeros(B, Z, H, W, dtype=DT)
    for b in range(B):
        for h in range(H):
            for x in range(W):
                r, ux, uy, _ = ray(h, x)
                T = torch.ones(Z, dtype=DT)
                for t in ts:
                    if t < r:                                                # strictly nearer the centre
                        T = T * (1 - torch.sigmoid(bilinear(sig[b], at(ux, uy, t))))
                P[b, :, h, x] = torch.sigmoid(sig[b, :, h, x]) * T
    out = torch.zeros(B, N, C, dtype=DT)
    for b in range(B):
        for h in range(H):
            for x in range(W):
                _, ux, uy, bound = ray(h, x)
                wsum, acc = torch.zeros(Z, dtype=DT), torch.zeros(Z, L // Z, dtype=DT)
                for t in ts:
                    if t < bound:                                            # inside the BEV square
                        pk = bilinear(P[b], at(ux, uy, t))
                        wsum = wsum + pk
                        acc = acc + pk[:, None] * bilinear(lat[b], at(ux, uy, t)).reshape(Z, L // Z)
                feat = (acc / (wsum + eps)[:, None]).reshape(L)
                out[b, h * W + x] = (lin(feat, m.back).reshape(Z, C // Z) * P[b, :, h, x][:, None]).reshape(C)
    return out


@pytest.mark.parametrize("H, W", [(5, 8), (5, 7)])                          # (5, 7): a centre cell, u = 0
def test_latent_rendering_equals_naive_vidar_loops(H, W):
    g = torch.Generator().manual_seed(H * W)
    C, Z = 8, 4
    m = randomize(LatentRendering(C, (H, W), n_bins=Z).double(), H * W)
    q = torch.randn(2, H * W, C, generator=g, dtype=DT) * 2
    with torch.no_grad():
        torch.testing.assert_close(m(q), naive_latent_rendering(m, q, H, W), rtol=1e-9, atol=1e-12)


def test_latent_rendering_init_and_bad_sizes():
    m = LatentRendering(64, (6, 10), n_bins=16)
    assert m.grid.shape[-2] < 256                                            # samples past every boundary skipped
    for layer in (m.sigma, m.latent, m.back):                                # xavier-uniform bound
        bound = math.sqrt(6 / sum(layer.weight.shape))
        assert layer.weight.abs().max() <= bound and layer.weight.abs().max() > 0.8 * bound
    with pytest.raises(ValueError, match="divide"):
        LatentRendering(64, (4, 4), n_bins=32)                               # Z must divide 16
    with pytest.raises(ValueError, match="divide"):
        LatentRendering(12, (4, 4), n_bins=8)                                # ... and C
    with pytest.raises(ValueError, match="render_layer"):
        CRISPConfig(rendering="latent", layers=2, render_layer=2)
    # ViDAR's relative depth: a camera-reading layer after the rendering in every preset, half the layers after it
    for name in ("paper", "ablation", "tiny"):
        c = CRISPConfig.preset(name)
        assert c.layers - 1 - c.render_layer == c.layers // 2, name
    assert CRISPConfig.preset("paper").render_layer == 2


# ---- BEVFormer pillar heights ----
def test_pillar_heights_are_bevformers():
    pts = pillar_points([-51.2, -51.2, -5.0, 51.2, 51.2, 3.0], 3, 5, 4)
    torch.testing.assert_close(pts[0, :, 2], torch.tensor([-4.5, -2.5 + 1 / 3, 0.5 - 1 / 3, 2.5]))
    for z_min, z_max, n in ((-2.0, 4.0, 4), (-5.0, 3.0, 8), (-1.0, 2.5, 3)):
        zr = z_max - z_min                                                   # BEVFormer's Z (metres)
        expect = [z_min + (0.5 + k * (zr - 1) / (n - 1)) / zr * (z_max - z_min) for k in range(n)]
        got = pillar_points([-8, -8, z_min, 8, 8, z_max], 2, 3, n)
        torch.testing.assert_close(got[..., 2], torch.tensor(expect).expand(6, n))
    with pytest.raises(ValueError, match="z_max - z_min"):
        pillar_points([-8, -8, 0.0, 8, 8, 1.0], 2, 2, 4)


# ---- BEVFormer's standard TSA: the current branch is Q^(0) in every layer ----
PC = [-12.0, -12.0, -2.0, 12.0, 12.0, 4.0]


def encoder_inputs(gen, B=2, C=16):
    feats = [torch.randn(B, 1, C, 6, 12, generator=gen, dtype=DT)]
    l2i = camera(0.0, 40.0, 40.0, 48.0, 24.0, 1.6)[None, None].expand(B, 1, 4, 4)   # image 48 x 96
    ego = torch.randn(B, 5, generator=gen, dtype=DT)
    return feats, l2i, ego


def record_tsa(encoder):
    """Forward hooks on every layer's TSA: list of (args, output) per layer."""
    seen = [[] for _ in encoder.layers]
    for i, layer in enumerate(encoder.layers):
        layer.tsa.register_forward_hook(lambda mod, args, out, i=i: seen[i].append((args, out)))
    return seen


def standard_encoder(seed, rendering="multimodal", render_layer=2, H=4, W=6, C=16, radar_prime=False):
    enc = BEVEncoder(C, 2, 3, PC, (H, W), 1, 4, rendering=rendering, render_layer=render_layer,
                     tsa_points=2, sca_points=4, rca_points=2, ffn_dim=32, dropout=0.0,
                     use_radar=radar_prime, radar_prime=radar_prime, temporal_gate=False, mig_groups=2,
                     latent_bins=4)
    return randomize(enc.double(), seed).eval()


def test_standard_tsa_current_branch_is_the_initial_query_in_every_layer():
    g = torch.Generator().manual_seed(1)
    H, W, C = 4, 6, 16
    enc = standard_encoder(1)
    feats, l2i, ego = encoder_inputs(g)
    hist = torch.randn(2, C, H, W, generator=g, dtype=DT)
    seen = record_tsa(enc)
    with torch.no_grad():
        enc(feats, l2i, (48, 96), ego, hist=hist)
        q0 = enc.bev_embedding.weight[None] + ego_mlp_ref(enc.ego_mlp, ego)[:, None]   # Q^(0)
        hist_q = hist.flatten(2).transpose(1, 2)
        for i in range(3):
            (x, pos, _, _, _, ref, *_), out = seen[i][0]
            torch.testing.assert_close(ref, ref_2d(H, W), rtol=0, atol=1e-7)   # the encoder's, float32-rounded
            torch.testing.assert_close(out, tsa_ref(enc.layers[i].tsa, x, pos, hist_q, None, H, W, cur=q0, ref=ref))
        # the layer's own query (the old reading) gives a different layer-2 TSA: the test can fail
        (x, pos, _, _, _, ref, *_), out = seen[2][0]
        assert (out - tsa_ref(enc.layers[2].tsa, x, pos, hist_q, None, H, W, cur=x, ref=ref)).abs().max() > 1e-3
        # no history: BEVFormer puts this layer's query in both queue entries
        seen[2].clear()
        enc(feats, l2i, (48, 96), ego, hist=None)
        (x, pos, _, _, _, ref, *_), out = seen[2][0]
        torch.testing.assert_close(out, tsa_ref(enc.layers[2].tsa, x, pos, None, None, H, W, ref=ref))


def test_vidar_rendering_layer_output_replaces_the_current_value():
    """ViDAR's encoder: after the latent-rendering layer, the current half of the TSA value is that
    layer's output for the following layers; before it, Q^(0)."""
    g = torch.Generator().manual_seed(2)
    H, W, C = 4, 6, 16
    enc = standard_encoder(2, rendering="latent", render_layer=1)
    assert [layer.latent is not None for layer in enc.layers] == [False, True, False]
    feats, l2i, ego = encoder_inputs(g)
    hist = torch.randn(2, C, H, W, generator=g, dtype=DT)
    outs = []
    for layer in enc.layers:
        layer.register_forward_hook(lambda mod, args, out: outs.append(out))
    seen = record_tsa(enc)
    with torch.no_grad():
        enc(feats, l2i, (48, 96), ego, hist=hist)
        q0 = enc.bev_embedding.weight[None] + ego_mlp_ref(enc.ego_mlp, ego)[:, None]
        hist_q = hist.flatten(2).transpose(1, 2)
        for i, cur in ((0, q0), (1, q0), (2, outs[1])):
            (x, pos, _, _, _, ref, *_), out = seen[i][0]
            torch.testing.assert_close(out, tsa_ref(enc.layers[i].tsa, x, pos, hist_q, None, H, W, cur=cur, ref=ref))


def naive_vidar_layer(layer, x, pos, hist, cur, cam_maps, uv, valid, H, W, ref):
    """ViDAR's encoder layer with its latent rendering, in ViDAR's order: BEVFormer's self_attn (TSA) and
    norms.0 (held by our TSA), cross_attn (SCA) + residual and norms.1, then the latent rendering, whose
    output REPLACES the query (no residual around it), then ffn + residual and norms.2."""
    q = tsa_ref(layer.tsa, x, pos, hist, None, H, W, cur=cur, ref=ref)
    q = layer_norm(q + sca_ref(layer.sca, q, cam_maps, uv, valid), layer.cross_norm)
    q = naive_latent_rendering(layer.latent, q, H, W)
    ffn = layer.ffn.net
    return layer_norm(q + lin(torch.relu(lin(q, ffn[0])), ffn[3]), layer.norm)


def test_the_latent_rendering_layer_follows_vidars_layer_order_and_feeds_the_next_tsa():
    """The whole rendering layer (TSA, SCA, the rendering, FFN, norms) against ViDAR's layer order written
    out, and the next layer's TSA reads that layer's output as its current value."""
    g = torch.Generator().manual_seed(4)
    H, W, C = 4, 6, 16
    enc = standard_encoder(4, rendering="latent", render_layer=1)
    feats, l2i, ego = encoder_inputs(g)
    hist = torch.randn(2, C, H, W, generator=g, dtype=DT)
    calls = []
    for layer in enc.layers:
        layer.register_forward_hook(lambda mod, args, out: calls.append((args, out)))
    with torch.no_grad():
        enc(feats, l2i, (48, 96), ego, hist=hist)
        (x, pos, hq, _, _, uv, valid, ref, _, cur), out = calls[1]
        expect = naive_vidar_layer(enc.layers[1], x, pos, hq, cur, feats, uv, valid, H, W, ref)
        torch.testing.assert_close(out, expect, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(calls[2][0][-1], expect, rtol=1e-10, atol=1e-10)   # layer 2's current value


def test_radar_primed_tsa_attends_over_its_own_primed_query():
    g = torch.Generator().manual_seed(3)
    enc = standard_encoder(3, radar_prime=True)
    feats, l2i, ego = encoder_inputs(g)
    hist = torch.randn(2, 16, 4, 6, generator=g, dtype=DT)
    radar = torch.randn(2, 16, 4, 6, generator=g, dtype=DT)
    seen = record_tsa(enc)
    with torch.no_grad():
        enc(feats, l2i, (48, 96), ego, hist=hist, radar_map=radar)
    assert all(s[0][0][6] is None for s in seen)                            # cur_value: the layer's own Q^


# ---- Eq. (11)-(12): no dropout on dQ_cam / dQ_rad; BEVFormer's SCA dropout kept in its layer ----
def test_innovations_carry_no_dropout():
    torch.manual_seed(0)
    kw = dict(tsa_points=2, sca_points=4, rca_points=2, ffn_dim=32, dropout=0.5, mig_groups=2, latent_bins=4)
    crisp_layer = EncoderLayer(16, 2, PC, (4, 6), 1, 4, **kw).train()
    vidar_layer = EncoderLayer(16, 2, PC, (4, 6), 1, 4, rendering="latent", use_radar=False, **kw).train()
    assert crisp_layer.sca.dropout.p == 0.0 and vidar_layer.sca.dropout.p == 0.5
    rca = RadarCrossAttention(16, 2, 2).train()
    assert not any(isinstance(m, torch.nn.Dropout) for m in rca.modules())
    q, radar_map = torch.randn(2, 24, 16), torch.randn(2, 16, 4, 6)
    args = (q, radar_map, bev_ref_points(4, 6))
    torch.testing.assert_close(rca(*args), rca(*args))


# ---- ViDAR's future decoder (Eq. 16-17) ----
def make_decoder(seed, H=4, W=6, C=16, layers=2):
    dec = FutureDecoder(C, 2, PC, (H, W), n_bins=4, layers=layers, points=2, ffn_dim=32, dropout=0.0)
    return randomize(dec.double(), seed).eval()


def naive_decoder(dec, bev, fut, n_future, ego_mode="cumulative"):
    """Eq. (16)-(17) written out. ego_mode: "cumulative" (dT_{t -> t+tau}, the paper), or the wrong
    readings "one_step" (dT_{t+tau-1 -> t+tau}) and "first" (step 0's motion at every step)."""
    B, C, H, W = bev.shape
    x_min, y_min, _, x_max, y_max, _ = PC
    head = lambda s: lin(s, dec.occ_head).transpose(1, 2).reshape(B, -1, H, W)
    grid = lambda s: [s.transpose(1, 2).reshape(B, C, H, W)]                 # (B, N, C) -> value map
    pos = learned_pos_ref(dec.row_embed, dec.col_embed)                      # query_pos (1, N, C)
    ref_self = ref_2d(H, W)[None, :, None].expand(B, -1, -1, -1)             # (B, N, 1, 2)
    centres = cell_centres(PC, H, W)
    state = bev.flatten(2).transpose(1, 2)
    logits = [head(state)]
    cum = [torch.eye(4, dtype=DT) for _ in range(B)]
    for tau in range(n_future):
        ego, ref_cross = [], []
        for b in range(B):
            step = fut[b, tau]
            cum[b] = cum[b] @ step
            M = {"cumulative": cum[b], "one_step": step, "first": fut[b, 0]}[ego_mode]
            ego.append(torch.stack([M[0, 3], M[1, 3], M[2, 3], torch.atan2(M[1, 0], M[0, 0])]))
            p = centres @ step[:2, :2].T + step[:2, 3]                       # into frame t+tau-1
            ref_cross.append(torch.stack([(p[:, 0] - x_min) / (x_max - x_min), (p[:, 1] - y_min) / (y_max - y_min)],
                                         -1))
        query = dec.query_embed.weight[None] + ego_mlp_ref(dec.ego_mlp, torch.stack(ego))[:, None]
        prev = state + dec.prev_embed
        ref_cross = torch.stack(ref_cross)[:, :, None]                       # (B, N, 1, 2)
        for L in dec.layers:
            q = layer_norm(query + lin(deform_attn_ref(L.self_attn, query + pos, grid(query), ref_self), L.self_proj),
                           L.norms[0])
            q = layer_norm(q + lin(deform_attn_ref(L.cross_attn, q + pos, grid(prev), ref_cross), L.cross_proj),
                           L.norms[1])
            query = layer_norm(q + lin(torch.relu(lin(q, L.ffn[0])), L.ffn[3]), L.norms[2])
        state = query
        logits.append(head(state))
    return logits


def future_motion(B=2, T=3):
    """Per-sample, per-step different SE(2) motions with z offsets: fut[b, k] maps frame t+k+1 -> t+k."""
    return torch.stack([torch.stack([se2(0.05 + 0.1 * k - 0.07 * b, 1.5 + 0.8 * k + b, -0.4 + 0.3 * k * (b + 1),
                                         0.05 * k) for k in range(T)]) for b in range(B)])


def test_decoder_equals_naive_eq16_with_cumulative_ego_and_one_step_geometry():
    g = torch.Generator().manual_seed(4)
    dec = make_decoder(4)
    bev = torch.randn(2, 16, 4, 6, generator=g, dtype=DT)
    fut = future_motion()
    with torch.no_grad():
        got = dec(bev, fut, 3)
        want = naive_decoder(dec, bev, fut, 3)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b)
        assert not hasattr(dec, "cur_head")                                  # one head for every frame
        for mode in ("one_step", "first"):                                   # the wrong readings differ
            wrong = naive_decoder(dec, bev, fut, 3, mode)
            assert (got[2] - wrong[2]).abs().max() > 1e-4 and (got[3] - wrong[3]).abs().max() > 1e-4


def test_decoder_output_depends_on_query_pos():
    g = torch.Generator().manual_seed(5)
    dec = make_decoder(5, layers=1)
    bev = torch.randn(2, 16, 4, 6, generator=g, dtype=DT)
    fut = future_motion(T=2)
    with torch.no_grad():
        a = dec(bev, fut, 2)
        dec.row_embed.weight.add_(torch.randn(dec.row_embed.weight.shape, generator=g, dtype=DT))
        b = dec(bev, fut, 2)
    torch.testing.assert_close(a[0], b[0])                                  # tau = 0 reads B_t only
    assert all((x - y).abs().max() > 1e-4 for x, y in zip(a[1:], b[1:]))


def test_one_cell_ego_translation_shifts_cross_attention_refs_by_one_cell():
    dec = make_decoder(6)
    H, W = dec.bev_hw
    cell = ((PC[3] - PC[0]) / W, (PC[4] - PC[1]) / H)
    T = torch.stack([se2(0.0, cell[0], 0.0), se2(0.0, 0.0, -cell[1])])     # +1 cell in x; -1 cell in y
    ref = dec.cross_ref_points(T)[:, :, 0]                                   # (B, N, 2)
    base = ref_2d(H, W)                                                      # cell centres in [0, 1]
    torch.testing.assert_close(ref[0], base + torch.tensor([1 / W, 0.0], dtype=DT), rtol=0, atol=1e-12)
    torch.testing.assert_close(ref[1], base - torch.tensor([0.0, 1 / H], dtype=DT), rtol=0, atol=1e-12)


# ---- the static world: a ray that hits nothing gets the median depth of the frame's hits ----
def test_static_world_gives_a_ray_that_hits_nothing_the_median_depth_of_the_hits():
    from forecast_eval import static_forecast
    cfg = CRISPConfig.preset("tiny", pc_range=[-8.0, -8.0, -2.0, 8.0, 8.0, 4.0], bev_h=16, bev_w=16, occ_bins=6)
    wall = torch.tensor([[5.2, y, z] for y in torch.linspace(-3, 3, 25).tolist() for z in (0.2, 0.7, 1.2)])
    origin = torch.tensor([0.0, 0.0, 1.0])
    # query rays of the future frame: three towards the wall (x > 0), one away from it (nothing there)
    gt = torch.tensor([[5.5, -1.0, 0.7], [5.5, 0.0, 0.7], [5.5, 1.5, 0.7], [-6.0, 0.0, 1.0]])
    batch = {"lidar_points": [[wall, gt]], "lidar_origin": torch.stack([origin, origin])[None],
             "fut_cur_to_prev": torch.eye(4)[None, None]}
    out = static_forecast(batch, 1, cfg)[0][0]                               # (4, 3), the ego does not move
    depth = (out - origin).norm(dim=-1)
    assert (out[:3, 0] > 4.5).all() and (out[:3, 0] < 6.0).all()             # the hits land on the wall
    assert out[3, 0] < 0 and abs(out[3, 1]) < 1e-6                           # the miss stays on its own ray
    assert depth[3] == pytest.approx(depth[:3].median().item(), abs=1e-6)     # at the hits' median depth
