"""The driving stack (e2e.py), its evaluation (stack_eval.py) and its script (downstream.py): the joint loss
reaches every head, a scene runs in time order through detection, tracking and the heads, the metric wiring
gives the identities an oracle implies, paired differences of identical rows are exactly zero, and the command
writes its results."""
import json
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

import downstream
import stack_eval
from crisp import CRISPConfig
from data import SyntheticScenes
from e2e import CRISPStack, DownstreamConfig, pad_agents
from finetune import detector_collate
from heads.occupancy import instance_map
from pools import scene_config
from road_users import CLASSES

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
    m = stack_eval.metrics_on(recs)
    assert set(m) == {c[1] for c in stack_eval.COLUMNS}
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
    recs = [[stack_eval.frame_record(oracle_output(s, HW, pr), s, pr, HW, 0.5, CLASSES) for s in sc] for sc in scenes]
    m = stack_eval.metrics_on(recs)
    assert m["AMOTA"] == pytest.approx(100, abs=1e-6) and m["AMOTP"] == pytest.approx(0, abs=1e-6)
    assert m["Recall"] == pytest.approx(1)
    for k in ("lanes", "drivable"):
        assert m[k] == pytest.approx(100)
    assert m["minADE"] == pytest.approx(0, abs=1e-6) and m["MR"] == 0
    assert m["IoU-f"] == pytest.approx(100) and m["VPQ-f"] == pytest.approx(100)
    assert all(m[k] == 0 for k in ("L2@1s", "L2@3s", "Col@1s", "Col avg"))
    b = stack_eval.baselines_on(recs, "uniad")
    assert b["ego-MLP L2 avg"] == 0
    rows = ["a", "b"]
    records = {(r, s): recs for r in rows for s in (0, 1)}
    summ = stack_eval.summarise(records, rows, [0, 1], 8, "uniad", log=lambda *_: None)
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


# --------------------------------------------------------------------------- the table's baselines and tests

def test_map_prior_is_the_per_cell_frequency_decoded_at_half():
    """map_prior against a loop over cells in float64 (non-square grid, 5 rasters, a cell at exactly 1/2
    stays off: a prediction is sigmoid > 0.5); map_prior_metrics against IoU counted cell by cell."""
    g = torch.Generator().manual_seed(0)
    train = torch.rand(5, 5, 6, 7, generator=g) < torch.linspace(0.1, 0.9, 7)
    train[:4, 0, 0, 0], train[4:, 0, 0, 0] = torch.tensor([True, True, False, False]), True   # 3/5 on
    train[:, 1, 0, 0] = torch.tensor([True, True, False, False, False])                      # 2/5 on
    prior = stack_eval.map_prior(train)
    want = np.zeros((4, 6, 7), bool)
    for c in range(4):
        for i in range(6):
            for j in range(7):
                want[c, i, j] = sum(float(train[n, c, i, j]) for n in range(5)) / 5.0 > 0.5
    assert prior.shape == (4, 6, 7) and (prior.numpy() == want).all() and prior[0, 0, 0] and not prior[1, 0, 0]
    val = torch.rand(3, 5, 6, 7, generator=g) < 0.4
    m = stack_eval.map_prior_metrics(prior, val)
    for k, c in (("drivable", 0), ("divider", 1), ("crossing", 2)):
        inter = sum(int(want[c, i, j] and val[n, c, i, j]) for n in range(3) for i in range(6) for j in range(7))
        union = sum(int(want[c, i, j] or val[n, c, i, j]) for n in range(3) for i in range(6) for j in range(7))
        assert m[f"map prior {k}"] == pytest.approx(100 * inter / union)
    with pytest.raises(ValueError, match="training rasters"):
        stack_eval.map_prior(torch.zeros(0, 4, 6, 7, dtype=torch.bool))


