"""occupancy.py: footprints by hand, the head's shapes and gradients, the loss against a float64 transcription,
decoding, and UniAD's IoU / VPQ on hand-computed cases (shifts, the 0.5 match rule, id switches, crops)."""
import math

import numpy as np
import pytest
import torch

from heads.occupancy import (OCC_FRAMES, OccHead, OccMetrics, agent_masks, cv_occupancy, decode_occupancy, grid_pos,
                       instance_map, near_region, occ_counts, occ_from_counts, occ_loss)

PC = (-4.0, -2.0, -2.0, 4.0, 2.0, 4.0)     # 8 x 4 m, 1 m cells: cell (r, c) centred at (c - 3.5, r - 1.5)
HW = (4, 8)


pytestmark = pytest.mark.usefixtures("one_thread")          # conftest.py


def box(x, y, l, w, yaw):
    return [x, y, 0.0, l, w, 1.5, yaw]


def cells(rows, cols, hw=HW):
    m = np.zeros(hw, bool)
    m[np.ix_(rows, cols)] = True
    return m


# --------------------------------------------------------------------------- targets

H_BOX = box(0.5, 0.0, 2.0, 1.0, 0.0)                  # x -0.5 .. 1.5, y -0.5 .. 0.5: cols 3-5, rows 1-2
V_BOX = box(0.0, 0.0, 3.0, 1.0, math.pi / 2)           # heading +y: x -0.5 .. 0.5, y -1.5 .. 1.5: cols 3-4, rows 0-3


def test_instance_map_by_hand_and_later_box_wins():
    h, v = cells([1, 2], [3, 4, 5]), cells([0, 1, 2, 3], [3, 4])
    got = instance_map([np.array([H_BOX, V_BOX]), np.array([H_BOX])], [np.array([7, 3]), np.array([7])], PC, HW)
    assert got.dtype == np.int64 and got.shape == (2,) + HW
    want = np.full(HW, -1)
    want[h], want[v] = 7, 3                            # V drawn second: it owns the overlap
    assert (got[0] == want).all()
    assert (got[1] == np.where(h, 7, -1)).all()
    swapped = instance_map([np.array([V_BOX, H_BOX])], [np.array([3, 7])], PC, HW)[0]
    want[v], want[h] = 3, 7
    assert (swapped == want).all()


def test_instance_map_empty_frame_and_bad_inputs():
    got = instance_map([np.zeros((0, 7)), np.array([H_BOX])], [np.zeros(0, np.int64), np.array([2])], PC, HW)
    assert (got[0] == -1).all() and (got[1] >= 0).sum() == 6
    with pytest.raises(ValueError, match="ids"):
        instance_map([np.array([H_BOX])], [np.array([-1])], PC, HW)
    with pytest.raises(ValueError, match="K, 7"):
        instance_map([np.zeros((2, 5))], [np.array([1, 2])], PC, HW)
    with pytest.raises(ValueError, match="as many"):
        instance_map([np.array([H_BOX])], [], PC, HW)


def test_agent_masks_follow_ids_over_frames():
    frames = [np.array([H_BOX, V_BOX]), np.array([H_BOX])]
    m = agent_masks(frames, [np.array([7, 3]), np.array([7])], np.array([3, 7, 99, -1]), PC, HW)
    h, v = cells([1, 2], [3, 4, 5]), cells([0, 1, 2, 3], [3, 4])
    assert m.shape == (4, 2) + HW and m.dtype == bool
    assert (m[0, 0] == v).all() and not m[0, 1].any()          # id 3 is absent in frame 1
    assert (m[1, 0] == (h & ~v)).all() and (m[1, 1] == h).all()
    assert not m[2].any() and not m[3].any()


def test_cv_occupancy_moves_boxes_by_v_dt():
    b = np.array([H_BOX + [1.0, 0.5], box(-2.5, 1.0, 1.0, 1.0, 0.3) + [0.0, 0.0]])
    got = cv_occupancy(b, np.array([4, 6]), n_frames=2, dt=2.0, pc_range=PC, hw=HW)
    assert got.shape == (2,) + HW
    still = instance_map([b[1:, :7]], [np.array([6])], PC, HW)[0] == 6
    assert ((got[0] == 4) == cells([1, 2], [3, 4, 5])).all()
    assert ((got[1] == 4) == cells([2, 3], [5, 6, 7])).all()   # moved (2, 1) m: 2 columns, 1 row
    assert ((got[0] == 6) == still).all() and ((got[1] == 6) == still).all() and still.any()


