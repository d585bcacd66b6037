"""Downstream 3D multi-object tracking on detect.CenterHead's boxes: a CenterPoint-style greedy,
velocity-compensated tracker with UniAD's track life cycle, the nuScenes tracking metrics
(tracking_nips_2019: AMOTA, AMOTP, ...) and a nuScenes tracking submission writer.

Why not UniAD's TrackFormer: its tracks are detection queries carried from frame to frame, which needs a
query-based (DETR) detector. CRISP's detection head is CenterPoint-style (dense heatmap + regression,
detect.CenterHead), so the tracker is CenterPoint's (tianweiy/CenterPoint tools/nusc_tracking/pub_tracker.py):
greedy association of each detection, moved back by its own velocity x dt, to the nearest live track of
its class within a per-class distance. Births, misses and deaths follow UniAD's thresholds.

    dets per frame (detect.decode: boxes (N, 9) ego frame, scores, labels) + ego motion + dt
        --> Tracker.step --> boxes, scores, labels, track_ids, feats (the agent features for the heads
                             downstream), det_index
Frames and units as detect.py: ego frame x forward, y left, z up; metres, radians, m/s (absolute velocity
rotated into the ego frame). Entry points: `Tracker`, `track_scene`, `evaluate_tracking` (`TrackingScenes`:
the same on any resample of its scenes), `tracking_submission`.
"""
import math
from bisect import bisect

import numpy as np
import torch

from heads.nuscenes_eval import class_ranges, matrix_to_quat, point_counts, to_numpy

from targets import nuscenes_name

# UniAD life cycle (stage2_e2e/base_e2e.py:110-111; track_head_plugin/tracker.py:16-41): a track is born at score >= 0.4; a live track scoring
# < 0.35 counts a miss (a score >= 0.4 clears the count); it dies at 5 misses; output = id >= 0, score >= 0.35
NEW_SCORE, MISS_SCORE, MAX_MISSES = 0.4, 0.35, 5
# CenterPoint's matching distance per class, m (pub_tracker.py NUSCENE_CLS_VELOCITY_ERROR: the 99.9th
# percentile of the velocity error over 0.5 s); our cyclist is nuScenes' bicycle (targets.nuscenes_name)
CENTERPOINT_DIST = {"car": 4.0, "truck": 4.0, "bus": 5.5, "trailer": 3.0, "pedestrian": 1.0, "motorcycle": 13.0,
                    "bicycle": 3.0}
# devkit tracking_nips_2019: the 7 tracking classes and their evaluation ranges (m), the match threshold,
# the recall points and the values an unreached recall point takes (metric_worst)
TRACKING_RANGE = {"bicycle": 40, "bus": 50, "car": 50, "motorcycle": 40, "pedestrian": 40, "trailer": 50, "truck": 50}
DIST_TH_TP, MIN_RECALL, N_THRESHOLDS, MAX_BOXES = 2.0, 0.1, 40, 500
WORST = {"MOTAR": 0.0, "MOTP": 2.0, "MOTA": 0.0, "RECALL": 0.0, "TP": 0.0}
SUMMED = ("TP", "FP", "FN", "IDS", "FRAG")   # devkit TrackingMetrics.compute_metric: summed over classes, not averaged


