"""Benchmarks of CRISP's hot paths, each implementation timed beside its baseline in the same run.

    python bench.py --quick            # reduced shapes, < 2 min on 2 CPU cores
    python bench.py [--device cuda]    # the paper's shapes (on a CPU the model-level sections stay reduced)
    python bench.py --only msda,sca    # any of: msda, sca, train, stages, paper, paper_step
    python bench.py --only paper_step [--grad_checkpoint]    # alone: one paper step (CPU: ~15 min, 13+ GiB)

msda   bev.ms_deform_attn vs mmcv's pure-PyTorch algorithm (ms_deform_attn_baseline) on the inputs the real
       layers build: TSA (200 x 200 BEV, the 2-entry queue as batch 2, 8 heads, 4 points), RCA and the decoder
       (batch 1), SCA (rebatched hit queries of 6 nuScenes-like cameras, 4 FPN levels of 928 x 1600, 8 points);
sca    SCA with rebatching vs all queries x all cameras (sca_dense), same weights. Both: forward, forward +
       backward, peak memory, max |diff| of the output and of the gradients.
train  one step (forward, backward, clip, AdamW) of `tiny` (batch 4) and `ablation` (batch 1) on SyntheticScenes
       samples, targets built in the step: ms/step, FLOPs, fraction of the matmul rate measured in the run.
stages where one training step of `tiny` (batch 4) goes, pretraining and the joint downstream step: per stage
       (encoders, each attention, rendering, decoder, heads, each loss term, targets, data, optimizer) ms
       forward and backward, FLOPs, fraction of the matmul rate; the rows sum to the step (bench_stages).
paper  parameters by component, image-encoder FLOPs at 928 x 1600 (meta device), forward FLOPs at batch 1;
       paper_step: seconds and peak memory of one training step at batch 1.

Time: wall clock of one call (CUDA synchronised); `ms` = min over the timed calls (robust on a shared machine),
`ms_median` their median. The implementations of one case run round-robin, so load changes hit them alike: the
first call of each measures memory (a warm-up in full mode, timed in --quick), then >= `repeats` rounds, up to 8
while the rounds took < min_s. Training steps are timed after a FLOP-counting step. Peak memory: what a call
needs above the memory in use before it; CUDA: max_memory_allocated - memory_allocated; CPU (torch's
allocations are invisible to tracemalloc): VmHWM after - VmRSS before, after malloc_trim and a VmHWM reset
(/proc/self/clear_refs), allocator slack included. FLOPs: torch.utils.flop_counter (matmul / conv / attention,
2 per multiply-add; grid_sample and elementwise ops uncounted). --out records torch, the device, the git commit.
"""
import argparse
import bisect
import contextlib
import ctypes
import json
import math
import os
import re
import statistics
import subprocess
import time

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

import bev_fast as bev    # the timed path is bev_fast's: bev.ms_deform_attn here is its kernel
import crisp
import e2e
import losses
from bev import bev_ref_points, flatten_levels, pillar_points, project_to_cameras
from bev_fast import FastDeformAttn as DeformAttn, FastSpatialCrossAttention as SpatialCrossAttention
from checkpoint import atomic_write_json
from crisp import CRISP, CRISPConfig, param_count
from data import SyntheticScenes, collate
from e2e import CRISPStack, DownstreamConfig
from finetune import detector_collate
from pools import make_pool, scene_config, to_device
from road_users import CLASSES

NUSC_IMG_HW, NUSC_YAWS = (928, 1600), (0.0, 55.0, -55.0, 110.0, -110.0, 180.0)  # padded images, camera yaws
QUICK = dict(bev_queries=8000,         # TSA / RCA: evenly strided queries; the value map stays 200 x 200
             sca_msda_bev=(72, 72),    # SCA kernel: ~1000 hit queries per camera (the paper's grid: ~7.7k)
             sca_bev=(32, 32), ablation=dict(img_h=128, img_w=224, bev_h=50, bev_w=50),
             paper=dict(img_h=184, img_w=320, bev_h=50, bev_w=50),
             repeats=1, first_timed=True, min_s=1.0, tiny_steps=3, ablation_steps=1, stage_steps=1)
QUICK["paper_step"] = QUICK["paper"]
FULL = dict(bev_queries=None, sca_msda_bev=None, sca_bev=None, ablation={}, paper={}, paper_step={},
            repeats=3, first_timed=False, min_s=5.0, tiny_steps=5, ablation_steps=2, stage_steps=3)
# on a CPU a full-size ablation / paper step is minutes and 13+ GiB, and a 200 x 200 dense SCA 240k queries
# per call: the model-level sections keep quick's shapes there (paper_step runs the full step alone)
FULL_CPU = dict(FULL, sca_bev=(100, 100), ablation=QUICK["ablation"], paper=QUICK["paper"])


# --------------------------------------------------------------------------- measurement

