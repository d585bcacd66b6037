"""Tests for the CRISP reference implementation: `python -m pytest -q` (about a minute on 2 CPU cores).

Every test checks a property the paper's equations or the data conventions imply, or agreement
with an independent reference written here (naive loops, brute force, hand-computed values)."""
import functools
from dataclasses import replace
import itertools
import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings, strategies as st

from bev import (ModalityInnovationGate, SpatialCrossAttention, TemporalSelfAttention, bev_ref_points,
                 ego_align, flatten_levels, ms_deform_attn, pillar_points, project_to_cameras)
import nuscenes_data as nus
import train as train_mod
from crisp import CRISP, CRISPConfig, param_count
from data import CLASSES, SceneConfig, SyntheticScenes, cast_rays, collate, ego_pose, pose_matrix, wrap_angle
from detect import (CenterHead, CRISPDetector, REG_DIMS, decode, detection_loss, detection_targets,
                    evaluate_detections, gaussian_radius, train_detector)
from decoder import occupancy_to_points, points_to_occupancy, ray_depths, sample_volume
from losses import (chamfer_distance, crop_to_range, dense_occupancy_loss, occupancy_targets,
                    pretrain_loss, ray_aee, sparse_ray_loss)
from radar import RadarEncoder, pillarize


# ============================================================================================
# model: deformable attention, ego alignment, SCA, MIG, TSA, radar encoder, CRISP
# ============================================================================================
# ---- ms_deform_attn: against a naive per-point bilinear reference (float64) ----
def naive_bilinear(img, x, y):
    """img (d, H, W); (x, y) normalised in [0, 1] with pixel centres at (i + 0.5) / size; zeros outside."""
    d, H, W = img.shape
    px, py = x * W - 0.5, y * H - 0.5
    x0, y0 = math.floor(px), math.floor(py)
    out = torch.zeros(d, dtype=img.dtype)
    for xi, yi in itertools.product((x0, x0 + 1), (y0, y0 + 1)):
        if 0 <= xi < W and 0 <= yi < H:
            out += img[:, yi, xi] * (1 - abs(px - xi)) * (1 - abs(py - yi))
    return out


def naive_ms_deform_attn(value, shapes, loc, attn):
    B, S, heads, d = value.shape
    _, Nq, _, L, P, _ = loc.shape
    starts = [0] + list(itertools.accumulate(int(h) * int(w) for h, w in shapes.tolist()))
    out = torch.zeros(B, Nq, heads, d, dtype=value.dtype)
    for b, q, h, l, p in itertools.product(range(B), range(Nq), range(heads), range(L), range(P)):
        H, W = shapes[l].tolist()
        img = value[b, starts[l]:starts[l + 1], h].T.reshape(d, H, W)
        out[b, q, h] += attn[b, q, h, l, p] * naive_bilinear(img, float(loc[b, q, h, l, p, 0]),
                                                             float(loc[b, q, h, l, p, 1]))
    return out.reshape(B, Nq, heads * d)


def random_msda(seed, dtype=torch.float64, B=2, Nq=5, heads=2, d=3, P=3, shapes=((4, 6), (3, 2))):
    g = torch.Generator().manual_seed(seed)
    shapes = torch.tensor(shapes)
    S = int((shapes[:, 0] * shapes[:, 1]).sum())
    value = torch.randn(B, S, heads, d, generator=g, dtype=dtype)
    loc = torch.rand(B, Nq, heads, len(shapes), P, 2, generator=g, dtype=dtype) * 1.4 - 0.2  # some outside
    attn = torch.rand(B, Nq, heads, len(shapes), P, generator=g, dtype=dtype)
    return value, shapes, loc, attn


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ms_deform_attn_matches_naive_reference(seed):
    value, shapes, loc, attn = random_msda(seed)
    torch.testing.assert_close(ms_deform_attn(value, shapes, loc, attn),
                               naive_ms_deform_attn(value, shapes, loc, attn), rtol=1e-10, atol=1e-10)


def test_ms_deform_attn_gradcheck():
    value, shapes, loc, attn = random_msda(3, B=1, Nq=2, heads=2, d=2, P=2, shapes=((3, 4), (2, 2)))
    # keep sampling points away from pixel-centre kinks where bilinear is not differentiable
    loc = (loc * 0.9 + 0.013).requires_grad_()
    assert torch.autograd.gradcheck(ms_deform_attn, (value.requires_grad_(), shapes, loc, attn.requires_grad_()))


def test_ms_deform_attn_rejects_bad_shapes():
    value, shapes, loc, attn = random_msda(0)
    with pytest.raises(ValueError, match="sum"):
        ms_deform_attn(value[:, :-1], shapes, loc, attn)


# ---- ego_align (Eq. 2): the grid convention of bev.py ----
def se2(yaw, tx, ty, B=1):
    T = torch.eye(4).repeat(B, 1, 1)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3] = tx, ty
    return T


@settings(max_examples=20, deadline=None)
@given(st.integers(4, 12), st.integers(4, 12))
def test_ego_align_identity(H, W):
    prev = torch.randn(2, 3, H, W)
    pc = [-W, -H, -3, W, H, 3]                      # 2 m cells
    torch.testing.assert_close(ego_align(prev, se2(0, 0, 0, 2), pc), prev)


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
    out = ego_align(prev, se2(0, kx * cell, ky * cell), pc)
    expect = torch.zeros_like(prev)
    expect[0, 0, h0 - ky, w0 - kx] = 1
    torch.testing.assert_close(out, expect, atol=1e-6, rtol=0)


@settings(max_examples=15, deadline=None)
@given(st.integers(3, 12))
def test_ego_align_90_degree_yaw_is_rot90(n):
    prev = torch.randn(1, 2, n, n)
    pc = [-n, -n, -3, n, n, 3]
    # cur_to_prev rotates by +90 deg: current (x, y) reads previous (-y, x)
    out = ego_align(prev, se2(math.pi / 2, 0, 0), pc)
    torch.testing.assert_close(out, torch.rot90(prev, 1, dims=(2, 3)), atol=1e-5, rtol=0)


def test_ego_align_no_history_is_zero():
    prev = torch.ones(1, 1, 8, 8)
    out = ego_align(prev, se2(0, 100.0, 0), [-8, -8, -3, 8, 8, 3])
    assert out.abs().max() == 0


