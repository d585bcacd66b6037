"""Gates at their edges and class unions class by class.

Gates: each distance or IoU threshold of the downstream metrics, the tracker and the command rule, probed just
inside, just outside and, where a float holds it exactly, at equality (the side the official code puts it on),
and at distances that tell a plain distance from a squared one: for a threshold th > 1, a gate d^2 < th (a squared
distance read as a distance) rejects sqrt(th) < d < th, and a gate d < th^2 (a distance compared with a squared
threshold) accepts th < d < th^2. At th = 1 both slips coincide with the right gate, so no probe can see them.
Unions: "lanes" (divider | crossing | contour) and UniAD's vehicle group (motion's "car", occupancy's vehicles),
with each member class alone deciding the score.

Official sides of equality (the code cited): devkit tracking algo.py accumulate: `distances >= dist_th_tp` cannot
pair, so d = 2 m is no match; CenterPoint pub_tracker.py: `invalid = dist > max_diff`, so d = max_diff matches;
UniAD eval_utils.py accumulate / accumulate_motion: `min_dist < dist_th` and `fde_distance < traj_dist_th`, so
2 m (1 m for motion_map) is no match; metric_utils.py miss_rate: `dist > dist_thresh`, so 2 m is no miss;
occ_head_plugin/metrics.py: `iou > 0.5` on float32 (conf + 1e-9) / (union + 1e-9), where 1e-9 is below half an
ulp of any count >= 1, so IoU 1/2 is no match; trajectory_api.py get_sdc_planning_label: LiDAR x >= 2 -> RIGHT,
x <= -2 -> LEFT, and LiDAR x = -(ego y), so y = -2 m is right and y = 2 m is left.
"""
import math

import numpy as np
import pytest
import torch

import stack_eval
from crisp import CRISPConfig
from data import CLASSES
from e2e import CRISPStack, DownstreamConfig
from heads.mapseg import MapIoU
from heads.motion import evaluate_motion
from heads.occupancy import instance_map, occ_counts, occ_from_counts
from heads.track import Tracker, evaluate_tracking, track_scene
from targets import NUSCENES_CLASSES, driving_command, map_masks

U = np.array([0.6, -0.8])          # a unit direction off the axes, so a gate on |dx| or |dy| alone is seen
EPS = 1e-3


# --------------------------------------------------------------------------- tracking metric: 2 m

# (offset of the prediction from the GT centre, matched?). Equality on the x axis: |(2, 0)| = 2 exactly.
TRACK_METRIC_PROBES = [
    ((2.0, 0.0), False),           # d = 2: devkit `distances >= 2` -> NaN, cannot pair
    (U * (2 - EPS), True),         # d = 1.999 < 2
    (U * (2 + EPS), False),        # d = 2.001
    (U * 1.7, True),               # 1.7 < 2, but 1.7^2 = 2.89 >= 2: a gate on d^2 would refuse it
    (U * 3.0, False),              # 3 >= 2, but 3 < 2^2 = 4: a gate against 4 would pair it
]


@pytest.mark.parametrize("offset,matched", TRACK_METRIC_PROBES)
def test_tracking_metric_centre_gate(offset, matched):
    # one frame, GT car id 5 at (10, 20) (22.4 m from the ego, inside the 50 m car range), one prediction
    gt = [{"boxes": np.array([[10.0, 20.0]]), "labels": np.array([0]), "track_ids": np.array([5])}]
    xy = np.array([10.0, 20.0]) + offset
    pred = [{"boxes": xy[None], "labels": np.array([0]), "track_ids": np.array([1]), "scores": np.array([0.9])}]
    c = evaluate_tracking([pred], [gt], ("car",))["per_class"]["car"]
    if matched:
        # TP 1 at every recall point: MOTAR 1 -> AMOTA 1, MOTP = the distance itself (not its square)
        assert (c["TP"], c["FP"], c["FN"]) == (1, 0, 0) and c["AMOTA"] == pytest.approx(1.0)
        assert c["MOTP"] == pytest.approx(np.hypot(*offset), abs=1e-12)
    else:
        # no MATCH event: every recall point unreached -> AMOTA 0, AMOTP 2 (metric_worst), FN 1
        assert c["TP"] == 0 and c["FN"] == 1 and c["AMOTA"] == 0.0 and c["AMOTP"] == 2.0


