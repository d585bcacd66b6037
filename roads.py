"""The road map of the synthetic world (world.py): the roads' geometry as UniAD's map layers (`Map`,
`build_map`), the ground colour the cameras see and the map rasters, both read from the same `Map`.

World frame: x along the main road, y left, z up, ground z = 0, metres.
- main road along x: 4 lanes of 3.5 m (centres y = -5.25, -1.75 drive +x, 1.75, 5.25 drive -x), a solid
  yellow centre line (y = 0), dashed lane dividers (|y| = 3.5), solid edge lines (|y| = 7), parking strips
  7 < |y| < 9 (drivable), the kerb (road edge, UniAD's "contour") at |y| = 9, sidewalks 9 < |y| < 12,
  poles at the kerb and buildings beyond |y| = 12.5;
- in a fraction of scenes a junction at x = xj: a perpendicular 2-lane side road (|x - xj| < 3.5, centre
  line x = xj, lane x = xj + 1.75 drives +y, x = xj - 1.75 drives -y) to the left (+y), the right (-y)
  or both (a T or a cross junction), with sidewalks to |x - xj| = 6.5;
- zebra crossings (4 m wide, stripes along the traffic): across the main road on both sides of a junction,
  across each side road, and sometimes one mid-block; lines break at the junction and at crossings.
"""
import math
from dataclasses import dataclass

import numpy as np

from targets import map_masks, to_ego

F32 = np.float32
LANES_Y = (-5.25, -1.75, 1.75, 5.25)
LANE_W = 3.5
EDGE_Y = 7.0          # solid edge lines
KERB_Y = 9.0          # road edge; 7 < |y| < 9 parking strips
WALK_Y = 12.0         # outer edge of the sidewalks
BUILD_Y = 12.5        # buildings beyond
PARK_Y = 8.0
SIDE_HALF = 3.5       # side road: 2 lanes
SIDE_WALK = 6.5       # its sidewalks reach |x - xj| = 6.5
CROSS_W = 4.0         # crossing width along the road it crosses
CROSS_GAP = 1.0       # crossing to junction mouth
FAR = 1000.0          # the roads' extent, m
PAINT_HALF = 0.15     # half width of painted lines
DASH, DASH_PERIOD = 3.0, 9.0
ZEBRA = 1.0           # stripe period (half painted)
ASPHALT, PAVING, GRASS = (0.22, 0.22, 0.22), (0.55, 0.55, 0.55), (0.25, 0.42, 0.2)
WHITE, YELLOW = (0.95, 0.95, 0.95), (0.9, 0.75, 0.2)
R_RIGHT, R_LEFT = 5.0, 8.0   # turn radii at the junction (right turns into the near lane, left into the far)
R_PED = 2.5                  # a crossing pedestrian's turn onto the far sidewalk


