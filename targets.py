"""UniAD's per-sample downstream targets, one definition for the synthetic world (data.py) and the nuScenes
reader (nuscenes_data.py). Everything is in the sample's current ego frame: x forward, y left, metres.

- map layers (UniAD's panoptic map GT, vector_map.py / rasterize.py, and the devkit's get_map_mask for
  drivable): drivable (filled polygons less their holes), divider, crossing and contour (polylines as UniAD's
  map vectors: clipped to the grid, resampled every SAMPLE_DIST, drawn `width` metres wide; UniAD: cv2
  thickness 2 at 0.512 m; then UniAD's overlap filter), and "lanes", the union of divider, crossing and
  contour, the class UniAD's table reports;
- the driving command from the ego's future (trajectory_api.py): the last valid waypoint's lateral offset,
  >= 2 m to the right -> "right", >= 2 m to the left -> "left", else "forward";
- horizons: motion futures 12 steps (6 s at 2 Hz), planning 6 waypoints (3 s), occupancy the current frame
  and 4 future ones (0 to 2 s).

Rasters are (H, W) bool on the BEV grid over pc_range: cell (i, j) has its centre at
x = x_min + (j + 0.5) dx, y = y_min + (i + 0.5) dy (bev.bev_cell_centres' convention: row = y, column = x).
They are drawn in numpy as OpenCV draws them for UniAD and the devkit (cv2.fillPoly, cv2.line exactly, the
thick cv2.polylines approximately), on vertices clipped to the grid as shapely clips them to the patch:
polygon vertices snap to the nearest cell centre (np.round, the devkit's int_coords), line vertices to the
cell they fall in (the int32 truncation of UniAD's and the devkit's pixel coordinates, which are ours + 1/2).
The devkit's own polygon raster sits half a cell off ours (its pixel centres are at half-integers of ours).
"""
import math

import numpy as np

MAP_CLASSES = ("drivable", "divider", "crossing", "contour")
MAP_LAYERS = MAP_CLASSES + ("lanes",)
COMMANDS = ("right", "left", "forward")      # UniAD's command indices 0, 1, 2
COMMAND_THRESHOLD = 2.0                      # m, lateral offset of the last valid waypoint
MOTION_STEPS = 12                            # agent futures: 6 s at 2 Hz
PLAN_STEPS = 6                               # ego waypoints: 3 s at 2 Hz
OCC_FRAMES = 5                               # occupancy: current frame + 4 future (0 to 2 s), the scored frames
OCC_GT_FRAMES = 7                            # occupancy GT carried: 0 to 3 s, frames 1..6 for planning's collision
LINE_WIDTH = 1.0                             # m: UniAD draws map lines 2 px wide at 0.512 m / px
SAMPLE_DIST = 1.0                            # m: UniAD's map vectors, points every 1 m along each line
CONTOUR_MARGIN = 0.2                         # m: UniAD clips contours to the patch shrunk by 0.2 m

# The nuScenes vocabulary, one definition for the readers, the heads and the metrics: the detection classes
# and attributes in the devkit's order (eval/detection), the attributes each class may take, the synthetic
# classes' nuScenes counterparts, and UniAD's vehicle group (motion's "car" group, occupancy's 7 classes).
NUSCENES_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
                    "pedestrian", "traffic_cone")
ATTRIBUTE_NAMES = ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing", "cycle.with_rider",
                   "cycle.without_rider", "vehicle.moving", "vehicle.parked", "vehicle.stopped")
VEHICLE_ATTRIBUTES = ("vehicle.moving", "vehicle.parked", "vehicle.stopped")
CYCLE_ATTRIBUTES = ("cycle.with_rider", "cycle.without_rider")
CLASS_ATTRIBUTES = {"car": VEHICLE_ATTRIBUTES, "truck": VEHICLE_ATTRIBUTES, "bus": VEHICLE_ATTRIBUTES,
                    "trailer": VEHICLE_ATTRIBUTES, "construction_vehicle": VEHICLE_ATTRIBUTES,
                    "motorcycle": CYCLE_ATTRIBUTES, "bicycle": CYCLE_ATTRIBUTES,
                    "pedestrian": ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"),
                    "barrier": (), "traffic_cone": ()}
NUSCENES_NAME = {"cyclist": "bicycle"}   # the synthetic classes' nuScenes counterparts for the class rules
# UniAD's 7 vehicle classes (occupancy's OCC_CLASSES, motion's vehicle group): bicycles in, pedestrians out
VEHICLE_NAMES = ("car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle")


