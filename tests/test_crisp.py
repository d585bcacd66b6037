"""Tests of the CRISP model (bev.py, radar.py, crisp.py) and of train.py: `python -m pytest -q` runs
these and the other test_*.py files (about 20 s on 2 CPU cores).

Every test checks a property the paper's equations or the conventions imply, or agreement with an
independent reference (naive loops here or in naive.py, brute force, hand-computed values)."""
import itertools
import math
import os
import socket
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings, strategies as st

import backbone
import bev
import bev_fast
import train as train_mod
from bev import (ModalityInnovationGate, SpatialCrossAttention, TemporalSelfAttention, bev_ref_points,
                 ego_align, flatten_levels, pillar_points, project_to_cameras)
from bev_fast import FastSpatialCrossAttention
from cli import RunConfig
from crisp import CRISP, CRISPConfig, param_count
from data import SceneConfig, SyntheticScenes, collate
from naive import camera, ms_deform_attn_ref, se2
from radar import RadarEncoder, pillarize


# ---- model: deformable attention, ego alignment, SCA, MIG, TSA, radar encoder, CRISP ----
# ---- ms_deform_attn, plain (bev.py) and fast (bev_fast.py): against the naive per-level, per-head reference ----
CORES = [bev.ms_deform_attn, bev_fast.ms_deform_attn]

def random_msda(seed, dtype=torch.float64, B=2, Nq=5, heads=2, d=3, P=3, shapes=((4, 6), (3, 2))):
    g = torch.Generator().manual_seed(seed)
    shapes = torch.tensor(shapes)
    S = int((shapes[:, 0] * shapes[:, 1]).sum())
    value = torch.randn(B, S, heads, d, generator=g, dtype=dtype)
    loc = torch.rand(B, Nq, heads, len(shapes), P, 2, generator=g, dtype=dtype) * 1.4 - 0.2  # some outside
    attn = torch.rand(B, Nq, heads, len(shapes), P, generator=g, dtype=dtype)
    return value, shapes, loc, attn