# ---- SCA (Eq. 1, 11) ----
def front_camera(f=50.0, cx=48.0, cy=24.0, yaw=0.0, height=1.6):
    """lidar2img of a pinhole camera at (0, 0, height) looking along `yaw` (OpenCV axes)."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = torch.tensor([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]])        # ego -> cam rotation
    E = torch.eye(4)
    E[:3, :3] = R
    E[:3, 3] = -R @ torch.tensor([0.0, 0.0, height])
    K = torch.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = f, f, cx, cy
    return K @ E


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


def test_sca_blind_camera_contributes_nothing_and_no_nan():
    torch.manual_seed(0)
    sca = SpatialCrossAttention(16, heads=2, levels=2, points=4, n_heights=4).eval()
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


def test_sca_query_seen_by_no_camera_gets_zero_innovation():
    torch.manual_seed(0)
    sca = SpatialCrossAttention(16, heads=2, levels=2, points=4, n_heights=4).eval()
    q, feats, uv, valid, _ = sca_inputs()
    valid = valid.clone()
    valid[:, :, 0] = False                                                  # query 0 hits no view
    out = sca(q, cam_levels(feats), uv, valid)
    torch.testing.assert_close(out[0, 0], sca.output_proj.bias)             # W_cam @ 0 + b
    assert torch.isfinite(out).all()


def test_sca_rebatching_equals_dense_mean_over_hit_views():
    """Rebatching is an optimisation: the result equals attending every query to every camera and
    averaging over the hit views."""
    torch.manual_seed(0)
    sca = SpatialCrossAttention(16, heads=2, levels=2, points=4, n_heights=4).eval()
    q, feats, uv, valid, _ = sca_inputs(1)
    out = sca(q, cam_levels(feats), uv, valid)
    hit = valid.any(-1)[0]                                                  # (N_cam, N)
    acc = torch.zeros_like(q)
    for c in range(3):
        value, shapes = flatten_levels([f[:, c] for f in feats])
        acc += sca.attn(q, value, shapes, uv[:, c]) * hit[c][None, :, None]
    dense = sca.output_proj(acc / hit.sum(0).clamp(min=1)[None, :, None])
    torch.testing.assert_close(out, dense, atol=1e-5, rtol=1e-5)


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
    assert not torch.allclose(g["cam"] + g["rad"], torch.ones_like(g["cam"]))  # not a softmax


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
    cfg = small_cfg()
    batch = {k: v for k, v in small_batch(cfg).items() if not k.startswith("lidar_")}
    bev = CRISP(cfg).eval().backbone(batch)
    assert bev.shape == (2, cfg.dim, cfg.bev_h, cfg.bev_w) and torch.isfinite(bev).all()


def test_history_changes_the_output_through_ego_align():
    cfg = small_cfg(history=1)
    batch = small_batch(cfg)
    model = CRISP(cfg).eval()
    one_frame = dict(batch, **{k: batch[k][:, 1:] for k in ("images", "lidar2img", "ego_state", "hist_cur_to_prev")},
                     radar=[r[1:] for r in batch["radar"]])
    with torch.no_grad():
        assert not torch.allclose(model.backbone(batch), model.backbone(one_frame))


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
        losses.append(float(out["loss"]))
    assert losses[-1] < 0.7 * losses[0], losses


def test_forecast_returns_points_on_query_rays():
    cfg = small_cfg()
    batch = small_batch(cfg)
    fc = CRISP(cfg).eval().forecast(batch, 2)
    assert len(fc) == 2 and len(fc[0]) == 2
    for b in range(2):
        for tau in (1, 2):
            gt, o = batch["lidar_points"][b][tau], batch["lidar_origin"][b, tau]
            p = fc[b][tau - 1]
            assert p.shape == gt.shape
            cos = F.cosine_similarity(p - o, gt - o, dim=-1)
            assert (cos > 1 - 1e-5).all()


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
    n = param_count(model)
    assert 40e6 < n < 200e6, n                                               # ResNet-101 alone is ~42.5 M
    assert len(model.encoder.layers) == 6 and len(model.decoder.layers) == 3


# ============================================================================================
# losses.py and the ray utilities of decoder.py
# Tests for losses.py and the ray utilities of decoder.py (pytest).
# ============================================================================================
PC = [-10.0, -10.0, -2.0, 10.0, 10.0, 2.0]
SHAPE = (8, 40, 40)  # (Z, H, W): 0.5 m voxels
STEP = 0.5
fast = settings(max_examples=25, deadline=None)


def rand_points(n, seed, lo=(-9.0, -9.0, -1.8), hi=(9.0, 9.0, 1.8), dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(lo, dtype=dtype), torch.tensor(hi, dtype=dtype)
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=dtype)


def voxel_centres(k, h, w):
    """Ego-frame centres (N, 3) of voxels (k, h, w) of SHAPE over PC."""
    return torch.stack([-10 + (w + 0.5) * 0.5, -10 + (h + 0.5) * 0.5, -2 + (k + 0.5) * 0.5], -1).double()


# ---- chamfer ----
def brute_chamfer(a, b):
    d = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist") ** 2
    return 0.5 * (d.min(1).values.mean() + d.min(0).values.mean())


@fast
@given(st.integers(1, 60), st.integers(1, 60), st.integers(1, 70), st.integers(0, 10**6))
def test_chamfer_matches_brute_force_and_is_symmetric(n, m, chunk, seed):
    a, b = rand_points(n, seed) * 5, rand_points(m, seed + 1) * 5
    ref = brute_chamfer(a, b)
    assert torch.allclose(chamfer_distance(a, b, chunk=chunk), ref, rtol=1e-6, atol=0)
    assert torch.allclose(chamfer_distance(b, a, chunk=chunk), ref, rtol=1e-6, atol=0)


def test_chamfer_chunks_not_dividing():
    a, b = rand_points(50, 0), rand_points(37, 1)
    for chunk in (7, 13, 36):  # smaller than N and M, dividing neither
        assert torch.allclose(chamfer_distance(a, b, chunk=chunk), brute_chamfer(a, b), rtol=1e-6, atol=0)


def test_chamfer_identical_hand_example_and_float32():
    a = rand_points(200, 3)
    assert chamfer_distance(a, a, chunk=64).abs() < 1e-10
    pred = torch.tensor([[0.0, 0.0, 0.0]])
    gt = torch.tensor([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    # pred -> gt: 1; gt -> pred: (1 + 4) / 2; CD = 0.5 * (1 + 2.5)
    assert chamfer_distance(pred, gt).item() == pytest.approx(1.75, rel=1e-6)
    # float32 far from the origin: centring keeps the matmul expansion accurate
    a = rand_points(300, 4) + 1000
    b = a + 0.05 * torch.randn(300, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    assert chamfer_distance(a.float(), b.float(), chunk=77).item() == pytest.approx(brute_chamfer(a, b).item(), rel=1e-2)


def test_chamfer_bad_input():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        chamfer_distance(torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="non-empty"):
        chamfer_distance(torch.zeros(0, 3), torch.zeros(4, 3))


# ---- sample_volume / ray_depths / points_to_occupancy ----
def test_sample_volume_centres_outside_and_gradient():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(SHAPE, generator=g, dtype=torch.float64, requires_grad=True)
    k, h, w = [torch.randint(0, s, (100,), generator=g) for s in SHAPE]
    assert torch.allclose(sample_volume(logits, voxel_centres(k, h, w), PC), logits[k, h, w], atol=1e-12)
    out = torch.tensor([[10.1, 0, 0], [0, -10.5, 0], [0, 0, 2.01], [30, 30, 30]], dtype=torch.float64)
    pts = torch.cat([out, voxel_centres(k, h, w)])
    vals = sample_volume(logits, pts, PC)
    assert torch.isneginf(vals[:4]).all() and torch.isfinite(vals[4:]).all()
    vals.logsumexp(0).backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"\(Z, H, W\)"):
        sample_volume(logits[None], pts, PC)


def test_ray_depths_defaults():
    t = ray_depths(PC, SHAPE)
    # from the ego origin to the farthest corner of the volume
    far = math.sqrt(max(PC[0] ** 2, PC[3] ** 2) + max(PC[1] ** 2, PC[4] ** 2) + max(PC[2] ** 2, PC[5] ** 2))
    assert len(t) == math.ceil(far / 0.5)
    assert torch.allclose(t[:3], torch.tensor([0.25, 0.75, 1.25]))


def test_points_to_occupancy():
    pts = torch.tensor([[0.1, 0.2, 0.3], [50.0, 0, 0]])
    vol = points_to_occupancy(pts, PC, SHAPE)
    assert vol.shape == SHAPE and (vol == 10).sum() == 1 and vol[4, 20, 20] == 10 and (vol == -10).sum() == vol.numel() - 1


# ---- occupancy_to_points ----
def wall_volume():
    vol = torch.full(SHAPE, -10.0, dtype=torch.float64)
    vol[:, :, 30] = 10.0  # occupied plane: voxel centres at x = -10 + 30.5 * 0.5 = 5.25
    return vol


@fast
@given(st.floats(-5, 3), st.floats(-3, 3), st.floats(-1.5, 1.5))
def test_occupancy_to_points_wall_along_x(ox, oy, oz):
    o = torch.tensor([ox, oy, oz], dtype=torch.float64)
    dirs = torch.tensor([[1.0, 0, 0], [2.0, 0, 0]], dtype=torch.float64)  # normalised inside
    pts, depth = occupancy_to_points(wall_volume(), o, dirs, PC)
    assert torch.allclose(depth, torch.full((2,), 5.25 - ox, dtype=torch.float64), atol=STEP / 2)
    assert torch.allclose(pts, o + torch.tensor([1.0, 0, 0], dtype=torch.float64) * depth[:, None])


def test_occupancy_to_points_wall_exact_from_voxel_corner():
    # from x = 0 the samples t_k = 0.25, 0.75, ... hit the wall's voxel centre x = 5.25 exactly
    _, depth = occupancy_to_points(wall_volume(), torch.zeros(3, dtype=torch.float64),
                                   torch.tensor([[1.0, 0, 0]], dtype=torch.float64), PC)
    assert depth.item() == pytest.approx(5.25, abs=1e-9)


@fast
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-10, 10)), min_size=1, max_size=20))
def test_occupancy_to_points_wall_at_angle(angles):
    az, el = torch.tensor(angles, dtype=torch.float64).deg2rad().T
    dirs = torch.stack([az.cos() * el.cos(), az.sin() * el.cos(), el.sin()], -1)
    _, depth = occupancy_to_points(wall_volume(), torch.zeros(3, dtype=torch.float64), dirs, PC)
    assert torch.allclose(depth, 5.25 / dirs[:, 0], atol=STEP)


def test_occupancy_to_points_per_ray_origins_and_bad_shape():
    origins = torch.tensor([[0.0, 0, 0], [2.0, 1, 0]], dtype=torch.float64)
    _, depth = occupancy_to_points(wall_volume(), origins, torch.tensor([[1.0, 0, 0]] * 2).double(), PC)
    assert torch.allclose(depth, torch.tensor([5.25, 3.25], dtype=torch.float64), atol=STEP / 2)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        occupancy_to_points(wall_volume(), origins, torch.zeros(2, 2), PC)


# ---- sparse ray loss ----
def test_sparse_ray_loss_uniform_value_and_peaked_is_lower():
    origin = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    pts = rand_points(300, 7)
    uniform = torch.zeros(SHAPE, dtype=torch.float64)
    # uniform logits 0 inside: per ray -log(1 / (1 + #samples inside)), samples along origin -> point
    t = ray_depths(PC, SHAPE, dtype=torch.float64)
    u = torch.nn.functional.normalize(pts - origin, dim=-1)
    n_in = torch.isfinite(sample_volume(uniform, origin + u[:, None] * t[:, None], PC)).sum(1)
    expected = torch.log1p(n_in.double()).mean()
    assert torch.allclose(sparse_ray_loss(uniform, origin, pts, PC), expected)
    peaked = points_to_occupancy(pts, PC, SHAPE)
    assert sparse_ray_loss(peaked, origin, pts, PC) < expected - 1.0


def test_sparse_ray_loss_drops_outside_rays_and_gradient_finite():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(SHAPE, generator=g, dtype=torch.float64, requires_grad=True)
    origin = torch.zeros(3, dtype=torch.float64)
    pts = rand_points(200, 8)
    loss = sparse_ray_loss(logits, origin, pts, PC)
    outside = torch.tensor([[15.0, 0, 0], [0, 0, 5.0]], dtype=torch.float64)
    assert torch.allclose(sparse_ray_loss(logits, origin, torch.cat([pts, outside]), PC), loss, rtol=0, atol=1e-12)
    loss.backward()  # most candidates along each ray are -inf (outside): no NaN allowed
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    logits.grad = None
    zero = sparse_ray_loss(logits, origin, outside, PC)
    zero.backward()
    assert zero.item() == 0 and zero.requires_grad and (logits.grad == 0).all()


# ---- dense voxel occupancy ----
def test_occupancy_targets_single_ray_along_x():
    origin = torch.tensor([0.25, 0.25, 0.25])  # centre of voxel (k=4, h=20, w=20)
    pts = torch.tensor([[5.25, 0.25, 0.25]])   # centre of voxel (4, 20, 30)
    tgt = occupancy_targets(origin, pts, PC, SHAPE)
    expected = torch.full(SHAPE, -1, dtype=torch.int8)
    expected[4, 20, 20:30] = 0
    expected[4, 20, 30] = 1
    assert tgt.dtype == torch.int8 and torch.equal(tgt, expected)
    # a second, longer ray through the first endpoint: occupied wins over free
    tgt = occupancy_targets(origin, torch.tensor([[5.25, 0.25, 0.25], [7.25, 0.25, 0.25]]), PC, SHAPE)
    expected[4, 20, 31:34] = 0
    expected[4, 20, 34] = 1
    assert torch.equal(tgt, expected)
    # rays of different lengths: the short ray (+x) must stop at its endpoint, not the longest one
    tgt = occupancy_targets(origin, torch.tensor([[5.25, 0.25, 0.25], [0.25, 7.25, 0.25]]), PC, SHAPE)
    expected = torch.full(SHAPE, -1, dtype=torch.int8)
    expected[4, 20, 20:30] = 0
    expected[4, 20:34, 20] = 0
    expected[4, 20, 30] = expected[4, 34, 20] = 1
    assert torch.equal(tgt, expected)


def test_occupancy_targets_endpoint_outside_still_marks_free():
    tgt = occupancy_targets(torch.tensor([0.25, 0.25, 0.25]), torch.tensor([[30.25, 0.25, 0.25]]), PC, SHAPE)
    assert (tgt == 1).sum() == 0 and (tgt[4, 20, 20:] == 0).all() and (tgt == 0).sum() == 20


@fast
@given(st.integers(1, 200), st.integers(0, 10**6))
def test_occupancy_targets_occupied_are_endpoint_voxels(n, seed):
    origin = torch.tensor([0.1, 0.2, 0.3])
    pts = torch.cat([rand_points(n, seed, dtype=torch.float32), torch.tensor([[12.0, 0.0, 0.0]])])
    tgt = occupancy_targets(origin, pts, PC, SHAPE)
    assert torch.equal(tgt == 1, points_to_occupancy(pts, PC, SHAPE) > 0)
    assert tgt[4, 20, 20] >= 0 and (tgt[4, 20, 20:] >= 0).all()  # origin voxel and the +x ray to 12 m are observed


@fast
@given(st.floats(-5, 5), st.floats(-5, 5), st.integers(0, 10**6))
def test_dense_occupancy_loss_is_class_balanced(a, b, seed):
    g = torch.Generator().manual_seed(seed)
    targets = torch.randint(-1, 2, SHAPE, generator=g, dtype=torch.int8)
    targets.view(-1)[:2] = torch.tensor([0, 1], dtype=torch.int8)   # both classes present
    logits = torch.where(targets == 1, a, b).double()
    logits[targets == -1] = 1e3  # ignored voxels must not matter
    sp = torch.nn.functional.softplus
    expected = 0.5 * (sp(torch.tensor(-a)) + sp(torch.tensor(b))).double()
    assert torch.allclose(dense_occupancy_loss(logits, targets), expected)


def test_dense_occupancy_loss_unobserved_is_zero_with_graph():
    logits = torch.randn(SHAPE, requires_grad=True)
    loss = dense_occupancy_loss(logits, torch.full(SHAPE, -1, dtype=torch.int8))
    assert loss.item() == 0 and loss.requires_grad
    with pytest.raises(ValueError, match="targets"):
        dense_occupancy_loss(logits, torch.zeros(4, 4, 4, dtype=torch.int8))


# ---- pretrain_loss ----
def test_pretrain_loss_total_and_validation():
    B, T1 = 2, 3
    g = torch.Generator().manual_seed(2)
    logits = [torch.randn(B, *SHAPE, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(T1)]
    pts = [[rand_points(50 + 10 * b + tau, 10 * b + tau) for tau in range(T1)] for b in range(B)]
    origin = torch.randn(B, T1, 3, generator=g, dtype=torch.float64) * 0.5
    w, lam = [1.0, 0.5, 2.0], 0.7
    out = pretrain_loss(logits, pts, origin, PC, w, lam)
    assert set(out) == {"loss"} | {f"{k}_{t}" for k in ("occ", "dense") for t in range(T1)}
    total = sum(w[t] * (out[f"occ_{t}"] + lam * out[f"dense_{t}"]) for t in range(T1))
    assert torch.allclose(out["loss"], total)
    occ_1 = torch.stack([sparse_ray_loss(logits[1][b], origin[b, 1], pts[b][1], PC) for b in range(B)]).mean()
    assert torch.allclose(out["occ_1"], occ_1)
    dense_2 = torch.stack([dense_occupancy_loss(logits[2][b], occupancy_targets(origin[b, 2], pts[b][2], PC, SHAPE))
                           for b in range(B)]).mean()
    assert torch.allclose(out["dense_2"], dense_2)
    out["loss"].backward()
    assert all(torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0 for x in logits)
    with pytest.raises(ValueError, match="w_tau"):
        pretrain_loss(logits, pts, origin, PC, [1.0, 1.0], lam)
    with pytest.raises(ValueError, match="lidar_origin"):
        pretrain_loss(logits, pts, origin[:, :2], PC, w, lam)
    with pytest.raises(ValueError, match="lidar_points"):
        pretrain_loss(logits, pts[:1], origin, PC, w, lam)


# ---- ray_aee / crop ----
def grid_rays(seed):
    """GT points on well-separated rays (5 deg apart) from an origin, and their depths."""
    az, el = torch.meshgrid(torch.arange(-60, 61, 5.0), torch.arange(-10, 11, 5.0), indexing="ij")
    az, el = az.flatten().deg2rad().double(), el.flatten().deg2rad().double()
    u = torch.stack([az.cos() * el.cos(), az.sin() * el.cos(), el.sin()], -1)
    g = torch.Generator().manual_seed(seed)
    return u, 2 + 38 * torch.rand(len(u), generator=g, dtype=torch.float64)


def test_ray_aee_zero_and_on_gt_rays():
    origin = torch.tensor([0.5, -0.3, 1.8], dtype=torch.float64)
    u, d_gt = grid_rays(0)
    gt = origin + u * d_gt[:, None]
    res = ray_aee(gt, gt, origin)
    assert res["aee"].abs() < 1e-9 and res["abs_rel"].abs() < 1e-9
    _, d_pred = grid_rays(1)
    perm = torch.randperm(len(u), generator=torch.Generator().manual_seed(3))
    pred = (origin + u * d_pred[:, None])[perm]
    res = ray_aee(pred, gt, origin, chunk=1000)  # a few GT rows per chunk
    err = (d_pred - d_gt).abs()
    assert torch.allclose(res["aee"], err.mean()) and torch.allclose(res["abs_rel"], (err / d_gt).mean())
    # predictions 1 deg off their GT ray: matched by angle, their depth is placed on the GT ray
    tilt = torch.tensor([[1.0, 0, 0], [0, math.cos(0.0175), -math.sin(0.0175)], [0, math.sin(0.0175), math.cos(0.0175)]])
    pred = (origin + (u @ tilt.double().T) * d_pred[:, None])[perm]
    res = ray_aee(pred, gt, origin)
    assert torch.allclose(res["aee"], err.mean()) and torch.allclose(res["abs_rel"], (err / d_gt).mean())


def test_crop_to_range():
    pts = torch.tensor([[0.0, 0, 0, 7], [10, -10, 2, 8], [10.01, 0, 0, 9], [0, 0, -2.5, 1]])
    assert torch.equal(crop_to_range(pts, PC), pts[:2])


# ============================================================================================
# data.py: SyntheticScenes
# Tests for data.py (SyntheticScenes). Geometry is checked with calculations written here
# (Euler-integrated ego poses, brute-force slab test, point-in-box), not with data.py's.
# ============================================================================================
CFG = SceneConfig()
SEED = 7


@functools.lru_cache(maxsize=None)
def dataset(seed=SEED):
    return SyntheticScenes(CFG, seed, 8)


@functools.lru_cache(maxsize=None)
def sample(i, seed=SEED):
    return dataset(seed)[i]


@functools.lru_cache(maxsize=None)
def euler_pose(v, w, t, steps=20000):
    """Ego pose (x, y, yaw) at time t by midpoint integration of the unicycle model."""
    dt = t / steps
    x = y = yaw = 0.0
    for _ in range(steps):
        mid = yaw + 0.5 * w * dt
        x, y, yaw = x + v * math.cos(mid) * dt, y + v * math.sin(mid) * dt, yaw + w * dt
    return x, y, yaw


def to_world(pose, pts):
    """(M, 3) points in an ego frame with world pose (x, y, yaw) -> world."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1], pts[:, 2]], 1)


