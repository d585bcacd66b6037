"""nuScenes reader for CRISP: the official layout read directly (no devkit), the batch of SyntheticScenes.

Layout under `dataroot` (paths of files come from sample_data.filename, relative to dataroot):
    <version>/*.json        the 13 tables; the reader loads scene, sample, sample_data, ego_pose,
                            calibrated_sensor, sensor, sample_annotation, instance, category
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
- hist_cur_to_prev, fut_cur_to_prev   inv(P_{j-1}) @ P_j, P_j = global_from_ego of frame j.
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

Missing tables, records or files raise FileNotFoundError / MissingRecord (a KeyError) / ValueError
naming the file or token. `write_fixture` writes a small dataset in this layout from SyntheticScenes
(`python nuscenes_data.py --write_fixture DIR`); the official devkit opens it too.

Splits. `split_scenes(version, split)` gives the official scene names of nuscenes_splits.json (the
devkit's nuscenes/utils/splits.py lists: v1.0-trainval train 700 / val 150, v1.0-mini mini_train 8 /
mini_val 2); any other version needs a file of val scene names (one per line or whitespace-separated).
"""
import hashlib
import json
import math
import os
from collections import defaultdict

import numpy as np
import torch

from data import ATTRIBUTE_NAMES, F32, SceneConfig, SyntheticScenes, cast_rays, pose_matrix

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
READ_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
               "instance", "category", "attribute")
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
NUSCENES_CLASSES = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle",
                    "pedestrian", "traffic_cone")
CATEGORY_TO_CLASS = {  # the devkit's detection mapping (eval/detection); every other category is dropped
    "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.construction": "construction_vehicle",
    "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus", "vehicle.trailer": "trailer",
    "movable_object.barrier": "barrier", "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone"}
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
EGO_BOX = (-1.0, -1.1, -1.0, 3.6, 1.1, 2.0)   # x, y, z min then max in the ego frame, m
EGO_DT = 0.25                                  # s, spacing of the poses differentiated for ego_state
RADAR_FIELDS = ("x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp", "is_quality_valid",
                "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0", "vx_rms", "vy_rms")
RADAR_SIZE = (4, 4, 4, 1, 2, 4, 4, 4, 4, 4, 1, 1, 1, 1, 1, 1, 1, 1)
RADAR_TYPE = "FFFIIFFFFFIIIIIIII"
PCD_KIND = {"F": "f", "I": "i", "U": "u"}     # PCD TYPE -> numpy kind (little-endian)
RADAR_DTYPE = np.dtype([(n, f"<{PCD_KIND[t]}{s}") for n, s, t in zip(RADAR_FIELDS, RADAR_SIZE, RADAR_TYPE)])  # 43 B
RADAR_USED = ("x", "y", "z", "rcs", "vx_comp", "vy_comp")
FILTER_FIELDS = ("invalid_state", "dyn_prop", "ambig_state")


class MissingRecord(KeyError):
    """A token that a table does not hold; the message names the table, the token and its referrer."""

    def __str__(self):
        return str(self.args[0])


