"""The synthetic world that data.py renders: a road map (`Map`), control profiles (`Profile`), the ego's and
the agents' trajectories (`World`) and `make_world`, which draws one scene from a numpy Generator.

World frame: x along the main road, y left, z up, ground z = 0; time t in s, keyframe k at t = k frame_dt.
At t = 0 the ego is at (0, its lane's y) heading +x.

Map (world frame; the camera's ground colour and the map rasters both read the same `Map`):
- main road along x: 4 lanes of 3.5 m (centres y = -5.25, -1.75 drive +x, 1.75, 5.25 drive -x), a solid
  yellow centre line (y = 0), dashed lane dividers (|y| = 3.5), solid edge lines (|y| = 7), parking strips
  7 < |y| < 9 (drivable), the kerb (road edge, UniAD's "contour") at |y| = 9, sidewalks 9 < |y| < 12,
  poles at the kerb and buildings beyond |y| = 12.5;
- in a fraction of scenes a junction at x = xj: a perpendicular 2-lane side road (|x - xj| < 3.5, centre
  line x = xj, lane x = xj + 1.75 drives +y, x = xj - 1.75 drives -y) to the left (+y), the right (-y)
  or both (a T or a cross junction), with sidewalks to |x - xj| = 6.5;
- zebra crossings (4 m wide, stripes along the traffic): across the main road on both sides of a junction,
  across each side road, and sometimes one mid-block; lines break at the junction and at crossings.

Motion: every mover follows a `Profile`: a speed v(t), piecewise linear in time (segments of cruise,
accelerate, brake, stop-and-hold, at the class's limits; the ego's averaged over 0.4 s, so its acceleration
ramps), capped where a turn needs it (brake to the turn speed, hold it along the arc, speed up after), and a
path curvature kappa(s), piecewise linear in arc length s (lane changes: a kappa doublet over 3 s of driving,
20-45 m; 90 degree turns at the junction: right with radius 5 m from the near lane, left with 8 m from the
inner lane, 2 m ramps). Positions integrate the unicycle model (x' = v cos yaw, y' = v sin yaw, yaw' =
kappa(s) v; yaw exactly). A path depends on s only, so turns and lane changes end on the lane centres
whatever the speed. Limits (a test checks them on many scenes): cars and the ego <= 15 m/s, trucks <= 12,
cyclists <= 8, pedestrians <= 2.5 m/s; |dv/dt| <= 4 m/s^2 (cars, ego), 3 (trucks), 2.5 (cyclists), 1.5
(pedestrians); lateral acceleration <= 3 m/s^2 (turn speed <= sqrt(3 R)).

The ego starts in one of its two lanes; in junction_p * ego_turn_p of the scenes it turns into the side road
(the junction is placed where its path meets the side road's lane; left and right turns give UniAD's left /
right commands), in 35% it changes lanes (before a turn into the turn's lane); it never leaves the road.
Agents: parked cars (vehicle.parked), lane traffic (30% changing lanes; with a junction 30% turning into the
side road, so a car nearing a junction may turn or go straight: its future is multimodal from the present),
side-road traffic turning onto the main road, cyclists at the kerb side, pedestrians crossing at the
crossings (waiting at the kerb, stopping and starting) or walking the sidewalks; a vehicle standing still in
traffic is vehicle.stopped. Moving agents are placed to meet the ego at a random time of the scene, so every
window has traffic around it; agents never leave the world.
"""
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from targets import ATTRIBUTE_NAMES, vehicle_labels

F32 = np.float32
CLASSES = ("car", "truck", "pedestrian", "cyclist")
VEHICLE_CLASSES = vehicle_labels(CLASSES)   # UniAD's vehicle group: car, truck, cyclist (as bicycle)
SIZES = np.array([[4.5, 1.9, 1.6], [8.0, 2.5, 3.0], [0.6, 0.6, 1.8], [1.8, 0.6, 1.7]])  # l, w, h
PALETTE = (  # a few colours per class; an agent draws one (never from its speed)
    [(0.75, 0.1, 0.1), (0.1, 0.2, 0.7), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1), (0.2, 0.55, 0.25)],
    [(0.9, 0.55, 0.1), (0.95, 0.95, 0.9), (0.3, 0.35, 0.6)],
    [(0.95, 0.4, 0.6), (0.9, 0.8, 0.2), (0.3, 0.8, 0.85)],
    [(0.6, 0.2, 0.8), (0.2, 0.85, 0.4)],
)
STRUCT_PALETTE = [(0.55, 0.55, 0.55), (0.6, 0.45, 0.3), (0.45, 0.35, 0.28), (0.7, 0.68, 0.62)]
RCS = np.array([8.0, 15.0, -3.0, 0.0])  # dBsm by class; structures 12, poles 3, clutter -5
EGO_HALF = np.array([2.4, 1.0])         # ego footprint half extents for collision avoidance, m

# ----------------------------------------------------------------------------- map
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
        from targets import map_masks, to_ego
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
            m = _inside(p, x, y)
            tile = (np.floor(x[m] / 2) + np.floor(y[m] / 2)) % 2 == 0
            col[m] = np.array(PAVING, F32) * np.where(tile, F32(0.9), F32(1.0))[:, None]
        road = np.zeros(len(x), bool)
        for p in self.drivable:
            road |= _inside(p, x, y)
        col[road] = ASPHALT
        ri = np.flatnonzero(road)                                         # the paint lies on the road
        x, y = x[ri], y[ri]
        for p in self.crossing:                                          # bars along the traffic, 0.5 m wide
            m = _inside(p, x, y)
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


def _inside(poly, x, y):
    """(N,) bool: points inside polygon poly (M, 2) (even-odd rule; an axis-aligned rectangle by its box)."""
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


# ----------------------------------------------------------------------------- motion
EGO_DT = 0.01         # s, the ego's trajectory grid (poses interpolated linearly between steps)
DT = 0.1              # s, the agents' trajectory grid
T_LO = -2.0           # s, trajectories cover [T_LO, t_hi]; keyframe 0 is t = 0
EGO_T_LO = T_LO
N_SEGMENTS = 13       # speed segments per mover at least (each >= 1 s: they cover T_LO .. 11 s)
SEGMENTS = ("cruise", "accelerate", "brake", "stop")
# per class: v_max range (m/s), acceleration, braking (m/s^2), segment probabilities, segment durations (s)
LIMITS = {
    "ego": dict(v_max=(15.0, 15.0), a_acc=2.5, a_brake=4.0, p=(0.35, 0.3, 0.2, 0.15), dur=(1.0, 2.5)),
    "car": dict(v_max=(10.0, 15.0), a_acc=2.5, a_brake=4.0, p=(0.45, 0.22, 0.18, 0.15), dur=(1.5, 4.0)),
    "truck": dict(v_max=(8.0, 12.0), a_acc=1.5, a_brake=3.0, p=(0.5, 0.2, 0.18, 0.12), dur=(2.0, 4.0)),
    "pedestrian": dict(v_max=(1.4, 2.5), a_acc=1.0, a_brake=1.5, p=(0.45, 0.2, 0.15, 0.2), dur=(1.5, 4.0)),
    "cyclist": dict(v_max=(4.0, 8.0), a_acc=1.5, a_brake=2.5, p=(0.45, 0.25, 0.2, 0.1), dur=(1.5, 3.0)),
}
A_LAT = 3.0           # m/s^2, lateral acceleration bound of a turn: v_turn <= sqrt(A_LAT R)
EGO_SMOOTH, SMOOTH_TAPS = 0.4, 21   # s: the ego's speed is averaged over 0.4 s (its acceleration ramps)