def _status_kb(field):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def _reset_hwm():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")                                   # VmHWM := VmRSS
        return True
    except OSError:
        return False


_malloc_trim = getattr(ctypes.CDLL(None), "malloc_trim", lambda pad: None)   # glibc: free pages leave VmRSS


class Device:
    """Synchronised timing and the peak memory of one call, on cpu or cuda."""

    def __init__(self, name):
        self.dev = torch.device(name)
        self.cuda = self.dev.type == "cuda"
        if self.cuda and not torch.cuda.is_available():
            raise SystemExit("--device cuda: no CUDA device visible to torch")
        self.cpu_peak = not self.cuda and _reset_hwm()
        self.matmul = None

    def clock(self):
        if self.cuda:
            torch.cuda.synchronize(self.dev)
        return time.perf_counter()

    def timed(self, fn):
        t0 = self.clock()
        out = fn()
        return out, self.clock() - t0

    def matmul_rate(self):
        """FLOP/s of a float32 n x n matmul (TF32 only if allowed), the best of 6; measured once per run."""
        if self.matmul is None:
            n = 8192 if self.cuda else 2048
            a, b = torch.randn(n, n, device=self.dev), torch.randn(n, n, device=self.dev)
            self.matmul = 2 * n ** 3 / min(self.timed(lambda: a @ b)[1] for _ in range(6))
        return self.matmul

    def measured(self, fn):
        """(result, seconds, MiB above the memory in use before the call, peak MiB in all; None: unknown)."""
        if self.cuda:
            torch.cuda.synchronize(self.dev)
            torch.cuda.reset_peak_memory_stats(self.dev)
            base = torch.cuda.memory_allocated(self.dev)
        elif self.cpu_peak:
            _malloc_trim(0)
            _reset_hwm()
            base = _status_kb("VmRSS") * 1024
        out, dt = self.timed(fn)
        if not (self.cuda or self.cpu_peak):
            return out, dt, None, None
        peak = torch.cuda.max_memory_allocated(self.dev) if self.cuda else _status_kb("VmHWM") * 1024
        return out, dt, (peak - base) / 2 ** 20, peak / 2 ** 20


def side_by_side(device, calls, repeats, first_timed=False, min_s=0.0, max_rounds=8):
    """Time {name: fn} round-robin (see the docstring). Returns ({name: its first result}, {name: metrics})."""
    outs, metrics, times = {}, {}, {}
    for name, fn in calls.items():
        outs[name], dt, peak, total = device.measured(fn)
        metrics[name] = {"peak_mb": peak, "peak_total_mb": total}
        times[name] = [dt] if first_timed else []
    rounds = 0
    while rounds < repeats or (sum(map(sum, times.values())) < min_s and rounds < max_rounds):
        for name, fn in calls.items():
            times[name].append(device.timed(fn)[1])        # [1]: the result is freed before the next call
        rounds += 1
    for name, t in times.items():
        metrics[name].update(ms=1e3 * min(t), ms_median=1e3 * statistics.median(t), runs=len(t))
    return outs, metrics


def count_flops(fn):
    """(result, FLOPs, FLOPs per top-level module) of one call of fn."""
    with FlopCounterMode(display=False) as fc:
        out = fn()
    per = {k.split(".")[1]: int(sum(v.values())) for k, v in fc.get_flop_counts().items() if k.count(".") == 1}
    return out, int(fc.get_total_flops()), per


def compare(device, P, impls, inputs, out_shape, params=(), title=""):
    """Forward (no autograd) and forward + backward of impls {name: fn(*inputs)}, baseline first: metrics and
    max |diff| of the output and of the gradients w.r.t. inputs and params. Prints one row per mode."""
    def diff(a, b):
        return float((a.double() - b.double()).abs().max())

    cot = torch.randn(out_shape, generator=torch.Generator().manual_seed(1)).to(device.dev)  # fixed d loss / d out

    def fwd_bwd(fn):
        leaves = [t.detach().requires_grad_() for t in inputs]
        out = fn(*leaves)
        return [out.detach(), *torch.autograd.grad(out, leaves + list(params), cot)]

    res = {}
    for mode in ("fwd", "fwd_bwd"):
        calls = {k: (lambda f=f: [f(*inputs)]) if mode == "fwd" else (lambda f=f: fwd_bwd(f)) for k, f in impls.items()}
        with torch.set_grad_enabled(mode == "fwd_bwd"):
            outs, met = side_by_side(device, calls, P["repeats"], P["first_timed"], P["min_s"])
        ref, ours = outs.values()
        row = res[f"{title} {mode}"] = {"impls": met, "max_abs_diff": diff(ours[0], ref[0])}
        if mode == "fwd_bwd":
            row["max_abs_diff_grads"] = max(diff(a, b) for a, b in zip(ours[1:], ref[1:]))
            row["max_abs_grad"] = max(float(g.abs().max()) for g in ref[1:])        # the scale of the diffs
        b, o = met.values()
        mib = "".join(f"{m['peak_mb']:9.0f}" if m["peak_mb"] is not None else f"{'-':>9s}" for m in (b, o))
        grads = f"{row['max_abs_diff_grads']:10.1e}" if mode == "fwd_bwd" else ""
        print(f"  {title + ' ' + mode:<14s}{b['ms']:9.1f}{o['ms']:9.1f}{b['ms'] / o['ms']:8.2f}{mib}"
              f"{row['max_abs_diff']:9.1e}{grads}", flush=True)
        del outs, ref, ours
    return res


