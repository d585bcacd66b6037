"""Tests of the ablation tables (ablate.py): every row builds the switches it claims, the detection
intervals and Holm over the primary columns behave as their definitions say, history slicing, one whole
table on a very small config (JSON with every row and per-seed numbers, rows cached), and train.py's
multi-seed headline (--seeds). The statistics themselves are tested in test_stats.py."""
import json
import math
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

import ablate
import finetune
import rows
import sources
import train
from ablate import TABLES, with_history
from crisp import CRISP, CRISPConfig
from data import SyntheticScenes, collate
from pools import scene_config
from stats import holm_resolve

SMALL = dict(bev_h=8, bev_w=10, dim=16, heads=2, layers=2, ffn_dim=32, mig_groups=4, radar_pfn_dim=8,
             img_h=16, img_w=32, occ_bins=4, n_future=1, w_tau=[1.0, 1.0], n_future_eval=2)


def strict_json(path):
    """json.load refusing NaN / Infinity tokens, which are not JSON."""
    with open(path) as f:
        return json.load(f, parse_constant=lambda c: pytest.fail(f"{path}: non-JSON number {c}"))


def built(**switches):
    return CRISP(CRISPConfig.preset("tiny", **{**SMALL, **switches}))


def module_names(model):
    return {n.split(".")[-1] for n, _ in model.named_modules()}


def layer_flags(model):
    """What each encoder layer contains, read off the built modules."""
    out = []
    for layer in model.encoder.layers:
        mig = getattr(layer, "mig", None)
        out.append({"radar_gate": hasattr(layer.tsa, "radar_gate"),
                    "temporal_gate": hasattr(layer.tsa, "temporal_gate_mlp"),
                    "rca": hasattr(layer, "rca"), "latent": getattr(layer, "latent", None) is not None,
                    "mig_group_gates": mig is not None and hasattr(mig, "phi"),
                    "mig_scalar": mig is not None and hasattr(mig, "scalar_logits"),
                    "fusion": None if mig is None else mig.fusion})
    return out


def radar_flags(model):
    enc = model.radar_encoder
    return None if enc is None else {"ego_mlp": hasattr(enc, "ego_mlp"), "calibrator": hasattr(enc, "psi")}


def test_every_row_builds_the_switches_it_claims():
    rows = {(t, r): built(**sw) for t, tab in TABLES.items() for r, sw in tab.items()
            if "history" not in sw}
    comp = [rows["component", r] for r in TABLES["component"]]
    # ViDAR: camera only (no radar encoder, no radar gate, no RCA), standard TSA, latent rendering in one layer
    assert radar_flags(comp[0]) is None
    assert not any(f["radar_gate"] or f["temporal_gate"] or f["rca"] for f in layer_flags(comp[0]))
    assert sum(f["latent"] for f in layer_flags(comp[0])) == 1
    # + radar-enhanced TSA: radar gate and temporal gate, still latent rendering, PointPillars encoder
    assert all(f["radar_gate"] and f["temporal_gate"] and not f["rca"] for f in layer_flags(comp[1]))
    assert sum(f["latent"] for f in layer_flags(comp[1])) == 1
    assert radar_flags(comp[1]) == {"ego_mlp": False, "calibrator": False}
    # + multimodal rendering: RCA + MIG with per-group gates, no latent rendering; still PointPillars
    assert all(f["rca"] and f["mig_group_gates"] and not f["latent"] for f in layer_flags(comp[2]))
    assert radar_flags(comp[2]) == {"ego_mlp": False, "calibrator": False}
    # + enhanced radar encoder = full CRISP
    assert radar_flags(comp[3]) == {"ego_mlp": True, "calibrator": True}
    enc = [radar_flags(rows["radar_encoder", r]) for r in TABLES["radar_encoder"]]
    assert enc == [{"ego_mlp": False, "calibrator": False}, {"ego_mlp": True, "calibrator": False},
                   {"ego_mlp": True, "calibrator": True}]
    tsa = [layer_flags(rows["tsa", r])[0] for r in TABLES["tsa"]]
    assert [(f["radar_gate"], f["temporal_gate"]) for f in tsa] == [(False, False), (True, False), (True, True)]
    ren = [layer_flags(rows["rendering", r])[0] for r in TABLES["rendering"]]
    assert [(f["fusion"], f["mig_group_gates"], f["mig_scalar"]) for f in ren] == \
        [("scalar", False, True), ("full", True, False), ("innovation", True, False)]
    # the rows that are full CRISP really are: same parameter names as the default config
    full = set(dict(built().named_parameters()))
    for t in ("radar_encoder", "tsa", "rendering"):
        assert set(dict(rows[t, list(TABLES[t])[-1]].named_parameters())) == full
    assert set(dict(comp[3].named_parameters())) == full


