"""Pretrain CRISP by forecasting future LiDAR, and evaluate the forecasts.

    python train.py --tiny                          # CPU quick start: CRISP + camera-only + static, ~2 min
    python train.py --tiny --table component        # an ablation table of the paper (component, radar_encoder,
                                                    # tsa, rendering, history), 2 seeds, ~15 min
    python train.py --eval_only --init out/tiny/ckpt.pt --val_seed 7
    python train.py --tiny --task detect --init out/tiny/ckpt.pt --label_fraction 0.25   # finetune detection
    python train.py --tiny --task detect --label_efficiency true --init out/tiny/ckpt.pt --steps 60 --warmup 10 \
        --val_scenes 48 --out_dir out/tiny_det          # scratch vs CRISP at 1/4, 1/2, all labels, ~6 min
    python train.py --tiny --bev_h 40 --bev_w 40 --temporal_gate false   # any config field is a flag
    torchrun --nproc_per_node=8 train.py --paper --data nuscenes --dataroot /data/nuscenes

Every field of CRISPConfig (crisp.py) and TrainConfig (below) is a command-line flag; unknown flags
are an error. The resolved config is printed and stored in every checkpoint.
"""
import argparse
import contextlib
import errno
import glob
import json
import math
import os
import pickle
import random
import time
import zipfile
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch
import torch.distributed as dist
import torch.distributed.nn as dist_nn
import torch.nn as nn
import torch.nn.functional as F

from backbone import load_image_backbone
from crisp import CRISP, CRISPConfig, param_count
from data import CLASSES, SceneConfig, SyntheticScenes, collate
from detect import CRISPDetector, evaluate_detections, nuscenes_submission
from losses import chamfer_distance, crop_to_range, in_range, occupancy_to_points, points_to_occupancy, ray_aee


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
    table: str = ""                  # an ablation table of ABLATION_TABLES: component, radar_encoder, tsa, rendering,
                                     # history
    seeds: int = 2                   # --table: training seeds per row (--seed, --seed + 1, ...)
    det_steps: int = 0               # --table: detection finetuning steps per row (0 = as many as pretraining)
    det_boot: int = 200              # --table: bootstrap resamples of the detection differences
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
    task: str = "pretrain"           # "pretrain" (forecast LiDAR) | "detect" (finetune detect.py's CenterPoint head)
    label_fraction: float = 1.0      # detect: only the first round(f * train_scenes) scenes carry labels
    label_efficiency: bool = False   # detect: scratch vs --init at 1/4, 1/2 and all labels, --steps steps each
    backbone_lr_mult: float = 1.0    # detect: lr multiplier of a pretrained backbone (the new head gets 1)
    data: str = "synthetic"          # "synthetic" | "nuscenes"
    dataroot: str = ""               # nuScenes: the folder holding <version>/, samples/, sweeps/
    version: str = "v1.0-trainval"   # nuScenes: v1.0-trainval | v1.0-mini (official splits) | other + val_scene_list
    val_scene_list: str = ""         # nuScenes: file of val scene names ("" = the official split, nuscenes_splits.json)
    pretrain_interval: int = 1       # nuScenes pretraining: every k-th train sample (ViDAR's load_frame_interval)
    detect_interval: int = 1         # nuScenes detection finetuning: every k-th train sample
    lidar_sweeps: int = 2            # nuScenes training targets: keyframe + k previous LiDAR sweeps (ViDAR: 2)
    procs: int = 0                   # models trained at once in forked processes, threads split among them
                                     # (0 = auto: 2 on a CPU with >= 2 threads, one process, >= 2 models)


# the quick start, `python train.py --tiny` (pretraining, no --table): batch 2 x 120 steps at lr 6e-3, about
# 2 minutes on 2 CPU cores (issue 14). The lr was picked from 1e-3 ... 1e-2 by the mean held-out CD@1s of CRISP
# and camera-only on validation seed 555 (README, Performance); seeds 1000 and 7 are the ones the README reports.
# Earlier rounds ran TrainConfig's 200 x batch 4 at lr 1e-3. --task detect keeps TrainConfig's, --table has TABLE_TRAIN.
TINY_PRETRAIN = dict(batch_size=2, steps=120, lr=6e-3)
# the paper's recipe (Sec. 4.1.2): AdamW, lr 2e-4, 24 epochs, 8 GPUs x 1 sample; flags still override
PRESET_TRAIN = {
    "paper": dict(lr=2e-4, epochs=24.0, batch_size=8, warmup=500, log_every=50, ckpt_every=1000,
                  grad_clip=35.0, data="nuscenes", out_dir="out/paper", val_scenes=6019, workers=4),
    # the paper's ablation setting: pretraining on a fixed 1/8 of the train split (every 8th sample, as
    # ViDAR's 1/8 configs), detection finetuning on a fixed 1/4 (every 4th), evaluation on all of val
    "ablation": dict(lr=2e-4, epochs=24.0, batch_size=8, warmup=500, log_every=50, ckpt_every=1000,
                     grad_clip=35.0, data="nuscenes", out_dir="out/ablation_preset", val_scenes=6019, workers=4,
                     pretrain_interval=8, detect_interval=4),
}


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


