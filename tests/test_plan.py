import math

import numpy as np
import pytest
import torch

from heads import plan

# a non-square grid with non-square cells: W = 40 columns of 1.28 m along x, H = 24 rows of 1.0 m along y
PC = [-25.6, -12.0, -2.0, 25.6, 12.0, 4.0]
HW = (24, 40)
DX, DY = 1.28, 1.0


pytestmark = pytest.mark.usefixtures("one_thread")          # conftest.py


def occ_with(cells, N=1, T=1):
    """(N, T, H, W) bool with the given (n, t, row, column) cells set."""
    o = np.zeros((N, T) + HW, bool)
    for n, t, r, c in cells:
        o[n, t, r, c] = True
    return o


def test_ego_template_cells():
    # x: pixel (x + 25.6) / 1.28 - 0.5 over [-1.542, 2.542] = [18.30, 21.49] -> columns 19..21;
    # y: pixel y + 11.5 over [-0.925, 0.925] = [10.575, 12.425] -> rows 11, 12
    tpl = plan.ego_template(PC, HW)
    assert sorted(map(tuple, tpl.tolist())) == [(r, c) for r in (11, 12) for c in (19, 20, 21)]
    # UniAD's own grid (+-50 m, 0.5 m): its 8 x 4 template, 8 cells along x, 4 across
    tpl = plan.ego_template([-50, -50, -10, 50, 50, 10], (200, 200))
    assert len(tpl) == 32
    assert set(tpl[:, 1].tolist()) == set(range(97, 105)) and set(tpl[:, 0].tolist()) == set(range(98, 102))
    # the tiny config's dense grid (0.8 m): x [29.57, 34.68] -> columns 30..34, y [30.34, 32.66] -> rows 31, 32
    tpl = plan.ego_template([-25.6, -25.6, -2, 25.6, 25.6, 4], (64, 64))
    assert set(tpl[:, 1].tolist()) == set(range(30, 35)) and set(tpl[:, 0].tolist()) == {31, 32}
    with pytest.raises(ValueError):
        plan.ego_template([-25.6, -25.6, -2, 25.6, 25.6, 4], (2, 2))   # centres at +-12.8 m: none inside


@pytest.mark.parametrize("wp, cell, hit", [
    # along x, UniAD's int32 cast of (template cell + x / dx) floors: +1.3 cells -> +1, -1.3 cells -> -2
    ((1.3 * DX, 0.0), (11, 22), True), ((1.3 * DX, 0.0), (11, 23), False),
    ((-1.3 * DX, 0.0), (11, 17), True), ((-1.3 * DX, 0.0), (11, 16), False),
    # across, UniAD's axis points right (-y): +1.3 cells left is -1.3 right -> -2 right = +2 rows (ceil),
    # -1.3 cells left is +1.3 right -> +1 right = -1 row; truncation toward zero would give +1 and -1
    ((0.0, 1.3 * DY), (14, 20), True), ((0.0, 1.3 * DY), (15, 20), False),
    ((0.0, -1.3 * DY), (10, 20), True), ((0.0, -1.3 * DY), (9, 20), False),
    # clipped to the border, not dropped: far ahead every column is W - 1, far right every row is 0
    ((100.0, 0.0), (11, 39), True), ((100.0, 0.0), (11, 38), False),
    ((-100.0, -100.0), (0, 0), True), ((-100.0, -100.0), (0, 1), False),
])
def test_collisions_shift_and_clip(wp, cell, hit):
    traj = np.array([[wp]])                                                   # (1, 1, 2)
    assert plan.collisions(traj, occ_with([(0, 0) + cell]), PC, HW).tolist() == [[hit]]


def test_collisions_batch_and_steps():
    # two samples, two steps: each (n, t) sees only its own occupancy frame
    traj = np.zeros((2, 2, 2))
    traj[1, 1] = (10.0, 0.0)                     # floor(10 / 1.28) = 7 -> columns 26..28
    occ = occ_with([(0, 1, 11, 20), (1, 1, 12, 27), (1, 0, 11, 27)], N=2, T=2)
    assert plan.collisions(traj, occ, PC, HW).tolist() == [[False, True], [False, True]]
    with pytest.raises(ValueError):
        plan.collisions(traj, occ[..., :-1], PC, HW)
    with pytest.raises(ValueError):
        plan.collisions(np.full((2, 2, 2), np.nan), occ, PC, HW)


