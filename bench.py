"""Benchmarks of CRISP's hot paths, each measured side by side with a baseline in the same run.

    python bench.py --quick                 # < 2 min on 2 CPU cores; reduced shapes where stated
                                            # (on a busy CPU it runs 1 thread; --threads N overrides)
    python bench.py                         # the kernels at the paper's shapes; on a CPU the model-level
                                            # sections at quick's shapes (FULL_CPU, < 10 min on 2 cores)
    python bench.py --device cuda           # everything at the paper's shapes on a GPU
    python bench.py --quick --only msda,sca # a subset: matmul, msda, sca, train, stages, paper, paper_step
    python bench.py --only paper_step [--grad_checkpoint] --threads 1   # one full paper training step
                                            # on this machine: seconds and peak RSS (not in the default set)

Sections (one JSON file, --out, default bench.json; a readable table on stdout):
1. ms_deform_attn: ours (bev.ms_deform_attn) against mmcv's pure-PyTorch algorithm (a per-level
   grid_sample loop whose samples are stacked over levels, then weighted and summed; written here
   as `ms_deform_attn_baseline`), at the paper's TSA shapes (200 x 200 queries, 2-entry queue run
   as batch 2, 8 heads, 4 points, 1 level), the same at batch 1 (RCA and the decoder's attention)
   and SCA shapes (the rebatched hit queries of 6 nuScenes-like cameras, 4 FPN levels of a
   928 x 1600 image, 8 heads, 8 points). Forward (no autograd) and forward + backward; peak
   memory; max |difference| of the output and of the gradients.
2. SCA with rebatching (bev.SpatialCrossAttention: only the hit queries of each camera) against
   the same SCA computed for all queries and all cameras (`sca_dense`), with the same weights.
3. One training step (forward, backward, grad clipping, AdamW step) of the `tiny` and `ablation`
   presets on SyntheticScenes samples (train.py's make_pool / collate / to_device): ms/step,
   samples/s, FLOPs per step (torch.utils.flop_counter over forward + backward) and that rate as a
   fraction of the float32 matrix-multiply rate measured in the same run.
3b. stages: where one `tiny` training step goes (image encoder, radar encoder, TSA, SCA, RCA, MIG,
   FFN, decoder, each loss term, target building, optimizer, data), each stage replayed alone on the
   inputs it saw in a real step, forward + backward (bench_stages).
3c. procs: the CRISP and camera-only tiny trainings in turn at all threads vs side by side in two
   forked processes at half the threads each (train.py --procs).
4. The `paper` preset: parameters by component, FLOPs of one forward at batch 1, and on CUDA the peak
   memory of one training step. paper_step (run alone, in a fresh process): one full training step of
   the paper preset at batch 1 on a nuScenes-shaped batch, on this device's CPU: seconds and peak RSS,
   with or without --grad_checkpoint.

Measurement conventions
- time: wall clock (CUDA: synchronised) of one call; `*_ms` is the minimum over the timed calls,
  `*_ms_median` their median (the minimum is the robust statistic on a shared machine). The
  implementations of one case are timed round-robin, so load changes hit them alike. Full mode:
  the first call of each is a warm-up (and the memory measurement), then >= 3 timed rounds (more,
  up to 8, for cheap cases); --quick: the first call counts, then >= 1 round. Training steps are
  timed after one FLOP-counting step, which is their warm-up.
- peak memory (`*_peak_mb`): the memory a call needs on top of what was in use before it.
  CUDA: torch.cuda.max_memory_allocated after reset_peak_memory_stats, minus memory_allocated
  before. CPU: torch's CPU allocations are invisible to tracemalloc, so we use the resident set:
  free heap pages go back to the OS (glibc malloc_trim), the kernel's high-water mark is reset
  (`echo 5 > /proc/self/clear_refs`), and peak = VmHWM after the call - VmRSS before it.
  That is resident memory (allocator slack included), in MiB.
- FLOPs: torch.utils.flop_counter.FlopCounterMode, which counts matmul / conv / attention ops
  (2 FLOPs per multiply-add); grid_sample, softmax and elementwise ops are not counted.
- matmul peak: the best rate of an n x n float32 matmul (n = 2048 on CPU, 8192 on CUDA).
"""
import argparse
import ctypes
import json
import math
import os
import platform
import statistics
import time

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

import bev
import crisp
import losses
from bev import SpatialCrossAttention, _direction_grid_bias, flatten_levels, ms_deform_attn, pillar_points, \
    project_to_cameras
from backbone import ResNetFPN
from crisp import CRISP, CRISPConfig, param_count
from data import SyntheticScenes, collate
from train import make_pool, scene_config, to_device

# nuScenes-like camera rig (the geometry of SCA): 1600 x 900 images padded to 928 x 1600,
# focal ~1266 px, yaws of CAM_FRONT, FRONT_LEFT, FRONT_RIGHT, BACK_LEFT, BACK_RIGHT, BACK.
NUSC_IMG_HW = (928, 1600)
NUSC_FOCAL = 1266.0
NUSC_YAWS_DEG = (0.0, 55.0, -55.0, 110.0, -110.0, 180.0)
NUSC_CAM_HEIGHT = 1.6          # metres above the ego origin (the repo's ego frame: ground at z = 0)
FPN_STRIDES = (8, 16, 32, 64)  # ResNetFPN levels of the paper preset

# Reduced shapes of --quick (what 2 CPU cores do in under 2 minutes); full mode uses the paper's.
QUICK = dict(
    bev_queries=8000,           # of the 40000 TSA / RCA queries (every 5th cell); value map stays 200 x 200
    sca_queries=1000,           # hit queries per camera (of max_len ~ 8k, an evenly strided subset)
    sca_bev=(32, 32),           # BEV grid of the rebatching comparison (paper: 200 x 200, same pc_range)
    ablation=dict(img_h=128, img_w=224, bev_h=50, bev_w=50),   # paper-like model, reduced shapes
    paper_forward=dict(img_h=184, img_w=320, bev_h=50, bev_w=50),
    repeats=1, first_timed=True,            # kernels: the first call is timed too, then >= 1 round
    min_s=1.0,                              # kernels: more rounds (<= 8) while a case took less than this
    train_repeats=1, tiny_repeats=3,        # training steps timed after the FLOP-counting (warm-up) step
    stage_repeats=1, procs_steps=3,
)
FULL = dict(bev_queries=None, sca_queries=None, sca_bev=None, ablation={}, paper_forward={},
            repeats=3, first_timed=False, min_s=5.0, train_repeats=2, tiny_repeats=5,
            stage_repeats=3, procs_steps=10)
# full mode on a CPU (< 10 min on 2 cores): the kernels of section 1 at the paper's shapes, the rebatching
# comparison on a 100 x 100 BEV (200 x 200 computes 240k dense queries per call), and the model-level
# sections at quick's reduced shapes: a full-resolution ablation or paper step is minutes and 13+ GiB on a
# CPU, which `--only paper_step` measures in a process of its own
FULL_CPU = dict(FULL, sca_bev=(100, 100), ablation=QUICK["ablation"], paper_forward=QUICK["paper_forward"])


# --------------------------------------------------------------------------- measurement

_libc = None


def _trim_heap():
    """Give free malloc pages back to the OS so that VmRSS counts memory in use (glibc only)."""
    global _libc
    try:
        _libc = _libc or ctypes.CDLL("libc.so.6")
        _libc.malloc_trim(0)
    except (OSError, AttributeError):   # not glibc: VmRSS then also counts free heap pages
        _libc = None


