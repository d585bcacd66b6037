"""The nuScenes train / val splits and the data pools that train.py, finetune.py and downstream.py read.

Splits. `split_scenes(version, split)` gives the official scene names of nuscenes_splits.json (the
devkit's nuscenes/utils/splits.py lists: v1.0-trainval train 700 / val 150, v1.0-mini mini_train 8 /
mini_val 2); any other version needs a file of val scene names (one per line or whitespace-separated).
`nuscenes_pool` gives one split's samples of a nuscenes_data.NuScenesScenes reader.
"""
import json
import os
import time

import numpy as np
import torch

from nuscenes_data import CAMERAS, NuScenesScenes

SPLITS_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "nuscenes_splits.json")


def split_scenes(version, split, val_scene_list=""):
    """The scene names of `split` ("train" | "val") -> (set of names, or None meaning "every scene not in
    the val set", the val set). v1.0-trainval / v1.0-mini: the official lists of SPLITS_FILE, unless
    val_scene_list (a file of val scene names) is given; any other version needs val_scene_list."""
    if split not in ("train", "val"):
        raise ValueError(f"split: expected 'train' or 'val', got {split!r}")
    if val_scene_list:
        with open(val_scene_list) as fh:
            val = set(fh.read().split())
        if not val:
            raise ValueError(f"{val_scene_list}: expected val scene names, the file is empty")
        return (val if split == "val" else None), val
    with open(SPLITS_FILE) as fh:
        table = json.load(fh)
    if version not in table or version.startswith("_"):
        raise ValueError(f"nuScenes {version!r} has no official train/val scene list here (known: "
                         f"{[v for v in table if not v.startswith('_')]}); give a file of val scene names "
                         f"(--val_scene_list)")
    return set(table[version][split]), set(table[version]["val"])


# ----------------------------------------------------------------------------- the pools of train.py
_NUSCENES = {}


class SplitSamples(torch.utils.data.Subset):
    """Samples `indices` of a NuScenesScenes reader with `lidar_sweeps` LiDAR sweeps in the targets;
    split_sample_tokens: every sample token of the split's scenes in the data (the set a nuScenes
    submission must equal for the devkit's DetectionEval), whichever of them `indices` holds."""

    def __init__(self, dataset, indices, lidar_sweeps=0, split_sample_tokens=frozenset()):
        super().__init__(dataset, indices)
        self.lidar_sweeps, self.split_sample_tokens = lidar_sweeps, frozenset(split_sample_tokens)

    def __getitem__(self, i):
        return self.dataset.sample(self.indices[i], self.lidar_sweeps)

    def __getitems__(self, indices):
        return [self[i] for i in indices]


def _first_names(names, k=5):
    return ", ".join(names[:k]) + (", ..." if len(names) > k else "")


