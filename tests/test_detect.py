"""Tests of detect.py: the CenterPoint-style head, its targets, decoding, the official nuScenes metrics
(expected values computed by hand in each test), the submission writer and checkpoint loading; and
finetune.py's detection finetuning."""
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import checkpoint
import train as train_mod
from cli import RunConfig
from crisp import CRISP
from data import SceneConfig, SyntheticScenes
from e2e import CRISPDetector
from heads.detect import decode, detection_loss, detection_targets, gaussian_radius, CenterHead, REG_DIMS
from heads.nuscenes_eval import evaluate_detections, nuscenes_submission
from nuscenes_files import quat_to_matrix
from road_users import CLASSES
from targets import ATTRIBUTE_NAMES, NUSCENES_CLASSES
from finetune import label_efficiency, train_detector
from test_crisp import small_batch, small_cfg


DET_PC = [-25.6, -25.6, -2.0, 25.6, 25.6, 4.0]
DET_HW = (32, 32)                                            # 1.6 m cells


def hand_boxes():
    """Well-separated boxes (x, y, z, l, w, h, yaw, vx, vy), one on the x_max edge, yaws near +-pi."""
    boxes = torch.tensor([[4.2, -5.2, 0.8, 4.5, 1.9, 1.6, 0.0, 8.0, 0.0],   # x cell frac > 0.5
                          [-12.1, 6.7, 1.5, 8.0, 2.5, 3.0, -3.1, -6.0, 0.3],
                          [10.0, 14.9, 0.9, 0.6, 0.6, 1.8, 1.57, 0.0, 1.5],
                          [-20.05, -18.4, 0.85, 1.8, 0.6, 1.7, 3.1, -2.0, -0.5],
                          [25.6, 0.1, 0.8, 4.4, 1.8, 1.5, 0.3, 5.0, 1.0]])
    return boxes, torch.tensor([0, 1, 2, 3, 0])


def dense_pred_from_targets(t, hw):
    """Turn targets into a 'perfect' prediction: heatmap logits of the target heatmap, and every
    regression map holding its target at the centre cell (zeros elsewhere)."""
    B = t["heatmap"].shape[0]
    hm = t["heatmap"].clamp(1e-6, 1 - 1e-6)
    pred = {"heatmap": torch.log(hm / (1 - hm))}
    for k, d in REG_DIMS.items():
        m = torch.zeros(B, d, hw[0] * hw[1])
        for b in range(B):
            keep = t["mask"][b]
            m[b][:, t["ind"][b][keep]] = t[k][b][keep].T
        pred[k] = m.view(B, d, *hw)
    a = torch.zeros(B, len(ATTRIBUTE_NAMES), hw[0] * hw[1])           # attribute logits: +20 on the target
    for b in range(B):
        keep = t["mask"][b] & (t["attr"][b] >= 0)
        a[b, t["attr"][b][keep], t["ind"][b][keep]] = 20.0
    pred["attr"] = a.view(B, -1, *hw)
    return pred