def _rect(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _pieces(lo, hi, gaps):
    """[lo, hi] minus the union of the intervals `gaps` -> list of (a, b)."""
    out, a = [], lo
    for g0, g1 in sorted(gaps):
        if g0 > a:
            out.append((a, min(g0, hi)))
        a = max(a, g1)
    if a < hi:
        out.append((a, hi))
    return [(p, q) for p, q in out if q - p > 0.5]


@dataclass
class Map:
    """Road geometry in the world frame: polygons (N, 2) and polylines (N, 2), metres. drivable, divider,
    crossing and contour are UniAD's map layers (targets.MAP_CLASSES); sidewalk is for the ground colour only.
    divider_kind[i] is "solid", "dashed" or "centre" (yellow). junction: (xj, branches) with branches a tuple
    of +1 (side road to +y) / -1 (to -y), or None; crossing_at: x of the main road's crossings."""
    drivable: list
    divider: list
    divider_kind: list
    crossing: list
    contour: list
    sidewalk: list
    junction: tuple = None
    crossing_at: tuple = ()

    def crossing_lines(self):
        """UniAD's crossing layer: the two longest edges of each crossing polygon, as lines."""
        out = []
        for p in self.crossing:
            edges = [(p[k], p[(k + 1) % len(p)]) for k in range(len(p))]
            for a, b in sorted(edges, key=lambda e: -np.hypot(*(e[1] - e[0])))[:2]:
                out.append(np.stack([a, b]))
        return out

    def masks(self, pose, pc_range, hw):
        """The map layers around world pose (x, y, yaw) -> (5, H, W) bool in targets.MAP_LAYERS order, on
        the BEV grid over pc_range in that pose's frame."""
        reach = math.hypot(max(abs(pc_range[0]), abs(pc_range[3])), max(abs(pc_range[1]), abs(pc_range[4]))) + 2
        lo, hi = np.array(pose[:2]) - reach, np.array(pose[:2]) + reach   # shapes off this square cannot show

        layers = [[s for s in shapes if (s.min(0) <= hi).all() and (s.max(0) >= lo).all()]
                  for shapes in (self.drivable, self.divider, self.crossing_lines(), self.contour)]
        flat = [s for shapes in layers for s in shapes]                  # moved into the frame at once
        if not flat:
            return map_masks([], [], [], [], pc_range, hw)
        moved = np.split(to_ego(np.concatenate(flat), pose), np.cumsum([len(s) for s in flat])[:-1])
        out, k = [], 0
        for shapes in layers:
            out.append(moved[k:k + len(shapes)])
            k += len(shapes)
        return map_masks(*out, pc_range, hw)

    def ground_color(self, x, y):
        """Ground albedo (N, 3) at world positions x, y (N,): grass, tiled sidewalks, asphalt on the drivable
        area, zebra stripes on crossings, painted dividers (dashed white, solid white, yellow centre)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        col = np.empty((len(x), 3), F32)
        col[:] = GRASS
        for p in self.sidewalk:
            m = inside(p, x, y)
            tile = (np.floor(x[m] / 2) + np.floor(y[m] / 2)) % 2 == 0
            col[m] = np.array(PAVING, F32) * np.where(tile, F32(0.9), F32(1.0))[:, None]
        road = np.zeros(len(x), bool)
        for p in self.drivable:
            road |= inside(p, x, y)
        col[road] = ASPHALT
        ri = np.flatnonzero(road)                                         # the paint lies on the road
        x, y = x[ri], y[ri]
        for p in self.crossing:                                          # bars along the traffic, 0.5 m wide
            m = inside(p, x, y)
            a, b = _longest_edge(p)
            e = (b - a) / np.linalg.norm(b - a)
            phase = ((x[m] - a[0]) * e[0] + (y[m] - a[1]) * e[1]) % ZEBRA < ZEBRA / 2
            col[ri[np.flatnonzero(m)[phase]]] = WHITE
        for line, kind in zip(self.divider, self.divider_kind):
            m = _near_line(line, x, y, PAINT_HALF, kind == "dashed")
            col[ri[m]] = YELLOW if kind == "centre" else WHITE
        return col


def _longest_edge(p):
    edges = [(p[k], p[(k + 1) % len(p)]) for k in range(len(p))]
    return max(edges, key=lambda e: np.hypot(*(e[1] - e[0])))


def inside(poly, x, y):
    """(N,) bool: points x, y (N,) inside polygon poly (M, 2), by the even-odd rule (an axis-aligned
    rectangle by its bounding box: its boundary counts as inside)."""
    lo, hi = poly.min(0), poly.max(0)
    m = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
    if len(poly) == 4 and len(np.unique(poly[:, 0])) == 2 and len(np.unique(poly[:, 1])) == 2:
        return m
    idx = np.flatnonzero(m)
    px, py, odd = x[idx], y[idx], np.zeros(len(idx), bool)
    for k in range(len(poly)):
        (ax, ay), (bx, by) = poly[k], poly[(k + 1) % len(poly)]
        with np.errstate(divide="ignore", invalid="ignore"):
            odd ^= ((ay > py) != (by > py)) & (px < (bx - ax) * (py - ay) / (by - ay) + ax)
    m[idx] = odd
    return m


def _near_line(line, x, y, half, dashed):
    """(N,) bool: points within `half` of polyline `line` (M, 2); dashed: only DASH of every DASH_PERIOD
    metres along it (phase from its first vertex)."""
    m = np.zeros(len(x), bool)
    run = 0.0
    for a, b in zip(line[:-1], line[1:]):
        d = b - a
        L = float(np.hypot(*d))
        u = d / L
        lo, hi = np.minimum(a, b) - half, np.maximum(a, b) + half
        idx = np.flatnonzero((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]))
        rx, ry = x[idx] - a[0], y[idx] - a[1]
        along, perp = rx * u[0] + ry * u[1], -rx * u[1] + ry * u[0]
        ok = (np.abs(perp) <= half) & (along >= 0) & (along <= L)
        if dashed:
            ok &= (along + run) % DASH_PERIOD < DASH
        m[idx[ok]] = True
        run += L
    return m


def build_map(junction=None, mid_crossings=()):
    """The Map of a scene: the main road, an optional junction (xj, branches), mid-block crossings at the
    x positions `mid_crossings`."""
    if junction is not None:
        xj, branches = float(junction[0]), tuple(int(b) for b in junction[1])
        if not branches or any(b not in (-1, 1) for b in branches) or len(set(branches)) != len(branches):
            raise ValueError(f"junction branches: expected a tuple of distinct +1 / -1, got {junction[1]}")
    drivable, crossing, contour, sidewalk = [_rect(-FAR, -KERB_Y, FAR, KERB_Y)], [], [], []
    divider, kind = [], []
    cross_x = sorted(float(c) for c in mid_crossings)
    mouth = ()
    if junction is not None:
        off = SIDE_HALF + CROSS_GAP + CROSS_W / 2
        cross_x = sorted(cross_x + [xj - off, xj + off])
        mouth = (xj - SIDE_HALF - CROSS_GAP - CROSS_W - 0.5, xj + SIDE_HALF + CROSS_GAP + CROSS_W + 0.5)
    cross_gaps = [(c - CROSS_W / 2 - 0.5, c + CROSS_W / 2 + 0.5) for c in cross_x]
    for c in cross_x:
        crossing.append(_rect(c - CROSS_W / 2, -KERB_Y, c + CROSS_W / 2, KERB_Y))
    branch = set(branches) if junction is not None else set()
    gaps_mid = cross_gaps + ([mouth] if mouth else [])
    for y, k in ((0.0, "centre"), (-LANE_W, "dashed"), (LANE_W, "dashed")):
        for a, b in _pieces(-FAR, FAR, gaps_mid):
            divider.append(np.array([[a, y], [b, y]]))
            kind.append(k)
    for sgn in (-1, 1):
        gaps = cross_gaps + ([mouth] if sgn in branch else [])
        for a, b in _pieces(-FAR, FAR, gaps):
            divider.append(np.array([[a, sgn * EDGE_Y], [b, sgn * EDGE_Y]]))
            kind.append("solid")
        if sgn in branch:
            x0, x1 = xj - SIDE_HALF, xj + SIDE_HALF
            contour += [np.array([[-FAR, sgn * KERB_Y], [x0, sgn * KERB_Y], [x0, sgn * FAR]]),
                        np.array([[x1, sgn * FAR], [x1, sgn * KERB_Y], [FAR, sgn * KERB_Y]])]
            drivable.append(_rect(x0, min(sgn * KERB_Y, sgn * FAR), x1, max(sgn * KERB_Y, sgn * FAR)))
            for p, q in ((-FAR, x0), (x1, FAR)):
                sidewalk.append(_rect(p, min(sgn * KERB_Y, sgn * WALK_Y), q, max(sgn * KERB_Y, sgn * WALK_Y)))
            for p, q in ((xj - SIDE_WALK, x0), (x1, xj + SIDE_WALK)):
                sidewalk.append(_rect(p, min(sgn * KERB_Y, sgn * FAR), q, max(sgn * KERB_Y, sgn * FAR)))
            c0, c1 = KERB_Y + CROSS_GAP, KERB_Y + CROSS_GAP + CROSS_W
            crossing.append(_rect(x0, min(sgn * c0, sgn * c1), x1, max(sgn * c0, sgn * c1)))
            divider.append(np.array([[xj, sgn * (c1 + 0.5)], [xj, sgn * FAR]]))
            kind.append("centre")
        else:
            contour.append(np.array([[-FAR, sgn * KERB_Y], [FAR, sgn * KERB_Y]]))
            sidewalk.append(_rect(-FAR, min(sgn * KERB_Y, sgn * WALK_Y), FAR, max(sgn * KERB_Y, sgn * WALK_Y)))
    return Map(drivable=drivable, divider=divider, divider_kind=kind, crossing=crossing, contour=contour,
               sidewalk=sidewalk, junction=None if junction is None else (xj, tuple(sorted(branch))),
               crossing_at=tuple(cross_x))


def other_lane(y):
    """The other lane centre of the same direction as the lane centre y (inner <-> outer)."""
    return math.copysign(1.75 if abs(y) > LANE_W else 5.25, y)
