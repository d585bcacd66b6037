"""Pretrain CRISP by forecasting future LiDAR, and evaluate the forecasts against the static world.

    python train.py --tiny                          # CPU quick start: CRISP + camera-only + static, ~2 min
    python train.py --tiny --seed 10 --seeds 3 --out_dir out/tiny_seeds   # retrained at 3 fresh training seeds
    python train.py --eval_only --init out/tiny/ckpt.pt --val_seed 7
    python train.py --tiny --bev_h 40 --bev_w 40 --temporal_gate false   # any config field is a flag
    torchrun --nproc_per_node=8 train.py --paper --data nuscenes --dataroot /data/nuscenes

Every field of CRISPConfig (crisp.py) and of PretrainConfig (below, with cli.RunConfig and cli.DataConfig)
is a flag; a flag train.py does not read is refused. The resolved config is logged once and stored in every
checkpoint. The training loop (`fit`) is also finetune.py's, ablate.py's and downstream.py's.
"""
import contextlib
import glob
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace

import torch
import torch.distributed as dist

from backbone import load_image_backbone
from checkpoint import (CheckpointError, Interrupted, check_step_finite, load_checkpoint, os_reason, restore_rng,
                        run_main, save_checkpoint, write_json)
from cli import ABLATION_RECIPE, PAPER_RECIPE, DataConfig, RunConfig, log_config, positive, setup_run, without
from cli import parse_args as parse_flags
from crisp import CRISP, CRISPConfig, image_encoder, param_count
from forecast_eval import SEEDS_NOTE, evaluate, print_seed_summary, print_table, save_figure, seed_summary
from parallel import StopSignals, cpu_procs, dist_info, fork_map, sync_batchnorm
from pools import TrainCollate, batch_indices, make_pool, to_device


@dataclass
class PretrainSetup:
    """How a pretraining run reads its data, starts and saves: train.py's runs and ablate.py's rows."""
    pretrain_interval: int = 1       # nuScenes pretraining: every k-th train sample (ViDAR's load_frame_interval)
    lidar_sweeps: int = 2            # nuScenes training targets: keyframe + k previous LiDAR sweeps (ViDAR: 2)
    img_ckpt: str = ""               # torchvision / FCOS3D-style ResNet checkpoint for the image encoder
    img_ckpt_style: str = ""         # its style, stated (the weights cannot tell): "pytorch" | "caffe" (FCOS3D)
    ckpt_every: int = 0              # 0 = only at the end

    def check(self, cfg):
        """Every --img_ckpt check, before any data is read."""
        positive("pretrain_interval", self.pretrain_interval)
        if self.lidar_sweeps < 0 or self.ckpt_every < 0:
            raise SystemExit(f"--lidar_sweeps / --ckpt_every: expected >= 0, got {self.lidar_sweeps} / "
                             f"{self.ckpt_every}")
        if not self.img_ckpt:
            return
        try:
            encoder = image_encoder(cfg)
        except ValueError as e:                          # the config's own image-encoder settings
            raise SystemExit(f"--img_backbone {cfg.img_backbone}: {e}") from None
        try:
            load_image_backbone(encoder, self.img_ckpt, self.img_ckpt_style)
        except (ValueError, OSError) as e:
            raise SystemExit(str(e) if str(e).startswith("--img_ckpt") else f"--img_ckpt {self.img_ckpt}: {e}") \
                from None


@dataclass
class PretrainConfig:
    """train.py's flags besides CRISPConfig's."""
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    pre: PretrainSetup = field(default_factory=PretrainSetup)
    camera_baseline: bool = True     # also train the camera-only (ViDAR) model with the same budget
    evaluate: bool = True            # evaluate on the held-out scenes after training
    eval_only: bool = False          # evaluate the checkpoint --init (its config) instead of training
    init: str = ""
    resume: bool = False             # continue from the checkpoint in out_dir
    stop_at: int = 0                 # stop after this many steps, as if interrupted (0 = run to the end)
    seeds: int = 1                   # > 1: retrain the quick start at training seeds --seed, --seed + 1, ...

    def check(self, cfg, over=()):
        """Refuse flags that cannot work, before anything is trained or written -> (cfg, notes)."""
        self.run.check()
        positive("seeds", self.seeds)
        cfg, notes = self.data.check(cfg, over, rig=not self.eval_only)     # --eval_only: the checkpoint's n_cam
        if not self.eval_only:
            self.pre.check(cfg)
        if self.seeds > 1 and (self.eval_only or self.resume or self.stop_at or not self.evaluate
                               or dist_info()[1] > 1):
            raise SystemExit(f"--seeds {self.seeds}: retrains and scores the quick start at {self.seeds} training "
                             f"seeds, in one process; it takes no --eval_only, --resume, --stop_at, --evaluate "
                             f"false or torchrun (run one seed for those)")
        if self.init and not os.path.isfile(self.init):
            raise SystemExit(f"--init {self.init}: no such file (expected a checkpoint written by train.py)")
        if self.init and not self.eval_only:
            raise SystemExit("--init: pretraining starts from scratch and does not read --init (it is for --eval_only "
                             "and finetune.py); --resume continues a run from --out_dir, --img_ckpt initialises "
                             "the image encoder")
        if self.resume and not self.eval_only:
            out = self.run.out_dir
            if not [f for f in glob.glob(os.path.join(out, "ckpt*.pt")) if not f.endswith("ckpt_detect.pt")]:
                raise SystemExit(f"--resume: no checkpoint (ckpt*.pt) in {out} to resume from; drop --resume "
                                 f"to start a new run, or pass the --out_dir of the interrupted run")
        return cfg, notes


