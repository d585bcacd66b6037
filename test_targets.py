"""targets.py: the map rasters on hand-made geometry, the command rule, the frame change."""
import numpy as np
import pytest

from targets import (COMMANDS, bev_pixels, driving_command, map_masks, rasterize_lines, rasterize_polygons,
                     to_ego)

PC = (-8.0, -4.0, -2.0, 8.0, 4.0, 4.0)     # 16 x 8 m on a non-square grid of 1 m cells
HW = (8, 16)


def centres():
    x = PC[0] + np.arange(HW[1]) + 0.5
    y = PC[1] + np.arange(HW[0]) + 0.5
    return np.meshgrid(x, y)                # (H, W) each: row = y, column = x


def test_bev_pixels_puts_cell_centres_on_integers():
    X, Y = centres()
    uv = bev_pixels(np.stack([X, Y], -1), PC, HW)
    assert np.allclose(uv[..., 0], np.arange(HW[1])[None]) and np.allclose(uv[..., 1], np.arange(HW[0])[:, None])


def test_rectangle_snaps_to_cell_centres_and_keeps_its_boundary():
    rect = np.array([[-3.2, -1.2], [2.2, -1.2], [2.2, 2.7], [-3.2, 2.7]])    # snaps to x -3.5 .. 2.5, y -1.5 .. 2.5
    X, Y = centres()
    want = (X >= -3.5) & (X <= 2.5) & (Y >= -1.5) & (Y <= 2.5)
    assert (rasterize_polygons([rect], PC, HW) == want).all()


def test_triangle_against_half_planes():
    tri = np.array([[-6.5, -3.5], [5.5, -3.5], [-6.5, 2.5]])    # on cell centres: nothing to snap
    X, Y = centres()
    want = (X >= -6.5) & (Y >= -3.5) & ((X + 6.5) / 12 + (Y + 3.5) / 6 <= 1 + 1e-9)
    got = rasterize_polygons([tri], PC, HW)
    on_edge = np.abs((X + 6.5) / 12 + (Y + 3.5) / 6 - 1) < 0.1  # cells a pixel rule may put either side
    assert (got == want)[~on_edge].all() and got.sum() > 10


def test_lines_and_layers():
    line = np.array([[-6.9, 0.6], [6.8, 0.4]])                 # snaps to the row of centres y = 0.5
    m = rasterize_lines([line], PC, HW, width=1.0)
    X, Y = centres()
    assert (m == ((Y == 0.5) & (X >= -6.5) & (X <= 6.5))).all()
    square = np.array([[-8.0, -4.0], [8.0, -4.0], [8.0, 4.0], [-8.0, 4.0]])
    hole = np.array([[-2.2, -2.2], [2.2, -2.2], [2.2, 2.2], [-2.2, 2.2]])     # snaps to +-2.5
    cross = np.array([[-5.5, -2.9], [-5.5, 2.9]])                # rows y = -2.5 .. 2.5
    out = map_masks([square], [line], [cross], [], PC, HW, holes=[hole])
    assert out.shape == (5,) + HW
    assert (out[0] == ~((np.abs(X) <= 2.5) & (np.abs(Y) <= 2.5))).all()
    assert not out[3].any() and (out[4] == out[1] | out[2]).all() and out[2].sum() == 6


def test_bad_geometry_is_refused():
    with pytest.raises(ValueError, match="polygons"):
        rasterize_polygons([np.zeros((2, 2))], PC, HW)
    with pytest.raises(ValueError, match="lines"):
        rasterize_lines([np.full((3, 2), np.nan)], PC, HW)


@pytest.mark.parametrize("y_last,want", [(-2.0, "right"), (-1.99, "forward"), (1.99, "forward"), (2.0, "left"),
                                         (7.0, "left"), (-9.0, "right")])
def test_command_uses_the_last_valid_waypoint(y_last, want):
    wp = np.stack([np.arange(1.0, 7.0), np.linspace(0, y_last, 6)], 1)
    assert COMMANDS[driving_command(wp, np.ones(6, bool))] == want
    wp2 = np.concatenate([wp, [[20.0, -50.0]]])                # an invalid last point is ignored
    assert COMMANDS[driving_command(wp2, np.r_[np.ones(6, bool), False])] == want
    assert COMMANDS[driving_command(wp, np.zeros(6, bool))] == "forward"


def test_to_ego_inverts_the_pose():
    rng = np.random.default_rng(0)
    pose = (3.0, -2.0, 0.7)
    p = rng.normal(size=(5, 2)) * 10
    e = to_ego(p, pose)
    c, s = np.cos(0.7), np.sin(0.7)
    back = np.stack([c * e[:, 0] - s * e[:, 1] + 3.0, s * e[:, 0] + c * e[:, 1] - 2.0], 1)
    assert np.allclose(back, p)
    assert np.allclose(to_ego([[3.0 + c, -2.0 + s]], pose), [[1.0, 0.0]])
