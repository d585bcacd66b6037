"""Tests of motion.py: MotionHead's shapes, frame, masking, equivariance and gradients; motion_loss and the
constant-velocity baseline against hand-computed values; UniAD's motion metrics against hand-computed cases and
a naive float64 transcription of UniAD's accumulate / accumulate_motion / prediction_metrics / calc_tp."""
import math

import numpy as np
import pytest
import torch

from heads.motion import (MotionHead, agent_state, cv_forecast, evaluate_motion, forecast_errors, motion_loss,
                    traj_fde)

PC = [-25.6, -25.6, -2.0, 25.6, 25.6, 4.0]


def head_inputs(B=2, A=3, C=16, hw=(24, 40), seed=0):
    g = torch.Generator().manual_seed(seed)
    boxes = torch.randn(B, A, 9, generator=g) * 6
    boxes[..., 3:6] = boxes[..., 3:6].abs() + 1
    return torch.randn(B, A, C, generator=g), agent_state(boxes), torch.randn(B, C, *hw, generator=g), boxes


# --------------------------------------------------------------------------- head

def test_agent_state_by_hand():
    b = torch.tensor([[[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, math.pi / 6, 3.0, -1.0]]]).repeat(2, 1, 1)
    s = agent_state(b)
    assert s.shape == (2, 1, 8)
    torch.testing.assert_close(s[1, 0], torch.tensor([1.0, 2.0, 3.0, -1.0, 0.5, math.sqrt(3) / 2, 4.0, 2.0]))
    with pytest.raises(ValueError, match=r"\(B, A, 9\)"):
        agent_state(b[0])


def test_head_shapes_and_absolute_frame():
    torch.manual_seed(0)
    feat, state, bev, _ = head_inputs()
    head = MotionHead(16, hidden=32)
    out = head(feat, state, bev, PC)
    assert out["traj"].shape == (2, 3, 6, 12, 2) and out["logits"].shape == (2, 3, 6)
    # offsets fixed to (1, -0.5) per step: traj[t] = (x, y) + (t + 1) (1, -0.5), every mode
    last = head.traj_out[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([1.0, -0.5]).repeat(12))
    traj = head(feat, state, bev, PC)["traj"]
    t = torch.arange(1, 13, dtype=torch.float32)[:, None] * torch.tensor([1.0, -0.5])
    want = state[:, :, None, None, :2] + t
    torch.testing.assert_close(traj, want.expand_as(traj))


def test_head_gradients_reach_bev_feat_and_map():
    torch.manual_seed(0)
    feat, state, bev, _ = head_inputs()
    maps = torch.rand(2, 3, 16, 20)
    for t in (feat, bev, maps):
        t.requires_grad_(True)
    out = MotionHead(16, map_dim=3, hidden=32)(feat, state, bev, PC, map_probs=maps)
    (out["traj"].square().mean() + out["logits"].square().mean()).backward()
    for t in (feat, bev, maps):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_padded_agents_are_zero_and_influence_nothing():
    torch.manual_seed(0)
    feat, state, bev, _ = head_inputs()
    mask = torch.tensor([[True, False, True], [False, False, False]])
    head = MotionHead(16, hidden=32)
    out = head(feat, state, bev, PC, agent_mask=mask)
    for v in out.values():
        assert torch.isfinite(v).all()
        assert (v[~mask] == 0).all() and (v[mask] != 0).any()
    feat2, state2 = feat.clone(), state.clone()
    feat2[~mask], state2[~mask] = 7.0, -3.0                       # garbage in the padded slots
    out2 = head(feat2, state2, bev, PC, agent_mask=mask)
    for k in out:
        torch.testing.assert_close(out2[k], out[k])


def test_agents_interact():
    """The agent-agent attention: changing agent 1 changes agent 0's forecast."""
    torch.manual_seed(0)
    feat, state, bev, _ = head_inputs()
    head = MotionHead(16, hidden=32)
    feat2 = feat.clone()
    feat2[:, 1] += 1.0
    assert not torch.allclose(head(feat2, state, bev, PC)["traj"][:, 0], head(feat, state, bev, PC)["traj"][:, 0])


def test_map_path_and_its_checks():
    torch.manual_seed(0)
    feat, state, bev, _ = head_inputs()
    head = MotionHead(16, map_dim=2, hidden=32)
    maps = torch.rand(2, 2, 10, 14)
    a = head(feat, state, bev, PC, map_probs=maps)["traj"]
    b = head(feat, state, bev, PC, map_probs=1 - maps)["traj"]
    assert a.shape == (2, 3, 6, 12, 2) and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="map_probs"):
        head(feat, state, bev, PC)
    with pytest.raises(ValueError, match="map_probs"):
        head(feat, state, bev, PC, map_probs=torch.rand(2, 3, 10, 14))
    with pytest.raises(ValueError, match="map_dim = 0"):
        MotionHead(16, hidden=32)(feat, state, bev, PC, map_probs=maps)