def nuscenes_name(name):
    """A class name as the devkit's rules know it ("cyclist" -> "bicycle", the others unchanged)."""
    return NUSCENES_NAME.get(name, name)


def vehicle_labels(class_names):
    """Indices of the classes in UniAD's vehicle group ("cyclist" counts as "bicycle")."""
    return tuple(i for i, n in enumerate(class_names) if nuscenes_name(n) in VEHICLE_NAMES)



def bev_pixels(xy, pc_range, hw):
    """Ego-frame points (..., 2) metres -> continuous pixel coordinates (..., 2) (column, row) of the BEV
    grid, cell centres at integers."""
    x_min, y_min, _, x_max, y_max, _ = pc_range
    H, W = hw
    xy = np.asarray(xy, np.float64)
    return np.stack([(xy[..., 0] - x_min) * W / (x_max - x_min) - 0.5,
                     (xy[..., 1] - y_min) * H / (y_max - y_min) - 0.5], -1)


def _clip_polygon(v, hw):
    """Sutherland-Hodgman: the continuous pixel polygon v (N, 2) clipped to the grid's rectangle
    [-1/2, W - 1/2] x [-1/2, H - 1/2] (the devkit clips each polygon to its patch before drawing)."""
    for axis, bound, keep_below in ((0, -0.5, False), (0, hw[1] - 0.5, True), (1, -0.5, False),
                                    (1, hw[0] - 0.5, True)):
        if not len(v):
            break
        w = np.roll(v, -1, 0)
        fa = (v[:, axis] <= bound) if keep_below else (v[:, axis] >= bound)
        fb = np.roll(fa, -1)
        t = (bound - v[:, axis]) / np.where(w[:, axis] != v[:, axis], w[:, axis] - v[:, axis], 1)
        cross = v + t[:, None] * (w - v)
        cross[:, axis] = bound
        out = []
        for k in range(len(v)):                     # edge k: v[k] -> v[k + 1]
            if fa[k]:
                out.append(v[k])
            if fa[k] != fb[k]:
                out.append(cross[k])
        v = np.array(out).reshape(-1, 2)
    return v


def _clip_segments(a, b, hw):
    """Liang-Barsky: continuous pixel segments a -> b (S, 2) clipped to the grid's rectangle (as the devkit
    and UniAD clip lines to the patch) -> the clipped (S', 2) end points of the segments that meet it."""
    lo, hi = np.array([-0.5, -0.5]), np.array([hw[1] - 0.5, hw[0] - 0.5])
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    for axis in (0, 1):
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (lo[axis] - a[:, axis]) / d[:, axis], (hi[axis] - a[:, axis]) / d[:, axis]
        flat = d[:, axis] == 0
        inside = (a[:, axis] >= lo[axis]) & (a[:, axis] <= hi[axis])
        t0 = np.where(flat, np.where(inside, t0, 2.0), np.maximum(t0, np.minimum(ta, tb)))
        t1 = np.where(flat, np.where(inside, t1, -1.0), np.minimum(t1, np.maximum(ta, tb)))
    keep = t0 <= t1
    return (a + t0[:, None] * d)[keep], (a + t1[:, None] * d)[keep]


def _check_shapes(shapes, name, min_points):
    for k, s in enumerate(shapes):
        s = np.asarray(s)
        if s.ndim != 2 or s.shape[1] != 2 or len(s) < min_points or not np.isfinite(s).all():
            raise ValueError(f"{name}[{k}]: expected a finite (N >= {min_points}, 2) array of x, y, got "
                             f"shape {s.shape}")


def _ragged(n):
    """(sum n,) segment index and (sum n,) 0-based position within each of len(n) runs of lengths n."""
    seg = np.repeat(np.arange(len(n)), n)
    return seg, np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)