def l2_case():
    """Two samples, six steps, errors along x (sample 0) and as 3-4-5 triangles (sample 1); sample 1's
    step 2 is masked (its error 10 must not count, but the sample still divides)."""
    gt = np.zeros((2, 6, 2))
    pred = np.zeros((2, 6, 2))
    pred[0, :, 0] = [1, 2, 3, 4, 5, 6]
    pred[1] = [(0, 0), (3, 4), (6, 8), (0, 2), (0, 0), (1, 0)]
    valid = np.ones((2, 6), bool)
    valid[1, 2] = False
    return pred, gt, valid, np.zeros((2, 6) + HW, bool)


def test_l2_value_at_t_and_mean_up_to_t():
    per_step = np.array([1 + 0, 2 + 5, 3 + 0, 4 + 2, 5 + 0, 6 + 1]) / 2.0     # sum over samples / 2 samples
    u = plan.plan_from_counts(plan.plan_counts(*l2_case(), PC, HW), "uniad")
    assert (u["L2_1s"], u["L2_2s"], u["L2_3s"]) == pytest.approx((3.5, 3.0, 3.5))
    assert u["L2_avg"] == pytest.approx(10 / 3) and u["n"] == 2 and u["definition"] == "uniad: value at t"
    s = plan.plan_from_counts(plan.plan_counts(*l2_case(), PC, HW), "stp3")
    assert s["L2_1s"] == pytest.approx(per_step[:2].mean()) == pytest.approx(2.0)
    assert s["L2_2s"] == pytest.approx(per_step[:4].mean()) == pytest.approx(2.125)
    assert s["L2_3s"] == pytest.approx(per_step.mean()) == pytest.approx(14.5 / 6)
    assert s["L2_avg"] == pytest.approx((2.0 + 2.125 + 14.5 / 6) / 3) and s["definition"] == "stp3: mean up to t"
    assert u["col_avg"] == s["col_avg"] == 0.0


def test_collision_rate_excludes_gt_collisions_and_divides_by_all():
    pred, gt = np.zeros((2, 6, 2)), np.zeros((2, 6, 2))
    gt[1, 1] = (10.0, 0.0)
    pred[1, 3] = (10.0, 0.0)
    valid = np.ones((2, 6), bool)
    valid[1, 3] = False                          # the collision test ignores the mask, as UniAD's
    occ = occ_with([(0, 1, 11, 20),              # sample 0, step 1: pred and GT both collide -> excluded
                    (1, 1, 11, 20),              # sample 1, step 1: pred at the origin collides, GT at 10 m not
                    (1, 3, 11, 27)], N=2, T=6)   # sample 1, step 3: pred at 10 m collides, GT not
    counts = plan.plan_counts(pred, gt, valid, occ, PC, HW)
    assert counts["col"].tolist() == [[False] * 6, [False, True, False, True, False, False]]
    u = plan.plan_from_counts(counts, "uniad")                       # per step: 0, 50, 0, 50, 0, 0 (%)
    assert (u["col_1s"], u["col_2s"], u["col_3s"], u["col_avg"]) == pytest.approx((50, 50, 0, 100 / 3))
    s = plan.plan_from_counts(counts, "stp3")
    assert (s["col_1s"], s["col_2s"], s["col_3s"]) == pytest.approx((25, 25, 100 / 6))


def test_planning_metrics_accumulates_and_bootstraps():
    pred, gt, valid, occ = l2_case()
    m = plan.PlanningMetrics(PC, HW, definition="stp3")
    m.update(pred[:1], gt[:1], valid[:1], occ[:1])
    m.update(torch.from_numpy(pred[1:]), torch.from_numpy(gt[1:]), torch.from_numpy(valid[1:]), occ[1:])
    assert m.compute() == plan.plan_from_counts(plan.plan_counts(pred, gt, valid, occ, PC, HW), "stp3")
    # a resample (sample 1 twice) from the per-sample counts = the metric on the resampled samples
    c = plan.plan_counts(pred, gt, valid, occ, PC, HW)
    boot = plan.plan_from_counts({k: v[[1, 1]] for k, v in c.items()})
    i = [1, 1]
    assert boot == plan.plan_from_counts(plan.plan_counts(pred[i], gt[i], valid[i], occ[i], PC, HW))
    assert boot["L2_1s"] == pytest.approx(5.0)


