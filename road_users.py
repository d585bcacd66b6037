"""The agents of the synthetic world (world.py): their classes, sizes and colours, where each one is placed
and how it drives (`sample_agents`: profiles.py's controls on roads.py's map), and their nuScenes attributes
(`agent_attributes`).

Agents: parked cars (vehicle.parked), lane traffic (30% changing lanes; with a junction 30% turning into the
side road, so a car nearing a junction may turn or go straight: its future is multimodal from the present),
side-road traffic turning onto the main road, cyclists at the kerb side, pedestrians crossing at the
crossings (waiting at the kerb, stopping and starting) or walking the sidewalks; a vehicle standing still in
traffic is vehicle.stopped. Moving agents are placed to meet the ego at a random time of the scene, so every
window has traffic around it; agents never leave the world.
"""
import math
from types import SimpleNamespace

import numpy as np

from profiles import (A_LAT, T_LO, arc_lengths, draw_limits, eval_knots, hold_until_arc, integrate_paths,
                      lane_change_knots, lane_change_length, n_segments, speed_cap, speed_knots, turn_knots,
                      turn_offset)
from roads import CROSS_W, KERB_Y, LANES_Y, PARK_Y, R_LEFT, R_PED, R_RIGHT, SIDE_HALF, SIDE_WALK, WALK_Y, other_lane
from targets import ATTRIBUTE_NAMES, vehicle_labels

CLASSES = ("car", "truck", "pedestrian", "cyclist")
VEHICLE_CLASSES = vehicle_labels(CLASSES)   # UniAD's vehicle group: car, truck, cyclist (as bicycle)
SIZES = np.array([[4.5, 1.9, 1.6], [8.0, 2.5, 3.0], [0.6, 0.6, 1.8], [1.8, 0.6, 1.7]])  # l, w, h
PALETTE = (  # a few colours per class; an agent draws one (never from its speed)
    [(0.75, 0.1, 0.1), (0.1, 0.2, 0.7), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1), (0.2, 0.55, 0.25)],
    [(0.9, 0.55, 0.1), (0.95, 0.95, 0.9), (0.3, 0.35, 0.6)],
    [(0.95, 0.4, 0.6), (0.9, 0.8, 0.2), (0.3, 0.8, 0.85)],
    [(0.6, 0.2, 0.8), (0.2, 0.85, 0.4)],
)
RCS = np.array([8.0, 15.0, -3.0, 0.0])  # dBsm by class; structures 12, poles 3, clutter -5
# candidate agents' categories and their shares
CATEGORIES = ("parked", "traffic", "side road", "cyclist", "crossing", "walker")
CATEGORY_P = (0.14, 0.42, 0.1, 0.07, 0.13, 0.14)


def sample_agents(rng, n, t, t_last, ego_xy, roi, mp):
    """n candidate agents (CATEGORIES) with their trajectories on the grid t: parked cars in the parking
    strips (clear of the junction mouth and the crossings); main-road traffic in the 4 lanes (each vehicle
    keeps an offset of N(0, 0.12 m), within 0.25 m, from its lane's centre; 30% of it
    changing lanes; with a junction 30% turning into a side road, right from the near lane, left from the
    inner one); side-road traffic turning onto the main road; cyclists at the kerb side of the near lane;
    pedestrians crossing at a crossing (waiting at the kerb, then across, then along the far sidewalk) or
    walking a sidewalk. Traffic, cyclists and walkers are placed so that each is within [-40, 55] m of the
    ego (ego_xy (G, 3) on t; along the main road) at a random time of the scene; turns happen at a random
    time in [-1 s, last keyframe t_last + 1 s]; parked cars stand in the road of interest roi (x0, x1) of
    Map mp. -> dict of label, size, color, parked, category, traj (n', G, 3), vel (n', G, 2)."""
    d = _draw(rng, n, t, t_last, ego_xy, roi, mp)
    v = _speeds(rng, d, t)
    anchor, s_knots, k_knots = _paths(d, t, v, mp)
    idx = np.flatnonzero(d.keep)
    _, pose, state = integrate_paths(t, v[idx], [s_knots[a] for a in idx], [k_knots[a] for a in idx], anchor[idx])
    vel = state[..., :1] * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], -1)
    label = d.label[idx]
    n = len(idx)
    size = SIZES[label] * rng.uniform(0.9, 1.1, (n, 3))
    n_col = np.array([len(q) for q in PALETTE])
    pal = np.array([q + q[:1] * (n_col.max() - len(q)) for q in PALETTE])   # (4, max colours, 3), padded
    color = pal[label, (rng.random(n) * n_col[label]).astype(int)] * rng.uniform(0.85, 1.1, (n, 1))
    return dict(label=label, size=size, color=color, parked=d.parked[idx], traj=pose, vel=vel, category=d.cat[idx])


