"""Tests of the synthetic world (world.py and its rooms roads.py, profiles.py, road_users.py): the map's geometry
and rasters against closed forms, turns and lane changes, and the drawn scenes' motion (limits, no overlaps, on
the map, attributes, multimodal futures) on many scenes."""
import functools
import math

import numpy as np
import pytest

from data import SceneConfig
from profiles import Profile, integrate_profile, lane_change_knots, turn_knots, turn_offset
from road_users import CLASSES, VEHICLE_CLASSES, agent_attributes
from roads import build_map, inside
from targets import ATTRIBUTE_NAMES, MAP_LAYERS
from world import EGO_HALF, make_world, pairwise_overlap, wrap_angle

CFG = SceneConfig()


@functools.lru_cache(maxsize=None)
def worlds(seed=3, n=40):
    return [make_world(CFG, np.random.default_rng([seed, i])) for i in range(n)]


def grid_times(wd):
    return wd.t0 + wd.dt * np.arange(wd.traj.shape[1])


def inside_any(polys, x, y):
    m = np.zeros(len(x), bool)
    for p in polys:
        m |= inside(p, x, y)
    return m


def cell_centres(pc, hw):
    x = pc[0] + (np.arange(hw[1]) + 0.5) * (pc[3] - pc[0]) / hw[1]
    y = pc[1] + (np.arange(hw[0]) + 0.5) * (pc[4] - pc[1]) / hw[0]
    return np.meshgrid(x, y)                                              # (H, W): row = y, column = x


# ----------------------------------------------------------------------------- map
def test_cross_junction_map_geometry():
    """A cross junction at x = 40 and a mid-block crossing at x = 100, checked against the layout by hand."""
    mp = build_map((40.0, (-1, 1)), [100.0])
    assert mp.junction == (40.0, (-1, 1))
    assert sorted(mp.crossing_at) == pytest.approx([40 - 6.5, 40 + 6.5, 100.0])   # 3.5 + 1 + 2 from the mouth
    assert len(mp.crossing) == 5 and len(mp.drivable) == 3 and len(mp.contour) == 4
    # a main-road crossing's layer lines: its two long edges, x = xc -+ 2 across the road
    lines = mp.crossing_lines()
    assert len(lines) == 10
    mid = [ln for ln in lines if np.allclose(ln[:, 0].mean(), [98.0]) or np.allclose(ln[:, 0].mean(), [102.0])]
    assert len(mid) == 2 and all(sorted(ln[:, 1]) == pytest.approx([-9.0, 9.0]) and ln[0, 0] == ln[1, 0] for ln in mid)
    # a side road's crossing spans x in [36.5, 43.5] at y in [10, 14] (its long edges run along x)
    side = [ln for ln in lines if ln[0, 1] == ln[1, 1] and abs(ln[0, 1]) >= 10]
    assert len(side) == 4 and all(sorted(ln[:, 0]) == pytest.approx([36.5, 43.5]) for ln in side)
    # no divider crosses the junction box or a crossing; the kerb opens at both branch mouths
    for ln in mp.divider:
        xs = np.linspace(ln[0, 0], ln[-1, 0], 2001)
        ys = np.linspace(ln[0, 1], ln[-1, 1], 2001)
        on_main = np.abs(ys) <= 9
        assert not ((np.abs(xs - 40) < 3.5 + 1 + 4) & on_main).any()
        assert not ((np.abs(xs - 100) < 2) & on_main).any()
    x = np.array([40.0, 40.0, 0.0, 0.0, 40.0, 200.0])
    y = np.array([30.0, -30.0, 10.0, 30.0, 0.0, 8.5])
    assert (inside_any(mp.drivable, x, y) == [True, True, False, False, True, True]).all()
    assert (inside_any(mp.sidewalk, x, y) == [False, False, True, False, False, False]).all()
    with pytest.raises(ValueError, match="branches"):
        build_map((10.0, (2,)))


