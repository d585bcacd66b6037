"""Pretrain CRISP by forecasting future LiDAR, and evaluate the forecasts against the static world.

    python train.py --tiny                          # CPU quick start: CRISP + camera-only + static, ~2 min
    python train.py --tiny --seed 10 --seeds 3 --out_dir out/tiny_seeds   # retrained at 3 fresh training seeds
    python train.py --eval_only --init out/tiny/ckpt.pt --val_seed 7
    python train.py --tiny --bev_h 40 --bev_w 40 --temporal_gate false   # any config field is a flag
    torchrun --nproc_per_node=8 train.py --paper --data nuscenes --dataroot /data/nuscenes

Finetuning is finetune.py, the ablation tables ablate.py; both use this file's CLI, data pools and
training loop (`fit`). Every field of CRISPConfig (crisp.py) and TrainConfig (below) is a flag;
unknown flags are an error. The resolved config is logged once and stored in every checkpoint.
"""
import argparse
import contextlib
import glob
import json
import math
import os
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F

from backbone import load_image_backbone
from checkpoint import (CheckpointError, Interrupted, _os_reason, check_step_finite, git_commit, load_checkpoint,
                        lock_run_dir, restore_rng, run_main, save_checkpoint, write_json)
from crisp import CRISP, CRISPConfig, image_encoder, param_count
from data import SceneConfig, SyntheticScenes, collate
from losses import chamfer_distance, crop_to_range, in_range, occupancy_to_points, points_to_occupancy, ray_aee
from parallel import StopSignals, cpu_procs, dist_info, fork_list_map, fork_map, sync_batchnorm
from stats import holm, mean_std, paired_summary


@dataclass
class TrainConfig:
    steps: int = 200
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 20
    grad_clip: float = 10.0
    grad_accum: int = 1
    seed: int = 0
    device: str = "cpu"
    out_dir: str = "out/tiny"
    log_every: int = 25
    train_scenes: int = 240          # synthetic: size of the training pool (seed = --seed)
    val_scenes: int = 24             # held-out scenes (seed = --val_seed, disjoint from training)
    val_seed: int = 1000
    camera_baseline: bool = True     # also train the camera-only (ViDAR) model with the same budget
    eval_only: bool = False
    init: str = ""
    epochs: float = 0.0              # > 0: steps = ceil(epochs * training samples / batch_size)
    ckpt_every: int = 0              # 0 = only at the end
    img_ckpt: str = ""               # torchvision / FCOS3D-style ResNet checkpoint for the image encoder
    img_ckpt_style: str = ""         # its style, stated (the weights cannot tell): "pytorch" | "caffe" (FCOS3D)
    workers: int = 0                 # DataLoader worker processes that prefetch batches (nuScenes: 4+)
    resume: bool = False             # continue from the checkpoint in out_dir
    stop_at: int = 0                 # stop after this many steps, as if interrupted (0 = run to the end)
    bf16: bool = True                # bf16 autocast (CUDA only)
    evaluate: bool = True            # evaluate on the held-out scenes after training
    data: str = "synthetic"          # "synthetic" | "nuscenes"
    dataroot: str = ""               # nuScenes: the folder holding <version>/, samples/, sweeps/
    version: str = "v1.0-trainval"   # nuScenes: v1.0-trainval | v1.0-mini (official splits) | other + val_scene_list
    val_scene_list: str = ""         # nuScenes: file of val scene names ("" = the official split, nuscenes_splits.json)
    pretrain_interval: int = 1       # nuScenes pretraining: every k-th train sample (ViDAR's load_frame_interval)
    detect_interval: int = 1         # nuScenes detection finetuning: every k-th train sample
    lidar_sweeps: int = 2            # nuScenes training targets: keyframe + k previous LiDAR sweeps (ViDAR: 2)
    procs: int = 0                   # models trained at once in forked processes, threads split among them
                                     # (0 = auto: 2 on a CPU with >= 2 threads, one process, >= 2 models)
    seeds: int = 1                   # training seeds --seed, --seed + 1, ...: train.py retrains the quick start
                                     # at each (run_seeds); ablate.py trains every row at each (its default 3)
    # finetune.py
    label_fraction: float = 1.0      # only the first round(f * train_scenes) scenes carry labels
    label_efficiency: bool = False   # scratch vs --init at 1/4, 1/2 and all labels, --steps steps each
    backbone_lr_mult: float = 1.0    # lr multiplier of a pretrained backbone (the new head gets 1)
    # ablate.py
    table: str = ""                  # a table of ablate.TABLES: component, radar_encoder, tsa, rendering, history
    det_steps: int = 0               # detection finetuning steps per row (0 = as many as pretraining)
    det_boot: int = 2000             # bootstrap resamples of the detection differences (mAP recomputed on each)
    # downstream.py
    plan_metric: str = "uniad"       # planning L2 / collision: "uniad" (value at t) | "stp3" (mean up to t)


# The paper's recipe (Sec. 4.1.2): AdamW, lr 2e-4, 24 epochs, 8 GPUs x 1 sample; the ablation setting adds the
# paper's data subsets: pretraining on every 8th train sample (ViDAR's 1/8 configs), finetuning on every 4th.
PAPER_RECIPE = dict(lr=2e-4, epochs=24.0, batch_size=8, warmup=500, log_every=50, ckpt_every=1000, grad_clip=35.0,
                    data="nuscenes", out_dir="out/paper", val_scenes=6019, workers=4)
