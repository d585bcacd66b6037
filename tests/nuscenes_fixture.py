"""A tiny nuScenes dataset in the official layout, rendered from the synthetic world, for the tests.

    python -m tests.nuscenes_fixture --write_fixture DIR [--version v1.0-mini --n_scenes 2 --n_keyframes 9]

`write_fixture` writes the 13 JSON tables, camera JPEGs, LIDAR_TOP .pcd.bin keyframes and sweeps,
RADAR_* .pcd keyframes and sweeps of a few SyntheticScenes worlds, and a map expansion v1.3 file per
location (maps/expansion/<location>.json: the synthetic road as drivable area, road segments, lanes,
dividers and ped crossings), as nuscenes_data.py reads them and the official devkit (NuScenesMap,
PredictHelper) opens them. Test-side code: nothing in the model or the scripts imports it.
"""
import hashlib
import json
import math
import os
from collections import defaultdict

import numpy as np

from data import F32, SceneConfig, SyntheticScenes
from heads.nuscenes_eval import matrix_to_quat
from nuscenes_data import CAMERAS, RADARS
from nuscenes_files import RADAR_DTYPE, RADAR_FIELDS, RADAR_SIZE, RADAR_TYPE, TABLES
from nuscenes_splits import SPLITS_FILE
from raycast import cast_rays
from targets import ATTRIBUTE_NAMES
from world import pose_matrix


def yaw_matrix(x, y, z, yaw):
    """(4, 4) float64: the rotation by yaw about z, then the translation (x, y, z)."""
    m = np.eye(4)
    m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    m[:3, 3] = x, y, z
    return m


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
SYNTH_CATEGORY = ("vehicle.car", "vehicle.truck", "human.pedestrian.adult", "vehicle.bicycle")  # road_users.CLASSES
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
FIXTURE_T0_US = 1_533_000_000_000_000
FIXTURE_LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
MAP_CANVAS_EDGE = {"singapore-onenorth": [1585.6, 2025.0], "singapore-hollandvillage": [2808.3, 2922.9],
                   "singapore-queenstown": [3228.6, 3687.1], "boston-seaport": [2979.5, 2118.1]}  # the devkit's map_dims