def _draw(rng, n, t, t_last, ego_xy, roi, mp):
    """The random choices of n candidates: category, class, speed, lane, where and when each meets the ego,
    and the draws of every category's path, for every candidate whatever the mix (sample_agents' docstring)
    -> SimpleNamespace of (n,) arrays; keep: False for a parked car on a crossing or in a side road's mouth."""
    junction = mp.junction
    p = np.array(CATEGORY_P)
    if junction is None:
        p[1], p[2] = p[1] + p[2], 0.0
    if not mp.crossing:
        p[5], p[4] = p[5] + p[4], 0.0
    cat = rng.choice(len(p), n, p=p / p.sum())
    truck = rng.random(n) < 0.2
    label = np.select([cat == 0, cat <= 2, cat == 3], [0, np.where(truck, 1, 0), 3], 2)
    v0 = np.select([label == 2, label == 3], [rng.uniform(0.8, 1.8, n), rng.uniform(3, 7, n)], rng.uniform(3, 13, n))
    lane = np.array(LANES_Y)[rng.integers(4, size=n)]
    direction = np.where(lane < 0, 1.0, -1.0)                             # +x right of the centre line
    tau, delta = rng.uniform(0.0, t_last, n), rng.uniform(-40, 55, n)    # meeting the ego
    on_branch = np.abs(ego_xy[:, 1]) > KERB_Y
    main_x = np.where(on_branch, junction[0] if junction else 0.0, ego_xy[:, 0])
    x_meet = np.interp(tau, t, main_x) + delta
    branches = np.array(junction[1] if junction else (-1, 1), float)
    b = branches[rng.integers(len(branches), size=n)]                     # the side road a turn uses
    main_turn = (cat == 1) & (rng.random(n) < 0.3) & (junction is not None)
    side_turn = rng.choice([-1.0, 1.0], n)
    turn_side = np.where(main_turn, b * direction, np.where(cat == 2, side_turn, 0.0))   # +1 left, -1 right
    radius = np.where(turn_side < 0, R_RIGHT, R_LEFT)
    t_turn, v_turn = rng.uniform(-1.0, t_last + 1.0, n), np.minimum(rng.uniform(2.5, 5.0, n), np.sqrt(A_LAT * radius))
    t_lc, lc = rng.uniform(0.0, t_last, n), (cat == 1) & ~main_turn & (rng.random(n) < 0.3)
    c_idx = rng.integers(max(1, len(mp.crossing)), size=n)
    c_go, c_pos, c_turn = rng.choice([-1.0, 1.0], n), rng.random(n), rng.choice([-1.0, 1.0], n)
    tau_c, walked = rng.uniform(-6.0, t_last, n), rng.random(n)
    w_y, w_dir = rng.choice([-1.0, 1.0], n) * rng.uniform(KERB_Y + 0.6, WALK_Y - 0.6, n), rng.choice([0.0, np.pi], n)
    x_park, y_park = rng.uniform(*roi, n), rng.choice([-PARK_Y, PARK_Y], n)
    off = np.clip(rng.normal(0.0, 0.12, n), -0.25, 0.25)                 # nobody keeps exactly to a line
    brake, up = rng.uniform(2.0, 3.0, n), rng.uniform(1.0, 2.0, n)
    parked_bad = np.zeros(n, bool)                                        # not on a crossing or in a mouth
    for xc in mp.crossing_at:
        parked_bad |= np.abs(x_park - xc) < CROSS_W / 2 + 3.0
    if junction is not None:
        parked_bad |= (np.abs(x_park - junction[0]) < SIDE_WALK + 3.0) & np.isin(np.sign(y_park), junction[1])
    return SimpleNamespace(
        cat=cat, label=label, v0=v0, lane=lane, direction=direction, yaw_lane=np.where(direction > 0, 0.0, np.pi),
        tau=tau, x_meet=x_meet, b=b, main_turn=main_turn, turn_side=turn_side, turning=turn_side != 0,
        radius=radius, t_turn=t_turn, v_turn=v_turn, t_lc=t_lc, lc=lc, c_idx=c_idx, c_go=c_go, c_pos=c_pos,
        c_turn=c_turn, tau_c=tau_c, cross=(cat == 4) & (tau_c >= T_LO), walked=walked, w_y=w_y, w_dir=w_dir,
        x_park=x_park, y_park=y_park, off=off, brake=brake, up=up, parked=cat == 0,
        keep=~((cat == 0) & parked_bad))


