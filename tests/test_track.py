import math

import numpy as np
import pytest
import torch

from heads import track
from heads.track import Tracker, evaluate_tracking, track_scene, tracking_submission

CLASSES = ("car", "truck", "pedestrian", "cyclist")
CAR, TRUCK, PED = 0, 1, 2
DT = 0.5


def pose(x, y, yaw):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = x, y
    return T


# the world of the scenario, 7 frames at 0.5 s: name -> (class, world centre and velocity at frame f)
WORLD = {"A": (CAR, lambda f: ((5.0 * f, 1.0), (10.0, 0.0))),           # A and B cross, 2 m apart at f = 2
         "B": (CAR, lambda f: ((20.0 - 5.0 * f, -1.0), (-10.0, 0.0))),
         "C": (PED, lambda f: ((15.0, 8.0), (0.0, 0.0))),
         "D": (TRUCK, lambda f: ((20.0, -10.0), (0.0, 0.0))),
         "E": (PED, lambda f: ((5.0, 5.0), (0.0, 0.0)))}
# detections per frame: name -> score. A scores 0.3 at f5 (matched, a miss, not shown); C is missed at f3,
# scores 0.37 at f4 (shown, the miss count stays); D is missed at f1..f5 (dies) and returns at f6; E (0.3)
# is never born
DETS = [{"A": 0.9, "B": 0.8, "D": 0.9, "E": 0.3}, {"A": 0.9, "B": 0.8, "C": 0.5}, {"A": 0.9, "B": 0.8, "C": 0.5},
        {"A": 0.9, "B": 0.8}, {"A": 0.9, "B": 0.8, "C": 0.37}, {"A": 0.3, "B": 0.8, "C": 0.6},
        {"A": 0.9, "B": 0.8, "C": 0.5, "D": 0.9}]
# ids worked out by hand: births in score order (A and D tie at 0.9: the first listed first)
EXPECTED = [{"A": 0, "D": 1, "B": 2}, {"A": 0, "B": 2, "C": 3}, {"A": 0, "B": 2, "C": 3}, {"A": 0, "B": 2},
            {"A": 0, "B": 2, "C": 3}, {"B": 2, "C": 3}, {"A": 0, "B": 2, "C": 3, "D": 4}]
EGO_1 = [pose(2.0 * f, 0.3 * f, 0.1 * f) for f in range(7)]
EGO_2 = [pose(-1.0 * f, 1.5 * f, -0.25 * f) for f in range(7)]


def ego_box(name, f, T):
    """The object's box in the ego frame of pose T (ego_to_global)."""
    c, fn = WORLD[name]
    (x, y), (vx, vy) = fn(f)
    inv = np.linalg.inv(T)
    p = inv @ np.array([x, y, 0.0, 1.0])
    v = inv[:2, :2] @ np.array([vx, vy])
    yaw = -math.atan2(T[1, 0], T[0, 0])
    return [p[0], p[1], 0.0, 4.0, 2.0, 1.5, yaw, v[0], v[1]], c


def scenario(ego):
    dets, names = [], []
    for f, d in enumerate(DETS):
        rows = [ego_box(n, f, ego[f]) for n in d]
        dets.append({"boxes": torch.tensor([r[0] for r in rows], dtype=torch.float64),
                     "scores": torch.tensor(list(d.values()), dtype=torch.float64),
                     "labels": torch.tensor([r[1] for r in rows])})
        names.append(list(d))
    cur_to_prev = [np.eye(4)] + [np.linalg.inv(ego[f - 1]) @ ego[f] for f in range(1, 7)]
    return dets, names, cur_to_prev


def ids_by_name(outs, names):
    return [{names[f][int(i)]: int(t) for i, t in zip(o["det_index"], o["track_ids"])} for f, o in enumerate(outs)]


def test_tracker_hand_scenario_ids_scores_feats():
    dets, names, c2p = scenario(EGO_1)
    feats = [torch.arange(len(d["scores"]) * 3, dtype=torch.float32).reshape(-1, 3) + 100 * f
             for f, d in enumerate(dets)]
    outs = track_scene(Tracker(CLASSES), dets, c2p, DT, feats)
    assert ids_by_name(outs, names) == EXPECTED
    for o, d, ft in zip(outs, dets, feats):
        assert (o["scores"][1:] <= o["scores"][:-1]).all()                      # sorted by score
        assert (o["scores"] >= track.MISS_SCORE).all()
        assert torch.equal(o["boxes"], d["boxes"][o["det_index"]]) and torch.equal(o["feats"], ft[o["det_index"]])
        assert o["track_ids"].dtype == torch.int64 and o["det_index"].dtype == torch.int64
    # one more tolerated miss keeps D alive through f1..f5: it comes back with its id
    assert ids_by_name(track_scene(Tracker(CLASSES, max_misses=6), dets, c2p, DT), names)[6]["D"] == 1