def test_drivable_contour_and_divider_rasters_against_closed_form_bands():
    """A straight road seen from a rotated ego pose: drivable = the band |y_w| <= 9, contour = near |y_w| = 9,
    dividers near y_w in {0, +-3.5, +-7}, with y_w the world y of each cell centre (closed form)."""
    mp = build_map()
    pc, hw = (-25.6, -25.6, -2.0, 25.6, 25.6, 4.0), (128, 128)            # 0.4 m cells
    yaw = 0.3
    m = mp.masks((3.0, -1.75, yaw), pc, hw)
    assert m.shape == (len(MAP_LAYERS),) + hw and m.dtype == bool
    X, Y = cell_centres(pc, hw)
    yw = -1.75 + math.sin(yaw) * X + math.cos(yaw) * Y
    clear = np.abs(np.abs(yw) - 9) > 0.6                                 # a cell away from the kerb
    assert (m[0] == (np.abs(yw) <= 9))[clear].all() and m[0].sum() > 1000
    def line_ok(mask, d):
        """mask: a 1 m line where d = 0: nothing set beyond 0.9 m of it (half width + snapping), and unbroken:
        a set cell within 0.9 m in every column it crosses (at 0.3 rad it crosses each column once)."""
        near = np.abs(d) < 0.9
        crossing = (d.min(0) < 0) & (d.max(0) > 0)
        return not (mask & ~near).any() and (mask & near).any(0)[crossing].all() and crossing.sum() > 40

    assert line_ok(m[3] & (np.abs(yw + 9) > 1), yw - 9) and line_ok(m[3] & (np.abs(yw - 9) > 1), yw + 9)
    for c in (0.0, 3.5, -3.5, 7.0, -7.0):
        others = np.min([np.abs(yw - q) for q in (0.0, 3.5, -3.5, 7.0, -7.0) if q != c], 0) > 1.0
        assert line_ok(m[1] & others, yw - c)
    assert not m[2].any() and (m[4] == m[1] | m[2] | m[3]).all()
    # a crossing ahead: its layer is two lines across the road at x_w = 10 -+ 2
    m = build_map(None, [10.0]).masks((0.0, 0.0, 0.0), pc, hw)
    cols = np.flatnonzero(m[2].any(0))
    xs = pc[0] + (cols + 0.5) * 0.4
    assert (np.abs(xs - 8) < 0.9).any() and (np.abs(xs - 12) < 0.9).any() and np.abs(np.abs(xs - 10) - 2).max() < 0.9
    # each spans the 18 m road (45 cells) but near the kerbs, where the contour, drawn 4 cells wider, erases
    # it (UniAD's overlap filter, targets.overlap_filter)
    assert (m[2].sum(0)[cols] >= 34).all()


def test_ground_colour_follows_the_map():
    """Asphalt on the drivable area, paint on the lines (yellow centre line), zebra stripes on crossings,
    paving on sidewalks, grass beyond."""
    mp = build_map(None, [50.0])
    x = np.array([20.0, 20.0, 20.0, 19.0, 21.0, 20.0, 50.0, 50.0, 20.0])
    y = np.array([1.0, 0.0, 7.0, 3.5, 3.5, 10.5, 0.25, 0.75, 14.0])
    c = mp.ground_color(x, y)
    asphalt, white, yellow, grass = (0.22,) * 3, (0.95,) * 3, (0.9, 0.75, 0.2), (0.25, 0.42, 0.2)
    np.testing.assert_allclose(c[[0, 4]], [asphalt] * 2, atol=1e-6)      # dashes: 3 m of every 9 from x = -1000
    np.testing.assert_allclose(c[[1, 2, 3]], [yellow, white, white], atol=1e-6)
    assert abs(c[5, 0] - 0.55) < 0.06 and c[5, 0] == c[5, 1] == c[5, 2]  # paving (tiles: 0.55 or 0.495)
    np.testing.assert_allclose(c[6:9], [white, asphalt, grass], atol=1e-6)   # zebra stripes every 1 m