TABLE_HEAD = (f"  {'case':<14s}{'base ms':>9s}{'ours ms':>9s}{'speedup':>8s}{'base MiB':>9s}{'ours MiB':>9s}"
              f"{'diff':>9s}{'grad diff':>10s}")


# --------------------------------------------------------------------------- msda, sca

def ms_deform_attn_baseline(value, spatial_shapes, sampling_locations, attention_weights):
    """mmcv's `multi_scale_deformable_attn_pytorch` algorithm: per level, bilinear grid_sample of the value
    (B*heads, d, H_l, W_l) at 2 * loc - 1 (zeros padding, align_corners=False); the samples of all levels
    are stacked (B*heads, d, Nq, L*P), weighted and summed. Same signature as bev.ms_deform_attn."""
    B, S, heads, d = value.shape
    _, Nq, _, L, P, _ = sampling_locations.shape
    hw = spatial_shapes.tolist()
    grids = 2 * sampling_locations - 1
    samples = []
    for lvl, (value_l, (H_l, W_l)) in enumerate(zip(value.split([h * w for h, w in hw], dim=1), hw)):
        value_l = value_l.flatten(2).transpose(1, 2).reshape(B * heads, d, H_l, W_l)
        grid_l = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)           # (B*heads, Nq, P, 2)
        samples.append(F.grid_sample(value_l, grid_l, mode="bilinear", padding_mode="zeros", align_corners=False))
    weights = attention_weights.transpose(1, 2).reshape(B * heads, 1, Nq, L * P)
    out = (torch.stack(samples, dim=-2).flatten(-2) * weights).sum(-1)      # (B*heads, d, Nq)
    return out.view(B, heads * d, Nq).transpose(1, 2).contiguous()


def randomised(attn):
    """DeformAttn away from its init, so the sampling is not the init's pattern: offsets = the init's
    directions + ~N(0, 1) cells, weights a softmax of ~N(0, 1) logits (for unit-variance queries)."""
    with torch.no_grad():
        for lin in (attn.sampling_offsets, attn.attention_weights):
            lin.weight.normal_(0, lin.in_features ** -0.5)
    return attn


def kernel_inputs(call):
    """The arguments `call` passes to bev.ms_deform_attn: the kernel runs on what the real layer builds."""
    seen, orig = [], bev.ms_deform_attn
    bev.ms_deform_attn = lambda *args: seen.append(args) or orig(*args)
    try:
        with torch.no_grad():
            call()
    finally:
        bev.ms_deform_attn = orig
    return seen[0]


def nuscenes_lidar2img(img_hw=NUSC_IMG_HW):
    """(6, 4, 4) ego -> image of a nuScenes-like rig: level pinholes 1.6 m above the ego origin, OpenCV
    axes (rows: right, down, forward), principal point at the centre, focal 1266 px at a width of 1600."""
    H, W = img_hw
    f = 1266.0 * W / 1600.0
    K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    mats = []
    for c, s in ((math.cos(math.radians(y)), math.sin(math.radians(y))) for y in NUSC_YAWS):
        E = torch.eye(4, dtype=torch.float64)
        E[:3, :3] = torch.tensor([[s, -c, 0], [0, 0, -1], [c, s, 0]])
        E[:3, 3] = -E[:3, :3] @ torch.tensor([0.0, 0.0, 1.6], dtype=torch.float64)
        mats.append(K @ E)
    return torch.stack(mats).float()


def paper_sca(bev_hw, gen):
    """The paper preset's SCA on the rig: module, query (1, N, C), its 4 FPN levels (6, C, H_l, W_l) of a
    928 x 1600 image (strides 8-64), uv, valid, and the hit queries per camera."""
    cfg = CRISPConfig.preset("paper")
    H, W = bev_hw or (cfg.bev_h, cfg.bev_w)
    pts = pillar_points(cfg.pc_range, H, W, cfg.n_heights)
    uv, valid = project_to_cameras(pts, nuscenes_lidar2img()[None], NUSC_IMG_HW)
    torch.manual_seed(0)
    sca = SpatialCrossAttention(cfg.dim, cfg.heads, cfg.n_levels, cfg.sca_points, cfg.n_heights).eval()
    randomised(sca.attn)
    feats = [torch.randn(6, cfg.dim, math.ceil(928 / s), math.ceil(1600 / s), generator=gen) for s in (8, 16, 32, 64)]
    query = torch.randn(1, H * W, cfg.dim, generator=gen)
    return sca, query, feats, uv, valid, valid.any(-1)[0].sum(-1).tolist()


