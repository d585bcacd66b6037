"""The driving stack (e2e.py) and its script (downstream.py): the joint loss reaches every head, a scene runs
in time order through detection, tracking and the heads, the metric wiring gives the identities an oracle
implies, paired differences of identical rows are exactly zero, and the command writes its results."""
import json
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

import downstream
from crisp import CRISPConfig
from data import CLASSES, SyntheticScenes
from e2e import CRISPStack, DownstreamConfig, pad_agents
from finetune import detector_collate
from heads.occupancy import instance_map
from train import scene_config

HW = (40, 48)                                       # non-square dense grid, 1.28 x 1.07 m cells


@pytest.fixture(scope="module")
def scene():
    """One synthetic scene of 6 keyframes with every downstream target: its 4 samples in time order."""
    cfg = CRISPConfig.preset("tiny")
    sc = replace(scene_config(cfg), map_hw=HW, n_future=1, n_keyframes=6)
    ds = SyntheticScenes(sc, seed=3, n_scenes=2, stride=1)
    return cfg, [[ds[i] for i in ds.scene_samples(s)] for s in range(2)]


def test_pad_agents_pads_and_masks():
    rows = [torch.ones(2, 3), torch.zeros(0, 3), torch.full((1, 3), 2.0)]
    out, mask = pad_agents(rows, (3,))
    assert out.shape == (3, 2, 3) and mask.tolist() == [[True, True], [False, False], [True, False]]
    assert out[2, 0].tolist() == [2.0] * 3 and out[1].abs().sum() == 0
    out, mask = pad_agents([torch.zeros(0, 9)] * 2, (9,))   # no agent anywhere: one padded slot
    assert out.shape == (2, 1, 9) and not mask.any()


def test_stack_loss_is_finite_and_reaches_every_head(scene, one_thread):
    cfg, scenes = scene
    torch.manual_seed(0)
    model = CRISPStack(cfg, CLASSES, DownstreamConfig(map_hw=HW))
    batch = detector_collate([scenes[0][0], scenes[1][2]])
    out = model.loss(batch)
    assert set(out) == {"det", "map", "motion", "occ", "plan", "loss"}
    assert all(torch.isfinite(v) for v in out.values())
    out["loss"].backward()
    for name in ("detector.head", "detector.crisp.encoder", "map", "motion", "occ", "plan"):
        g = [p.grad.abs().sum() for n, p in model.named_parameters() if n.startswith(name) and p.grad is not None]
        assert g and sum(g) > 0, name


def test_a_scene_runs_in_time_order_with_stable_ids(scene, one_thread):
    """Untrained weights, low score threshold: the tracker's ids persist across frames, every record holds
    the metric inputs, and a frame out of order is refused."""
    cfg, scenes = scene
    torch.manual_seed(0)
    model = CRISPStack(cfg, CLASSES, DownstreamConfig(map_hw=HW, score_thresh=0.0, new_score=0.0,
                                                                miss_score=0.0))
    recs = downstream.run_scenes(model, scenes[0], [list(range(len(scenes[0])))], 0.5)
    assert len(recs) == 1 and len(recs[0]) == len(scenes[0])
    ids = [set(r["track"][0]["track_ids"].tolist()) for r in recs[0]]
    assert all(len(i) for i in ids) and ids[0] & ids[1]          # tracks go on from frame to frame
    m = downstream.metrics_on(recs)
    assert set(m) == {c[1] for c in downstream.COLUMNS}
    assert all(v is None or np.isfinite(v) for v in m.values())
    with pytest.raises(ValueError, match="order"):
        downstream.run_scenes(model, scenes[0], [[1, 0]], 0.5)


