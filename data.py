"""SyntheticScenes: a tiny procedural driving world for CRISP, deterministic from a seed.

World (x along the road, y left, z up, ground z = 0): a straight 4-lane road (lane centres
y = -5.25, -1.75, 1.75, 5.25, dashed stripes, edge lines at |y| = 7), sidewalk 7 < |y| < 10,
grass beyond. The ego is at the origin heading +x at frame 0 (oldest input frame, t = 0); its
motion integrates a piecewise control profile (`ego_profile`, `integrate_profile`): 16 segments
of 1-2.5 s from t = -2 s, each one manoeuvre (cruise, accelerate, brake, stop and hold, turn,
lane change) with a target longitudinal acceleration and path curvature, linear 0.4 s ramps
between segments, speed in [0, 15] m/s. Static
structures (buildings/walls in |y| in [10, 20], poles at |y| ~ 7.3; never in `boxes`) and
agents with constant world velocity, yaw = heading: parked cars at y = +-8.5, cars/trucks
in lanes (y < 0 with the ego, y > 0 oncoming, 2-12 m/s), pedestrians/cyclists crossing or
on the sidewalk (1-4 m/s); nothing overlaps anything (or the ego) at any sensor time.
Everything is an oriented box; one vectorised ray caster (`cast_rays`) renders cameras,
LiDAR and radar visibility. Images carry no motion cue (no blur, colour independent of
speed): only radar Doppler and the frame history reveal motion, so forecasting is earned.

Sensors (ego frame at sensing time; world from np.random.default_rng([seed, i]), sensor
noise from default_rng([seed, i, 1])):
- cameras: pinholes at (0, 0, cam_height), yaw 2 pi k / N_cam (0 = forward), level, OpenCV
  axes (z forward, x right, y down), square pixels; Lambertian shading, slight fog.
- LiDAR: lidar_n_beams x lidar_n_azimuth beams from (0, 0, lidar_height), hits within
  lidar_max_range (sky gives none), range noise 2 cm.
- radar: 5 radars at a real rig's mounts (RADAR_MOUNTS: front, front corners at +-88 deg, back corners
  at +-175 deg), each seeing radar_fov_deg (120) around its boresight within radar_range (70 m)
  of its mount, all sweeping at the same times, n_sweeps sweeps sweep_dt apart back from each
  input frame; a sensor's sweep is lost with probability radar_dropout (5%); ~0.5-5 (Poisson)
  returns on the visible side of each object, 1-4 static clutter returns per sensor; noise:
  range 0.2 m, azimuth 1 deg, Doppler 0.1 m/s, rcs 2 dB; z = mount height +- 0.2 m (poor
  elevation). Raw Doppler is relative to the moving, turning mount, the compensated one adds
  the mount's velocity back (see `_radar_sweep`); the sample carries the compensated one only,
  the point features the real-data reader gives the encoder (its fixture's files carry both).

Sample fields (`dataset[i]`; `collate` puts a batch dim B in front of every tensor and
makes lists of length B of the rest). T_in = history + 1 input frames (oldest first,
index -1 = frame t), T_f = n_future, N_cam cameras.
- images      float32 (T_in, N_cam, 3, H, W): RGB normalised as (rgb - 0.5) / 0.25.
- lidar2img   float32 (T_in, N_cam, 4, 4): K4 @ ego_to_cam; maps a homogeneous point of
              that frame's ego frame to (u*d, v*d, d, 1), u, v in pixels, d = depth (m).
- img_shape   (H, W) python tuple.
- radar       list of T_in float32 (N, 7): x, y, z (m), rcs (dBsm), vx_comp, vy_comp (m/s),
              dt (s) in the ego frame of that input frame, n_sweeps sweeps aggregated,
              dt = time lag of the sweep (>= 0); v_comp = (v_abs . r_hat) r_hat (+ noise), v_abs
              the reflector's absolute velocity, r_hat the horizontal line of sight from the mount.
- ego_state   float32 (T_in, 5): (vx, vy, ax, ay, yaw_rate) in the ego's own frame
              (m/s, m/s^2, rad/s) = c_t of Eq. (3): (v, 0, dv/dt, v * yaw_rate, yaw_rate).
- hist_cur_to_prev float32 (T_in, 4, 4): entry i >= 1 maps ego frame i -> i-1; entry 0 = I.
- fut_cur_to_prev  float32 (T_f, 4, 4): index k-1 maps ego frame t+k -> t+k-1.
- lidar_points list of T_f+1 float32 (M, 3): LiDAR hits (m) of frames t..t+T_f, each in
              its own ego frame (the ego body is not modelled: no ego points).
- lidar_origin float32 (T_f+1, 3): LiDAR origin (0, 0, lidar_height) in that ego frame.
- boxes       float32 (K, 9): x, y, z (centre), l, w, h, yaw, vx, vy of the agents whose
              centre is inside pc_range (x, y) at frame t, in frame t's ego frame
              (velocity = world velocity rotated into that frame, m/s).
- labels      int64 (K,): index into CLASSES.
- attributes  int64 (K,): index into ATTRIBUTE_NAMES of each box's attribute, from the agent's
              state (agent_attributes); -1 would mean none (every synthetic class has one).
- scene_seed  int: seed * 2**32 + i (decode with divmod(scene_seed, 2**32)).

`python data.py --preview out.png` draws the cameras and a BEV of LiDAR and radar.
"""
import argparse
import math
from dataclasses import dataclass, field
from typing import Tuple

import numpy as np
import torch

CLASSES = ("car", "truck", "pedestrian", "cyclist")
# the 8 detection attribute names (the detection devkit's order); agent_attributes gives each agent one
ATTRIBUTE_NAMES = ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing", "cycle.with_rider",
                   "cycle.without_rider", "vehicle.moving", "vehicle.parked", "vehicle.stopped")
