"""nuScenes reader for CRISP: the official layout read directly (no devkit), the batch of SyntheticScenes.

Layout under `dataroot` (paths of files come from sample_data.filename, relative to dataroot):
    <version>/*.json        the 13 tables; the reader loads scene, sample, sample_data, ego_pose,
                            calibrated_sensor, sensor, sample_annotation, instance, category, attribute, log
    maps/expansion/<location>.json   the map expansion (v1.3) of each log location, for map_masks
    samples/<CHANNEL>/...   keyframes (is_key_frame): CAM_* .jpg, LIDAR_TOP .pcd.bin, RADAR_* .pcd
    sweeps/<CHANNEL>/...    the sample_data between keyframes (radar sweeps at ~13 Hz, LiDAR at 20 Hz)

Frames. Rotations are quaternions (w, x, y, z); calibrated_sensor maps sensor -> ego at the time of
its sample_data, ego_pose maps ego -> global. A frame is a keyframe (sample, 2 Hz); its ego frame is
the ego_pose of its LIDAR_TOP sample_data and its time t_frame that sample_data's timestamp (us).
The nuScenes ego frame is x forward, y left, z up, as the repo's.

Sample fields: the dict of data.SyntheticScenes.__getitem__ (shapes in its docstring), built from:
- images      keyframe JPEG of each camera, resized to img_hw (bilinear, no crop: the aspect may
              change, lidar2img accounts for it), (rgb / 255 - mean) / std, ImageNet mean/std.
- lidar2img   K' @ cam_from_ego(t_cam) @ ego(t_cam)_from_global @ global_from_ego(t_frame), K' the
              camera_intrinsic with rows 0 / 1 scaled by W' / W and H' / H.
- radar       per radar channel its keyframe sample_data and `prev` sweeps, n_sweeps in all (fewer
              at the start of a chain), sensor -> ego(t_sweep) -> global -> ego(t_frame); positions
              (z kept) with the full transform, (vx_comp, vy_comp) with its rotation; dt = t_frame -
              t_sweep in s, clamped at 0 (a radar keyframe may be stamped ms after LIDAR_TOP).
              radar_filters: the devkit's defaults, invalid_state in [0], dyn_prop in 0..6,
              ambig_state in [3]. Points with a non-finite x, y or z are dropped (an empty official
              file holds one NaN point).
- ego_state   (vx, vy, ax, ay, yaw_rate) in ego(t_frame): derivatives at t_frame of the quadratic
              through three ego poses of the LIDAR_TOP chain, the frame's and the nearest ones at
              least EGO_DT before and after (two after / before at a chain end; a line through two).
- hist_cur_to_prev, fut_cur_to_prev   inv(P_{j-1}) @ P_j, P_j = global_from_ego of frame j; the identity
              for a history step padded by repeating a keyframe (NuScenesScenes' pad_history).
- lidar_points  LIDAR_TOP keyframe .pcd.bin (float32 x, y, z, intensity, ring; points with a non-finite
              x, y or z dropped, as for radar) -> ego frame by its calibrated_sensor; points inside
              ego_box (EGO_BOX: the Renault Zoe body, ego frame at the rear axle, with margin) removed.
              lidar_origin: the calibrated_sensor translation.
              With lidar_sweeps = n > 0 (ViDAR's training targets: CustomLoadPointsFromMultiSweeps,
              sweeps_num 2, not random: the sweeps nearest in time among the keyframe's previous
              ones) the n previous sample_data of the LIDAR_TOP chain are added, each sensor ->
              ego(t_sweep) -> global -> ego(t_frame), its ego-body points removed in its own ego
              frame (as ViDAR masks them in the sweep's sensor frame); fewer at a chain start. The
              1 m thinning (losses.thin_points) comes after, in the model. lidar_origin stays the
              keyframe's sensor origin (ViDAR's rays, too, start at the keyframe's LiDAR).
- boxes, labels   sample_annotation of the current keyframe whose category has a detection class
              (CATEGORY_TO_CLASS, the devkit's detection mapping; others dropped), centre inside
              pc_range (x, y), global -> ego(t_frame); size (w, l, h) -> (l, w, h); yaw from the
              quaternion; velocity as the devkit's box_velocity (centred difference of the prev /
              next annotations, one-sided at a track end, none if > 1.5 s apart, 3 s centred) rotated
              into the ego frame; no velocity -> (0, 0), as mmdet3d does.
- attributes, num_pts, velocity_valid   per box: its attribute (data.ATTRIBUTE_NAMES index, -1 none),
              num_lidar_pts + num_radar_pts, and whether box_velocity exists; bike_racks (R, 7) the
              sample's bicycle racks (x, y, z, l, w, h, yaw): what the devkit's evaluation reads
              (detect.evaluate_detections).
- sample_token, ego_to_global   the keyframe's sample token and (4, 4) float64 global_from_ego: what
              a nuScenes submission needs (detect.nuscenes_submission).
- scene_seed  the dataset index.

Downstream targets (targets.py, UniAD's definitions; the synthetic world's fields, in ego(t_frame)):
- track_ids   (K,) per box, its instance's index in instance.json (stable over a scene).
- future_centres, future_valid   (K, 12, 2), (K, 12): PredictHelper.get_future_for_agent(instance, sample,
              seconds=6, in_agent_frame=False) moved into ego(t_frame): the next annotations of the box's
              `next` chain, at most 12, while their sample is less than 6 s + 0.15 s (the devkit's BUFFER)
              after the current one, in chain order; the rest masked. As in the devkit (and UniAD's GT), an
              instance missing from a keyframe does not leave a gap: its later annotations move up a step.
              The chain must stay with its instance in the scene and go forward in time (ValueError), and
              each `next` must exist (MissingRecord).
- occ_boxes, occ_ids, occ_valid   per keyframe k .. k + 6 of the scene (OCC_GT_FRAMES): (K_f, 7) x, y, z, l, w,
              h, yaw of its annotations of UniAD's 7 vehicle classes (VEHICLE_NAMES; uncropped), their track
              ids; occ_valid False (and no boxes) for a keyframe past the scene's end.
- ego_future, ego_future_valid, command   (6, 2), (6,): the LIDAR_TOP ego_pose of the next 6 keyframes
              (sample.next), zero and masked past the scene's end; command = targets.driving_command.
- map_masks   (5, H, W) bool, map_hw = (H, W) cells over pc_range (MAP_LAYERS; see nuscenes_map.MapExpansion), from
              maps/expansion/<location>.json (the scene's log location) placed at the keyframe's ego pose
              (x, y, yaw of its ego_pose); map_hw=None: no map_masks and no map file needed.
- scene_index, frame_index   the scene's index (scenes in name order, scene_samples) and the keyframe's
              index in its scene; scene_token (nuScenes only).
The transforms are the full ego poses (as for boxes); UniAD and the devkit use the yaw alone
(convert_global_coords_to_local, patch_angle): equal on level poses, centimetres apart on a slope.

Missing tables, records or files raise FileNotFoundError / MissingRecord (a KeyError) / ValueError
naming the file or token. The tests read a small dataset in this layout written by tests/nuscenes_fixture.py
(`python -m tests.nuscenes_fixture --write_fixture DIR`); the official devkit opens it too.

Splits and the training pools: nuscenes_splits.py. The files and tables: nuscenes_files.py; the map
expansion: nuscenes_map.py.
"""
import math
import os
from collections import defaultdict

