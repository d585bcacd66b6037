"""The evaluation of the downstream stack: what the metrics read of each held-out frame (frame_record), every
column pooled over a list of scenes as the official code pools its validation set (metrics_on), the constant
baselines, and the table over rows and seeds with a percentile bootstrap over seeds and scenes (summarise).

Detection: the nuScenes devkit (heads/nuscenes_eval.py); tracking: the devkit's tracking_nips_2019
(heads/track.py); map IoU, motion, occupancy, planning: UniAD's (heads/mapseg.py, motion.py, occupancy.py,
plan.py).
"""
import operator
import time

import numpy as np
import torch

from e2e import motion_groups
from heads.mapseg import MAP_THRESH, iou_from_counts, map_iou_per_sample
from heads.motion import MotionMatches, cv_forecast, evaluate_motion
from heads.nuscenes_eval import DetectionMatches
from heads.occupancy import OCC_FRAMES, cv_occupancy, instance_map, near_region, occ_counts, occ_from_counts
from heads.plan import plan_counts, plan_from_counts
from heads.track import TRACKING_RANGE, TrackingScenes, evaluate_tracking
from parallel import fork_list_map
from road_users import CLASSES
from stats import bootstrap_draws, holm_resolve, mean_std, percentile_interval, seed_scene_interval
from targets import nuscenes_name, vehicle_labels

# columns: (task, name, +1 higher is better / -1 lower is better)
COLUMNS = [("det", "mAP", 1), ("det", "NDS", 1), ("track", "AMOTA", 1), ("track", "AMOTP", -1),
           ("track", "Recall", 1), ("map", "lanes", 1), ("map", "drivable", 1), ("map", "divider", 1),
           ("map", "crossing", 1), ("motion", "minADE", -1), ("motion", "minFDE", -1), ("motion", "MR", -1),
           ("motion", "EPA", 1), ("occ", "IoU-n", 1), ("occ", "IoU-f", 1), ("occ", "VPQ-n", 1), ("occ", "VPQ-f", 1),
           ("plan", "L2@1s", -1), ("plan", "L2@2s", -1), ("plan", "L2@3s", -1), ("plan", "L2 avg", -1),
           ("plan", "Col@1s", -1), ("plan", "Col@2s", -1), ("plan", "Col@3s", -1), ("plan", "Col avg", -1)]
MOTION_GROUP = "car"             # the motion columns: UniAD's "car" group (car, truck, cyclist), "standard" table
# the columns the table is judged on, one per task, declared before any run; a difference on another column is
# exploratory: its p is shown uncorrected and never called resolved
PRIMARY = ("mAP", "AMOTA", "lanes", "minADE", "VPQ-n", "L2 avg")
ALPHA = 0.05

# --------------------------------------------------------------------------- per-frame records

def tracking_classes(class_names):
    """The devkit's tracking classes among class_names (tracking_nips_2019: 7 classes; barrier, traffic cone and
    construction vehicle are not scored) -> (their names, old label -> new label, -1 for the others)."""
    keep = [i for i, n in enumerate(class_names) if nuscenes_name(n) in TRACKING_RANGE]
    new = torch.full((len(class_names),), -1, dtype=torch.int64)
    new[keep] = torch.arange(len(keep))
    return tuple(class_names[i] for i in keep), new


# the GT fields of the detection evaluation, as finetune.py passes them (zero-point and bike-rack filters)
DET_GT_FIELDS = ("boxes", "labels", "attributes", "num_pts", "velocity_valid", "bike_racks")