# ----------------------------------------------------------------------------- geometry
def quat_to_matrix(q):
    """Quaternion (w, x, y, z) -> (3, 3) rotation matrix (normalised first)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(r):
    """(3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0. P[i, j] = 4 q_i q_j; the row of
    the largest diagonal entry gives q without cancellation."""
    p = np.array([[1 + r[0, 0] + r[1, 1] + r[2, 2], r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]],
                  [r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]],
                  [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]],
                  [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 - r[0, 0] - r[1, 1] + r[2, 2]]])
    k = int(np.argmax(np.diag(p)))
    q = p[k] / (2 * math.sqrt(p[k, k]))
    return q if q[0] >= 0 else -q


def record_matrix(rec):
    """calibrated_sensor (sensor -> ego) or ego_pose (ego -> global) record -> (4, 4) float64."""
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = quat_to_matrix(rec["rotation"]), rec["translation"]
    return m


def yaw_matrix(x, y, z, yaw):
    m = np.eye(4)
    m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    m[:3, 3] = x, y, z
    return m


# ----------------------------------------------------------------------------- files
def read_radar_pcd(path, required=RADAR_USED):
    """Binary radar PCD -> structured array (N,) with the header's fields (RADAR_DTYPE for official
    files); rows with a non-finite x, y or z dropped. ValueError naming the file on a bad header,
    a missing `required` field or a payload shorter than POINTS x point size."""
    with open(path, "rb") as f:
        data = f.read()
    header, pos = {}, 0
    for _ in range(16):                                                # official headers have 11 lines
        end = data.find(b"\n", pos)
        if end < 0:
            raise ValueError(f"{path}: PCD header ends before its DATA line")
        line, pos = data[pos:end].decode("ascii", "replace").strip(), end + 1
        if line and not line.startswith("#"):
            key, *vals = line.split()
            header[key] = vals
            if key == "DATA":
                break
    else:
        raise ValueError(f"{path}: no DATA line in the PCD header")
    try:
        names, types, sizes = header["FIELDS"], header["TYPE"], [int(s) for s in header["SIZE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        width, height = int(header["WIDTH"][0]), int(header["HEIGHT"][0])
        n = int(header.get("POINTS", [width])[0])
        dtype = np.dtype([(nm, f"<{PCD_KIND[t]}{s}") for nm, s, t in zip(names, sizes, types)])
    except (KeyError, IndexError, ValueError, TypeError) as e:
        raise ValueError(f"{path}: bad PCD header {header} ({e!r})") from None
    if header["DATA"] != ["binary"] or height != 1 or n != width or set(counts) != {1} or \
            not len(names) == len(types) == len(sizes) == len(counts):
        raise ValueError(f"{path}: need DATA binary, HEIGHT 1, POINTS = WIDTH, COUNT 1 and one SIZE / TYPE "
                         f"per field; got {header}")
    missing = [f for f in required if f not in names]
    if missing:
        raise ValueError(f"{path}: PCD lacks the fields {missing} (has {names})")
    if len(data) - pos < n * dtype.itemsize:
        raise ValueError(f"{path}: truncated PCD: {n} points x {dtype.itemsize} bytes need {n * dtype.itemsize} "
                         f"bytes after the header, the file has {len(data) - pos}")
    pts = np.frombuffer(data, dtype, count=n, offset=pos)
    return pts[np.isfinite(pts["x"]) & np.isfinite(pts["y"]) & np.isfinite(pts["z"])]


def write_radar_pcd(path, pts):
    """Structured array (N,) of RADAR_DTYPE -> official binary PCD: the 11-line header, 43 bytes per
    point and one trailing byte (the devkit's reader needs a byte after the last point). An empty
    cloud is written as one NaN point, as in the official data."""
    pts = np.asarray(pts, RADAR_DTYPE)
    if len(pts) == 0:
        pts = np.zeros(1, RADAR_DTYPE)
        pts["x"] = pts["y"] = pts["z"] = np.nan
    head = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(RADAR_FIELDS),
            "SIZE " + " ".join(map(str, RADAR_SIZE)), "TYPE " + " ".join(RADAR_TYPE), "COUNT" + " 1" * 18,
            f"WIDTH {len(pts)}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(pts)}", "DATA binary"]
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii") + pts.tobytes() + b"\n")


def read_lidar_bin(path):
    """LiDAR .pcd.bin -> float32 (N, 5) x, y, z, intensity, ring; rows with a non-finite x, y or z dropped,
    as read_radar_pcd does (a NaN point has no position to voxelise or ray to cast). ValueError naming
    the file unless its size is a multiple of 20 bytes."""
    size = os.path.getsize(path)
    if size % 20:
        raise ValueError(f"{path}: {size} bytes is not a multiple of 20 (float32 x, y, z, intensity, ring)")
    pts = np.fromfile(path, "<f4").reshape(-1, 5)
    return pts[np.isfinite(pts[:, :3]).all(1)]


class Tables:
    """The JSON tables of <dataroot>/<version>/ as token -> record dicts."""

    def __init__(self, dataroot, version, names=READ_TABLES):
        self.dir = os.path.join(dataroot, version)
        if not os.path.isdir(self.dir):
            raise FileNotFoundError(f"no table folder {self.dir} (dataroot / version)")
        self.t = {}
        for name in names:
            path = os.path.join(self.dir, name + ".json")
            if not os.path.isfile(path):
                raise FileNotFoundError(f"missing nuScenes table {path}")
            with open(path) as f:
                try:
                    self.t[name] = {r["token"]: r for r in json.load(f)}
                except (json.JSONDecodeError, KeyError, TypeError) as e:
                    raise ValueError(f"{path}: not a list of records with a token ({e!r})") from None

    def get(self, table, token, ref):
        rec = self.t[table].get(token)
        if rec is None:
            raise MissingRecord(f"{table}.json in {self.dir} has no record with token {token!r} (from {ref})")
        return rec


# ----------------------------------------------------------------------------- reader
class NuScenesScenes(torch.utils.data.Dataset):
    """Keyframes with `history` previous and `n_future` next keyframes in their scene, as samples of
    the SyntheticScenes format (module docstring). `scenes`: optional scene names to keep (scenes in
    name order). index[i]: the sample tokens of sample i's frames, oldest first; index_scene[i]: its
    scene's name (for splits: torch.utils.data.Subset)."""

    def __init__(self, dataroot, version="v1.0-trainval", history=1, n_future=6, img_hw=(256, 704), n_sweeps=6,
                 pc_range=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), radar_filters=True, cameras=CAMERAS,
                 radars=RADARS, ego_box=EGO_BOX, img_mean=IMAGENET_MEAN, img_std=IMAGENET_STD, scenes=None,
                 lidar_sweeps=0, img_bgr=False, radar_doppler="compensated"):
        if history < 0 or n_future < 1 or n_sweeps < 1 or len(img_hw) != 2 or min(img_hw) < 1 or not cameras \
                or lidar_sweeps < 0:
            raise ValueError(f"need history >= 0, n_future >= 1, n_sweeps >= 1, img_hw (H, W) >= 1, a camera and "
                             f"lidar_sweeps >= 0; got {history}, {n_future}, {n_sweeps}, {img_hw}, {cameras}, "
                             f"{lidar_sweeps}")
        if len(pc_range) != 6 or len(ego_box) != 6:
            raise ValueError(f"pc_range and ego_box must be [x_min, y_min, z_min, x_max, y_max, z_max], got "
                             f"{pc_range}, {ego_box}")
        self.root, self.history, self.n_future, self.n_sweeps = dataroot, history, n_future, n_sweeps
        self.img_hw, self.pc_range, self.ego_box = tuple(img_hw), tuple(pc_range), np.asarray(ego_box, np.float64)
        self.radar_filters, self.cameras, self.radars = radar_filters, tuple(cameras), tuple(radars)
        self.mean, self.std = np.asarray(img_mean, F32), np.asarray(img_std, F32)
        self.lidar_sweeps, self.img_bgr = lidar_sweeps, img_bgr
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
        self.index, self.index_scene, span = [], [], history + n_future + 1   # sample tokens, scene name
        for scene in sorted(db.t["scene"].values(), key=lambda r: r["name"]):
            if scenes is not None and scene["name"] not in scenes:
                continue
            chain, tok = [], scene["first_sample_token"]
            while tok:
                chain.append(tok)
                tok = db.get("sample", tok, f"scene {scene['name']!r}")["next"]
            self.index += [chain[k:k + span] for k in range(len(chain) - span + 1)]
            self.index_scene += [scene["name"]] * max(0, len(chain) - span + 1)

    def __len__(self):
        return len(self.index)

    # ---- records and files
    def _key_sd(self, sample, ch):
        tok = self.key.get(sample, {}).get(ch)
        if tok is None:
            raise MissingRecord(f"sample {sample!r} has no {ch} keyframe sample_data in {self.db.dir}")
        return self.db.t["sample_data"][tok]

    def _pose(self, sd):
        return record_matrix(self.db.get("ego_pose", sd["ego_pose_token"], f"ego_pose_token of sample_data "
                                                                            f"{sd['token']!r}"))

    def _calib(self, sd):
        return self.db.get("calibrated_sensor", sd["calibrated_sensor_token"],
                           f"calibrated_sensor_token of sample_data {sd['token']!r}")

    def _path(self, sd):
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
        path, (H2, W2) = self._path(sd), self.img_hw
        try:
            with Image.open(path) as im:
                W, H = im.size
                s = max([1] + [d for d in (2, 4, 8) if W % d == 0 and H % d == 0 and W // d >= W2 and H // d >= H2])
                if s > 1:                                              # JPEG: decode at exactly 1 / s (faster)
                    im.draft("RGB", (W // s, H // s))
                out[:] = np.asarray(im.convert("RGB").resize((W2, H2), Image.BILINEAR)).transpose(2, 0, 1)
        except OSError as e:
            raise ValueError(f"{path}: cannot decode the image ({e})") from None
        cs = self._calib(sd)
        k = np.asarray(cs["camera_intrinsic"], np.float64)
        if k.shape != (3, 3):
            raise ValueError(f"calibrated_sensor {cs['token']!r}: camera_intrinsic must be 3 x 3, got {k.shape}")
        k4 = np.eye(4)
        k4[:3, :3] = np.diag([W2 / W, H2 / H, 1.0]) @ k
        cam_from_global = np.linalg.inv(self._pose(sd) @ record_matrix(cs))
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
            sd = self._key_sd(sample, ch)
            for _ in range(self.n_sweeps):
                p = read_radar_pcd(self._path(sd), need)
                if self.radar_filters:
                    p = p[(p["invalid_state"] == 0) & (p["dyn_prop"] >= 0) & (p["dyn_prop"] <= 6)
                          & (p["ambig_state"] == 3)]
                a = to_frame @ self._pose(sd) @ record_matrix(self._calib(sd))   # sensor -> ego(t_frame)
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
        poses = np.stack([self._pose(n) for n in nodes])              # (n, 4, 4)
        ts = np.array([(n["timestamp"] - sd["timestamp"]) * 1e-6 for n in nodes])
        yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
        c = np.polyfit(ts, np.column_stack([poses[:, :2, 3], yaw]), len(nodes) - 1)  # (deg + 1, 3), high first
        d1, d2 = c[-2], (2 * c[-3] if len(nodes) == 3 else np.zeros(3))
        rot = self._pose(sd)[:2, :2]                                   # ego -> global, in the plane
        return np.concatenate([rot.T @ d1[:2], rot.T @ d2[:2], d1[2:]])

    def _lidar_scan(self, sd):
        """One LIDAR_TOP sample_data -> (M, 3) points in its own ego frame without ego-box points."""
        a = record_matrix(self._calib(sd))
        p = read_lidar_bin(self._path(sd))[:, :3].astype(np.float64) @ a[:3, :3].T + a[:3, 3]
        inside = ((p >= self.ego_box[:3]) & (p <= self.ego_box[3:])).all(1)
        return p[~inside]

    def _lidar(self, sd, n_sweeps=0):
        """-> (M, 3) points of the keyframe sd plus its n_sweeps previous LIDAR_TOP sweeps in sd's ego
        frame (module docstring), (3,) keyframe sensor origin."""
        pts, frame_pose, cur = [self._lidar_scan(sd)], self._pose(sd), sd
        for _ in range(n_sweeps):
            cur = self._step(cur, "prev")
            if cur is None:
                break
            a = np.linalg.inv(frame_pose) @ self._pose(cur)               # ego(t_sweep) -> ego(t_frame)
            pts.append(self._lidar_scan(cur) @ a[:3, :3].T + a[:3, 3])
        return np.concatenate(pts).astype(F32), record_matrix(self._calib(sd))[:3, 3]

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

    def _boxes(self, sample, frame_pose):
        """-> boxes (K, 9), labels (K,) of the sample's annotations in the frame's ego frame, and the
        devkit's evaluation fields: attributes (K,) ATTRIBUTE_NAMES index (-1: none), num_pts (K,)
        num_lidar_pts + num_radar_pts, velocity_valid (K,) (box_velocity was not NaN); and bike_racks
        (R, 7) x, y, z, l, w, h, yaw of the sample's static_object.bicycle_rack annotations (all, uncropped)."""
        inv, rows, labels, extra, racks = np.linalg.inv(frame_pose), [], [], [], []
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
                 "bike_racks": torch.from_numpy(np.asarray(racks, np.float64).reshape(-1, 7).astype(F32))})

    def __getitem__(self, i):
        return self.sample(i, self.lidar_sweeps)

    def sample(self, i, lidar_sweeps=0):
        """Sample i with lidar_sweeps previous LiDAR sweeps aggregated into each target frame."""
        if not 0 <= i < len(self.index):
            raise IndexError(f"sample index {i} out of range [0, {len(self.index)})")
        frames, T_in = self.index[i], self.history + 1
        lidar_sd = [self._key_sd(s, "LIDAR_TOP") for s in frames]
        P = np.stack([self._pose(sd) for sd in lidar_sd])             # (F, 4, 4) global_from_ego per frame
        cur_to_prev = np.linalg.inv(P[:-1]) @ P[1:]                    # (F-1, 4, 4) frame j+1 -> j
        images = np.empty((T_in, len(self.cameras), 3, *self.img_hw), F32)
        l2i, radar, ego = np.empty((T_in, len(self.cameras), 4, 4)), [], []
        for j in range(T_in):
            for n, ch in enumerate(self.cameras):
                l2i[j, n] = self._camera(self._key_sd(frames[j], ch), P[j], images[j, n])
            radar.append(self._radar(frames[j], P[j], lidar_sd[j]["timestamp"]))
            ego.append(self._ego_state(lidar_sd[j]))
        lidar = [self._lidar(sd, lidar_sweeps) for sd in lidar_sd[T_in - 1:]]
        boxes, labels, box_eval = self._boxes(frames[T_in - 1], P[T_in - 1])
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
            "ego_to_global": torch.from_numpy(P[T_in - 1]),             # (4, 4) float64, LIDAR_TOP ego pose
            "scene_seed": i,
        }


# ----------------------------------------------------------------------------- fixture
# The fixture's rig: nuScenes channel names and approximate mounting; the synthetic cameras sit at
# (0, 0, cam_height) with yaw 2 pi k / 6, so the six channels take those yaws (nuScenes: 0, +-55, +-110, 180 deg).
CAM_SYNTH = {"CAM_FRONT": 0, "CAM_FRONT_LEFT": 1, "CAM_BACK_LEFT": 2, "CAM_BACK": 3, "CAM_BACK_RIGHT": 4,
             "CAM_FRONT_RIGHT": 5}
RADAR_MOUNT = {"RADAR_FRONT": (3.41, 0.0, 0.5, 0.0), "RADAR_FRONT_LEFT": (2.42, 0.80, 0.5, 1.54),  # x, y, z, yaw
               "RADAR_FRONT_RIGHT": (2.42, -0.80, 0.5, -1.54), "RADAR_BACK_LEFT": (-0.56, 0.63, 0.5, 3.05),
               "RADAR_BACK_RIGHT": (-0.56, -0.62, 0.5, -3.05)}
LIDAR_MOUNT = (0.94, 0.0, 1.84, -math.pi / 2)   # LIDAR_TOP: sensor x to the right, y forward, as nuScenes
RADAR_OFFSET_US = {ch: -3000 * (k + 1) for k, ch in enumerate(RADARS)}   # radar keyframes a few ms early
CAM_OFFSET_US = {ch: 10_000 if "FRONT" in ch else 35_000 for ch in CAMERAS}  # cameras fire after the LiDAR key
CATEGORIES = ("animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
              "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
              "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
              "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack",
              "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
              "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer",
              "vehicle.truck")   # the 23 annotated categories, in their lidarseg index order 1..23
SYNTH_CATEGORY = ("vehicle.car", "vehicle.truck", "human.pedestrian.adult", "vehicle.bicycle")  # data.CLASSES
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
FIXTURE_T0_US = 1_533_000_000_000_000
SPLITS_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "nuscenes_splits.json")