def test_ego_compensation_same_world_same_ids():
    d1, n1, c1 = scenario(EGO_1)
    d2, n2, c2 = scenario(EGO_2)
    assert ids_by_name(track_scene(Tracker(CLASSES), d2, c2, DT), n2) == EXPECTED
    # ignoring the ego motion breaks the pedestrian (1 m gate) and the static truck tracks
    wrong = ids_by_name(track_scene(Tracker(CLASSES), d1, [np.eye(4)] * 7, DT), n1)
    assert wrong != EXPECTED and wrong[2]["C"] != EXPECTED[2]["C"]


def test_tracker_bad_input():
    dets, _, c2p = scenario(EGO_1)
    tr = Tracker(CLASSES)
    tr.step(dets[0], c2p[0], DT, frame=3)
    for f in (3, 2):
        with pytest.raises(ValueError, match="scene out of order"):
            tr.step(dets[1], c2p[1], DT, frame=f)
    bad = {**dets[1], "boxes": dets[1]["boxes"].clone()}
    bad["boxes"][0, 1] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        tr.step(bad, c2p[1], DT, frame=4)
    with pytest.raises(ValueError, match=r"\(N, 9\)"):
        tr.step({**dets[1], "boxes": dets[1]["boxes"][:, :7]}, c2p[1], DT, frame=4)
    with pytest.raises(ValueError, match="labels"):
        tr.step({**dets[1], "labels": dets[1]["labels"] + 5}, c2p[1], DT, frame=4)
    with pytest.raises(ValueError, match="cur_to_prev"):
        tr.step(dets[1], np.eye(3), DT, frame=4)
    with pytest.raises(ValueError, match="matching distance"):
        Tracker(("car", "barrier"))


def eval_inputs(ego):
    """The tracker's outputs on the scenario and the scenario's GT (every object in every frame it exists)."""
    dets, _, c2p = scenario(ego)
    outs = track_scene(Tracker(CLASSES), dets, c2p, DT)
    gt_names = [["A", "B", "D"] + (["C"] if f >= 1 else ["E"]) for f in range(7)]
    gts = []
    for f, ns in enumerate(gt_names):
        rows = [ego_box(n, f, ego[f]) for n in ns]
        gts.append({"boxes": np.array([r[0] for r in rows]), "labels": np.array([r[1] for r in rows]),
                    "track_ids": np.array(["ABCDE".index(n) for n in ns]), "ego_to_global": ego[f]})
    return outs, gts


def test_evaluate_tracking_on_the_scenario_by_hand():
    outs, gts = eval_inputs(EGO_1)
    r = evaluate_tracking([outs], [gts], CLASSES)
    pc = r["per_class"]
    # car: A (mean score 0.9; its f5 gap is interpolated) and B (0.8) match every GT box, no FP: MOTAR 1 at
    # all 40 recall points
    assert pc["car"]["AMOTA"] == pytest.approx(1.0) and pc["car"]["AMOTP"] == pytest.approx(0.0, abs=1e-9)
    assert pc["car"]["IDS"] == 0 and pc["car"]["RECALL"] == 1.0
    # truck: GT D in 7 frames; id 1 at f0 (MATCH), id 4 at f6 (SWITCH). One MATCH score -> recall 1/7
    # reaches 2 of the 40 points (0.1, 0.1231); there MOTAR = 1 - FP/TP = 1, MOTP 0; elsewhere 0 and 2 m
    assert pc["truck"]["AMOTA"] == pytest.approx(2 / 40) and pc["truck"]["AMOTP"] == pytest.approx(38 * 2 / 40)
    assert pc["truck"]["IDS"] == 1 and pc["truck"]["MOTA"] == pytest.approx(1 - 6 / 7)
    assert pc["truck"]["RECALL"] == pytest.approx(2 / 7) and pc["truck"]["FN"] == 5
    assert pc["truck"]["FRAG"] == 1                                 # tracked, 5 misses, tracked again
    # pedestrian: GT C (6 frames) + E (1); C's track (its f3 gap interpolated) matches 6 -> recall 6/7
    # reaches 33 points (0.1 + 0.9 k / 39 <= 6/7 for k <= 32); MOTA = 1 - 1/7
    assert pc["pedestrian"]["AMOTA"] == pytest.approx(33 / 40)
    assert pc["pedestrian"]["AMOTP"] == pytest.approx(7 * 2 / 40)
    assert pc["pedestrian"]["MOTA"] == pytest.approx(6 / 7) and pc["pedestrian"]["FN"] == 1
    # cyclist: no GT -> NaN, left out of the mean
    assert all(math.isnan(v) for v in pc["cyclist"].values())
    assert r["AMOTA"] == pytest.approx((1 + 2 / 40 + 33 / 40) / 3) and r["IDS"] == 1
    # the same scenes under another ego motion, and the scene twice (ids are per scene): same scores,
    # counts doubled
    outs2, gts2 = eval_inputs(EGO_2)
    r2 = evaluate_tracking([outs, outs2], [gts, gts2], CLASSES)
    for k in ("AMOTA", "AMOTP", "MOTA", "RECALL"):
        assert r2[k] == pytest.approx(r[k])
    for k in ("IDS", "TP", "FN", "FP"):
        assert r2[k] == 2 * r[k]


