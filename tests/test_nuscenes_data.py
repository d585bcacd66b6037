"""Tests of the nuScenes reader (nuscenes_data.py) on a fixture that nuscenes_fixture.write_fixture renders
from SyntheticScenes: the ground truth is the synthetic world (poses, boxes, ray-cast LiDAR), never
the reader's own transforms."""
import json
import math
import os
import re

import numpy as np
import pytest
import torch

import nuscenes_data as nus
import nuscenes_fixture as fx
import targets
import train as train_mod
from cli import DataConfig
from data import SceneConfig, SyntheticScenes, collate
from nuscenes_files import RADAR_DTYPE, RADAR_FIELDS, TABLES, read_lidar_bin, read_radar_pcd
from nuscenes_map import MapExpansion
from nuscenes_splits import SPLITS_FILE, nuscenes_pool, split_scenes
from pools import nuscenes_source
from world import pose_matrix, wrap_angle


# seed 5: both egos move from their first keyframe; scene 0's ego turns left at its junction within a
# planning horizon (test_ego_future_and_command_are_the_worlds_next_poses)
NUS_N_KF, NUS_SEED, NUS_HW, NUS_VERSION = (14, 9), 5, (90, 160), "v1.0-mini"   # keyframes per scene
NUS_VAL_KF = NUS_N_KF[1]                                              # scene 1: the fixture's mini_val scene
NUS_PC = (-25.6, -25.6, -2.0, 25.6, 25.6, 4.0)
NUS_MAP_HW = (100, 100)                                               # 0.512 m cells, UniAD's
SYNTH_TO_NUS = [targets.NUSCENES_CLASSES.index(c) for c in ("car", "truck", "pedestrian", "bicycle")]
# the downstream targets (targets.py), the same fields as the synthetic world's
DOWNSTREAM = {"track_ids", "future_centres", "future_valid", "occ_boxes", "occ_ids", "occ_valid", "ego_future",
              "ego_future_valid", "command", "map_masks", "scene_index", "frame_index"}


@pytest.fixture(scope="module")
def nus_root(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("nuscenes"))
    fx.write_fixture(path, NUS_VERSION, n_scenes=2, n_keyframes=NUS_N_KF, seed=NUS_SEED, img_hw=NUS_HW)
    return path


@pytest.fixture(scope="module")
def nus_synth():
    return SyntheticScenes(fx.fixture_config(NUS_N_KF, NUS_HW), NUS_SEED, 2)


def nus_reader(nus_root, **kw):
    return nus.NuScenesScenes(nus_root, **{"version": NUS_VERSION, "history": 1, "n_future": 6, "img_hw": NUS_HW,
                                           "pc_range": NUS_PC, "map_hw": NUS_MAP_HW, **kw})


def nus_world_time(ds, sample_token, us=None):
    """(scene index, world time in s) of a sample (or of timestamp `us` in its scene); world time 0 is
    the scene's first keyframe."""
    sample = ds.db.t["sample"][sample_token]
    scene = ds.db.t["scene"][sample["scene_token"]]
    t0 = ds.db.t["sample"][scene["first_sample_token"]]["timestamp"]
    s = fx.fixture_scene_names(NUS_VERSION, 2).index(scene["name"])   # fixture scene s has the s-th name
    return s, ((sample["timestamp"] if us is None else us) - t0) * 1e-6


def nus_world_pose(wd, t):
    return pose_matrix(wd.ego_pose(t))                                 # ego(t) -> world, float64


def nus_derived(nus_root, tmp_path, edit):
    """A dataroot sharing root's files (symlinks) whose tables edit(tables, new_root) may change."""
    new = tmp_path / "root"
    (new / "probe").mkdir(parents=True)
    for d in ("samples", "sweeps", "maps"):
        os.symlink(os.path.join(nus_root, d), new / d)
    tables = {}
    for name in TABLES:
        with open(os.path.join(nus_root, NUS_VERSION, name + ".json")) as f:
            tables[name] = json.load(f)
    edit(tables, new)
    (new / NUS_VERSION).mkdir()
    for name, recs in tables.items():
        with open(new / NUS_VERSION / (name + ".json"), "w") as f:
            json.dump(recs, f)
    return str(new)


def test_fields_and_shapes_equal_synthetic_scenes_and_collate(nus_root):
    ds = nus_reader(nus_root)
    assert len(ds) == sum(k - 7 for k in NUS_N_KF)                      # windows of 8 keyframes per scene
    ref = SyntheticScenes(SceneConfig(history=1, n_future=6, n_cam=6, img_hw=NUS_HW, n_sweeps=6), 0, 1)[0]
    got = ds[1]
    # plus the downstream targets and what only a nuScenes evaluation / submission needs
    assert got.keys() == ref.keys() | DOWNSTREAM | {"num_pts", "velocity_valid", "bike_racks", "sample_token", "timestamp",
                                                    "ego_to_global", "scene_token"}
    for k, r in ref.items():
        if k in DOWNSTREAM:                                            # their own tests below
            continue
        g = got[k]
        if torch.is_tensor(r):
            assert g.dtype == r.dtype and g.shape[1:] == r.shape[1:], k
            assert k in ("boxes", "labels", "attributes") or g.shape == r.shape, k
            assert torch.isfinite(g.float()).all(), k
        elif isinstance(r, list):
            assert len(g) == len(r) and all(a.dtype == b.dtype and a.shape[1:] == b.shape[1:] for a, b in zip(g, r)), k
            assert all(len(a) > 0 and torch.isfinite(a).all() for a in g), k
        else:
            assert type(g) is type(r) and (k == "scene_seed" or g == r), k
    batch = collate([ds[0], ds[3]])
    assert batch["images"].shape == (2, 2, 6, 3, *NUS_HW) and batch["lidar_origin"].shape == (2, 7, 3)
    assert batch["scene_seed"].tolist() == [0, 3] and len(batch["radar"][1]) == 2


def test_lidar_points_are_the_synthetic_scan_in_the_ego_frame_without_ego_points(nus_root, nus_synth):
    ds = nus_reader(nus_root)
    s, _ = nus_world_time(ds, ds.index[0][0])
    wd = nus_synth.world(s)
    cs = ds.calibration(ds.keyframe_data(ds.index[0][0], "LIDAR_TOP"))
    assert np.allclose(cs["rotation"], [math.cos(-math.pi / 4), 0, 0, math.sin(-math.pi / 4)])  # (w, x, y, z)
    sample = ds[0]
    for j, tok in enumerate(ds.index[0][1:]):                          # frames t .. t + T_f
        truth, _, _ = fx.fixture_lidar(nus_synth, wd, nus_world_time(ds, tok)[1])
        assert torch.allclose(sample["lidar_points"][j], torch.from_numpy(truth), atol=1e-4)
        assert torch.allclose(sample["lidar_origin"][j], torch.tensor([0.94, 0.0, 1.84]))
    raw = read_lidar_bin(ds.file_path(ds.keyframe_data(ds.index[0][1], "LIDAR_TOP")))
    truth = fx.fixture_lidar(nus_synth, wd, nus_world_time(ds, ds.index[0][1])[1])[0]
    # sensor frame by hand: x to the right (-y_ego), y forward (x_ego - 0.94), z up (z_ego - 1.84)
    assert np.allclose(raw[:len(truth), :3], np.stack([-truth[:, 1], truth[:, 0] - 0.94, truth[:, 2] - 1.84], 1),
                       atol=1e-4)
    assert len(raw) == len(truth) + 40                                 # + the ego-body returns
    kept = nus_reader(nus_root, ego_box=(0, 0, 0, -1, -1, -1))[0]["lidar_points"][0]     # an empty box removes nothing
    body = kept[len(truth):]
    lo, hi = torch.tensor(nus.EGO_BOX[:3]), torch.tensor(nus.EGO_BOX[3:])
    assert len(body) == 40 and ((body >= lo) & (body <= hi)).all()
    assert not ((sample["lidar_points"][0] >= lo) & (sample["lidar_points"][0] <= hi)).all(1).any()


