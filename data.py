"""SyntheticScenes: a tiny procedural driving world for CRISP, deterministic from a seed.

The world (world.py and its rooms roads.py, profiles.py, road_users.py: the road map, the movers' control
profiles, the agents, make_world): a main road along x (4 lanes, parking strips, sidewalks, lane markings), in
some scenes a junction with a perpendicular side road (T or cross), zebra crossings; the ego and the vehicles
follow speed profiles (cruise, accelerate, brake, stop and hold) along paths with lane changes and 90 degree
turns at the junction, cyclists ride at the kerb side, pedestrians cross at the crossings (waiting, stopping
and starting) or walk the sidewalks, parked cars stand in the parking strips; static structures (buildings,
poles; never in `boxes`); nothing overlaps anything (or the ego) over the sensor span. Everything is an
oriented box; one vectorised ray caster (raycast.py) renders cameras, LiDAR and radar visibility; the ground
colour comes from the same Map as the map targets. Images carry no motion cue (no blur, colour independent of
speed): only radar Doppler and the frame history reveal motion, so forecasting is earned.

Scenes and samples: a scene is one world with n_keyframes keyframes frame_dt apart (keyframe k at world time
t = k frame_dt); a sample is the window around one keyframe k (its "current" frame t): input frames
k - history .. k, LiDAR frames k .. k + n_future, so k runs over the sample keyframes history ..
n_keyframes - 1 - n_future (every sample has its whole window inside the scene). Every agent keeps its
instance id (its object index in the World) for the whole scene. Sensor noise is drawn per (seed, scene,
frame) (LiDAR: default_rng([seed, scene, 2, frame]), radar: [seed, scene, 1, frame]), so a frame rendered in
two windows is identical. SyntheticScenes(cfg, seed, n_scenes, stride): stride 0 (the pretraining and
evaluation pools): one sample per scene, scene i at sample keyframe number i mod (their count), i.e. the
pool cycles through the phases of its independent scenes; stride m >= 1: every m-th sample keyframe of
every scene (1: all of them; the whole-scene tasks), `scene_samples(scene)` lists a scene's samples in time
order.

Motion targets are not solved by constant velocity: extrapolating each box's true current velocity over
6 s misses the futures of moving agents (those that move > 1 m) by ADE 5.3 m / FDE 13.1 m for cars, 4.2 /
10.4 m for trucks, 2.1 / 5.2 m for cyclists, 1.1 / 2.7 m for pedestrians (3.1 m ADE over all, 2882 agents of
450 samples from 150 scenes, seed 11, keyframes 1, 4, 7); the best of 6 kinematic modes along the current
heading (CV, +-1.5 m/s^2, a 3 m/s^2 stop, standing, half speed; an oracle picks the mode) reaches 1.6 m
(cars 2.5 m). A test pins the constant-velocity ADE of moving cars above 3 m.

Sensors (ego frame at sensing time):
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
  the mount's velocity back (see `radar_sweep`); the sample carries the compensated one only,
  the point features the real-data reader gives the encoder (its fixture's files carry both).

Sample fields (`dataset[i]`; `collate` puts a batch dim B in front of every fixed-size tensor and makes lists
of length B of the rest). T_in = history + 1 input frames (oldest first, index -1 = frame t), T_f = n_future,
N_cam cameras; "ego frame t" = the ego frame of the current keyframe (x forward, y left, z up, metres).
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
- boxes       float32 (K, 9): x, y, z (centre), l, w, h, yaw (heading), vx, vy of the agents whose
              centre is inside pc_range (x, y) at frame t, in ego frame t (velocity = the agent's
              instantaneous world velocity rotated into that frame, m/s).
- labels      int64 (K,): index into CLASSES.
- attributes  int64 (K,): index into ATTRIBUTE_NAMES from the agent's state at t (road_users.agent_attributes:
              a still vehicle is vehicle.parked if it is a parked car, vehicle.stopped in traffic).
- track_ids   int64 (K,): each box's instance id, stable within the scene.
- future_centres float32 (K, MOTION_STEPS = 12, 2): each box's centre (x, y) at t + 0.5 j, j = 1..12, in ego
              frame t (m); 0 where not valid. future_valid bool (K, 12): False past the scene's last
              keyframe (masked, not invented; agents never leave the world).
- occ_boxes   list of OCC_GT_FRAMES = 7 float32 (K_f, 7): x, y, z, l, w, h, yaw in ego frame t of the vehicles
              (car, truck, cyclist; no pedestrians) at t + 0.5 f, f = 0..6, whose footprint's bounding
              circle reaches pc_range (x, y) in ego frame t; occ_ids list of 7 int64 (K_f,) their instance
              ids; occ_valid bool (7,): False (and no boxes) for a frame past the scene's last keyframe.
              Occupancy scores frames 0..4 (OCC_FRAMES); planning's collision rate reads frames 1..6.
- ego_to_global float64 (4, 4): the ego pose of frame t in the scene's world frame (the tracker's and the
              tracking metric's common frame; the real-data reader's global pose).
- ego_future  float32 (PLAN_STEPS = 6, 2): the ego's positions at t + 0.5 j, j = 1..6, in ego frame t (m);
              ego_future_valid bool (6,) (False past the last keyframe; 0 there).
- command     int64 (): targets.driving_command(ego_future, ego_future_valid), an index into COMMANDS.
- map_masks   bool (5, H_m, W_m): targets.MAP_LAYERS (drivable, divider, crossing, contour, lanes) on the BEV
              grid over pc_range in ego frame t (row = y, column = x), H_m x W_m = map_hw; only with map_hw
              set (targets.map_masks costs about as much as a LiDAR frame: the pretraining pools skip it).
- scene_index, frame_index  int: the scene index and the keyframe index k of frame t (the real-data
              reader's keys).
- scene_seed  int: seed * 2**32 + i, i the sample index (decode with divmod(scene_seed, 2**32)).

`python data.py --preview out.png` draws the cameras and a BEV of LiDAR, radar and the map.
"""
import argparse
import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch

