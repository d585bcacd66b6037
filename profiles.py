"""The movers' controls in the synthetic world (world.py): a `Profile` per mover, its integration into a
trajectory, the knots that draw speed profiles, lane changes and turns, and the ego's own profile.

Every mover follows a `Profile`: a speed v(t), piecewise linear in time (segments of cruise, accelerate,
brake, stop-and-hold, at the class's limits; the ego's averaged over 0.4 s, so its acceleration ramps),
capped where a turn needs it (brake to the turn speed, hold it along the arc, speed up after), and a path
curvature kappa(s), piecewise linear in arc length s (lane changes: a kappa doublet over 3 s of driving,
20-45 m; 90 degree turns at the junction: right with radius 5 m from the near lane, left with 8 m from the
inner lane, 2 m ramps). Positions integrate the unicycle model (x' = v cos yaw, y' = v sin yaw, yaw' =
kappa(s) v; yaw exactly). A path depends on s only, so turns and lane changes end on the lane centres
whatever the speed. Limits (a test checks them on many scenes): cars and the ego <= 15 m/s, trucks <= 12,
cyclists <= 8, pedestrians <= 2.5 m/s; |dv/dt| <= 4 m/s^2 (cars, ego), 3 (trucks), 2.5 (cyclists), 1.5
(pedestrians); lateral acceleration <= 3 m/s^2 (turn speed <= sqrt(3 R)).

The ego starts at t = 0 at (0, its lane's y) heading +x, in one of its two lanes; in junction_p * ego_turn_p
of the scenes it turns into the side road (the junction is placed where its path meets the side road's
lane; left and right turns give UniAD's left / right commands), in 35% it changes lanes (before a turn into
the turn's lane); it never leaves the road.

Time t in s, keyframe k at t = k frame_dt; trajectories cover [T_LO, t_hi].
"""
import functools
import math
from dataclasses import dataclass

import numpy as np

from roads import R_LEFT, R_RIGHT, other_lane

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
    _, pose, state = integrate_paths(t, v, [profile.s], [profile.k], np.array([profile.anchor], float))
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
    """The trajectory grid t_lo + dt k, k = 0, 1, .. up to the first step at or past t_hi (n,)."""
    n = int(math.ceil((t_hi - t_lo) / dt - 1e-9)) + 1
    return t_lo + dt * np.arange(n)


def integrate_paths(t, v, s_knots, k_knots, anchor):
    """Unicycle integration of A movers at once on the uniform grid t (G,) (t = 0 on it): speeds v (A, G),
    curvature knots per mover (kappa(s) = interp(s; s_knots[a], k_knots[a]), s = 0 at t = 0), anchor (A, 4)
    (t_a, x, y, yaw): the pose at t_a. s by the trapezoid rule, yaw(s) exactly (the integral of the
    piecewise-linear kappa), x, y stepping along the mean of each step's end headings. -> s (A, G), pose
    (A, G, 3), state (A, G, 3) (v, dv/dt, yaw rate)."""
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


def eval_knots(t, kt, kv):
    """Piecewise-linear functions of A movers, knots kt, kv (A, K) (speed_knots'), at grid times t (G,)
    -> (A, G)."""
    return np.stack([np.interp(t, a, b) for a, b in zip(kt, kv)])


def speed_cap(t, v_t, t0, t1, brake, up):
    """Profile's speed cap, vectorised over A movers, on the grid t (G,): cap = v_t + brake max(t0 - t, 0)
    + up max(t - t1, 0), each argument (A,); a mover with v_t = inf has none (inf) -> (A, G)."""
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


# ----------------------------------------------------------------------------- drawing movers
def draw_limits(rng, kinds):
    """Per-mover limits for LIMITS kinds (A,) -> v_max (drawn in the class's range), a_acc, a_brake (A,),
    p (A, 4), dur (A, 2)."""
    get = lambda key: np.array([LIMITS[k][key] for k in kinds], float)      # noqa: E731
    vm = get("v_max")
    return vm[:, 0] + rng.random(len(kinds)) * (vm[:, 1] - vm[:, 0]), get("a_acc"), get("a_brake"), get("p"), get("dur")