@dataclass(frozen=True)
class Profile:
    """A mover's controls. Speed v(t) = min(interp(t; t, v), cap(t)) with the cap of a turn or a wait,
    cap(t) = cap_v + cap_brake max(cap_t0 - t, 0) + cap_up max(t - cap_t1, 0) (v <= cap_v on [cap_t0,
    cap_t1], approached at cap_brake and left at cap_up m/s^2; cap_v = inf: none). Curvature kappa(s) =
    interp(s; s, k), s the arc length from the position at t = 0. anchor (t_a, x, y, yaw): the pose at
    time t_a (world)."""
    t: tuple
    v: tuple
    s: tuple = (0.0,)
    k: tuple = (0.0,)
    cap_v: float = math.inf
    cap_t0: float = 0.0
    cap_t1: float = 0.0
    cap_brake: float = 0.0
    cap_up: float = 0.0
    anchor: tuple = (0.0, 0.0, 0.0, 0.0)
    smooth: float = 0.0

    def __post_init__(self):
        t, v, s, k = (np.asarray(q, float) for q in (self.t, self.v, self.s, self.k))
        if t.ndim != 1 or t.shape != v.shape or len(t) < 1 or (np.diff(t) < 0).any() or (v < 0).any():
            raise ValueError(f"Profile: expected speed knots t (non-decreasing) and v >= 0 of one length, got "
                             f"{t.shape} and {v.shape}")
        if s.ndim != 1 or s.shape != k.shape or len(s) < 1 or (np.diff(s) < 0).any():
            raise ValueError(f"Profile: expected curvature knots s (non-decreasing) and k of one length, got "
                             f"{s.shape} and {k.shape}")
        if len(self.anchor) != 4 or self.smooth < 0:
            raise ValueError(f"Profile: expected anchor (t, x, y, yaw) and smooth >= 0, got {self.anchor}, "
                             f"{self.smooth}")

    def speed(self, t):
        """v(t); with smooth > 0 s the mean of the capped speed over SMOOTH_TAPS times evenly spread over
        [t - smooth / 2, t + smooth / 2] (acceleration ramps instead of steps: finite jerk)."""
        t = np.asarray(t, np.float64)
        if self.smooth > 0:
            t = t[..., None] + np.linspace(-self.smooth / 2, self.smooth / 2, SMOOTH_TAPS)
        v = np.interp(t, self.t, self.v)
        if math.isfinite(self.cap_v):
            v = np.minimum(v, self.cap_v + self.cap_brake * np.maximum(self.cap_t0 - t, 0)
                           + self.cap_up * np.maximum(t - self.cap_t1, 0))
        return v.mean(-1) if self.smooth > 0 else v

    def curvature(self, s):
        return np.interp(s, self.s, self.k)


def integrate_profile(profile, t_hi, dt=EGO_DT, t_lo=T_LO):
    """Integrate one Profile on the grid t_lo + dt k up to t_hi (trapezoid for s, midpoint rule for the
    pose): -> grid t (G,), pose (G, 3) x, y, yaw in the world, state (G, 3): v, the realised dv/dt and the
    yaw rate kappa(s) v, at the grid times."""
    t = grid(t_lo, t_hi, dt)
    v = speed_grid(profile, t_lo, t_hi, dt)[None]
    _, pose, state = _integrate(t, v, [profile.s], [profile.k], np.array([profile.anchor], float))
    return t, pose[0], state[0]


def speed_grid(p, t_lo, t_hi, dt):
    """Profile p's speeds on grid(t_lo, t_hi, dt) (kept for the few profiles used last: the ego's speeds do
    not change when its path is planned)."""
    return _speed_grid(p.t, p.v, p.cap_v, p.cap_t0, p.cap_t1, p.cap_brake, p.cap_up, p.smooth, t_lo, t_hi, dt)


@functools.lru_cache(maxsize=8)
def _speed_grid(t, v, cap_v, cap_t0, cap_t1, cap_brake, cap_up, smooth, t_lo, t_hi, dt):
    out = Profile(t=t, v=v, cap_v=cap_v, cap_t0=cap_t0, cap_t1=cap_t1, cap_brake=cap_brake, cap_up=cap_up,
                  smooth=smooth).speed(grid(t_lo, t_hi, dt))
    out.flags.writeable = False
    return out


def grid(t_lo, t_hi, dt):
    n = int(math.ceil((t_hi - t_lo) / dt - 1e-9)) + 1
    return t_lo + dt * np.arange(n)


def _integrate(t, v, s_knots, k_knots, anchor):
    """Batched unicycle integration on the uniform grid t (G,) (t = 0 on it): speeds v (A, G), curvature
    knots per mover (kappa(s) = interp(s; s_knots[a], k_knots[a]), s = 0 at t = 0), anchor (A, 4) (t_a, x, y,
    yaw): the pose at t_a. s by the trapezoid rule, yaw(s) exactly (the integral of the piecewise-linear
    kappa), x, y stepping along the mean of each step's end headings. -> s (A, G), pose (A, G, 3), state
    (A, G, 3) (v, dv/dt, yaw rate)."""
    dt = t[1] - t[0]
    i0 = int(round(-t[0] / dt))
    A = len(v)
    ds = (v[:, 1:] + v[:, :-1]) * (dt / 2)                                 # (A, G-1)
    s = np.concatenate([np.zeros((A, 1)), np.cumsum(ds, 1)], 1)
    s -= s[:, i0:i0 + 1]
    yaw, k_grid = np.zeros_like(s), np.zeros_like(s)
    x, y = s - s[:, :1], np.zeros_like(s)                               # straight movers: along +x
    for a in range(A):
        if np.any(np.asarray(k_knots[a]) != 0):
            yaw[a], k_grid[a] = _kappa_integral(s[a], s_knots[a], k_knots[a])
            yaw_mid = (yaw[a, 1:] + yaw[a, :-1]) / 2
            x[a, 1:] = np.cumsum(ds[a] * np.cos(yaw_mid))
            y[a, 1:] = np.cumsum(ds[a] * np.sin(yaw_mid))
    # rebase: the pose at the anchor time is the anchor pose
    f = (anchor[:, 0] - t[0]) / dt
    j = np.clip(np.floor(f).astype(int), 0, len(t) - 2)
    w = f - j
    r = np.arange(A)
    ax, ay, ayaw = ((1 - w) * q[r, j] + w * q[r, j + 1] for q in (x, y, yaw))
    rot = anchor[:, 3] - ayaw
    c, sn = np.cos(rot)[:, None], np.sin(rot)[:, None]
    dx, dy = x - ax[:, None], y - ay[:, None]
    pose = np.stack([anchor[:, 1:2] + c * dx - sn * dy, anchor[:, 2:3] + sn * dx + c * dy, yaw + rot[:, None]], -1)
    acc_mid = np.diff(v, axis=1) / dt
    acc = np.concatenate([acc_mid[:, :1], (acc_mid[:, 1:] + acc_mid[:, :-1]) / 2, acc_mid[:, -1:]], 1)
    return s, pose, np.stack([v, acc, k_grid * v], -1)