def bench_msda(device, P, gen):
    print(f"\nms_deform_attn, baseline = mmcv's algorithm (ms: min; MiB: peak above; diff: max |x - baseline|)\n"
          f"{TABLE_HEAD}")
    cases, ref, shapes = {}, bev_ref_points(200, 200), torch.tensor([[200, 200]])
    ref = ref[::math.ceil(len(ref) / P["bev_queries"])] if P["bev_queries"] else ref
    for name, B in (("tsa", 2), ("rca", 1)):                  # TSA: the 2-entry queue runs as batch 2
        torch.manual_seed(0)
        attn = randomised(DeformAttn(256, 8, 1, 4))
        q, v = torch.randn(B, len(ref), 256, generator=gen), torch.randn(B, 200 * 200, 256, generator=gen)
        cases[name] = kernel_inputs(lambda: attn(q, v, shapes, ref[None, :, None].expand(B, -1, -1, -1)))
    sca, q, feats, uv, valid, hits = paper_sca(P["sca_msda_bev"], gen)
    cases["sca"] = kernel_inputs(lambda: sca(q, flatten_levels(feats), uv, valid))
    res = {"sca_hits_per_camera": hits}
    for name, args in cases.items():
        value, spatial, loc, attn = (t.to(device.dev) for t in args)
        impls = {"baseline": lambda v, loc, a: ms_deform_attn_baseline(v, spatial, loc, a),
                 "ours": lambda v, loc, a: bev.ms_deform_attn(v, spatial, loc, a)}
        out_shape = (*loc.shape[:2], value.shape[2] * value.shape[3])
        for key, row in compare(device, P, impls, [value, loc, attn], out_shape, title=name).items():
            res[key] = dict(row, value=list(value.shape), loc=list(loc.shape), levels=spatial.tolist())
    return res


def sca_dense(sca, query, cam_value, uv, valid):
    """bev.SpatialCrossAttention for all queries x all cameras (no rebatching), non-hits masked after."""
    B, N, C = query.shape
    n_cam = valid.shape[1]
    hit = valid.any(-1)                                                     # (B, N_cam, N)
    out = sca.attn(query[:, None].expand(-1, n_cam, -1, -1).flatten(0, 1), *cam_value, uv.flatten(0, 1))
    out = (out.view(B, n_cam, N, C) * hit[..., None]).sum(1)
    return sca.dropout(sca.output_proj(out / hit.sum(1).clamp(min=1).to(query.dtype)[..., None]))


def bench_sca(device, P, gen):
    sca, query, feats, uv, valid, hits = paper_sca(P["sca_bev"], gen)
    print(f"\nSCA, baseline = all queries x all cameras ({query.shape[1]} queries; hits per camera {hits})\n"
          f"{TABLE_HEAD}")
    sca, uv, valid = sca.to(device.dev), uv.to(device.dev), valid.to(device.dev)
    inputs = [t.to(device.dev) for t in [query, *feats]]              # the image features are trained too
    impls = {"dense": lambda q, *f: sca_dense(sca, q, flatten_levels(f), uv, valid),
             "rebatched": lambda q, *f: sca(q, flatten_levels(f), uv, valid)}
    res = compare(device, P, impls, inputs, query.shape, list(sca.parameters()), title="sca")
    return dict(res, bev_queries=query.shape[1], hits_per_camera=hits)


# --------------------------------------------------------------------------- train