def to_ego(pose, pts):
    """Inverse of to_world."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = pts[:, 0] - x, pts[:, 1] - y
    return np.stack([c * dx + s * dy, -s * dx + c * dy, pts[:, 2]], 1)


def brute_cast(o, d, cen, half, yaw):
    """Every ray (R, 3) from o against every box, in the box's frame, and the ground:
    (distance (R,), index (R,): box k / -1 ground / -2 nothing)."""
    best, ref = np.full(len(d), np.inf), np.full(len(d), -2)
    for k in range(len(cen)):
        c, s = math.cos(yaw[k]), math.sin(yaw[k])
        rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        ol, dl = rot @ (o - cen[k]), d @ rot.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half[k] - ol) / dl, (half[k] - ol) / dl
        tn, tf = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
        h = (tn <= tf) & (tn > 0) & (tn < best)
        best[h], ref[h] = tn[h], k
    tg = np.where(d[:, 2] < 0, -o[2] / np.minimum(d[:, 2], -1e-12), np.inf)
    g = tg < best
    best[g], ref[g] = tg[g], -1
    return best, ref


def in_some_box(pts, cen, half, yaw, tol):
    """(M,) bool: point inside (or within tol of) some box. cen (K, 3), half (K, 3), yaw (K,)."""
    d = pts[:, None, :] - cen[None]                                    # (M, K, 3)
    c, s = np.cos(yaw), np.sin(yaw)
    loc = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
    return (np.abs(loc) <= half + tol).all(-1).any(-1)


def footprint_dist(xy, cen, half, yaw):
    """(M, K) distance in BEV from points (M, 2) to box footprints (0 inside)."""
    d = xy[:, None, :] - cen[None, :, :2]
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    return np.hypot(np.maximum(np.abs(lx) - half[:, 0], 0), np.maximum(np.abs(ly) - half[:, 1], 0))


def assert_same(a, b):
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert a == b


def test_determinism():
    a, b = sample(1), SyntheticScenes(CFG, SEED, 8)[1]
    assert a.keys() == b.keys()
    for k in a:
        assert_same(a[k], b[k])
    other = SyntheticScenes(CFG, SEED + 1, 8)[1]
    assert not torch.equal(a["images"], other["images"])
    assert not torch.equal(a["ego_state"], other["ego_state"])
    assert not torch.equal(a["images"], sample(2)["images"])


def test_shapes_dtypes_and_collate():
    T_in, T_f, N, (H, W) = CFG.history + 1, CFG.n_future, CFG.n_cam, CFG.img_hw
    s = sample(0)
    expect = {"images": (T_in, N, 3, H, W), "lidar2img": (T_in, N, 4, 4), "ego_state": (T_in, 5),
              "hist_cur_to_prev": (T_in, 4, 4), "fut_cur_to_prev": (T_f, 4, 4), "lidar_origin": (T_f + 1, 3)}
    for k, shape in expect.items():
        assert s[k].shape == shape and s[k].dtype == torch.float32, k
        assert torch.isfinite(s[k]).all(), k
    assert abs(s["images"].mean()) < 1 and 0.3 < s["images"].std() < 3       # roughly normalised
    assert s["img_shape"] == (H, W) and s["scene_seed"] == SEED * 2 ** 32
    assert len(s["radar"]) == T_in and len(s["lidar_points"]) == T_f + 1
    for r in s["radar"]:
        assert r.dtype == torch.float32 and r.ndim == 2 and r.shape[1] == 7 and len(r) > 20
    for p in s["lidar_points"]:
        assert p.dtype == torch.float32 and p.ndim == 2 and p.shape[1] == 3 and len(p) > 1000
    K = len(s["boxes"])
    assert K > 0 and s["boxes"].shape == (K, 9) and s["boxes"].dtype == torch.float32
    assert s["labels"].shape == (K,) and s["labels"].dtype == torch.int64
    assert ((s["labels"] >= 0) & (s["labels"] < len(CLASSES))).all()
    x0, y0, _, x1, y1, _ = CFG.pc_range
    bx = s["boxes"]
    assert ((bx[:, 0] >= x0) & (bx[:, 0] <= x1) & (bx[:, 1] >= y0) & (bx[:, 1] <= y1)).all()
    assert torch.equal(s["hist_cur_to_prev"][0], torch.eye(4))
    batch = collate([sample(0), sample(1)])
    for k, shape in expect.items():
        assert batch[k].shape == (2,) + shape, k
    assert batch["img_shape"] == (H, W)
    assert batch["scene_seed"].dtype == torch.int64 and batch["scene_seed"].tolist() == [SEED * 2 ** 32, SEED * 2 ** 32 + 1]
    for k in ("radar", "lidar_points", "boxes", "labels"):
        assert isinstance(batch[k], list) and len(batch[k]) == 2
    assert len(batch["radar"][1]) == T_in and batch["radar"][1][0].shape[1] == 7
    with pytest.raises(ValueError):
        collate([])


def test_bad_config():
    with pytest.raises(ValueError):
        SceneConfig(pc_range=(0, 0, 0, 1, 1))
    with pytest.raises(ValueError):
        SceneConfig(n_future=0)


def test_cast_rays_matches_brute_force():
    rng = np.random.default_rng(0)
    K = 15
    cen = np.c_[rng.uniform(-20, 20, (K, 2)), rng.uniform(0.5, 3, K)]
    half = np.c_[rng.uniform(0.2, 5, (K, 2)), cen[:, 2]]
    yaw = rng.uniform(-np.pi, np.pi, K)
    o = np.array([0.3, -0.2, 1.2])
    d = rng.normal(size=(4000, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, idx, nrm = cast_rays(o, d, cen, half, yaw)
    best, ref = brute_cast(o, d, cen, half, yaw)
    assert (idx == ref).all() and (idx >= 0).sum() > 100 and (idx == -2).sum() > 100
    fin = np.isfinite(best)
    np.testing.assert_allclose(t[fin], best[fin], rtol=1e-4, atol=1e-3)
    hits = o + d * t[:, None]
    assert (np.abs(hits[idx == -1, 2]) < 1e-3).all()
    np.testing.assert_allclose(np.linalg.norm(nrm[idx > -2], axis=1), 1, atol=1e-5)
    assert ((nrm * d).sum(1)[idx > -2] < 0).all()                          # faces look back at the ray


def test_transforms_match_integrated_poses():
    for i in range(2):
        s, wd = sample(i), dataset().world(i)
        times = CFG.frame_dt * np.arange(CFG.history + 1 + CFG.n_future)
        mats = []
        for t in times:
            x, y, yaw = euler_pose(wd.v, wd.w, t, steps=2000)
            m = np.eye(4)
            m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            m[:2, 3] = x, y
            mats.append(m)
        rel = [np.linalg.inv(mats[j - 1]) @ mats[j] for j in range(1, len(mats))]   # frame j -> j-1
        T_in = CFG.history + 1
        np.testing.assert_allclose(s["hist_cur_to_prev"][1:].numpy(), np.stack(rel[:T_in - 1]), atol=1e-4)
        np.testing.assert_allclose(s["fut_cur_to_prev"].numpy(), np.stack(rel[T_in - 1:]), atol=1e-4)
        v, w = wd.v, wd.w
        np.testing.assert_allclose(s["ego_state"][-1].numpy(), [v, 0, 0, v * w, w], rtol=1e-5, atol=1e-6)
        # boxes at frame t, mapped back into the world, are the world's agents at time t
        pose = euler_pose(v, w, times[T_in - 1])
        b = s["boxes"].double().numpy()
        cen, yaw = wd.boxes_at(times[T_in - 1])
        k = np.argmin(np.linalg.norm(to_world(pose, b[:, :3])[:, None] - cen[None], axis=-1), 1)
        np.testing.assert_allclose(to_world(pose, b[:, :3]), cen[k], atol=1e-3)
        np.testing.assert_allclose(b[:, 3:6], 2 * wd.half[k], atol=1e-4)
        np.testing.assert_allclose(np.cos(b[:, 6] + pose[2] - yaw[k]), 1, atol=1e-5)
        vw = to_world((0, 0, pose[2]), np.c_[b[:, 7:9], np.zeros(len(b))])[:, :2]
        np.testing.assert_allclose(vw, wd.vel[k], atol=1e-3)
        assert (s["labels"].numpy() == wd.label[k]).all()


@pytest.mark.parametrize("i", [0, 3])
def test_lidar_points_on_ground_or_boxes_in_all_frames(i):
    """Frame t+k points mapped into frame t with the product of fut_cur_to_prev and then into
    the world with an independently integrated pose must lie on the ground or on a box at
    time t+k: this fails if the transforms (or the scan) are wrong."""
    s, wd = sample(i), dataset().world(i)
    t_cur = CFG.history * CFG.frame_dt
    pose_t = euler_pose(wd.v, wd.w, t_cur)
    a = np.eye(4)
    on_box_total = 0
    for k, pts in enumerate(s["lidar_points"]):
        if k:
            a = a @ s["fut_cur_to_prev"][k - 1].double().numpy()          # frame t+k -> frame t
        p = pts.double().numpy() @ a[:3, :3].T + a[:3, 3]
        pw = to_world(pose_t, p)
        cen, yaw = wd.boxes_at(t_cur + k * CFG.frame_dt)
        ground = np.abs(pw[:, 2]) < 0.1
        on_box = in_some_box(pw, cen, wd.half, yaw, tol=0.1)
        assert (ground | on_box).all(), f"frame t+{k}: {(~(ground | on_box)).sum()} stray points"
        rel = pts.double().numpy() - s["lidar_origin"][k].double().numpy()
        r = np.linalg.norm(rel, axis=1)
        assert r.max() <= CFG.lidar_max_range + 0.1
        beams = np.radians(np.linspace(*CFG.lidar_elev_deg, CFG.lidar_n_beams))
        elev = np.arcsin(rel[:, 2] / r)                                # rays leave from lidar_origin
        assert np.abs(elev[:, None] - beams).min(1).max() < 1e-3
        on_box_total += (on_box & ~ground).sum()
    assert on_box_total > 500


def test_box_centre_projects_into_facing_camera():
    H, W = CFG.img_hw
    l2i = sample(0)["lidar2img"][-1].double().numpy()
    for p, (u_ok, v_ok) in {(10.0, 0.0, CFG.cam_height): (lambda u: abs(u - W / 2) < 1e-3, lambda v: abs(v - H / 2) < 1e-3),
                            (10.0, 2.0, CFG.cam_height): (lambda u: u < W / 2, lambda v: abs(v - H / 2) < 1e-3),
                            (10.0, 0.0, 0.0): (lambda u: abs(u - W / 2) < 1e-3, lambda v: v > H / 2)}.items():
        u, v, d, _ = l2i[0] @ np.r_[p, 1.0]                             # cam 0 looks along +x, y left, z up
        assert abs(d - 10) < 1e-4 and u_ok(u / d) and v_ok(v / d), p
    n = 0
    for i in range(4):
        for b in sample(i)["boxes"].double().numpy():
            if math.hypot(b[0], b[1]) < 3:
                continue
            cam = round(math.atan2(b[1], b[0]) / (2 * math.pi / CFG.n_cam)) % CFG.n_cam
            u, v, d, _ = l2i[cam] @ np.r_[b[:3], 1.0]
            assert d > 0 and 0 <= u / d < W and 0 <= v / d < H
            n += 1
    assert n >= 10


def test_images_agree_with_lidar2img_and_world():
    """Back-project every pixel of frame t through inv(lidar2img), cast it here against the
    world: boxes must show their own colour (up to shading), empty rays must be sky."""
    H, W = CFG.img_hw
    s, wd = sample(1), dataset().world(1)
    t = CFG.history * CFG.frame_dt
    pose = euler_pose(wd.v, wd.w, t)
    cen_w, yaw_w = wd.boxes_at(t)
    n_box = 0
    for cam in range(CFG.n_cam):
        inv = np.linalg.inv(s["lidar2img"][-1, cam].double().numpy())
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        far = np.stack([u.ravel(), v.ravel(), np.ones(H * W), np.ones(H * W)], 1) @ inv.T   # depth 1
        o = inv[:3, 3] / inv[3, 3]                                      # depth 0: camera centre
        o_w = to_world(pose, o[None])[0]
        d = to_world(pose, far[:, :3])[:, :] - o_w
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dist, ref = brute_cast(o_w, d, cen_w, wd.half, yaw_w)
        rgb = s["images"][-1, cam].permute(1, 2, 0).reshape(-1, 3).double().numpy() * 0.25 + 0.5
        sky = ref == -2
        assert sky.sum() > 100 and ((rgb[sky, 2] - rgb[sky, 0]) > 0.2).mean() > 0.98
        box = (ref >= 0) & (dist < 20)
        col = wd.color[ref[box]]
        cos = (rgb[box] * col).sum(1) / np.linalg.norm(rgb[box], axis=1) / np.linalg.norm(col, axis=1)
        assert (cos > 0.97).mean() > 0.9, (cam, (cos > 0.97).mean())
        n_box += box.sum()
    assert n_box > 200


def test_radar_doppler_and_dt():
    """Every sweep of frame t: returns near a parked car have |v_comp| ~ 0, returns near a
    moving agent have radial speed = v_abs . r_hat (r_hat from the sweep-time sensor
    position, both computed here from the world and integrated poses)."""
    sig, t = 0.15, CFG.history * CFG.frame_dt
    n_parked, n_moving = np.zeros(2, int), np.zeros(2, int)  # (candidates, matching)
    for i in range(6):
        s, wd = sample(i), dataset().world(i)
        for r in s["radar"]:
            dts = np.unique(r[:, 6].numpy())
            assert dts.min() >= 0 and dts.max() <= (CFG.n_sweeps - 1) * CFG.sweep_dt + 1e-6
            assert len(dts) == CFG.n_sweeps
        pose_t = euler_pose(wd.v, wd.w, t)
        for dt in np.unique(s["radar"][-1][:, 6].numpy()):
            r = s["radar"][-1].double().numpy()
            r = r[r[:, 6] == dt]
            tau = t - float(dt)
            sensor = to_ego(pose_t, to_world(euler_pose(wd.v, wd.w, tau), np.array([[0.0, 0.0, 0.5]])))[0]
            cen_w, yaw_w = wd.boxes_at(tau)
            cen = to_ego(pose_t, cen_w)
            yaw = yaw_w - pose_t[2]
            vel = to_ego((0, 0, pose_t[2]), np.c_[wd.vel, np.zeros(len(wd.vel))])[:, :2]
            dist = footprint_dist(r[:, :2], cen, wd.half, yaw)         # (N, K)
            order = np.sort(dist, 1)
            near = dist.argmin(1)
            rel = r[:, :2] - sensor[:2]
            clean = (order[:, 0] < 0.6) & (order[:, 1] > 1.5) & (np.hypot(rel[:, 0], rel[:, 1]) < 25)
            los = rel / np.linalg.norm(rel, axis=1, keepdims=True)
            v_r = (r[:, 4:6] * los).sum(1)
            # v_comp is radial: parallel to the line of sight
            np.testing.assert_allclose((r[:, 4:6] * los[:, ::-1] * [1, -1]).sum(1), 0, atol=2e-3)
            speed = np.hypot(vel[near, 0], vel[near, 1])
            parked = clean & (wd.label[near] == 0) & (speed == 0)
            moving = clean & (wd.label[near] >= 0) & (speed > 1) & (np.abs((vel[near] * los).sum(1)) > 1)
            ok = np.hypot(r[:, 4], r[:, 5]) < 5 * sig
            ok[moving] = np.abs(v_r - (vel[near] * los).sum(1))[moving] < 5 * sig + speed[moving] * math.sin(math.radians(4))
            n_parked += np.array([parked.sum(), (parked & ok).sum()])
            n_moving += np.array([moving.sum(), (moving & ok).sum()])
    # a stray ground-clutter return (zero velocity) may sit next to an agent: allow a few
    assert n_parked[1] >= 10 and n_parked[1] >= 0.9 * n_parked[0], n_parked
    assert n_moving[1] >= 10 and n_moving[1] >= 0.9 * n_moving[0], n_moving


# ============================================================================================
# train.py: command line, determinism, resume, DDP
# ============================================================================================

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
    assert (preset, cfg.bev_h, cfg.temporal_gate, cfg.w_tau, tc.steps) == ("ablation", 40, False, [1.0] * 3, 7)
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
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
           "train.py", "--tiny", *SMALL_FLAGS, "--steps", "2", "--dropout", "0", "--out_dir", str(tmp_path / "two")]
    proc = subprocess.run(cmd, cwd=os.path.dirname(os.path.abspath(__file__)), env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = torch.load(tmp_path / "two" / "ckpt.pt", weights_only=True)
    for h1, h2 in zip(one["history"], two["history"]):
        for k in h1:
            assert h1[k] == pytest.approx(h2[k], rel=1e-4, abs=1e-5), k
    for k, v in one["model"].items():
        if v.is_floating_point():
            torch.testing.assert_close(two["model"][k], v, rtol=1e-3, atol=1e-4, msg=k)


# ============================================================================================
# nuscenes_data.py: the nuScenes reader, on a fixture in the official format
# Tests of the nuScenes reader (nuscenes.py) on a fixture that nuscenes.write_fixture renders from
# SyntheticScenes: the ground truth is the synthetic world (poses, boxes, ray-cast LiDAR), never the
# reader's own transforms. `python -m pytest -q _test_nuscenes.py` (a few seconds).
# ============================================================================================
NUS_N_KF, NUS_SEED, NUS_HW, NUS_VERSION = 9, 0, (90, 160), "v1.0-mini"
NUS_PC = (-25.6, -25.6, -2.0, 25.6, 25.6, 4.0)
SYNTH_TO_NUS = [nus.NUSCENES_CLASSES.index(c) for c in ("car", "truck", "pedestrian", "bicycle")]


@pytest.fixture(scope="module")
def nus_root(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("nuscenes"))
    nus.write_fixture(path, NUS_VERSION, n_scenes=2, n_keyframes=NUS_N_KF, seed=NUS_SEED, img_hw=NUS_HW)
    return path


@pytest.fixture(scope="module")
def nus_synth():
    return SyntheticScenes(nus.fixture_config(NUS_N_KF, NUS_HW), NUS_SEED, 2)


def nus_reader(nus_root, **kw):
    return nus.NuScenesScenes(nus_root, **{"version": NUS_VERSION, "history": 1, "n_future": 6, "img_hw": NUS_HW,
                                       "pc_range": NUS_PC, **kw})


def nus_world_time(ds, sample_token, us=None):
    """(scene index, world time in s) of a sample (or of timestamp `us` in its scene); world time 0 is
    the scene's first keyframe."""
    sample = ds.db.t["sample"][sample_token]
    scene = ds.db.t["scene"][sample["scene_token"]]
    t0 = ds.db.t["sample"][scene["first_sample_token"]]["timestamp"]
    return int(scene["name"].split("-")[1]) - 1, ((sample["timestamp"] if us is None else us) - t0) * 1e-6


