"""Every CRISP formula of radar.py and bev.py against a naive transcription of the paper (float64).

The references are written from the paper's equations, not from the modules: explicit `x @ W.T + b`
with the modules' parameter tensors, a gather-based bilinear sampler (not grid_sample, not
bev.ms_deform_attn), per-camera/per-head loops. Those shared with other test files (the sampler,
deformable attention, the TSA of Eq. 5-10, the linear and norm blocks, random weights, poses and
cameras) are in naive.py; the others are below. Weights are re-initialised at random (every
parameter, biases, LayerNorm/BatchNorm affine and running statistics) so that no path is zero and no
gate sits at 0.5. Shapes expose axis mistakes: non-square BEV grids with non-square cells,
non-square images, batch 2, cameras with different intrinsics, ego motion that differs at every step.

Which test pins which equation (reference in brackets):
    Eq. (1)          test_projection_matches_naive_pinhole (project_ref),
                     test_projection_behind_camera_is_invalid_even_inside_the_image (hand values)
    Eq. (2) ego_align  test_ego_align_matches_naive_se2_warp (ego_align_ref); the standard TSA's
                     attention: test_baselines.py::test_standard_tsa_current_branch_is_the_initial_query_in_every_layer
    Eq. (3)-(4)      test_radar_encoder_matches_naive_reference (radar_encoder_ref),
                     test_pillarize_non_square_hand_cells (hand values)
    Eq. (5)-(10)     test_radar_enhanced_tsa_matches_naive_reference, test_temporal_gate_one_ignores_history
                     (naive.tsa_ref)
    Eq. (1), (11)    test_sca_matches_naive_mean_over_hit_views (sca_ref over naive.deform_attn_ref)
    Eq. (12)         test_rca_zero_offsets_reads_own_cell (rca_ref)
    Eq. (13)-(14)    test_mig_closed_forms (mig_gate_ref)
    Eq. (15)         test_layer_with_zero_ffn_is_ln_of_q_rend (an FFN of zero: LN of Q_rend)
    Eq. (5)-(15)     test_encoder_layer_matches_naive_reference (layer_ref)
    backbone         test_backbone_matches_naive_reference_over_history (backbone_ref: Eq. 1-15 and
                     ego_align composed over three frames)
"""
import math

import pytest
import torch

from bev import EncoderLayer, RadarCrossAttention, TemporalSelfAttention, ego_align, pillar_points, \
    project_to_cameras
from crisp import CRISP, CRISPConfig
from naive import DT, batch_norm_eval, bilinear, camera, cell_centres, deform_attn_ref, ego_mlp_ref, layer_norm, \
    learned_pos_ref, lin, randomize, ref_2d, se2, tsa_ref
from radar import RadarEncoder, pillarize


# --------------------------------------------------------------------------- naive geometry

def ego_align_ref(prev, cur_to_prev, pc):
    """B_{t-1}^ego: prev (B, C, H, W) read at cur_to_prev @ (cell centre, z = 0)."""
    B, C, H, W = prev.shape
    xy = cell_centres(pc, H, W)
    out = torch.zeros(B, H * W, C, dtype=DT)
    for b in range(B):
        T = cur_to_prev[b].to(DT)
        p = xy @ T[:2, :2].T + T[:2, 3]
        norm = torch.stack([(p[:, 0] - pc[0]) / (pc[3] - pc[0]), (p[:, 1] - pc[1]) / (pc[4] - pc[1])], -1)
        out[b] = bilinear(prev[b], norm)
    return out.transpose(1, 2).reshape(B, C, H, W)