# --------------------------------------------------------------------------- tracker: per-class match distance

# by hand: CenterPoint's NUSCENE_CLS_VELOCITY_ERROR (pub_tracker.py) for the 7 tracking classes, e2e's
# EXTRA_MATCH_DIST choice for the others (construction vehicle as a truck, barrier and cone as a pedestrian),
# the synthetic cyclist as nuScenes' bicycle
MATCH_DIST = {"car": 4.0, "truck": 4.0, "construction_vehicle": 4.0, "bus": 5.5, "trailer": 3.0, "barrier": 1.0,
              "motorcycle": 13.0, "bicycle": 3.0, "pedestrian": 1.0, "traffic_cone": 1.0, "cyclist": 3.0}
V, DT = np.array([2.0, -1.0]), 0.5   # the frame-1 detection's velocity, m/s: it is moved back by (1, -0.5) m


def tracker_probes(th):
    """(back-projected offset from the track, matched?) for match distance th. Squared probes (th > 1):
    car / truck th = 4: d = (2 + 4) / 2 = 3 matches (d^2 = 9 > 4), d = (4 + 16) / 2 = 10 does not (10 < 16);
    bus 5.5: 3.92 (15.4 > 5.5) and 17.9 (< 30.25); trailer, bicycle 3: 2.37 (5.6 > 3) and 6 (< 9);
    motorcycle 13: 8.30 (68.9 > 13) and 91 (< 169)."""
    probes = [((th, 0.0), True),                 # d = th exactly (th + 1 - 2 x 0.5 = th): `dist > max_diff` is false
              ((th + EPS, 0.0), False), (U * (th - EPS), True), (U * (th + EPS), False)]
    if th > 1:
        probes += [(U * (math.sqrt(th) + th) / 2, True), (U * (th + th * th) / 2, False)]
    return probes


def continues_track(tracker, label, back):
    """Frame 0: a detection at the origin, at rest -> track id 0. Frame 1 (dt 0.5 s, ego still): a detection of
    the same class at back + V dt with velocity V, so CenterPoint's back-projection (centre - V dt) lands at
    `back`. -> True if it continues track 0 (else it is born as id 1)."""
    def det(xy, v):
        box = torch.tensor([[xy[0], xy[1], 0.0, 4.0, 2.0, 1.5, 0.0, v[0], v[1]]], dtype=torch.float64)
        return {"boxes": box, "scores": torch.tensor([0.9], dtype=torch.float64), "labels": torch.tensor([label])}
    outs = track_scene(tracker, [det((0.0, 0.0), (0.0, 0.0)), det(np.asarray(back) + V * DT, V)], [np.eye(4)] * 2, DT)
    ids = outs[1]["track_ids"].tolist()
    assert len(ids) == 1
    return ids == [0]


@pytest.mark.parametrize("names", [NUSCENES_CLASSES, CLASSES], ids=["nuscenes", "synthetic"])
def test_stack_tracker_match_distance_per_class(names):
    stack = CRISPStack(CRISPConfig.preset("tiny"), names, DownstreamConfig(map_hw=(8, 8)))
    trackers = [stack.tracker()] + ([Tracker(names)] if names == CLASSES else [])   # and the CenterPoint default
    for tracker in trackers:
        for label, name in enumerate(names):
            for back, matched in tracker_probes(MATCH_DIST[name]):
                assert continues_track(tracker, label, back) == matched, (name, back)


# --------------------------------------------------------------------------- motion: 2 m centre, 2 m FDE, 2 m miss

FUT = np.stack([10.0 + np.arange(1, 13), np.full(12, 5.0)], -1)     # GT future (12, 2) of the agent at (10, 5)


def motion_scores(centre_offset, traj_offset):
    """One sample, one GT car at (10, 5) with FUT; one prediction at (10, 5) + centre_offset whose single mode is
    FUT + traj_offset at every step (so its FDE and its max-over-time L2 are both |traj_offset|)."""
    box = lambda xy: np.array([[xy[0], xy[1], 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]])
    g = {"boxes": box((10.0, 5.0)), "labels": np.array([0]), "future": FUT[None],
         "future_valid": np.ones((1, 12), bool)}
    p = {"boxes": box(np.array([10.0, 5.0]) + centre_offset), "scores": np.array([0.9]), "labels": np.array([0]),
         "traj": (FUT + traj_offset)[None, None]}
    return {k: v["car"] for k, v in evaluate_motion([p], [g]).items()}


