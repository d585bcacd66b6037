"""bev_fast.py's CPU-tuned path against bev.py's plain one: same values and gradients, module by module and for
the whole model, and `use_fast` changes no parameter, buffer or state-dict key. Tolerance: float64 1e-12;
float32 1e-4 absolute and relative (the largest difference seen is 1.3e-5: sums over float32 weights of
O(1), taken in another order). The plain path itself is pinned to the naive references of naive.py in
test_equations.py, test_bevformer.py and test_crisp.py.

Shapes expose axis mistakes: non-square BEV grids and levels, batch 2, 2-3 heads, 2-3 levels, 3-8 points,
4 pillar anchors, cameras that see a query 0, 1 or 2 times.
"""
import copy
import math

import pytest
import torch

import bev
import bev_fast
from bev import DeformAttn, SpatialCrossAttention, TemporalSelfAttention, flatten_levels, pillar_points, \
    project_to_cameras
from bev_fast import FastDeformAttn, FastSpatialCrossAttention, FastTemporalSelfAttention, use_fast
from crisp import CRISP, CRISPConfig
from naive import DT, camera, randomize, se2

TOL = {torch.float64: dict(rtol=1e-12, atol=1e-12), torch.float32: dict(rtol=1e-4, atol=1e-4)}
PC = [-16.0, -6.0, -2.0, 16.0, 6.0, 4.0]     # 32 m x 12 m
BH, BW = 4, 8                                # cells 4 m along x, 3 m along y
IMG_HW = (24, 40)


def rand(g, *shape, dtype=DT):
    return torch.randn(*shape, generator=g, dtype=DT).to(dtype)


def plain_and_fast(module, seed, dtype):
    """(plain, fast) copies of `module` with the same random non-trivial weights, in eval mode."""
    plain = randomize(module.double(), seed).to(dtype).eval()
    return plain, use_fast(copy.deepcopy(plain))


def assert_same_forward_and_gradients(plain, fast, inputs, dtype):
    """Forward, then the gradients of a random projection of the output w.r.t. every parameter and input."""
    outs, grads = [], []
    for module in (plain, fast):
        xs = [x.detach().clone().requires_grad_(x.is_floating_point()) if torch.is_tensor(x) else x for x in inputs]
        out = module(*xs)
        out.mul(torch.linspace(-1, 2, out.numel(), dtype=dtype).view(out.shape)).sum().backward()
        outs.append(out)
        grads.append([p.grad for p in module.parameters()] + [x.grad for x in xs if torch.is_tensor(x) and x.grad is not None])
    torch.testing.assert_close(outs[1], outs[0], **TOL[dtype])
    assert len(grads[0]) == len(grads[1]) and all(g is not None for g in grads[0])
    for g_fast, g_plain in zip(grads[1], grads[0]):
        torch.testing.assert_close(g_fast, g_plain, **TOL[dtype])
    assert outs[0].abs().max() > 1e-2                                        # not a trivial zero


# --------------------------------------------------------------------------- the sampling core

@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ms_deform_attn_fast_equals_plain_forward_and_backward(dtype):
    g = torch.Generator().manual_seed(0)
    shapes = torch.tensor([[4, 6], [3, 2], [1, 5]])
    B, Nq, heads, d, P = 2, 7, 3, 4, 5
    value = rand(g, B, int(shapes.prod(1).sum()), heads, d, dtype=dtype)
    loc = (torch.rand(B, Nq, heads, len(shapes), P, 2, generator=g, dtype=DT) * 1.4 - 0.2).to(dtype)   # some outside
    attn = torch.rand(B, Nq, heads, len(shapes), P, generator=g, dtype=DT).to(dtype)
    outs = []
    for f in (bev.ms_deform_attn, bev_fast.ms_deform_attn):
        args = [t.clone().requires_grad_() for t in (value, loc, attn)]
        out = f(args[0], shapes, args[1], args[2])
        out.square().sum().backward()
        outs.append((out, *[a.grad for a in args]))
    for fast, plain in zip(*outs[::-1]):
        torch.testing.assert_close(fast, plain, **TOL[dtype])


@pytest.mark.parametrize("f", [bev.ms_deform_attn, bev_fast.ms_deform_attn])
def test_both_cores_reject_levels_that_do_not_match_the_value(f):
    value, loc, attn = torch.zeros(1, 10, 1, 2), torch.zeros(1, 3, 1, 2, 4, 2), torch.zeros(1, 3, 1, 2, 4)
    with pytest.raises(ValueError, match=r"S = sum\(H_l \* W_l\) = 12, got 10"):
        f(value, torch.tensor([[2, 3], [3, 2]]), loc, attn)
    with pytest.raises(ValueError, match=r"spatial_shapes: expected shape \(2, 2\)"):
        f(value, torch.tensor([[2, 5]]), loc, attn)