# Budget per preset (flags override). tiny: 120 steps x batch 2 at lr 6e-3, about 2 minutes on 2 CPU cores; the
# lr was picked from 1e-3 ... 1e-2 on validation seed 555, the tuning seed, which no reported number uses
# (docs/results.md). finetune.py, ablate.py and downstream.py define theirs.
PRETRAIN_BUDGET = {"tiny": dict(batch_size=2, steps=120, lr=6e-3), "paper": PAPER_RECIPE,
                   "ablation": without(ABLATION_RECIPE, "detect_interval")}
# the camera-only baseline (ViDAR), row 1 of the component ablation: no radar, BEVFormer's standard TSA,
# ViDAR's latent rendering
CAMERA_ONLY = dict(modality="camera", rendering="latent", radar_prime=False, temporal_gate=False)


def parse_args(argv=None):
    """-> (preset, model flags given, PretrainConfig): train.py's command line (cli.parse_args)."""
    return parse_flags(argv, PretrainConfig, PRETRAIN_BUDGET, "train.py", __doc__)


# --------------------------------------------------------------------------- training

def lr_at(step, run):
    """Linear warm-up, then cosine decay to 10% of the peak."""
    if step < run.warmup:
        return run.lr * (step + 1) / run.warmup
    p = (step - run.warmup) / max(1, run.steps - run.warmup)
    return run.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))


def with_epochs(run, n_samples, name, log=print):
    """run with --epochs > 0 turned into steps = ceil(epochs * n_samples / batch_size) (logged); else run."""
    if run.epochs <= 0:
        return run
    run = replace(run, steps=math.ceil(run.epochs * n_samples / run.batch_size))
    log(f"[{name}] {run.epochs} epochs of {n_samples} samples = {run.steps} steps")
    return run


def load_model(path, device="cpu"):
    ckpt = load_checkpoint(path, device)
    try:
        model = CRISP(CRISPConfig.from_dict(ckpt["config"])).to(device)
        model.load_state_dict(ckpt["model"])
    except (ValueError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path}: its weights do not fit its config ({os_reason(e)})") from None
    return model, ckpt


def train(cfg, tc, pool, name, out_path, log=print, resume=False, stop_at=0):
    """Pretrain one CRISP model on `pool` (anything indexable that yields samples) for tc.run.steps steps,
    checkpointing to `out_path` (tc: a program config holding a RunConfig `run` and a PretrainSetup `pre`:
    train.py's, or a table row's; the checkpoint stores it). resume: continue from `out_path` (model,
    optimizer, step, history, RNG states; the data position is the step). stop_at: stop after that step, as
    if interrupted. Returns (model, train_seconds, history)."""
    rank, world, local_rank = dist_info()
    pre = tc.pre
    device = torch.device(f"cuda:{local_rank}" if tc.run.device == "cuda" and world > 1 else tc.run.device)
    torch.manual_seed(tc.run.seed)
    model = CRISP(cfg).to(device)
    if pre.img_ckpt and not resume:
        report = load_image_backbone(model.img_encoder, pre.img_ckpt, pre.img_ckpt_style)
        log(f"[{name}] --img_ckpt {pre.img_ckpt} ({report['style']} style): {report['loaded']} tensors loaded, "
            f"{len(report['missing'])} missing (e.g. {report['missing'][:3]}), {len(report['unexpected'])} unused")
    tc = replace(tc, run=with_epochs(tc.run, len(pool), name, log))
    run = tc.run
    if world > 1:
        model = sync_batchnorm(model, device)
    opt = torch.optim.AdamW(model.parameters(), lr=run.lr, weight_decay=run.weight_decay)
    start, history = 0, []
    if resume and not os.path.exists(out_path):       # PretrainConfig.check: some checkpoint of the run exists
        log(f"[{name}] --resume: no checkpoint {out_path} yet (the run stopped before this model); from step 0")
    if resume and os.path.exists(out_path):
        start, history = resume_from(out_path, model, opt, cfg, device, name, log)
    if start == 0:
        log(f"[{name}] {param_count(model) / 1e6:.2f} M parameters, {run.steps} steps x batch {run.batch_size}"
            f"{f' on {world} ranks' if world > 1 else ''}")

    def save(step):
        return save_checkpoint(out_path, model, opt, step, cfg, tc, history)
    train_s = fit(model, opt, pool, run, name, TrainCollate(model), start=start, stop_at=stop_at, history=history,
                  save=save, save_every=pre.ckpt_every, saved=(out_path, start) if start else None, log=log)
    return model, train_s, history


