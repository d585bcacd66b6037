"""mapseg.py: head shapes and gradients, the loss against a float64 transcription, decoding, and UniAD's map IoU
on hand-drawn masks (the lanes union, absent classes, sum inter / sum union over the set)."""
import math

import numpy as np
import pytest
import torch

from heads.mapseg import IOU_KEYS, MapHead, MapIoU, decode_map, map_iou_per_sample, map_loss
from targets import MAP_CLASSES


pytestmark = pytest.mark.usefixtures("one_thread")          # conftest.py


def test_head_shapes_and_gradients_on_a_non_square_grid():
    torch.manual_seed(0)
    head = MapHead(dim=8, out_hw=(48, 80), hidden=8)
    out = head(torch.randn(2, 8, 24, 40))
    assert out.shape == (2, len(MAP_CLASSES), 48, 80) and torch.isfinite(out).all()
    odd = MapHead(dim=8, out_hw=(37, 53), hidden=8)(torch.randn(2, 8, 24, 40))      # non-integer ratios
    assert odd.shape == (2, 4, 37, 53)
    masks = torch.rand(2, 4, 48, 80) < 0.2
    map_loss(out, masks)["loss"].backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match=r"\(B, 8, H, W\)"):
        head(torch.randn(2, 5, 24, 40))


def naive_map_loss(x, t):
    """Focal (gamma 2, no alpha; per class the mean over samples and pixels, summed over classes) and Dice
    (V-Net form, eps 1e-6 twice, averaged over the non-empty masks), weights 2 and 2, float64 loops."""
    B, C, H, W = x.shape
    focal, dice, n = 0.0, 0.0, 0
    for c in range(C):
        s = 0.0
        for b in range(B):
            for i in range(H):
                for j in range(W):
                    p, y = 1 / (1 + np.exp(-x[b, c, i, j])), float(t[b, c, i, j])
                    pt = p if y else 1 - p
                    s += (1 - pt) ** 2 * -np.log(pt)
        focal += s / (B * H * W)
        for b in range(B):
            if t[b, c].any():
                p = 1 / (1 + np.exp(-x[b, c]))
                dice += 1 - 2 * (p * t[b, c]).sum() / ((p ** 2).sum() + 1e-6 + t[b, c].sum() + 1e-6)
                n += 1
    dice = dice / n if n else 0.0
    return 2 * focal + 2 * dice, focal, dice


def test_map_loss_matches_transcription():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 2, (2, 4, 3, 5))
    t = rng.random(x.shape) < 0.3
    t[1, 2] = False                                                # an empty mask: no Dice term
    t[0, 3] = False
    got = map_loss(torch.tensor(x), torch.tensor(t))
    want = naive_map_loss(x, t)
    for key, w in zip(("loss", "focal", "dice"), want):
        assert abs(got[key].item() - w) < 1e-12, key
    # no mask anywhere: Dice 0, the focal term alone; a sure, right prediction costs about nothing
    none = np.zeros_like(t)
    assert map_loss(torch.tensor(x), torch.tensor(none))["dice"].item() == 0.0
    assert abs(map_loss(torch.tensor(x), torch.tensor(none))["loss"].item() - naive_map_loss(x, none)[0]) < 1e-12
    sure = torch.tensor(np.where(t, 30.0, -30.0))
    assert map_loss(sure, torch.tensor(t))["loss"].item() < 1e-5           # Dice eps: 2e-6 / (2 sum t)
    with pytest.raises(ValueError, match="shape"):
        map_loss(torch.tensor(x), torch.tensor(t[:, :, :2]))
    with pytest.raises(ValueError, match="NaN"):
        map_loss(torch.full((1, 4, 2, 2), float("nan")), torch.zeros(1, 4, 2, 2, dtype=torch.bool))