# (centre offset, standard match (< 2 m)?, motion_map match (< 1 m)?)
MOTION_CENTRE_PROBES = [
    ((1.0, 0.0), True, False),      # d = 1 exactly: motion_map `min_dist < 1` is false
    (U * (1 - EPS), True, True), (U * (1 + EPS), True, False),
    ((2.0, 0.0), False, False),     # d = 2 exactly: `min_dist < 2` is false
    (U * (2 - EPS), True, False), (U * (2 + EPS), False, False),
    (U * 1.7, True, False),         # 1.7^2 = 2.89 >= 2: a gate on d^2 would refuse it
    (U * 3.0, False, False),        # 3 < 4: a gate against 2^2 would take it
]


@pytest.mark.parametrize("offset,standard,motion_map", MOTION_CENTRE_PROBES)
def test_motion_centre_gate(offset, standard, motion_map):
    r = motion_scores(offset, 0.0)                       # a perfect forecast: only the centre gate decides
    assert r["standard"]["n_match"] == int(standard) and r["epa"]["n_match"] == int(standard)
    assert r["motion_map"]["n_match"] == int(motion_map)
    # EPA = (hits - 0.5 FP) / (N_GT + 1e-5): a hit -> 1 / (1 + 1e-5); no standard match at all -> FP counts 0
    assert r["standard"]["EPA"] == pytest.approx(1 / (1 + 1e-5) if standard else 0.0, abs=1e-12)
    if standard:
        assert r["standard"]["minADE"] == 0.0 and r["standard"]["MR"] == 0.0


# (forecast offset, FDE gate passed (< 2 m)?, miss (> 2 m)?); the centre is exact, so "standard" always matches
MOTION_TRAJ_PROBES = [
    ((2.0, 0.0), False, False),     # 2 m exactly: `fde_distance < 2` false, `dist > 2` false (no miss)
    (U * (2 - EPS), True, False), (U * (2 + EPS), False, True),
    (U * 1.7, True, False),         # 2.89 > 2 on a squared error: a squared gate would fail it and call a miss
    (U * 3.0, False, True),         # 3 < 4: a gate against 2^2 would pass it and call no miss
]


@pytest.mark.parametrize("offset,fde_ok,miss", MOTION_TRAJ_PROBES)
def test_motion_fde_and_miss_gates(offset, fde_ok, miss):
    r = motion_scores((0.0, 0.0), np.asarray(offset))
    d = float(np.hypot(*offset))
    assert r["standard"]["n_match"] == 1
    assert r["standard"]["minADE"] == pytest.approx(d, abs=1e-12)
    assert r["standard"]["minFDE"] == pytest.approx(d, abs=1e-12)
    assert r["standard"]["MR"] == float(miss)
    assert r["epa"]["n_match"] == int(fde_ok) and r["motion_map"]["n_match"] == int(fde_ok)
    assert r["standard"]["EPA"] == pytest.approx(1 / (1 + 1e-5) if fde_ok else 0.0, abs=1e-12)


# --------------------------------------------------------------------------- occupancy: VPQ's IoU > 0.5

@pytest.mark.parametrize("size,inter,matched", [
    (99, 66, False),     # union 99 + 99 - 66 = 132, IoU 66 / 132 = 1/2 exactly: `iou > 0.5` is false
    (99, 67, True),      # 67 / 131 = 0.5115
    (99, 65, False),     # 65 / 133 = 0.4887
    (3, 2, False),       # 2 / 4 = 1/2 exactly
    (3, 3, True),        # 3 / 3
])
def test_vpq_match_at_iou_half(size, inter, matched):
    # one frame, a 1 x 200 strip: GT id 3 on cells [0, size), predicted id 8 on [size - inter, 2 size - inter)
    gt = np.full((1, 1, 200), -1)
    gt[0, 0, :size] = 3
    pred = np.full((1, 1, 200), -1)
    pred[0, 0, size - inter:2 * size - inter] = 8
    c = occ_counts(pred, gt)
    iou = inter / (2 * size - inter)
    # semantic IoU ignores the gate: TP = inter cells, FP = FN = size - inter
    assert (c["tp"], c["fp"], c["fn"]) == (inter, size - inter, size - inter)
    if matched:   # one TP with its IoU: VPQ = 100 IoU / (1 + 0 + 0)
        assert (c["pq_tp"], c["pq_fp"], c["pq_fn"]) == (1, 0, 0)
        assert occ_from_counts(c)["vpq"] == pytest.approx(100 * iou)
    else:         # one FP and one FN: VPQ = 0 / (0 + 1/2 + 1/2)
        assert (c["pq_tp"], c["pq_fp"], c["pq_fn"]) == (0, 1, 1) and occ_from_counts(c)["vpq"] == 0.0