# --------------------------------------------------------------------------- the modules

@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("anchors", [1, 4])
def test_deform_attn_fast_equals_plain(dtype, anchors):
    g = torch.Generator().manual_seed(1)
    plain, fast = plain_and_fast(DeformAttn(12, 3, levels=2, points=8, n_anchors=anchors), 2, dtype)
    value, shapes = flatten_levels([rand(g, 2, 12, 4, 6, dtype=dtype), rand(g, 2, 12, 2, 3, dtype=dtype)])
    ref = torch.rand(2, 9, anchors, 2, generator=g, dtype=DT).to(dtype)
    assert_same_forward_and_gradients(plain, fast, [rand(g, 2, 9, 12, dtype=dtype), value, shapes, ref], dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("radar_prime, temporal_gate, history, cur", [
    (True, True, True, False), (True, False, False, False), (False, False, True, True), (False, True, False, False)])
def test_tsa_fast_equals_plain(dtype, radar_prime, temporal_gate, history, cur):
    g = torch.Generator().manual_seed(3)
    plain, fast = plain_and_fast(TemporalSelfAttention(16, 2, 3, dropout=0.3, radar_prime=radar_prime,
                                                       temporal_gate=temporal_gate), 4, dtype)
    N = BH * BW
    x = [rand(g, 2, N, 16, dtype=dtype), rand(g, 1, N, 16, dtype=dtype),
         rand(g, 2, N, 16, dtype=dtype) if history else None, rand(g, 2, N, 16, dtype=dtype) if radar_prime else None,
         (BH, BW), bev.bev_ref_points(BH, BW, dtype=dtype), rand(g, 2, N, 16, dtype=dtype) if cur else None]
    assert_same_forward_and_gradients(plain, fast, x, dtype)


def sca_inputs(g, dtype, C=16):
    """Three cameras of different yaws and intrinsics, the third blind (its image plane 1000 m up)."""
    l2i = torch.stack([torch.stack([camera(0.2 * b, 11.0, 9.0, 20.0, 12.0, 1.5), camera(1.8, 12.0, 10.0, 17.0, 10.0, 1.5),
                                    camera(0.0, 11.0, 9.0, 20.0, 12.0, -1000.0)]) for b in range(2)])
    uv, valid = project_to_cameras(pillar_points(PC, BH, BW, 4).to(DT), l2i, IMG_HW)
    hits = valid.any(-1).sum(1)
    assert {0, 1, 2} <= set(hits.flatten().tolist()) and not valid[:, 2].any()
    cam = flatten_levels([rand(g, 2 * 3, C, 6, 10, dtype=dtype), rand(g, 2 * 3, C, 3, 5, dtype=dtype)])
    return [rand(g, 2, BH * BW, C, dtype=dtype), cam, uv.to(dtype), valid]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sca_rebatched_fast_path_equals_the_plain_mean_over_every_camera(dtype):
    g = torch.Generator().manual_seed(5)
    plain, fast = plain_and_fast(SpatialCrossAttention(16, 2, levels=2, points=8, n_heights=4), 6, dtype)
    q, (value, shapes), uv, valid = sca_inputs(g, dtype)

    class Wrap(torch.nn.Module):       # the image features as a tensor input, so their gradient is compared too
        def __init__(self, sca):
            super().__init__()
            self.sca = sca

        def forward(self, q, value, uv):
            return self.sca(q, (value, shapes), uv, valid)

    assert_same_forward_and_gradients(Wrap(plain), Wrap(fast), [q, value, uv], dtype)


# --------------------------------------------------------------------------- use_fast and the whole model

def test_use_fast_swaps_classes_in_place_and_keeps_every_tensor():
    enc = bev.BEVEncoder(16, 2, 2, PC, (BH, BW), 2, 4, tsa_points=3, sca_points=8, rca_points=2, ffn_dim=24)
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    names = [n for n, _ in enc.named_parameters()] + [n for n, _ in enc.named_buffers()]
    assert use_fast(enc) is enc
    kinds = {type(m) for m in enc.modules()}
    assert {FastDeformAttn, FastTemporalSelfAttention, FastSpatialCrossAttention} <= kinds
    assert not kinds & {DeformAttn, TemporalSelfAttention, SpatialCrossAttention}
    assert isinstance(enc.layers[0].rca.attn, DeformAttn) and isinstance(enc.layers[0].tsa, TemporalSelfAttention)
    assert [n for n, _ in enc.named_parameters()] + [n for n, _ in enc.named_buffers()] == names
    assert all(torch.equal(v, before[k]) for k, v in enc.state_dict().items()) and enc.state_dict().keys() == before.keys()
    use_fast(enc)                                                            # idempotent
    assert type(enc.layers[1].sca.attn) is FastDeformAttn


def model_cfg(camera_only):
    kw = dict(modality="camera", rendering="latent", render_layer=0, radar_prime=False, temporal_gate=False,
              ego_aware=False, calibrate=False) if camera_only else dict(radar_pillar=2.0)   # radar grid 6 x 16
    return CRISPConfig.preset("tiny", pc_range=PC, bev_h=BH, bev_w=BW, dim=16, heads=2, layers=2, ffn_dim=24,
                              mig_groups=4, radar_pfn_dim=6, img_h=IMG_HW[0], img_w=IMG_HW[1], n_cam=3, tsa_points=3,
                              rca_points=2, radar_max_points=4, history=1, dropout=0.3, latent_bins=4, occ_bins=4,
                              dec_layers=2, dec_points=3, n_future=2, w_tau=[1.0] * 3, **kw)


def model_batch(dtype, B=2, T=2):
    g = torch.Generator().manual_seed(7)
    cams = torch.stack([torch.stack([camera(0.3 * b, 11.0, 9.0, 20.0, 12.0, 1.5), camera(1.8, 12.0, 10.0, 17.0, 10.0, 1.5),
                                     camera(-2.3, 14.0, 11.0, 22.5, 13.0, 1.5)]) for b in range(B)])
    span, lo = torch.tensor([32, 12, 6, 1, 4, 4, 0.2], dtype=DT), torch.tensor([16, 6, 2, 0, 2, 2, 0], dtype=DT)
    radar = lambda: (torch.rand(40, 7, generator=g, dtype=DT) * span - lo).to(dtype)   # x, y, z, rcs, v, dt
    moves = torch.stack([se2(0.2, 3.0, 0.8), se2(-0.35, 1.5, -2.0)])         # differ per step
    return {"images": rand(g, B, T, 3, 3, *IMG_HW, dtype=dtype), "img_shape": IMG_HW,
            "lidar2img": cams[:, None].expand(-1, T, -1, -1, -1).to(dtype).clone(),
            "ego_state": rand(g, B, T, 5, dtype=dtype),
            "hist_cur_to_prev": moves[None].expand(B, -1, -1, -1).to(dtype).clone(),
            "fut_cur_to_prev": moves.flip(0)[None].expand(B, -1, -1, -1).to(dtype).clone(),
            "radar": [[radar() for _ in range(T)] for _ in range(B)]}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("camera_only", [False, True])
def test_crisp_fast_by_default_and_equal_to_plain_through_backbone_and_decoder(dtype, camera_only):
    """The occupancy logits of every future frame (backbone over history, then the decoder) and the gradients
    of every parameter: CRISP(cfg) (fast) against CRISP(cfg, fast=False) with the same weights, in train mode
    with the same seed (the dropout masks are drawn alike on both paths)."""
    cfg = model_cfg(camera_only)
    torch.manual_seed(0)
    plain = randomize(CRISP(cfg, fast=False).double(), 8).to(dtype)
    torch.manual_seed(0)
    fast = CRISP(cfg).to(dtype)
    fast.load_state_dict(plain.state_dict())
    assert {type(m) for m in plain.modules()} & {FastDeformAttn, FastTemporalSelfAttention} == set()
    assert type(fast.encoder.layers[0].tsa) is FastTemporalSelfAttention and type(fast.decoder.layers[0].self_attn) is FastDeformAttn
    batch = model_batch(dtype)
    outs = []
    for model in (plain, fast):
        torch.manual_seed(1)
        logits = model.occupancy(batch, cfg.n_future)
        sum(l.mul(torch.linspace(-1, 1, l.numel(), dtype=dtype).view(l.shape)).sum() for l in logits).backward()
        outs.append((logits, {n: p.grad for n, p in model.named_parameters()}))
    (l_plain, g_plain), (l_fast, g_fast) = outs
    for a, b in zip(l_fast, l_plain):
        torch.testing.assert_close(a, b, **TOL[dtype])
    assert g_plain.keys() == g_fast.keys()
    used = [n for n, gr in g_plain.items() if gr is not None]
    assert len(used) > 0.9 * len(g_plain)
    for n in used:
        torch.testing.assert_close(g_fast[n], g_plain[n], **TOL[dtype], msg=n)