def _check_pose(T, what):
    T = to_numpy(T).astype(np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{what}: expected a finite (4, 4) rigid transform, got shape {T.shape}")
    return T


def _check_dets(dets, n_classes, feats):
    missing = [k for k in ("boxes", "scores", "labels") if k not in dets]
    if missing:
        raise ValueError(f"dets: missing {missing} (expected boxes (N, 9), scores (N,), labels (N,))")
    b, s, lab = (to_numpy(dets[k]) for k in ("boxes", "scores", "labels"))
    N = len(s.reshape(-1))
    if b.shape != (N, 9) or s.shape != (N,) or lab.shape != (N,):
        raise ValueError(f"dets: expected boxes (N, 9), scores (N,), labels (N,), got {b.shape}, {s.shape}, {lab.shape}")
    if not (np.isfinite(b).all() and np.isfinite(s).all()):
        raise ValueError("dets: boxes and scores must be finite (NaN or inf found)")
    if N and (lab.min() < 0 or lab.max() >= n_classes or (lab != np.round(lab)).any()):
        raise ValueError(f"dets: labels must be integers in [0, {n_classes}), got {np.unique(lab).tolist()}")
    if feats is not None and (not torch.is_tensor(feats) or feats.dim() != 2 or len(feats) != N
                              or not torch.isfinite(feats).all()):
        raise ValueError(f"feats: expected a finite (N={N}, C) tensor, got "
                         f"{tuple(feats.shape) if torch.is_tensor(feats) else type(feats).__name__}")
    return b.astype(np.float64), s.astype(np.float64), lab.astype(np.int64)


class Tracker:
    """Online tracker of one scene at a time (reset between scenes).

    step: (1) ego compensation: the live tracks (centre, yaw, velocity in the previous ego frame) are moved
    into the current ego frame with inverse(cur_to_prev). (2) association, as CenterPoint: each detection is
    moved BACK by its own velocity x dt (pub_tracker.py:61-62,74) and compared with the tracks' centres; in
    descending score order each detection takes the nearest free track of its class whose distance is
    <= match_dist[class] (pub_tracker.py:93-94; track_utils.greedy_assignment). (3) life cycle, as UniAD
    (tracker.py:17-41): a matched track takes the detection's box, score and feature; an unmatched track
    scores 0 and moves forward by its velocity x dt (pub_tracker.py:149-152); score >= new_score clears the
    miss count, score < miss_score adds a miss, max_misses misses kill the track; an unmatched detection
    with score >= new_score is born with the next id (0, 1, 2, ... in birth order, by score).
    Output: the tracks matched or born this frame with score >= miss_score, sorted by score."""

    def __init__(self, class_names, new_score=NEW_SCORE, miss_score=MISS_SCORE, max_misses=MAX_MISSES,
                 match_dist=None):
        self.class_names = tuple(class_names)
        if not self.class_names:
            raise ValueError("class_names: expected at least one class, got none")
        if not 0.0 <= miss_score <= new_score <= 1.0:
            raise ValueError(f"expected 0 <= miss_score <= new_score <= 1, got {miss_score}, {new_score}")
        if int(max_misses) != max_misses or max_misses < 1:
            raise ValueError(f"max_misses: expected an integer >= 1, got {max_misses}")
        if match_dist is None:
            unknown = [n for n in self.class_names if nuscenes_name(n) not in CENTERPOINT_DIST]
            if unknown:
                raise ValueError(f"no CenterPoint matching distance for classes {unknown}: pass match_dist")
            match_dist = {n: CENTERPOINT_DIST[nuscenes_name(n)] for n in self.class_names}
        missing = [n for n in self.class_names if n not in match_dist]
        if missing:
            raise ValueError(f"match_dist: expected a distance for every class, missing {missing}")
        self.match_dist = np.array([float(match_dist[n]) for n in self.class_names])   # (C,)
        self.new_score, self.miss_score, self.max_misses = float(new_score), float(miss_score), int(max_misses)
        self.reset()

    def reset(self):
        self.boxes = np.zeros((0, 9))                  # (T, 9) live tracks, in the last frame's ego frame
        self.labels = np.zeros(0, np.int64)
        self.ids = np.zeros(0, np.int64)
        self.misses = np.zeros(0, np.int64)
        self.feats = None                              # (T, C) tensor when features are carried
        self.with_feats = None                         # fixed by the first step of a scene
        self.next_id, self.last_frame, self.started = 0, None, False

    def step(self, dets, cur_to_prev, dt, feats=None, frame=None) -> dict:
        if frame is not None:
            if int(frame) != frame:
                raise ValueError(f"frame: expected an integer, got {frame}")
            if self.last_frame is not None and frame <= self.last_frame:
                raise ValueError(f"scene out of order: frame {frame} after frame {self.last_frame} (reset between scenes)")
        if self.with_feats is not None and self.with_feats != (feats is not None):
            raise ValueError(f"feats: expected {'a tensor' if self.with_feats else 'None'} at every step of a scene, "
                             f"got {'None' if feats is None else 'a tensor'}")
        if feats is not None and self.feats is not None and len(self.feats) and feats.shape[1] != self.feats.shape[1]:
            raise ValueError(f"feats: expected C = {self.feats.shape[1]} as before, got {feats.shape[1]}")
        b, s, lab = _check_dets(dets, len(self.class_names), feats)
        dt = float(dt)
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt: expected a finite number of seconds >= 0, got {dt}")
        T = _check_pose(cur_to_prev, "cur_to_prev") if self.started else np.eye(4)
        self.last_frame = frame if frame is not None else self.last_frame
        self.with_feats, self.started = feats is not None, True

        # (1) previous ego frame -> current: p_cur = inv(cur_to_prev) p_prev; velocity and yaw rotate only
        prev_to_cur = np.linalg.inv(T)
        R, t = prev_to_cur[:3, :3], prev_to_cur[:3, 3]
        tb = self.boxes.copy()                                                        # (T, 9)
        tb[:, :3] = tb[:, :3] @ R.T + t
        tb[:, 6] += math.atan2(R[1, 0], R[0, 0])
        tb[:, 7:9] = tb[:, 7:9] @ R[:2, :2].T
        # (2) CenterPoint association: detection centre - v dt against the track centre, same class only
        back = b[:, :2] - b[:, 7:9] * dt                                              # (N, 2)
        dist = np.linalg.norm(back[:, None] - tb[None, :, :2], axis=-1)               # (N, T)
        ok = (dist <= self.match_dist[lab][:, None]) & (lab[:, None] == self.labels[None])
        order = np.argsort(-s, kind="stable")                                         # by score, first listed first
        track_of = np.full(len(s), -1)
        free = np.ones(len(tb), bool)
        for n in order:
            d = np.where(ok[n] & free, dist[n], np.inf)
            if len(d) and np.isfinite(d.min()):
                track_of[n] = int(np.argmin(d))
                free[track_of[n]] = False
        # (3) UniAD life cycle. Unmatched tracks score 0 and coast on their velocity
        score = np.zeros(len(tb))
        m = track_of >= 0
        tb[track_of[m]], score[track_of[m]] = b[m], s[m]
        tb[free, :2] += tb[free, 7:9] * dt
        misses = np.where(score >= self.new_score, 0, self.misses + ((score < self.miss_score) | free))
        feats_t = self.feats
        if feats is not None:
            feats_t = feats.new_zeros((len(tb), feats.shape[1])) if feats_t is None else feats_t.clone()
            feats_t[torch.as_tensor(track_of[m])] = feats[torch.as_tensor(np.flatnonzero(m))]
        det_of_track = np.full(len(tb), -1)
        det_of_track[track_of[m]] = np.flatnonzero(m)
        born = np.array([n for n in order if track_of[n] < 0 and s[n] >= self.new_score], np.int64)
        new_ids = self.next_id + np.arange(len(born))
        self.next_id += len(born)
        # output: matched this frame with score >= miss_score (such a track never dies), or born
        shown = (det_of_track >= 0) & (score >= self.miss_score)
        out_det = np.concatenate([det_of_track[shown], born])
        out_ids = np.concatenate([self.ids[shown], new_ids])
        alive = misses < self.max_misses
        self.boxes = np.concatenate([tb[alive], b[born]])
        self.labels = np.concatenate([self.labels[alive], lab[born]])
        self.ids = np.concatenate([self.ids[alive], new_ids])
        self.misses = np.concatenate([misses[alive], np.zeros(len(born), np.int64)])
        if feats is not None:
            self.feats = torch.cat([feats_t[torch.as_tensor(np.flatnonzero(alive))], feats[torch.as_tensor(born)]])
        srt = np.argsort(-s[out_det], kind="stable")
        out_det, out_ids = out_det[srt].astype(np.int64), out_ids[srt].astype(np.int64)
        idx = torch.as_tensor(out_det)
        boxes, scores, labels = (torch.as_tensor(dets[k]) for k in ("boxes", "scores", "labels"))
        return {"boxes": boxes[idx], "scores": scores[idx], "labels": labels[idx].long(),
                "track_ids": torch.as_tensor(out_ids), "feats": None if feats is None else feats[idx],
                "det_index": idx}


def track_scene(tracker, dets_per_frame, cur_to_prev_per_frame, dt, feats_per_frame=None):
    """Runs tracker over one scene (after reset): step f gets dets_per_frame[f], cur_to_prev_per_frame[f]
    (ignored at f = 0), dt (seconds; one number or one per frame) and frame = f. -> list of step outputs."""
    F = len(dets_per_frame)
    if F == 0:
        raise ValueError("dets_per_frame: expected at least one frame, got none")
    dts = [dt] * F if np.ndim(dt) == 0 else list(dt)
    feats = [None] * F if feats_per_frame is None else list(feats_per_frame)
    if not (len(cur_to_prev_per_frame) == len(dts) == len(feats) == F):
        raise ValueError(f"expected one entry per frame ({F}), got cur_to_prev {len(cur_to_prev_per_frame)}, "
                         f"dt {len(dts)}, feats {len(feats)}")
    tracker.reset()
    return [tracker.step(d, T, t, f, frame=i) for i, (d, T, t, f) in
            enumerate(zip(dets_per_frame, cur_to_prev_per_frame, dts, feats))]


# --------------------------------------------------------------------------- nuScenes tracking metrics

def _lsap(cost):
    """Min-cost assignment of a finite (R, K) matrix -> (rows, cols), min(R, K) pairs: the shortest
    augmenting path algorithm (Crouse 2016) with scipy.optimize.linear_sum_assignment's visiting order and
    tie rules (a tall matrix is solved transposed; columns are scanned from a list filled in reverse and
    shrunk by moving its last entry into the removed slot; on a tie an unassigned column wins), so that
    equal-cost alternatives resolve as motmetrics' default solver resolves them."""
    if cost.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    tall = cost.shape[1] < cost.shape[0]
    c = (cost.T if tall else cost) - cost.min()                    # scipy works on cost - min(cost)
    nr, nc = c.shape
    u, v = np.zeros(nr), np.zeros(nc)
    col4row, row4col, path = np.full(nr, -1), np.full(nc, -1), np.full(nc, -1)
    for cur in range(nr):
        spc, in_r, in_c = np.full(nc, np.inf), np.zeros(nr, bool), np.zeros(nc, bool)
        remaining, i, low, sink = list(range(nc - 1, -1, -1)), cur, 0.0, -1
        while sink < 0:
            in_r[i], base, best, index = True, low, np.inf, -1
            for it, j in enumerate(remaining):
                r = base + c[i, j] - u[i] - v[j]
                if r < spc[j]:
                    path[j], spc[j] = i, r
                if spc[j] < best or (spc[j] == best and row4col[j] < 0):
                    best, index = spc[j], it
            low, j = best, remaining[index]
            if row4col[j] < 0:
                sink = j
            else:
                i = row4col[j]
            in_c[j] = True
            remaining[index] = remaining[-1]
            remaining.pop()
        u[cur] += low                                              # dual update, then augment along path
        for i in np.flatnonzero(in_r):
            if i != cur:
                u[i] += low - spc[col4row[i]]
        v[in_c] -= low - spc[in_c]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            col4row[i], j = j, col4row[i]
            if i == cur:
                break
    if tall:
        o = np.argsort(col4row)
        return col4row[o], o
    return np.arange(nr), col4row


def _assign(d, valid):
    """motmetrics' min-cost assignment of (2) in _mot_update: d (G, P), valid = its finite entries -> (rows,
    cols) in ascending row order, invalid pairs included (the caller drops them). Where no two candidates
    compete (at most one valid entry per row and per column, as for well separated objects), every valid pair
    is in the assignment: leaving one out would pair its row or column through an expensive edge instead, which
    costs more than any finite distance. So the pairs are read off directly, the same pairs in the same order."""
    if (valid.sum(1) <= 1).all() and (valid.sum(0) <= 1).all():
        return np.nonzero(valid)
    G, P = d.shape
    if valid.all():
        cost = d
    elif valid.any():
        cost = np.where(valid, d, 2 * min(G, P) * (np.abs(d[valid]).max() + 1) + 1)
    else:
        cost = np.zeros_like(d)
    return _lsap(cost)


def _mot_update(oids, hids, d, pairs):
    """One frame of motmetrics 1.4.0 MOTAccumulator.update (mot.py), d (G, P) with NaN = may not pair.
    pairs: the accumulator's object -> hypothesis map of the scene, updated in place.
    (1) an object keeps its previous hypothesis while their distance is finite -> MATCH; (2) the rest by
    min-cost assignment on d with the paired rows / columns NaN, NaN / inf replaced by the constant
    2 min(G, P) (max |finite d| + 1) + 1 (lap.add_expensive_edges) and non-finite pairs dropped; a pair
    whose object was last paired with another hypothesis -> SWITCH, else MATCH; (3) unpaired objects ->
    MISS, (4) unpaired hypotheses -> FP. -> list of (type, object index, hypothesis index)."""
    G, P = len(oids), len(hids)
    o_done, h_done, ev = np.zeros(G, bool), np.zeros(P, bool), []
    if G and P:
        for i in range(G):
            if oids[i] in pairs:
                js = np.flatnonzero(~h_done & (hids == pairs[oids[i]]))
                if len(js) and np.isfinite(d[i, js[0]]):
                    o_done[i] = h_done[js[0]] = True
                    ev.append(("MATCH", i, js[0]))
        d = d.copy()
        d[o_done], d[:, h_done] = np.nan, np.nan
        valid = np.isfinite(d)
        for i, j in zip(*_assign(d, valid)):
            if valid[i, j]:
                ev.append(("SWITCH" if oids[i] in pairs and pairs[oids[i]] != hids[j] else "MATCH", i, j))
                pairs[oids[i]] = hids[j]
                o_done[i] = h_done[j] = True
    ev += [("MISS", i, -1) for i in np.flatnonzero(~o_done)] + [("FP", -1, j) for j in np.flatnonzero(~h_done)]
    return ev


def _frame(d, what, n_classes, scores):
    """One frame's dict -> xyz (K, 3) (z = 0 when boxes have 2 columns), labels, ids, scores (or None)."""
    keys = ("boxes", "labels", "track_ids") + (("scores",) if scores else ())
    missing = [k for k in keys if k not in d]
    if missing:
        raise ValueError(f"{what}: missing {missing} (expected keys {keys})")
    b = to_numpy(d["boxes"]).astype(np.float64)
    lab, ids = to_numpy(d["labels"]).reshape(-1), to_numpy(d["track_ids"]).reshape(-1)
    K = len(lab)
    b = b.reshape(0, 2) if b.size == 0 else b
    if b.ndim != 2 or b.shape[0] != K or b.shape[1] < 2 or len(ids) != K:
        raise ValueError(f"{what}: expected boxes (K, >=2), labels (K,), track_ids (K,), got {tuple(b.shape)}, "
                         f"{K}, {len(ids)}")
    if not np.isfinite(b).all():
        raise ValueError(f"{what}: boxes must be finite (NaN or inf found)")
    if K and (lab.min() < 0 or lab.max() >= n_classes or (lab != np.round(lab)).any()):
        raise ValueError(f"{what}: labels must be integers in [0, {n_classes}), got {np.unique(lab).tolist()}")
    if K and (ids != np.round(ids)).any():
        raise ValueError(f"{what}: track_ids must be integers, got {ids.tolist()}")
    ids = ids.astype(np.int64)
    if len(np.unique(ids)) != K:
        raise ValueError(f"{what}: a track id appears twice in one frame: {ids.tolist()}")
    xyz = np.concatenate([b[:, :3], np.zeros((K, 3 - min(3, b.shape[1])))], 1)
    s = None
    if scores:
        s = to_numpy(d["scores"]).astype(np.float64).reshape(-1)
        if len(s) != K or not np.isfinite(s).all():
            raise ValueError(f"{what}: expected finite scores ({K},), got {len(s)} values")
    return xyz, lab.astype(np.int64), ids, s


def _interpolate(frames, times):
    """loaders.interpolate_tracks: in every frame strictly inside a track's span that lacks it, a box at
    (1 - r) left + r right with r = (t_right - t) / (t_right - t_left) (loaders.py:85: the weight that
    belongs to the LEFT box goes to the right one, so a gap from x = 0 to x = 3 is filled with 2, 1), the
    right box's class, an interpolated score; appended after the frame's own boxes, tracks in order of
    first appearance. A track is its id, whatever its class. frames: list of (xy, labels, ids, scores)."""
    seen = {}                                                      # id -> [(frame, index)] in time order
    for f, (_, _, ids, _) in enumerate(frames):
        for k, i in enumerate(ids.tolist()):
            seen.setdefault(i, []).append((f, k))
    out = []
    for f, (xy, lab, ids, s) in enumerate(frames):
        add = []
        for i, occ in seen.items():
            fs = [g for g, _ in occ]
            if fs[0] < f < fs[-1] and f not in fs:
                (fl, kl), (fr, kr) = occ[bisect(fs, f) - 1], occ[bisect(fs, f)]
                r = float(times[fr] - times[f]) / (times[fr] - times[fl])
                left, right = frames[fl], frames[fr]
                add.append(((1.0 - r) * left[0][kl] + r * right[0][kr], right[1][kr], i,
                            None if s is None else (1.0 - r) * float(left[3][kl]) + r * float(right[3][kr])))
        if add:
            xy = np.concatenate([xy, np.stack([a[0] for a in add])])
            lab = np.concatenate([lab, [a[1] for a in add]])
            ids = np.concatenate([ids, [a[2] for a in add]])
            s = None if s is None else np.concatenate([s, [a[3] for a in add]])
        out.append((xy, lab, ids, s))
    return out


def _scene(pred, gt, si, n_classes, rng):
    """A scene's frames as the devkit's create_tracks leaves them: range filter on the ego-frame BEV
    distance (filter_eval_boxes: ego_dist < range; GT with num_pts == 0 dropped), global x, y, track score =
    mean box score of the filtered boxes (loaders.py:142-154), then GT and predictions interpolated."""
    if len(pred) != len(gt) or not gt:
        raise ValueError(f"scene {si}: expected the same number (>= 1) of pred and gt frames, got {len(pred)}, {len(gt)}")
    stamped = ["timestamp" in g for g in gt]
    if any(stamped) and not all(stamped):
        raise ValueError(f"scene {si}: expected a timestamp in every gt frame or in none, got one in frames "
                         f"{[f for f, s in enumerate(stamped) if s]} of {len(gt)}")
    times = [float(to_numpy(g["timestamp"])) if all(stamped) else f for f, g in enumerate(gt)]
    if any(not b > a for a, b in zip(times, times[1:])) or not np.isfinite(times).all():
        raise ValueError(f"scene {si}: gt timestamps must be finite and increase strictly, got {times}")
    P, G = [], []
    for f, (p, g) in enumerate(zip(pred, gt)):
        T = _check_pose(g["ego_to_global"], f"gts[{si}][{f}]['ego_to_global']") if "ego_to_global" in g else None
        for d, what, out in ((p, f"preds[{si}][{f}]", P), (g, f"gts[{si}][{f}]", G)):
            xyz, lab, ids, s = _frame(d, what, n_classes, out is P)
            if out is P and len(lab) > MAX_BOXES:
                raise ValueError(f"{what}: {len(lab)} boxes, the devkit accepts at most {MAX_BOXES} per sample")
            keep = np.hypot(xyz[:, 0], xyz[:, 1]) < rng[lab]
            if out is G and "num_pts" in d:
                keep &= point_counts(d["num_pts"], len(lab), what) != 0
            xy = (xyz[keep] @ T[:2, :3].T + T[:2, 3]) if T is not None else xyz[keep, :2]
            out.append((xy, lab[keep], ids[keep], None if s is None else s[keep]))
    by_id = {}
    for _, _, ids, s in P:
        for i, v in zip(ids.tolist(), s.tolist()):
            by_id.setdefault(i, []).append(v)
    mean = {i: np.mean(v) for i, v in by_id.items()}
    P = [(xy, lab, ids, np.array([mean[i] for i in ids.tolist()], np.float64)) for xy, lab, ids, _ in P]
    return _interpolate(P, times), _interpolate(G, times)


def _accumulate(P, G, c, thr):
    """TrackingEvaluation.accumulate_threshold (algo.py:211-298) of ONE scene's frames P, G for class c at score
    threshold thr (None: every prediction): the devkit's accumulator is fresh per scene, frames without GT and
    predictions are skipped, centre distances >= 2 m may not pair; the scores of the MATCH events are collected
    (the devkit reads them at thr None, algo.py:277-282). -> dict(MATCH, SWITCH, MISS, FP counts, D = distances
    of MATCH and SWITCH, FRAG, scores)."""
    n = {"MATCH": 0, "SWITCH": 0, "MISS": 0, "FP": 0}
    D, scores, frag = [], [], 0
    pairs, missed = {}, {}
    for (pxy, plab, pid, ps), (gxy, glab, gid, _) in zip(P, G):
        pm = (plab == c) & (ps >= thr) if thr is not None else plab == c
        gm = glab == c
        if not pm.any() and not gm.any():
            continue
        d = np.linalg.norm(gxy[gm][:, None] - pxy[pm][None], axis=-1)                 # (G_c, P_c)
        d[d >= DIST_TH_TP] = np.nan
        ev = _mot_update(gid[gm], pid[pm], d, pairs)
        for typ, i, j in ev:
            n[typ] += 1
            if typ in ("MATCH", "SWITCH"):
                D.append(d[i, j])
            if typ != "FP":
                missed.setdefault(int(gid[gm][i]), []).append(typ == "MISS")
        scores += [ps[pm][j] for typ, _, j in ev if typ == "MATCH"]
    # FRAG (metrics.py:182-203): per GT track, the runs of misses between its first and last non-miss
    for m in missed.values():
        hit = np.flatnonzero(~np.array(m))
        if len(hit):
            span = np.array(m[hit[0]:hit[-1] + 1], int)
            frag += int((np.diff(span) == 1).sum())
    return dict(n, D=np.array(D, np.float64), FRAG=frag, scores=np.array(scores, np.float64))


def _pooled(accs):
    """Scenes' accumulations as the devkit's one pass over them: counts and FRAG summed, D and scores
    concatenated in scene order."""
    out = {k: sum(a[k] for a in accs) for k in ("MATCH", "SWITCH", "MISS", "FP", "FRAG")}
    return dict(out, D=np.concatenate([a["D"] for a in accs]), scores=np.concatenate([a["scores"] for a in accs]))


def _at(a, n_gt):
    """The devkit's per-threshold metrics (metrics.py, motmetrics.metrics) of one class from its accumulation a
    at that threshold (_pooled) and its GT count."""
    tp, ids, fp, fn = a["MATCH"], a["SWITCH"], a["FP"], a["MISS"]
    # MOTAR as coded (metrics.py:127-134): with r = TP / P, (IDS + FP + FN - (1 - r) P) / (r P) = FP / TP,
    # so MOTAR = max(0, 1 - FP / TP) and id switches cancel; undefined (NaN) without a MATCH
    recall = tp / n_gt
    den = recall * n_gt
    motar = np.nan if den == 0 else max(0.0, 1 - ((fn + ids + fp) - (1 - recall) * n_gt) / den)
    det = tp + ids                                                       # motmetrics num_detections
    return {"MOTAR": motar, "MOTA": max(0.0, 1.0 - (fn + ids + fp) / n_gt),
            "MOTP": np.nan if det == 0 else float(np.sum(a["D"])) / det, "RECALL": det / n_gt,
            "TP": tp, "FP": fp, "FN": fn, "IDS": ids, "FRAG": a["FRAG"], "GT": n_gt}


class TrackingScenes:
    """evaluate_tracking in two steps: each scene's preparation (_scene: the devkit's filters, track scores,
    interpolation) once, at construction; then metrics(scene_indices) scores any list of those scenes (a
    bootstrap resample; a scene drawn twice counts twice). metrics() is evaluate_tracking(preds, gts).
    The devkit accumulates each scene afresh, so a scene's events at threshold thr depend only on which of its
    class-c predictions score >= thr; those sets are nested, so on how many do. Each scene's accumulation is
    kept per (scene, class, that count): exact for any threshold and any resample. The thresholds themselves
    come from the resample's pooled match scores, per call."""

    def __init__(self, preds, gts, class_names, class_range=None):
        self.class_names = tuple(class_names)
        if not self.class_names:
            raise ValueError("class_names: expected at least one class, got none")
        if len(preds) != len(gts) or not gts:
            raise ValueError(f"preds and gts: expected the same number (>= 1) of scenes, got {len(preds)} and "
                             f"{len(gts)}")
        C = len(self.class_names)
        rng = class_ranges(self.class_names, TRACKING_RANGE, class_range, "tracking evaluation")
        self.scenes = [_scene(p, g, i, C, rng) for i, (p, g) in enumerate(zip(preds, gts))]
        self.n = len(self.scenes)
        # per scene and class: its class-c prediction scores in every frame (interpolated boxes too), sorted
        self.scores = [[np.sort(np.concatenate([ps[lab == c] for _, lab, _, ps in P])) for c in range(C)]
                       for P, _ in self.scenes]
        self.n_gt = [[sum(int((lab == c).sum()) for _, lab, _, _ in G) for c in range(C)] for _, G in self.scenes]
        self.memo = {}                          # (scene, class, count of its class-c scores >= thr) -> _accumulate

    def _scene_at(self, i, c, thr):
        s = self.scores[i][c]
        k = len(s) if thr is None else len(s) - int(np.searchsorted(s, thr, "left"))     # scores >= thr
        a = self.memo.get((i, c, k))
        if a is None:
            a = self.memo[i, c, k] = _accumulate(*self.scenes[i], c, thr)
        return a

    def _class_metrics(self, idx, c):
        """TrackingEvaluation.accumulate + TrackingEval.evaluate for class c on the scenes idx. No GT: every
        metric NaN (the devkit then leaves the class out of the means and sums)."""
        n_gt = sum(self.n_gt[i][c] for i in idx)
        keys = ("AMOTA", "AMOTP", "MOTAR", "MOTA", "MOTP", "RECALL", "TP", "FP", "FN", "IDS", "FRAG", "GT")
        if n_gt == 0:
            return {k: float("nan") for k in keys}
        # recall points (algo.py:300-343): match scores sorted high to low reach recall k / n_gt; the threshold
        # for recall r in linspace(0.1, 1, 40) is np.interp there; a point above the highest recall is unreached
        s = np.sort(np.concatenate([self._scene_at(i, c, None)["scores"] for i in idx]))[::-1]
        r_pts = np.linspace(MIN_RECALL, 1, N_THRESHOLDS).round(12)
        if len(s):
            rec = np.arange(1, len(s) + 1) / n_gt
            thr = np.interp(r_pts, rec, s, right=0)
            thr[r_pts > rec.max()] = np.nan
        else:
            thr = np.full(N_THRESHOLDS, np.nan)
        cache, rows = {}, []
        for t in thr[::-1]:                                         # the devkit's order: highest recall first
            if not np.isnan(t) and t not in cache:                  # a repeated threshold is computed once
                cache[t] = _at(_pooled([self._scene_at(i, c, t) for i in idx]), n_gt)
            rows.append(None if np.isnan(t) else cache[t])
        if not cache:                                               # nothing matched: metric_worst everywhere
            rows = [{**WORST, "FN": n_gt, "GT": n_gt, "FP": np.nan, "IDS": np.nan, "FRAG": np.nan}] * N_THRESHOLDS
        col = {k: np.array([np.nan if r is None else r[k] for r in rows], np.float64) for k in keys[2:]}
        best = int(np.nanargmax(col["MOTA"]))      # evaluate.py:164-178: the first (highest recall) best MOTA
        out = {k: float(v[best]) for k, v in col.items()}
        # AMOTA / AMOTP (evaluate.py:181-193): mean over the 40 points, an unreached point (or an undefined
        # MOTAR / MOTP) counts as metric_worst (MOTAR 0, MOTP 2 m); NaN only if every point is NaN
        for k, src in (("AMOTA", "MOTAR"), ("AMOTP", "MOTP")):
            v = col[src]
            out[k] = float("nan") if np.isnan(v).all() else float(np.mean(np.where(np.isnan(v), WORST[src], v)))
        return {k: out[k] for k in keys}

    def metrics(self, scene_indices=None):
        """The metrics of evaluate_tracking on the scenes scene_indices (default all, in order)."""
        idx = list(range(self.n) if scene_indices is None else scene_indices)
        if not idx or any(not isinstance(i, (int, np.integer)) or not 0 <= i < self.n for i in idx):
            raise ValueError(f"scene_indices: expected at least one integer scene index in [0, {self.n}), got {idx}")
        names = self.class_names
        per_class = {n: self._class_metrics(idx, c) for c, n in enumerate(names)}
        res = {}
        for k in ("AMOTA", "AMOTP", "RECALL", "MOTAR", "MOTA", "MOTP") + SUMMED:
            v = np.array([per_class[n][k] for n in names])
            mean = float(np.nanmean(v)) if (~np.isnan(v)).any() else float("nan")
            res[k] = float(np.nansum(v)) if k in SUMMED else mean
        res["per_class"] = per_class
        return res


def evaluate_tracking(preds, gts, class_names, class_range=None):
    """The nuScenes tracking metrics (devkit TrackingEval, tracking_nips_2019 config; nuscenes-devkit 1.2.0,
    motmetrics 1.4.0). preds: list over scenes of lists over frames (time order) of dict(boxes (N, >=2),
    scores (N,), labels (N,) indexing class_names, track_ids (N,) integers, unique in a frame); gts: the same
    without scores, optionally with per frame ego_to_global (4, 4), timestamp (any unit, the devkit's
    sample timestamp in us; in every frame of a scene or in none, then the frame index) and num_pts (N,)
    integer LiDAR + radar points per box (GT with 0 points is dropped before interpolation, as the devkit).
    Boxes are in the frame's ego frame (x, y used; z too when ego_to_global is given); with ego_to_global both
    the frame's predictions and GT move to the global frame before interpolation and matching, else the boxes'
    frame is taken as common.
    Pipeline: range filter (ego-frame BEV distance < class_range; default TRACKING_RANGE, cyclist as
    bicycle), track score = mean box score, interpolation of GT and predicted tracks (_interpolate), then per
    class the devkit's accumulation (_accumulate), 40 recall points, MOTAR / MOTP per point, AMOTA / AMOTP,
    and MOTA, MOTAR, MOTP, RECALL, TP (MATCH events), FP, FN, IDS, FRAG, GT at the best-MOTA point.
    Returns dict(AMOTA, AMOTP, RECALL, MOTAR, MOTA, MOTP: NaN-mean over the classes with GT; TP, FP, FN,
    IDS, FRAG: NaN-sum, as TrackingMetrics.compute_metric; per_class {name: the same keys + GT}).
    Undefined as in the devkit (nuscenes-devkit 1.2.0, checked against it): a class with GT and no true
    positive (every prediction a false positive, or none) reaches no recall point and takes metric_worst
    (algo.py:180-193): AMOTA 0, AMOTP 2 m, RECALL 0, MOTA 0, FN = its GT count, FP / IDS / FRAG NaN (summed as
    0); a class without GT is NaN (algo.py:113-115, evaluate.py:185-187) and left out of the means, so with no
    GT of any class every mean is NaN, however many predictions there are (stack_eval records it as absent)."""
    return TrackingScenes(preds, gts, class_names, class_range).metrics()


def tracking_submission(preds, sample_tokens, ego_to_global, class_names, meta):
    """Tracker outputs -> a nuScenes tracking submission dict {"meta": meta, "results": {sample_token:
    [box, ...]}}. preds, sample_tokens, ego_to_global: lists over scenes of lists over frames (preds as
    Tracker.step's: boxes (N, 9) ego frame, scores, labels, track_ids; ego_to_global (4, 4) global_from_ego).
    Each box in the GLOBAL frame: translation (x, y, z), size (w, l, h), rotation (w, x, y, z) quaternion,
    velocity (vx, vy), tracking_id (the scene's track id as a string; the devkit groups ids per scene),
    tracking_name (nuScenes name, targets.nuscenes_name), tracking_score (the box score, as UniAD).
    Only the 7 tracking classes are written (UniAD nuscenes_e2e_dataset.py:797-826); boxes of other
    classes are left out, as the devkit would refuse them."""
    if not len(preds) == len(sample_tokens) == len(ego_to_global):
        raise ValueError(f"preds, sample_tokens, ego_to_global: expected one per scene, got "
                         f"{len(preds)}, {len(sample_tokens)}, {len(ego_to_global)}")
    results = {}
    for si, (scene, toks, poses) in enumerate(zip(preds, sample_tokens, ego_to_global)):
        if not len(scene) == len(toks) == len(poses):
            raise ValueError(f"scene {si}: expected one token and pose per frame, got {len(scene)} frames, "
                             f"{len(toks)} tokens, {len(poses)} poses")
        for f, (p, tok, T) in enumerate(zip(scene, toks, poses)):
            what = f"preds[{si}][{f}]"
            _frame(p, what, len(class_names), True)
            b = to_numpy(p["boxes"]).astype(np.float64)
            if b.size and (b.ndim != 2 or b.shape[1] != 9):
                raise ValueError(f"{what}: expected boxes (N, 9), got {tuple(b.shape)}")
            T = _check_pose(T, f"ego_to_global[{si}][{f}]")
            if tok in results:
                raise ValueError(f"sample token {tok!r} appears twice")
            boxes = []
            for bx, s, c, i in zip(b.reshape(-1, 9), to_numpy(p["scores"]).reshape(-1), to_numpy(p["labels"]).reshape(-1),
                                   to_numpy(p["track_ids"]).reshape(-1)):
                name = nuscenes_name(class_names[int(c)])
                if name not in TRACKING_RANGE:
                    continue
                cy, sy = math.cos(bx[6]), math.sin(bx[6])
                rot = T[:3, :3] @ np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
                boxes.append({"sample_token": tok, "translation": (T[:3, :3] @ bx[:3] + T[:3, 3]).tolist(),
                              "size": [float(bx[4]), float(bx[3]), float(bx[5])],
                              "rotation": [float(v) for v in matrix_to_quat(rot)],
                              "velocity": (T[:3, :3] @ [bx[7], bx[8], 0.0])[:2].tolist(),
                              "tracking_id": str(int(i)), "tracking_name": name, "tracking_score": float(s)})
            results[tok] = boxes
    return {"meta": meta, "results": results}