def nus_world_pose(wd, t):
    return pose_matrix(ego_pose(wd.v, wd.w, t))                        # ego(t) -> world, float64


def nus_derived(nus_root, tmp_path, edit):
    """A dataroot sharing root's files (symlinks) whose tables edit(tables, new_root) may change."""
    new = tmp_path / "root"
    (new / "probe").mkdir(parents=True)
    for d in ("samples", "sweeps", "maps"):
        os.symlink(os.path.join(nus_root, d), new / d)
    tables = {}
    for name in nus.TABLES:
        with open(os.path.join(nus_root, NUS_VERSION, name + ".json")) as f:
            tables[name] = json.load(f)
    edit(tables, new)
    (new / NUS_VERSION).mkdir()
    for name, recs in tables.items():
        with open(new / NUS_VERSION / (name + ".json"), "w") as f:
            json.dump(recs, f)
    return str(new)


def test_fields_and_shapes_equal_synthetic_scenes_and_collate(nus_root):
    ds = nus_reader(nus_root)
    assert len(ds) == 2 * (NUS_N_KF - 7)                                   # windows of 8 keyframes per scene
    ref = SyntheticScenes(SceneConfig(history=1, n_future=6, n_cam=6, img_hw=NUS_HW, n_sweeps=6), 0, 1)[0]
    got = ds[1]
    assert got.keys() == ref.keys()
    for k, r in ref.items():
        g = got[k]
        if torch.is_tensor(r):
            assert g.dtype == r.dtype and g.shape[1:] == r.shape[1:], k
            assert k == "boxes" or k == "labels" or g.shape == r.shape, k
            assert torch.isfinite(g.float()).all(), k
        elif isinstance(r, list):
            assert len(g) == len(r) and all(a.dtype == b.dtype and a.shape[1:] == b.shape[1:] for a, b in zip(g, r)), k
            assert all(len(a) > 0 and torch.isfinite(a).all() for a in g), k
        else:
            assert type(g) is type(r) and (k == "scene_seed" or g == r), k
    batch = collate([ds[0], ds[3]])
    assert batch["images"].shape == (2, 2, 6, 3, *NUS_HW) and batch["lidar_origin"].shape == (2, 7, 3)
    assert batch["scene_seed"].tolist() == [0, 3] and len(batch["radar"][1]) == 2