# --------------------------------------------------------------------------- driving command: 2 m

@pytest.mark.parametrize("y,command", [
    (-3.0, 0), (-2 - EPS, 0),
    (-2.0, 0),           # UniAD: LiDAR x = -y = 2 >= 2 -> RIGHT (index 0)
    (-2 + EPS, 2),
    (-1.7, 2),           # 1.7^2 = 2.89 >= 2: a squared rule would turn right
    (0.0, 2), (1.7, 2), (2 - EPS, 2),
    (2.0, 1),            # LiDAR x = -2 <= -2 -> LEFT (index 1)
    (2 + EPS, 1),
    (3.0, 1),            # 3 < 4: a rule against 2^2 would go forward
])
def test_driving_command_at_2m(y, command):
    # the last VALID waypoint decides; x is far ahead (10 m per step), and the invalid last step is 50 m left
    way = np.stack([10.0 * np.arange(1, 7), [0.0, 0.5, 1.0, y, 0.0, 50.0]], -1)
    valid = np.array([True, True, True, True, False, False])
    assert driving_command(way, valid) == command


# --------------------------------------------------------------------------- "lanes": each line class alone

HW = (5, 6)
LINE = {1: "divider", 2: "crossing", 3: "contour"}


def lanes_iou(pred, gt):
    m = MapIoU()
    m.update(pred[None], gt[None])
    return m.compute()


@pytest.mark.parametrize("c", [1, 2, 3], ids=list(LINE.values()))
def test_lanes_each_class_alone_decides(c):
    others = [k for k in (1, 2, 3) if k != c]
    # (a) class c alone, the prediction equal to the GT on it (4 cells), the other two line classes empty in both;
    # drivable disagrees everywhere it is set, which "lanes" must not see -> lanes 4 / 4 = 1
    pred, gt = np.zeros((4,) + HW, bool), np.zeros((4,) + HW, bool)
    pred[c, 2, 1:5] = gt[c, 2, 1:5] = True
    pred[0, 0], gt[0, 4] = True, True
    r = lanes_iou(pred, gt)
    assert r["lanes"] == 1.0 and r[LINE[c]] == 1.0 and r["drivable"] == 0.0
    assert all(r[LINE[k]] is None for k in others) and "lanes" not in r["gt_absent"]
    # (b) the other two agree (2 cells each), and only class c disagrees: 3 GT cells the prediction lacks
    # -> lanes = 4 / (4 + 3); a union without class c would give 4 / 4
    pred, gt = np.zeros((4,) + HW, bool), np.zeros((4,) + HW, bool)
    for row, k in zip((0, 1), others):
        pred[k, row, :2] = gt[k, row, :2] = True
    gt[c, 4, 3:6] = True
    r = lanes_iou(pred, gt)
    assert r["lanes"] == pytest.approx(4 / 7) and r[LINE[c]] == 0.0 and all(r[LINE[k]] == 1.0 for k in others)
    # (c) lanes is class-agnostic (panseg_head.py:1029-1030: the union of the predicted line channels against
    # the union of the GT line masks): class c predicted where the GT has another line class -> lanes 1,
    # both per-class IoUs 0
    pred, gt = np.zeros((4,) + HW, bool), np.zeros((4,) + HW, bool)
    pred[c, 1, 1:4] = gt[others[0], 1, 1:4] = True
    r = lanes_iou(pred, gt)
    assert r["lanes"] == 1.0 and r[LINE[c]] == 0.0 and r[LINE[others[0]]] == 0.0
    # GT with drivable only: "lanes" is absent from the GT (and predicted nowhere: None)
    pred, gt = np.zeros((4,) + HW, bool), np.zeros((4,) + HW, bool)
    gt[0, 2] = True
    r = lanes_iou(pred, gt)
    assert "lanes" in r["gt_absent"] and r["lanes"] is None