def training_step(model, opt, batch, grad_clip=10.0, forward=None):
    """One step as train.py runs it (grad_accum 1) on the loss terms forward(batch) (default: model(batch))."""
    out = (forward or model)(batch)
    out["loss"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()
    opt.zero_grad(set_to_none=True)
    return out


def bench_train(device, P, gen):
    res = {"matmul_flops_per_s": device.matmul_rate()}
    print(f"\ntraining step (float32 matmul {res['matmul_flops_per_s'] / 1e9:.1f} GFLOP/s)")
    for preset, overrides, bs, steps in (("tiny", {}, 4, P["tiny_steps"]),
                                         ("ablation", P["ablation"], 1, P["ablation_steps"])):
        cfg = CRISPConfig.preset(preset, **overrides)
        batch = to_device(collate(make_pool(cfg, 0, bs, log=lambda *_: None)), device.dev)
        torch.manual_seed(0)
        model = CRISP(cfg).to(device.dev).train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
        _, flops, per_module = count_flops(lambda: training_step(model, opt, batch))   # also the warm-up
        m = side_by_side(device, {"step": lambda: training_step(model, opt, batch)}, steps - 1, True)[1]["step"]
        frac = flops / (m["ms"] / 1e3) / res["matmul_flops_per_s"]
        res[preset] = dict(m, batch_size=bs, flops=flops, flops_by_module=per_module, fraction_of_matmul=frac,
                           overrides=overrides, bev=[cfg.bev_h, cfg.bev_w], img=[cfg.img_h, cfg.img_w])
        print(f"  {preset:<9s}{m['ms']:9.1f} ms/step {flops / 1e9:8.1f} GFLOP {100 * frac:5.1f}% of matmul  batch "
              f"{bs}, BEV {cfg.bev_h}x{cfg.bev_w}, img {cfg.img_h}x{cfg.img_w}{' (reduced)' if overrides else ''}")
    return res


# --------------------------------------------------------------------------- stages

# (stage, what it covers): modules by a regex of their name in the model, functions by (module, name) where the
# model looks them up. A stage counts only where no other stage is running (the decoder's attention is the decoder's)
BACKBONE_STAGES = (("image encoder", r"(.*\.)?img_encoder"), ("radar encoder", r"(.*\.)?radar_encoder"),
                   ("TSA", r".*encoder\.layers\.\d+\.tsa"), ("SCA", r".*encoder\.layers\.\d+\.sca"),
                   ("RCA", r".*encoder\.layers\.\d+\.rca"), ("MIG (rendering)", r".*encoder\.layers\.\d+\.mig"),
                   ("latent rendering", r".*encoder\.layers\.\d+\.latent"),
                   ("FFN", r".*encoder\.layers\.\d+\.ffn"))
PRETRAIN_STAGES = BACKBONE_STAGES + (
    ("decoder", r"decoder"), ("targets (thin_points)", (crisp, "thin_points")),
    ("targets (occupancy_targets)", (losses, "occupancy_targets")), ("L_occ (sparse ray)", (losses, "sparse_ray_loss")),
    ("L_dense (vidar)", (losses, "vidar_dense_loss")), ("L_dense (bce)", (losses, "dense_occupancy_loss")))
DOWNSTREAM_STAGES = BACKBONE_STAGES + (
    ("detect head", r"detector\.head"), ("track / agent query (bev_at)", (e2e, "bev_at")), ("map head", r"map"),
    ("motion head", r"motion"), ("occupancy head", r"occ"), ("plan head", r"plan"),
    ("targets", (e2e, "detection_targets")), ("targets", (e2e, "pad_agents")), ("targets", (e2e, "agent_masks")),
    ("L_det", (e2e, "detection_loss")), ("L_map", (e2e, "map_loss")), ("L_motion", (e2e, "motion_loss")),
    ("L_occ", (e2e, "occ_loss")), ("L_plan", (e2e, "plan_loss")))


class StageClock:
    """Splits one training step into stages by `clock` (seconds, or FLOPs counted so far). Forward: module
    pre / post hooks and wrapped functions read the clock around the outermost stage running. Backward:
    autograd numbers its graph nodes in creation order, so a node belongs to the stage whose forward span of
    node numbers holds it; hooks on the node read the clock around its backward. Nothing computed changes."""

    def __init__(self, clock):
        self.clock, self.rows, self.spans, self.owner = clock, {}, [], None
        self.marker = torch.zeros((), requires_grad=True)

    def seq(self):
        """The number the next autograd node will get (one past a throwaway node's)."""
        with torch.enable_grad():
            return (self.marker + 0).grad_fn._sequence_nr() + 1

    def row(self, stage):
        return self.rows.setdefault(stage, {"fwd": 0, "bwd": 0, "calls": 0})

    def enter(self, stage, owner):
        if self.owner is None:
            self.stage, self.owner, self.s0, self.t0 = stage, owner, self.seq(), self.clock()

    def leave(self, owner):
        if self.owner is owner:
            r = self.row(self.stage)
            r["fwd"] += self.clock() - self.t0
            r["calls"] += 1
            self.spans.append((self.s0, self.seq(), self.stage))
            self.owner = None

    @contextlib.contextmanager
    def hooked(self, model, stages):
        handles, patched = [], []
        for stage, where in stages:
            if isinstance(where, str):
                for name, mod in model.named_modules():
                    if re.fullmatch(where, name):
                        handles += [mod.register_forward_pre_hook(lambda m, a, s=stage: self.enter(s, m)),
                                    mod.register_forward_hook(lambda m, a, out: self.leave(m))]
            else:
                owner, fname = where
                patched.append((owner, fname, getattr(owner, fname)))
                setattr(owner, fname, self.wrapped(stage, patched[-1][2]))
        try:
            yield
        finally:
            for h in handles:
                h.remove()
            for owner, fname, f in reversed(patched):
                setattr(owner, fname, f)

    def wrapped(self, stage, f):
        def run(*args, **kwargs):
            self.enter(stage, run)
            try:
                return f(*args, **kwargs)
            finally:
                self.leave(run)
        return run

    def hook_backward(self, loss):
        """Clock hooks on every node of loss's graph made inside a stage. The parameters' AccumulateGrad nodes
        carry no creation number (the maximum): they, and the engine's summing of gradients, are "other"."""
        starts, seen, todo = [s for s, _, _ in self.spans], set(), [loss.grad_fn]

        def pre(grad_outputs):
            self.t_node = self.clock()

        def post(r):
            def hook(grad_inputs, grad_outputs):
                r["bwd"] += self.clock() - self.t_node
            return hook
        while todo:
            node = todo.pop()
            if node is None or node in seen:
                continue
            seen.add(node)
            todo += [n for n, _ in node.next_functions]
            nr = node._sequence_nr()
            i = bisect.bisect_right(starts, nr) - 1
            if i >= 0 and nr < self.spans[i][1]:
                node.register_prehook(pre)
                node.register_hook(post(self.row(self.spans[i][2])))


def profiled_step(case, clock, grad_clip=10.0):
    """training_step of a case, the batch made in the step (data), its stages measured by clock -> (loss,
    {row: {fwd, bwd, total, calls}}). Rows: data, the stages that ran, optimizer (clip + AdamW), other = the
    step (data + forward + backward + optimizer) minus the rest, so they sum to "step". The graph walk that
    hooks the backward runs between forward and backward, outside the step."""
    sc = StageClock(clock)
    t0 = clock()
    batch = case.make_batch()
    t1 = clock()
    with sc.hooked(case.model, case.stages):
        loss = case.forward(batch)["loss"]
    t2 = clock()
    sc.hook_backward(loss)
    t3 = clock()
    loss.backward()
    t4 = clock()
    torch.nn.utils.clip_grad_norm_(case.model.parameters(), grad_clip)
    case.opt.step()
    case.opt.zero_grad(set_to_none=True)
    t5 = clock()
    rows = {"data": {"total": t1 - t0}}
    for stage, _ in case.stages:                                        # in the order of the stage list
        if stage in sc.rows:
            r = rows[stage] = sc.rows[stage]
            r["total"] = r["fwd"] + r["bwd"]
    fwd, bwd = sum(r.get("fwd", 0) for r in rows.values()), sum(r.get("bwd", 0) for r in rows.values())
    rows["optimizer (clip + AdamW)"] = {"total": t5 - t4}
    step = (t2 - t0) + (t5 - t3)
    rows["other"] = {"fwd": t2 - t1 - fwd, "bwd": t4 - t3 - bwd,
                     "total": step - sum(r["total"] for r in rows.values())}
    rows["step"] = {"fwd": t2 - t1, "bwd": t4 - t3, "total": step}
    return loss.detach(), rows


class Case:
    """A model in train mode, its AdamW, how its batch is made, its loss terms forward(batch), its stages."""

    def __init__(self, model, make_batch, forward, stages):
        self.model, self.make_batch, self.forward, self.stages = model.train(), make_batch, forward, stages
        self.opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)

    def step(self):
        """An unprofiled step."""
        return training_step(self.model, self.opt, self.make_batch(), forward=self.forward)["loss"].detach()