def test_metric_inputs_checked():
    pred, gt, valid, occ = l2_case()
    with pytest.raises(ValueError):
        plan.PlanningMetrics(PC, HW, definition="vad")
    with pytest.raises(ValueError):
        plan.PlanningMetrics(PC, HW).compute()                       # empty
    with pytest.raises(ValueError):
        plan.plan_counts(pred[:0], gt[:0], valid[:0], occ[:0], PC, HW)
    with pytest.raises(ValueError):
        plan.plan_counts(pred, gt[:, :5], valid, occ, PC, HW)         # step count mismatch
    with pytest.raises(ValueError):
        plan.plan_counts(pred, gt, valid.astype(float), occ, PC, HW)
    with pytest.raises(ValueError):
        plan.plan_from_counts(plan.plan_counts(pred[:, :4], gt[:, :4], valid[:, :4], occ[:, :4], PC, HW))
    with pytest.raises(ValueError):
        plan.plan_from_counts(plan.plan_counts(pred, gt, valid, occ, PC, HW), "vad")


def loss_case():
    pred = torch.zeros(2, 3, 2, dtype=torch.float64, requires_grad=True)
    gt = torch.tensor([[(-3.0, -4.0), (-3.0, -4.0), (100.0, 0.0)], [(1.0, 1.0)] * 3], dtype=torch.float64)
    valid = torch.tensor([[True, True, False], [False] * 3])
    boxes = torch.zeros(2, 3, 2, 5, dtype=torch.float64)
    box_mask = torch.zeros(2, 3, 2, dtype=torch.bool)
    boxes[0, 0, 0] = torch.tensor([2.542, 0.0, 2.0, 1.0, 0.0])       # overlaps the ego's front
    boxes[0, 0, 1] = torch.tensor([0.0, 0.0, 9.0, 9.0, 0.0])         # masked: must not count
    box_mask[0, 0, 0] = True
    return pred, gt, valid, boxes, box_mask


def test_plan_loss_l2_is_a_masked_mean_of_norms():
    pred, gt, valid, _, _ = loss_case()
    out = plan.plan_loss(pred, gt, valid)
    # sample 0: |(3, 4)| = 5 on two valid steps -> 10 / (2 + 1e-5); sample 1: no valid step -> 0
    assert out["l2"].item() == pytest.approx(10 / (2 + 1e-5) / 2, rel=1e-12)
    assert out["col"].item() == 0.0 and out["loss"].item() == out["l2"].item()


def test_plan_loss_collision_overlap_by_hand():
    pred, gt, valid, boxes, box_mask = loss_case()
    out = plan.plan_loss(pred, gt, valid.logical_and(torch.tensor(False)), boxes, box_mask, col_weight=1.0)
    # ego at the origin, x half 2.042 + d / 2 against the box's [1.542, 3.542]: 0.5, 0.75, 1.0 m; y overlap
    # 1 m (the box is 1 m wide) -> 2.5 * 0.5 + 1 * 0.75 + 0.25 * 1.0 = 2.25, over B = 2 samples
    assert out["col"].item() == pytest.approx(1.125) and out["l2"].item() == 0.0
    out["loss"].backward()
    # moving the ego forward grows every x overlap 1:1: (2.5 + 1 + 0.25) / 2; y overlap is saturated
    assert pred.grad[0, 0].tolist() == pytest.approx([1.875, 0.0])
    assert pred.grad[1].abs().sum().item() == 0.0
    # heading 90 deg (the ego's width now along x), the box turned 90 deg at x = 1: x hull [0.5, 1.5],
    # y [-1, 1]; ego x half 0.925 + d / 2 -> overlaps 0.425, 0.675, 0.925 m times 2 m
    boxes[0, 0, 0] = torch.tensor([1.0, 0.0, 2.0, 1.0, math.pi / 2])
    yaw = torch.zeros(2, 3, dtype=torch.float64)
    yaw[0, 0] = math.pi / 2
    out = plan.plan_loss(pred.detach(), gt, valid, boxes, box_mask, gt_yaw=yaw)
    assert out["col"].item() == pytest.approx((2.5 * 0.85 + 1.35 + 0.25 * 1.85) / 2)
    assert out["loss"].item() == pytest.approx(out["l2"].item())    # col_weight 0 by default