# --------------------------------------------------------------------------- head and loss

def test_head_shapes_gradients_and_agent_independence():
    torch.manual_seed(0)
    head = OccHead(dim=8, out_hw=(48, 80), hidden=8)
    bev, feat = torch.randn(2, 8, 24, 40), torch.randn(2, 3, 8)
    pos = grid_pos(torch.tensor([[[0.0, 0.0], [3.0, -1.0], [-2.0, 1.5]]] * 2), PC)
    out = head(feat, bev, pos)
    assert out.shape == (2, 3, OCC_FRAMES, 48, 80) and torch.isfinite(out).all()
    out.square().mean().backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    head.eval()
    with torch.no_grad():
        a = head(feat, bev, pos)
        feat2 = feat.clone()
        feat2[:, 1] += 1.0
        b = head(feat2, bev, pos)
    assert torch.equal(a[:, [0, 2]], b[:, [0, 2]]) and not torch.allclose(a[:, 1], b[:, 1])
    with pytest.raises(ValueError, match="agent_feat"):
        head(torch.randn(2, 3, 5), bev, pos)
    with pytest.raises(ValueError, match="agent_pos"):
        head(feat, bev, pos[:, :2])
    with pytest.raises(ValueError, match="agent_pos"):
        head(feat, bev, None)
    with pytest.raises(TypeError):
        head(feat, bev)                                            # the position is not optional


def test_head_and_loss_with_no_agents():
    head = OccHead(dim=8, out_hw=(12, 20), hidden=8)
    out = head(torch.randn(2, 0, 8), torch.randn(2, 8, 6, 10), torch.zeros(2, 0, 2))
    assert out.shape == (2, 0, OCC_FRAMES, 12, 20)
    loss = occ_loss(out, torch.zeros(out.shape, dtype=torch.bool), torch.zeros(2, 0, dtype=torch.bool),
                    torch.ones(2, OCC_FRAMES, dtype=torch.bool))
    assert all(torch.isfinite(v) and v == 0 for v in loss.values())
    loss["loss"].backward()
    padded = torch.randn(2, 2, OCC_FRAMES, 3, 4, requires_grad=True)
    loss = occ_loss(padded, torch.ones(padded.shape, dtype=torch.bool), torch.zeros(2, 2, dtype=torch.bool),
                    torch.ones(2, OCC_FRAMES, dtype=torch.bool))
    assert loss["loss"] == 0 and not torch.isnan(loss["loss"])


def naive_occ_loss(x, t, agent_mask, frame_valid):
    """UniAD's FieryBinarySegmentationLoss (top-k 0.25, 0.95^f, x5) and naive Dice (eps 1, x1), float64 loops."""
    B, A, Fr, H, W = x.shape
    k = int(0.25 * H * W)
    bce_sum, dice_sum, n = 0.0, 0.0, 0
    for b in range(B):
        for a in range(A):
            if not agent_mask[b, a]:
                continue
            n += 1
            inter = ps = ts = 0.0
            for f in range(Fr):
                v = float(frame_valid[b, f])
                p = 1 / (1 + np.exp(-x[b, a, f]))
                tt = t[b, a, f].astype(np.float64)
                bce = -(tt * np.log(p) + (1 - tt) * np.log(1 - p)) * v * 0.95 ** f
                bce_sum += np.sort(bce.ravel())[::-1][:k].sum()
                inter += (p * tt * v).sum()
                ps += (p * v).sum()
                ts += (tt * v).sum()
            dice_sum += 1 - (2 * inter + 1) / (ps + ts + 1)
    bce, dice = bce_sum / (n * Fr * k), dice_sum / n
    return 5 * bce + dice, bce, dice


