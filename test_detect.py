"""Tests of detect.py: the CenterPoint-style head, its targets, decoding, metrics and checkpoint loading."""
import math
from dataclasses import replace

import pytest
import torch

import train as train_mod
from crisp import CRISP
from data import CLASSES
from detect import (CenterHead, CRISPDetector, REG_DIMS, decode, detection_loss, detection_targets,
                    evaluate_detections, gaussian_radius, train_detector)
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
    return pred


def test_head_output_shapes_and_bias():
    head = CenterHead(16, 4, head_dim=8)
    out = head(torch.randn(2, 16, 8, 10))
    want = {"heatmap": 4, "offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2}
    assert {k: tuple(v.shape) for k, v in out.items()} == {k: (2, c, 8, 10) for k, c in want.items()}
    assert torch.allclose(head.branches["heatmap"][-1].bias, torch.full((4,), -2.19))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        head(torch.randn(16, 8, 10))


def test_head_matches_naive_conv_reference():
    """CenterPoint head: shared conv3x3-BN-ReLU, then per output conv3x3-BN-ReLU-conv1x1, in float64
    with random weights and BatchNorm statistics on a non-square map (eval mode)."""
    from test_equations import batch_norm_eval, randomize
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
    det = decode(dense_pred_from_targets(t, DET_HW), DET_PC, score_thresh=0.5, top_k=50)[0]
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
    out = decode(pred, pc, score_thresh=0.3, top_k=10)[0]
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
    return [{"boxes": boxes, "labels": labels}, {"boxes": other, "labels": labels[:3]}]


def test_metrics_perfect_and_shifted():
    gts = _gt_set()
    perfect = [{"boxes": g["boxes"], "labels": g["labels"], "scores": torch.linspace(0.9, 0.5, len(g["boxes"]))}
               for g in gts]
    m = evaluate_detections(perfect, gts)
    assert m["mAP"] == pytest.approx(1.0) and m["NDS"] == pytest.approx(1.0)
    for k in ("mATE", "mASE", "mAOE", "mAVE"):
        assert m[k] == pytest.approx(0.0, abs=1e-6)
    shifted = [{**p, "boxes": p["boxes"] + torch.tensor([1.5, 0, 0, 0, 0, 0, 0, 0, 0])} for p in perfect]
    m = evaluate_detections(shifted, gts)
    for name in CLASSES:
        assert [m["AP"][name][t] for t in ("0.5", "1.0", "2.0", "4.0")] == pytest.approx([0, 0, 1, 1])
    assert m["mAP"] == pytest.approx(0.5) and m["mATE"] == pytest.approx(1.5, abs=1e-5)


def test_metrics_hand_computed_ap_and_absent_class():
    """3 GT cars; detections in score order TP, FP, FP, TP, TP: precision 1, 1/2, 1/3, 1/2, 3/5 at recall
    1/3, 1/3, 1/3, 2/3, 1. Interpolated (envelope) precision: 1 up to recall 1/3, 3/5 above, so over the
    recall bins 0.11 ... 1: 23 bins at 1, 67 at 3/5; AP = (23 * 0.9 + 67 * 0.5) / 90 / 0.9.
    A pedestrian detected 10 m from its GT: AP 0 and TP errors 1 (no true positive)."""
    gt = torch.zeros(4, 9)
    gt[:, 3:6] = torch.tensor([4.5, 1.9, 1.6])
    gt[:, 0] = torch.tensor([0.0, 20.0, -20.0, 5.0])
    pred = gt[[0, 0, 0, 1, 2, 3]].clone()
    pred[[1, 2], 1] = torch.tensor([10.0, -10.0])                      # far from any GT: FPs
    pred[5, 1] = 10.0                                                   # the pedestrian, 10 m off
    labels = torch.tensor([0, 0, 0, 0, 0, 2])
    m = evaluate_detections([{"boxes": pred, "scores": torch.tensor([0.9, 0.8, 0.7, 0.6, 0.5, 0.9]), "labels": labels}],
                            [{"boxes": gt, "labels": torch.tensor([0, 0, 0, 2])}])
    want = (23 * 0.9 + 67 * 0.5) / 90 / 0.9
    assert m["AP"]["car"]["2.0"] == pytest.approx(want)
    assert m["per_class"]["pedestrian"]["AP"] == 0 and m["per_class"]["pedestrian"]["ATE"] == 1.0
    assert m["AP"]["truck"] is None and m["n_gt"]["truck"] == 0       # no GT: excluded from the means
    assert m["mAP"] == pytest.approx(want / 2) and m["mATE"] == pytest.approx(0.5)


def test_focal_loss_against_the_formula():
    """CenterNet focal loss (alpha 2, beta 4) computed cell by cell in float64, normalised by #objects."""
    torch.manual_seed(0)
    boxes, labels = hand_boxes()
    t = detection_targets([boxes[:2]], [labels[:2]], DET_PC, DET_HW, 4)
    pred = {"heatmap": torch.randn(1, 4, *DET_HW) * 3}
    pred.update({k: torch.zeros(1, d, *DET_HW) for k, d in REG_DIMS.items()})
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
    train_mod.save_checkpoint(str(path), model, opt, 1, cfg, train_mod.TrainConfig())
    return model


def test_load_pretrained_backbone_only(tmp_path):
    cfg = small_cfg()
    path = tmp_path / "ckpt.pt"
    _save_pretraining_ckpt(path, cfg)
    state = torch.load(path, weights_only=True)["model"]
    torch.manual_seed(4)                                                # a different random init
    det = CRISPDetector(cfg)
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
        CRISPDetector(cfg).load_pretrained(str(path))
    _save_pretraining_ckpt(path, cfg)                                   # right config, a weight missing
    ckpt = torch.load(path, weights_only=True)
    ckpt["model"].pop(next(k for k in ckpt["model"] if k.startswith("encoder.")))
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="missing"):
        CRISPDetector(cfg).load_pretrained(str(path))


def test_detector_runs_without_lidar_and_trains_the_backbone():
    cfg = small_cfg()
    batch = {k: v for k, v in small_batch(cfg).items() if k not in ("lidar_points", "lidar_origin", "fut_cur_to_prev")}
    torch.manual_seed(0)
    det = CRISPDetector(cfg)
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
    tc = train_mod.TrainConfig(steps=2, batch_size=2, warmup=1, log_every=100)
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
    tc = train_mod.TrainConfig(steps=1, batch_size=2, warmup=1, log_every=100)
    from detect import label_efficiency
    res = label_efficiency(cfg, tc, samples, samples, str(path), lines.append, fractions=(0.5, 1.0))
    assert list(res["rows"]) == ["0.5", "1.0"] and res["rows"]["0.5"]["scratch"]["labelled_scenes"] == 1
    assert any("loaded" in l for l in lines) and sum(l.lstrip().startswith(("0.5", "1 ")) for l in lines) == 2