def test_head_output_shapes_and_bias():
    head = CenterHead(16, 4, head_dim=8)
    out = head(torch.randn(2, 16, 8, 10))
    want = {"heatmap": 4, "offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2, "attr": 8}
    assert {k: tuple(v.shape) for k, v in out.items()} == {k: (2, c, 8, 10) for k, c in want.items()}
    assert torch.allclose(head.branches["heatmap"][-1].bias, torch.full((4,), -2.19))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        head(torch.randn(16, 8, 10))


def test_head_matches_naive_conv_reference():
    """CenterPoint head: shared conv3x3-BN-ReLU, then per output conv3x3-BN-ReLU-conv1x1, in float64
    with random weights and BatchNorm statistics on a non-square map (eval mode)."""
    from naive import batch_norm_eval, randomize
    head = randomize(CenterHead(6, 3, head_dim=5).double(), 0).eval()
    x = torch.randn(2, 6, 5, 7, dtype=torch.float64)
    conv = torch.nn.functional.conv2d

    def cbr(t, m):
        return torch.relu(batch_norm_eval(conv(t, m[0].weight, None, 1, 1), m[1], 1))
    h = cbr(x, head.shared)
    out = head(x)
    for name, br in head.branches.items():
        torch.testing.assert_close(out[name], conv(cbr(h, br[0]), br[1].weight, br[1].bias), rtol=1e-10, atol=1e-10)


def test_gaussian_radius_meets_min_overlap():
    """At the returned radius the worst of the three CenterNet displacements has IoU = min_overlap."""
    h, w, o = torch.tensor([2.8, 5.0, 0.4, 10.0]), torch.tensor([1.2, 1.6, 0.4, 3.0]), 0.1
    r = gaussian_radius(h, w, o)
    shifted = (h - r) * (w - r) / (2 * h * w - (h - r) * (w - r))
    shrunk = (h - 2 * r) * (w - 2 * r) / (h * w)
    grown = h * w / ((h + 2 * r) * (w + 2 * r))
    ious = torch.stack([shifted, shrunk, grown])
    assert (ious >= o - 1e-5).all() and torch.allclose(ious.min(0).values, torch.full_like(h, o), atol=1e-5)


def test_targets_peak_at_centre_and_round_trip_through_decode():
    boxes, labels = hand_boxes()
    t = detection_targets([boxes], [labels], DET_PC, DET_HW, len(CLASSES))
    assert t["heatmap"].shape == (1, 4, 32, 32) and t["mask"].all()
    cw = ((boxes[:, 0] - DET_PC[0]) / 1.6).floor().long().clamp(max=31)
    ch = ((boxes[:, 1] - DET_PC[1]) / 1.6).floor().long()
    assert torch.equal(t["ind"][0], ch * 32 + cw)
    for k in range(len(boxes)):
        assert t["heatmap"][0, labels[k], ch[k], cw[k]] == 1.0
    assert int((t["heatmap"] == 1).sum()) == len(boxes)                # one peak per box, nowhere else
    assert 0 < t["heatmap"][0, 0, ch[0], cw[0] + 1] < 1                  # a Gaussian, not a single cell
    det = decode(dense_pred_from_targets(t, DET_HW), DET_PC, score_thresh=0.5, top_k=50, class_names=CLASSES)[0]
    assert len(det["boxes"]) == len(boxes)
    order = torch.tensor([int(torch.cdist(b[None, :2], det["boxes"][:, :2]).argmin()) for b in boxes])
    got = det["boxes"][order]
    assert torch.equal(det["labels"][order], labels)
    yaw_err = torch.remainder(got[:, 6] - boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert yaw_err.abs().max() < 1e-4
    keep = [0, 1, 2, 3, 4, 5, 7, 8]
    assert (got[:, keep] - boxes[:, keep]).abs().max() < 1e-4


def test_decode_hand_made_heatmap_two_peaks():
    B, C, H, W = 1, 4, 8, 8
    pc = [0.0, 0.0, -2.0, 8.0, 16.0, 4.0]                               # dx = 1, dy = 2
    pred = {"heatmap": torch.full((B, C, H, W), -10.0)}
    pred["heatmap"][0, 2, 3, 5] = 2.0                                   # peak A (class 2)
    pred["heatmap"][0, 2, 3, 6] = 1.5                                   # its neighbour: suppressed by the max-pool
    pred["heatmap"][0, 0, 6, 1] = 1.0                                   # peak B (class 0)
    pred.update({k: torch.zeros(B, d, H, W) for k, d in REG_DIMS.items()})
    pred["rot"][:, 1] = 1.0                                             # yaw 0
    pred = {k: v.contiguous(memory_format=torch.channels_last) for k, v in pred.items()}   # as convs may return
    out = decode(pred, pc, score_thresh=0.3, top_k=10, class_names=CLASSES)[0]
    assert out["labels"].tolist() == [2, 0]
    assert torch.allclose(out["scores"], torch.sigmoid(torch.tensor([2.0, 1.0])))
    assert torch.allclose(out["boxes"][:, :2], torch.tensor([[5.5, 7.0], [1.5, 13.0]]))
    assert torch.allclose(out["boxes"][:, 3:6], torch.ones(2, 3)) and (out["boxes"][:, 6] == 0).all()


def test_detection_loss_is_finite_and_prefers_the_truth():
    boxes, labels = hand_boxes()
    t = detection_targets([boxes, boxes[:0]], [labels, labels[:0]], DET_PC, DET_HW, 4)   # second sample: no boxes
    good = dense_pred_from_targets(t, DET_HW)
    bad = {k: v + 0.5 * torch.randn_like(v) for k, v in good.items()}
    lg, lb = detection_loss(good, t), detection_loss(bad, t)
    assert all(torch.isfinite(v) for v in lg.values())
    assert lg["reg"] < 1e-4 and lg["loss"] < lb["loss"]
    extreme = {k: v * 1e4 for k, v in bad.items()}                      # saturated logits stay finite
    assert torch.isfinite(detection_loss(extreme, t)["loss"])


def _gt_set():
    boxes, labels = hand_boxes()
    other = boxes[:3].clone()
    other[:, 1] += 3.0
    attrs = torch.tensor([ATTRIBUTE_NAMES.index(a) for a in ("vehicle.moving", "vehicle.moving", "pedestrian.moving",
                                                             "cycle.with_rider", "vehicle.parked")])
    return [{"boxes": boxes, "labels": labels, "attributes": attrs},
            {"boxes": other, "labels": labels[:3], "attributes": attrs[:3]}]


def box(x, y, yaw=0.0, size=(4.5, 1.9, 1.6), vel=(0.0, 0.0)):
    return [x, y, 0.8, *size, yaw, *vel]


def sample(boxes, labels, scores=None, **extra):
    d = {"boxes": torch.tensor(boxes, dtype=torch.float64).reshape(-1, 9), "labels": torch.tensor(labels).long()}
    if scores is not None:
        d["scores"] = torch.tensor(scores, dtype=torch.float64)
    return {**d, **{k: torch.tensor(v) for k, v in extra.items()}}


def test_metrics_perfect_and_shifted():
    gts = _gt_set()
    perfect = [{**g, "scores": torch.linspace(0.9, 0.5, len(g["boxes"]))} for g in gts]
    m = evaluate_detections(perfect, gts, CLASSES)
    assert m["mAP"] == pytest.approx(1.0) and m["NDS"] == pytest.approx(1.0) and m["nd_score"] == m["NDS"]
    for k in ("mATE", "mASE", "mAOE", "mAVE", "mAAE"):
        assert m[k] == pytest.approx(0.0, abs=1e-6)
    shifted = [{**p, "boxes": p["boxes"] + torch.tensor([1.5, 0, 0, 0, 0, 0, 0, 0, 0])} for p in perfect]
    m = evaluate_detections(shifted, gts, CLASSES)
    for name in CLASSES:
        assert [m["label_aps"][name][t] for t in (0.5, 1.0, 2.0, 4.0)] == pytest.approx([0, 0, 1, 1])
        assert m["mean_dist_aps"][name] == pytest.approx(0.5)
    assert m["mAP"] == pytest.approx(0.5) and m["mATE"] == pytest.approx(1.5, abs=1e-5)
    assert set(m["tp_errors"]) == {"trans_err", "scale_err", "orient_err", "vel_err", "attr_err"}


def test_ap_three_gt_four_predictions_with_a_tie():
    """One class, GT cars A, B, C. Predictions, listed: p0 0.1 m from A (0.9), p1 0.5 m from B (0.6), p2 far
    from any GT (0.6, a tie with p1), p3 far (0.3). The devkit visits equal scores later-listed first:
    p0 TP, p2 FP, p1 TP, p3 FP -> precision 1, 1/2, 2/3, 1/2 at recall 1/3, 1/3, 2/3, 2/3.
    Precision at r = k / 100 by linear interpolation: 1 for r < 1/3; on (1/3, 2/3) the segment from
    (1/3, 1/2) to (2/3, 2/3), p = 1/2 + (r - 1/3) / 2; 0 beyond 2/3. AP keeps k = 11 .. 100 (90
    samples) of max(0, p - 0.1) / 0.9: 23 samples of 0.9 (k = 11 .. 33) and k = 34 .. 66 on the segment:
    sum = 33 * 0.4 + (1650 / 100 - 33 / 3) / 2 = 15.95; AP = (20.7 + 15.95) / 81.
    At 0.5 m p1 is no match (0.5 is not < 0.5): only recall 1/3 is reached, AP = 23 * 0.9 / 81.
    ATE (2 m): confidence is 0.9 for r < 1/3 and 0.6 up to r = 0.66 (the last reached sample); the
    running mean of the TP errors is 0.1 at score 0.9 and (0.1 + 0.5) / 2 at 0.6, so
    ATE = (23 * 0.1 + 33 * 0.3) / 56. Visiting p1 before p2 would give AP 56 / 90 instead."""
    gt = sample([box(0, 0), box(10, 0), box(20, 0)], [0, 0, 0])
    pred = sample([box(0.1, 0), box(10.5, 0), box(-30, 0), box(0, 30)], [0, 0, 0, 0], [0.9, 0.6, 0.6, 0.3])
    m = evaluate_detections([pred], [gt], class_names=("car",))
    ap1 = (23 * 0.9 + 33 * 0.4 + (1650 / 100 - 33 / 3) / 2) / 81
    assert ap1 == pytest.approx(36.65 / 81)
    assert m["label_aps"]["car"][1.0] == pytest.approx(ap1, abs=1e-12)
    assert m["label_aps"]["car"][2.0] == m["label_aps"]["car"][4.0] == pytest.approx(ap1, abs=1e-12)
    assert m["label_aps"]["car"][0.5] == pytest.approx(23 * 0.9 / 81, abs=1e-12)
    assert m["label_aps"]["car"][1.0] != pytest.approx(56 / 90, abs=1e-3)        # the other tie order
    assert m["mAP"] == pytest.approx((23 * 0.9 / 81 + 3 * ap1) / 4, abs=1e-12)
    assert m["label_tp_errors"]["car"]["trans_err"] == pytest.approx((23 * 0.1 + 33 * 0.3) / 56, abs=1e-12)
    assert m["label_tp_errors"]["car"]["scale_err"] == pytest.approx(0.0, abs=1e-12)


def test_ap_min_recall_and_min_precision():
    """10 GT pedestrians. One TP: recall 0.1 only, which min_recall excludes: AP 0, TP errors 1.
    Two TPs: precision 1 up to recall 0.2 -> AP = 10 samples (k = 11 .. 20) of 0.9 / 81 = 1 / 9, and the
    TP errors average k = 11 .. 20. 2 GT, 8 FPs scored above one TP: precision 0 at recall 0, then
    1/9 at recall 1/2; linear in between, p = 2 r / 9, which exceeds min_precision 0.1 only for
    k = 46 .. 50: AP = sum (2 k / 900 - 0.1) / 81 = (480 / 900 - 0.5) / 81."""
    gts = sample([box(3 * i, 0, size=(0.6, 0.6, 1.8)) for i in range(10)], [0] * 10)
    one = sample([box(0.2, 0, size=(0.6, 0.6, 1.8))], [0], [0.9])
    m = evaluate_detections([one], [gts], class_names=("pedestrian",))
    assert m["mAP"] == 0 and m["label_tp_errors"]["pedestrian"]["trans_err"] == 1.0
    two = sample([box(0.2, 0, size=(0.6, 0.6, 1.8)), box(3.4, 0, size=(0.6, 0.6, 1.8))], [0, 0], [0.9, 0.8])
    m = evaluate_detections([two], [gts], class_names=("pedestrian",))
    assert m["mAP"] == pytest.approx(1 / 9, abs=1e-12)
    # errors 0.2 (score 0.9) then running mean 0.3; confidence falls linearly 0.9 -> 0.8 over r in [0.1, 0.2],
    # so the error rises linearly 0.2 -> 0.3 with r: samples k = 11 .. 20 average 0.2 + 0.1 * (15.5 - 10) / 10
    assert m["label_tp_errors"]["pedestrian"]["trans_err"] == pytest.approx(0.255, abs=1e-9)
    gts2 = sample([box(0, 0), box(10, 0)], [0, 0])
    fps = sample([box(-20, -20 + i) for i in range(8)] + [box(0, 0)], [0] * 9, [0.9 - 0.05 * i for i in range(8)] + [0.1])
    m = evaluate_detections([fps], [gts2], class_names=("car",))
    assert m["label_aps"]["car"][2.0] == pytest.approx((480 / 900 - 0.5) / 81, abs=1e-12)


def test_barrier_pi_period_and_undefined_errors():
    """A barrier and a car flipped by pi: barrier orientation error 0 (period pi), car pi. Traffic cones
    have no orientation / velocity / attribute error, barriers no velocity / attribute error: NaN,
    left out of the means. One TP per class reaching recall 1: each class error is that TP's error."""
    names = ("car", "barrier", "traffic_cone")
    car_attr = ATTRIBUTE_NAMES.index("vehicle.moving")
    gt = sample([box(10, 5, 0.3), box(5, 0, 0.3, (2.0, 0.5, 1.0)), box(-5, 0, 0.3, (0.4, 0.4, 0.8))], [0, 1, 2],
                attributes=[car_attr, -1, -1])
    pred = sample([box(10.4, 5, 0.3 + math.pi, vel=(1, 0)), box(5, 0, 0.3 + math.pi, (2.0, 0.5, 1.0), (5, 0)),
                   box(-5, 0.2, 2.0, (0.4, 0.4, 0.8), (3, 0))], [0, 1, 2], [0.9, 0.8, 0.7],
                  attributes=[ATTRIBUTE_NAMES.index("vehicle.parked"), -1, -1])
    m = evaluate_detections([pred], [gt], class_names=names)
    e = m["label_tp_errors"]
    assert e["barrier"]["orient_err"] == pytest.approx(0.0, abs=1e-9)
    assert e["car"]["orient_err"] == pytest.approx(math.pi, abs=1e-9)
    for k in ("orient_err", "vel_err", "attr_err"):
        assert math.isnan(e["traffic_cone"][k])
    assert math.isnan(e["barrier"]["vel_err"]) and math.isnan(e["barrier"]["attr_err"])
    assert e["traffic_cone"]["trans_err"] == pytest.approx(0.2, abs=1e-9)
    assert m["mAOE"] == pytest.approx(math.pi / 2, abs=1e-9)                   # car and barrier only
    assert m["mAVE"] == pytest.approx(1.0, abs=1e-9) and m["mAAE"] == pytest.approx(1.0)   # the car only
    assert m["mATE"] == pytest.approx((0.4 + 0 + 0.2) / 3, abs=1e-9)


def test_nds_formula_and_a_class_without_gt():
    """NDS = (5 mAP + sum over the 5 TP errors of (1 - min(1, err))) / 10. A class without GT (truck) gets
    AP 0 and every TP error 1, and enters every mean (the devkit's no_predictions)."""
    a = ATTRIBUTE_NAMES.index("vehicle.moving")
    gt = sample([box(0, 0), box(20, 0)], [0, 0], attributes=[a, a])
    pred = sample([box(0.3, 0, vel=(2.5, 0)), box(20.3, 0, vel=(2.5, 0)), box(-10, 0)], [0, 0, 1], [0.9, 0.8, 0.5],
                  attributes=[a, a, a])
    m = evaluate_detections([pred], [gt], class_names=("car", "truck"))
    assert m["label_aps"]["truck"] == {0.5: 0.0, 1.0: 0.0, 2.0: 0.0, 4.0: 0.0}
    assert all(v == 1.0 for v in m["label_tp_errors"]["truck"].values())
    assert m["mAP"] == pytest.approx(0.5)
    want = {"mATE": (0.3 + 1) / 2, "mASE": 0.5, "mAOE": 0.5, "mAVE": (2.5 + 1) / 2, "mAAE": 0.5}
    for k, v in want.items():
        assert m[k] == pytest.approx(v, abs=1e-9)
    scores = [1 - min(1.0, v) for v in want.values()]
    assert m["NDS"] == pytest.approx((5 * 0.5 + sum(scores)) / 10, abs=1e-12)
    assert m["NDS_without_attr"] == pytest.approx((5 * 0.5 + sum(scores[:4])) / 9, abs=1e-12)
    assert m["tp_scores"]["vel_err"] == 0.0


def test_zero_velocity_mave_by_hand():
    """mAVE_zero is the mAVE of the same matched boxes with every predicted velocity 0: vel_err = |GT velocity|.
    One car class, GT speeds 5 (A), 3 (B) and an invalid velocity (C, NaN); predictions on each, scores 0.9,
    0.8, 0.7, all TPs. The running mean of 5, 3, NaN is 5, 4, 4; confidence falls 0.9 -> 0.8 -> 0.7 over
    recall 1/3 -> 2/3 -> 1, so the error is 5 for r <= 1/3, 5 - 3 (r - 1/3) on (1/3, 2/3) and 4 beyond:
    over k = 11 .. 100, 23 * 5 + (33 * 5 - 3 (1650 / 100 - 11)) + 34 * 4 = 399.5, mean 399.5 / 90."""
    gt = sample([box(0, 0, vel=(3, 4)), box(10, 0, vel=(0, 3)), box(20, 0, vel=(6, 8))], [0, 0, 0],
                velocity_valid=[True, True, False])
    pred = sample([box(0.1, 0, vel=(1, 1)), box(10.2, 0, vel=(0, 3)), box(20, 0)], [0, 0, 0], [0.9, 0.8, 0.7])
    m = evaluate_detections([pred], [gt], class_names=("car",))
    assert m["mAVE_zero"] == pytest.approx(399.5 / 90, abs=1e-12)
    assert m["mAVE"] < m["mAVE_zero"]                                    # these velocities beat zero
    still = {**pred, "boxes": pred["boxes"].clone()}
    still["boxes"][:, 7:9] = 0
    m0 = evaluate_detections([still], [gt], class_names=("car",))
    assert m0["mAVE"] == pytest.approx(m["mAVE_zero"], abs=1e-12) and m0["mAVE_zero"] == m["mAVE_zero"]
    # the devkit's numbers are untouched by the extra: NDS reads the five TP errors only
    assert set(m["tp_errors"]) == {"trans_err", "scale_err", "orient_err", "vel_err", "attr_err"}


def test_zero_velocity_mave_is_mave_with_zeroed_velocities():
    """On noisy predictions of several classes (a barrier, without velocity error, among them), mAVE_zero
    equals the mAVE that the same predictions get with their velocities set to 0, whatever velocities
    they predict."""
    rng = np.random.default_rng(4)
    names = ("car", "pedestrian", "barrier")
    gts, preds = [], []
    for _ in range(5):
        n = 6
        boxes = np.c_[rng.uniform(-20, 20, (n, 2)), np.zeros(n), np.tile([2.0, 1.0, 1.5], (n, 1)),
                      rng.uniform(-3, 3, n), rng.normal(0, 4, (n, 2))]
        labels = rng.integers(0, 3, n)
        gts.append(sample(boxes, labels, velocity_valid=rng.uniform(size=n) > 0.2))
        noisy = boxes + np.c_[rng.normal(0, 0.8, (n, 2)), np.zeros((n, 5)), rng.normal(0, 3, (n, 2))]
        preds.append(sample(noisy, labels, rng.uniform(size=n)))
    m = evaluate_detections(preds, gts, class_names=names)
    zeroed = [{**p, "boxes": torch.cat([p["boxes"][:, :7], torch.zeros(len(p["boxes"]), 2, dtype=torch.float64)], 1)}
              for p in preds]
    m0 = evaluate_detections(zeroed, gts, class_names=names)
    assert m["mAVE_zero"] == pytest.approx(m0["mAVE"], abs=1e-12) and m["mAVE"] != pytest.approx(m0["mAVE"])
    assert math.isnan(m["label_tp_errors"]["barrier"]["vel_err"])


def test_range_and_point_filters():
    """Before matching: GT and predictions at >= the class range (car 50 m, pedestrian 40 m) from the ego
    are dropped; with num_pts, GT boxes without LiDAR or radar point are dropped (their detection is a FP)."""
    gt = sample([box(5, 0), box(55, 0), box(0, 10), box(30, 30, size=(0.6, 0.6, 1.8))], [0, 0, 0, 1],
                num_pts=[10, 3, 0, 5])
    pred = sample([box(5, 0), box(55, 0), box(0, 10), box(30, 30, size=(0.6, 0.6, 1.8))], [0, 0, 0, 1],
                  [0.9, 0.8, 0.7, 0.6])
    m = evaluate_detections([pred], [gt], class_names=("car", "pedestrian"))
    assert m["n_gt"] == {"car": 1, "pedestrian": 0} and m["n_pred"] == {"car": 2, "pedestrian": 0}
    kept = evaluate_detections([sample([box(5, 0), box(0, 10)], [0, 0], [0.9, 0.7])], [sample([box(5, 0)], [0])],
                               class_names=("car", "pedestrian"))
    assert m["label_aps"] == kept["label_aps"] and m["label_aps"]["car"][2.0] < 1
    no_pts = {k: v for k, v in gt.items() if k != "num_pts"}                  # synthetic data: no point filter
    assert evaluate_detections([pred], [no_pts], class_names=("car", "pedestrian"))["n_gt"]["car"] == 2
    with pytest.raises(ValueError, match="range"):
        evaluate_detections([pred], [gt], class_names=("car", "tram"))


def test_attribute_error_interpolated_over_confidence():
    """2 GT cars, TPs at 0.9 (right attribute) and 0.8 (wrong): running attribute error 0, 1/2. The
    confidence falls linearly 0.9 -> 0.8 over recall 0.5 -> 1, so the interpolated error is r - 0.5 there
    and 0 below: attr_err = sum_{k=51}^{100} (k / 100 - 0.5) / 90 = 12.75 / 90. GT without attribute:
    NaN for every TP -> the devkit's all-NaN rule, error 1."""
    mv, pk = ATTRIBUTE_NAMES.index("vehicle.moving"), ATTRIBUTE_NAMES.index("vehicle.parked")
    gt = sample([box(0, 0), box(10, 0)], [0, 0], attributes=[mv, mv])
    pred = sample([box(0, 0), box(10, 0)], [0, 0], [0.9, 0.8], attributes=[mv, pk])
    m = evaluate_detections([pred], [gt], class_names=("car",))
    assert m["mAAE"] == pytest.approx(12.75 / 90, abs=1e-12)
    gt["attributes"] = torch.tensor([-1, -1])
    assert evaluate_detections([pred], [gt], class_names=("car",))["mAAE"] == 1.0


def test_metrics_reject_bad_input():
    gt = sample([box(0, 0)], [0])
    with pytest.raises(ValueError, match="one entry per sample"):
        evaluate_detections([], [gt], CLASSES)
    with pytest.raises(ValueError, match="scores"):
        evaluate_detections([{"boxes": gt["boxes"], "labels": gt["labels"]}], [gt], CLASSES)
    with pytest.raises(ValueError, match="sizes"):
        evaluate_detections([sample([box(0, 0, size=(0, 1, 1))], [0], [0.5])], [gt], CLASSES)


def test_nuscenes_submission_global_frame():
    """One box in an ego frame yawed by 0.7 at (100, -50, 2): translation R p + t, size (w, l, h), rotation
    the quaternion of yaw 0.7 + box yaw, velocity rotated, the class's attribute name ('' for a cone)."""
    yaw_e, t = 0.7, np.array([100.0, -50.0, 2.0])
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw_e), -math.sin(yaw_e)], [math.sin(yaw_e), math.cos(yaw_e)]]
    T[:3, 3] = t
    car, cone = NUSCENES_CLASSES.index("car"), NUSCENES_CLASSES.index("traffic_cone")
    pred = sample([box(3, 4, 0.2, (4.5, 1.9, 1.6), (2, 1)), box(1, 1, 0, (0.4, 0.3, 0.9))], [car, cone], [0.8, 0.4],
                  attributes=[ATTRIBUTE_NAMES.index("vehicle.stopped"), -1])
    sub = nuscenes_submission([pred], ["tok"], [T], NUSCENES_CLASSES, {"use_camera": True})
    json.dumps(sub)                                                          # JSON-serialisable
    b, c = sub["results"]["tok"]
    x = 100 + 3 * math.cos(0.7) - 4 * math.sin(0.7)
    y = -50 + 3 * math.sin(0.7) + 4 * math.cos(0.7)
    assert b["translation"] == pytest.approx([x, y, 2.8]) and b["size"] == pytest.approx([1.9, 4.5, 1.6])
    r = quat_to_matrix(b["rotation"])
    assert math.atan2(r[1, 0], r[0, 0]) == pytest.approx(0.9) and r[2, 2] == pytest.approx(1.0)
    assert b["velocity"] == pytest.approx([2 * math.cos(0.7) - math.sin(0.7), 2 * math.sin(0.7) + math.cos(0.7)])
    assert (b["detection_name"], b["attribute_name"], b["detection_score"]) == ("car", "vehicle.stopped", 0.8)
    assert (c["detection_name"], c["attribute_name"], b["sample_token"]) == ("traffic_cone", "", "tok")