def _line_cells(a, b, hw):
    """OpenCV's 8-connected line (cv2.line / polylines thickness 1: LineIterator from the left end point,
    err = dx - 2 dy) between integer pixels a, b (S, 2) (column, row) -> the (M, 2) cells on the grid."""
    a, b = np.asarray(a, np.int64).reshape(-1, 2), np.asarray(b, np.int64).reshape(-1, 2)
    swap = b[:, 0] < a[:, 0]
    p, q = np.where(swap[:, None], b, a), np.where(swap[:, None], a, b)
    dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
    sy, ady = np.where(dy < 0, -1, 1), np.abs(dy)
    vert = ady > dx
    major, minor = np.where(vert, ady, dx), np.where(vert, dx, ady)
    # only the steps whose major coordinate is on the grid (the line is not clipped: its cells stay exact)
    start = np.where(vert, p[:, 1], p[:, 0])
    step = np.where(vert, sy, 1)
    size = np.where(vert, hw[0], hw[1])
    lo = np.where(step > 0, -start, start - size + 1)
    hi = np.where(step > 0, size - start, start + 1)
    lo, hi = np.clip(lo, 0, major + 1), np.clip(hi, 0, major + 1)
    n = np.maximum(hi - lo, 0)
    seg, i = _ragged(n)
    i = i + lo[seg]
    num, den = 2 * minor[seg] * i - major[seg], 2 * np.maximum(major[seg], 1)
    m = np.where(major[seg] > 0, -((-num) // den), 0)                  # minor steps taken: ceil(num / den)
    col = np.where(vert[seg], p[seg, 0] + m, p[seg, 0] + i)
    row = np.where(vert[seg], p[seg, 1] + sy[seg] * i, p[seg, 1] + sy[seg] * m)
    ok = (col >= 0) & (col < hw[1]) & (row >= 0) & (row < hw[0])
    return np.stack([col[ok], row[ok]], 1)


def _fill_cells(v, hw):
    """(H, W) bool: the cells whose centre is inside the closed integer polygon v (N, 2) (column, row) by the
    crossing rule (a crossing counts for the cells strictly left of it), the scanline fill of cv2.fillPoly."""
    H, W = hw
    a, b = v, np.roll(v, -1, 0)
    lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])   # rows lo <= Y < hi cross the edge
    lo, hi = np.clip(lo, 0, H), np.clip(hi, 0, H)
    seg, i = _ragged(np.maximum(hi - lo, 0))
    Y = lo[seg] + i
    x0, y0, x1, y1 = a[seg, 0], a[seg, 1], b[seg, 0], b[seg, 1]
    num, den = (x1 - x0) * (Y - y0), y1 - y0
    num, den = np.where(den < 0, -num, num), np.abs(den)
    bound = np.clip(x0 - ((-num) // den), 0, W)                         # cells X < x0 + num / den
    cnt = np.zeros((H, W + 1), np.int64)
    np.add.at(cnt, (Y, np.zeros_like(Y)), 1)
    np.add.at(cnt, (Y, bound), -1)
    return np.cumsum(cnt[:, :W], 1) % 2 == 1


def rasterize_polygons(polygons, pc_range, hw):
    """Filled polygons (a list of (N >= 3, 2) ego-frame vertices; holes are separate polygons given in
    `holes` of map_masks) -> (H, W) bool, as cv2.fillPoly draws them for the devkit's get_map_mask: with the
    vertices snapped to the nearest cell centres, a cell is set when its centre is inside the polygon (the
    crossing rule) or the polygon's 8-connected outline (cv2.line's cells) passes through it."""
    _check_shapes(polygons, "polygons", 3)
    out = np.zeros(tuple(hw), bool)
    for p in polygons:
        v = _clip_polygon(bev_pixels(p, pc_range, hw), hw)
        if len(v) < 3:
            continue
        v = np.round(v).astype(np.int64)           # np.round (half to even), as the devkit's int_coords
        out |= _fill_cells(v, hw)
        c = _line_cells(v, np.roll(v, -1, 0), hw)
        out[c[:, 1], c[:, 0]] = True
    return out


def subtract_holes(mask, holes, pc_range, hw):
    """mask (H, W) less the filled holes (polygons as rasterize_polygons draws them), as the devkit clears a
    polygon's interiors; a hole that the grid's edge cuts keeps the cells of its edges inside the grid (the
    devkit's clipped polygon has no hole there but a notch, whose outline its fill keeps)."""
    out = mask & ~rasterize_polygons(holes, pc_range, hw)
    for h in holes:
        v = bev_pixels(h, pc_range, hw)
        inside = (v[:, 0] >= -0.5) & (v[:, 0] <= hw[1] - 0.5) & (v[:, 1] >= -0.5) & (v[:, 1] <= hw[0] - 0.5)
        if inside.any() and not inside.all():
            ring = np.concatenate([np.asarray(h, np.float64), np.asarray(h, np.float64)[:1]])
            out |= rasterize_lines([ring], pc_range, hw, width=(pc_range[3] - pc_range[0]) / hw[1])
    return out


def rasterize_lines(lines, pc_range, hw, width=LINE_WIDTH):
    """Polylines (a list of (N >= 2, 2) ego-frame vertices) drawn `width` metres wide -> (H, W) bool, as
    cv2.polylines(thickness=t) draws them for UniAD (rasterize.py) and the devkit, t = round(width / cell) >= 1,
    on the vertices clipped to the grid and snapped to the cell they are in: t = 1, cv2.line's 8-connected
    cells (exactly); t >= 2, an approximation of OpenCV's thick line (a filled band of half-width t / 2 with its
    edge cells, and round caps of radius t / 2): the cells whose centre is within t / 2 + 1/2 cells of a
    segment (measured square to it) or within t / 2 of a vertex. Thickness 2 covers 3 cells across an
    axis-aligned line; on random polylines this rule and cv2's share 93 % of their cells (IoU) at t = 2,
    98 % at t = 6."""
    _check_shapes(lines, "lines", 2)
    out = np.zeros(tuple(hw), bool)
    px = max(1, int(round(width * hw[1] / (pc_range[3] - pc_range[0]))))
    if not len(lines):
        return out
    v = [bev_pixels(line, pc_range, hw) for line in lines]
    a, b = _clip_segments(np.concatenate([q[:-1] for q in v]), np.concatenate([q[1:] for q in v]), hw)
    # vertices snap to the cell they are in, floor(p + 1/2): the devkit's and UniAD's int32 truncation of
    # their pixel coordinates (which are ours + 1/2)
    a, b = np.floor(a + 0.5).astype(np.int64), np.floor(b + 0.5).astype(np.int64)   # (S, 2) (column, row)
    if px == 1:
        c = _line_cells(a, b, hw)
        out[c[:, 1], c[:, 0]] = True
        return out
    r, rc = px / 2 + 0.5, px / 2                                          # band and cap radii, cells
    # candidates: the cells near points every `step` cells along each segment (a cell within r of the
    # segment is within sqrt(r^2 + step^2 / 4) of one, and the rounding adds at most 1/sqrt(2))
    step = max(1.0, 2 * r)
    win = math.sqrt(r * r + step * step / 4) + 0.71
    k = int(np.ceil(win))
    oy, ox = np.mgrid[-k:k + 1, -k:k + 1]
    keep = ox * ox + oy * oy <= win * win
    ox, oy = ox[keep], oy[keep]
    d = (b - a).astype(np.float64)
    n = np.ceil(np.hypot(d[:, 0], d[:, 1]) / step).astype(np.int64) + 1
    seg, i = _ragged(n)
    f = i / np.maximum(n[seg] - 1, 1)
    qx = np.round(a[seg, 0] + f * d[seg, 0]).astype(np.int64)
    qy = np.round(a[seg, 1] + f * d[seg, 1]).astype(np.int64)
    near = (qx >= -k) & (qx < hw[1] + k) & (qy >= -k) & (qy < hw[0] + k)
    qx, qy, seg = qx[near], qy[near], seg[near]
    cx, cy = (qx[:, None] + ox[None]).ravel(), (qy[:, None] + oy[None]).ravel()
    seg = np.repeat(seg, len(ox))
    ok = (cx >= 0) & (cx < hw[1]) & (cy >= 0) & (cy < hw[0])
    cx, cy, seg = cx[ok], cy[ok], seg[ok]
    ax, ay, dx, dy = a[seg, 0], a[seg, 1], d[seg, 0], d[seg, 1]
    L = dx * dx + dy * dy
    ux, uy = cx - ax, cy - ay
    u = (ux * dx + uy * dy) / np.where(L > 0, L, 1)
    ex, ey = ux - u * dx, uy - u * dy
    hit = (L > 0) & (u >= 0) & (u <= 1) & (ex * ex + ey * ey <= r * r + 1e-9)   # the band along the segment
    hit |= ux * ux + uy * uy <= rc * rc + 1e-9                                  # the round caps
    vx, vy = cx - b[seg, 0], cy - b[seg, 1]
    hit |= vx * vx + vy * vy <= rc * rc + 1e-9
    out[cy[hit], cx[hit]] = True
    return out


def clip_polyline(points, rect):
    """The pieces (list of (N >= 2, 2)) of the polyline points (N, 2) inside rect (x_min, y_min, x_max, y_max),
    as a shapely intersection with the patch gives them (a piece per stretch inside)."""
    p = np.asarray(points, np.float64)
    lo, hi = np.array(rect[:2], np.float64), np.array(rect[2:], np.float64)
    pieces, cur = [], []
    for a, b in zip(p[:-1], p[1:]):
        d, t0, t1 = b - a, 0.0, 1.0
        for k in (0, 1):
            if d[k] == 0:
                if not lo[k] <= a[k] <= hi[k]:
                    t0, t1 = 1.0, 0.0
            else:
                ta, tb = (lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]
                t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            if len(cur) > 1:
                pieces.append(np.array(cur))
            cur = []
            continue
        u, v = a + t0 * d, a + t1 * d
        if cur and (t0 > 0 or not np.array_equal(cur[-1], u)):   # re-entered: a new piece
            if len(cur) > 1:
                pieces.append(np.array(cur))
            cur = []
        if not cur:
            cur = [u]
        cur.append(v)
        if t1 < 1:
            if len(cur) > 1:
                pieces.append(np.array(cur))
            cur = []
    if len(cur) > 1:
        pieces.append(np.array(cur))
    return [q for q in pieces if np.abs(np.diff(q, axis=0)).sum() > 0]


def resample_polyline(points, step=SAMPLE_DIST):
    """UniAD's sample_pts_from_line: the points at arc length 0, step, 2 step, ... (< the length; the end
    point is not kept unless the length is a multiple of step) -> (M, 2)."""
    p = np.asarray(points, np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    d = np.arange(0, s[-1], step)
    return np.stack([np.interp(d, s, p[:, 0]), np.interp(d, s, p[:, 1])], -1)


def map_vectors(lines, pc_range, margin=0.0, step=SAMPLE_DIST):
    """UniAD's map vectors of ego-frame polylines: each clipped to the grid's rectangle (shrunk by margin)
    and resampled every step metres; pieces with fewer than 2 points are dropped (UniAD draws pts_num >= 2)."""
    x0, y0, _, x1, y1, _ = pc_range
    out = []
    for line in lines:
        for piece in clip_polyline(line, (x0 + margin, y0 + margin, x1 - margin, y1 - margin)):
            q = resample_polyline(piece, step)
            if len(q) >= 2:
                out.append(q)
    return out


def overlap_filter(lines, wide):
    """UniAD's overlap_filter (rasterize.py): lines (3, H, W) divider, crossing, contour as drawn, wide (3, H, W)
    the same drawn 4 cells thicker; a class's wide mask erases the lower classes (contour > crossing >
    divider) -> (3, H, W) bool, what UniAD's GT masks hold."""
    out = np.array(lines, bool)
    for c in range(len(out) - 1, 0, -1):
        out[:c] &= ~np.asarray(wide[c], bool)[None]
    return out


def map_masks(drivable, divider, crossing, contour, pc_range, hw, holes=(), width=LINE_WIDTH):
    """The map layers of one sample -> (5, H, W) bool in MAP_LAYERS order, as UniAD's GT: drivable, the
    polygons (minus the polygons in `holes`, subtract_holes); divider, crossing, contour: polylines as map
    vectors (map_vectors: clipped to the grid, the contours to the grid shrunk by CONTOUR_MARGIN, resampled
    every SAMPLE_DIST) drawn `width` wide, then overlap_filter (each drawn 4 cells thicker erases the lower
    classes); lanes = divider | crossing | contour (after the filter)."""
    out = np.zeros((len(MAP_LAYERS),) + tuple(hw), bool)
    out[0] = subtract_holes(rasterize_polygons(drivable, pc_range, hw), holes, pc_range, hw)
    cell = (pc_range[3] - pc_range[0]) / hw[1]
    vec = [map_vectors(lines, pc_range, margin) for lines, margin in
           ((divider, 0.0), (crossing, 0.0), (contour, CONTOUR_MARGIN))]
    out[1:4] = overlap_filter([rasterize_lines(v, pc_range, hw, width) for v in vec],
                              [rasterize_lines(v, pc_range, hw, width + 4 * cell) for v in vec])
    out[4] = out[1] | out[2] | out[3]
    return out


def driving_command(waypoints, valid):
    """UniAD's command from the ego's future: waypoints (T, 2) ego frame (x forward, y left), valid (T,)
    bool. The last valid waypoint's lateral offset: y <= -2 m (right) -> 0, y >= 2 m (left) -> 1, else 2
    (forward; also when no waypoint is valid). Index into COMMANDS."""
    waypoints, valid = np.asarray(waypoints, np.float64), np.asarray(valid, bool)
    if waypoints.ndim != 2 or waypoints.shape[1] != 2 or valid.shape != waypoints.shape[:1]:
        raise ValueError(f"driving_command: expected waypoints (T, 2) and valid (T,), got {waypoints.shape} "
                         f"and {valid.shape}")
    if not valid.any():
        return 2
    y = waypoints[np.flatnonzero(valid)[-1], 1]
    return 0 if y <= -COMMAND_THRESHOLD else 1 if y >= COMMAND_THRESHOLD else 2


def to_ego(xy, pose):
    """World points (..., 2) -> the ego frame of pose (x, y, yaw) in the world."""
    x, y, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(xy, np.float64) - (x, y)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