def pretrain_case(cfg, batch_size, device="cpu"):
    """crisp.CRISP (fast path) on make_pool's samples as bench_train, the targets built in the step."""
    pool = make_pool(cfg, 0, batch_size, log=lambda *_: None)
    torch.manual_seed(0)
    model = CRISP(cfg).to(device)
    return Case(model, lambda: to_device(collate(pool), device), model, PRETRAIN_STAGES)


def downstream_case(cfg, dc, batch_size, device="cpu"):
    """e2e.CRISPStack's joint step (downstream.finetune_stack) on SyntheticScenes samples with their maps."""
    ds = SyntheticScenes(scene_config(cfg, dc.map_hw), seed=0, n_scenes=batch_size)
    samples = [ds[i] for i in range(batch_size)]
    torch.manual_seed(0)
    model = CRISPStack(cfg, CLASSES, dc).to(device)
    return Case(model, lambda: to_device(detector_collate(samples), device), model.loss, DOWNSTREAM_STAGES)


def stage_profile(device, case, steps, rate):
    """A FLOP-counting profiled step (also the warm-up), an unprofiled step, then `steps` timed profiled steps,
    the fastest of which is reported: per row ms (forward / backward), FLOPs, fraction of the matmul rate."""
    with FlopCounterMode(display=False) as fc:
        _, flops = profiled_step(case, lambda: fc.get_total_flops())
    plain = device.timed(case.step)[1]
    timed = min((profiled_step(case, device.clock)[1] for _ in range(steps)), key=lambda r: r["step"]["total"])
    rows = {}
    for name, t in timed.items():
        f = flops[name]
        rows[name] = {"ms": 1e3 * t["total"], **{f"{k}_ms": 1e3 * t[k] if k in t else None for k in ("fwd", "bwd")},
                      "flops": int(f["total"]), **{f"{k}_flops": int(f[k]) if k in f else None for k in ("fwd", "bwd")},
                      "calls": t.get("calls"),
                      "fraction_of_matmul": f["total"] / t["total"] / rate if t["total"] > 0 else None}
    return {"step_ms": rows["step"]["ms"], "unprofiled_step_ms": 1e3 * plain, "flops": rows["step"]["flops"],
            "profiled_steps": steps, "rows": rows}