def test_attribute_loss_and_decode():
    """Attribute CE at the centre cells, -log softmax of the target logit, averaged over the boxes that
    have an attribute; decoding takes the best attribute the class allows, -1 for a class without any."""
    torch.manual_seed(0)
    boxes, labels = hand_boxes()
    attrs = torch.tensor([5, 6, -1, 3, 7])
    t = detection_targets([boxes], [labels], DET_PC, DET_HW, 4, attributes=[attrs])
    pred = dense_pred_from_targets(t, DET_HW)
    pred["attr"] = torch.randn(1, 8, *DET_HW, dtype=torch.float64).float()
    got = float(detection_loss(pred, t)["attr"])
    cw = ((boxes[:, 0] - DET_PC[0]) / 1.6).floor().long().clamp(max=31)
    ch = ((boxes[:, 1] - DET_PC[1]) / 1.6).floor().long()
    want = [-F.log_softmax(pred["attr"][0, :, ch[k], cw[k]].double(), 0)[attrs[k]] for k in (0, 1, 3, 4)]
    assert got == pytest.approx(float(sum(want) / 4), rel=1e-5)
    hm = torch.full((1, 10, 4, 4), -10.0)
    hm[0, NUSCENES_CLASSES.index("pedestrian"), 1, 1] = hm[0, NUSCENES_CLASSES.index("barrier"), 2, 3] = 3.0
    p = {"heatmap": hm, **{k: torch.zeros(1, d, 4, 4) for k, d in REG_DIMS.items()}, "attr": torch.zeros(1, 8, 4, 4)}
    p["attr"][0, ATTRIBUTE_NAMES.index("vehicle.moving")] = 5.0                 # not a pedestrian attribute
    p["attr"][0, ATTRIBUTE_NAMES.index("pedestrian.standing")] = 1.0
    out = decode(p, [0, 0, -2, 4, 4, 4], 0.5, 10, NUSCENES_CLASSES)[0]
    got = dict(zip(out["labels"].tolist(), out["attributes"].tolist()))
    assert got == {NUSCENES_CLASSES.index("pedestrian"): ATTRIBUTE_NAMES.index("pedestrian.standing"),
                   NUSCENES_CLASSES.index("barrier"): -1}