def token(*parts):
    """Deterministic 32-hex token, like nuScenes'."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def fixture_config(n_keyframes, img_hw=(90, 160)):
    """The SceneConfig of the fixture's worlds: scene s is SyntheticScenes(cfg, seed, n_scenes).world(s),
    keyframe k at world time 0.5 k (world time 0 = the first keyframe). n_keyframes: an int, or one per
    scene (the worlds are those of the longest scene)."""
    return SceneConfig(history=0, n_future=max(scene_keyframes(n_keyframes, 1)) - 1, n_cam=6, img_hw=tuple(img_hw),
                       n_sweeps=8)


def scene_keyframes(n_keyframes, n_scenes):
    """n_keyframes (an int for every scene, or one per scene) -> list of n_scenes ints (each >= 2)."""
    ks = [int(n_keyframes)] * n_scenes if np.ndim(n_keyframes) == 0 else [int(k) for k in n_keyframes]
    if (np.ndim(n_keyframes) and n_scenes > 1 and len(ks) != n_scenes) or min(ks) < 2:
        raise ValueError(f"n_keyframes: expected an int >= 2 or one per scene ({n_scenes}), got {n_keyframes}")
    return ks


def fixture_world_to_global(s):
    """(4, 4) world -> global of fixture scene s (a rotation about z and a shift, like a map frame)."""
    return yaw_matrix(400.0 + 350 * s, 1100.0 - 250 * s, 0.0, 0.6 + 1.1 * s)


# The fixture's map in world coordinates (metres; the synthetic road runs along x, |y| <= 7): polygons as
# (exterior, holes), lines as vertex lists. The global map is fixture_world_to_global(s) of it.
MAP_ISLAND = [(23.0, -0.6), (35.0, -0.6), (35.0, 0.6), (23.0, 0.6)]           # a median: a hole in the road
MAP_SIDE_STREET = [(50.0, 7.0), (68.0, 7.0), (80.0, 70.0), (62.0, 70.0)]
MAP_DRIVABLE = [   # drivable_area records, each a list of polygons
    [([(-80.0, -7.0), (200.0, -7.0), (200.0, 7.0), (-80.0, 7.0)], [MAP_ISLAND]), (MAP_SIDE_STREET, [])],
    [([(-30.0, -12.0), (-5.0, -12.0), (-5.0, -30.0), (-18.0, -36.0), (-30.0, -30.0)],     # a car park with a hole
      [[(-20.0, -20.0), (-14.0, -20.0), (-14.0, -25.0), (-20.0, -25.0)]])]]
MAP_ROAD_SEGMENTS = [([(-80.0, -7.0), (20.0, -7.0), (20.0, 7.0), (-80.0, 7.0)], []),
                     ([(20.0, -7.0), (50.0, -7.0), (50.0, 7.0), (20.0, 7.0)], [MAP_ISLAND]),
                     ([(50.0, -7.0), (200.0, -7.0), (200.0, 7.0), (50.0, 7.0)], []),
                     (MAP_SIDE_STREET, [])]
MAP_LANES = [([(-80.0, 3.5), (200.0, 3.5), (200.0, 7.0), (-80.0, 7.0)], []),
             ([(-80.0, -7.0), (200.0, -7.0), (200.0, -3.5), (-80.0, -3.5)], []),
             ([(100.0, -7.0), (130.0, -7.0), (125.0, -10.0), (105.0, -10.0)], []),      # a slip lane off the road
             ([(52.0, 7.0), (60.0, 7.0), (72.0, 70.0), (64.0, 70.0)], [])]
MAP_ROAD_DIVIDERS = [[(x, 0.0) for x in np.linspace(-80.0, 20.0, 6)], [(x, 0.0) for x in np.linspace(38.0, 200.0, 7)]]
MAP_LANE_DIVIDERS = [[(x, y) for x in np.linspace(-80.0, 200.0, 9)] for y in (-3.5, 3.5)] + \
                    [[(56.0, 7.0), (59.0, 25.0), (64.0, 48.0), (71.0, 70.0)]]
MAP_PED_CROSSINGS = [[(10.0, -7.0), (14.0, -7.0), (14.0, 7.0), (10.0, 7.0), (10.0, 2.0)],   # longest: 14 m, 9 m
                     [(53.0, 30.0), (71.0, 30.0), (72.0, 33.0), (54.0, 33.0)],
                     [(44.0, -7.0), (47.0, -7.0), (47.0, 7.0), (44.0, 7.0)]]


def map_expansion(scenes, version="1.3"):
    """The map expansion JSON (the v1.3 layout the devkit's NuScenesMap loads) of one location holding the
    fixture map of each (scene index, world -> global (4, 4)) in `scenes`: nodes, lines, polygons and the
    drivable_area, road_segment, lane, ped_crossing, road_divider and lane_divider records (empty
    road_block, walkway, stop_line, carpark_area, traffic_light, lane_connector)."""
    m = {"version": version, "canvas_edge": [2000.0, 2000.0], "node": [], "line": [], "polygon": [],
         **{k: [] for k in ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway",
                            "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                            "lane_connector")}, "arcline_path_3": {}, "connectivity": {}}
    for s, g in scenes:
        def nodes(pts, tag):
            xy = np.asarray(pts, np.float64) @ g[:2, :2].T + g[:2, 3]
            toks = [token("map", s, tag, "node", k) for k in range(len(xy))]
            m["node"].extend({"token": t, "x": float(x), "y": float(y)} for t, (x, y) in zip(toks, xy))
            return toks

        def polygon(ext, holes, tag):
            tok = token("map", s, tag, "polygon")
            m["polygon"].append({"token": tok, "exterior_node_tokens": nodes(ext, tag),
                                 "holes": [{"node_tokens": nodes(h, f"{tag}/hole{k}")} for k, h in enumerate(holes)]})
            return tok

        def line(pts, tag):
            tok = token("map", s, tag, "line")
            m["line"].append({"token": tok, "node_tokens": nodes(pts, tag)})
            return tok

        da = [token("map", s, "drivable_area", r) for r in range(len(MAP_DRIVABLE))]
        for r, polys in enumerate(MAP_DRIVABLE):
            m["drivable_area"].append({"token": da[r], "polygon_tokens": [polygon(e, h, f"da{r}/{k}")
                                                                          for k, (e, h) in enumerate(polys)]})
        seg = [token("map", s, "road_segment", k) for k in range(len(MAP_ROAD_SEGMENTS))]
        for k, (e, h) in enumerate(MAP_ROAD_SEGMENTS):
            m["road_segment"].append({"token": seg[k], "polygon_token": polygon(e, h, f"seg{k}"),
                                      "is_intersection": False, "drivable_area_token": da[0]})
        for k, (e, h) in enumerate(MAP_LANES):
            tok, edge = token("map", s, "lane", k), [line(e[:2], f"lane{k}/from"), line(e[2:4], f"lane{k}/to")]
            m["lane"].append({"token": tok, "polygon_token": polygon(e, h, f"lane{k}"), "lane_type": "CAR",
                              "from_edge_line_token": edge[0], "to_edge_line_token": edge[1],
                              "left_lane_divider_segments": [], "right_lane_divider_segments": []})
            m["connectivity"][tok] = {"incoming": [], "outgoing": []}
        for k, pts in enumerate(MAP_ROAD_DIVIDERS):
            m["road_divider"].append({"token": token("map", s, "road_divider", k),
                                      "line_token": line(pts, f"rdiv{k}"), "road_segment_token": seg[2 * k]})
        for k, pts in enumerate(MAP_LANE_DIVIDERS):
            lt = line(pts, f"ldiv{k}")
            m["lane_divider"].append({"token": token("map", s, "lane_divider", k), "line_token": lt,
                                      "lane_divider_segments": [{"node_token": t, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                                for t in m["line"][-1]["node_tokens"]]})
        for k, pts in enumerate(MAP_PED_CROSSINGS):
            m["ped_crossing"].append({"token": token("map", s, "ped_crossing", k),
                                      "polygon_token": polygon(pts, [], f"ped{k}"), "road_segment_token": seg[1]})
    return m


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
    pts = ds.radar_sweep(wd, tau, rng, [RADARS.index(ch)])           # (N, 9) x, y, z, rcs, v_comp, v, sensor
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
    keyframes (2 Hz; an int, or one per scene); 6 cameras (keyframe JPEGs, CAM_OFFSET_US after the LiDAR);
    LIDAR_TOP at 10 Hz (noise-free, plus 40 ego-body points per scan); 5 radars at 13 Hz from 6/13 s before
    the first keyframe (the synthetic world's 5 radars, v_comp and raw v rotated into the sensor frame,
    10% flagged invalid_state 1); all 13 tables, a map png; scene s's log at FIXTURE_LOCATIONS[s % 4] and
    the map expansion v1.3 of each location (map_expansion). Scene names: `scene_names` or
    fixture_scene_names(version, n_scenes). -> {table: record count, ...}."""
    from PIL import Image
    n_kf = scene_keyframes(n_keyframes, n_scenes)
    cfg = fixture_config(n_kf, img_hw)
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
    os.makedirs(os.path.join(root, "maps", "expansion"), exist_ok=True)
    for c, _ in channels:
        for top in ("samples", "sweeps"):
            os.makedirs(os.path.join(root, top, c), exist_ok=True)
    names = list(scene_names) if scene_names is not None else fixture_scene_names(version, n_scenes)
    if len(names) != n_scenes or len(set(names)) != n_scenes:
        raise ValueError(f"scene_names: expected {n_scenes} distinct names, got {names}")
    for s in range(n_scenes):
        _write_scene(root, tab, ds, s, n_kf[s], mounts, intrinsic, Image, names[s])
    for loc in FIXTURE_LOCATIONS[:n_scenes]:
        m = map_expansion([(s, fixture_world_to_global(s)) for s in range(n_scenes)
                           if FIXTURE_LOCATIONS[s % len(FIXTURE_LOCATIONS)] == loc])
        m["canvas_edge"] = MAP_CANVAS_EDGE[loc]
        with open(os.path.join(root, "maps", "expansion", loc + ".json"), "w") as fh:
            json.dump(m, fh)
    map_tok = token("map", seed)
    Image.new("L", (8, 8)).save(os.path.join(root, "maps", map_tok + ".png"))
    tab["map"] = [{"token": map_tok, "log_tokens": [r["token"] for r in tab["log"]], "category": "semantic_prior",
                   "filename": f"maps/{map_tok}.png"}]
    os.makedirs(os.path.join(root, version), exist_ok=True)
    for name, recs in tab.items():
        with open(os.path.join(root, version, name + ".json"), "w") as fh:
            json.dump(recs, fh, indent=0)
    return {"root": root, "version": version, **{name: len(recs) for name, recs in tab.items()}}


def _write_scene(root, tab, ds, s, n_kf, mounts, intrinsic, Image, name):
    """Tables and files of fixture scene s, n_kf keyframes (see write_fixture)."""
    cfg, wd, rng = ds.cfg, ds.world(s), np.random.default_rng([ds.seed, s, 7])
    g = fixture_world_to_global(s)
    log, scene, base = token("log", s), token("scene", s), FIXTURE_T0_US + s * 3_600_000_000
    logname = f"n{s:03d}-2018-07-24-11-22-45+0800"
    tab["log"].append({"token": log, "logfile": logname, "vehicle": "n015", "date_captured": "2018-07-24",
                       "location": FIXTURE_LOCATIONS[s % len(FIXTURE_LOCATIONS)]})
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
                    images[u] = ds.render_cameras(wd, t).transpose(0, 2, 3, 1) * 0.25 + 0.5  # (6, H, W, 3) rgb
                img = images[u][CAM_SYNTH[ch]]
                Image.fromarray(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)).save(path, quality=95)
            elif ch == "LIDAR_TOP":
                idx = _write_lidar(path, ds, wd, t, mounts[ch], rng)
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


