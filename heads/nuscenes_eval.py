"""The official nuScenes detection evaluation (nuscenes-devkit 1.2.0, eval/detection: DetectionEval with the
detection_cvpr_2019 config; algo.accumulate / calc_ap / calc_tp), step by step in our own words, and the
nuScenes detection submission writer. Imports numpy, torch (tensors are accepted) and targets.py alone.

Entry points: `evaluate_detections`, `DetectionMatches` (match once, score many subsets), `nuscenes_submission`.
Boxes are in the sample's ego frame, (K, 9) = x, y, z, l, w, h, yaw, vx, vy, as heads/detect.decode writes them.
"""
import math

import numpy as np
import torch

from targets import ATTRIBUTE_NAMES, CLASS_ATTRIBUTES, NUSCENES_CLASSES, nuscenes_name

DIST_THS = (0.5, 1.0, 2.0, 4.0)  # centre-distance matching thresholds, m
DIST_TH_TP = 2.0                 # true-positive errors are measured at this threshold
MIN_RECALL = MIN_PRECISION = 0.1
MEAN_AP_WEIGHT = 5
N_RECALL = 101                   # recall sampled at 0, 0.01, ..., 1
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_FLAT = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}
# not a devkit metric: the velocity error the same matched boxes would have with every predicted velocity 0
# (|GT velocity|), the floor a detector that learned no velocity reaches (matching never reads velocity)
VEL_ZERO = "vel_err_zero"
ERRORS = TP_METRICS + (VEL_ZERO,)                # what accumulate interpolates
# evaluation range per class: boxes with BEV distance to the ego >= range are dropped, GT and predictions
CLASS_RANGE = {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50, "pedestrian": 40,
               "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30}
# TP errors the devkit does not define for a class (reported NaN, left out of the class means)
UNDEFINED_TP = {"traffic_cone": ("orient_err", "vel_err", "attr_err"), "barrier": ("vel_err", "attr_err")}

def to_numpy(x):
    """A tensor or array-like -> numpy array (detached, on the CPU)."""
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def point_counts(c, n, what):
    """A sample's num_pts (LiDAR + radar points per GT box, the devkit drops boxes with none) -> int64 (n,),
    checked: one non-negative integer per box, else a ValueError naming `what`['num_pts']."""
    c = to_numpy(c)
    c = c.reshape(0) if n == 0 and c.size == 0 else c
    if c.shape != (n,):
        raise ValueError(f"{what}['num_pts']: expected shape ({n},) (one count per GT box), got {c.shape}")
    if c.dtype == bool or not np.issubdtype(c.dtype, np.number) or \
            not (np.isfinite(c) & (c >= 0) & (c == np.round(c))).all():
        raise ValueError(f"{what}['num_pts']: expected integer point counts >= 0, got {c.tolist()}")
    return c.astype(np.int64)


def yaw_diff(a, b, period=2 * np.pi):
    """|smallest angle from b to a| with the given period (the devkit's angle_diff):
    d = (a - b + period / 2) mod period - period / 2, shifted by -2 pi where above pi; in [0, pi]."""
    d = (a - b + period / 2) % period - period / 2
    return np.abs(np.where(d > np.pi, d - 2 * np.pi, d))


def scale_iou(sa, sb):
    """IoU of boxes with sizes sa, sb (N, 3) aligned at one centre and orientation:
    prod(min(sa, sb)) / (prod(sa) + prod(sb) - prod(min(sa, sb)))."""
    inter = np.prod(np.minimum(sa, sb), 1)
    return inter / (np.prod(sa, 1) + np.prod(sb, 1) - inter)


def cummean(x):
    """NaN-aware running mean of x (T,): mean of the non-NaN values up to each position (0 before the
    first one); all NaN -> ones (the devkit: an error never defined counts as 1)."""
    if np.isnan(x).all():
        return np.ones(len(x))
    s, n = np.nancumsum(x.astype(np.float64)), np.cumsum(~np.isnan(x))
    return np.divide(s, n, out=np.zeros_like(s), where=n != 0)


def devkit_order(scores):
    """Processing order of predictions: descending score; among equal scores the later-listed first.
    The devkit sorts (score, index) pairs ascending and reverses the list; a stable ascending argsort,
    reversed, is the same permutation."""
    return np.argsort(scores, kind="stable")[::-1]


def _no_predictions():
    """The devkit's DetectionMetricData.no_predictions(): precision and confidence 0, every TP error 1."""
    z, one = np.zeros(N_RECALL), np.ones(N_RECALL)
    return {"precision": z, "confidence": z, **{k: one for k in ERRORS}}


def match_sample(p, g, c, dist_th, period=2 * np.pi):
    """One sample's part of the devkit's accumulate for class c at one threshold: its predictions of class c
    visited in devkit_order, each taking the nearest (BEV centre distance; the first GT on a tie) GT of the
    sample and class not yet taken, a TP if that distance < dist_th. A GT can only match a prediction of its
    own sample, so this equals the devkit's global visit restricted to the sample.
    -> (scores (P_c,), tp (P_c,) bool, {error: (P_c,)} against the matched GT, n_gt of class c)."""
    pm, gm = np.flatnonzero(p["labels"] == c), np.flatnonzero(g["labels"] == c)
    order = devkit_order(p["scores"][pm])
    match = np.full(len(pm), -1)                              # matched GT (index into gm), -1 = FP
    if len(gm) and len(pm):
        dist = np.linalg.norm(p["boxes"][pm, None, :2] - g["boxes"][None, gm, :2], axis=-1)  # (P_c, G_c)
        free = np.ones(len(gm), bool)
        for n in order:
            d = np.where(free, dist[n], np.inf)
            j = int(np.argmin(d))                             # the first minimum, as the devkit's strict <
            if d[j] < dist_th:
                match[n], free[j] = j, False
    # errors against the matched GT; a FP gets a placeholder partner (its errors are never read: only the
    # TPs enter the running means of pool_matches)
    q, gb = p["boxes"][pm], g["boxes"][gm][np.maximum(match, 0)] if len(gm) else p["boxes"][pm]
    e = {"trans_err": np.linalg.norm(q[:, :2] - gb[:, :2], axis=1),
         "scale_err": 1 - scale_iou(gb[:, 3:6], q[:, 3:6]),
         "orient_err": yaw_diff(gb[:, 6], q[:, 6], period),
         "vel_err": np.linalg.norm(q[:, 7:9] - gb[:, 7:9], axis=1), VEL_ZERO: np.linalg.norm(gb[:, 7:9], axis=1)}
    if len(gm):
        e.update({k: np.where(g["velocity_valid"][gm][np.maximum(match, 0)], e[k], np.nan)
                  for k in ("vel_err", VEL_ZERO)})
        ga = g["attributes"][gm][np.maximum(match, 0)]        # GT without attribute: NaN (devkit's '')
        e["attr_err"] = np.where(ga < 0, np.nan, (ga != p["attributes"][pm]).astype(np.float64))
    else:
        e["attr_err"] = np.zeros(len(pm))
    return p["scores"][pm], match >= 0, e, len(gm)


def pool_matches(matches):
    """The rest of the devkit's accumulate: the samples' match_sample results, pooled in sample order and
    visited in devkit_order; precision = cum TP / (cum TP + cum FP) and recall = cum TP / n_gt, precision
    and score (confidence) sampled at recall r = 0, 0.01, ..., 1 by linear interpolation (np.interp, 0
    beyond the highest recall). Each TP error: the cummean over the TPs in order, interpolated over the
    confidence, err(r) = interp(conf(r); TP scores, running means). No GT, or no TP: _no_predictions().
    Returns dict(precision, confidence, the TP_METRICS and VEL_ZERO) of (101,)."""
    n_gt = sum(m[3] for m in matches)
    if n_gt == 0:
        return _no_predictions()
    scores = np.concatenate([m[0] for m in matches]).astype(np.float64)
    order = devkit_order(scores)
    tp, conf = np.concatenate([m[1] for m in matches])[order], scores[order]
    if not tp.any():
        return _no_predictions()
    ctp = np.cumsum(tp).astype(np.float64)
    cfp = np.cumsum(~tp).astype(np.float64)
    prec, rec = ctp / (ctp + cfp), ctp / n_gt
    r = np.linspace(0, 1, N_RECALL)
    out = {"precision": np.interp(r, rec, prec, right=0), "confidence": np.interp(r, rec, conf, right=0)}
    tp_conf = conf[tp]
    for k in ERRORS:
        run = cummean(np.concatenate([m[2][k] for m in matches])[order][tp])
        # np.interp needs increasing x: both confidence axes reversed, and the result back
        out[k] = np.interp(out["confidence"][::-1], tp_conf[::-1], run[::-1])[::-1]
    return out


def accumulate(P, G, c, dist_th, period=2 * np.pi):
    """The devkit's accumulate for class c and one threshold on samples P / G (evaluate_detections'
    normalised form): match_sample per sample, then pool_matches."""
    return pool_matches([match_sample(p, g, c, dist_th, period) for p, g in zip(P, G)])


def calc_ap(md):
    """AP = mean over the recall samples above MIN_RECALL (r = 0.11 ... 1: 90 of them) of
    max(0, precision - MIN_PRECISION), divided by (1 - MIN_PRECISION)."""
    prec = md["precision"][round(100 * MIN_RECALL) + 1:] - MIN_PRECISION
    return float(np.mean(np.clip(prec, 0, None))) / (1.0 - MIN_PRECISION)


def calc_tp(md, metric):
    """TP error = mean of the interpolated error over the recall samples from the first above
    MIN_RECALL to the highest recall reached (the last sample with non-zero confidence); 1 when the
    highest recall reached is not above MIN_RECALL."""
    first = round(100 * MIN_RECALL) + 1
    nz = np.flatnonzero(md["confidence"])
    last = nz[-1] if len(nz) else 0
    return 1.0 if last < first else float(np.mean(md[metric][first:last + 1]))


def _nanmean(v):
    v = [x for x in v if not np.isnan(x)]
    return float(np.mean(v)) if v else float("nan")


def _normalise(items, what, n_classes, keys, racks=None):
    out, racks = [], [] if racks is None else racks
    for i, d in enumerate(items):
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"{what}[{i}]: missing {missing} (expected keys {keys})")
        b = to_numpy(d["boxes"]).astype(np.float64).reshape(-1, 9) if to_numpy(d["boxes"]).size else np.zeros((0, 9))
        lab = to_numpy(d["labels"]).astype(np.int64).reshape(-1)
        if len(b) != len(lab) or (len(lab) and (lab.min() < 0 or lab.max() >= n_classes)):
            raise ValueError(f"{what}[{i}]: expected boxes (K, 9) and labels (K,) in [0, {n_classes}), got "
                             f"{tuple(to_numpy(d['boxes']).shape)} and {lab.tolist()}")
        if len(b) and not (b[:, 3:6] > 0).all():
            raise ValueError(f"{what}[{i}]: box sizes (l, w, h) must be > 0 (the devkit asserts it)")
        K = len(b)
        e = {"boxes": b, "labels": lab,
             "attributes": to_numpy(d["attributes"]).astype(np.int64).reshape(K) if "attributes" in d else np.full(K, -1),
             "velocity_valid": to_numpy(d["velocity_valid"]).astype(bool).reshape(K) if "velocity_valid" in d
             else np.ones(K, bool)}
        if "scores" in keys:
            e["scores"] = to_numpy(d["scores"]).astype(np.float64).reshape(K)
            if not np.isfinite(e["scores"]).all():
                raise ValueError(f"{what}[{i}]: scores must be finite")
        if "num_pts" in d:
            e["num_pts"] = to_numpy(d["num_pts"]).astype(np.int64).reshape(K)
        out.append(e)
        if "bike_racks" in d:                                   # per sample, not per box: kept aside
            racks.append(to_numpy(d["bike_racks"]).astype(np.float64).reshape(-1, 7))
    return out