def resume_from(path, model, opt, cfg, device, name, log):
    """Load model, optimizer and RNG states of the checkpoint at `path` -> (step, history). The model config
    must be the checkpoint's; its stored train config is not read (any layout loads)."""
    ckpt = load_checkpoint(path, device, flag="--resume")
    saved = ckpt["config"]
    # a field the checkpoint lacks (saved before it existed) counts as different: its default may not be
    # what the run was trained with
    diff = {k: (saved.get(k, "<absent>"), v) for k, v in cfg.to_dict().items() if saved.get(k, "<absent>") != v}
    if diff:
        raise CheckpointError(f"--resume {path}: saved with another config (checkpoint vs now: {diff}); "
                              f"use the run's flags or another --out_dir")
    model.load_state_dict(ckpt["model"])
    opt.load_state_dict(ckpt["optimizer"])
    restore_rng(ckpt["rng"])
    log(f"[{name}] resumed from {path} at step {ckpt['step']}")
    return ckpt["step"], list(ckpt["history"])


def fit(model, opt, pool, run, name, collate_fn, loss_fn=None, n_pool=None, start=0, stop_at=0, history=None,
        save=None, save_every=0, saved=None, log=print):
    """The training loop of pretraining and finetuning: steps start .. run.steps (or stop_at) of AdamW `opt`
    with lr_at's schedule (a param group's "lr_mult" scales it), grad_accum micro-batches, grad clipping,
    the NaN guard before every optimizer step, and save(step) -> path every save_every steps and at the end.
    SIGTERM / SIGINT end the run after the current step: save(step), then Interrupted (resume with --resume).

    The global batch of step s is batch_indices(n_pool, batch_size, seed, s) (n_pool: default len(pool);
    smaller = only the first n_pool samples). Under torchrun each rank takes every world_size-th sample of it
    and DDP averages the gradients, so N ranks compute what one process computes. loss_fn(batch) -> dict of
    loss terms with "loss" the total (default: the model's forward). `saved`: (path, step) of the last good
    checkpoint, for the guard's message. Appends each step's terms to `history`; returns train seconds."""
    rank, world, local_rank = dist_info()
    device = next(model.parameters()).device
    if run.batch_size % (world * run.grad_accum):
        raise ValueError(f"batch_size {run.batch_size} must be divisible by world_size * grad_accum = "
                         f"{world} * {run.grad_accum}")
    if run.warmup > run.steps:                           # else the lr would never reach run.lr
        log(f"[{name}] --warmup {run.warmup} > --steps {run.steps}: warm-up shortened to {run.steps} steps")
        run = replace(run, warmup=run.steps)
    ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None) \
        if world > 1 else model
    history = [] if history is None else history
    model.train()
    t0 = time.time()
    stop = min(run.steps, stop_at) if stop_at else run.steps
    loader = micro_batches(pool, run, start, stop, n_pool or len(pool), collate_fn)
    with StopSignals() as signals:
        for step in range(start, stop):
            lr = lr_at(step, run)
            for group in opt.param_groups:
                group["lr"] = lr * group.get("lr_mult", 1.0)
            terms = accumulate(ddp, loss_fn or ddp, loader, run, device)
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), run.grad_clip)
            check_step_finite(terms["loss"], grad_norm, step, name, saved, log)     # the NaN guard
            opt.step()
            opt.zero_grad(set_to_none=True)
            history.append(step_terms(terms, world))
            if step % run.log_every == 0 or step == run.steps - 1:
                log_step(name, step, start, run.steps, history[-1], lr, t0, log)
            if save and save_every and (step + 1) % save_every == 0 and rank == 0:
                saved = (save(step + 1), step + 1)
            if stop_requested(signals, world):
                interrupt(signals, name, step + 1, save if rank == 0 else None, log)
    train_s = time.time() - t0
    if save and rank == 0 and stop > start:
        log(f"[{name}] trained {stop - start} steps in {train_s:.1f} s -> {save(stop)}")
    return train_s


