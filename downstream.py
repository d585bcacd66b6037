"""The downstream stack on the pretrained backbone: detection, tracking, map, motion, occupancy, planning.

    python downstream.py --tiny --init out/tiny/ckpt.pt       # finetune the stack (e2e.CRISPStack) from a
                                                              # pretraining checkpoint, evaluate, print the table
    python downstream.py --tiny                               # the same from scratch
    python downstream.py --tiny --table downstream            # the paper's Tables III-VIII in miniature: its four
                                                              # rows, camera-only / camera-radar x scratch /
                                                              # pretrained (ViDAR / CRISP), at 3 training seeds
    python downstream.py --ablation --data nuscenes --dataroot /data/nuscenes --table downstream   # at scale

The stack is finetuned with train.fit (AdamW, warm-up + cosine, the NaN guard) on the training pool, then
run through every held-out scene in time order (e2e.CRISPStack.infer: detect, track, then the heads on the
tracked agents) and scored with the official definitions (stack_eval.py): detection (nuScenes devkit), tracking
(devkit tracking_nips_2019), map IoU, motion, occupancy (UniAD), planning (UniAD's value at t; --plan_metric
stp3: ST-P3's mean up to t). The flags are StackRunConfig's (below) and CRISPConfig's.
--table downstream: the pretrained rows are ablate.py's rows (its config at the same preset, the same key in
the same cache, rows.py: out/ablation/rows), every row is finetuned with the same heads, budget and data at
each of --seeds training seeds, and the table shows mean +- std and the paired differences of the two
pretraining steps (ViDAR - camera-only scratch, CRISP - camera-radar scratch; their primary columns, one per
task, tested together with Holm-Bonferroni) and of radar (exploratory), each with the seed-and-scene t
interval (stats.seed_scene_interval) and a percentile bootstrap over held-out scenes and seeds jointly, every
metric recomputed on each resample. Under it: the trivial baselines per seed (constant-velocity motion and
occupancy on each row's own tracks, the ego-status MLP at the same budget, the map prior) and, for each
camera-radar row, whether each head beats its baseline. Results: out_dir/downstream[_table].json (per scene,
with the commit).
"""
import glob
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import torch

from ablate import TABLE_BUDGET, TableConfig
from checkpoint import (CheckpointError, atomic_save, atomic_write_json, load_checkpoint, run_main, save_checkpoint,
                        write_json)
from cli import ABLATION_RECIPE, PAPER_RECIPE, DataConfig, RunConfig, build, positive, setup_run, without
from cli import parse_args as parse_flags
from crisp import CRISPConfig
from data import SyntheticScenes
from e2e import CRISPStack, DownstreamConfig
from finetune import class_names_for, detector_collate
from heads.plan import EGO_SIZE, EgoStatusMLP, ego_template, plan_loss
from heads.track import tracking_submission
from parallel import cpu_procs, fork_map
from pools import TrainCollate, make_pool, nuscenes_source, render, scene_config
from rows import row_key, train_row
from sources import from_stored, local_imports, set_aside, source_hash, to_stored
from stack_eval import (ALPHA, COLUMNS, PRIMARY, baselines_on, frame_record, head_checks, map_prior, map_prior_metrics,
                        metrics_on, per_scene, summarise, tracking_classes)
from train import CAMERA_ONLY, fit, resume_from, with_epochs