def test_history_rows_and_slicing():
    assert [sw["history"] for sw in TABLES["history"].values()] == [0, 2, 6]
    cfg = CRISPConfig.preset("tiny", **{**SMALL, "history": 2})
    s = SyntheticScenes(scene_config(cfg), 3, 1)[0]
    for h in (0, 1, 2):
        v = with_history(s, h)
        assert v["images"].shape[0] == h + 1 and len(v["radar"]) == h + 1
        assert torch.equal(v["hist_cur_to_prev"][0], torch.eye(4))
        assert torch.equal(v["hist_cur_to_prev"][1:], s["hist_cur_to_prev"][3 - h:])
        assert torch.equal(v["images"], s["images"][2 - h:]) and torch.equal(v["ego_state"], s["ego_state"][2 - h:])
        assert v["lidar_points"] is s["lidar_points"] and torch.equal(v["fut_cur_to_prev"], s["fut_cur_to_prev"])
        model = built(history=h)
        model.eval()
        with torch.no_grad():
            assert model.backbone(collate([v])).shape == (1, 16, 8, 10)
    with pytest.raises(ValueError, match="0 <= h < 3"):
        with_history(s, 3)


def table_args(argv):
    return ablate.parse_args(argv)


def test_each_script_has_its_budget_and_its_flags():
    _, _, tc = table_args(["--tiny", "--table", "tsa"])
    assert (tc.table, tc.seeds, tc.run.steps, tc.det_steps, tc.data.train_scenes, tc.run.lr) == \
        ("tsa", 3, 100, 40, 120, 6e-3)
    assert tc.det_boot == 2000 and table_args(["--paper", "--table", "tsa"])[2].seeds == 3
    _, _, tc = table_args(["--tiny", "--table", "component", "--steps", "7"])
    assert (tc.table, tc.run.steps) == ("component", 7)
    _, _, tc = table_args(["--ablation", "--table", "history"])
    assert (tc.pre.pretrain_interval, tc.det.detect_interval, tc.data.data) == (8, 4, "nuscenes")
    # the rows' detection label fraction: 1/4 of the pool's scenes at tiny; all of every 4th sample at scale
    assert tc.det.label_fraction == 1.0 and table_args(["--tiny", "--table", "tsa"])[2].det.label_fraction == 0.25
    assert table_args(["--tiny", "--table", "tsa", "--label_fraction", "0.5"])[2].det.label_fraction == 0.5
    _, _, tc = train.parse_args(["--tiny"])               # the quick start's own budget, one training seed
    assert (tc.run.steps, tc.run.batch_size, tc.run.lr, tc.seeds) == (120, 2, 6e-3, 1)
    assert train.parse_args(["--tiny", "--seeds", "3"])[2].seeds == 3     # train.py and ablate.py read --seeds
    _, _, tc = train.parse_args(["--tiny", "--steps", "9", "--lr", "1e-3"])
    assert (tc.run.steps, tc.run.batch_size, tc.run.lr) == (9, 2, 1e-3)
    tc = table_args(["--tiny", "--table", "tsa"])[2]
    assert tc.run.batch_size == 4 and (tc.run.steps, tc.run.lr) == (100, 6e-3)
    tc = finetune.parse_args(["--tiny"])[2]               # RunConfig's own budget
    assert (tc.run.batch_size, tc.run.steps, tc.run.lr) == (4, 200, 1e-3)
    # a flag the program does not read is refused, by name
    with pytest.raises(SystemExit, match=r"^train.py does not use --table \("):
        train.parse_args(["--tiny", "--table", "tsa"])
    with pytest.raises(SystemExit, match=r"^ablate.py does not use --label_efficiency \("):
        table_args(["--tiny", "--label_efficiency", "true"])
    with pytest.raises(SystemExit, match=r"^finetune.py does not use --seeds \("):
        finetune.parse_args(["--tiny", "--seeds", "2"])


