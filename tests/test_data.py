"""Tests of data.py (SyntheticScenes). Geometry is checked with calculations written here
(Euler-integrated ego poses, brute-force slab test, point-in-box), not with data.py's."""
import functools
import math

import numpy as np
import pytest
import torch

from data import RADAR_MOUNTS, SceneConfig, SyntheticScenes, collate
from raycast import cast_rays
from road_users import CLASSES
from targets import ATTRIBUTE_NAMES


CFG = SceneConfig()
SEED = 7


@functools.lru_cache(maxsize=None)
def dataset(seed=SEED):
    return SyntheticScenes(CFG, seed, 8)


@functools.lru_cache(maxsize=None)
def sample(i, seed=SEED):
    return dataset(seed)[i]


def euler_pose(wd, t, steps_per_s=4000):
    """Ego pose (x, y, yaw) at time t, integrated here from the world's controls (wd.knots, a Profile): speed
    v(t) = min(interp(t; knots), cap(t)) (averaged over 21 taps across `smooth` s) written out from the
    Profile's definition, arc length s by the
    trapezoid rule, yaw' = kappa(s) v with kappa = interp(s; s knots) (s = 0 at t = 0), x' = v cos yaw,
    y' = v sin yaw by forward Euler on a fine grid from profiles.EGO_T_LO, rebased so that the pose at the
    anchor time is the anchor pose."""
    return _euler_track(wd.knots, steps_per_s)(t)


@functools.lru_cache(maxsize=None)
def _euler_track(p, steps_per_s):
    from profiles import EGO_T_LO
    dt = 1.0 / steps_per_s
    t = EGO_T_LO + dt * np.arange(int(14 / dt))
    taps = t[:, None] + (np.linspace(-p.smooth / 2, p.smooth / 2, 21) if p.smooth else np.zeros(1))
    v = np.interp(taps, p.t, p.v)
    if math.isfinite(p.cap_v):
        v = np.minimum(v, p.cap_v + p.cap_brake * np.maximum(p.cap_t0 - taps, 0) + p.cap_up * np.maximum(taps - p.cap_t1, 0))
    v = v.mean(1)                                                           # smooth: the mean over the window
    s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * dt)])
    s -= np.interp(0.0, t, s)
    kap = np.interp(s, p.s, p.k).tolist()
    v = v.tolist()
    x, y, yaw = 0.0, 0.0, 0.0
    out = np.zeros((len(t), 3))
    for i in range(len(t)):
        out[i] = x, y, yaw
        x, y = x + v[i] * math.cos(yaw) * dt, y + v[i] * math.sin(yaw) * dt
        yaw += kap[i] * v[i] * dt
    t_a, xa, ya, yawa = p.anchor
    ref = np.array([np.interp(t_a, t, out[:, k]) for k in range(3)])
    rot = yawa - ref[2]
    c, s_ = math.cos(rot), math.sin(rot)
    d = out[:, :2] - ref[:2]
    out = np.stack([xa + c * d[:, 0] - s_ * d[:, 1], ya + s_ * d[:, 0] + c * d[:, 1], out[:, 2] + rot], 1)
    return lambda tq: tuple(np.interp(tq, t, out[:, k]) for k in range(3))


def frame_times(i, ds=None):
    """World times of sample i's window (frames k - history .. k + n_future) and of its frame t."""
    ds = dataset() if ds is None else ds
    _, k = ds.sample_keyframe(i)
    times = ds.cfg.frame_dt * (k - ds.cfg.history + np.arange(ds.cfg.history + 1 + ds.cfg.n_future))
    return times, k * ds.cfg.frame_dt


def to_world(pose, pts):
    """(M, 3) points in an ego frame with world pose (x, y, yaw) -> world."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1], pts[:, 2]], 1)


def to_ego(pose, pts):
    """Inverse of to_world."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = pts[:, 0] - x, pts[:, 1] - y
    return np.stack([c * dx + s * dy, -s * dx + c * dy, pts[:, 2]], 1)


def brute_cast(o, d, cen, half, yaw):
    """Every ray (R, 3) from o against every box, in the box's frame, and the ground:
    (distance (R,), index (R,): box k / -1 ground / -2 nothing)."""
    best, ref = np.full(len(d), np.inf), np.full(len(d), -2)
    for k in range(len(cen)):
        c, s = math.cos(yaw[k]), math.sin(yaw[k])
        rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        ol, dl = rot @ (o - cen[k]), d @ rot.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half[k] - ol) / dl, (half[k] - ol) / dl
        tn, tf = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
        h = (tn <= tf) & (tn > 0) & (tn < best)
        best[h], ref[h] = tn[h], k
    tg = np.where(d[:, 2] < 0, -o[2] / np.minimum(d[:, 2], -1e-12), np.inf)
    g = tg < best
    best[g], ref[g] = tg[g], -1
    return best, ref


def in_some_box(pts, cen, half, yaw, tol):
    """(M,) bool: point inside (or within tol of) some box. cen (K, 3), half (K, 3), yaw (K,)."""
    d = pts[:, None, :] - cen[None]                                    # (M, K, 3)
    c, s = np.cos(yaw), np.sin(yaw)
    loc = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
    return (np.abs(loc) <= half + tol).all(-1).any(-1)


def footprint_dist(xy, cen, half, yaw):
    """(M, K) distance in BEV from points (M, 2) to box footprints (0 inside)."""
    d = xy[:, None, :] - cen[None, :, :2]
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    return np.hypot(np.maximum(np.abs(lx) - half[:, 0], 0), np.maximum(np.abs(ly) - half[:, 1], 0))


def assert_same(a, b):
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert a == b


def test_determinism():
    a, b = sample(1), SyntheticScenes(CFG, SEED, 8)[1]
    assert a.keys() == b.keys()
    for k in a:
        assert_same(a[k], b[k])
    other = SyntheticScenes(CFG, SEED + 1, 8)[1]
    assert not torch.equal(a["images"], other["images"])
    assert not torch.equal(a["ego_state"], other["ego_state"])
    assert not torch.equal(a["images"], sample(2)["images"])


