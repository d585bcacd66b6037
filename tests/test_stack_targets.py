"""The joint step's sample-only targets (detection heat maps and regression rows, the GT agents' occupancy
masks) are built once per sample by pools.TrainCollate and give the step what building them in the step gives,
bit for bit: the same targets as the batched construction, the same loss terms and gradients, whatever the
batch, and rebuilt when what they depend on changes."""
from dataclasses import replace

import pytest
import torch

from crisp import CRISPConfig
from data import SyntheticScenes
from e2e import CRISPStack, DownstreamConfig, pad_agents
from finetune import detector_collate
from heads.detect import concat_targets, detection_targets
from heads.occupancy import OCC_FRAMES, agent_masks
from pools import TrainCollate, scene_config, to_device
from road_users import CLASSES

PER_BOX = ("boxes", "labels", "attributes", "track_ids", "future_centres", "future_valid")


@pytest.fixture(scope="module")
def rendered():
    cfg = replace(CRISPConfig.preset("tiny"), layers=1)         # one BEV layer: the heads' targets are the subject
    ds = SyntheticScenes(scene_config(cfg, DownstreamConfig().map_hw), seed=0, n_scenes=2)
    return cfg, [ds[0], ds[1]]


def first_agents(s, k):
    """The sample with only its first k GT agents (k = 0: none)."""
    return {**s, **{f: s[f][:k] for f in PER_BOX}}


@pytest.fixture
def samples(rendered):
    """Fresh sample dicts (TrainCollate writes its targets into them): 12, 3, 0 and 10 GT agents."""
    cfg, (a, b) = rendered
    out = [dict(a), first_agents(a, 3), first_agents(b, 0), dict(b)]
    assert [len(s["boxes"]) for s in out] == [12, 3, 0, 10]
    return cfg, out


def step(model, batch, seed=0):
    """One joint step's loss terms and gradients (dropout drawn from seed)."""
    model.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    out = model.loss(batch)
    out["loss"].backward()
    return {k: v.detach() for k, v in out.items()}, {k: p.grad.clone() for k, p in model.named_parameters()
                                                      if p.grad is not None}


def assert_same_step(a, b):
    (ta, ga), (tb, gb) = a, b
    assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta), \
        {k: (float(ta[k]), float(tb[k])) for k in ta}
    assert ga.keys() == gb.keys() and len(ga) > 100
    assert all(torch.equal(ga[k], gb[k]) for k in ga), [k for k in ga if not torch.equal(ga[k], gb[k])][:5]


def stack(cfg, dc=DownstreamConfig()):
    torch.manual_seed(0)
    return CRISPStack(cfg, CLASSES, dc).train()


def test_per_sample_targets_equal_the_batched_construction(samples):
    """concat_targets of each sample's detection_targets = detection_targets of the whole batch (padded to its
    largest object count), and the per-sample occupancy masks padded into (B, A, F, Hm, Wm) = each sample's
    agent_masks at the padded track ids, as the step builds them for the batch; a sample without agents has
    none."""
    cfg, ss = samples
    model = stack(cfg)
    batch = detector_collate(ss)
    per = [model.sample_targets(s) for s in ss]
    whole = detection_targets(batch["boxes"], batch["labels"], cfg.pc_range, (cfg.bev_h, cfg.bev_w), len(CLASSES),
                              attributes=batch["attributes"])
    det = concat_targets([t["det"] for t in per])
    assert det.keys() == whole.keys() and whole["ind"].shape == (4, 12)
    assert all(torch.equal(det[k], whole[k]) and det[k].dtype == whole[k].dtype for k in whole)
    assert (whole["attr"][1, 3:] == -1).all() and whole["heatmap"][2].eq(0).all() and whole["heatmap"][1].max() == 1
    # the batched occupancy targets: every sample's GT agents at their padded ids
    ids, mask = pad_agents(batch["track_ids"], ())
    want = torch.zeros((4, 12, OCC_FRAMES, *model.dc.map_hw), dtype=torch.bool)
    for b in range(4):
        a = int(mask[b].sum())
        if a:
            want[b, :a] = torch.as_tensor(agent_masks(batch["occ_boxes"][b][:OCC_FRAMES],
                                                      batch["occ_ids"][b][:OCC_FRAMES], ids[b, :a], cfg.pc_range,
                                                      model.dc.map_hw))
    got = torch.zeros_like(want)
    for b, t in enumerate(per):
        assert t["occ"].dtype == torch.bool and t["occ"].shape == (len(ss[b]["boxes"]), OCC_FRAMES, *model.dc.map_hw)
        got[b, :len(t["occ"])] = t["occ"]
    assert torch.equal(got, want) and want[0].any() and not want[2].any()