def nuscenes_pool(cfg, tc, split, n, log=print, interval=None, every_keyframe=False, maps=False):
    """train.py's data pool on nuScenes (cfg: a CRISPConfig, tc: pools.nuscenes_source(...)): the keyframes of one split,
    read lazily. Scenes: the official train / val lists for v1.0-trainval and v1.0-mini (nuscenes_splits.json),
    or --val_scene_list (val; train is every other scene), required for other versions. train: every
    `interval`-th sample (default --pretrain_interval; finetune.py passes --detect_interval), targets with
    --lidar_sweeps sweeps (ViDAR's training pipeline); val: at most n samples, evenly spaced, keyframe LiDAR
    alone (ViDAR's test pipeline).

    every_keyframe=False: samples with cfg.history real previous and max(n_future, n_future_eval) future
    keyframes (pretraining, forecasting). True: every keyframe of the split, history padded at a scene start
    and no future frames (NuScenesScenes' pad_history, n_future=0): the detection evaluation's index, which a
    nuScenes submission needs. maps=True: samples carry map_masks on the model's BEV grid (needs the map
    expansion files); pretraining and detection read no map.

    A scene of the data in neither official list (e.g. a custom scene in a v1.0-mini folder) is in neither
    pool; the log line names such scenes rather than refusing them: the official lists are authoritative for
    train / val membership (the devkit's evaluation, too, knows only the listed scenes), and --val_scene_list
    makes any scene a val scene."""
    if not tc.dataroot or cfg.n_cam != len(CAMERAS):
        raise ValueError(f"--data nuscenes needs --dataroot and n_cam {len(CAMERAS)} (got {tc.dataroot!r}, {cfg.n_cam})")
    t0 = time.time()
    if split not in ("train", "val"):
        raise ValueError(f"split: expected 'train' or 'val', got {split!r}")
    train_names, val = split_scenes(tc.version, "train", tc.val_scene_list)   # refuses unknown versions before reading
    names = val if split == "val" else train_names
    if min(tc.pretrain_interval, tc.detect_interval) < 1 or tc.lidar_sweeps < 0:
        raise ValueError(f"need pretrain_interval, detect_interval >= 1 and lidar_sweeps >= 0, got "
                         f"{tc.pretrain_interval}, {tc.detect_interval}, {tc.lidar_sweeps}")
    n_future = 0 if every_keyframe else max(cfg.n_future, cfg.n_future_eval)
    ds = _reader(cfg, tc, n_future, every_keyframe, maps)
    scene_name = {r["token"]: r["name"] for r in ds.db.t["scene"].values()}
    if tc.val_scene_list:
        _check_val_list(tc, val, set(scene_name.values()))

    def in_split(name):
        return name in names if names is not None else name not in val

    unlisted = sorted(nm for nm in scene_name.values() if nm not in val and train_names is not None
                      and nm not in train_names)                # in neither official list: in no pool
    split_tokens = {t for t, r in ds.db.t["sample"].items() if in_split(scene_name.get(r["scene_token"]))}
    idx = [i for i, s in enumerate(ds.index_scene) if in_split(s)]
    n_split = len(idx)
    if split == "val" and n < len(idx):
        idx = [idx[k] for k in np.linspace(0, len(idx) - 1, n).round().astype(int)]
    interval = tc.pretrain_interval if interval is None else interval
    if split == "train" and interval > 1:
        idx = idx[::interval]                           # fixed subset: every k-th sample in scene order
    dropped = (f"; {len(unlisted)} scene(s) of the data in neither official list, so in no pool: "
               f"{_first_names(unlisted)}") if unlisted else ""
    if not idx:
        need = "keyframes" if every_keyframe else f"keyframes with {cfg.history} history and {n_future} future frames"
        raise ValueError(f"nuScenes {tc.version}: the {split} split has no {need}{dropped}")
    kind = "every keyframe, history padded at a scene start, no future" if every_keyframe else \
        f"{cfg.history} history and {n_future} future keyframes each"
    of = "" if len(idx) == n_split else f"; {len(idx)} of {n_split}, evenly spaced" if split == "val" else \
        f"; {len(idx)} of {n_split}, one in {interval}"
    log(f"nuScenes {tc.version} {split}: {len(idx)} samples of {len({ds.index_scene[i] for i in idx})} scenes "
        f"({kind}{of}; {time.time() - t0:.1f} s to index){dropped}")
    return SplitSamples(ds, idx, tc.lidar_sweeps if split == "train" else 0, split_tokens)


def _reader(cfg, tc, n_future, every_keyframe, maps):
    """The NuScenesScenes reader of nuscenes_pool's arguments, built once: train and val share it."""
    key = (tc.dataroot, tc.version, cfg.history, n_future, every_keyframe, cfg.img_h, cfg.img_w, cfg.n_sweeps,
           cfg.img_backbone != "tiny" and cfg.img_style == "caffe", cfg.radar_doppler, cfg.bev_h, cfg.bev_w, maps)
    if key not in _NUSCENES:
        # caffe-style weights (FCOS3D) take BGR in 0..255 minus the mean, std 1 (mmdet's caffe img_norm_cfg)
        norm = dict(img_mean=(123.675 / 255, 116.28 / 255, 103.53 / 255), img_std=(1 / 255,) * 3, img_bgr=True) \
            if cfg.img_backbone != "tiny" and cfg.img_style == "caffe" else {}
        _NUSCENES[key] = NuScenesScenes(tc.dataroot, tc.version, history=cfg.history, n_future=n_future,
                                        img_hw=(cfg.img_h, cfg.img_w), n_sweeps=cfg.n_sweeps, pc_range=cfg.pc_range,
                                        radar_doppler=cfg.radar_doppler, pad_history=every_keyframe,
                                        map_hw=(cfg.bev_h, cfg.bev_w) if maps else None, **norm)
    return _NUSCENES[key]


def _check_val_list(tc, val, scenes):
    """Every scene of --val_scene_list (the set val) is one of the data's `scenes`: a typo would silently
    shrink the val split."""
    unknown = sorted(val - scenes)
    if unknown:
        raise ValueError(f"--val_scene_list {tc.val_scene_list}: {len(unknown)} scene(s) not in {tc.dataroot} "
                         f"{tc.version}: {_first_names(unknown)}")