def _keep(d, m):
    return {k: v[m] for k, v in d.items()}


def in_boxes(xyz, boxes):
    """(N,) bool: point xyz (N, 3) inside (boundary included) any box (R, 7) x, y, z, l, w, h, yaw: in the
    box frame |dx| <= l / 2, |dy| <= w / 2, |dz| <= h / 2 (the devkit's points_in_box for a yaw-only box)."""
    if len(boxes) == 0 or len(xyz) == 0:
        return np.zeros(len(xyz), bool)
    d = xyz[:, None] - boxes[None, :, :3]                                  # (N, R, 3)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    inside = (np.abs(lx) <= boxes[:, 3] / 2) & (np.abs(ly) <= boxes[:, 4] / 2) & (np.abs(d[..., 2]) <= boxes[:, 5] / 2)
    return inside.any(1)


def evaluate_detections(preds, gts, class_names=NUSCENES_CLASSES, class_range=None):
    """The nuScenes detection metrics (DetectionEval, detection_cvpr_2019 config).

    preds: list (N samples) of dict(boxes (K, 9), scores (K,), labels (K,), attributes (K,) optional);
    gts: list (N) of dict(boxes (G, 9), labels (G,), and optional attributes (G,), num_pts (G,),
    velocity_valid (G,)); boxes as data.py's (ego frame x, y, z, l, w, h, yaw, vx, vy; m, rad, m/s),
    labels index class_names, attributes index ATTRIBUTE_NAMES (-1 = none). Missing attributes
    count as none (GT: no attribute error; prediction: wrong), missing velocity_valid as valid.
    Before matching, as the devkit's filter_eval_boxes: GT and predictions at BEV distance from the ego
    >= class_range[class] are dropped (default CLASS_RANGE, "cyclist" as "bicycle"), and where the GT
    carries num_pts (LiDAR + radar points; the nuScenes reader does), GT boxes with num_pts == 0, and
    where it carries bike_racks (per sample (R, 7), boxes as above without velocity), bicycle and
    motorcycle GT and predictions whose centre lies in a rack (in_boxes).
    Per class: accumulate at each threshold in DIST_THS, AP = calc_ap; TP errors (calc_tp) at 2 m:
    trans_err = BEV centre distance (m), scale_err = 1 - scale_iou, orient_err = yaw_diff (period pi
    for barrier, else 2 pi; rad), vel_err = L2 of (vx, vy) (m/s), attr_err = 1 - attribute accuracy;
    NaN where UNDEFINED_TP. A class without GT gets AP 0 and TP errors 1 (the devkit's no_predictions)
    and enters every mean. mAP = mean over classes of the mean AP over thresholds; each mTP = mean over
    classes, NaNs left out; tp_score = max(0, 1 - mTP);
        NDS = (MEAN_AP_WEIGHT mAP + sum over the 5 TP metrics of tp_score) / (MEAN_AP_WEIGHT + 5).
    Returns the devkit's metrics_summary (label_aps {class: {dist: AP}}, mean_dist_aps, mean_ap,
    label_tp_errors, tp_errors, tp_scores, nd_score), flat mAP, mATE, mASE, mAOE, mAVE, mAAE, NDS, the
    extra nd_score_without_attr / NDS_without_attr = (5 mAP + the 4 scores other than attr) / 9 (a
    detector without attributes), the extra mAVE_zero (mAVE of the same matched boxes with every predicted
    velocity 0: vel_err = |GT velocity|; set beside mAVE it shows how much velocity was learned), and
    n_gt / n_pred {class: count after filtering}."""
    return DetectionMatches(preds, gts, class_names, class_range).metrics()