LANES_Y = (-5.25, -1.75, 1.75, 5.25)
SIZES = np.array([[4.5, 1.9, 1.6], [8.0, 2.5, 3.0], [0.6, 0.6, 1.8], [1.8, 0.6, 1.7]])  # l, w, h
PALETTE = (  # a few colours per class; an agent draws one (never from its speed)
    [(0.75, 0.1, 0.1), (0.1, 0.2, 0.7), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1), (0.2, 0.55, 0.25)],
    [(0.9, 0.55, 0.1), (0.95, 0.95, 0.9), (0.3, 0.35, 0.6)],
    [(0.95, 0.4, 0.6), (0.9, 0.8, 0.2), (0.3, 0.8, 0.85)],
    [(0.6, 0.2, 0.8), (0.2, 0.85, 0.4)],
)
STRUCT_PALETTE = [(0.55, 0.55, 0.55), (0.6, 0.45, 0.3), (0.45, 0.35, 0.28), (0.7, 0.68, 0.62)]
RCS = np.array([8.0, 15.0, -3.0, 0.0])  # dBsm by class; structures 12, poles 3, clutter -5
SUN = np.array([0.4, 0.3, 0.866]) / np.linalg.norm([0.4, 0.3, 0.866])  # world frame
SKY = np.array([0.65, 0.78, 0.95], np.float32)
# 5 radars at a real rig's mounts (FRONT, FRONT_LEFT, FRONT_RIGHT, BACK_LEFT, BACK_RIGHT): x, y, z (m),
# yaw (rad) in the ego frame; the real-data reader's fixture uses the same numbers (a test checks)
RADAR_MOUNTS = ((3.41, 0.0, 0.5, 0.0), (2.42, 0.80, 0.5, 1.54), (2.42, -0.80, 0.5, -1.54), (-0.56, 0.63, 0.5, 3.05),
                (-0.56, -0.62, 0.5, -3.05))
EGO_HALF = np.array([2.4, 1.0])  # ego footprint half extents for collision avoidance, m
F32 = np.float32