def _proc_kb(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return None


def _reset_hwm():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class Device:
    """Timing and peak-memory hooks for one device (cpu or cuda)."""

    def __init__(self, name):
        self.dev = torch.device(name)
        self.cuda = self.dev.type == "cuda"
        if self.cuda and not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device visible to torch")
        self.cpu_peak_ok = not self.cuda and _reset_hwm() and _proc_kb("VmHWM") is not None

    def sync(self):
        if self.cuda:
            torch.cuda.synchronize(self.dev)

    def peak_method(self):
        if self.cuda:
            return "torch.cuda.max_memory_allocated - memory_allocated before the call (MiB)"
        if self.cpu_peak_ok:
            return "CPU resident set: VmHWM after - VmRSS before the call, HWM reset via /proc/self/clear_refs (MiB)"
        return "unavailable (no /proc/self/clear_refs)"

    def measured(self, fn):
        """Run fn once; returns (result, seconds, peak MiB above the memory in use before, total peak MiB)."""
        self.sync()
        if self.cuda:
            torch.cuda.reset_peak_memory_stats(self.dev)
            base = torch.cuda.memory_allocated(self.dev)
        elif self.cpu_peak_ok:
            _trim_heap()
            _reset_hwm()
            base = _proc_kb("VmRSS") * 1024
        t0 = time.perf_counter()
        out = fn()
        self.sync()
        dt = time.perf_counter() - t0
        if self.cuda:
            peak = torch.cuda.max_memory_allocated(self.dev)
        elif self.cpu_peak_ok:
            peak = _proc_kb("VmHWM") * 1024
        else:
            return out, dt, None, None
        return out, dt, (peak - base) / 2 ** 20, peak / 2 ** 20

    def timed(self, fn):
        self.sync()
        t0 = time.perf_counter()
        fn()
        self.sync()
        return time.perf_counter() - t0


def bench_side_by_side(device, calls, repeats, first_timed=False, min_s=2.0, max_rounds=8):
    """bench_fn for several implementations of the same thing, timed round-robin (one call of each per
    round), so that a load change on a shared machine hits all of them alike. At least `repeats`
    rounds; cheap cases get more, up to max_rounds, while the rounds so far took less than min_s.
    Returns ({name: result of its memory call}, {name: metrics})."""
    outs, metrics, times = {}, {}, {}
    for name, fn in calls.items():
        outs[name], first_s, peak, total = device.measured(fn)
        metrics[name] = {"first_call_ms": 1e3 * first_s, "peak_mb": peak, "peak_total_mb": total}
        times[name] = [first_s] if first_timed else []
    rounds, spent = 0, 0.0
    while rounds < repeats or (spent < min_s and rounds < max_rounds):
        for name, fn in calls.items():
            times[name].append(device.timed(fn))
            spent += times[name][-1]
        rounds += 1
    for name, t in times.items():
        metrics[name].update({"ms": 1e3 * min(t), "ms_median": 1e3 * statistics.median(t), "runs": len(t)})
    return outs, metrics


def bench_fn(device, fn, repeats, first_timed=False):
    """bench_side_by_side for a single implementation, exactly `repeats` timed rounds."""
    outs, metrics = bench_side_by_side(device, {"fn": fn}, repeats, first_timed, min_s=0.0)
    return outs["fn"], metrics["fn"]


def matmul_rate(device, n):
    """Achieved float32 matmul FLOP/s (best of a few n x n x n products)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=g).to(device.dev)
    b = torch.randn(n, n, generator=g).to(device.dev)
    for _ in range(2):
        a @ b
    times = [device.timed(lambda: a @ b) for _ in range(5)]
    # on CUDA, matmuls run in TF32 only if allowed (default off) while cuDNN convs do by default
    return {"n": n, "flops_per_s": 2 * n ** 3 / min(times), "ms": 1e3 * min(times),
            "tf32": bool(device.cuda and torch.backends.cuda.matmul.allow_tf32),
            "cudnn_conv_tf32": bool(device.cuda and torch.backends.cudnn.allow_tf32)}


def count_flops(fn):
    """(result, total FLOPs, FLOPs per top-level module) of one call of fn under FlopCounterMode."""
    with FlopCounterMode(display=False) as fc:
        out = fn()
    per = {}
    for name, ops in fc.get_flop_counts().items():
        parts = name.split(".")
        if len(parts) == 2:                      # e.g. "CRISP.img_encoder"
            per[parts[1]] = int(sum(ops.values()))
    return out, int(fc.get_total_flops()), per


# --------------------------------------------------------------------------- ms_deform_attn implementations

def ms_deform_attn_baseline(value, spatial_shapes, sampling_locations, attention_weights):
    """mmcv's pure-PyTorch multi-scale deformable attention, written from its description.

    value (B, S, heads, d); spatial_shapes (L, 2) rows (H_l, W_l); sampling_locations
    (B, Nq, heads, L, P, 2) as (x, y) in [0, 1]; attention_weights (B, Nq, heads, L, P).
    Per level: value -> (B*heads, d, H_l, W_l), grid = 2 * loc - 1, bilinear grid_sample with zero
    padding and align_corners=False -> (B*heads, d, Nq, P); stack over levels (B*heads, d, Nq, L*P),
    weight, sum the last dim. Returns (B, Nq, heads * d).
    """
    B, S, heads, d = value.shape
    _, Nq, _, L, P, _ = sampling_locations.shape
    sizes = [int(h) * int(w) for h, w in spatial_shapes.tolist()]
    grids = 2 * sampling_locations - 1
    samples = []
    for lvl, (value_l, (H_l, W_l)) in enumerate(zip(value.split(sizes, dim=1), spatial_shapes.tolist())):
        # (B, H_l*W_l, heads, d) -> (B*heads, d, H_l, W_l)
        value_l = value_l.flatten(2).transpose(1, 2).reshape(B * heads, d, H_l, W_l)
        grid_l = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)           # (B*heads, Nq, P, 2)
        samples.append(F.grid_sample(value_l, grid_l, mode="bilinear", padding_mode="zeros",
                                     align_corners=False))                   # (B*heads, d, Nq, P)
    weights = attention_weights.transpose(1, 2).reshape(B * heads, 1, Nq, L * P)
    out = (torch.stack(samples, dim=-2).flatten(-2) * weights).sum(-1)      # (B*heads, d, Nq)
    return out.view(B, heads * d, Nq).transpose(1, 2).contiguous()


MSDA_IMPLS = {"baseline": ms_deform_attn_baseline, "ours": ms_deform_attn}


# --------------------------------------------------------------------------- geometry and inputs

def nuscenes_lidar2img(img_hw=NUSC_IMG_HW, focal=NUSC_FOCAL, yaws_deg=NUSC_YAWS_DEG, height=NUSC_CAM_HEIGHT):
    """(1, N_cam, 4, 4) ego -> image transforms of a nuScenes-like rig: pinholes at (0, 0, height),
    level, OpenCV axes (z forward, x right, y down), principal point at the image centre. The focal
    scales with the image width (1266 px at 1600)."""
    H, W = img_hw
    f = focal * W / 1600.0
    K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    mats = []
    for yaw in yaws_deg:
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        R = torch.tensor([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]], dtype=torch.float64)  # rows: right, down, fwd
        E = torch.eye(4, dtype=torch.float64)
        E[:3, :3] = R
        E[:3, 3] = -R @ torch.tensor([0.0, 0.0, height], dtype=torch.float64)
        mats.append(K @ E)
    return torch.stack(mats).float()[None]


def sca_geometry(cfg, bev_hw=None):
    """uv (1, N_cam, N, Z, 2), valid (1, N_cam, N, Z) of the preset's pillar points in the
    nuScenes-like rig, and the hit statistics that set SCA's rebatched shapes (approximate: one
    focal for all six cameras, cameras at the ego origin)."""
    H, W = bev_hw or (cfg.bev_h, cfg.bev_w)
    pts = pillar_points(cfg.pc_range, H, W, cfg.n_heights)                  # (N, Z, 3)
    uv, valid = project_to_cameras(pts, nuscenes_lidar2img(), NUSC_IMG_HW)
    hits = valid.any(-1)[0].sum(-1)                                         # (N_cam,)
    stats = {"bev_hw": [H, W], "hits_per_camera": hits.tolist(), "max_len": int(hits.max()),
             "max_len_fraction": float(hits.max()) / (H * W),
             "queries_seen_by_no_camera": int((~valid.any(-1)[0].any(0)).sum())}
    return uv, valid, stats


def fpn_shapes(img_hw=NUSC_IMG_HW, strides=FPN_STRIDES):
    """(H_l, W_l) of the FPN levels (convolution arithmetic: ceil at every stride-2 step)."""
    return [[math.ceil(img_hw[0] / s), math.ceil(img_hw[1] / s)] for s in strides]


def bev_inputs(n_queries, gen, B=2):
    """A BEV-to-BEV call on the paper's 200 x 200 grid, 8 heads x 32 channels, 1 level, 4 points.
    B = 2: TSA (the 2-entry queue runs as batch 2 at bs 1); B = 1: RCA and the decoder's self- and
    cross-attention (bs 1). Sampling offsets follow the layers' init (a direction per head, i+1
    cells for point i) plus N(0, 1) cells, weights a softmax over points. n_queries < 40000 takes an
    evenly strided subset of the queries (the value map stays 200 x 200)."""
    H, W, heads, d, P = 200, 200, 8, 32, 4
    ys, xs = torch.meshgrid((torch.arange(H) + 0.5) / H, (torch.arange(W) + 0.5) / W, indexing="ij")
    ref = torch.stack([xs, ys], -1).reshape(H * W, 2)                       # (N, 2) as (x, y)
    if n_queries and n_queries < H * W:
        ref = ref[::math.ceil(H * W / n_queries)][:n_queries]
    nq = len(ref)
    bias = _direction_grid_bias(heads, 1, P).view(heads, 1, P, 2)           # cells
    off = bias + torch.randn(B, nq, heads, 1, P, 2, generator=gen)          # (B, Nq, heads, 1, P, 2)
    loc = ref.view(1, nq, 1, 1, 1, 2) + off / torch.tensor([W, H])
    attn = torch.randn(B, nq, heads, 1, P, generator=gen).softmax(-1)
    value = torch.randn(B, H * W, heads, d, generator=gen)
    shapes = {"B": B, "Nq": nq, "heads": heads, "d": d, "levels": [[H, W]], "points": P, "S": H * W}
    return (value, torch.tensor([[H, W]]), loc, attn), shapes


def sca_inputs(uv, valid, n_queries, gen, n_heights=4):
    """The paper's SCA call after BEVFormer's rebatching: (bs 1 x 6 cameras) batches of max_len hit
    queries, value = 4 FPN levels of a 928 x 1600 image, 8 heads x 32, 8 points (2 per pillar
    height). Reference points are the real projections of each hit query's pillar; offsets follow
    DeformAttn's init plus N(0, 1) cells; weights a softmax over levels x points. n_queries < max_len
    takes an evenly strided subset of each camera's hit list."""
    heads, d, P = 8, 32, 8
    levels = fpn_shapes()
    L = len(levels)
    hit = valid.any(-1)[0]                                                  # (N_cam, N)
    n_cam = hit.shape[0]
    max_len = int(hit.sum(-1).max())
    idx = torch.argsort((~hit).to(torch.int8), dim=-1, stable=True)[:, :max_len]   # hit queries first
    if n_queries and n_queries < max_len:
        idx = idx[:, ::math.ceil(max_len / n_queries)][:, :n_queries]
    nq = idx.shape[1]
    ref = torch.gather(uv[0], 1, idx[..., None, None].expand(-1, -1, *uv.shape[-2:]))  # (N_cam, M, Z, 2)
    A = n_heights
    bias = _direction_grid_bias(heads, L, P).view(heads, L, A, P // A, 2)
    off = bias + torch.randn(n_cam, nq, heads, L, A, P // A, 2, generator=gen)
    norm = torch.tensor(levels, dtype=torch.float32).flip(-1)               # (L, 2) as (W_l, H_l)
    loc = ref[:, :, None, None, :, None, :] + off / norm[None, None, None, :, None, None, :]
    loc = loc.reshape(n_cam, nq, heads, L, P, 2)
    attn = torch.randn(n_cam, nq, heads, L * P, generator=gen).softmax(-1).view(n_cam, nq, heads, L, P)
    S = sum(h * w for h, w in levels)
    value = torch.randn(n_cam, S, heads, d, generator=gen)
    shapes = {"B": n_cam, "Nq": nq, "max_len": max_len, "heads": heads, "d": d, "levels": levels,
              "points": P, "S": S}
    return (value, torch.tensor(levels), loc, attn), shapes


# --------------------------------------------------------------------------- section 1: ms_deform_attn

def _max_abs(a, b):
    return float((a.double() - b.double()).abs().max())


def bench_msda_case(device, name, inputs, shapes, P, gen, log):
    """Forward and forward+backward of the three implementations on one set of inputs."""
    value, spatial, loc, attn = (t.to(device.dev) for t in inputs)
    out_shape = (value.shape[0], loc.shape[1], value.shape[2] * value.shape[3])
    cot = torch.randn(out_shape, generator=gen).to(device.dev)             # fixed cotangent for backward

    def fwd(fn):
        def call():
            with torch.no_grad():
                return (fn(value, spatial, loc, attn),)
        return call

    def fwd_bwd(fn):
        def call():
            leaves = [t.detach().requires_grad_() for t in (value, loc, attn)]
            out = fn(leaves[0], spatial, leaves[1], leaves[2])
            out.backward(cot)
            return (out.detach(),) + tuple(t.grad for t in leaves)
        return call

    res = {}
    for mode, wrap in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
        outs, met = bench_side_by_side(device, {k: wrap(fn) for k, fn in MSDA_IMPLS.items()}, P["repeats"],
                                       P["first_timed"], P["min_s"])
        ref = outs["baseline"]
        row = {"shapes": shapes}
        for impl, m in met.items():
            row[f"{impl}_ms"], row[f"{impl}_ms_median"], row[f"{impl}_peak_mb"] = m["ms"], m["ms_median"], m["peak_mb"]
            log(f"  ms_deform_attn {name:4s} {mode:8s} {impl:9s} {m['ms']:9.1f} ms")
        o = outs["ours"]
        row["max_abs_diff"] = _max_abs(o[0], ref[0])
        if mode == "fwd_bwd":
            row["ours_max_abs_diff_grads"] = {k: _max_abs(a, b) for k, a, b in
                                              zip(("value", "loc", "attn"), o[1:], ref[1:])}
        if mode == "fwd_bwd":
            # the gradient w.r.t. loc scales with the map size; report the largest gradient too
            row["max_abs_grad"] = {k: float(g.abs().max()) for k, g in zip(("value", "loc", "attn"), ref[1:])}
        row["speedup_ours"] = row["baseline_ms"] / row["ours_ms"]
        res[f"{name}_{mode}"] = row
        del outs, ref
    return res


# --------------------------------------------------------------------------- section 2: SCA rebatching

def sca_dense(sca, query, img_feats, uv, valid):
    """The same SCA as bev.SpatialCrossAttention.forward, computed for all queries and all cameras
    (no rebatching): every camera attends with every query, non-hits are masked afterwards."""
    B, N, C = query.shape
    n_cam = valid.shape[1]
    hit = valid.any(-1)                                                     # (B, N_cam, N)
    value, shapes = flatten_levels([f.flatten(0, 1) for f in img_feats])    # (B*N_cam, S, C)
    q = query[:, None].expand(-1, n_cam, -1, -1).flatten(0, 1)              # (B*N_cam, N, C)
    out = sca.attn(q, value, shapes, uv.flatten(0, 1))                      # (B*N_cam, N, C)
    out = (out.view(B, n_cam, N, C) * hit[..., None]).sum(1)                # (B, N, C)
    count = hit.sum(1).clamp(min=1).to(query.dtype)
    return sca.dropout(sca.output_proj(out / count[..., None]))


def bench_sca(device, P, gen, log):
    """Section 2 at the paper preset's SCA (dim 256, 8 heads, 4 levels, 8 points, 4 pillar heights) on
    the nuScenes-like rig, BEV grid P["sca_bev"] (None: the paper's 200 x 200)."""
    cfg = CRISPConfig.preset("paper")
    uv, valid, geo = sca_geometry(cfg, P["sca_bev"])
    H, W = geo["bev_hw"]
    C = cfg.dim
    torch.manual_seed(0)
    sca = SpatialCrossAttention(C, cfg.heads, cfg.n_levels, cfg.sca_points, cfg.n_heights, cfg.dropout)
    with torch.no_grad():   # non-trivial offsets / weights so the sampling is not the init pattern
        sca.attn.sampling_offsets.weight.normal_(0, 0.02)
        sca.attn.attention_weights.weight.normal_(0, 0.02)
    sca = sca.to(device.dev).eval()                                         # eval: dropout off, outputs comparable
    levels = fpn_shapes()
    query = torch.randn(1, H * W, C, generator=gen).to(device.dev)
    feats = [torch.randn(1, valid.shape[1], C, h, w, generator=gen).to(device.dev) for h, w in levels]
    uv, valid = uv.to(device.dev), valid.to(device.dev)
    cot = torch.randn(1, H * W, C, generator=gen).to(device.dev)
    impls = {"rebatched": lambda q, f: sca(q, flatten_levels([x.flatten(0, 1) for x in f]), uv, valid), "dense": lambda q, f: sca_dense(sca, q, f, uv, valid)}
    res = {"geometry": geo, "shapes": {"queries": H * W, "cameras": valid.shape[1], "levels": levels,
                                        "dim": C, "heads": cfg.heads, "points": cfg.sca_points,
                                        "max_len": geo["max_len"]}}

    def fwd(fn):
        def call():
            with torch.no_grad():
                return fn(query, feats)
        return call

    def fwd_bwd(fn):
        def call():
            sca.zero_grad(set_to_none=True)
            q = query.detach().requires_grad_()
            out = fn(q, [f.detach().requires_grad_() for f in feats])        # image features are trained too
            out.backward(cot)
            return torch.cat([q.grad.flatten(), sca.attn.value_proj.weight.grad.flatten()])
        return call

    for mode, wrap in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
        outs, met = bench_side_by_side(device, {k: wrap(fn) for k, fn in impls.items()}, P["repeats"],
                                       P["first_timed"], P["min_s"])
        row = {}
        for impl, m in met.items():
            row[f"{impl}_ms"], row[f"{impl}_ms_median"], row[f"{impl}_peak_mb"] = m["ms"], m["ms_median"], m["peak_mb"]
            log(f"  SCA {mode:8s} {impl:9s} {m['ms']:9.1f} ms  peak {m['peak_mb'] or 0:8.1f} MiB")
        # fwd: the outputs; fwd_bwd: d/d query and d/d value_proj.weight, concatenated
        row["max_abs_diff" if mode == "fwd" else "max_abs_diff_grads"] = _max_abs(outs["dense"], outs["rebatched"])
        row["speedup"] = row["dense_ms"] / row["rebatched_ms"]
        res[mode] = row
        del outs
    return res


# --------------------------------------------------------------------------- sections 3-4: training step, paper

def training_step(model, opt, batch, grad_clip=10.0):
    """One step as train.py runs it (grad_accum 1): forward, backward, clip, AdamW, zero_grad."""
    out = model(batch)
    out["loss"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()
    opt.zero_grad(set_to_none=True)
    return float(out["loss"].detach())


def bench_train(device, preset, overrides, batch_size, repeats, matmul, log):
    """Section 3 for one preset (plus shape overrides) on `batch_size` SyntheticScenes samples."""
    cfg = CRISPConfig.preset(preset, **overrides)
    t0 = time.perf_counter()
    pool = make_pool(cfg, 0, batch_size, log=lambda *_: None)
    render_s = time.perf_counter() - t0
    torch.manual_seed(0)
    model = CRISP(cfg).to(device.dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    batch = to_device(collate(pool), device.dev)

    # call 1: FLOPs of one step (also the warm-up: first-call allocations, AdamW state). FlopCounterMode
    # counts matmul / conv / attention only, so this is the forward + backward count
    t1 = time.perf_counter()
    _, flops, per_module = count_flops(lambda: training_step(model, opt, batch))
    device.sync()
    counted_s = time.perf_counter() - t1
    _, m = bench_fn(device, lambda: training_step(model, opt, batch), max(repeats, 1) - 1, first_timed=True)
    s = m["ms"] / 1e3
    res = {"ms": m["ms"], "ms_median": m["ms_median"], "runs": m["runs"], "batch_size": batch_size,
           "samples_per_s": batch_size / s, "flops": flops, "flops_by_module": per_module,
           "achieved_flops_per_s": flops / s, "fraction_of_matmul_peak": flops / s / matmul["flops_per_s"],
           "peak_mb": m["peak_mb"], "peak_total_mb": m["peak_total_mb"],
           "params": param_count(model), "overrides": overrides,
           "shapes": {"bev": [cfg.bev_h, cfg.bev_w], "img": [cfg.img_h, cfg.img_w], "n_cam": cfg.n_cam,
                      "T_in": cfg.history + 1, "layers": cfg.layers, "dim": cfg.dim,
                      "img_backbone": cfg.img_backbone},
           "render_s": render_s, "flop_count_call_s": counted_s}
    log(f"  train {preset:9s} {m['ms']:9.1f} ms/step  {flops / 1e9:10.1f} GFLOP")
    return res


# (stage, what it replays): modules by attribute path under CRISP, loss functions by name
STAGE_MODULES = (("image encoder", "img_encoder"), ("radar encoder", "radar_encoder"), ("TSA", "tsa"),
                 ("SCA", "sca"), ("RCA", "rca"), ("MIG", "mig"), ("FFN", "ffn"), ("decoder", "decoder"))
STAGE_FUNCS = (("loss L_occ (sparse ray)", losses, "sparse_ray_loss"),
               ("loss L_dense (BCE)", losses, "dense_occupancy_loss"),
               ("targets: occupancy_targets", losses, "occupancy_targets"),
               ("targets: thin_points", crisp, "thin_points"))


def _leafify(x):
    """Captured arguments -> fresh leaves: float tensors detached (requires_grad as captured)."""
    if torch.is_tensor(x):
        return x.detach().clone().requires_grad_(x.requires_grad) if x.is_floating_point() else x
    if isinstance(x, (list, tuple)):
        return type(x)(_leafify(v) for v in x)
    if isinstance(x, dict):
        return {k: _leafify(v) for k, v in x.items()}
    return x


def _tensors(x):
    if torch.is_tensor(x):
        return [x]
    if isinstance(x, (list, tuple)):
        return [t for v in x for t in _tensors(v)]
    if isinstance(x, dict):
        return [t for v in x.values() for t in _tensors(v)]
    return []


def _replay(fn, calls, grad):
    """fn over every captured (args, kwargs), in the captured grad mode; with gradients, forward +
    backward of the outputs that carry a graph (gradient = a fixed random tensor of the output's
    shape, drawn once). History frames run without gradient in training, so they replay forward only."""
    prepared = []
    with torch.set_grad_enabled(grad):
        for args, kwargs in calls:
            args, kwargs = _leafify(args), _leafify(kwargs)
            outs = [t for t in _tensors(fn(*args, **kwargs)) if t.requires_grad]
            prepared.append((args, kwargs, [torch.randn_like(t) for t in outs]))

    def run():
        with torch.set_grad_enabled(grad):
            for args, kwargs, grads in prepared:
                outs = [t for t in _tensors(fn(*args, **kwargs)) if t.requires_grad]
                if outs:
                    torch.autograd.backward(outs, grads)
    return run


def bench_stages(device, preset, batch_size, repeats, log, min_s=2.0):
    """Per-stage breakdown of one training step (forward + backward) of `preset` at `batch_size`.

    One step runs with hooks that record the inputs of every stage: the modules of STAGE_MODULES
    (each TSA / SCA / ... call of every layer and frame) and the functions of STAGE_FUNCS. Then
    each stage is replayed alone on those inputs (detached copies, same requires_grad), forward
    and backward with a fixed random output gradient, timed round-robin with the whole step, the
    optimizer (clip + AdamW + zero_grad) and the data (rendering the batch's scenes + collate).
    Stages nest in nothing (the decoder is one stage); the step time not covered by the stages is
    `other` (embeddings, ego_align, camera projection, layer norms, autograd bookkeeping)."""
    cfg = CRISPConfig.preset(preset)
    ds = SyntheticScenes(scene_config(cfg), seed=0, length=batch_size)
    samples = [ds[i] for i in range(batch_size)]
    batch = to_device(collate(samples), device.dev)
    torch.manual_seed(0)
    model = CRISP(cfg).to(device.dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    captured, handles = {}, []
    for stage, attr in STAGE_MODULES:
        for name, mod in model.named_modules():
            if name.split(".")[-1] == attr and (attr == "decoder" or not name.startswith("decoder.")):
                captured.setdefault(stage, [])
                handles.append(mod.register_forward_pre_hook(
                    lambda m, a, k, stage=stage: captured[stage].append((m, a, k, torch.is_grad_enabled())) and None,
                    with_kwargs=True))
    originals = {}
    for stage, owner, fname in STAGE_FUNCS:
        f = getattr(owner, fname)
        originals[(owner, fname)] = f

        def wrapped(*a, _f=f, _stage=stage, **k):
            captured.setdefault(_stage, []).append((_f, a, k, torch.is_grad_enabled()))
            return _f(*a, **k)
        setattr(owner, fname, wrapped)
    try:
        training_step(model, opt, batch)
    finally:
        for h in handles:
            h.remove()
        for (owner, fname), f in originals.items():
            setattr(owner, fname, f)
    calls = {}
    for stage, recs in captured.items():
        if recs:
            by_fn = {}
            for f, a, k, grad in recs:
                by_fn.setdefault((f, grad), []).append((a, k))
            runs = [_replay(f, c, grad) for (f, grad), c in by_fn.items()]
            calls[stage] = lambda runs=runs: [r() for r in runs]
    calls["optimizer (clip + AdamW)"] = lambda: (torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0),
                                                 opt.step())
    calls["data (render + collate)"] = lambda: to_device(collate([ds[i] for i in range(batch_size)]), device.dev)
    calls["whole step"] = lambda: training_step(model, opt, batch)
    for p in model.parameters():                  # the optimizer stage needs gradients to clip
        p.grad = torch.zeros_like(p)
    _, m = bench_side_by_side(device, calls, repeats, min_s=min_s)
    for p in model.parameters():
        p.grad = None
    stages = {k: {"ms": v["ms"], "ms_median": v["ms_median"], "calls_per_step": len(captured.get(k, [])) or 1}
              for k, v in m.items()}
    step = stages.pop("whole step")
    data = stages.pop("data (render + collate)")
    covered = sum(v["ms"] for v in stages.values())
    res = {"preset": preset, "batch_size": batch_size, "step_ms": step["ms"], "step_ms_median": step["ms_median"],
           "stages": stages, "other_ms": step["ms"] - covered, "data_ms": data["ms"],
           "note": "forward + backward of each stage replayed alone on its captured inputs; min over rounds; "
                   "data (rendering) is outside the step: train.py renders each scene once per run"}
    log(f"  stages {preset}: step {step['ms']:.0f} ms, stages cover {covered:.0f} ms")
    return res


def _steps_child(queue, preset, row, batch_size, n_steps, threads):
    torch.set_num_threads(threads)
    queue.put(_tiny_steps(preset, row, batch_size, n_steps))


def _tiny_steps(preset, row, batch_size, n_steps):
    """n_steps training steps of one model on a fixed batch -> seconds (model built outside the timing)."""
    cfg = CRISPConfig.preset(preset, **row)
    pool = make_pool(cfg, 0, batch_size, log=lambda *_: None)
    batch = collate(pool)
    torch.manual_seed(0)
    model = CRISP(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    training_step(model, opt, batch)                                    # warm-up
    t0 = time.perf_counter()
    for _ in range(n_steps):
        training_step(model, opt, batch)
    return time.perf_counter() - t0


def bench_procs(preset, batch_size, n_steps, rounds, log):
    """train.py's two trainings (CRISP and camera-only) on a CPU: in turn in this process at all threads,
    against side by side in two forked processes at half the threads each (train.py --procs 2).
    Seconds for n_steps steps of both models, alternated for `rounds` rounds; min over rounds."""
    import multiprocessing as mp
    from train import CAMERA_ONLY
    rows = ({}, CAMERA_ONLY)
    threads = torch.get_num_threads()
    ctx = mp.get_context("fork")
    turn, side = [], []
    for _ in range(rounds):
        turn.append(sum(_tiny_steps(preset, row, batch_size, n_steps) for row in rows))
        q = ctx.Queue()
        procs = [ctx.Process(target=_steps_child, args=(q, preset, row, batch_size, n_steps, max(1, threads // 2)))
                 for row in rows]
        t0 = time.perf_counter()
        for p in procs:
            p.start()
        [q.get() for _ in procs]
        for p in procs:
            p.join()
        side.append(time.perf_counter() - t0)
    res = {"preset": preset, "batch_size": batch_size, "steps": n_steps, "threads": threads,
           "in_turn_s": min(turn), "side_by_side_s": min(side), "speedup": min(turn) / min(side),
           "note": "side by side includes forking and building both models in the children; in turn only "
                   "the steps (a conservative comparison)"}
    log(f"  procs: {n_steps} steps of 2 models in turn ({threads} threads) {min(turn):.1f} s, side by side "
        f"({max(1, threads // 2)} thread each) {min(side):.1f} s")
    return res


def image_encoder_flops_meta(cfg, n_images):
    """Forward FLOPs of the preset's image encoder at full resolution, on the meta device (no data)."""
    with torch.device("meta"):
        enc = ResNetFPN(cfg.dim, int(cfg.img_backbone[6:]), cfg.n_levels)
        x = torch.empty(n_images, 3, cfg.img_h, cfg.img_w)
        _, flops, _ = count_flops(lambda: enc(x))
    return flops


def bench_paper(device, forward_overrides, log):
    """Section 4: parameters (meta device), image-encoder FLOPs at full resolution (meta device), FLOPs
    of one pretraining forward at batch 1 (shapes overridden by forward_overrides), and on CUDA at
    full shapes the peak memory of one training step."""
    cfg = CRISPConfig.preset("paper")
    with torch.device("meta"):                                              # counting needs no memory
        meta_model = CRISP(cfg)
    params = {key: param_count(getattr(meta_model, name)) for key, name in (
        ("image_encoder", "img_encoder"), ("radar_encoder", "radar_encoder"), ("backbone", "encoder"),
        ("decoder", "decoder"))}
    params["total"] = param_count(meta_model)
    del meta_model
    n_images = (cfg.history + 1) * cfg.n_cam
    res = {"paper_params": params,
           "image_encoder_forward_flops_full_res": image_encoder_flops_meta(cfg, n_images),
           "image_encoder_forward_flops_note": f"ResNet-101-FPN on {n_images} images ({cfg.history + 1} frames x "
                                               f"{cfg.n_cam} cameras) at {cfg.img_h} x {cfg.img_w}, meta device"}
    log(f"  paper params {params['total'] / 1e6:.2f} M; image encoder forward at full res "
        f"{res['image_encoder_forward_flops_full_res'] / 1e12:.2f} TFLOP")

    # one forward at batch 1 (the pretraining forward, losses included), real tensors
    fcfg = CRISPConfig.preset("paper", **forward_overrides)
    pool = make_pool(fcfg, 0, 1, log=lambda *_: None)
    batch = collate(pool)
    # the nuScenes-like rig instead of SyntheticScenes' 100-degree cameras: SCA's hit counts as in the paper
    batch["lidar2img"] = nuscenes_lidar2img((fcfg.img_h, fcfg.img_w))[:, None].expand(
        1, fcfg.history + 1, -1, -1, -1).contiguous()
    batch = to_device(batch, device.dev)
    torch.manual_seed(0)
    model = CRISP(fcfg).to(device.dev).eval()
    t0 = time.perf_counter()
    with torch.no_grad():
        _, flops, per_module = count_flops(lambda: model(batch))
    device.sync()
    res["forward_batch1"] = {"flops": flops, "flops_by_module": per_module, "overrides": forward_overrides,
                             "seconds": time.perf_counter() - t0,
                             "shapes": {"bev": [fcfg.bev_h, fcfg.bev_w], "img": [fcfg.img_h, fcfg.img_w],
                                        "T_in": fcfg.history + 1, "n_cam": fcfg.n_cam}}
    log(f"  paper forward (batch 1{', reduced: ' + str(forward_overrides) if forward_overrides else ''}) "
        f"{flops / 1e12:.3f} TFLOP")
    del model
    if device.cuda and not forward_overrides:
        torch.manual_seed(0)
        model = CRISP(cfg).to(device.dev).train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        try:
            _, m = bench_fn(device, lambda: training_step(model, opt, batch), 1)
            res["train_step_peak_memory"] = {"peak_total_mb": m["peak_total_mb"], "peak_mb": m["peak_mb"],
                                             "ms": m["ms"], "batch_size": 1}
        except torch.cuda.OutOfMemoryError as e:
            res["train_step_peak_memory"] = f"out of memory on {torch.cuda.get_device_name(device.dev)}: {e}"[:300]
        del model, opt
    elif device.cuda:
        res["train_step_peak_memory"] = "skipped (--quick)"
    else:
        res["train_step_peak_memory"] = "skipped (CPU): see --only paper_step (one full paper step, peak RSS), " \
                                        "which runs in a process of its own"
    return res


def nuscenes_shaped_batch(cfg, gen, n_lidar=34000, n_radar=600):
    """A batch of 1 with the tensors of a nuScenes sample at cfg's shapes, random contents: images
    (1, T_in, N_cam, 3, H, W), the nuScenes-like rig, ~34k LiDAR points per frame (one nuScenes sweep)
    on rays from the sensor, n_radar points per radar sweep of 5 radars x n_sweeps, ego moving ~1 m per
    frame. For memory and time only: what is computed depends on shapes, not on the scene."""
    T_in, n_fut = cfg.history + 1, max(cfg.n_future, cfg.n_future_eval)
    x0, y0, z0, x1, y1, z1 = cfg.pc_range
    step = torch.eye(4).clone()
    step[0, 3] = 1.0                                                     # frame j+1 -> j: 1 m forward

    def lidar():
        d = F.normalize(torch.randn(n_lidar, 3, generator=gen) * torch.tensor([1.0, 1.0, 0.1]), dim=-1)
        return d * (2 + 60 * torch.rand(n_lidar, 1, generator=gen)) + torch.tensor([0.0, 0.0, 1.8])

    def radar():
        n = n_radar * cfg.n_sweeps
        xyz = torch.rand(n, 3, generator=gen) * torch.tensor([x1 - x0, y1 - y0, 2.0]) + torch.tensor([x0, y0, 0.0])
        return torch.cat([xyz, torch.randn(n, 3, generator=gen),
                          0.05 * torch.randint(cfg.n_sweeps, (n, 1), generator=gen)], 1)
    return {"images": torch.randn(1, T_in, cfg.n_cam, 3, cfg.img_h, cfg.img_w, generator=gen),
            "lidar2img": nuscenes_lidar2img((cfg.img_h, cfg.img_w))[:, None].expand(1, T_in, -1, -1, -1).contiguous(),
            "img_shape": (cfg.img_h, cfg.img_w),
            "radar": [[radar() for _ in range(T_in)]],
            "ego_state": torch.tensor([[2.0, 0.0, 0.0, 0.0, 0.0]]).expand(1, T_in, 5).contiguous(),
            "hist_cur_to_prev": step.expand(1, T_in, 4, 4).contiguous(),
            "fut_cur_to_prev": step.expand(1, n_fut, 4, 4).contiguous(),
            "lidar_points": [[lidar() for _ in range(n_fut + 1)]],
            "lidar_origin": torch.tensor([0.0, 0.0, 1.8]).expand(1, n_fut + 1, 3).contiguous()}


def bench_paper_step(grad_checkpoint, overrides=None):
    """One full training step (forward, backward, clip, AdamW) of the `paper` preset at batch 1 on a
    nuScenes-shaped batch, in this process: seconds and the peak resident set of the process
    (getrusage ru_maxrss, which includes the model, AdamW state and the interpreter). Run it in a
    fresh process (`python bench.py --only paper_step [--grad_checkpoint]`) so the peak is this step's."""
    import resource
    cfg = CRISPConfig.preset("paper", grad_checkpoint=grad_checkpoint, **(overrides or {}))
    gen = torch.Generator().manual_seed(0)
    batch = nuscenes_shaped_batch(cfg, gen)
    torch.manual_seed(0)
    model = CRISP(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    def maxrss():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20          # KiB -> GiB
    rss_before = maxrss()
    phases, t0 = {}, time.perf_counter()
    out = model(batch)                                  # training_step, in phases (progress on a slow CPU)
    phases["forward"] = (time.perf_counter() - t0, maxrss())
    print(f"  forward {phases['forward'][0]:.1f} s, peak RSS so far {phases['forward'][1]:.2f} GiB", flush=True)
    out["loss"].backward()
    phases["backward"] = (time.perf_counter() - t0, maxrss())
    print(f"  + backward {phases['backward'][0]:.1f} s, peak RSS so far {phases['backward'][1]:.2f} GiB", flush=True)
    torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
    opt.step()
    opt.zero_grad(set_to_none=True)
    loss = float(out["loss"].detach())
    step_s = time.perf_counter() - t0
    peak = maxrss()
    res = {"grad_checkpoint": grad_checkpoint, "step_s": step_s, "peak_rss_gib": peak,
           "phases_cumulative_s_and_peak_gib": phases,
           "rss_before_step_gib": rss_before, "loss": loss, "params": param_count(model),
           "threads": torch.get_num_threads(), "overrides": overrides or {},
           "shapes": {"bev": [cfg.bev_h, cfg.bev_w], "img": [cfg.img_h, cfg.img_w], "n_cam": cfg.n_cam,
                      "T_in": cfg.history + 1, "layers": cfg.layers, "img_backbone": cfg.img_backbone,
                      "lidar_points_per_frame": int(batch["lidar_points"][0][0].shape[0])},
           "note": "fp32 on CPU, batch 1; peak = ru_maxrss of the process (model, AdamW state, inputs, "
                   "activations, allocator slack)"}
    print(f"  paper step (grad_checkpoint={grad_checkpoint}): {step_s:.1f} s, peak RSS {peak:.2f} GiB "
          f"(before the step {rss_before:.2f} GiB)", flush=True)
    return res


# --------------------------------------------------------------------------- report

def fmt_ms(v):
    return f"{v:10.1f}" if v is not None else f"{'-':>10s}"


def fmt_mb(v):
    return f"{v:9.0f}" if v is not None else f"{'-':>9s}"


def print_report(r):
    env = r["env"]
    print()
    print(f"CRISP bench  device={env['device']}  torch={env['torch']}  threads={env['threads']}  "
          f"mode={'quick' if env['quick'] else 'full'}  load avg {env['loadavg_start']} -> {env['loadavg_end']}  "
          f"models use ms_deform_attn={env['model_ms_deform_attn']}")
    print(f"peak memory: {env['peak_memory_method']}")
    print(f"timing: {env['timing']}")
    if env.get("busy_warning"):
        print(f"WARNING: {env['busy_warning']}")
    if env["reduced_shapes"]:
        print(f"{'QUICK MODE' if env['quick'] else 'FULL MODE ON A CPU'}, reduced shapes: "
              f"{json.dumps(env['reduced_shapes'])}")
    if "matmul" in r:
        mm = r["matmul"]
        print(f"matmul {mm['n']}^3 float32: {mm['flops_per_s'] / 1e9:.1f} GFLOP/s")
    if "ms_deform_attn" in r:
        print("\n1. ms_deform_attn (ms = min over runs; peak = extra MiB; diff = max |x - baseline|, float32)")
        print(f"{'case':<12s}{'baseline':>10s}{'ours':>10s}{'speedup':>9s}{'pk base':>9s}{'pk ours':>9s}{'diff':>10s}")
        for case, row in r["ms_deform_attn"].items():
            print(f"{case:<12s}{fmt_ms(row['baseline_ms'])}{fmt_ms(row['ours_ms'])}{row['speedup_ours']:9.2f}"
                  f"{fmt_mb(row['baseline_peak_mb'])}{fmt_mb(row['ours_peak_mb'])}{row['max_abs_diff']:10.1e}")
        for case, row in r["ms_deform_attn"].items():
            if case.endswith("fwd_bwd"):
                s = row["shapes"]
                g = row["ours_max_abs_diff_grads"]
                print(f"  {case}: shapes B={s['B']} Nq={s['Nq']} heads={s['heads']} d={s['d']} "
                      f"levels={s['levels']} P={s['points']}"
                      + (f" (max_len {s['max_len']})" if "max_len" in s else ""))
                print(f"    grad diff {max(g.values()):.1e} "
                      f"(largest |grad|: {max(row['max_abs_grad'].values()):.1e})")
    if "sca_rebatching" in r:
        s = r["sca_rebatching"]
        geo = s["geometry"]
        print(f"\n2. SCA rebatched vs all queries x all cameras: BEV {geo['bev_hw'][0]} x {geo['bev_hw'][1]}, "
              f"6 cameras, hits/camera {geo['hits_per_camera']} (max_len {geo['max_len']} = "
              f"{100 * geo['max_len_fraction']:.1f}% of the queries)")
        print(f"{'mode':<10s}{'dense ms':>10s}{'rebatch ms':>11s}{'speedup':>9s}{'pk dense':>10s}{'pk rebatch':>11s}"
              f"{'max diff':>10s}")
        for mode in ("fwd", "fwd_bwd"):
            row = s[mode]
            d = row.get("max_abs_diff", row.get("max_abs_diff_grads"))
            print(f"{mode:<10s}{fmt_ms(row['dense_ms'])}{row['rebatched_ms']:11.1f}{row['speedup']:9.2f}"
                  f"{fmt_mb(row['dense_peak_mb'])} {fmt_mb(row['rebatched_peak_mb'])} {d:9.1e}")
    if "train_step" in r:
        print("\n3. training step (forward + backward + clip + AdamW)")
        print(f"{'preset':<10s}{'ms/step':>10s}{'samples/s':>11s}{'GFLOP/step':>12s}{'GFLOP/s':>10s}"
              f"{'of matmul':>10s}{'peak MiB':>10s}  shapes")
        for preset, row in r["train_step"].items():
            sh = row["shapes"]
            print(f"{preset:<10s}{row['ms']:10.1f}{row['samples_per_s']:11.3f}{row['flops'] / 1e9:12.1f}"
                  f"{row['achieved_flops_per_s'] / 1e9:10.1f}{100 * row['fraction_of_matmul_peak']:9.1f}%"
                  f"{fmt_mb(row['peak_total_mb'])}   batch {row['batch_size']}, "
                  f"BEV {sh['bev'][0]}x{sh['bev'][1]}, img {sh['img'][0]}x{sh['img'][1]} x {sh['n_cam']} cams "
                  f"x {sh['T_in']} frames"
                  + (" (reduced)" if row["overrides"] else ""))
    if "stages" in r:
        st = r["stages"]
        print(f"\n3b. stage breakdown of one {st['preset']} training step (batch {st['batch_size']}, forward + backward, "
              f"each stage replayed alone): step {st['step_ms']:.1f} ms")
        rows = sorted(st["stages"].items(), key=lambda kv: -kv[1]["ms"]) + [("other (not in a stage)",
                                                                              {"ms": st["other_ms"], "calls_per_step": ""})]
        for name, row in rows:
            print(f"  {name:<30s}{row['ms']:9.1f} ms {100 * row['ms'] / st['step_ms']:6.1f}%   calls/step {row['calls_per_step']}")
        print(f"  {'data (render + collate, once per scene)':<30s}{st['data_ms']:9.1f} ms")
    if "procs" in r:
        pr = r["procs"]
        print(f"\n3c. the two tiny trainings, {pr['steps']} steps each: in turn at {pr['threads']} threads "
              f"{pr['in_turn_s']:.1f} s, side by side in 2 processes {pr['side_by_side_s']:.1f} s "
              f"({pr['speedup']:.2f}x)")
    if "paper_step" in r:
        ps = r["paper_step"]
        print(f"\n4b. paper preset, one training step at batch 1 on this machine (grad_checkpoint="
              f"{ps['grad_checkpoint']}): {ps['step_s']:.1f} s, peak RSS {ps['peak_rss_gib']:.2f} GiB")
    if "paper" in r:
        p = r["paper"]
        pp = r["paper_params"]
        print("\n4. paper preset")
        print("  parameters: " + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in pp.items()))
        print(f"  image encoder forward FLOPs at full resolution: "
              f"{p['image_encoder_forward_flops_full_res'] / 1e12:.3f} TFLOP ({p['image_encoder_forward_flops_note']})")
        fb = p["forward_batch1"]
        sh = fb["shapes"]
        print(f"  forward FLOPs at batch 1: {fb['flops'] / 1e12:.3f} TFLOP  (BEV {sh['bev'][0]}x{sh['bev'][1]}, "
              f"img {sh['img'][0]}x{sh['img'][1]}, {sh['T_in']} frames"
              f"{'; REDUCED shapes' if fb['overrides'] else ''})  "
              + ", ".join(f"{k} {v / 1e9:.1f} G" for k, v in fb["flops_by_module"].items()))
        tm = p["train_step_peak_memory"]
        print("  training step peak memory: " + (f"{tm['peak_total_mb']:.0f} MiB" if isinstance(tm, dict) else tm))
    print(f"\ntotal {r['env']['total_s']:.1f} s -> {r['env']['out']}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="reduced shapes where stated (< 2 min on 2 CPU cores)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    ap.add_argument("--out", default="bench.json")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: torch's; --quick on a busy CPU: 1, see the busy warning)")
    ap.add_argument("--only", default="matmul,msda,sca,train,stages,procs,paper",
                    help="comma-separated subset of: matmul, msda, sca, train, stages, procs, paper, paper_step")
    ap.add_argument("--grad_checkpoint", action="store_true",
                    help="paper_step: with activation checkpointing (CRISPConfig.grad_checkpoint)")
    ap.add_argument("--msda", default="ours", choices=sorted(MSDA_IMPLS),
                    help="ms_deform_attn used inside the models of sections 2-4 (patched into bev.py's module "
                         "namespace; section 1 always measures both)")
    args = ap.parse_args(argv)
    sections = set(args.only.split(","))
    unknown = sections - {"matmul", "msda", "sca", "train", "stages", "procs", "paper", "paper_step"}
    if unknown:
        raise SystemExit(f"--only: unknown sections {sorted(unknown)}")
    device = Device(args.device)
    load = os.getloadavg()[0]
    busy = not device.cuda and load > 0.5 * (os.cpu_count() or 1)
    auto_threads = args.threads is None and args.quick and busy and load >= (os.cpu_count() or 1)
    if args.threads or auto_threads:
        # a busy machine (other processes on every core): OpenMP barriers of several threads then wait
        # for descheduled threads on every op, which made the tiny step 20x slower here; one thread does not
        torch.set_num_threads(args.threads or 1)
    P = QUICK if args.quick else FULL if device.cuda else FULL_CPU
    if args.msda != "ours":
        bev.ms_deform_attn = MSDA_IMPLS[args.msda]           # DeformAttn / TSA look it up at call time
    t_start = time.perf_counter()
    log = lambda msg: print(msg, flush=True)
    cpu_name = platform.processor() or platform.machine()
    env = {"device": torch.cuda.get_device_name(device.dev) if device.cuda else f"cpu ({cpu_name})",
           "torch": torch.__version__, "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
           "quick": args.quick, "model_ms_deform_attn": args.msda,
           "loadavg_start": [round(v, 2) for v in os.getloadavg()], "peak_memory_method": device.peak_method(),
           "timing": ("ms = min over timed calls, implementations timed round-robin; " +
                      ("quick: the first (memory) call and >= 1 more round (up to 8 while a case takes < 1 s)"
                       if args.quick else
                       "full: one warm-up (memory) call, then >= 3 rounds (up to 8 while a case takes < 5 s)") +
                      "; training steps: timed after the FLOP-counting step"),
           "flops": "torch.utils.flop_counter.FlopCounterMode (matmul/conv/attention ops only, 2 per MAC)",
           "reduced_shapes": {k: v for k, v in P.items() if k in ("bev_queries", "sca_queries", "sca_bev",
                                                                     "ablation", "paper_forward")}
           if P is not FULL else None}
    if busy:
        env["busy_warning"] = (f"load average {load:.1f} on {os.cpu_count()} CPUs at start: if other work is "
                               f"running, timings are noisy, and with more threads than free cores OpenMP waits can "
                               f"slow small ops by 10x or more" +
                               (" (so --quick uses 1 thread; --threads N overrides)" if auto_threads
                                else " (try --threads 1)"))
        log("WARNING: " + env["busy_warning"])
    r = {"env": env}
    gen = torch.Generator().manual_seed(0)
    # the matmul rate is needed by the training-step fractions
    if "matmul" in sections or "train" in sections:
        r["matmul"] = matmul_rate(device, 8192 if device.cuda else 2048)
        log(f"matmul: {r['matmul']['flops_per_s'] / 1e9:.1f} GFLOP/s")
    if "msda" in sections:
        cfg = CRISPConfig.preset("paper")
        uv, valid, geo = sca_geometry(cfg)
        r["ms_deform_attn"] = {}
        for name, B in (("tsa", 2), ("rca", 1)):
            case, shapes = bev_inputs(P["bev_queries"], gen, B)
            shapes["call"] = "TSA (queue of 2 as batch 2)" if B == 2 else "RCA / decoder attention (batch 1)"
            r["ms_deform_attn"].update(bench_msda_case(device, name, case, shapes, P, gen, log))
            del case
        sca, sca_shapes = sca_inputs(uv, valid, P["sca_queries"], gen)
        sca_shapes["hits_per_camera"] = geo["hits_per_camera"]
        r["ms_deform_attn"].update(bench_msda_case(device, "sca", sca, sca_shapes, P, gen, log))
        del sca
    if "sca" in sections:
        r["sca_rebatching"] = bench_sca(device, P, gen, log)
    if "train" in sections:
        r["train_step"] = {
            "tiny": bench_train(device, "tiny", {}, 4, P["tiny_repeats"], r["matmul"], log),
            "ablation": bench_train(device, "ablation", P["ablation"], 1, P["train_repeats"], r["matmul"], log)}
    if "paper_step" in sections:
        r["paper_step"] = bench_paper_step(args.grad_checkpoint)
    if "procs" in sections:
        r["procs"] = bench_procs("tiny", 4, P["procs_steps"], P["stage_repeats"], log)
    if "stages" in sections:
        r["stages"] = bench_stages(device, "tiny", 4, P["stage_repeats"], log, min_s=P["min_s"])
    if "paper" in sections:
        paper = bench_paper(device, P["paper_forward"], log)
        r["paper_params"] = paper.pop("paper_params")
        r["paper"] = paper
    env["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    env["total_s"] = time.perf_counter() - t_start
    env["out"] = args.out
    with open(args.out, "w") as f:
        json.dump(r, f, indent=1)
    print_report(r)
    return r


if __name__ == "__main__":
    main()