import targets
from raycast import azimuth_sort, box_azimuths, cast_rays
from road_users import CLASSES, VEHICLE_CLASSES
from world import box_corners_xy, make_world, pose_matrix, wrap_angle

F32 = np.float32

SUN = np.array([0.4, 0.3, 0.866]) / np.linalg.norm([0.4, 0.3, 0.866])  # world frame
SKY = np.array([0.65, 0.78, 0.95], np.float32)
# 5 radars at a real rig's mounts (FRONT, FRONT_LEFT, FRONT_RIGHT, BACK_LEFT, BACK_RIGHT): x, y, z (m),
# yaw (rad) in the ego frame; the real-data reader's fixture uses the same numbers (a test checks)
RADAR_MOUNTS = ((3.41, 0.0, 0.5, 0.0), (2.42, 0.80, 0.5, 1.54), (2.42, -0.80, 0.5, -1.54), (-0.56, 0.63, 0.5, 3.05),
                (-0.56, -0.62, 0.5, -3.05))
TARGET_DT = 0.5       # s between the downstream targets' steps (UniAD's 2 Hz)


@dataclass
class SceneConfig:
    """Sensor rig and world parameters (metres, seconds, degrees)."""
    pc_range: Tuple[float, ...] = (-25.6, -25.6, -2.0, 25.6, 25.6, 4.0)  # boxes kept inside x, y
    history: int = 1             # T_in = history + 1 input frames
    n_future: int = 6            # T_f future frames
    frame_dt: float = 0.5
    n_keyframes: int = 20        # keyframes per scene (frame_dt apart): the scene lasts (n_keyframes - 1) frame_dt
    map_hw: Optional[Tuple[int, int]] = None   # map_masks grid over pc_range (pools.scene_config: the model's
                                 # BEV grid); None: no map_masks (the pretraining pools, as make_pool asks)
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
    n_agents: Tuple[int, int] = (14, 22)     # kept per 100 m of the scene's road (fewer if no free spot is found)
    n_structures: Tuple[int, int] = (5, 11)  # per 100 m of the scene's road
    junction_p: float = 0.6      # scenes with a junction (a side road)
    ego_turn_p: float = 0.5      # of those, the ego turns into the side road

    def __post_init__(self):
        if len(self.pc_range) != 6 or not all(self.pc_range[k] < self.pc_range[k + 3] for k in range(3)):
            raise ValueError(f"pc_range must be [x_min, y_min, z_min, x_max, y_max, z_max], got {self.pc_range}")
        if self.history < 0 or self.n_future < 1 or self.n_cam < 1 or self.n_sweeps < 1:
            raise ValueError("need history >= 0, n_future >= 1, n_cam >= 1, n_sweeps >= 1")
        if self.n_keyframes < self.history + self.n_future + 1:
            raise ValueError(f"n_keyframes: expected >= history + n_future + 1 = {self.history + self.n_future + 1} "
                             f"(one whole sample window), got {self.n_keyframes}")
        if not self.frame_dt > 0:
            raise ValueError(f"frame_dt: expected > 0 s, got {self.frame_dt}")
        for name in ("img_hw", "map_hw"):
            hw = getattr(self, name)
            if (hw is not None or name == "img_hw") and (hw is None or len(hw) != 2 or min(hw) < 1):
                raise ValueError(f"{name} must be (H, W) >= 1{' or None' if name == 'map_hw' else ''}, got {hw}")
        if not 0 < self.cam_hfov_deg < 180:
            raise ValueError(f"cam_hfov_deg: expected 0 < cam_hfov_deg < 180, got {self.cam_hfov_deg}")
        if self.radar_doppler not in ("compensated", "raw"):
            raise ValueError(f"radar_doppler: expected 'compensated' or 'raw', got {self.radar_doppler!r}")
        for name in ("n_agents", "n_structures"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (lo, hi) with 0 <= lo <= hi")
        for name in ("junction_p", "ego_turn_p"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {getattr(self, name)}")
        if self.junction_p * self.ego_turn_p >= 1:
            raise ValueError("junction_p * ego_turn_p must be < 1 (some scenes need no ego turn)")


# ----------------------------------------------------------------------------- dataset
class SyntheticScenes(torch.utils.data.Dataset):
    """Samples of `n_scenes` procedural scenes; scene i of seed s is built from np.random.default_rng([s, i]).
    stride 0: one sample per scene (scene i at sample keyframe number i mod their count); stride m >= 1:
    every m-th sample keyframe of every scene, scene by scene in time order (see the module docstring)."""

    def __init__(self, cfg: SceneConfig, seed: int, n_scenes: int, stride: int = 0):
        if not 0 <= seed < 2 ** 31 or n_scenes < 0:
            raise ValueError(f"need 0 <= seed < 2**31 and n_scenes >= 0, got seed={seed}, n_scenes={n_scenes}")
        if stride < 0:
            raise ValueError(f"stride: expected 0 (one sample per scene) or >= 1, got {stride}")
        self.cfg, self.seed, self.n_scenes, self.stride = cfg, int(seed), int(n_scenes), int(stride)
        self.keyframes = list(range(cfg.history, cfg.n_keyframes - cfg.n_future))   # the sample keyframes
        self.per_scene = 1 if stride == 0 else len(self.keyframes[::stride])
        self.length = self.n_scenes * self.per_scene
        self._cached = (None, None)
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

    def sample_keyframe(self, i):
        """Sample index i -> (scene, keyframe index of its current frame)."""
        if not 0 <= i < self.length:
            raise IndexError(f"sample index {i} out of range [0, {self.length})")
        if self.stride == 0:
            return i, self.keyframes[i % len(self.keyframes)]
        scene, j = divmod(i, self.per_scene)
        return scene, self.keyframes[j * self.stride]

    def scene_samples(self, scene):
        """The sample indices of one scene, in time order (a tracker's / UniAD's evaluation order)."""
        if not 0 <= scene < self.n_scenes:
            raise IndexError(f"scene index {scene} out of range [0, {self.n_scenes})")
        return [scene] if self.stride == 0 else list(range(scene * self.per_scene, (scene + 1) * self.per_scene))

    def world(self, scene):
        """The World of scene `scene` (what __getitem__ renders; for tests and figures)."""
        if not 0 <= scene < self.n_scenes:
            raise IndexError(f"scene index {scene} out of range [0, {self.n_scenes})")
        if self._cached[0] != scene:                                   # consecutive samples share their scene
            self._cached = (scene, make_world(self.cfg, np.random.default_rng([self.seed, scene])))
        return self._cached[1]

    def noise(self, scene, frame, stream):
        """The sensor-noise generator of one frame (stream 1: radar, 2: LiDAR): the same in every window."""
        return np.random.default_rng([self.seed, scene, stream, frame])

    def render_cameras(self, wd, t):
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
        albedo = wd.map.ground_color(ex + c * p[:, 0] - s * p[:, 1], ey + s * p[:, 0] + c * p[:, 1])
        rgb[g] = albedo * (0.35 + 0.65 * sun[2])
        sky = idx == -2
        rgb[sky] = SKY * (1 - 0.25 * np.clip(self.cam_dirs[sky, 2:], 0, 1))
        fog = (1 - np.exp(-np.where(sky, 0, dist) / 150.0))[:, None]    # slight distance fog
        rgb = rgb * (1 - fog) + SKY * fog
        H, W = cfg.img_hw
        img = rgb.reshape(cfg.n_cam, H, W, 3).transpose(0, 3, 1, 2)    # (N_cam, 3, H, W)
        return ((img - 0.5) / 0.25).astype(F32)

    def render_lidar(self, wd, t, rng):
        """LiDAR scan at time t -> (M, 3) hits in the ego frame."""
        cfg = self.cfg
        cen, yaw, _ = wd.boxes_in_ego(t)
        origin = np.array([0, 0, cfg.lidar_height], F32)
        dist, idx, _ = cast_rays(origin, self.lidar_dirs, cen, wd.half, yaw, cfg.lidar_max_range, self.lidar_sort)
        hit = idx > -2
        r = dist[hit] + rng.normal(0, 0.02, hit.sum()).astype(F32)
        return origin + self.lidar_dirs[hit] * r[:, None]

    def radar_sweep(self, wd, tau, rng, sensors=None):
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
        size_all = 2 * wd.half[:, :2].max(1)
        # only objects that reach within radar_range of a mount can return or block anything: the others are
        # left out of the geometry (the random draws are those of all objects, so the sweep is the same)
        near = np.hypot(cen[:, 0], cen[:, 1]) - np.hypot(wd.half[:, 0], wd.half[:, 1]) <= cfg.radar_range + 3.5
        sub = np.cumsum(near) - 1                                      # object -> index among the near ones
        cen_all = cen
        cen, yaw, vel, half, rcs_k = cen[near], yaw[near], vel[near], wd.half[near], wd.rcs[near]
        corners = box_corners_xy(cen, half, yaw)
        half_fov = math.radians(cfg.radar_fov_deg) / 2
        out = []
        for s in range(len(RADAR_MOUNTS)) if sensors is None else sensors:
            mx, my, mz, myaw = RADAR_MOUNTS[s]
            lost = rng.random() < cfg.radar_dropout                    # fixed draws per sensor: reproducible
            o = np.array([mx, my, mz], F32)
            rng_c = np.hypot(cen_all[:, 0] - mx, cen_all[:, 1] - my)
            lam = np.where(rng_c <= cfg.radar_range, np.clip(0.5 + 8 * size_all / np.maximum(rng_c, 5), 0.5, 5), 0)
            n = rng.poisson(lam)                                       # returns per object (K,)
            lo, hi = box_azimuths(o, cen, half, yaw, corners=corners)
            owner = sub[np.repeat(np.arange(len(n)), n)]               # (near objects only: lam = 0 beyond)
            az = lo[owner] + rng.random(len(owner)) * (hi - lo)[owner]
            dirs = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], 1).astype(F32)  # horizontal rays
            # only rays in the FOV are cast, against the boxes that overlap it (no other box can block them)
            ray = np.flatnonzero(np.abs(wrap_angle(az - myaw)) <= half_fov)
            box = np.flatnonzero(np.abs(wrap_angle((lo + hi) / 2 - myaw)) <= (hi - lo) / 2 + half_fov)
            seen, dist = np.zeros(len(az), bool), np.full(len(az), np.inf, F32)
            if len(ray):
                dist[ray], idx, _ = cast_rays(o, dirs[ray], cen[box], half[box], yaw[box], cfg.radar_range,
                                              az=(lo[box], hi[box]))
                seen[ray] = (idx >= 0) & (box[np.maximum(idx, 0)] == owner[ray])   # visible side, in the FOV
            pts = self._radar_returns(rng, s, dist[seen], az[seen], vel[owner[seen]], rcs_k[owner[seen]], v, w)
            out.append(pts[:0] if lost else pts)
        return np.concatenate(out) if out else np.zeros((0, 9))

    def _radar_returns(self, rng, s, r, az, v_abs, rcs, v, w):
        """radar_sweep's returns of sensor s: the seen object points at range r, azimuth az (N,) with their
        objects' velocities v_abs (N, 2) and rcs (N,), plus 1-4 static clutter returns, measured with noise
        by the mount moving at ego speed v, yaw rate w -> (N', 9) as radar_sweep."""
        mx, my, mz, myaw = RADAR_MOUNTS[s]
        half_fov = math.radians(self.cfg.radar_fov_deg) / 2
        n_c = rng.integers(1, 5)                                       # + static ground clutter
        r = np.concatenate([r, rng.uniform(3, self.cfg.radar_range, n_c)])
        az_t = np.concatenate([az, myaw + rng.uniform(-half_fov, half_fov, n_c)])
        v_abs = np.concatenate([v_abs, np.zeros((n_c, 2))])
        rcs = np.concatenate([rcs, np.full(n_c, -5.0)])
        m = len(r)
        los = np.stack([np.cos(az_t), np.sin(az_t)], 1)
        v_s = np.array([v - w * my, w * mx])                          # mount velocity in ego(tau)
        v_raw = ((v_abs - v_s) * los).sum(1) + rng.normal(0, 0.1, m)   # Doppler of the true line of sight
        r_m, az_m = r + rng.normal(0, 0.2, m), az_t + rng.normal(0, math.radians(1), m)
        los_m = np.stack([np.cos(az_m), np.sin(az_m)], 1)              # reported line of sight
        v_comp = v_raw + los_m @ v_s                                   # the sensor's ego-motion compensation
        xy = np.array([mx, my], F32) + r_m[:, None] * los_m
        z = mz + rng.normal(0, 0.2, m)                                 # poor elevation
        return np.concatenate([xy, z[:, None], (rcs + rng.normal(0, 2, m))[:, None], v_comp[:, None] * los_m,
                               v_raw[:, None] * los_m, np.full((m, 1), s)], 1)


    def __getitem__(self, i):
        scene, k = self.sample_keyframe(i)
        cfg, wd = self.cfg, self.world(scene)
        T_in, T_f = cfg.history + 1, cfg.n_future
        frames = k - cfg.history + np.arange(T_in + T_f)               # keyframe indices of the window
        times = cfg.frame_dt * frames
        m = pose_matrix(wd.ego_pose(times))                            # (F, 4, 4) ego_to_world
        cur_to_prev = np.linalg.inv(m[:-1]) @ m[1:]                    # (F-1, 4, 4) frame j+1 -> j
        images = np.stack([self.render_cameras(wd, times[j]) for j in range(T_in)])
        lidar = [self.render_lidar(wd, times[j], self.noise(scene, frames[j], 2)) for j in range(T_in - 1, T_in + T_f)]
        radar = []
        for j in range(T_in):
            rng = self.noise(scene, frames[j], 1)
            sweeps = []
            for s in range(cfg.n_sweeps):
                tau = times[j] - s * cfg.sweep_dt
                sweep = self.radar_sweep(wd, tau, rng)
                pts = sweep[:, :6]                                     # the fields the encoder reads
                if cfg.radar_doppler == "raw":
                    pts[:, 4:6] = sweep[:, 6:8]                        # Doppler relative to the mount
                # ego(tau) -> world -> ego(t_j): positions and velocities
                a = np.linalg.inv(m[j]) @ pose_matrix(wd.ego_pose(tau))
                pts[:, :3] = pts[:, :3] @ a[:3, :3].T + a[:3, 3]
                pts[:, 4:6] = pts[:, 4:6] @ a[:2, :2].T
                sweeps.append(np.concatenate([pts, np.full((len(pts), 1), s * cfg.sweep_dt)], 1))
            radar.append(torch.from_numpy(np.concatenate(sweeps).astype(F32)))
        out = {
            "images": torch.from_numpy(images),
            "lidar2img": torch.from_numpy(np.repeat(self.lidar2img[None], T_in, 0)),
            "img_shape": tuple(cfg.img_hw),
            "radar": radar,
            "ego_state": torch.from_numpy(wd.ego_state(times[:T_in]).astype(F32)),
            "hist_cur_to_prev": torch.from_numpy(np.concatenate([np.eye(4)[None], cur_to_prev[:T_in - 1]]).astype(F32)),
            "fut_cur_to_prev": torch.from_numpy(cur_to_prev[T_in - 1:].astype(F32)),
            "lidar_points": [torch.from_numpy(p.astype(F32)) for p in lidar],
            "lidar_origin": torch.tensor([[0.0, 0.0, cfg.lidar_height]] * (T_f + 1), dtype=torch.float32),
            "ego_to_global": torch.from_numpy(m[T_in - 1]),                  # float64, as the reader
        }
        out.update(scene_targets(wd, cfg, k))
        out.update(scene_index=scene, frame_index=k, scene_seed=self.seed * 2 ** 32 + i)
        return out