def test_cached_targets_give_the_same_step_bit_for_bit(samples, one_thread):
    """TrainCollate(stack, detector_collate): the batch carries each sample's targets (the step uses them, not
    a rebuilt copy) and no LiDAR; loss terms and gradients equal those of the plain detector_collate batch."""
    cfg, ss = samples
    model = stack(cfg)
    plain = step(model, detector_collate(ss))
    batch = TrainCollate(model, detector_collate)(ss)
    assert batch["target_key"] == model.target_key() and all(s["_target_key"] == model.target_key() for s in ss)
    assert model.batch_targets(batch) is batch["targets"]
    assert not {"lidar_points", "lidar_origin", "fut_cur_to_prev"} & batch.keys()
    assert all("lidar_points" in s for s in ss)                  # dropped from the batch, not the sample
    assert_same_step(step(model, batch), plain)


def test_a_cached_sample_in_a_later_batch_gives_the_same_step(samples, one_thread):
    """Samples cached in one batch, drawn again in other positions (one of them twice, as batch_indices may
    draw it) beside a sample not seen before: the same step as building every target in it."""
    cfg, ss = samples
    model = stack(cfg)
    collate = TrainCollate(model, detector_collate)
    collate(ss[:3])
    kept = [s["_targets"] for s in ss[:3]]
    later = [ss[2], ss[3], ss[0], ss[2]]
    batch = collate(later)
    assert all(s["_targets"] is t for s, t in zip(ss[:3], kept))  # not rebuilt
    assert_same_step(step(model, batch, seed=1), step(model, detector_collate(later), seed=1))


def test_targets_are_rebuilt_when_their_key_changes(samples, one_thread):
    """Another pc_range or occupancy grid: another target_key, so the samples' cached targets are rebuilt for
    it (and a batch built for one stack is not read by the other); the step equals the plain one."""
    cfg, ss = samples
    model = stack(cfg)
    TrainCollate(model, detector_collate)(ss)
    old = [s["_targets"] for s in ss]
    coarse = stack(cfg, DownstreamConfig(map_hw=(32, 32)))
    moved = stack(replace(cfg, pc_range=[-24.0, -25.6, -2.0, 24.0, 25.6, 4.0]))
    for other in (coarse, moved):
        assert other.target_key() != model.target_key()
        batch = TrainCollate(other, detector_collate)(ss)
        assert model.batch_targets(batch) is not batch["targets"]  # built for the other stack: not read
        assert all(s["_target_key"] == other.target_key() and s["_targets"] is not t for s, t in zip(ss, old))
        assert batch["targets"][0]["occ"].shape[-2:] == other.dc.map_hw
        fresh = [other.sample_targets(s) for s in ss]
        assert all(torch.equal(t["occ"], f["occ"]) and all(torch.equal(t["det"][k], f["det"][k]) for k in f["det"])
                   for t, f in zip(batch["targets"], fresh))
    assert not torch.equal(ss[0]["_targets"]["det"]["ind"], old[0]["det"]["ind"])   # pc_range moved the cells
    assert_same_step(step(moved, batch), step(moved, detector_collate(ss)))


def test_to_device_moves_the_nested_targets():
    """Per-sample targets are lists of dicts and tuples of tensors: every tensor goes to the device."""
    batch = {"targets": [{"det": {"heatmap": torch.zeros(1, 2)}, "occ": torch.zeros(0, 3, dtype=torch.bool)},
                         ([torch.ones(2, 3)], None)], "img_shape": (48, 96), "boxes": [torch.zeros(0, 9)]}
    moved = to_device(batch, "meta")
    assert moved["targets"][0]["det"]["heatmap"].is_meta and moved["targets"][0]["occ"].is_meta
    assert moved["targets"][1][0][0].is_meta and moved["targets"][1][1] is None
    assert type(moved["targets"][1]) is tuple and moved["img_shape"] == (48, 96) and moved["boxes"][0].is_meta
