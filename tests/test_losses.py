"""Tests of losses.py and of the ray utilities of decoder.py, against brute-force references."""
import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from losses import (chamfer_distance, chamfer_loss, crop_to_range, dense_occupancy_loss, nearest, occupancy_targets,
                    occupancy_to_points, points_to_occupancy, pretrain_loss, ray_aee, ray_depths, sample_volume,
                    sparse_ray_loss, vidar_dense_loss, vidar_render)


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


def test_chamfer_gradient_matches_finite_differences():
    """chamfer_distance says it is differentiable: gradcheck in float64 with chunks dividing neither set
    (the running minima over blocks must not break the graph)."""
    p = rand_points(23, 8).requires_grad_()
    g = rand_points(31, 9)
    assert torch.autograd.gradcheck(lambda x: chamfer_distance(x, g, chunk=7), (p,))
    assert torch.autograd.gradcheck(lambda x: chamfer_distance(g, x, chunk=7), (p,))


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


# ---- ViDAR's dense voxel loss ----
VSHAPE = (8, 12, 16)  # (Z, H, W) over PC: voxels 1.25 x 1.67 x 0.5 m, not cubes; 4 x 3 x 2 dense rays


def naive_vidar_dense_loss(logits, origin, points, pc_range, generator=None, interval=4):
    """Loop transcription of ViDAR's dense voxel loss (vidar_head_base.py: the `use_dense_loss` branch of
    `loss`, `_get_grid_features`, `_custom_gumbel_softmax_distance`), float64, one ray at a time:
    trilinear sampling by hand (voxel i centred at i + 1/2, zero outside the grid), an explicit Gumbel-max
    draw from uniforms U (R, K) of `generator` (None: no noise), the straight-through depth, a brute-force
    Chamfer.
    Differentiable in the logits. -> (loss, rendered points (R', 3) in grid units relative to the origin)."""
    Z, H, W = logits.shape
    size = (W, H, Z)
    lo, hi = pc_range[:3], pc_range[3:]

    def grid(p):
        return [(float(p[i]) - lo[i]) / (hi[i] - lo[i]) * size[i] for i in range(3)]

    def logit(s):
        if any(v <= 0 or v >= n for v, n in zip(s, size)):
            return None                                                  # outside: -inf
        c = [v - 0.5 for v in s]
        f = [math.floor(v) for v in c]
        acc = logits.new_zeros(())
        for di in (0, 1):
            for dj in (0, 1):
                for dk in (0, 1):
                    i, j, k = f[0] + di, f[1] + dj, f[2] + dk
                    w = (1 - abs(c[0] - i)) * (1 - abs(c[1] - j)) * (1 - abs(c[2] - k))
                    if 0 <= i < W and 0 <= j < H and 0 <= k < Z:
                        acc = acc + w * logits[k, j, i]
        return acc

    o = grid(origin)
    n = [max(1, s // interval) for s in size]
    corners = [[a, b, c] for a in (0, W) for b in (0, H) for c in (0, Z)]
    far = max(math.dist(o, q) for q in corners)
    K = max(1, math.floor(far - 0.5) + 1)                                # t_k = k + 1/2 <= far
    uniforms = None if generator is None else torch.rand(n[0] * n[1] * n[2], K, generator=generator,
                                                          dtype=torch.float64)
    rendered, r = [], -1
    for i in range(n[0]):
        for j in range(n[1]):
            for k in range(n[2]):
                r += 1
                c = [(i + 0.5) * W / n[0], (j + 0.5) * H / n[1], (k + 0.5) * Z / n[2]]
                length = math.dist(c, o)
                u = [(c[a] - o[a]) / length for a in range(3)]
                samples = [(q + 0.5, logit([o[a] + (q + 0.5) * u[a] for a in range(3)])) for q in range(K)]
                finite = [(q, t, l) for q, (t, l) in enumerate(samples) if l is not None]
                if not finite:
                    continue
                noise = [0.0] * K if uniforms is None else [-math.log(-math.log(float(v))) for v in uniforms[r]]
                q_star = max(finite, key=lambda e: e[2].item() + noise[e[0]])[0]
                z = torch.stack([l for _, _, l in finite])
                p = torch.exp(z - z.max()) / torch.exp(z - z.max()).sum()
                p_next = sum((pq for (q, _, _), pq in zip(finite, p) if q > q_star), logits.new_zeros(()))
                depth = samples[q_star][0] * (1 - p_next.detach() + p_next)
                rendered.append(torch.stack([u[a] * depth for a in range(3)]))
    gt = [[g[a] - o[a] for a in range(3)] for g in map(grid, points) if all(0 < g[a] < size[a] for a in range(3))]
    if not gt or not rendered:
        return logits.sum() * 0, rendered
    pts = torch.stack(rendered)
    return brute_chamfer(0.1 * pts, 0.1 * torch.tensor(gt, dtype=torch.float64)), pts


def _vidar_case(seed, shape=VSHAPE):
    g = torch.Generator().manual_seed(seed)
    logits = (3 * torch.randn(shape, generator=g, dtype=torch.float64)).requires_grad_()
    origin = torch.tensor([1.3, -0.7, 0.4], dtype=torch.float64) + 0.5 * torch.randn(3, generator=g).double()
    pts = rand_points(150, seed, lo=(-12.0, -12.0, -2.5), hi=(12.0, 12.0, 2.5))     # some outside the volume
    return logits, origin, pts


@pytest.mark.parametrize("shape", [VSHAPE, (6, 10, 14), (2, 8, 8)])   # sizes the interval does not divide; Z < 4
@pytest.mark.parametrize("seed", [0, 1])
def test_vidar_dense_loss_equals_the_naive_transcription(shape, seed):
    logits, origin, pts = _vidar_case(seed, shape)
    for noise in (True, False):
        o, u, depth = vidar_render(logits, origin, PC, noise=noise, generator=torch.Generator().manual_seed(seed))
        gen = torch.Generator().manual_seed(seed) if noise else None
        ref, ref_pts = naive_vidar_dense_loss(logits, origin, pts, PC, gen)
        torch.testing.assert_close(u * depth[:, None], ref_pts, rtol=1e-10, atol=1e-10)
        loss = vidar_dense_loss(logits, origin, pts, PC, noise=noise, generator=torch.Generator().manual_seed(seed))
        torch.testing.assert_close(loss, ref, rtol=1e-10, atol=1e-12)
        grad, = torch.autograd.grad(loss, logits)
        ref_grad, = torch.autograd.grad(ref, logits)
        torch.testing.assert_close(grad, ref_grad, rtol=1e-8, atol=1e-12)
        assert loss > 0 and grad.abs().sum() > 0


def test_vidar_dense_loss_gradient_is_the_straight_through_factors():
    # d L / d logits = sum_j (d L / d p_j . p_j) d P_j / d logits: the Chamfer gradient at the detached
    # points p_j = t_{k*} u_j times the gradient of the mass beyond the drawn depth, and nothing else
    logits, origin, pts = _vidar_case(3)
    loss = vidar_dense_loss(logits, origin, pts, PC, generator=torch.Generator().manual_seed(3))
    grad, = torch.autograd.grad(loss, logits)
    o, u, depth = vidar_render(logits, origin, PC, generator=torch.Generator().manual_seed(3))
    p_next = depth / depth.detach() - 1                                   # P_j - sg(P_j): 0 in value, P_j's gradient
    p = (u * depth[:, None]).detach().requires_grad_()
    size = torch.tensor(VSHAPE[::-1], dtype=torch.float64)
    gt = (pts - torch.tensor(PC[:3])) / (torch.tensor(PC[3:]) - torch.tensor(PC[:3])) * size
    gt = gt[((gt > 0) & (gt < size)).all(1)] - o
    dl_dp, = torch.autograd.grad(brute_chamfer(0.1 * p, 0.1 * gt), p)
    expected, = torch.autograd.grad(((dl_dp * p).sum(1) * p_next).sum(), logits)
    torch.testing.assert_close(grad, expected, rtol=1e-8, atol=1e-12)
    assert expected.abs().sum() > 0


@pytest.mark.parametrize("noise", [False, True])
def test_vidar_render_puts_points_on_a_wall(noise):
    vol = torch.full(SHAPE, -10.0, dtype=torch.float64)
    vol[:, :, 12] = 10.0                                                  # wall: voxel column x = 12, centre 12.5
    torch.manual_seed(0)
    o, u, depth = vidar_render(vol, torch.zeros(3, dtype=torch.float64), PC, noise=noise)
    assert torch.allclose(o, torch.tensor([20.0, 20.0, 4.0], dtype=torch.float64))
    pts = o + u * depth[:, None]                                          # grid units
    meet = o + (12.5 - o[0]) / u[:, :1] * u                              # where each ray meets the wall plane
    hit = (u[:, 0] < 0) & (meet[:, 1:] > 1).all(1) & (meet[:, 1:] < torch.tensor([39.0, 7.0])).all(1)
    assert hit.sum() >= 20
    assert ((pts[hit, 0] - 12.5).abs() <= (0.5 if not noise else 1.0)).all()


def test_vidar_dense_loss_frame_without_lidar_points_inside_is_zero_and_finite():
    logits, origin, _ = _vidar_case(4)
    for pts in (torch.tensor([[30.0, 0, 0], [0, 0, 9.0]], dtype=torch.float64), torch.zeros(0, 3, dtype=torch.float64)):
        loss = vidar_dense_loss(logits, origin, pts, PC)
        grad, = torch.autograd.grad(loss, logits)
        assert loss.item() == 0 and torch.isfinite(grad).all() and (grad == 0).all()
    # in pretrain_loss it counts as 0 in the batch mean, as in ViDAR's division by the batch size
    B = 2
    logits_b = [torch.stack([logits.detach(), logits.detach()]).requires_grad_()]
    pts_b = [[_vidar_case(5)[2]], [torch.tensor([[30.0, 0, 0]], dtype=torch.float64)]]
    out = pretrain_loss(logits_b, pts_b, torch.stack([origin, origin])[:, None], PC, [1.0], 1.0, noise=False)
    alone = vidar_dense_loss(logits.detach(), origin, pts_b[0][0], PC, noise=False)
    assert torch.allclose(out["dense_0"], alone / B) and alone > 0
    out["loss"].backward()
    assert torch.isfinite(logits_b[0].grad).all()


def test_vidar_dense_loss_same_generator_same_loss():
    logits, origin, pts = _vidar_case(6)
    a = vidar_dense_loss(logits, origin, pts, PC, generator=torch.Generator().manual_seed(1))
    b = vidar_dense_loss(logits, origin, pts, PC, generator=torch.Generator().manual_seed(1))
    c = vidar_dense_loss(logits, origin, pts, PC, generator=torch.Generator().manual_seed(2))
    assert a == b and a != c
    torch.manual_seed(7)                                                  # default: the global RNG
    d = vidar_dense_loss(logits, origin, pts, PC)
    torch.manual_seed(7)
    assert vidar_dense_loss(logits, origin, pts, PC) == d
    state = torch.get_rng_state()
    vidar_dense_loss(logits, origin, pts, PC, noise=False)                 # no noise, no draw
    assert torch.equal(torch.get_rng_state(), state)


def test_pretrain_loss_sample_noise_does_not_depend_on_the_batch():
    # per-sample generators (sample_ids): a sample's Gumbel noise is the same alone (one DDP rank) or in
    # a batch, in either position, for the same global RNG state
    cases = [_vidar_case(s) for s in (7, 8)]
    logits = [torch.stack([c[0].detach() for c in cases]) for _ in range(2)]          # tau = 0, 1
    pts = [[c[2], c[2][::2]] for c in cases]
    origin = torch.stack([c[1] for c in cases])[:, None].expand(2, 2, 3)

    def dense(order, ids, seed=0):
        torch.manual_seed(seed)
        out = pretrain_loss([x[order] for x in logits], [pts[i] for i in order], origin[order], PC, [1.0, 1.0], 1.0,
                            sample_ids=ids)
        return out["dense_0"] + out["dense_1"]
    both = dense([0, 1], [11, 42])
    assert torch.allclose(both, (dense([0], [11]) + dense([1], [42])) / 2, rtol=1e-12, atol=0)
    assert torch.allclose(both, dense([1, 0], [42, 11]), rtol=1e-12, atol=0)
    assert not torch.allclose(both, dense([0, 1], [11, 42], seed=1), rtol=1e-6, atol=0)   # the key is drawn


def test_chamfer_loss_value_and_gradient_are_brute_force():
    a, b = (rand_points(40, 11) * 3).requires_grad_(), rand_points(57, 12) * 3
    loss, ref = chamfer_loss(a, b), brute_chamfer(a, b)
    torch.testing.assert_close(loss, ref, rtol=1e-10, atol=0)
    torch.testing.assert_close(torch.autograd.grad(loss, a)[0], torch.autograd.grad(ref, a)[0], rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(chamfer_loss(b, a.detach()), chamfer_distance(a.detach(), b), rtol=1e-10, atol=0)


def near_ties_at_50m(n=300, seed=0):
    """Queries a (n, 3) 45-55 m from the origin, each 1 cm from its nearest point b[i] and 1.2 cm from a decoy
    b[n + i] (the squared distances 1e-4 and 1.44e-4 m^2); the other points of b lie 0.2 m away or more. Rounded
    to float32, as a float32 search sees them; the nearest point stays b[i] (a 2 mm margin, >> the rounding)."""
    g = torch.Generator().manual_seed(seed)
    ang = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    r = 45 + 10 * torch.rand(n, generator=g, dtype=torch.float64)
    base = torch.stack([r * ang.cos(), r * ang.sin(), 2 * torch.rand(n, generator=g, dtype=torch.float64) - 1], 1)

    def unit():
        return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=1)
    a = base + 0.01 * unit()
    b = torch.cat([base, a + 0.012 * unit()])
    return a.float(), b.float()


def test_nearest_is_a_direct_search_in_float32_at_50_m():
    a, b = near_ties_at_50m()
    d64 = ((a.double()[:, None] - b.double()[None]) ** 2).sum(-1)           # float64 direct search, same points
    ref = d64.argmin(1)
    assert torch.equal(ref, torch.arange(len(a)))
    for chunk in (1024, 7):
        idx = nearest(a, b, chunk=chunk)
        assert idx.dtype == torch.long and torch.equal(idx, ref)
    with torch.autocast("cpu", dtype=torch.bfloat16):                    # autocast does not reach the search
        assert torch.equal(nearest(a, b), ref)
    # the expansion argmin |b|^2 - 2 a.b in float32 confuses the two (rounding ~1e-4 m^2 at 2500 m^2)
    expansion = ((b * b).sum(1) - 2 * a @ b.T).argmin(1)
    assert (expansion != ref).sum() > len(a) // 10
    with pytest.raises(ValueError, match="at least one point"):
        nearest(a, b[:0])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        nearest(a[:, :2], b)


def test_chamfer_loss_gradient_at_50_m_is_the_float64_one():
    a, b = near_ties_at_50m(seed=1)
    p, p64 = a.clone().requires_grad_(), a.double().requires_grad_()
    loss, want = chamfer_loss(p, b), brute_chamfer(p64, b.double())
    torch.testing.assert_close(loss.double(), want, rtol=1e-6, atol=0)              # float32 rounding: ~2e-8
    (g,), (g64,) = torch.autograd.grad(loss, p), torch.autograd.grad(want, p64)
    assert float((g.double() - g64).norm() / g64.norm()) < 1e-6                      # ~5e-8


def test_losses_and_metrics_ignore_autocast():
    """Under CPU bf16 autocast pretrain_loss (both L_dense) equals its float32 value: loss and gradients within
    rtol 1e-6 (float32 rounding; the computation is the same, autocast off inside). Without that, the Chamfer
    search's matmul runs in bf16 and the dense term moves by about 1 % on this grid. Logits that arrive in bf16
    are computed on as float32. chamfer_distance and ray_aee likewise."""
    B, T1 = 2, 2
    g = torch.Generator().manual_seed(5)
    logits = [torch.randn(B, *SHAPE, generator=g, requires_grad=True) for _ in range(T1)]
    pts = [[rand_points(300, 10 * b + t, dtype=torch.float32) for t in range(T1)] for b in range(B)]
    origin = torch.tensor([0.5, -0.3, 1.0]).expand(B, T1, 3)

    def run(dense, autocast, x=logits):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out = pretrain_loss(x, pts, origin, PC, [1.0, 0.5], 0.7, dense_loss=dense,
                                generator=torch.Generator().manual_seed(3))
        return out, torch.autograd.grad(out["loss"], x)
    for dense in ("vidar", "bce"):
        (ref, g_ref), (got, g_got) = run(dense, False), run(dense, True)
        for k in ref:
            assert got[k].dtype == torch.float32
            torch.testing.assert_close(got[k], ref[k], rtol=1e-6, atol=0)
        for a, b in zip(g_got, g_ref):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9)
    bf = [x.detach().bfloat16().requires_grad_() for x in logits]
    (got, g_got), (ref, g_ref) = run("vidar", True, bf), run("vidar", False, [x.detach().float().requires_grad_()
                                                                              for x in bf])
    torch.testing.assert_close(got["loss"], ref["loss"], rtol=1e-6, atol=0)
    for a, b in zip(g_got, g_ref):
        assert a.dtype == torch.bfloat16 and torch.equal(a, b.bfloat16())
    p, q = rand_points(200, 1, dtype=torch.float32) * 5, rand_points(150, 2, dtype=torch.float32) * 5
    o = torch.tensor([0.5, -0.3, 1.0])
    cd, aee = chamfer_distance(p, q), ray_aee(p, q, o)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert chamfer_distance(p, q) == cd and ray_aee(p, q, o)["aee"] == aee["aee"]


# ---- pretrain_loss ----
def test_pretrain_loss_total_and_validation():
    B, T1 = 2, 3
    g = torch.Generator().manual_seed(2)
    logits = [torch.randn(B, *SHAPE, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(T1)]
    pts = [[rand_points(50 + 10 * b + tau, 10 * b + tau) for tau in range(T1)] for b in range(B)]
    origin = torch.randn(B, T1, 3, generator=g, dtype=torch.float64) * 0.5
    w, lam = [1.0, 0.5, 2.0], 0.7
    out = pretrain_loss(logits, pts, origin, PC, w, lam, dense_loss="bce")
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
    # the default L_dense is ViDAR's: one Gumbel draw per volume, tau then b, from the generator
    out = pretrain_loss(logits, pts, origin, PC, w, lam, generator=torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(4)
    dense = [[vidar_dense_loss(logits[t][b], origin[b, t], pts[b][t], PC, generator=g) for b in range(B)]
             for t in range(T1)]
    assert all(torch.allclose(out[f"dense_{t}"], torch.stack(dense[t]).mean()) for t in range(T1))
    assert torch.allclose(out["loss"], sum(w[t] * (out[f"occ_{t}"] + lam * out[f"dense_{t}"]) for t in range(T1)))
    with pytest.raises(ValueError, match="dense_loss"):
        pretrain_loss(logits, pts, origin, PC, w, lam, dense_loss="chamfer")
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