@dataclass
class StackRunConfig:
    """downstream.py's flags besides CRISPConfig's."""
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    detect_interval: int = 1         # nuScenes: every k-th train sample
    init: str = ""                   # a pretraining checkpoint ("" = scratch); with --eval_only a ckpt_stack.pt
    eval_only: bool = False
    table: str = ""                  # "downstream": the rows of ROWS, pretrained as ablate.py's rows
    seeds: int = 1                   # every row is finetuned at training seeds --seed, --seed + 1, ...
    det_boot: int = 2000             # bootstrap resamples of the differences (every metric recomputed on each)
    plan_metric: str = "uniad"       # planning L2 / collision: "uniad" (value at t) | "stp3" (mean up to t)
    ckpt_every: int = 0              # also save each finetuning every N steps (0: at the end and on a signal)
    resume: bool = False             # continue each interrupted finetuning from its checkpoint in out_dir/rows

    def check(self, cfg, over=()):
        """Refuse flags that cannot work, before anything is trained or written -> (cfg, notes)."""
        self.run.check()
        cfg, notes = self.data.check(cfg, over, rig=not self.eval_only)   # --eval_only: the checkpoint's n_cam
        positive("detect_interval", self.detect_interval)
        positive("seeds", self.seeds)
        if self.det_boot < 2:
            raise SystemExit(f"--det_boot: expected >= 2 resamples, got {self.det_boot}")
        if self.table not in ("", "downstream"):
            raise SystemExit(f"--table: downstream.py has one table, 'downstream'; got {self.table!r}")
        if self.table and (self.init or self.eval_only):
            raise SystemExit("--table downstream finetunes its rows from ablate.py's pretrained rows: it takes no "
                             "--init or --eval_only (run one row for those)")
        if self.plan_metric not in ("uniad", "stp3"):
            raise SystemExit(f"--plan_metric: expected uniad (value at t) or stp3 (mean up to t), got "
                             f"{self.plan_metric!r}")
        if self.init and not os.path.isfile(self.init):
            raise SystemExit(f"--init {self.init}: no such file (expected a checkpoint written by train.py)")
        if self.eval_only and not self.init:
            raise SystemExit("downstream.py --eval_only needs --init CKPT (a ckpt_stack.pt written by downstream.py)")
        if self.init and not self.eval_only:
            load_checkpoint(self.init, flag="--init")   # a pretraining checkpoint, else a one-line error
        if self.ckpt_every < 0:
            raise SystemExit(f"--ckpt_every: expected >= 0 (0: save at the end and on a signal), got {self.ckpt_every}")
        if self.resume and self.eval_only:
            raise SystemExit("--resume continues an interrupted finetuning; --eval_only trains nothing")
        rows_dir = os.path.join(self.run.out_dir, "rows")     # --table: its pretrained rows resume on their own
        if self.resume and not self.table and not glob.glob(os.path.join(rows_dir, "*", "ckpt.pt")) + glob.glob(
                os.path.join(rows_dir, "*", "records.pt")):
            raise SystemExit(f"--resume: no finetuning checkpoint or finished row (rows/*/ckpt.pt, rows/*/records.pt) "
                             f"in {self.run.out_dir} to resume from; drop --resume to start a new run, or pass the "
                             f"--out_dir of the interrupted run")
        if self.eval_only:                              # the stack's own config: the model flags are not read
            ckpt = read_stack(self.init)
            cfg = CRISPConfig.from_dict(ckpt["config"])
            ignored = {k: v for k, v in over.items() if getattr(cfg, k) != v}
            if ignored:
                notes.append(f"--eval_only: the model config is the stack checkpoint's ({self.init}); ignored model "
                             "flags (flag vs checkpoint): " + ", ".join(f"--{k} {v} vs {getattr(cfg, k)}"
                                                                        for k, v in ignored.items()))
            stored = ckpt["downstream_config"]
            check_collision_grid(cfg.pc_range, tuple(stored.get("map_hw", stored.get("down_hw", (0, 0)))),
                                 f"--init {self.init}")
        else:
            check_collision_grid(cfg.pc_range, stack_config(cfg, self.data).map_hw,
                                 "--bev_h / --bev_w" if self.data.data == "nuscenes" else "--pc_range")
        return cfg, notes


def check_collision_grid(pc_range, hw, flags):
    """SystemExit unless planning's collision test can place the ego footprint on the map grid hw over
    pc_range (plan.ego_template: at least one cell centre inside EGO_SIZE), naming the flags that set the grid
    and the smallest grid from hw up that works (rows and columns are independent; cells no larger than the
    footprint, EGO_SIZE[1] m across y and EGO_SIZE[0] m along x, always work)."""
    def fits(h, w):
        try:
            ego_template(pc_range, (h, w))
            return True
        except ValueError:
            return False
    H, W = int(hw[0]), int(hw[1])
    if fits(H, W):
        return
    x0, y0, _, x1, y1, _ = pc_range
    cell = f"{(x1 - x0) / max(W, 1):.2f} x {(y1 - y0) / max(H, 1):.2f} m cells"
    # rows depend on H only, columns on W only: each searched with the other axis fine enough (10^4 cells)
    fine = 10 ** 4
    h_ok = next((h for h in range(max(H, 1), max(H, math.ceil((y1 - y0) / EGO_SIZE[1])) + 1) if fits(h, fine)), None)
    w_ok = next((w for w in range(max(W, 1), max(W, math.ceil((x1 - x0) / EGO_SIZE[0])) + 1) if fits(fine, w)), None)
    where = (f"the smallest grid from it up that works is {h_ok} x {w_ok}" if h_ok and w_ok else
             f"the ego footprint lies outside pc_range {pc_range}")
    raise SystemExit(f"{flags + ': ' if flags else ''}the {H} x {W} map grid over pc_range {pc_range} ({cell}) is too "
                     f"coarse for planning's collision test: UniAD's {EGO_SIZE[0]} x {EGO_SIZE[1]} m ego footprint "
                     f"covers no cell centre; {where}")


# Budget per preset (flags override). tiny: 300 finetuning steps x batch 4 at lr 2e-3 on 120 training scenes
# (ablate.py's tiny tables pretrain their rows on the same scenes), 3 training seeds, 8 held-out scenes of 18
# keyframes each, 100 bootstrap resamples (each recomputes every metric, tracking's too). The steps and the
# planning weight (e2e.DownstreamConfig.w_plan) were picked on the tuning seed 555 with its own held-out scenes
# (val seed 555), as were the tracker's scores (docs/downstream.md). paper / ablation: the recipe's
# --ckpt_every too.
STACK_RECIPE = dict(PAPER_RECIPE)
DOWNSTREAM_BUDGET = {"tiny": dict(steps=300, warmup=30, lr=2e-3, batch_size=4, train_scenes=120, val_scenes=8,
                                  seeds=3, det_boot=100, out_dir="out/downstream"),
                     "paper": dict(STACK_RECIPE, seeds=1, det_boot=100, out_dir="out/downstream_paper"),
                     "ablation": dict(without(ABLATION_RECIPE, "pretrain_interval"), seeds=1,
                                      det_boot=100, out_dir="out/downstream_ablation")}