def _tracking_view(d, new):
    """A frame's boxes of the tracking classes only, labels renumbered (tracking_classes)."""
    lab = new[d["labels"]]
    return {k: (lab[lab >= 0] if k == "labels" else v[lab >= 0] if k in ("boxes", "scores", "track_ids", "num_pts")
                else v)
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
    # nuScenes: the LiDAR + radar points of each GT box (the devkit and UniAD drop zero-point GT) and the
    # sample's timestamp (the tracking metric interpolates by it); the synthetic world has neither
    gt_pts = {"num_pts": s["num_pts"]} if "num_pts" in s else {}
    stamp = {"timestamp": s["timestamp"]} if "timestamp" in s else {}
    rec = {
        "det": (o["dets"], {k: s[k] for k in DET_GT_FIELDS if k in s}),
        "track": (_tracking_view(dict(agents, track_ids=tr["track_ids"]), tc_new),
                  _tracking_view({"boxes": s["boxes"], "labels": s["labels"], "track_ids": s["track_ids"],
                                  "ego_to_global": s["ego_to_global"], **gt_pts, **stamp}, tc_new)),
        "motion": ({k: v[mp] for k, v in dict(agents, traj=o["traj"], mode_scores=o["mode_scores"]).items()},
                   {"boxes": s["boxes"][mg], "labels": s["labels"][mg], "future": s["future_centres"][mg],
                    "future_valid": s["future_valid"][mg], **{k: v[mg] for k, v in gt_pts.items()}}),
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
               det=None, track=None, motion=None):
    """Every column on a list of scenes' records (a resample may repeat a scene) -> {column: value}; each
    metric is computed from the pooled records, as the official code pools its validation set. det, track,
    motion: the results of evaluate_detections, evaluate_tracking and evaluate_motion (on motion_key's
    predictions) on these scenes when known (a resample: StackMatches.metrics, the row's per-frame and per-scene
    work done once)."""
    frames = [r for sc in scenes for r in sc]
    out = {}
    if "det" in frames[0]:
        m = det if det is not None else DetectionMatches([r["det"][0] for r in frames], [r["det"][1] for r in frames],
                                                         class_names).metrics()
        out.update({"mAP": 100 * m["mAP"], "NDS": 100 * m["NDS"]})
        t = track if track is not None else evaluate_tracking(
            [[r["track"][0] for r in sc] for sc in scenes], [[r["track"][1] for r in sc] for sc in scenes],
            tracking_classes(class_names)[0])
        # NaN (no GT of any tracking class, as the devkit gives it) is absent, as a map class that does not occur
        out.update({k: None if np.isnan(t[src]) else scale * t[src]
                    for k, src, scale in (("AMOTA", "AMOTA", 100), ("AMOTP", "AMOTP", 1), ("Recall", "RECALL", 1))})
        iou = iou_from_counts(sum(r["map"][0].sum(0) for r in frames), sum(r["map"][1].sum(0) for r in frames))
        out.update({k: (None if iou[k] is None else 100 * iou[k]) for k in ("lanes", "drivable", "divider", "crossing")})
    if motion is None:
        motion = evaluate_motion(*motion_inputs(frames, motion_key), motion_groups(class_names))
    mo = motion["standard"][MOTION_GROUP]
    out.update({k: (None if mo is None else mo[k]) for k in ("minADE", "minFDE", "MR", "EPA")})
    for region, suffix in (("near", "n"), ("far", "f")):
        c = _sum_counts([r[occ_key][region] for r in frames if r[occ_key] is not None])
        o = occ_from_counts(c) if c is not None else {"iou": None, "vpq": None}
        out.update({f"IoU-{suffix}": o["iou"], f"VPQ-{suffix}": o["vpq"]})
    p = plan_from_counts(_cat_counts([r[plan_key] for r in frames]), plan_metric)
    out.update({"L2@1s": p["L2_1s"], "L2@2s": p["L2_2s"], "L2@3s": p["L2_3s"], "L2 avg": p["L2_avg"],
                "Col@1s": p["col_1s"], "Col@2s": p["col_2s"], "Col@3s": p["col_3s"], "Col avg": p["col_avg"]})
    return out


def motion_inputs(frames, motion_key="motion"):
    """The motion metric's (preds, gts) of a list of frame records: the predictions of motion_key (the head's or
    the constant-velocity baseline's), the GT of "motion"."""
    return ([r[motion_key][0] if isinstance(r[motion_key], tuple) else r[motion_key] for r in frames],
            [r["motion"][1] for r in frames])


class StackMatches:
    """metrics_on's detection, tracking and motion work on a list of scenes' records done once (DetectionMatches
    over its frames, TrackingScenes over its scenes, MotionMatches over its frames); metrics(scene_indices) ->
    metrics_on's det, track and motion arguments for the scenes scene_indices (a scene drawn twice counts twice),
    the same numbers as metrics_on recomputes on those scenes' records."""

    def __init__(self, scenes, class_names=CLASSES):
        frames = [r for sc in scenes for r in sc]
        self.det = DetectionMatches([r["det"][0] for r in frames], [r["det"][1] for r in frames], class_names)
        self.track = TrackingScenes([[r["track"][0] for r in sc] for sc in scenes],
                                    [[r["track"][1] for r in sc] for sc in scenes], tracking_classes(class_names)[0])
        self.motion = MotionMatches(*motion_inputs(frames), motion_groups(class_names))
        self.first = np.cumsum([0] + [len(sc) for sc in scenes])             # each scene's first frame

    def metrics(self, scene_indices):
        idx = list(scene_indices)
        frames = [i for c in idx for i in range(self.first[c], self.first[c + 1])]
        return {"det": self.det.metrics(frames), "track": self.track.metrics(idx),
                "motion": self.motion.metrics(frames)}


def baselines_on(scenes, plan_metric, class_names=CLASSES):
    """The trivial baselines on the same scenes: CV motion and CV occupancy from the row's own tracks, and
    the ego-status MLP's plan (where trained)."""
    out = {f"CV {k}": v for k, v in metrics_on_part(scenes, plan_metric, class_names, "cv_motion",
                                                                   "cv_occ").items()}
    if "ego_mlp" in scenes[0][0]:
        p = plan_from_counts(_cat_counts([r["ego_mlp"] for sc in scenes for r in sc]), plan_metric)
        out.update({"ego-MLP L2 avg": p["L2_avg"], "ego-MLP Col avg": p["col_avg"]})
    return out


def map_prior(train_masks):
    """The map prior: per cell, the frequency of each class over the training rasters (N, >= 4, H, W),
    decoded as a prediction is (frequency > mapseg.MAP_THRESH) -> bool (4, H, W), the same map on every frame."""
    m = torch.as_tensor(np.asarray(train_masks))
    if m.ndim != 4 or m.shape[1] < 4 or len(m) == 0:
        raise ValueError(f"map_prior: expected training rasters (N >= 1, >= 4, H, W), got {tuple(m.shape)}")
    return m[:, :4].double().mean(0) > MAP_THRESH


def map_prior_metrics(prior, val_masks):
    """The map prior's IoU on held-out rasters (N, >= 4, H, W), pooled as metrics_on pools the map ->
    {lanes, drivable, divider, crossing} in percent."""
    g = torch.as_tensor(np.asarray(val_masks))[:, :4]
    inter, union = map_iou_per_sample(prior[None].expand_as(g), g)
    iou = iou_from_counts(inter.sum(0), union.sum(0))
    return {f"map prior {k}": (None if iou[k] is None else 100 * iou[k]) for k in ("lanes", "drivable", "divider",
                                                                                     "crossing")}


# what a learned head must beat on each camera-radar row: (name, head column, baseline key or None for the
# fixed CROSSING_FLOOR, holds(head, baseline))
HEAD_CHECKS = (("planner below the ego-status MLP", "L2 avg", "ego-MLP L2 avg", operator.lt),
               ("occupancy IoU-n at or above constant velocity", "IoU-n", "CV IoU-n", operator.ge),
               ("occupancy VPQ-n at or above constant velocity", "VPQ-n", "CV VPQ-n", operator.ge),
               ("motion below constant velocity", "minADE", "CV minADE", operator.lt),
               ("crossing IoU above 1%", "crossing", None, operator.gt),
               ("lanes above the map prior", "lanes", "map prior lanes", operator.gt),
               ("divider above the map prior", "divider", "map prior divider", operator.gt))
CROSSING_FLOOR = 1.0             # percent: "clearly above 0" (a single predicted cell gives about 0.1)


def head_checks(per_seed, baselines):
    """Each HEAD_CHECKS entry on one row: per_seed / baselines: per training seed, the row's metrics and its
    baselines -> [dict(check, head, baseline: per-seed values, holds: per seed, passed: on every seed)]; an
    absent value never holds."""
    out = []
    for name, col, base, holds_for in HEAD_CHECKS:
        h = [m[col] for m in per_seed]
        b = [CROSSING_FLOOR if base is None else bl[base] for bl in baselines]
        holds = [x is not None and y is not None and bool(holds_for(x, y)) for x, y in zip(h, b)]
        out.append({"check": name, "column": col, "head": h, "baseline": b, "holds": holds, "passed": all(holds)})
    return out


def metrics_on_part(scenes, plan_metric, class_names, motion_key, occ_key):
    stripped = [[{k: v for k, v in r.items() if k != "det"} for r in sc] for sc in scenes]
    m = metrics_on(stripped, plan_metric, class_names, motion_key, occ_key)
    return {k: m[k] for k in ("minADE", "minFDE", "MR", "EPA", "IoU-n", "IoU-f", "VPQ-n", "VPQ-f")}


def per_scene(scenes, plan_metric, class_names=CLASSES):
    return [metrics_on([sc], plan_metric, class_names) for sc in scenes]


# --------------------------------------------------------------------------- the table

def summarise(records, rows, seeds, n_boot, plan_metric, log, class_names=CLASSES, pairs=None, primary_pairs=()):
    """mean +- std per row and column over seeds, and for each pair (a, b) of rows (default: each row and the
    row above, and the last minus the first) the paired difference b - a of every column with two 95%
    intervals: the seed-and-scene t interval (stats.seed_scene_interval: the per-seed differences on all
    scenes; scene_var the variance over resamples of the seed-mean difference on the resample's scenes) and
    the percentile bootstrap over seeds and scenes jointly, every metric recomputed on each resample. The
    PRIMARY columns of primary_pairs are one family: Holm-Bonferroni at ALPHA; only they can be resolved."""
    names = [c[1] for c in COLUMNS]
    # each row's and seed's per-frame and per-scene metric work once; the table on all scenes and each resample
    # pool it
    pre = {(r, s): StackMatches(records[r, s], class_names) for r in rows for s in seeds}

    def on_scenes(r, s, scenes):                         # row r, seed s on the scenes `scenes` (indices)
        return metrics_on([records[r, s][c] for c in scenes], plan_metric, class_names, **pre[r, s].metrics(scenes))
    full = {r: [on_scenes(r, s, range(len(records[r, s]))) for s in seeds] for r in rows}
    out = {r: {"mean_std": {k: mean_std([m[k] for m in full[r] if m[k] is not None]) if any(
        m[k] is not None for m in full[r]) else None for k in names}, "per_seed": full[r]} for r in rows}
    if pairs is None:
        pairs = [(rows[i - 1], rows[i]) for i in range(1, len(rows))] + ([(rows[0], rows[-1])] if len(rows) > 2 else [])
    if not pairs:                                        # one row: nothing to compare, no resampling
        return out
    n_scenes = len(records[rows[0], seeds[0]])
    draws = bootstrap_draws(len(seeds), n_scenes, n_boot, 0)

    def on(draw):                                        # every seed on the resample's scenes
        return {r: [on_scenes(r, s, draw[1]) for s in seeds] for r in rows}
    t0 = time.time()
    res = fork_list_map(on, draws, 2, "bootstrap")
    log(f"bootstrap: {n_boot} resamples of seeds and scenes in {time.time() - t0:.1f} s")
    for a, b in pairs:
        diff = {}
        for k in names:
            d_full = [(x[k] - y[k]) if x[k] is not None and y[k] is not None else None for x, y in zip(full[b], full[a])]
            ok = [j for j, rb in enumerate(res) if all(x[k] is not None and y[k] is not None
                                                        for x, y in zip(rb[b], rb[a]))]
            if None in d_full or len(ok) < 0.9 * n_boot:
                diff[k] = None
                continue
            d_res = np.array([[x[k] - y[k] for x, y in zip(res[j][b], res[j][a])] for j in ok])  # (resamples, seeds)
            e = paired_entry(d_full, d_res, [draws[j][0] for j in ok], n_scenes)
            diff[k] = e
        out[b].setdefault("diff", {})[a] = diff
    holm_resolve([out[b]["diff"][a] for a, b in primary_pairs], PRIMARY, ALPHA)
    return out


def paired_entry(d_full, d_res, drawn_seeds, n_scenes):
    """One column's difference b - a: d_full (S,) per seed on all scenes; d_res (R, S) per resample (its scenes)
    and seed; drawn_seeds: each resample's drawn seed indices -> dict(mean, lo, hi, p) of the seed-and-scene t
    interval (scene_var = var over resamples of the seed-mean difference), bootstrap [lo, hi] (the joint
    percentile bootstrap: the resample's drawn seeds, a seed drawn twice counted twice), role "exploratory"."""
    d_res = np.asarray(d_res, np.float64)
    e = seed_scene_interval(d_full, float(d_res.mean(1).var(ddof=1)), n_scenes)
    e["bootstrap"] = list(percentile_interval([d_res[n, si].mean() for n, si in enumerate(drawn_seeds)]))
    e.update(role="exploratory", resolved=False)
    return e