def test_lidar_points_are_the_synthetic_scan_in_the_ego_frame_without_ego_points(nus_root, nus_synth):
    ds = nus_reader(nus_root)
    s, _ = nus_world_time(ds, ds.index[0][0])
    wd = nus_synth.world(s)
    cs = ds._calib(ds._key_sd(ds.index[0][0], "LIDAR_TOP"))
    assert np.allclose(cs["rotation"], [math.cos(-math.pi / 4), 0, 0, math.sin(-math.pi / 4)])  # (w, x, y, z)
    sample = ds[0]
    for j, tok in enumerate(ds.index[0][1:]):                          # frames t .. t + T_f
        truth, _, _ = nus.fixture_lidar(nus_synth, wd, nus_world_time(ds, tok)[1])
        assert torch.allclose(sample["lidar_points"][j], torch.from_numpy(truth), atol=1e-4)
        assert torch.allclose(sample["lidar_origin"][j], torch.tensor([0.94, 0.0, 1.84]))
    raw = nus.read_lidar_bin(ds._path(ds._key_sd(ds.index[0][1], "LIDAR_TOP")))
    truth = nus.fixture_lidar(nus_synth, wd, nus_world_time(ds, ds.index[0][1])[1])[0]
    # sensor frame by hand: x to the right (-y_ego), y forward (x_ego - 0.94), z up (z_ego - 1.84)
    assert np.allclose(raw[:len(truth), :3], np.stack([-truth[:, 1], truth[:, 0] - 0.94, truth[:, 2] - 1.84], 1),
                       atol=1e-4)
    assert len(raw) == len(truth) + 40                                 # + the ego-body returns
    kept = nus_reader(nus_root, ego_box=(0, 0, 0, -1, -1, -1))[0]["lidar_points"][0]     # an empty box removes nothing
    body = kept[len(truth):]
    lo, hi = torch.tensor(nus.EGO_BOX[:3]), torch.tensor(nus.EGO_BOX[3:])
    assert len(body) == 40 and ((body >= lo) & (body <= hi)).all()
    assert not ((sample["lidar_points"][0] >= lo) & (sample["lidar_points"][0] <= hi)).all(1).any()