def test_plan_loss_inputs_checked():
    pred, gt, valid, boxes, box_mask = loss_case()
    with pytest.raises(ValueError):
        plan.plan_loss(pred, gt[:, :2], valid)                        # wrong step count
    with pytest.raises(ValueError):
        plan.plan_loss(pred, gt * float("nan"), valid)
    with pytest.raises(ValueError):
        plan.plan_loss(pred, gt, valid, boxes)                        # boxes without their mask
    with pytest.raises(ValueError):
        plan.plan_loss(pred, gt, valid, boxes[..., :4], box_mask)


def head_inputs(B=2, C=16, A=5):
    g = torch.Generator().manual_seed(0)
    bev = torch.randn(B, C, 24, 40, generator=g, requires_grad=True)
    agents = torch.randn(B, A, C, generator=g, requires_grad=True)
    mask = torch.tensor([[True, True, False, False, False], [True, False, False, False, False]])
    return bev, agents, mask


EGO = torch.tensor([[8.0, 0.1, 0.5, 0.0, 0.02], [3.0, -0.2, -1.0, 0.3, -0.1]])   # (vx, vy, ax, ay, yaw_rate)


def trained_like(head):
    """The head with a non-zero sensor correction (it starts at zero; a trained one is not)."""
    with torch.no_grad():
        head.reg[-1].weight.normal_(0, 0.3)
    return head


def test_plan_head_starts_as_its_ego_status_path():
    """At initialisation the correction is zero: the plan is the ego-status path's, whatever the BEV and the
    agents; the gradient still reaches the correction's last layer, so training can move it."""
    torch.manual_seed(0)
    head = plan.PlanHead(16, steps=6, hidden=32).eval()
    bev, agents, mask = head_inputs()
    cmd = torch.tensor([0, 2])
    out = head(bev, cmd, EGO, agents, mask)
    assert torch.equal(out, head.ego_path(EGO, cmd))
    assert torch.equal(head(bev * 3 + 1, cmd, EGO, agents * -2, mask), out)
    out.square().sum().backward()
    assert head.reg[-1].weight.grad.abs().sum() > 0 and head.ego_path.inp.weight.grad.abs().sum() > 0


def test_plan_head_shapes_padding_command_and_gradients():
    torch.manual_seed(0)
    head = trained_like(plan.PlanHead(16, steps=6, hidden=32).eval())
    bev, agents, mask = head_inputs()
    cmd = torch.tensor([0, 2])
    out = head(bev, cmd, EGO, agents, mask)
    assert out.shape == (2, 6, 2)
    assert head(bev, cmd, EGO).shape == (2, 6, 2)
    # padded agents do not matter, a valid one does
    moved = agents.detach().clone()
    moved[:, 2:] += 5.0
    moved[1, 1] += 5.0
    assert torch.allclose(head(bev, cmd, EGO, moved, mask), out, atol=1e-6)
    moved[0, 0] += 5.0
    assert not torch.allclose(head(bev, cmd, EGO, moved, mask)[0], out[0], atol=1e-4)
    # the command changes the plan
    assert not torch.allclose(head(bev, torch.tensor([1, 1]), EGO, agents, mask), out, atol=1e-4)
    out.sum().backward()
    assert bev.grad.abs().sum() > 0
    assert agents.grad[0, :2].abs().sum() > 0 and agents.grad[1, 0].abs().sum() > 0
    assert agents.grad[0, 2:].abs().sum() == 0 and agents.grad[1, 1:].abs().sum() == 0
    # a sample whose agents are all padding is well defined (the null agent)
    assert torch.isfinite(head(bev, cmd, EGO, agents, torch.zeros(2, 5, dtype=torch.bool))).all()