def test_one_small_table_end_to_end(tmp_path, monkeypatch):
    """Two rows x two seeds at 1 step each: the JSON holds every row with per-seed numbers, the rows'
    differences have both intervals, the primary columns are resolved by Holm and the others labelled
    exploratory, mAVE_zero stands beside mAVE, and a second table reuses the row it shares with the first."""
    monkeypatch.setitem(TABLES, "tiny_a", {"PointPillars": dict(ego_aware=False, calibrate=False),
                                                    "+ ego": dict(calibrate=False)})
    monkeypatch.setitem(TABLES, "tiny_b", {"+ ego": dict(calibrate=False)})
    flags = ["--tiny", "--steps", "1", "--det_steps", "1", "--warmup", "1", "--train_scenes", "4", "--val_scenes",
             "2", "--seeds", "2", "--out_dir", str(tmp_path), "--log_every", "100", "--det_boot", "40"]
    flags += [x for k, v in SMALL.items() if k != "w_tau" for x in (f"--{k}", str(v))] + ["--w_tau", "1,1"]
    ablate.main(flags + ["--table", "tiny_a"])
    out = strict_json(tmp_path / "ablation_tiny_a.json")
    for row in (tmp_path / "rows").iterdir():                          # the row cache is strict JSON too
        strict_json(row / "row.json")
    assert list(out["rows"]) == ["PointPillars", "+ ego"] and out["seeds"] == [0, 1]
    for r in out["rows"].values():
        assert [p["seed"] for p in r["seeds"]] == [0, 1]
        for p in r["seeds"]:
            assert len(p["cd_per_scene"]) == 2 and all(len(v) == 2 for v in p["cd_per_scene"])
            assert all(np.isfinite(p[k]) for k in ("mAP", "NDS", "mAVE", "mAVE_zero")) and p["labelled_scenes"] == 1
        assert set(r["mean_std"]) == {"CD@1s", "AEE@1s", "mAP", "NDS", "mAVE", "mAVE_zero"}
    d = out["rows"]["+ ego"]["diff_vs_previous"]
    assert set(d) == {"CD@1s", "AEE@1s", "mAP", "NDS", "mAVE"} and out["primary"] == ["CD@1s", "mAP"]
    for k, e in d.items():
        assert e["lo"] <= e["mean"] <= e["hi"] and e["bootstrap"][0] <= e["bootstrap"][1] and 0 <= e["p"] <= 1
        assert e["role"] == ("primary" if k in ("CD@1s", "mAP") else "exploratory")
        assert ("resolved" in e) == (e["role"] == "primary")
    log = open(tmp_path / "log.txt").read()
    assert "AEE@1s (expl.)" in log and "mAVE_zero" in log and "over the table's 2 primary tests" in log
    n_rows = len(os.listdir(tmp_path / "rows"))
    assert n_rows == 4                                                 # 2 rows x 2 seeds
    ablate.main(flags + ["--table", "tiny_b"])
    assert len(os.listdir(tmp_path / "rows")) == n_rows                # "+ ego" reused for both seeds
    out_b = strict_json(tmp_path / "ablation_tiny_b.json")
    assert out_b["rows"]["+ ego"]["seeds"] == out["rows"]["+ ego"]["seeds"]