@pytest.mark.parametrize("ms_deform_attn", CORES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ms_deform_attn_matches_naive_reference(seed, ms_deform_attn):
    value, shapes, loc, attn = random_msda(seed)
    torch.testing.assert_close(ms_deform_attn(value, shapes, loc, attn),
                               ms_deform_attn_ref(value, shapes, loc, attn), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("ms_deform_attn", CORES)
def test_ms_deform_attn_gradcheck(ms_deform_attn):
    value, shapes, loc, attn = random_msda(3, B=1, Nq=2, heads=2, d=2, P=2, shapes=((3, 4), (2, 2)))
    # keep sampling points away from pixel-centre kinks where bilinear is not differentiable
    loc = (loc * 0.9 + 0.013).requires_grad_()
    assert torch.autograd.gradcheck(ms_deform_attn, (value.requires_grad_(), shapes, loc, attn.requires_grad_()))


@pytest.mark.parametrize("ms_deform_attn", CORES)
def test_ms_deform_attn_rejects_bad_shapes(ms_deform_attn):
    value, shapes, loc, attn = random_msda(0)
    with pytest.raises(ValueError, match="sum"):
        ms_deform_attn(value[:, :-1], shapes, loc, attn)


# ---- ego_align (Eq. 2): the grid convention of bev.py ----
@settings(max_examples=20, deadline=None)
@given(st.integers(4, 12), st.integers(4, 12))
def test_ego_align_identity(H, W):
    prev = torch.randn(2, 3, H, W)
    pc = [-W, -H, -3, W, H, 3]                      # 2 m cells
    torch.testing.assert_close(ego_align(prev, torch.stack([se2(0, 0, 0)] * 2), pc), prev)


@settings(max_examples=25, deadline=None)
@given(st.integers(6, 14), st.integers(6, 14), st.integers(-3, 3), st.integers(-3, 3), st.data())
def test_ego_align_translation_moves_cells(H, W, kx, ky, data):
    cell = 2.0
    pc = [-W * cell / 2, -H * cell / 2, -3, W * cell / 2, H * cell / 2, 3]
    h0 = data.draw(st.integers(max(0, ky), min(H, H + ky) - 1))
    w0 = data.draw(st.integers(max(0, kx), min(W, W + kx) - 1))
    prev = torch.zeros(1, 1, H, W)
    prev[0, 0, h0, w0] = 1
    # the ego moved by (kx, ky) cells: a point of the current frame sits (kx, ky) cells further on
    # in the previous frame, so the world stays put and the one-hot moves back by (kx, ky) cells
    out = ego_align(prev, se2(0, kx * cell, ky * cell)[None], pc)
    expect = torch.zeros_like(prev)
    expect[0, 0, h0 - ky, w0 - kx] = 1
    torch.testing.assert_close(out, expect, atol=1e-6, rtol=0)


@settings(max_examples=15, deadline=None)
@given(st.integers(3, 12))
def test_ego_align_90_degree_yaw_is_rot90(n):
    prev = torch.randn(1, 2, n, n)
    pc = [-n, -n, -3, n, n, 3]
    # cur_to_prev rotates by +90 deg: current (x, y) reads previous (-y, x)
    out = ego_align(prev, se2(math.pi / 2, 0, 0)[None], pc)
    torch.testing.assert_close(out, torch.rot90(prev, 1, dims=(2, 3)), atol=1e-5, rtol=0)


def test_ego_align_no_history_is_zero():
    prev = torch.ones(1, 1, 8, 8)
    out = ego_align(prev, se2(0, 100.0, 0)[None], [-8, -8, -3, 8, 8, 3])
    assert out.abs().max() == 0


# ---- SCA (Eq. 1, 11) ----
def front_camera(yaw=0.0, height=1.6):
    """lidar2img (float32) of a pinhole f = 50, (c_x, c_y) = (48, 24) at (0, 0, height) looking along `yaw`."""
    return camera(yaw, 50.0, 50.0, 48.0, 24.0, height).float()


def test_projection_lands_at_hand_computed_pixel():
    l2i = front_camera()[None, None]                                        # (1, 1, 4, 4)
    pts = torch.tensor([[[10.0, 0.0, 1.6]], [[10.0, 2.0, 0.0]], [[-5.0, 0.0, 1.0]]])  # (3, 1, 3)
    uv, valid = project_to_cameras(pts, l2i, (48, 96))
    # point 2: 2 m left (u decreases by f * 2 / 10), 1.6 m below the camera (v increases by f * 1.6 / 10)
    expect = torch.tensor([[48.0 / 96, 24.0 / 48], [(48 - 50 * 0.2) / 96, (24 + 50 * 0.16) / 48]])
    torch.testing.assert_close(uv[0, 0, :2, 0], expect)
    assert valid[0, 0, :2, 0].all() and not valid[0, 0, 2, 0]              # behind the camera


def sca_inputs(seed=0, C=16, H=6, W=6):
    g = torch.Generator().manual_seed(seed)
    pc = [-12, -12, -2, 12, 12, 4]
    ref = pillar_points(pc, H, W, 4)
    cams = torch.stack([front_camera(), front_camera(yaw=math.pi)])         # front, back
    # a third camera that sees nothing: its image plane is 1000 m above the ego
    blind = front_camera(height=-1000.0) @ torch.diag(torch.tensor([1.0, 1.0, 1.0, 1.0]))
    l2i = torch.cat([cams, blind[None]])[None]                              # (1, 3, 4, 4)
    uv, valid = project_to_cameras(ref, l2i, (48, 96))
    feats = [torch.randn(1, 3, C, 12, 24, generator=g), torch.randn(1, 3, C, 6, 12, generator=g)]
    q = torch.randn(1, H * W, C, generator=g)
    return q, feats, uv, valid, l2i


def cam_levels(feats):
    """Image levels (B, N_cam, C, H_l, W_l) -> SCA's flattened value, as BEVEncoder passes it."""
    return flatten_levels([f.flatten(0, 1) for f in feats])


@pytest.mark.parametrize("SCA", [SpatialCrossAttention, FastSpatialCrossAttention])
def test_sca_blind_camera_contributes_nothing_and_no_nan(SCA):
    torch.manual_seed(0)
    sca = SCA(16, heads=2, levels=2, points=4, n_heights=4).eval()
    q, feats, uv, valid, _ = sca_inputs()
    assert not valid[0, 2].any() and valid[0, :2].any()
    out = sca(q, cam_levels(feats), uv, valid)
    feats2 = [f.clone() for f in feats]
    for f in feats2:
        f[:, 2] = torch.randn_like(f[:, 2]) * 100                           # change what camera 3 shows
    torch.testing.assert_close(sca(q, cam_levels(feats2), uv, valid), out)
    # dropping the blind camera altogether gives the same result
    torch.testing.assert_close(sca(q, cam_levels([f[:, :2] for f in feats]), uv[:, :2], valid[:, :2]), out)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("SCA", [SpatialCrossAttention, FastSpatialCrossAttention])
def test_sca_query_seen_by_no_camera_gets_zero_innovation(SCA):
    torch.manual_seed(0)
    sca = SCA(16, heads=2, levels=2, points=4, n_heights=4).eval()
    q, feats, uv, valid, _ = sca_inputs()
    valid = valid.clone()
    valid[:, :, 0] = False                                                  # query 0 hits no view
    out = sca(q, cam_levels(feats), uv, valid)
    torch.testing.assert_close(out[0, 0], sca.output_proj.bias)             # W_cam @ 0 + b
    assert torch.isfinite(out).all()


# ---- MIG (Eq. 13-14) and the temporal gate (Eq. 8-9) ----
def test_mig_gates_shut_returns_input_exactly():
    mig = ModalityInnovationGate(16, groups=4)
    q = torch.randn(2, 9, 16)
    innov = {"cam": torch.randn(2, 9, 16), "rad": torch.randn(2, 9, 16)}
    shut = {m: torch.zeros(2, 9, 16) for m in innov}
    assert torch.equal(mig(q, innov, gates=shut), q)
    # forcing phi's output to -inf-like values closes the gates through the real path too
    for m in mig.phi.values():
        torch.nn.init.zeros_(m[-1].weight)
        torch.nn.init.constant_(m[-1].bias, -1e4)
    assert torch.equal(mig(q, innov), q)


def test_mig_gates_are_groupwise_and_independent():
    mig = ModalityInnovationGate(16, groups=4)
    g = mig.gates(torch.randn(2, 5, 16))
    for m in ("cam", "rad"):
        assert torch.equal(g[m].view(2, 5, 4, 4), g[m].view(2, 5, 4, 4)[..., :1].expand(-1, -1, -1, 4))
    # independent sigmoids (not a softmax) are pinned by value in test_equations.py::test_mig_closed_forms


def test_temporal_gate_at_half_equals_plain_average():
    torch.manual_seed(0)
    gated = TemporalSelfAttention(16, heads=2, points=2, dropout=0.0, radar_prime=True, temporal_gate=True)
    plain = TemporalSelfAttention(16, heads=2, points=2, dropout=0.0, radar_prime=True, temporal_gate=False)
    plain.load_state_dict({k: v for k, v in gated.state_dict().items() if "temporal_gate_mlp" not in k})
    torch.nn.init.zeros_(gated.temporal_gate_mlp[-1].weight)
    torch.nn.init.zeros_(gated.temporal_gate_mlp[-1].bias)                  # sigmoid(0) = 0.5
    H = W = 4
    args = (torch.randn(2, 16, 16), torch.randn(1, 16, 16), torch.randn(2, 16, 16), torch.randn(2, 16, 16),
            (H, W), bev_ref_points(H, W))
    with torch.no_grad():
        for p in gated.sampling_offsets.parameters():
            p.add_(torch.randn_like(p) * 0.1)                               # non-trivial sampling
        plain.sampling_offsets.load_state_dict(gated.sampling_offsets.state_dict())
    torch.testing.assert_close(gated(*args), plain(*args))


def test_radar_priming_with_closed_gate_is_standard_tsa():
    torch.manual_seed(0)
    primed = TemporalSelfAttention(16, heads=2, points=2, dropout=0.0, radar_prime=True, temporal_gate=False)
    std = TemporalSelfAttention(16, heads=2, points=2, dropout=0.0, radar_prime=False, temporal_gate=False)
    std.load_state_dict({k: v for k, v in primed.state_dict().items() if not k.startswith("radar_")})
    torch.nn.init.zeros_(primed.radar_gate.weight)
    torch.nn.init.constant_(primed.radar_gate.bias, -1e4)                   # g_q = 0 (Eq. 5-6)
    args = (torch.randn(1, 16, 16), torch.randn(1, 16, 16), torch.randn(1, 16, 16), torch.randn(1, 16, 16),
            (4, 4), bev_ref_points(4, 4))
    torch.testing.assert_close(primed(*args), std(*args))


# ---- radar encoder (Eq. 3-4) ----
PC_SMALL = [-8.0, -8.0, -2.0, 8.0, 8.0, 4.0]


def radar_points(n, seed):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 7, generator=g)
    p[:, :2] = p[:, :2] * 18 - 9                                             # some outside the range
    p[:, 2] = p[:, 2] * 2
    return p


def test_radar_encoder_zero_points_gives_valid_output():
    enc = RadarEncoder(16, PC_SMALL, (8, 8), pfn_dim=8)
    for mode in (enc.train, enc.eval):
        mode()
        out = enc([torch.zeros(0, 7), torch.zeros(0, 7)], torch.zeros(2, 5), torch.zeros(1, 16, 8, 8))
        assert out.shape == (2, 16, 8, 8) and torch.isfinite(out).all()


@pytest.mark.parametrize("train", [True, False])
def test_radar_encoder_invariant_to_point_order(train):
    torch.manual_seed(0)
    enc = RadarEncoder(16, PC_SMALL, (8, 8), pfn_dim=8, max_points=3).train(train)
    pts = [radar_points(80, 1), radar_points(30, 2)]                        # overflowing pillars too
    args = (torch.randn(2, 5), torch.randn(1, 16, 8, 8))
    out = enc(pts, *args)
    perm = [p[torch.randperm(len(p))] for p in pts]
    torch.testing.assert_close(enc(perm, *args), out, atol=1e-5, rtol=1e-5)


def test_pillarize_drops_out_of_range_and_rejects_nan():
    pts = torch.tensor([[0.1, 0.1, 0.0, 1, 0, 0, 0], [100.0, 0, 0, 1, 0, 0, 0], [0.2, 0.3, 0.5, 1, 0, 0, 0.1]])
    g = pillarize([pts], PC_SMALL, (8, 8))
    assert g["n_dropped_range"] == 1 and len(g["feats"]) == 2 and len(g["cells"]) == 1
    # decoration: offsets to the pillar mean sum to zero, offsets to the centre are exact
    torch.testing.assert_close(g["feats"][:, 7:10].sum(0), torch.zeros(3))
    torch.testing.assert_close(g["feats"][:, 10:12], g["feats"][:, :2] - 1.0)  # cell (4, 4) centre (1, 1)
    bad = pts.clone()
    bad[0, 4] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        pillarize([bad], PC_SMALL, (8, 8))
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        pillarize([pts[:, :5]], PC_SMALL, (8, 8))


def test_ego_awareness_shifts_features_by_mlp_of_ego_state():
    torch.manual_seed(0)
    enc = RadarEncoder(16, PC_SMALL, (8, 8), pfn_dim=8, calibrate=False).eval()
    pts = [radar_points(20, 3)]
    c1, c2 = torch.zeros(1, 5), torch.tensor([[8.0, 0, 0, 0.3, 0.05]])
    diff = enc(pts, c2) - enc(pts, c1)                                      # Eq. (3): a broadcast bias
    expect = (enc.ego_mlp(c2) - enc.ego_mlp(c1))[:, :, None, None].expand_as(diff)
    torch.testing.assert_close(diff, expect, atol=1e-5, rtol=1e-5)


# ---- the full model ----
def small_cfg(**kw):
    base = dict(bev_h=8, bev_w=8, dim=16, heads=2, layers=2, ffn_dim=32, mig_groups=2, latent_bins=4,
                occ_bins=4, radar_pfn_dim=8, img_h=16, img_w=32, n_cam=2, n_future=1, w_tau=[1.0, 1.0],
                n_future_eval=2, dropout=0.0)
    base.update(kw)
    return CRISPConfig.preset("tiny", **base)


_BATCHES = {}


def small_batch(cfg, B=2, seed=5):
    key = (cfg.img_h, cfg.img_w, cfg.n_cam, cfg.history, B, seed)
    if key not in _BATCHES:
        sc = SceneConfig(pc_range=tuple(cfg.pc_range), history=cfg.history, n_future=cfg.n_future_eval,
                         n_cam=cfg.n_cam, img_hw=(cfg.img_h, cfg.img_w), n_sweeps=cfg.n_sweeps,
                         lidar_n_azimuth=90, lidar_n_beams=8)
        ds = SyntheticScenes(sc, seed, B)
        _BATCHES[key] = collate([ds[i] for i in range(B)])
    return _BATCHES[key]


SWITCHES = [dict(modality=m, rendering=r, fusion=f, radar_prime=rp, temporal_gate=tg, ego_aware=ea, calibrate=ca)
            for m, r, f, rp, tg, ea, ca in itertools.product(
                ("camera_radar", "camera"), ("multimodal", "latent"), ("innovation", "scalar", "full"),
                (True, False), (True, False), (True, False), (True, False))
            if (m == "camera_radar" or (rp, ea, ca) == (False, False, False)) and (r == "multimodal" or f == "innovation")]


def test_every_switch_combination_runs_forward_and_backward():
    """Smoke test only (finite loss and gradients for every switch); the formulas are pinned by value in
    test_equations.py."""
    batch = small_batch(small_cfg())
    for sw in SWITCHES:
        torch.manual_seed(0)
        model = CRISP(small_cfg(**sw))
        out = model(batch)
        assert torch.isfinite(out["loss"]), sw
        out["loss"].backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads), sw