def project_ref(pts, l2i, img_hw, eps=1e-5):
    """Pinhole projection per camera: (u, v) = (x_c / depth / W_img, y_c / depth / H_img)."""
    N, Z, _ = pts.shape
    B, n_cam = l2i.shape[:2]
    uv = torch.zeros(B, n_cam, N, Z, 2, dtype=DT)
    valid = torch.zeros(B, n_cam, N, Z, dtype=torch.bool)
    for b in range(B):
        for c in range(n_cam):
            hom = torch.cat([pts, torch.ones(N, Z, 1, dtype=DT)], -1) @ l2i[b, c].to(DT).T
            depth = hom[..., 2]
            u = hom[..., 0] / depth.clamp(min=eps) / img_hw[1]
            v = hom[..., 1] / depth.clamp(min=eps) / img_hw[0]
            uv[b, c] = torch.stack([u, v], -1)
            valid[b, c] = (depth > eps) & (u > 0) & (u < 1) & (v > 0) & (v < 1)
    return uv, valid


# --------------------------------------------------------------------------- naive equations

def radar_encoder_ref(enc, points, c_t, pos):
    """Eq. (3)-(4) with PointPillars before them, point by point."""
    H, W = enc.radar_hw
    x0, y0, z0, x1, y1, z1 = enc.pc_range
    dx, dy = (x1 - x0) / W, (y1 - y0) / H
    pfn = enc.pfn
    canvas = torch.zeros(len(points), pfn.linear.weight.shape[0], H, W, dtype=DT)
    for b, pts in enumerate(points):
        groups = {}
        for p in pts:
            ix, iy = math.floor((p[0] - x0) / dx), math.floor((p[1] - y0) / dy)
            if 0 <= ix < W and 0 <= iy < H and z0 <= p[2] <= z1:
                groups.setdefault((iy, ix), []).append(p)
        for (iy, ix), ps in groups.items():
            ps = sorted(ps, key=lambda p: float(p[6]))[:enc.max_points]      # newest (smallest dt) kept
            ps = torch.stack(ps)
            centre = torch.tensor([x0 + (ix + 0.5) * dx, y0 + (iy + 0.5) * dy, 0.5 * (z0 + z1)], dtype=DT)
            dec = torch.cat([ps, ps[:, :3] - ps[:, :3].mean(0), ps[:, :3] - centre], -1)
            x = torch.relu(batch_norm_eval(dec @ pfn.linear.weight.T, pfn.norm, 1))
            canvas[b, :, iy, ix] = x.max(0)[0]
    f = canvas
    net = enc.bev_net
    for conv, bn in ((net[0], net[1]), (net[3], net[4])):
        f = torch.relu(batch_norm_eval(torch.nn.functional.conv2d(f, conv.weight, None, 1, 1), bn, 1))
    mlp = enc.ego_mlp
    f = f + lin(torch.relu(lin(c_t, mlp[0])), mlp[2])[:, :, None, None]      # Eq. (3)
    conv = torch.nn.functional.conv2d
    proj = conv(f, enc.proj.weight, enc.proj.bias)
    z = torch.cat([proj, pos.expand(len(points), -1, -1, -1)], 1)
    psi = conv(torch.relu(conv(z, enc.psi[0].weight, enc.psi[0].bias, 1, 1)), enc.psi[2].weight, enc.psi[2].bias)
    return f + psi                                                          # Eq. (4)


def sca_ref(sca, q, cam_maps, uv, valid):
    """Eq. (1), (11): mean over hit views of DA at the projected pillar points, then W_cam."""
    hit = valid.any(-1)                                                      # (B, N_cam, N)
    acc = torch.zeros_like(q)
    for c in range(hit.shape[1]):
        acc += deform_attn_ref(sca.attn, q, [f[:, c] for f in cam_maps], uv[:, c]) * hit[:, c, :, None]
    return lin(acc / hit.sum(1).clamp(min=1)[..., None], sca.output_proj)


def rca_ref(rca, q, radar, H, W):
    """Eq. (12): BEV-to-BEV deformable attention over F_rad at the cell's own reference point."""
    B, N, C = q.shape
    ref = ref_2d(H, W)[None, :, None].expand(B, -1, -1, -1)
    return lin(deform_attn_ref(rca.attn, q, [radar.transpose(1, 2).reshape(B, C, H, W)], ref), rca.output_proj)