def test_head_checks_per_seed():
    per_seed = [{"L2 avg": 0.8, "IoU-n": 40.0, "VPQ-n": 30.0, "minADE": 1.0, "crossing": 2.0, "lanes": 50.0,
                 "divider": 40.0},
                {"L2 avg": 1.2, "IoU-n": 41.0, "VPQ-n": 33.4, "minADE": 1.0, "crossing": 0.5, "lanes": 50.0,
                 "divider": None}]
    base = [{"ego-MLP L2 avg": 1.0, "CV IoU-n": 41.0, "CV VPQ-n": 33.4, "CV minADE": 1.0, "map prior lanes": 45.0,
             "map prior divider": 41.0}] * 2
    got = {c["column"]: c for c in stack_eval.head_checks(per_seed, base)}
    assert got["L2 avg"]["holds"] == [True, False] and not got["L2 avg"]["passed"]
    assert got["IoU-n"]["holds"] == [False, True] and got["VPQ-n"]["holds"] == [False, True]   # ties hold (>=)
    assert got["minADE"]["holds"] == [False, False]                                           # ties fail (<)
    assert got["crossing"]["holds"] == [True, False] and got["crossing"]["baseline"] == [stack_eval.CROSSING_FLOOR] * 2
    assert got["lanes"]["passed"] and got["divider"]["holds"] == [False, False]              # absent never holds


def test_paired_entry_and_holm_over_the_primaries():
    """paired_entry against the seed-and-scene t interval written out (float64), the bootstrap over drawn
    seeds; stats.holm_resolve with the table's PRIMARY: Holm over the primary columns of every step, the others
    exploratory."""
    from stats import t_quantile
    rng = np.random.default_rng(1)
    d_full, d_res = np.array([1.0, 1.6, 0.7]), rng.normal(1.0, 0.4, (50, 3))
    drawn = [rng.integers(0, 3, 3) for _ in range(50)]
    e = stack_eval.paired_entry(d_full, d_res, drawn, 8)
    half = np.hypot(t_quantile(0.975, 2) * np.sqrt(d_full.var(ddof=1) / 3),
                    t_quantile(0.975, 7) * np.sqrt(d_res.mean(1).var(ddof=1)))
    assert e["mean"] == pytest.approx(d_full.mean()) and e["lo"] == pytest.approx(d_full.mean() - half)
    assert e["hi"] == pytest.approx(d_full.mean() + half) and e["role"] == "exploratory" and not e["resolved"]
    boot = sorted(d_res[n, si].mean() for n, si in enumerate(drawn))
    assert boot[0] <= e["bootstrap"][0] < e["bootstrap"][1] <= boot[-1]
    steps = [{"mAP": {"p": 0.001}, "NDS": {"p": 0.0001}, "AMOTA": {"p": 0.04}},
             {"mAP": {"p": 0.02}, "L2 avg": {"p": None}, "lanes": None}]
    for d in steps:
        for v in d.values():
            if v:
                v.update(role="exploratory", resolved=False)
    from stats import holm_resolve
    assert holm_resolve(steps, stack_eval.PRIMARY) == 3     # the tests made: L2 avg's p is None
    assert steps[0]["NDS"]["role"] == "exploratory" and not steps[0]["NDS"]["resolved"]
    # Holm over the three p-values made (None is not counted): 0.001 x 3, 0.02 x 2, 0.04 x 1
    assert steps[0]["mAP"]["p_holm"] == pytest.approx(0.003) and steps[0]["mAP"]["resolved"]
    assert steps[1]["mAP"]["p_holm"] == pytest.approx(0.04) and steps[1]["mAP"]["resolved"]
    assert steps[0]["AMOTA"]["p_holm"] == pytest.approx(0.04) and steps[0]["AMOTA"]["resolved"]
    assert steps[1]["L2 avg"]["p_holm"] is None and not steps[1]["L2 avg"]["resolved"]


def test_table_rows_are_the_papers_four():
    """Modality x pretraining, each pretraining step at one modality, the paper's value for every row."""
    from train import CAMERA_ONLY
    assert [downstream.ROWS[r][1] == CAMERA_ONLY for r in downstream.ROWS] == [True, True, False, False]
    assert [downstream.ROWS[r][0] is None for r in downstream.ROWS] == [True, False, True, False]
    for a, b in downstream.PRETRAINING_STEPS:
        assert downstream.ROWS[a][1] == downstream.ROWS[b][1] and downstream.ROWS[a][0] is None
    assert all(len(v) == len(downstream.ROWS) for v in downstream.PAPER.values())
    assert set(stack_eval.PRIMARY) <= set(downstream.PAPER) and len({c[0] for c in stack_eval.COLUMNS
                                                                     if c[1] in stack_eval.PRIMARY}) == 6