def oracle_output(s, hw, pc_range):
    """What a perfect stack would output on sample s: GT boxes (score 1) as detections and tracks, the GT
    futures as the one mode, the GT map, the GT occupancy and the GT plan."""
    K = len(s["boxes"])
    tracks = {"boxes": s["boxes"], "scores": torch.ones(K), "labels": s["labels"], "track_ids": s["track_ids"]}
    fut = torch.where(s["future_valid"][..., None], s["future_centres"], s["boxes"][:, None, :2])
    return {"dets": {"boxes": s["boxes"], "scores": torch.ones(K), "labels": s["labels"],
                     "attributes": s["attributes"]},
            "tracks": tracks, "map": s["map_masks"][:4], "traj": fut[:, None], "mode_scores": torch.ones(K, 1),
            "occ": torch.as_tensor(instance_map(s["occ_boxes"][:5], s["occ_ids"][:5], pc_range, hw)),
            "plan": s["ego_future"], "ego_plan": s["ego_future"]}


def test_oracle_records_give_the_identities_of_every_metric(scene):
    """GT in, GT out: AMOTA 100 and AMOTP 0, map IoU 100 wherever a class occurs, minADE / minFDE / MR 0,
    occupancy IoU and VPQ 100 (the frames that have all 5), L2 0 and no collision; and the paired
    difference of two identical rows is exactly 0 with a zero-width interval, not resolved."""
    cfg, scenes = scene
    pr = cfg.pc_range
    recs = [[downstream.frame_record(oracle_output(s, HW, pr), s, pr, HW, 0.5, CLASSES) for s in sc] for sc in scenes]
    m = downstream.metrics_on(recs)
    assert m["AMOTA"] == pytest.approx(100, abs=1e-6) and m["AMOTP"] == pytest.approx(0, abs=1e-6)
    assert m["Recall"] == pytest.approx(1)
    for k in ("lanes", "drivable"):
        assert m[k] == pytest.approx(100)
    assert m["minADE"] == pytest.approx(0, abs=1e-6) and m["MR"] == 0
    assert m["IoU-f"] == pytest.approx(100) and m["VPQ-f"] == pytest.approx(100)
    assert all(m[k] == 0 for k in ("L2@1s", "L2@3s", "Col@1s", "Col avg"))
    b = downstream.baselines_on(recs, "uniad")
    assert b["ego-MLP L2 avg"] == 0
    rows = ["a", "b"]
    records = {(r, s): recs for r in rows for s in (0, 1)}
    summ = downstream.summarise(records, rows, [0, 1], 8, "uniad", log=lambda *_: None)
    e = summ["b"]["diff"]["a"]["AMOTA"]
    assert e["mean"] == 0 and e["lo"] == 0 and e["hi"] == 0 and not e["resolved"]


def test_command_writes_results_and_figure(tmp_path, one_thread):
    out = downstream.main(["--tiny", "--steps", "2", "--warmup", "1", "--batch_size", "2", "--train_scenes", "2",
                           "--val_scenes", "1", "--seeds", "1", "--det_boot", "4", "--out_dir", str(tmp_path)])
    with open(tmp_path / "downstream.json") as f:
        res = json.load(f)
    assert res["commit"] and res["val_scenes"] == 1 and list(res["rows"]) == ["scratch"]
    assert len(res["per_scene"]["scratch s0"]) == 1 and set(res["per_scene"]["scratch s0"][0]) == set(out["rows"]["scratch"]["mean_std"])
    assert os.path.getsize(tmp_path / "downstream.png") > 10_000
    # --eval_only on the saved stack: the same held-out scenes give the same numbers
    ev = downstream.main(["--tiny", "--eval_only", "--init", str(tmp_path / "ckpt_stack.pt"), "--val_scenes", "1",
                          "--out_dir", str(tmp_path / "eval")])
    same = out["rows"]["scratch"]["per_seed"][0]
    assert ev["metrics"].keys() == same.keys()
    assert all(ev["metrics"][k] == pytest.approx(same[k], abs=1e-6) for k in same if same[k] is not None)
    with pytest.raises(SystemExit, match="stack checkpoint"):
        downstream.main(["--tiny", "--eval_only", "--init", str(tmp_path / "downstream.json"), "--out_dir",
                         str(tmp_path / "eval2")])
    with pytest.raises(SystemExit, match="--plan_metric"):
        downstream.main(["--tiny", "--plan_metric", "l1", "--out_dir", str(tmp_path / "x")])