def test_synthetic_attributes_follow_agent_state():
    """A moving vehicle is moving, a still one parked if it is a parked car (the world's `parked`, looked up by
    the box's track id) and stopped if it stands in traffic; a pedestrian moving or standing; a cyclist has a
    rider."""
    ds = SyntheticScenes(SceneConfig(n_future=1), 3, 4)
    seen = set()
    for i in range(4):
        s, parked = ds[i], ds.world(i).parked
        speed = s["boxes"][:, 7:9].norm(dim=1)
        for lab, sp, a, tid in zip(s["labels"].tolist(), speed.tolist(), s["attributes"].tolist(),
                                   s["track_ids"].tolist()):
            still = "vehicle.parked" if parked[tid] else "vehicle.stopped"
            want = (("vehicle.moving" if sp > 0.1 else still) if lab <= 1 else
                    ("pedestrian.moving" if sp > 0.1 else "pedestrian.standing") if lab == 2 else "cycle.with_rider")
            assert ATTRIBUTE_NAMES[a] == want
            seen.add(want)
    assert {"vehicle.parked", "vehicle.moving", "pedestrian.moving"} <= seen


def test_focal_loss_against_the_formula():
    """CenterNet focal loss (alpha 2, beta 4) computed cell by cell in float64, normalised by #objects."""
    torch.manual_seed(0)
    boxes, labels = hand_boxes()
    t = detection_targets([boxes[:2]], [labels[:2]], DET_PC, DET_HW, 4)
    pred = {"heatmap": torch.randn(1, 4, *DET_HW) * 3}
    pred.update({k: torch.zeros(1, d, *DET_HW) for k, d in {**REG_DIMS, "attr": 8}.items()})
    pos = t["heatmap"] == 1
    for logits in (pred["heatmap"], torch.where(pos, 0.0, -30.0)):    # random; then positives only (p = 1/2)
        pred["heatmap"] = logits
        total = 0.0
        for x, y in zip(logits.flatten().tolist(), t["heatmap"].flatten().tolist()):
            p = 1 / (1 + math.exp(-x))
            total += -math.log(p) * (1 - p) ** 2 if y == 1 else -math.log(1 - p) * p ** 2 * (1 - y) ** 4
        assert float(detection_loss(pred, t)["hm"]) == pytest.approx(total / 2, rel=1e-4)
    assert total == pytest.approx(2 * math.log(2) / 4, rel=1e-3)


