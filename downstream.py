"""The downstream stack on the pretrained backbone: detection, tracking, map, motion, occupancy, planning.

    python downstream.py --tiny --init out/tiny/ckpt.pt       # finetune the stack (e2e.CRISPStack) from a
                                                              # pretraining checkpoint, evaluate, print the table
    python downstream.py --tiny                               # the same from scratch
    python downstream.py --tiny --table downstream --seeds 2  # the paper's Tables III-VIII in miniature: rows
                                                              # scratch / camera-only (ViDAR) / CRISP
    python downstream.py --ablation --data nuscenes --dataroot /data/nuscenes --table downstream   # at scale

The stack is finetuned with train.fit (AdamW, warm-up + cosine, the NaN guard) on the training pool, then
run through every held-out scene in time order (e2e.CRISPStack.infer: detect, track, then the heads on the
tracked agents) and scored with the official definitions: detection (nuScenes devkit, detect.py), tracking
(devkit tracking_nips_2019, track.py), map IoU (UniAD, mapseg.py), motion (UniAD, motion.py), occupancy
(UniAD, occupancy.py), planning (UniAD's value at t; --plan_metric stp3: ST-P3's mean up to t; plan.py).
--table downstream: the pretrained rows are ablate.py's rows (same key, same cache: out/ablation/rows),
every row is finetuned with the same heads, budget and data at each of --seeds training seeds, and the
table shows mean +- std and each row's paired difference from the row above with a 95% percentile
bootstrap over held-out scenes and seeds jointly, every metric recomputed on each resample. Under it: the
constant-velocity motion and occupancy baselines (on each row's own tracks) and the ego-status MLP
(plan.EgoStatusMLP, same budget). Results: out_dir/downstream[_table].json (per scene, with the commit).
"""
import hashlib
import json
import os
import time
from dataclasses import asdict, replace

import numpy as np
import torch

import ablate
from checkpoint import atomic_save, atomic_write_json, run_main, write_json
from crisp import CRISPConfig
from data import SyntheticScenes
from heads.nuscenes_eval import DetectionMatches
from e2e import CRISPStack, DownstreamConfig, motion_groups
from finetune import class_names_for, detector_collate
from heads.mapseg import iou_from_counts, map_iou_per_sample
from heads.motion import cv_forecast, evaluate_motion
from heads.occupancy import OCC_FRAMES, cv_occupancy, instance_map, near_region, occ_counts, occ_from_counts
from parallel import cpu_procs, fork_list_map, fork_map
from road_users import CLASSES
from heads.plan import EgoStatusMLP, plan_counts, plan_from_counts, plan_loss
from stats import bootstrap_draws, mean_std, percentile_interval
from heads.track import TRACKING_RANGE, evaluate_tracking, tracking_submission
from targets import nuscenes_name, vehicle_labels
from train import ABLATION_RECIPE, CAMERA_ONLY, PAPER_RECIPE, TrainConfig, fit, make_pool, scene_config, setup_run

# Budget per preset (flags override). tiny: 100 finetuning steps x batch 4 at lr 2e-3 on the 120 training
# scenes of ablate.py's tiny tables (the pretrained rows are theirs), 8 held-out scenes of 18 keyframes each,
# 100 bootstrap resamples (each recomputes every metric, tracking's too). A fixed choice, not tuned.
# (The tracker's scores were picked on the tuning seed 555: e2e.DownstreamConfig.)
DOWNSTREAM_BUDGET = {"tiny": dict(steps=100, warmup=10, lr=2e-3, batch_size=4, train_scenes=120, val_scenes=8,
                                  seeds=2, det_boot=100, out_dir="out/downstream"),
                     "paper": dict(PAPER_RECIPE, seeds=1, det_boot=100, out_dir="out/downstream_paper"),
                     "ablation": dict(ABLATION_RECIPE, seeds=1, det_boot=100, out_dir="out/downstream_ablation")}
# rows of --table downstream: the pretraining (None = none) and the model switches (camera-only: no radar)
ROWS = {"scratch": (None, {}), "camera-only (ViDAR)": ("ViDAR (camera-only)", CAMERA_ONLY),
        "CRISP": ("+ enhanced radar encoder", {})}