class DetectionMatches:
    """evaluate_detections in two steps: the per-sample work (the devkit's filters and each sample's matches
    at every class and threshold, match_sample) once, at construction; then metrics(indices) scores any
    list of those samples (a bootstrap resample; a sample drawn twice counts twice, in the list's order).
    metrics(range(N)) is evaluate_detections(preds, gts)."""

    def __init__(self, preds, gts, class_names=NUSCENES_CLASSES, class_range=None):
        if len(preds) != len(gts):
            raise ValueError(f"preds and gts: expected one entry per sample, got {len(preds)} and {len(gts)}")
        self.class_names = tuple(class_names)
        P, G = _filtered(preds, gts, self.class_names, class_range)
        self.rules = [nuscenes_name(n) for n in self.class_names]
        self.n = len(G)
        # matches[i][c][t]: sample i, class c, threshold t (DIST_THS order)
        self.matches = [[[match_sample(p, g, c, t, np.pi if rule == "barrier" else 2 * np.pi) for t in DIST_THS]
                         for c, rule in enumerate(self.rules)] for p, g in zip(P, G)]
        self.n_pred = [[int((p["labels"] == c).sum()) for c in range(len(self.rules))] for p in P]

    def metrics(self, indices=None):
        """The metrics of evaluate_detections on the samples `indices` (default all, in order)."""
        idx = range(self.n) if indices is None else indices
        names, tp_at = self.class_names, DIST_THS.index(DIST_TH_TP)
        label_aps, label_tp, vel_zero = {}, {}, []
        for c, (name, rule) in enumerate(zip(names, self.rules)):
            mds = [pool_matches([self.matches[i][c][t] for i in idx]) for t in range(len(DIST_THS))]
            label_aps[name] = {t: calc_ap(md) for t, md in zip(DIST_THS, mds)}
            label_tp[name] = {k: float("nan") if k in UNDEFINED_TP.get(rule, ()) else calc_tp(mds[tp_at], k)
                              for k in TP_METRICS}
            vel_zero.append(float("nan") if "vel_err" in UNDEFINED_TP.get(rule, ()) else calc_tp(mds[tp_at], VEL_ZERO))
        mean_dist_aps = {n: float(np.mean(list(v.values()))) for n, v in label_aps.items()}
        mean_ap = float(np.mean(list(mean_dist_aps.values())))
        tp_errors = {k: _nanmean([label_tp[n][k] for n in names]) for k in TP_METRICS}
        tp_scores = {k: max(0.0, 1.0 - e) for k, e in tp_errors.items()}     # a NaN error scores 0, as the devkit
        nds = (MEAN_AP_WEIGHT * mean_ap + sum(tp_scores.values())) / (MEAN_AP_WEIGHT + len(tp_scores))
        nds_na = (MEAN_AP_WEIGHT * mean_ap + sum(v for k, v in tp_scores.items() if k != "attr_err")) / (MEAN_AP_WEIGHT + 4)
        res = {"label_aps": label_aps, "mean_dist_aps": mean_dist_aps, "mean_ap": mean_ap, "label_tp_errors": label_tp,
               "tp_errors": tp_errors, "tp_scores": tp_scores, "nd_score": float(nds),
               "nd_score_without_attr": float(nds_na),
               "n_gt": {n: sum(self.matches[i][c][0][3] for i in idx) for c, n in enumerate(names)},
               "n_pred": {n: sum(self.n_pred[i][c] for i in idx) for c, n in enumerate(names)}}
        res.update(mAP=mean_ap, NDS=float(nds), NDS_without_attr=float(nds_na), mAVE_zero=_nanmean(vel_zero),
                   **{TP_FLAT[k]: v for k, v in tp_errors.items()})
        return res