def _save_pretraining_ckpt(path, cfg):
    torch.manual_seed(3)
    model = CRISP(cfg)
    opt = torch.optim.AdamW(model.parameters())
    checkpoint.save_checkpoint(str(path), model, opt, 1, cfg, train_mod.PretrainConfig())
    return model


def test_load_pretrained_backbone_only(tmp_path):
    cfg = small_cfg()
    path = tmp_path / "ckpt.pt"
    _save_pretraining_ckpt(path, cfg)
    state = torch.load(path, weights_only=True)["model"]
    torch.manual_seed(4)                                                # a different random init
    det = CRISPDetector(cfg, class_names=CLASSES)
    info = det.load_pretrained(str(path))
    own = det.crisp.state_dict()
    assert own and all(k.startswith(CRISP.BACKBONE_PREFIXES) for k in own)
    assert all(torch.equal(v, state[k]) for k, v in own.items())        # every backbone weight, by name
    n_dec = sum(k.startswith("decoder.") for k in state)
    assert n_dec > 0 and info["skipped_decoder"] == n_dec and info["loaded"] == len(own)
    assert not any(k.startswith("decoder.") for k in info["loaded_keys"])
    assert not any("decoder" in k for k in det.state_dict())


def test_load_pretrained_refuses_mismatch(tmp_path):
    cfg = small_cfg()
    path = tmp_path / "ckpt.pt"
    _save_pretraining_ckpt(path, replace(cfg, dim=24, ffn_dim=32))
    with pytest.raises(ValueError, match="dim"):
        CRISPDetector(cfg, class_names=CLASSES).load_pretrained(str(path))
    _save_pretraining_ckpt(path, cfg)                                   # right config, a weight missing
    ckpt = torch.load(path, weights_only=True)
    ckpt["model"].pop(next(k for k in ckpt["model"] if k.startswith("encoder.")))
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="missing"):
        CRISPDetector(cfg, class_names=CLASSES).load_pretrained(str(path))