def test_radar_point_at_a_known_sensor_position_lands_where_hand_computed(nus_root, nus_synth, tmp_path):
    ch, probe, ds0 = "RADAR_FRONT_LEFT", {}, nus_reader(nus_root)
    key_us = ds0.keyframe_data(ds0.index[0][1], "LIDAR_TOP")["timestamp"]

    def edit(tables, new):
        sd = {r["token"]: r for r in tables["sample_data"]}
        sweep = sd[sd[ds0.keyframe_data(ds0.index[0][1], ch)["prev"]]["prev"]]   # two sweeps before the keyframe
        pts = np.zeros(2, RADAR_DTYPE)
        pts["ambig_state"], pts["invalid_state"][1] = 3, 1              # point 1 fails the default filters
        pts["x"], pts["y"], pts["z"], pts["rcs"] = (12.0, 5.0), (-3.0, 1.0), (0.25, 0.0), (41.5, -41.5)
        pts["vx_comp"], pts["vy_comp"] = (2.5, 0.0), (-1.0, 0.0)
        pts["vx"], pts["vy"] = (-4.0, 0.0), (0.5, 0.0)                 # the raw Doppler (radar_doppler="raw")
        fx.write_radar_pcd(new / "probe" / "one.pcd", pts)
        sweep["filename"] = "probe/one.pcd"
        probe["us"] = sweep["timestamp"]

    ds = nus_reader(nus_derived(nus_root, tmp_path, edit))
    s, t_key = nus_world_time(ds, ds.index[0][1])
    t_sweep = nus_world_time(ds, ds.index[0][1], probe["us"])[1]
    wd = nus_synth.world(s)
    x, y, z, yaw = fx.RADAR_MOUNT[ch]
    mount = np.eye(4)
    mount[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    mount[:3, 3] = x, y, z
    a = np.linalg.inv(nus_world_pose(wd, t_key)) @ nus_world_pose(wd, t_sweep) @ mount   # sensor -> ego(t_key)
    radar = ds[0]["radar"]
    hit = radar[-1][radar[-1][:, 3] == 41.5]
    assert len(hit) == 1 and not (radar[0][:, 3] == 41.5).any()
    assert np.allclose(hit[0, :3], a[:3, :3] @ [12.0, -3.0, 0.25] + a[:3, 3], atol=1e-4)
    assert np.allclose(hit[0, 4:6], a[:2, :2] @ [2.5, -1.0], atol=1e-5)
    assert math.isclose(hit[0, 6], (key_us - probe["us"]) * 1e-6, abs_tol=1e-6)
    assert not (radar[-1][:, 3] == -41.5).any()
    raw = nus_reader(ds.root, radar_doppler="raw")[0]["radar"][-1]
    hit_raw = raw[raw[:, 3] == 41.5]
    assert torch.equal(hit_raw[0, [0, 1, 2, 3, 6]], hit[0, [0, 1, 2, 3, 6]])
    assert np.allclose(hit_raw[0, 4:6], a[:2, :2] @ [-4.0, 0.5], atol=1e-5)
    unfiltered = nus_reader(ds.root, radar_filters=False)[0]["radar"][-1]
    assert (unfiltered[:, 3] == -41.5).sum() == 1 and len(unfiltered) > len(radar[-1])


def test_radar_sweeps_and_time_lags(nus_root):
    ds = nus_reader(nus_root)
    radar = ds[0]["radar"]
    expect = sorted({round((-fx.RADAR_OFFSET_US[r] + round(j * 1e6 / 13)) * 1e-6, 6)
                     for r in nus.RADARS for j in range(6)})           # 5 radars x 6 sweeps, key first
    for frame in radar:
        dts = sorted({round(float(d), 6) for d in frame[:, 6].double()})
        assert np.allclose(dts, expect, atol=1e-6) if len(dts) == len(expect) else set(dts) <= set(expect)
        assert (frame[:, 6] >= 0).all() and len(dts) >= 25
    short = nus_reader(nus_root, n_sweeps=1)[0]["radar"][-1]
    assert torch.allclose(short[:, 6].double().unique(), torch.tensor(sorted(-v * 1e-6 for v in
                                                                          fx.RADAR_OFFSET_US.values()),
                                                                   dtype=torch.float64), atol=1e-6)


def nus_devkit_velocity(wd, n_kf, a, k, prev=True, next=True):
    """The devkit's box_velocity of agent a's annotation at keyframe k, from the world's positions, in the
    ego frame of keyframe k (2,): the difference of the positions at its prev / next annotations' keyframes
    (the annotation itself for a missing one; prev / next False: as if that link were cut) over their time
    gap; NaN without a neighbour or past the gap limit (1.5 s one-sided, 3 s centred). The fixture annotates
    the agents within 60 m (nus_annotated), so a chain may skip keyframes."""
    ks = nus_annotated(wd, n_kf)[a]
    n = ks.index(k)
    q0 = ks[n - 1] if prev and n > 0 else k
    q1 = ks[n + 1] if next and n + 1 < len(ks) else k
    gap = 0.5 * (q1 - q0)
    if q0 == q1 or gap > 1.5 * (2 if q0 < k < q1 else 1):
        return np.full(2, np.nan)
    v = (wd.boxes_at(0.5 * q1)[0][a, :2] - wd.boxes_at(0.5 * q0)[0][a, :2]) / gap      # world frame
    yaw = wd.ego_pose(0.5 * k)[2]
    return np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]) @ v


def test_boxes_are_the_synthetic_agents_in_the_ego_frame(nus_root, nus_synth):
    """Centre, size and heading: the world's at the keyframe; velocity: the devkit's box_velocity rule on the
    world's positions at the neighbouring annotations (not the world's instantaneous velocity: the agents
    accelerate and turn), which stays near the world's velocity."""
    ds = nus_reader(nus_root)
    checked = 0
    for i in range(len(ds)):
        s, t = nus_world_time(ds, ds.index[i][1])
        k = round(2 * t)
        wd = nus_synth.world(s)
        cen, yaw, vel_world = wd.boxes_in_ego(t)
        keep = (wd.label >= 0) & (np.abs(cen[:, 0]) <= 25.6) & (np.abs(cen[:, 1]) <= 25.6)
        vel = np.full((len(cen), 2), np.nan)
        for a in np.flatnonzero(keep):
            vel[a] = nus_devkit_velocity(wd, NUS_N_KF[s], a, k)
        moving = keep & np.isfinite(vel).all(1) & (np.hypot(*vel_world.T) > 1)
        assert np.allclose(vel[moving], vel_world[moving], atol=2.5)       # a 0.5-1 s difference of a smooth path
        checked += moving.sum()
        vel = np.nan_to_num(vel)                                           # no velocity -> 0, as the reader
        ref = np.concatenate([cen, 2 * wd.half, yaw[:, None], vel], 1)[keep]
        ref_labels = np.array(SYNTH_TO_NUS)[wd.label[keep]]
        sample = ds[i]
        got, labels = sample["boxes"].double().numpy(), sample["labels"].numpy()
        o, r = np.argsort(got[:, 0]), np.argsort(ref[:, 0])
        assert len(got) == len(ref) > 0 and (labels[o] == ref_labels[r]).all()
        assert np.allclose(got[o][:, [0, 1, 2, 3, 4, 5, 7, 8]], ref[r][:, [0, 1, 2, 3, 4, 5, 7, 8]], atol=1e-3)
        assert np.allclose(wrap_angle(got[o][:, 6] - ref[r][:, 6]), 0, atol=1e-5)
    assert checked > 0


def test_ego_state_and_relative_ego_motion_match_the_world(nus_root, nus_synth):
    ds = nus_reader(nus_root)
    for i in range(len(ds)):
        sample = ds[i]
        s, _ = nus_world_time(ds, ds.index[i][0])
        wd = nus_synth.world(s)
        times = [nus_world_time(ds, tok)[1] for tok in ds.index[i]]
        m = np.stack([nus_world_pose(wd, t) for t in times])
        cur_to_prev = np.linalg.inv(m[:-1]) @ m[1:]
        assert torch.allclose(sample["hist_cur_to_prev"][0], torch.eye(4))
        assert np.allclose(sample["hist_cur_to_prev"][1], cur_to_prev[0], atol=1e-4)
        assert np.allclose(sample["fut_cur_to_prev"], cur_to_prev[1:], atol=1e-4)
        # the reader differentiates the polynomial through the LIDAR_TOP poses (10 Hz) nearest EGO_DT
        # before / after (two on one side at a chain end): transcribed here on the world's poses
        chain = 0.1 * np.arange(10 * 0.5 * (NUS_N_KF[s] - 1) + 1)
        for j, t in enumerate(times[:2]):
            before, after = chain[chain <= t - nus.EGO_DT + 1e-9], chain[chain >= t + nus.EGO_DT - 1e-9]
            nodes = ([before[-1]] if len(before) else []) + [t] + ([after[0]] if len(after) else [])
            if not len(before):
                nodes.append(chain[chain >= nodes[-1] + nus.EGO_DT - 1e-9][0])
            if not len(after):
                nodes.insert(0, chain[chain <= nodes[0] - nus.EGO_DT + 1e-9][-1])
            p = np.stack([wd.ego_pose(u) for u in nodes])              # world poses (3, 3) x, y, yaw
            c = np.polyfit(np.array(nodes) - t, p, 2)
            yaw_t = wd.ego_pose(t)[2]
            rot = np.array([[math.cos(yaw_t), math.sin(yaw_t)], [-math.sin(yaw_t), math.cos(yaw_t)]])  # world -> ego
            ref = np.concatenate([rot @ c[1, :2], rot @ (2 * c[0, :2]), [c[1, 2]]])
            assert np.allclose(sample["ego_state"][j].numpy(), ref, atol=2e-3), (sample["ego_state"][j], ref)
            # and close to the world's own c_t: the speed to the fit's error
            assert abs(sample["ego_state"][j, 0] - wd.ego_state(t)[0]) < 0.1