def class_ranges(class_names, table, class_range=None, what="evaluation"):
    """(C,) evaluation range per class (m): class_range {name: metres}, else the devkit's `table` by nuScenes
    name ("cyclist" as "bicycle"); a class in neither is refused."""
    if class_range is None:
        unknown = [n for n in class_names if nuscenes_name(n) not in table]
        if unknown:
            raise ValueError(f"no {what} range for classes {unknown}: pass class_range {{name: metres}}")
        class_range = {n: table[nuscenes_name(n)] for n in class_names}
    missing = [n for n in class_names if n not in class_range]
    if missing:
        raise ValueError(f"class_range: expected a range for every class, missing {missing}")
    return np.array([float(class_range[n]) for n in class_names])


def _filtered(preds, gts, class_names, class_range):
    """The inputs normalised and filtered as the devkit's filter_eval_boxes (see evaluate_detections)."""
    C = len(class_names)
    P = _normalise(preds, "preds", C, ("boxes", "scores", "labels"))
    racks = []
    G = _normalise(gts, "gts", C, ("boxes", "labels"), racks)
    if racks and len(racks) != len(G):
        raise ValueError(f"gts: bike_racks given for {len(racks)} of {len(G)} samples (all or none)")
    rng = class_ranges(class_names, CLASS_RANGE, class_range)
    P = [_keep(p, np.hypot(p["boxes"][:, 0], p["boxes"][:, 1]) < rng[p["labels"]]) for p in P]
    G = [_keep(g, (np.hypot(g["boxes"][:, 0], g["boxes"][:, 1]) < rng[g["labels"]]) &
               (g["num_pts"] != 0 if "num_pts" in g else True)) for g in G]
    if racks:                                           # bicycles / motorcycles centred in a bike rack
        cyc = np.array([nuscenes_name(n) in ("bicycle", "motorcycle") for n in class_names])
        P = [_keep(p, ~(cyc[p["labels"]] & in_boxes(p["boxes"][:, :3], r))) for p, r in zip(P, racks)]
        G = [_keep(g, ~(cyc[g["labels"]] & in_boxes(g["boxes"][:, :3], r))) for g, r in zip(G, racks)]
    return P, G