def mig_gate_ref(phi, q, C):
    g = torch.sigmoid(lin(torch.relu(lin(q, phi[0])), phi[2]))               # (B, N, groups): Eq. (13)
    return g.repeat_interleave(C // g.shape[-1], -1)                         # group k = channels k*C/G ...


def layer_ref(layer, q_prev, P_bev, hist, radar, cam_maps, uv, valid, H, W):
    """One CRISP encoder layer, Eq. (5)-(15)."""
    C = q_prev.shape[-1]
    q_pre = tsa_ref(layer.tsa, q_prev, P_bev, hist, radar, H, W)
    d_cam = sca_ref(layer.sca, q_pre, cam_maps, uv, valid)                   # Eq. (11)
    d_rad = rca_ref(layer.rca, q_pre, radar, H, W)                           # Eq. (12)
    g_cam, g_rad = mig_gate_ref(layer.mig.phi["cam"], q_pre, C), mig_gate_ref(layer.mig.phi["rad"], q_pre, C)
    q_rend = q_pre + g_cam * d_cam + g_rad * d_rad                           # Eq. (14)
    ffn = layer.ffn.net
    return layer_norm(q_rend + lin(torch.relu(lin(q_rend, ffn[0])), ffn[3]), layer.norm)   # Eq. (15)


# --------------------------------------------------------------------------- fixtures

PC = [-16.0, -6.0, -2.0, 16.0, 6.0, 4.0]     # 32 m x 12 m
BH, BW = 4, 8                                # cells 4 m along x, 3 m along y; (w + 0.5) / W exact in float32
IMG_HW = (24, 40)


def cameras(B=2):
    """Three cameras at 1.5 m, different intrinsics (f_y = 0.8 f_x) and yaws; sample 1 rotated a little
    against sample 0."""
    cam = lambda yaw, f, cx, cy: camera(yaw, f, 0.8 * f, cx, cy, 1.5)
    return torch.stack([torch.stack([cam(0.0 + 0.2 * b, 11.0, 20.0, 12.0), cam(1.8 - 0.1 * b, 12.0, 17.0, 10.0),
                                     cam(-2.3, 14.0, 22.5, 13.0)]) for b in range(B)])


def radar_cloud(g, n):
    p = torch.rand(n, 7, generator=g, dtype=DT)
    p[:, 0] = p[:, 0] * 36 - 18                                              # some outside the range
    p[:, 1] = p[:, 1] * 14 - 7
    p[:, 2] = p[:, 2] * 7 - 2.5
    p[:, 3:6] = p[:, 3:6] * 4 - 2
    p[:, 6] = torch.randperm(n, generator=g).to(DT) * 0.01                  # distinct time lags
    # a crowded pillar, more points than max_points: the newest are kept
    crowd = p[:6].clone()
    crowd[:, 0], crowd[:, 1], crowd[:, 2] = 5.0 + torch.rand(6, generator=g, dtype=DT), -4.0, 0.5
    crowd[:, 6] = 1.0 + torch.arange(6, dtype=DT) * 0.013
    return torch.cat([p, crowd])


def rand(g, *shape):
    return torch.randn(*shape, generator=g, dtype=DT)


# --------------------------------------------------------------------------- Eq. (3)-(4)

def test_pillarize_non_square_hand_cells():
    """8 columns of 2 m along x, 4 rows of 1 m along y: (x, y) = (3.5, -0.5) is column
    floor((3.5 + 8) / 2) = 5, row floor((-0.5 + 2) / 1) = 1, flat index 1 * 8 + 5 = 13; sample 1's
    point at (-7.9, 1.9) is column 0, row 3, flat 32 + 3 * 8 + 0 = 56."""
    pc = [-8.0, -2.0, -1.0, 8.0, 2.0, 3.0]
    pts = [torch.tensor([[3.5, -0.5, 0.0, 1, 0, 0, 0]], dtype=DT),
           torch.tensor([[-7.9, 1.9, 2.0, 1, 0, 0, 0], [-7.9, 1.9, 3.5, 1, 0, 0, 0]], dtype=DT)]   # z outside
    g = pillarize(pts, pc, (4, 8))
    assert g["cells"].tolist() == [13, 56] and g["n_dropped_range"] == 1
    # decoration: offset to the pillar centre (x_c, y_c, z_c) = (3, -0.5, 1) and (-7, 1.5, 1)
    torch.testing.assert_close(g["feats"][:, 10:], torch.tensor([[0.5, 0.0, -1.0], [-0.9, 0.4, 1.0]], dtype=DT))
    # and the radar feature map holds each pillar at (row, column), not transposed: with the 2-D
    # backbone taken out and every pillar feature 1, F_pill is the occupancy of the cells
    enc = RadarEncoder(4, pc, (4, 8), pfn_dim=4, ego_aware=False, calibrate=False).double().eval()
    enc.bev_net = torch.nn.Identity()
    with torch.no_grad():
        enc.pfn.linear.weight.zero_()
        enc.pfn.norm.bias.fill_(1.0)
    f = enc(pts)
    assert f.shape == (2, 4, 4, 8)
    assert f.abs().sum(1).nonzero().tolist() == [[0, 1, 5], [1, 3, 0]]


def test_radar_encoder_matches_naive_reference():
    g = torch.Generator().manual_seed(0)
    enc = randomize(RadarEncoder(12, PC, (BH, BW), pfn_dim=6, max_points=4, calib_dim=5, pos_dim=7).double(), 1)
    enc.eval()
    pts = [radar_cloud(g, 60), radar_cloud(g, 25)]
    c_t, pos = rand(g, 2, 5), rand(g, 1, 7, BH, BW)
    out = enc(pts, c_t, pos)
    assert out.shape == (2, 12, BH, BW) and out.dtype == DT
    torch.testing.assert_close(out, radar_encoder_ref(enc, pts, c_t, pos), rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------- Eq. (2) ego alignment

def test_ego_align_matches_naive_se2_warp():
    g = torch.Generator().manual_seed(2)
    prev = rand(g, 2, 3, BH, BW)
    T = torch.stack([se2(0.3, 2.5, -1.2), se2(-0.7, -3.0, 2.0)])
    torch.testing.assert_close(ego_align(prev, T, PC), ego_align_ref(prev, T, PC), rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------- Eq. (5)-(10)

def tsa_inputs(seed, C=16):
    g = torch.Generator().manual_seed(seed)
    N = BH * BW
    prev = rand(g, 2, C, BH, BW)
    T = torch.stack([se2(0.25, 3.0, -1.5), se2(-0.4, -2.0, 2.5)])
    hist = ego_align(prev, T, PC).flatten(2).transpose(1, 2)                # (B, N, C)
    return rand(g, 2, N, C), rand(g, 1, N, C), hist, rand(g, 2, N, C), (prev, T)


def make_tsa(seed, C=16, heads=2, points=3):
    return randomize(TemporalSelfAttention(C, heads, points, dropout=0.3, radar_prime=True, temporal_gate=True)
                     .double(), seed).eval()


@pytest.mark.parametrize("with_history", [True, False])
def test_radar_enhanced_tsa_matches_naive_reference(with_history):
    tsa = make_tsa(3)
    q, pos, hist, radar, (prev, T) = tsa_inputs(4)
    if with_history:
        # the history reaches TSA through ego_align under rotation + translation: the reference warps
        # it itself
        hist_ref = ego_align_ref(prev, T, PC).flatten(2).transpose(1, 2)
    else:
        hist = hist_ref = None
    out = tsa(q, pos, hist, radar, (BH, BW), ref_2d(BH, BW))
    torch.testing.assert_close(out, tsa_ref(tsa, q, pos, hist_ref, radar, BH, BW), rtol=1e-10, atol=1e-10)


def test_temporal_gate_one_ignores_history():
    """With g_temp = 1 and the current entry's offsets/weights not reading the history half of
    f_tsa's input, Eq. (9) gives O_cur alone: the output cannot depend on the history. g_temp = 0
    with the same setup does depend on it."""
    tsa = make_tsa(5)
    C = 16
    q, pos, hist, radar, _ = tsa_inputs(6)
    h = tsa.heads
    with torch.no_grad():   # rows (heads, queue, ...): the current entry (1) reads Q_p only
        tsa.sampling_offsets.weight.view(h, 2, -1, 2 * C)[:, 1, :, :C] = 0
        tsa.attention_weights.weight.view(h, 2, -1, 2 * C)[:, 1, :, :C] = 0
        tsa.temporal_gate_mlp[-1].weight.zero_()
        tsa.temporal_gate_mlp[-1].bias.fill_(1e4)                           # g_temp = 1 exactly
    args = (pos, hist, radar, (BH, BW), ref_2d(BH, BW))
    out = tsa(q, *args)
    out2 = tsa(q, pos, hist * 3 + 1, radar, (BH, BW), ref_2d(BH, BW))
    torch.testing.assert_close(out, out2, rtol=0, atol=1e-12)
    torch.testing.assert_close(out, tsa_ref(tsa, q, pos, hist, radar, BH, BW), rtol=1e-10, atol=1e-10)
    with torch.no_grad():
        tsa.temporal_gate_mlp[-1].bias.fill_(-1e4)                          # g_temp = 0: history only
    d = tsa(q, pos, hist * 3 + 1, radar, (BH, BW), ref_2d(BH, BW)) - tsa(q, *args)
    assert d.abs().max() > 1e-2


# --------------------------------------------------------------------------- Eq. (1), (11)-(15)

def layer_inputs(seed, C=16, n_levels=2):
    g = torch.Generator().manual_seed(seed)
    N = BH * BW
    l2i = cameras()
    pts = pillar_points(PC, BH, BW, 4).to(DT)
    uv, valid = project_to_cameras(pts, l2i, IMG_HW)
    cam_maps = [rand(g, 2, 3, C, 6, 10), rand(g, 2, 3, C, 3, 5)][:n_levels]
    hist = rand(g, 2, N, C)
    return dict(q=rand(g, 2, N, C), pos=rand(g, 1, N, C), hist=hist, radar=rand(g, 2, N, C),
                cam_maps=cam_maps, uv=uv, valid=valid, l2i=l2i, pts=pts)


def cam_value(cam_maps):
    from bev import flatten_levels
    return flatten_levels([f.flatten(0, 1) for f in cam_maps])


def make_layer(seed, C=16, **kw):
    layer = EncoderLayer(C, 2, PC, (BH, BW), 2, 4, tsa_points=3, sca_points=8, rca_points=2, ffn_dim=24,
                         dropout=0.3, mig_groups=4, **kw).double()
    return randomize(layer, seed).eval()


def run_layer(layer, x):
    return layer(x["q"], x["pos"], x["hist"], x["radar"], cam_value(x["cam_maps"]), x["uv"], x["valid"],
                 ref_2d(BH, BW))


def test_projection_matches_naive_pinhole():
    x = layer_inputs(0)
    # the pillar points sit on the cell centres of the grid convention (x along the width)
    torch.testing.assert_close(x["pts"][:, 0, :2], cell_centres(PC, BH, BW))
    uv, valid = project_ref(x["pts"], x["l2i"], IMG_HW)
    torch.testing.assert_close(x["uv"], uv, rtol=1e-10, atol=1e-10)
    assert torch.equal(x["valid"], valid)
    hit = valid.any(-1)
    # the fixture exercises views hit by 0, 1 and 2 cameras
    assert {0, 1, 2} <= set(hit.sum(1).flatten().tolist())


def test_projection_behind_camera_is_invalid_even_inside_the_image():
    """depth > eps is its own condition: a point 1 m behind a camera (camera frame = ego frame here)
    whose clamped-depth pixel falls mid-image must still be invalid; the point 1 m in front is valid."""
    K = torch.eye(4, dtype=DT)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 10.0, 10.0, 20.0, 12.0
    eps = 1e-5
    behind = [(20.0 + 0.5 * eps * IMG_HW[1]) / 10.0, (12.0 + 0.5 * eps * IMG_HW[0]) / 10.0, -1.0]
    pts = torch.tensor([[behind], [[0.5, -0.4, 1.0]]], dtype=DT)             # (2, 1, 3)
    uv, valid = project_to_cameras(pts, K[None, None], IMG_HW, eps)
    assert ((uv[0, 0, 0, 0] > 0) & (uv[0, 0, 0, 0] < 1)).all()              # looks inside the image
    assert valid[0, 0, :, 0].tolist() == [False, True]


def test_sca_matches_naive_mean_over_hit_views():
    layer = make_layer(1)
    x = layer_inputs(2)
    out = layer.sca(x["q"], cam_value(x["cam_maps"]), x["uv"], x["valid"])
    torch.testing.assert_close(out, sca_ref(layer.sca, x["q"], x["cam_maps"], x["uv"], x["valid"]),
                               rtol=1e-10, atol=1e-10)


def test_rca_zero_offsets_reads_own_cell():
    """All sampling offsets zero: every point sits on the query's own cell centre, so
    O_rad = value_proj(F_rad[cell]) whatever the weights; then dQ_rad = W_rad O_rad."""
    rca = randomize(RadarCrossAttention(16, heads=2, points=3).double(), 7).eval()
    g = torch.Generator().manual_seed(8)
    q, radar = rand(g, 2, BH * BW, 16), rand(g, 2, BH * BW, 16)
    torch.testing.assert_close(rca(q, radar.transpose(1, 2).reshape(2, 16, BH, BW), ref_2d(BH, BW)), rca_ref(rca, q, radar, BH, BW),
                               rtol=1e-10, atol=1e-10)
    with torch.no_grad():
        rca.attn.sampling_offsets.weight.zero_()
        rca.attn.sampling_offsets.bias.zero_()
    expect = lin(lin(radar, rca.attn.value_proj), rca.output_proj)
    torch.testing.assert_close(rca(q, radar.transpose(1, 2).reshape(2, 16, BH, BW), ref_2d(BH, BW)), expect, rtol=1e-10, atol=1e-10)


def test_mig_closed_forms():
    layer = make_layer(9)
    mig = layer.mig
    g = torch.Generator().manual_seed(10)
    q, dc, dr = rand(g, 2, 7, 16), rand(g, 2, 7, 16), rand(g, 2, 7, 16)
    gates = mig.gates(q)
    for m in ("cam", "rad"):
        torch.testing.assert_close(gates[m], mig_gate_ref(mig.phi[m], q, 16), rtol=1e-12, atol=1e-12)
        assert ((gates[m] - 0.5).abs() > 1e-3).all()                         # non-trivial gates
    ref = q + gates["cam"] * dc + gates["rad"] * dr
    torch.testing.assert_close(mig(q, {"cam": dc, "rad": dr}), ref, rtol=1e-12, atol=1e-12)
    one, zero = torch.ones(2, 7, 16, dtype=DT), torch.zeros(2, 7, 16, dtype=DT)
    assert torch.equal(mig(q, {"cam": dc, "rad": dr}, gates={"cam": one, "rad": zero}), q + dc)
    assert torch.equal(mig(q, {"cam": dc, "rad": dr}, gates={"cam": zero, "rad": one}), q + dr)


def test_encoder_layer_matches_naive_reference():
    layer = make_layer(11)
    x = layer_inputs(12)
    out = run_layer(layer, x)
    ref = layer_ref(layer, x["q"], x["pos"], x["hist"], x["radar"], x["cam_maps"], x["uv"], x["valid"], BH, BW)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


def test_layer_with_zero_ffn_is_ln_of_q_rend():
    layer = make_layer(13)
    x = layer_inputs(14)
    with torch.no_grad():
        layer.ffn.net[3].weight.zero_()
        layer.ffn.net[3].bias.zero_()
    out = run_layer(layer, x)
    q_pre = tsa_ref(layer.tsa, x["q"], x["pos"], x["hist"], x["radar"], BH, BW)
    innov = {"cam": sca_ref(layer.sca, q_pre, x["cam_maps"], x["uv"], x["valid"]),
             "rad": rca_ref(layer.rca, q_pre, x["radar"], BH, BW)}
    q_rend = layer.mig(q_pre, innov)
    torch.testing.assert_close(out, layer_norm(q_rend, layer.norm), rtol=1e-10, atol=1e-10)


# --------------------------------------------------------------------------- the backbone over history

def backbone_cfg():
    return CRISPConfig.preset("tiny", pc_range=PC, bev_h=BH, bev_w=BW, dim=16, heads=2, layers=2, ffn_dim=24,
                              mig_groups=4, radar_pfn_dim=6, img_h=IMG_HW[0], img_w=IMG_HW[1], n_cam=3,
                              tsa_points=3, rca_points=2, radar_max_points=4, history=2, dropout=0.3)


def backbone_batch(seed, B=2, T=3):
    g = torch.Generator().manual_seed(seed)
    steps = [torch.eye(4, dtype=DT), se2(0.2, 3.0, 0.8), se2(-0.35, 1.5, -2.0)]   # differs per step
    return {"images": rand(g, B, T, 3, 3, *IMG_HW),
            "lidar2img": cameras(B)[:, None].expand(-1, T, -1, -1, -1).clone(),
            "ego_state": rand(g, B, T, 5),
            "hist_cur_to_prev": torch.stack([torch.stack(steps)] * B).clone(),
            "radar": [[radar_cloud(g, 30) for _ in range(T)] for _ in range(B)], "img_shape": IMG_HW}


def backbone_ref(model, batch):
    cfg, enc = model.cfg, model.encoder
    H, W, C = cfg.bev_h, cfg.bev_w, cfg.dim
    P_bev = learned_pos_ref(enc.row_embed, enc.col_embed)                    # (1, N, C)
    pos_map = P_bev[0].T.reshape(1, C, H, W)
    pts = torch.cat([torch.stack([cell_centres(cfg.pc_range, H, W)] * cfg.n_heights, 1),
                     enc.ref_3d[..., 2:]], -1)                               # heights: bev.py's (tested elsewhere)
    bev = None
    for i in range(batch["images"].shape[1]):
        feats = model.image_features(batch["images"][:, i])                  # not an equation
        radar = radar_encoder_ref(model.radar_encoder, [r[i] for r in batch["radar"]], batch["ego_state"][:, i],
                                  pos_map).flatten(2).transpose(1, 2)
        q = enc.bev_embedding.weight[None] + ego_mlp_ref(enc.ego_mlp, batch["ego_state"][:, i])[:, None]   # Q^(0)
        uv, valid = project_ref(pts, batch["lidar2img"][:, i], IMG_HW)
        hist = None if bev is None else ego_align_ref(bev, batch["hist_cur_to_prev"][:, i], cfg.pc_range) \
            .flatten(2).transpose(1, 2)
        for layer in enc.layers:
            q = layer_ref(layer, q, P_bev, hist, radar, feats, uv, valid, H, W)
        bev = q.transpose(1, 2).reshape(-1, C, H, W)
    return bev


def test_backbone_matches_naive_reference_over_history():
    """Three frames, ego motion different at each step (rotation + translation): each frame's
    B^fused is warped by that step's motion into the next frame's TSA."""
    torch.manual_seed(0)
    model = randomize(CRISP(backbone_cfg(), with_decoder=False).double(), 15).eval()
    batch = backbone_batch(16)
    with torch.no_grad():
        out = model.backbone(batch)
        ref = backbone_ref(model, batch)
    torch.testing.assert_close(out, ref, rtol=1e-9, atol=1e-9)