def print_profile(title, res):
    print(f"\n{title}: {res['step_ms']:.1f} ms profiled (fastest of {res['profiled_steps']}), "
          f"{res['unprofiled_step_ms']:.1f} ms unprofiled, {res['flops'] / 1e9:.2f} GFLOP\n"
          f"  {'stage':<30s}{'calls':>6s}{'fwd ms':>9s}{'bwd ms':>9s}{'ms':>9s}{'share':>7s}{'GFLOP':>8s}{'% mm':>7s}")
    for name, r in res["rows"].items():
        cols = [f"{r['calls']:6d}" if r["calls"] else f"{'':6s}"]
        cols += [f"{r[k]:9.1f}" if r[k] is not None else f"{'-':>9s}" for k in ("fwd_ms", "bwd_ms", "ms")]
        frac = r["fraction_of_matmul"]
        print(f"  {name:<30s}{''.join(cols)}{100 * r['ms'] / res['step_ms']:6.1f}%{r['flops'] / 1e9:8.2f}"
              f"{100 * frac if frac is not None else float('nan'):6.1f}%")


def bench_stages(device, P, gen):
    """Stage profiles (see stage_profile) of one `tiny` step at batch 4: pretraining and the joint downstream step."""
    rate, cfg, dc = device.matmul_rate(), CRISPConfig.preset("tiny"), DownstreamConfig()
    res = {"matmul_flops_per_s": rate, "batch_size": 4, "preset": "tiny"}
    for name, what, make in (("pretrain", "pretraining", lambda: pretrain_case(cfg, 4, device.dev)),
                             ("downstream", "joint downstream", lambda: downstream_case(cfg, dc, 4, device.dev))):
        res[name] = stage_profile(device, make(), P["stage_steps"], rate)
        print_profile(f"stage profile, one tiny {what} step at batch 4 (float32 matmul {rate / 1e9:.1f} GFLOP/s)",
                      res[name])
    return res


# --------------------------------------------------------------------------- paper

def nuscenes_like_batch(cfg, gen, n_lidar=34000, n_radar=600):
    """Batch 1 with nuScenes' tensors at cfg's shapes and random contents (time and memory follow the shapes,
    not the scene): the rig above, ~34k LiDAR points per frame (one sweep) on rays from the sensor, n_radar
    points per radar sweep (x, y, z, rcs, vx, vy, dt), the ego moving 1 m per frame."""
    T, n_fut, g, m = cfg.history + 1, max(cfg.n_future, cfg.n_future_eval), dict(generator=gen), n_radar * cfg.n_sweeps
    lo, hi = torch.tensor([*cfg.pc_range[:2], 0.0]), torch.tensor([*cfg.pc_range[3:5], 2.0])
    lidar = [F.normalize(torch.randn(n_lidar, 3, **g) * torch.tensor([1, 1, 0.1]), dim=-1)
             * (2 + 60 * torch.rand(n_lidar, 1, **g)) + torch.tensor([0, 0, 1.8]) for _ in range(n_fut + 1)]
    radar = [torch.cat([lo + (hi - lo) * torch.rand(m, 3, **g), torch.randn(m, 3, **g),
                        0.05 * torch.randint(cfg.n_sweeps, (m, 1), **g)], 1) for _ in range(T)]
    step = torch.eye(4)
    step[0, 3] = 1.0

    def rep(t, n):                                       # (1, n, *t.shape)
        return t.expand(1, n, *t.shape).contiguous()
    return {"images": torch.randn(1, T, cfg.n_cam, 3, cfg.img_h, cfg.img_w, **g), "img_shape": (cfg.img_h, cfg.img_w),
            "lidar2img": rep(nuscenes_lidar2img((cfg.img_h, cfg.img_w))[:cfg.n_cam], T), "radar": [radar],
            "ego_state": rep(torch.tensor([2.0, 0, 0, 0, 0]), T), "hist_cur_to_prev": rep(step, T),
            "fut_cur_to_prev": rep(step, n_fut), "lidar_points": [lidar],
            "lidar_origin": rep(torch.tensor([0, 0, 1.8]), n_fut + 1)}


def paper_model(device, gen, overrides, train):
    cfg = CRISPConfig.preset("paper", **overrides)
    torch.manual_seed(0)
    return cfg, CRISP(cfg).to(device.dev).train(train), to_device(nuscenes_like_batch(cfg, gen), device.dev)