@dataclass
class SceneConfig:
    """Sensor rig and world parameters (metres, seconds, degrees)."""
    pc_range: Tuple[float, ...] = (-25.6, -25.6, -2.0, 25.6, 25.6, 4.0)  # boxes kept inside x, y
    history: int = 1             # T_in = history + 1 input frames
    n_future: int = 6            # T_f future frames
    frame_dt: float = 0.5
    n_cam: int = 4               # camera yaws 2 pi k / n_cam, 0 = forward
    img_hw: Tuple[int, int] = (48, 96)
    cam_hfov_deg: float = 100.0
    cam_height: float = 1.6
    n_sweeps: int = 3            # radar sweeps per input frame, sweep_dt apart (back in time)
    sweep_dt: float = 1.0 / 13.0
    radar_range: float = 70.0    # per sensor, from its mount
    radar_fov_deg: float = 120.0  # per sensor, centred on its boresight (our choice, not a datasheet fit)
    radar_dropout: float = 0.05  # probability that one sensor's sweep is lost
    radar_doppler: str = "compensated"  # velocity fields of the samples: "compensated" (v_comp, the usual
                                 # radar point feature) | "raw" (relative to the moving mount)
    lidar_elev_deg: Tuple[float, float] = (-25.0, 3.0)  # lowest / highest beam
    lidar_n_beams: int = 16
    lidar_n_azimuth: int = 360
    lidar_height: float = 1.8
    lidar_max_range: float = 45.0
    n_agents: Tuple[int, int] = (16, 26)     # inclusive range (fewer if no free spot is found)
    n_structures: Tuple[int, int] = (6, 14)  # inclusive range

    def __post_init__(self):
        if len(self.pc_range) != 6 or not all(self.pc_range[k] < self.pc_range[k + 3] for k in range(3)):
            raise ValueError(f"pc_range must be [x_min, y_min, z_min, x_max, y_max, z_max], got {self.pc_range}")
        if self.history < 0 or self.n_future < 1 or self.n_cam < 1 or self.n_sweeps < 1:
            raise ValueError("need history >= 0, n_future >= 1, n_cam >= 1, n_sweeps >= 1")
        if len(self.img_hw) != 2 or min(self.img_hw) < 1 or not 0 < self.cam_hfov_deg < 180:
            raise ValueError(f"img_hw must be (H, W) >= 1 and 0 < cam_hfov_deg < 180, got {self.img_hw}")
        if self.radar_doppler not in ("compensated", "raw"):
            raise ValueError(f"radar_doppler: expected 'compensated' or 'raw', got {self.radar_doppler!r}")
        for name in ("n_agents", "n_structures"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (lo, hi) with 0 <= lo <= hi")


# ----------------------------------------------------------------------------- geometry
def wrap_angle(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


MANOEUVRES = ("cruise", "accelerate", "brake", "stop", "turn", "lane_change")
MANOEUVRE_P = (0.25, 0.2, 0.15, 0.07, 0.18, 0.15)
EGO_V_MAX = 15.0      # m/s
EGO_DT = 0.01         # s, integration step of the ego profile (poses interpolated linearly between steps)
EGO_T_LO = -2.0       # s, the profile covers [EGO_T_LO, t_hi]; frame 0 is t = 0
RAMP = 0.2            # s, the control ramps linearly over 2 * RAMP at each segment boundary (finite jerk)
N_SEGMENTS = 16       # manoeuvre segments drawn per scene (a fixed number of draws: scenes stay reproducible)


def ego_profile(rng, n=N_SEGMENTS):
    """Draw a piecewise control profile: n segments of 1-2.5 s from EGO_T_LO, each a manoeuvre of
    MANOEUVRES with a constant target longitudinal acceleration a (m/s^2) and path curvature kappa
    (1/m); a lane change is kappa then -kappa over its two halves. -> initial speed v0 at EGO_T_LO
    and control knots (times (K,), a (K,), kappa (K,)), linear in between."""
    v0 = rng.uniform(2, 13) * (rng.random() > 0.05)                 # 5% start at rest
    kind = rng.choice(len(MANOEUVRES), n, p=MANOEUVRE_P)
    dur = rng.uniform(1.0, 2.5, n)
    acc = np.select([kind == 1, kind == 2, kind == 3, kind == 4], [rng.uniform(0.8, 2.5, n), rng.uniform(-3, -1, n),
                    rng.uniform(-5, -3, n), rng.uniform(-1, 0.5, n)], 0.0)
    side = rng.choice([-1.0, 1.0], n)
    kap = np.select([kind == 4, kind == 5], [side * rng.uniform(0.02, 0.06, n), side * rng.uniform(0.01, 0.03, n)],
                    rng.normal(0, 0.002, n))
    t, a, k, t0 = [], [], [], EGO_T_LO
    for j in range(n):
        halves = (kap[j], -kap[j]) if kind[j] == 5 else (kap[j],)
        h = dur[j] / len(halves)
        for q, kq in enumerate(halves):                              # knots just inside each piece
            t += [t0 + q * h + RAMP, t0 + (q + 1) * h - RAMP]
            a += [acc[j]] * 2
            k += [kq] * 2
        t0 += dur[j]
    return float(v0), np.array(t), np.array(a), np.array(k)


def integrate_profile(v0, knots_t, knots_a, knots_k, t_hi):
    """Integrate the unicycle model on the grid EGO_T_LO + EGO_DT * k up to t_hi (midpoint rule):
    v' = a (v clipped to [0, EGO_V_MAX]: a stop holds at 0), yaw' = kappa v. Rebased so that the
    pose at t = 0 is the origin heading +x. -> grid t (G,), pose (G, 3) x, y, yaw, state (G, 3):
    v, the realised dv/dt and the yaw rate, at the grid times."""
    n = int(math.ceil((t_hi - EGO_T_LO) / EGO_DT)) + 1
    t = EGO_T_LO + EGO_DT * np.arange(n)
    mid = t[:-1] + EGO_DT / 2
    a, kap = np.interp(mid, knots_t, knots_a), np.interp(mid, knots_t, knots_k)
    v = np.empty(n)
    v[0] = v0
    for i in range(n - 1):                                           # sequential: the clip makes it a recursion
        v[i + 1] = min(max(v[i] + a[i] * EGO_DT, 0.0), EGO_V_MAX)
    v_mid = (v[:-1] + v[1:]) / 2
    dyaw = kap * v_mid * EGO_DT
    yaw = np.concatenate([[0.0], np.cumsum(dyaw)])
    yaw_mid = yaw[:-1] + dyaw / 2
    x = np.concatenate([[0.0], np.cumsum(v_mid * np.cos(yaw_mid) * EGO_DT)])
    y = np.concatenate([[0.0], np.cumsum(v_mid * np.sin(yaw_mid) * EGO_DT)])
    i0 = int(round(-EGO_T_LO / EGO_DT))                              # grid index of t = 0
    c, s = math.cos(yaw[i0]), math.sin(yaw[i0])
    dx, dy = x - x[i0], y - y[i0]
    pose = np.stack([c * dx + s * dy, -s * dx + c * dy, yaw - yaw[i0]], 1)
    dv = np.diff(v) / EGO_DT                                         # realised acceleration per step
    acc = np.interp(t, mid, dv)
    rate = np.interp(t, mid, kap) * v
    return t, pose, np.stack([v, acc, rate], 1)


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


def box_azimuths(origin, center, half, yaw, margin=1e-3):
    """Azimuth interval [lo, hi] (K,), lo in [-pi, pi), 0 < hi - lo <= 2 pi, that each box
    footprint covers as seen from origin (3,); the full circle when origin is inside."""
    rel = box_corners_xy(center, half, yaw) - origin[:2]             # (K, 4, 2)
    az_c = np.arctan2(center[:, 1] - origin[1], center[:, 0] - origin[0])
    dev = wrap_angle(np.arctan2(rel[..., 1], rel[..., 0]) - az_c[:, None])  # (K, 4)
    lo, width = az_c + dev.min(1) - margin, dev.max(1) - dev.min(1) + 2 * margin
    c, s = np.cos(yaw), np.sin(yaw)
    d = origin[:2] - center[:, :2]
    inside = (np.abs(c * d[:, 0] + s * d[:, 1]) <= half[:, 0]) & (np.abs(-s * d[:, 0] + c * d[:, 1]) <= half[:, 1])
    return np.where(inside, -np.pi, wrap_angle(lo)), np.where(inside, np.pi, wrap_angle(lo) + width)


def azimuth_sort(dirs):
    """Precomputable ray ordering for `cast_rays`: (ray index, azimuth) sorted, twice around."""
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    order = np.argsort(az, kind="stable")
    return np.concatenate([order, order]), np.concatenate([az[order], az[order] + 2 * np.pi])


def cast_rays(origin, dirs, center, half, yaw, max_dist=np.inf, sort=None):
    """First hit of rays from one origin against oriented boxes and the ground plane z = 0.

    origin (3,) above the ground, dirs (R, 3) unit directions; boxes: center (K, 3),
    half extents (K, 3), yaw (K,) about z; all in one frame. Slab test in each box's frame,
    only for (ray, box) pairs whose azimuths overlap (boxes sorted-interval culling).
    Returns t (R,) hit distance (inf for none), idx (R,) int64 box index / -1 ground /
    -2 sky (nothing within max_dist), normal (R, 3) unit outward normal of the hit face.
    A box that contains the origin is not seen.
    """
    R, K = len(dirs), len(center)
    if dirs.shape != (R, 3) or center.shape != (K, 3) or half.shape != (K, 3) or yaw.shape != (K,):
        raise ValueError(f"need dirs (R, 3), center/half (K, 3), yaw (K,); got {dirs.shape}, {center.shape}, "
                         f"{half.shape}, {yaw.shape}")
    o = np.asarray(origin, F32)
    t_best = np.full(R, np.inf, F32)
    idx = np.full(R, -2, np.int64)
    normal = np.zeros((R, 3), F32)
    if K:
        order_ext, az_ext = azimuth_sort(dirs) if sort is None else sort
        lo, hi = box_azimuths(o, center, half, yaw)
        start, end = np.searchsorted(az_ext, lo), np.searchsorted(az_ext, hi, side="right")
        near = np.hypot(center[:, 0] - o[0], center[:, 1] - o[1]) - np.hypot(half[:, 0], half[:, 1])
        count = np.where(near > max_dist, 0, np.minimum(end - start, R))
        b = np.repeat(np.arange(K), count)                          # (P,) box of each pair
        first = np.cumsum(count) - count
        r = order_ext[start[b] + np.arange(len(b)) - first[b]]      # (P,) ray of each pair
        c, s = np.cos(yaw).astype(F32), np.sin(yaw).astype(F32)
        rel = (o - center).astype(F32)                              # (K, 3) origin in box frames
        o_loc = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
        slab_lo, slab_hi = (-half - o_loc).astype(F32), (half - o_loc).astype(F32)
        d = dirs[r]
        cb, sb = c[b], s[b]
        d_loc = np.stack([cb * d[:, 0] + sb * d[:, 1], -sb * d[:, 0] + cb * d[:, 1], d[:, 2]], 1)  # (P, 3)
        d_loc[np.abs(d_loc) < 1e-9] = 1e-9                          # no 0 * inf = nan
        t1, t2 = slab_lo[b] / d_loc, slab_hi[b] / d_loc
        t_near = np.minimum(t1, t2)                                 # (P, 3) entry per slab
        axis = t_near.argmax(1)
        tn = np.take_along_axis(t_near, axis[:, None], 1)[:, 0]
        hit = (tn <= np.maximum(t1, t2).min(1)) & (tn > 1e-4) & (tn <= max_dist)
        r, b, tn, axis, d_loc = r[hit], b[hit], tn[hit], axis[hit], d_loc[hit]
        np.minimum.at(t_best, r, tn)
        win = tn == t_best[r]
        r, b, axis = r[win], b[win], axis[win]
        sign = -np.sign(d_loc[win][np.arange(len(r)), axis])        # face looks back at the ray
        n_loc = np.zeros((len(r), 3), F32)
        n_loc[np.arange(len(r)), axis] = sign
        idx[r] = b
        normal[r] = np.stack([c[b] * n_loc[:, 0] - s[b] * n_loc[:, 1],
                              s[b] * n_loc[:, 0] + c[b] * n_loc[:, 1], n_loc[:, 2]], 1)
    down = dirs[:, 2] < -1e-6
    t_g = np.where(down, -o[2] / np.where(down, dirs[:, 2], -1), np.inf).astype(F32)
    ground = (t_g < t_best) & (t_g <= max_dist)
    t_best[ground], idx[ground], normal[ground] = t_g[ground], -1, (0, 0, 1)
    return t_best, idx, normal


def _pairwise_overlap(cen, yaw, half):
    """Do rectangles overlap at any time? cen (N, T, 2), yaw (N, T), half extents (N, 2)
    -> (N, N) bool, symmetric. Circle test first, separating-axis test on the close pairs only.
    Each unordered pair is tested once (i < j) and mirrored; dot products over x, y are written out
    (numpy's reduction over an axis of length 2 is slow, and a + b is the same float either way)."""
    n = len(cen)
    iu, ju = np.triu_indices(n, 1)                                        # (Q,) pairs i < j
    dx = cen[iu, :, 0] - cen[ju, :, 0]                                    # (Q, T)
    dy = cen[iu, :, 1] - cen[ju, :, 1]
    rad = np.hypot(half[:, 0], half[:, 1])
    q, t = np.nonzero(dx * dx + dy * dy < ((rad[iu] + rad[ju]) ** 2)[:, None])
    i, j, ddx, ddy = iu[q], ju[q], dx[q, t], dy[q, t]                     # (P,) close pairs and times
    axes = []                                                             # the 4 box axes (cos, sin)
    for k in (i, j):
        a = yaw[k, t]
        axes += [(np.cos(a), np.sin(a)), (np.cos(a + np.pi / 2), np.sin(a + np.pi / 2))]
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
    """One scene in the world frame at time 0 (= frame 0). Objects: structures first
    (label -1), then agents (label = CLASSES index)."""
    ego_t: np.ndarray = field(repr=False)      # (G,) grid times of the integrated ego profile, s
    ego_grid: np.ndarray = field(repr=False)   # (G, 3) ego pose x, y, yaw in the world at ego_t
    ego_state_grid: np.ndarray = field(repr=False)  # (G, 3) speed, dv/dt, yaw rate at ego_t
    knots: tuple = field(repr=False)           # the control profile: (v0, times, a, kappa), see ego_profile
    label: np.ndarray = field(repr=False)   # (K,) int64
    pos0: np.ndarray = field(repr=False)    # (K, 2) footprint centre at t = 0
    vel: np.ndarray = field(repr=False)     # (K, 2) world velocity, m/s
    half: np.ndarray = field(repr=False)    # (K, 3) half extents (l, w, h) / 2
    yaw: np.ndarray = field(repr=False)     # (K,)
    color: np.ndarray = field(repr=False)   # (K, 3) rgb in [0, 1]
    rcs: np.ndarray = field(repr=False)     # (K,) mean rcs, dBsm

    def ego_pose(self, t):
        """Ego pose (..., 3) x, y, yaw in the world at times t (s), linear between grid steps."""
        t = np.asarray(t, np.float64)
        if t.min() < self.ego_t[0] - 1e-9 or t.max() > self.ego_t[-1] + 1e-9:
            raise ValueError(f"ego_pose: t in [{self.ego_t[0]}, {self.ego_t[-1]}] s expected, got {t.min()}..{t.max()}")
        return np.stack([np.interp(t, self.ego_t, self.ego_grid[:, k]) for k in range(3)], -1)

    def ego_state(self, t):
        """c_t of Eq. (3) at times t: (..., 5) (vx, vy, ax, ay, yaw_rate) in the ego's own frame
        (no side slip: vy = 0; ax = dv/dt; ay = v * yaw_rate, the centripetal acceleration)."""
        t = np.asarray(t, np.float64)
        v, a, w = (np.interp(t, self.ego_t, self.ego_state_grid[:, k]) for k in range(3))
        return np.stack([v, np.zeros_like(v), a, v * w, w], -1)

    def boxes_at(self, t):
        """Box centres (K, 3) and yaws (K,) in the world at time t."""
        xy = self.pos0 + self.vel * t
        return np.concatenate([xy, self.half[:, 2:]], 1), self.yaw

    def boxes_in_ego(self, t):
        """center (K, 3), yaw (K,), velocity (K, 2) in the ego frame at time t."""
        ex, ey, eyaw = self.ego_pose(t)
        cen, yaw = self.boxes_at(t)
        c, s = math.cos(eyaw), math.sin(eyaw)
        rot = np.array([[c, s], [-s, c]])                                # world -> ego
        xy = (cen[:, :2] - (ex, ey)) @ rot.T
        return np.concatenate([xy, cen[:, 2:]], 1), wrap_angle(yaw - eyaw), self.vel @ rot.T


def agent_attributes(label, vel, moving_speed=0.1):
    """Attribute index (ATTRIBUTE_NAMES) of agents label (K,) CLASSES index, world velocity
    (K, 2): a vehicle is moving above moving_speed m/s, else parked (the world's still vehicles are
    parked at the kerb, none stops in traffic); a pedestrian moving, else standing; a cyclist always
    has its rider."""
    moving = np.hypot(vel[:, 0], vel[:, 1]) > moving_speed
    name = np.where(label <= 1, np.where(moving, "vehicle.moving", "vehicle.parked"),
                    np.where(label == 2, np.where(moving, "pedestrian.moving", "pedestrian.standing"),
                             "cycle.with_rider"))
    return np.array([ATTRIBUTE_NAMES.index(n) for n in name], np.int64).reshape(len(label))


def _structure_candidates(rng, n):
    """n structures: 25% thin poles at |y| ~ 7.3, else buildings/walls inside |y| in [10, 20],
    over x in [-30, 80]. -> pos (n, 2), size (n, 3) l/w/h, yaw (n,), color (n, 3), rcs (n,)."""
    pole = rng.random(n) < 0.25
    size = np.stack([rng.uniform(3, 10, n), rng.uniform(3, 8, n), rng.uniform(3, 8, n)], 1)
    size[pole] = np.stack([np.full(n, 0.3), np.full(n, 0.3), rng.uniform(4, 6, n)], 1)[pole]
    y = np.where(pole, rng.uniform(7.2, 7.4, n), 10 + size[:, 1] / 2 + rng.random(n) * (10 - size[:, 1]))
    pos = np.stack([rng.uniform(-30, 80, n), rng.choice([-1.0, 1.0], n) * y], 1)
    yaw = np.where(pole, 0.0, rng.uniform(-0.15, 0.15, n))
    color = np.array(STRUCT_PALETTE)[rng.integers(len(STRUCT_PALETTE), size=n)] * rng.uniform(0.85, 1.1, (n, 1))
    return pos, size, yaw, color, np.where(pole, 3.0, 12.0)


def _agent_candidates(rng, n):
    """n agents at t = 0 over x in [-25, 60]: 20% parked cars, 60% lane traffic, 20%
    pedestrians / cyclists. -> label (n,), pos (n, 2), vel (n, 2), size (n, 3), yaw (n,),
    color (n, 3). Every draw has size n, whatever the mix, so scenes stay reproducible."""
    kind = rng.choice(3, n, p=[0.2, 0.6, 0.2])
    parked, traffic, vru = kind == 0, kind == 1, kind == 2
    side = rng.choice([-1.0, 1.0], n)
    label, y, vel = np.zeros(n, np.int64), 8.5 * side, np.zeros((n, 2))  # parked: kerb at y = +-8.5
    # lane traffic: lanes y < 0 drive +x (with the ego), y > 0 oncoming; 20% trucks
    lane = np.array(LANES_Y)[rng.integers(4, size=n)]
    y[traffic] = (lane + rng.normal(0, 0.15, n))[traffic]
    vel[traffic, 0] = (-np.sign(lane) * rng.uniform(2, 12, n))[traffic]
    label[traffic] = (rng.random(n) < 0.2)[traffic]
    # pedestrians (60%) / cyclists: 60% cross the road (+-y), the others walk the sidewalk (+-x)
    label[vru] = np.where(rng.random(n) < 0.6, 2, 3)[vru]
    speed = rng.uniform(1, 4, n) * rng.choice([-1.0, 1.0], n)
    cross = vru & (rng.random(n) < 0.6)
    walk = vru & ~cross
    y[cross], vel[cross, 1] = rng.uniform(-9, 9, n)[cross], speed[cross]
    y[walk], vel[walk, 0] = (side * rng.uniform(7.3, 9.7, n))[walk], speed[walk]
    yaw = np.where(parked, np.pi * (rng.random(n) < 0.5), np.arctan2(vel[:, 1], vel[:, 0]))
    n_col = np.array([len(p) for p in PALETTE])
    pal = np.array([p + p[:1] * (n_col.max() - len(p)) for p in PALETTE])  # (4, max colours, 3), padded
    color = pal[label, (rng.random(n) * n_col[label]).astype(int)] * rng.uniform(0.85, 1.1, (n, 1))
    size = SIZES[label] * rng.uniform(0.9, 1.1, (n, 3))
    return label, np.stack([rng.uniform(-25, 60, n), y], 1), vel, size, yaw, color


def make_world(cfg, rng):
    """Sample ego motion, structures and agents; drop candidates that would overlap the ego,
    a structure or an earlier agent at any sensor time (greedy rejection)."""
    t_hi = max(8.0, (cfg.history + cfg.n_future) * cfg.frame_dt + 1.0)
    profile = ego_profile(rng)
    ego_t, ego_grid, ego_state = integrate_profile(*profile, t_hi)
    n_s = rng.integers(cfg.n_structures[0], cfg.n_structures[1] + 1)
    n_a = rng.integers(cfg.n_agents[0], cfg.n_agents[1] + 1)
    ns, na = 3 * cfg.n_structures[1], 4 * cfg.n_agents[1]            # candidates to pick from
    s_pos, s_size, s_yaw, s_col, s_rcs = _structure_candidates(rng, ns)
    a_label, a_pos, a_vel, a_size, a_yaw, a_col = _agent_candidates(rng, na)
    label, pos0 = np.concatenate([np.full(ns, -1), a_label]), np.concatenate([s_pos, a_pos])
    vel, size = np.concatenate([np.zeros((ns, 2)), a_vel]), np.concatenate([s_size, a_size])
    yaw = np.concatenate([s_yaw, a_yaw])
    times = np.arange(-(cfg.n_sweeps - 1) * cfg.sweep_dt, (cfg.history + cfg.n_future) * cfg.frame_dt + 0.2, 0.2)
    ego = np.stack([np.interp(times, ego_t, ego_grid[:, k]) for k in range(3)], -1)  # (T, 3)
    cen = np.concatenate([ego[None, :, :2], pos0[:, None] + vel[:, None] * times[:, None]])  # (1 + N, T, 2)
    yaws = np.concatenate([ego[None, :, 2], np.repeat(yaw[:, None], len(times), 1)])        # (1 + N, T)
    half = np.concatenate([EGO_HALF[None], size[:, :2] / 2]) + 0.3    # 0.3 m clearance each
    clash = _pairwise_overlap(cen, yaws, half)
    keep, quota = [0], {0: n_s, 1: n_a}                               # index 0 = the ego
    for j in range(1, len(cen)):
        group = int(j > ns)
        if quota[group] and not clash[j, keep].any():
            keep.append(j)
            quota[group] -= 1
    k = np.array(keep[1:], dtype=np.int64) - 1
    knots = (profile[0],) + tuple(tuple(map(float, p)) for p in profile[1:])
    return World(ego_t=ego_t, ego_grid=ego_grid, ego_state_grid=ego_state, knots=knots, label=label[k], pos0=pos0[k], vel=vel[k], half=size[k] / 2, yaw=yaw[k],
                 color=np.concatenate([s_col, a_col])[k], rcs=np.concatenate([s_rcs, RCS[a_label]])[k])


# ----------------------------------------------------------------------------- dataset
class SyntheticScenes(torch.utils.data.Dataset):
    """`length` procedural scenes; scene i of seed s is built from np.random.default_rng([s, i])."""

    def __init__(self, cfg: SceneConfig, seed: int, length: int):
        if not 0 <= seed < 2 ** 31 or length < 0:
            raise ValueError(f"need 0 <= seed < 2**31 and length >= 0, got seed={seed}, length={length}")
        self.cfg, self.seed, self.length = cfg, int(seed), int(length)
        H, W = cfg.img_hw
        f = (W / 2) / math.tan(math.radians(cfg.cam_hfov_deg) / 2)
        k4 = np.eye(4)
        k4[:3, :3] = [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]           # intrinsics, padded
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)       # pixel centres (H, W)
        d_cam = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], -1)
        d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)            # (H, W, 3) camera frame
        l2i, dirs = [], []
        for k in range(cfg.n_cam):
            yaw = 2 * math.pi * k / cfg.n_cam
            # columns: camera x (right), y (down), z (forward) in the ego frame
            rot = np.array([[math.sin(yaw), 0, math.cos(yaw)], [-math.cos(yaw), 0, math.sin(yaw)], [0, -1, 0]])
            e2c = np.eye(4)
            e2c[:3, :3], e2c[:3, 3] = rot.T, -rot.T @ (0, 0, cfg.cam_height)
            l2i.append(k4 @ e2c)
            dirs.append(d_cam @ rot.T)
        self.lidar2img = np.stack(l2i).astype(F32)                       # (N_cam, 4, 4)
        self.cam_dirs = np.stack(dirs).reshape(-1, 3).astype(F32)        # (N_cam * H * W, 3)
        self.cam_sort = azimuth_sort(self.cam_dirs)
        el = np.radians(np.linspace(*cfg.lidar_elev_deg, cfg.lidar_n_beams))[:, None]
        az = 2 * np.pi * np.arange(cfg.lidar_n_azimuth) / cfg.lidar_n_azimuth
        self.lidar_dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                    np.sin(el) * np.ones_like(az)], -1).reshape(-1, 3).astype(F32)  # (beams * az, 3)
        self.lidar_sort = azimuth_sort(self.lidar_dirs)

    def __len__(self):
        return self.length

    def world(self, i):
        """The World of scene i (what __getitem__ renders; for tests and figures)."""
        if not 0 <= i < self.length:
            raise IndexError(f"scene index {i} out of range [0, {self.length})")
        return make_world(self.cfg, np.random.default_rng([self.seed, i]))

    def _camera(self, wd, t):
        """Ray-cast all cameras at time t -> (N_cam, 3, H, W) normalised images."""
        cfg = self.cfg
        cen, yaw, _ = wd.boxes_in_ego(t)
        origin = np.array([0, 0, cfg.cam_height], F32)
        dist, idx, nrm = cast_rays(origin, self.cam_dirs, cen, wd.half, yaw, sort=self.cam_sort)
        ex, ey, eyaw = wd.ego_pose(t)
        c, s = math.cos(eyaw), math.sin(eyaw)
        sun = np.array([c * SUN[0] + s * SUN[1], -s * SUN[0] + c * SUN[1], SUN[2]], F32)  # in the ego frame
        rgb = np.empty((len(idx), 3), F32)
        box = idx >= 0
        rgb[box] = wd.color[idx[box]] * (0.35 + 0.65 * np.clip(nrm[box] @ sun, 0, 1))[:, None]
        g = idx == -1
        p = origin + self.cam_dirs[g] * dist[g, None]                  # ground hits, ego frame
        rgb[g] = ground_color(ex + c * p[:, 0] - s * p[:, 1], ey + s * p[:, 0] + c * p[:, 1]) * (0.35 + 0.65 * sun[2])
        sky = idx == -2
        rgb[sky] = SKY * (1 - 0.25 * np.clip(self.cam_dirs[sky, 2:], 0, 1))
        fog = (1 - np.exp(-np.where(sky, 0, dist) / 150.0))[:, None]    # slight distance fog
        rgb = rgb * (1 - fog) + SKY * fog
        H, W = cfg.img_hw
        img = rgb.reshape(cfg.n_cam, H, W, 3).transpose(0, 3, 1, 2)    # (N_cam, 3, H, W)
        return ((img - 0.5) / 0.25).astype(F32)

    def _lidar(self, wd, t, rng):
        """LiDAR scan at time t -> (M, 3) hits in the ego frame."""
        cfg = self.cfg
        cen, yaw, _ = wd.boxes_in_ego(t)
        origin = np.array([0, 0, cfg.lidar_height], F32)
        dist, idx, _ = cast_rays(origin, self.lidar_dirs, cen, wd.half, yaw, cfg.lidar_max_range, self.lidar_sort)
        hit = idx > -2
        r = dist[hit] + rng.normal(0, 0.02, hit.sum()).astype(F32)
        return origin + self.lidar_dirs[hit] * r[:, None]

    def _radar_sweep(self, wd, tau, rng, sensors=None):
        """One sweep of the radars (indices `sensors` of RADAR_MOUNTS, default all) at time tau ->
        (N, 9) x, y, z, rcs, vx_comp, vy_comp, vx, vy, sensor in ego(tau).

        Each sensor sees within radar_fov_deg of its boresight and radar_range of its mount; a
        sweep is lost with probability radar_dropout. Returns per object: Poisson, on its visible
        side (not occluded); + 1-4 static clutter returns per sensor. Doppler is radial along the
        true line of sight r_hat from the mount: raw v_r = (v_abs - v_s) . r_hat + noise, with
        v_s = (v - w y_m, w x_m) the mount's velocity (ego speed v, yaw rate w, mount x_m, y_m);
        the compensated v_r_comp = v_r + v_s . r_hat_m, r_hat_m the reported azimuth's direction;
        both reported as vectors along r_hat_m: (vx, vy) = v_r r_hat_m, (vx_comp, vy_comp) =
        v_r_comp r_hat_m."""
        cfg = self.cfg
        cen, yaw, vel = wd.boxes_in_ego(tau)
        v, _, _, _, w = wd.ego_state(tau)
        size = 2 * wd.half[:, :2].max(1)
        half_fov = math.radians(cfg.radar_fov_deg) / 2
        out = []
        for s in range(len(RADAR_MOUNTS)) if sensors is None else sensors:
            mx, my, mz, myaw = RADAR_MOUNTS[s]
            lost = rng.random() < cfg.radar_dropout                    # fixed draws per sensor: reproducible
            o = np.array([mx, my, mz], F32)
            rng_c = np.hypot(cen[:, 0] - mx, cen[:, 1] - my)
            lam = np.where(rng_c <= cfg.radar_range, np.clip(0.5 + 8 * size / np.maximum(rng_c, 5), 0.5, 5), 0)
            n = rng.poisson(lam)                                       # returns per object (K,)
            lo, hi = box_azimuths(o, cen, wd.half, yaw)
            owner = np.repeat(np.arange(len(n)), n)
            az = lo[owner] + rng.random(len(owner)) * (hi - lo)[owner]
            dirs = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1).astype(F32)  # horizontal rays
            # only rays in the FOV are cast, against the boxes that overlap it (no other box can block them)
            ray = np.flatnonzero(np.abs(wrap_angle(az - myaw)) <= half_fov)
            box = np.flatnonzero(np.abs(wrap_angle((lo + hi) / 2 - myaw)) <= (hi - lo) / 2 + half_fov)
            seen, dist = np.zeros(len(az), bool), np.full(len(az), np.inf, F32)
            if len(ray):
                dist[ray], idx, _ = cast_rays(o, dirs[ray], cen[box], wd.half[box], yaw[box], cfg.radar_range)
                seen[ray] = (idx >= 0) & (box[np.maximum(idx, 0)] == owner[ray])   # visible side, in the FOV
            n_c = rng.integers(1, 5)                                   # + static ground clutter
            r = np.concatenate([dist[seen], rng.uniform(3, cfg.radar_range, n_c)])
            az_t = np.concatenate([az[seen], myaw + rng.uniform(-half_fov, half_fov, n_c)])
            v_abs = np.concatenate([vel[owner[seen]], np.zeros((n_c, 2))])
            rcs = np.concatenate([wd.rcs[owner[seen]], np.full(n_c, -5.0)])
            m = len(r)
            los = np.stack([np.cos(az_t), np.sin(az_t)], 1)
            v_s = np.array([v - w * my, w * mx])                      # mount velocity in ego(tau)
            v_raw = ((v_abs - v_s) * los).sum(1) + rng.normal(0, 0.1, m)   # Doppler of the true line of sight
            r_m, az_m = r + rng.normal(0, 0.2, m), az_t + rng.normal(0, math.radians(1), m)
            los_m = np.stack([np.cos(az_m), np.sin(az_m)], 1)          # reported line of sight
            v_comp = v_raw + los_m @ v_s                               # the sensor's ego-motion compensation
            xy = o[:2] + r_m[:, None] * los_m
            z = mz + rng.normal(0, 0.2, m)                             # poor elevation
            pts = np.concatenate([xy, z[:, None], (rcs + rng.normal(0, 2, m))[:, None], v_comp[:, None] * los_m,
                                  v_raw[:, None] * los_m, np.full((m, 1), s)], 1)
            out.append(pts[:0] if lost else pts)
        return np.concatenate(out) if out else np.zeros((0, 9))

    def __getitem__(self, i):
        cfg, wd = self.cfg, self.world(i)
        rng = np.random.default_rng([self.seed, i, 1])                 # sensor noise stream
        T_in, T_f = cfg.history + 1, cfg.n_future
        times = cfg.frame_dt * np.arange(T_in + T_f)                   # frame 0 .. t + T_f
        m = pose_matrix(wd.ego_pose(times))                            # (F, 4, 4) ego_to_world
        cur_to_prev = np.linalg.inv(m[:-1]) @ m[1:]                    # (F-1, 4, 4) frame j+1 -> j
        images = np.stack([self._camera(wd, times[j]) for j in range(T_in)])
        lidar = [self._lidar(wd, times[j], rng) for j in range(T_in - 1, T_in + T_f)]
        radar = []
        for j in range(T_in):
            sweeps = []
            for s in range(cfg.n_sweeps):
                tau = times[j] - s * cfg.sweep_dt
                sweep = self._radar_sweep(wd, tau, rng)
                pts = sweep[:, :6]                                     # the fields the encoder reads
                if cfg.radar_doppler == "raw":
                    pts[:, 4:6] = sweep[:, 6:8]                        # Doppler relative to the mount
                # ego(tau) -> world -> ego(t_j): positions and velocities
                a = np.linalg.inv(m[j]) @ pose_matrix(wd.ego_pose(tau))
                pts[:, :3] = pts[:, :3] @ a[:3, :3].T + a[:3, 3]
                pts[:, 4:6] = pts[:, 4:6] @ a[:2, :2].T
                sweeps.append(np.concatenate([pts, np.full((len(pts), 1), s * cfg.sweep_dt)], 1))
            radar.append(torch.from_numpy(np.concatenate(sweeps).astype(F32)))
        cen, yaw, vel = wd.boxes_in_ego(times[T_in - 1])
        x0, y0, _, x1, y1, _ = cfg.pc_range
        keep = (wd.label >= 0) & (cen[:, 0] >= x0) & (cen[:, 0] <= x1) & (cen[:, 1] >= y0) & (cen[:, 1] <= y1)
        boxes = np.concatenate([cen, 2 * wd.half, yaw[:, None], vel], 1)[keep]  # (K, 9)
        return {
            "images": torch.from_numpy(images),
            "lidar2img": torch.from_numpy(np.repeat(self.lidar2img[None], T_in, 0)),
            "img_shape": tuple(cfg.img_hw),
            "radar": radar,
            "ego_state": torch.from_numpy(wd.ego_state(times[:T_in]).astype(F32)),
            "hist_cur_to_prev": torch.from_numpy(np.concatenate([np.eye(4)[None], cur_to_prev[:T_in - 1]]).astype(F32)),
            "fut_cur_to_prev": torch.from_numpy(cur_to_prev[T_in - 1:].astype(F32)),
            "lidar_points": [torch.from_numpy(p.astype(F32)) for p in lidar],
            "lidar_origin": torch.tensor([[0.0, 0.0, cfg.lidar_height]] * (T_f + 1), dtype=torch.float32),
            "boxes": torch.from_numpy(boxes.astype(F32)),
            "labels": torch.from_numpy(wd.label[keep].astype(np.int64)),
            "attributes": torch.from_numpy(agent_attributes(wd.label[keep], wd.vel[keep])),
            "scene_seed": self.seed * 2 ** 32 + i,
        }