def micro_batches(pool, run, start, stop, n_pool, collate_fn):
    """An iterator over the micro-batches of steps start .. stop - 1, in step order (this rank's share of each
    global batch, grad_accum of them a step). Workers only prefetch them, so the order stays a function of
    the step; the loader has its own generator: creating it must not advance the global RNG (exact resume)."""
    rank, world, _ = dist_info()
    order = [idx[m::run.grad_accum] for step in range(start, stop)
             for idx in [batch_indices(n_pool, run.batch_size, run.seed, step)[rank::world]]
             for m in range(run.grad_accum)]
    return iter(torch.utils.data.DataLoader(pool, batch_sampler=order, collate_fn=collate_fn,
                                            num_workers=run.workers, generator=torch.Generator()))


def accumulate(ddp, loss_fn, loader, run, device):
    """Forward and backward of one step's grad_accum micro-batches (gradients synchronised across ranks on the
    last) -> the step's loss terms, averaged over the micro-batches."""
    world = dist_info()[1]
    amp = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda" and run.bf16)
    terms = {}
    for micro in range(run.grad_accum):
        batch = to_device(next(loader), device)
        sync = micro == run.grad_accum - 1 or world == 1
        with amp, (ddp.no_sync() if not sync else contextlib.nullcontext()):
            out = loss_fn(batch)
            (out["loss"] / run.grad_accum).backward()
        for k, v in out.items():
            terms[k] = terms.get(k, 0.0) + v.detach() / run.grad_accum
    return terms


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

    On a CPU, models are trained --procs at a time in forked processes (fork_map): small ops scale badly
    over OpenMP threads, so two 1-thread trainings side by side beat two 2-thread trainings in turn on
    2 cores. Results come back through the checkpoints."""
    procs = cpu_procs(tc.run, len(jobs))

    def one(row, name, path, lg):
        return train(replace(cfg, **row), tc, pool, name, path, lg, resume=tc.resume, stop_at=tc.stop_at)
    if procs <= 1 or dist_info()[1] > 1 or tc.run.device != "cpu":
        models, total = {}, 0.0
        for name, row, path in jobs:
            models[name], s, _ = one(row, name, path, log)
            total += s
        return models, total

    def task(row, name, path):
        return lambda lg: one(row, name, path, lg)[1]
    secs = fork_map([(name, task(row, name, path)) for name, row, path in jobs], procs, log)
    models = {name: load_model(path, tc.run.device)[0] for name, _, path in jobs if os.path.exists(path)}
    return models, sum(secs.values())


# --------------------------------------------------------------------------- the quick start

def load_eval_models(tc, over, preset, log):
    """--eval_only: the model of --init with its own config, and the camera-only model beside it."""
    if not tc.init:
        raise SystemExit("--eval_only needs --init CKPT")
    model, _ = load_model(tc.init, tc.run.device)
    ignored = {k: v for k, v in over.items() if getattr(model.cfg, k) != v}
    log(f"--eval_only: the model config is the checkpoint's ({tc.init})"
        + ("; ignored model flags (flag vs checkpoint): " if ignored else "")
        + ", ".join(f"--{k} {v} vs {getattr(model.cfg, k)}" for k, v in ignored.items())
        + (f"; the --{preset} preset's model settings are ignored" if preset != "tiny" else ""))
    log_config(preset, model.cfg, tc, log)
    models = {"CRISP" if model.cfg.use_radar else "camera-only": model}
    cam_path = os.path.join(os.path.dirname(tc.init), "ckpt_camera.pt")
    if model.cfg.use_radar and os.path.exists(cam_path) and os.path.abspath(cam_path) != os.path.abspath(tc.init):
        models["camera-only"] = load_model(cam_path, tc.run.device)[0]
    return model.cfg, models


def quick_start_jobs(tc):
    """The quick start's models as train_models jobs: CRISP, and camera-only unless --camera_baseline false."""
    jobs = [("CRISP", {}, os.path.join(tc.run.out_dir, "ckpt.pt"))]
    if tc.camera_baseline:
        jobs.append(("camera-only", CAMERA_ONLY, os.path.join(tc.run.out_dir, "ckpt_camera.pt")))
    return jobs