# columns: (task, name, +1 higher is better / -1 lower is better)
COLUMNS = [("det", "mAP", 1), ("det", "NDS", 1), ("track", "AMOTA", 1), ("track", "AMOTP", -1),
           ("track", "Recall", 1), ("map", "lanes", 1), ("map", "drivable", 1), ("map", "divider", 1),
           ("map", "crossing", 1), ("motion", "minADE", -1), ("motion", "minFDE", -1), ("motion", "MR", -1),
           ("motion", "EPA", 1), ("occ", "IoU-n", 1), ("occ", "IoU-f", 1), ("occ", "VPQ-n", 1), ("occ", "VPQ-f", 1),
           ("plan", "L2@1s", -1), ("plan", "L2@2s", -1), ("plan", "L2@3s", -1), ("plan", "L2 avg", -1),
           ("plan", "Col@1s", -1), ("plan", "Col@2s", -1), ("plan", "Col@3s", -1), ("plan", "Col avg", -1)]
# The paper's Tables III-VIII for our rows: UniAD-CRISP without pretraining (C+R), UniAD + ViDAR (C), UniAD-CRISP
# + CRISP (C+R); percent where the paper prints percent. Planning: only the averages are printed.
PAPER = {"mAP": (49.8, 45.8, 53.2), "NDS": (59.1, 54.8, 61.3), "AMOTA": (44.6, 43.46, 48.6),
         "AMOTP": (1.17, 1.25, 1.12), "Recall": (0.56, 0.54, 0.57), "lanes": (32.4, 35.2, 35.4),
         "drivable": (69.8, 73.9, 72.7), "divider": (26.7, 29.1, 29.3), "crossing": (15.1, 17.1, 16.6),
         "minADE": (0.54, 0.65, 0.53), "minFDE": (0.87, 0.97, 0.85), "MR": (0.139, 0.147, 0.134),
         "EPA": (0.545, 0.513, 0.571), "VPQ-n": (60.8, 58.1, 62.7), "VPQ-f": (45.5, 37.8, 47.5),
         "IoU-n": (67.7, 65.7, 69.1), "IoU-f": (46.6, 42.6, 48.0), "L2 avg": (0.85, 0.94, 0.80),
         "Col avg": (0.20, 0.20, 0.15)}
MOTION_GROUP = "car"             # the motion columns: UniAD's "car" group (car, truck, cyclist), "standard" table


# --------------------------------------------------------------------------- data