def test_images_and_lidar2img_match_the_synthetic_cameras(nus_root, nus_synth):
    ds = nus_reader(nus_root, img_mean=(0.5,) * 3, img_std=(0.25,) * 3)       # the synthetic normalisation
    sample = ds[0]
    for j, tok in enumerate(ds.index[0][:2]):
        s, t = nus_world_time(ds, tok)
        wd = nus_synth.world(s)
        for n, ch in enumerate(nus.CAMERAS):                           # each camera at its own time
            t_cam = t + fx.CAM_OFFSET_US[ch] * 1e-6
            truth = torch.from_numpy(nus_synth.render_cameras(wd, t_cam)[fx.CAM_SYNTH[ch]])
            assert (sample["images"][j, n] - truth).abs().mean() < 0.05    # JPEG error only (~3 / 255)
            # ego(t) -> world -> ego(t_cam) -> pixels, from the world's poses
            ref = nus_synth.lidar2img[fx.CAM_SYNTH[ch]] @ np.linalg.inv(nus_world_pose(wd, t_cam)) @ nus_world_pose(wd, t)
            assert np.allclose(sample["lidar2img"][j, n], ref, rtol=1e-4, atol=1e-3), (j, ch)
    half = nus_reader(nus_root, img_hw=(45, 80))[0]
    assert half["images"].shape[-2:] == (45, 80) and half["img_shape"] == (45, 80)
    assert torch.allclose(half["lidar2img"], torch.diag(torch.tensor([0.5, 0.5, 1, 1])) @ sample["lidar2img"],
                          rtol=1e-4, atol=1e-3)


def test_box_velocity_one_sided_and_missing(nus_root, nus_synth, tmp_path):
    """The devkit's box_velocity: a box whose prev link is cut gets the one-sided difference to its next
    annotation (the world's positions, transcribed in nus_devkit_velocity), one with neither link none (0)."""
    everywhere = (-1e3, -1e3, -10, 1e3, 1e3, 10)                         # keep every box: order = annotations
    ds0 = nus_reader(nus_root, pc_range=everywhere)
    ref, toks = ds0[0]["boxes"], ds0.anns[ds0.index[0][1]]
    s, t = nus_world_time(ds0, ds0.index[0][1])
    wd, k = nus_synth.world(s), round(2 * t)
    agents = nus_box_agents(ref, wd, t)
    a, b = [n for n, box in enumerate(ref) if box[7:9].norm() > 1][:2]
    one_sided = nus_devkit_velocity(wd, NUS_N_KF[s], agents[a], k, prev=False)
    assert np.isfinite(one_sided).all()

    def edit(tables, new):
        for r in tables["sample_annotation"]:
            if r["token"] in (toks[a], toks[b]):
                r["prev"] = ""                                          # a: one-sided difference
            if r["token"] == toks[b]:
                r["next"] = ""                                          # b: no neighbour, no velocity

    got = nus_reader(nus_derived(nus_root, tmp_path, edit), pc_range=everywhere)[0]["boxes"]
    assert torch.allclose(got[a, :7], ref[a, :7])
    assert np.allclose(got[a, 7:9].double().numpy(), one_sided, atol=1e-3)   # the forward difference
    assert (got[b, 7:9] == 0).all() and torch.allclose(got[b, :7], ref[b, :7])


def test_radar_pcd_round_trip_and_empty_file(tmp_path):
    pts = np.zeros(5, RADAR_DTYPE)
    for k, name in enumerate(RADAR_FIELDS):
        pts[name] = np.arange(5) + k
    path = tmp_path / "r.pcd"
    fx.write_radar_pcd(path, pts)
    back = read_radar_pcd(path)
    assert back.dtype == RADAR_DTYPE and (back == pts).all() and RADAR_DTYPE.itemsize == 43
    with open(path, "rb") as f:
        body = f.read().split(b"DATA binary\n", 1)[1]
    assert len(body) == 5 * 43 + 1                                     # one trailing byte, as official files
    fx.write_radar_pcd(path, pts[:0])                                 # empty: one NaN point
    assert b"POINTS 1\n" in path.read_bytes() and len(read_radar_pcd(path)) == 0


def test_corrupt_and_missing_inputs_name_the_file_or_token(nus_root, tmp_path):
    ds0 = nus_reader(nus_root)
    cut_radar = ds0.keyframe_data(ds0.index[0][1], "RADAR_BACK_LEFT")
    cut_lidar = ds0.keyframe_data(ds0.index[0][2], "LIDAR_TOP")            # the first future frame
    no_pose = ds0.db.t["sample_data"][ds0.keyframe_data(ds0.index[0][1], "RADAR_FRONT")["prev"]]

    def edit(tables, new):
        data = open(os.path.join(nus_root, cut_radar["filename"]), "rb").read()
        (new / "probe" / "cut.pcd").write_bytes(data[:-50])            # payload short of POINTS x 43 bytes
        data = open(os.path.join(nus_root, cut_lidar["filename"]), "rb").read()
        (new / "probe" / "cut.pcd.bin").write_bytes(data[:-6])         # not a multiple of 20 bytes
        for r in tables["sample_data"]:
            r["filename"] = {cut_radar["token"]: "probe/cut.pcd", cut_lidar["token"]: "probe/cut.pcd.bin"}.get(
                r["token"], r["filename"])
        tables["ego_pose"] = [r for r in tables["ego_pose"] if r["token"] != no_pose["ego_pose_token"]]

    ds = nus_reader(nus_derived(nus_root, tmp_path, edit))
    with pytest.raises(KeyError, match=f"ego_pose.json .* token '{no_pose['ego_pose_token']}'"):
        ds[0]                                                          # RADAR_FRONT's sweep comes first
    ds.radars = ("RADAR_BACK_LEFT",)
    with pytest.raises(ValueError, match=re.escape(os.path.join(ds.root, "probe/cut.pcd")) + ": truncated"):
        ds[0]
    ds.radars = ("RADAR_BACK_RIGHT",)
    with pytest.raises(ValueError, match=re.escape(os.path.join(ds.root, "probe/cut.pcd.bin"))):
        ds[0]
    cs = ds.db.t["calibrated_sensor"].pop(cut_lidar["calibrated_sensor_token"])
    with pytest.raises(KeyError, match=cut_lidar["calibrated_sensor_token"]):
        ds[0]
    ds.db.t["calibrated_sensor"][cs["token"]] = cs
    os.remove(os.path.join(ds.root, "probe", "cut.pcd.bin"))
    with pytest.raises(FileNotFoundError, match="cut.pcd.bin"):
        ds[0]
    os.remove(os.path.join(ds.root, NUS_VERSION, "sample_annotation.json"))
    with pytest.raises(FileNotFoundError, match="sample_annotation.json"):
        nus_reader(ds.root)


def test_two_training_steps_on_the_nuscenes_fixture(nus_root, tmp_path):
    """`--data nuscenes` end to end at reduced resolution: two steps, checkpoint, finite losses."""
    import train as train_mod
    flags = ["--bev_h", "8", "--bev_w", "8", "--dim", "16", "--heads", "2", "--layers", "1", "--ffn_dim", "32",
             "--mig_groups", "2", "--occ_bins", "4", "--radar_pfn_dim", "8", "--img_h", "90", "--img_w", "160",
             "--n_cam", "6", "--n_sweeps", "6", "--n_future", "1", "--n_future_eval", "2", "--steps", "2",
             "--batch_size", "2", "--camera_baseline", "false", "--evaluate", "false"]
    train_mod.main(["--tiny", *flags, "--data", "nuscenes", "--dataroot", nus_root, "--version", NUS_VERSION,
                    "--out_dir", str(tmp_path)])
    ckpt = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert ckpt["step"] == 2 and all(math.isfinite(h["loss"]) for h in ckpt["history"])