# ----------------------------------------------------------------------------- manoeuvres
@pytest.mark.parametrize("radius,side", [(5.0, -1), (8.0, 1), (2.5, 1)])
def test_turn_turns_a_quarter_circle(radius, side):
    """A turn's heading changes by exactly side pi / 2 and it ends within the ramps' shift of a quarter
    circle of its radius; integrating it through a Profile lands on turn_offset's end point."""
    ks, kk = turn_knots(3.0, radius, side)
    assert np.trapezoid(kk, ks) == pytest.approx(side * math.pi / 2)
    du, dn, L = turn_offset(radius, side)
    # the 2 m ramps at each end move the arc's end on by about a ramp (1 m) along and across
    assert abs(du - radius - 1) < 0.1 and abs(dn - side * (radius + 1)) < 0.1
    assert L == pytest.approx(math.pi * radius / 2 + 2)
    p = Profile(t=(-2.0, 30.0), v=(3.0, 3.0), s=tuple(ks), k=tuple(kk))
    t, pose, _ = integrate_profile(p, 12.0)
    end = pose[-1]
    along = 3.0 + du                                                      # straight 3 m, then the turn
    assert end[2] == pytest.approx(side * math.pi / 2, abs=1e-9)
    assert end[0] == pytest.approx(along, abs=2e-3)
    # heading +-y after the turn: y grows by the distance driven past its end
    s_end = 3.0 * t[-1]
    assert end[1] == pytest.approx(dn + side * (s_end - 3.0 - L), abs=2e-3)


@pytest.mark.parametrize("length,delta", [(20.0, 3.5), (37.3, -3.5), (45.0, 3.5)])
def test_lane_change_ends_on_the_next_lane_heading_along_the_road(length, delta):
    v = length / 3                                                        # the world's lengths: 3 s of driving
    ks, kk = lane_change_knots(5.0, length, delta)
    p = Profile(t=(-2.0, 30.0), v=(v, v), s=tuple(ks), k=tuple(kk))
    _, pose, st = integrate_profile(p, 10.0)
    assert pose[-1, 1] == pytest.approx(delta, abs=5e-3) and pose[-1, 2] == pytest.approx(0, abs=1e-9)
    assert np.abs(st[:, 0] * st[:, 2]).max() < 2.5                       # lateral acceleration


# ----------------------------------------------------------------------------- drawn scenes
LIMITS = {"car": (15.0, 4.0), "truck": (12.0, 3.0), "pedestrian": (2.5, 1.5), "cyclist": (8.0, 2.5)}


def test_speed_acceleration_and_lateral_limits_on_many_scenes():
    """The stated limits: speed and |dv/dt| per class (and the ego: 15 m/s, 4 m/s^2), lateral acceleration
    <= 3 m/s^2 for everyone; box velocity = the derivative of the trajectory, heading = its direction."""
    seen = set()
    for wd in worlds():
        t = grid_times(wd)
        v = np.hypot(wd.vel_grid[..., 0], wd.vel_grid[..., 1])           # (K, G)
        acc = np.abs(np.diff(v, axis=1)) / wd.dt
        rate = np.diff(wd.traj[..., 2], axis=1) / wd.dt
        for c, (v_max, a_max) in LIMITS.items():
            sel = wd.label == CLASSES.index(c)
            if sel.any():
                seen.add(c)
                assert v[sel].max() <= v_max + 1e-6 and acc[sel].max() <= a_max + 1e-6, c
                assert (np.abs(rate[sel]) * (v[sel, 1:] + v[sel, :-1]) / 2).max() <= 3.0 + 1e-3, c
        es = wd.ego_state_grid
        assert es[:, 0].min() >= 0 and es[:, 0].max() <= 15 + 1e-9 and np.abs(es[:, 1]).max() <= 4 + 1e-6
        assert np.abs(es[:, 0] * es[:, 2]).max() <= 3.0 + 1e-3
        # velocity vs a central difference of the positions, away from speed kinks
        tq = np.linspace(0.3, 9.0, 7)
        for tt in tq:
            d = (wd.boxes_at(tt + 0.01)[0][:, :2] - wd.boxes_at(tt - 0.01)[0][:, :2]) / 0.02
            assert np.percentile(np.linalg.norm(d - wd.velocity_at(tt), axis=1), 95) < 0.05
        mv = v > 0.5
        head = np.arctan2(wd.vel_grid[..., 1], wd.vel_grid[..., 0])
        assert np.abs(wrap_angle(head - wd.traj[..., 2]))[mv].max() < 1e-6
        assert np.isfinite(t).all()
    assert seen == set(LIMITS)