def test_detection_difference_recomputes_the_metric_per_resample():
    """Identical predictions differ by exactly 0; predictions equal to the ground truth beat noisy
    ones on mAP by an interval that excludes 0; the full-sample difference is evaluate_detections'."""
    from heads.nuscenes_eval import evaluate_detections
    from ablate import detection_difference
    rng = np.random.default_rng(0)
    gts, good, bad = [], [], []
    for i in range(12):
        n = 3
        boxes = np.c_[rng.uniform(-20, 20, (n, 2)), np.zeros(n), np.tile([4.5, 1.9, 1.6], (n, 1)),
                      rng.uniform(-3, 3, n), rng.normal(0, 3, (n, 2))].astype(np.float32)
        labels = np.zeros(n, np.int64)
        gts.append({"boxes": torch.from_numpy(boxes), "labels": torch.from_numpy(labels)})
        good.append({"boxes": torch.from_numpy(boxes), "scores": torch.ones(n), "labels": torch.from_numpy(labels)})
        noisy = boxes.copy()
        noisy[:, :2] += rng.normal(0, 1.5, (n, 2)).astype(np.float32)
        noisy[:, 7:9] += rng.normal(0, 1.0, (n, 2)).astype(np.float32)
        bad.append({"boxes": torch.from_numpy(noisy), "scores": torch.rand(n), "labels": torch.from_numpy(labels)})
    classes = ("car",)
    same = detection_difference([bad, bad], [bad, bad], gts, classes, n_boot=20)
    assert all(v == {"mean": 0.0, "lo": 0.0, "hi": 0.0, "p": 1.0, "bootstrap": [0.0, 0.0]} for v in same.values())
    d = detection_difference([bad], [good], gts, classes, n_boot=40, seed=3)
    ref = evaluate_detections(good, gts, class_names=classes)["mAP"] - evaluate_detections(bad, gts, class_names=classes)["mAP"]
    assert d["mAP"]["mean"] == pytest.approx(ref) and d["mAP"]["bootstrap"][0] > 0 and d["mAVE"]["bootstrap"][1] < 0
    assert d["mAP"]["lo"] is None                                      # one seed: no seed-to-seed interval
    assert d == detection_difference([bad], [good], gts, classes, n_boot=40, seed=3)
    # the same resamples evaluated in two forked processes give the same interval
    assert d == detection_difference([bad], [good], gts, classes, n_boot=40, seed=3, procs=2)
    two = detection_difference([bad, good], [good, bad], gts, classes, n_boot=30, seed=4)
    assert two == detection_difference([bad, good], [good, bad], gts, classes, n_boot=30, seed=4, procs=2)


def test_a_table_renders_its_rows_data_settings(monkeypatch, tmp_path):
    """The pool is rendered with the data settings the rows switch (here radar_doppler), not the preset's;
    rows that disagree on data (history aside) are refused."""
    seen = []

    def fake_pool(cfg, *a, **k):
        seen.append(cfg)
        raise RuntimeError("stop after the pool")
    monkeypatch.setattr(ablate, "make_pool", fake_pool)
    flags = ["--tiny", "--steps", "1", "--out_dir", str(tmp_path)]
    monkeypatch.setitem(TABLES, "raw", {"a": dict(radar_doppler="raw", calibrate=False),
                                                 "b": dict(radar_doppler="raw")})
    with pytest.raises(RuntimeError, match="stop after the pool"):
        ablate.main(flags + ["--table", "raw"])
    assert seen[-1].radar_doppler == "raw"
    with pytest.raises(RuntimeError, match="stop after the pool"):
        ablate.main(flags + ["--table", "history"])
    assert seen[-1].history == 6 and seen[-1].radar_doppler == "compensated"
    monkeypatch.setitem(TABLES, "mixed", {"a": dict(radar_doppler="raw"), "b": dict()})
    with pytest.raises(SystemExit, match="radar_doppler"):
        ablate.main(flags + ["--table", "mixed"])


def test_a_flag_that_a_row_sets_is_refused(tmp_path):
    with pytest.raises(SystemExit, match=r"row '\+ radar-enhanced TSA' sets calibrate=False, the command line "
                                         r"calibrate=True"):
        ablate.main(["--tiny", "--table", "component", "--calibrate", "true", "--out_dir", str(tmp_path)])


def test_an_interrupted_or_damaged_table_resumes_with_the_same_numbers(tmp_path, monkeypatch):
    """A row whose row.json is missing (the run stopped after its training) resumes from its ckpt.pt; a
    truncated row.json is named, set aside and recomputed; the table's numbers are the same. --label_fraction
    sets every row's labelled scenes."""
    monkeypatch.setitem(TABLES, "tiny_c", {"PointPillars": dict(ego_aware=False, calibrate=False),
                                           "+ ego": dict(calibrate=False)})
    flags = ["--tiny", "--steps", "1", "--det_steps", "1", "--warmup", "1", "--train_scenes", "4", "--val_scenes",
             "2", "--seeds", "1", "--out_dir", str(tmp_path), "--log_every", "100", "--table", "tiny_c",
             "--label_fraction", "0.5"]
    flags += [x for k, v in SMALL.items() if k != "w_tau" for x in (f"--{k}", str(v))] + ["--w_tau", "1,1"]
    first = ablate.main(flags)
    assert all(p["labelled_scenes"] == 2 for r in first["rows"].values() for p in r["seeds"])   # 0.5 x 4 scenes
    rows = sorted((tmp_path / "rows").iterdir())
    os.remove(rows[0] / "row.json")                                    # stopped after pretraining
    with open(rows[1] / "row.json", "r+") as f:                        # a write cut short
        f.truncate(10)
    again = ablate.main(flags)
    log = open(tmp_path / "log.txt").read()
    assert f"damaged cache entry {rows[1]}" in log and (rows[1] / "row.json.damaged").exists()
    assert "resumed from" in log
    for name in first["rows"]:
        assert again["rows"][name]["mean_std"] == first["rows"][name]["mean_std"]
    assert again["rows"]["+ ego"]["diff_vs_previous"] == first["rows"]["+ ego"]["diff_vs_previous"]