def test_head_permutation_equivariance():
    torch.manual_seed(0)
    feat, state, bev, _ = head_inputs(A=4)
    mask = torch.tensor([[True, True, False, True], [True, True, True, True]])
    head = MotionHead(16, hidden=32)
    out = head(feat, state, bev, PC, agent_mask=mask)
    perm = torch.tensor([2, 0, 3, 1])
    outp = head(feat[:, perm], state[:, perm], bev, PC, agent_mask=mask[:, perm])
    for k in out:
        torch.testing.assert_close(outp[k], out[k][:, perm], atol=1e-5, rtol=1e-5)


def test_head_rejects_bad_input():
    feat, state, bev, _ = head_inputs()
    head = MotionHead(16, hidden=32)
    with pytest.raises(ValueError, match="agent_state"):
        head(feat, state[..., :7], bev, PC)
    with pytest.raises(ValueError, match="agent_feat"):
        head(feat[0], state, bev, PC)
    with pytest.raises(ValueError, match="bev"):
        head(feat, state, bev[:, :8], PC)
    with pytest.raises(ValueError, match="agent_mask"):
        head(feat, state, bev, PC, agent_mask=torch.ones(2, 4, dtype=torch.bool))
    bad = feat.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        head(bad, state, bev, PC)


def test_tiny_overfit():
    """30 Adam steps on one fixed example more than halve the loss (one thread: tiny ops, no thread overhead)."""
    torch.manual_seed(0)
    feat, state, bev, boxes = head_inputs(B=2, A=2, C=8, hw=(6, 10))
    gt = cv_forecast(boxes)[..., 0, :, :] + 0.05 * torch.arange(12.0)[:, None] ** 2   # a curving future
    valid, mask = torch.ones(2, 2, 12, dtype=torch.bool), torch.ones(2, 2, dtype=torch.bool)
    head = MotionHead(8, hidden=16)
    opt = torch.optim.Adam(head.parameters(), 1e-2)
    threads, losses = torch.get_num_threads(), []
    torch.set_num_threads(1)
    try:
        for _ in range(30):
            loss = motion_loss(head(feat, state, bev, PC), gt, valid, mask)["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
    finally:
        torch.set_num_threads(threads)
    assert losses[-1] < 0.5 * losses[0]


# --------------------------------------------------------------------------- loss and baseline

def line(n=12, vx=1.0, x0=0.0, y0=0.0):
    """(n, 2) straight future at vx m/s along x from (x0, y0), 0.5 s steps."""
    t = 0.5 * torch.arange(1, n + 1, dtype=torch.float32)
    return torch.stack([x0 + vx * t, torch.full_like(t, y0)], 1)


def test_loss_picks_the_best_mode_by_ade():
    gt = line()                                                          # (12, 2)
    traj = torch.stack([gt + torch.tensor([0.6, 0.8]),                   # ADE 1, FDE 1
                        gt + torch.tensor([0.0, 0.3]),                   # ADE 0.3: the best mode
                        torch.cat([gt[:11] + 2.0, gt[11:]])])            # ADE 11 sqrt(8) / 12, FDE 0
    logits = torch.tensor([0.0, 1.0, 2.0])
    pred = {"traj": traj[None, None].repeat(2, 1, 1, 1, 1), "logits": logits[None, None].repeat(2, 1, 1)}
    out = motion_loss(pred, gt[None, None].repeat(2, 1, 1, 1), torch.ones(2, 1, 12, dtype=torch.bool),
                      torch.ones(2, 1, dtype=torch.bool))
    ce = -(1.0 - math.log(math.exp(0) + math.exp(1) + math.exp(2)))
    assert out["ade"].item() == pytest.approx(0.3, abs=1e-6)
    assert out["cls"].item() == pytest.approx(ce, abs=1e-6)
    assert out["fde"].item() == pytest.approx(0.0, abs=1e-6)           # min over modes: mode 2
    assert out["loss"].item() == pytest.approx(0.5 * 0.3 + 0.5 * ce, abs=1e-6)


def test_loss_masks_steps_agents_and_normalises():
    """Agent 0: offset 1 at its 8 valid steps (last valid step 7); agent 1: offset 3; agent 2 has no valid step,
    agent 3 is padding: both contribute nothing, the means are over the 2 others."""
    gt = line()[None, None].repeat(1, 4, 1, 1)                          # (1, 4, 12, 2)
    off = torch.tensor([1.0, 3.0, 5.0, 7.0])[:, None, None] * torch.tensor([0.0, 1.0])
    traj = (gt[0] + off)[None, :, None].clone()                          # (1, 4, 1, 12, 2)
    traj[0, 0, 0, 8:] += 100.0                                           # beyond agent 0's valid steps
    valid = torch.ones(1, 4, 12, dtype=torch.bool)
    valid[0, 0, 8:], valid[0, 2] = False, False
    mask = torch.tensor([[True, True, True, False]])
    pred = {"traj": traj.requires_grad_(True), "logits": torch.zeros(1, 4, 1)}
    out = motion_loss(pred, gt, valid, mask)
    assert out["ade"].item() == pytest.approx(2.0) and out["fde"].item() == pytest.approx(2.0)
    assert out["cls"].item() == pytest.approx(0.0, abs=1e-7)
    out["loss"].backward()
    assert torch.isfinite(traj.grad).all() and (traj.grad[0, 2:] == 0).all() and (traj.grad[0, 0, 0, 8:] == 0).all()
    none = motion_loss(pred, gt, torch.zeros_like(valid), mask)          # no valid step anywhere: 0, finite
    assert all(v.item() == 0 for v in none.values())


def test_loss_gradient_finite_at_the_exact_answer():
    gt = line()[None, None]
    traj = gt[:, :, None].clone().requires_grad_(True)
    out = motion_loss({"traj": traj, "logits": torch.zeros(1, 1, 1)}, gt, torch.ones(1, 1, 12, dtype=torch.bool),
                      torch.ones(1, 1, dtype=torch.bool))
    out["loss"].backward()
    assert out["loss"].item() == 0 and torch.isfinite(traj.grad).all()


def test_loss_rejects_bad_input():
    pred = {"traj": torch.zeros(1, 2, 3, 12, 2), "logits": torch.zeros(1, 2, 3)}
    gt, valid = torch.zeros(1, 2, 12, 2), torch.ones(1, 2, 12, dtype=torch.bool)
    mask = torch.ones(1, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match="gt_future"):
        motion_loss(pred, gt[:, :, :6], valid, mask)
    with pytest.raises(ValueError, match="logits"):
        motion_loss({"traj": pred["traj"], "logits": torch.zeros(1, 2, 4)}, gt, valid, mask)
    with pytest.raises(ValueError, match="NaN"):
        motion_loss(pred, gt * float("nan"), valid, mask)


def test_cv_forecast_by_hand():
    b = torch.zeros(2, 3, 9)
    b[1, 2, :2], b[1, 2, 7:9] = torch.tensor([1.0, 2.0]), torch.tensor([2.0, -1.0])
    traj = cv_forecast(b)
    assert traj.shape == (2, 3, 1, 12, 2) and (traj[0] == 0).all()
    t = 0.5 * torch.arange(1, 13, dtype=torch.float32)
    torch.testing.assert_close(traj[1, 2, 0], torch.stack([1 + 2 * t, 2 - t], 1))
    assert cv_forecast(b[1], steps=4, dt=1.0).shape == (3, 1, 4, 2)
    torch.testing.assert_close(cv_forecast(b[1], steps=4, dt=1.0)[2, 0, 3], torch.tensor([9.0, -2.0]))
    with pytest.raises(ValueError, match=r"\(A, 9\)"):
        cv_forecast(b[..., :7])


# --------------------------------------------------------------------------- metrics

def fut(n=12, vx=1.0, x0=0.0, y0=0.0):
    return line(n, vx, x0, y0).double().numpy()


def gt_sample(xys, labels, futures, valid=None):
    G = len(xys)
    boxes = np.zeros((G, 9))
    boxes[:, :2], boxes[:, 3:6] = np.asarray(xys, float).reshape(G, 2), 1.0
    futures = np.asarray(futures, float).reshape(G, 12, 2)
    valid = np.ones((G, 12), bool) if valid is None else np.asarray(valid, bool)
    return dict(boxes=boxes, labels=np.asarray(labels), future=futures, future_valid=valid)


def pred_sample(xys, labels, scores, trajs):
    N = len(xys)
    boxes = np.zeros((N, 9))
    boxes[:, :2], boxes[:, 3:6] = np.asarray(xys, float).reshape(N, 2), 1.0
    return dict(boxes=boxes, labels=np.asarray(labels), scores=np.asarray(scores, float),
                traj=np.asarray(trajs, float).reshape(N, -1, 12, 2) if N else np.zeros((0, 1, 12, 2)))


def two_cars(offsets=(0.0, 0.0), scores=(0.9, 0.8)):
    """Two car GT (10, 0) and (-10, 5) moving 1 m/s along x; predictions at their centres whose one mode is the GT
    future shifted by offsets[i] along y."""
    f = [fut(x0=10), fut(x0=-10, y0=5)]
    g = gt_sample([(10, 0), (-10, 5)], [0, 1], f)
    p = pred_sample([(10, 0), (-10, 5)], [0, 3], scores, [f[i] + [0, offsets[i]] for i in range(2)])
    return p, g


def test_perfect_forecast():
    p, g = two_cars()
    out = evaluate_motion([p, p], [g, g])
    for table in ("standard", "motion_map", "epa"):
        r = out[table]["car"]
        assert (r["minADE"], r["minFDE"], r["MR"], r["n_gt"], r["n_match"], r["n_fp"]) == (0, 0, 0, 4, 4, 0)
        assert r["EPA"] == pytest.approx(4 / (4 + 1e-5))
        assert out[table]["pedestrian"] is None                          # no pedestrian GT: absent, not 0


def test_one_agent_off_by_a_known_amount_and_the_miss_threshold():
    for off, miss in ((1.5, 0.0), (1.99, 0.0), (2.01, 1.0)):
        p, g = two_cars(offsets=(0.0, off))
        s = evaluate_motion([p], [g])
        # TPs in score order: errors 0 then off; the running mean 0, off / 2 interpolated over recall:
        # 0 at recall <= 0.5, then (r - 0.5) off at recall r; calc_tp = mean over r = 0.11 .. 1 (90 samples)
        curve = sum((k / 100 - 0.5) for k in range(51, 101)) / 90
        r = s["standard"]["car"]
        assert r["minADE"] == pytest.approx(off * curve) and r["minFDE"] == pytest.approx(off * curve)
        assert r["MR"] == pytest.approx(miss * curve)
        hits = 1 + (off < 2)                                             # EPA hit: centre < 2 m and FDE < 2 m
        assert s["epa"]["car"]["n_match"] == hits and r["EPA"] == pytest.approx(hits / (2 + 1e-5))
        assert s["epa"]["car"]["n_fp"] == 2 - hits and s["standard"]["car"]["n_fp"] == 0


def test_miss_is_the_worst_step_not_the_last():
    """One car; the single mode is exact except 2.5 m off at step 5: ADE 2.5 / 12, FDE 0, a miss (max over steps
    > 2 m); still an EPA hit (FDE < 2 m)."""
    f = fut()
    t = f.copy()
    t[5, 1] += 2.5
    out = evaluate_motion([pred_sample([(0, 0)], [0], [0.5], [t])], [gt_sample([(0, 0)], [0], [f])])
    r = out["standard"]["car"]
    assert r["minADE"] == pytest.approx(2.5 / 12) and r["minFDE"] == 0 and r["MR"] == 1
    assert r["EPA"] == pytest.approx(1 / (1 + 1e-5))


def test_gt_without_future_counts_zero_error_and_is_never_a_hit():
    """Car A has error 1 (score 0.9), car B no future (score 0.8 or 0.95): B's 0 enters the standard means,
    in score order; B never passes the FDE gate."""
    f = [fut(x0=10), np.zeros((12, 2))]
    g = gt_sample([(10, 0), (-10, 5)], [0, 0], f, valid=[[True] * 12, [False] * 12])
    for sb, want in ((0.8, (40 + sum(1.5 - k / 100 for k in range(51, 101))) / 90),
                     (0.95, sum(k / 100 - 0.5 for k in range(51, 101)) / 90)):
        p = pred_sample([(10, 0), (-10, 5)], [0, 0], [0.9, sb], [f[0] + [0, 1.0], np.zeros((12, 2))])
        out = evaluate_motion([p], [g])
        r = out["standard"]["car"]
        assert r["n_match"] == 2 and r["minADE"] == pytest.approx(want) and r["minFDE"] == pytest.approx(want)
        assert r["MR"] == 0
        assert out["epa"]["car"]["n_match"] == 1 and r["EPA"] == pytest.approx(1 / (2 + 1e-5))


def test_false_positive_lowers_epa_by_half_over_n():
    p, g = two_cars()
    fp = pred_sample([(0, -20)], [1], [0.95], [fut()])                  # a car 10 m from any GT
    p2 = {k: np.concatenate([p[k], fp[k]]) for k in p}
    r = evaluate_motion([p2], [g])["standard"]["car"]
    assert r["n_fp"] == 1 and r["EPA"] == pytest.approx((2 - 0.5) / (2 + 1e-5))
    assert r["minADE"] == 0                                              # the FP has no error, only recall / precision


def test_mode_selection_ade_and_fde_minimised_separately():
    """Mode 0: 0.5 m off at every step (ADE 0.5, FDE 0.5); mode 1: exact at the last step, 3 m off before
    (ADE 33 / 12, FDE 0); mode 2: 5 m off. minADE = 0.5 (mode 0), minFDE = 0 (mode 1), no miss (mode 0)."""
    f = fut()
    m1 = f + [0, 3.0]
    m1[-1] = f[-1]
    out = evaluate_motion([pred_sample([(0, 0)], [0], [0.7], [[f + [0, 0.5], m1, f + [5.0, 0]]])],
                          [gt_sample([(0, 0)], [0], [f])])
    r = out["standard"]["car"]
    assert (r["minADE"], r["minFDE"], r["MR"]) == (pytest.approx(0.5), 0.0, 0.0)


def test_matching_variants_thresholds_and_greedy_order():
    f = fut()
    g = gt_sample([(0, 0)], [0], [f])
    shifted = pred_sample([(1.5, 0)], [0], [0.9], [f])                 # centre 1.5 m off, forecast exact
    out = evaluate_motion([shifted], [g])
    assert out["standard"]["car"]["n_match"] == 1 and out["epa"]["car"]["n_match"] == 1
    assert out["motion_map"]["car"]["n_match"] == 0 and out["motion_map"]["car"]["minADE"] == 1.0   # no match: 1
    # greedy by score: the farther but higher-scored prediction takes the GT, the exact one is a FP
    two = pred_sample([(1.5, 0), (0, 0)], [0, 0], [0.9, 0.5], [f + [0, 1.0], f])
    r = evaluate_motion([two], [g])["standard"]["car"]
    assert r["n_match"] == 1 and r["n_fp"] == 1 and r["minADE"] == pytest.approx(1.0)
    # the FDE gate reads the nearest GT only: a bad forecast for the nearest GT is a FP even though a second GT
    # 1.5 m away would pass the gate
    g2 = gt_sample([(0, 0), (0, 1.5)], [0, 0], [f, f + [0, 1.5]])
    p = pred_sample([(0, 0.5)], [0], [0.9], [f + [0, 2.5]])          # FDE 2.5 to the nearest, 1.0 to the other
    e = evaluate_motion([p], [g2])
    assert e["standard"]["car"]["n_match"] == 1 and e["epa"]["car"]["n_match"] == 0


def test_epa_zero_without_any_match_else_possibly_negative():
    f = fut()
    g = gt_sample([(0, 0), (20, 0)], [0, 2], [f, f + [20, 0]])
    # pedestrian: only a far-off FP -> no match at all -> EPA 0 (not -0.5)
    p = pred_sample([(0, 0), (-20, 0)], [0, 2], [0.9, 0.9], [f, f])
    assert evaluate_motion([p], [g])["standard"]["pedestrian"]["EPA"] == 0
    # pedestrian: a detection match with a bad forecast, and a FP -> (0 - 0.5) / 1
    p = pred_sample([(0, 0), (20, 0), (-20, 0)], [0, 2, 2], [0.9, 0.9, 0.8], [f, f, f])
    r = evaluate_motion([p], [g])["epa"]["pedestrian"]
    assert r["n_match"] == 0 and r["EPA"] == pytest.approx(-0.5 / (1 + 1e-5))


def test_range_filter_drops_far_predictions_and_gt_by_group():
    """UniAD's MotionEval filters predictions and GT at BEV distance >= the group's range (car group 50 m, a
    cyclist included; pedestrian 40 m). By hand, kept: car GT (30, 0), cyclist GT (45, 0) (past the detection's
    40 m for bicycles, inside the car group's 50 m), pedestrian GT (39, 0); dropped: car GT (0, 50) (exactly 50 m),
    pedestrian GT (40, 0), the predictions on them and a car prediction at (55, 0) (score 0.95, near no GT).
      car: predictions in score order (30, 0) 0.9 exact -> TP, error 0; (45, 0) 0.8, 1 m off at every step -> TP,
    ADE = FDE = 1, no miss; (0, -49.9) 0.6 -> FP (kept: 49.9 < 50). n_gt 2: recall 0.5 then 1 at confidences 0.9,
    0.8; the running mean error 0, 0.5 interpolated on the confidence is r - 0.5 at recall r in (0.5, 1], 0 below;
    calc_tp = mean over r = 0.11 .. 1 (90 samples) = sum_{k=51}^{100} (k / 100 - 0.5) / 90 = 12.75 / 90.
    EPA = (2 hits (FDE 1 < 2 m) - 0.5 * 1 FP) / 2.
      pedestrian: (39, 0) 0.5 exact -> TP; the dropped (40, 0) prediction (score 0.9, 3 m off) would have matched
    first: minADE 0, EPA 1 / 1."""
    def f(x, y):
        return fut(x0=x, y0=y)
    gt = gt_sample([(30, 0), (0, 50), (45, 0), (39, 0), (40, 0)], [0, 1, 3, 2, 2],
                   [f(30, 0), f(0, 50), f(45, 0), f(39, 0), f(40, 0)])
    pred = pred_sample([(30, 0), (0, 50), (45, 0), (55, 0), (0, -49.9), (39, 0), (40, 0)], [0, 1, 3, 0, 1, 2, 2],
                       [0.9, 0.7, 0.8, 0.95, 0.6, 0.5, 0.9],
                       [f(30, 0), f(0, 50), f(45, 1), f(55, 0), f(0, -49.9), f(39, 0), f(40, 3)])
    out = evaluate_motion([pred], [gt])
    car, ped = out["standard"]["car"], out["standard"]["pedestrian"]
    assert (car["n_gt"], car["n_match"], car["n_fp"]) == (2, 2, 1)
    assert car["minADE"] == pytest.approx(12.75 / 90) and car["minFDE"] == pytest.approx(12.75 / 90)
    assert car["MR"] == 0 and car["EPA"] == pytest.approx(1.5 / (2 + 1e-5))
    assert (ped["n_gt"], ped["n_match"], ped["n_fp"], ped["minADE"], ped["MR"]) == (1, 1, 0, 0, 0)
    assert ped["EPA"] == pytest.approx(1 / (1 + 1e-5))
    # the ranges are the group's: widened, every box counts (3 car GT, the (55, 0) FP first in score order)
    wide = evaluate_motion([pred], [gt], group_range={"car": 60, "pedestrian": 60})["standard"]
    assert (wide["car"]["n_gt"], wide["car"]["n_fp"], wide["pedestrian"]["n_gt"]) == (3, 2, 2)
    assert wide["car"]["EPA"] == pytest.approx((3 - 0.5 * 2) / (3 + 1e-5))


def test_zero_point_gt_is_dropped_predictions_are_not():
    """GT with num_pts == 0 is dropped (the devkit's filter_eval_boxes; predictions carry no counts). By hand: car
    GT (10, 0) with 5 points stays, car GT (-10, 5) with 0 points goes, and so does the only pedestrian (0 points).
    car: (10, 0) 0.9 exact -> TP; (-10, 5) 0.8 exact, now near no GT -> FP. n_gt 1, minADE 0, EPA (1 - 0.5) / 1.
    pedestrian: no GT left -> None. Without the counts: 2 car TPs, EPA 2 / 2."""
    p, g = two_cars()
    ped_g = gt_sample([(0, 8)], [2], [fut(y0=8)])
    ped_p = pred_sample([(0, 8)], [2], [0.7], [fut(y0=8)])
    g = {k: np.concatenate([g[k], ped_g[k]]) for k in g}
    p = {k: np.concatenate([p[k], ped_p[k]]) for k in p}
    out = evaluate_motion([p], [dict(g, num_pts=torch.tensor([5, 0, 0]))])["standard"]
    car = out["car"]
    assert (car["n_gt"], car["n_match"], car["n_fp"], car["minADE"], car["MR"]) == (1, 1, 1, 0, 0)
    assert car["EPA"] == pytest.approx(0.5 / (1 + 1e-5)) and out["pedestrian"] is None
    every = evaluate_motion([p], [g])["standard"]
    assert every["car"]["EPA"] == pytest.approx(2 / (2 + 1e-5)) and every["pedestrian"]["n_gt"] == 1
    # a count of 1 keeps the box: the same as no counts
    assert evaluate_motion([p], [dict(g, num_pts=np.ones(3, np.int64))]) == evaluate_motion([p], [g])
    # an empty sample may carry an empty count
    empty = gt_sample(np.zeros((0, 2)), [], np.zeros((0, 12, 2)), np.zeros((0, 12), bool))
    two = evaluate_motion([p, pred_sample(np.zeros((0, 2)), [], [], [])], [g, dict(empty, num_pts=[])])
    assert two["standard"]["car"]["n_gt"] == 2


def test_forecast_errors_match_a_naive_transcription():
    rng = np.random.default_rng(1)
    M, K, T = 7, 4, 12
    traj, future = rng.normal(0, 2, (M, K, T, 2)), rng.normal(0, 2, (M, T, 2))
    n = rng.integers(0, T + 1, M)
    n[:3] = (0, T, 5)
    valid = np.arange(T)[None] < n[:, None]                              # UniAD's GT: a prefix of n steps
    ade, fde, miss = forecast_errors(traj, future, valid)
    for i in range(M):
        if n[i] == 0:
            assert (ade[i], fde[i], miss[i]) == (0, 0, 0)
            continue
        d = [[math.hypot(*(traj[i, k, t] - future[i, t])) for t in range(n[i])] for k in range(K)]
        assert ade[i] == pytest.approx(min(sum(x) / n[i] for x in d), rel=1e-12)
        assert fde[i] == pytest.approx(min(x[n[i] - 1] for x in d), rel=1e-12)    # UniAD: index n - 1
        assert miss[i] == float(min(max(x) for x in d) > 2.0)
    tf = traj_fde(traj, future, valid)
    assert tf.shape == (M, M) and np.isinf(tf[:, 0]).all()
    assert tf[3, 2] == pytest.approx(min(math.hypot(*(traj[3, k, 4] - future[2, 4])) for k in range(K)))


def naive_uniad(preds, gts, labels, center_th, fde_th=None):
    """Float64 transcription of UniAD's accumulate (fde_th None) / accumulate_motion with prediction_metrics and
    the devkit's cummean + calc_tp, one group. -> (minADE, minFDE, MR, n_tp, n_fp)."""
    boxes = [(i, j) for i, p in enumerate(preds) for j in range(len(p["labels"])) if p["labels"][j] in labels]
    npos = sum(sum(l in labels for l in g["labels"]) for g in gts)
    conf = [preds[i]["scores"][j] for i, j in boxes]
    order = [k for (v, k) in sorted((v, k) for k, v in enumerate(conf))][::-1]
    taken, tp, md = set(), [], {"ade": [], "fde": [], "mr": [], "conf": []}
    for k in order:
        i, j = boxes[k]
        p, g = preds[i], gts[i]
        best, bj = np.inf, None
        for gj in range(len(g["labels"])):
            if g["labels"][gj] in labels and (i, gj) not in taken:
                d = math.hypot(*(g["boxes"][gj, :2] - p["boxes"][j, :2]))
                if d < best:
                    best, bj = d, gj
        ok = best < center_th
        if ok and fde_th is not None:
            nv = int(g["future_valid"][bj].sum())
            ok = nv > 0 and min(math.hypot(*(p["traj"][j, m, nv - 1] - g["future"][bj, nv - 1]))
                                for m in range(p["traj"].shape[1])) < fde_th
        tp.append(ok)
        if ok:
            taken.add((i, bj))
            nv = int(g["future_valid"][bj].sum())
            d = [[math.hypot(*(p["traj"][j, m, t] - g["future"][bj, t])) for t in range(nv)]
                 for m in range(p["traj"].shape[1])]
            md["ade"].append(min(sum(x) / nv for x in d) if nv else 0.0)
            md["fde"].append(min(x[nv - 1] for x in d) if nv else 0.0)
            md["mr"].append(float(min(max(x) for x in d) > 2.0) if nv else 0.0)
            md["conf"].append(conf[k])
    if not md["conf"]:
        return 1.0, 1.0, 1.0, 0, len(tp)
    ctp = np.cumsum(tp).astype(float)
    rec = ctp / npos
    c = np.interp(np.linspace(0, 1, 101), rec, np.array([conf[k] for k in order]), right=0)
    nz = np.nonzero(c)[0]
    last = nz[-1] if len(nz) else 0
    res = []
    for key in ("ade", "fde", "mr"):
        x = np.array(md[key])
        run = np.cumsum(x) / np.arange(1, len(x) + 1)
        curve = np.interp(c[::-1], np.array(md["conf"])[::-1], run[::-1])[::-1]
        res.append(1.0 if last < 11 else float(np.mean(curve[11:last + 1])))
    return (*res, int(sum(tp)), len(tp) - int(sum(tp)))


def random_scene(rng, n_gt, n_pred):
    """GT agents in a 30 m square with random-walk futures, some truncated; predictions near some GT
    (centre noise up to ~2 m, forecast noise up to ~3 m), plus FPs."""
    labels = rng.integers(0, 4, n_gt)
    xy = rng.uniform(-15, 15, (n_gt, 2))
    f = xy[:, None] + np.cumsum(rng.normal(0, 0.7, (n_gt, 12, 2)), 1)
    n = rng.integers(0, 13, n_gt)
    valid = np.arange(12)[None] < n[:, None]
    g = gt_sample(xy, labels, np.where(valid[..., None], f, 0.0), valid)
    src = rng.integers(0, n_gt, n_pred)
    far = rng.random(n_pred) < 0.25
    pxy = np.where(far[:, None], rng.uniform(-15, 15, (n_pred, 2)), xy[src] + rng.normal(0, 0.9, (n_pred, 2)))
    traj = f[src][:, None] + rng.normal(0, 1.2, (n_pred, 3, 12, 2))
    plab = np.where(rng.random(n_pred) < 0.9, labels[src], rng.integers(0, 4, n_pred))
    return pred_sample(pxy, plab, rng.random(n_pred).round(2), traj), g    # rounded: ties in scores


def test_evaluate_matches_naive_uniad_transcription():
    rng = np.random.default_rng(7)
    scenes = [random_scene(rng, int(rng.integers(3, 9)), int(rng.integers(2, 12))) for _ in range(5)]
    preds, gts = [s[0] for s in scenes], [s[1] for s in scenes]
    out = evaluate_motion(preds, gts)
    checked = 0
    for group, labels in {"car": (0, 1, 3), "pedestrian": (2,)}.items():
        n_gt = sum(int(np.isin(g["labels"], labels).sum()) for g in gts)
        det = naive_uniad(preds, gts, labels, 2.0)
        for table, (cth, fth) in {"standard": (2.0, None), "motion_map": (1.0, 2.0), "epa": (2.0, 2.0)}.items():
            ade, fde, mr, n_tp, n_fp = naive_uniad(preds, gts, labels, cth, fth)
            r = out[table][group]
            assert (r["n_match"], r["n_fp"]) == (n_tp, n_fp)
            assert (r["minADE"], r["minFDE"], r["MR"]) == (pytest.approx(ade, abs=1e-12), pytest.approx(fde, abs=1e-12),
                                                           pytest.approx(mr, abs=1e-12))
            epa_tp = naive_uniad(preds, gts, labels, 2.0, 2.0)[3]
            assert r["EPA"] == pytest.approx((epa_tp - 0.5 * (det[4] if det[3] else 0)) / (n_gt + 1e-5), abs=1e-12)
            checked += r["n_match"] > 0 and r["minADE"] not in (0.0, 1.0)
    assert checked >= 4                                                  # the random case is not degenerate


def test_evaluate_rejects_bad_input():
    p, g = two_cars()
    with pytest.raises(ValueError, match="one entry per sample"):
        evaluate_motion([p], [g, g])
    with pytest.raises(ValueError, match="at least one"):
        evaluate_motion([], [])
    with pytest.raises(ValueError, match="mode_scores"):
        evaluate_motion([dict(p, mode_scores=np.zeros((2, 3)))], [g])
    with pytest.raises(ValueError, match="traj"):
        evaluate_motion([dict(p, traj=p["traj"][:, :, :6])], [g])         # T = 6 against the GT's 12
    with pytest.raises(ValueError, match="NaN"):
        evaluate_motion([dict(p, traj=p["traj"] * np.nan)], [g])
    with pytest.raises(ValueError, match="scores"):
        evaluate_motion([dict(p, scores=p["scores"][:1])], [g])
    with pytest.raises(ValueError, match="no group"):
        evaluate_motion([dict(p, labels=np.array([0, 5]))], [g])
    with pytest.raises(ValueError, match="missing"):
        evaluate_motion([p], [{k: v for k, v in g.items() if k != "future_valid"}])
    with pytest.raises(ValueError, match="future"):
        evaluate_motion([p], [dict(g, future=g["future"][:, :6])])
    with pytest.raises(ValueError, match="in both"):
        evaluate_motion([p], [g], groups={"car": (0, 1, 3), "vehicle": (1,), "pedestrian": (2,)})
    assert evaluate_motion([p], [g], groups={"all": (0, 1, 2, 3)}, group_range={"all": 50})["standard"]["all"][
        "n_match"] == 2
    with pytest.raises(ValueError, match="no motion evaluation range for groups \\['all'\\]"):
        evaluate_motion([p], [g], groups={"all": (0, 1, 2, 3)})
    with pytest.raises(ValueError, match="ranges > 0"):
        evaluate_motion([p], [g], group_range={"car": 50, "pedestrian": 0})
    for bad, what in ((np.array([3]), r"expected shape \(2,\)"), (np.array([3, -1]), r"got \[3, -1\]"),
                      (np.array([3, 0.5]), r"got \[3.0, 0.5\]"), (np.array([3, np.nan]), "got"),
                      (np.array([True, False]), "got")):
        with pytest.raises(ValueError, match=r"gts\[0\]\['num_pts'\]: .*" + what):
            evaluate_motion([p], [dict(g, num_pts=bad)])
    # an empty sample is fine: no predictions there
    empty = pred_sample(np.zeros((0, 2)), [], [], np.zeros((0, 1, 12, 2)))
    assert evaluate_motion([p, empty], [g, g])["standard"]["car"]["n_match"] == 2