def frames(xs, ids, scores=None, label=CAR):
    """One scene, one box per listed frame entry: xs[f] = list of x (y = 0), ids[f] the track ids."""
    out = []
    for f, (x, i) in enumerate(zip(xs, ids)):
        d = {"boxes": np.array([[v, 0.0] for v in x]).reshape(-1, 2), "labels": np.full(len(x), label),
             "track_ids": np.array(i, np.int64)}
        if scores is not None:
            d["scores"] = np.array(scores[f], np.float64)
        out.append(d)
    return out


def test_interpolation_reversed_weights():
    # a GT track at x = 0 (f0) and x = 3 (f3): the devkit fills f1, f2 with 2, 1 (loaders.py:85)
    def frame(x):
        return (np.array([[x, 0.0]]), np.array([0]), np.array([7]), None) if x is not None else \
            (np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int), None)
    G = [frame(0.0), frame(None), frame(None), frame(3.0)]
    filled = track._interpolate(G, [0, 1, 2, 3])
    assert [f[0][:, 0].tolist() for f in filled] == [[0.0], [2.0], [1.0], [3.0]]
    # through the metric: predictions at 2, 1 in the gap sit exactly on the interpolated GT (MOTP 0);
    # at the true 1, 2 they would be 1 m off
    gt = frames([[0], [], [], [3]], [[7], [], [], [7]])
    rev = frames([[0], [2], [1], [3]], [[1]] * 4, [[0.5]] * 4)
    true = frames([[0], [1], [2], [3]], [[1]] * 4, [[0.5]] * 4)
    assert evaluate_tracking([rev], [gt], CLASSES)["MOTP"] == pytest.approx(0.0)
    assert evaluate_tracking([true], [gt], CLASSES)["MOTP"] == pytest.approx(0.5)


def test_motar_as_coded_switch_and_unreached_points():
    # GT a in 4 frames; prediction ids 1, 1, 2, 2 (a SWITCH at f2, then MATCH), an FP at f0, every score 0.5.
    # MATCH scores: f0, f1, f3 (not the switch frame) -> recall 3/4 reaches 29 points (k <= 28).
    # MOTAR as coded = max(0, 1 - FP / TP) = 1 - 1/3; the README form (+(1 - r) P) would give 0
    gt = frames([[0]] * 4, [[5]] * 4)
    pred = frames([[0.3, 30], [0.3], [0.3], [0.3]], [[1, 9], [1], [2], [2]], [[0.5, 0.5], [0.5], [0.5], [0.5]])
    c = evaluate_tracking([pred], [gt], CLASSES)["per_class"]["car"]
    assert c["MOTAR"] == pytest.approx(2 / 3) and c["AMOTA"] == pytest.approx(29 * (2 / 3) / 40)
    assert c["IDS"] == 1 and c["TP"] == 3 and c["FP"] == 1 and c["FN"] == 0 and c["MOTA"] == pytest.approx(0.5)
    assert c["MOTP"] == pytest.approx(0.3) and c["AMOTP"] == pytest.approx((29 * 0.3 + 11 * 2) / 40)
    # GT but no matching prediction: every point unreached -> AMOTA 0, AMOTP 2, recall 0, FP unknown (NaN)
    far = frames([[10]] * 4, [[1]] * 4, [[0.9]] * 4)
    c = evaluate_tracking([far], [gt], CLASSES)["per_class"]["car"]
    assert (c["AMOTA"], c["AMOTP"], c["RECALL"], c["MOTA"], c["FN"]) == (0.0, 2.0, 0.0, 0.0, 4) and math.isnan(c["FP"])


