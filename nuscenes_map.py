"""The nuScenes map expansion (maps/expansion/<location>.json, v1.3), read without the devkit, as the map
layers of UniAD's map targets: `MapExpansion(path).masks(pose, pc_range, hw)` -> (5, H, W) bool in
targets.MAP_LAYERS order on the BEV grid of an ego pose (nuscenes_data.py's map_masks).
"""
import json
import math
import os

import numpy as np

from nuscenes_files import MissingRecord
from targets import (LINE_WIDTH, MAP_LAYERS, map_vectors, overlap_filter, rasterize_lines, rasterize_polygons,
                     subtract_holes, to_ego)

MAP_VERSION = (1, 3)                           # the devkit's NuScenesMap refuses older map expansions
MAP_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")


def _dilate(mask, r):
    """mask (H, W) bool dilated by the disc of radius r cells (the cells within r of a set cell)."""
    k = int(np.floor(r + 1e-9))
    H, W = mask.shape
    p, out = np.pad(mask, k), np.zeros_like(mask)
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            if dx * dx + dy * dy <= r * r + 1e-9:
                out |= p[k + dy:k + dy + H, k + dx:k + dx + W]
    return out


def _read_map(path, layers):
    """A map expansion file -> (its JSON object, its version string); FileNotFoundError / ValueError naming the
    file (MapExpansion's docstring) unless it holds every layer of `layers` at version MAP_VERSION or later."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no map expansion file {path}: map_masks need the nuScenes map expansion "
                                f"v{MAP_VERSION[0]}.{MAP_VERSION[1]} (maps/expansion/<location>.json under the "
                                f"dataroot), or a reader with map_hw=None")
    with open(path) as f:
        try:
            m = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not a JSON map expansion ({e})") from None
    if not isinstance(m, dict):
        raise ValueError(f"{path}: expected a JSON object of map layers, got {type(m).__name__}")
    version = str(m.get("version", "1.0"))
    try:
        v = tuple(int(p) for p in version.split("."))
    except ValueError:
        raise ValueError(f"{path}: map expansion version {version!r} is not a dotted number") from None
    if v < MAP_VERSION:
        raise ValueError(f"{path}: map expansion version {version}; expected v{MAP_VERSION[0]}.{MAP_VERSION[1]} or "
                         f"later (the devkit's NuScenesMap refuses older maps: download the map expansion "
                         f"v{MAP_VERSION[0]}.{MAP_VERSION[1]} from nuscenes.org)")
    missing = [k for k in layers if k not in m]
    if missing:
        raise ValueError(f"{path}: map expansion v{version} lacks the layers {missing}")
    return m, version


class MapExpansion:
    """One location's map expansion (maps/expansion/<location>.json, v1.3 or later) as the geometry UniAD's
    map layers read, in global coordinates (metres), each record with its bounding box, and its masks:
    - drivable  the polygons of every drivable_area record (exterior, holes), in file order;
    - segments  the polygons of road_segment and lane (what UniAD's contour is the boundary of);
    - crossing  the two longest edges of each ped_crossing polygon's closed exterior ring (UniAD's
                get_ped_crossing_line: squared lengths, np.argsort's last two);
    - divider   the lines of road_divider and lane_divider.
    Polygons with fewer than 3 nodes, lines with fewer than 2 and empty holes are skipped (the devkit's
    NuScenesMapExplorer skips empty lines and holes). FileNotFoundError / ValueError name the file on a
    missing file, bad JSON, a missing layer or a version before MAP_VERSION (the devkit: a file without
    `version` is 1.0); MissingRecord names a node, line or polygon token that the file lacks.

    masks(): drivable as the devkit's get_map_mask fills drivable_area (each polygon in file order: its
    exterior set, then its holes cleared, targets.subtract_holes); divider and crossing as UniAD's map
    vectors (targets.map_vectors, rasterize_lines); contour, without shapely, from the union of the
    road_segment and lane polygons filled on the grid: each polygon's outline (exterior and holes) where it
    is not interior to the union, thickened to the line width (UniAD: the union's rings as vectors, so ring
    points every 1 m and a ring's last partial metre are not reproduced); then targets.overlap_filter.
    Known differences: the devkit's get_map_mask places its polygon raster half a cell off ours (its pixel
    centres are at half-integers of ours); the devkit skips road_segment / lane polygons that shapely finds
    invalid (a self-touching ring), this reader draws them; UniAD places its drivable mask at the LiDAR pose
    (its things at the ego pose), this reader all layers at the ego pose."""

    LAYERS = ("node", "line", "polygon", "drivable_area", "road_segment", "lane", "ped_crossing", "road_divider",
              "lane_divider")

    def __init__(self, path):
        self.path = path
        m, self.version = _read_map(path, self.LAYERS)
        node = {r["token"]: (r["x"], r["y"]) for r in m["node"]}
        line = {r["token"]: r["node_tokens"] for r in m["line"]}
        poly = {r["token"]: r for r in m["polygon"]}

        def get(table, tok, ref):
            if tok not in table:
                raise MissingRecord(f"{path} has no {ref.split()[0]} record with token {tok!r} (from {ref})")
            return table[tok]

        def pts(tokens, ref):
            return np.array([get(node, t, f"node of {ref}") for t in tokens], np.float64).reshape(-1, 2)

        def polygon(tok, ref):
            rec = get(poly, tok, f"polygon of {ref}")
            holes = [pts(h["node_tokens"], f"polygon {tok!r}") for h in rec["holes"]]
            return pts(rec["exterior_node_tokens"], f"polygon {tok!r}"), [h for h in holes if len(h) >= 3]

        def lines(layer):
            out = [pts(get(line, r["line_token"], f"line of {layer} {r['token']!r}"), f"line {r['line_token']!r}")
                   for r in m[layer]]
            return [p for p in out if len(p) >= 2]

        self.drivable = [polygon(t, f"drivable_area {r['token']!r}") for r in m["drivable_area"]
                         for t in r["polygon_tokens"]]
        self.segments = [polygon(r["polygon_token"], f"{layer} {r['token']!r}") for layer in ("road_segment", "lane")
                         for r in m[layer]]
        self.drivable = [p for p in self.drivable if len(p[0]) >= 3]
        self.segments = [p for p in self.segments if len(p[0]) >= 3]
        self.crossing = []
        for r in m["ped_crossing"]:
            ext = polygon(r["polygon_token"], f"ped_crossing {r['token']!r}")[0]
            if len(ext) < 3:
                continue
            ring = ext if (ext[0] == ext[-1]).all() else np.concatenate([ext, ext[:1]])   # shapely closes it
            for k in np.argsort(np.square(ring[1:] - ring[:-1]).sum(1))[-2:]:
                self.crossing.append(ring[k:k + 2])
        self.divider = lines("road_divider") + lines("lane_divider")
        self.boxes = {name: np.array([(*g.min(0), *g.max(0)) for g in
                                      ([p[0] for p in geo] if name in ("drivable", "segments") else geo)]).reshape(-1, 4)
                      for name, geo in (("drivable", self.drivable), ("segments", self.segments),
                                        ("crossing", self.crossing), ("divider", self.divider))}

    def masks(self, pose, pc_range, hw, width=LINE_WIDTH):
        """-> (5, H, W) bool, MAP_LAYERS order, on the BEV grid of pc_range (targets.py's cell convention) in
        the ego frame of pose (x, y, yaw) in the map (global) frame; see the class docstring."""
        x0, y0, z0, x1, y1, z1 = pc_range
        H, W = hw
        dx, dy = (x1 - x0) / W, (y1 - y0) / H
        t = max(1, int(round(width / dx)))                                # line width, cells
        pad = (t + 4) // 2 + 2                  # cells around the grid: contour rings that reach it when widened
        mx, my = (pad + 1) * dx + width, (pad + 1) * dy + width
        c, s = math.cos(pose[2]), math.sin(pose[2])
        corners = np.array([[x0 - mx, y0 - my], [x1 + mx, y0 - my], [x1 + mx, y1 + my], [x0 - mx, y1 + my]])
        g = corners @ np.array([[c, s], [-s, c]]) + pose[:2]             # ego -> global
        lo, hi = g.min(0), g.max(0)

        def near(name):
            b = self.boxes[name]
            return np.flatnonzero((b[:, 0] <= hi[0]) & (b[:, 2] >= lo[0]) & (b[:, 1] <= hi[1]) & (b[:, 3] >= lo[1]))

        def ego(p):
            return to_ego(p, pose)

        out, run = np.zeros((len(MAP_LAYERS), H, W), bool), []
        for k in near("drivable"):              # in order, each polygon its exterior set then its holes cleared
            ext, holes = self.drivable[k]       # (the devkit: a later polygon may fill an earlier one's hole)
            run.append(ego(ext))
            if holes:
                out[0] = subtract_holes(out[0] | rasterize_polygons(run, pc_range, hw), [ego(h) for h in holes],
                                        pc_range, hw)
                run = []
        out[0] |= rasterize_polygons(run, pc_range, hw)
        vectors = [map_vectors([ego(self.divider[k]) for k in near("divider")], pc_range),
                   map_vectors([ego(self.crossing[k]) for k in near("crossing")], pc_range)]
        out[1] = rasterize_lines(vectors[0], pc_range, hw, width)
        out[2] = rasterize_lines(vectors[1], pc_range, hw, width)
        # contour: the rings of union(road_segment, lane), on the grid grown by `pad` cells (the grid's edge is
        # no ring): each polygon's outline (exterior and holes, 1-cell lines) where it is not interior to the
        # union (a cell whose 8 neighbours are all in it), thickened by a disc of radius t / 2 cells
        big = (x0 - pad * dx, y0 - pad * dy, z0, x1 + pad * dx, y1 + pad * dy, z1)
        seg = [self.segments[k] for k in near("segments")]
        shape = (H + 2 * pad, W + 2 * pad)
        u = rasterize_polygons([ego(e) for e, h in seg if not h], big, shape)   # a union: each polygon less its holes
        for e, h in seg:
            if h:
                u |= rasterize_polygons([ego(e)], big, shape) & ~rasterize_polygons([ego(q) for q in h], big, shape)
        rings = [np.concatenate([q, q[:1]]) for e, h in seg for q in [ego(e)] + [ego(x) for x in h]]
        ring = rasterize_lines(rings, big, shape, width=dx) & _dilate(~u, 1.5)    # 1.5: the 8 neighbours
        out[3] = _dilate(ring, t / 2)[pad:pad + H, pad:pad + W]
        wide = [rasterize_lines(v, pc_range, hw, width + 4 * dx) for v in vectors[:2]] + \
               [_dilate(ring, (t + 4) / 2)[pad:pad + H, pad:pad + W]]
        out[1:4] = overlap_filter(out[1:4], np.stack(wide))
        out[4] = out[1] | out[2] | out[3]
        return out
