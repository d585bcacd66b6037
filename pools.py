"""The samples a run trains and evaluates on: the synthetic world of a model config, pools of synthetic or
nuScenes samples, the targets each sample keeps once built, the batch of a step.

    scene_config    a model config's synthetic world; its map grid is named here, once
    render          every sample of a SyntheticScenes, rendered once and cached in out_dir/scenes/<scene_key>.pt
    make_pool       n synthetic samples rendered once, or a split of nuScenes read lazily
    TrainCollate    collate + the model's sample-only training targets, built once per sample
    batch_indices   the global batch of a step, a pure function of (seed, step)
"""
import hashlib
import json
import os
import time
from dataclasses import asdict, replace
from types import SimpleNamespace

import numpy as np
import torch

from checkpoint import atomic_save
from crisp import CRISPConfig
from data import SceneConfig, SyntheticScenes, collate
from parallel import cpu_procs, dist_info, fork_list_map
from sources import from_stored, local_imports, set_aside, source_hash, to_stored

# the CRISPConfig fields that shape the data (scene_config, the nuScenes reader), not only the model
DATA_FIELDS = ("pc_range", "history", "n_future", "n_future_eval", "n_cam", "img_h", "img_w", "n_sweeps",
               "radar_doppler")


def scene_config(cfg: CRISPConfig, map_hw=None):
    """The synthetic world of a model config. Its map targets (map_masks) lie on map_hw, the map and occupancy
    grid of the downstream heads; by default the model's BEV grid (bev_h, bev_w)."""
    return SceneConfig(pc_range=tuple(cfg.pc_range), history=cfg.history,
                       n_future=max(cfg.n_future, cfg.n_future_eval), n_cam=cfg.n_cam,
                       img_hw=(cfg.img_h, cfg.img_w), n_sweeps=cfg.n_sweeps, radar_doppler=cfg.radar_doppler,
                       map_hw=tuple(map_hw) if map_hw is not None else (cfg.bev_h, cfg.bev_w))


# the files whose code the rendered samples depend on: data.py and the world it renders (world.py, roads.py,
# profiles.py, road_users.py, raycast.py, targets.py)
RENDER_SOURCES = local_imports("data.py")