def parse_args(argv=None):
    """Presets first, then every CRISPConfig / TrainConfig field as `--name value`."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    for name in ("tiny", "ablation", "paper"):
        g.add_argument(f"--{name}", action="store_true", help=f"the '{name}' preset of crisp.py")
    model_defaults, train_defaults = CRISPConfig(), TrainConfig()
    for group, defaults in (("model", model_defaults), ("train", train_defaults)):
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
    table = TABLE_TRAIN if tover.get("table") and preset == "tiny" else {}
    preset_train = PRESET_TRAIN.get(preset, {})
    if preset == "tiny" and not table and tover.get("task", "pretrain") == "pretrain":
        preset_train = TINY_PRETRAIN
    return preset, over, replace(TrainConfig(), **{**preset_train, **table, **tover})


POSITIVE_TRAIN = ("steps", "batch_size", "train_scenes", "val_scenes", "log_every", "grad_accum")
POSITIVE_MODEL = ("bev_h", "bev_w", "dim", "heads", "n_cam", "img_h", "img_w", "occ_bins", "n_future_eval")


def validate_args(tc, cfg, over=()):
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
    if tc.init and not os.path.isfile(tc.init):
        raise SystemExit(f"--init {tc.init}: no such file (expected a checkpoint written by train.py)")
    if tc.init and tc.task == "pretrain" and not tc.eval_only:
        raise SystemExit("--init: pretraining starts from scratch and does not read --init (it is for --eval_only "
                         "and --task detect); --resume continues a run from --out_dir, --img_ckpt initialises "
                         "the image encoder")
    if tc.init and tc.task == "detect" and not tc.eval_only:
        load_checkpoint(tc.init, flag="--init")          # a pretraining checkpoint, else a one-line error
    if tc.task == "detect" and tc.eval_only and not tc.init:
        raise SystemExit("--task detect --eval_only needs --init CKPT (a ckpt_detect.pt written by --task detect)")
    if tc.resume and tc.task == "detect":
        raise SystemExit("--resume continues a pretraining run; --task detect always trains from its start")
    if tc.resume and not tc.eval_only:
        found = [f for f in glob.glob(os.path.join(tc.out_dir, "ckpt*.pt")) if not f.endswith("ckpt_detect.pt")]
        if not found:
            raise SystemExit(f"--resume: no checkpoint (ckpt*.pt) in {tc.out_dir} to resume from; drop --resume "
                             f"to start a new run, or pass the --out_dir of the interrupted run")
    return cfg, notes


# --------------------------------------------------------------------------- data

# the CRISPConfig fields that shape the data (scene_config, the nuScenes reader), not only the model
DATA_FIELDS = ("pc_range", "history", "n_future", "n_future_eval", "n_cam", "img_h", "img_w", "n_sweeps",
               "radar_doppler")


def scene_config(cfg: CRISPConfig):
    return SceneConfig(pc_range=tuple(cfg.pc_range), history=cfg.history,
                       n_future=max(cfg.n_future, cfg.n_future_eval), n_cam=cfg.n_cam,
                       img_hw=(cfg.img_h, cfg.img_w), n_sweeps=cfg.n_sweeps, radar_doppler=cfg.radar_doppler)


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


def make_pool(cfg, seed, n, log=print, tc=None, split="train"):
    """Render `n` synthetic scenes once (shared by every model trained in this run); with --data nuscenes
    the keyframes of the split instead, read lazily (val: at most n, evenly spaced)."""
    if tc is not None and tc.data == "nuscenes":
        return nuscenes_pool(cfg, tc, split, n, log)
    if tc is not None and tc.data != "synthetic":
        raise ValueError(f"data: expected 'synthetic' or 'nuscenes', got {tc.data!r}")
    t0 = time.time()
    ds = SyntheticScenes(scene_config(cfg), seed=seed, length=n)
    # numpy rendering is single-threaded: share the scenes out to forked processes on a CPU
    pool = fork_list_map(ds.__getitem__, list(range(n)), cpu_procs(tc, n // 8) if tc is not None else 1, "render")
    log(f"rendered {n} synthetic scenes (seed {seed}) in {time.time() - t0:.1f} s")
    return pool


_NUSCENES = {}


class SplitSamples(torch.utils.data.Subset):
    """Samples `indices` of a NuScenesScenes reader with `lidar_sweeps` LiDAR sweeps in the targets."""

    def __init__(self, dataset, indices, lidar_sweeps=0):
        super().__init__(dataset, indices)
        self.lidar_sweeps = lidar_sweeps

    def __getitem__(self, i):
        return self.dataset.sample(self.indices[i], self.lidar_sweeps)

    def __getitems__(self, indices):
        return [self[i] for i in indices]


def nuscenes_pool(cfg, tc, split, n, log=print):
    """The keyframes of one split of a nuScenes download, read lazily. Scenes: the official train / val
    lists for v1.0-trainval and v1.0-mini (nuscenes_splits.json), or --val_scene_list (val; train is
    every other scene), required for other versions. train: every --pretrain_interval-th sample
    (--detect_interval-th for --task detect), targets with --lidar_sweeps sweeps (ViDAR's training
    pipeline); val: at most n samples, evenly spaced, keyframe LiDAR alone (ViDAR's test pipeline)."""
    from nuscenes_data import CAMERAS, NuScenesScenes, split_scenes
    if not tc.dataroot or cfg.n_cam != len(CAMERAS):
        raise ValueError(f"--data nuscenes needs --dataroot and n_cam {len(CAMERAS)} (got {tc.dataroot!r}, {cfg.n_cam})")
    t0 = time.time()
    names, val = split_scenes(tc.version, split, tc.val_scene_list)   # refuses unknown versions before reading
    if min(tc.pretrain_interval, tc.detect_interval) < 1 or tc.lidar_sweeps < 0:
        raise ValueError(f"need pretrain_interval, detect_interval >= 1 and lidar_sweeps >= 0, got "
                         f"{tc.pretrain_interval}, {tc.detect_interval}, {tc.lidar_sweeps}")
    key = (tc.dataroot, tc.version, cfg.history, cfg.n_future, cfg.n_future_eval, cfg.img_h, cfg.img_w, cfg.n_sweeps,
           cfg.img_backbone != "tiny" and cfg.img_style == "caffe", cfg.radar_doppler)
    if key not in _NUSCENES:                             # train and val share one reader
        # caffe-style weights (FCOS3D) take BGR in 0..255 minus the mean, std 1 (mmdet's caffe img_norm_cfg)
        norm = dict(img_mean=(123.675 / 255, 116.28 / 255, 103.53 / 255), img_std=(1 / 255,) * 3, img_bgr=True) \
            if cfg.img_backbone != "tiny" and cfg.img_style == "caffe" else {}
        _NUSCENES[key] = NuScenesScenes(tc.dataroot, tc.version, history=cfg.history,
                                        n_future=max(cfg.n_future, cfg.n_future_eval), img_hw=(cfg.img_h, cfg.img_w),
                                        n_sweeps=cfg.n_sweeps, pc_range=cfg.pc_range,
                                        radar_doppler=cfg.radar_doppler, **norm)
    ds = _NUSCENES[key]
    idx = [i for i, s in enumerate(ds.index_scene) if (s in names if names is not None else s not in val)]
    if split == "val" and n < len(idx):
        idx = [idx[k] for k in np.linspace(0, len(idx) - 1, n).round().astype(int)]
    interval = tc.detect_interval if tc.task == "detect" else tc.pretrain_interval
    if split == "train" and interval > 1:
        idx = idx[::interval]                           # fixed subset: every k-th sample in scene order
    if not idx:
        raise ValueError(f"nuScenes {tc.version}: the {split} split has no keyframes with {cfg.history} history "
                         f"and {max(cfg.n_future, cfg.n_future_eval)} future frames")
    log(f"nuScenes {tc.version} {split}: {len(idx)} samples of {len({ds.index_scene[i] for i in idx})} scenes "
        f"({time.time() - t0:.1f} s to index)")
    return SplitSamples(ds, idx, tc.lidar_sweeps if split == "train" else 0)


def batch_indices(n_pool, batch_size, seed, step):
    """The global batch of a step is a pure function of (seed, step): runs resume exactly."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.randint(n_pool, (batch_size,), generator=g).tolist()


# --------------------------------------------------------------------------- distributed

def dist_info():
    """(rank, world_size, local_rank) from torchrun's environment variables; (0, 1, 0) otherwise."""
    if "RANK" not in os.environ:
        return 0, 1, 0
    return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ.get("LOCAL_RANK", 0))


class CrossRankBatchNorm(nn.Module):
    """BatchNorm whose batch statistics are summed over all ranks (autograd-aware all_reduce), so
    that N processes compute exactly what one process computes on the global batch. Works with
    gloo on CPU, where torch's SyncBatchNorm does not; on CUDA train.py uses torch's."""

    def __init__(self, bn):
        super().__init__()
        self.eps, self.momentum = bn.eps, bn.momentum
        self.weight, self.bias = bn.weight, bn.bias
        self.register_buffer("running_mean", bn.running_mean)
        self.register_buffer("running_var", bn.running_var)
        self.register_buffer("num_batches_tracked", bn.num_batches_tracked)

    def forward(self, x):
        shape = (1, -1) + (1,) * (x.dim() - 2)
        if not self.training:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        dims = [0] + list(range(2, x.dim()))
        # (sum, sum of squares, count) per channel, summed over ranks: (2C + 1,)
        stats = torch.cat([x.sum(dims), (x * x).sum(dims), x.new_tensor([x.numel() / x.shape[1]])])
        stats = dist_nn.all_reduce(stats)
        C = x.shape[1]
        n = stats[-1].clamp(min=1)
        mean = stats[:C] / n
        var = (stats[C:2 * C] / n - mean * mean).clamp(min=0)
        with torch.no_grad():
            unbiased = var * n / (n - 1).clamp(min=1)
            self.running_mean.lerp_(mean, self.momentum)
            self.running_var.lerp_(unbiased, self.momentum)
            self.num_batches_tracked += 1
        return (x - mean.view(shape)) / torch.sqrt(var.view(shape) + self.eps) * self.weight.view(shape) \
            + self.bias.view(shape)


def sync_batchnorm(module, device):
    """Make every BatchNorm compute global-batch statistics across ranks."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        if isinstance(child, nn.modules.batchnorm._BatchNorm):
            setattr(module, name, CrossRankBatchNorm(child))
        else:
            sync_batchnorm(child, device)
    return module


# --------------------------------------------------------------------------- training

def lr_at(step, tc):
    """Linear warm-up, then cosine decay to 10% of the peak."""
    if step < tc.warmup:
        return tc.lr * (step + 1) / tc.warmup
    p = (step - tc.warmup) / max(1, tc.steps - tc.warmup)
    return tc.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or written; the message names the path (one line)."""


class DivergedError(RuntimeError):
    """A non-finite loss or gradient: the run stopped before the optimizer step (one-line message)."""


def _os_reason(e):
    """'no space left on device (ENOSPC)' for an OSError anywhere in e's chain, else e's first line."""
    for x in (e, e.__cause__, e.__context__):
        if isinstance(x, OSError) and x.errno:
            return f"{os.strerror(x.errno).lower()} ({errno.errorcode.get(x.errno, x.errno)})"
    return (str(e).splitlines() or [type(e).__name__])[0]