def test_focal_term_favours_the_rare_positives_over_bce():
    """Why focal: a line class at 1 % of the pixels, predicted at the prior (0.1 everywhere). Relative to its
    push on the easy background, the focal term pulls the positives up 40 times harder than a plain BCE."""
    t = torch.zeros(1, 4, 20, 50, dtype=torch.bool)
    t[0, 2, 10, :10] = True                                        # 10 of 1000 pixels

    def pull_over_push(loss_fn):
        x = torch.full(t.shape, -2.19, dtype=torch.float64, requires_grad=True)
        loss_fn(x).backward()
        g = x.grad[0, 2]
        return (-g[t[0, 2]].sum() / g[~t[0, 2]].sum()).item()

    focal = pull_over_push(lambda x: map_loss(x, t)["focal"])
    bce = pull_over_push(lambda x: torch.nn.functional.binary_cross_entropy_with_logits(x, t.double()))
    # d/dx of BCE: p - t; of the focal term (gamma 2): (1-p)^3 - 2 p (1-p)^2 log p at a positive, and
    # p^3 - 2 (1-p) p^2 log(1-p) at a negative (times 1 / pixels, which cancels)
    p = 1 / (1 + math.exp(2.19))
    assert bce == pytest.approx(10 * (1 - p) / (990 * p), rel=1e-9)
    pos, neg = (1 - p) ** 3 - 2 * p * (1 - p) ** 2 * math.log(p), p ** 3 - 2 * (1 - p) * p ** 2 * math.log(1 - p)
    assert focal == pytest.approx(10 * pos / (990 * neg), rel=1e-9)
    assert focal > 30 * bce


def test_decode_map_is_sigmoid_above_half():
    logits = torch.tensor([-1.0, -1e-6, 0.0, 1e-6, 3.0]).view(1, 1, 1, 5).expand(2, 4, 1, 5)
    got = decode_map(logits)
    assert got.dtype == torch.bool and got[0, 0, 0].tolist() == [False, False, False, True, True]
    assert decode_map(logits, thresh=0.9)[1, 3, 0].tolist() == [False, False, False, False, True]
    with pytest.raises(ValueError, match="4, H, W"):
        decode_map(torch.zeros(1, 5, 2, 2))


def sample(hw=(2, 3), **cells):
    """(1, 4, H, W) masks: cells[class] = list of (row, col)."""
    m = np.zeros((1, 4) + hw, bool)
    for name, cs in cells.items():
        for r, c in cs:
            m[0, MAP_CLASSES.index(name), r, c] = True
    return m


def test_map_iou_by_hand():
    # sample 1: drivable 2 of 4 GT cells predicted; lines: pred crossing (0,0), divider (0,2); GT divider (0,0), (1,1)
    p1 = sample(drivable=[(0, 0), (0, 1)], crossing=[(0, 0)], divider=[(0, 2)])
    g1 = sample(drivable=[(0, 0), (0, 1), (1, 0), (1, 1)], divider=[(0, 0), (1, 1)])
    # sample 2: drivable 1 of 1; no lines anywhere
    p2, g2 = sample(drivable=[(1, 2)]), sample(drivable=[(1, 2)])
    inter, union = map_iou_per_sample(np.concatenate([p1, p2]), np.concatenate([g1, g2]))
    col = {k: i for i, k in enumerate(IOU_KEYS)}
    assert inter[:, col["drivable"]].tolist() == [2, 1] and union[:, col["drivable"]].tolist() == [4, 1]
    assert inter[0, col["lanes"]] == 1 and union[0, col["lanes"]] == 3     # {(0,0),(0,2)} vs {(0,0),(1,1)}
    m = MapIoU()
    m.update(p1, g1)
    m.update(torch.tensor(p2), torch.tensor(g2))
    got = m.compute()
    assert list(got)[:5] == ["lanes", "drivable", "divider", "crossing", "contour"]
    assert got["drivable"] == pytest.approx(3 / 5)                  # sum inter / sum union, not (1/2 + 1) / 2
    assert got["lanes"] == pytest.approx(1 / 3)                     # the union: neither class alone matches
    assert got["divider"] == 0.0 and got["crossing"] == 0.0         # crossing predicted, never in the GT
    assert got["contour"] is None and got["absent"] == ["contour"]
    assert got["gt_absent"] == ["crossing", "contour"]


def test_map_iou_inputs_are_checked():
    m = MapIoU()
    with pytest.raises(ValueError, match="empty"):
        m.compute()
    with pytest.raises(ValueError, match=r"\(B, 4, H, W\)"):
        m.update(np.zeros((1, 5, 2, 3), bool), np.zeros((1, 5, 2, 3), bool))
    with pytest.raises(ValueError, match=r"\(B, 4, H, W\)"):
        m.update(np.zeros((1, 4, 2, 3), bool), np.zeros((1, 4, 3, 2), bool))
    with pytest.raises(ValueError, match="bool"):
        m.update(np.zeros((1, 4, 2, 3)), np.zeros((1, 4, 2, 3), bool))
