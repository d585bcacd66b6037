"""Every documented input of every downstream head, of the tracker and of the stack that chains them: changing
only that input changes the output where it should, and only there. "Where" is a sample, an agent, a region
of a grid or a head of the stack; a padded agent changes nothing but its own (ignored) outputs.

The heads run in eval mode (BatchNorm's running statistics), so samples of a batch cannot see each other.
"""
import copy
import math

import numpy as np
import pytest
import torch

from crisp import CRISPConfig
from data import CLASSES
from e2e import CRISPStack, DownstreamConfig
from heads.mapseg import MapHead
from heads.motion import MotionHead, agent_state
from heads.occupancy import OCC_FRAMES, OccHead, grid_pos
from heads.plan import PlanHead
from heads.track import Tracker
from targets import MAP_LAYERS, MOTION_STEPS

pytestmark = pytest.mark.usefixtures("one_thread")          # conftest.py

# a non-square world: 32 x 19.2 m, a 12 x 20 BEV (1.6 m cells) and a 24 x 40 map / occupancy grid (0.8 m)
PC = [-16.0, -9.6, -2.0, 16.0, 9.6, 4.0]
BEV_HW, MAP_HW = (12, 20), (24, 40)
C = 16


def rand(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def cell_centre(r, c, hw=MAP_HW):
    """The metric (x, y) of cell (row r, column c) of a grid over PC (row = y, column = x)."""
    H, W = hw
    return (PC[0] + (c + 0.5) * (PC[3] - PC[0]) / W, PC[1] + (r + 0.5) * (PC[4] - PC[1]) / H)


def changed(a, b):
    """Bool of a's shape: where two outputs differ at all (bit-exact; eval-mode heads are deterministic)."""
    return a != b


def boxes_at(xy, seed=0):
    """(B, A, 9) boxes with the given centres (B, A, 2) and random size, yaw and velocity."""
    b = rand(*xy.shape[:2], 9, seed=seed)
    b[..., :2] = xy
    b[..., 3:6] = b[..., 3:6].abs() + 1.0
    return b


# --------------------------------------------------------------------------- MapHead: bev

def test_map_head_bev_changes_its_sample_where_the_cell_lies():
    torch.manual_seed(0)
    out_hw = (36, 40)                                           # 3x along rows, 2x along columns
    head = MapHead(C, out_hw, hidden=8).eval()
    bev = rand(2, C, *BEV_HW)
    base = head(bev)
    for r, c in ((2, 15), (9, 3)):
        bev2 = bev.clone()
        bev2[1, :, r, c] += 3.0
        d = changed(head(bev2), base)
        assert not d[0].any()                                   # the other sample
        rows, cols = np.nonzero(d[1].any(0).numpy())
        # the cell's centre on the output grid; conv3x3 (1 BEV cell), bilinear (1 more), conv3x3 (1 pixel)
        rc, cc = (r + 0.5) * 3 - 0.5, (c + 0.5) * 2 - 0.5
        assert d[1, :, round(rc), round(cc)].all()
        assert np.abs(rows - rc).max() <= 2 * 3 + 1 and np.abs(cols - cc).max() <= 2 * 2 + 1


# --------------------------------------------------------------------------- OccHead: agent_feat, bev, agent_pos

def relu_identity(mlp, in_idx, out_idx, gain=1.0):
    """Set a Linear-ReLU-Linear MLP to out[out_idx] = gain * in[in_idx], 0 elsewhere (relu(z) - relu(-z) = z)."""
    first, last = mlp[0], mlp[-1]
    m = len(in_idx)
    with torch.no_grad():
        for lin in (first, last):
            lin.weight.zero_()
            lin.bias.zero_()
        for j, (i, o) in enumerate(zip(in_idx, out_idx)):
            first.weight[j, i], first.weight[m + j, i] = 1.0, -1.0
            last.weight[o, j], last.weight[o, m + j] = gain, -gain


def position_decoder(occ, n_used=3, scale=20.0, margin=0.5):
    """OccHead's weights set so that its logit at pixel u for an agent at u' is
    scale (sum over the n_used lowest frequencies k and both axes of cos(pi 2^k (u - u')) - (2 n_used - margin)):
    the Fourier codes' dot product, a bump at the agent's position, blind to the agent feature and the BEV."""
    nf = occ.n_freq
    sin = [axis * nf + k for axis in (0, 1) for k in range(n_used)]
    sel = sin + [2 * nf + i for i in sin]                       # fourier(): [sin(a), cos(a)], a = [x w_k, y w_k]
    m, hidden = len(sel), occ.embed[-1].out_features
    assert 2 * m <= hidden
    relu_identity(occ.query, [occ.dim + i for i in sel], range(m))
    for t in occ.temporal:
        relu_identity(t, range(m), range(m))
    relu_identity(occ.embed, range(m), range(m), gain=scale)
    with torch.no_grad():
        occ.pixel.weight.zero_()
        occ.pixel.bias.zero_()
        for j, i in enumerate(sel):
            occ.pixel.weight[j, hidden + i] = 1.0
        occ.bias.fill_(-scale * (2 * n_used - margin))
    return occ


def assert_masks_at(logits, cells):
    """logits (A, F, H, W): agent a's mask (logit > 0) peaks at cells[a], covers it in every frame, and stays
    within 3 cells of it (so it does not cover another agent's cell)."""
    for a, (r, c) in enumerate(cells):
        for f in range(logits.shape[1]):
            x = logits[a, f]
            assert divmod(int(x.argmax()), x.shape[1]) == (r, c), (a, f)
            rows, cols = np.nonzero((x > 0).numpy())
            assert x[r, c] > 0 and np.abs(rows - r).max() <= 3 and np.abs(cols - c).max() <= 3, (a, f)


CELLS = [(5, 8), (17, 30)]                                      # two cells of MAP_HW, far apart


def test_occ_head_same_feature_at_two_positions_gives_masks_at_both():
    head = position_decoder(OccHead(C, MAP_HW, hidden=32)).eval()
    feat = rand(1, 1, C).expand(1, 2, C)                        # one agent feature, twice
    xy = torch.tensor([[cell_centre(*rc) for rc in CELLS]])
    logits = head(feat, rand(1, C, *BEV_HW), grid_pos(xy, PC))[0]
    assert_masks_at(logits, CELLS)


def test_occ_head_each_input_changes_its_agent_or_sample_only():
    torch.manual_seed(0)
    head = OccHead(C, MAP_HW, hidden=8, motion_dim=6).eval()
    feat, bev = rand(2, 3, C), rand(2, C, *BEV_HW, seed=1)
    pos = grid_pos(rand(2, 3, 2, seed=2) * 5, PC)
    mq = rand(2, 3, 4, 6, seed=3)                               # 4 modes of the motion head's queries
    base = head(feat, bev, pos, mq)
    for name, i in (("feat", 0), ("pos", 2), ("motion_query", 3)):
        args = [feat.clone(), bev, pos.clone(), mq.clone()]
        args[i][1, 1] += 0.3
        d = changed(head(*args), base)
        keep = torch.ones(2, 3, dtype=torch.bool)
        keep[1, 1] = False
        assert not d[keep].any(), name                          # no other agent, no other sample
        assert d[1, 1].flatten(1).any(1).all(), name            # every frame of the changed agent
    # a BEV cell: that sample's masks change, in frame f within (2 + f + 1) BEV cells of the cell (conv3x3 base,
    # f + 1 residual 3x3 blocks, bilinear) and in every frame at the cell itself
    r, c = 6, 4
    bev2 = bev.clone()
    bev2[0, :, r, c] += 3.0
    d = changed(head(feat, bev2, pos, mq), base)
    assert not d[1].any()
    for f in range(OCC_FRAMES):
        rows, cols = np.nonzero(d[0, :, f].any(0).numpy())
        rc, cc = (r + 0.5) * 2 - 0.5, (c + 0.5) * 2 - 0.5
        assert d[0, :, f, round(rc), round(cc)].all()
        assert np.abs(rows - rc).max() <= 2 * (f + 3) + 1 and np.abs(cols - cc).max() <= 2 * (f + 3) + 1, f
    with pytest.raises(ValueError, match="motion_query"):
        head(feat, bev, pos)                                    # motion_dim set: the motion query is required
    with pytest.raises(ValueError, match="motion_query"):
        OccHead(C, MAP_HW, hidden=8)(feat, bev, pos, mq)        # and refused without motion_dim


# --------------------------------------------------------------------------- MotionHead: agent_feat, agent_state,
# bev, pc_range, agent_mask, map_probs

MASK = torch.tensor([[True, True, False], [True, False, False]])


def more_slots(t, value, n=2):
    """(B, A, ...) -> (B, A + n, ...): n more agent slots filled with value."""
    return torch.cat([t, torch.full((t.shape[0], n) + t.shape[2:], value, dtype=t.dtype)], 1)


def motion_inputs():
    xy = torch.tensor([[[-8.0, 3.0], [6.0, -4.0], [0.0, 0.0]], [[2.0, 5.0], [-3.0, -2.0], [9.0, 1.0]]])
    return rand(2, 3, C), agent_state(boxes_at(xy)), rand(2, C, *BEV_HW, seed=1), rand(2, 4, *MAP_HW, seed=2).sigmoid()


def motion_changes(head, base, feat, state, bev, maps, pc=PC, mask=MASK):
    out = head(feat, state, bev, pc, agent_mask=mask, map_probs=maps)
    return {k: changed(out[k], base[k]).flatten(2).any(-1) for k in out}     # (B, A) per output


def test_motion_head_agent_inputs_change_that_agents_sample_only():
    torch.manual_seed(0)
    head = MotionHead(C, map_dim=4, hidden=16).eval()
    feat, state, bev, maps = motion_inputs()
    base = head(feat, state, bev, PC, agent_mask=MASK, map_probs=maps)
    assert (base["traj"][~MASK] == 0).all() and (base["logits"][~MASK] == 0).all()
    # agent (0, 1)'s feature and each of its 8 state fields (x, y, vx, vy, sin, cos, l, w) change its own
    # forecast, and through the agent-agent attention agent (0, 0)'s; sample 1 and the padded slot never
    for i in range(1 + state.shape[-1]):
        f2, s2 = feat.clone(), state.clone()
        if i == 0:
            f2[0, 1] += 0.5
        else:
            s2[0, 1, i - 1] += 0.5
        d = motion_changes(head, base, f2, s2, bev, maps)
        for k in d:
            assert d[k][0, :2].all() and not d[k][0, 2] and not d[k][1].any(), (i, k)
    # a padded agent's feature and state change nothing; turning a real agent into padding changes its
    # neighbour's forecast and zeroes its own
    f2, s2 = feat.clone(), state.clone()
    f2[~MASK], s2[~MASK] = 9.0, -9.0
    assert not any(v.any() for v in motion_changes(head, base, f2, s2, bev, maps).values())
    mask = MASK.clone()
    mask[0, 1] = False
    out = head(feat, state, bev, PC, agent_mask=mask, map_probs=maps)
    assert (out["traj"][0, 1] == 0).all() and not torch.equal(out["traj"][0, 0], base["traj"][0, 0])
    assert torch.equal(out["traj"][1], base["traj"][1])
    # nor does the number of padded slots: two more leave every real forecast as it was
    out = head(more_slots(feat, 3.0), more_slots(state, 3.0), bev, PC, agent_mask=more_slots(MASK, False),
               map_probs=maps)
    for k in out:
        torch.testing.assert_close(out[k][:, :3], base[k], rtol=1e-5, atol=1e-6)


def test_motion_head_reads_bev_and_map_at_the_trajectory_ends_only():
    """With the offsets fixed (every mode ends at (x, y) + 12 (1, -0.5)), the BEV and the map matter only
    at the cells around an agent's end point, and only to that agent's mode scores."""
    torch.manual_seed(0)
    head = MotionHead(C, map_dim=4, hidden=16).eval()
    with torch.no_grad():
        head.traj_out[-1].weight.zero_()
        head.traj_out[-1].bias.copy_(torch.tensor([1.0, -0.5]).repeat(MOTION_STEPS))
    feat, state, bev, maps = motion_inputs()
    base = head(feat, state, bev, PC, agent_mask=MASK, map_probs=maps)
    end = state[0, 0, :2] + MOTION_STEPS * torch.tensor([1.0, -0.5])          # agent (0, 0): (4, -3) m

    def cell_of(p, hw):
        return (int((p[1] - PC[1]) / (PC[4] - PC[1]) * hw[0]), int((p[0] - PC[0]) / (PC[3] - PC[0]) * hw[1]))

    for grid, hw in ((bev, BEV_HW), (maps, MAP_HW)):
        r, c = cell_of(end, hw)
        for (dr, dc), hit in (((0, 0), True), ((3, 3), False), ((-3, 2), False)):
            g2 = grid.clone()
            g2[0, :, r + dr, c + dc] += 0.5
            args = (g2, maps) if grid is bev else (bev, g2)
            d = motion_changes(head, base, feat, state, *args)
            assert not d["traj"].any()                          # the trajectories are fixed
            want = torch.zeros(2, 3, dtype=torch.bool)
            want[0, 0] = hit
            assert torch.equal(d["logits"], want), (hw, dr, dc)
    # pc_range places the grids: shifting it by one BEV cell moves every read
    pc2 = [PC[0] + 1.6, PC[1], PC[2], PC[3] + 1.6, PC[4], PC[5]]
    assert motion_changes(head, base, feat, state, bev, maps, pc=pc2)["logits"][MASK].all()


# --------------------------------------------------------------------------- PlanHead: bev, command, ego_state,
# agent_feat, agent_mask

def test_plan_head_each_input_changes_its_sample_only():
    torch.manual_seed(0)
    head = PlanHead(C, hidden=32).eval()
    with torch.no_grad():                           # the sensors' correction starts at zero; a trained one is not
        head.reg[-1].weight.normal_(0, 0.3)
    bev, cmd, ego, feat = rand(2, C, *BEV_HW), torch.tensor([0, 2]), rand(2, 5, seed=1), rand(2, 3, C, seed=2)
    base = head(bev, cmd, ego, feat, MASK)
    edits = {"bev": lambda a: a[0][1, :, 3, 7].add_(1.0),                  # one BEV cell
             "command": lambda a: a[1].__setitem__(1, 1),
             "ego_state": lambda a: a[2][1, 0].add_(1.0),                  # vx
             "agent_feat": lambda a: a[3][1, 0].add_(1.0),                 # the real agent of sample 1
             "agent_mask": lambda a: a[4].__setitem__((1, 0), False)}      # ... turned into padding
    for name, edit in edits.items():
        args = [bev.clone(), cmd.clone(), ego.clone(), feat.clone(), MASK.clone()]
        edit(args)
        d = changed(head(*args), base)
        assert not d[0].any() and d[1].any(), name
    # the padded agents change nothing, nor does their number
    f2 = feat.clone()
    f2[~MASK] = 9.0
    assert torch.equal(head(bev, cmd, ego, f2, MASK), base)
    out = head(bev, cmd, ego, more_slots(feat, 9.0), more_slots(MASK, False))
    torch.testing.assert_close(out, base, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- Tracker.step: dets (boxes, scores,
# labels), cur_to_prev, dt, feats

CAR, PED = CLASSES.index("car"), CLASSES.index("pedestrian")


def det(rows, scores, labels):
    return {"boxes": torch.tensor(rows, dtype=torch.float64), "scores": torch.tensor(scores, dtype=torch.float64),
            "labels": torch.tensor(labels)}


def two_frames(second, c2p=np.eye(4), dt=0.5, feats=None):
    """A car at (10, 0) moving 10 m/s along x and a standing pedestrian at (5, 3), then `second`: the ids of
    frame 2's tracks by detection index."""
    tr = Tracker(CLASSES)
    first = det([[10, 0, 0, 4, 2, 1.5, 0, 10, 0], [5, 3, 0, 0.6, 0.6, 1.7, 0, 0, 0]], [0.9, 0.8], [CAR, PED])
    out = tr.step(first, np.eye(4), dt, feats=None if feats is None else feats[0])
    assert out["track_ids"].tolist() == [0, 1]
    out = tr.step(second, c2p, dt, feats=None if feats is None else feats[1])
    return dict(zip(out["det_index"].tolist(), out["track_ids"].tolist())), out


def test_tracker_each_input_decides_its_association():
    car = [15, 0, 0, 4, 2, 1.5, 0, 10, 0]                       # the car 0.5 s later (moved 5 m)
    ped = [5, 3, 0, 0.6, 0.6, 1.7, 0, 0, 0]
    same = det([car, ped], [0.9, 0.8], [CAR, PED])
    assert two_frames(same)[0] == {0: 0, 1: 1}
    # boxes: the pedestrian 1.5 m away is beyond its 1 m gate: a new track; the car keeps its id
    assert two_frames(det([car, [6.5, 3, 0, 0.6, 0.6, 1.7, 0, 0, 0]], [0.9, 0.8], [CAR, PED]))[0] == {0: 0, 1: 2}
    # labels: the same box called a car is not the pedestrian track
    assert two_frames(det([car, ped], [0.9, 0.8], [CAR, CAR]))[0] == {0: 0, 1: 2}
    # scores: a new detection is born only at score >= 0.4 (UniAD); below, it is not output
    far = [0, -8, 0, 4, 2, 1.5, 0, 0, 0]
    assert two_frames(det([car, ped, far], [0.9, 0.8, 0.4], [CAR, PED, CAR]))[0] == {0: 0, 1: 1, 2: 2}
    assert two_frames(det([car, ped, far], [0.9, 0.8, 0.39], [CAR, PED, CAR]))[0] == {0: 0, 1: 1}
    # dt: the car's detection, moved back by v dt, meets the track; with dt = 0 it is 5 m off (gate 4 m)
    assert two_frames(same, dt=0.0)[0] == {0: 2, 1: 1}
    # cur_to_prev: the ego drove 2 m forward, so the standing pedestrian is seen 2 m nearer (and the car
    # 2 m less far); without the ego motion the pedestrian would be 2 m off
    c2p = np.eye(4)
    c2p[0, 3] = 2.0                                             # current frame -> previous: x + 2
    moved = det([[13, 0, 0, 4, 2, 1.5, 0, 10, 0], [3, 3, 0, 0.6, 0.6, 1.7, 0, 0, 0]], [0.9, 0.8], [CAR, PED])
    assert two_frames(moved, c2p=c2p)[0] == {0: 0, 1: 1}
    assert two_frames(moved)[0] == {0: 0, 1: 2}


def test_tracker_feats_follow_their_detections():
    car = [15, 0, 0, 4, 2, 1.5, 0, 10, 0]
    ped = [5, 3, 0, 0.6, 0.6, 1.7, 0, 0, 0]
    dets = det([ped, car], [0.8, 0.9], [PED, CAR])              # listed in another order than the tracks
    feats = [rand(2, 4), rand(2, 4, seed=1)]
    ids, out = two_frames(dets, feats=feats)
    assert ids == {1: 0, 0: 1} and torch.equal(out["feats"], feats[1][out["det_index"]])
    f2 = [feats[0], feats[1].clone()]
    f2[1][0] += 1.0                                             # the pedestrian's feature only
    _, out2 = two_frames(dets, feats=f2)
    d = changed(out2["feats"], out["feats"]).any(1)
    assert d.tolist() == (out["det_index"] == 0).tolist()


# --------------------------------------------------------------------------- CRISPStack: agent features,
# positions, states, masks, BEV, map probabilities, command, ego state

CFG = CRISPConfig.preset("tiny", dim=C, bev_h=BEV_HW[0], bev_w=BEV_HW[1], pc_range=PC)


@pytest.fixture(scope="module")
def stack():
    torch.manual_seed(0)
    s = CRISPStack(CFG, CLASSES, DownstreamConfig(map_hw=MAP_HW)).eval()
    with torch.no_grad():                           # the planner's sensor correction starts at zero; a trained one is not
        s.plan.reg[-1].weight.normal_(0, 0.3)
    return s


def stack_inputs():
    xy = torch.tensor([[cell_centre(*CELLS[0]), cell_centre(*CELLS[1]), (0.0, 0.0)],
                       [cell_centre(10, 20), (3.0, 3.0), (0.0, 0.0)]])
    return {"bev": rand(2, C, *BEV_HW), "xy": xy, "state": agent_state(boxes_at(xy)), "mask": MASK.clone(),
            "command": torch.tensor([0, 2]), "ego_state": rand(2, 5, seed=3), "feat": rand(2, 3, C, seed=4)}


def run(stack, x):
    with torch.no_grad():
        h = stack.run_heads(x["bev"], x["xy"], x["state"], x["mask"], x["command"], x["ego_state"], feat=x["feat"])
    return {"map": h["map"], "traj": h["motion"]["traj"], "scores": h["motion"]["logits"], "occ": h["occ"],
            "plan": h["plan"]}


def stack_changes(stack, x, base):
    """Per output of the stack, (B,) for map and plan or (B, A) for the per-agent outputs: what changed."""
    out = run(stack, x)
    return {k: changed(v, base[k]).flatten(1 if k in ("map", "plan") else 2).any(-1) for k, v in out.items()}


def test_stack_occupancy_places_the_same_feature_at_each_agents_position(stack):
    """Teacher-forced heads on a BEV that is the same everywhere: both agents read the same feature, and
    the occupancy head (a pure position decoder) puts each one's masks at its own position."""
    model = copy.deepcopy(stack)
    position_decoder(model.occ)
    x = stack_inputs()
    x["bev"] = rand(1, C, 1, 1).expand(2, C, *BEV_HW).contiguous()
    with torch.no_grad():
        h = model.run_heads(x["bev"], x["xy"], x["state"], x["mask"], x["command"], x["ego_state"])
    assert torch.allclose(h["feat"][0, 0], h["feat"][0, 1])
    assert_masks_at(h["occ"][0, :2], CELLS)


def test_stack_each_input_reaches_only_the_heads_that_read_it(stack):
    x = stack_inputs()
    base = run(stack, x)
    agents = ("traj", "scores", "occ")
    # input edit -> the outputs that change (of sample 1 only). With the features given, the position xy only
    # places the occupancy masks: motion reads its (x, y) from the state; occupancy reads the motion queries
    # (UniAD's OccFormer), so whatever moves motion moves the masks too
    cases = {"state": (lambda x: x["state"][1, 0].add_(0.5), {"traj", "scores", "occ"}),
             "xy": (lambda x: x["xy"][1, 0].add_(1.6), {"occ"}),
             "feat": (lambda x: x["feat"][1, 0].add_(0.5), {"traj", "scores", "occ", "plan"}),
             "command": (lambda x: x["command"].__setitem__(1, 1), {"plan"}),
             "ego_state": (lambda x: x["ego_state"][1].add_(0.5), {"plan"}),
             "bev": (lambda x: x["bev"][1].add_(0.5), {"map", "traj", "scores", "occ", "plan"}),
             "mask": (lambda x: x["mask"].__setitem__((1, 0), False), {"traj", "scores", "occ", "plan"})}
    for name, (edit, outputs) in cases.items():
        x2 = {k: v.clone() for k, v in x.items()}
        edit(x2)
        d = stack_changes(stack, x2, base)
        for k, v in d.items():
            assert not v[0].any(), (name, k)                    # the other sample never
            assert bool(v[1].any()) == (k in outputs), (name, k)
            if k in agents and k in outputs and name in ("state", "xy", "feat"):
                assert v[1, 0], (name, k)                       # the changed agent itself
                # a position moves its own masks only (the agents interact in motion, not through xy)
                assert k != "occ" or name != "xy" or not v[1, 1:].any(), name
    # a padded agent's feature, position and state change no real agent's output
    x2 = {k: v.clone() for k, v in x.items()}
    x2["feat"][~MASK], x2["xy"][~MASK], x2["state"][~MASK] = 9.0, 5.0, -9.0
    d = stack_changes(stack, x2, base)
    assert not d["map"].any() and not d["plan"].any()
    for k in agents:
        assert not d[k][MASK].any(), k
    # nor does their number
    x2 = dict(x, **{k: more_slots(x[k], v) for k, v in (("feat", 9.0), ("xy", 5.0), ("state", -9.0), ("mask", False))})
    out = run(stack, x2)
    for k, v in out.items():
        torch.testing.assert_close(v[:, :3][MASK] if k in agents else v, base[k][MASK] if k in agents else base[k],
                                   rtol=1e-5, atol=1e-6, msg=k)


def test_stack_motion_reads_the_map_heads_probabilities(stack):
    """The map head's output reaches the motion head (as probabilities), and through its queries the
    occupancy masks, and nothing else."""
    model = copy.deepcopy(stack)
    x = stack_inputs()
    base = run(model, x)
    with torch.no_grad():
        model.map.out.bias[MAP_LAYERS.index("divider")] += 2.0
    d = stack_changes(model, x, base)
    assert d["map"].all() and d["scores"][MASK].all() and d["occ"][MASK].all() and not d["plan"].any()


# the stack's two entry points, loss (training) and infer (a scene frame by frame), on a given BEV

def on_bev(stack, bev):
    """A copy of the stack whose backbone returns `bev` whatever the batch, and whose occupancy head is the
    position decoder."""
    model = copy.deepcopy(stack)
    model.detector.crisp.backbone = lambda batch: bev
    position_decoder(model.occ)
    return model


def uniform_bev(B):
    return rand(1, C, 1, 1).expand(B, C, *BEV_HW).contiguous()


def loss_batch(xy):
    """A batch of B samples with GT vehicles (cars) at xy (B, K, 2): every target the joint loss reads."""
    B, K = xy.shape[:2]
    boxes = [boxes_at(xy[b:b + 1], seed=b)[0] for b in range(B)]
    g = torch.Generator().manual_seed(5)
    return {"boxes": boxes, "labels": [torch.full((K,), CAR) for _ in range(B)],
            "track_ids": [torch.arange(K) for _ in range(B)],
            "future_centres": [torch.randn(K, MOTION_STEPS, 2, generator=g) for _ in range(B)],
            "future_valid": [torch.ones(K, MOTION_STEPS, dtype=torch.bool) for _ in range(B)],
            "occ_boxes": [[b[:, :7].numpy()] * 7 for b in boxes], "occ_ids": [[np.arange(K)] * 7] * B,
            "occ_valid": torch.ones(B, 7, dtype=torch.bool),
            "map_masks": torch.rand(B, len(MAP_LAYERS), *MAP_HW, generator=g) < 0.2,
            "ego_future": torch.randn(B, 6, 2, generator=g), "ego_future_valid": torch.ones(B, 6, dtype=torch.bool),
            "command": torch.tensor([2] * B), "ego_state": torch.randn(B, 2, 5, generator=g)}


def test_stack_loss_places_occupancy_at_the_gt_boxes_and_plans_from_the_current_ego_state(stack):
    model = on_bev(stack, uniform_bev(2))
    xy = torch.tensor([[cell_centre(*CELLS[0]), cell_centre(*CELLS[1])], [cell_centre(*CELLS[1]), cell_centre(3, 3)]])
    batch = loss_batch(xy)
    seen = []
    model.occ.register_forward_hook(lambda mod, args, out: seen.append(out.detach()))
    with torch.no_grad():
        base = model.loss(batch)
    assert_masks_at(seen[0][0], CELLS)
    assert_masks_at(seen[0][1], [CELLS[1], (3, 3)])
    # the planner reads the current frame's ego state (the last input frame), not the history
    for t, plan_changes in ((-1, True), (0, False)):
        b2 = dict(batch, ego_state=batch["ego_state"].clone())
        b2["ego_state"][:, t] += 1.0
        with torch.no_grad():
            out = model.loss(b2)
        assert (out["plan"] != base["plan"]) == plan_changes, t
        assert all(torch.equal(out[k], base[k]) for k in ("det", "map", "motion", "occ")), t


class FixedTracker:
    """Stands in for track.Tracker: the same tracks (boxes (M, 9), ids, scores 1, cars) at every step."""

    def __init__(self, boxes, feats):
        self.boxes, self.feats = boxes, feats

    def step(self, dets, cur_to_prev, dt, feats=None, frame=None):
        M = len(self.boxes)
        return {"boxes": self.boxes, "scores": torch.ones(M), "labels": torch.full((M,), CAR),
                "track_ids": torch.arange(M) + 7, "feats": self.feats, "det_index": torch.arange(M)}


def test_stack_infer_places_occupancy_at_the_tracks_and_plans_from_ego_state_and_command(stack):
    bev = uniform_bev(1)
    model = on_bev(stack, bev)
    xy = torch.tensor([[cell_centre(*rc) for rc in CELLS]])
    feats = torch.zeros(2, C) + bev[0, :, 0, 0]                 # the tracks' carried features: equal
    tracker = FixedTracker(boxes_at(xy)[0], feats)
    batch = {"boxes": [torch.zeros(0, 9)], "command": torch.tensor([2]), "ego_state": rand(1, 2, 5, seed=6)}
    out = model.infer(batch, tracker, np.eye(4), 0.5)
    for k, (r, c) in enumerate(CELLS):                          # decoded instance ids 7, 8 at their tracks
        assert (out["occ"][:, r, c] == 7 + k).all()
        rows, cols = np.nonzero((out["occ"][0] == 7 + k).numpy())
        assert np.abs(rows - r).max() <= 3 and np.abs(cols - c).max() <= 3
    for key, edit, plan_changes in (("ego_state", lambda v: v[:, -1].add_(1.0), True),
                                    ("ego_state", lambda v: v[:, 0].add_(1.0), False),
                                    ("command", lambda v: v.fill_(0), True)):
        b2 = dict(batch, **{key: batch[key].clone()})
        edit(b2[key])
        out2 = model.infer(b2, tracker, np.eye(4), 0.5)
        assert (not torch.equal(out2["plan"], out["plan"])) == plan_changes, key
        assert torch.equal(out2["traj"], out["traj"]) and torch.equal(out2["occ"], out["occ"]), key
    # the heads read the features the tracks carry (not the BEV at the box again)
    out3 = model.infer(batch, FixedTracker(tracker.boxes, feats + rand(2, C, seed=7)), np.eye(4), 0.5)
    assert not torch.equal(out3["traj"], out["traj"]) and not torch.equal(out3["plan"], out["plan"])


def test_occ_head_per_frame_positions_move_their_frame_only():
    """agent_pos (B, A, 2) is the same position in every frame; a position given per frame moves that frame's
    mask of that agent and nothing else (frame_pos random here: it starts at zero)."""
    torch.manual_seed(1)
    head = OccHead(C, MAP_HW, hidden=8, motion_dim=6).eval()
    with torch.no_grad():
        head.frame_pos.weight.normal_()
    feat, bev, mq = rand(2, 3, C), rand(2, C, *BEV_HW, seed=1), rand(2, 3, 4, 6, seed=3)
    pos = grid_pos(rand(2, 3, 2, seed=2) * 5, PC)
    per_frame = pos[:, :, None].expand(2, 3, OCC_FRAMES, 2).clone()
    base = head(feat, bev, per_frame, mq)
    assert torch.equal(head(feat, bev, pos, mq), base)
    per_frame[1, 2, 3] += 0.2
    d = changed(head(feat, bev, per_frame, mq), base)
    want = torch.zeros(2, 3, OCC_FRAMES, dtype=torch.bool)
    want[1, 2, 3] = True
    assert torch.equal(d.flatten(3).any(-1), want)
    with pytest.raises(ValueError, match="agent_pos"):
        head(feat, bev, per_frame[:, :, :2], mq)