def _speeds(rng, d, t):
    """Speeds (n, G) on the grid t of the candidates d (_draw): profiles drawn at their class's limits, capped
    where a turn slows to v_turn from t_turn until its arc is driven, or where a crossing pedestrian waits at
    the kerb until tau_c (cross); parked cars stand."""
    v_t = np.where(d.turning, d.v_turn, np.where(d.cross, 0.0, np.inf))
    t0 = np.where(d.turning, d.t_turn, -np.inf)
    br_, up_ = np.where(d.turning, d.brake, 0.0), np.where(d.turning, d.up, np.where(d.cross, 1.0, 0.0))
    v_max, a_acc, a_brake, pk, dur = draw_limits(rng, np.array(CLASSES)[d.label])
    kt, kv = speed_knots(rng, d.v0, v_max, a_acc, a_brake, pk, dur, n_segments(t[-1]))
    v = eval_knots(t, kt, kv)
    t1 = np.where(d.cross, d.tau_c, np.inf)
    turning = d.turning
    if turning.any():
        arc = np.array([turn_offset(r, sd)[2] for r, sd in zip(d.radius[turning], d.turn_side[turning])])
        t1[turning] = hold_until_arc(t, v[turning], v_t[turning], t0[turning], br_[turning], up_[turning], arc)
    v = np.minimum(v, speed_cap(t, v_t, t0, t1, br_, up_))
    v[d.parked] = 0.0
    return v


def _paths(d, t, v, mp):
    """Each candidate's path: anchor (n, 4) (t_a, x, y, yaw) and curvature knots (lists of n tuples): parked
    cars in their strip, straight traffic and cyclists through their meeting point, walkers along a sidewalk,
    a lane change after the meeting, turns at the junction, pedestrians across a crossing."""
    n, junction = len(d.cat), mp.junction
    s = arc_lengths(t, v)
    s_at = lambda a, tq: float(np.interp(tq, t, s[a]))                    # noqa: E731
    anchor = np.zeros((n, 4))
    s_knots, k_knots = [(0.0,)] * n, [(0.0,)] * n
    parked, walk = d.parked, d.cat == 5
    anchor[parked] = np.stack([np.zeros(n), d.x_park, d.y_park + d.off, np.where(d.y_park < 0, 0.0, np.pi)], 1)[parked]
    straight = ((d.cat == 1) & ~d.main_turn) | (d.cat == 3)
    anchor[straight] = np.stack([d.tau, d.x_meet, np.where(d.cat == 1, d.lane, -6.2 * d.direction) + d.off,
                                 d.yaw_lane], 1)[straight]
    anchor[walk] = np.stack([d.tau, d.x_meet, d.w_y, d.w_dir], 1)[walk]
    for a in np.flatnonzero(d.lc):                                        # a lane change after the meeting
        s0 = max(s_at(a, d.t_lc[a]), s_at(a, d.tau[a]) + 1.0)
        L = lane_change_length(s[a], v[a], s0)
        s_knots[a], k_knots[a] = lane_change_knots(s0, L, (other_lane(d.lane[a]) - d.lane[a]) * d.direction[a])
    for a in np.flatnonzero(d.turning):                                   # turning at the junction
        xj, side, off = junction[0], d.turn_side[a], d.off[a]
        du = turn_offset(d.radius[a], side)[0]
        if d.cat[a] == 1:                                                 # into branch b's lane driving away
            x0 = xj + 1.75 * d.b[a] - d.direction[a] * du
            anchor[a] = (d.t_turn[a], x0, d.direction[a] * (-5.25 if side < 0 else -1.75) + off, d.yaw_lane[a])
        else:                                                             # out of branch b, heading -b
            after = -1.0 if (side < 0) == (d.b[a] > 0) else 1.0           # +x after the turn: the y < 0 lanes
            y_t = -after * (5.25 if side < 0 else 1.75)
            anchor[a] = (d.t_turn[a], xj - 1.75 * d.b[a] + off, y_t + d.b[a] * du, -d.b[a] * np.pi / 2)
        s_knots[a], k_knots[a] = turn_knots(s_at(a, d.t_turn[a]), d.radius[a], side)
    for a in np.flatnonzero(d.cat == 4):                                  # crossing at a crossing
        anchor[a], s_knots[a], k_knots[a] = _crossing_path(d, a, mp, s_at)
    return anchor, s_knots, k_knots