def test_detector_runs_without_lidar_and_trains_the_backbone():
    cfg = small_cfg()
    batch = {k: v for k, v in small_batch(cfg).items() if k not in ("lidar_points", "lidar_origin", "fut_cur_to_prev")}
    torch.manual_seed(0)
    det = CRISPDetector(cfg, class_names=CLASSES)
    out = det.loss(batch)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    assert det.crisp.encoder.layers[-1].ffn.net[0].weight.grad.abs().sum() > 0
    assert det.head.branches["vel"][-1].weight.grad.abs().sum() > 0


def test_train_detector_smoke_deterministic():
    cfg = small_cfg()
    batch = small_batch(cfg)                                            # B = 2, cached by test_crisp
    samples = [{k: (v[i] if isinstance(v, list) or (torch.is_tensor(v) and k != "img_shape") else v)
                for k, v in batch.items()} for i in range(2)]          # back to per-scene samples
    tc = RunConfig(steps=2, batch_size=2, warmup=1, log_every=100)
    runs = [train_detector(cfg, tc, samples, samples[:1], "", 0.5, log=lambda m: None)[1] for _ in range(2)]
    assert runs[0]["labelled_scenes"] == 1 and runs[0]["task"] == "detect"
    assert runs[0]["metrics"] == runs[1]["metrics"]