def test_motmetrics_matching_rules():
    # a pair made earlier stays while within 2 m, though another hypothesis is closer (MOTAccumulator
    # step 1): f1 keeps (a, 1) at 1.5 m, hypothesis 2 at 0 m is an FP, no switch
    gt = frames([[0], [0]], [[5], [5]])
    pred = frames([[0.5], [1.5, 0.0]], [[1], [1, 2]], [[0.5], [0.5, 0.5]])
    c = evaluate_tracking([pred], [gt], CLASSES)["per_class"]["car"]
    assert (c["TP"], c["FP"], c["IDS"]) == (2, 1, 0) and c["MOTP"] == pytest.approx(1.0)
    # then a min-cost assignment of the most pairs: a-p (1.0) and b-q (1.9), not the nearest pair b-p (0.5)
    gt = frames([[0, 1.5]], [[5, 6]])
    pred = frames([[1.0, 3.4]], [[1, 2]], [[0.5, 0.5]])
    c = evaluate_tracking([pred], [gt], CLASSES)["per_class"]["car"]
    assert (c["TP"], c["FP"], c["FN"]) == (2, 0, 0) and c["MOTP"] == pytest.approx(1.45)


def test_devkit_filters_then_interpolates():
    """The devkit's order: filter_eval_boxes (ego-frame BEV distance < range, GT with num_pts == 0 dropped), then
    interpolate_tracks. A car GT track at x = 0 in frames 0..2, a prediction 0.3 m off in each frame."""
    gt = frames([[0]] * 3, [[5]] * 3)
    pred = frames([[0.3]] * 3, [[1]] * 3, [[0.5]] * 3)
    c = evaluate_tracking([pred], [gt], CLASSES)["per_class"]["car"]
    assert (c["GT"], c["TP"], c["FP"], c["FN"]) == (3, 3, 0, 0)
    # 0 points in the middle frame: dropped, then interpolated back from its neighbours (x = 0): nothing changes
    mid = [dict(g, num_pts=np.array([n])) for g, n in zip(gt, (3, 0, 4))]
    c = evaluate_tracking([pred], [mid], CLASSES)["per_class"]["car"]
    assert (c["GT"], c["TP"], c["FP"], c["FN"], c["MOTP"]) == (3, 3, 0, 0, pytest.approx(0.3))
    # 0 points in the last frame: dropped and nothing to interpolate from; the prediction there is a FP
    last = [dict(g, num_pts=torch.tensor([n])) for g, n in zip(gt, (3, 4, 0))]
    c = evaluate_tracking([pred], [last], CLASSES)["per_class"]["car"]
    assert (c["GT"], c["TP"], c["FP"], c["FN"], c["MOTA"]) == (2, 2, 1, 0, pytest.approx(0.5))
    # the range is the ego frame's (car 50 m, strict; pedestrian 40 m), whatever the global pose: per frame a car
    # at 49.99 m (kept) and one at 50 m (dropped, GT and prediction), a pedestrian at 40 m (dropped)
    far = [{"boxes": np.array([[49.99, 0.0], [0.0, 50.0], [0.0, -40.0]]), "labels": np.array([CAR, CAR, PED]),
            "track_ids": np.array([5, 6, 7]), "ego_to_global": pose(100.0 * f, 0.0, 0.0)} for f in range(2)]
    far_p = [{**{k: far[f][k] for k in ("boxes", "labels")}, "track_ids": np.array([1, 2, 3]),
              "scores": np.full(3, 0.5)} for f in range(2)]
    r = evaluate_tracking([far_p], [far], CLASSES)["per_class"]
    assert (r["car"]["GT"], r["car"]["TP"], r["car"]["FP"]) == (2, 2, 0) and math.isnan(r["pedestrian"]["GT"])
    r = evaluate_tracking([far_p], [far], CLASSES, class_range={n: 60 for n in CLASSES})["per_class"]
    assert (r["car"]["GT"], r["car"]["TP"], r["pedestrian"]["GT"]) == (4, 4, 2)