def downstream_pools(cfg, tc, dc, log):
    """(train pool, held-out samples, scene groups). Synthetic: the training pool is ablate.py's pool (one
    keyframe of each of train_scenes scenes, seed --seed) with map_masks on dc.down_hw; held out: every
    keyframe (SyntheticScenes stride 1, one LiDAR frame, no future) of val_scenes scenes of --val_seed,
    groups[s] = scene s's sample indices in time order."""
    if tc.data == "nuscenes":                            # every val keyframe, each scene in time order
        from nuscenes_splits import nuscenes_pool
        pool = make_pool(cfg, tc.seed, tc.train_scenes, log, tc, "train", interval=tc.detect_interval, maps=True)
        val = nuscenes_pool(cfg, tc, "val", 10 ** 9, log, every_keyframe=True, maps=True)
        pos = {d: p for p, d in enumerate(val.indices)}  # reader index -> pool position
        groups = [[pos[i] for i in val.dataset.scene_samples(s) if i in pos] for s in range(val.dataset.n_scenes)]
        return pool, val, [g for g in groups if g]
    t0 = time.time()
    sc = replace(scene_config(cfg), map_hw=tuple(dc.down_hw))
    ds = SyntheticScenes(sc, seed=tc.seed, n_scenes=tc.train_scenes)
    procs = cpu_procs(tc, tc.train_scenes // 8)
    pool = fork_list_map(ds.__getitem__, list(range(len(ds))), procs, "render")
    vds = SyntheticScenes(replace(sc, n_future=1), seed=tc.val_seed, n_scenes=tc.val_scenes, stride=1)
    val = fork_list_map(vds.__getitem__, list(range(len(vds))), procs, "render")
    groups = [vds.scene_samples(s) for s in range(tc.val_scenes)]
    log(f"rendered {len(pool)} training samples and {len(val)} held-out samples ({tc.val_scenes} scenes x "
        f"{len(groups[0])} keyframes) in {time.time() - t0:.1f} s")
    return pool, val, groups


# --------------------------------------------------------------------------- finetuning and inference

def finetune_stack(cfg, tc, dc, pool, init, seed, name, log):
    """CRISPStack finetuned for tc.steps steps at training seed `seed` (init: a pretraining checkpoint or "")."""
    torch.manual_seed(seed)
    model = CRISPStack(cfg, class_names_for(tc), dc)
    if init:
        load = model.load_pretrained(init)
        log(f"[{name}] loaded {load['loaded']} backbone tensors from {init}")
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    train_s = fit(model, opt, pool, replace(tc, seed=seed), name, detector_collate, loss_fn=model.loss, log=log)
    return model, train_s


def train_ego_mlp(tc, pool, seed, name, log):
    """The ego-status shortcut: plan.EgoStatusMLP on the current ego state and the command, same budget."""
    torch.manual_seed(seed)
    model = EgoStatusMLP()

    def loss(batch):
        return plan_loss(model(batch["ego_state"][:, -1], batch["command"]), batch["ego_future"],
                         batch["ego_future_valid"])
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    fit(model, opt, pool, replace(tc, seed=seed), name, detector_collate, loss_fn=loss, log=log)
    return model


@torch.no_grad()
def run_scenes(model, val, groups, dt, ego_mlp=None):
    """Every held-out scene in time order through model.infer with a fresh tracker per scene -> per scene a
    list of per-frame records (frame_record)."""
    model.eval()
    if ego_mlp is not None:
        ego_mlp.eval()
    pr, hw = model.cfg.pc_range, model.dc.down_hw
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


def tracking_classes(class_names):
    """The devkit's tracking classes among class_names (tracking_nips_2019: 7 classes; barrier, traffic cone and
    construction vehicle are not scored) -> (their names, old label -> new label, -1 for the others)."""
    keep = [i for i, n in enumerate(class_names) if nuscenes_name(n) in TRACKING_RANGE]
    new = torch.full((len(class_names),), -1, dtype=torch.int64)
    new[keep] = torch.arange(len(keep))
    return tuple(class_names[i] for i in keep), new


def _tracking_view(d, new):
    """A frame's boxes of the tracking classes only, labels renumbered (tracking_classes)."""
    lab = new[d["labels"]]
    return {k: (lab[lab >= 0] if k == "labels" else v[lab >= 0] if k in ("boxes", "scores", "track_ids") else v)
            for k, v in d.items()}


def frame_record(o, s, pc_range, hw, dt, class_names, figure=False):
    """What the metrics read of one frame: the predictions `o` (CRISPStack.infer's dict, + "ego_plan" of the
    ego-status MLP) beside sample s's targets, reduced to additive counts where the metric allows."""
    tr = o["tracks"]
    veh = torch.isin(tr["labels"], torch.tensor(vehicle_labels(class_names)))
    groups = torch.tensor(sum(motion_groups(class_names).values(), ()))
    mp, mg = torch.isin(tr["labels"], groups), torch.isin(s["labels"], groups)   # UniAD's motion classes
    _, tc_new = tracking_classes(class_names)
    occ_ok = bool(s["occ_valid"][:OCC_FRAMES].all())                  # UniAD skips samples missing a frame
    gt_occ = instance_map(s["occ_boxes"][:OCC_FRAMES], s["occ_ids"][:OCC_FRAMES], pc_range, hw)
    # planning's collision: the GT vehicle occupancy of future frames 1..6
    col_occ = torch.as_tensor(instance_map(s["occ_boxes"][1:7], s["occ_ids"][1:7], pc_range, hw)) >= 0
    agents = {"boxes": tr["boxes"], "scores": tr["scores"], "labels": tr["labels"]}
    rec = {
        "det": (o["dets"], {k: s[k] for k in ("boxes", "labels", "attributes")}),
        "track": (_tracking_view(dict(agents, track_ids=tr["track_ids"]), tc_new),
                  _tracking_view({"boxes": s["boxes"], "labels": s["labels"], "track_ids": s["track_ids"],
                                  "ego_to_global": s["ego_to_global"]}, tc_new)),
        "motion": ({k: v[mp] for k, v in dict(agents, traj=o["traj"], mode_scores=o["mode_scores"]).items()},
                   {"boxes": s["boxes"][mg], "labels": s["labels"][mg], "future": s["future_centres"][mg],
                    "future_valid": s["future_valid"][mg]}),
        "cv_motion": {k: v[mp] for k, v in dict(agents, traj=cv_forecast(tr["boxes"], steps=s["future_centres"].shape[1],
                                                                          dt=dt),
                                                 mode_scores=torch.ones(len(tr["boxes"]), 1)).items()},
        "meta": {k: s[k] for k in ("sample_token", "scene_index", "frame_index") if k in s},
        "map": map_iou_per_sample(o["map"][None], s["map_masks"][None, :4]),
        "occ": occ_counts_both(o["occ"], gt_occ, hw) if occ_ok else None,
        "cv_occ": occ_counts_both(cv_occupancy(tr["boxes"][veh], tr["track_ids"][veh], OCC_FRAMES, dt, pc_range, hw),
                                  gt_occ, hw) if occ_ok else None,
        "plan": plan_counts(o["plan"][None], s["ego_future"][None], s["ego_future_valid"][None], col_occ[None],
                            pc_range, hw),
    }
    if "ego_plan" in o:
        rec["ego_mlp"] = plan_counts(o["ego_plan"][None], s["ego_future"][None], s["ego_future_valid"][None],
                                     col_occ[None], pc_range, hw)
    if figure:
        rec["figure"] = {"map": o["map"], "map_gt": s["map_masks"][:4], "occ": torch.as_tensor(o["occ"]),
                         "occ_gt": torch.as_tensor(gt_occ), "plan": o["plan"], "plan_gt": s["ego_future"],
                         "plan_valid": s["ego_future_valid"], "traj": o["traj"], "scores": o["mode_scores"]}
    return rec


def occ_counts_both(pred, gt, hw):
    """UniAD's near (central 30 % per axis: occupancy.near_region) and far (the whole grid) counts."""
    return {"near": occ_counts(pred, gt, near_region(hw)), "far": occ_counts(pred, gt, None)}


# --------------------------------------------------------------------------- metrics

def _sum_counts(items):
    items = [c for c in items if c is not None]
    if not items:
        return None
    return {k: sum(c[k] for c in items) for k in items[0]}


def _cat_counts(items):
    return {k: np.concatenate([c[k] for c in items]) for k in items[0]}


def metrics_on(scenes, plan_metric="uniad", class_names=CLASSES, motion_key="motion", occ_key="occ", plan_key="plan",
               det=None):
    """Every column on a list of scenes' records (a resample may repeat a scene) -> {column: value}; each
    metric is computed from the pooled records, as the official code pools its validation set. det: the
    detection metrics when known (a resample: DetectionMatches of the row, computed once, on its frames)."""
    frames = [r for sc in scenes for r in sc]
    out = {}
    if "det" in frames[0]:
        m = det or DetectionMatches([r["det"][0] for r in frames], [r["det"][1] for r in frames], class_names).metrics()
        out.update({"mAP": 100 * m["mAP"], "NDS": 100 * m["NDS"]})
        t = evaluate_tracking([[r["track"][0] for r in sc] for sc in scenes], [[r["track"][1] for r in sc] for sc in scenes],
                              tracking_classes(class_names)[0])
        out.update({"AMOTA": 100 * t["AMOTA"], "AMOTP": t["AMOTP"], "Recall": t["RECALL"]})
        iou = iou_from_counts(sum(r["map"][0].sum(0) for r in frames), sum(r["map"][1].sum(0) for r in frames))
        out.update({k: (None if iou[k] is None else 100 * iou[k]) for k in ("lanes", "drivable", "divider", "crossing")})
    mo = evaluate_motion([r[motion_key][0] if isinstance(r[motion_key], tuple) else r[motion_key] for r in frames],
                         [r["motion"][1] for r in frames], motion_groups(class_names))["standard"][MOTION_GROUP]
    out.update({k: (None if mo is None else mo[k]) for k in ("minADE", "minFDE", "MR", "EPA")})
    for region, suffix in (("near", "n"), ("far", "f")):
        c = _sum_counts([r[occ_key][region] for r in frames if r[occ_key] is not None])
        o = occ_from_counts(c) if c is not None else {"iou": None, "vpq": None}
        out.update({f"IoU-{suffix}": o["iou"], f"VPQ-{suffix}": o["vpq"]})
    p = plan_from_counts(_cat_counts([r[plan_key] for r in frames]), plan_metric)
    out.update({"L2@1s": p["L2_1s"], "L2@2s": p["L2_2s"], "L2@3s": p["L2_3s"], "L2 avg": p["L2_avg"],
                "Col@1s": p["col_1s"], "Col@2s": p["col_2s"], "Col@3s": p["col_3s"], "Col avg": p["col_avg"]})
    return out


def baselines_on(scenes, plan_metric, class_names=CLASSES):
    """The constant baselines on the same scenes: CV motion and CV occupancy from the row's own tracks, and
    the ego-status MLP's plan (where trained)."""
    out = {f"CV {k}": v for k, v in metrics_on_part(scenes, plan_metric, class_names, "cv_motion",
                                                                   "cv_occ").items()}
    if "ego_mlp" in scenes[0][0]:
        p = plan_from_counts(_cat_counts([r["ego_mlp"] for sc in scenes for r in sc]), plan_metric)
        out.update({"ego-MLP L2 avg": p["L2_avg"], "ego-MLP Col avg": p["col_avg"]})
    return out


def metrics_on_part(scenes, plan_metric, class_names, motion_key, occ_key):
    stripped = [[{k: v for k, v in r.items() if k != "det"} for r in sc] for sc in scenes]
    m = metrics_on(stripped, plan_metric, class_names, motion_key, occ_key)
    return {k: m[k] for k in ("minADE", "minFDE", "MR", "EPA", "IoU-n", "IoU-f", "VPQ-n", "VPQ-f")}


def per_scene(scenes, plan_metric, class_names=CLASSES):
    return [metrics_on([sc], plan_metric, class_names) for sc in scenes]


# --------------------------------------------------------------------------- one run, the table

def source_key(*parts):
    """Cache key of a finetuned row: the code downstream.py runs (every local import) and its settings."""
    blob = json.dumps([ablate.source_hash(ablate.local_imports("downstream.py")), *parts], sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


STACK_FORMAT = "crisp-stack-1"


def save_stack(model, path):
    atomic_save({"format": STACK_FORMAT, "model": model.state_dict(), "config": model.cfg.to_dict(),
                 "downstream_config": asdict(model.dc), "class_names": list(model.class_names)}, path)


def load_stack(path):
    """A CRISPStack saved by save_stack (downstream.py writes out_dir/ckpt_stack.pt)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:                               # not a torch file, truncated, ...
        raise SystemExit(f"--init {path}: expected a stack checkpoint written by downstream.py, could not read it "
                         f"({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != STACK_FORMAT:
        raise SystemExit(f"--init {path}: expected a stack checkpoint written by downstream.py (format "
                         f"{STACK_FORMAT!r}), got {type(ckpt).__name__} with format {ckpt.get('format') if isinstance(ckpt, dict) else None!r}")
    dc = ckpt["downstream_config"]
    model = CRISPStack(CRISPConfig.from_dict(ckpt["config"]), ckpt["class_names"],
                       DownstreamConfig(**{**dc, "down_hw": tuple(dc["down_hw"])}))
    model.load_state_dict(ckpt["model"])
    return model


def run_one(cfg, tc, dc, pool, val, groups, init, seed, name, log, with_ego_mlp=False, save_path=None):
    """Finetune + run the held-out scenes (cached under out_dir/rows/<key>) -> per-scene records;
    save_path: also write the finetuned stack there (save_stack)."""
    skip = ("seeds", "det_boot", "table", "procs", "out_dir", "log_every", "plan_metric", "seed")
    key = source_key(cfg.to_dict(), {k: v for k, v in asdict(tc).items() if k not in skip}, asdict(dc),
                     init and file_sha(init), seed, with_ego_mlp)
    path = os.path.join(tc.out_dir, "rows", key, "records.pt")
    if os.path.exists(path) and (save_path is None or os.path.exists(save_path)):
        log(f"[{name}] cached: {path}")
        return torch.load(path, weights_only=False)
    model, train_s = finetune_stack(cfg, tc, dc, pool, init, seed, name, log)
    if save_path:
        save_stack(model, save_path)
        log(f"[{name}] stack -> {save_path}")
    ego = train_ego_mlp(tc, pool, seed, f"{name} ego-MLP", log) if with_ego_mlp else None
    t0 = time.time()
    recs = run_scenes(model, val, groups, 0.5, ego)
    log(f"[{name}] ran {len(groups)} held-out scenes in {time.time() - t0:.1f} s")
    atomic_save(recs, path)
    return recs


def pretrained_rows(cfg, tc, preset, pool, seeds, log):
    """The pretraining checkpoints of the table's rows, trained by (and shared with) ablate.py: same budget
    (ablate.TABLE_BUDGET), same pool, same key -> {(row, seed): ckpt path or ""}."""
    preset_budget = {k: v for k, v in ablate.TABLE_BUDGET[preset].items() if k != "seeds"}
    tc_pre = replace(TrainConfig(), **{**preset_budget, "data": tc.data, "dataroot": tc.dataroot,
                                       "version": tc.version, "device": tc.device})
    rows_dir = os.path.join(tc_pre.out_dir, "rows")
    jobs, ckpts = [], {}
    for row, (pre, sw) in ROWS.items():
        for s in seeds:
            if pre is None:
                ckpts[row, s] = ""
                continue
            row_cfg = replace(cfg, **sw)
            d = os.path.join(rows_dir, ablate._row_key(row_cfg, tc_pre, s, cfg.history, 0.25))
            ckpt = ckpts[row, s] = os.path.join(d, "ckpt.pt")
            os.makedirs(d, exist_ok=True)
            jobs.append((f"pretrain {pre} s{s}", lambda lg, c=row_cfg, s=s, p=ckpt, n=pre:
                         ablate.train_row(c, tc_pre, s, pool, f"{n} s{s}", p, lg) and None))
    run_jobs(jobs, tc, log)                              # a finished checkpoint resumes with 0 steps to go
    return ckpts


def run_jobs(tasks, tc, log):
    """[(name, fn(log))] -> {name: result}: side by side in forked processes on a CPU (parallel.fork_map),
    one job or a GPU in this process."""
    return fork_map(tasks, cpu_procs(tc, len(tasks)) if tc.device == "cpu" else 1, log)


def file_sha(path):
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def summarise(records, rows, seeds, n_boot, plan_metric, log, class_names=CLASSES):
    """mean +- std per row and column; the paired difference from the row above (and CRISP - scratch) with a
    95% percentile bootstrap over seeds and scenes jointly, every metric recomputed per resample."""
    names = [c[1] for c in COLUMNS]
    full = {r: [metrics_on(records[r, s], plan_metric, class_names) for s in seeds] for r in rows}
    out = {r: {"mean_std": {k: mean_std([m[k] for m in full[r] if m[k] is not None]) if any(
        m[k] is not None for m in full[r]) else None for k in names}, "per_seed": full[r]} for r in rows}
    pairs = [(rows[i - 1], rows[i]) for i in range(1, len(rows))] + ([(rows[0], rows[-1])] if len(rows) > 2 else [])
    if not pairs:                                        # one row: nothing to compare, no resampling
        return out
    n_scenes = len(records[rows[0], seeds[0]])
    draws = bootstrap_draws(len(seeds), n_scenes, n_boot, 0)
    # each row's and seed's detection matches once; a resample pools the frames of its scenes
    matches = {k: DetectionMatches([r["det"][0] for sc in v for r in sc], [r["det"][1] for sc in v for r in sc],
                                   class_names) for k, v in records.items()}
    first = np.cumsum([0] + [len(sc) for sc in records[rows[0], seeds[0]]])

    def on(draw):
        si, ci = draw
        frames = [i for c in ci for i in range(first[c], first[c + 1])]
        return {r: [metrics_on([records[r, seeds[k]][c] for c in ci], plan_metric, class_names,
                               det=matches[r, seeds[k]].metrics(frames)) for k in si] for r in rows}
    t0 = time.time()
    res = fork_list_map(on, draws, 2, "bootstrap")
    log(f"bootstrap: {n_boot} resamples of seeds and scenes in {time.time() - t0:.1f} s")
    for a, b in pairs:
        diff = {}
        for k in names:
            d_full = [(x[k] - y[k]) if x[k] is not None and y[k] is not None else None for x, y in zip(full[b], full[a])]
            reps = [np.mean([x[k] - y[k] for x, y in zip(rb[b], rb[a])]) for rb in res
                    if all(x[k] is not None and y[k] is not None for x, y in zip(rb[b], rb[a]))]
            if None in d_full or len(reps) < 0.9 * n_boot:
                diff[k] = None
                continue
            lo, hi = percentile_interval(reps)
            diff[k] = {"mean": float(np.mean(d_full)), "lo": lo, "hi": hi, "resolved": bool(lo > 0 or hi < 0)}
        out[b].setdefault("diff", {})[a] = diff
    return out


def paper_direction(a, b, k, better):
    """'better' / 'worse' / 'equal': the paper's row b vs row a on column k (None: not printed)."""
    names = list(ROWS)
    if k not in PAPER or a not in names or b not in names:
        return None
    d = PAPER[k][names.index(b)] - PAPER[k][names.index(a)]
    return "equal" if d == 0 else "better" if d * better > 0 else "worse"


def print_table(summary, rows, baselines, plan_metric, log=print):
    better = {c[1]: c[2] for c in COLUMNS}
    for task in dict.fromkeys(c[0] for c in COLUMNS):
        cols = [c[1] for c in COLUMNS if c[0] == task]
        log(f"\n{task}" + (f" ({'UniAD: value at t' if plan_metric == 'uniad' else 'ST-P3: mean up to t'})"
                           if task == "plan" else ""))
        log(f"{'':24s}" + "".join(f"{k:>18s}" for k in cols))
        for r in rows:
            ms = summary[r]["mean_std"]
            log(f"{r:24s}" + "".join(f"{'absent':>18s}" if ms[k] is None else f"{ms[k][0]:>10.3f} +- {ms[k][1]:<5.3f}"
                                     for k in cols))
            for a, diff in summary[r].get("diff", {}).items():
                cells = []
                for k in cols:
                    e = diff.get(k)
                    p = paper_direction(a, r, k, better[k])
                    cells.append(f"{'n/a':>18s}" if e is None else
                                 f"{e['mean']:+7.2f}[{e['lo']:+.1f},{e['hi']:+.1f}]{'*' if e['resolved'] else ' '}"
                                 f"{(p or ' ')[0]}".rjust(18))
                log(f"{'  - ' + a[:18]:24s}" + "".join(cells))
    log("\ndifferences: mean over seeds [95% bootstrap over seeds and scenes]; * the interval excludes 0; "
        "last letter: the paper's direction of the same step (b better, w worse, e equal)")
    for r, b in baselines.items():
        log(f"baselines on {r}'s tracks: " + ", ".join(f"{k} {v:.3f}" if v is not None else f"{k} absent"
                                                       for k, v in b.items()))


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
    if not tc.init:
        raise SystemExit("downstream.py --eval_only needs --init CKPT (a ckpt_stack.pt written by downstream.py)")
    model = load_stack(tc.init)
    cfg, dc, names = model.cfg, model.dc, model.class_names
    _, val, groups = downstream_pools(cfg, replace(tc, train_scenes=1), dc, log)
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
        atomic_write_json(sub, os.path.join(tc.out_dir, "tracking_results.json"))
        log(f"nuScenes tracking submission -> {os.path.join(tc.out_dir, 'tracking_results.json')}")
    write_json(out, os.path.join(tc.out_dir, "downstream_eval.json"), log, t_start)
    return out


def main(argv=None):
    t_start = time.time()
    cfg, tc, over, preset, log = setup_run(argv, DOWNSTREAM_BUDGET, "downstream.py", __doc__)
    dc = DownstreamConfig() if tc.data == "synthetic" else DownstreamConfig(down_hw=(cfg.bev_h, cfg.bev_w))
    if tc.table not in ("", "downstream"):
        raise SystemExit(f"--table: downstream.py has one table, 'downstream'; got {tc.table!r}")
    if tc.eval_only:
        return eval_only(tc, log, t_start)
    plan_metric, class_names = tc.plan_metric, class_names_for(tc)
    pool, val, groups = downstream_pools(cfg, tc, dc, log)
    if not groups:
        raise SystemExit("no held-out scene to evaluate (--val_scenes)")
    seeds = [tc.seed + k for k in range(tc.seeds)]
    if tc.table == "downstream":
        rows = list(ROWS)
        ckpts = pretrained_rows(cfg, tc, preset, pool, seeds, log)
        jobs = {(r, s): (replace(cfg, **ROWS[r][1]), ckpts[r, s]) for r in rows for s in seeds}
    else:
        rows = ["pretrained" if tc.init else "scratch"]
        jobs = {(rows[0], s): (cfg, tc.init) for s in seeds}
    # a single run keeps its first seed's stack for --eval_only
    save = None if tc.table else os.path.join(tc.out_dir, "ckpt_stack.pt")
    tasks = [(f"{r} s{s}", lambda lg, r=r, s=s: run_one(*jobs[r, s][:1], tc, dc, pool, val, groups, jobs[r, s][1], s,
                                                         f"{r} s{s}", lg, with_ego_mlp=True,
                                                         save_path=save if s == seeds[0] else None))
             for r, s in jobs]
    done = run_jobs(tasks, tc, log)
    records = {(r, s): done[f"{r} s{s}"] for r, s in jobs}
    summary = summarise(records, rows, seeds, tc.det_boot, plan_metric, log, class_names)
    baselines = {r: baselines_on(records[r, seeds[0]], plan_metric, class_names) for r in rows}
    print_table(summary, rows, baselines, plan_metric, log)
    last = records[rows[-1], seeds[0]][0]
    fig_rec = next(r["figure"] for r in last if "figure" in r)
    save_figure(fig_rec, os.path.join(tc.out_dir, "downstream.png"), cfg.pc_range,
                f"{rows[-1]}, seed {seeds[0]}: one held-out scene, frame {len(groups[0]) // 2}", log)
    for r, s in records:                                  # the figure's arrays stay out of the JSON
        for rec in records[r, s][0]:
            rec.pop("figure", None)
    out = {"rows": summary, "baselines_seed0": baselines, "seeds": seeds, "plan_metric": plan_metric,
           "per_scene": {f"{r} s{s}": per_scene(records[r, s], plan_metric, class_names) for r, s in records},
           "columns": COLUMNS, "paper": PAPER, "config": cfg.to_dict(), "downstream_config": asdict(dc),
           "train_config": asdict(tc), "val_scenes": len(groups), "val_samples": sum(map(len, groups)),
           "train_samples": len(pool)}
    write_json(out, os.path.join(tc.out_dir, f"downstream{'_table' if tc.table else ''}.json"), log, t_start)
    return out


if __name__ == "__main__":
    run_main(main, "downstream.py")