def scene_targets(wd, cfg, k):
    """The boxes and the downstream targets of keyframe k of World wd (module docstring: boxes .. map_masks),
    all in the ego frame of keyframe k."""
    t, t_last = k * cfg.frame_dt, (cfg.n_keyframes - 1) * cfg.frame_dt
    if not 0 <= k < cfg.n_keyframes:
        raise ValueError(f"keyframe: expected 0 <= k < n_keyframes = {cfg.n_keyframes}, got {k}")
    pose = wd.ego_pose(t)
    cen, yaw, vel = wd.boxes_in_ego(t)
    x0, y0, _, x1, y1, _ = cfg.pc_range
    keep = (wd.label >= 0) & (cen[:, 0] >= x0) & (cen[:, 0] <= x1) & (cen[:, 1] >= y0) & (cen[:, 1] <= y1)
    ids = np.flatnonzero(keep)
    steps = t + TARGET_DT * np.arange(1, targets.MOTION_STEPS + 1)
    in_scene = steps <= t_last + 1e-9
    fut_valid = np.repeat(in_scene[None], len(ids), 0)
    fut = np.zeros((len(ids), targets.MOTION_STEPS, 2), F32)
    fut[:, in_scene] = targets.to_ego(wd.poses_at(steps[in_scene])[ids, :, :2], pose)
    occ_t = t + TARGET_DT * np.arange(targets.OCC_GT_FRAMES)
    occ_valid = occ_t <= t_last + 1e-9
    occ_boxes = [torch.zeros((0, 7))] * targets.OCC_GT_FRAMES
    occ_ids = [torch.zeros(0, dtype=torch.int64)] * targets.OCC_GT_FRAMES
    vehicle = np.flatnonzero(np.isin(wd.label, VEHICLE_CLASSES))
    reach = np.hypot(wd.half[vehicle, 0], wd.half[vehicle, 1])
    poses = wd.poses_at(occ_t[occ_valid])[vehicle]                         # (V, F', 3)
    for f in range(int(occ_valid.sum())):
        xy = targets.to_ego(poses[:, f, :2], pose)
        sel = (xy[:, 0] >= x0 - reach) & (xy[:, 0] <= x1 + reach) & (xy[:, 1] >= y0 - reach) & (xy[:, 1] <= y1 + reach)
        v = vehicle[sel]
        yaw_f = wrap_angle(poses[sel, f, 2] - pose[2])[:, None]
        b = np.concatenate([xy[sel], wd.half[v, 2:], 2 * wd.half[v], yaw_f], 1)
        occ_boxes[f] = torch.from_numpy(b.astype(F32))
        occ_ids[f] = torch.from_numpy(v.astype(np.int64))
    ego_t = t + TARGET_DT * np.arange(1, targets.PLAN_STEPS + 1)
    ego_valid = ego_t <= t_last + 1e-9
    ego_fut = np.zeros((targets.PLAN_STEPS, 2), F32)
    ego_fut[ego_valid] = targets.to_ego(wd.ego_pose(ego_t[ego_valid])[:, :2], pose)
    boxes = np.concatenate([cen, 2 * wd.half, yaw[:, None], vel], 1)[keep]  # (K, 9)
    out = {
        "boxes": torch.from_numpy(boxes.astype(F32)),
        "labels": torch.from_numpy(wd.label[keep].astype(np.int64)),
        "attributes": torch.from_numpy(wd.attributes_at(t)[keep]),
        "track_ids": torch.from_numpy(ids.astype(np.int64)),
        "future_centres": torch.from_numpy(fut),
        "future_valid": torch.from_numpy(fut_valid),
        "occ_boxes": occ_boxes,
        "occ_ids": occ_ids,
        "occ_valid": torch.from_numpy(occ_valid),
        "ego_future": torch.from_numpy(ego_fut),
        "ego_future_valid": torch.from_numpy(ego_valid),
        "command": torch.tensor(targets.driving_command(ego_fut, ego_valid), dtype=torch.int64),
    }
    if cfg.map_hw is not None:
        out["map_masks"] = torch.from_numpy(wd.map.masks(pose, cfg.pc_range, cfg.map_hw))
    return out