@pytest.mark.parametrize("c", [1, 2, 3], ids=list(LINE.values()))
def test_map_masks_lanes_layer_is_each_line_class(c):
    # 32 x 32 m grid at 1 m; one horizontal line at y = 0 given as class c only, and a drivable square
    pr, hw = (-16.0, -16.0, -5.0, 16.0, 16.0, 3.0), (32, 32)
    line = [np.array([[-10.0, 0.3], [10.0, 0.3]])]
    lines = {k: (line if k == c else []) for k in (1, 2, 3)}
    square = [np.array([[-12.0, -12.0], [-6.0, -12.0], [-6.0, -6.0], [-12.0, -6.0]])]
    m = map_masks(square, lines[1], lines[2], lines[3], pr, hw)
    assert m[c].sum() >= 15 and (m[4] == m[c]).all()              # lanes = the one class drawn
    assert m[0].sum() > 0 and not (m[4] & m[0]).any()             # drivable is not a lane
    assert not map_masks(square, [], [], [], pr, hw)[4].any()


# --------------------------------------------------------------------------- UniAD's vehicle group, class by class

# by hand: UniAD's motion "car" group and occupancy classes (eval_utils.py:18-62, occflow_label.py): car, truck,
# construction vehicle, bus, trailer, motorcycle, bicycle (our cyclist); not pedestrian, barrier, traffic cone
VEHICLES = {"car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle", "cyclist"}
PR = CRISPConfig.preset("tiny").pc_range          # 51.2 m square
GRID = (32, 32)                                   # 1.6 m cells


def one_agent_record(names, label, **extra):
    """stack_eval.frame_record of one frame with one agent of class `label`, id 7, at rest at (5, 3) (4 x 2 m):
    its footprint is in the GT occupancy of all 7 frames whatever its class (so the score says whether the
    prediction kept the agent); GT future (5, 4) at all 12 steps; the model's forecast (5, 3.5), 0.5 m off; the
    constant-velocity forecast stays at (5, 3), 1 m off; the model's occupancy is the GT's."""
    box = torch.tensor([[5.0, 3.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]])
    lab, ids = torch.tensor([label]), torch.tensor([7])
    occ_boxes, occ_ids = [box[:, :7]] * 7, [ids] * 7
    s = {"boxes": box, "labels": lab, "attributes": torch.tensor([-1]), "track_ids": ids,
         "ego_to_global": torch.eye(4, dtype=torch.float64), "future_centres": torch.tensor([[[5.0, 4.0]] * 12]),
         "future_valid": torch.ones(1, 12, dtype=torch.bool), "occ_boxes": occ_boxes, "occ_ids": occ_ids,
         "occ_valid": torch.ones(7, dtype=torch.bool), "map_masks": torch.zeros((5,) + GRID, dtype=torch.bool),
         "ego_future": torch.zeros(6, 2), "ego_future_valid": torch.ones(6, dtype=torch.bool), **extra}
    tracks = {"boxes": box, "scores": torch.ones(1), "labels": lab, "track_ids": ids}
    o = {"dets": {**tracks, "attributes": torch.tensor([-1])}, "tracks": tracks,
         "traj": torch.tensor([[[[5.0, 3.5]] * 12]]), "mode_scores": torch.ones(1, 1),
         "map": torch.zeros((4,) + GRID, dtype=torch.bool),
         "occ": torch.as_tensor(instance_map(occ_boxes[:5], occ_ids[:5], PR, GRID)), "plan": torch.zeros(6, 2)}
    return stack_eval.frame_record(o, s, PR, GRID, 0.5, names)