def split_scenes(version, split, val_scene_list=""):
    """The scene names of `split` ("train" | "val") -> (set of names, or None meaning "every scene not in
    the val set", the val set). v1.0-trainval / v1.0-mini: the official lists of SPLITS_FILE, unless
    val_scene_list (a file of val scene names) is given; any other version needs val_scene_list."""
    if split not in ("train", "val"):
        raise ValueError(f"split: expected 'train' or 'val', got {split!r}")
    if val_scene_list:
        with open(val_scene_list) as fh:
            val = set(fh.read().split())
        if not val:
            raise ValueError(f"{val_scene_list}: expected val scene names, the file is empty")
        return (val if split == "val" else None), val
    with open(SPLITS_FILE) as fh:
        table = json.load(fh)
    if version not in table or version.startswith("_"):
        raise ValueError(f"nuScenes {version!r} has no official train/val scene list here (known: "
                         f"{[v for v in table if not v.startswith('_')]}); give a file of val scene names "
                         f"(--val_scene_list)")
    return set(table[version][split]), set(table[version]["val"])


def token(*parts):
    """Deterministic 32-hex token, like nuScenes'."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def fixture_config(n_keyframes, img_hw=(90, 160)):
    """The SceneConfig of the fixture's worlds: scene s is SyntheticScenes(cfg, seed, n_scenes).world(s),
    keyframe k at world time 0.5 k (world time 0 = the first keyframe)."""
    return SceneConfig(history=0, n_future=n_keyframes - 1, n_cam=6, img_hw=tuple(img_hw), n_sweeps=8)


def fixture_world_to_global(s):
    """(4, 4) world -> global of fixture scene s (a rotation about z and a shift, like a map frame)."""
    return yaw_matrix(400.0 + 350 * s, 1100.0 - 250 * s, 0.0, 0.6 + 1.1 * s)


def fixture_lidar(ds, wd, t):
    """Noise-free LIDAR_TOP scan of world wd at time t -> (M, 3) hits in the ego frame, (M,) box index
    (-1 ground), (M,) beam index; what the fixture writes (before the ego-body points)."""
    cen, yaw, _ = wd.boxes_in_ego(t)
    origin = np.array(LIDAR_MOUNT[:3], F32)
    dist, idx, _ = cast_rays(origin, ds.lidar_dirs, cen, wd.half, yaw, ds.cfg.lidar_max_range, ds.lidar_sort)
    hit = np.flatnonzero(idx > -2)
    return origin + ds.lidar_dirs[hit] * dist[hit, None], idx[hit], hit // ds.cfg.lidar_n_azimuth


def _radar_file(ds, wd, tau, ch, rng):
    """The returns of one radar channel at time tau (RADAR_DTYPE, sensor frame) and the ego-frame xy."""
    pts = ds._radar_sweep(wd, tau, rng, [RADARS.index(ch)])           # (N, 9) x, y, z, rcs, v_comp, v, sensor
    x, y, z, yaw = RADAR_MOUNT[ch]
    m = yaw_matrix(x, y, z, yaw)
    xyz = (pts[:, :3] - m[:3, 3]) @ m[:3, :3]                          # ego -> sensor: R^T (p - t)
    v_rel = pts[:, 6:8]                                                # uncompensated Doppler vector
    out = np.zeros(len(pts), RADAR_DTYPE)
    out["x"], out["y"], out["z"], out["rcs"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], pts[:, 3]
    out["vx_comp"], out["vy_comp"] = (pts[:, 4:6] @ m[:2, :2]).T
    out["vx"], out["vy"] = (v_rel @ m[:2, :2]).T
    out["dyn_prop"] = np.where(np.hypot(pts[:, 4], pts[:, 5]) > 0.3, 0, 1)   # moving / stationary
    out["id"], out["is_quality_valid"], out["ambig_state"], out["pdh0"] = np.arange(len(pts)), 1, 3, 1
    out["x_rms"] = out["y_rms"] = out["vx_rms"] = out["vy_rms"] = 3
    out["invalid_state"] = np.where(rng.random(len(pts)) < 0.1, 1, 0)  # 10% "low RCS": the filters drop them
    return out, pts[:, :2]


def fixture_scene_names(version, n_scenes):
    """Scene names of the fixture: official ones of `version` alternating train / val (v1.0-mini:
    scene-0061, scene-0103, ...), so the official split applies; scene-0001, ... for other versions."""
    with open(SPLITS_FILE) as fh:
        table = json.load(fh)
    if version not in table or version.startswith("_"):
        return [f"scene-{s + 1:04d}" for s in range(n_scenes)]
    tr, va = table[version]["train"], table[version]["val"]
    names = [n for pair in zip(tr, va) for n in pair] + tr[len(va):]
    if n_scenes > len(names):
        raise ValueError(f"write_fixture: {version} has {len(names)} official scene names, asked for {n_scenes}")
    return names[:n_scenes]


def write_fixture(root, version="v1.0-mini", n_scenes=2, n_keyframes=9, seed=0, img_hw=(90, 160), scene_names=None):
    """Write a tiny nuScenes dataset rendered from SyntheticScenes under root: n_scenes scenes of n_keyframes
    keyframes (2 Hz); 6 cameras (keyframe JPEGs, CAM_OFFSET_US after the LiDAR); LIDAR_TOP at 10 Hz
    (noise-free, plus 40 ego-body points per scan); 5 radars at 13 Hz from 6/13 s before the first
    keyframe (the synthetic world's 5 radars, v_comp and raw v rotated into the sensor frame,
    10% flagged invalid_state 1); all 13 tables, a map png. Scene names: `scene_names` or
    fixture_scene_names(version, n_scenes). -> {table: record count, ...}."""
    from PIL import Image
    cfg = fixture_config(n_keyframes, img_hw)
    ds = SyntheticScenes(cfg, seed, n_scenes)
    tab = {name: [] for name in TABLES}
    tab["category"] = [{"token": token("category", c), "name": c, "description": f"nuScenes category {c}",
                        "index": k + 1} for k, c in enumerate(CATEGORIES)]
    tab["attribute"] = [{"token": token("attribute", a), "name": a, "description": f"attribute {a}"}
                        for a in ATTRIBUTES]
    tab["visibility"] = [{"token": str(k + 1), "level": lv, "description": f"visibility of the instance: {lv}"}
                         for k, lv in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"))]
    channels = [(c, "camera") for c in CAMERAS] + [("LIDAR_TOP", "lidar")] + [(r, "radar") for r in RADARS]
    tab["sensor"] = [{"token": token("sensor", c), "channel": c, "modality": m} for c, m in channels]
    H, W = img_hw
    f = (W / 2) / math.tan(math.radians(cfg.cam_hfov_deg) / 2)
    intrinsic = [[f, 0.0, W / 2], [0.0, f, H / 2], [0.0, 0.0, 1.0]]
    mounts = {"LIDAR_TOP": yaw_matrix(*LIDAR_MOUNT), **{r: yaw_matrix(*RADAR_MOUNT[r]) for r in RADARS}}
    for c, k in CAM_SYNTH.items():                                     # columns: camera x right, y down, z forward
        yaw, m = 2 * math.pi * k / 6, np.eye(4)
        m[:3, :3] = [[math.sin(yaw), 0, math.cos(yaw)], [-math.cos(yaw), 0, math.sin(yaw)], [0, -1, 0]]
        m[2, 3] = cfg.cam_height
        mounts[c] = m
    os.makedirs(os.path.join(root, "maps"), exist_ok=True)
    for c, _ in channels:
        for top in ("samples", "sweeps"):
            os.makedirs(os.path.join(root, top, c), exist_ok=True)
    names = list(scene_names) if scene_names is not None else fixture_scene_names(version, n_scenes)
    if len(names) != n_scenes or len(set(names)) != n_scenes:
        raise ValueError(f"scene_names: expected {n_scenes} distinct names, got {names}")
    for s in range(n_scenes):
        _write_scene(root, tab, ds, s, mounts, intrinsic, Image, names[s])
    map_tok = token("map", seed)
    Image.new("L", (8, 8)).save(os.path.join(root, "maps", map_tok + ".png"))
    tab["map"] = [{"token": map_tok, "log_tokens": [r["token"] for r in tab["log"]], "category": "semantic_prior",
                   "filename": f"maps/{map_tok}.png"}]
    os.makedirs(os.path.join(root, version), exist_ok=True)
    for name, recs in tab.items():
        with open(os.path.join(root, version, name + ".json"), "w") as fh:
            json.dump(recs, fh, indent=0)
    return {"root": root, "version": version, **{name: len(recs) for name, recs in tab.items()}}


def _write_scene(root, tab, ds, s, mounts, intrinsic, Image, name):
    """Tables and files of fixture scene s (see write_fixture)."""
    cfg, wd, rng = ds.cfg, ds.world(s), np.random.default_rng([ds.seed, s, 7])
    n_kf, g = cfg.n_future + 1, fixture_world_to_global(s)
    log, scene, base = token("log", s), token("scene", s), FIXTURE_T0_US + s * 3_600_000_000
    logname = f"n{s:03d}-2018-07-24-11-22-45+0800"
    tab["log"].append({"token": log, "logfile": logname, "vehicle": "n015", "date_captured": "2018-07-24",
                       "location": "singapore-onenorth"})
    key_us = [base + 500_000 * k for k in range(n_kf)]
    samples = [token("sample", s, k) for k in range(n_kf)]
    for k, tok in enumerate(samples):
        tab["sample"].append({"token": tok, "timestamp": key_us[k], "prev": samples[k - 1] if k else "",
                              "next": samples[k + 1] if k + 1 < n_kf else "", "scene_token": scene})
    tab["scene"].append({"token": scene, "log_token": log, "nbr_samples": n_kf, "first_sample_token": samples[0],
                         "last_sample_token": samples[-1], "name": name,
                         "description": "synthetic CRISP fixture scene"})
    timeline = {c: [(u + CAM_OFFSET_US[c], True) for u in key_us] for c in CAMERAS}
    timeline["LIDAR_TOP"] = [(u + 100_000 * j, j == 0) for u in key_us for j in range(5 if u < key_us[-1] else 1)]
    for r in RADARS:
        timeline[r] = [(u + RADAR_OFFSET_US[r] - round(j * 1e6 / 13), j == 0) for u in key_us for j in range(7)]
    key_lidar, key_radar, images = {}, defaultdict(list), {}
    for ch, items in timeline.items():
        cs = token("calibrated_sensor", s, ch)
        tab["calibrated_sensor"].append({"token": cs, "sensor_token": token("sensor", ch),
                                         "translation": mounts[ch][:3, 3].tolist(),
                                         "rotation": matrix_to_quat(mounts[ch][:3, :3]).tolist(),
                                         "camera_intrinsic": intrinsic if ch.startswith("CAM") else []})
        items = sorted(items)
        toks = [token("sample_data", s, ch, u) for u, _ in items]
        for n, (u, key) in enumerate(items):
            t = (u - base) * 1e-6                                      # world time, s
            k = min(range(n_kf), key=lambda q: abs(key_us[q] - u))     # the nearest keyframe's sample
            ext = ".jpg" if ch.startswith("CAM") else ".pcd.bin" if ch == "LIDAR_TOP" else ".pcd"
            fname = f"{'samples' if key else 'sweeps'}/{ch}/{logname}__{ch}__{u}{ext}"
            path = os.path.join(root, fname)
            if ch.startswith("CAM"):
                if u not in images:                                    # the six cameras in one cast
                    images[u] = ds._camera(wd, t).transpose(0, 2, 3, 1) * 0.25 + 0.5  # (6, H, W, 3) rgb
                img = images[u][CAM_SYNTH[ch]]
                Image.fromarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)).save(path, quality=95)
            elif ch == "LIDAR_TOP":
                p, idx, ring = fixture_lidar(ds, wd, t)
                body = rng.uniform((0.0, -0.8, 1.3), (2.5, 0.8, 1.6), (40, 3))   # roof returns, in EGO_BOX
                p_all = np.concatenate([p, body])
                m = mounts[ch]
                xyz = (p_all - m[:3, 3]) @ m[:3, :3]                   # ego -> sensor
                inten = np.concatenate([np.where(idx >= 0, 30.0, 5.0), np.full(40, 80.0)])
                beam = np.concatenate([ring, np.zeros(40)])
                np.column_stack([xyz, inten, beam]).astype("<f4").tofile(path)
                if key:
                    key_lidar[k] = idx
            else:
                pts, xy = _radar_file(ds, wd, t, ch, rng)
                write_radar_pcd(path, pts)
                if key:
                    key_radar[k].append(xy)
            pose = g @ pose_matrix(wd.ego_pose(t))
            tab["ego_pose"].append({"token": toks[n], "timestamp": u, "rotation": matrix_to_quat(pose[:3, :3]).tolist(),
                                    "translation": pose[:3, 3].tolist()})
            tab["sample_data"].append({
                "token": toks[n], "sample_token": samples[k], "ego_pose_token": toks[n], "calibrated_sensor_token": cs,
                "timestamp": u, "fileformat": ext.split(".")[-1] if ch.startswith("CAM") else "pcd",
                "is_key_frame": key, "height": cfg.img_hw[0] if ch.startswith("CAM") else 0,
                "width": cfg.img_hw[1] if ch.startswith("CAM") else 0, "filename": fname,
                "prev": toks[n - 1] if n else "", "next": toks[n + 1] if n + 1 < len(toks) else ""})
    _write_annotations(tab, wd, s, samples, key_lidar, key_radar, g)


def _write_annotations(tab, wd, s, samples, key_lidar, key_radar, g):
    """sample_annotation / instance records of the agents within 60 m of the ego at each keyframe;
    num_lidar_pts from the keyframe scan, num_radar_pts = keyframe radar returns in the footprint + 0.5 m."""
    yaw_g = math.atan2(g[1, 0], g[0, 0])
    per_agent = defaultdict(list)
    for k, sample in enumerate(samples):
        cen, _ = wd.boxes_at(0.5 * k)
        c_ego, yaw, _ = wd.boxes_in_ego(0.5 * k)
        rel = np.concatenate(key_radar[k])[None] - c_ego[:, None, :2]            # (K, N, 2) radar xy - centre
        c, si = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        local = np.stack([c * rel[..., 0] + si * rel[..., 1], -si * rel[..., 0] + c * rel[..., 1]], -1)
        n_rad = (np.abs(local) <= wd.half[:, None, :2] + 0.5).all(-1).sum(1)      # (K,)
        n_lid = np.bincount(key_lidar[k][key_lidar[k] >= 0], minlength=len(wd.label))
        for a in np.flatnonzero((wd.label >= 0) & (np.hypot(*(c_ego[:, :2].T)) < 60)):
            per_agent[a].append((k, sample, cen[a], int(n_lid[a]), int(n_rad[a])))
    for a, anns in per_agent.items():
        inst, lab = token("instance", s, a), int(wd.label[a])
        moving = bool(np.hypot(*wd.vel[a]) > 0.1)
        attr = ("vehicle.moving" if moving else "vehicle.parked", "vehicle.moving" if moving else "vehicle.parked",
                "pedestrian.moving" if moving else "pedestrian.standing", "cycle.with_rider")[lab]
        toks = [token("sample_annotation", s, a, k) for k, *_ in anns]
        for n, (k, sample, c, n_lid, n_rad) in enumerate(anns):
            xyz = g[:3, :3] @ c + g[:3, 3]
            tab["sample_annotation"].append({
                "token": toks[n], "sample_token": sample, "instance_token": inst, "visibility_token": "4",
                "attribute_tokens": [token("attribute", attr)], "translation": xyz.tolist(),
                "size": [2 * wd.half[a, 1], 2 * wd.half[a, 0], 2 * wd.half[a, 2]],          # w, l, h
                "rotation": matrix_to_quat(yaw_matrix(0, 0, 0, yaw_g + wd.yaw[a])[:3, :3]).tolist(),
                "prev": toks[n - 1] if n else "", "next": toks[n + 1] if n + 1 < len(toks) else "",
                "num_lidar_pts": n_lid, "num_radar_pts": n_rad})
        tab["instance"].append({"token": inst, "category_token": token("category", SYNTH_CATEGORY[lab]),
                                "nbr_annotations": len(toks), "first_annotation_token": toks[0],
                                "last_annotation_token": toks[-1]})


def main(argv=None):
    import argparse
    ap = argparse.ArgumentParser(description="Write the small nuScenes-format test dataset (rendered by data.py).")
    ap.add_argument("--write_fixture", metavar="DIR", required=True, help="folder to write the dataset into")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n_scenes", type=int, default=2)
    ap.add_argument("--n_keyframes", type=int, default=9)
    args = ap.parse_args(argv)
    print(write_fixture(args.write_fixture, version=args.version, n_scenes=args.n_scenes,
                        n_keyframes=args.n_keyframes, seed=args.seed))


if __name__ == "__main__":
    main()