def atomic_save(obj, path):
    """torch.save(obj) to path.tmp, flush + fsync it, rename it over path, fsync the folder: neither a
    crash nor a power loss while saving costs the previous file. On a failed write (disk full, file
    too large, read-only disk) the partial .tmp is removed and CheckpointError names path and reason."""
    tmp = path + ".tmp"
    try:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)     # make the rename itself durable
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except (OSError, RuntimeError) as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise CheckpointError(f"could not save the checkpoint {path}: {_os_reason(e)}") from None


def _describe_file(path):
    """What a file that torch.load(weights_only=True) refused looks like, for the error message."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(512)
    if size == 0:
        return "an empty file (0 bytes)"
    if head.startswith(b"PK\x03\x04"):
        if not zipfile.is_zipfile(path):
            return f"a truncated or damaged torch archive ({size} bytes)"
        with zipfile.ZipFile(path) as z:
            if any(n.endswith("data.pkl") for n in z.namelist()):
                return "a torch archive holding objects other than tensors (refused: weights_only loading)"
        return "a zip archive that is not a torch checkpoint"
    if head.startswith(b"\x93NUMPY"):
        return "a NumPy .npy file"
    if head.startswith(b"\x80"):
        return "a pickle file (refused: only torch.save archives of tensors are loaded)"
    try:
        head.decode("utf-8")
        return f"a text file ({size} bytes)"
    except UnicodeDecodeError:
        return f"not a torch.save file ({size} bytes)"


def _describe_loaded(ckpt):
    """None for a pretraining checkpoint (a dict with 'model' and 'config'), else what it is."""
    if not isinstance(ckpt, dict):
        return f"a {type(ckpt).__name__}, not a dict"
    if ckpt.get("task") == "detect":
        return ("a detection checkpoint (written by --task detect: CRISPDetector weights, no forecasting "
                "decoder; a detector is evaluated at the end of its --task detect run)")
    if "model" in ckpt and "config" in ckpt:
        return None
    if ckpt and all(torch.is_tensor(v) for v in ckpt.values()):
        return f"a bare state dict of {len(ckpt)} tensors, without the 'config' it was trained with"
    if "state_dict" in ckpt:
        return "an mmdet / torchvision-style checkpoint ('state_dict'; an image encoder goes to --img_ckpt)"
    return f"a dict with keys {sorted(map(str, ckpt))[:8]}"


def load_checkpoint(path, device="cpu", flag="--init"):
    """torch.load(weights_only=True) of a train.py pretraining checkpoint. CheckpointError, one line naming
    `flag`, the path, what the file is and what was expected, for a missing, empty, truncated or
    foreign file, a bare state dict or a detection checkpoint."""
    expected = "expected a pretraining checkpoint written by train.py (ckpt.pt: a dict with 'model' and 'config')"
    if not os.path.isfile(path):
        raise CheckpointError(f"{flag} {path}: no such file; {expected}")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception:                                    # torch raises EOFError, KeyError, RuntimeError, ...
        raise CheckpointError(f"{flag} {path}: {_describe_file(path)}; {expected}") from None
    what = _describe_loaded(ckpt)
    if what:
        raise CheckpointError(f"{flag} {path}: {what}; {expected}")
    return ckpt


def save_checkpoint(path, model, opt, step, cfg, tc, history=()):
    """Atomic and durable (atomic_save): a crash, a power loss or a full disk while saving leaves the
    previous checkpoint intact. Everything in it loads with torch.load(weights_only=True)."""
    state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
             "config": cfg.to_dict(), "train_config": asdict(tc), "history": list(history),
             "rng": {"torch": torch.get_rng_state(), "numpy": torch.from_numpy(np.random.get_state()[1].copy()),
                     "python": torch.tensor(random.getstate()[1], dtype=torch.int64)}}
    atomic_save(state, path)


def restore_rng(rng):
    torch.set_rng_state(rng["torch"])
    np.random.set_state(("MT19937", rng["numpy"].numpy().astype(np.uint32), 624, 0, 0.0))
    random.setstate((3, tuple(int(v) for v in rng["python"].tolist()), None))


def load_model(path, device="cpu"):
    ckpt = load_checkpoint(path, device)
    try:
        model = CRISP(CRISPConfig.from_dict(ckpt["config"])).to(device)
        model.load_state_dict(ckpt["model"])
    except (ValueError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"{path}: its weights do not fit its config ({_os_reason(e)})") from None
    return model, ckpt


def check_step_finite(loss, grad_norm, step, name, last_ckpt=None, log=None):
    """The NaN guard: DivergedError naming the step (also logged) unless the loss and the gradient norm
    are finite. Called before the optimizer step, so no non-finite value reaches the weights or a checkpoint."""
    if bool(torch.isfinite(loss) & torch.isfinite(grad_norm)):
        return
    kept = f"{last_ckpt[0]} (step {last_ckpt[1]}) is the last good checkpoint" if last_ckpt else \
        "no checkpoint was saved before it (--ckpt_every N saves every N steps)"
    msg = (f"[{name}] step {step}: non-finite loss {float(loss)} / gradient norm {float(grad_norm)}, "
           f"stopped before the optimizer step; {kept}; try a lower --lr or a longer --warmup")
    if log is not None:
        log(msg)
    raise DivergedError(msg)


def train(cfg, tc, pool, name, out_path, log=print):
    """Train one model on `pool` (anything indexable that yields samples) for tc.steps steps.

    The global batch of step s is batch_indices(len(pool), batch_size, seed, s); under torchrun
    each rank takes every world_size-th sample of it and DDP averages the gradients, so N ranks
    compute what one process computes (BatchNorm statistics included). With tc.resume the run
    continues from `out_path` (model, optimizer, step, RNG states; the data position is the step).
    Returns (model, train_seconds, history), history = per-step dicts of the loss terms.
    """
    rank, world, local_rank = dist_info()
    device = torch.device(f"cuda:{local_rank}" if tc.device == "cuda" and world > 1 else tc.device)
    if tc.batch_size % (world * tc.grad_accum):
        raise ValueError(f"batch_size {tc.batch_size} must be divisible by world_size * grad_accum = "
                         f"{world} * {tc.grad_accum}")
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
    start, history, last_ckpt = 0, [], None
    if tc.resume and not os.path.exists(out_path):    # validate_args: some checkpoint of the run exists
        log(f"[{name}] --resume: no checkpoint {out_path} yet (the run stopped before this model); from step 0")
    if tc.resume and os.path.exists(out_path):
        ckpt = load_checkpoint(out_path, device, flag="--resume")
        saved = ckpt["config"]
        diff = {k: (saved[k], v) for k, v in cfg.to_dict().items() if k in saved and saved[k] != v}
        if diff:
            raise CheckpointError(f"--resume {out_path}: saved with another config (checkpoint vs now: {diff}); "
                                  f"use the run's flags or another --out_dir")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start, history = ckpt["step"], list(ckpt["history"])
        restore_rng(ckpt["rng"])
        last_ckpt = (out_path, start)
        log(f"[{name}] resumed from {out_path} at step {start}")
    ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if device.type == "cuda" else None) \
        if world > 1 else model
    if start == 0:
        log(f"[{name}] {param_count(model) / 1e6:.2f} M parameters, {tc.steps} steps x batch {tc.batch_size}"
            f"{f' on {world} ranks' if world > 1 else ''}")
    model.train()
    amp = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda" and tc.bf16)
    t0 = time.time()
    stop = min(tc.steps, tc.stop_at) if tc.stop_at else tc.steps
    # micro-batches in step order; workers only prefetch them, so the order stays a function of the step
    micro_batches = [idx[m::tc.grad_accum] for step in range(start, stop)
                     for idx in [batch_indices(len(pool), tc.batch_size, tc.seed, step)[rank::world]]
                     for m in range(tc.grad_accum)]
    # its own generator: creating the iterator must not advance the global RNG (exact resume)
    loader = iter(torch.utils.data.DataLoader(pool, batch_sampler=micro_batches, collate_fn=TrainCollate(model),
                                              num_workers=tc.workers, generator=torch.Generator()))
    for step in range(start, stop):
        lr = lr_at(step, tc)
        for group in opt.param_groups:
            group["lr"] = lr
        terms = {}
        for micro in range(tc.grad_accum):
            batch = to_device(next(loader), device)
            sync = micro == tc.grad_accum - 1 or world == 1
            with amp, (ddp.no_sync() if not sync else contextlib.nullcontext()):
                out = ddp(batch)
                (out["loss"] / tc.grad_accum).backward()
            for k, v in out.items():
                terms[k] = terms.get(k, 0.0) + v.detach() / tc.grad_accum
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        check_step_finite(terms["loss"], grad_norm, step, name, last_ckpt, log)     # the NaN guard
        opt.step()
        opt.zero_grad(set_to_none=True)
        if world > 1:                                  # log the global-batch mean
            vals = torch.stack(list(terms.values()))
            dist.all_reduce(vals)
            terms = dict(zip(terms, (vals / world).unbind()))
        terms = {k: float(v) for k, v in terms.items()}
        history.append(terms)
        if step % tc.log_every == 0 or step == tc.steps - 1:
            el = time.time() - t0
            ms = 1000 * el / (step - start + 1)
            named = " ".join(f"{k} {v:.3f}" for k, v in terms.items() if k != "loss")
            log(f"[{name}] step {step:4d} | loss {terms['loss']:.4f} | {named} | lr {lr:.2e} | "
                f"{ms:.0f} ms/step | eta {ms * (tc.steps - step - 1) / 1000:.0f} s")
        if tc.ckpt_every and (step + 1) % tc.ckpt_every == 0 and rank == 0:
            save_checkpoint(out_path, model, opt, step + 1, cfg, tc, history)
            last_ckpt = (out_path, step + 1)
    train_s = time.time() - t0
    if rank == 0 and stop > start:
        save_checkpoint(out_path, model, opt, stop, cfg, tc, history)
        log(f"[{name}] trained {stop - start} steps in {train_s:.1f} s -> {out_path}")
    return model, train_s, history


def _fork_child(queue, name, fn, threads):
    """Forked worker of fork_map: runs fn(log) with `threads` threads; log lines and the result go to the
    parent through the queue."""
    try:
        torch.set_num_threads(threads)
        result = fn(lambda msg: queue.put(("log", name, msg)))
        # plain pickle bytes: the queue's pickler would pass tensors as file descriptors of shared
        # memory, which die with this process before the parent reads them
        queue.put(("done", name, pickle.dumps(result)))
    except BaseException as e:                             # noqa: BLE001 -- re-raised by the parent
        import traceback
        try:
            pickle.dumps(e)
        except Exception:                                  # noqa: BLE001
            e = None
        queue.put(("error", name, (e, traceback.format_exc())))


def fork_map(tasks, procs, log=print):
    """Run tasks [(name, fn)] with fn(log) -> picklable result, `procs` at a time in forked
    processes with the threads split among them -> {name: result}. Forked children share the rendered
    pools copy-on-write; each task is a pure function of its seeds, as in one process. The one-line
    errors of a run (CheckpointError, DivergedError, SystemExit) are re-raised in the parent."""
    import multiprocessing as mp
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    threads = max(1, torch.get_num_threads() // procs)
    log(f"running {len(tasks)} jobs {procs} at a time in forked processes, {threads} thread(s) each")
    todo, running, results = list(tasks), {}, {}
    while todo or running:
        while todo and len(running) < procs:
            name, fn = todo.pop(0)
            running[name] = ctx.Process(target=_fork_child, args=(queue, name, fn, threads))
            running[name].start()
        kind, name, payload = queue.get()
        if kind == "log":
            log(payload)
            continue
        running.pop(name).join()
        if kind == "error":
            for p in running.values():
                p.terminate()
            exc, tb = payload
            if isinstance(exc, (CheckpointError, DivergedError, SystemExit)):
                raise exc                                  # the one-line errors of a run, as in one process
            raise RuntimeError(f"job {name} failed in its process:\n{tb}")
        results[name] = pickle.loads(payload)
    return results


def fork_list_map(fn, items, procs, name="job"):
    """[fn(x) for x in items], the items dealt round-robin to `procs` forked processes (fork_map):
    the same list, in the same order."""
    procs = max(1, min(procs, len(items)))
    if procs == 1:
        return [fn(x) for x in items]
    parts = [items[k::procs] for k in range(procs)]
    done = fork_map([(f"{name} {k}", lambda lg, p=p: [fn(x) for x in p]) for k, p in enumerate(parts)],
                    procs, log=lambda *_: None)
    out = [None] * len(items)
    for k in range(procs):
        out[k::procs] = done[f"{name} {k}"]
    return out


def cpu_procs(tc, n_jobs):
    """How many jobs run side by side: tc.procs, else 2 on a CPU with >= 2 threads in one process."""
    procs = tc.procs or (2 if tc.device == "cpu" and dist_info()[1] == 1 and torch.get_num_threads() >= 2 else 1)
    return max(1, min(procs, n_jobs))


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
    the known future ego motion and render it along the same query rays with occupancy_to_points."""
    occ_shape = (cfg.occ_bins, cfg.bev_h, cfg.bev_w)
    out = []
    for b, pts in enumerate(batch["lidar_points"]):
        per = []
        for tau in range(1, n_future + 1):
            cur_to_fut = torch.linalg.inv(fut_to_cur(batch, tau)[b])
            moved = pts[0] @ cur_to_fut[:3, :3].T + cur_to_fut[:3, 3]
            vol = points_to_occupancy(moved, cfg.pc_range, occ_shape)
            o = batch["lidar_origin"][b, tau]
            per.append(occupancy_to_points(vol, o, pts[tau] - o, cfg.pc_range)[0])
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


