"""mapseg.py: head shapes and gradients, the loss against a float64 transcription, decoding, and UniAD's map IoU
on hand-drawn masks (the lanes union, absent classes, sum inter / sum union over the set)."""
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


def test_map_loss_matches_transcription():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 2, (2, 4, 3, 5))
    t = rng.random(x.shape) < 0.3
    t[1, 2] = False                                                # an empty class: Dice 1 - 0
    got = map_loss(torch.tensor(x), torch.tensor(t))
    p = 1 / (1 + np.exp(-x))
    bce = np.mean(-(t * np.log(p) + (1 - t) * np.log(1 - p)))
    dice = np.mean([1 - 2 * (p[b, c] * t[b, c]).sum() / ((p[b, c] ** 2).sum() + 1e-6 + t[b, c].sum() + 1e-6)
                    for b in range(2) for c in range(4)])
    assert abs(got["bce"].item() - bce) < 1e-12 and abs(got["dice"].item() - dice) < 1e-12
    assert abs(got["loss"].item() - (bce + 2 * dice)) < 1e-12
    with pytest.raises(ValueError, match="shape"):
        map_loss(torch.tensor(x), torch.tensor(t[:, :, :2]))
    with pytest.raises(ValueError, match="NaN"):
        map_loss(torch.full((1, 4, 2, 2), float("nan")), torch.zeros(1, 4, 2, 2, dtype=torch.bool))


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