def parse_args(argv=None):
    """-> (preset, model flags given, StackRunConfig): downstream.py's command line (cli.parse_args)."""
    return parse_flags(argv, StackRunConfig, DOWNSTREAM_BUDGET, "downstream.py", __doc__)


# rows of --table downstream, the paper's four (Tables III-VIII: modality x pretraining): the pretraining
# (ablate.py's row name; None = none) and the model switches (CAMERA_ONLY: no radar anywhere)
ROWS = {"C, scratch": (None, CAMERA_ONLY), "C, ViDAR": ("ViDAR (camera-only)", CAMERA_ONLY),
        "C+R, scratch": (None, {}), "C+R, CRISP": ("+ enhanced radar encoder", {})}
# the comparisons of pretraining, each at one modality: (without, with); their primary columns are tested
# together (Holm-Bonferroni, stack_eval.PRIMARY)
PRETRAINING_STEPS = (("C, scratch", "C, ViDAR"), ("C+R, scratch", "C+R, CRISP"))
RADAR_STEPS = (("C, scratch", "C+R, scratch"), ("C, ViDAR", "C+R, CRISP"))   # exploratory: radar, and the headline
# the paper's values in ROWS' order: UniAD (C), UniAD + ViDAR, UniAD-CRISP (C+R), UniAD-CRISP + CRISP; detection:
# BEVFormer's rows of Table III (BEVFormer, + ViDAR, BEVFormer-CRISP, + CRISP); percent where the paper prints
# percent. Planning: only the averages are printed.
PAPER = {"mAP": (41.5, 45.8, 49.8, 53.2), "NDS": (51.7, 54.8, 59.1, 61.3),
         "AMOTA": (35.9, 43.46, 44.6, 48.6), "AMOTP": (1.32, 1.25, 1.17, 1.12), "Recall": (0.48, 0.54, 0.56, 0.57),
         "lanes": (31.3, 35.2, 32.4, 35.4), "drivable": (69.1, 73.9, 69.8, 72.7),
         "divider": (25.7, 29.1, 26.7, 29.3), "crossing": (13.8, 17.1, 15.1, 16.6),
         "minADE": (0.71, 0.65, 0.54, 0.53), "minFDE": (1.02, 0.97, 0.87, 0.85), "MR": (0.151, 0.147, 0.139, 0.134),
         "EPA": (0.456, 0.513, 0.545, 0.571), "VPQ-n": (54.7, 58.1, 60.8, 62.7), "VPQ-f": (33.5, 37.8, 45.5, 47.5),
         "IoU-n": (63.4, 65.7, 67.7, 69.1), "IoU-f": (40.2, 42.6, 46.6, 48.0), "L2 avg": (1.03, 0.94, 0.85, 0.80),
         "Col avg": (0.31, 0.20, 0.20, 0.15)}

# --------------------------------------------------------------------------- data

def stack_config(cfg, data):
    """The stack's config for a model config and the run's data (a cli.DataConfig): the one place where the map
    and occupancy grid (map_hw) is set beside the BEV grid. Synthetic: DownstreamConfig's own grid (the world
    renders its map on any grid); nuScenes: the model's BEV grid, on which the reader rasterises the map."""
    return DownstreamConfig() if data.data == "synthetic" else DownstreamConfig(map_hw=(cfg.bev_h, cfg.bev_w))