def test_a_seed_drawn_twice_weighs_twice_in_the_detection_difference():
    """detection_difference's interval equals a loop that evaluates the metric for every drawn seed, so a
    seed drawn twice counts twice (evaluated once, but weighted as drawn)."""
    from ablate import DET_COLUMNS, detection_difference
    from heads.nuscenes_eval import evaluate_detections
    rng = np.random.default_rng(2)
    gts, runs = [], [[], [], []]
    for i in range(6):
        boxes = np.c_[rng.uniform(-15, 15, (3, 2)), np.zeros(3), np.tile([4.5, 1.9, 1.6], (3, 1)),
                      rng.uniform(-3, 3, 3), rng.normal(0, 3, (3, 2))].astype(np.float32)
        gts.append({"boxes": torch.from_numpy(boxes), "labels": torch.zeros(3, dtype=torch.long)})
        for k, noise in enumerate((0.2, 1.0, 2.5)):              # three runs of different quality
            noisy = boxes.copy()
            noisy[:, :2] += rng.normal(0, noise, (3, 2)).astype(np.float32)
            runs[k].append({"boxes": torch.from_numpy(noisy), "scores": torch.rand(3),
                            "labels": torch.zeros(3, dtype=torch.long)})
    classes = ("car",)
    # three seeds (with two, weighting a duplicate twice or once gives the same mean): seed 0 gains much
    preds_a, preds_b = [runs[2]] * 3, [runs[0], runs[1], runs[1]]

    def metric(p, scenes):
        m = evaluate_detections([p[i] for i in scenes], [gts[i] for i in scenes], class_names=classes)
        return np.array([m[k] for k in DET_COLUMNS])
    draw = np.random.default_rng(9)
    stats = []
    for _ in range(25):
        seeds, scenes = draw.integers(3, size=3), draw.integers(6, size=6)
        stats.append(np.mean([metric(preds_b[s], scenes) - metric(preds_a[s], scenes) for s in seeds], 0))
    lo, hi = np.quantile(stats, [0.025, 0.975], axis=0)
    got = detection_difference(preds_a, preds_b, gts, classes, n_boot=25, seed=9)
    for j, k in enumerate(DET_COLUMNS):
        assert got[k]["bootstrap"] == pytest.approx([lo[j], hi[j]], abs=1e-12), k