def test_occ_loss_matches_transcription():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 2, (2, 3, 4, 5, 6))
    t = rng.random(x.shape) < 0.3
    agent_mask = np.array([[True, True, False], [True, False, False]])
    frame_valid = np.array([[True, True, False, True], [True, False, True, True]])
    got = occ_loss(torch.tensor(x, requires_grad=True), torch.tensor(t), torch.tensor(agent_mask),
                   torch.tensor(frame_valid))
    want = naive_occ_loss(x, t, agent_mask, frame_valid)
    for key, w in zip(("loss", "bce", "dice"), want):
        assert abs(got[key].item() - w) < 1e-9, key
    got["loss"].backward()
    with pytest.raises(ValueError, match="frame_valid"):
        occ_loss(torch.tensor(x), torch.tensor(t), torch.tensor(agent_mask), torch.ones(2, 5, dtype=torch.bool))


# --------------------------------------------------------------------------- decoding

def test_decode_occupancy_threshold_and_argmax():
    logits = torch.tensor([[0.0, 0.0, 2.0, -5.0], [-5.0, 3.0, 0.0, -5.0]], dtype=torch.float64)[:, None, None]
    scores = torch.tensor([0.5, 0.3], dtype=torch.float64)
    ids = torch.tensor([11, 4])
    # prob: agent 11: .25, .25, .44, .003; agent 4: .002, .286, .15, .002
    assert decode_occupancy(logits, scores, ids)[0, 0].tolist() == [11, 4, 11, -1]
    assert decode_occupancy(logits, scores, ids, thresh=0.26)[0, 0].tolist() == [-1, 4, 11, -1]
    assert decode_occupancy(logits, scores, ids, thresh=0.25)[0, 0].tolist() == [-1, 4, 11, -1]   # > 0.25, strictly
    empty = decode_occupancy(torch.zeros(0, 5, 3, 4), torch.zeros(0), torch.zeros(0, dtype=torch.long))
    assert empty.shape == (5, 3, 4) and (empty == -1).all()
    with pytest.raises(ValueError, match="ids >= 0"):
        decode_occupancy(logits, scores, torch.tensor([1, -1]))


# --------------------------------------------------------------------------- metrics

def inst(hw, n_frames, *rects):
    """Instance maps (n_frames, H, W): rects (frame, id, r0, r1, c0, c1), drawn in order."""
    m = np.full((n_frames,) + hw, -1, np.int64)
    for f, k, r0, r1, c0, c1 in rects:
        m[f, r0:r1, c0:c1] = k
    return m


G = (6, 10)


def test_perfect_prediction_is_100_whatever_the_ids():
    gt = inst(G, 3, *[(f, 5, 0, 2, f, f + 4) for f in range(3)], *[(f, 8, 3, 6, 6, 9) for f in range(3)])
    pred = np.where(gt >= 0, gt + 10, -1)
    assert occ_from_counts(occ_counts(pred, gt)) == {"iou": 100.0, "vpq": 100.0}


def test_shifted_instance_iou_and_the_half_rule():
    gt = inst(G, 1, (0, 1, 0, 2, 0, 4))                                   # 8 cells
    one = occ_counts(inst(G, 1, (0, 3, 0, 2, 1, 5)), gt)                  # inter 6, union 10: IoU 0.6 > 0.5
    assert (one["tp"], one["fp"], one["fn"]) == (6, 2, 2)
    assert (one["pq_tp"], one["pq_fp"], one["pq_fn"]) == (1, 0, 0)
    assert occ_from_counts(one) == pytest.approx({"iou": 60.0, "vpq": 60.0})
    two = occ_counts(inst(G, 1, (0, 3, 0, 2, 2, 6)), gt)                  # inter 4, union 12: no match
    assert (two["pq_tp"], two["pq_fp"], two["pq_fn"]) == (0, 1, 1)
    assert occ_from_counts(two) == pytest.approx({"iou": 100 / 3, "vpq": 0.0})
    half = occ_counts(inst(G, 1, (0, 3, 0, 1, 0, 4)), gt)                 # inter 4, union 8: IoU 0.5 is no match
    assert (half["pq_tp"], half["pq_fp"], half["pq_fn"]) == (0, 1, 1)
    both = occ_from_counts([one, half])                                    # VPQ: 0.6 / (1 + 1/2 + 1/2)
    assert both == pytest.approx({"iou": 100 * 10 / 18, "vpq": 30.0})    # tp 6 + 4, fp 2, fn 2 + 4