def ground_color(x, y):
    """Ground albedo (N, 3) at world positions x, y (N,): asphalt, dashed lane stripes,
    solid edge lines, a tiled sidewalk and grass."""
    ay = np.abs(y)
    col = np.where((ay < 7)[:, None], F32(0.22), np.where((ay < 10)[:, None], F32(0.55), (0.25, 0.42, 0.2)))
    tile = ((np.floor(x / 2) + np.floor(y / 2)) % 2 == 0) & (ay >= 7) & (ay < 10)
    col = col * np.where(tile, 0.9, 1.0)[:, None]
    dashed = (np.min(np.abs(y[:, None] - np.array([-3.5, 0.0, 3.5])), 1) < 0.15) & (x % 9 < 3)
    stripe = dashed | (np.abs(ay - 6.85) < 0.15)
    return np.where(stripe[:, None], F32(0.95), col).astype(F32)


# keys some datasets' samples carry (detection GT extras, sample_token, ego_to_global): collated as lists
OPTIONAL_PER_SAMPLE = ("attributes", "num_pts", "velocity_valid", "bike_racks", "sample_token", "ego_to_global")


def collate(samples):
    """List of samples -> batch: tensors stacked (leading B), per-sample lists kept as lists."""
    if not samples:
        raise ValueError("collate needs at least one sample")
    shapes = {s["img_shape"] for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"all samples need the same img_shape, got {shapes}")
    batch = {k: torch.stack([s[k] for s in samples]) for k in
             ("images", "lidar2img", "ego_state", "hist_cur_to_prev", "fut_cur_to_prev", "lidar_origin")}
    for k in ("radar", "lidar_points", "boxes", "labels"):
        batch[k] = [s[k] for s in samples]
    for k in OPTIONAL_PER_SAMPLE:                                   # per-box / per-sample extras, as lists
        if all(k in s for s in samples):
            batch[k] = [s[k] for s in samples]
    batch["img_shape"] = shapes.pop()
    batch["scene_seed"] = torch.tensor([s["scene_seed"] for s in samples], dtype=torch.int64)
    return batch