def test_box_attributes_points_and_pose_for_the_devkit_evaluation(nus_root, nus_synth):
    """Per box: the annotation's attribute (the fixture's, from the agent's state as road_users.agent_attributes),
    num_lidar_pts + num_radar_pts, velocity_valid; per sample: its token and global_from_ego."""
    from road_users import agent_attributes
    ds = nus_reader(nus_root)
    anns = {a["sample_token"]: [] for a in ds.db.t["sample_annotation"].values()}
    for a in ds.db.t["sample_annotation"].values():
        anns[a["sample_token"]].append(a)
    for i in (0, len(ds) - 1):
        sample, tok = ds[i], ds.index[i][1]
        s, t = nus_world_time(ds, tok)
        wd = nus_synth.world(s)
        cen, _, _ = wd.boxes_in_ego(t)
        keep = (wd.label >= 0) & (np.abs(cen[:, 0]) <= 25.6) & (np.abs(cen[:, 1]) <= 25.6)
        want = agent_attributes(wd.label[keep], wd.velocity_at(t)[keep], parked=wd.parked[keep])   # at t
        o, r = np.argsort(sample["boxes"][:, 0].numpy()), np.argsort(cen[keep][:, 0])
        assert (sample["attributes"].numpy()[o] == want[r]).all()
        pts = sorted(a["num_lidar_pts"] + a["num_radar_pts"] for a in anns[tok]
                     if np.abs(np.linalg.inv(sample["ego_to_global"].numpy()) @ [*a["translation"], 1])[:2].max() <= 25.6)
        assert sorted(sample["num_pts"].tolist()) == pts and sample["velocity_valid"].all()
        assert sample["sample_token"] == tok and sample["ego_to_global"].dtype == torch.float64
        assert torch.allclose(sample["ego_to_global"], torch.from_numpy(ds.ego_pose(ds.keyframe_data(tok, "LIDAR_TOP"))))


def nus_scene_chains(nus_root):
    """{scene name: its sample tokens in time order}, read from the fixture's scene.json / sample.json."""
    tables = {}
    for name in ("scene", "sample"):
        with open(os.path.join(nus_root, NUS_VERSION, name + ".json")) as f:
            tables[name] = {r["token"]: r for r in json.load(f)}
    chains = {}
    for sc in tables["scene"].values():
        chain = [t for t, r in tables["sample"].items() if r["scene_token"] == sc["token"]]
        chains[sc["name"]] = sorted(chain, key=lambda t: tables["sample"][t]["timestamp"])
        assert chains[sc["name"]][0] == sc["first_sample_token"] and chains[sc["name"]][-1] == sc["last_sample_token"]
    return chains


def test_padded_history_repeats_the_first_keyframe_and_every_keyframe_is_a_sample(nus_root, nus_synth):
    """pad_history=True, n_future=0: one sample per keyframe; at a scene start the missing history is the
    scene's first keyframe again (the same images, radar, ego_state; hist_cur_to_prev the identity), and
    from keyframe `history` on a sample is the unpadded reader's. Checked on a scene whose ego moves between
    its first two keyframes (the world says which), so the real motion differs from the padding."""
    pad = nus_reader(nus_root, history=2, n_future=0, pad_history=True)
    real = nus_reader(nus_root, history=2, n_future=1)                 # a scene's first: keyframes 0, 1, 2 (+ 3)
    alone = nus_reader(nus_root, history=0, n_future=0)                # keyframe k by itself
    chains = nus_scene_chains(nus_root)
    names = sorted(chains)                                             # the readers' scene order
    assert [ix[-1] for ix in pad.index] == [t for name in names for t in chains[name]]
    world_of = fx.fixture_scene_names(NUS_VERSION, 2).index            # scene name -> fixture scene
    step = [np.hypot(*np.diff(nus_synth.world(world_of(n)).ego_pose([0.0, 0.5])[:, :2], axis=0)[0]) for n in names]
    sc = int(np.argmax(step))
    assert step[sc] > 1.0                                              # this scene's ego moves 1 m or more
    c = chains[names[sc]]
    p0, r0, a0 = pad.scene_samples(sc)[0], real.scene_samples(sc)[0], alone.scene_samples(sc)[0]
    assert pad.index[p0:p0 + 3] == [[c[0]] * 3, [c[0], c[0], c[1]], c[:3]] and real.index[r0] == c[:4]
    first, second, third = pad[p0], pad[p0 + 1], pad[p0 + 2]
    key0 = alone[a0]
    assert first["sample_token"] == c[0] and torch.equal(first["hist_cur_to_prev"], torch.eye(4).expand(3, 4, 4))
    for j in range(3):
        assert torch.equal(first["images"][j], key0["images"][0]) and torch.equal(first["lidar2img"][j], key0["lidar2img"][0])
        assert torch.equal(first["radar"][j], key0["radar"][0]) and torch.equal(first["ego_state"][j], key0["ego_state"][0])
    # keyframe 1: history (0, 0, 1): one repeated step, then the real motion 1 -> 0
    assert torch.equal(second["hist_cur_to_prev"][1], torch.eye(4))
    ref = real[r0]
    assert torch.equal(second["hist_cur_to_prev"][2], ref["hist_cur_to_prev"][1])
    assert not torch.allclose(second["hist_cur_to_prev"][2], torch.eye(4), atol=1e-3)   # the ego moves
    assert torch.equal(second["images"][1], key0["images"][0]) and torch.equal(second["images"][2], ref["images"][1])
    # keyframe 2 has its real history: the unpadded reader's sample, less the future
    for k in ("images", "lidar2img", "ego_state", "hist_cur_to_prev", "boxes", "labels", "ego_to_global"):
        assert torch.equal(third[k], ref[k]), k
    assert third["sample_token"] == ref["sample_token"] == c[2]
    assert all(torch.equal(a, b) for a, b in zip(third["radar"], ref["radar"]))
    # no future: the current keyframe's LiDAR alone
    assert first["fut_cur_to_prev"].shape == (0, 4, 4) and first["lidar_origin"].shape == (1, 3)
    assert len(first["lidar_points"]) == 1 and torch.equal(first["lidar_points"][0], key0["lidar_points"][0])
    last = pad[p0 + len(c) - 1]
    assert last["sample_token"] == c[-1] and not torch.equal(last["images"][-1], last["images"][-2])
    assert pad.scene_samples(1)[0] == len(chains[names[0]])
    batch = collate([pad[0], pad[len(chains[names[0]])]])              # the second scene's first keyframe
    assert batch["images"].shape == (2, 3, 6, 3, *NUS_HW) and batch["fut_cur_to_prev"].shape == (2, 0, 4, 4)


def _write_detector(tmp_path):
    from crisp import CRISPConfig
    from e2e import CRISPDetector
    cfg = CRISPConfig.preset("tiny", bev_h=8, bev_w=8, dim=16, heads=2, layers=1, ffn_dim=32, mig_groups=2, occ_bins=4,
                             radar_pfn_dim=8, img_h=90, img_w=160, n_cam=6, n_sweeps=2, n_future=1, n_future_eval=1,
                             w_tau=[1.0, 1.0])
    torch.manual_seed(0)
    path = tmp_path / "ckpt_detect.pt"
    torch.save({"model": CRISPDetector(cfg, class_names=targets.NUSCENES_CLASSES).state_dict(), "config": cfg.to_dict(),
                "task": "detect", "class_names": list(targets.NUSCENES_CLASSES), "format": 2}, path)
    return str(path)