def _crossing_path(d, a, mp, s_at):
    """Pedestrian a's path (_paths): from the kerb (waiting there until tau_c, or already on its way at T_LO)
    across its crossing, then a turn onto the middle of the far sidewalk -> anchor (4,), s and kappa knots."""
    lo, hi = mp.crossing[d.c_idx[a]].min(0), mp.crossing[d.c_idx[a]].max(0)
    main = hi[1] - lo[1] > hi[0] - lo[0]
    g = d.c_go[a]
    half_w = KERB_Y if main else SIDE_HALF                          # the road's half width
    mid = (KERB_Y + WALK_Y) / 2 if main else (SIDE_HALF + SIDE_WALK) / 2   # the far sidewalk's middle
    sd = d.c_turn[a] if main else math.copysign(1.0, lo[1]) * g     # on a side road: away from the main road
    length = half_w + 1.2 + mid - turn_offset(R_PED, sd, 0.5)[0]      # kerb to the turn, which ends mid-sidewalk
    if main:
        start = np.array([lo[0] + 0.6 + d.c_pos[a] * (hi[0] - lo[0] - 1.2), -g * (half_w + 1.2)])
        heading = g * np.pi / 2
    else:
        start = np.array([mp.junction[0] - g * (half_w + 1.2), lo[1] + 0.6 + d.c_pos[a] * (hi[1] - lo[1] - 1.2)])
        heading = 0.0 if g > 0 else np.pi
    ta, done = (d.tau_c[a], 0.0) if d.cross[a] else (T_LO, d.walked[a] * length)   # already crossing at T_LO
    start = start + done * np.array([math.cos(heading), math.sin(heading)])
    s_k, k_k = turn_knots(s_at(a, ta) + length - done, R_PED, sd, ramp=0.5)
    return (ta, start[0], start[1], heading), s_k, k_k


def agent_attributes(label, vel, moving_speed=0.1, parked=None):
    """Attribute index (ATTRIBUTE_NAMES) of agents label (K,) CLASSES index, world velocity (K, 2): a vehicle
    is moving above moving_speed m/s, else parked if `parked` (K,) says so (default: every still vehicle)
    and stopped if not; a pedestrian moving, else standing; a cyclist always has its rider. -1 for
    structures (label -1)."""
    label = np.asarray(label)
    moving = np.hypot(vel[:, 0], vel[:, 1]) > moving_speed
    parked = np.ones(len(label), bool) if parked is None else np.asarray(parked, bool)
    still = np.where(parked, ATTRIBUTE_NAMES.index("vehicle.parked"), ATTRIBUTE_NAMES.index("vehicle.stopped"))
    out = np.select([label < 0, label <= 1, label == 2],
                    [-1, np.where(moving, ATTRIBUTE_NAMES.index("vehicle.moving"), still),
                     np.where(moving, ATTRIBUTE_NAMES.index("pedestrian.moving"),
                              ATTRIBUTE_NAMES.index("pedestrian.standing"))],
                    ATTRIBUTE_NAMES.index("cycle.with_rider"))
    return out.astype(np.int64).reshape(len(label))
