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


def test_thin_lines_are_opencvs_8_connected_line():
    # cv2.line's LineIterator from the left end, err = dx - 2 dy (the emulation matched OpenCV 4.11's
    # cv2.line / cv2.fillPoly cell for cell on 500 random lines and polygons inside the grid): a line one
    # cell wide between two cell centres sets exactly those cells
    def cells(a, b):                                                  # (column, row) -> the cells set
        ends = np.array([a, b], float) + 0.5 + np.array(PC[:2])      # the cell centres in metres (1 m cells)
        m = rasterize_lines([ends], PC, HW, width=1.0)
        return sorted((int(c), int(r)) for c, r in zip(*np.nonzero(m.T)))
    assert cells((4, 2), (0, 0)) == [(0, 0), (1, 0), (2, 1), (3, 1), (4, 2)]
    assert cells((1, 1), (2, 6)) == [(1, 1), (1, 2), (1, 3), (2, 4), (2, 5), (2, 6)]   # steep: one cell per row


def test_thick_lines_cover_three_cells_across_and_are_clipped_to_the_grid():
    m = rasterize_lines([np.array([[-20.0, 0.5], [20.0, 0.5]])], PC, HW, width=2.0)   # t = 2 cells, off-grid ends
    X, Y = centres()
    assert (m == (np.abs(Y - 0.5) <= 1.0)).all()                      # rows y = -0.5, 0.5, 1.5, every column


def test_polygon_off_the_grid_is_clipped_and_a_cut_hole_keeps_its_inner_edges():
    from targets import subtract_holes
    big = np.array([[-20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0]])
    assert rasterize_polygons([big], PC, HW).all()
    hole = np.array([[4.2, -1.2], [12.0, -1.2], [12.0, 1.8], [4.2, 1.8]])   # cut by the grid's right edge
    X, Y = centres()
    inner = (X >= 4.5) & (np.abs(Y - 0.0) <= 1.5)                    # snapped: x 4.5 .., y -1.5 .. 1.5
    got = subtract_holes(np.ones(HW, bool), [hole], PC, HW)
    edge = inner & ((X == 4.5) | (Y == -1.5) | (Y == 1.5))           # the hole's edges inside the grid
    assert (got == (~inner | edge)).all()
    inside = np.array([[-4.2, -1.2], [-1.8, -1.2], [-1.8, 1.8], [-4.2, 1.8]])   # wholly inside: cleared
    got = subtract_holes(np.ones(HW, bool), [inside], PC, HW)
    assert (got == ~((X >= -4.5) & (X <= -1.5) & (np.abs(Y) <= 1.5))).all()


def test_map_vectors_clip_and_resample_every_metre_without_the_end():
    from targets import clip_polyline, map_vectors, resample_polyline
    q = resample_polyline(np.array([[0.0, 0.0], [2.5, 0.0], [2.5, 2.0]]))
    assert np.allclose(q, [[0, 0], [1, 0], [2, 0], [2.5, 0.5], [2.5, 1.5]])     # 4.5 m: the last 0.5 m dropped
    zig = np.array([[-10.0, 0.0], [-6.0, 0.0], [-6.0, 9.0], [6.0, 9.0], [6.0, 0.0], [10.0, 0.0]])
    pieces = clip_polyline(zig, (-8.0, -4.0, 8.0, 4.0))               # leaves the grid and comes back
    assert len(pieces) == 2 and np.allclose(pieces[0], [[-8, 0], [-6, 0], [-6, 4]])
    assert np.allclose(pieces[1], [[6, 4], [6, 0], [8, 0]])
    assert [len(v) for v in map_vectors([zig], PC)] == [6, 6] and map_vectors([[(0, 0), (0.5, 0)]], PC) == []


def test_overlap_filter_erases_the_lower_classes_near_a_higher_one():
    from targets import overlap_filter
    lines = np.zeros((3,) + HW, bool)
    lines[:, 4] = True                                                # all three classes on row 4
    wide = np.zeros_like(lines)
    wide[2, :, :3], wide[1, :, 10:] = True, True                      # contour left, crossing right
    out = overlap_filter(lines, wide)
    assert out[2, 4].all() and (out[1, 4] == (np.arange(16) >= 3)).all()
    assert (out[0, 4] == ((np.arange(16) >= 3) & (np.arange(16) < 10))).all()