def scene_key(ds):
    """Everything the samples of SyntheticScenes ds depend on: its seed, scene count and stride, its whole
    world config, the code that renders it (RENDER_SOURCES) and the numpy and torch versions."""
    blob = json.dumps({"code": source_hash(RENDER_SOURCES), "world": asdict(ds.cfg), "seed": ds.seed,
                       "n_scenes": ds.n_scenes, "stride": ds.stride, "numpy": np.__version__,
                       "torch": torch.__version__}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def read_scenes(path, ds):
    """The samples of ds cached at path; a file that is not ds's samples raises (weights_only loading refuses
    code and objects; a list of another length, or of other samples, is refused here)."""
    samples = from_stored(torch.load(path, map_location="cpu", weights_only=True))
    want = [ds.seed * 2 ** 32 + i for i in range(len(ds))]          # each sample's scene_seed
    if not (type(samples) is list and all(type(x) is dict for x in samples)
            and [x.get("scene_seed") for x in samples] == want):
        raise ValueError(f"expected the {len(ds)} samples of seed {ds.seed}, got {type(samples).__name__} "
                         f"of {len(samples) if isinstance(samples, (list, dict)) else '?'} entries")
    return samples


def render(ds, procs, out_dir, log, what):
    """Every sample of SyntheticScenes ds, in order: read from out_dir/scenes/<scene_key(ds)>.pt where a run
    rendered them before, else rendered in `procs` forked processes (numpy rendering is single-threaded) and
    written there (by rank 0). Reading runs no code: a damaged or foreign file (truncated, holding code or
    objects, other samples) is named in the log, set aside as *.damaged and rendered again. out_dir None: no
    cache. what: the samples, for the log."""
    path = os.path.join(out_dir, "scenes", scene_key(ds) + ".pt") if out_dir else None
    if path and os.path.exists(path):
        try:
            samples = read_scenes(path, ds)
            log(f"scenes: cached {path} ({what})")
            return samples
        except Exception as e:                           # UnpicklingError, EOFError, RuntimeError, ValueError, ...
            set_aside(path, [path], e, "scenes", log)
    t0 = time.time()
    samples = fork_list_map(ds.__getitem__, list(range(len(ds))), procs, "render")
    if path and dist_info()[0] == 0:                     # one writer: the ranks would share path.tmp
        atomic_save(to_stored(samples), path)
    log(f"scenes: rendered {what} in {time.time() - t0:.1f} s" + (f" -> {path}" if path else ""))
    return samples


def nuscenes_source(data, interval=1, lidar_sweeps=0):
    """What nuscenes_pool reads of a run: the data source (a DataConfig) and this pool's sampling, every
    interval-th train sample with lidar_sweeps LiDAR sweeps in its targets."""
    return SimpleNamespace(**asdict(data), pretrain_interval=interval, detect_interval=interval,
                           lidar_sweeps=lidar_sweeps)


def make_pool(cfg, seed, n, log=print, tc=None, split="train", interval=1, lidar_sweeps=0, maps=False):
    """Render `n` synthetic samples once (shared by every model trained in this run): one keyframe window
    from each of n independent scenes (SyntheticScenes stride 0: scene i at its (i mod 13)-th sample keyframe
    with the tiny config, so the pool cycles through the scenes' phases and stays as diverse as n worlds).
    tc: the program's config (tc.run: how many processes render, and out_dir: the rendered samples are cached
    in out_dir/scenes, see render; without tc nothing is cached; tc.data: with --data nuscenes the keyframes
    of the split instead, read lazily; val: at most n, evenly spaced; train: every `interval`-th, with
    lidar_sweeps LiDAR sweeps in the targets). maps=True: the samples carry map_masks on the model's BEV grid
    (pretraining and detection need none)."""
    if tc is not None and tc.data.data == "nuscenes":
        from nuscenes_splits import nuscenes_pool
        return nuscenes_pool(cfg, nuscenes_source(tc.data, interval, lidar_sweeps), split, n, log, interval,
                             maps=maps)
    if tc is not None and tc.data.data != "synthetic":
        raise ValueError(f"data: expected 'synthetic' or 'nuscenes', got {tc.data.data!r}")
    sc = scene_config(cfg)
    ds = SyntheticScenes(sc if maps else replace(sc, map_hw=None), seed=seed, n_scenes=n)
    return render(ds, cpu_procs(tc.run, n // 8) if tc is not None else 1, tc.run.out_dir if tc is not None else None,
                  log, f"{n} synthetic samples (one keyframe of each of {n} scenes, seed {seed})")


def to_device(batch, device):
    def move(x):
        if torch.is_tensor(x):
            return x.to(device, non_blocking=True)
        if isinstance(x, (list, tuple)):
            return type(x)(move(v) for v in x)
        if isinstance(x, dict):
            return {k: move(v) for k, v in x.items()}
        return x
    return move(batch)


class TrainCollate:
    """collate_fn + the model's sample-only training targets, built the first time a sample is drawn and kept
    in the sample (a pool of dicts keeps them for the run; worker processes and lazily read datasets rebuild
    them): work that depends on the sample alone (the pretraining's ray traversal, the stack's heat maps and
    occupancy masks) once per sample, not every step. The model names what its targets depend on
    (model.target_key()) and builds them (model.sample_targets(sample)); its loss reads batch["targets"]
    (one entry per sample) when batch["target_key"] is its key. Same values as building them in the step.
    The targets are built from the whole sample, before collate_fn drops what the model must not see."""

    def __init__(self, model, collate_fn=collate):
        self.model, self.collate_fn = model, collate_fn

    def __call__(self, samples):
        key = self.model.target_key()
        for s in samples:
            if s.get("_target_key") != key:
                s["_targets"], s["_target_key"] = self.model.sample_targets(s), key
        batch = self.collate_fn(samples)
        batch["target_key"] = key
        batch["targets"] = [s["_targets"] for s in samples]
        return batch


def batch_indices(n_pool, batch_size, seed, step):
    """The global batch of a step is a pure function of (seed, step): runs resume exactly."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.randint(n_pool, (batch_size,), generator=g).tolist()