@pytest.mark.parametrize("names", [NUSCENES_CLASSES, CLASSES], ids=["nuscenes", "synthetic"])
def test_vehicle_group_each_class_alone_decides_motion_and_cv_occupancy(names):
    for label, name in enumerate(names):
        scenes = [[one_agent_record(names, label)]]
        model = stack_eval.metrics_on_part(scenes, "uniad", names, "motion", "occ")
        cv = stack_eval.metrics_on_part(scenes, "uniad", names, "cv_motion", "cv_occ")
        if name in VEHICLES:
            # the agent is the car group's only GT, matched at 0 m: minADE = its ADE; the CV occupancy is its
            # footprint, the GT's: IoU and VPQ 100
            assert model["minADE"] == pytest.approx(0.5) and cv["minADE"] == pytest.approx(1.0), name
            assert cv["IoU-f"] == pytest.approx(100.0) and cv["VPQ-f"] == pytest.approx(100.0), name
        else:
            # not in the car group (the motion columns are its scores): no GT there; the CV occupancy is empty
            assert model["minADE"] is None and cv["minADE"] is None, name
            assert cv["IoU-f"] == 0.0 and cv["VPQ-f"] == 0.0, name


def test_the_readers_point_counts_and_timestamp_reach_the_detection_tracking_and_motion_metrics():
    """A nuScenes sample carries num_pts per GT box and its timestamp: frame_record hands them to the detection,
    tracking and motion ground truth, so a zero-point car is dropped as the devkit and UniAD's MotionEval drop
    it (no car-group GT left: minADE None), and the same car with 3 points scores as before (ADE 0.5)."""
    names = NUSCENES_CLASSES
    car = names.index("car")
    rec = one_agent_record(names, car, num_pts=torch.tensor([0]), timestamp=1_533_151_603_547_590)
    assert rec["det"][1]["num_pts"].tolist() == [0] and rec["motion"][1]["num_pts"].tolist() == [0]
    assert rec["track"][1]["num_pts"].tolist() == [0] and rec["track"][1]["timestamp"] == 1_533_151_603_547_590
    assert stack_eval.metrics_on_part([[rec]], "uniad", names, "motion", "occ")["minADE"] is None
    seen = one_agent_record(names, car, num_pts=torch.tensor([3]), timestamp=1_533_151_603_547_590)
    assert stack_eval.metrics_on_part([[seen]], "uniad", names, "motion", "occ")["minADE"] == pytest.approx(0.5)


class FixedTracks:
    """A stand-in tracker whose step returns the given tracks, whatever the detections."""

    def __init__(self, tracks):
        self.tracks = tracks

    def step(self, dets, cur_to_prev, dt, feats=None, frame=None):
        return self.tracks


@pytest.mark.parametrize("names", [NUSCENES_CLASSES, CLASSES], ids=["nuscenes", "synthetic"])
def test_stack_occupancy_keeps_each_vehicle_class_alone(names, monkeypatch, one_thread):
    """CRISPStack.infer decodes occupancy from the vehicle tracks only. The occupancy head is made to output
    logit 50 at every cell for every agent (pixel embeddings zero, bias 50: sigmoid = 1), so the decoded map
    is the track's id everywhere if its class is kept, -1 everywhere if not."""
    torch.manual_seed(0)
    cfg = CRISPConfig.preset("tiny")
    model = CRISPStack(cfg, names, DownstreamConfig(map_hw=(8, 10))).eval()
    bev = torch.randn(1, cfg.dim, cfg.bev_h, cfg.bev_w)
    monkeypatch.setattr(model.detector.crisp, "backbone", lambda batch: bev)
    with torch.no_grad():
        model.occ.pixel.weight.zero_()
        model.occ.pixel.bias.zero_()
        model.occ.bias.fill_(50.0)
    batch = {"boxes": [torch.zeros(0, 9)], "command": torch.tensor([2]), "ego_state": torch.zeros(1, cfg.history + 1, 5)}
    for label, name in enumerate(names):
        tracks = {"boxes": torch.tensor([[5.0, 3.0, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]]), "scores": torch.tensor([0.9]),
                  "labels": torch.tensor([label]), "track_ids": torch.tensor([7]), "feats": None,
                  "det_index": torch.tensor([0])}
        occ = model.infer(batch, FixedTracks(tracks), np.eye(4), 0.5)["occ"]
        assert occ.shape == (5, 8, 10)
        assert (occ == (7 if name in VEHICLES else -1)).all(), name