def test_nothing_overlaps_at_the_sensor_times():
    """At every keyframe and radar sweep time (3 sweeps, 1/13 s apart) and the fixture's 10 Hz LiDAR times, no
    two footprints overlap, the ego's included (no clearance added here)."""
    key = 0.5 * np.arange(CFG.n_keyframes)
    times = np.unique(np.concatenate([(key[:, None] - np.arange(3) / 13).ravel(), 0.1 * np.arange(96)]))
    times = times[times >= -0.3]
    n_pairs = 0
    for wd in worlds()[:25]:
        cen = np.stack([wd.boxes_at(t)[0][:, :2] for t in times], 1)
        yaw = np.stack([wd.boxes_at(t)[1] for t in times], 1)
        ego = wd.ego_pose(times)
        clash = pairwise_overlap(np.concatenate([ego[None, :, :2], cen]), np.concatenate([ego[None, :, 2], yaw]),
                                  np.concatenate([EGO_HALF[None], wd.half[:, :2]]))
        assert not clash.any()
        n_pairs += len(wd.label) * (len(wd.label) + 1) // 2
    assert n_pairs > 10000


def test_agents_keep_to_the_map():
    """Vehicles (and cyclists) stay on the drivable area, pedestrians on sidewalks and crossings (never on a
    road elsewhere), parked cars stand still in the parking strips."""
    n_ped = n_cross = 0
    for wd in worlds():
        mp = wd.map
        crossings = [np.array([p.min(0) - 0.5, p.max(0) + 0.5]) for p in mp.crossing]
        for a in np.flatnonzero(wd.label >= 0):
            x, y = wd.traj[a, :, 0], wd.traj[a, :, 1]
            road = inside_any(mp.drivable, x, y)
            if wd.label[a] == 2:
                n_ped += 1
                on = np.zeros(len(x), bool)
                for lo, hi in crossings:
                    on |= (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
                assert not (road & ~on).any()
                n_cross += (road & on).any()
            else:
                assert road.all(), (CLASSES[wd.label[a]], x[~road][:3], y[~road][:3])
            if wd.parked[a]:
                assert wd.label[a] == 0 and np.ptp(x) == 0 and np.ptp(y) == 0 and abs(abs(y[0]) - 8.0) <= 0.25
    assert n_ped > 100 and n_cross > 20


def test_ego_stays_on_the_road_turns_into_a_lane_and_changes_lanes():
    """The ego never leaves the drivable area; a turning ego ends heading +-y on the centre of the side road's
    lane that drives away from the junction; a lane change ends on a lane centre, heading along the road."""
    n_turn = n_lc = n_done = 0
    for wd in worlds(seed=5, n=60):
        ex, ey, eyaw = wd.ego_grid.T
        assert inside_any(wd.map.drivable, ex, ey).all()
        p = wd.knots
        if math.isfinite(p.cap_v) and abs(ey[-1]) > 12:                # turned and left the main road
            xj, _ = wd.map.junction
            side = math.copysign(1, ey[-1])
            assert eyaw[-1] == pytest.approx(side * math.pi / 2, abs=1e-6)
            assert ex[-1] == pytest.approx(xj + 1.75 * side, abs=5e-3)   # +y: lane x = xj + 1.75; -y: xj - 1.75
            n_turn += 1
        elif not math.isfinite(p.cap_v) and len(p.s) == 6:              # a lane change: within the ego's half
            assert (ey > -5.25 - 1e-3).all() and (ey < -1.75 + 1e-3).all() and np.abs(eyaw).max() < 0.4
            n_lc += 1
            if ex[-1] > p.s[-1] + 1:                                      # finished: on the other lane's centre
                assert abs(eyaw[-1]) < 1e-9 and abs(ey[-1] - ey[0]) == pytest.approx(3.5, abs=5e-3)
                n_done += 1
    assert n_turn >= 5 and n_lc >= 5 and n_done >= 1


def test_attributes_follow_the_agent_state():
    """Parked cars are vehicle.parked, vehicles standing in traffic vehicle.stopped, moving ones moving; a
    pedestrian waiting at the kerb is standing."""
    names = ATTRIBUTE_NAMES
    counts = dict.fromkeys(names, 0)
    for wd in worlds():
        for t in (0.0, 2.5, 5.0, 9.5):
            att = wd.attributes_at(t)
            v = np.hypot(*wd.velocity_at(t).T)
            for a in np.flatnonzero(wd.label >= 0):
                n = names[att[a]]
                counts[n] += 1
                if wd.label[a] in (0, 1):
                    want = "vehicle.moving" if v[a] > 0.1 else "vehicle.parked" if wd.parked[a] else "vehicle.stopped"
                    assert n == want
                elif wd.label[a] == 2:
                    assert n == ("pedestrian.moving" if v[a] > 0.1 else "pedestrian.standing")
                else:
                    assert n == "cycle.with_rider"
            assert (att[wd.label < 0] == -1).all()
    for n in ("vehicle.moving", "vehicle.parked", "vehicle.stopped", "pedestrian.moving", "pedestrian.standing"):
        assert counts[n] >= 10, counts
    lab, vel = np.array([0, 0, 1, 2, 3]), np.zeros((5, 2))
    assert [names[a] for a in agent_attributes(lab, vel)] == ["vehicle.parked"] * 3 + ["pedestrian.standing",
                                                                                      "cycle.with_rider"]
    assert names[agent_attributes(lab, vel, parked=np.zeros(5, bool))[0]] == "vehicle.stopped"


def test_futures_at_junctions_are_multimodal():
    """Vehicles on the main road approaching a junction: some turn into the side road, some go straight on;
    the ego turns in some scenes, so left and right commands both occur."""
    turned = straight = 0
    for wd in worlds(seed=5, n=60):
        if wd.map.junction is None:
            continue
        xj = wd.map.junction[0]
        t = grid_times(wd)
        for a in np.flatnonzero(np.isin(wd.label, (0, 1)) & ~wd.parked):
            x, y, yaw = wd.traj[a].T
            before = (np.abs(y) < 7) & (np.abs(np.cos(yaw)) > 0.99) & (np.abs(x - xj) < 40) & (t < 3)
            if not before.any():
                continue
            i = np.argmax(before)
            if (np.abs(y[i:]) > 12).any():
                turned += 1
            elif abs(x[-1] - xj) > 10 and np.sign(x[-1] - xj) != np.sign(x[i] - xj):
                straight += 1
    assert turned >= 5 and straight >= 5, (turned, straight)


def test_scenes_are_reproducible_and_varied():
    a, b = make_world(CFG, np.random.default_rng([1, 2])), make_world(CFG, np.random.default_rng([1, 2]))
    assert np.array_equal(a.traj, b.traj) and np.array_equal(a.ego_grid, b.ego_grid)
    assert a.map.crossing_at == b.map.crossing_at
    ws = worlds()
    junctions = sum(w.map.junction is not None for w in ws)
    assert 10 <= junctions <= 35 and sum(len(w.map.crossing) > 0 for w in ws) >= 15
    assert all(set(np.unique(w.label[w.label >= 0])) <= {0, 1, 2, 3} for w in ws)
    assert sum(np.isin(w.label, VEHICLE_CLASSES).sum() for w in ws) > 300