def test_id_switch_costs_fp_and_fn_then_follows_the_new_id():
    gt = inst(G, 4, *[(f, 5, 1, 3, 2, 6) for f in range(4)])
    pred = inst(G, 4, (0, 1, 1, 3, 2, 6), (1, 1, 1, 3, 2, 6), (2, 2, 1, 3, 2, 6), (3, 2, 1, 3, 2, 6))
    c = occ_counts(pred, gt)
    assert (c["pq_tp"], c["pq_fp"], c["pq_fn"], c["pq_iou"]) == (3, 1, 1, 3.0)
    assert occ_from_counts(c)["vpq"] == pytest.approx(75.0)                # 3 / (3 + 1/2 + 1/2)
    back = pred.copy()
    back[3][back[3] == 2] = 1                                              # switching back is a second switch
    c = occ_counts(back, gt)
    assert (c["pq_tp"], c["pq_fp"], c["pq_fn"]) == (2, 2, 2) and occ_from_counts(c)["vpq"] == pytest.approx(50.0)
    # an unmatched frame does not break the mapping: frame 1 missed, frame 2 the same id again is a TP
    gap = pred.copy()
    gap[1], gap[2][gap[2] == 2], gap[3][gap[3] == 2] = -1, 1, 1
    c = occ_counts(gap, gt)
    assert (c["pq_tp"], c["pq_fp"], c["pq_fn"]) == (3, 0, 1)


def test_mapping_starts_afresh_per_sample():
    gt = inst(G, 2, (0, 5, 1, 3, 2, 6), (1, 5, 1, 3, 2, 6))
    m = OccMetrics(PC, G, n_frames=2)
    m.update(np.where(gt >= 0, 1, -1), gt)
    m.update(np.where(gt >= 0, 2, -1), gt)                                # another sample: not a switch
    assert m.compute()["far"] == {"iou": 100.0, "vpq": 100.0}


def test_near_and_far_crop_before_matching_on_a_non_square_grid():
    hw = (24, 40)
    assert near_region(hw) == (8, 16, 14, 26)
    assert near_region((200, 200)) == (70, 130, 70, 130) and near_region((64, 64)) == (22, 42, 22, 42)
    assert near_region((14, 64)) == (5, 9, 22, 42)          # 14: 4.9 rounds to 5, 4 cells (0.3 x 14 = 4.2)
    gt = inst(hw, 1, (0, 1, 10, 12, 12, 18), (0, 2, 0, 2, 0, 4))          # id 1 straddles the near edge (col 14)
    pred = inst(hw, 1, (0, 9, 10, 12, 14, 18))                             # only id 1's near part
    m = OccMetrics((-16.0, -9.6, -2.0, 16.0, 9.6, 4.0), hw, n_frames=1)
    assert m.near_extent_m == pytest.approx((9.6, 6.4))
    m.update(pred, gt)
    got = m.compute()
    assert got["near"] == {"iou": 100.0, "vpq": 100.0}
    # far: cells tp 8, fn 4 + 8; id 1 matches with IoU 8 / 12, id 2 is a FN: VPQ (2/3) / (1 + 1/2)
    assert got["far"] == pytest.approx({"iou": 40.0, "vpq": 100 * (2 / 3) / 1.5})


def test_metric_inputs_are_checked():
    m = OccMetrics(PC, G, n_frames=2)
    with pytest.raises(ValueError, match="empty"):
        m.compute()
    gt = inst(G, 2)
    with pytest.raises(ValueError, match="shape"):
        m.update(inst(G, 3), inst(G, 3))
    with pytest.raises(ValueError, match="dtype"):
        m.update(gt.astype(np.float32), gt)
    with pytest.raises(ValueError, match="-1 for empty"):
        occ_counts(gt - 1, gt)
    with pytest.raises(ValueError, match="missing"):
        occ_from_counts({"tp": 1})
    assert occ_from_counts(occ_counts(gt, gt)) == {"iou": 0.0, "vpq": 0.0}   # nothing anywhere: UniAD's 0