def test_the_detection_seed_and_scene_interval_is_its_formula():
    """detection_step's resolving interval, written out: the per-seed metric differences on all scenes give
    the seed term; the scene term is the variance, over the resamples' scenes (every seed evaluated, seeds
    not resampled), of the seed-mean difference; each times its t quantile (S - 1, N - 1 df), in quadrature."""
    from ablate import DET_COLUMNS, detection_difference
    from heads.nuscenes_eval import evaluate_detections
    from stats import t_quantile
    rng = np.random.default_rng(6)
    gts, runs = [], [[] for _ in range(6)]
    for i in range(8):
        boxes = np.c_[rng.uniform(-15, 15, (3, 2)), np.zeros(3), np.tile([4.5, 1.9, 1.6], (3, 1)),
                      rng.uniform(-3, 3, 3), rng.normal(0, 3, (3, 2))].astype(np.float32)
        gts.append({"boxes": torch.from_numpy(boxes), "labels": torch.zeros(3, dtype=torch.long)})
        for k in range(6):
            noisy = boxes.copy()
            noisy[:, :2] += rng.normal(0, 0.3 + 0.4 * k, (3, 2)).astype(np.float32)
            noisy[:, 7:9] += rng.normal(0, 1.0, (3, 2)).astype(np.float32)
            runs[k].append({"boxes": torch.from_numpy(noisy), "scores": torch.rand(3),
                            "labels": torch.zeros(3, dtype=torch.long)})
    classes = ("car",)
    preds_a, preds_b = runs[3:], runs[:3]                     # 3 seeds each

    def metric(p, scenes):
        m = evaluate_detections([p[i] for i in scenes], [gts[i] for i in scenes], class_names=classes)
        return np.array([m[k] for k in DET_COLUMNS])
    full = np.array([metric(b, range(8)) - metric(a, range(8)) for a, b in zip(preds_a, preds_b)])
    draw = np.random.default_rng(2)
    scene_stats = []
    for _ in range(30):
        draw.integers(3, size=3)                              # the seeds drawn (unused here)
        scenes = draw.integers(8, size=8)
        scene_stats.append(np.mean([metric(b, scenes) - metric(a, scenes) for a, b in zip(preds_a, preds_b)], 0))
    got = detection_difference(preds_a, preds_b, gts, classes, n_boot=30, seed=2)
    for j, k in enumerate(DET_COLUMNS):
        se_seed2 = full[:, j].var(ddof=1) / 3
        se_scene2 = np.var([s[j] for s in scene_stats], ddof=1)
        half = math.sqrt(t_quantile(0.975, 2) ** 2 * se_seed2 + t_quantile(0.975, 7) ** 2 * se_scene2)
        mean = full[:, j].mean()
        assert (got[k]["mean"], got[k]["lo"], got[k]["hi"]) == pytest.approx((mean, mean - half, mean + half),
                                                                             abs=1e-12), k


def test_holm_resolves_the_primary_columns_of_a_table_and_only_them():
    """stats.holm_resolve pools every step's primary columns into one Holm family: with 2 steps x 2 primary tests at
    p = 0.01, 0.03 (step 1) and 0.2, 0.012 (step 2), Holm rejects 0.01 (<= 0.05 / 4) and 0.012 (<= 0.05 / 3),
    not 0.03 (> 0.05 / 2), nor 0.2 after it; an exploratory column at p = 0.0001 is labelled, never resolved."""
    steps = [{"CD@1s": {"p": 0.01}, "mAP": {"p": 0.03}, "AEE@1s": {"p": 0.0001}},
             {"CD@1s": {"p": 0.2}, "mAP": {"p": 0.012}, "AEE@1s": {"p": 0.5}}]
    assert holm_resolve(steps, ablate.PRIMARY) == 4
    assert [steps[0]["CD@1s"]["resolved"], steps[0]["mAP"]["resolved"], steps[1]["CD@1s"]["resolved"],
            steps[1]["mAP"]["resolved"]] == [True, False, False, True]
    assert steps[0]["mAP"]["p_holm"] == pytest.approx(0.06) and steps[1]["CD@1s"]["p_holm"] == pytest.approx(0.2)
    assert all(s["AEE@1s"]["role"] == "exploratory" and "resolved" not in s["AEE@1s"] for s in steps)


def test_the_row_sources_are_every_local_import():
    assert {"world.py", "targets.py", "data.py", "bev.py", "stats.py", "ablate.py", "heads/detect.py",
            "heads/nuscenes_eval.py", "rows.py", "train.py", "finetune.py", "pools.py", "cli.py",
            "forecast_eval.py"} <= set(rows.ROW_SOURCES)
    assert not any(f.startswith("test_") or f in ("bench.py", "naive.py", "downstream.py") for f in rows.ROW_SOURCES)


