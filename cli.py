"""The command line the programs share. Each program owns one small config that holds exactly the fields it
reads (train.PretrainConfig, finetune.FinetuneConfig, ablate.TableConfig, downstream.StackRunConfig); the
common ones come in by composition: RunConfig (the budget, the optimiser, the machine, the run folder) and
DataConfig (where the samples come from, how many, their seeds).

    parse_args   presets (--tiny / --ablation / --paper: CRISPConfig's preset and the program's budget for it),
                 then every field of CRISPConfig and of the program's config, at any depth, as a flat flag
                 `--name value`. A flag the program does not read is refused by name.
    setup_run    the start every program shares: the model config, the program's checks (its config's
                 check method), torchrun's process group, out_dir/log.txt and the resolved config, logged once
"""
import argparse
import json
import os
from dataclasses import asdict, dataclass, fields, is_dataclass, replace

import torch
import torch.distributed as dist

from checkpoint import git_commit, lock_run_dir
from crisp import CRISPConfig
from parallel import dist_info

# The paper's recipe (Sec. 4.1.2): AdamW, lr 2e-4, 24 epochs, 8 GPUs x 1 sample; the ablation setting adds the
# paper's data subsets: pretraining on every 8th train sample (ViDAR's 1/8 configs), finetuning on every 4th.
# A program's budget takes the part it reads (`without`).
PAPER_RECIPE = dict(lr=2e-4, epochs=24.0, batch_size=8, warmup=500, log_every=50, ckpt_every=1000, grad_clip=35.0,
                    data="nuscenes", out_dir="out/paper", val_scenes=6019, workers=4)
ABLATION_RECIPE = dict(PAPER_RECIPE, out_dir="out/ablation_preset", pretrain_interval=8, detect_interval=4)


def without(recipe, *names):
    """`recipe` less the entries a program does not read (each must be there: a typo is an error)."""
    missing = [n for n in names if n not in recipe]
    if missing:
        raise KeyError(f"without: {missing} not in the recipe {sorted(recipe)}")
    return {k: v for k, v in recipe.items() if k not in names}


def positive(name, value):
    if value < 1:
        raise SystemExit(f"--{name}: expected a positive integer, got {value}")


@dataclass
class RunConfig:
    """The budget, optimiser and machine of a run: what train.fit reads, and where the run writes."""
    steps: int = 200
    epochs: float = 0.0              # > 0: steps = ceil(epochs * training samples / batch_size)
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 20
    grad_clip: float = 10.0
    grad_accum: int = 1
    seed: int = 0
    device: str = "cpu"
    bf16: bool = True                # bf16 autocast (CUDA only)
    workers: int = 0                 # DataLoader worker processes that prefetch batches (nuScenes: 4+)
    procs: int = 0                   # models trained at once in forked processes, threads split among them
                                     # (0 = auto: 2 on a CPU with >= 2 threads, one process, >= 2 models)
    out_dir: str = "out/tiny"
    log_every: int = 25

    def check(self):
        if self.epochs <= 0:                         # else --epochs sets the step count
            positive("steps", self.steps)
        for k in ("batch_size", "grad_accum", "log_every"):
            positive(k, getattr(self, k))
        if self.epochs < 0:
            raise SystemExit(f"--epochs: expected >= 0, got {self.epochs}")


@dataclass
class DataConfig:
    """Where a run's samples come from: the synthetic world (scenes drawn from seeds) or nuScenes."""
    data: str = "synthetic"          # "synthetic" | "nuscenes"
    dataroot: str = ""               # nuScenes: the folder holding <version>/, samples/, sweeps/
    version: str = "v1.0-trainval"   # nuScenes: v1.0-trainval | v1.0-mini (official splits) | other + val_scene_list
    val_scene_list: str = ""         # nuScenes: file of val scene names ("" = the official split, nuscenes_splits.json)
    train_scenes: int = 240          # synthetic: size of the training pool (seed = --seed)
    val_scenes: int = 24             # held-out scenes (seed = --val_seed, disjoint from training)
    val_seed: int = 1000

    def check(self, cfg, over=(), rig=True):
        """-> (cfg, notes). `over`: the model flags given explicitly. With --data nuscenes and rig=True the
        model's n_cam is the rig's camera count (notes say so, for the log); rig=False (a model config read
        from a checkpoint) keeps it."""
        positive("train_scenes", self.train_scenes)
        positive("val_scenes", self.val_scenes)
        if self.data not in ("synthetic", "nuscenes"):
            raise SystemExit(f"--data: expected synthetic or nuscenes, got {self.data!r}")
        if self.data == "synthetic":
            return cfg, []
        from nuscenes_data import CAMERAS
        if not self.dataroot:
            raise SystemExit("--data nuscenes needs --dataroot DIR (the folder holding <version>/, samples/, sweeps/)")
        if "n_cam" in over and over["n_cam"] != len(CAMERAS):
            raise SystemExit(f"--n_cam {over['n_cam']}: --data nuscenes reads the {len(CAMERAS)} cameras of the "
                             f"nuScenes rig ({', '.join(CAMERAS)}); drop --n_cam")
        if not rig:
            return cfg, []
        return replace(cfg, n_cam=len(CAMERAS)), [f"n_cam {len(CAMERAS)}: the cameras of the nuScenes rig "
                                                  f"({', '.join(CAMERAS)})"]


POSITIVE_MODEL = ("bev_h", "bev_w", "dim", "heads", "n_cam", "img_h", "img_w", "occ_bins", "n_future_eval")


def check_model(cfg):
    for k in POSITIVE_MODEL:
        positive(k, getattr(cfg, k))
    if cfg.history < 0:
        raise SystemExit(f"--history: expected >= 0, got {cfg.history}")