# --------------------------------------------------------------------------- entry points

# --------------------------------------------------------------------------- detection finetuning (detect.py's head)

def _without_lidar(batch):
    """The detector's inputs: LiDAR and future poses are dropped, so finetuning and evaluation provably
    never see them."""
    return {k: v for k, v in batch.items() if k not in ("lidar_points", "lidar_origin", "fut_cur_to_prev")}


def train_detector(cfg, tc, pool, val_pool, init="", label_fraction=1.0, log=print, backbone_lr_mult=1.0,
                   name=None, class_names=CLASSES):
    """Finetune CRISPDetector for tc.steps steps (AdamW, tc.lr with train.py's warm-up + cosine schedule,
    tc.weight_decay, tc.grad_clip, tc.batch_size), then evaluate on val_pool.

    label_fraction f: only the first round(f * len(pool)) scenes are labelled and used, so smaller
    fractions are subsets of larger ones; the step count is the same for every f. Batches come from
    batch_indices over the labelled subset, and the model is built after torch.manual_seed(tc.seed), so a
    run is deterministic and scratch / pretrained runs share the head's initialisation.
    init: a pretraining checkpoint ("" = scratch). backbone_lr_mult: lr multiplier of the backbone
    parameters (the new head always gets 1). pool / val_pool: anything indexable by int that yields
    samples (a list of rendered scenes, a dataset). class_names: the label set (data.CLASSES).
    Single process, fp32 (no DDP / autocast).
    Returns (model, result) with result = dict(task, metrics (evaluate_detections), label_fraction, init,
    labelled_scenes, steps, backbone_lr_mult, train_seconds, load)."""
    if not 0 < label_fraction <= 1:
        raise ValueError(f"label_fraction: expected 0 < f <= 1, got {label_fraction}")
    n_lab = max(1, round(label_fraction * len(pool)))                  # scenes 0 .. n_lab - 1 are labelled
    name = name or f"detect {'pretrained' if init else 'scratch'} f={label_fraction:g}"
    device = torch.device(tc.device)
    torch.manual_seed(tc.seed)
    model = CRISPDetector(cfg, class_names=class_names)
    load = None
    if init:
        load = model.load_pretrained(init)
        load.pop("loaded_keys")
        log(f"[{name}] loaded {load['loaded']} backbone tensors from {init}; skipped {load['skipped_decoder']} "
            f"decoder and {load['skipped_other']} other tensors"
            + (f"; input settings differ: {load['input_differences']}" if load["input_differences"] else ""))
    model.to(device)
    groups = [{"params": list(model.crisp.parameters()), "lr_mult": backbone_lr_mult},
              {"params": list(model.head.parameters()), "lr_mult": 1.0}]
    opt = torch.optim.AdamW(groups, lr=tc.lr, weight_decay=tc.weight_decay)
    log(f"[{name}] {param_count(model) / 1e6:.2f} M parameters, {tc.steps} steps x batch {tc.batch_size} "
        f"on {n_lab}/{len(pool)} labelled scenes, backbone lr x {backbone_lr_mult:g}")
    model.train()
    t0 = time.time()
    for step in range(tc.steps):
        f = lr_at(step, tc) / tc.lr
        for g in opt.param_groups:
            g["lr"] = tc.lr * g["lr_mult"] * f
        idx = batch_indices(n_lab, tc.batch_size, tc.seed, step)
        terms = {}
        for micro in range(tc.grad_accum):
            batch = to_device(_without_lidar(collate([pool[i] for i in idx[micro::tc.grad_accum]])), device)
            out = model.loss(batch)
            (out["loss"] / tc.grad_accum).backward()
            for k, v in out.items():
                terms[k] = terms.get(k, 0.0) + float(v.detach()) / tc.grad_accum
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if step % tc.log_every == 0 or step == tc.steps - 1:
            ms = 1000 * (time.time() - t0) / (step + 1)
            log(f"[{name}] step {step:4d} | loss {terms['loss']:.4f} | hm {terms['hm']:.3f} reg {terms['reg']:.3f} "
                f"(vel {terms['reg_vel']:.3f}) attr {terms['attr']:.3f} | lr {tc.lr * f:.2e} | {ms:.0f} ms/step")
    train_s = time.time() - t0
    metrics = evaluate_detector(model, val_pool, cfg, log, batch_size=tc.batch_size, class_names=class_names)
    return model, {"task": "detect", "metrics": metrics, "label_fraction": label_fraction, "init": init or None,
                   "labelled_scenes": n_lab, "steps": tc.steps, "backbone_lr_mult": backbone_lr_mult,
                   "train_seconds": train_s, "load": load}


