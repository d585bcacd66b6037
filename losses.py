"""CRISP pretraining loss (Eq. (18)) and point-cloud forecasting metrics.

Eq. (18):  L = sum_{tau=0}^{T_fut} w_tau (L_occ^(tau) + lambda_dense * L_dense^(tau)),
where tau = 0 is the auxiliary current-frame prediction and tau = 1..T_fut the future ones.
  L_occ   = sparse_ray_loss (ViDAR's sparse LiDAR occupancy classification loss),
  L_dense = vidar_dense_loss (ViDAR's dense voxel loss: depths rendered on rays to every 4th voxel, Chamfer
            to the LiDAR points; the default), or dense_occupancy_loss on occupancy_targets (a per-voxel BCE,
            our alternative: dense_loss="bce").
Metrics (point cloud forecasting): chamfer_distance, ray_aee, crop_to_range; chamfer_loss is chamfer_distance
with O(N + M) autograd memory, for training.

The ray utilities (voxel_index, sample_volume, ray_depths, occupancy_to_points, points_to_occupancy)
turn an occupancy volume into a point set along rays (ViDAR's protocol) and back. Volumes are
occupancy logits (Z, H, W) per sample over pc_range; LiDAR points and origins are in the ego frame
of their own frame, metres. Depends on torch only.

Precision: every loss and metric here runs with autocast off and in float32 at least (float64 stays float64),
whatever the caller's autocast (train.py trains under bf16 autocast on CUDA): under autocast a matmul runs in
bf16, whose 8-bit mantissa makes a nearest-neighbour search or a cosine argmax meaningless, and a mean over bf16
values keeps 3 significant digits. Logits that arrive in bf16 are cast up first; gradients flow back through the cast.
"""
import contextlib
import functools
import math

import torch
import torch.nn.functional as F

_CHUNK_SAMPLES = 1 << 22  # ray samples traversed at once (~50 MB of float32 xyz)
_AUTOCAST_DEVICES = ("cpu", "cuda")


def _full_precision(fn):
    """fn run with autocast off on every device where it is on (torch.autocast(device, enabled=False))."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with contextlib.ExitStack() as stack:
            for dev in _AUTOCAST_DEVICES:
                if torch.is_autocast_enabled(dev):
                    stack.enter_context(torch.autocast(dev, enabled=False))
            return fn(*args, **kwargs)
    return run


def _at_least_fp32(*tensors):
    """The floating dtype the losses compute in: the inputs' promoted dtype, float32 at least."""
    dt = torch.float32
    for t in tensors:
        dt = torch.promote_types(dt, t.dtype if t.is_floating_point() else torch.float32)
    return dt


# --------------------------------------------------------------------------- occupancy volume <-> rays
# An occupancy volume holds the logits O of Eq. (17) for one sample, stored as (Z, H, W):
# bin k along z, row h along y, column w along x, over
# pc_range = [x_min, y_min, z_min, x_max, y_max, z_max] (metres, ego frame).
# Rays are origin + t * unit direction, t in metres.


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