def _write_lidar(path, ds, wd, t, mount, rng):
    """The LIDAR_TOP .pcd.bin of world time t: the scan (fixture_lidar) plus 40 ego-body points, in the sensor
    frame of `mount` (sensor -> ego) -> the scan's hit index per point (as fixture_lidar's)."""
    p, idx, ring = fixture_lidar(ds, wd, t)
    body = rng.uniform((0.0, -0.8, 1.3), (2.5, 0.8, 1.6), (40, 3))   # roof returns, in EGO_BOX
    xyz = (np.concatenate([p, body]) - mount[:3, 3]) @ mount[:3, :3]   # ego -> sensor
    inten = np.concatenate([np.where(idx >= 0, 30.0, 5.0), np.full(40, 80.0)])
    beam = np.concatenate([ring, np.zeros(40)])
    np.column_stack([xyz, inten, beam]).astype("<f4").tofile(path)
    return idx


def _write_annotations(tab, wd, s, samples, key_lidar, key_radar, g):
    """sample_annotation / instance records of the agents within 60 m of the ego at each keyframe k (world
    time 0.5 k): the agent's box, heading and attribute (World.attributes_at) at that time; num_lidar_pts
    from the keyframe scan, num_radar_pts = keyframe radar returns in the footprint + 0.5 m."""
    yaw_g = math.atan2(g[1, 0], g[0, 0])
    per_agent = defaultdict(list)
    for k, sample in enumerate(samples):
        t = 0.5 * k                                                              # keyframe k's world time
        cen, yaw_w = wd.boxes_at(t)
        attr = wd.attributes_at(t)                                               # ATTRIBUTE_NAMES index
        c_ego, yaw, _ = wd.boxes_in_ego(t)
        rel = np.concatenate(key_radar[k])[None] - c_ego[:, None, :2]            # (K, N, 2) radar xy - centre
        c, si = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        local = np.stack([c * rel[..., 0] + si * rel[..., 1], -si * rel[..., 0] + c * rel[..., 1]], -1)
        n_rad = (np.abs(local) <= wd.half[:, None, :2] + 0.5).all(-1).sum(1)      # (K,)
        n_lid = np.bincount(key_lidar[k][key_lidar[k] >= 0], minlength=len(wd.label))
        for a in np.flatnonzero((wd.label >= 0) & (np.hypot(*(c_ego[:, :2].T)) < 60)):
            per_agent[a].append((k, sample, cen[a], float(yaw_w[a]), ATTRIBUTE_NAMES[attr[a]], int(n_lid[a]),
                                 int(n_rad[a])))
    for a, anns in per_agent.items():
        inst, lab = token("instance", s, a), int(wd.label[a])
        toks = [token("sample_annotation", s, a, k) for k, *_ in anns]
        for n, (k, sample, c, yaw_a, attr, n_lid, n_rad) in enumerate(anns):
            xyz = g[:3, :3] @ c + g[:3, 3]
            tab["sample_annotation"].append({
                "token": toks[n], "sample_token": sample, "instance_token": inst, "visibility_token": "4",
                "attribute_tokens": [token("attribute", attr)], "translation": xyz.tolist(),
                "size": [2 * wd.half[a, 1], 2 * wd.half[a, 0], 2 * wd.half[a, 2]],          # w, l, h
                "rotation": matrix_to_quat(yaw_matrix(0, 0, 0, yaw_g + yaw_a)[:3, :3]).tolist(),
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
    ap.add_argument("--n_keyframes", default="9", help="keyframes per scene: one int, or one per scene (14,9)")
    args = ap.parse_args(argv)
    print(write_fixture(args.write_fixture, version=args.version, n_scenes=args.n_scenes,
                        n_keyframes=[int(k) for k in args.n_keyframes.split(",")] if "," in args.n_keyframes
                        else int(args.n_keyframes), seed=args.seed))


if __name__ == "__main__":
    main()