def downstream_pools(cfg, tc, dc, log):
    """(train pool, held-out samples, scene groups). Synthetic: the training pool is ablate.py's pool (one
    keyframe of each of train_scenes scenes, seed --seed) with map_masks on dc.map_hw; held out: every
    keyframe (SyntheticScenes stride 1, one LiDAR frame, no future) of val_scenes scenes of --val_seed,
    groups[s] = scene s's sample indices in time order. Both rendered once, cached in out_dir/scenes
    (pools.render)."""
    data = tc.data
    if data.data == "nuscenes":                          # every val keyframe, each scene in time order
        from nuscenes_splits import nuscenes_pool
        if tuple(dc.map_hw) != (cfg.bev_h, cfg.bev_w):
            raise ValueError(f"map_hw {tuple(dc.map_hw)}: the nuScenes reader rasterises the map on the BEV grid "
                             f"{(cfg.bev_h, cfg.bev_w)} (stack_config)")
        pool = make_pool(cfg, tc.run.seed, data.train_scenes, log, tc, "train", interval=tc.detect_interval, maps=True)
        val = nuscenes_pool(cfg, nuscenes_source(data), "val", 10 ** 9, log, every_keyframe=True, maps=True)
        pos = {d: p for p, d in enumerate(val.indices)}  # reader index -> pool position
        groups = [[pos[i] for i in val.dataset.scene_samples(s) if i in pos] for s in range(val.dataset.n_scenes)]
        return pool, val, [g for g in groups if g]
    sc = scene_config(cfg, dc.map_hw)
    ds = SyntheticScenes(sc, seed=tc.run.seed, n_scenes=data.train_scenes)
    procs = cpu_procs(tc.run, data.train_scenes // 8)
    pool = render(ds, procs, tc.run.out_dir, log, f"{len(ds)} training samples (seed {tc.run.seed})")
    vds = SyntheticScenes(replace(sc, n_future=1), seed=data.val_seed, n_scenes=data.val_scenes, stride=1)
    groups = [vds.scene_samples(s) for s in range(data.val_scenes)]
    val = render(vds, procs, tc.run.out_dir, log, f"{len(vds)} held-out samples ({data.val_scenes} scenes x "
                 f"{len(groups[0])} keyframes, seed {data.val_seed})")
    return pool, val, groups


# --------------------------------------------------------------------------- finetuning and inference

def finetune_stack(cfg, tc, dc, pool, init, seed, name, log, ckpt=None):
    """CRISPStack finetuned for --steps steps (or --epochs) at training seed `seed` (init: a pretraining
    checkpoint or ""), as train.train pretrains: checkpointed to `ckpt` (checkpoint.save_checkpoint: model,
    optimizer, step, history, RNG states) every --ckpt_every steps, at the end and on SIGTERM / SIGINT;
    --resume continues from it (train.resume_from; the data position is the step), so a resumed finetuning
    equals an uninterrupted one. A damaged checkpoint is set aside as *.damaged and the finetuning starts over.
    -> (model, train seconds, history)."""
    torch.manual_seed(seed)
    model = CRISPStack(cfg, class_names_for(tc.data), dc)
    run = with_epochs(replace(tc.run, seed=seed), len(pool), name, log)
    opt = torch.optim.AdamW(model.parameters(), lr=run.lr, weight_decay=run.weight_decay)
    start, history = 0, []
    if ckpt and os.path.exists(ckpt) and not tc.resume:
        log(f"[{name}] {ckpt}: an interrupted finetuning's checkpoint, replaced (--resume continues it)")
    elif ckpt and tc.resume and not os.path.exists(ckpt):
        log(f"[{name}] --resume: no checkpoint {ckpt} (the run stopped before this finetuning); from step 0")
    elif ckpt and tc.resume:
        try:
            start, history = resume_from(ckpt, model, opt, cfg, next(model.parameters()).device, name, log)
        except CheckpointError as e:                     # the model may be half loaded: build it again
            log(f"[{name}] {e}: set aside as {ckpt}.damaged, the finetuning starts over")
            os.replace(ckpt, ckpt + ".damaged")
            return finetune_stack(cfg, replace(tc, resume=False), dc, pool, init, seed, name, log, ckpt)
    if init and not start:
        load = model.load_pretrained(init)
        log(f"[{name}] loaded {load['loaded']} backbone tensors from {init}")

    def save(step):
        return save_checkpoint(ckpt, model, opt, step, cfg, tc, history)
    train_s = fit(model, opt, pool, run, name, TrainCollate(model, detector_collate), loss_fn=model.loss, start=start,
                  history=history, save=save if ckpt else None, save_every=tc.ckpt_every,
                  saved=(ckpt, start) if start else None, log=log)
    return model, train_s, history


def train_ego_mlp(run, pool, seed, name, log):
    """The ego-status shortcut: plan.EgoStatusMLP on the current ego state and the command, same budget."""
    torch.manual_seed(seed)
    model = EgoStatusMLP()

    def loss(batch):
        return plan_loss(model(batch["ego_state"][:, -1], batch["command"]), batch["ego_future"],
                         batch["ego_future_valid"])
    run = with_epochs(replace(run, seed=seed), len(pool), name, log)
    opt = torch.optim.AdamW(model.parameters(), lr=run.lr, weight_decay=run.weight_decay)
    fit(model, opt, pool, run, name, detector_collate, loss_fn=loss, log=log)
    return model


@torch.no_grad()
def run_scenes(model, val, groups, dt, ego_mlp=None):
    """Every held-out scene in time order through model.infer with a fresh tracker per scene -> per scene a
    list of per-frame records (frame_record)."""
    model.eval()
    if ego_mlp is not None:
        ego_mlp.eval()
    pr, hw = model.cfg.pc_range, model.dc.map_hw
    out = []
    for g in groups:
        tracker, prev, recs = model.tracker(), None, []
        for n, i in enumerate(g):
            s = val[i]
            pose = s["ego_to_global"].double()
            cur_to_prev = torch.eye(4, dtype=torch.float64) if prev is None else torch.linalg.inv(prev) @ pose
            prev = pose
            o = model.infer(detector_collate([s]), tracker, cur_to_prev, dt, frame=int(s["frame_index"]))
            if ego_mlp is not None:
                o["ego_plan"] = ego_mlp(s["ego_state"][None, -1], s["command"][None])[0]
            recs.append(frame_record(o, s, pr, hw, dt, model.class_names, figure=not out and n == len(g) // 2))
        out.append(recs)
    return out


# --------------------------------------------------------------------------- one run, the table

def source_key(*parts):
    """Cache key of a finetuned row: the code downstream.py runs (every local import) and its settings."""
    blob = json.dumps([source_hash(local_imports("downstream.py")), *parts], sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


STACK_FORMAT = "crisp-stack-1"


def save_stack(model, path):
    atomic_save({"format": STACK_FORMAT, "model": model.state_dict(), "config": model.cfg.to_dict(),
                 "downstream_config": asdict(model.dc), "class_names": list(model.class_names)}, path)


def read_stack(path):
    """The dict save_stack wrote at path (weights_only loading), else a SystemExit naming it."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                               # not a torch file, truncated, ...
        raise SystemExit(f"--init {path}: expected a stack checkpoint written by downstream.py, could not read it "
                         f"({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != STACK_FORMAT:
        raise SystemExit(f"--init {path}: expected a stack checkpoint written by downstream.py (format "
                         f"{STACK_FORMAT!r}), got {type(ckpt).__name__} with format {ckpt.get('format') if isinstance(ckpt, dict) else None!r}")
    return ckpt


def load_stack(path, log=print):
    """A CRISPStack saved by save_stack (downstream.py writes out_dir/ckpt_stack.pt). Its stored DownstreamConfig
    is read field by field: a stored field this code lacks is named in the log and ignored (a stack saved with
    the grid's earlier name down_hw reads it as map_hw)."""
    ckpt = read_stack(path)
    stored = dict(ckpt["downstream_config"])
    if "down_hw" in stored and "map_hw" not in stored:
        stored["map_hw"] = stored.pop("down_hw")
    known = {f.name for f in fields(DownstreamConfig)}
    if set(stored) - known:
        log(f"--init {path}: ignored stored stack settings {sorted(set(stored) - known)} (not read by this code)")
    dc = DownstreamConfig(**{k: tuple(v) if k == "map_hw" else v for k, v in stored.items() if k in known})
    model = CRISPStack(CRISPConfig.from_dict(ckpt["config"]), ckpt["class_names"], dc)
    model.load_state_dict(ckpt["model"])
    return model


def run_one(cfg, tc, dc, pool, val, groups, init, seed, name, log, with_ego_mlp=False, save_path=None):
    """Finetune + run the held-out scenes (cached under out_dir/rows/<key>) -> per-scene records;
    save_path: also write the finetuned stack there (save_stack). The finetuning's checkpoint lives beside the
    records (rows/<key>/ckpt.pt: a resumed run finds it by the same key) until the records are written. The
    ego-status MLP (a few seconds) is not checkpointed: a resumed row trains it again, from its seed."""
    run = {k: v for k, v in asdict(tc.run).items() if k not in ("procs", "out_dir", "log_every", "seed")}
    key = source_key(cfg.to_dict(), run, asdict(tc.data), tc.detect_interval, asdict(dc), init and file_sha(init),
                     seed, with_ego_mlp)
    path = os.path.join(tc.run.out_dir, "rows", key, "records.pt")
    if os.path.exists(path) and (save_path is None or os.path.exists(save_path)):
        recs = read_records(path, name, log)
        if recs is not None:
            log(f"[{name}] cached: {path}")
            return recs
    ckpt = os.path.join(os.path.dirname(path), "ckpt.pt")
    model = finetune_stack(cfg, tc, dc, pool, init, seed, name, log, ckpt)[0]
    if save_path:
        save_stack(model, save_path)
        log(f"[{name}] stack -> {save_path}")
    ego = train_ego_mlp(tc.run, pool, seed, f"{name} ego-MLP", log) if with_ego_mlp else None
    t0 = time.time()
    recs = run_scenes(model, val, groups, 0.5, ego)
    log(f"[{name}] ran {len(groups)} held-out scenes in {time.time() - t0:.1f} s")
    atomic_save(to_stored(recs), path)
    if os.path.exists(ckpt):                             # the row is finished: its records are its cache
        os.remove(ckpt)
    return recs


def read_records(path, name, log):
    """The per-scene records run_one cached at path, or None: a damaged or foreign file (truncated, holding
    code or objects other than data: refused by weights_only loading, not per-scene lists of frame dicts) is
    named in the log with its row, set aside as *.damaged and recomputed."""
    try:
        recs = torch.load(path, map_location="cpu", weights_only=True)
        if not (isinstance(recs, list) and all(isinstance(g, list) and all(isinstance(r, dict) for r in g)
                                               for g in recs)):
            raise ValueError(f"expected per-scene lists of frame records, got {type(recs).__name__}")
        return from_stored(recs)
    except Exception as e:                               # RuntimeError, UnpicklingError, EOFError, ValueError, ...
        set_aside(path, [path], e, name, log)
        return None


def table_config(tc, preset):
    """The config of the pretrained rows of --table downstream: ablate.py's TableConfig at the same preset (its
    budget, its label fraction: the rows' key is the one ablate.py computes) with this run's data source,
    device and seed."""
    source = {k: getattr(tc.data, k) for k in ("data", "dataroot", "version", "val_scene_list")}
    return build(TableConfig, {**TABLE_BUDGET[preset], **source, "device": tc.run.device, "seed": tc.run.seed})


def pretrained_rows(cfg, tc, preset, pool, seeds, log):
    """The pretraining checkpoints of the table's rows, trained by (and shared with) ablate.py: ablate.py's
    config (table_config), pool and key -> {(row, seed): ckpt path or ""}. `pool`: the stack's training pool,
    which on synthetic data is the table's (map masks aside) when it has the table's scenes."""
    tab = table_config(tc, preset)
    if tab.data.data != "synthetic" or tab.data.train_scenes != tc.data.train_scenes:
        pool = make_pool(cfg, tab.run.seed, tab.data.train_scenes, log, tab, "train",
                         interval=tab.pre.pretrain_interval, lidar_sweeps=tab.pre.lidar_sweeps)
    rows_dir = os.path.join(tab.run.out_dir, "rows")
    jobs, ckpts = [], {}
    for row, (pre, sw) in ROWS.items():
        for s in seeds:
            if pre is None:
                ckpts[row, s] = ""
                continue
            row_cfg = replace(cfg, **sw)
            d = os.path.join(rows_dir, row_key(row_cfg, tab, s, cfg.history))
            ckpt = ckpts[row, s] = os.path.join(d, "ckpt.pt")
            os.makedirs(d, exist_ok=True)
            jobs.append((f"pretrain {pre} s{s}", lambda lg, c=row_cfg, s=s, p=ckpt, n=pre:
                         train_row(c, tab, s, pool, f"{n} s{s}", p, lg) and None))
    run_jobs(jobs, tc, log)                              # a finished checkpoint resumes with 0 steps to go
    return ckpts


def run_jobs(tasks, tc, log):
    """[(name, fn(log))] -> {name: result}: side by side in forked processes on a CPU (parallel.fork_map),
    one job or a GPU in this process."""
    return fork_map(tasks, cpu_procs(tc.run, len(tasks)) if tc.run.device == "cpu" else 1, log)


def file_sha(path):
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def paper_direction(a, b, k, better):
    """'better' / 'worse' / 'equal': the paper's row b vs row a on column k (None: not printed)."""
    names = list(ROWS)
    if k not in PAPER or a not in names or b not in names:
        return None
    d = PAPER[k][names.index(b)] - PAPER[k][names.index(a)]
    return "equal" if d == 0 else "better" if d * better > 0 else "worse"


def print_table(summary, rows, baselines, checks, plan_metric, log=print):
    """The table per task (mean +- std over seeds), each difference under its row, then the baselines and
    the checks that every camera-radar head beats its trivial baseline."""
    better = {c[1]: c[2] for c in COLUMNS}
    for task in dict.fromkeys(c[0] for c in COLUMNS):
        cols = [c[1] for c in COLUMNS if c[0] == task]
        log(f"\n{task}" + (f" ({'UniAD: value at t' if plan_metric == 'uniad' else 'ST-P3: mean up to t'})"
                           if task == "plan" else ""))
        log(f"{'':24s}" + "".join(f"{k + ('*' if k in PRIMARY else ''):>18s}" for k in cols))
        for r in rows:
            ms = summary[r]["mean_std"]
            log(f"{r:24s}" + "".join(f"{'absent':>18s}" if ms[k] is None else f"{ms[k][0]:>10.3f} +- {ms[k][1]:<5.3f}"
                                     for k in cols))
            for a, diff in summary[r].get("diff", {}).items():
                cells = []
                for k in cols:
                    e = diff.get(k)
                    p = paper_direction(a, r, k, better[k])
                    iv = "" if e is None or e["lo"] is None else f"[{e['lo']:+.1f},{e['hi']:+.1f}]"
                    cells.append(f"{'n/a':>18s}" if e is None else
                                 f"{e['mean']:+7.2f}{iv}{'!' if e['resolved'] else ' '}{(p or ' ')[0]}".rjust(18))
                log(f"{'  - ' + a[:18]:24s}" + "".join(cells))
    log(f"\n* primary column (one per task). Differences: mean over seeds [95% seed-and-scene t interval]; ! = "
        f"resolved: a primary column of a pretraining step whose Holm-adjusted p <= {ALPHA} (Holm over every "
        "primary test of the pretraining steps); last letter: the paper's direction of the same step (b better, "
        "w worse, e equal). The joint bootstrap interval is in the JSON.")
    for r, per_seed in baselines.items():
        log(f"baselines on {r}'s tracks (mean over seeds): " + ", ".join(
            f"{k} {np.mean([b[k] for b in per_seed]):.3f}" if all(b[k] is not None for b in per_seed)
            else f"{k} absent" for k in per_seed[0]))
    for r, cs in checks.items():
        log(f"\n{r}: does each head beat its trivial baseline? (per seed: head vs baseline)")
        for c in cs:
            vals = ", ".join("absent" if h is None or b is None else f"{h:.3f} vs {b:.3f}"
                             for h, b in zip(c["head"], c["baseline"]))
            log(f"  {'yes' if c['passed'] else 'NO ':3s}  {c['check']:48s} {sum(c['holds'])}/{len(c['holds'])} seeds: "
                f"{vals}")


def save_figure(fig_rec, path, pc_range, title, log=print):
    """The map and the occupancy prediction beside the ground truth, and the plan and the agents' best
    modes, on one frame of a held-out scene (x forward = right, y left = up)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib not installed: skipped the figure (pip install matplotlib)")
        return
    ext = (pc_range[0], pc_range[3], pc_range[1], pc_range[4])
    colours = np.array([[0.85, 0.85, 0.85], [0.95, 0.6, 0.1], [0.2, 0.5, 0.9], [0.1, 0.1, 0.1]])   # drivable..contour

    def paint(masks):
        img = np.ones(masks.shape[1:] + (3,))
        for c in range(len(masks)):
            img[masks[c].numpy().astype(bool)] = colours[c]
        return img

    def occ_img(occ):                                     # later frames lighter; instance ids by hue
        img = np.ones(occ.shape[1:] + (3,))
        for f in reversed(range(len(occ))):
            on = occ[f].numpy() >= 0
            hue = plt.cm.tab20((occ[f].numpy()[on] % 20) / 20)[:, :3]
            img[on] = hue * (1 - 0.15 * f) + 0.15 * f
        return img
    fig, ax = plt.subplots(2, 3, figsize=(11, 7.5))
    panels = [(paint(fig_rec["map_gt"]), "map, ground truth"), (paint(fig_rec["map"]), "map, predicted"),
              (occ_img(fig_rec["occ_gt"]), "occupancy 0-2 s, ground truth"),
              (occ_img(fig_rec["occ"]), "occupancy 0-2 s, predicted")]
    for a, (img, name) in zip([ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1]], panels):
        a.imshow(img, origin="lower", extent=ext)
        a.set_title(name)
    a = ax[0, 2]
    a.imshow(paint(fig_rec["map_gt"]), origin="lower", extent=ext, alpha=0.5)
    ok = fig_rec["plan_valid"].numpy()
    a.plot(*fig_rec["plan_gt"].numpy()[ok].T, "g.-", label="ego, ground truth")
    a.plot(*fig_rec["plan"].numpy().T, "r.-", label="ego, planned")
    for tr, sc in zip(fig_rec["traj"], fig_rec["scores"]):
        a.plot(*tr[int(sc.argmax())].numpy().T, "b-", lw=0.8)
    a.set_xlim(ext[0], ext[1])
    a.set_ylim(ext[2], ext[3])
    a.set_title("plan (3 s) and each track's best mode (6 s)")
    a.legend(loc="lower right", fontsize=7)
    ax[1, 2].axis("off")
    ax[1, 2].text(0, 0.5, "map: drivable (grey), divider (orange),\ncrossing (blue), contour (black)\n"
                  "occupancy: one colour per instance,\nlater frames lighter", fontsize=9)
    for a in ax.flat[:5]:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    log(f"figure -> {path}")


def eval_only(tc, log, t_start):
    """--eval_only --init ckpt_stack.pt: the saved stack on the held-out scenes; the metrics, and a nuScenes
    tracking submission (out_dir/tracking_results.json) when the samples carry sample tokens."""
    model = load_stack(tc.init, log)
    cfg, dc, names = model.cfg, model.dc, model.class_names
    _, val, groups = downstream_pools(cfg, replace(tc, data=replace(tc.data, train_scenes=1)), dc, log)
    recs = run_scenes(model, val, groups, 0.5)
    m = metrics_on(recs, tc.plan_metric, names)
    log("eval_only: " + ", ".join(f"{k} {v:.3f}" if v is not None else f"{k} absent" for k, v in m.items()))
    out = {"metrics": m, "per_scene": per_scene(recs, tc.plan_metric, names), "init": tc.init,
           "plan_metric": tc.plan_metric, "val_scenes": len(groups)}
    if all("sample_token" in r["meta"] for sc in recs for r in sc):
        sub = tracking_submission([[r["track"][0] for r in sc] for sc in recs],
                                  [[r["meta"]["sample_token"] for r in sc] for sc in recs],
                                  [[r["track"][1]["ego_to_global"] for r in sc] for sc in recs],
                                  tracking_classes(names)[0],
                                  {"use_camera": True, "use_lidar": False, "use_radar": cfg.modality != "camera",
                                   "use_map": False, "use_external": False})
        path = os.path.join(tc.run.out_dir, "tracking_results.json")
        atomic_write_json(sub, path)
        log(f"nuScenes tracking submission -> {path}")
    write_json(out, os.path.join(tc.run.out_dir, "downstream_eval.json"), log, t_start)
    return out


def run_rows(cfg, tc, dc, preset, pool, val, groups, log):
    """Every row x seed finetuned and run on the held-out scenes -> (rows, seeds, {(row, seed): records}).
    --table downstream: the rows of ROWS on ablate.py's pretrained rows; else one row from --init (or scratch),
    whose first seed's stack is kept as out_dir/ckpt_stack.pt for --eval_only."""
    seeds = [tc.run.seed + k for k in range(tc.seeds)]
    if tc.table == "downstream":
        rows = list(ROWS)
        ckpts = pretrained_rows(cfg, tc, preset, pool, seeds, log)
        jobs = {(r, s): (replace(cfg, **ROWS[r][1]), ckpts[r, s]) for r in rows for s in seeds}
    else:
        rows = ["pretrained" if tc.init else "scratch"]
        jobs = {(rows[0], s): (cfg, tc.init) for s in seeds}
    save = None if tc.table else os.path.join(tc.run.out_dir, "ckpt_stack.pt")
    tasks = [(f"{r} s{s}", lambda lg, r=r, s=s: run_one(jobs[r, s][0], tc, dc, pool, val, groups, jobs[r, s][1], s,
                                                         f"{r} s{s}", lg, with_ego_mlp=True,
                                                         save_path=save if s == seeds[0] else None))
             for r, s in jobs]
    done = run_jobs(tasks, tc, log)
    return rows, seeds, {(r, s): done[f"{r} s{s}"] for r, s in jobs}


def row_has_radar(cfg, tc, row):
    """Whether a row of this run reads radar (the rows whose heads must beat their trivial baselines)."""
    return replace(cfg, **ROWS[row][1]).modality != "camera" if tc.table else cfg.modality != "camera"


def prior_baseline(pool, val, groups, log):
    """The map prior (stack_eval.map_prior: the training rasters' per-cell frequency at 0.5) on the held-out
    frames -> {map prior <class>: IoU}. Synthetic data only: on nuScenes it would read every training sample."""
    if not isinstance(pool, list):
        log("map prior: not computed on nuScenes (it would read every training sample); absent")
        return {f"map prior {k}": None for k in ("lanes", "drivable", "divider", "crossing")}
    return map_prior_metrics(map_prior(torch.stack([s["map_masks"] for s in pool])),
                             torch.stack([val[i]["map_masks"] for g in groups for i in g]))


def main(argv=None):
    t_start = time.time()
    preset, over, tc = parse_args(argv)
    cfg, log = setup_run(preset, over, tc, "downstream.py")
    if tc.eval_only:
        return eval_only(tc, log, t_start)
    dc, plan_metric, class_names = stack_config(cfg, tc.data), tc.plan_metric, class_names_for(tc.data)
    pool, val, groups = downstream_pools(cfg, tc, dc, log)
    if not groups:
        raise SystemExit("no held-out scene to evaluate (--val_scenes)")
    rows, seeds, records = run_rows(cfg, tc, dc, preset, pool, val, groups, log)
    pairs, primary = (list(PRETRAINING_STEPS) + list(RADAR_STEPS), PRETRAINING_STEPS) if tc.table else (None, ())
    summary = summarise(records, rows, seeds, tc.det_boot, plan_metric, log, class_names, pairs, primary)
    prior = prior_baseline(pool, val, groups, log)
    baselines = {r: [dict(baselines_on(records[r, s], plan_metric, class_names), **prior) for s in seeds]
                 for r in rows}
    checks = {r: head_checks(summary[r]["per_seed"], baselines[r]) for r in rows if row_has_radar(cfg, tc, r)}
    print_table(summary, rows, baselines, checks, plan_metric, log)
    last = records[rows[-1], seeds[0]][0]
    fig_rec = next(r["figure"] for r in last if "figure" in r)
    save_figure(fig_rec, os.path.join(tc.run.out_dir, "downstream.png"), cfg.pc_range,
                f"{rows[-1]}, seed {seeds[0]}: one held-out scene, frame {len(groups[0]) // 2}", log)
    for r, s in records:                                  # the figure's arrays stay out of the JSON
        for rec in records[r, s][0]:
            rec.pop("figure", None)
    out = {"rows": summary, "baselines": baselines, "head_checks": checks, "primary": list(PRIMARY),
           "seeds": seeds, "plan_metric": plan_metric,
           "per_scene": {f"{r} s{s}": per_scene(records[r, s], plan_metric, class_names) for r, s in records},
           "columns": COLUMNS, "paper": PAPER, "config": cfg.to_dict(), "downstream_config": asdict(dc),
           "train_config": asdict(tc), "val_scenes": len(groups), "val_samples": sum(map(len, groups)),
           "train_samples": len(pool)}
    write_json(out, os.path.join(tc.run.out_dir, f"downstream{'_table' if tc.table else ''}.json"), log, t_start)
    return out


if __name__ == "__main__":
    run_main(main, "downstream.py")