def test_label_efficiency_table(tmp_path):
    cfg = small_cfg()
    path = tmp_path / "ckpt.pt"
    _save_pretraining_ckpt(path, cfg)
    batch = small_batch(cfg)
    samples = [{k: (v[i] if isinstance(v, list) or (torch.is_tensor(v) and k != "img_shape") else v)
                for k, v in batch.items()} for i in range(2)]
    lines = []
    tc = RunConfig(steps=1, batch_size=2, warmup=1, log_every=100)
    res = label_efficiency(cfg, tc, samples, samples, str(path), lines.append, fractions=(0.5, 1.0))
    assert list(res["rows"]) == ["0.5", "1.0"] and res["rows"]["0.5"]["scratch"]["labelled_scenes"] == 1
    assert any("loaded" in l for l in lines) and sum(l.lstrip().startswith(("0.5", "1 ")) for l in lines) == 2
    # the zero-velocity mAVE beside every mAVE: in each row, in the table's header and in each evaluation line
    assert all(np.isfinite(r[k]["mAVE_zero"]) for r in res["rows"].values() for k in ("scratch", "pretrained"))
    assert any("0-vel" in l for l in lines) and any("(zero velocity: " in l for l in lines)


def test_bike_rack_filter():
    """With bike_racks, bicycle / motorcycle GT and predictions centred in a rack (in the rack's yawed frame)
    are dropped; other classes in a rack are kept. The rack is yawed by pi / 2: 4 m along y, 1 m along x."""
    names = ("car", "bicycle", "motorcycle")
    rack = [[10.0, 0.0, 0.5, 4.0, 1.0, 2.0, math.pi / 2]]
    gt = sample([box(10, 1.9), box(10, 1.9, size=(1.8, 0.6, 1.7)), box(10.6, 0, size=(1.8, 0.6, 1.7)),
                 box(10.4, -1.9, size=(2.0, 0.8, 1.5))], [0, 1, 1, 2], bike_racks=rack)
    pred = sample([box(10, 1.9), box(10, 1.9, size=(1.8, 0.6, 1.7))], [0, 1], [0.9, 0.8], bike_racks=rack)
    m = evaluate_detections([pred], [gt], class_names=names)
    assert m["n_gt"] == {"car": 1, "bicycle": 1, "motorcycle": 0} and m["n_pred"] == {"car": 1, "bicycle": 0, "motorcycle": 0}