def test_plan_head_reads_the_ego_state():
    """The ego's own query: changing only one sample's ego state changes that sample's plan, and not the
    other's; every ego-state field reaches the plan (a gradient through the query)."""
    torch.manual_seed(0)
    head = plan.PlanHead(16, steps=6, hidden=32).eval()
    bev, agents, mask = head_inputs()
    cmd = torch.tensor([2, 2])
    out = head(bev, cmd, EGO, agents, mask)
    for k in range(5):
        ego = EGO.clone()
        ego[0, k] += 2.0
        got = head(bev, cmd, ego, agents, mask)
        assert (got[0] - out[0]).abs().max() > 1e-3, k
        assert torch.equal(got[1], out[1]), k
    ego = EGO.clone().requires_grad_(True)
    head(bev, cmd, ego, agents, mask).sum().backward()
    assert (ego.grad.abs() > 0).all()


def test_heads_cumulate_offsets():
    # with the last layers' weights zeroed, their biases are the per-step offset: the waypoints are its cumsum
    # (PlanHead: the ego-status path's offset + the correction's, here split between the two)
    head = plan.PlanHead(16, hidden=32)
    for model, args in ((head, (head_inputs()[0], torch.tensor([0, 1]), EGO)),
                        (plan.EgoStatusMLP(), (torch.randn(2, 5), torch.tensor([0, 1])))):
        with torch.no_grad():
            model.reg[-1].weight.zero_()
            model.reg[-1].bias.copy_(torch.tensor([1.0, -0.5] * 6))
            if model is head:
                model.reg[-1].bias.sub_(torch.tensor([0.25, 0.5] * 6))
                model.ego_path.reg[-1].weight.zero_()
                model.ego_path.reg[-1].bias.copy_(torch.tensor([0.25, 0.5] * 6))
        out = model(*args)
        expect = torch.stack([torch.arange(1, 7) * 1.0, torch.arange(1, 7) * -0.5], -1)
        assert torch.allclose(out, expect.expand(2, 6, 2))


def test_ego_status_mlp():
    torch.manual_seed(0)
    m = plan.EgoStatusMLP(state_dim=5, steps=6)
    s = torch.randn(2, 5)
    out = m(s, torch.tensor([0, 1]))
    assert out.shape == (2, 6, 2)
    assert not torch.allclose(m(s, torch.tensor([2, 2])), out, atol=1e-4)
    assert not torch.allclose(m(s + 1, torch.tensor([0, 1])), out, atol=1e-4)
    with pytest.raises(ValueError):
        m(s, torch.tensor([0, 3]))
    with pytest.raises(ValueError):
        m(s[:, :4], torch.tensor([0, 1]))
    with pytest.raises(ValueError):
        m(s * float("nan"), torch.tensor([0, 1]))


def test_plan_head_bad_inputs():
    head = plan.PlanHead(16, hidden=32)
    bev, agents, mask = head_inputs()
    with pytest.raises(ValueError):
        head(bev, torch.tensor([0, 3]), EGO)                          # command out of range
    with pytest.raises(ValueError):
        head(bev, torch.tensor([0.0, 1.0]), EGO)                      # not an index
    with pytest.raises(ValueError):
        head(bev, torch.tensor([0]), EGO)                             # batch mismatch
    with pytest.raises(ValueError):
        head(bev.detach() * float("nan"), torch.tensor([0, 1]), EGO)
    with pytest.raises(ValueError):
        head(bev[:, :8], torch.tensor([0, 1]), EGO)                   # channels
    with pytest.raises(ValueError):
        head(bev, torch.tensor([0, 1]), EGO, agents, mask[:, :4])
    with pytest.raises(ValueError):
        head(bev, torch.tensor([0, 1]), EGO, None, mask)
    with pytest.raises(ValueError, match="ego_state"):
        head(bev, torch.tensor([0, 1]), EGO[:, :4])                   # (vx, vy, ax, ay) only
    with pytest.raises(ValueError, match="ego_state"):
        head(bev, torch.tensor([0, 1]), EGO[:1])
    with pytest.raises(ValueError, match="ego_state"):
        head(bev, torch.tensor([0, 1]), EGO * float("nan"))
    with pytest.raises(ValueError, match="ego_state"):
        head(bev, torch.tensor([0, 1]), None)
    with pytest.raises(ValueError):
        plan.PlanHead(16, steps=0)
