"""UniAD's per-sample downstream targets, one definition for the synthetic world (data.py) and the nuScenes
reader (nuscenes_data.py). Everything is in the sample's current ego frame: x forward, y left, metres.

- map layers (UniAD's panoptic map, vector_map.py / rasterize.py): drivable (filled polygons), divider,
  crossing and contour (polylines drawn `line_width` metres wide; UniAD: 2 px at 0.512 m), and "lanes", the
  union of divider, crossing and contour, the class UniAD's table reports;
- the driving command from the ego's future (trajectory_api.py): the last valid waypoint's lateral offset,
  >= 2 m to the right -> "right", >= 2 m to the left -> "left", else "forward";
- horizons: motion futures 12 steps (6 s at 2 Hz), planning 6 waypoints (3 s), occupancy the current frame
  and 4 future ones (0 to 2 s).

Rasters are (H, W) bool on the BEV grid over pc_range: cell (i, j) has its centre at
x = x_min + (j + 0.5) dx, y = y_min + (i + 0.5) dy (bev.bev_cell_centres' convention: row = y, column = x).
"""
import numpy as np

MAP_CLASSES = ("drivable", "divider", "crossing", "contour")
MAP_LAYERS = MAP_CLASSES + ("lanes",)
COMMANDS = ("right", "left", "forward")      # UniAD's command indices 0, 1, 2
COMMAND_THRESHOLD = 2.0                      # m, lateral offset of the last valid waypoint
MOTION_STEPS = 12                            # agent futures: 6 s at 2 Hz
PLAN_STEPS = 6                               # ego waypoints: 3 s at 2 Hz
OCC_FRAMES = 5                               # occupancy: current frame + 4 future (0 to 2 s)
LINE_WIDTH = 1.0                             # m: UniAD draws map lines 2 px wide at 0.512 m / px


def bev_pixels(xy, pc_range, hw):
    """Ego-frame points (..., 2) metres -> continuous pixel coordinates (..., 2) (column, row) of the BEV
    grid, cell centres at integers."""
    x_min, y_min, _, x_max, y_max, _ = pc_range
    H, W = hw
    xy = np.asarray(xy, np.float64)
    return np.stack([(xy[..., 0] - x_min) * W / (x_max - x_min) - 0.5,
                     (xy[..., 1] - y_min) * H / (y_max - y_min) - 0.5], -1)


def _pixel_list(points, pc_range, hw):
    # vertices snap to the nearest cell centre before drawing, as the devkit's cv2 rasterisation rounds them
    # (Pillow itself would truncate)
    return [tuple(q) for q in np.round(bev_pixels(points, pc_range, hw)).astype(int).tolist()]


def _canvas(hw):
    from PIL import Image, ImageDraw                # Pillow: a dependency of the data side only
    img = Image.new("1", (hw[1], hw[0]), 0)
    return img, ImageDraw.Draw(img)


def _check_shapes(shapes, name, min_points):
    for k, s in enumerate(shapes):
        s = np.asarray(s)
        if s.ndim != 2 or s.shape[1] != 2 or len(s) < min_points or not np.isfinite(s).all():
            raise ValueError(f"{name}[{k}]: expected a finite (N >= {min_points}, 2) array of x, y, got "
                             f"shape {s.shape}")


def rasterize_polygons(polygons, pc_range, hw):
    """Filled polygons (a list of (N >= 3, 2) ego-frame vertices; holes are separate polygons given in
    `holes` of map_masks) -> (H, W) bool: with the vertices snapped to the nearest cell centres, a cell is set
    when its centre is inside the polygon or on its boundary."""
    _check_shapes(polygons, "polygons", 3)
    img, draw = _canvas(hw)
    for p in polygons:
        draw.polygon(_pixel_list(p, pc_range, hw), fill=1)
    return np.array(img, bool)


def rasterize_lines(lines, pc_range, hw, width=LINE_WIDTH):
    """Polylines (a list of (N >= 2, 2) ego-frame vertices) drawn `width` metres wide (at least 1 px) ->
    (H, W) bool."""
    _check_shapes(lines, "lines", 2)
    px = max(1, int(round(width * hw[1] / (pc_range[3] - pc_range[0]))))
    img, draw = _canvas(hw)
    for line in lines:
        draw.line(_pixel_list(line, pc_range, hw), fill=1, width=px)
    return np.array(img, bool)


def map_masks(drivable, divider, crossing, contour, pc_range, hw, holes=(), width=LINE_WIDTH):
    """The map layers of one sample -> (5, H, W) bool in MAP_LAYERS order. drivable: polygons (minus the
    polygons in `holes`); divider, crossing, contour: polylines. lanes = divider | crossing | contour."""
    out = np.zeros((len(MAP_LAYERS),) + tuple(hw), bool)
    out[0] = rasterize_polygons(drivable, pc_range, hw) & ~rasterize_polygons(holes, pc_range, hw)
    for k, lines in enumerate((divider, crossing, contour), 1):
        out[k] = rasterize_lines(lines, pc_range, hw, width)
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
