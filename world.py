"""The synthetic world that data.py renders: one scene's ego, structures and agents, their trajectories
(`World`), and `make_world`, which draws a scene from a numpy Generator out of its rooms:
- roads.py       the road map (`Map`, `build_map`): lanes, junctions, crossings, the ground colour;
- profiles.py    the movers' controls (`Profile`, `integrate_profile`) and the ego's profile;
- road_users.py  the agents: classes, placement, driving, attributes.

World frame: x along the main road, y left, z up, ground z = 0; time t in s, keyframe k at t = k frame_dt.
At t = 0 the ego is at (0, its lane's y) heading +x. Structures (buildings beyond the sidewalks, poles at the
kerb) stand still; nothing overlaps anything (or the ego) over the sensor span.
"""
import math
from dataclasses import dataclass, field

import numpy as np

from profiles import DT, T_LO, Profile, ego_profile, grid, integrate_profile
from road_users import RCS, agent_attributes, sample_agents
from roads import BUILD_Y, KERB_Y, SIDE_WALK, Map, build_map

STRUCT_PALETTE = [(0.55, 0.55, 0.55), (0.6, 0.45, 0.3), (0.45, 0.35, 0.28), (0.7, 0.68, 0.62)]
EGO_HALF = np.array([2.4, 1.0])         # ego footprint half extents for collision avoidance, m


# ----------------------------------------------------------------------------- geometry
def wrap_angle(a):
    """Angles a (radians, any shape) wrapped into [-pi, pi)."""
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


def pairwise_overlap(cen, yaw, half, chunk=10):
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
def make_world(cfg, rng):
    """Sample a scene: the ego's motion, the map around it, structures and agents; drop candidates that
    would overlap the ego, a structure or an earlier object (with 0.3 m clearance; greedy rejection) at any
    sensor time of the samples (every keyframe and radar sweep) or of the 0.1 s grid over the sensor span
    [-1 s, last keyframe + 0.25 s]."""
    t_last = (cfg.n_keyframes - 1) * cfg.frame_dt
    t_hi = t_last + 1.0
    ego, ego_turn = ego_profile(rng, cfg, t_last, t_hi)
    et, eg, es = integrate_profile(ego, t_hi)
    x_span = (float(eg[:, 0].min()), float(eg[:, 0].max()))
    mp = _scene_map(rng, cfg, ego_turn, x_span)
    t = grid(T_LO, t_hi, DT)
    ego_xy = np.stack([np.interp(t, et, eg[:, k]) for k in range(3)], -1)        # (G, 3) on the agents' grid
    y_reach = float(np.abs(ego_xy[:, 1]).max())
    roi = (x_span[0] - 50, x_span[1] + 60)
    scale = (roi[1] - roi[0] + max(0.0, y_reach - KERB_Y)) / 100.0            # road length of the scene / 100 m
    n_s = int(round(rng.integers(cfg.n_structures[0], cfg.n_structures[1] + 1) * scale))
    n_a = int(round(rng.integers(cfg.n_agents[0], cfg.n_agents[1] + 1) * scale))
    s_pos, s_size, s_yaw, s_col, s_rcs = _structures(rng, n_s + n_s // 2 + 3, roi, mp, y_reach)
    ag = sample_agents(rng, 2 * n_a + 3, t, t_last, ego_xy, roi, mp)
    ks, ka = _clear_of_each_other(cfg, t, et, eg, (s_pos, s_size, s_yaw), ag, n_s, n_a)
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


def _scene_map(rng, cfg, ego_turn, x_span):
    """The scene's Map: the junction the ego turns at (ego_turn (xj, side), a T or a cross), else one in
    junction_p of the scenes overall somewhere along the ego's x_span, or none; a mid-block crossing in half
    of the scenes (none within 20 m of the junction)."""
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
    return build_map(None if xj is None else (xj, branches), mids)


def _clear_of_each_other(cfg, t, et, eg, structures, ag, n_s, n_a):
    """make_world's greedy rejection: the candidate structures (pos, size, yaw) then agents (sample_agents'
    dict on the grid t), in order, each kept while its group's quota (n_s structures, n_a agents) lasts if it
    overlaps neither the ego (pose eg at times et) nor an object kept before, at any time checked ->
    indices of the kept structures, of the kept agents."""
    s_pos, s_size, s_yaw = structures
    ns, t_last = len(s_pos), (cfg.n_keyframes - 1) * cfg.frame_dt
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
    clash = pairwise_overlap(cen, yaws, half)
    keep, quota = [0], {0: n_s, 1: n_a}                                   # index 0 = the ego
    for j in range(1, len(cen)):
        group = int(j > ns)
        if quota[group] and not clash[j, keep].any():
            keep.append(j)
            quota[group] -= 1
    k = np.array(keep[1:], dtype=np.int64) - 1
    return k[k < ns], k[k >= ns] - ns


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