@torch.no_grad()
def predict_detections(model, val_pool, batch_size=4, score_thresh=0.05, top_k=100):
    """Decode the detector on held-out scenes (score >= score_thresh, at most top_k per scene).
    Returns (preds, gts, extras): per scene the decoded dict, the GT dict (boxes, labels and the
    evaluation fields the samples carry) and dict(sample_token, ego_to_global) where the samples have them."""
    model.eval()
    device = next(model.parameters()).device
    preds, gts, extras = [], [], []
    for s in range(0, len(val_pool), batch_size):
        batch = _without_lidar(collate([val_pool[i] for i in range(s, min(s + batch_size, len(val_pool)))]))
        preds += [{k: v.cpu() for k, v in p.items()} for p in model.predict(to_device(batch, device), score_thresh, top_k)]
        for b in range(len(batch["boxes"])):
            gts.append({k: batch[k][b] for k in ("boxes", "labels", "attributes", "num_pts", "velocity_valid",
                                                 "bike_racks") if k in batch})
            extras.append({k: batch[k][b] for k in ("sample_token", "ego_to_global") if k in batch})
    model.train()
    return preds, gts, extras


def evaluate_detector(model, val_pool, cfg, log=print, batch_size=4, score_thresh=0.05, top_k=100,
                      class_names=CLASSES):
    """predict_detections on held-out scenes, scored by detect.evaluate_detections (the official nuScenes
    metrics); logs a summary line and returns the metrics dict."""
    t0 = time.time()
    preds, gts, _ = predict_detections(model, val_pool, batch_size, score_thresh, top_k)
    m = evaluate_detections(preds, gts, class_names=class_names)
    log(f"evaluated detection on {len(val_pool)} held-out scenes in {time.time() - t0:.1f} s: mAP {m['mAP']:.4f} "
        f"mATE {m['mATE']:.3f} mASE {m['mASE']:.3f} mAOE {m['mAOE']:.3f} mAVE {m['mAVE']:.3f} mAAE {m['mAAE']:.3f} "
        f"NDS {m['NDS']:.4f} (without attributes {m['NDS_without_attr']:.4f})")
    return m