def test_detect_eval_only_writes_a_nuscenes_submission(nus_root, tmp_path):
    """finetune.py --eval_only on the fixture with a (randomly initialised) detector checkpoint in
    finetune.py's format: results.json with the official metrics and nuscenes_submission.json keyed by the
    held-out sample tokens: every keyframe of the val split's scenes, first and last included (the devkit's
    DetectionEval asserts the two token sets are equal), and the log says when the submission falls short."""
    import finetune
    ckpt = _write_detector(tmp_path)
    val_tokens = nus_scene_chains(nus_root)["scene-0103"]               # the fixture's one mini_val scene

    def run(out, val_scenes):
        finetune.main(["--tiny", "--eval_only", "--init", ckpt, "--batch_size", "4", "--val_scenes", str(val_scenes),
                       "--data", "nuscenes", "--dataroot", nus_root, "--version", NUS_VERSION, "--out_dir", str(out)])
        strict = dict(parse_constant=lambda c: pytest.fail(f"non-JSON number {c}"))   # NaN is written as null
        return (json.load(open(out / "results.json"), **strict), json.load(open(out / "nuscenes_submission.json"),
                                                                         **strict), (out / "log.txt").read_text())

    res, sub, log = run(tmp_path / "all", 1000)
    assert res["task"] == "detect_eval" and set(res["metrics"]["label_aps"]) == set(targets.NUSCENES_CLASSES)
    assert set(sub["meta"]) == {"use_camera", "use_lidar", "use_radar", "use_map", "use_external"}
    assert set(sub["results"]) == set(val_tokens) and len(val_tokens) == NUS_VAL_KF
    assert res["submission_covers_split"] is True and res["val_scenes"] == NUS_VAL_KF
    assert f"nuScenes submission ({NUS_VAL_KF} samples: every sample of the {NUS_VERSION} val split" in log
    keys = {"sample_token", "translation", "size", "rotation", "velocity", "detection_name", "detection_score",
            "attribute_name"}
    assert sum(map(len, sub["results"].values())) > 0
    assert all(set(b) == keys and b["sample_token"] == t for t, boxes in sub["results"].items() for b in boxes)
    # --val_scenes 3: three evenly spaced keyframes (first, middle, last), and the log says the devkit refuses it
    res, sub, log = run(tmp_path / "some", 3)
    assert list(sub["results"]) == [val_tokens[0], val_tokens[NUS_VAL_KF // 2], val_tokens[-1]]
    assert res["submission_covers_split"] is False
    assert f"nuScenes submission (3 of the {NUS_VAL_KF} samples of the {NUS_VERSION} val split)" in log
    assert "NOT every sample of the split, so the devkit's DetectionEval refuses it" in log
    assert f"--val_scenes {NUS_VAL_KF} holds them all" in log


# ----------------------------------------------------------------------------- official split, LiDAR sweeps

def test_official_split_lists_sizes_and_disjoint():
    with open(SPLITS_FILE) as fh:
        table = json.load(fh)
    tv, mini = table["v1.0-trainval"], table["v1.0-mini"]
    assert (len(tv["train"]), len(tv["val"]), len(mini["train"]), len(mini["val"])) == (700, 150, 8, 2)
    for sp in (tv, mini):
        assert len(set(sp["train"])) == len(sp["train"]) and not set(sp["train"]) & set(sp["val"])
    assert set(mini["train"] + mini["val"]) <= set(tv["train"] + tv["val"])   # mini scenes are trainval scenes
    assert mini["val"] == ["scene-0103", "scene-0916"] and "scene-0061" in mini["train"]
    assert all(re.fullmatch(r"scene-\d{4}", n) for sp in (tv, mini) for n in sp["train"] + sp["val"])
    names, val = split_scenes("v1.0-trainval", "val")
    assert names == val == set(tv["val"])
    with pytest.raises(ValueError, match="no official train/val scene list"):
        split_scenes("v1.0-test", "train")


def _tc(nus_root, pretrain_interval=1, **kw):
    """What nuscenes_pool reads of a pretraining run on the fixture (pools.nuscenes_source)."""
    data = DataConfig(**{"data": "nuscenes", "dataroot": nus_root, "version": NUS_VERSION, **kw})
    return nuscenes_source(data, pretrain_interval, train_mod.PretrainSetup().lidar_sweeps)


def _cfg():
    from crisp import CRISPConfig
    return CRISPConfig(history=1, n_future=1, n_future_eval=6, img_h=NUS_HW[0], img_w=NUS_HW[1], n_cam=6,
                       n_sweeps=6, pc_range=list(NUS_PC), w_tau=[1.0, 1.0])


def test_split_file_selects_the_official_val_scenes(nus_root, tmp_path):
    """The fixture's scenes carry official mini names: scene-0061 (mini_train), scene-0103 (mini_val)."""
    ds = nus_reader(nus_root)
    assert sorted(set(ds.index_scene)) == ["scene-0061", "scene-0103"]
    val = nuscenes_pool(_cfg(), _tc(nus_root), "val", 1000, log=lambda *a: None)
    train = nuscenes_pool(_cfg(), _tc(nus_root), "train", 0, log=lambda *a: None)
    reader = val.dataset
    assert {reader.index_scene[i] for i in val.indices} == {"scene-0103"}
    assert {reader.index_scene[i] for i in train.indices} == {"scene-0061"}
    assert len(val) + len(train) == len(reader)
    # another version is refused without a list; a list overrides (val = the listed scenes)
    with pytest.raises(ValueError, match="val_scene_list"):
        nuscenes_pool(_cfg(), _tc(nus_root, version="v1.0-custom"), "val", 10, log=lambda *a: None)
    lst = tmp_path / "val.txt"
    lst.write_text("scene-0061\n")
    val2 = nuscenes_pool(_cfg(), _tc(nus_root, val_scene_list=str(lst)), "val", 1000, log=lambda *a: None)
    assert {val2.dataset.index_scene[i] for i in val2.indices} == {"scene-0061"}


def test_train_subset_is_every_kth_sample_and_targets_carry_sweeps_only_in_train(nus_root):
    full = nuscenes_pool(_cfg(), _tc(nus_root), "train", 0, log=lambda *a: None)
    sub = nuscenes_pool(_cfg(), _tc(nus_root, pretrain_interval=3), "train", 0, log=lambda *a: None)
    assert sub.indices == full.indices[::3]                          # pretraining: --pretrain_interval
    sub = nuscenes_pool(_cfg(), _tc(nus_root, pretrain_interval=3), "train", 0, log=lambda *a: None,
                                  interval=2)                        # finetune.py passes --detect_interval
    assert sub.indices == full.indices[::2]
    assert train_mod.ABLATION_RECIPE["pretrain_interval"] == 8
    assert train_mod.ABLATION_RECIPE["detect_interval"] == 4
    val = nuscenes_pool(_cfg(), _tc(nus_root), "val", 1000, log=lambda *a: None)
    assert full.lidar_sweeps == train_mod.PretrainSetup().lidar_sweeps == 2 and val.lidar_sweeps == 0
    i = full.indices[0]
    assert len(full[0]["lidar_points"][0]) > len(full.dataset.sample(i, 0)["lidar_points"][0])


def test_lidar_sweeps_are_the_previous_scans_in_the_keyframe_ego_frame(nus_root, nus_synth):
    """Keyframe + 2 previous LIDAR_TOP sweeps (the fixture's LiDAR runs at 10 Hz: 0.1 s and 0.2 s
    before), each the synthetic scan of its time moved by the world's ego poses into ego(t_key)."""
    ds = nus_reader(nus_root)
    i = 1                                                              # frames from keyframe 1: sweeps exist
    got = ds.sample(i, lidar_sweeps=2)["lidar_points"]
    assert torch.equal(ds[i]["lidar_points"][0], ds.sample(i, 0)["lidar_points"][0])   # default: keyframe alone
    for j, tok in enumerate(ds.index[i][1:]):                          # frames t .. t + T_f
        s, t = nus_world_time(ds, tok)
        wd = nus_synth.world(s)
        key_from_world = np.linalg.inv(nus_world_pose(wd, t))
        parts = []
        for dt in (0.0, 0.1, 0.2):
            scan = fx.fixture_lidar(nus_synth, wd, t - dt)[0].astype(np.float64)   # ego(t - dt), no body points
            a = key_from_world @ nus_world_pose(wd, t - dt)
            parts.append(scan @ a[:3, :3].T + a[:3, 3])
        truth = np.concatenate(parts)
        assert got[j].shape == truth.shape, j
        assert np.allclose(got[j].numpy(), truth, atol=2e-3), j
    # a scene's first keyframe has no previous sweep (chain start): the keyframe alone
    ds0 = nus_reader(nus_root, history=0)
    assert ds0.keyframe_data(ds0.index[0][0], "LIDAR_TOP")["prev"] == ""
    assert torch.equal(ds0.sample(0, 2)["lidar_points"][0], ds0.sample(0, 0)["lidar_points"][0])


def test_a_scene_in_neither_official_list_is_named_in_the_pool_log(nus_root, tmp_path):
    """A scene of the data outside the official train and val lists is in no pool, and each pool's log
    line names it; --val_scene_list (every other scene is train) leaves none out."""
    def edit(tables, new):
        for r in tables["scene"]:
            if r["name"] == "scene-0061":                              # the fixture's mini_train scene
                r["name"] = "scene-custom"

    root = nus_derived(nus_root, tmp_path, edit)
    lines = []
    val = nuscenes_pool(_cfg(), _tc(root), "val", 1000, log=lines.append)
    assert {val.dataset.index_scene[i] for i in val.indices} == {"scene-0103"}
    assert lines[-1].endswith("; 1 scene(s) of the data in neither official list, so in no pool: scene-custom")
    with pytest.raises(ValueError, match="train split has no keyframes.*neither official list.*scene-custom"):
        nuscenes_pool(_cfg(), _tc(root), "train", 0, log=lines.append)
    nuscenes_pool(_cfg(), _tc(nus_root), "val", 1000, log=lines.append)   # the fixture as written
    assert "neither official list" not in lines[-1] and lines[-1].startswith(f"nuScenes {NUS_VERSION} val: ")
    lst = tmp_path / "val.txt"
    lst.write_text("scene-0103\n")
    train = nuscenes_pool(_cfg(), _tc(root, val_scene_list=str(lst)), "train", 0, log=lines.append)
    assert {train.dataset.index_scene[i] for i in train.indices} == {"scene-custom"}
    assert "neither official list" not in lines[-1]


@pytest.mark.parametrize("listed", [[], ["scene-0061"], ["scene-0103"], ["scene-0061", "scene-0103"]])
def test_a_custom_val_list_gives_disjoint_splits_that_cover_the_data(nus_root, tmp_path, listed):
    """With --val_scene_list, val is the listed scenes and train every other one: every sample of the reader
    is in exactly one split. An empty list and a list naming a scene the data lacks are refused by name."""
    lst = tmp_path / "val.txt"
    lst.write_text("\n".join(listed) + "\n")
    tc = _tc(nus_root, val_scene_list=str(lst))
    if not listed:
        with pytest.raises(ValueError, match="the file is empty"):
            nuscenes_pool(_cfg(), tc, "val", 1000, log=lambda *a: None)
        return
    pools = {}
    for split in ("train", "val"):
        try:
            pools[split] = set(nuscenes_pool(_cfg(), tc, split, 1000, log=lambda *a: None).indices)
        except ValueError as e:                              # every scene listed: the train split is empty
            assert split == "train" and len(listed) == 2 and "no keyframes" in str(e)
            pools[split] = set()
    reader = nus_reader(nus_root)
    assert not pools["train"] & pools["val"] and pools["train"] | pools["val"] == set(range(len(reader)))
    assert {reader.index_scene[i] for i in pools["val"]} == set(listed)
    lst.write_text("\n".join(listed + ["scene-9999"]))
    with pytest.raises(ValueError, match=r"--val_scene_list .*: 1 scene\(s\) not in .*: scene-9999"):
        nuscenes_pool(_cfg(), tc, "val", 1000, log=lambda *a: None)


# ----------------------------------------------------------------------------- downstream targets

def nus_annotated(wd, n_kf):
    """{agent: its annotated keyframes} of a fixture world: the labelled agents within 60 m of the ego
    (nuscenes_fixture._write_annotations), from the world itself."""
    out = {}
    for k in range(n_kf):
        c, _, _ = wd.boxes_in_ego(0.5 * k)
        for a in np.flatnonzero((wd.label >= 0) & (np.hypot(c[:, 0], c[:, 1]) < 60)):
            out.setdefault(int(a), []).append(k)
    return out


def nus_world_to_ego(xy, pose):
    """World points (..., 2) -> the ego frame of pose (x, y, yaw)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(xy, np.float64) - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def nus_box_agents(boxes, wd, t):
    """The world agent of each box (K, >= 2) of the ego frame at time t (its centre, to 1 mm)."""
    c, _, _ = wd.boxes_in_ego(t)
    d = np.linalg.norm(boxes[:, None, :2].double().numpy() - c[None, :, :2], axis=-1)
    assert (d.min(1) < 1e-3).all()
    return d.argmin(1)


def test_scene_order_lists_each_scenes_samples_in_time_order(nus_root):
    ds = nus_reader(nus_root)
    chains = nus_scene_chains(nus_root)
    assert ds.n_scenes == 2 and [ds.scene_samples(s) for s in range(2)] == [list(range(7)), [7, 8]]
    for s, name in enumerate(sorted(chains)):
        for i in ds.scene_samples(s):
            smp = ds[i] if i in (0, 6, 8) else None
            si, k = ds.index_frame[i]
            assert si == s and ds.index[i][1] == chains[name][k] and k == ds.scene_samples(s).index(i) + 1
            if smp is not None:
                assert (smp["scene_index"], smp["frame_index"]) == (s, k) and type(smp["frame_index"]) is int
                assert smp["scene_token"] == ds.db.t["sample"][smp["sample_token"]]["scene_token"]
    pad = nus_reader(nus_root, history=2, n_future=0, pad_history=True)   # every keyframe: frame 0 .. L - 1
    assert [pad.index_frame[i][1] for i in pad.scene_samples(0)] == list(range(NUS_N_KF[0]))
    with pytest.raises(IndexError, match="scene index 2"):
        ds.scene_samples(2)


def test_track_ids_and_futures_are_the_synthetic_agents_annotation_chains(nus_root, nus_synth):
    """Track ids: the instance.json index of each box's instance, stable over a scene and one per agent.
    Futures: PredictHelper's rule on the fixture's chains (each agent annotated at the keyframes where it is
    within 60 m): the next <= 12 annotations less than 6.15 s ahead, the world's positions in the current
    ego frame, masked past the chain end (a scene end, or an agent out of range)."""
    ds = nus_reader(nus_root, history=0, n_future=0)
    with open(os.path.join(nus_root, NUS_VERSION, "instance.json")) as f:
        inst_index = {r["token"]: n for n, r in enumerate(json.load(f))}
    id_of = {}
    partial = full = 0
    for i in range(len(ds)):
        s, k = ds.index_frame[i]
        if k % 3 and k != NUS_N_KF[s] - 1:
            continue                                                  # a third of the keyframes, and each last
        wd, smp = nus_synth.world(s), ds[i]
        agents = nus_box_agents(smp["boxes"], wd, 0.5 * k)
        chains, pose = nus_annotated(wd, NUS_N_KF[s]), wd.ego_pose(0.5 * k)
        anns = {ds.db.t["sample_annotation"][t]["instance_token"] for t in ds.anns[smp["sample_token"]]}
        assert set(smp["track_ids"].tolist()) <= {inst_index[t] for t in anns}
        assert smp["future_centres"].shape == (len(agents), 12, 2) and smp["future_valid"].dtype == torch.bool
        for n, a in enumerate(agents):
            assert id_of.setdefault((s, a), int(smp["track_ids"][n])) == smp["track_ids"][n]
            nxt = [q for q in chains[a] if q > k][:12]
            nxt = [q for q in nxt if 0.5 * (q - k) < 6 + 0.15]
            want = np.zeros((12, 2))
            if nxt:
                want[:len(nxt)] = nus_world_to_ego(np.stack([wd.boxes_at(0.5 * q)[0][a, :2] for q in nxt]), pose)
            assert smp["future_valid"][n].tolist() == [j < len(nxt) for j in range(12)]
            assert np.allclose(smp["future_centres"][n].numpy(), want, atol=1e-3)
            full, partial = full + (len(nxt) == 12), partial + (0 < len(nxt) < 12)
    assert len(set(id_of.values())) == len(id_of) and full > 0 and partial > 0   # one id per agent


def test_occupancy_boxes_are_the_vehicles_of_the_next_keyframes_in_the_current_frame(nus_root, nus_synth):
    """occ_boxes[j]: the vehicle agents (car, truck, cyclist: no pedestrians) annotated at keyframe k + j,
    j = 0 .. 6, as x, y, z, l, w, h, yaw in the current ego frame, ids their track ids; frames past the
    scene end are empty and occ_valid False."""
    ds = nus_reader(nus_root, history=0, n_future=0)
    for i in (0, len(ds) - 3):                                        # scene 0 from its start; scene 1 near its end
        s, k = ds.index_frame[i]
        wd, smp = nus_synth.world(s), ds[i]
        chains, pose = nus_annotated(wd, NUS_N_KF[s]), wd.ego_pose(0.5 * k)
        assert smp["occ_valid"].tolist() == [k + j < NUS_N_KF[s] for j in range(7)]
        track = dict(zip(nus_box_agents(smp["boxes"], wd, 0.5 * k).tolist(), smp["track_ids"].tolist()))
        for j in range(7):
            got, ids = smp["occ_boxes"][j].double().numpy(), smp["occ_ids"][j]
            want = [a for a, ks in chains.items() if k + j in ks and wd.label[a] != 2]
            assert got.shape == (len(want), 7) and ids.shape == (len(want),) and ids.dtype == torch.int64
            if not want:
                assert not smp["occ_valid"][j] or not len(got)
                continue
            cen, yaw = wd.boxes_at(0.5 * (k + j))
            ref = np.concatenate([nus_world_to_ego(cen[want, :2], pose), cen[want, 2:], 2 * wd.half[want],
                                  wrap_angle(yaw[want] - pose[2])[:, None]], 1)
            o, r = np.lexsort(got[:, :2].T), np.lexsort(ref[:, :2].T)
            assert np.allclose(got[o][:, :6], ref[r][:, :6], atol=1e-3)
            assert np.allclose(wrap_angle(got[o][:, 6] - ref[r][:, 6]), 0, atol=1e-5)
            assert all(track.get(a, int(q)) == int(q) for a, q in zip(np.array(want)[r], ids.numpy()[o]))
    assert not any(len(b) for b in ds[len(ds) - 1]["occ_boxes"][1:])   # the last keyframe: no future


def test_ego_future_and_command_are_the_worlds_next_poses(nus_root, nus_synth):
    """ego_future: the world's next 6 keyframe positions in the current ego frame; command: UniAD's 2 m rule
    on them (targets.driving_command). The fixture's scene 0 ego turns left at its junction, so a turn
    gives a left / right command: the last waypoint 2 m or more aside, the heading turned past 45 degrees
    to that side."""
    ds = nus_reader(nus_root, history=0, n_future=0)
    commands, turns = set(), set()
    for i in range(0, len(ds), 2):
        s, k = ds.index_frame[i]
        wd, smp = nus_synth.world(s), ds[i]
        valid = [k + j < NUS_N_KF[s] for j in range(1, 7)]
        want = np.zeros((6, 2))
        for j in range(6):
            if valid[j]:
                want[j] = nus_world_to_ego(wd.ego_pose(0.5 * (k + j + 1))[:2], wd.ego_pose(0.5 * k))
        assert smp["ego_future_valid"].tolist() == valid
        assert np.allclose(smp["ego_future"].numpy(), want, atol=1e-3)
        assert smp["command"].dtype == torch.int64 and smp["command"].shape == ()
        assert int(smp["command"]) == targets.driving_command(want, np.array(valid))
        commands.add(int(smp["command"]))
        if any(valid):
            last = wd.ego_pose(0.5 * (k + 1 + np.flatnonzero(valid)[-1]))
            turned = wrap_angle(last[2] - wd.ego_pose(0.5 * k)[2])
            if abs(turned) > math.pi / 4:                               # a turn within the horizon
                turns.add((int(smp["command"]), int(np.sign(turned))))
    assert len(commands) >= 2                                        # the fixture turns: not all "forward"
    assert (targets.COMMANDS.index("left"), 1) in turns or (targets.COMMANDS.index("right"), -1) in turns, turns


def nus_map_world(ds, smp, wd, t):
    """(H, W, 2) world coordinates of the map cells' centres of a sample at world time t."""
    H, W = NUS_MAP_HW
    x0, y0, _, x1, y1, _ = NUS_PC
    X, Y = np.meshgrid(x0 + (np.arange(W) + 0.5) * (x1 - x0) / W, y0 + (np.arange(H) + 0.5) * (y1 - y0) / H)
    ex, ey, eyaw = wd.ego_pose(t)
    c, s = math.cos(eyaw), math.sin(eyaw)
    return np.stack([ex + c * X - s * Y, ey + s * X + c * Y], -1)


def nus_seg_dist(P, segs):
    """Distance (...) from points P (..., 2) to the nearest of segments (S, 2, 2)."""
    segs = np.asarray(segs, np.float64)
    a, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    u = np.clip(((P[..., None, :] - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
    return np.linalg.norm(P[..., None, :] - a - u[..., None] * d, axis=-1).min(-1)


def nus_inside(P, ring):
    """Even-odd point-in-polygon of points P (..., 2) in the ring (N, 2)."""
    ring = np.asarray(ring, np.float64)
    out = np.zeros(P.shape[:-1], bool)
    for (xa, ya), (xb, yb) in zip(ring, np.roll(ring, -1, 0)):
        cross = (ya > P[..., 1]) != (yb > P[..., 1])
        x = xa + (P[..., 1] - ya) * (xb - xa) / np.where(yb != ya, yb - ya, 1)
        out ^= cross & (P[..., 0] < x)
    return out


def nus_edges(ring, closed=True):
    ring = np.asarray(ring, np.float64)
    nxt = np.roll(ring, -1, 0) if closed else ring[1:]
    return np.stack([ring[:len(nxt)], nxt], 1)


def test_map_masks_are_the_fixture_map_in_the_ego_frame(nus_root, nus_synth):
    """The layers against the fixture's map geometry (nuscenes_fixture.MAP_*, world coordinates) at the
    world's ego pose, away from the cells a rasterisation may put either way: drivable = inside a
    drivable polygon and none of its holes; divider / crossing cells near a divider / the two longest
    edges of a crossing (the third longest absent); contour on the union's boundary (the road edges, the
    island) and not on the seams inside it; lanes their union."""
    ds = nus_reader(nus_root, history=0, n_future=0)
    cell = (NUS_PC[3] - NUS_PC[0]) / NUS_MAP_HW[1]
    dividers = np.concatenate([nus_edges(p, False) for p in fx.MAP_ROAD_DIVIDERS + fx.MAP_LANE_DIVIDERS])
    ped = [nus_edges(p) for p in fx.MAP_PED_CROSSINGS]
    longest = np.concatenate([e[np.argsort(np.linalg.norm(e[:, 1] - e[:, 0], axis=1))[-2:]] for e in ped])
    third = ped[0][3:4]                                               # (10, 7) - (10, 2): 5 m, not drawn
    polys = [p for rec in fx.MAP_DRIVABLE for p in rec]
    drv_edges = np.concatenate([nus_edges(r) for e, h in polys for r in [e] + h])
    boundary = np.concatenate([nus_edges([(-80, 7), (50, 7)], False), nus_edges([(-80, -7), (100, -7)], False),
                               nus_edges(fx.MAP_ISLAND)])            # on the union of road_segment and lane
    seams = np.array([[(20, -3), (20, 3)], [(-80, 3.5), (8, 3.5)], [(16, 3.5), (50, 3.5)],
                      [(-80, -3.5), (8, -3.5)], [(16, -3.5), (42, -3.5)]], np.float64)
    cover = {k: [0, 0] for k in ("divider", "crossing", "contour")}   # cells on the geometry: set, all
    sure_cells = 0
    for i in range(0, len(ds), 4):
        s, k = ds.index_frame[i]
        wd, smp = nus_synth.world(s), ds[i]
        m = smp["map_masks"].numpy()
        assert m.shape == (5, *NUS_MAP_HW) and m.dtype == bool and (m[4] == m[1] | m[2] | m[3]).all()
        P = nus_map_world(ds, smp, wd, 0.5 * k)
        inside = np.zeros(P.shape[:2], bool)
        for e, h in polys:
            inside |= nus_inside(P, e) & ~np.any([nus_inside(P, q) for q in h] or [np.zeros_like(inside)], 0)
        sure = nus_seg_dist(P, drv_edges) > 1.5 * cell
        assert (m[0] == inside)[sure].all()
        sure_cells += sure.sum()
        d_div, d_long = nus_seg_dist(P, dividers), nus_seg_dist(P, longest)
        near_contour = nus_seg_dist(P, np.concatenate([boundary, nus_edges(fx.MAP_SIDE_STREET)])) < 4 * cell
        assert (d_div[m[1]] < 2.5 * cell).all() and (d_long[m[2]] < 2.5 * cell).all()
        assert not m[2][(nus_seg_dist(P, third) < 0.3 * cell) & (d_long > 3 * cell)].any()
        off = (nus_seg_dist(P, seams) < 0.5 * cell) & (nus_seg_dist(P, boundary) > 4 * cell)
        assert not m[3][off].any()
        for name, layer, on in (("divider", m[1], (d_div < 0.3 * cell) & (d_long > 5 * cell) & ~near_contour),
                                ("crossing", m[2], (d_long < 0.3 * cell) & ~near_contour),   # clear of the filter
                                ("contour", m[3], nus_seg_dist(P, boundary) < 0.3 * cell)):
            cover[name][0] += layer[on].sum()
            cover[name][1] += on.sum()
    assert sure_cells > 10_000 and all(n > 20 and hit > 0.9 * n for hit, n in cover.values()), cover


def test_map_errors_name_the_file_and_no_map_without_map_hw(nus_root, tmp_path):
    import shutil

    def copy_maps(new):
        os.unlink(new / "maps")
        shutil.copytree(os.path.join(nus_root, "maps"), new / "maps")

    def no_map(tables, new):
        copy_maps(new)
        os.remove(new / "maps" / "expansion" / "boston-seaport.json")

    root = nus_derived(nus_root, tmp_path / "a", no_map)
    with pytest.raises(FileNotFoundError, match=re.escape(os.path.join(root, "maps", "expansion",
                                                                       "boston-seaport.json")) + ".*v1.3"):
        nus_reader(root)
    ds = nus_reader(root, map_hw=None)                               # no map_masks, no map needed
    assert "map_masks" not in ds[0] and ds[0]["track_ids"].shape == ds[0]["labels"].shape

    def old_map(tables, new):
        copy_maps(new)
        path = new / "maps" / "expansion" / "boston-seaport.json"
        m = json.loads(path.read_text())
        m["version"] = "1.2"
        path.write_text(json.dumps(m))

    root = nus_derived(nus_root, tmp_path / "b", old_map)
    ds = nus_reader(root)
    ds[0]                                                             # scene-0061: singapore-onenorth, v1.3
    with pytest.raises(ValueError, match=r"boston-seaport.json: map expansion version 1.2; expected v1.3"):
        ds[ds.scene_samples(1)[0]]
    assert MapExpansion(os.path.join(nus_root, "maps", "expansion", "boston-seaport.json")).version == "1.3"

    def bad_location(tables, new):
        tables["log"][0]["location"] = "atlantis"

    with pytest.raises(ValueError, match="location 'atlantis' is not a nuScenes map location"):
        nus_reader(nus_derived(nus_root, tmp_path / "c", bad_location))


def nus_first_box_annotation(ds, i):
    """The sample_annotation record of sample i's first box."""
    sample = ds.index[i][-1 - ds.n_future]
    toks = ds.boxes(sample, ds.ego_pose(ds.keyframe_data(sample, "LIDAR_TOP")))[3]
    return ds.db.t["sample_annotation"][toks[0]]


def test_future_follows_the_devkit_on_a_gap_and_refuses_broken_chains(nus_root, tmp_path):
    """PredictHelper takes the next annotations of the chain whatever keyframes they skip, while less than
    6 s + 0.15 s after the sample: an agent annotated at keyframes 0, 2, ..., 12, 13 has from keyframe 0 the
    6 futures of 2 .. 12 (13 is 6.5 s ahead). A `next` token that does not exist, or that leads into
    another scene or back in time, is refused by name."""
    ds0 = nus_reader(nus_root, history=0, n_future=0)
    chains = {}
    for a in ds0.db.t["sample_annotation"].values():
        chains.setdefault(a["instance_token"], []).append(a)
    first = ds0.db.t["sample"][ds0.index[0][0]]
    full = [c for c in chains.values() if len(c) == NUS_N_KF[0] and c[0]["sample_token"] == first["token"]
            and ds0.db.t["sample"][c[0]["sample_token"]]["scene_token"] == first["scene_token"]]
    ref = ds0[0]
    inst = next(c[0]["instance_token"] for c in full if ds0.instance_index[c[0]["instance_token"]] in ref["track_ids"])
    n = ref["track_ids"].tolist().index(ds0.instance_index[inst])
    assert ref["future_valid"][n].all()

    def gap(tables, new):
        recs = {r["sample_token"]: r for r in tables["sample_annotation"] if r["instance_token"] == inst}
        keep = [recs[t] for t in nus_scene_chains(nus_root)["scene-0061"]]
        keep = [r for q, r in enumerate(keep) if q % 2 == 0 or q == len(keep) - 1]   # 0, 2, .., 12, 13
        drop = {r["token"] for r in recs.values()} - {r["token"] for r in keep}
        tables["sample_annotation"] = [r for r in tables["sample_annotation"] if r["token"] not in drop]
        for q, r in enumerate(keep):
            r["prev"], r["next"] = keep[q - 1]["token"] if q else "", keep[q + 1]["token"] if q + 1 < len(keep) else ""
        rec = next(r for r in tables["instance"] if r["token"] == inst)
        rec["nbr_annotations"], rec["last_annotation_token"] = len(keep), keep[-1]["token"]

    got = nus_reader(nus_derived(nus_root, tmp_path / "gap", gap), history=0, n_future=0)[0]
    m = got["track_ids"].tolist().index(ds0.instance_index[inst])
    assert got["future_valid"][m].tolist() == [True] * 6 + [False] * 6
    assert torch.allclose(got["future_centres"][m, :6], ref["future_centres"][n, 1:12:2])
    assert (got["future_centres"][m, 6:] == 0).all()

    ann = nus_first_box_annotation(ds0, 0)
    other = next(a for a in ds0.db.t["sample_annotation"].values()
                 if ds0.db.t["sample"][a["sample_token"]]["scene_token"] != first["scene_token"])
    for name, target, err, match in (("missing", "f" * 32, KeyError, "f" * 32),
                                     ("scene", other["token"], ValueError, "stay with its instance"),
                                     ("time", ann["token"], ValueError, "go forward in time")):
        def edit(tables, new, target=target):
            for r in tables["sample_annotation"]:
                if r["token"] == ann["token"]:
                    r["next"] = target
                if name == "scene" and r["token"] == target:
                    r["instance_token"] = ann["instance_token"]          # the same instance, in the other scene

        ds = nus_reader(nus_derived(nus_root, tmp_path / name, edit), history=0, n_future=0)
        with pytest.raises(err, match=match):
            ds[0]


def test_the_pool_reads_map_masks_on_the_models_bev_grid(nus_root):
    cfg = _cfg()
    cfg.bev_h, cfg.bev_w = 20, 24
    pool = nuscenes_pool(cfg, _tc(nus_root), "val", 1, log=lambda *a: None, maps=True)
    assert pool.dataset.map_hw == (20, 24) and pool[0]["map_masks"].shape == (5, 20, 24)
    plain = nuscenes_pool(cfg, _tc(nus_root), "val", 1, log=lambda *a: None)     # pretraining: no map read
    assert plain.dataset.map_hw is None and "map_masks" not in plain[0]


def test_downstream_stack_on_the_nuscenes_fixture(nus_root, tmp_path):
    """`downstream.py --data nuscenes` end to end at reduced width: one step of the stack with the nuScenes
    classes on every val keyframe in time order; --eval_only writes the devkit's tracking submission, one
    entry per val sample token."""
    import json

    import downstream
    flags = ["--dim", "16", "--heads", "2", "--layers", "1", "--ffn_dim", "32", "--mig_groups", "2",
             "--occ_bins", "4", "--radar_pfn_dim", "8", "--img_h", "90", "--img_w", "160", "--n_cam", "6",
             "--n_sweeps", "6", "--data", "nuscenes", "--dataroot", nus_root, "--version", NUS_VERSION]
    out = downstream.main(["--tiny", *flags, "--steps", "1", "--warmup", "1", "--batch_size", "2", "--seeds", "1",
                           "--det_boot", "2", "--out_dir", str(tmp_path)])
    assert out["val_scenes"] == 1 and out["val_samples"] == NUS_VAL_KF
    ev = downstream.main(["--tiny", *flags, "--eval_only", "--init", str(tmp_path / "ckpt_stack.pt"),
                          "--out_dir", str(tmp_path / "eval")])
    with open(tmp_path / "eval" / "tracking_results.json") as f:
        sub = json.load(f)
    assert len(sub["results"]) == NUS_VAL_KF and sub["meta"]["use_radar"]
    assert ev["metrics"].keys() == out["rows"]["scratch"]["per_seed"][0].keys()