def matrix_to_quat(r):
    """(3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0. P[i, j] = 4 q_i q_j; the row of
    the largest diagonal entry gives q without cancellation."""
    p = np.array([[1 + r[0, 0] + r[1, 1] + r[2, 2], r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]],
                  [r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]],
                  [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]],
                  [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 - r[0, 0] - r[1, 1] + r[2, 2]]])
    k = int(np.argmax(np.diag(p)))
    q = p[k] / (2 * math.sqrt(p[k, k]))
    return q if q[0] >= 0 else -q


def nuscenes_submission(preds, sample_tokens, ego_to_global, class_names, meta):
    """Predictions (ego frame, as evaluate_detections') -> a nuScenes detection submission dict:
    {"meta": meta, "results": {sample_token: [box, ...]}}, each box in the GLOBAL frame: translation
    (x, y, z centre), size (w, l, h), rotation (w, x, y, z quaternion), velocity (vx, vy), detection_name,
    detection_score, attribute_name (the predicted one; '' where there is none or the class has none: the
    devkit then counts it wrong, as evaluate_detections). ego_to_global: per sample (4, 4) global_from_ego."""
    if not len(preds) == len(sample_tokens) == len(ego_to_global):
        raise ValueError(f"preds, sample_tokens, ego_to_global: expected one per sample, got "
                         f"{len(preds)}, {len(sample_tokens)}, {len(ego_to_global)}")
    results = {}
    for p, tok, T in zip(_normalise(preds, "preds", len(class_names), ("boxes", "scores", "labels")),
                         sample_tokens, ego_to_global):
        T = to_numpy(T).astype(np.float64)
        boxes = []
        for b, s, c, a in zip(p["boxes"], p["scores"], p["labels"], p["attributes"]):
            name = class_names[c]
            allowed = CLASS_ATTRIBUTES[nuscenes_name(name)]
            attr = ATTRIBUTE_NAMES[a] if a >= 0 and ATTRIBUTE_NAMES[a] in allowed else ""
            cy, sy = math.cos(b[6]), math.sin(b[6])
            rot = T[:3, :3] @ np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
            boxes.append({"sample_token": tok, "translation": (T[:3, :3] @ b[:3] + T[:3, 3]).tolist(),
                          "size": [float(b[4]), float(b[3]), float(b[5])],
                          "rotation": [float(v) for v in matrix_to_quat(rot)],
                          "velocity": (T[:3, :3] @ [b[7], b[8], 0.0])[:2].tolist(), "detection_name": nuscenes_name(name),
                          "detection_score": float(s), "attribute_name": attr})
        results[tok] = boxes
    return {"meta": meta, "results": results}