def training_pool(cfg, tc, seed, log):
    """The pretraining pool of a run at pool seed `seed` (nuScenes: every --pretrain_interval-th train sample,
    --lidar_sweeps sweeps in the targets)."""
    return make_pool(cfg, seed, tc.data.train_scenes, log, tc, "train", interval=tc.pre.pretrain_interval,
                     lidar_sweeps=tc.pre.lidar_sweeps)


def run_seeds(cfg, tc, log, t_start):
    """--seeds N: the quick start at training seeds --seed ... --seed + N - 1, seed s in out_dir/seed<s>/ exactly
    as `python train.py --seed s` trains it (s draws the training pool's scenes, the initialisation and the
    batch order), all scored on the same held-out scenes (--val_seed). results.json: every seed's numbers,
    and seed_summary's mean +- std over seeds and paired differences."""
    seeds = [tc.run.seed + k for k in range(tc.seeds)]
    horizons = [0.5 * (k + 1) for k in range(cfg.n_future_eval)]
    val_pool = make_pool(cfg, tc.data.val_seed, tc.data.val_scenes, log, tc, "val")
    per_seed, train_s = {}, {}
    for s in seeds:
        tc_s = replace(tc, run=replace(tc.run, seed=s, out_dir=os.path.join(tc.run.out_dir, f"seed{s}")))
        os.makedirs(tc_s.run.out_dir, exist_ok=True)
        models, train_s[str(s)] = train_models(cfg, tc_s, training_pool(cfg, tc, s, log), quick_start_jobs(tc_s), log)
        per_seed[str(s)], example = evaluate(models, val_pool, cfg, log=log, procs=cpu_procs(tc.run, 2))
        print_table(per_seed[str(s)], horizons, log,
                    title=f"training seed {s}, held-out scenes (seed {tc.data.val_seed})")
        save_figure(example, horizons, os.path.join(tc_s.run.out_dir, "forecast.png"), cfg.pc_range, log)
    summary = seed_summary(per_seed, horizons)
    print_seed_summary(summary, seeds, horizons, log)
    write_json({"horizons_s": horizons, "seeds": seeds, "per_seed": per_seed, **summary, "config": cfg.to_dict(),
                "train_config": asdict(tc), "train_seconds": train_s, "val_seed": tc.data.val_seed,
                "val_scenes": len(val_pool), "interval": SEEDS_NOTE}, os.path.join(tc.run.out_dir, "results.json"),
               log, t_start)


def main(argv=None):
    t_start = time.time()
    preset, over, tc = parse_args(argv)
    cfg, log = setup_run(preset, over, tc, "train.py", torchrun=True, log_config_now=not tc.eval_only)
    rank, world, _ = dist_info()
    train_s = None
    if tc.seeds > 1:
        return run_seeds(cfg, tc, log, t_start)
    if tc.eval_only:                                     # logs the checkpoint's config
        cfg, models = load_eval_models(tc, over, preset, log)
    else:
        models, train_s = train_models(cfg, tc, training_pool(cfg, tc, tc.run.seed, log), quick_start_jobs(tc), log)
        if tc.stop_at and tc.stop_at < tc.run.steps:
            log(f"stopped at step {tc.stop_at} (--stop_at); continue with --resume true")
            models = {}
    if rank == 0 and models and tc.evaluate:
        horizons = [0.5 * (k + 1) for k in range(cfg.n_future_eval)]
        val_pool = make_pool(cfg, tc.data.val_seed, tc.data.val_scenes, log, tc, "val")
        t_eval = time.time()
        res, example = evaluate(models, val_pool, cfg, log=log, procs=cpu_procs(tc.run, 2))
        what = f"scenes (seed {tc.data.val_seed})" if tc.data.data == "synthetic" else \
            f"nuScenes {tc.data.version} keyframes"
        log(f"evaluated {len(val_pool)} held-out {what} in {time.time() - t_eval:.1f} s")
        print_table(res, horizons, log, title="Forecasting on held-out scenes (CD m^2, AEE m; lower is better)")
        save_figure(example, horizons, os.path.join(tc.run.out_dir, "forecast.png"), cfg.pc_range, log)
        write_json({"horizons_s": horizons, "methods": res, "config": cfg.to_dict(), "train_config": asdict(tc),
                    "train_seconds": train_s, "val_seed": tc.data.val_seed, "val_scenes": len(val_pool)},
                   os.path.join(tc.run.out_dir, "results.json"), log, t_start)
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    run_main(main, "train.py")