def test_interpolation_reads_the_timestamps():
    """A GT track at x = 0 (t = 0) and x = 3 (t = 3 s, in us); the gap frame at t = 1 s gets, with the devkit's
    weights, r = (3 - 1) / (3 - 0) = 2/3 -> (1 - r) 0 + r 3 = 2. Without timestamps the frame index makes it
    r = 1/2 -> 1.5. A prediction at 0, 2, 3: MOTP 0 with the timestamps, (0 + 0.5 + 0) / 3 without."""
    gt = frames([[0], [], [3]], [[7], [], [7]])
    pred = frames([[0], [2], [3]], [[1]] * 3, [[0.5]] * 3)
    stamped = [dict(g, timestamp=t) for g, t in zip(gt, (1_500_000_000_000_000, 1_500_000_001_000_000,
                                                          1_500_000_003_000_000))]
    assert evaluate_tracking([pred], [stamped], CLASSES)["MOTP"] == pytest.approx(0.0, abs=1e-12)
    assert evaluate_tracking([pred], [gt], CLASSES)["MOTP"] == pytest.approx(0.5 / 3)
    # predicted tracks too: a prediction seen at t = 0 and t = 3 s is filled at 2 in the gap, where a GT waits
    gt3 = [dict(g, timestamp=t) for g, t in zip(frames([[0], [2], [3]], [[7]] * 3), (0, 1_000_000, 3_000_000))]
    gap = frames([[0], [], [3]], [[1], [], [1]], [[0.5], [], [0.5]])
    c = evaluate_tracking([gap], [gt3], CLASSES)["per_class"]["car"]
    assert (c["TP"], c["FN"], c["MOTP"]) == (3, 0, pytest.approx(0.0, abs=1e-12))


def test_evaluate_tracking_bad_input():
    gt = frames([[0]] * 2, [[5]] * 2)
    pred = frames([[0]] * 2, [[1]] * 2, [[0.5]] * 2)
    with pytest.raises(ValueError, match="track_ids"):
        evaluate_tracking([[{k: v for k, v in pred[0].items() if k != "track_ids"}, pred[1]]], [gt], CLASSES)
    with pytest.raises(ValueError, match="track_ids"):
        evaluate_tracking([pred], [[{**gt[0], "track_ids": np.array([5, 6])}, gt[1]]], CLASSES)
    nan = [{**gt[0], "boxes": np.array([[np.nan, 0.0]])}, gt[1]]
    with pytest.raises(ValueError, match="finite"):
        evaluate_tracking([pred], [nan], CLASSES)
    with pytest.raises(ValueError, match="twice"):
        evaluate_tracking([[{**pred[0], "boxes": np.zeros((2, 2)), "labels": np.zeros(2, int),
                             "track_ids": np.array([1, 1]), "scores": np.ones(2)}, pred[1]]], [gt], CLASSES)
    with pytest.raises(ValueError, match="same number"):
        evaluate_tracking([pred[:1]], [gt], CLASSES)
    with pytest.raises(ValueError, match="range"):
        evaluate_tracking([pred], [gt], ("car", "barrier"))
    with pytest.raises(ValueError, match=r"timestamp in every gt frame or in none, got one in frames \[1\] of 2"):
        evaluate_tracking([pred], [[gt[0], dict(gt[1], timestamp=5)]], CLASSES)
    with pytest.raises(ValueError, match="increase strictly"):
        evaluate_tracking([pred], [[dict(gt[0], timestamp=5), dict(gt[1], timestamp=5)]], CLASSES)
    with pytest.raises(ValueError, match="finite"):
        evaluate_tracking([pred], [[dict(gt[0], timestamp=5), dict(gt[1], timestamp=np.nan)]], CLASSES)
    for bad, what in ((np.array([1, 2]), r"expected shape \(1,\)"), (np.array([-1]), r"got \[-1\]"),
                      (np.array([0.5]), r"got \[0.5\]"), (np.array([True]), "integer")):
        with pytest.raises(ValueError, match=r"gts\[0\]\[1\]\['num_pts'\]: .*" + what):
            evaluate_tracking([pred], [[gt[0], dict(gt[1], num_pts=bad)]], CLASSES)