ABLATION_RECIPE = dict(PAPER_RECIPE, out_dir="out/ablation_preset", pretrain_interval=8, detect_interval=4)
# Budget per preset of `python train.py` (flags override). tiny: 120 steps x batch 2 at lr 6e-3, about 2 minutes
# on 2 CPU cores; the lr was picked from 1e-3 ... 1e-2 on validation seed 555, the tuning seed, which no
# reported number uses (docs/results.md).
# finetune.py and ablate.py define theirs (FINETUNE_BUDGET, TABLE_BUDGET).
PRETRAIN_BUDGET = {"tiny": dict(batch_size=2, steps=120, lr=6e-3), "paper": PAPER_RECIPE, "ablation": ABLATION_RECIPE}
# the flags only one script reads: another script refuses them, naming the one that reads them
# the camera-only baseline (ViDAR), row 1 of the component ablation: no radar, BEVFormer's standard TSA,
# ViDAR's latent rendering
CAMERA_ONLY = dict(modality="camera", rendering="latent", radar_prime=False, temporal_gate=False)
SCRIPT_FLAGS = {"train.py": ("stop_at", "seeds"),
                "finetune.py": ("label_fraction", "label_efficiency", "backbone_lr_mult"),
                "ablate.py": ("table", "seeds", "det_steps", "det_boot"),
                "downstream.py": ("table", "seeds", "det_boot", "plan_metric")}


# --------------------------------------------------------------------------- command line

def _parse_value(kind, text):
    if kind is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")
    if kind is list:
        return [float(v) for v in text.split(",")]
    return kind(text)