# keys some datasets' samples carry (detection GT extras, sample_token, ego_to_global; the downstream targets
# of variable size): collated as lists
OPTIONAL_PER_SAMPLE = ("attributes", "num_pts", "velocity_valid", "bike_racks", "sample_token", "ego_to_global",
                       "track_ids", "future_centres", "future_valid", "occ_boxes", "occ_ids")
# fixed-size downstream targets: stacked when every sample has them
OPTIONAL_STACKED = ("ego_future", "ego_future_valid", "command", "map_masks", "occ_valid")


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
    for k in OPTIONAL_STACKED:
        if all(k in s for s in samples):
            batch[k] = torch.stack([s[k] for s in samples])
    batch["img_shape"] = shapes.pop()
    batch["scene_seed"] = torch.tensor([s["scene_seed"] for s in samples], dtype=torch.int64)
    for k in ("scene_index", "frame_index"):
        if all(k in s for s in samples):
            batch[k] = torch.tensor([s[k] for s in samples], dtype=torch.int64)
    return batch


def preview(path, seed=0, index=0):
    """Save a figure: the cameras of frame t, and a BEV of the map rasters (drivable grey, lanes dark),
    LiDAR t, LiDAR t+3 (mapped into frame t), radar (colour = dt, arrows = v_comp), the GT boxes with
    velocities, their future centres (6 s) and the ego's future (3 s)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cfg = SceneConfig(map_hw=(128, 128))
    s = SyntheticScenes(cfg, seed, index + 1)[index]
    fig = plt.figure(figsize=(3 * cfg.n_cam, 11))
    for k in range(cfg.n_cam):
        ax = fig.add_subplot(3, cfg.n_cam, k + 1)
        ax.imshow(np.clip(s["images"][-1, k].permute(1, 2, 0).numpy() * 0.25 + 0.5, 0, 1))
        ax.set_title(f"cam {k} (yaw {360 * k / cfg.n_cam:.0f} deg)")
        ax.axis("off")
    ax = fig.add_subplot(3, 1, (2, 3))
    x0, y0, _, x1, y1, _ = cfg.pc_range
    mm = s["map_masks"].numpy()
    ax.imshow(0.25 * mm[0] + 0.5 * mm[4], origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", vmin=0, vmax=1.2)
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
    for b, lab, fut, ok in zip(bx, s["labels"].numpy(), s["future_centres"].numpy(), s["future_valid"].numpy()):
        c = box_corners_xy(b[None, :2], b[None, 3:5] / 2, b[None, 6])[0]
        ax.plot(*np.vstack([c, c[:1]]).T, c="tab:green", lw=1)
        ax.plot(*np.vstack([b[:2], fut[ok]]).T, c="tab:purple", lw=0.8)
        ax.text(b[0], b[1], CLASSES[lab][:3], fontsize=7)
    ego = s["ego_future"].numpy()[s["ego_future_valid"].numpy()]
    ax.plot(*np.vstack([[0, 0], ego]).T, "o-", c="k", ms=2, lw=1.2,
            label=f"ego future ({targets.COMMANDS[int(s['command'])]})")
    ax.set_xlim(x0 - 10, x1 + 10)
    ax.set_ylim(y0 - 5, y1 + 5)
    ax.set_aspect("equal")
    for h in ax.legend(loc="upper right", fontsize=8).legend_handles:
        if hasattr(h, "set_sizes"):
            h.set_sizes([30])
    ax.set_title(f"BEV in frame t (scene {s['scene_index']}, keyframe {s['frame_index']}); arrows: 0.5 s of v_comp "
                 "(blue), box velocity (red); purple: 6 s futures")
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