@_full_precision
def sample_volume(logits, points, pc_range):
    """Trilinear logit at points (..., 3) (ego frame, metres) of a (Z, H, W) volume -> (...,), float32 at least.

    F.grid_sample, align_corners=False, zero padding; points outside the volume (any normalised
    |g| > 1) get -inf. masked_fill keeps values and gradients finite (no inf * 0).
    """
    _check_volume(logits)
    _check_xyz(points)
    logits = logits.to(_at_least_fp32(logits))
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
@_full_precision
def occupancy_to_points(logits, origins, directions, pc_range, step=None, n_samples=None, with_peak=False):
    """ViDAR's occupancy -> point set conversion (not differentiable: argmax).

    logits (Z, H, W); origins (3,) or (N, 3) and directions (N, 3) in the ego frame (directions
    are normalised here). Each ray is sampled at the fixed depths of ray_depths; depth = t at the
    argmax of the sampled logits; point = origin + unit direction * depth.
    Returns points (N, 3) and depths (N,), and with with_peak also each ray's largest sampled logit (N,).
    A ray that never enters the volume gets t_0.
    """
    _check_volume(logits)
    if directions.dim() != 2 or directions.shape[1] != 3:
        raise ValueError(f"directions must be (N, 3), got {tuple(directions.shape)}")
    N = directions.shape[0]
    if origins.shape not in ((3,), (N, 3)):
        raise ValueError(f"origins must be (3,) or (N, 3) = ({N}, 3), got {tuple(origins.shape)}")
    logits = logits.to(_at_least_fp32(logits))
    t = ray_depths(pc_range, logits.shape, step, n_samples, logits.device, logits.dtype)  # (K,)
    o = origins.to(logits.dtype).expand(N, 3)
    u = F.normalize(directions.to(logits.dtype), dim=-1)
    depths, peaks = logits.new_empty(N), logits.new_empty(N)
    chunk = max(1, _CHUNK_SAMPLES // t.numel())
    for s in range(0, N, chunk):
        pts = o[s:s + chunk, None] + u[s:s + chunk, None] * t[:, None]  # (n, K, 3)
        vals = sample_volume(logits, pts, pc_range)                    # (n, K)
        depths[s:s + chunk] = t[vals.argmax(-1)]
        peaks[s:s + chunk] = vals.amax(-1)
    points = o + u * depths[:, None]
    return (points, depths, peaks) if with_peak else (points, depths)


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


def _check_points(points, name="points"):
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {tuple(points.shape)}")


def _check_origin(origin):
    if origin.shape != (3,):
        raise ValueError(f"origin must be (3,), got {tuple(origin.shape)}")


@_full_precision
def sparse_ray_loss(logits, origin, points, pc_range, step=None, n_samples=None):
    """ViDAR's sparse LiDAR occupancy classification loss for one volume -> scalar.

    logits (Z, H, W); origin (3,) the LiDAR origin; points (M, 3) the LiDAR endpoints.
    Every ray origin -> point is a (1 + K)-way classification whose candidates are the logit at
    the LiDAR endpoint and the logits at the fixed ray samples t_k of ray_depths along the same
    ray (samples outside the volume are -inf, i.e. no candidate); the target is the endpoint.
    This is the ViDAR formulation: occupancy is scored relative to the rest of the sensor line,
    so the observed surface must beat every competing location on its ray -- exactly what the
    argmax of occupancy_to_points reads back at evaluation, so training and decoding agree.
    Rays whose endpoint lies outside the volume have no target and are dropped; the loss is the
    mean over the remaining rays. If none remain it is logits.sum() * 0: a zero still attached
    to the graph, so backward() and distributed gradient reduction need no special case.
    Memory: M * K samples are kept for backward (M ~ 30k, K = 290 at the paper's grid).
    """
    _check_points(points)
    _check_origin(origin)
    logits = logits.to(_at_least_fp32(logits))
    pts = points.to(logits.dtype)
    o = origin.to(logits.dtype)
    end = sample_volume(logits, pts, pc_range)                       # (M,)
    keep = torch.isfinite(end)
    if not bool(keep.any()):
        return logits.sum() * 0
    pts, end = pts[keep], end[keep]
    t = ray_depths(pc_range, logits.shape, step, n_samples, logits.device, logits.dtype)  # (K,)
    u = F.normalize(pts - o, dim=-1)                                 # (M', 3)
    along = sample_volume(logits, o + u[:, None] * t[:, None], pc_range)  # (M', K)
    cand = torch.cat([end[:, None], along], dim=1)                   # (M', 1 + K), target 0
    return -cand.log_softmax(dim=1)[:, 0].mean()


@torch.no_grad()
def occupancy_targets(origin, points, pc_range, occ_shape):
    """Per-voxel occupancy targets from LiDAR rays by ray traversal -> (Z, H, W) int8.

    1 = a LiDAR endpoint falls in the voxel; 0 = free space, a ray passes through the voxel
    before reaching its endpoint voxel; -1 = unobserved. Occupied wins over free.
    Traversal is vectorised: every ray is sampled at t = j * s (s = half the smallest voxel edge)
    from the origin up to its endpoint (or the volume's farthest corner) and the samples are
    scattered into voxel indices; samples inside the endpoint voxel are then overwritten by the
    occupied label, so free space stops before the endpoint voxel. A ray clipping a voxel corner
    by less than s can miss that voxel (it stays unobserved; no voxel is wrongly labelled free).
    """
    _check_points(points)
    _check_origin(origin)
    Z, H, W = _occ_shape(occ_shape)
    dtype = points.dtype if points.is_floating_point() else torch.float32
    pts, o = points.to(dtype), origin.to(dtype)
    end_idx, end_in = voxel_index(pts, pc_range, occ_shape)         # (M,)
    diff = pts - o
    length = diff.norm(dim=-1)                                       # (M,)
    u = diff / length.clamp_min(1e-9)[:, None]
    r = _range(pc_range)
    corners = torch.cartesian_prod(*[pts.new_tensor([r[i], r[i + 3]]) for i in range(3)])  # (8, 3)
    reach = length.clamp_max((corners - o).norm(dim=-1).max())       # no sample beyond the volume
    s = 0.5 * min(voxel_size(pc_range, occ_shape))
    n_steps = int(math.ceil(float(reach.max()) / s)) if len(pts) else 0
    t = torch.arange(n_steps, dtype=dtype, device=pts.device) * s    # (J,)
    free = torch.zeros(Z * H * W, dtype=torch.bool, device=pts.device)
    chunk = max(1, _CHUNK_SAMPLES // max(n_steps, 1))
    for a in range(0, len(pts), chunk):
        sl = slice(a, a + chunk)
        idx, inside = voxel_index(o + u[sl, None] * t[:, None], pc_range, occ_shape)  # (n, J)
        ok = inside & (t < reach[sl, None])
        free[idx[ok]] = True
    targets = torch.full((Z * H * W,), -1, dtype=torch.int8, device=pts.device)
    targets[free] = 0
    targets[end_idx[end_in]] = 1
    return targets.view(Z, H, W)


@_full_precision
def dense_occupancy_loss(logits, targets):
    """Dense voxel occupancy reconstruction loss for one volume -> scalar.

    logits (Z, H, W); targets (Z, H, W) from occupancy_targets (1 occupied, 0 free, -1 ignored).
    Binary cross-entropy with logits over the observed voxels, class-balanced: the mean over
    occupied voxels and the mean over free voxels are averaged (a class that is absent is left
    out), because free voxels outnumber occupied ones by orders of magnitude and a plain mean
    would be minimised by predicting "empty" everywhere. No observed voxel -> logits.sum() * 0.

    Our alternative L_dense (dense_loss="bce"; the default is ViDAR's vidar_dense_loss, which the paper
    adopts): the paper's "dense voxel occupancy reconstruction loss" read literally, as per-voxel occupancy
    classification against LiDAR ray-traversal targets. It supervises free space densely, which the sparse
    ray loss only constrains relatively along each ray.
    """
    if targets.shape != logits.shape:
        raise ValueError(f"targets must match logits (Z, H, W) = {tuple(logits.shape)}, got {tuple(targets.shape)}")
    logits = logits.to(_at_least_fp32(logits))
    occ, free = targets == 1, targets == 0
    bce = F.binary_cross_entropy_with_logits(logits, occ.to(logits.dtype), reduction="none")
    terms = [bce[m].mean() for m in (occ, free) if bool(m.any())]
    return torch.stack(terms).mean() if terms else logits.sum() * 0


DENSE_LOSSES = ("vidar", "bce")


@_full_precision
def vidar_render(logits, origin, pc_range, interval=4, noise=True, generator=None):
    """The rendering of ViDAR's dense voxel loss (vidar_dense_loss) for one volume: a depth per dense ray.

    Grid units are voxels (x / dx, y / dy, z / dz from the volume's min corner). Rays u_j run from the
    LiDAR origin o to the centres c_j = (i + 1/2) size / n of the coarse grid of every `interval`-th voxel
    along x, y and z (n = size // interval per axis, at least 1; rays ordered x, then y, then z): a set
    fixed by the grid, not by the LiDAR. Samples t_k = k + 1/2 voxels, k = 0..K-1, up to the farthest
    corner of the volume; l_jk = trilinear logit at o + t_k u_j, -inf outside the volume (|g| >= 1 in
    grid_sample's coordinates). The depth is a hard Gumbel-max draw from softmax_k(l_jk), detached, made
    differentiable by a straight-through factor (1 in value):
        k*_j = argmax_k (l_jk + g_jk),  g = -log(-log U),  U ~ Uniform(0, 1)  (R, K)
        D_j  = t_{k*_j} (1 - sg(P_j) + P_j),   P_j = sum_{k > k*_j} softmax_k(l_jk)
    so the gradient reaches the logits through P_j only, the probability mass beyond the drawn depth.

    logits (Z, H, W); origin (3,) in the ego frame (metres). noise=False: g = 0 (k* = argmax_k l_jk, ViDAR's
    test-time depth), deterministic. generator: of U (default: the global RNG of the logits' device), drawn
    for every ray and sample, inside the volume or not. Computed in float32 at least, as ViDAR's head
    (force_fp32). Returns o (3,), the unit directions u (R', 3) and the depths D (R',) of the rays that
    enter the volume, in grid units; rendered points o + D u.
    """
    _check_volume(logits)
    _check_origin(origin)
    Z, H, W = logits.shape
    dt = torch.promote_types(logits.dtype, torch.float32)
    vol = logits.to(dt)
    r = _range(pc_range)
    lo, hi = vol.new_tensor(r[:3]), vol.new_tensor(r[3:])
    size = vol.new_tensor([W, H, Z])                                        # voxels along x, y, z
    o = (origin.to(dt) - lo) / (hi - lo) * size                             # (3,)
    axes = [(torch.arange(n, dtype=dt, device=vol.device) + 0.5) * (s / n)
            for s in (W, H, Z) for n in [max(1, s // interval)]]
    u = F.normalize(torch.cartesian_prod(*axes) - o, dim=-1)               # (R, 3)
    far = float((torch.cartesian_prod(*[vol.new_tensor([0.0, s]) for s in (W, H, Z)]) - o).norm(dim=1).max())
    t = torch.arange(max(1, math.floor(far - 0.5) + 1), dtype=dt, device=vol.device) + 0.5   # (K,) all t_k <= far
    g = 2 * (o + u[:, None] * t[:, None]) / size - 1                         # (R, K, 3) grid_sample's [-1, 1]
    lgt = F.grid_sample(vol[None, None], g.view(1, 1, 1, -1, 3), mode="bilinear", padding_mode="zeros",
                        align_corners=False).view(g.shape[:2])               # (R, K)
    lgt = lgt.masked_fill((g.abs() >= 1).any(-1), float("-inf"))
    gumbel = -torch.log(-torch.log(torch.rand(lgt.shape, generator=generator, device=vol.device, dtype=dt))) \
        if noise else torch.zeros_like(lgt)
    seen = torch.isfinite(lgt).any(1)                                        # rays that enter the volume
    lgt, gumbel, u = lgt[seen], gumbel[seen], u[seen]
    k_star = (lgt + gumbel).argmax(1)                                        # (R',) the drawn sample
    beyond = (torch.arange(len(t), device=vol.device) > k_star[:, None]).to(dt)
    p_next = (lgt.softmax(1) * beyond).sum(1)                                # (R',) mass beyond the depth
    return o, u, t[k_star] * (1 - p_next.detach() + p_next)


@_full_precision
def vidar_dense_loss(logits, origin, points, pc_range, interval=4, noise=True, generator=None):
    """ViDAR's dense voxel occupancy loss for one volume (its head's `use_dense_loss` branch) -> scalar.

        L_dense = CD(0.1 (P_rend - o), 0.1 (P_gt - o)),
        CD(A, B) = 1/2 (mean_a min_b |a - b|^2 + mean_b min_a |b - a|^2)

    in grid units (voxels), o the LiDAR origin: P_rend = o + D_j u_j, the depths that vidar_render draws on
    the dense rays (the gradient flows through its straight-through factor only: the Chamfer term pulling
    a rendered point outwards raises the probability mass beyond its depth); P_gt = `points` strictly
    inside the volume (grid coordinates in (0, size)).
    logits (Z, H, W); origin (3,) and points (M, 3) in the ego frame (metres); interval, noise, generator:
    vidar_render's. A frame with no LiDAR point inside the volume gives logits.sum() * 0 (ViDAR skips it),
    as does one whose rays all miss the volume.
    """
    _check_points(points)
    o, u, depth = vidar_render(logits, origin, pc_range, interval, noise, generator)
    r = _range(pc_range)
    lo, hi = o.new_tensor(r[:3]), o.new_tensor(r[3:])
    size = o.new_tensor(logits.shape[::-1])                                  # (W, H, Z)
    gt = (points.to(o.dtype) - lo) / (hi - lo) * size                        # (M, 3) grid units
    gt = gt[((gt > 0) & (gt < size)).all(1)]
    if len(gt) == 0 or len(depth) == 0:
        return logits.sum() * 0
    return chamfer_loss(0.1 * u * depth[:, None], 0.1 * (gt - o))


def sample_generators(sample_ids, device):
    """Generators of vidar_dense_loss's Gumbel draws, one per sample, seeded by (key, the sample's id), the key
    one draw from the global RNG per call. All DDP ranks draw the same key, so a sample's noise does not depend
    on the rank or the batch position that computes it (N ranks compute what one process computes); train.py
    seeds and checkpoints the global RNG, so the noise is that of the seed and --resume replays it."""
    key = int(torch.randint(0, 2 ** 62, ()))
    return [torch.Generator(device=device).manual_seed((key + int(i) * 0x9E3779B97F4A7C15) % 2 ** 63)
            for i in (sample_ids.tolist() if torch.is_tensor(sample_ids) else sample_ids)]


@_full_precision
def pretrain_loss(logits_per_step, lidar_points, lidar_origin, pc_range, w_tau, lambda_dense,
                  step=None, n_samples=None, occ_targets=None, dense_loss="vidar", noise=True, generator=None,
                  sample_ids=None):
    """CRISP pretraining loss, Eq. (18) -> dict of scalars.

    logits_per_step: list over tau = 0..T of (B, Z, H, W) occupancy logits (tau = 0: current frame);
    lidar_points: list (B) of list (T+1) of (M, 3) LiDAR points, each in its frame's ego frame;
    lidar_origin: (B, T+1, 3); w_tau: T+1 frame weights; lambda_dense: weight of L_dense.
    dense_loss: L_dense, "vidar" (vidar_dense_loss) or "bce" (dense_occupancy_loss). "vidar": noise (False:
    deterministic depths), and the generator of the Gumbel draws: `generator` if given, else one per sample
    from sample_generators(sample_ids) (B ids, e.g. the batch's scene_seed) if given, else the global RNG;
    the volumes of a sample draw in the order tau = 0..T. occ_targets ("bce" only): None, or list (B) of
    (T+1, Z, H, W) occupancy_targets of those points (they depend on the sample only, so train.py builds
    them once per sample instead of every step).
    Returns {"occ_0", "dense_0", ..., "occ_T", "dense_T", "loss"}; per-step terms are batch means (a
    "vidar" frame without LiDAR points in the volume counts as 0, as in ViDAR's mean over the batch).
    """
    if dense_loss not in DENSE_LOSSES:
        raise ValueError(f"dense_loss: expected one of {DENSE_LOSSES}, got {dense_loss!r}")
    n = len(logits_per_step)
    if n == 0:
        raise ValueError("logits_per_step must be a non-empty list over tau = 0..T of (B, Z, H, W)")
    shape = tuple(logits_per_step[0].shape)
    if len(shape) != 4 or any(tuple(x.shape) != shape for x in logits_per_step):
        raise ValueError(f"every logits_per_step entry must be the same (B, Z, H, W), got "
                         f"{[tuple(x.shape) for x in logits_per_step]}")
    B = shape[0]
    if len(w_tau) != n:
        raise ValueError(f"w_tau must have T+1 = {n} entries (one per logits step), got {len(w_tau)}")
    if tuple(lidar_origin.shape) != (B, n, 3):
        raise ValueError(f"lidar_origin must be (B, T+1, 3) = ({B}, {n}, 3), got {tuple(lidar_origin.shape)}")
    if len(lidar_points) != B or any(len(p) != n for p in lidar_points):
        raise ValueError(f"lidar_points must be a list of B = {B} lists of T+1 = {n} (M, 3) tensors")
    if dense_loss == "bce" and occ_targets is not None and \
            (len(occ_targets) != B or any(tuple(t.shape) != (n, *shape[1:]) for t in occ_targets)):
        raise ValueError(f"occ_targets must be a list of B = {B} tensors (T+1, Z, H, W) = {(n, *shape[1:])}")
    logits_per_step = [x.to(_at_least_fp32(x)) for x in logits_per_step]     # bf16 logits: one cast per step
    gens = [generator] * B
    if dense_loss == "vidar" and noise and generator is None and sample_ids is not None:
        if len(sample_ids) != B:
            raise ValueError(f"sample_ids must have B = {B} entries, got {len(sample_ids)}")
        gens = sample_generators(sample_ids, logits_per_step[0].device)
    out = {}
    for tau, logits in enumerate(logits_per_step):
        occ, dense = [], []
        for b in range(B):
            pts, o = lidar_points[b][tau], lidar_origin[b, tau]
            occ.append(sparse_ray_loss(logits[b], o, pts, pc_range, step, n_samples))
            if dense_loss == "vidar":
                dense.append(vidar_dense_loss(logits[b], o, pts, pc_range, noise=noise, generator=gens[b]))
                continue
            targets = occupancy_targets(o, pts, pc_range, shape[1:]) if occ_targets is None \
                else occ_targets[b][tau]
            dense.append(dense_occupancy_loss(logits[b], targets))
        out[f"occ_{tau}"] = torch.stack(occ).mean()
        out[f"dense_{tau}"] = torch.stack(dense).mean()
    # Eq. (18): L = sum_{tau=0}^{T_fut} w_tau (L_occ^(tau) + lambda_dense * L_dense^(tau))
    out["loss"] = sum(float(w) * (out[f"occ_{tau}"] + lambda_dense * out[f"dense_{tau}"])
                      for tau, w in enumerate(w_tau))
    return out


def pretrain_targets(points, origin, pc_range, occ_shape, thin, occupancy=True):
    """The sample-only targets of Eq. (18) for one sample: its LiDAR points per frame (list of (M, 3))
    thinned by thin_points, and their occupancy_targets (T+1, Z, H, W) int8 (origin (T+1, 3)), or None
    without `occupancy` (the "vidar" L_dense reads the thinned points only)."""
    thinned = [thin_points(p, thin) for p in points]
    if not occupancy:
        return thinned, None
    return thinned, torch.stack([occupancy_targets(o, p, pc_range, occ_shape) for o, p in zip(origin, thinned)])


def thin_points(points, voxel):
    """Keep one point per cubic `voxel` (metres), the one nearest the sensor -> (M', 3).

    ViDAR thins its LiDAR targets to one point per 1 m voxel, so that dense near-range ground does
    not dominate the loss. Deterministic and independent of the point order; voxel <= 0 keeps all.
    """
    _check_points(points)
    if voxel <= 0 or len(points) == 0:
        return points
    key = torch.floor(points / voxel).long()
    key = key - key.min(0).values                                           # (M, 3) >= 0
    span = key.max(0).values + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]          # one int64 per voxel
    _, voxel_id = torch.unique(flat, return_inverse=True)
    order = torch.argsort(points.norm(dim=1), stable=True)                 # nearest first
    pos = torch.arange(len(points), device=points.device)
    first = torch.full((int(voxel_id.max()) + 1,), len(points), dtype=torch.long, device=points.device)
    first.scatter_reduce_(0, voxel_id[order], pos, reduce="amin")          # first position per voxel
    return points[order[first]]


def _nearest_sq_dists(a, b, chunk):
    """Both directions at once: (min_j |a_i - b_j|^2 for every row of a (N, 3), min_i |a_i - b_j|^2
    for every row of b (M, 3)) -> ((N,), (M,)), chunked over both sets.

    Squared distances come from one matmul of augmented points [a, |a|^2, 1] . [-2b, 1, |b|^2]; each
    block serves both directions (a row minimum and a column minimum), and amin, unlike min, computes
    no indices (about 5x faster on CPU).
    """
    ba = torch.cat([-2 * b, b.new_ones(len(b), 1), (b * b).sum(1, keepdim=True)], 1)   # (M, 5)
    best_a, best_b = [], None                 # no in-place updates: the result stays differentiable
    for i in range(0, len(a), chunk):
        x = a[i:i + chunk]
        xa = torch.cat([x, (x * x).sum(1, keepdim=True), x.new_ones(len(x), 1)], 1)    # (c, 5)
        row, cols = None, []
        for j in range(0, len(b), chunk):
            d = xa @ ba[j:j + chunk].T                                                 # (c, c')
            row = d.amin(1) if row is None else torch.minimum(row, d.amin(1))
            cols.append(d.amin(0))
        best_a.append(row)
        cols = torch.cat(cols)                                                         # (M,)
        best_b = cols if best_b is None else torch.minimum(best_b, cols)
    return torch.cat(best_a).clamp_min(0), best_b.clamp_min(0)


@_full_precision
def chamfer_distance(pred, gt, chunk=256):
    """Chamfer distance 0.5 * (mean_p min_g |p - g|^2 + mean_g min_p |g - p|^2), squared metres.

    pred (N, 3), gt (M, 3), both non-empty. Both directions are read from the same chunk x chunk
    blocks with running minima, so the extra memory is one block (256 KB at 256 in float32, which
    stays in cache: 3x faster than 2048 on CPU) plus the M running minima, whatever N and M are:
    100k x 100k points never build an N x M matrix. Both
    sets are first shifted to a common centre to limit the cancellation of the |p|^2 - 2 p.g + |g|^2
    expansion. Differentiable; call under torch.no_grad() for evaluation.
    """
    _check_points(pred, "pred")
    _check_points(gt, "gt")
    if len(pred) == 0 or len(gt) == 0:
        raise ValueError(f"pred and gt must be non-empty, got {len(pred)} and {len(gt)} points")
    dtype = torch.promote_types(torch.promote_types(pred.dtype, gt.dtype), torch.float32)
    p, g = pred.to(dtype), gt.to(dtype)
    c = 0.5 * (p.mean(0) + g.mean(0))
    p, g = p - c, g - c
    d_pg, d_gp = _nearest_sq_dists(p, g, chunk)
    return 0.5 * (d_pg.mean() + d_gp.mean())


@torch.no_grad()
@_full_precision
def nearest(a, b, chunk=1024):
    """Index (N,) of the nearest row of b (M, 3) to each row of a (N, 3), the first on a tie, by a direct search in
    float32 at least:
        argmin_j sum_k (a_ik - b_jk)^2
    The differences are taken first: the expansion |a|^2 - 2 a.b + |b|^2 rounds each term at |a|^2 ~ 2500 m^2 for
    points 50 m out (float32: ~1e-4 m^2, the squared distance of points 1 cm apart) and then cancels them.
    Chunks of a: two (chunk, M) blocks at once (the squared differences summed in place)."""
    _check_points(a, "a")
    _check_points(b, "b")
    if len(b) == 0:
        raise ValueError("b must hold at least one point, got none")
    dt = _at_least_fp32(a, b)
    a, b = a.to(dt), b.to(dt)
    out = [torch.zeros(0, dtype=torch.long, device=a.device)]
    for i in range(0, len(a), chunk):
        x = a[i:i + chunk]
        d = (x[:, None, 0] - b[None, :, 0]).square_()                          # (c, M)
        for k in (1, 2):
            d += (x[:, None, k] - b[None, :, k]).square_()
        out.append(d.argmin(1))
    return torch.cat(out)


@_full_precision
def chamfer_loss(pred, gt):
    """chamfer_distance as a training loss: 0.5 * (mean_p min_g |p - g|^2 + mean_g min_p |g - p|^2).

    The nearest neighbours are found without gradient (nearest: a direct search, as mmcv's chamfer_distance
    kernel that ViDAR calls), then the squared distances of the matched pairs are taken with it: the gradient
    of a minimum is that of its argmin, as with torch.min (mmdet3d's chamfer_distance), and autograd keeps
    O(N + M) values instead of the N x M distances (10k rendered points per frame at the paper's grid times its
    LiDAR points). pred (N, 3), gt (M, 3), both non-empty; float32 at least.
    """
    _check_points(pred, "pred")
    _check_points(gt, "gt")
    if len(pred) == 0 or len(gt) == 0:
        raise ValueError(f"pred and gt must be non-empty, got {len(pred)} and {len(gt)} points")
    dt = _at_least_fp32(pred, gt)
    p, g = pred.to(dt), gt.to(dt)
    d_pg = (p - g[nearest(p, g)]).pow(2).sum(1)                              # (N,) to the nearest gt point
    d_gp = (g - p[nearest(g, p)]).pow(2).sum(1)                              # (M,) to the nearest pred point
    return 0.5 * (d_pg.mean() + d_gp.mean())


def in_range(points, pc_range):
    """Mask (N,) of points (N, >=3) inside [x_min, x_max] x [y_min, y_max] x [z_min, z_max] (bounds included)."""
    if points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+), got {tuple(points.shape)}")
    r = _range(pc_range)
    xyz = points[:, :3]
    return ((xyz >= xyz.new_tensor(r[:3])) & (xyz <= xyz.new_tensor(r[3:]))).all(1)


def crop_to_range(points, pc_range):
    """Points (N, >=3) inside pc_range (bounds included)."""
    return points[in_range(points, pc_range)]


@torch.no_grad()
@_full_precision
def ray_aee(pred_points, gt_points, origin, chunk=1 << 24):
    """4D-Occ's ray-matched depth error -> dict(aee=metres, abs_rel=unitless).

    pred_points (N, 3), gt_points (M, 3), origin (3,), one frame. Each GT point is matched to the
    predicted point with the nearest viewing angle from origin (max cosine of unit directions);
    the matched predicted depth is placed on the GT ray and the error is the Euclidean distance
    from that point to the GT point (= |d_pred - d_gt|); aee = mean error, abs_rel =
    mean(error / d_gt). chunk bounds the entries of the cosine matrix held at once.
    """
    _check_points(pred_points, "pred_points")
    _check_points(gt_points, "gt_points")
    _check_origin(origin)
    if len(pred_points) == 0 or len(gt_points) == 0:
        raise ValueError(f"pred_points and gt_points must be non-empty, got {len(pred_points)} and {len(gt_points)}")
    dtype = torch.promote_types(torch.promote_types(pred_points.dtype, gt_points.dtype), torch.float32)
    o = origin.to(dtype)
    dp, dg = pred_points.to(dtype) - o, gt_points.to(dtype) - o
    depth_p, depth_g = dp.norm(dim=1), dg.norm(dim=1)                # (N,), (M,)
    up, ug = dp / depth_p.clamp_min(1e-9)[:, None], dg / depth_g.clamp_min(1e-9)[:, None]
    if len(up) == len(ug) and bool(((up * ug).sum(1) > 1 - 1e-6).all()):
        match = torch.arange(len(ug), device=ug.device)   # forecasts on the GT rays: same index
    else:
        rows = max(1, chunk // len(up))
        match = torch.cat([(ug[a:a + rows] @ up.T).argmax(1) for a in range(0, len(ug), rows)])  # (M,)
    err = (o + ug * depth_p[match][:, None] - gt_points.to(dtype)).norm(dim=1)
    return dict(aee=err.mean(), abs_rel=(err / depth_g.clamp_min(1e-9)).mean())