def parse_args(argv=None, budget=None, script="train.py", doc=__doc__):
    """Presets first, then every CRISPConfig / TrainConfig field as `--name value`. budget: {preset: TrainConfig
    overrides} of the calling script (default PRETRAIN_BUDGET); explicit flags win. -> (preset, model flags, tc)."""
    ap = argparse.ArgumentParser(prog=script, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    for name in ("tiny", "ablation", "paper"):
        g.add_argument(f"--{name}", action="store_true", help=f"the '{name}' preset of crisp.py")
    for group, defaults in (("model", CRISPConfig()), ("train", TrainConfig())):
        for f in fields(defaults):
            default = getattr(defaults, f.name)
            kind = list if isinstance(default, list) else type(default)
            flag = dict(nargs="?", const=True) if kind is bool else {}        # `--resume` == `--resume true`
            ap.add_argument(f"--{f.name}", dest=f"{group}.{f.name}", default=None, metavar=kind.__name__.upper(),
                            type=lambda s, k=kind: _parse_value(k, s), help=f"(default {default})", **flag)
    args = ap.parse_args(argv)
    preset = "paper" if args.paper else "ablation" if args.ablation else "tiny"
    over = {k.split(".", 1)[1]: v for k, v in vars(args).items() if k.startswith("model.") and v is not None}
    if "n_future" in over and "w_tau" not in over:
        over["w_tau"] = [1.0] * (over["n_future"] + 1)
    tover = {k.split(".", 1)[1]: v for k, v in vars(args).items() if k.startswith("train.") and v is not None}
    for owner, names in SCRIPT_FLAGS.items():
        given = [f"--{k}" for k in names if k in tover and k not in SCRIPT_FLAGS.get(script, ())]
        if given and owner != script:
            raise SystemExit(f"{script}: {', '.join(given)} belong to {owner} (python {owner} --help)")
    budget = (PRETRAIN_BUDGET if budget is None else budget).get(preset, {})
    return preset, over, replace(TrainConfig(), **{**budget, **tover})


POSITIVE_TRAIN = ("steps", "batch_size", "train_scenes", "val_scenes", "log_every", "grad_accum", "seeds")
POSITIVE_MODEL = ("bev_h", "bev_w", "dim", "heads", "n_cam", "img_h", "img_w", "occ_bins", "n_future_eval")


def validate_args(tc, cfg, over=(), script="train.py"):
    """Refuse flags that cannot work, before anything is trained or written: SystemExit with a one-line
    message naming the flag and what was expected. `over`: the model flags given explicitly. Returns
    (cfg, notes): with --data nuscenes, n_cam is the rig's camera count (notes say so for the log)."""
    notes = []
    for k in POSITIVE_TRAIN:
        if getattr(tc, k) < 1 and not (k == "steps" and tc.epochs > 0):
            raise SystemExit(f"--{k}: expected a positive integer, got {getattr(tc, k)}")
    for k in POSITIVE_MODEL:
        if getattr(cfg, k) < 1:
            raise SystemExit(f"--{k}: expected a positive integer, got {getattr(cfg, k)}")
    if cfg.history < 0 or tc.epochs < 0:
        raise SystemExit(f"--history / --epochs: expected >= 0, got {cfg.history} / {tc.epochs}")
    if tc.data not in ("synthetic", "nuscenes"):
        raise SystemExit(f"--data: expected synthetic or nuscenes, got {tc.data!r}")
    if tc.data == "nuscenes":
        from nuscenes_data import CAMERAS
        if not tc.dataroot:
            raise SystemExit("--data nuscenes needs --dataroot DIR (the folder holding <version>/, samples/, sweeps/)")
        if "n_cam" in over and over["n_cam"] != len(CAMERAS):
            raise SystemExit(f"--n_cam {over['n_cam']}: --data nuscenes reads the {len(CAMERAS)} cameras of the "
                             f"nuScenes rig ({', '.join(CAMERAS)}); drop --n_cam")
        if not tc.eval_only:                             # --eval_only: the checkpoint's n_cam
            cfg = replace(cfg, n_cam=len(CAMERAS))
            notes.append(f"n_cam {len(CAMERAS)}: the cameras of the nuScenes rig ({', '.join(CAMERAS)})")
    if tc.img_ckpt and not tc.eval_only:                 # every --img_ckpt check, before any data is read
        try:
            encoder = image_encoder(cfg)
        except ValueError as e:                          # the config's own image-encoder settings
            raise SystemExit(f"--img_backbone {cfg.img_backbone}: {e}") from None
        try:
            load_image_backbone(encoder, tc.img_ckpt, tc.img_ckpt_style)
        except (ValueError, OSError) as e:
            raise SystemExit(str(e) if str(e).startswith("--img_ckpt") else f"--img_ckpt {tc.img_ckpt}: {e}") from None
    if script == "train.py" and tc.seeds > 1 and (tc.eval_only or tc.resume or tc.stop_at or not tc.evaluate
                                                  or dist_info()[1] > 1):
        raise SystemExit(f"--seeds {tc.seeds}: retrains and scores the quick start at {tc.seeds} training seeds, in "
                         f"one process; it takes no --eval_only, --resume, --stop_at, --evaluate false or torchrun "
                         f"(run one seed for those)")
    if tc.init and not os.path.isfile(tc.init):
        raise SystemExit(f"--init {tc.init}: no such file (expected a checkpoint written by train.py)")
    if tc.init and script not in ("finetune.py", "downstream.py") and not tc.eval_only:
        raise SystemExit("--init: pretraining starts from scratch and does not read --init (it is for --eval_only "
                         "and finetune.py); --resume continues a run from --out_dir, --img_ckpt initialises "
                         "the image encoder")
    if tc.init and script in ("finetune.py", "downstream.py") and not tc.eval_only:
        load_checkpoint(tc.init, flag="--init")          # a pretraining checkpoint, else a one-line error
    if script == "finetune.py" and tc.eval_only and not tc.init:
        raise SystemExit("finetune.py --eval_only needs --init CKPT (a ckpt_detect.pt written by finetune.py)")
    if tc.resume and script == "finetune.py":
        raise SystemExit("--resume continues a pretraining run; finetune.py always trains from its start")
    if tc.resume and not tc.eval_only and script == "train.py":
        found = [f for f in glob.glob(os.path.join(tc.out_dir, "ckpt*.pt")) if not f.endswith("ckpt_detect.pt")]
        if not found:
            raise SystemExit(f"--resume: no checkpoint (ckpt*.pt) in {tc.out_dir} to resume from; drop --resume "
                             f"to start a new run, or pass the --out_dir of the interrupted run")
    if tc.plan_metric not in ("uniad", "stp3"):
        raise SystemExit(f"--plan_metric: expected uniad (value at t) or stp3 (mean up to t), got {tc.plan_metric!r}")
    return cfg, notes


def setup_run(argv, budget, script, doc):
    """The start every script shares: parse and check the flags, join torchrun's process group, open
    out_dir/log.txt and log the resolved config once. -> (cfg, tc, over, preset, log)."""
    preset, over, tc = parse_args(argv, budget, script, doc)
    try:
        cfg = CRISPConfig.preset(preset, **over)
    except ValueError as e:                              # CRISPConfig's own checks (w_tau, modality, ...)
        raise SystemExit(str(e)) from None
    cfg, notes = validate_args(tc, cfg, over, script)
    rank, world, local_rank = dist_info()
    if world > 1 and script != "train.py":
        raise SystemExit(f"{script} runs in one process (no torchrun)")
    if world > 1:
        dist.init_process_group("nccl" if tc.device == "cuda" else "gloo")
        if tc.device == "cuda":
            torch.cuda.set_device(local_rank)
    os.makedirs(tc.out_dir, exist_ok=True)
    if rank == 0:
        lock_run_dir(tc.out_dir)                         # one run per folder: they would share ckpt.pt.tmp
    log_file = open(os.path.join(tc.out_dir, "log.txt"), "a") if rank == 0 else None

    def log(msg):                                       # rank 0 logs, line by line (a killed run keeps its log)
        if rank == 0:
            print(msg, flush=True)
            log_file.write(msg + "\n")
            log_file.flush()
    git_commit()                                         # the code this run started with
    if not tc.eval_only:                                 # --eval_only logs the checkpoint's config instead
        log_config(preset, cfg, tc, log)
    for note in notes:
        log(note)
    return cfg, tc, over, preset, log


def log_config(preset, cfg, tc, log):
    log(f"config ({preset}): {json.dumps({'model': cfg.to_dict(), 'train': asdict(tc)})}")


# --------------------------------------------------------------------------- data

# the CRISPConfig fields that shape the data (scene_config, the nuScenes reader), not only the model
DATA_FIELDS = ("pc_range", "history", "n_future", "n_future_eval", "n_cam", "img_h", "img_w", "n_sweeps",
               "radar_doppler")


def scene_config(cfg: CRISPConfig):
    """The synthetic world of a model config; its map targets on the model's BEV grid."""
    return SceneConfig(pc_range=tuple(cfg.pc_range), history=cfg.history,
                       n_future=max(cfg.n_future, cfg.n_future_eval), n_cam=cfg.n_cam,
                       img_hw=(cfg.img_h, cfg.img_w), n_sweeps=cfg.n_sweeps, radar_doppler=cfg.radar_doppler,
                       map_hw=(cfg.bev_h, cfg.bev_w))


def to_device(batch, device):
    def move(x):
        if torch.is_tensor(x):
            return x.to(device, non_blocking=True)
        if isinstance(x, list):
            return [move(v) for v in x]
        return x
    return {k: move(v) for k, v in batch.items()}


class TrainCollate:
    """collate + the model's sample-only training targets (thinned LiDAR, occupancy targets of Eq. (18)),
    built the first time a sample is drawn and kept in the sample (a pool of dicts keeps them for the
    run; worker processes and lazily read datasets rebuild them): ray traversal once per sample, not
    every step. Same values as building them in the step."""

    def __init__(self, model):
        self.model = model

    def __call__(self, samples):
        key = self.model.target_key()
        for s in samples:
            if s.get("_target_key") != key:
                s["_targets"], s["_target_key"] = self.model.sample_targets(s), key
        batch = collate(samples)
        batch["target_key"] = key
        batch["target_lidar"] = [s["_targets"][0] for s in samples]
        batch["target_occ"] = [s["_targets"][1] for s in samples]
        return batch


def make_pool(cfg, seed, n, log=print, tc=None, split="train", interval=None, maps=False):
    """Render `n` synthetic samples once (shared by every model trained in this run): one keyframe window
    from each of n independent scenes (SyntheticScenes stride 0: scene i at its (i mod 13)-th sample keyframe
    with the tiny config, so the pool cycles through the scenes' phases and stays as diverse as n worlds);
    with --data nuscenes the keyframes of the split instead, read lazily (val: at most n, evenly spaced;
    train: every `interval`-th, default --pretrain_interval). maps=True: the samples carry map_masks on the
    model's BEV grid (pretraining and detection need none)."""
    if tc is not None and tc.data == "nuscenes":
        from nuscenes_splits import nuscenes_pool
        return nuscenes_pool(cfg, tc, split, n, log, interval, maps=maps)
    if tc is not None and tc.data != "synthetic":
        raise ValueError(f"data: expected 'synthetic' or 'nuscenes', got {tc.data!r}")
    t0 = time.time()
    sc = scene_config(cfg)
    ds = SyntheticScenes(sc if maps else replace(sc, map_hw=None), seed=seed, n_scenes=n)
    # numpy rendering is single-threaded: share the scenes out to forked processes on a CPU
    pool = fork_list_map(ds.__getitem__, list(range(n)), cpu_procs(tc, n // 8) if tc is not None else 1, "render")
    log(f"rendered {n} synthetic samples (one keyframe of each of {n} scenes, seed {seed}) in {time.time() - t0:.1f} s")
    return pool


def batch_indices(n_pool, batch_size, seed, step):
    """The global batch of a step is a pure function of (seed, step): runs resume exactly."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.randint(n_pool, (batch_size,), generator=g).tolist()


# --------------------------------------------------------------------------- training

def lr_at(step, tc):
    """Linear warm-up, then cosine decay to 10% of the peak."""
    if step < tc.warmup:
        return tc.lr * (step + 1) / tc.warmup
    p = (step - tc.warmup) / max(1, tc.steps - tc.warmup)
    return tc.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))


def load_model(path, device="cpu"):
    ckpt = load_checkpoint(path, device)
    try:
        model = CRISP(CRISPConfig.from_dict(ckpt["config"])).to(device)
        model.load_state_dict(ckpt["model"])
    except (ValueError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path}: its weights do not fit its config ({_os_reason(e)})") from None
    return model, ckpt


def train(cfg, tc, pool, name, out_path, log=print):
    """Pretrain one CRISP model on `pool` (anything indexable that yields samples) for tc.steps steps,
    checkpointing to `out_path`. With tc.resume the run continues from `out_path` (model, optimizer,
    step, history, RNG states; the data position is the step). Returns (model, train_seconds, history)."""
    rank, world, local_rank = dist_info()
    device = torch.device(f"cuda:{local_rank}" if tc.device == "cuda" and world > 1 else tc.device)
    torch.manual_seed(tc.seed)
    model = CRISP(cfg).to(device)
    if tc.img_ckpt and not tc.resume:
        report = load_image_backbone(model.img_encoder, tc.img_ckpt, tc.img_ckpt_style)
        log(f"[{name}] --img_ckpt {tc.img_ckpt} ({report['style']} style): {report['loaded']} tensors loaded, "
            f"{len(report['missing'])} missing (e.g. {report['missing'][:3]}), {len(report['unexpected'])} unused")
    if tc.epochs > 0:
        tc = replace(tc, steps=math.ceil(tc.epochs * len(pool) / tc.batch_size))
        log(f"[{name}] {tc.epochs} epochs of {len(pool)} samples = {tc.steps} steps")
    if world > 1:
        model = sync_batchnorm(model, device)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    start, history = 0, []
    if tc.resume and not os.path.exists(out_path):    # validate_args: some checkpoint of the run exists
        log(f"[{name}] --resume: no checkpoint {out_path} yet (the run stopped before this model); from step 0")
    if tc.resume and os.path.exists(out_path):
        ckpt = load_checkpoint(out_path, device, flag="--resume")
        saved = ckpt["config"]
        # a field the checkpoint lacks (saved before it existed) counts as different: its default may not be
        # what the run was trained with
        diff = {k: (saved.get(k, "<absent>"), v) for k, v in cfg.to_dict().items() if saved.get(k, "<absent>") != v}
        if diff:
            raise CheckpointError(f"--resume {out_path}: saved with another config (checkpoint vs now: {diff}); "
                                  f"use the run's flags or another --out_dir")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start, history = ckpt["step"], list(ckpt["history"])
        restore_rng(ckpt["rng"])
        log(f"[{name}] resumed from {out_path} at step {start}")
    if start == 0:
        log(f"[{name}] {param_count(model) / 1e6:.2f} M parameters, {tc.steps} steps x batch {tc.batch_size}"
            f"{f' on {world} ranks' if world > 1 else ''}")
    save = lambda step: save_checkpoint(out_path, model, opt, step, cfg, tc, history)   # noqa: E731
    train_s = fit(model, opt, pool, tc, name, TrainCollate(model), start=start, history=history,
                  save=save, saved=(out_path, start) if start else None, log=log)
    return model, train_s, history


def fit(model, opt, pool, tc, name, collate_fn, loss_fn=None, n_pool=None, start=0, history=None, save=None,
        saved=None, log=print):
    """The training loop of pretraining and finetuning: steps start .. tc.steps (or tc.stop_at) of AdamW `opt`
    with lr_at's schedule (a param group's "lr_mult" scales it), grad_accum micro-batches, grad clipping,
    the NaN guard before every optimizer step, and save(step) -> path every tc.ckpt_every steps and at the end.
    SIGTERM / SIGINT end the run after the current step: save(step), then Interrupted (resume with --resume).

    The global batch of step s is batch_indices(n_pool, batch_size, seed, s) (n_pool: default len(pool);
    smaller = only the first n_pool samples). Under torchrun each rank takes every world_size-th sample of it
    and DDP averages the gradients, so N ranks compute what one process computes. loss_fn(batch) -> dict of
    loss terms with "loss" the total (default: the model's forward). `saved`: (path, step) of the last good
    checkpoint, for the guard's message. Appends each step's terms to `history`; returns train seconds."""
    rank, world, local_rank = dist_info()
    device = next(model.parameters()).device
    if tc.batch_size % (world * tc.grad_accum):
        raise ValueError(f"batch_size {tc.batch_size} must be divisible by world_size * grad_accum = "
                         f"{world} * {tc.grad_accum}")
    if tc.warmup > tc.steps:                             # else the lr would never reach tc.lr
        log(f"[{name}] --warmup {tc.warmup} > --steps {tc.steps}: warm-up shortened to {tc.steps} steps")
        tc = replace(tc, warmup=tc.steps)
    ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None) \
        if world > 1 else model
    loss_fn = loss_fn or ddp
    history = [] if history is None else history
    model.train()
    amp = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda" and tc.bf16)
    t0 = time.time()
    stop = min(tc.steps, tc.stop_at) if tc.stop_at else tc.steps
    # micro-batches in step order; workers only prefetch them, so the order stays a function of the step
    micro_batches = [idx[m::tc.grad_accum] for step in range(start, stop)
                     for idx in [batch_indices(n_pool or len(pool), tc.batch_size, tc.seed, step)[rank::world]]
                     for m in range(tc.grad_accum)]
    # its own generator: creating the iterator must not advance the global RNG (exact resume)
    loader = iter(torch.utils.data.DataLoader(pool, batch_sampler=micro_batches, collate_fn=collate_fn,
                                              num_workers=tc.workers, generator=torch.Generator()))
    with StopSignals() as signals:
        for step in range(start, stop):
            lr = lr_at(step, tc)
            for group in opt.param_groups:
                group["lr"] = lr * group.get("lr_mult", 1.0)
            terms = {}
            for micro in range(tc.grad_accum):
                batch = to_device(next(loader), device)
                sync = micro == tc.grad_accum - 1 or world == 1
                with amp, (ddp.no_sync() if not sync else contextlib.nullcontext()):
                    out = loss_fn(batch)
                    (out["loss"] / tc.grad_accum).backward()
                for k, v in out.items():
                    terms[k] = terms.get(k, 0.0) + v.detach() / tc.grad_accum
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            check_step_finite(terms["loss"], grad_norm, step, name, saved, log)     # the NaN guard
            opt.step()
            opt.zero_grad(set_to_none=True)
            history.append(step_terms(terms, world))
            if step % tc.log_every == 0 or step == tc.steps - 1:
                log_step(name, step, start, tc.steps, history[-1], lr, t0, log)
            if save and tc.ckpt_every and (step + 1) % tc.ckpt_every == 0 and rank == 0:
                saved = (save(step + 1), step + 1)
            if stop_requested(signals, world):
                interrupt(signals, name, step + 1, save if rank == 0 else None, log)
    train_s = time.time() - t0
    if save and rank == 0 and stop > start:
        path = save(stop)
        log(f"[{name}] trained {stop - start} steps in {train_s:.1f} s -> {path}")
    return train_s


def step_terms(terms, world):
    """A step's loss terms as floats; under torchrun the global-batch mean."""
    if world > 1:
        vals = torch.stack(list(terms.values()))
        dist.all_reduce(vals)
        terms = dict(zip(terms, (vals / world).unbind()))
    return {k: float(v) for k, v in terms.items()}


def log_step(name, step, start, steps, terms, lr, t0, log):
    ms = 1000 * (time.time() - t0) / (step - start + 1)
    named = " ".join(f"{k} {v:.3f}" for k, v in terms.items() if k != "loss")
    log(f"[{name}] step {step:4d} | loss {terms['loss']:.4f} | {named} | lr {lr:.2e} | "
        f"{ms:.0f} ms/step | eta {ms * (steps - step - 1) / 1000:.0f} s")


def stop_requested(signals, world):
    """A signal arrived at this process (or, under torchrun, at any rank: all ranks stop at the same step)."""
    if world == 1:
        return signals.signum is not None
    flag = torch.tensor([float(signals.signum or 0)])
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    signals.signum = signals.signum or (int(flag) or None)
    return signals.signum is not None


def interrupt(signals, name, step, save, log):
    """Save after the step that was running when the signal came, log why, and raise Interrupted."""
    kept = f"saved {save(step)} at step {step}; the same command with --resume continues exactly" if save else \
        "nothing saved (finetuning writes its checkpoint at the end)"
    msg = f"[{name}] {signals.name} received: stopped after step {step}; {kept}"
    log(msg)
    raise Interrupted(msg)


def train_models(cfg, tc, pool, jobs, log=print):
    """Train every (name, config overrides, checkpoint path) of `jobs` -> ({name: model}, total train s).

    On a CPU, models are trained tc.procs at a time in forked processes (fork_map): small ops scale badly
    over OpenMP threads, so two 1-thread trainings side by side beat two 2-thread trainings in turn on
    2 cores. Results come back through the checkpoints."""
    procs = cpu_procs(tc, len(jobs))
    if procs <= 1 or dist_info()[1] > 1 or tc.device != "cpu":
        models, total = {}, 0.0
        for name, row, path in jobs:
            models[name], s, _ = train(replace(cfg, **row), tc, pool, name, path, log)
            total += s
        return models, total

    def task(row, name, path):
        return lambda lg: train(replace(cfg, **row), tc, pool, name, path, lg)[1]
    secs = fork_map([(name, task(row, name, path)) for name, row, path in jobs], procs, log)
    models = {name: load_model(path, tc.device)[0] for name, _, path in jobs if os.path.exists(path)}
    return models, sum(secs.values())


# --------------------------------------------------------------------------- evaluation

def fut_to_cur(batch, tau):
    """(B, 4, 4): frame t+tau -> frame t, composing fut_cur_to_prev[0] @ ... @ fut_cur_to_prev[tau-1]."""
    T = torch.eye(4).expand(batch["fut_cur_to_prev"].shape[0], 4, 4)
    for k in range(tau):
        T = T @ batch["fut_cur_to_prev"][:, k]
    return T


def static_forecast(batch, n_future, cfg):
    """Static-world baseline: voxelise the current LiDAR into the model's occupancy grid, move it by
    the known future ego motion and render it along the same query rays with occupancy_to_points.
    A ray along which nothing is occupied (its largest logit is the free one) would land where the
    interpolated logit happens to peak, often far beyond anything; it gets instead the median depth of
    the frame's rays that hit (no ground truth used). The rule was chosen on the tuning seed 555, 24
    scenes, over keeping the peak and the farthest in-volume sample: CD at 1 s 1.529 vs 2.315 and 3.260."""
    occ_shape = (cfg.occ_bins, cfg.bev_h, cfg.bev_w)
    out = []
    for b, pts in enumerate(batch["lidar_points"]):
        per = []
        for tau in range(1, n_future + 1):
            cur_to_fut = torch.linalg.inv(fut_to_cur(batch, tau)[b])
            moved = pts[0] @ cur_to_fut[:3, :3].T + cur_to_fut[:3, 3]
            vol = points_to_occupancy(moved, cfg.pc_range, occ_shape)
            o, d = batch["lidar_origin"][b, tau], pts[tau] - batch["lidar_origin"][b, tau]
            points, depth, peak = occupancy_to_points(vol, o, d, cfg.pc_range, with_peak=True)
            hit = peak > 0
            if hit.any() and not hit.all():
                depth = torch.where(hit, depth, depth[hit].median())
                points = o + F.normalize(d.to(depth.dtype), dim=-1) * depth[:, None]
            per.append(points)
        out.append(per)
    return out


def score(forecasts, batch, pc_range):
    """Per-horizon CD (m^2) and AEE (m) of forecasts (list B of list T of (M, 3)), per sample."""
    n_future = len(forecasts[0])
    cd, aee = [[] for _ in range(n_future)], [[] for _ in range(n_future)]
    for b, per in enumerate(forecasts):
        for tau in range(1, n_future + 1):
            gt = batch["lidar_points"][b][tau]
            o = batch["lidar_origin"][b, tau]
            pred = per[tau - 1]
            # CD: both sets cropped to the range; AEE: the GT rays whose point lies inside it
            cd[tau - 1].append(float(chamfer_distance(crop_to_range(pred, pc_range), crop_to_range(gt, pc_range))))
            keep = in_range(gt, pc_range)
            aee[tau - 1].append(float(ray_aee(pred[keep], gt[keep], o)["aee"]))
    return cd, aee


@torch.no_grad()
def evaluate(models, val_pool, cfg, batch_size=4, log=print, procs=1):
    """CD / AEE per horizon for each named model plus the static baseline, on the held-out pool. With
    procs > 1 the batches are shared out to forked 1-thread processes (same numbers, in scene order)."""
    n_future = cfg.n_future_eval
    for m in models.values():
        m.eval()
    starts = list(range(0, len(val_pool), batch_size))
    per_batch = fork_list_map(lambda s: _evaluate_batch(models, val_pool, cfg, s, batch_size), starts, procs, "eval")
    example = per_batch[0][1]
    sums = {name: ([[] for _ in range(n_future)], [[] for _ in range(n_future)]) for name in [*models, "static"]}
    for batch_scores, _ in per_batch:
        for name, (cd, aee) in batch_scores.items():
            for tau in range(n_future):
                sums[name][0][tau] += cd[tau]
                sums[name][1][tau] += aee[tau]
    res = {name: {"cd": [float(np.mean(v)) for v in cd], "aee": [float(np.mean(v)) for v in aee],
                  "cd_per_scene": cd, "aee_per_scene": aee} for name, (cd, aee) in sums.items()}
    return res, example


def _evaluate_batch(models, val_pool, cfg, s, batch_size):
    """evaluate() on the batch starting at scene s: ({name: (cd, aee) per horizon and scene}, and for
    batch 0 the first scene's forecasts, for the figure; else {})."""
    n_future = cfg.n_future_eval
    batch = collate([val_pool[i] for i in range(s, min(s + batch_size, len(val_pool)))])
    runs = {name: m.forecast(to_device(batch, next(m.parameters()).device), n_future) for name, m in models.items()}
    runs["static"] = static_forecast(batch, n_future, cfg)
    scores, example = {}, {}
    for name, fc in runs.items():
        fc = [[p.cpu() for p in per] for per in fc]
        scores[name] = score(fc, batch, cfg.pc_range)
        if s == 0:
            example[name] = fc[0]
    if s == 0:
        example["ground truth"] = batch["lidar_points"][0][1:n_future + 1]
    return scores, example


def print_table(res, horizons, log=print, title=""):
    head = f"{'method':<30s}" + "".join(f"  CD@{h:.1f}s" for h in horizons) + "".join(f" AEE@{h:.1f}s" for h in horizons)
    log(title)
    log(head)
    log("-" * len(head))
    for name, r in res.items():
        log(f"{name:<30s}" + "".join(f"  {v:6.3f}" for v in r["cd"]) + "".join(f"  {v:7.3f}" for v in r["aee"]))


def save_figure(example, horizons, path, pc_range, log=print):
    """BEV scatter of ground truth and each method at three horizons, one held-out scene."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib not installed: skipped the figure (pip install matplotlib)")
        return
    names = list(example)
    names = ["ground truth"] + [n for n in names if n != "ground truth"]
    picks = [i for i in (1, 3, 5) if i < len(horizons)]
    fig, axes = plt.subplots(len(picks), len(names), figsize=(3.2 * len(names), 3.2 * len(picks)), squeeze=False)
    for r, i in enumerate(picks):
        for c, name in enumerate(names):
            ax = axes[r][c]
            p = crop_to_range(example[name][i], pc_range).numpy()
            ground = p[:, 2] < 0.3                                           # ground returns in grey
            ax.scatter(p[ground, 0], p[ground, 1], c="0.8", s=0.3)
            ax.scatter(p[~ground, 0], p[~ground, 1], c=p[~ground, 2], s=1.5, cmap="plasma", vmin=0.3, vmax=3.0)
            ax.set_xlim(pc_range[0], pc_range[3])
            ax.set_ylim(pc_range[1], pc_range[4])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name)
            if c == 0:
                ax.set_ylabel(f"t + {horizons[i]:.1f} s")
    fig.suptitle("Forecast LiDAR of one held-out scene, bird's-eye view (x forward = right; ground grey, "
                 "objects coloured by height)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    log(f"figure -> {path}")


def load_eval_models(tc, over, preset, log):
    """--eval_only: the model of --init with its own config, and the camera-only model beside it."""
    if not tc.init:
        raise SystemExit("--eval_only needs --init CKPT")
    model, _ = load_model(tc.init, tc.device)
    ignored = {k: v for k, v in over.items() if getattr(model.cfg, k) != v}
    log(f"--eval_only: the model config is the checkpoint's ({tc.init})"
        + ("; ignored model flags (flag vs checkpoint): " if ignored else "")
        + ", ".join(f"--{k} {v} vs {getattr(model.cfg, k)}" for k, v in ignored.items())
        + (f"; the --{preset} preset's model settings are ignored" if preset != "tiny" else ""))
    log_config(preset, model.cfg, tc, log)
    models = {"CRISP" if model.cfg.use_radar else "camera-only": model}
    cam_path = os.path.join(os.path.dirname(tc.init), "ckpt_camera.pt")
    if model.cfg.use_radar and os.path.exists(cam_path) and os.path.abspath(cam_path) != os.path.abspath(tc.init):
        models["camera-only"] = load_model(cam_path, tc.device)[0]
    return model.cfg, models


def quick_start_jobs(tc):
    """The quick start's models as train_models jobs: CRISP, and camera-only unless --camera_baseline false."""
    jobs = [("CRISP", {}, os.path.join(tc.out_dir, "ckpt.pt"))]
    if tc.camera_baseline:
        jobs.append(("camera-only", CAMERA_ONLY, os.path.join(tc.out_dir, "ckpt_camera.pt")))
    return jobs


# --------------------------------------------------------------------------- several training seeds

HEADLINE_PAIRS = (("CRISP", "static"), ("CRISP", "camera-only"))     # (model, reference): model - reference


def run_seeds(cfg, tc, log, t_start):
    """--seeds N: the quick start at training seeds --seed ... --seed + N - 1, seed s in out_dir/seed<s>/ exactly
    as `python train.py --seed s` trains it (s draws the training pool's scenes, the initialisation and the
    batch order), all scored on the same held-out scenes (--val_seed). results.json: every seed's numbers,
    and seed_summary's mean +- std over seeds and paired differences."""
    seeds = [tc.seed + k for k in range(tc.seeds)]
    horizons = [0.5 * (k + 1) for k in range(cfg.n_future_eval)]
    val_pool = make_pool(cfg, tc.val_seed, tc.val_scenes, log, tc, "val")
    per_seed, train_s = {}, {}
    for s in seeds:
        tc_s = replace(tc, seed=s, out_dir=os.path.join(tc.out_dir, f"seed{s}"))
        os.makedirs(tc_s.out_dir, exist_ok=True)
        pool = make_pool(cfg, s, tc.train_scenes, log, tc, "train")
        models, train_s[str(s)] = train_models(cfg, tc_s, pool, quick_start_jobs(tc_s), log)
        per_seed[str(s)], example = evaluate(models, val_pool, cfg, log=log, procs=cpu_procs(tc, 2))
        print_table(per_seed[str(s)], horizons, log, title=f"training seed {s}, held-out scenes (seed {tc.val_seed})")
        save_figure(example, horizons, os.path.join(tc_s.out_dir, "forecast.png"), cfg.pc_range, log)
    summary = seed_summary(per_seed, horizons)
    print_seed_summary(summary, seeds, horizons, log)
    write_json({"horizons_s": horizons, "seeds": seeds, "per_seed": per_seed, **summary, "config": cfg.to_dict(),
                "train_config": asdict(tc), "train_seconds": train_s, "val_seed": tc.val_seed,
                "val_scenes": len(val_pool), "interval": SEEDS_NOTE}, os.path.join(tc.out_dir, "results.json"), log,
               t_start)


SEEDS_NOTE = ("mean_std: mean and sample std over training seeds of each seed's mean over held-out scenes; "
              "differences: lo, hi, p of the 95% seed-and-scene t interval (stats.seed_scene_interval), resolved "
              "after Holm-Bonferroni over every difference listed (alpha 0.05); bootstrap: 95% percentile "
              "bootstrap over seeds and scenes jointly, for comparison")


def seed_summary(per_seed, horizons, pairs=HEADLINE_PAIRS, n_boot=2000):
    """per_seed: {seed: evaluate()'s result}. -> dict(mean_std {method: {cd, aee: [(mean, std) per horizon]}},
    differences {"model - reference": {"CD@1s" ...: stats.paired_summary + p_holm, resolved}}): the paired
    differences over seeds x scenes of each pair present, Holm-Bonferroni over all of them (alpha 0.05)."""
    seeds, horizon_keys = list(per_seed), range(len(horizons))
    methods = list(per_seed[seeds[0]])
    spread = {m: {metric: [mean_std([per_seed[s][m][metric][k] for s in seeds]) for k in horizon_keys]
                  for metric in ("cd", "aee")} for m in methods}
    diffs = {}
    for model, ref in pairs:
        if model in methods and ref in methods:
            diffs[f"{model} - {ref}"] = {
                f"{metric.upper()}@{horizons[k]:g}s": paired_summary(
                    [per_seed[s][ref][f"{metric}_per_scene"][k] for s in seeds],
                    [per_seed[s][model][f"{metric}_per_scene"][k] for s in seeds], n_boot, seed=k)
                for metric in ("cd", "aee") for k in horizon_keys}
    entries = [e for d in diffs.values() for e in d.values()]
    for e, r, p in zip(entries, *holm([e["p"] for e in entries])):
        e.update(p_holm=p, resolved=r)
    return {"mean_std": spread, "differences": diffs}


def print_seed_summary(summary, seeds, horizons, log=print):
    """mean +- std over seeds per method and horizon, then each paired difference with its interval."""
    log(f"Forecasting over {len(seeds)} training seeds {seeds}: mean +- std over seeds (CD m^2, AEE m; lower is "
        f"better)")
    log(f"{'method':<22s}" + "".join(f"{f'{m}@{h:g}s':>14s}" for m in ("CD", "AEE") for h in horizons))
    for name, r in summary["mean_std"].items():
        log(f"{name:<22s}" + "".join(f"{v:7.3f}+-{sd:5.3f}" for m in ("cd", "aee") for v, sd in r[m]))
    n = sum(e["p"] is not None for d in summary["differences"].values() for e in d.values())
    log(f"Paired differences over seeds x scenes, [95% seed-and-scene t interval]; * = resolved after Holm over "
        f"the {n} differences below")
    log(f"{'difference':<28s}" + "".join(f"{f'@{h:g}s':>26s}" for h in horizons))
    for pair, d in summary["differences"].items():
        for m in ("CD", "AEE"):
            log(f"{pair + ' ' + m:<28s}" + "".join(f"{_interval_cell(d[f'{m}@{h:g}s']):>26s}" for h in horizons))


def _interval_cell(e):
    if e["lo"] is None:
        return f"{e['mean']:+7.3f} [n/a]  "
    return f"{e['mean']:+7.3f} [{e['lo']:+.3f},{e['hi']:+.3f}]{'*' if e['resolved'] else ' '}"


def main(argv=None):
    t_start = time.time()
    cfg, tc, over, preset, log = setup_run(argv, PRETRAIN_BUDGET, "train.py", __doc__)
    rank, world, _ = dist_info()
    train_s = None
    if tc.seeds > 1:
        return run_seeds(cfg, tc, log, t_start)
    if tc.eval_only:
        cfg, models = load_eval_models(tc, over, preset, log)
    else:
        pool = make_pool(cfg, tc.seed, tc.train_scenes, log, tc, "train")
        models, train_s = train_models(cfg, tc, pool, quick_start_jobs(tc), log)
        if tc.stop_at and tc.stop_at < tc.steps:
            log(f"stopped at step {tc.stop_at} (--stop_at); continue with --resume true")
            models = {}
    if rank == 0 and models and tc.evaluate:
        horizons = [0.5 * (k + 1) for k in range(cfg.n_future_eval)]
        val_pool = make_pool(cfg, tc.val_seed, tc.val_scenes, log, tc, "val")
        t_eval = time.time()
        res, example = evaluate(models, val_pool, cfg, log=log, procs=cpu_procs(tc, 2))
        what = f"scenes (seed {tc.val_seed})" if tc.data == "synthetic" else f"nuScenes {tc.version} keyframes"
        log(f"evaluated {len(val_pool)} held-out {what} in {time.time() - t_eval:.1f} s")
        print_table(res, horizons, log, title="Forecasting on held-out scenes (CD m^2, AEE m; lower is better)")
        save_figure(example, horizons, os.path.join(tc.out_dir, "forecast.png"), cfg.pc_range, log)
        write_json({"horizons_s": horizons, "methods": res, "config": cfg.to_dict(), "train_config": asdict(tc),
                    "train_seconds": train_s, "val_seed": tc.val_seed, "val_scenes": len(val_pool)},
                   os.path.join(tc.out_dir, "results.json"), log, t_start)
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    run_main(main, "train.py")