def _kappa_integral(s, sk, kk):
    """The integral from sk[0] to s (1-D array) of kappa = interp(s; sk, kk) (piecewise linear, constant beyond
    the knots), exactly, and kappa(s). -> (integral, kappa), each like s."""
    sk, kk = np.asarray(sk, float), np.asarray(kk, float)
    if len(sk) == 1:
        return kk[0] * (s - sk[0]), np.full_like(s, kk[0])
    h = sk[1:] - sk[:-1]
    area = np.concatenate([[0.0], np.cumsum((kk[1:] + kk[:-1]) / 2 * h)])
    slope = np.concatenate([np.divide(kk[1:] - kk[:-1], h, out=np.zeros_like(h), where=h > 0), [0.0]])
    i = np.searchsorted(sk, s, side="right") - 1
    before = i < 0
    i[before] = 0
    d = s - sk[i]
    m = np.where(before, 0.0, slope[i])                                   # constant beyond the knots
    return area[i] + kk[i] * d + m * d * d / 2, kk[i] + m * d


def n_segments(t_hi, t_lo=T_LO):
    """Speed segments (each >= 1 s) that cover [t_lo, t_hi]."""
    return max(N_SEGMENTS, int(math.ceil(t_hi - t_lo)))


def speed_knots(rng, v0, v_max, a_acc, a_brake, p, dur, n=N_SEGMENTS, t_lo=T_LO):
    """Draw piecewise-linear speed profiles for A movers at once: v0, v_max, a_acc, a_brake (A,), p (A, 4)
    segment probabilities (SEGMENTS), dur (A, 2) duration ranges. Each of n segments from t_lo is cruise (v
    held), accelerate (towards a speed in (v, v_max]), brake (towards one in [0, v)) at 40-100% of the
    class's rate, or stop (brake to 0, hold 1-3 s). -> t, v (A, 2 n + 1) knots."""
    A = len(v0)
    kind = (rng.random((A, n))[..., None] > np.cumsum(p, 1)[:, None, :-1]).sum(-1)   # (A, n)
    d = dur[:, :1] + rng.random((A, n)) * (dur[:, 1:] - dur[:, :1])
    frac, rate, hold = rng.random((A, n)), rng.uniform(0.4, 1.0, (A, n)), rng.uniform(1.0, 3.0, (A, n))
    tc, vc = np.full(A, float(t_lo)), np.minimum(np.asarray(v0, float), v_max)
    ts, vs = [tc], [vc]
    up, down, stop = kind == 1, kind == 2, kind == 3
    for j in range(n):
        target = np.where(up[:, j], vc + frac[:, j] * (v_max - vc), np.where(down[:, j], frac[:, j] * vc, vc))
        a = rate[:, j] * np.where(up[:, j], a_acc, a_brake)
        step = a * d[:, j]
        v_end = vc + np.clip(target - vc, -step, step)
        st = stop[:, j]
        t_stop = tc + vc / a + 1e-3
        t_mid = np.where(st, t_stop, tc + d[:, j] / 2)
        v_mid = np.where(st, 0.0, (vc + v_end) / 2)
        t_end = np.where(st, t_stop + hold[:, j], tc + d[:, j])
        v_end = np.where(st, 0.0, v_end)
        ts += [t_mid, t_end]
        vs += [v_mid, v_end]
        tc, vc = t_end, v_end
    return np.stack(ts, 1), np.stack(vs, 1)


def _eval_knots(t, kt, kv):
    """Piecewise-linear functions (A, K knots) at grid times t (G,) -> (A, G)."""
    return np.stack([np.interp(t, a, b) for a, b in zip(kt, kv)])


def _cap(t, v_t, t0, t1, brake, up):
    """Speed caps (A, G) of Profile (vectorised over movers; v_t = inf: none)."""
    with np.errstate(invalid="ignore"):
        c = (v_t[:, None] + brake[:, None] * np.maximum(t0[:, None] - t, 0)
             + up[:, None] * np.maximum(t - t1[:, None], 0))
    return np.where(np.isfinite(v_t)[:, None], c, np.inf)


def lane_change_knots(s0, length, delta):
    """kappa(s) knots (6,) of a lane change starting at arc length s0, about `length` m long (rounded to
    0.5 m), ending `delta` m to the left (negative: right) of the start lane, heading unchanged: a doublet
    +K / -K with ramps, K set so that the lateral offset (integrated on a fine grid, sin included) is delta."""
    length = round(2 * float(length)) / 2
    r = min(4.0, length / 6)
    ks = np.array([0.0, r, length / 2 - r, length / 2 + r, length - r, length])
    return s0 + ks, _doublet_k(length, round(float(delta), 3)) * np.array([0.0, 1.0, 1.0, -1.0, -1.0, 0.0])


@functools.lru_cache(maxsize=4096)
def _doublet_k(length, delta):
    r = min(4.0, length / 6)
    ks = np.array([0.0, r, length / 2 - r, length / 2 + r, length - r, length])
    unit = np.array([0.0, 1.0, 1.0, -1.0, -1.0, 0.0])
    K = 4 * delta / length ** 2
    s = np.linspace(0, length, 801)
    for _ in range(3):
        yaw = _cumtrapz(K * np.interp(s, ks, unit), s)
        lat = _cumtrapz(np.sin(yaw), s)[-1]
        K *= delta / lat if lat else 1.0
    return float(K)


def turn_knots(s0, radius, side, ramp=1.0):
    """kappa(s) knots (4,) of a 90 degree turn (side +1 left, -1 right) of radius `radius` starting at arc
    length s0, with linear ramps over 2 ramp m at both ends (the heading change is exactly side pi / 2)."""
    L = math.pi * radius / 2 + 2 * ramp
    return s0 + np.array([0.0, 2 * ramp, L - 2 * ramp, L]), side / radius * np.array([0.0, 1.0, 1.0, 0.0])


@functools.lru_cache(maxsize=None)
def turn_offset(radius, side, ramp=1.0):
    """(along, left, length): where a turn_knots turn started at the origin heading +x ends, and its arc
    length (integrated on a fine grid)."""
    ks, kk = turn_knots(0.0, radius, side, ramp)
    s = np.linspace(0, ks[-1], 4001)
    yaw = _cumtrapz(np.interp(s, ks, kk), s)
    return float(_cumtrapz(np.cos(yaw), s)[-1]), float(_cumtrapz(np.sin(yaw), s)[-1]), float(ks[-1])


def _cumtrapz(f, s):
    return np.concatenate([[0.0], np.cumsum((f[1:] + f[:-1]) / 2 * np.diff(s))])