def test_in_boxes_of_a_rotated_rack_by_hand():
    """A rack yawed by 30 deg (l 4, w 1, h 2 at (2, -1, 0.5)): offsets from its centre, in the world frame,
    worked out by hand in its frame (lx = c dx + s dy, ly = -s dx + c dy with c = cos 30, s = sin 30)."""
    from heads.nuscenes_eval import in_boxes
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    rack = np.array([[2.0, -1.0, 0.5, 4.0, 1.0, 2.0, math.pi / 6]])
    # (offset in the world frame, inside?)
    cases = [((1.99 * c, 1.99 * s, 0.0), True),      # on the long axis, just short of l / 2 = 2
             ((2.01 * c, 2.01 * s, 0.0), False),     # just beyond it
             ((-0.49 * s, 0.49 * c, 0.0), True),     # on the short axis, just short of w / 2 = 0.5
             ((0.51 * s, -0.51 * c, 0.0), False),    # just beyond it, the other side
             ((1.9, 0.4, 0.0), False),               # inside the unrotated box, but lx 1.845, ly -0.604
             ((1.5, 1.0, 0.0), True),                # lx 1.799, ly 0.116: inside only once rotated
             ((0.0, 0.0, 0.99), True), ((0.0, 0.0, 1.01), False)]   # |dz| against h / 2 = 1
    pts = np.array([[2.0 + dx, -1.0 + dy, 0.5 + dz] for (dx, dy, dz), _ in cases])
    assert in_boxes(pts, rack).tolist() == [inside for _, inside in cases]


def test_in_boxes_of_a_rack_turned_90_degrees_swaps_x_and_y():
    from heads.nuscenes_eval import in_boxes
    rack = np.array([[0.0, 0.0, 0.0, 4.0, 1.0, 2.0, math.pi / 2]])            # 4 m along y, 1 m along x
    pts = np.array([[0.0, 1.9, 0.0], [1.9, 0.0, 0.0], [0.45, 0.0, 0.0], [0.55, 0.0, 0.0], [0.0, -2.1, 0.0]])
    assert in_boxes(pts, rack).tolist() == [True, False, True, False, False]


def test_detection_matches_pool_to_evaluate_detections_on_any_resample():
    """DetectionMatches.metrics(indices) equals evaluate_detections on the samples listed (repeats counted,
    in the list's order): a sample's matches do not depend on the other samples."""
    from heads.nuscenes_eval import DetectionMatches
    rng = np.random.default_rng(4)
    names = ("car", "pedestrian", "barrier")
    preds, gts = [], []
    for i in range(7):
        k, m = int(rng.integers(0, 6)), int(rng.integers(1, 8))
        gb = np.c_[rng.uniform(-45, 45, (k, 2)), rng.normal(0, 1, k), rng.uniform(0.5, 5, (k, 3)),
                   rng.uniform(-3, 3, k), rng.normal(0, 2, (k, 2))]
        pb = np.c_[rng.uniform(-45, 45, (m, 2)), rng.normal(0, 1, m), rng.uniform(0.5, 5, (m, 3)),
                   rng.uniform(-3, 3, m), rng.normal(0, 2, (m, 2))]
        near = rng.random(m) < 0.6                                   # some predictions sit near a GT
        if k:
            pb[near, :2] = gb[rng.integers(0, k, near.sum()), :2] + rng.normal(0, 0.7, (near.sum(), 2))
        gts.append({"boxes": torch.tensor(gb, dtype=torch.float32), "labels": torch.tensor(rng.integers(0, 3, k)),
                    "attributes": torch.tensor(rng.integers(-1, 8, k)), "velocity_valid": torch.tensor(rng.random(k) < 0.8),
                    "num_pts": torch.tensor(rng.integers(0, 3, k))})
        preds.append({"boxes": torch.tensor(pb, dtype=torch.float32), "scores": torch.tensor(rng.random(m).round(1)),
                      "labels": torch.tensor(rng.integers(0, 3, m)), "attributes": torch.tensor(rng.integers(0, 8, m))})
    dm = DetectionMatches(preds, gts, names)
    for idx in ([0, 1, 2, 3, 4, 5, 6], [3, 3, 0, 6, 6, 6, 1], [5, 2, 2, 4, 0, 1, 0]):
        want = evaluate_detections([preds[i] for i in idx], [gts[i] for i in idx], class_names=names)
        got = dm.metrics(idx)
        for key in ("mAP", "NDS", "mAVE", "mATE", "mASE", "mAOE", "mAAE", "mAVE_zero", "n_gt", "n_pred", "label_aps"):
            assert got[key] == want[key] or (np.isnan(got[key]) and np.isnan(want[key])), key


def test_bev_at_reads_cell_centres_and_interpolates():
    """bev_at at a cell centre is that cell's value (bev.py's convention); midway between two cells it is
    their mean; on a non-square grid with batch 2."""
    from heads.detect import bev_at
    pc = (-4.0, -3.0, -1.0, 4.0, 3.0, 1.0)                       # 8 x 6 m over W = 4, H = 3: 2 m cells
    bev = torch.randn(2, 5, 3, 4, dtype=torch.float64)
    h, w = torch.tensor([0, 2, 1]), torch.tensor([3, 0, 1])
    xy = torch.stack([-4.0 + (w + 0.5) * 2.0, -3.0 + (h + 0.5) * 2.0], -1).double()
    out = bev_at(bev, xy[None].expand(2, 3, 2), pc)
    assert out.shape == (2, 3, 5)
    assert torch.allclose(out, bev[:, :, h, w].transpose(1, 2))
    mid = bev_at(bev, torch.tensor([[[-2.0, -2.0]]] * 2, dtype=torch.float64), pc)   # between cells (0,0),(0,1)
    assert torch.allclose(mid[:, 0], 0.5 * (bev[:, :, 0, 0] + bev[:, :, 0, 1]))
    with pytest.raises(ValueError, match="xy"):
        bev_at(bev, xy, pc)