def label_efficiency(cfg, tc, pool, val_pool, ckpt, log=print, fractions=(0.25, 0.5, 1.0), backbone_lr_mult=1.0,
                     class_names=CLASSES):
    """Scratch vs CRISP-pretrained initialisation at each label fraction, tc.steps steps each (same seed,
    same batches, same head initialisation). backbone_lr_mult applies to the pretrained runs only (a
    randomly initialised backbone has nothing to preserve; scratch always uses 1). Prints the table and
    returns dict(task, init, steps, backbone_lr_mult, fractions, rows {f: {scratch: ..., pretrained: ...}})."""
    rows = {}
    for f in fractions:
        rows[f] = {}
        for init_name, init, mult in (("scratch", "", 1.0), ("pretrained", ckpt, backbone_lr_mult)):
            _, r = train_detector(cfg, tc, pool, val_pool, init, f, log, mult, class_names=class_names)
            m = r["metrics"]
            rows[f][init_name] = {k: m[k] for k in ("mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "NDS")}
            rows[f][init_name]["labelled_scenes"] = r["labelled_scenes"]
    head = f"{'labels':>14s} | {'scratch mAP':>11s} {'mAVE':>6s} {'NDS':>6s} | {'CRISP mAP':>11s} {'mAVE':>6s} {'NDS':>6s}"
    log(f"Label efficiency: {tc.steps} finetuning steps x batch {tc.batch_size} each, {len(val_pool)} held-out "
        f"scenes; CRISP = init from {ckpt}, backbone lr x {backbone_lr_mult:g}")
    log(head)
    log("-" * len(head))
    for f, r in rows.items():
        s, p = r["scratch"], r["pretrained"]
        log(f"{f:>5g} ({s['labelled_scenes']:3d} sc) | {s['mAP']:11.4f} {s['mAVE']:6.3f} {s['NDS']:6.4f} | "
            f"{p['mAP']:11.4f} {p['mAVE']:6.3f} {p['NDS']:6.4f}")
    return {"task": "detect_label_efficiency", "init": ckpt, "steps": tc.steps, "backbone_lr_mult": backbone_lr_mult,
            "fractions": list(fractions), "rows": {str(f): r for f, r in rows.items()}}


def run_detect(cfg, tc, log, t_start):
    """--task detect: finetune CRISPDetector (detect.py) from scratch or from --init (backbone only, the
    decoder is dropped; LiDAR is never read), evaluate on the held-out scenes, write results.json.
    With --eval_only, --init is a detector checkpoint (ckpt_detect.pt): evaluate it only, and with
    --data nuscenes also write its predictions as a nuScenes submission (nuscenes_submission.json)."""
    if tc.data == "nuscenes":
        from nuscenes_data import NUSCENES_CLASSES as names
    else:
        names = CLASSES
    if tc.eval_only:
        return eval_detector_only(tc, names, log, t_start)
    pool = make_pool(cfg, tc.seed, tc.train_scenes, log, tc, "train")
    val_pool = make_pool(cfg, tc.val_seed, tc.val_scenes, log, tc, "val")
    if tc.label_efficiency:
        if not tc.init:
            raise SystemExit("--label_efficiency needs --init CKPT (a pretraining checkpoint)")
        out = label_efficiency(cfg, tc, pool, val_pool, tc.init, log, backbone_lr_mult=tc.backbone_lr_mult,
                               class_names=names)
    else:
        model, out = train_detector(cfg, tc, pool, val_pool, tc.init, tc.label_fraction, log,
                                    tc.backbone_lr_mult, class_names=names)
        path = os.path.join(tc.out_dir, "ckpt_detect.pt")
        atomic_save({"model": model.state_dict(), "config": cfg.to_dict(), "train_config": asdict(tc),
                     "task": "detect", "class_names": list(names)}, path)
        log(f"detector -> {path}")
    out.update(config=cfg.to_dict(), train_config=asdict(tc), val_seed=tc.val_seed, val_scenes=len(val_pool),
               total_seconds=time.time() - t_start)
    with open(os.path.join(tc.out_dir, "results.json"), "w") as f:
        json.dump(out, f, indent=1)
    log(f"total time {time.time() - t_start:.1f} s -> {os.path.join(tc.out_dir, 'results.json')}")


def eval_detector_only(tc, names, log, t_start):
    """--task detect --eval_only --init ckpt_detect.pt: score the detector on the held-out scenes; with
    --data nuscenes also write nuscenes_submission.json (global frame, keyed by sample token), which the
    official devkit scores as it is (its DetectionEval also needs every sample of the split present)."""
    if not tc.init:
        raise SystemExit("--task detect --eval_only needs --init CKPT (a ckpt_detect.pt)")
    expected = "--task detect --eval_only expects a detector checkpoint (ckpt_detect.pt written by --task detect)"
    try:
        ckpt = torch.load(tc.init, map_location="cpu", weights_only=True)
    except Exception:                                    # torch raises EOFError, KeyError, RuntimeError, ...
        raise CheckpointError(f"--init {tc.init}: {_describe_file(tc.init)}; {expected}") from None
    if not isinstance(ckpt, dict) or ckpt.get("task") != "detect":
        what = _describe_loaded(ckpt) or "a pretraining checkpoint"
        raise CheckpointError(f"--init {tc.init}: {what}; {expected}")
    cfg = CRISPConfig.from_dict(ckpt["config"])
    names = tuple(ckpt.get("class_names", names))
    model = CRISPDetector(cfg, class_names=names)
    model.load_state_dict(ckpt["model"])
    model.to(torch.device(tc.device))
    val_pool = make_pool(cfg, tc.val_seed, tc.val_scenes, log, tc, "val")
    t0 = time.time()
    preds, gts, extras = predict_detections(model, val_pool, tc.batch_size)
    metrics = evaluate_detections(preds, gts, class_names=names)
    log(f"evaluated detection on {len(val_pool)} held-out scenes in {time.time() - t0:.1f} s: mAP {metrics['mAP']:.4f} "
        f"NDS {metrics['NDS']:.4f} mATE {metrics['mATE']:.3f} mASE {metrics['mASE']:.3f} mAOE {metrics['mAOE']:.3f} "
        f"mAVE {metrics['mAVE']:.3f} mAAE {metrics['mAAE']:.3f}")
    out = {"task": "detect_eval", "init": tc.init, "metrics": metrics, "config": cfg.to_dict(),
           "train_config": asdict(tc), "val_scenes": len(val_pool), "total_seconds": time.time() - t_start}
    if tc.data == "nuscenes":
        meta = {"use_camera": True, "use_lidar": False, "use_radar": bool(cfg.use_radar), "use_map": False,
                "use_external": False}
        sub = nuscenes_submission(preds, [e["sample_token"] for e in extras], [e["ego_to_global"] for e in extras],
                                  names, meta)
        path = os.path.join(tc.out_dir, "nuscenes_submission.json")
        with open(path, "w") as f:
            json.dump(sub, f)
        out["submission"] = path
        log(f"nuScenes submission ({len(sub['results'])} samples) -> {path}")
    with open(os.path.join(tc.out_dir, "results.json"), "w") as f:
        json.dump(out, f, indent=1)
    log(f"total time {time.time() - t_start:.1f} s -> {os.path.join(tc.out_dir, 'results.json')}")


# --------------------------------------------------------------------------- ablation tables

# The paper's ablation tables (Sec. 4.4), row name -> CRISPConfig switches on top of the preset. Rows run
# in order; the paired differences compare each row with the one above it.
ABLATION_TABLES = {
    "component": {      # Table "ablation_main": cumulative
        "ViDAR (camera-only)": dict(modality="camera", rendering="latent", radar_prime=False, temporal_gate=False),
        "+ radar-enhanced TSA": dict(rendering="latent", ego_aware=False, calibrate=False),
        "+ multimodal feature rendering": dict(ego_aware=False, calibrate=False),
        "+ enhanced radar encoder": dict(),
    },
    "radar_encoder": {  # Table "ablation_radar_encoder": cumulative, the rest of CRISP as is
        "PointPillars": dict(ego_aware=False, calibrate=False),
        "+ ego-motion awareness": dict(calibrate=False),
        "+ residual spatial calibration": dict(),
    },
    "tsa": {            # Table "ablation_tsa": cumulative
        "standard TSA": dict(radar_prime=False, temporal_gate=False),
        "+ gated radar conditioning": dict(temporal_gate=False),
        "+ temporal gating": dict(),
    },
    "rendering": {      # Table "ablation_rendering": alternatives for the fusion in multimodal rendering
        "adaptive scalar weight": dict(fusion="scalar"),
        "full gating": dict(fusion="full"),
        "innovation gating": dict(),
    },
    "history": {        # the history horizons of Table "pc_forecasting" (frames 0.5 s apart)
        "0 s": dict(history=0),
        "1 s": dict(history=2),
        "3 s": dict(history=6),
    },
}
ABLATION_ROWS = ABLATION_TABLES["component"]
CAMERA_ONLY = ABLATION_ROWS["ViDAR (camera-only)"]
# --table on the tiny preset: a smaller per-row budget so that one table fits ~15 min of 2 CPU cores. lr 6e-3
# since issue 14's sweep (README): at TrainConfig's 1e-3 these short runs are undertrained, and the tables
# measured at 1e-3 (README, reproduced with --lr 1e-3) partly differ from those at 6e-3
TABLE_TRAIN = dict(steps=100, warmup=10, lr=6e-3, train_scenes=120, det_steps=40, out_dir="out/ablation")
TABLE_HORIZONS = (1.0, 2.0, 3.0)                     # the paper's CD / AEE columns, s


def mean_std(values):
    """Mean and sample standard deviation (ddof 1; 0 for a single value) of a list of numbers."""
    v = np.asarray(values, np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def bootstrap_interval(stat, n_seeds, n_scenes, n_boot=1000, seed=0, level=0.95, procs=1):
    """Percentile bootstrap interval of stat(seed_idx, scene_idx) (a number, or an array of numbers:
    one interval each): each resample draws n_seeds training seeds and n_scenes validation scenes with
    replacement (numpy default_rng(seed): deterministic). procs > 1 evaluates the same resamples in
    forked processes (for a costly stat): the same interval."""
    rng = np.random.default_rng(seed)
    draws = [(rng.integers(n_seeds, size=n_seeds), rng.integers(n_scenes, size=n_scenes)) for _ in range(n_boot)]
    vals = np.array(fork_list_map(lambda d: stat(*d), draws, procs, "bootstrap"))
    lo, hi = np.quantile(vals, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return (float(lo), float(hi)) if vals.ndim == 1 else (lo, hi)


def paired_difference(a, b, n_boot=2000, seed=0, level=0.95):
    """Paired difference b - a of two rows' per-scene metrics a, b (n_seeds, n_scenes) (same seeds, same
    scenes): (mean, lo, hi), the interval from bootstrap_interval over seeds and scenes jointly."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    if d.ndim != 2:
        raise ValueError(f"paired_difference: expected (n_seeds, n_scenes) arrays, got shape {d.shape}")
    return (float(d.mean()),) + bootstrap_interval(lambda si, ni: d[np.ix_(si, ni)].mean(), *d.shape, n_boot,
                                                   seed, level)


DET_COLUMNS = ("mAP", "NDS", "mAVE")


def detection_difference(preds_a, preds_b, gts, class_names, n_boot=200, seed=0, level=0.95, procs=1):
    """Paired differences b - a of the detection columns (mAP, NDS, mAVE are not means over scenes, so
    they are recomputed on every resample of seeds and scenes). preds_a / preds_b: per seed, a list of
    per-scene predictions; gts: per-scene ground truth. -> {metric: (difference on all scenes, lo, hi)}.
    A seed drawn twice in a resample is evaluated once; procs: see bootstrap_interval."""
    from detect import evaluate_detections

    def metrics(preds, ni):
        m = evaluate_detections([preds[i] for i in ni], [gts[i] for i in ni], class_names=class_names)
        return np.array([m[k] for k in DET_COLUMNS])

    def stat(si, ni):
        diff = {s: metrics(preds_b[s], ni) - metrics(preds_a[s], ni) for s in set(int(s) for s in si)}
        return np.mean([diff[int(s)] for s in si], 0)
    full = stat(range(len(preds_a)), range(len(gts)))
    lo, hi = bootstrap_interval(stat, len(preds_a), len(gts), n_boot, seed, level, procs)
    return {k: (float(full[j]), float(lo[j]), float(hi[j])) for j, k in enumerate(DET_COLUMNS)}


def with_history(sample, h):
    """The sample with only its last h + 1 input frames (h history frames); the oldest kept frame's
    hist_cur_to_prev becomes the identity, as for a sample rendered with history h."""
    T = sample["images"].shape[0]
    if not 0 <= h < T:
        raise ValueError(f"with_history: expected 0 <= h < {T} input frames, got {h}")
    out = dict(sample)
    for k in ("images", "lidar2img", "ego_state"):
        out[k] = sample[k][T - h - 1:]
    out["radar"] = sample["radar"][T - h - 1:]
    hc = sample["hist_cur_to_prev"][T - h - 1:].clone()
    hc[0] = torch.eye(4)
    out["hist_cur_to_prev"] = hc
    return out


class HistoryView(torch.utils.data.Dataset):
    """A pool whose samples keep only h history frames (with_history), for the history table."""

    def __init__(self, pool, h):
        self.pool, self.h = pool, h

    def __len__(self):
        return len(self.pool)

    def __getitem__(self, i):
        return with_history(self.pool[i], self.h)


def _det_metrics(metrics):
    """The detection columns of the ablation tables from evaluate_detector's result."""
    return {k: float(metrics[k]) for k in ("mAP", "NDS", "mAVE", "mATE", "mASE", "mAOE")}


def _row_key(cfg, tc, seed, render_history):
    """Everything a row's numbers depend on: rows with the same key (in any table) are trained once."""
    keys = ("steps", "batch_size", "lr", "weight_decay", "warmup", "grad_clip", "grad_accum", "train_scenes",
            "val_scenes", "val_seed", "epochs", "img_ckpt", "data", "dataroot", "version", "val_scene_list",
            "det_steps", "backbone_lr_mult", "pretrain_interval", "detect_interval", "lidar_sweeps")
    blob = json.dumps({"cfg": cfg.to_dict(), "tc": {k: getattr(tc, k) for k in keys}, "seed": seed,
                       "base_seed": tc.seed, "render_history": render_history}, sort_keys=True)
    import hashlib
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def run_row(cfg, tc, seed, pool, val_pool, det_pool, det_fraction, name, row_dir, log, class_names):
    """Pretrain one row with training seed `seed`, evaluate its forecasts per scene, finetune its backbone
    for detection on the first det_fraction of det_pool and evaluate. Cached in row_dir."""
    path = os.path.join(row_dir, "row.json")
    if os.path.exists(path):
        log(f"[{name} seed {seed}] cached: {path}")
        with open(path) as f:
            res = json.load(f)
        return res, torch.load(os.path.join(row_dir, "det_preds.pt"), weights_only=True)   # preds, gts
    os.makedirs(row_dir, exist_ok=True)
    t0, c0 = time.time(), time.process_time()
    ckpt = os.path.join(row_dir, "ckpt.pt")
    model, train_s, _ = train(cfg, replace(tc, seed=seed), pool, f"{name} s{seed}", ckpt, log)
    t1 = time.time()
    fc, _ = evaluate({name: model}, val_pool, cfg, log=log)
    del model
    t2 = time.time()
    det_steps = tc.det_steps or (math.ceil(tc.epochs * len(pool) / tc.batch_size) if tc.epochs > 0 else tc.steps)
    tc_det = replace(tc, seed=seed, steps=det_steps, warmup=max(1, min(tc.warmup, det_steps // 5)), epochs=0.0)
    det, r = train_detector(cfg, tc_det, det_pool, val_pool, ckpt, det_fraction, log, tc.backbone_lr_mult,
                            name=f"{name} s{seed} detect", class_names=class_names)
    preds, gts, _ = predict_detections(det, val_pool, tc.batch_size)
    res = {"seed": seed, "cd": fc[name]["cd"], "aee": fc[name]["aee"], "cd_per_scene": fc[name]["cd_per_scene"],
           "aee_per_scene": fc[name]["aee_per_scene"], "static": fc["static"]["cd"],
           **_det_metrics(r["metrics"]), "labelled_scenes": r["labelled_scenes"], "detect_steps": det_steps,
           "pretrain_seconds": train_s, "eval_seconds": t2 - t1, "detect_seconds": time.time() - t2,
           "row_seconds": time.time() - t0, "row_cpu_seconds": time.process_time() - c0}
    torch.save({"preds": preds, "gts": gts}, os.path.join(row_dir, "det_preds.pt"))
    with open(path, "w") as f:
        json.dump(res, f)
    return res, {"preds": preds, "gts": gts}


def run_table(cfg, tc, log, t_start):
    """--table NAME: every row of ABLATION_TABLES[NAME] x --seeds training seeds, same data and budget;
    prints the paper's columns (mean +- std over seeds) and each row's paired difference from the row
    above with a 95% bootstrap interval over validation scenes and seeds; writes ablation_<NAME>.json."""
    if tc.table not in ABLATION_TABLES:
        raise SystemExit(f"--table: expected one of {sorted(ABLATION_TABLES)}, got {tc.table!r}")
    if tc.seeds < 1 or dist_info()[1] > 1:
        raise SystemExit("--table needs --seeds >= 1 and runs in one process (no torchrun)")
    if tc.data == "nuscenes":
        from nuscenes_data import NUSCENES_CLASSES as class_names
    else:
        from data import CLASSES as class_names
    rows = ABLATION_TABLES[tc.table]
    horizons = [0.5 * (k + 1) for k in range(cfg.n_future_eval)]
    cols = [horizons.index(h) for h in TABLE_HORIZONS if h in horizons]
    # one rendering for every row, with the rows' data settings (they must agree), at the largest history
    # of the table, sliced per row
    row_cfgs = [replace(cfg, **sw) for sw in rows.values()]
    mixed = [f for f in DATA_FIELDS if f != "history" and len({json.dumps(getattr(c, f)) for c in row_cfgs}) > 1]
    if mixed:
        raise SystemExit(f"--table {tc.table}: its rows must share the data settings {mixed} (only history may "
                         f"differ: the rows are trained and scored on one rendering)")
    render_h = max(c.history for c in row_cfgs)
    base = replace(cfg, **{**{f: getattr(row_cfgs[0], f) for f in DATA_FIELDS}, "history": render_h})
    pool = make_pool(base, tc.seed, tc.train_scenes, log, tc, "train")
    val_pool = make_pool(base, tc.val_seed, tc.val_scenes, log, tc, "val")
    # detection finetuning on a fixed 1/4 of the labels: synthetic, the first 1/4 of the pool's scenes;
    # nuScenes, every --detect_interval-th train sample (the ablation preset: 4), all of them labelled
    det_pool, det_fraction = pool, 0.25
    if tc.data == "nuscenes":
        det_pool, det_fraction = make_pool(base, tc.seed, tc.train_scenes, log, replace(tc, task="detect"), "train"), 1.0
    seeds = [tc.seed + k for k in range(tc.seeds)]
    jobs = {}                                            # (name, seed) -> the arguments of run_row
    for name, sw in rows.items():
        row_cfg = replace(cfg, **sw)
        tr, va, de = pool, val_pool, det_pool
        if row_cfg.history != render_h:
            tr, va, de = (HistoryView(p, row_cfg.history) for p in (pool, val_pool, det_pool))
        for s in seeds:
            d = os.path.join(tc.out_dir, "rows", _row_key(row_cfg, tc, s, render_h))
            jobs[name, s] = (row_cfg, tc, s, tr, va, de, det_fraction, name, d)
    todo = [k for k, a in jobs.items() if not os.path.exists(os.path.join(a[-1], "row.json"))]
    procs = cpu_procs(tc, len(todo))
    if procs > 1 and tc.device == "cpu":                 # rows side by side, 1 thread each; results cached
        def task(a):
            return lambda lg: run_row(*a, lg, class_names) and None
        fork_map([(f"{k[0]} s{k[1]}", task(jobs[k])) for k in todo], procs, log)
    out_rows, preds = {}, {}
    for name, sw in rows.items():
        per_seed, preds[name] = [], []
        for s in seeds:
            res, p = run_row(*jobs[name, s], log, class_names)
            per_seed.append(res)
            preds[name].append(p["preds"])
            gts = p["gts"]                               # the same held-out scenes for every row
        out_rows[name] = {"switches": sw, "seeds": per_seed}
    # mean +- std over seeds, and the paired difference from the previous row
    names = list(rows)
    for j, name in enumerate(names):
        r = out_rows[name]
        per = r["seeds"]
        summ = {}
        for k in cols:
            summ[f"CD@{horizons[k]:g}s"] = mean_std([p["cd"][k] for p in per])
            summ[f"AEE@{horizons[k]:g}s"] = mean_std([p["aee"][k] for p in per])
        for m in ("mAP", "NDS", "mAVE"):
            summ[m] = mean_std([p[m] for p in per])
        r["mean_std"] = summ
        if j == 0:
            continue
        prev = out_rows[names[j - 1]]["seeds"]
        diff = {}
        for k in cols:
            for metric in ("cd", "aee"):
                a = np.array([p[f"{metric}_per_scene"][k] for p in prev])
                b = np.array([p[f"{metric}_per_scene"][k] for p in per])
                diff[f"{metric.upper()}@{horizons[k]:g}s"] = paired_difference(a, b, seed=j)
        diff.update(detection_difference(preds[names[j - 1]], preds[name], gts, class_names, tc.det_boot, seed=j,
                                         procs=cpu_procs(tc, 2)))
        r["diff_vs_previous"] = diff
    print_ablation_table(tc.table, out_rows, cols, horizons, log)
    out = {"table": tc.table, "horizons_s": [horizons[k] for k in cols], "rows": out_rows, "seeds": seeds,
           "static_cd": out_rows[names[0]]["seeds"][0]["static"], "config": cfg.to_dict(),
           "train_config": asdict(tc), "val_seed": tc.val_seed, "val_scenes": len(val_pool),
           "train_scenes": len(pool), "total_seconds": time.time() - t_start,
           "interval": "95% percentile bootstrap over validation scenes and training seeds, paired"}
    path = os.path.join(tc.out_dir, f"ablation_{tc.table}.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    log(f"total time {time.time() - t_start:.1f} s -> {path}")
    return out


def print_ablation_table(name, rows, cols, horizons, log=print):
    """Mean +- std over seeds (mAP, NDS in %), then each row minus the row above with its 95% interval;
    `*` marks an interval that excludes 0 (a resolved effect)."""
    keys = [f"CD@{horizons[k]:g}s" for k in cols] + [f"AEE@{horizons[k]:g}s" for k in cols] + ["mAP", "NDS", "mAVE"]
    scale = {"mAP": 100, "NDS": 100}
    n = len(next(iter(rows.values()))["seeds"])
    log(f"Ablation '{name}': mean +- std over {n} seed(s); CD m^2, AEE m (lower is better), mAP / NDS % "
        f"(higher), mAVE m/s (lower)")
    head = f"{'variant':<32s}" + "".join(f"{k:>15s}" for k in keys)
    log(head)
    log("-" * len(head))
    for row, r in rows.items():
        log(f"{row:<32s}" + "".join(f"{r['mean_std'][k][0] * scale.get(k, 1):8.3f}"
                                    f"+-{r['mean_std'][k][1] * scale.get(k, 1):5.3f}" for k in keys))
    log("Paired difference from the row above, [95% interval]; * = interval excludes 0")
    log(f"{'variant':<32s}" + "".join(f"{k:>27s}" for k in keys))
    for row, r in rows.items():
        if "diff_vs_previous" not in r:
            continue
        cells = []
        for k in keys:
            d, lo, hi = (v * scale.get(k, 1) for v in r["diff_vs_previous"][k])
            cells.append(f"{d:+8.3f} [{lo:+7.3f},{hi:+7.3f}]{'*' if lo > 0 or hi < 0 else ' '}")
        log(f"{row:<32s}" + "".join(cells))


def main(argv=None):
    preset, over, tc = parse_args(argv)
    try:
        cfg = CRISPConfig.preset(preset, **over)
    except ValueError as e:                              # CRISPConfig's own checks (w_tau, modality, ...)
        raise SystemExit(str(e)) from None
    cfg, notes = validate_args(tc, cfg, over)
    rank, world, local_rank = dist_info()
    if world > 1:
        dist.init_process_group("nccl" if tc.device == "cuda" else "gloo")
        if tc.device == "cuda":
            torch.cuda.set_device(local_rank)
    os.makedirs(tc.out_dir, exist_ok=True)
    log_file = open(os.path.join(tc.out_dir, "log.txt"), "a") if rank == 0 else None

    def log(msg):                                       # rank 0 logs and saves, line by line
        if rank == 0:
            print(msg, flush=True)
            log_file.write(msg + "\n")
            log_file.flush()                            # a killed run keeps its log

    t_start = time.time()
    if tc.task not in ("pretrain", "detect"):
        raise SystemExit(f"--task: expected pretrain or detect, got {tc.task!r}")
    if tc.task == "detect":
        if world > 1:
            raise SystemExit("--task detect runs in one process (no torchrun)")
        log(f"config ({preset}): {json.dumps(cfg.to_dict())}")
        log(f"train config: {json.dumps(asdict(tc))}")
        for note in notes:
            log(note)
        return run_detect(cfg, tc, log, t_start)
    if tc.table:
        log(f"config ({preset}): {json.dumps(cfg.to_dict())}")
        log(f"train config: {json.dumps(asdict(tc))}")
        for note in notes:
            log(note)
        return run_table(cfg, tc, log, t_start)
    if tc.eval_only:
        if not tc.init:
            raise SystemExit("--eval_only needs --init CKPT")
        model, _ = load_model(tc.init, tc.device)
        ignored = {k: v for k, v in over.items() if getattr(model.cfg, k) != v}
        log(f"--eval_only: the model config is the checkpoint's ({tc.init})"
            + ("; ignored model flags (flag vs checkpoint): " if ignored else "")
            + ", ".join(f"--{k} {v} vs {getattr(model.cfg, k)}" for k, v in ignored.items())
            + (f"; the --{preset} preset's model settings are ignored" if preset != "tiny" else ""))
        cfg = model.cfg
        models = {"CRISP" if cfg.use_radar else "camera-only": model}
        cam_path = os.path.join(os.path.dirname(tc.init), "ckpt_camera.pt")
        if cfg.use_radar and os.path.exists(cam_path) and os.path.abspath(cam_path) != os.path.abspath(tc.init):
            models["camera-only"] = load_model(cam_path, tc.device)[0]
        train_s = None
    log(f"config ({preset}): {json.dumps(cfg.to_dict())}")
    log(f"train config: {json.dumps(asdict(tc))}")
    for note in notes:
        log(note)
    horizons = [0.5 * (k + 1) for k in range(cfg.n_future_eval)]

    if not tc.eval_only:
        pool = make_pool(cfg, tc.seed, tc.train_scenes, log, tc, "train")
        rows = {"CRISP": {}, "camera-only": CAMERA_ONLY} if tc.camera_baseline else {"CRISP": {}}
        jobs = []
        for i, (name, row) in enumerate(rows.items()):
            fname = "ckpt.pt" if name in ("CRISP", "+ enhanced radar encoder") else \
                "ckpt_camera.pt" if name in ("camera-only", "ViDAR (camera-only)") else f"ckpt_row{i + 1}.pt"
            jobs.append((name, row, os.path.join(tc.out_dir, fname)))
        models, train_s = train_models(cfg, tc, pool, jobs, log)
        if tc.stop_at and tc.stop_at < tc.steps:
            log(f"stopped at step {tc.stop_at} (--stop_at); continue with --resume true")
            models = {}

    if rank == 0 and models and tc.evaluate:
        val_pool = make_pool(cfg, tc.val_seed, tc.val_scenes, log, tc, "val")
        t_eval = time.time()
        res, example = evaluate(models, val_pool, cfg, log=log, procs=cpu_procs(tc, 2))
        what = f"scenes (seed {tc.val_seed})" if tc.data == "synthetic" else f"nuScenes {tc.version} keyframes"
        log(f"evaluated {len(val_pool)} held-out {what} in {time.time() - t_eval:.1f} s")
        print_table(res, horizons, log, title="Forecasting on held-out scenes (CD m^2, AEE m; lower is better)")
        out = {"horizons_s": horizons, "methods": res, "config": cfg.to_dict(), "train_config": asdict(tc),
               "train_seconds": train_s, "total_seconds": time.time() - t_start,
               "val_seed": tc.val_seed, "val_scenes": len(val_pool)}
        name = "results.json"
        with open(os.path.join(tc.out_dir, name), "w") as f:
            json.dump(out, f, indent=1)
        save_figure(example, horizons, os.path.join(tc.out_dir, "forecast.png"), cfg.pc_range, log)
        log(f"total time {time.time() - t_start:.1f} s -> {os.path.join(tc.out_dir, name)}")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    try:
        main()
    except (CheckpointError, DivergedError) as e:       # one line, exit status 1, no results written
        raise SystemExit(f"train.py: {e}") from None