def bench_paper(device, P, gen):
    cfg = CRISPConfig.preset("paper")
    with torch.device("meta"):                                            # counting needs no memory
        model = CRISP(cfg)
        images = torch.empty((cfg.history + 1) * cfg.n_cam, 3, cfg.img_h, cfg.img_w)
        enc_flops = count_flops(lambda: model.img_encoder(images))[1]
    params = {k: param_count(getattr(model, k)) for k in ("img_encoder", "radar_encoder", "encoder", "decoder")}
    params["total"] = param_count(model)
    _, model, batch = paper_model(device, gen, P["paper"], train=False)
    with torch.no_grad():
        _, flops, per_module = count_flops(lambda: model(batch))
    print("\npaper preset\n  parameters: " + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in params.items()))
    print(f"  image encoder forward, {len(images)} images at {cfg.img_h} x {cfg.img_w}: {enc_flops / 1e12:.2f} TFLOP")
    print(f"  forward at batch 1{' (reduced: ' + json.dumps(P['paper']) + ')' if P['paper'] else ''}: "
          f"{flops / 1e12:.3f} TFLOP (" + ", ".join(f"{k} {v / 1e9:.1f} G" for k, v in per_module.items()) + ")")
    return {"params": params, "image_encoder_forward_flops": enc_flops,
            "forward_batch1": {"flops": flops, "flops_by_module": per_module, "overrides": P["paper"]}}


def bench_paper_step(device, P, gen):
    """One paper training step at batch 1 (full shapes unless --quick). Run it alone: on a CPU the peak
    (VmHWM) is then the process's, model and AdamW state included."""
    cfg, model, batch = paper_model(device, gen, dict(P["paper_step"], grad_checkpoint=P["grad_checkpoint"]), True)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    _, s, extra, total = device.measured(lambda: training_step(model, opt, batch, grad_clip=35.0))
    print(f"\npaper training step, batch 1, grad_checkpoint={cfg.grad_checkpoint}"
          f"{' (reduced: ' + json.dumps(P['paper_step']) + ')' if P['paper_step'] else ''}: {s:.1f} s, "
          f"peak {total or 0:.0f} MiB")
    return {"grad_checkpoint": cfg.grad_checkpoint, "step_s": s, "peak_mb": extra, "peak_total_mb": total,
            "overrides": P["paper_step"]}


# --------------------------------------------------------------------------- main

SECTIONS = {"msda": bench_msda, "sca": bench_sca, "train": bench_train, "stages": bench_stages,
            "paper": bench_paper, "paper_step": bench_paper_step}


def git(*args):                                          # None outside a git checkout
    return subprocess.run(["git", *args], cwd=os.path.dirname(os.path.abspath(__file__)), capture_output=True,
                          text=True).stdout.strip() or None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="reduced shapes (< 2 min on 2 CPU cores)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    ap.add_argument("--only", default="msda,sca,train,stages,paper", help="comma-separated: " + ", ".join(SECTIONS))
    ap.add_argument("--out", default="bench.json")
    ap.add_argument("--threads", type=int, help="torch CPU threads (default torch's; --quick on a busy CPU: 1)")
    ap.add_argument("--grad_checkpoint", action="store_true", help="paper_step with activation checkpointing")
    args = ap.parse_args(argv)
    only = args.only.split(",")
    if set(only) - set(SECTIONS):
        raise SystemExit(f"--only: unknown sections {sorted(set(only) - set(SECTIONS))}")
    device = Device(args.device)
    # with other processes on every core, OpenMP barriers wait on descheduled threads at every small op
    # (a tiny step ran 20x slower); one thread does not
    if args.threads or (args.quick and not device.cuda and os.getloadavg()[0] >= os.cpu_count()):
        torch.set_num_threads(args.threads or 1)
    P = dict(QUICK if args.quick else FULL if device.cuda else FULL_CPU, grad_checkpoint=args.grad_checkpoint)
    env = {"torch": torch.__version__, "device": torch.cuda.get_device_name(device.dev) if device.cuda else "cpu",
           "commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain")),
           "threads": torch.get_num_threads(), "cpus": os.cpu_count(), "quick": args.quick,
           "loadavg_start": os.getloadavg(), "shapes": {k: v for k, v in P.items() if k in FULL}}
    print(f"CRISP bench: {env['device']}, torch {env['torch']}, threads {env['threads']}, "
          f"{'quick' if args.quick else 'full'}, commit {env['commit']}{' (dirty)' if env['dirty'] else ''}")
    t0, gen, r = time.perf_counter(), torch.Generator().manual_seed(0), {"env": env}
    for name in (n for n in SECTIONS if n in only):
        r[name] = SECTIONS[name](device, P, gen)
    env.update(loadavg_end=os.getloadavg(), total_s=time.perf_counter() - t0)
    atomic_write_json(r, args.out)                      # strict JSON: an undefined number is null
    print(f"\n{env['total_s']:.0f} s -> {args.out}")
    return r


if __name__ == "__main__":
    main()