def arc_lengths(t, v):
    """Arc lengths (A, G) of speeds v (A, G) on the grid t (trapezoid), 0 at t = 0."""
    s = np.concatenate([np.zeros((len(v), 1)), np.cumsum((v[:, 1:] + v[:, :-1]) * ((t[1] - t[0]) / 2), 1)], 1)
    return s - s[:, [int(round(-t[0] / (t[1] - t[0])))]]


def hold_until_arc(t, v_free, v_t, t0, brake, up, arc):
    """The end t1 (A,) of speed caps that hold v <= v_t from t0 until the mover has covered `arc` m more
    (inf if it never does on the grid), given its uncapped speeds v_free (A, G)."""
    held = np.minimum(v_free, speed_cap(t, v_t, t0, np.full(len(v_t), np.inf), brake, up))
    s = arc_lengths(t, held)
    s0 = np.array([np.interp(a, t, b) for a, b in zip(t0, s)])
    reach = s >= (s0 + arc)[:, None]
    return np.where(reach.any(1), t[np.argmax(reach, 1)], np.inf)


def ego_profile(rng, cfg, t_last, t_hi):
    """The ego's Profile (at t = 0 at x = 0 in a lane of its side, heading +x) and the junction it turns at,
    (xj, side), or None. A turn (in junction_p * ego_turn_p of the scenes; right from the near lane with
    radius R_RIGHT, left from the inner lane with R_LEFT, at a random time of the scene) places the junction
    where the ego's path meets it; a lane change (35%) switches lanes, before a turn into the turn's lane."""
    lane = float(rng.choice([-5.25, -1.75]))
    v0 = rng.uniform(2, 13) * (rng.random() > 0.05)                      # 5% start at rest
    v_max, a_acc, a_brake, p, dur = draw_limits(rng, ["ego"])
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
        t1 = float(hold_until_arc(t, speed_grid(prof, T_LO, t_hi, EGO_DT)[None], *args)[0])
        prof = Profile(t=prof.t, v=prof.v, cap_v=float(v_t), cap_t0=float(t_turn), cap_t1=t1, cap_brake=float(brake),
                       cap_up=float(up), smooth=EGO_SMOOTH)
    v = speed_grid(prof, T_LO, t_hi, EGO_DT)
    s = arc_lengths(t, v[None])[0]
    s_turn = float(np.interp(t_turn, t, s))
    want = -5.25 if side < 0 else -1.75
    ks, kk, shorten = [], [], 0.0
    if lc:
        s0 = float(np.interp(t_lc, t, s))
        L = lane_change_length(s, v, s0)
        if turn:
            s0 = min(s0, s_turn - L - 3)
            L = lane_change_length(s, v, s0)
            s0 = min(s0, s_turn - L - 3)
        if s0 >= 0:
            if turn:
                lane = other_lane(want)
            a, b = lane_change_knots(s0, L, (want if turn else other_lane(lane)) - lane)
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


def lane_change_length(s, v, s0):
    """A lane change's length from s0: 3 s at the top speed v (G,) of the mover over [s0, s0 + 45 m] of its
    arc lengths s (G,), within [20, 45] m (lateral acceleration about 2 m/s^2 at most)."""
    win = (s >= s0) & (s <= s0 + 45)
    return float(np.clip(3 * (v[win].max() if win.any() else v.max()), 20, 45))


def _lc_shortening(ks, kk):
    """How much less a lane change advances along its road than its arc length (integrated finely)."""
    s = np.linspace(ks[0], ks[-1], 801)
    yaw = _cumtrapz(np.interp(s, ks, kk), s)
    return float((s[-1] - s[0]) - _cumtrapz(np.cos(yaw), s)[-1])