def test_backbone_never_reads_lidar():
    """Smoke test: no LiDAR key is needed; the backbone's values are pinned in test_equations.py."""
    cfg = small_cfg()
    batch = {k: v for k, v in small_batch(cfg).items() if not k.startswith("lidar_")}
    bev = CRISP(cfg).eval().backbone(batch)
    assert bev.shape == (2, cfg.dim, cfg.bev_h, cfg.bev_w) and torch.isfinite(bev).all()


def test_loss_falls_when_overfitting_one_batch():
    torch.manual_seed(0)
    cfg = small_cfg()
    batch = small_batch(cfg)
    model = CRISP(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        out = model(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    assert losses[-1] < 0.7 * losses[0], losses


def test_forecast_reads_each_frames_volume_along_its_own_rays():
    """Hand-made volumes: frame tau holds a wall (one column of voxels, all y and z) at x = X_tau,
    a different column per tau; origins and ray directions differ per frame. Each forecast point
    must lie on its query ray and on that frame's wall (within half a voxel step of the wall's
    centre plane), so a volume or origin of the wrong frame fails."""
    cfg = small_cfg()
    x0, y0, z0, x1, y1, z1 = cfg.pc_range
    Z, H, W = 6, 16, 20                                                      # voxels 2.56 x 3.2 x 1 m
    dx, dy, dz = (x1 - x0) / W, (y1 - y0) / H, (z1 - z0) / Z
    g = torch.Generator().manual_seed(0)
    walls = {1: 13, 2: 16}                                                   # column of the wall per tau
    logits = [torch.full((Z, H, W), -10.0) for _ in range(3)]
    for tau, w in walls.items():
        logits[tau][:, :, w] = 10.0
    origins = torch.tensor([[0.0, 0.0, 1.8], [0.7, -0.4, 1.6], [-1.1, 0.9, 2.0]])   # (T_f + 1, 3)
    points = []
    for tau in range(3):
        u = torch.stack([torch.rand(200, generator=g) * 0.5 + 0.5, torch.rand(200, generator=g) - 0.5,
                         (torch.rand(200, generator=g) - 0.5) * 0.2], -1)
        points.append(origins[tau] + u * (torch.rand(200, 1, generator=g) * 20 + 1))
    batch = {"lidar_points": [points], "lidar_origin": origins[None], "images": torch.zeros(1, 1)}   # B = 1; logits given
    fc = CRISP(cfg).eval().forecast(batch, 2, logits=[lg[None] for lg in logits])
    assert len(fc) == 1 and len(fc[0]) == 2
    for tau, w in walls.items():
        o, d, p = origins[tau], points[tau] - origins[tau], fc[0][tau - 1]
        assert p.shape == d.shape
        u = d / d.norm(dim=-1, keepdim=True)
        X = x0 + (w + 0.5) * dx
        hit = o + u * ((X - o[0]) / u[:, :1])                                # where the ray meets the wall
        inner = (hit[:, 1] > y0 + dy) & (hit[:, 1] < y1 - dy) & (hit[:, 2] > z0 + dz / 2) & (hit[:, 2] < z1 - dz / 2)
        assert inner.sum() > 50
        torch.testing.assert_close(F.cosine_similarity(p - o, d, dim=-1), torch.ones(len(d)), atol=1e-5, rtol=0)
        step = min(dx, dy, dz)                                               # ray_depths' default step
        assert ((p[inner, 0] - X).abs() <= step / 2 * u[inner, 0] + 1e-4).all()


def test_backbone_state_dict_has_no_decoder_weights():
    model = CRISP(small_cfg())
    sd = model.backbone_state_dict()
    assert sd and not any(k.startswith("decoder.") for k in sd)
    assert {k for k in model.state_dict() if not k.startswith("decoder.")} == set(sd)


def test_wrong_input_shapes_raise_value_error_naming_the_shape():
    cfg = small_cfg()
    batch = small_batch(cfg)
    model = CRISP(cfg)
    with pytest.raises(ValueError, match=r"images: expected shape \(B, T_in, 2, 3, H_img, W_img\)"):
        model.backbone(dict(batch, images=batch["images"][:, :, :1]))
    with pytest.raises(ValueError, match=r"lidar2img: expected shape \(2, 2, 2, 4, 4\)"):
        model.backbone(dict(batch, lidar2img=batch["lidar2img"][..., :3, :]))
    bad_radar = [[r[:, :5] for r in rs] for rs in batch["radar"]]
    with pytest.raises(ValueError, match=r"expected shape \(N, 7\)"):
        model.backbone(dict(batch, radar=bad_radar))
    with pytest.raises(ValueError, match=r"fut_cur_to_prev: expected shape"):
        model.decoder(torch.zeros(2, cfg.dim, 8, 8), batch["fut_cur_to_prev"][:, :0], 1)
    with pytest.raises(ValueError, match="w_tau"):
        small_cfg(n_future=2, w_tau=[1.0])


def test_paper_preset_builds_with_the_papers_numbers():
    cfg = CRISPConfig.preset("paper")
    assert (cfg.dim, cfg.bev_h, cfg.bev_w, cfg.layers, cfg.heads, cfg.n_heights, cfg.n_sweeps, cfg.mig_groups,
            cfg.occ_bins, cfg.dec_layers, cfg.n_future, cfg.n_future_eval) == (256, 200, 200, 6, 8, 4, 6, 8, 16, 3, 3, 6)
    model = CRISP(cfg)
    assert len(model.encoder.layers) == 6 and len(model.decoder.layers) == 3
    counts = expected_param_counts(cfg)
    for name in ("img_encoder", "radar_encoder", "encoder"):
        assert param_count(getattr(model, name)) == counts[name], name
    layer = model.encoder.layers[0]
    for name in ("tsa", "sca", "rca", "mig", "ffn"):
        assert param_count(getattr(layer, name)) == counts[name], name


def expected_param_counts(cfg):
    """Parameter counts by formula, from the paper's configuration and the published layer shapes."""
    C, h, F, G = cfg.dim, cfg.heads, cfg.ffn_dim, cfg.mig_groups
    lin = lambda i, o, bias=True: i * o + (o if bias else 0)
    da = lambda levels, points: lin(C, h * levels * points * 2) + lin(C, h * levels * points) + lin(C, C)
    c = {"tsa": 2 * lin(C, C) + 2 * lin(C, C)                                # Linear_r, Linear_q, phi_temp
                + lin(2 * C, 2 * h * cfg.tsa_points * 2) + lin(2 * C, 2 * h * cfg.tsa_points)
                + 2 * lin(C, C) + 2 * C,                                     # value, Linear_o, LN
         "sca": da(cfg.n_levels, cfg.sca_points) + lin(C, C),
         "rca": da(1, cfg.rca_points) + lin(C, C),
         "mig": 2 * (lin(C, C // 4) + lin(C // 4, G)),
         "ffn": lin(C, F) + lin(F, C)}
    layer = sum(c.values()) + 2 * C
    c["encoder"] = (cfg.layers * layer + cfg.bev_h * cfg.bev_w * C + cfg.bev_h * (C // 2) + cfg.bev_w * (C - C // 2)
                    + lin(5, C) + lin(C, C) + 2 * C)                         # BEVFormer's ego MLP + LN
    p = cfg.radar_pfn_dim
    c["radar_encoder"] = (lin(13, p, False) + 2 * p + 9 * p * C + 2 * C + 9 * C * C + 2 * C   # PFN, BEV net
                          + lin(5, C) + lin(C, C)                            # Eq. (3) MLP
                          + lin(C, C // 4) + 9 * (C // 4 + C) * C + C + lin(C, C))   # Eq. (4) Proj, psi
    # ResNet-101 without its fc: torchvision's 44,549,160 - 2,049,000; FPN on C3-C5 + one extra level
    c["img_encoder"] = 44_549_160 - 2_049_000 + sum(lin(k, C) for k in (512, 1024, 2048)) + 4 * lin(9 * C, C)
    if cfg.img_dcn:    # DCNv2 in stages 3-4: a 3x3 conv per block predicting 2 offsets + 1 mask per tap
        c["img_encoder"] += 23 * lin(9 * 256, 27) + 3 * lin(9 * 512, 27)
    return c


# ---- train.py: command line, determinism, resume, DDP ----
SMALL_FLAGS = ["--bev_h", "8", "--bev_w", "8", "--dim", "16", "--heads", "2", "--layers", "1", "--ffn_dim", "32",
               "--mig_groups", "2", "--latent_bins", "4", "--occ_bins", "4", "--radar_pfn_dim", "8", "--img_h", "16",
               "--img_w", "32", "--n_cam", "2", "--n_future", "1", "--n_future_eval", "2", "--train_scenes", "3",
               "--steps", "4", "--batch_size", "2", "--camera_baseline", "false", "--log_every", "1",
               "--evaluate", "false", "--warmup", "2"]


def run_history(out_dir, *extra):
    train_mod.main(["--tiny", *SMALL_FLAGS, "--out_dir", str(out_dir), *extra])
    return torch.load(os.path.join(out_dir, "ckpt.pt"), weights_only=True)


def test_cli_overrides_presets_and_rejects_unknown_flags():
    preset, over, tc = train_mod.parse_args(["--ablation", "--bev_h", "40", "--temporal_gate", "false",
                                             "--n_future", "2", "--steps", "7"])
    cfg = CRISPConfig.preset(preset, **over)
    assert (preset, cfg.bev_h, cfg.temporal_gate, cfg.w_tau, tc.run.steps) == ("ablation", 40, False, [1.0] * 3, 7)
    assert cfg.layers == 3 and cfg.n_levels == 1                             # the ablation preset
    with pytest.raises(SystemExit):
        train_mod.parse_args(["--tiny", "--no_such_flag", "1"])
    with pytest.raises(SystemExit):
        train_mod.parse_args(["--tiny", "--temporal_gate", "maybe"])


def test_same_seed_same_losses_and_resume_matches_uninterrupted_run(tmp_path):
    full = run_history(tmp_path / "full")
    again = run_history(tmp_path / "again")
    assert [h["loss"] for h in full["history"]] == [h["loss"] for h in again["history"]]
    assert len(full["history"]) == 4 and full["step"] == 4
    run_history(tmp_path / "cut", "--stop_at", "2")
    cut = torch.load(tmp_path / "cut" / "ckpt.pt", weights_only=True)
    assert cut["step"] == 2 and len(cut["history"]) == 2
    resumed = run_history(tmp_path / "cut", "--resume", "true")
    assert resumed["history"] == full["history"]
    for k, v in full["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    assert not os.path.exists(tmp_path / "cut" / "ckpt.pt.tmp")               # atomic save cleaned up


def test_torchrun_two_ranks_match_one_process(tmp_path):
    """2 gloo ranks x 1 sample == 1 process x 2 samples: same global-batch losses (BatchNorm included).
    Dropout is off: its masks come from each rank's own random stream."""
    one = run_history(tmp_path / "one", "--steps", "2", "--dropout", "0")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with socket.socket() as sock:                                          # a free port: parallel runs collide
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={port}",
           "train.py", "--tiny", *SMALL_FLAGS, "--steps", "2", "--dropout", "0", "--out_dir", str(tmp_path / "two")]
    proc = subprocess.run(cmd, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = torch.load(tmp_path / "two" / "ckpt.pt", weights_only=True)
    for h1, h2 in zip(one["history"], two["history"]):
        for k in h1:
            assert h1[k] == pytest.approx(h2[k], rel=1e-4, abs=1e-5), k
    for k, v in one["model"].items():
        if v.is_floating_point():
            torch.testing.assert_close(two["model"][k], v, rtol=1e-3, atol=1e-4, msg=k)


def test_img_ckpt_loads_torchvision_style_resnet_weights_by_name(tmp_path):
    from crisp import ResNetFPN
    src = ResNetFPN(16, depth=50, n_levels=4)
    resnet = {f"backbone.{k}": v for k, v in src.state_dict().items() if not k.startswith("fpn_")}
    torch.save({"state_dict": {**resnet, "backbone.fc.weight": torch.zeros(1000, 2048)}}, tmp_path / "r50.pth")
    dst = ResNetFPN(16, depth=50, n_levels=4)
    report = backbone.load_image_backbone(dst, str(tmp_path / "r50.pth"), "pytorch")
    assert report["loaded"] == len(resnet) and report["unexpected"] == ["fc.weight"]
    assert report["missing"] and all(k.startswith("fpn_") for k in report["missing"])
    for k, v in src.state_dict().items():
        if not k.startswith("fpn_"):                                        # every ResNet tensor, by name
            assert torch.equal(dst.state_dict()[k], v), k


def test_grad_checkpoint_gives_the_plain_steps_gradients(backbone="tiny"):
    """--grad_checkpoint (BEVFormer's with_cp) recomputes the image backbone blocks, the encoder layers and
    the decoder layers in backward: same loss and gradients (float64, dropout on: the RNG state is replayed), fewer saved
    activations. Camera-only: radar.py's pillarisation computes in float32."""
    kw = dict(img_backbone=backbone, dropout=0.1, history=1, history_grad=True, modality="camera",
              radar_prime=False, ego_aware=False, calibrate=False)
    cfg = small_cfg(**kw)
    batch = {k: v.double() if torch.is_tensor(v) and v.is_floating_point() else v
             for k, v in small_batch(cfg).items()}
    batch["lidar_points"] = [[p.double() for p in ps] for ps in batch["lidar_points"]]
    results = []
    for cp in (False, True):
        torch.manual_seed(0)
        model = CRISP(small_cfg(**kw, grad_checkpoint=cp)).double().train()
        saved = []
        torch.manual_seed(1)
        with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.numel()) or t, lambda t: t):
            out = model(batch)
        out["loss"].backward()
        results.append((out["loss"].detach(), {n: p.grad for n, p in model.named_parameters()}, sum(saved)))
    (l0, g0, s0), (l1, g1, s1) = results
    assert torch.allclose(l0, l1, rtol=1e-12, atol=1e-12)
    assert g0.keys() == g1.keys()
    for n in g0:
        assert (g0[n] is None) == (g1[n] is None), n
        if g0[n] is not None:
            assert torch.allclose(g0[n], g1[n], rtol=1e-9, atol=1e-12), n
    assert s1 < 0.7 * s0, (s0, s1)                                           # the activations are not kept


def test_grad_checkpoint_covers_every_resnet_block_and_decoder_layer():
    """with_cp as mmdet: each bottleneck block (not a whole stage) and each decoder layer application is
    a checkpoint of its own, so the backward recomputes one block at a time."""
    import torch.utils.checkpoint as cp_mod
    cfg = small_cfg(img_backbone="resnet50", img_out_indices=[2, 3], img_h=64, img_w=64, grad_checkpoint=True,
                    modality="camera", radar_prime=False, ego_aware=False, calibrate=False)
    model = CRISP(cfg).train()
    calls, real = [], cp_mod.checkpoint
    def spy(fn, *a, **k):
        calls.append(fn)
        return real(fn, *a, **k)
    cp_mod.checkpoint = spy
    try:
        model(small_batch(cfg))["loss"].backward()
    finally:
        cp_mod.checkpoint = real
    blocks = [b for i in range(4) for b in getattr(model.img_encoder, f"layer{i + 1}")]
    assert all(b in calls for b in blocks)
    assert not any(getattr(model.img_encoder, f"layer{i + 1}") in calls for i in range(4))   # not per stage
    assert sum(c in list(model.decoder.layers) for c in calls) == cfg.dec_layers * cfg.n_future
    assert sum(c in list(model.encoder.layers) for c in calls) == cfg.layers


def test_grad_checkpoint_of_the_resnet_stages_gives_the_same_gradients():
    from crisp import ResNetFPN
    torch.manual_seed(0)
    plain = ResNetFPN(16, depth=50, n_levels=4).double().train()
    cp = ResNetFPN(16, depth=50, n_levels=4).double().train()
    cp.load_state_dict(plain.state_dict())
    cp.grad_checkpoint = True
    x = torch.randn(1, 3, 64, 64, dtype=torch.float64)
    with torch.no_grad():
        w = [torch.randn(o.shape, dtype=torch.float64) for o in plain(x)]
    grads = []
    for net in (plain, cp):
        sum((o * wi).sum() for o, wi in zip(net(x), w)).backward()
        grads.append({n: p.grad for n, p in net.named_parameters()})
    for n in grads[0]:
        assert torch.allclose(grads[0][n], grads[1][n], rtol=1e-9, atol=1e-12), n


def test_models_trained_side_by_side_in_processes_equal_those_trained_in_turn(tmp_path):
    """train_models with --procs 2 (forked processes, 1 thread each) gives the same checkpoints as
    training the CRISP and camera-only models one after the other in this process at 1 thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        hist = {}
        for procs in ("1", "2"):
            out = tmp_path / procs
            train_mod.main(["--tiny", *SMALL_FLAGS, "--out_dir", str(out), "--camera_baseline", "true",
                            "--procs", procs])
            hist[procs] = [torch.load(out / f, weights_only=True) for f in ("ckpt.pt", "ckpt_camera.pt")]
    finally:
        torch.set_num_threads(threads)
    for seq, par in zip(hist["1"], hist["2"]):
        assert seq["history"] == par["history"]
        for k, v in seq["model"].items():
            assert torch.equal(v, par["model"][k]), k
    assert hist["1"][0]["history"] != hist["1"][1]["history"]                # two different models


def test_prebuilt_training_targets_give_the_same_losses():
    """train.py's TrainCollate builds the thinned LiDAR and occupancy targets once per sample; the loss
    terms equal those of building them in the step. A batch built for another grid is not used."""
    cfg = small_cfg()
    sc = SceneConfig(pc_range=tuple(cfg.pc_range), history=cfg.history, n_future=cfg.n_future_eval,
                     n_cam=cfg.n_cam, img_hw=(cfg.img_h, cfg.img_w), n_sweeps=cfg.n_sweeps,
                     lidar_n_azimuth=90, lidar_n_beams=8)
    samples = [SyntheticScenes(sc, 5, 2)[i] for i in range(2)]
    torch.manual_seed(0)
    model = CRISP(cfg).eval()
    plain = model(collate(samples))
    cached = train_mod.TrainCollate(model)
    first = model(cached(samples))
    assert all("_targets" in s for s in samples)
    again = model(cached(samples))                                           # from the samples' cache
    for k in plain:
        assert torch.equal(plain[k], first[k]) and torch.equal(plain[k], again[k]), k
    other = CRISP(small_cfg(occ_bins=2)).eval()                              # another Z: targets rebuilt
    assert other.target_key() != model.target_key()
    assert torch.equal(other(cached(samples))["loss"], other(collate(samples))["loss"])


def test_rendering_and_evaluation_in_processes_equal_one_process(tmp_path):
    """make_pool and evaluate share their work out to forked processes on a CPU: same samples, same
    per-scene scores in scene order, same figure example, as in one process."""
    from dataclasses import replace as dc_replace
    cfg = small_cfg(n_future_eval=2)
    tc = train_mod.PretrainConfig(run=RunConfig(procs=2, out_dir=str(tmp_path)))   # an empty scene cache
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        one = train_mod.make_pool(cfg, 4, 16, log=lambda *a: None)
        two = train_mod.make_pool(cfg, 4, 16, log=lambda *a: None, tc=tc)
        assert len(two) == 16 and all(torch.equal(a["images"], b["images"]) and
                                      all(torch.equal(p, q) for p, q in zip(a["lidar_points"], b["lidar_points"]))
                                      for a, b in zip(one, two))
        torch.manual_seed(0)
        models = {"a": CRISP(cfg), "b": CRISP(dc_replace(cfg, modality="camera", radar_prime=False, ego_aware=False,
                                                          calibrate=False))}
        r1, e1 = train_mod.evaluate(models, one[:10], cfg, log=lambda *a: None)
        r2, e2 = train_mod.evaluate(models, one[:10], cfg, log=lambda *a: None, procs=2)
    finally:
        torch.set_num_threads(threads)
    assert r1 == r2 and len(r1["a"]["cd_per_scene"][0]) == 10
    assert e1.keys() == e2.keys() and all(torch.equal(p, q) for k in e1 for p, q in zip(e1[k], e2[k]))