# ----------------------------------------------------------------------------- geometry
def wrap_angle(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def pose_matrix(pose):
    """(..., 3) planar poses (x, y, yaw) -> (..., 4, 4) float64 frame_to_world transforms."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    m = np.zeros(pose.shape[:-1] + (4, 4))
    m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1] = c, -s, s, c
    m[..., 0, 3], m[..., 1, 3], m[..., 2, 2], m[..., 3, 3] = pose[..., 0], pose[..., 1], 1, 1
    return m


def box_corners_xy(center, half, yaw):
    """Footprint corners (K, 4, 2) of boxes center (K, >=2), half extents (K, >=2), yaw (K,)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    lx = np.array([1, 1, -1, -1]) * half[:, :1]  # (K, 4)
    ly = np.array([1, -1, -1, 1]) * half[:, 1:2]
    return np.stack([center[:, :1] + c * lx - s * ly, center[:, 1:2] + s * lx + c * ly], -1)


def _pairwise_overlap(cen, yaw, half, chunk=10):
    """Do rectangles overlap at any time? cen (N, T, 2), yaw (N, T), half extents (N, 2)
    -> (N, N) bool, symmetric. Each rectangle's axis-aligned bounding box prunes: pairs whose boxes' sweeps
    never meet are dropped (over all times, then per chunk of `chunk` times; static pairs are tested at one
    time), then the boxes at each time, then the separating-axis test on what is left. Dot products over
    x, y are written out (numpy's reduction over an axis of length 2 is slow)."""
    n, T = cen.shape[:2]
    cos, sin = np.cos(yaw), np.sin(yaw)
    c, s = np.abs(cos), np.abs(sin)
    ext = np.stack([c * half[:, :1] + s * half[:, 1:], s * half[:, :1] + c * half[:, 1:]], -1)   # (N, T, 2)
    lo, hi = (cen - ext).min(1), (cen + ext).max(1)                      # (N, 2) swept boxes
    iu, ju = np.triu_indices(n, 1)
    near = (lo[iu, 0] <= hi[ju, 0]) & (lo[ju, 0] <= hi[iu, 0]) & (lo[iu, 1] <= hi[ju, 1]) & (lo[ju, 1] <= hi[iu, 1])
    iu, ju = iu[near], ju[near]
    still = (cen == cen[:, :1]).all((1, 2)) & (yaw == yaw[:, :1]).all(1)   # static: one time is enough
    both = still[iu] & still[ju]
    i_s, j_s = iu[both], ju[both]
    iu, ju = iu[~both], ju[~both]
    nc = -(-T // chunk)
    pad = lambda q: np.concatenate([q, np.repeat(q[:, -1:], nc * chunk - T, 1)], 1).reshape(n, nc, chunk, 2)  # noqa
    clo, chi = pad(cen - ext).min(2), pad(cen + ext).max(2)                # (N, C, 2)
    meet = ((clo[iu, :, 0] <= chi[ju, :, 0]) & (clo[ju, :, 0] <= chi[iu, :, 0]) &
            (clo[iu, :, 1] <= chi[ju, :, 1]) & (clo[ju, :, 1] <= chi[iu, :, 1]))   # (Q, C)
    q, cidx = np.nonzero(meet)
    t = (cidx[:, None] * chunk + np.arange(chunk)).ravel()
    q = np.repeat(q, chunk)
    valid = t < T
    q, t = q[valid], t[valid]
    i, j = np.concatenate([iu[q], i_s]), np.concatenate([ju[q], j_s])
    t = np.concatenate([t, np.zeros(len(i_s), t.dtype)])
    dx, dy = cen[i, t, 0] - cen[j, t, 0], cen[i, t, 1] - cen[j, t, 1]
    close = (np.abs(dx) <= ext[i, t, 0] + ext[j, t, 0]) & (np.abs(dy) <= ext[i, t, 1] + ext[j, t, 1])
    i, j, t, ddx, ddy = i[close], j[close], t[close], dx[close], dy[close]
    axes = []                                                             # the 4 box axes (cos, sin)
    for k in (i, j):
        ck, sk = cos[k, t], sin[k, t]
        axes += [(ck, sk), (-sk, ck)]
    (i0x, i0y), (i1x, i1y), (j0x, j0y), (j1x, j1y) = axes
    separated = np.zeros(len(i), bool)
    for ux, uy in axes:
        r_i = half[i, 0] * np.abs(i0x * ux + i0y * uy) + half[i, 1] * np.abs(i1x * ux + i1y * uy)
        r_j = half[j, 0] * np.abs(j0x * ux + j0y * uy) + half[j, 1] * np.abs(j1x * ux + j1y * uy)
        separated |= np.abs(ddx * ux + ddy * uy) > r_i + r_j
    clash = np.zeros((n, n), bool)
    clash[i[~separated], j[~separated]] = True
    return clash | clash.T


# ----------------------------------------------------------------------------- world
@dataclass
class World:
    """One scene in the world frame. Objects: structures first (label -1), then agents (label = CLASSES
    index); the object index is the agent's instance id for the whole scene. Trajectories on the grid
    t0 + dt k (linear in between): traj (K, G, 3) x, y, yaw (unwrapped), vel_grid (K, G, 2) world velocity.
    parked (K,): a vehicle that never moves (a still vehicle in traffic is "stopped")."""
    ego_t: np.ndarray = field(repr=False)           # (E,) grid times of the ego, s
    ego_grid: np.ndarray = field(repr=False)        # (E, 3) ego pose x, y, yaw in the world at ego_t
    ego_state_grid: np.ndarray = field(repr=False)  # (E, 3) speed, dv/dt, yaw rate at ego_t
    knots: Profile = field(repr=False)              # the ego's controls
    label: np.ndarray = field(repr=False)           # (K,) int64
    half: np.ndarray = field(repr=False)            # (K, 3) half extents (l, w, h) / 2
    color: np.ndarray = field(repr=False)           # (K, 3) rgb in [0, 1]
    rcs: np.ndarray = field(repr=False)             # (K,) mean rcs, dBsm
    traj: np.ndarray = field(repr=False)            # (K, G, 3)
    vel_grid: np.ndarray = field(repr=False)        # (K, G, 2)
    t0: float = T_LO
    dt: float = DT
    parked: np.ndarray = field(default=None, repr=False)   # (K,) bool
    map: Map = field(default=None, repr=False)

    def __post_init__(self):
        if self.parked is None:
            self.parked = np.zeros(len(self.label), bool)
        if self.map is None:
            self.map = build_map()

    @property
    def t_hi(self):
        return min(self.ego_t[-1], self.t0 + self.dt * (self.traj.shape[1] - 1))

    def _check(self, name, t):
        t = np.asarray(t, np.float64)
        if t.size and (t.min() < self.ego_t[0] - 1e-9 or t.max() > self.t_hi + 1e-9):
            raise ValueError(f"{name}: t in [{self.ego_t[0]}, {self.t_hi}] s expected, got {t.min()}..{t.max()}")
        return t

    def ego_pose(self, t):
        """Ego pose (..., 3) x, y, yaw in the world at times t (s), linear between grid steps."""
        t = self._check("ego_pose", t)
        return np.stack([np.interp(t, self.ego_t, self.ego_grid[:, k]) for k in range(3)], -1)

    def ego_state(self, t):
        """c_t of Eq. (3) at times t: (..., 5) (vx, vy, ax, ay, yaw_rate) in the ego's own frame
        (no side slip: vy = 0; ax = dv/dt; ay = v * yaw_rate, the centripetal acceleration)."""
        t = self._check("ego_state", t)
        v, a, w = (np.interp(t, self.ego_t, self.ego_state_grid[:, k]) for k in range(3))
        return np.stack([v, np.zeros_like(v), a, v * w, w], -1)

    def _at(self, q, t):
        t = float(self._check("boxes_at", t))
        f = (t - self.t0) / self.dt
        j = min(max(int(math.floor(f)), 0), q.shape[1] - 2)
        w = f - j
        return q[:, j] * (1 - w) + q[:, j + 1] * w

    def poses_at(self, times):
        """Poses (K, T, 3) x, y, yaw of every object at the times (T,) (vectorised boxes_at)."""
        times = self._check("poses_at", times).reshape(-1)
        f = (times - self.t0) / self.dt
        j = np.clip(np.floor(f).astype(int), 0, self.traj.shape[1] - 2)
        w = (f - j)[None, :, None]
        return self.traj[:, j] * (1 - w) + self.traj[:, j + 1] * w

    def boxes_at(self, t):
        """Box centres (K, 3) and yaws (K,) (the heading) in the world at time t."""
        p = self._at(self.traj, t)
        return np.concatenate([p[:, :2], self.half[:, 2:]], 1), p[:, 2]

    def velocity_at(self, t):
        """World velocities (K, 2) at time t, m/s."""
        return self._at(self.vel_grid, t)

    def boxes_in_ego(self, t):
        """center (K, 3), yaw (K,), velocity (K, 2) in the ego frame at time t."""
        ex, ey, eyaw = self.ego_pose(t)
        cen, yaw = self.boxes_at(t)
        c, s = math.cos(eyaw), math.sin(eyaw)
        rot = np.array([[c, s], [-s, c]])                                # world -> ego
        xy = (cen[:, :2] - (ex, ey)) @ rot.T
        return np.concatenate([xy, cen[:, 2:]], 1), wrap_angle(yaw - eyaw), self.velocity_at(t) @ rot.T

    def attributes_at(self, t, moving_speed=0.1):
        """Attribute index (ATTRIBUTE_NAMES) of every object at time t (structures -1)."""
        return agent_attributes(self.label, self.velocity_at(t), moving_speed, self.parked)

    @property
    def yaw(self):
        """Headings (K,) at t = 0 (keyframe 0); boxes_at(t) gives them at any time."""
        return self.boxes_at(0.0)[1]

    @property
    def vel(self):
        """World velocities (K, 2) at t = 0 (keyframe 0); velocity_at(t) gives them at any time."""
        return self.velocity_at(0.0)


def agent_attributes(label, vel, moving_speed=0.1, parked=None):
    """Attribute index (ATTRIBUTE_NAMES) of agents label (K,) CLASSES index, world velocity (K, 2): a vehicle
    is moving above moving_speed m/s, else parked if `parked` (K,) says so (default: every still vehicle)
    and stopped if not; a pedestrian moving, else standing; a cyclist always has its rider. -1 for
    structures (label -1)."""
    label = np.asarray(label)
    moving = np.hypot(vel[:, 0], vel[:, 1]) > moving_speed
    parked = np.ones(len(label), bool) if parked is None else np.asarray(parked, bool)
    still = np.where(parked, ATTRIBUTE_NAMES.index("vehicle.parked"), ATTRIBUTE_NAMES.index("vehicle.stopped"))
    out = np.select([label < 0, label <= 1, label == 2],
                    [-1, np.where(moving, ATTRIBUTE_NAMES.index("vehicle.moving"), still),
                     np.where(moving, ATTRIBUTE_NAMES.index("pedestrian.moving"),
                              ATTRIBUTE_NAMES.index("pedestrian.standing"))],
                    ATTRIBUTE_NAMES.index("cycle.with_rider"))
    return out.astype(np.int64).reshape(len(label))


def static_world(ego, label, pos, half, yaw, color=None, rcs=None, vel=None, parked=None, map=None, t_hi=12.0):
    """A World from an ego Profile and objects moving at constant world velocity `vel` (K, 2) (default still)
    from pos (K, 2) at t = 0 with heading yaw (K,): for tests and figures."""
    et, eg, es = integrate_profile(ego, t_hi)
    t = grid(T_LO, t_hi, DT)
    n = len(label)
    vel = np.zeros((n, 2)) if vel is None else np.asarray(vel, float)
    shapes = {"pos": (np.shape(pos), (n, 2)), "half": (np.shape(half), (n, 3)), "yaw": (np.shape(yaw), (n,)),
              "vel": (vel.shape, (n, 2))}
    for name, (got, want) in shapes.items():
        if tuple(got) != want:
            raise ValueError(f"static_world: {name} expected shape {want} for {n} objects, got {tuple(got)}")
    xy = np.asarray(pos, float)[:, None] + vel[:, None] * t[:, None]
    traj = np.concatenate([xy, np.repeat(np.asarray(yaw, float)[:, None, None], len(t), 1)], -1)
    return World(ego_t=et, ego_grid=eg, ego_state_grid=es, knots=ego, label=np.asarray(label, np.int64),
                 half=np.asarray(half, float), color=np.full((n, 3), 0.5) if color is None else color,
                 rcs=np.full(n, 8.0) if rcs is None else rcs, traj=traj, vel_grid=np.repeat(vel[:, None], len(t), 1),
                 parked=parked, map=map)


# ----------------------------------------------------------------------------- scene sampling
def _limits(rng, kinds):
    """Per-mover limits for LIMITS kinds (A,) -> v_max (drawn in the class's range), a_acc, a_brake (A,),
    p (A, 4), dur (A, 2)."""
    get = lambda key: np.array([LIMITS[k][key] for k in kinds], float)      # noqa: E731
    vm = get("v_max")
    return vm[:, 0] + rng.random(len(kinds)) * (vm[:, 1] - vm[:, 0]), get("a_acc"), get("a_brake"), get("p"), get("dur")


def _s_of(t, v):
    """Arc lengths (A, G) of speeds v (A, G) on the grid t (trapezoid), 0 at t = 0."""
    s = np.concatenate([np.zeros((len(v), 1)), np.cumsum((v[:, 1:] + v[:, :-1]) * ((t[1] - t[0]) / 2), 1)], 1)
    return s - s[:, [int(round(-t[0] / (t[1] - t[0])))]]


def _hold_until_arc(t, v_free, v_t, t0, brake, up, arc):
    """The end t1 (A,) of speed caps that hold v <= v_t from t0 until the mover has covered `arc` m more
    (inf if it never does on the grid), given its uncapped speeds v_free (A, G)."""
    held = np.minimum(v_free, _cap(t, v_t, t0, np.full(len(v_t), np.inf), brake, up))
    s = _s_of(t, held)
    s0 = np.array([np.interp(a, t, b) for a, b in zip(t0, s)])
    reach = s >= (s0 + arc)[:, None]
    return np.where(reach.any(1), t[np.argmax(reach, 1)], np.inf)


def _other_lane(y):
    """The other lane of the same direction (inner <-> outer)."""
    return math.copysign(1.75 if abs(y) > LANE_W else 5.25, y)


def _ego(rng, cfg, t_last, t_hi):
    """The ego's Profile (at t = 0 at x = 0 in a lane of its side, heading +x) and the junction it turns at,
    (xj, side), or None. A turn (in junction_p * ego_turn_p of the scenes; right from the near lane with
    radius R_RIGHT, left from the inner lane with R_LEFT, at a random time of the scene) places the junction
    where the ego's path meets it; a lane change (35%) switches lanes, before a turn into the turn's lane."""
    lane = float(rng.choice([-5.25, -1.75]))
    v0 = rng.uniform(2, 13) * (rng.random() > 0.05)                      # 5% start at rest
    v_max, a_acc, a_brake, p, dur = _limits(rng, ["ego"])
    kt, kv = speed_knots(rng, np.array([v0]), v_max, a_acc, a_brake, p, dur, n_segments(t_hi))
    turn = rng.random() < cfg.junction_p * cfg.ego_turn_p
    side = float(rng.choice([-1.0, 1.0]))
    R = R_RIGHT if side < 0 else R_LEFT
    t_turn = rng.uniform(1.0, max(1.5, t_last - 2.0))
    v_t, brake, up = min(rng.uniform(2.5, 5.0), math.sqrt(A_LAT * R)), rng.uniform(2.0, 3.0), rng.uniform(1.5, 2.5)
    lc, t_lc = rng.random() < 0.35, rng.uniform(0.0, t_last)
    t = grid(T_LO, t_hi, EGO_DT)
    prof = Profile(t=tuple(map(float, kt[0])), v=tuple(map(float, kv[0])), smooth=EGO_SMOOTH)
    if turn:
        arc = turn_offset(R, side)[2]
        args = [np.array([q]) for q in (v_t, t_turn, brake, up, arc + 0.5)]   # + 0.5 m: the smoothing's reach
        t1 = float(_hold_until_arc(t, speed_grid(prof, T_LO, t_hi, EGO_DT)[None], *args)[0])
        prof = Profile(t=prof.t, v=prof.v, cap_v=float(v_t), cap_t0=float(t_turn), cap_t1=t1, cap_brake=float(brake),
                       cap_up=float(up), smooth=EGO_SMOOTH)
    v = speed_grid(prof, T_LO, t_hi, EGO_DT)
    s = _s_of(t, v[None])[0]
    s_turn = float(np.interp(t_turn, t, s))
    want = -5.25 if side < 0 else -1.75
    ks, kk, shorten = [], [], 0.0
    if lc:
        s0 = float(np.interp(t_lc, t, s))
        L = _lane_change_length(s, v, s0)
        if turn:
            s0 = min(s0, s_turn - L - 3)
            L = _lane_change_length(s, v, s0)
            s0 = min(s0, s_turn - L - 3)
        if s0 >= 0:
            if turn:
                lane = _other_lane(want)
            a, b = lane_change_knots(s0, L, (want if turn else _other_lane(lane)) - lane)
            ks, kk, shorten = [a], [b], _lc_shortening(a, b)
        elif turn:
            lane = want
    elif turn:
        lane = want
    junction = None
    if turn:
        a, b = turn_knots(s_turn, R, side)
        ks, kk = ks + [a], kk + [b]
        x_end = s_turn - shorten + turn_offset(R, side)[0]                 # straight along +x before the turn
        junction = (float(x_end + 1.75 if side < 0 else x_end - 1.75), side)   # right: lane x = xj - 1.75; left: + 1.75
    ks = tuple(map(float, np.concatenate(ks))) if ks else (0.0,)
    kk = tuple(map(float, np.concatenate(kk))) if kk else (0.0,)
    return Profile(t=prof.t, v=prof.v, s=ks, k=kk, cap_v=prof.cap_v, cap_t0=prof.cap_t0, cap_t1=prof.cap_t1,
                   cap_brake=prof.cap_brake, cap_up=prof.cap_up, anchor=(0.0, 0.0, float(lane), 0.0),
                   smooth=EGO_SMOOTH), junction


def _lane_change_length(s, v, s0):
    """A lane change's length from s0: 3 s at the top speed v (G,) of the mover over [s0, s0 + 45 m] of its
    arc lengths s (G,), within [20, 45] m (lateral acceleration about 2 m/s^2 at most)."""
    win = (s >= s0) & (s <= s0 + 45)
    return float(np.clip(3 * (v[win].max() if win.any() else v.max()), 20, 45))


def _lc_shortening(ks, kk):
    """How much less a lane change advances along its road than its arc length (integrated finely)."""
    s = np.linspace(ks[0], ks[-1], 801)
    yaw = _cumtrapz(np.interp(s, ks, kk), s)
    return float((s[-1] - s[0]) - _cumtrapz(np.cos(yaw), s)[-1])


def make_world(cfg, rng):
    """Sample a scene: the ego's motion, the map around it, structures and agents; drop candidates that
    would overlap the ego, a structure or an earlier object (with 0.3 m clearance; greedy rejection) at any
    sensor time of the samples (every keyframe and radar sweep) or of the 0.1 s grid over the sensor span
    [-1 s, last keyframe + 0.25 s]."""
    t_last = (cfg.n_keyframes - 1) * cfg.frame_dt
    t_hi = t_last + 1.0
    ego, ego_turn = _ego(rng, cfg, t_last, t_hi)
    et, eg, es = integrate_profile(ego, t_hi)
    x_span = (float(eg[:, 0].min()), float(eg[:, 0].max()))
    if ego_turn is not None:
        xj, side = ego_turn
        branches = (side,) if rng.random() < 0.5 else (-1, 1)
    elif rng.random() < cfg.junction_p * (1 - cfg.ego_turn_p) / (1 - cfg.junction_p * cfg.ego_turn_p):
        xj = rng.uniform(10.0, max(30.0, x_span[1] + 30))
        branches = ((-1,), (1,), (-1, 1))[rng.choice(3, p=[0.35, 0.35, 0.3])]
    else:
        xj, branches = None, ()
    mids = []
    xc = rng.uniform(-10, x_span[1] + 40)
    if rng.random() < 0.5 and (xj is None or abs(xc - xj) > 20):
        mids.append(xc)
    mp = build_map(None if xj is None else (xj, branches), mids)
    t = grid(T_LO, t_hi, DT)
    ego_xy = np.stack([np.interp(t, et, eg[:, k]) for k in range(3)], -1)        # (G, 3) on the agents' grid
    y_reach = float(np.abs(ego_xy[:, 1]).max())
    roi = (x_span[0] - 50, x_span[1] + 60)
    scale = (roi[1] - roi[0] + max(0.0, y_reach - KERB_Y)) / 100.0            # road length of the scene / 100 m
    n_s = int(round(rng.integers(cfg.n_structures[0], cfg.n_structures[1] + 1) * scale))
    n_a = int(round(rng.integers(cfg.n_agents[0], cfg.n_agents[1] + 1) * scale))
    s_pos, s_size, s_yaw, s_col, s_rcs = _structures(rng, n_s + n_s // 2 + 3, roi, mp, y_reach)
    ag = _agents(rng, 2 * n_a + 3, t, t_last, ego_xy, roi, mp)
    ns = len(s_pos)
    # the times checked: the grid over the sensor span and every sensor time of the samples (keyframes, sweeps)
    sensed = (np.arange(cfg.n_keyframes)[:, None] * cfg.frame_dt - np.arange(cfg.n_sweeps) * cfg.sweep_dt).ravel()
    span = t[(t >= -1.0 - 1e-9) & (t <= t_last + 0.25 + 1e-9)]
    times = np.unique(np.concatenate([span, sensed[sensed >= t[0]]]))
    T = len(times)
    f = (times - t[0]) / DT
    j = np.clip(np.floor(f).astype(int), 0, len(t) - 2)
    w = (f - j)[None, :, None]
    ag_at = ag["traj"][:, j] * (1 - w) + ag["traj"][:, j + 1] * w             # (A, T, 3)
    ego_at = np.stack([np.interp(times, et, eg[:, k]) for k in range(3)], -1)
    cen = np.concatenate([ego_at[None, :, :2], np.repeat(s_pos[:, None], T, 1), ag_at[..., :2]])
    yaws = np.concatenate([ego_at[None, :, 2], np.repeat(s_yaw[:, None], T, 1), ag_at[..., 2]])
    half = np.concatenate([EGO_HALF[None], s_size[:, :2] / 2, ag["size"][:, :2] / 2]) + 0.3   # 0.3 m clearance
    clash = _pairwise_overlap(cen, yaws, half)
    keep, quota = [0], {0: n_s, 1: n_a}                                   # index 0 = the ego
    for j in range(1, len(cen)):
        group = int(j > ns)
        if quota[group] and not clash[j, keep].any():
            keep.append(j)
            quota[group] -= 1
    k = np.array(keep[1:], dtype=np.int64) - 1
    ks, ka = k[k < ns], k[k >= ns] - ns
    G = len(t)
    s_traj = np.concatenate([np.repeat(s_pos[ks, None], G, 1), np.repeat(s_yaw[ks, None, None], G, 1)], -1)
    return World(ego_t=et, ego_grid=eg, ego_state_grid=es, knots=ego,
                 label=np.concatenate([np.full(len(ks), -1), ag["label"][ka]]).astype(np.int64),
                 half=np.concatenate([s_size[ks], ag["size"][ka]]) / 2,
                 color=np.concatenate([s_col[ks], ag["color"][ka]]),
                 rcs=np.concatenate([s_rcs[ks], RCS[ag["label"][ka]]]),
                 traj=np.concatenate([s_traj, ag["traj"][ka]]),
                 vel_grid=np.concatenate([np.zeros((len(ks), G, 2)), ag["vel"][ka]]), t0=T_LO, dt=DT,
                 parked=np.concatenate([np.zeros(len(ks), bool), ag["parked"][ka]]), map=mp)


def _structures(rng, n, roi, mp, y_reach):
    """n candidate structures: 25% thin poles at the kerb (|y| ~ 9.3), else buildings / walls beyond the
    sidewalks (|y| in [12.5, 22]) over the road of interest roi (x0, x1), and along the side roads (35% when
    there is a junction); none in a side road's corridor. -> pos (n, 2), size (n, 3) l/w/h, yaw (n,),
    color (n, 3), rcs (n,)."""
    pole = rng.random(n) < 0.25
    size = np.stack([rng.uniform(3, 10, n), rng.uniform(3, 8, n), rng.uniform(3, 8, n)], 1)
    size[pole] = np.stack([np.full(n, 0.3), np.full(n, 0.3), rng.uniform(4, 6, n)], 1)[pole]
    y = np.where(pole, rng.uniform(9.2, 9.4, n), BUILD_Y + size[:, 1] / 2 + rng.random(n) * (9.5 - size[:, 1]))
    pos = np.stack([rng.uniform(*roi, n), rng.choice([-1.0, 1.0], n) * y], 1)
    yaw = np.where(pole, 0.0, rng.uniform(-0.1, 0.1, n))
    along, b = rng.random(n) < 0.35, rng.choice([-1.0, 1.0], n)
    across, off, ys = rng.choice([-1.0, 1.0], n), rng.random(n) * 8, rng.random(n)
    if mp.junction is not None:
        xj, br = mp.junction
        b = np.array(br, float)[rng.integers(len(br), size=n)]
        along &= ~pole
        y_lo = BUILD_Y + size[:, 0] / 2 + 0.5
        y_b = b * (y_lo + ys * (max(60.0, y_reach + 50) - y_lo))
        pos[along] = np.stack([xj + across * (SIDE_WALK + 1.0 + size[:, 1] / 2 + off), y_b], 1)[along]
        yaw[along] = (np.pi / 2 + yaw)[along]
        ext = np.hypot(size[:, 0], size[:, 1]) / 2 + SIDE_WALK + 0.5       # main-road objects clear of the corridor
        hit = ~along & np.isin(np.sign(pos[:, 1]), br) & (np.abs(pos[:, 0] - xj) < ext)
        pos[hit, 0] = xj + np.where(pos[hit, 0] >= xj, 1.0, -1.0) * ext[hit]
    color = np.array(STRUCT_PALETTE)[rng.integers(len(STRUCT_PALETTE), size=n)] * rng.uniform(0.85, 1.1, (n, 1))
    return pos, size, yaw, color, np.where(pole, 3.0, 12.0)


# candidate agents' categories and their shares
CATEGORIES = ("parked", "traffic", "side road", "cyclist", "crossing", "walker")
CATEGORY_P = (0.14, 0.42, 0.1, 0.07, 0.13, 0.14)


def _agents(rng, n, t, t_last, ego_xy, roi, mp):
    """n candidate agents (CATEGORIES) with their trajectories on the grid t: parked cars in the parking
    strips (clear of the junction mouth and the crossings); main-road traffic in the 4 lanes (each vehicle
    keeps an offset of N(0, 0.12 m), within 0.25 m, from its lane's centre; 30% of it
    changing lanes; with a junction 30% turning into a side road, right from the near lane, left from the
    inner one); side-road traffic turning onto the main road; cyclists at the kerb side of the near lane;
    pedestrians crossing at a crossing (waiting at the kerb, then across, then along the far sidewalk) or
    walking a sidewalk. Traffic, cyclists and walkers are placed so that each is within [-40, 55] m of the
    ego (along the main road) at a random time of the scene; turns happen at a random time in [-1 s, last
    keyframe + 1 s]. -> dict of label, size, color, parked, traj (n', G, 3), vel (n', G, 2)."""
    junction = mp.junction
    p = np.array(CATEGORY_P)
    if junction is None:
        p[1], p[2] = p[1] + p[2], 0.0
    if not mp.crossing:
        p[5], p[4] = p[5] + p[4], 0.0
    cat = rng.choice(len(p), n, p=p / p.sum())
    truck = rng.random(n) < 0.2
    label = np.select([cat == 0, cat <= 2, cat == 3], [0, np.where(truck, 1, 0), 3], 2)
    kinds = np.array(CLASSES)[label]
    v0 = np.select([label == 2, label == 3], [rng.uniform(0.8, 1.8, n), rng.uniform(3, 7, n)], rng.uniform(3, 13, n))
    lane = np.array(LANES_Y)[rng.integers(4, size=n)]
    direction = np.where(lane < 0, 1.0, -1.0)                             # +x right of the centre line
    tau, delta = rng.uniform(0.0, t_last, n), rng.uniform(-40, 55, n)    # meeting the ego
    on_branch = np.abs(ego_xy[:, 1]) > KERB_Y
    main_x = np.where(on_branch, junction[0] if junction else 0.0, ego_xy[:, 0])
    x_meet = np.interp(tau, t, main_x) + delta
    # the draws of every category for every candidate, whatever the mix
    branches = np.array(junction[1] if junction else (-1, 1), float)
    b = branches[rng.integers(len(branches), size=n)]                     # the side road a turn uses
    main_turn = (cat == 1) & (rng.random(n) < 0.3) & (junction is not None)
    side_turn = rng.choice([-1.0, 1.0], n)
    turn_side = np.where(main_turn, b * direction, np.where(cat == 2, side_turn, 0.0))   # +1 left, -1 right
    radius = np.where(turn_side < 0, R_RIGHT, R_LEFT)
    t_turn, v_turn = rng.uniform(-1.0, t_last + 1.0, n), np.minimum(rng.uniform(2.5, 5.0, n), np.sqrt(A_LAT * radius))
    t_lc, lc = rng.uniform(0.0, t_last, n), (cat == 1) & ~main_turn & (rng.random(n) < 0.3)
    c_idx = rng.integers(max(1, len(mp.crossing)), size=n)
    c_go, c_pos, c_turn = rng.choice([-1.0, 1.0], n), rng.random(n), rng.choice([-1.0, 1.0], n)
    tau_c, walked = rng.uniform(-6.0, t_last, n), rng.random(n)
    w_y, w_dir = rng.choice([-1.0, 1.0], n) * rng.uniform(KERB_Y + 0.6, WALK_Y - 0.6, n), rng.choice([0.0, np.pi], n)
    x_park, y_park = rng.uniform(*roi, n), rng.choice([-PARK_Y, PARK_Y], n)
    off = np.clip(rng.normal(0.0, 0.12, n), -0.25, 0.25)                 # nobody keeps exactly to a line
    brake, up = rng.uniform(2.0, 3.0, n), rng.uniform(1.0, 2.0, n)
    # speed caps: turns slow to v_turn from t_turn over the arc; a crossing pedestrian waits until tau_c
    turning = turn_side != 0
    cross = (cat == 4) & (tau_c >= T_LO)
    v_t = np.where(turning, v_turn, np.where(cross, 0.0, np.inf))
    t0 = np.where(turning, t_turn, -np.inf)
    br_, up_ = np.where(turning, brake, 0.0), np.where(turning, up, np.where(cross, 1.0, 0.0))
    v_max, a_acc, a_brake, pk, dur = _limits(rng, kinds)
    kt, kv = speed_knots(rng, v0, v_max, a_acc, a_brake, pk, dur, n_segments(t[-1]))
    v = _eval_knots(t, kt, kv)
    t1 = np.where(cross, tau_c, np.inf)
    if turning.any():
        arc = np.array([turn_offset(r, sd)[2] for r, sd in zip(radius[turning], turn_side[turning])])
        t1[turning] = _hold_until_arc(t, v[turning], v_t[turning], t0[turning], br_[turning], up_[turning], arc)
    v = np.minimum(v, _cap(t, v_t, t0, t1, br_, up_))
    parked = cat == 0
    v[parked] = 0.0
    s = _s_of(t, v)
    s_at = lambda a, tq: float(np.interp(tq, t, s[a]))                    # noqa: E731
    anchor = np.zeros((n, 4))
    s_knots, k_knots = [(0.0,)] * n, [(0.0,)] * n
    yaw_lane = np.where(direction > 0, 0.0, np.pi)
    # parked cars (not on a crossing or in a side road's mouth), straight traffic and cyclists, walkers
    parked_bad = np.zeros(n, bool)
    for xc in mp.crossing_at:
        parked_bad |= np.abs(x_park - xc) < CROSS_W / 2 + 3.0
    if junction is not None:
        parked_bad |= (np.abs(x_park - junction[0]) < SIDE_WALK + 3.0) & np.isin(np.sign(y_park), junction[1])
    keep = ~(parked & parked_bad)
    anchor[parked] = np.stack([np.zeros(n), x_park, y_park + off, np.where(y_park < 0, 0.0, np.pi)], 1)[parked]
    straight = ((cat == 1) & ~main_turn) | (cat == 3)
    anchor[straight] = np.stack([tau, x_meet, np.where(cat == 1, lane, -6.2 * direction) + off, yaw_lane], 1)[straight]
    walk = cat == 5
    anchor[walk] = np.stack([tau, x_meet, w_y, w_dir], 1)[walk]
    for a in np.flatnonzero(lc):                                          # a lane change after the meeting
        s0 = max(s_at(a, t_lc[a]), s_at(a, tau[a]) + 1.0)
        L = _lane_change_length(s[a], v[a], s0)
        s_knots[a], k_knots[a] = lane_change_knots(s0, L, (_other_lane(lane[a]) - lane[a]) * direction[a])
    for a in np.flatnonzero(turning):                                     # turning at the junction
        xj = junction[0]
        du = turn_offset(radius[a], turn_side[a])[0]
        if cat[a] == 1:                                                   # into branch b's lane driving away
            x0 = xj + 1.75 * b[a] - direction[a] * du
            anchor[a] = (t_turn[a], x0, direction[a] * (-5.25 if turn_side[a] < 0 else -1.75) + off[a], yaw_lane[a])
        else:                                                             # out of branch b, heading -b
            after = -1.0 if (turn_side[a] < 0) == (b[a] > 0) else 1.0     # +x after the turn: the y < 0 lanes
            y_t = -after * (5.25 if turn_side[a] < 0 else 1.75)
            anchor[a] = (t_turn[a], xj - 1.75 * b[a] + off[a], y_t + b[a] * du, -b[a] * np.pi / 2)
        s_knots[a], k_knots[a] = turn_knots(s_at(a, t_turn[a]), radius[a], turn_side[a])
    for a in np.flatnonzero(cat == 4):                                    # crossing at a crossing
        lo, hi = mp.crossing[c_idx[a]].min(0), mp.crossing[c_idx[a]].max(0)
        main = hi[1] - lo[1] > hi[0] - lo[0]
        g = c_go[a]
        half_w = KERB_Y if main else SIDE_HALF                          # the road's half width
        mid = (KERB_Y + WALK_Y) / 2 if main else (SIDE_HALF + SIDE_WALK) / 2   # the far sidewalk's middle
        sd = c_turn[a] if main else math.copysign(1.0, lo[1]) * g        # on a side road: away from the main road
        length = half_w + 1.2 + mid - turn_offset(R_PED, sd, 0.5)[0]      # kerb to the turn, which ends mid-sidewalk
        if main:
            start = np.array([lo[0] + 0.6 + c_pos[a] * (hi[0] - lo[0] - 1.2), -g * (half_w + 1.2)])
            heading = g * np.pi / 2
        else:
            start = np.array([junction[0] - g * (half_w + 1.2), lo[1] + 0.6 + c_pos[a] * (hi[1] - lo[1] - 1.2)])
            heading = 0.0 if g > 0 else np.pi
        ta, done = (tau_c[a], 0.0) if cross[a] else (T_LO, walked[a] * length)   # already crossing at T_LO
        start = start + done * np.array([math.cos(heading), math.sin(heading)])
        anchor[a] = (ta, start[0], start[1], heading)
        s_knots[a], k_knots[a] = turn_knots(s_at(a, ta) + length - done, R_PED, sd, ramp=0.5)
    idx = np.flatnonzero(keep)
    _, pose, state = _integrate(t, v[idx], [s_knots[a] for a in idx], [k_knots[a] for a in idx], anchor[idx])
    vel = state[..., :1] * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], -1)
    label = label[idx]
    n = len(idx)
    size = SIZES[label] * rng.uniform(0.9, 1.1, (n, 3))
    n_col = np.array([len(q) for q in PALETTE])
    pal = np.array([q + q[:1] * (n_col.max() - len(q)) for q in PALETTE])   # (4, max colours, 3), padded
    color = pal[label, (rng.random(n) * n_col[label]).astype(int)] * rng.uniform(0.85, 1.1, (n, 1))
    return dict(label=label, size=size, color=color, parked=parked[idx], traj=pose, vel=vel, category=cat[idx])