def test_shapes_dtypes_and_collate():
    T_in, T_f, N, (H, W) = CFG.history + 1, CFG.n_future, CFG.n_cam, CFG.img_hw
    s = sample(0)
    expect = {"images": (T_in, N, 3, H, W), "lidar2img": (T_in, N, 4, 4), "ego_state": (T_in, 5),
              "hist_cur_to_prev": (T_in, 4, 4), "fut_cur_to_prev": (T_f, 4, 4), "lidar_origin": (T_f + 1, 3)}
    for k, shape in expect.items():
        assert s[k].shape == shape and s[k].dtype == torch.float32, k
        assert torch.isfinite(s[k]).all(), k
    assert abs(s["images"].mean()) < 1 and 0.3 < s["images"].std() < 3       # roughly normalised
    assert s["img_shape"] == (H, W) and s["scene_seed"] == SEED * 2 ** 32
    assert len(s["radar"]) == T_in and len(s["lidar_points"]) == T_f + 1
    for r in s["radar"]:
        assert r.dtype == torch.float32 and r.ndim == 2 and r.shape[1] == 7 and len(r) > 20
    for p in s["lidar_points"]:
        assert p.dtype == torch.float32 and p.ndim == 2 and p.shape[1] == 3 and len(p) > 1000
    K = len(s["boxes"])
    assert K > 0 and s["boxes"].shape == (K, 9) and s["boxes"].dtype == torch.float32
    assert s["labels"].shape == (K,) and s["labels"].dtype == torch.int64
    assert ((s["labels"] >= 0) & (s["labels"] < len(CLASSES))).all()
    x0, y0, _, x1, y1, _ = CFG.pc_range
    bx = s["boxes"]
    assert ((bx[:, 0] >= x0) & (bx[:, 0] <= x1) & (bx[:, 1] >= y0) & (bx[:, 1] <= y1)).all()
    assert torch.equal(s["hist_cur_to_prev"][0], torch.eye(4))
    batch = collate([sample(0), sample(1)])
    for k, shape in expect.items():
        assert batch[k].shape == (2,) + shape, k
    assert batch["img_shape"] == (H, W)
    assert batch["scene_seed"].dtype == torch.int64 and batch["scene_seed"].tolist() == [SEED * 2 ** 32, SEED * 2 ** 32 + 1]
    for k in ("radar", "lidar_points", "boxes", "labels"):
        assert isinstance(batch[k], list) and len(batch[k]) == 2
    assert len(batch["radar"][1]) == T_in and batch["radar"][1][0].shape[1] == 7
    with pytest.raises(ValueError):
        collate([])


def test_bad_config():
    with pytest.raises(ValueError):
        SceneConfig(pc_range=(0, 0, 0, 1, 1))
    with pytest.raises(ValueError):
        SceneConfig(n_future=0)


