"""The nuScenes files, read directly (no devkit): the JSON tables of <dataroot>/<version>/ (`Tables`, a missing
token raising `MissingRecord`), the radar .pcd and LiDAR .pcd.bin point clouds, and the calibrated_sensor /
ego_pose records as matrices. nuscenes_data.py's reader and nuscenes_map.py's map expansion read through it.
"""
import json
import os

import numpy as np

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
READ_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
               "instance", "category", "attribute", "log")
RADAR_FIELDS = ("x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp", "is_quality_valid",
                "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0", "vx_rms", "vy_rms")
RADAR_SIZE = (4, 4, 4, 1, 2, 4, 4, 4, 4, 4, 1, 1, 1, 1, 1, 1, 1, 1)
RADAR_TYPE = "FFFIIFFFFFIIIIIIII"
PCD_KIND = {"F": "f", "I": "i", "U": "u"}     # PCD TYPE -> numpy kind (little-endian)
RADAR_DTYPE = np.dtype([(n, f"<{PCD_KIND[t]}{s}") for n, s, t in zip(RADAR_FIELDS, RADAR_SIZE, RADAR_TYPE)])  # 43 B
RADAR_USED = ("x", "y", "z", "rcs", "vx_comp", "vy_comp")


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


def record_matrix(rec):
    """calibrated_sensor (sensor -> ego) or ego_pose (ego -> global) record -> (4, 4) float64."""
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = quat_to_matrix(rec["rotation"]), rec["translation"]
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