def test_radar_point_at_a_known_sensor_position_lands_where_hand_computed(nus_root, nus_synth, tmp_path):
    ch, probe, ds0 = "RADAR_FRONT_LEFT", {}, nus_reader(nus_root)
    key_us = ds0._key_sd(ds0.index[0][1], "LIDAR_TOP")["timestamp"]

    def edit(tables, new):
        sd = {r["token"]: r for r in tables["sample_data"]}
        sweep = sd[sd[ds0._key_sd(ds0.index[0][1], ch)["prev"]]["prev"]]   # two sweeps before the keyframe
        pts = np.zeros(2, nus.RADAR_DTYPE)
        pts["ambig_state"], pts["invalid_state"][1] = 3, 1              # point 1 fails the default filters
        pts["x"], pts["y"], pts["z"], pts["rcs"] = (12.0, 5.0), (-3.0, 1.0), (0.25, 0.0), (41.5, -41.5)
        pts["vx_comp"], pts["vy_comp"] = (2.5, 0.0), (-1.0, 0.0)
        nus.write_radar_pcd(new / "probe" / "one.pcd", pts)
        sweep["filename"] = "probe/one.pcd"
        probe["us"] = sweep["timestamp"]

    ds = nus_reader(nus_derived(nus_root, tmp_path, edit))
    s, t_key = nus_world_time(ds, ds.index[0][1])
    t_sweep = nus_world_time(ds, ds.index[0][1], probe["us"])[1]
    wd = nus_synth.world(s)
    x, y, z, yaw = nus.RADAR_MOUNT[ch]
    mount = np.eye(4)
    mount[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    mount[:3, 3] = x, y, z
    a = np.linalg.inv(nus_world_pose(wd, t_key)) @ nus_world_pose(wd, t_sweep) @ mount   # sensor -> ego(t_key)
    radar = ds[0]["radar"]
    hit = radar[-1][radar[-1][:, 3] == 41.5]
    assert len(hit) == 1 and not (radar[0][:, 3] == 41.5).any()
    assert np.allclose(hit[0, :3], a[:3, :3] @ [12.0, -3.0, 0.25] + a[:3, 3], atol=1e-4)
    assert np.allclose(hit[0, 4:6], a[:2, :2] @ [2.5, -1.0], atol=1e-5)
    assert math.isclose(hit[0, 6], (key_us - probe["us"]) * 1e-6, abs_tol=1e-6)
    assert not (radar[-1][:, 3] == -41.5).any()
    unfiltered = nus_reader(ds.root, radar_filters=False)[0]["radar"][-1]
    assert (unfiltered[:, 3] == -41.5).sum() == 1 and len(unfiltered) > len(radar[-1])


def test_radar_sweeps_and_time_lags(nus_root):
    ds = nus_reader(nus_root)
    radar = ds[0]["radar"]
    expect = sorted({round((-nus.RADAR_OFFSET_US[r] + round(j * 1e6 / 13)) * 1e-6, 6)
                     for r in nus.RADARS for j in range(6)})           # 5 radars x 6 sweeps, key first
    for frame in radar:
        dts = sorted({round(float(d), 6) for d in frame[:, 6].double()})
        assert np.allclose(dts, expect, atol=1e-6) if len(dts) == len(expect) else set(dts) <= set(expect)
        assert (frame[:, 6] >= 0).all() and len(dts) >= 25
    short = nus_reader(nus_root, n_sweeps=1)[0]["radar"][-1]
    assert torch.allclose(short[:, 6].double().unique(), torch.tensor(sorted(-v * 1e-6 for v in
                                                                          nus.RADAR_OFFSET_US.values()),
                                                                   dtype=torch.float64), atol=1e-6)


def test_boxes_are_the_synthetic_agents_in_the_ego_frame(nus_root, nus_synth):
    ds = nus_reader(nus_root)
    for i in range(len(ds)):
        s, t = nus_world_time(ds, ds.index[i][1])
        wd = nus_synth.world(s)
        cen, yaw, vel = wd.boxes_in_ego(t)
        keep = (wd.label >= 0) & (np.abs(cen[:, 0]) <= 25.6) & (np.abs(cen[:, 1]) <= 25.6)
        ref = np.concatenate([cen, 2 * wd.half, yaw[:, None], vel], 1)[keep]
        ref_labels = np.array(SYNTH_TO_NUS)[wd.label[keep]]
        sample = ds[i]
        got, labels = sample["boxes"].double().numpy(), sample["labels"].numpy()
        o, r = np.argsort(got[:, 0]), np.argsort(ref[:, 0])
        assert len(got) == len(ref) > 0 and (labels[o] == ref_labels[r]).all()
        assert np.allclose(got[o][:, [0, 1, 2, 3, 4, 5, 7, 8]], ref[r][:, [0, 1, 2, 3, 4, 5, 7, 8]], atol=1e-3)
        assert np.allclose(wrap_angle(got[o][:, 6] - ref[r][:, 6]), 0, atol=1e-5)


def test_ego_state_and_relative_ego_motion_match_the_world(nus_root, nus_synth):
    ds = nus_reader(nus_root)
    for i in range(len(ds)):
        sample = ds[i]
        s, _ = nus_world_time(ds, ds.index[i][0])
        wd = nus_synth.world(s)
        times = [nus_world_time(ds, tok)[1] for tok in ds.index[i]]
        m = np.stack([nus_world_pose(wd, t) for t in times])
        cur_to_prev = np.linalg.inv(m[:-1]) @ m[1:]
        assert torch.allclose(sample["hist_cur_to_prev"][0], torch.eye(4))
        assert np.allclose(sample["hist_cur_to_prev"][1], cur_to_prev[0], atol=1e-4)
        assert np.allclose(sample["fut_cur_to_prev"], cur_to_prev[1:], atol=1e-4)
        ref = torch.tensor([wd.v, 0.0, 0.0, wd.v * wd.w, wd.w], dtype=torch.float32)
        assert torch.allclose(sample["ego_state"], ref.expand(2, 5), atol=2e-3), (sample["ego_state"], ref)


def test_images_and_lidar2img_match_the_synthetic_cameras(nus_root, nus_synth):
    ds = nus_reader(nus_root, img_mean=(0.5,) * 3, img_std=(0.25,) * 3)       # the synthetic normalisation
    sample = ds[0]
    for j, tok in enumerate(ds.index[0][:2]):
        s, t = nus_world_time(ds, tok)
        wd = nus_synth.world(s)
        for n, ch in enumerate(nus.CAMERAS):                           # each camera at its own time
            t_cam = t + nus.CAM_OFFSET_US[ch] * 1e-6
            truth = torch.from_numpy(nus_synth._camera(wd, t_cam)[nus.CAM_SYNTH[ch]])
            assert (sample["images"][j, n] - truth).abs().mean() < 0.05    # JPEG error only (~3 / 255)
            # ego(t) -> world -> ego(t_cam) -> pixels, from the world's poses
            ref = nus_synth.lidar2img[nus.CAM_SYNTH[ch]] @ np.linalg.inv(nus_world_pose(wd, t_cam)) @ nus_world_pose(wd, t)
            assert np.allclose(sample["lidar2img"][j, n], ref, rtol=1e-4, atol=1e-3), (j, ch)
    half = nus_reader(nus_root, img_hw=(45, 80))[0]
    assert half["images"].shape[-2:] == (45, 80) and half["img_shape"] == (45, 80)
    assert torch.allclose(half["lidar2img"], torch.diag(torch.tensor([0.5, 0.5, 1, 1])) @ sample["lidar2img"],
                          rtol=1e-4, atol=1e-3)


def test_box_velocity_one_sided_and_missing(nus_root, tmp_path):
    everywhere = (-1e3, -1e3, -10, 1e3, 1e3, 10)                         # keep every box: order = annotations
    ds0 = nus_reader(nus_root, pc_range=everywhere)
    ref, toks = ds0[0]["boxes"], ds0.anns[ds0.index[0][1]]
    a, b = [k for k, box in enumerate(ref) if box[7:9].norm() > 1][:2]

    def edit(tables, new):
        for r in tables["sample_annotation"]:
            if r["token"] in (toks[a], toks[b]):
                r["prev"] = ""                                          # a: one-sided difference
            if r["token"] == toks[b]:
                r["next"] = ""                                          # b: no neighbour, no velocity

    got = nus_reader(nus_derived(nus_root, tmp_path, edit), pc_range=everywhere)[0]["boxes"]
    assert torch.allclose(got[a], ref[a], atol=1e-4)                    # constant velocity: same estimate
    assert (got[b, 7:9] == 0).all() and torch.allclose(got[b, :7], ref[b, :7])


def test_radar_pcd_round_trip_and_empty_file(tmp_path):
    pts = np.zeros(5, nus.RADAR_DTYPE)
    for k, name in enumerate(nus.RADAR_FIELDS):
        pts[name] = np.arange(5) + k
    path = tmp_path / "r.pcd"
    nus.write_radar_pcd(path, pts)
    back = nus.read_radar_pcd(path)
    assert back.dtype == nus.RADAR_DTYPE and (back == pts).all() and nus.RADAR_DTYPE.itemsize == 43
    with open(path, "rb") as f:
        body = f.read().split(b"DATA binary\n", 1)[1]
    assert len(body) == 5 * 43 + 1                                     # one trailing byte, as official files
    nus.write_radar_pcd(path, pts[:0])                                 # empty: one NaN point
    assert b"POINTS 1\n" in path.read_bytes() and len(nus.read_radar_pcd(path)) == 0


def test_corrupt_and_missing_inputs_name_the_file_or_token(nus_root, tmp_path):
    ds0 = nus_reader(nus_root)
    cut_radar = ds0._key_sd(ds0.index[0][1], "RADAR_BACK_LEFT")
    cut_lidar = ds0._key_sd(ds0.index[0][2], "LIDAR_TOP")            # the first future frame
    no_pose = ds0.db.t["sample_data"][ds0._key_sd(ds0.index[0][1], "RADAR_FRONT")["prev"]]

    def edit(tables, new):
        data = open(os.path.join(nus_root, cut_radar["filename"]), "rb").read()
        (new / "probe" / "cut.pcd").write_bytes(data[:-50])            # payload short of POINTS x 43 bytes
        data = open(os.path.join(nus_root, cut_lidar["filename"]), "rb").read()
        (new / "probe" / "cut.pcd.bin").write_bytes(data[:-6])         # not a multiple of 20 bytes
        for r in tables["sample_data"]:
            r["filename"] = {cut_radar["token"]: "probe/cut.pcd", cut_lidar["token"]: "probe/cut.pcd.bin"}.get(
                r["token"], r["filename"])
        tables["ego_pose"] = [r for r in tables["ego_pose"] if r["token"] != no_pose["ego_pose_token"]]

    ds = nus_reader(nus_derived(nus_root, tmp_path, edit))
    with pytest.raises(KeyError, match=f"ego_pose.json .* token '{no_pose['ego_pose_token']}'"):
        ds[0]                                                          # RADAR_FRONT's sweep comes first
    ds.radars = ("RADAR_BACK_LEFT",)
    with pytest.raises(ValueError, match=re.escape(os.path.join(ds.root, "probe/cut.pcd")) + ": truncated"):
        ds[0]
    ds.radars = ("RADAR_BACK_RIGHT",)
    with pytest.raises(ValueError, match=re.escape(os.path.join(ds.root, "probe/cut.pcd.bin"))):
        ds[0]
    cs = ds.db.t["calibrated_sensor"].pop(cut_lidar["calibrated_sensor_token"])
    with pytest.raises(KeyError, match=cut_lidar["calibrated_sensor_token"]):
        ds[0]
    ds.db.t["calibrated_sensor"][cs["token"]] = cs
    os.remove(os.path.join(ds.root, "probe", "cut.pcd.bin"))
    with pytest.raises(FileNotFoundError, match="cut.pcd.bin"):
        ds[0]
    os.remove(os.path.join(ds.root, NUS_VERSION, "sample_annotation.json"))
    with pytest.raises(FileNotFoundError, match="sample_annotation.json"):
        nus_reader(ds.root)


def test_two_training_steps_on_the_nuscenes_fixture(nus_root, tmp_path):
    """`--data nuscenes` end to end at reduced resolution: two steps, checkpoint, finite losses."""
    import train as train_mod
    flags = ["--bev_h", "8", "--bev_w", "8", "--dim", "16", "--heads", "2", "--layers", "1", "--ffn_dim", "32",
             "--mig_groups", "2", "--occ_bins", "4", "--radar_pfn_dim", "8", "--img_h", "90", "--img_w", "160",
             "--n_cam", "6", "--n_sweeps", "6", "--n_future", "1", "--n_future_eval", "2", "--steps", "2",
             "--batch_size", "2", "--camera_baseline", "false", "--evaluate", "false"]
    train_mod.main(["--tiny", *flags, "--data", "nuscenes", "--dataroot", nus_root, "--version", NUS_VERSION,
                    "--out_dir", str(tmp_path)])
    ckpt = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert ckpt["step"] == 2 and all(math.isfinite(h["loss"]) for h in ckpt["history"])


# ============================================================================================
# detect.py: the downstream CenterPoint-style detector
# ============================================================================================
DET_PC = [-25.6, -25.6, -2.0, 25.6, 25.6, 4.0]
DET_HW = (32, 32)                                            # 1.6 m cells


def hand_boxes():
    """Well-separated boxes (x, y, z, l, w, h, yaw, vx, vy), one on the x_max edge, yaws near +-pi."""
    boxes = torch.tensor([[4.2, -5.2, 0.8, 4.5, 1.9, 1.6, 0.0, 8.0, 0.0],   # x cell frac > 0.5
                          [-12.1, 6.7, 1.5, 8.0, 2.5, 3.0, -3.1, -6.0, 0.3],
                          [10.0, 14.9, 0.9, 0.6, 0.6, 1.8, 1.57, 0.0, 1.5],
                          [-20.05, -18.4, 0.85, 1.8, 0.6, 1.7, 3.1, -2.0, -0.5],
                          [25.6, 0.1, 0.8, 4.4, 1.8, 1.5, 0.3, 5.0, 1.0]])
    return boxes, torch.tensor([0, 1, 2, 3, 0])


def dense_pred_from_targets(t, hw):
    """Turn targets into a 'perfect' prediction: heatmap logits of the target heatmap, and every
    regression map holding its target at the centre cell (zeros elsewhere)."""
    B = t["heatmap"].shape[0]
    hm = t["heatmap"].clamp(1e-6, 1 - 1e-6)
    pred = {"heatmap": torch.log(hm / (1 - hm))}
    for k, d in REG_DIMS.items():
        m = torch.zeros(B, d, hw[0] * hw[1])
        for b in range(B):
            keep = t["mask"][b]
            m[b][:, t["ind"][b][keep]] = t[k][b][keep].T
        pred[k] = m.view(B, d, *hw)
    return pred


def test_head_output_shapes_and_bias():
    head = CenterHead(16, 4, head_dim=8)
    out = head(torch.randn(2, 16, 8, 10))
    want = {"heatmap": 4, "offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2}
    assert {k: tuple(v.shape) for k, v in out.items()} == {k: (2, c, 8, 10) for k, c in want.items()}
    assert torch.allclose(head.branches["heatmap"][-1].bias, torch.full((4,), -2.19))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        head(torch.randn(16, 8, 10))


def test_gaussian_radius_meets_min_overlap():
    """At the returned radius the worst of the three CenterNet displacements has IoU = min_overlap."""
    h, w, o = torch.tensor([2.8, 5.0, 0.4, 10.0]), torch.tensor([1.2, 1.6, 0.4, 3.0]), 0.1
    r = gaussian_radius(h, w, o)
    shifted = (h - r) * (w - r) / (2 * h * w - (h - r) * (w - r))
    shrunk = (h - 2 * r) * (w - 2 * r) / (h * w)
    grown = h * w / ((h + 2 * r) * (w + 2 * r))
    ious = torch.stack([shifted, shrunk, grown])
    assert (ious >= o - 1e-5).all() and torch.allclose(ious.min(0).values, torch.full_like(h, o), atol=1e-5)


def test_targets_peak_at_centre_and_round_trip_through_decode():
    boxes, labels = hand_boxes()
    t = detection_targets([boxes], [labels], DET_PC, DET_HW, len(CLASSES))
    assert t["heatmap"].shape == (1, 4, 32, 32) and t["mask"].all()
    cw = ((boxes[:, 0] - DET_PC[0]) / 1.6).floor().long().clamp(max=31)
    ch = ((boxes[:, 1] - DET_PC[1]) / 1.6).floor().long()
    assert torch.equal(t["ind"][0], ch * 32 + cw)
    for k in range(len(boxes)):
        assert t["heatmap"][0, labels[k], ch[k], cw[k]] == 1.0
    assert int((t["heatmap"] == 1).sum()) == len(boxes)                # one peak per box, nowhere else
    assert 0 < t["heatmap"][0, 0, ch[0], cw[0] + 1] < 1                  # a Gaussian, not a single cell
    det = decode(dense_pred_from_targets(t, DET_HW), DET_PC, score_thresh=0.5, top_k=50)[0]
    assert len(det["boxes"]) == len(boxes)
    order = torch.tensor([int(torch.cdist(b[None, :2], det["boxes"][:, :2]).argmin()) for b in boxes])
    got = det["boxes"][order]
    assert torch.equal(det["labels"][order], labels)
    yaw_err = torch.remainder(got[:, 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert yaw_err.abs().max() < 1e-4
    keep = [0, 1, 2, 3, 4, 5, 7, 8]
    assert (got[:, keep] - boxes[:, keep]).abs().max() < 1e-4


def test_decode_hand_made_heatmap_two_peaks():
    B, C, H, W = 1, 4, 8, 8
    pc = [0.0, 0.0, -2.0, 8.0, 16.0, 4.0]                               # dx = 1, dy = 2
    pred = {"heatmap": torch.full((B, C, H, W), -10.0)}
    pred["heatmap"][0, 2, 3, 5] = 2.0                                   # peak A (class 2)
    pred["heatmap"][0, 2, 3, 6] = 1.5                                   # its neighbour: suppressed by the max-pool
    pred["heatmap"][0, 0, 6, 1] = 1.0                                   # peak B (class 0)
    pred.update({k: torch.zeros(B, d, H, W) for k, d in REG_DIMS.items()})
    pred["rot"][:, 1] = 1.0                                             # yaw 0
    pred = {k: v.contiguous(memory_format=torch.channels_last) for k, v in pred.items()}   # as convs may return
    out = decode(pred, pc, score_thresh=0.3, top_k=10)[0]
    assert out["labels"].tolist() == [2, 0]
    assert torch.allclose(out["scores"], torch.sigmoid(torch.tensor([2.0, 1.0])))
    assert torch.allclose(out["boxes"][:, :2], torch.tensor([[5.5, 7.0], [1.5, 13.0]]))
    assert torch.allclose(out["boxes"][:, 3:6], torch.ones(2, 3)) and (out["boxes"][:, 6] == 0).all()


def test_detection_loss_is_finite_and_prefers_the_truth():
    boxes, labels = hand_boxes()
    t = detection_targets([boxes, boxes[:0]], [labels, labels[:0]], DET_PC, DET_HW, 4)   # second sample: no boxes
    good = dense_pred_from_targets(t, DET_HW)
    bad = {k: v + 0.5 * torch.randn_like(v) for k, v in good.items()}
    lg, lb = detection_loss(good, t), detection_loss(bad, t)
    assert all(torch.isfinite(v) for v in lg.values())
    assert lg["reg"] < 1e-4 and lg["loss"] < lb["loss"]
    extreme = {k: v * 1e4 for k, v in bad.items()}                      # saturated logits stay finite
    assert torch.isfinite(detection_loss(extreme, t)["loss"])


def _gt_set():
    boxes, labels = hand_boxes()
    other = boxes[:3].clone()
    other[:, 1] += 3.0
    return [{"boxes": boxes, "labels": labels}, {"boxes": other, "labels": labels[:3]}]


def test_metrics_perfect_and_shifted():
    gts = _gt_set()
    perfect = [{"boxes": g["boxes"], "labels": g["labels"], "scores": torch.linspace(0.9, 0.5, len(g["boxes"]))}
               for g in gts]
    m = evaluate_detections(perfect, gts)
    assert m["mAP"] == pytest.approx(1.0) and m["NDS"] == pytest.approx(1.0)
    for k in ("mATE", "mASE", "mAOE", "mAVE"):
        assert m[k] == pytest.approx(0.0, abs=1e-6)
    shifted = [{**p, "boxes": p["boxes"] + torch.tensor([1.5, 0, 0, 0, 0, 0, 0, 0, 0])} for p in perfect]
    m = evaluate_detections(shifted, gts)
    for name in CLASSES:
        assert [m["AP"][name][t] for t in ("0.5", "1.0", "2.0", "4.0")] == pytest.approx([0, 0, 1, 1])
    assert m["mAP"] == pytest.approx(0.5) and m["mATE"] == pytest.approx(1.5, abs=1e-5)


def test_metrics_hand_computed_ap_and_absent_class():
    """3 GT cars; detections in score order TP, FP, FP, TP, TP: precision 1, 1/2, 1/3, 1/2, 3/5 at recall
    1/3, 1/3, 1/3, 2/3, 1. Interpolated (envelope) precision: 1 up to recall 1/3, 3/5 above, so over the
    recall bins 0.11 ... 1: 23 bins at 1, 67 at 3/5; AP = (23 * 0.9 + 67 * 0.5) / 90 / 0.9.
    A pedestrian detected 10 m from its GT: AP 0 and TP errors 1 (no true positive)."""
    gt = torch.zeros(4, 9)
    gt[:, 3:6] = torch.tensor([4.5, 1.9, 1.6])
    gt[:, 0] = torch.tensor([0.0, 20.0, -20.0, 5.0])
    pred = gt[[0, 0, 0, 1, 2, 3]].clone()
    pred[[1, 2], 1] = torch.tensor([10.0, -10.0])                      # far from any GT: FPs
    pred[5, 1] = 10.0                                                   # the pedestrian, 10 m off
    labels = torch.tensor([0, 0, 0, 0, 0, 2])
    m = evaluate_detections([{"boxes": pred, "scores": torch.tensor([0.9, 0.8, 0.7, 0.6, 0.5, 0.9]), "labels": labels}],
                            [{"boxes": gt, "labels": torch.tensor([0, 0, 0, 2])}])
    want = (23 * 0.9 + 67 * 0.5) / 90 / 0.9
    assert m["AP"]["car"]["2.0"] == pytest.approx(want)
    assert m["per_class"]["pedestrian"]["AP"] == 0 and m["per_class"]["pedestrian"]["ATE"] == 1.0
    assert m["AP"]["truck"] is None and m["n_gt"]["truck"] == 0       # no GT: excluded from the means
    assert m["mAP"] == pytest.approx(want / 2) and m["mATE"] == pytest.approx(0.5)


def test_focal_loss_against_the_formula():
    """CenterNet focal loss (alpha 2, beta 4) computed cell by cell in float64, normalised by #objects."""
    torch.manual_seed(0)
    boxes, labels = hand_boxes()
    t = detection_targets([boxes[:2]], [labels[:2]], DET_PC, DET_HW, 4)
    pred = {"heatmap": torch.randn(1, 4, *DET_HW) * 3}
    pred.update({k: torch.zeros(1, d, *DET_HW) for k, d in REG_DIMS.items()})
    pos = t["heatmap"] == 1
    for logits in (pred["heatmap"], torch.where(pos, 0.0, -30.0)):    # random; then positives only (p = 1/2)
        pred["heatmap"] = logits
        total = 0.0
        for x, y in zip(logits.flatten().tolist(), t["heatmap"].flatten().tolist()):
            p = 1 / (1 + math.exp(-x))
            total += -math.log(p) * (1 - p) ** 2 if y == 1 else -math.log(1 - p) * p ** 2 * (1 - y) ** 4
        assert float(detection_loss(pred, t)["hm"]) == pytest.approx(total / 2, rel=1e-4)
    assert total == pytest.approx(2 * math.log(2) / 4, rel=1e-3)


def _save_pretraining_ckpt(path, cfg):
    torch.manual_seed(3)
    model = CRISP(cfg)
    opt = torch.optim.AdamW(model.parameters())
    train_mod.save_checkpoint(str(path), model, opt, 1, cfg, train_mod.TrainConfig())
    return model


def test_load_pretrained_backbone_only(tmp_path):
    cfg = small_cfg()
    path = tmp_path / "ckpt.pt"
    _save_pretraining_ckpt(path, cfg)
    state = torch.load(path, weights_only=True)["model"]
    torch.manual_seed(4)                                                # a different random init
    det = CRISPDetector(cfg)
    info = det.load_pretrained(str(path))
    own = det.crisp.state_dict()
    assert own and all(k.startswith(CRISP.BACKBONE_PREFIXES) for k in own)
    assert all(torch.equal(v, state[k]) for k, v in own.items())        # every backbone weight, by name
    n_dec = sum(k.startswith("decoder.") for k in state)
    assert n_dec > 0 and info["skipped_decoder"] == n_dec and info["loaded"] == len(own)
    assert not any(k.startswith("decoder.") for k in info["loaded_keys"])
    assert not any("decoder" in k for k in det.state_dict())


def test_load_pretrained_refuses_mismatch(tmp_path):
    cfg = small_cfg()
    path = tmp_path / "ckpt.pt"
    _save_pretraining_ckpt(path, replace(cfg, dim=24, ffn_dim=32))
    with pytest.raises(ValueError, match="dim"):
        CRISPDetector(cfg).load_pretrained(str(path))
    _save_pretraining_ckpt(path, cfg)                                   # right config, a weight missing
    ckpt = torch.load(path, weights_only=True)
    ckpt["model"].pop(next(k for k in ckpt["model"] if k.startswith("encoder.")))
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="missing"):
        CRISPDetector(cfg).load_pretrained(str(path))


def test_detector_runs_without_lidar_and_trains_the_backbone():
    cfg = small_cfg()
    batch = {k: v for k, v in small_batch(cfg).items() if k not in ("lidar_points", "lidar_origin", "fut_cur_to_prev")}
    torch.manual_seed(0)
    det = CRISPDetector(cfg)
    out = det.loss(batch)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    assert det.crisp.encoder.layers[-1].ffn.net[0].weight.grad.abs().sum() > 0
    assert det.head.branches["vel"][-1].weight.grad.abs().sum() > 0


def test_train_detector_smoke_deterministic():
    cfg = small_cfg()
    batch = small_batch(cfg)                                            # B = 2, cached by test_crisp
    samples = [{k: (v[i] if isinstance(v, list) or (torch.is_tensor(v) and k != "img_shape") else v)
                for k, v in batch.items()} for i in range(2)]          # back to per-scene samples
    tc = train_mod.TrainConfig(steps=2, batch_size=2, warmup=1, log_every=100)
    runs = [train_detector(cfg, tc, samples, samples[:1], "", 0.5, log=lambda m: None)[1] for _ in range(2)]
    assert runs[0]["labelled_scenes"] == 1 and runs[0]["task"] == "detect"
    assert runs[0]["metrics"] == runs[1]["metrics"]


def test_label_efficiency_table(tmp_path):
    cfg = small_cfg()
    path = tmp_path / "ckpt.pt"
    _save_pretraining_ckpt(path, cfg)
    batch = small_batch(cfg)
    samples = [{k: (v[i] if isinstance(v, list) or (torch.is_tensor(v) and k != "img_shape") else v)
                for k, v in batch.items()} for i in range(2)]
    lines = []
    tc = train_mod.TrainConfig(steps=1, batch_size=2, warmup=1, log_every=100)
    from detect import label_efficiency
    res = label_efficiency(cfg, tc, samples, samples, str(path), lines.append, fractions=(0.5, 1.0))
    assert list(res["rows"]) == ["0.5", "1.0"] and res["rows"]["0.5"]["scratch"]["labelled_scenes"] == 1
    assert any("loaded" in l for l in lines) and sum(l.lstrip().startswith(("0.5", "1 ")) for l in lines) == 2