def test_cast_rays_matches_brute_force():
    rng = np.random.default_rng(0)
    K = 15
    cen = np.c_[rng.uniform(-20, 20, (K, 2)), rng.uniform(0.5, 3, K)]
    half = np.c_[rng.uniform(0.2, 5, (K, 2)), cen[:, 2]]
    yaw = rng.uniform(-np.pi, np.pi, K)
    o = np.array([0.3, -0.2, 1.2])
    d = rng.normal(size=(4000, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, idx, nrm = cast_rays(o, d, cen, half, yaw)
    best, ref = brute_cast(o, d, cen, half, yaw)
    assert (idx == ref).all() and (idx >= 0).sum() > 100 and (idx == -2).sum() > 100
    fin = np.isfinite(best)
    np.testing.assert_allclose(t[fin], best[fin], rtol=1e-4, atol=1e-3)
    hits = o + d * t[:, None]
    assert (np.abs(hits[idx == -1, 2]) < 1e-3).all()
    np.testing.assert_allclose(np.linalg.norm(nrm[idx > -2], axis=1), 1, atol=1e-5)
    assert ((nrm * d).sum(1)[idx > -2] < 0).all()                          # faces look back at the ray


def test_transforms_match_integrated_poses():
    for i in range(2):
        s, wd = sample(i), dataset().world(i)
        times, _ = frame_times(i)
        mats = []
        for t in times:
            x, y, yaw = euler_pose(wd, t)
            m = np.eye(4)
            m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            m[:2, 3] = x, y
            mats.append(m)
        rel = [np.linalg.inv(mats[j - 1]) @ mats[j] for j in range(1, len(mats))]   # frame j -> j-1
        T_in = CFG.history + 1
        np.testing.assert_allclose(s["hist_cur_to_prev"][1:].numpy(), np.stack(rel[:T_in - 1]), atol=1e-3)
        np.testing.assert_allclose(s["fut_cur_to_prev"].numpy(), np.stack(rel[T_in - 1:]), atol=1e-3)
        # boxes at frame t, mapped back into the world, are the world's agents at time t
        pose = euler_pose(wd, times[T_in - 1])
        b = s["boxes"].double().numpy()
        cen, yaw = wd.boxes_at(times[T_in - 1])
        k = np.argmin(np.linalg.norm(to_world(pose, b[:, :3])[:, None] - cen[None], axis=-1), 1)
        np.testing.assert_allclose(to_world(pose, b[:, :3]), cen[k], atol=1e-3)
        np.testing.assert_allclose(b[:, 3:6], 2 * wd.half[k], atol=1e-4)
        np.testing.assert_allclose(np.cos(b[:, 6] + pose[2] - yaw[k]), 1, atol=1e-5)
        vw = to_world((0, 0, pose[2]), np.c_[b[:, 7:9], np.zeros(len(b))])[:, :2]
        np.testing.assert_allclose(vw, wd.velocity_at(times[T_in - 1])[k], atol=1e-3)
        assert (s["labels"].numpy() == wd.label[k]).all()


@pytest.mark.parametrize("i", [0, 3])
def test_lidar_points_on_ground_or_boxes_in_all_frames(i):
    """Frame t+k points mapped into frame t with the product of fut_cur_to_prev and then into
    the world with an independently integrated pose must lie on the ground or on a box at
    time t+k: this fails if the transforms (or the scan) are wrong."""
    s, wd = sample(i), dataset().world(i)
    _, t_cur = frame_times(i)
    pose_t = euler_pose(wd, t_cur)
    a = np.eye(4)
    on_box_total = 0
    for k, pts in enumerate(s["lidar_points"]):
        if k:
            a = a @ s["fut_cur_to_prev"][k - 1].double().numpy()          # frame t+k -> frame t
        p = pts.double().numpy() @ a[:3, :3].T + a[:3, 3]
        pw = to_world(pose_t, p)
        cen, yaw = wd.boxes_at(t_cur + k * CFG.frame_dt)
        ground = np.abs(pw[:, 2]) < 0.1
        on_box = in_some_box(pw, cen, wd.half, yaw, tol=0.1)
        assert (ground | on_box).all(), f"frame t+{k}: {(~(ground | on_box)).sum()} stray points"
        rel = pts.double().numpy() - s["lidar_origin"][k].double().numpy()
        r = np.linalg.norm(rel, axis=1)
        assert r.max() <= CFG.lidar_max_range + 0.1
        beams = np.radians(np.linspace(*CFG.lidar_elev_deg, CFG.lidar_n_beams))
        elev = np.arcsin(rel[:, 2] / r)                                # rays leave from lidar_origin
        assert np.abs(elev[:, None] - beams).min(1).max() < 1e-3
        on_box_total += (on_box & ~ground).sum()
    assert on_box_total > 500


def test_box_centre_projects_into_facing_camera():
    H, W = CFG.img_hw
    l2i = sample(0)["lidar2img"][-1].double().numpy()
    for p, (u_ok, v_ok) in {(10.0, 0.0, CFG.cam_height): (lambda u: abs(u - W / 2) < 1e-3, lambda v: abs(v - H / 2) < 1e-3),
                            (10.0, 2.0, CFG.cam_height): (lambda u: u < W / 2, lambda v: abs(v - H / 2) < 1e-3),
                            (10.0, 0.0, 0.0): (lambda u: abs(u - W / 2) < 1e-3, lambda v: v > H / 2)}.items():
        u, v, d, _ = l2i[0] @ np.r_[p, 1.0]                             # cam 0 looks along +x, y left, z up
        assert abs(d - 10) < 1e-4 and u_ok(u / d) and v_ok(v / d), p
    n = 0
    for i in range(4):
        for b in sample(i)["boxes"].double().numpy():
            if math.hypot(b[0], b[1]) < 3:
                continue
            cam = round(math.atan2(b[1], b[0]) / (2 * math.pi / CFG.n_cam)) % CFG.n_cam
            u, v, d, _ = l2i[cam] @ np.r_[b[:3], 1.0]
            assert d > 0 and 0 <= u / d < W and 0 <= v / d < H
            n += 1
    assert n >= 10


def test_images_agree_with_lidar2img_and_world():
    """Back-project every pixel of frame t through inv(lidar2img), cast it here against the
    world: boxes must show their own colour (up to shading), empty rays must be sky."""
    H, W = CFG.img_hw
    s, wd = sample(1), dataset().world(1)
    _, t = frame_times(1)
    pose = euler_pose(wd, t)
    cen_w, yaw_w = wd.boxes_at(t)
    n_box = 0
    for cam in range(CFG.n_cam):
        inv = np.linalg.inv(s["lidar2img"][-1, cam].double().numpy())
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        far = np.stack([u.ravel(), v.ravel(), np.ones(H * W), np.ones(H * W)], 1) @ inv.T   # depth 1
        o = inv[:3, 3] / inv[3, 3]                                      # depth 0: camera centre
        o_w = to_world(pose, o[None])[0]
        d = to_world(pose, far[:, :3])[:, :] - o_w
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dist, ref = brute_cast(o_w, d, cen_w, wd.half, yaw_w)
        rgb = s["images"][-1, cam].permute(1, 2, 0).reshape(-1, 3).double().numpy() * 0.25 + 0.5
        sky = ref == -2
        assert sky.sum() > 100 and ((rgb[sky, 2] - rgb[sky, 0]) > 0.2).mean() > 0.98
        box = (ref >= 0) & (dist < 20)
        col = wd.color[ref[box]]
        cos = (rgb[box] * col).sum(1) / np.linalg.norm(rgb[box], axis=1) / np.linalg.norm(col, axis=1)
        assert (cos > 0.97).mean() > 0.9, (cam, (cos > 0.97).mean())
        n_box += box.sum()
    assert n_box > 200


def test_radar_doppler_and_dt():
    """Every sweep of frame t: returns near a parked car have |v_comp| ~ 0, returns near a
    moving agent have radial speed = v_abs . r_hat (r_hat from the sweep-time sensor
    position, both computed here from the world and integrated poses)."""
    sig = 0.15
    n_parked, n_moving = np.zeros(2, int), np.zeros(2, int)  # (candidates, matching)
    for i in range(6):
        s, wd = sample(i), dataset().world(i)
        _, t = frame_times(i)
        for r in s["radar"]:
            dts = np.unique(r[:, 6].numpy())
            assert dts.min() >= 0 and dts.max() <= (CFG.n_sweeps - 1) * CFG.sweep_dt + 1e-6
            assert len(dts) == CFG.n_sweeps
        pose_t = euler_pose(wd, t)
        for dt in np.unique(s["radar"][-1][:, 6].numpy()):
            r = s["radar"][-1].double().numpy()
            r = r[r[:, 6] == dt]
            tau = t - float(dt)
            mounts = np.array([m[:3] for m in RADAR_MOUNTS])
            sensors = to_ego(pose_t, to_world(euler_pose(wd, tau), mounts))   # (5, 3) mounts at tau in frame t
            cen_w, yaw_w = wd.boxes_at(tau)
            cen = to_ego(pose_t, cen_w)
            yaw = yaw_w - pose_t[2]
            v_w = wd.velocity_at(tau)
            vel = to_ego((0, 0, pose_t[2]), np.c_[v_w, np.zeros(len(v_w))])[:, :2]
            dist = footprint_dist(r[:, :2], cen, wd.half, yaw)         # (N, K)
            order = np.sort(dist, 1)
            near = dist.argmin(1)
            rel_all = r[None, :, :2] - sensors[:, None, :2]             # (5, N, 2)
            los_all = rel_all / np.linalg.norm(rel_all, axis=-1, keepdims=True)
            cross = np.abs((r[None, :, 4:6] * los_all[..., ::-1] * [1, -1]).sum(-1))   # (5, N)
            sensor = cross.argmin(0)                                   # the mount whose line of sight fits
            los, rel = los_all[sensor, np.arange(len(r))], rel_all[sensor, np.arange(len(r))]
            clean = (order[:, 0] < 0.6) & (order[:, 1] > 1.5) & (np.hypot(rel[:, 0], rel[:, 1]) < 25)
            v_r = (r[:, 4:6] * los).sum(1)
            # v_comp is radial: parallel to the line of sight from one of the mounts
            np.testing.assert_allclose(cross.min(0), 0, atol=2e-3)
            speed = np.hypot(vel[near, 0], vel[near, 1])
            parked = clean & (wd.label[near] == 0) & wd.parked[near]
            moving = clean & (wd.label[near] >= 0) & (speed > 1) & (np.abs((vel[near] * los).sum(1)) > 1)
            ok = np.hypot(r[:, 4], r[:, 5]) < 5 * sig
            ok[moving] = np.abs(v_r - (vel[near] * los).sum(1))[moving] < 5 * sig + speed[moving] * math.sin(math.radians(4))
            n_parked += np.array([parked.sum(), (parked & ok).sum()])
            n_moving += np.array([moving.sum(), (moving & ok).sum()])
    # a stray ground-clutter return (zero velocity) may sit next to an agent: allow a few
    assert n_parked[1] >= 10 and n_parked[1] >= 0.9 * n_parked[0], n_parked
    assert n_moving[1] >= 10 and n_moving[1] >= 0.9 * n_moving[0], n_moving


# ----------------------------------------------------------------------------- ego motion and radar model
def hand_world(v0=10.0, kappa=0.05, agents=(((8.0, 9.0), (3.0, -1.0)),), accel=0.0):
    """A world built here: constant speed v0 (or acceleration accel from v0 at t = -2 s) and path curvature
    kappa (yaw rate v0 kappa), one car per ((x, y), (vx, vy)) in `agents` (world frame at t = 0, constant
    world velocity), no structures."""
    from profiles import Profile
    from world import static_world
    ego = Profile(t=(-2.0, 20.0), v=(v0, v0 + 22 * accel), s=(0.0,), k=(kappa,))
    n = len(agents)
    return static_world(ego, np.zeros(n, np.int64), [p for p, _ in agents], np.tile([2.25, 0.95, 0.8], (n, 1)),
                        np.zeros(n), vel=[v for _, v in agents])


def test_radar_doppler_of_a_turning_ego_hand_computed():
    """Ego at 10 m/s turning at 0.5 rad/s; a car ahead-left at 3 m/s forward, -1 m/s sideways. The
    FRONT_LEFT mount (2.42, 0.80) moves at v_s = (v - w y_m, w x_m) = (9.6, 1.21) m/s: the raw Doppler
    of each return is (v_car - v_s) . r_hat, the compensated one v_car . r_hat (r_hat from the mount),
    and v_comp - v_raw = (v_s . r_hat_m) r_hat_m exactly (the sensor's compensation)."""
    wd, ds = hand_world(), dataset()
    ego = wd.ego_state(0.0)
    assert np.allclose(ego, [10, 0, 0, 5.0, 0.5], atol=1e-9)
    pts = np.concatenate([ds.radar_sweep(wd, 0.0, np.random.default_rng(k), sensors=[1]) for k in range(5)])
    assert (pts[:, 8] == 1).all()
    mx, my = RADAR_MOUNTS[1][:2]
    v_s = np.array([10 - 0.5 * my, 0.5 * mx])                          # (9.6, 1.21)
    cen, _, vel = wd.boxes_in_ego(0.0)
    on_car = footprint_dist(pts[:, :2], cen, wd.half, wd.yaw)[:, 0] < 0.8
    assert on_car.sum() >= 2
    rel = pts[:, :2] - (mx, my)
    los_m = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    np.testing.assert_allclose(pts[:, 4:6] - pts[:, 6:8], (los_m @ v_s)[:, None] * los_m, atol=1e-6)
    raw_r, comp_r = (pts[:, 6:8] * los_m).sum(1), (pts[:, 4:6] * los_m).sum(1)
    tol = 5 * 0.1 + 10 * math.radians(5)                               # Doppler noise + 5 sigma of azimuth
    car = on_car
    np.testing.assert_allclose(raw_r[car], los_m[car] @ (vel[0] - v_s), atol=tol)
    np.testing.assert_allclose(comp_r[car], los_m[car] @ vel[0], atol=5 * 0.1 + 3.2 * math.radians(5))
    # the yaw-rate term matters: a straight-driving mount velocity (10, 0) does not explain the raw Doppler
    assert np.abs(raw_r[car] - los_m[car] @ (vel[0] - np.array([10.0, 0.0]))).max() > 0.5
    # clutter (static) has v_comp ~ 0 and raw Doppler = -v_s . r_hat
    static = footprint_dist(pts[:, :2], cen, wd.half, wd.yaw)[:, 0] > 3
    assert np.abs(comp_r[static]).max() < 0.5


def test_raw_doppler_option_differs_from_compensated_by_the_mount_velocity():
    """radar_doppler="raw" feeds (vx, vy) relative to the moving mount instead of v_comp, nothing else
    changes: same points, rcs and dt; in the newest sweep of frame t (dt = 0, the ego frame of frame t)
    v_comp - v_raw = (v_s . r_hat) r_hat with r_hat the line of sight from one of the mounts and
    v_s = (v_x - w y_m, v_y + w x_m) that mount's velocity, computed here from the sample's ego state."""
    from dataclasses import replace
    raw_ds = SyntheticScenes(replace(CFG, radar_doppler="raw"), SEED, 8)
    n_fit = n_all = 0
    for i in range(4):
        comp, raw = sample(i)["radar"][-1].double().numpy(), raw_ds[i]["radar"][-1].double().numpy()
        np.testing.assert_array_equal(comp[:, [0, 1, 2, 3, 6]], raw[:, [0, 1, 2, 3, 6]])
        vx, vy, _, _, w = sample(i)["ego_state"][-1].double().numpy()
        now = comp[:, 6] == 0
        diff = (comp[:, 4:6] - raw[:, 4:6])[now]
        best = np.full(now.sum(), np.inf)
        for mx, my, _, _ in RADAR_MOUNTS:
            rel = comp[now, :2] - (mx, my)
            los = rel / np.linalg.norm(rel, axis=1, keepdims=True)
            expect = (los @ np.array([vx - w * my, vy + w * mx]))[:, None] * los
            best = np.minimum(best, np.abs(diff - expect).max(1))
        n_fit, n_all = n_fit + (best < 1e-3).sum(), n_all + len(best)
        moving = np.hypot(vx, vy) > 1
        assert not moving or np.abs(diff).max() > 0.5           # a moving ego: the two fields differ
    assert n_all > 50 and n_fit == n_all, (n_fit, n_all)
    with pytest.raises(ValueError, match="radar_doppler"):
        SceneConfig(radar_doppler="absolute")


def test_radar_fields_of_view_and_dropout():
    """Every return of sensor s lies within radar_fov_deg / 2 of its boresight (+ azimuth noise) and
    radar_range of its mount; a car right behind is seen by the back radars only; dropout 1 gives none."""
    wd = hand_world(kappa=0.0, agents=(((-14.0, 0.0), (0.0, 0.0)), ((20.0, 0.0), (12.0, 0.0)),
                                       ((0.0, 12.0), (0.0, 0.0))))
    ds = dataset()
    cen, _, _ = wd.boxes_in_ego(0.0)
    counts = np.zeros((5, 3), int)
    for k in range(20):
        pts = ds.radar_sweep(wd, 0.0, np.random.default_rng(k))
        for s, (mx, my, _, myaw) in enumerate(RADAR_MOUNTS):
            p = pts[pts[:, 8] == s]
            az = np.arctan2(p[:, 1] - my, p[:, 0] - mx)
            assert (np.abs((az - myaw + np.pi) % (2 * np.pi) - np.pi) <= math.radians(60 + 5)).all()
            assert (np.hypot(p[:, 0] - mx, p[:, 1] - my) <= CFG.radar_range + 1.5).all()
            counts[s] += (footprint_dist(p[:, :2], cen, wd.half, wd.yaw) < 0.8).sum(0)
    # car behind (agent 0): BACK_LEFT / BACK_RIGHT only; car ahead (1): FRONT (+ the front corners' edges
    # of view do not reach 0 deg); car on the left (2): FRONT_LEFT (and BACK_LEFT, 115..235 deg) only
    assert counts[3:, 0].sum() > 20 and counts[:3, 0].sum() == 0
    assert counts[0, 1] > 20 and counts[3:, 1].sum() == 0
    assert counts[1, 2] > 10 and counts[[0, 2, 4], 2].sum() == 0
    lost = SyntheticScenes(SceneConfig(radar_dropout=1.0), SEED, 1)
    assert len(lost.radar_sweep(wd, 0.0, np.random.default_rng(0))) == 0


def test_radar_mounts_are_the_nuscenes_fixture_mounts():
    import nuscenes_data as nus
    import nuscenes_fixture as fx
    assert [fx.RADAR_MOUNT[ch] for ch in nus.RADARS] == list(RADAR_MOUNTS)


def test_ego_profile_braking_stopping_turning():
    """Integrated profiles against closed forms: constant deceleration, a stop that holds, a circle, a speed
    cap (a turn's: v <= cap_v from cap_t0 to cap_t1, approached and left at the cap's rates)."""
    from profiles import EGO_DT, Profile, integrate_profile
    # brake at -2 m/s^2 from 8 m/s: v(t) = 8 - 2 (t + 2) until 0 at t = 2, then stays 0 (no reversing)
    t, pose, st = integrate_profile(Profile(t=(-2.0, 2.0, 20.0), v=(8.0, 0.0, 0.0)), 6.0)
    v_ref = np.clip(8 - 2 * (t + 2), 0, None)
    np.testing.assert_allclose(st[:, 0], v_ref, atol=1e-9)
    assert np.allclose(st[(t > -1.9) & (t < 1.9), 1], -2.0) and (st[t > 2.1, 1] == 0).all()
    stop = np.searchsorted(t, 2.0 - 1e-9)
    assert np.allclose(pose[stop:], pose[stop], atol=1e-12)                       # parked after the stop
    np.testing.assert_allclose(pose[0], [-12, 0, 0], atol=1e-9)      # 8 * 2 - 2^2 m driven from t = -2 to 0
    np.testing.assert_allclose(pose[stop], [4, 0, 0], atol=1e-9)     # and 4 m more until the stop
    # a circle: speed 6, curvature 0.1 -> radius 10, yaw = 0.6 t, position on the circle
    t, pose, st = integrate_profile(Profile(t=(-2.0, 20.0), v=(6.0, 6.0), k=(0.1,)), 6.0)
    sel = t >= 0
    np.testing.assert_allclose(pose[sel, 2], 0.6 * t[sel], atol=1e-9)
    np.testing.assert_allclose(pose[sel, 0], 10 * np.sin(0.6 * t[sel]), atol=1e-4)
    np.testing.assert_allclose(pose[sel, 1], 10 * (1 - np.cos(0.6 * t[sel])), atol=1e-4)
    assert np.allclose(st[:, 2], 0.6) and EGO_DT <= 0.01
    # anchored: the pose at t = 1 is (5, -2, pi / 2); constant 4 m/s straight: x = 5, y = -2 + 4 (t - 1)
    t, pose, _ = integrate_profile(Profile(t=(-2.0, 20.0), v=(4.0, 4.0), anchor=(1.0, 5.0, -2.0, math.pi / 2)), 6.0)
    np.testing.assert_allclose(pose, np.stack([np.full_like(t, 5.0), -2 + 4 * (t - 1), np.full_like(t, math.pi / 2)],
                                              1), atol=1e-9)
    # a cap: 12 m/s, brake at 3 m/s^2 to 3 m/s by t = 4, hold until t = 6, then up at 2 m/s^2
    p = Profile(t=(-2.0, 20.0), v=(12.0, 12.0), cap_v=3.0, cap_t0=4.0, cap_t1=6.0, cap_brake=3.0, cap_up=2.0)
    t, _, st = integrate_profile(p, 12.0)
    want = np.minimum(12.0, 3.0 + 3.0 * np.maximum(4.0 - t, 0) + 2.0 * np.maximum(t - 6.0, 0))
    np.testing.assert_allclose(st[:, 0], want, atol=1e-9)
    assert st[:, 0].min() == 3.0 and np.allclose(st[(t > 1.1) & (t < 3.9), 1], -3.0)


def test_worlds_have_varied_ego_motion_and_consistent_ego_state():
    """Across scenes: speeds from rest to fast, braking and accelerating, turning both ways, within a
    scene the ego state changes; ego_state's speed and yaw rate match finite differences of the poses."""
    ds = SyntheticScenes(CFG, SEED, 24)
    t = np.arange(0, 3.5, 0.05)
    st = np.stack([ds.world(i).ego_state(t) for i in range(24)])          # (24, T, 5)
    assert st[..., 0].min() < 0.5 and st[..., 0].max() > 10
    assert st[..., 2].min() < -1 and st[..., 2].max() > 1
    assert st[..., 4].min() < -0.1 and st[..., 4].max() > 0.1
    assert (st[..., 0].std(1) > 0.3).mean() > 0.5                          # speed varies inside most scenes
    for i in range(3):
        wd = ds.world(i)
        p = wd.ego_pose(t)
        d = np.diff(p, axis=0)
        speed = np.hypot(d[:, 0], d[:, 1]) / 0.05
        np.testing.assert_allclose(speed, (wd.ego_state(t[1:])[:, 0] + wd.ego_state(t[:-1])[:, 0]) / 2, atol=0.05)
        np.testing.assert_allclose(d[:, 2] / 0.05, (wd.ego_state(t[1:])[:, 4] + wd.ego_state(t[:-1])[:, 4]) / 2,
                                   atol=0.02)
        s = ds[i]
        times, _ = frame_times(i, ds)
        np.testing.assert_allclose(s["ego_state"].numpy(), wd.ego_state(times[:CFG.history + 1]), atol=1e-5)


def _rect_corners(c, yaw, half):
    u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    return [c + sx * half[0] * u + sy * half[1] * v for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]


def _rects_overlap_naive(ca, ya, ha, cb, yb, hb):
    """Two rectangles overlap iff a corner of one lies inside the other or two edges cross (no
    separating-axis theorem here)."""
    def inside(p, c, yaw, half):
        d = p - c
        return abs(d[0] * math.cos(yaw) + d[1] * math.sin(yaw)) <= half[0] and \
            abs(-d[0] * math.sin(yaw) + d[1] * math.cos(yaw)) <= half[1]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    pa, pb = _rect_corners(ca, ya, ha), _rect_corners(cb, yb, hb)
    if any(inside(p, cb, yb, hb) for p in pa) or any(inside(p, ca, ya, ha) for p in pb):
        return True
    for k in range(4):
        p1, p2 = pa[k], pa[(k + 1) % 4]
        for m in range(4):
            q1, q2 = pb[m], pb[(m + 1) % 4]
            if cross(p1, p2, q1) * cross(p1, p2, q2) < 0 and cross(q1, q2, p1) * cross(q1, q2, p2) < 0:
                return True
    return False


def test_pairwise_overlap_matches_naive_geometry():
    """make_world's clash matrix (rectangles overlapping at any time) against corner-in-box and
    edge-crossing tests pair by pair: symmetric, nothing clashes with itself."""
    from world import pairwise_overlap
    rng = np.random.default_rng(3)
    for _ in range(4):
        N, T = 14, 3
        cen = rng.uniform(-8, 8, (N, T, 2))
        yaw, half = rng.uniform(-4, 4, (N, T)), rng.uniform(0.2, 3, (N, 2))
        got = pairwise_overlap(cen, yaw, half)
        want = np.array([[i != j and any(_rects_overlap_naive(cen[i, t], yaw[i, t], half[i], cen[j, t], yaw[j, t],
                                                              half[j]) for t in range(T))
                          for j in range(N)] for i in range(N)])
        assert 10 < want.sum() < N * (N - 1)                                # both outcomes occur
        np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------- scenes and downstream targets
SHORT = SceneConfig(history=1, n_future=2, n_keyframes=8, map_hw=(16, 16))   # t_last = 3.5 s


def test_sample_index_layout():
    """stride 0: sample i = scene i at sample keyframe number i mod 13 (history .. n_keyframes - 1 - n_future);
    stride m: every m-th sample keyframe of every scene, scene by scene, in time order."""
    one = SyntheticScenes(CFG, SEED, 30)
    assert len(one) == 30 and one.keyframes == list(range(1, 14))
    assert [one.sample_keyframe(i) for i in (0, 12, 13, 29)] == [(0, 1), (12, 13), (13, 1), (29, 4)]
    assert one.scene_samples(7) == [7]
    every = SyntheticScenes(CFG, SEED, 3, stride=1)
    assert len(every) == 39 and every.scene_samples(1) == list(range(13, 26))
    assert [every.sample_keyframe(i)[1] for i in every.scene_samples(2)] == list(range(1, 14))
    third = SyntheticScenes(CFG, SEED, 2, stride=3)
    assert [third.sample_keyframe(i) for i in third.scene_samples(1)] == [(1, 1), (1, 4), (1, 7), (1, 10), (1, 13)]
    with pytest.raises(IndexError):
        every.sample_keyframe(39)
    with pytest.raises(IndexError):
        every.scene_samples(3)
    with pytest.raises(ValueError, match="stride"):
        SyntheticScenes(CFG, SEED, 3, stride=-1)
    with pytest.raises(ValueError, match="n_keyframes"):
        SceneConfig(n_keyframes=7)                                         # history 1 + n_future 6 + 1 = 8


def test_windows_of_a_scene_share_frames_and_ids():
    """Consecutive windows of one scene render their shared frames identically (noise per frame, not per
    sample), carry the scene and keyframe, and keep each agent's id: a box of keyframe k + 1 is the box of
    the same id at keyframe k moved by the world (its future centre of 0.5 s, in frame k)."""
    ds = SyntheticScenes(SHORT, SEED, 2, stride=1)
    a, b = ds[ds.scene_samples(1)[0]], ds[ds.scene_samples(1)[1]]
    assert (a["scene_index"], a["frame_index"], b["scene_index"], b["frame_index"]) == (1, 1, 1, 2)
    assert torch.equal(a["images"][-1], b["images"][-2]) and torch.equal(a["radar"][-1], b["radar"][-2])
    assert torch.equal(a["lidar_points"][1], b["lidar_points"][0]) and torch.equal(a["lidar_points"][2], b["lidar_points"][1])
    assert not torch.equal(a["lidar_points"][0], b["lidar_points"][0])
    common = np.intersect1d(a["track_ids"].numpy(), b["track_ids"].numpy())
    assert len(common) >= 3
    k_to_k1 = b["hist_cur_to_prev"][1].double().numpy()                    # frame k + 1 -> frame k
    for tid in common:
        ia, ib = (int(np.flatnonzero(s["track_ids"].numpy() == tid)[0]) for s in (a, b))
        p = k_to_k1[:2, :2] @ b["boxes"][ib, :2].double().numpy() + k_to_k1[:2, 3]
        np.testing.assert_allclose(p, a["future_centres"][ia, 0].double().numpy(), atol=1e-4)
        assert a["labels"][ia] == b["labels"][ib]
    batch = collate([a, b])
    assert batch["scene_index"].tolist() == [1, 1] and batch["frame_index"].tolist() == [1, 2]


def _hand_scene(kappa=0.05, v0=10.0):
    """A world built here: the ego at v0 on a circle of curvature kappa from the origin heading +x; a car
    oncoming at (30, 3) at -5 m/s, a pedestrian crossing at (15, -8) at 1.2 m/s, a cyclist at (5, -6) at 4 m/s,
    a parked car at (-10, 8); all in the world frame at t = 0, constant velocity."""
    from profiles import Profile
    from world import static_world
    ego = Profile(t=(-2.0, 20.0), v=(v0, v0), s=(0.0,), k=(kappa,))
    pos = np.array([[30.0, 3.0], [15.0, -8.0], [5.0, -6.0], [-10.0, 8.0]])
    vel = np.array([[-5.0, 0.0], [0.0, 1.2], [4.0, 0.0], [0.0, 0.0]])
    label = np.array([0, 2, 3, 0])
    half = np.array([[2.25, 0.95, 0.8], [0.3, 0.3, 0.9], [0.9, 0.3, 0.85], [2.25, 0.95, 0.8]])
    return static_world(ego, label, pos, half, np.arctan2(vel[:, 1], vel[:, 0]), vel=vel,
                        parked=np.array([False, False, False, True])), pos, vel


def _circle_pose(t, v0, kappa):
    """The hand ego's pose at t, closed form: a circle of radius 1 / kappa from the origin heading +x."""
    if kappa == 0:
        return np.array([v0 * t, 0.0, 0.0])
    w = v0 * kappa
    return np.array([math.sin(w * t) / kappa, (1 - math.cos(w * t)) / kappa, w * t])


def test_future_centres_occupancy_and_masks_of_hand_agents():
    """Keyframe 2 (t = 1 s) of the hand scene: each box's future centres at t + 0.5 j are its constant-velocity
    path moved into the ego frame at t (closed-form ego pose), valid up to the scene's last keyframe (3.5 s:
    j <= 5); occupancy boxes are the vehicles (car, cyclist, parked car; no pedestrian) at t + 0.5 f in frame t;
    keyframe 6 (t = 3 s) has only 2 occupancy frames inside the scene."""
    from data import scene_targets
    kappa, v0 = 0.05, 10.0
    wd, pos, vel = _hand_scene(kappa, v0)
    tg = scene_targets(wd, SHORT, 2)
    pose = _circle_pose(1.0, v0, kappa)
    assert tg["track_ids"].tolist() == [0, 1, 2, 3] and tg["labels"].tolist() == [0, 2, 3, 0]
    steps = 1.0 + 0.5 * np.arange(1, 13)
    want = np.stack([to_ego(pose, np.c_[pos + vel * s, np.zeros(4)])[:, :2] for s in steps], 1)   # (4, 12, 2)
    valid = steps <= 3.5
    assert tg["future_valid"].shape == (4, 12) and (tg["future_valid"].numpy() == valid[None]).all()
    np.testing.assert_allclose(tg["future_centres"].numpy()[:, valid], want[:, valid], atol=2e-3)
    assert (tg["future_centres"].numpy()[:, ~valid] == 0).all()
    np.testing.assert_allclose(tg["boxes"][:, :2].numpy(), to_ego(pose, np.c_[pos + vel, np.zeros(4)])[:, :2], atol=2e-3)
    assert tg["occ_valid"].tolist() == [True] * 6 + [False]                 # t = 1.0 .. 4.0 s, the scene ends at 3.5 s
    assert len(tg["occ_boxes"][6]) == len(tg["occ_ids"][6]) == 0
    for f, (b, ids) in enumerate(zip(tg["occ_boxes"][:6], tg["occ_ids"][:6])):
        assert ids.tolist() == [0, 2, 3]
        c = to_ego(pose, np.c_[pos[[0, 2, 3]] + vel[[0, 2, 3]] * (1.0 + 0.5 * f), np.zeros(3)])
        np.testing.assert_allclose(b[:, :2].numpy(), c[:, :2], atol=2e-3)
        np.testing.assert_allclose(b[:, 3:6].numpy(), 2 * wd.half[[0, 2, 3]], atol=1e-6)
        heading = np.array([math.pi, 0.0, 0.0])                            # the oncoming car faces -x
        np.testing.assert_allclose(np.cos(b[:, 6].numpy() - (heading - pose[2])), 1, atol=1e-6)
    late = scene_targets(wd, SHORT, 6)
    assert late["occ_valid"].tolist() == [True, True] + [False] * 5
    assert [len(b) for b in late["occ_boxes"][2:]] == [0] * 5 and late["future_valid"].sum(1).max() == 1
    assert late["ego_future_valid"].tolist() == [True] + [False] * 5
    assert wd.attributes_at(1.0)[[0, 1, 2, 3]].tolist() == [ATTRIBUTE_NAMES.index(a) for a in (
        "vehicle.moving", "pedestrian.moving", "cycle.with_rider", "vehicle.parked")]


@pytest.mark.parametrize("kappa,v0,command", [(0.0, 10.0, "forward"), (0.02, 10.0, "left"), (-0.02, 10.0, "right"),
                                              (0.002, 10.0, "forward"), (-0.05, 2.0, "forward")])
def test_ego_future_and_command_of_hand_paths(kappa, v0, command):
    """The ego's future in its current frame on a circle (closed form: (sin(w tau) / kappa,
    (1 - cos(w tau)) / kappa), w = v0 kappa, the same from every keyframe) and UniAD's command from it: a left
    curve of 0.02 / m at 10 m/s ends 8.7 m left after 3 s; 0.002 / m ends 0.9 m left (forward); a slow right
    curve stays within 2 m (forward)."""
    from data import scene_targets
    from targets import COMMANDS
    wd, _, _ = _hand_scene(kappa, v0)
    tg = scene_targets(wd, SceneConfig(history=1, n_future=2, n_keyframes=14), 3)
    tau = 0.5 * np.arange(1, 7)
    if kappa:
        want = np.stack([np.sin(v0 * kappa * tau) / kappa, (1 - np.cos(v0 * kappa * tau)) / kappa], 1)
    else:
        want = np.stack([v0 * tau, np.zeros(6)], 1)
    np.testing.assert_allclose(tg["ego_future"].numpy(), want, atol=2e-3)
    assert tg["ego_future_valid"].all() and COMMANDS[int(tg["command"])] == command


def test_targets_of_drawn_scenes_match_the_world():
    """In drawn scenes every target is the world moved into the current frame (computed here): boxes with
    the instantaneous velocity, future centres, occupancy (vehicles only, ids stable), the ego's future and the
    map masks (the map moved into the frame); shapes, dtypes and collate."""
    from data import scene_targets
    from road_users import VEHICLE_CLASSES
    from targets import driving_command, map_masks
    ds = SyntheticScenes(SceneConfig(map_hw=(32, 32)), SEED, 6)
    for i in range(6):
        wd = ds.world(i)
        for k in (1, 9, 13):
            tg = scene_targets(wd, ds.cfg, k)
            t, pose = 0.5 * k, np.array(wd.ego_pose(0.5 * k))
            ids = tg["track_ids"].numpy()
            K = len(ids)
            assert tg["future_centres"].shape == (K, 12, 2) and tg["future_centres"].dtype == torch.float32
            assert tg["future_valid"].dtype == torch.bool and tg["track_ids"].dtype == torch.int64
            for j in range(12):
                tj = t + 0.5 * (j + 1)
                assert (tg["future_valid"][:, j] == (tj <= 9.5 + 1e-9)).all()
                if tj <= 9.5:
                    c = to_ego(pose, wd.boxes_at(tj)[0][ids])[:, :2]
                    np.testing.assert_allclose(tg["future_centres"][:, j].numpy(), c, atol=1e-4)
            v_ego = to_ego((0, 0, pose[2]), np.c_[wd.velocity_at(t)[ids], np.zeros(K)])[:, :2]
            np.testing.assert_allclose(tg["boxes"][:, 7:9].numpy(), v_ego, atol=1e-4)
            for f in range(7):
                tf = t + 0.5 * f
                assert tg["occ_valid"][f] == (tf <= 9.5 + 1e-9)
                occ, oid = tg["occ_boxes"][f].numpy(), tg["occ_ids"][f].numpy()
                assert occ.shape == (len(oid), 7) and np.isin(wd.label[oid], VEHICLE_CLASSES).all()
                if tf <= 9.5:
                    cen, yaw = wd.boxes_at(tf)
                    np.testing.assert_allclose(occ[:, :2], to_ego(pose, cen[oid])[:, :2], atol=1e-4)
                    np.testing.assert_allclose(np.cos(occ[:, 6] - (yaw[oid] - pose[2])), 1, atol=1e-5)
                    inside = np.abs(to_ego(pose, cen)[:, :2]).max(1) < 25.6 - 3
                    assert set(np.flatnonzero(inside & np.isin(wd.label, VEHICLE_CLASSES))) <= set(oid)
            ok = tg["ego_future_valid"].numpy()
            ef = to_ego(pose, np.c_[wd.ego_pose(t + 0.5 * np.arange(1, 7)[ok])[:, :2], np.zeros(ok.sum())])[:, :2]
            np.testing.assert_allclose(tg["ego_future"].numpy()[ok], ef, atol=1e-4)
            assert int(tg["command"]) == driving_command(tg["ego_future"].numpy(), ok)
            mp = wd.map
            ego = lambda shapes: [to_ego(pose, np.c_[q, np.zeros(len(q))])[:, :2] for q in shapes]   # noqa: E731
            want = map_masks(ego(mp.drivable), ego(mp.divider), ego(mp.crossing_lines()), ego(mp.contour),
                             ds.cfg.pc_range, (32, 32))
            assert tg["map_masks"].dtype == torch.bool and (tg["map_masks"].numpy() == want).all()
            assert tg["map_masks"][0].any()                               # the ego stands on the road
    batch = collate([ds[0], ds[1]])
    for b in range(2):                                    # the sample's world pose: ego frame t -> the scene frame
        s, k = ds.sample_keyframe(b)
        x, y, yaw = ds.world(s).ego_pose(0.5 * k)
        want = np.array([[np.cos(yaw), -np.sin(yaw), 0, x], [np.sin(yaw), np.cos(yaw), 0, y], [0, 0, 1, 0], [0, 0, 0, 1]])
        np.testing.assert_allclose(batch["ego_to_global"][b].numpy(), want, atol=1e-4)
    assert batch["map_masks"].shape == (2, 5, 32, 32) and batch["ego_future"].shape == (2, 6, 2)
    assert batch["command"].shape == (2,) and batch["occ_valid"].shape == (2, 7)
    assert len(batch["occ_boxes"]) == 2 and len(batch["occ_boxes"][0]) == 7 and len(batch["future_centres"]) == 2


def test_image_ground_colour_matches_the_drivable_raster():
    """Back-project the ground pixels of frame t (cast here against the world's boxes), undo the fog and the
    shading: where the map raster is uniformly drivable (or not) around the pixel's BEV cell, the pixel shows
    road (asphalt or paint) exactly when the raster says drivable."""
    from data import SKY, SUN
    from targets import bev_pixels
    cfg = SceneConfig(map_hw=(64, 64))
    ds = SyntheticScenes(cfg, SEED, 12)
    H, W = cfg.img_hw
    agree = n_road = n_off = 0
    for i in [j for j in range(12) if ds.world(j).map.junction is not None][:3] + [0]:
        s, wd = ds[i], ds.world(i)
        t = 0.5 * s["frame_index"]
        pose = euler_pose(wd, t)
        cen_w, yaw_w = wd.boxes_at(t)
        drv = s["map_masks"][0].numpy()
        same = np.ones_like(drv)                                           # the 3 x 3 cells around agree
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                same &= np.roll(np.roll(drv, di, 0), dj, 1) == drv
        for cam in range(CFG.n_cam):
            inv = np.linalg.inv(s["lidar2img"][-1, cam].double().numpy())
            u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
            far = np.stack([u.ravel(), v.ravel(), np.ones(H * W), np.ones(H * W)], 1) @ inv.T
            o = inv[:3, 3] / inv[3, 3]
            o_w = to_world(pose, o[None])[0]
            d = to_world(pose, far[:, :3]) - o_w
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            dist, ref = brute_cast(o_w, d, cen_w, wd.half, yaw_w)
            g = ref == -1
            p_e = to_ego(pose, o_w + d[g] * dist[g, None])                 # ground hits, frame t
            col = np.clip(np.round(bev_pixels(p_e[:, :2], cfg.pc_range, cfg.map_hw)).astype(int), -1, 64)
            inb = (col >= 0).all(1) & (col < 64).all(1)
            rgb = s["images"][-1, cam].permute(1, 2, 0).reshape(-1, 3).double().numpy()[g] * 0.25 + 0.5
            fog = (1 - np.exp(-dist[g] / 150.0))[:, None]
            albedo = (rgb - SKY * fog) / ((1 - fog) * (0.35 + 0.65 * SUN[2]))
            road = (np.abs(albedo - 0.22).max(1) < 0.02) | (albedo.min(1) > 0.9) | (np.abs(albedo - (0.9, 0.75, 0.2)).max(1) < 0.02)
            keep = inb.copy()
            keep[inb] = same[col[inb, 1], col[inb, 0]]
            want = drv[col[keep, 1], col[keep, 0]]
            agree += (road[keep] == want).sum()
            n_road, n_off = n_road + want.sum(), n_off + (~want).sum()
    assert n_road > 500 and n_off > 500
    assert agree == n_road + n_off, (agree, n_road + n_off)


def test_constant_velocity_forecast_is_clearly_beatable():
    """The motion targets are not solved by constant velocity: extrapolating each box's current (true) velocity
    over 6 s misses the moving vehicles' futures by several metres on average (measured with this scene
    sampler over 450 samples: ADE 5.3 m for moving cars, 3.1 m for all moving agents, FDE 13 m for moving
    cars), because agents brake, stop and hold, accelerate, change lanes and turn at junctions."""
    from data import scene_targets
    ade, fde = {0: [], 1: [], 2: [], 3: []}, {0: [], 1: [], 2: [], 3: []}
    for i in range(40):
        wd = make_world_(i)
        for k in (1, 4, 7):
            tg = scene_targets(wd, CFG, k)
            b, fut, ok = tg["boxes"].numpy(), tg["future_centres"].numpy(), tg["future_valid"].numpy()
            pred = b[:, None, :2] + b[:, None, 7:9] * (0.5 * np.arange(1, 13))[None, :, None]
            err = np.linalg.norm(pred - fut, axis=-1)
            moving = np.linalg.norm(fut[:, -1] - b[:, :2], axis=1) > 1
            for a in np.flatnonzero(ok.all(1) & moving):
                ade[int(tg["labels"][a])].append(err[a].mean())
                fde[int(tg["labels"][a])].append(err[a, -1])
    cars = np.array(ade[0])
    assert len(cars) > 200 and cars.mean() > 3.0 and np.mean(fde[0]) > 7.0
    assert np.mean(np.concatenate([ade[c] for c in ade])) > 2.0 and np.mean(ade[2]) > 0.5


def make_world_(i, seed=11):
    from world import make_world
    return make_world(CFG, np.random.default_rng([seed, i]))


def test_pools_carry_map_masks_on_the_bev_grid_only_when_asked():
    """pools.scene_config sets map_hw to the model's BEV grid; make_pool renders no map_masks unless maps=True
    (pretraining needs none), and then (5, bev_h, bev_w) ones; the other downstream targets are always there."""
    import pools
    from crisp import CRISPConfig
    cfg = CRISPConfig(bev_h=12, bev_w=20, img_h=16, img_w=32, n_cam=2, n_future=1, n_future_eval=2, w_tau=[1.0, 1.0])
    assert pools.scene_config(cfg).map_hw == (12, 20)
    plain, mapped = (pools.make_pool(cfg, 5, 2, log=lambda *a: None, maps=m) for m in (False, True))
    assert "map_masks" not in plain[0] and mapped[0]["map_masks"].shape == (5, 12, 20)
    assert torch.equal(plain[1]["images"], mapped[1]["images"]) and torch.equal(plain[1]["command"], mapped[1]["command"])
    assert {"track_ids", "future_centres", "occ_boxes", "ego_future", "command"} <= set(plain[0])
    with pytest.raises(ValueError, match="map_hw"):
        SceneConfig(map_hw=(0, 4))