# --------------------------------------------------------------------------- a program config as flat flags

def flag_fields(config):
    """{flag name: default} of every field of a program config (a dataclass), the fields of the configs it holds
    included. The command line is flat, so a name is declared once, there or in CRISPConfig."""
    out, model = {}, {f.name for f in fields(CRISPConfig)}

    def walk(cls):
        for f in fields(cls):
            if is_dataclass(f.type):
                walk(f.type)
                continue
            if f.name in out or f.name in model:
                raise TypeError(f"{config.__name__}: the flag --{f.name} is declared twice")
            out[f.name] = getattr(cls(), f.name)
    walk(config)
    return out


def build(config, values):
    """config with `values` ({flag name: value}, flat) set in whichever of its configs holds each name."""
    unknown = sorted(set(values) - set(flag_fields(config)))
    if unknown:
        raise TypeError(f"{config.__name__} has no field {unknown}")

    def make(cls):
        return cls(**{f.name: make(f.type) if is_dataclass(f.type) else values[f.name]
                      for f in fields(cls) if is_dataclass(f.type) or f.name in values})
    return make(config)


def flatten(tc):
    """A program config as {flag name: value}."""
    return {k: v for f in fields(tc) for k, v in
            (flatten(getattr(tc, f.name)).items() if is_dataclass(f.type) else [(f.name, getattr(tc, f.name))])}


def parse_value(kind, text):
    if kind is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")
    if kind is list:
        return [float(v) for v in text.split(",")]
    return kind(text)


def add_flags(ap, title, group, defaults):
    g = ap.add_argument_group(title)
    for name, default in defaults.items():
        kind = list if isinstance(default, list) else type(default)
        flag = dict(nargs="?", const=True) if kind is bool else {}            # `--resume` == `--resume true`
        g.add_argument(f"--{name}", dest=f"{group}.{name}", default=None, metavar=kind.__name__.upper(),
                       type=lambda s, k=kind: parse_value(k, s), help=f"(default {default})", **flag)


def parse_args(argv, config, budget, prog, doc=None):
    """-> (preset, model flags given, program config). Presets first, then every CRISPConfig field and every
    field of `config` as `--name value`; budget: {preset: {flag name: value}}, the program's own budget for each
    preset (explicit flags win). Unknown flags are an error naming them."""
    ap = argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 allow_abbrev=False)
    g = ap.add_mutually_exclusive_group()
    for name in ("tiny", "ablation", "paper"):
        g.add_argument(f"--{name}", action="store_true", help=f"the '{name}' preset of crisp.py and {prog}'s budget")
    add_flags(ap, "model (crisp.CRISPConfig)", "model", {f.name: getattr(CRISPConfig(), f.name)
                                                         for f in fields(CRISPConfig)})
    add_flags(ap, f"{prog} ({config.__name__})", "run", flag_fields(config))
    args, unknown = ap.parse_known_args(argv)
    flags = [a.split("=", 1)[0] for a in unknown if a.startswith("--")]
    if flags:
        raise SystemExit(f"{prog} does not use {', '.join(flags)} (python {prog} --help lists its flags)")
    if unknown:
        raise SystemExit(f"{prog}: unrecognized arguments: {' '.join(unknown)}")
    preset = "paper" if args.paper else "ablation" if args.ablation else "tiny"
    given = {k: v for k, v in vars(args).items() if v is not None and "." in k}
    over = {k.split(".", 1)[1]: v for k, v in given.items() if k.startswith("model.")}
    if "n_future" in over and "w_tau" not in over:
        over["w_tau"] = [1.0] * (over["n_future"] + 1)
    values = {k.split(".", 1)[1]: v for k, v in given.items() if k.startswith("run.")}
    return preset, over, build(config, {**budget.get(preset, {}), **values})


# --------------------------------------------------------------------------- the start of a run

def setup_run(preset, over, tc, prog, torchrun=False, log_config_now=True):
    """The start every program shares: the model config of the preset and flags, the program's checks
    (tc.check(cfg, over) -> (cfg, notes), SystemExit naming the flag), torchrun's process group (torchrun:
    the program runs under it), out_dir/log.txt, the resolved config logged once (log_config_now=False:
    the program logs another, e.g. a checkpoint's). -> (cfg, log)."""
    try:
        cfg = CRISPConfig.preset(preset, **over)
    except ValueError as e:                              # CRISPConfig's own checks (w_tau, modality, ...)
        raise SystemExit(str(e)) from None
    check_model(cfg)
    cfg, notes = tc.check(cfg, over)
    rank, world, local_rank = dist_info()
    if world > 1 and not torchrun:
        raise SystemExit(f"{prog} runs in one process (no torchrun)")
    if world > 1:
        dist.init_process_group("nccl" if tc.run.device == "cuda" else "gloo")
        if tc.run.device == "cuda":
            torch.cuda.set_device(local_rank)
    os.makedirs(tc.run.out_dir, exist_ok=True)
    if rank == 0:
        lock_run_dir(tc.run.out_dir)                     # one run per folder: they would share ckpt.pt.tmp
    log_file = open(os.path.join(tc.run.out_dir, "log.txt"), "a") if rank == 0 else None

    def log(msg):                                       # rank 0 logs, line by line (a killed run keeps its log)
        if rank == 0:
            print(msg, flush=True)
            log_file.write(msg + "\n")
            log_file.flush()
    git_commit()                                         # the code this run started with
    if log_config_now:
        log_config(preset, cfg, tc, log)
    for note in notes:
        log(note)
    return cfg, log


def log_config(preset, cfg, tc, log):
    log(f"config ({preset}): {json.dumps({'model': cfg.to_dict(), 'train': asdict(tc)})}")