def test_tracking_submission_global_boxes():
    T = pose(100.0, -50.0, 0.7)
    p = {"boxes": torch.tensor([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.2, 3.0, -1.0], [5, 5, 0, 1, 1, 1, 0, 0, 0]]),
         "scores": torch.tensor([0.8, 0.6]), "labels": torch.tensor([0, 1]), "track_ids": torch.tensor([3, 4])}
    sub = tracking_submission([[p]], [["tok"]], [[T]], ("cyclist", "barrier"), {"use_camera": True})
    (b,) = sub["results"]["tok"]                                   # barrier is not a tracking class
    assert sub["meta"] == {"use_camera": True}
    assert b["tracking_name"] == "bicycle" and b["tracking_id"] == "3" and b["tracking_score"] == pytest.approx(0.8)
    assert np.allclose(b["translation"], (T @ [1.0, 2.0, 0.5, 1.0])[:3]) and b["size"] == [2.0, 4.0, 1.5]
    w, x, y, z = b["rotation"]
    assert 2 * math.atan2(z, w) == pytest.approx(0.9) and x == pytest.approx(0) and y == pytest.approx(0)
    assert np.allclose(b["velocity"], T[:2, :2] @ [3.0, -1.0])


def test_lsap_is_min_cost_against_brute_force():
    import itertools
    rng = np.random.default_rng(0)
    for _ in range(60):
        r, c = (int(v) for v in rng.integers(1, 5, 2))
        m = rng.random((r, c)) if rng.random() < 0.5 else rng.integers(0, 3, (r, c)).astype(np.float64)
        rows, cols = track._lsap(m)
        assert len(rows) == min(r, c) and len(set(rows)) == len(set(cols)) == min(r, c)
        if r <= c:
            best = min(sum(m[i, p[i]] for i in range(r)) for p in itertools.permutations(range(c), r))
        else:
            best = min(sum(m[p[j], j] for j in range(c)) for p in itertools.permutations(range(r), c))
        assert m[rows, cols].sum() == pytest.approx(best)


def general_assign(d, valid):
    """_assign without its read-off path: always the min-cost solver on the expensive-edge cost."""
    G, P = d.shape
    cost = d if valid.all() else (np.where(valid, d, 2 * min(G, P) * (np.abs(d[valid]).max() + 1) + 1)
                                  if valid.any() else np.zeros_like(d))
    return track._lsap(cost)


def test_assign_reads_off_uncontested_pairs_as_the_solver_pairs_them():
    """Where no two candidates compete, _assign's pairs are the solver's valid pairs, in the same order; and
    the whole tracking evaluation of random scenes (contested and not) is identical without the read-off."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        G, P = (int(v) for v in rng.integers(1, 7, 2))
        d = rng.random((G, P)) * 2
        keep = np.zeros((G, P), bool)
        for i, j in zip(rng.permutation(G)[:min(G, P)], rng.permutation(P)[:min(G, P)]):
            keep[i, j] = rng.random() < 0.7
        d[~keep] = np.nan
        valid = np.isfinite(d)
        fast, slow = track._assign(d, valid), general_assign(d, valid)
        want = [(i, j) for i, j in zip(*slow) if valid[i, j]]
        assert [(int(i), int(j)) for i, j in zip(*fast) if valid[i, j]] == want
        assert len(want) == valid.sum()
    # random scenes with crowded and sparse frames: every metric equal with and without the read-off
    preds, gts = [], []
    for s in range(4):
        P, Gs = [], []
        for f in range(8):
            n = int(rng.integers(0, 6))
            g = rng.random((n, 2)) * (3 if s % 2 else 40)            # crowded (3 m) or sparse (40 m)
            p = np.concatenate([g + rng.normal(0, 0.8, g.shape), rng.random((int(rng.integers(0, 3)), 2)) * 40])
            Gs.append({"boxes": torch.tensor(g), "labels": torch.zeros(n, dtype=torch.int64),
                       "track_ids": torch.arange(n)})
            P.append({"boxes": torch.tensor(p), "scores": torch.tensor(rng.random(len(p))),
                      "labels": torch.zeros(len(p), dtype=torch.int64),
                      "track_ids": torch.tensor(rng.permutation(10)[:len(p)])})
        preds.append(P)
        gts.append(Gs)
    fast = evaluate_tracking(preds, gts, ["car"])
    orig = track._assign
    try:
        track._assign = general_assign
        slow = evaluate_tracking(preds, gts, ["car"])
    finally:
        track._assign = orig
    assert fast["per_class"]["car"]["GT"] > 20 and fast["per_class"]["car"]["IDS"] + fast["per_class"]["car"]["TP"] > 0
    for k, v in slow["per_class"]["car"].items():
        assert (np.isnan(v) and np.isnan(fast["per_class"]["car"][k])) or fast["per_class"]["car"][k] == v, k