import numpy as np
import torch

from nuscenes_files import (RADAR_USED, MissingRecord, Tables, quat_to_matrix, read_lidar_bin, read_radar_pcd,
                            record_matrix)
from nuscenes_map import MAP_LOCATIONS, MapExpansion
from targets import (ATTRIBUTE_NAMES, MOTION_STEPS, NUSCENES_CLASSES, OCC_GT_FRAMES, PLAN_STEPS, VEHICLE_NAMES,
                     driving_command)

F32 = np.float32
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
CATEGORY_TO_CLASS = {  # the devkit's detection mapping (eval/detection); every other category is dropped
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.construction": "construction_vehicle",
    "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus", "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier", "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone"}
PREDICT_HZ, PREDICT_BUFFER = 2, 0.15          # the devkit's PredictHelper: 2 samples / s, 0.15 s time tolerance
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
EGO_BOX = (-1.0, -1.1, -1.0, 3.6, 1.1, 2.0)   # x, y, z min then max in the ego frame, m
EGO_DT = 0.25                                  # s, spacing of the poses differentiated for ego_state
FILTER_FIELDS = ("invalid_state", "dyn_prop", "ambig_state")


# ----------------------------------------------------------------------------- reader
class NuScenesScenes(torch.utils.data.Dataset):
    """Keyframes with `history` previous (padded at a scene start with pad_history) and `n_future` next
    keyframes in their scene, as samples of the SyntheticScenes format (module docstring). `scenes`: optional
    scene names to keep (scenes in name order). index[i]: the sample tokens of sample i's frames, oldest
    first; index_scene[i]: its scene's name (for splits: torch.utils.data.Subset).

    Index. Keyframe k of a scene of L keyframes (chain c_0 .. c_{L-1}) is a sample when
    k0 <= k <= L - 1 - n_future, with frames
        c_{max(0, k - history + j)}  for j = 0 .. history     (history, then the current keyframe c_k)
        c_{k + 1} .. c_{k + n_future}                          (future)
    k0 = history by default: every frame is a real keyframe (pretraining, forecasting). pad_history=True:
    k0 = 0, a scene's first keyframes get their missing history by repeating the scene's first keyframe,
    as BEVFormer starts a scene with the current frame as its own previous BEV; a repeated step is
    the same frame twice (images, radar, ego_state copied) and its hist_cur_to_prev is the identity.
    n_future = 0 gives no future frames: fut_cur_to_prev (0, 4, 4), lidar_points / lidar_origin of the
    current keyframe alone. pad_history=True with n_future=0 indexes every keyframe of the scenes:
    the detection evaluation's index (a nuScenes submission needs every sample of the split, and the
    detector reads no future frame).

    Scenes: n_scenes, scene_samples(s) (dataset indices in time order), chains[s] (the scene's sample
    tokens, sample.next from first_sample_token; ValueError if the chain leaves its scene, does not go
    forward in time or misses last_sample_token), index_frame[i] = (scene index, keyframe index).
    map_hw: the map_masks grid over pc_range ((200, 200): UniAD's canvas; nuscenes_splits.nuscenes_pool passes the model's
    bev_h, bev_w); every location's map file must exist (FileNotFoundError at construction), None for no
    map_masks."""

    def __init__(self, dataroot, version="v1.0-trainval", history=1, n_future=6, img_hw=(256, 704), n_sweeps=6,
                 pc_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), radar_filters=True, cameras=CAMERAS,
                 radars=RADARS, ego_box=EGO_BOX, img_mean=IMAGENET_MEAN, img_std=IMAGENET_STD, scenes=None,
                 lidar_sweeps=0, img_bgr=False, radar_doppler="compensated", pad_history=False, map_hw=(200, 200)):
        if history < 0 or n_future < 0 or n_sweeps < 1 or len(img_hw) != 2 or min(img_hw) < 1 or not cameras \
                or lidar_sweeps < 0 or (map_hw is not None and (len(map_hw) != 2 or min(map_hw) < 1)):
            raise ValueError(f"need history >= 0, n_future >= 0, n_sweeps >= 1, img_hw (H, W) >= 1, a camera, "
                             f"lidar_sweeps >= 0 and map_hw (H, W) >= 1 or None; got {history}, {n_future}, {n_sweeps}, "
                             f"{img_hw}, {cameras}, {lidar_sweeps}, {map_hw}")
        if len(pc_range) != 6 or len(ego_box) != 6:
            raise ValueError(f"pc_range and ego_box must be [x_min, y_min, z_min, x_max, y_max, z_max], got "
                             f"{pc_range}, {ego_box}")
        self.root, self.history, self.n_future, self.n_sweeps = dataroot, history, n_future, n_sweeps
        self.pad_history = pad_history
        self.img_hw, self.pc_range, self.ego_box = tuple(img_hw), tuple(pc_range), np.asarray(ego_box, np.float64)
        self.radar_filters, self.cameras, self.radars = radar_filters, tuple(cameras), tuple(radars)
        self.mean, self.std = np.asarray(img_mean, F32), np.asarray(img_std, F32)
        self.lidar_sweeps, self.img_bgr = lidar_sweeps, img_bgr
        self.map_hw = None if map_hw is None else tuple(int(v) for v in map_hw)
        if radar_doppler not in ("compensated", "raw"):
            raise ValueError(f"radar_doppler: expected 'compensated' or 'raw', got {radar_doppler!r}")
        # the velocity fields read: vx_comp / vy_comp, or the raw Doppler vx / vy (relative to the sensor)
        self.radar_vel = ("vx_comp", "vy_comp") if radar_doppler == "compensated" else ("vx", "vy")
        self.db = db = Tables(dataroot, version)
        channel, self.key = {}, defaultdict(dict)                    # sample -> channel -> keyframe sample_data
        for sd in db.t["sample_data"].values():
            if sd["is_key_frame"]:
                cs = sd["calibrated_sensor_token"]
                if cs not in channel:
                    sensor = db.get("calibrated_sensor", cs, f"sample_data {sd['token']!r}")["sensor_token"]
                    channel[cs] = db.get("sensor", sensor, f"calibrated_sensor {cs!r}")["channel"]
                self.key[sd["sample_token"]][channel[cs]] = sd["token"]
        self.anns = defaultdict(list)
        for ann in db.t["sample_annotation"].values():
            self.anns[ann["sample_token"]].append(ann["token"])
        self._index_scenes(scenes, pad_history)
        self.instance_index = {tok: n for n, tok in enumerate(db.t["instance"])}   # track ids: instance.json order
        self.maps, self._occ_class = {}, {}
        if self.map_hw is not None:                                    # fail early on a missing map file
            self._check_maps()

    def _index_scenes(self, scenes, pad_history):
        """The index (class docstring) of the scenes named in `scenes` (None: every scene), in name order."""
        db, history, n_future = self.db, self.history, self.n_future
        self.index, self.index_scene = [], []                          # sample tokens, scene name (class docstring)
        self.scene_tokens, self.chains, self.index_frame, self._scene_index = [], [], [], []
        self.frame_of, self.location = {}, []                          # sample -> (scene index, keyframe index)
        for scene in sorted(db.t["scene"].values(), key=lambda r: r["name"]):
            if scenes is not None and scene["name"] not in scenes:
                continue
            chain = self._scene_chain(scene)
            si = len(self.chains)
            self.scene_tokens.append(scene["token"])
            self.chains.append(chain)
            log = db.get("log", scene["log_token"], f"log_token of scene {scene['name']!r}")
            self.location.append(log.get("location"))
            self.frame_of.update({tok: (si, k) for k, tok in enumerate(chain)})
            self._scene_index.append([])
            for k in range(0 if pad_history else history, len(chain) - n_future):
                self._scene_index[si].append(len(self.index))
                self.index.append([chain[max(0, k - history + j)] for j in range(history + 1)]
                                  + chain[k + 1:k + 1 + n_future])
                self.index_scene.append(scene["name"])
                self.index_frame.append((si, k))

    def _check_maps(self):
        """Every scene's log location is a nuScenes map location with its map expansion file."""
        db = self.db
        for si, loc in enumerate(self.location):
            if loc not in MAP_LOCATIONS:
                raise ValueError(f"log {db.t['scene'][self.scene_tokens[si]]['log_token']!r} of scene "
                                 f"{db.t['scene'][self.scene_tokens[si]]['name']!r}: location {loc!r} is not a "
                                 f"nuScenes map location {MAP_LOCATIONS}")
            if not os.path.isfile(self._map_path(loc)):
                MapExpansion(self._map_path(loc))                      # raises FileNotFoundError naming the file

    def _scene_chain(self, scene):
        """A scene's sample tokens in time order (sample.next from first_sample_token); ValueError if a sample
        is of another scene or not later than the previous one, or the chain misses last_sample_token."""
        chain, tok, t_prev = [], scene["first_sample_token"], -math.inf
        while tok:
            rec = self.db.get("sample", tok, f"sample chain of scene {scene['name']!r}")
            if rec["scene_token"] != scene["token"] or rec["timestamp"] <= t_prev:
                raise ValueError(f"sample {tok!r} in the sample.next chain of scene {scene['name']!r}: expected a "
                                 f"sample of that scene later than {t_prev} us, got scene {rec['scene_token']!r} at "
                                 f"{rec['timestamp']} us")
            chain.append(tok)
            t_prev, tok = rec["timestamp"], rec["next"]
        if scene.get("last_sample_token", chain[-1]) != chain[-1]:
            raise ValueError(f"scene {scene['name']!r}: its sample.next chain ends at {chain[-1]!r}, not at its "
                             f"last_sample_token {scene['last_sample_token']!r}")
        return chain

    @property
    def n_scenes(self):
        return len(self.chains)

    def scene_samples(self, scene_index):
        """The dataset indices of scene `scene_index` (0 .. n_scenes - 1, scenes in name order) in time order."""
        if not 0 <= scene_index < len(self.chains):
            raise IndexError(f"scene index {scene_index} out of range [0, {len(self.chains)})")
        return list(self._scene_index[scene_index])

    def __len__(self):
        return len(self.index)

    # ---- records and files
    def keyframe_data(self, sample, ch):
        """The keyframe sample_data record of channel ch (e.g. "LIDAR_TOP") of sample token `sample`."""
        tok = self.key.get(sample, {}).get(ch)
        if tok is None:
            raise MissingRecord(f"sample {sample!r} has no {ch} keyframe sample_data in {self.db.dir}")
        return self.db.t["sample_data"][tok]

    def ego_pose(self, sd):
        """(4, 4) float64 global_from_ego of sample_data record sd (its ego_pose)."""
        return record_matrix(self.db.get("ego_pose", sd["ego_pose_token"], f"ego_pose_token of sample_data "
                                                                            f"{sd['token']!r}"))

    def calibration(self, sd):
        """The calibrated_sensor record (sensor -> ego) of sample_data record sd."""
        return self.db.get("calibrated_sensor", sd["calibrated_sensor_token"],
                           f"calibrated_sensor_token of sample_data {sd['token']!r}")

    def file_path(self, sd):
        """The path of sample_data record sd's file under the dataroot; FileNotFoundError if it is missing."""
        path = os.path.join(self.root, sd["filename"])
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path} (file of sample_data {sd['token']!r}) does not exist")
        return path

    def _step(self, sd, key):
        return self.db.get("sample_data", sd[key], f"{key} of sample_data {sd['token']!r}") if sd[key] else None

    # ---- fields
    def _camera(self, sd, frame_pose, out):
        """Decode the image into out (3, H', W') float32 (normalised); -> lidar2img (4, 4) float64 for the
        frame's ego frame."""
        from PIL import Image
        path, (H2, W2) = self.file_path(sd), self.img_hw
        try:
            with Image.open(path) as im:
                W, H = im.size
                s = max([1] + [d for d in (2, 4, 8) if W % d == 0 and H % d == 0 and W // d >= W2 and H // d >= H2])
                if s > 1:                                              # JPEG: decode at exactly 1 / s (faster)
                    im.draft("RGB", (W // s, H // s))
                out[:] = np.asarray(im.convert("RGB").resize((W2, H2), Image.BILINEAR)).transpose(2, 0, 1)
        except OSError as e:
            raise ValueError(f"{path}: cannot decode the image ({e})") from None
        cs = self.calibration(sd)
        k = np.asarray(cs["camera_intrinsic"], np.float64)
        if k.shape != (3, 3):
            raise ValueError(f"calibrated_sensor {cs['token']!r}: camera_intrinsic must be 3 x 3, got {k.shape}")
        k4 = np.eye(4)
        k4[:3, :3] = np.diag([W2 / W, H2 / H, 1.0]) @ k
        cam_from_global = np.linalg.inv(self.ego_pose(sd) @ record_matrix(cs))
        out -= 255 * self.mean[:, None, None]                          # in place: (rgb / 255 - mean) / std
        out *= 1 / (255 * self.std[:, None, None])
        if self.img_bgr:                                               # caffe-style weights read BGR
            out[:] = out[::-1].copy()
        return k4 @ cam_from_global @ frame_pose

    def _radar(self, sample, frame_pose, t_frame):
        """-> (N, 7) x, y, z, rcs, vx_comp, vy_comp, dt of all radars x n_sweeps in the frame's ego frame."""
        to_frame, out = np.linalg.inv(frame_pose), []
        need = RADAR_USED[:4] + self.radar_vel + (FILTER_FIELDS if self.radar_filters else ())
        for ch in self.radars:
            sd = self.keyframe_data(sample, ch)
            for _ in range(self.n_sweeps):
                p = read_radar_pcd(self.file_path(sd), need)
                if self.radar_filters:
                    p = p[(p["invalid_state"] == 0) & (p["dyn_prop"] >= 0) & (p["dyn_prop"] <= 6)
                          & (p["ambig_state"] == 3)]
                a = to_frame @ self.ego_pose(sd) @ record_matrix(self.calibration(sd))   # sensor -> ego(t_frame)
                xyz = np.stack([p["x"], p["y"], p["z"]], 1).astype(np.float64) @ a[:3, :3].T + a[:3, 3]
                vel = np.stack([p[f] for f in self.radar_vel], 1).astype(np.float64) @ a[:2, :2].T  # (vx, vy, 0) rotated
                dt = max(0.0, (t_frame - sd["timestamp"]) * 1e-6)
                out.append(np.concatenate([xyz, p["rcs"][:, None], vel, np.full((len(p), 1), dt)], 1))
                sd = self._step(sd, "prev")
                if sd is None:
                    break
        return torch.from_numpy(np.concatenate(out).astype(F32))

    def _neighbour(self, sd, key):
        """The first sample_data along `key` at least EGO_DT away, else the farthest one (None at an end)."""
        cur = self._step(sd, key)
        while cur is not None and abs(cur["timestamp"] - sd["timestamp"]) < EGO_DT * 1e6 and cur[key]:
            cur = self._step(cur, key)
        return cur

    def _ego_state(self, sd):
        """(5,) vx, vy, ax, ay, yaw_rate of the LIDAR_TOP sample_data's ego frame (module docstring)."""
        prev, nxt = self._neighbour(sd, "prev"), self._neighbour(sd, "next")
        nodes = [n for n in (prev, sd, nxt) if n is not None]
        if len(nodes) == 2:                                           # chain end: two on the other side
            far = self._neighbour(nodes[0], "prev") if nxt is None else self._neighbour(nodes[-1], "next")
            nodes = ([far] if nxt is None else []) + nodes + ([far] if prev is None else [])
            nodes = [n for n in nodes if n is not None]
        if len(nodes) < 2:
            return np.zeros(5)
        poses = np.stack([self.ego_pose(n) for n in nodes])              # (n, 4, 4)
        ts = np.array([(n["timestamp"] - sd["timestamp"]) * 1e-6 for n in nodes])
        yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
        c = np.polyfit(ts, np.column_stack([poses[:, :2, 3], yaw]), len(nodes) - 1)  # (deg + 1, 3), high first
        d1, d2 = c[-2], (2 * c[-3] if len(nodes) == 3 else np.zeros(3))
        rot = self.ego_pose(sd)[:2, :2]                                   # ego -> global, in the plane
        return np.concatenate([rot.T @ d1[:2], rot.T @ d2[:2], d1[2:]])

    def _lidar_scan(self, sd):
        """One LIDAR_TOP sample_data -> (M, 3) points in its own ego frame without ego-box points."""
        a = record_matrix(self.calibration(sd))
        p = read_lidar_bin(self.file_path(sd))[:, :3].astype(np.float64) @ a[:3, :3].T + a[:3, 3]
        inside = ((p >= self.ego_box[:3]) & (p <= self.ego_box[3:])).all(1)
        return p[~inside]

    def _lidar(self, sd, n_sweeps=0):
        """-> (M, 3) points of the keyframe sd plus its n_sweeps previous LIDAR_TOP sweeps in sd's ego
        frame (module docstring), (3,) keyframe sensor origin."""
        pts, frame_pose, cur = [self._lidar_scan(sd)], self.ego_pose(sd), sd
        for _ in range(n_sweeps):
            cur = self._step(cur, "prev")
            if cur is None:
                break
            a = np.linalg.inv(frame_pose) @ self.ego_pose(cur)               # ego(t_sweep) -> ego(t_frame)
            pts.append(self._lidar_scan(cur) @ a[:3, :3].T + a[:3, 3])
        return np.concatenate(pts).astype(F32), record_matrix(self.calibration(sd))[:3, 3]

    def _velocity(self, ann):
        """Global velocity (3,) of an annotation, the devkit's box_velocity; NaN when it has none."""
        ref = f"sample_annotation {ann['token']!r}"
        first = self.db.get("sample_annotation", ann["prev"], ref) if ann["prev"] else ann
        last = self.db.get("sample_annotation", ann["next"], ref) if ann["next"] else ann
        if first is last:
            return np.full(3, np.nan)
        t0, t1 = (self.db.get("sample", a["sample_token"], f"sample_annotation {a['token']!r}")["timestamp"] * 1e-6
                  for a in (first, last))
        if t1 - t0 > 1.5 * (2 if ann["prev"] and ann["next"] else 1):
            return np.full(3, np.nan)
        return (np.asarray(last["translation"]) - np.asarray(first["translation"])) / (t1 - t0)

    def boxes(self, sample, frame_pose):
        """-> boxes (K, 9), labels (K,) of the sample's annotations in the frame's ego frame, and the
        devkit's evaluation fields: attributes (K,) ATTRIBUTE_NAMES index (-1: none), num_pts (K,)
        num_lidar_pts + num_radar_pts, velocity_valid (K,) (box_velocity was not NaN); and bike_racks
        (R, 7) x, y, z, l, w, h, yaw of the sample's static_object.bicycle_rack annotations (all, uncropped)."""
        inv, rows, labels, extra, racks, toks = np.linalg.inv(frame_pose), [], [], [], [], []
        for tok in self.anns.get(sample, []):
            ann = self.db.t["sample_annotation"][tok]
            inst = self.db.get("instance", ann["instance_token"], f"sample_annotation {tok!r}")
            name = self.db.get("category", inst["category_token"], f"instance {inst['token']!r}")["name"]
            if name not in CATEGORY_TO_CLASS and name != "static_object.bicycle_rack":
                continue
            c = inv[:3, :3] @ ann["translation"] + inv[:3, 3]
            r = inv[:3, :3] @ quat_to_matrix(ann["rotation"])
            if name == "static_object.bicycle_rack":                    # for the devkit's bike-rack filter
                w, l, h = ann["size"]
                racks.append([*c, l, w, h, math.atan2(r[1, 0], r[0, 0])])
                continue
            v = inv[:3, :3] @ np.nan_to_num(self._velocity(ann))       # no velocity -> 0
            w, l, h = ann["size"]
            rows.append([*c, l, w, h, math.atan2(r[1, 0], r[0, 0]), v[0], v[1]])
            labels.append(NUSCENES_CLASSES.index(CATEGORY_TO_CLASS[name]))
            toks.append(tok)
            attrs = [self.db.get("attribute", a, f"sample_annotation {tok!r}")["name"] for a in ann["attribute_tokens"]]
            if len(attrs) > 1:                                          # as the devkit's load_gt
                raise ValueError(f"sample_annotation {tok!r}: expected at most one attribute, got {attrs}")
            extra.append((ATTRIBUTE_NAMES.index(attrs[0]) if attrs else -1,
                          ann["num_lidar_pts"] + ann["num_radar_pts"], np.isfinite(self._velocity(ann)[:2]).all()))
        boxes, labels = np.asarray(rows, np.float64).reshape(-1, 9), np.asarray(labels, np.int64)
        attr, num_pts, vel_ok = (np.asarray(v).reshape(len(labels)) for v in zip(*extra)) if extra else [np.zeros(0)] * 3
        x0, y0, _, x1, y1, _ = self.pc_range
        keep = (boxes[:, 0] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] <= y1)
        return (torch.from_numpy(boxes[keep].astype(F32)), torch.from_numpy(labels[keep]),
                {"attributes": torch.from_numpy(attr[keep].astype(np.int64)),
                 "num_pts": torch.from_numpy(num_pts[keep].astype(np.int64)),
                 "velocity_valid": torch.from_numpy(vel_ok[keep].astype(bool)),
                 "bike_racks": torch.from_numpy(np.asarray(racks, np.float64).reshape(-1, 7).astype(F32))},
                [t for t, k in zip(toks, keep) if k])

    # ---- downstream targets (UniAD's motion, occupancy, planning and map GT)
    def _track_id(self, ann):
        tok = ann["instance_token"]
        if tok not in self.instance_index:
            raise MissingRecord(f"instance.json in {self.db.dir} has no record with token {tok!r} (from "
                                f"sample_annotation {ann['token']!r})")
        return self.instance_index[tok]

    def _future_annotations(self, ann):
        """The annotations PredictHelper.get_future_for_agent(seconds=MOTION_STEPS / PREDICT_HZ) returns: the
        `next` chain's records, at most MOTION_STEPS, while their sample is less than that many seconds + the
        devkit's 0.15 s buffer after ann's sample (sample timestamps). MissingRecord on a `next` token that
        sample_annotation.json lacks, ValueError on a chain that changes instance or scene or does not go
        forward in time."""
        sample = self.db.get("sample", ann["sample_token"], f"sample_annotation {ann['token']!r}")
        t0, limit, out, cur = sample["timestamp"], MOTION_STEPS / PREDICT_HZ + PREDICT_BUFFER, [], ann
        t_cur = t0
        while len(out) < MOTION_STEPS and cur["next"]:
            nxt = self.db.get("sample_annotation", cur["next"], f"next of sample_annotation {cur['token']!r}")
            rec = self.db.get("sample", nxt["sample_token"], f"sample_annotation {nxt['token']!r}")
            if nxt["instance_token"] != ann["instance_token"] or rec["scene_token"] != sample["scene_token"] \
                    or rec["timestamp"] <= t_cur:
                raise ValueError(
                    f"sample_annotation {nxt['token']!r}, next of {cur['token']!r}: an instance's chain must stay "
                    f"with its instance {ann['instance_token']!r} in scene {sample['scene_token']!r} and go forward "
                    f"in time (after {t_cur} us); got instance {nxt['instance_token']!r}, scene "
                    f"{rec['scene_token']!r} at {rec['timestamp']} us")
            if (rec["timestamp"] - t0) * 1e-6 >= limit:                 # the devkit keeps t - t0 < seconds + buffer
                break
            out.append(nxt)
            cur, t_cur = nxt, rec["timestamp"]
        return out

    def _occ_boxes(self, sample, inv):
        """-> (K_f, 7) x, y, z, l, w, h, yaw (the ego frame of inv = ego_from_global) and (K_f,) track ids of
        a keyframe's annotations of the VEHICLE_NAMES, every one (uncropped)."""
        rows, ids = [], []
        for tok in self.anns.get(sample, []):
            ann = self.db.t["sample_annotation"][tok]
            inst = ann["instance_token"]
            if inst not in self._occ_class:
                rec = self.db.get("instance", inst, f"sample_annotation {tok!r}")
                name = self.db.get("category", rec["category_token"], f"instance {inst!r}")["name"]
                self._occ_class[inst] = CATEGORY_TO_CLASS.get(name) in VEHICLE_NAMES
            if not self._occ_class[inst]:
                continue
            c = inv[:3, :3] @ ann["translation"] + inv[:3, 3]
            r = inv[:3, :3] @ quat_to_matrix(ann["rotation"])
            w, l, h = ann["size"]
            rows.append([*c, l, w, h, math.atan2(r[1, 0], r[0, 0])])
            ids.append(self._track_id(ann))
        return (torch.from_numpy(np.asarray(rows, np.float64).reshape(-1, 7).astype(F32)),
                torch.tensor(ids, dtype=torch.int64))

    def _map(self, location):
        if location not in self.maps:
            self.maps[location] = MapExpansion(self._map_path(location))
        return self.maps[location]

    def _map_path(self, location):
        return os.path.join(self.root, "maps", "expansion", f"{location}.json")

    def _downstream(self, sample, frame_pose, ann_toks):
        """The downstream fields of keyframe `sample` (module docstring) for the boxes' annotations ann_toks."""
        si, k = self.frame_of[sample]
        chain, inv = self.chains[si], np.linalg.inv(frame_pose)
        fut = np.zeros((len(ann_toks), MOTION_STEPS, 2))
        fut_ok = np.zeros((len(ann_toks), MOTION_STEPS), bool)
        ids = []
        for n, tok in enumerate(ann_toks):
            ann = self.db.t["sample_annotation"][tok]
            ids.append(self._track_id(ann))
            for j, a in enumerate(self._future_annotations(ann)):
                fut[n, j] = (inv[:3, :3] @ a["translation"] + inv[:3, 3])[:2]
                fut_ok[n, j] = True
        occ = [self._occ_boxes(chain[k + j], inv) if k + j < len(chain) else
               (torch.zeros(0, 7), torch.zeros(0, dtype=torch.int64)) for j in range(OCC_GT_FRAMES)]
        ego = np.zeros((PLAN_STEPS, 2))
        ego_ok = np.arange(1, PLAN_STEPS + 1) + k < len(chain)
        for j in np.flatnonzero(ego_ok):
            ego[j] = (inv @ self.ego_pose(self.keyframe_data(chain[k + 1 + j], "LIDAR_TOP"))[:, 3])[:2]
        out = {
            "track_ids": torch.tensor(ids, dtype=torch.int64),
            "future_centres": torch.from_numpy(fut.astype(F32)),
            "future_valid": torch.from_numpy(fut_ok),
            "occ_boxes": [b for b, _ in occ],
            "occ_ids": [i for _, i in occ],
            "occ_valid": torch.from_numpy(k + np.arange(OCC_GT_FRAMES) < len(chain)),
            "ego_future": torch.from_numpy(ego.astype(F32)),
            "ego_future_valid": torch.from_numpy(ego_ok),
            "command": torch.tensor(driving_command(ego, ego_ok), dtype=torch.int64),
            "scene_index": si,
            "frame_index": k,
            "scene_token": self.scene_tokens[si],
        }
        if self.map_hw is not None:
            pose = (frame_pose[0, 3], frame_pose[1, 3], math.atan2(frame_pose[1, 0], frame_pose[0, 0]))
            out["map_masks"] = torch.from_numpy(self._map(self.location[si]).masks(np.asarray(pose), self.pc_range,
                                                                                   self.map_hw))
        return out

    def __getitem__(self, i):
        return self.sample(i, self.lidar_sweeps)

    def sample(self, i, lidar_sweeps=0):
        """Sample i with lidar_sweeps previous LiDAR sweeps aggregated into each target frame."""
        if not 0 <= i < len(self.index):
            raise IndexError(f"sample index {i} out of range [0, {len(self.index)})")
        frames, T_in = self.index[i], self.history + 1
        lidar_sd = [self.keyframe_data(s, "LIDAR_TOP") for s in frames]
        P = np.stack([self.ego_pose(sd) for sd in lidar_sd])             # (F, 4, 4) global_from_ego per frame
        cur_to_prev = np.linalg.inv(P[:-1]) @ P[1:]                    # (F-1, 4, 4) frame j+1 -> j
        repeated = [j for j in range(1, len(frames)) if frames[j] == frames[j - 1]]   # padded history steps
        cur_to_prev[[j - 1 for j in repeated]] = np.eye(4)             # exactly: the same pose twice
        images = np.empty((T_in, len(self.cameras), 3, *self.img_hw), F32)
        l2i, radar, ego = np.empty((T_in, len(self.cameras), 4, 4)), [], []
        for j in range(T_in):
            if j in repeated:                                          # the same keyframe again: copy it
                images[j], l2i[j] = images[j - 1], l2i[j - 1]
                radar.append(radar[-1].clone())
                ego.append(ego[-1])
                continue
            for n, ch in enumerate(self.cameras):
                l2i[j, n] = self._camera(self.keyframe_data(frames[j], ch), P[j], images[j, n])
            radar.append(self._radar(frames[j], P[j], lidar_sd[j]["timestamp"]))
            ego.append(self._ego_state(lidar_sd[j]))
        lidar = [self._lidar(sd, lidar_sweeps) for sd in lidar_sd[T_in - 1:]]
        boxes, labels, box_eval, ann_toks = self.boxes(frames[T_in - 1], P[T_in - 1])
        return {
            "images": torch.from_numpy(images),                                         # (T_in, N_cam, 3, H, W)
            "lidar2img": torch.from_numpy(l2i.astype(F32)),                             # (T_in, N_cam, 4, 4)
            "img_shape": self.img_hw,
            "radar": radar,
            "ego_state": torch.from_numpy(np.stack(ego).astype(F32)),                   # (T_in, 5)
            "hist_cur_to_prev": torch.from_numpy(np.concatenate([np.eye(4)[None], cur_to_prev[:T_in - 1]]).astype(F32)),
            "fut_cur_to_prev": torch.from_numpy(cur_to_prev[T_in - 1:].astype(F32)),  # (T_f, 4, 4)
            "lidar_points": [torch.from_numpy(p) for p, _ in lidar],
            "lidar_origin": torch.from_numpy(np.stack([o for _, o in lidar]).astype(F32)),  # (T_f + 1, 3)
            "boxes": boxes,
            "labels": labels,
            **box_eval,                                 # attributes, num_pts, velocity_valid, bike_racks
            "sample_token": frames[T_in - 1],                            # for a nuScenes submission
            "timestamp": int(self.db.get("sample", frames[T_in - 1], "sample")["timestamp"]),   # us, the devkit's clock
            "ego_to_global": torch.from_numpy(P[T_in - 1]),             # (4, 4) float64, LIDAR_TOP ego pose
            "scene_seed": i,
            **self._downstream(frames[T_in - 1], P[T_in - 1], ann_toks),
        }