def test_the_row_key_covers_the_code_the_world_and_the_label_fraction(tmp_path, monkeypatch):
    """A row is reused only when nothing it depends on changed: editing a model file (in a copy of the
    sources), the world config or the detection label fraction gives a new key, and so a retrained row."""
    import shutil
    for f in rows.ROW_SOURCES:
        (tmp_path / f).parent.mkdir(exist_ok=True)
        shutil.copy(os.path.join(sources.SOURCE_DIR, f), tmp_path / f)
    monkeypatch.setattr(sources, "SOURCE_DIR", str(tmp_path))
    cfg = CRISPConfig.preset("tiny", **SMALL)
    tc = table_args(["--tiny", "--table", "tsa"])[2]
    half = replace(tc, det=replace(tc.det, label_fraction=0.5))
    key = rows.row_key(cfg, tc, 0, cfg.history)
    assert rows.row_key(cfg, tc, 0, cfg.history) == key
    assert rows.row_key(cfg, half, 0, cfg.history) != key                             # label fraction
    assert rows.row_key(cfg, tc, 0, cfg.history + 1) != key                           # the rendered world
    assert rows.row_key(cfg, replace(tc, table="history", det_boot=5), 0, cfg.history) == key   # not the row's
    with open(tmp_path / "radar.py", "a") as f:
        f.write("\n# an edit\n")
    assert rows.row_key(cfg, tc, 0, cfg.history) != key                               # the code
    edited = rows.row_key(cfg, tc, 0, cfg.history)
    with open(tmp_path / "world.py", "a") as f:                                      # reached through data.py
        f.write("\n# an edit\n")
    assert rows.row_key(cfg, tc, 0, cfg.history) != edited
    edited = rows.row_key(cfg, tc, 0, cfg.history)
    with open(tmp_path / "heads" / "detect.py", "a") as f:                           # a head, in its folder
        f.write("\n# an edit\n")
    assert rows.row_key(cfg, tc, 0, cfg.history) != edited
    edited = rows.row_key(cfg, tc, 0, cfg.history)
    monkeypatch.setattr(rows, "scene_config", lambda c: replace(scene_config(c), lidar_n_beams=5))
    assert rows.row_key(cfg, tc, 0, cfg.history) != edited                            # a world setting


def test_the_multi_seed_headline(tmp_path):
    """train.py --seeds 2: seed s is exactly what `train.py --seed s` trains and scores; results.json holds
    every seed, mean +- std over seeds per method and horizon, and the paired differences CRISP - static and
    CRISP - camera-only over seeds x scenes with Holm over all of them."""
    flags = ["--tiny", "--steps", "1", "--warmup", "1", "--train_scenes", "4", "--val_scenes", "2", "--log_every",
             "100", "--procs", "1", "--w_tau", "1,1"] + [x for k, v in SMALL.items() if k != "w_tau"
                                                         for x in (f"--{k}", str(v))]
    train.main(flags + ["--seed", "3", "--seeds", "2", "--out_dir", str(tmp_path / "multi")])
    train.main(flags + ["--seed", "4", "--out_dir", str(tmp_path / "single")])
    multi, single = strict_json(tmp_path / "multi" / "results.json"), strict_json(tmp_path / "single" / "results.json")
    assert multi["seeds"] == [3, 4] and multi["commit"] and (tmp_path / "multi" / "seed4" / "ckpt_camera.pt").exists()
    assert multi["per_seed"]["4"] == single["methods"]
    for name in ("CRISP", "camera-only", "static"):
        for metric in ("cd", "aee"):
            per = np.array([multi["per_seed"][s][name][metric] for s in ("3", "4")])      # (seeds, horizons)
            assert np.allclose(multi["mean_std"][name][metric], np.c_[per.mean(0), per.std(0, ddof=1)], atol=1e-12)
    assert list(multi["differences"]) == ["CRISP - static", "CRISP - camera-only"]
    entries = [e for d in multi["differences"].values() for e in d.values()]
    assert len(entries) == 2 * 2 * 2                                   # pairs x (CD, AEE) x horizons 0.5, 1 s
    for pair, ref in (("CRISP - static", "static"), ("CRISP - camera-only", "camera-only")):
        for k, h in enumerate(("0.5", "1")):
            d = np.array([np.array(multi["per_seed"][s]["CRISP"]["aee_per_scene"][k]) -
                          multi["per_seed"][s][ref]["aee_per_scene"][k] for s in ("3", "4")])
            e = multi["differences"][pair][f"AEE@{h}s"]
            assert e["mean"] == pytest.approx(d.mean()) and e["lo"] <= e["mean"] <= e["hi"]
    m = len(entries)
    for e in entries:                                                  # Holm over the 8: p_holm >= p, <= m p
        assert e["p"] <= e["p_holm"] <= min(1.0, m * e["p"]) + 1e-12 and e["resolved"] == (e["p_holm"] <= 0.05)
    with pytest.raises(SystemExit, match="--seeds 2: retrains"):
        train.main(flags + ["--seeds", "2", "--eval_only", "--init", str(tmp_path / "single" / "ckpt.pt"),
                            "--out_dir", str(tmp_path / "x")])