def preview(path, seed=0, index=0):
    """Save a figure: the cameras of frame t, and a BEV of LiDAR t, LiDAR t+3 (mapped into
    frame t), radar (colour = dt, arrows = v_comp) and the GT boxes with velocities."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cfg = SceneConfig()
    s = SyntheticScenes(cfg, seed, index + 1)[index]
    fig = plt.figure(figsize=(3 * cfg.n_cam, 11))
    for k in range(cfg.n_cam):
        ax = fig.add_subplot(3, cfg.n_cam, k + 1)
        ax.imshow(np.clip(s["images"][-1, k].permute(1, 2, 0).numpy() * 0.25 + 0.5, 0, 1))
        ax.set_title(f"cam {k} (yaw {360 * k / cfg.n_cam:.0f} deg)")
        ax.axis("off")
    ax = fig.add_subplot(3, 1, (2, 3))
    p0 = s["lidar_points"][0].numpy()
    k3 = min(3, cfg.n_future)
    a = np.eye(4)
    for k in range(k3):
        a = a @ s["fut_cur_to_prev"][k].double().numpy()              # frame t+k3 -> frame t
    p3 = s["lidar_points"][k3].numpy() @ a[:3, :3].T + a[:3, 3]
    ax.scatter(p0[:, 0], p0[:, 1], s=0.3, c="0.5", label="LiDAR t")
    ax.scatter(p3[:, 0], p3[:, 1], s=0.3, c="tab:orange", label=f"LiDAR t+{k3} in frame t")
    rd = s["radar"][-1].numpy()
    ax.scatter(rd[:, 0], rd[:, 1], s=12, c=rd[:, 6], cmap="viridis", label="radar frame t (colour = dt)")
    bx = s["boxes"].numpy()
    for vec, col in ((rd[:, [0, 1, 4, 5]], "tab:blue"), (bx[:, [0, 1, 7, 8]], "tab:red")):  # 0.5 s of motion
        ax.quiver(*vec.T, color=col, angles="xy", scale_units="xy", scale=2, width=0.003)
    for b, lab in zip(bx, s["labels"].numpy()):
        c = box_corners_xy(b[None, :2], b[None, 3:5] / 2, b[None, 6])[0]
        ax.plot(*np.vstack([c, c[:1]]).T, c="tab:green", lw=1)
        ax.text(b[0], b[1], CLASSES[lab][:3], fontsize=7)
    ax.set_xlim(cfg.pc_range[0] - 10, cfg.pc_range[3] + 10)
    ax.set_ylim(cfg.pc_range[1] - 5, cfg.pc_range[4] + 5)
    ax.set_aspect("equal")
    for h in ax.legend(loc="upper right", fontsize=8).legend_handles:
        h.set_sizes([30])
    ax.set_title(f"BEV in frame t (scene_seed {s['scene_seed']}); arrows: 0.5 s of v_comp (blue), box velocity (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preview", metavar="PNG", help="write a sanity-check figure")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--bench", type=int, default=20, help="time this many samples (0: skip)")
    args = ap.parse_args()
    if args.preview:
        preview(args.preview, args.seed, args.index)
    if args.bench > 0:
        import time
        ds = SyntheticScenes(SceneConfig(), args.seed, args.bench)
        ds[0]                                                        # warm-up
        t0 = time.perf_counter()
        out = [ds[i] for i in range(len(ds))]
        ms = 1000 * (time.perf_counter() - t0) / len(ds)
        n_l, n_r = (np.mean([[len(p) for p in s[k]] for s in out]) for k in ("lidar_points", "radar"))
        print(f"{ms:.1f} ms/sample; per frame {n_l:.0f} LiDAR / {n_r:.0f} radar points; "
              f"{np.mean([len(s['boxes']) for s in out]):.1f} boxes")
