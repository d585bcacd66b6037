"""downstream.py and the stack hold up as pretraining does: a stopped finetuning resumes exactly, flags that
cannot work are refused (or logged as ignored) when read, a diverging finetuning stops in train.fit's NaN
guard, a non-finite batch field is named with its sample, and the tracking metrics take the devkit's values
where it defines them."""
import glob
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

import downstream
import stack_eval
from checkpoint import DivergedError
from crisp import CRISPConfig
from data import SyntheticScenes
from e2e import CRISPStack, DownstreamConfig, check_batch
from finetune import detector_collate
from heads.track import evaluate_tracking
from pools import scene_config
from road_users import CLASSES

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# a tiny budget: a few steps on 2 training scenes, one held-out scene
FLAGS = ["--tiny", "--warmup", "1", "--batch_size", "2", "--train_scenes", "2", "--val_scenes", "1", "--seeds", "1",
         "--det_boot", "4", "--log_every", "1"]


@pytest.fixture(scope="module")
def batch():
    cfg = CRISPConfig.preset("tiny")
    ds = SyntheticScenes(scene_config(cfg, DownstreamConfig().map_hw), seed=0, n_scenes=2)
    return cfg, [ds[0], ds[1]]


# --------------------------------------------------------------------------- resume

def test_sigterm_saves_the_finetuning_beside_its_row_and_resume_is_exact(tmp_path, one_thread, monkeypatch):
    """SIGTERM mid-finetuning: the log names the signal and the step, rows/<key>/ckpt.pt holds that step
    (beside where the row's records go), exit 1, nothing else written; the same command with --resume then
    writes the uninterrupted run's stack (bit-equal) and metrics, and removes the finished row's checkpoint.
    (In this process the held-out scene is cut to its first 4 frames and the figure skipped, for time.)"""
    flags = [*FLAGS, "--steps", "4"]
    run_scenes = downstream.run_scenes
    monkeypatch.setattr(downstream, "run_scenes", lambda m, val, groups, dt, ego=None:
                        run_scenes(m, val, [g[:4] for g in groups], dt, ego))
    monkeypatch.setattr(downstream, "save_figure", lambda *a, **k: None)
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()))    # the same rounding as in-process
    proc = subprocess.Popen([sys.executable, "downstream.py", *flags, "--out_dir", str(tmp_path / "a")], cwd=HERE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    for line in proc.stdout:
        if "step    0 |" in line:
            proc.send_signal(signal.SIGTERM)
            break
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in err, err[-2000:]
    log = open(tmp_path / "a" / "log.txt").read()
    [ckpt] = glob.glob(str(tmp_path / "a" / "rows" / "*" / "ckpt.pt"))
    step = torch.load(ckpt, weights_only=True)["step"]
    assert 1 <= step < 4 and f"SIGTERM received: stopped after step {step}; saved {ckpt}" in log
    assert not os.path.exists(tmp_path / "a" / "downstream.json") and not os.path.exists(tmp_path / "a" / "ckpt_stack.pt")
    res_a = downstream.main([*flags, "--resume", "--out_dir", str(tmp_path / "a")])
    assert f"resumed from {ckpt} at step {step}" in open(tmp_path / "a" / "log.txt").read()
    res_b = downstream.main([*flags, "--out_dir", str(tmp_path / "b")])
    a, b = (torch.load(tmp_path / d / "ckpt_stack.pt", weights_only=True)["model"] for d in ("a", "b"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in b)
    assert json.dumps(res_a["per_scene"], sort_keys=True) == json.dumps(res_b["per_scene"], sort_keys=True)
    assert not os.path.exists(ckpt) and os.path.exists(os.path.join(os.path.dirname(ckpt), "records.pt"))


def test_resume_and_ckpt_every_are_checked_when_read(tmp_path):
    with pytest.raises(SystemExit, match=r"^--resume: no finetuning checkpoint or finished row"):
        downstream.main([*FLAGS, "--resume", "--out_dir", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"^--ckpt_every: expected >= 0"):
        downstream.main([*FLAGS, "--ckpt_every", "-1", "--out_dir", str(tmp_path)])
    assert downstream.parse_args(["--paper"])[2].ckpt_every == 1000      # the recipe's, no longer dropped


# --------------------------------------------------------------------------- flags read at parse time

def test_a_grid_too_coarse_for_the_collision_template_is_refused_before_any_data(tmp_path, monkeypatch):
    """--data nuscenes puts the map grid on the BEV grid: 16 x 16 over 51.2 m (3.2 m cells) has no cell centre
    inside the 1.85 m wide ego footprint; refused by flag, with the smallest grid from it up that works."""
    monkeypatch.setattr(downstream, "downstream_pools", lambda *a, **k: pytest.fail("data read before the check"))
    with pytest.raises(SystemExit, match=r"^--bev_h / --bev_w: the 16 x 16 map grid .* \(3\.20 x 3\.20 m cells\) "
                                         r"is too coarse .* the smallest grid from it up that works is 17 x 16"):
        downstream.main(["--tiny", "--data", "nuscenes", "--dataroot", str(tmp_path), "--bev_h", "16", "--bev_w", "16",
                         "--out_dir", str(tmp_path / "run")])
    # the grid it names works
    downstream.check_collision_grid([-25.6, -25.6, -2.0, 25.6, 25.6, 4.0], (17, 16), "--bev_h / --bev_w")


def test_eval_only_logs_the_model_flags_it_ignores(tmp_path):
    """--eval_only evaluates the stack checkpoint with its own config, as train.py's --eval_only: a model flag
    that differs from it is named in the run's notes (logged), one that agrees is not."""
    cfg = CRISPConfig.preset("tiny")
    torch.manual_seed(0)
    downstream.save_stack(CRISPStack(cfg, CLASSES, DownstreamConfig()), str(tmp_path / "ckpt_stack.pt"))
    preset, over, tc = downstream.parse_args(["--tiny", "--eval_only", "--init", str(tmp_path / "ckpt_stack.pt"),
                                              "--dim", "32", "--bev_h", str(cfg.bev_h), "--out_dir", str(tmp_path)])
    _, notes = tc.check(CRISPConfig.preset(preset, **over), over)
    [note] = [n for n in notes if n.startswith("--eval_only")]
    assert f"ignored model flags (flag vs checkpoint): --dim 32 vs {cfg.dim}" in note and "--bev_h" not in note
    with pytest.raises(SystemExit, match=r"--resume continues an interrupted finetuning; --eval_only trains nothing"):
        downstream.parse_args(["--tiny", "--eval_only", "--resume", "--init", str(tmp_path / "ckpt_stack.pt")])[2] \
            .check(cfg, {})


# --------------------------------------------------------------------------- one guard for divergence

def test_a_diverging_finetuning_stops_in_the_nan_guard(tmp_path, one_thread):
    """lr 1e6: the weights diverge after the first step and the next BEV is NaN; the run stops in train.fit's
    guard, naming the step and the last good checkpoint, not in a head's input check; nothing is written."""
    with pytest.raises(DivergedError, match=r"step 1: non-finite loss nan .*/ckpt\.pt \(step 1\) is the last good "
                                            r"checkpoint"):
        downstream.main([*FLAGS, "--steps", "4", "--lr", "1e6", "--grad_clip", "1e9", "--ckpt_every", "1",
                         "--out_dir", str(tmp_path)])
    assert not os.path.exists(tmp_path / "ckpt_stack.pt") and not os.path.exists(tmp_path / "downstream.json")


# --------------------------------------------------------------------------- named input errors

@pytest.mark.parametrize("field", ["ego_future", "map_masks", "boxes", "ego_state", "future_centres", "images",
                                   "occ_boxes"])
def test_a_non_finite_batch_field_is_named_with_its_sample(batch, field, one_thread):
    cfg, samples = batch
    samples = [dict(s) for s in samples]
    bad = samples[1][field].clone().float() if torch.is_tensor(samples[1][field]) else \
        [t.clone() for t in samples[1][field]]
    t = bad if torch.is_tensor(bad) else bad[0]
    t[(0,) * t.dim()] = float("nan")
    samples[1][field] = bad
    b = detector_collate(samples)
    torch.manual_seed(0)
    model = CRISPStack(cfg, CLASSES, DownstreamConfig())
    with pytest.raises(ValueError, match=rf"^batch {field}: sample 1: expected finite values"):
        model.loss(b)
    with pytest.raises(ValueError, match=rf"^batch {field}: sample 0: expected finite values"):
        model.infer(detector_collate([samples[1]]), model.tracker(), torch.eye(4, dtype=torch.float64), 0.5)


def test_check_batch_reads_only_float_tensors():
    check_batch({"labels": [torch.tensor([1, 2])], "command": torch.tensor([0]), "img_shape": (48, 96),
                 "occ_boxes": [[torch.zeros(2, 7)]], "map_masks": torch.zeros(1, 5, 4, 4, dtype=torch.bool)})
    with pytest.raises(ValueError, match=r"^batch radar: sample 0"):
        check_batch({"radar": [[torch.zeros(3, 7), torch.tensor([[float("inf")] * 7])]]})


# --------------------------------------------------------------------------- tracking metrics as the devkit's

def _frame(boxes, ids, scores=None):
    d = {"boxes": torch.tensor(boxes, dtype=torch.float64).reshape(-1, 9), "labels": torch.zeros(len(ids),
         dtype=torch.long), "track_ids": torch.tensor(ids, dtype=torch.long)}
    if scores is not None:
        d["scores"] = torch.tensor(scores, dtype=torch.float64)
    return d


CAR, FAR = [1, 2, 0, 4, 2, 1.5, 0, 0, 0], [20, 20, 0, 4, 2, 1.5, 0, 0, 0]


def test_tracking_with_no_true_positive_takes_the_devkits_worst_values():
    """Every tracked box a false positive of a class with GT: no recall threshold is reached, and the devkit
    (algo.py accumulate, metric_worst of tracking_nips_2019) gives AMOTA 0, AMOTP 2 m, recall 0, MOTA 0,
    FN = the GT count and FP / IDS / FRAG undefined (NaN per class, summed as 0)."""
    gts = [[_frame([CAR], [1]) for _ in range(3)]]
    preds = [[_frame([FAR], [7], [0.9]) for _ in range(3)]]
    t = evaluate_tracking(preds, gts, ("car",))
    assert (t["AMOTA"], t["AMOTP"], t["RECALL"], t["MOTA"], t["MOTAR"], t["MOTP"]) == (0.0, 2.0, 0.0, 0.0, 0.0, 2.0)
    assert t["FN"] == 3 and t["TP"] == 0 and np.isnan(t["per_class"]["car"]["FP"]) and t["FP"] == 0


def test_a_scene_without_tracking_gt_has_no_tracking_metrics_as_in_the_devkit(batch):
    """No GT of any tracking class: the devkit leaves every class's metrics NaN (algo.py accumulate returns
    no metric data; evaluate.py: 'If no GT exists, set to nan'), and so does evaluate_tracking; the stack's
    table records them as absent (None), as it does a map class that does not occur, not as NaN."""
    gts = [[_frame(np.zeros((0, 9)), []) for _ in range(3)]]
    preds = [[_frame([FAR], [7], [0.9]) for _ in range(3)]]
    t = evaluate_tracking(preds, gts, ("car",))
    assert all(np.isnan(t[k]) for k in ("AMOTA", "AMOTP", "RECALL"))
    cfg, samples = batch
    s = dict(samples[0], boxes=samples[0]["boxes"][:0], labels=samples[0]["labels"][:0],
             track_ids=samples[0]["track_ids"][:0], attributes=samples[0]["attributes"][:0],
             future_centres=samples[0]["future_centres"][:0], future_valid=samples[0]["future_valid"][:0])
    far = torch.tensor([FAR], dtype=torch.float32)
    tracks = {"boxes": far, "scores": torch.tensor([0.9]), "labels": torch.tensor([0]), "track_ids": torch.tensor([7])}
    o = {"dets": {"boxes": far, "scores": torch.tensor([0.9]), "labels": torch.tensor([0]),
                  "attributes": torch.tensor([0])}, "tracks": tracks, "map": s["map_masks"][:4],
         "traj": far[:, None, None, :2].expand(1, 1, 12, 2), "mode_scores": torch.ones(1, 1),
         "occ": torch.full((5,) + tuple(DownstreamConfig().map_hw), -1), "plan": s["ego_future"]}
    rec = stack_eval.frame_record(o, s, cfg.pc_range, DownstreamConfig().map_hw, 0.5, CLASSES)
    m = stack_eval.metrics_on([[rec]])
    assert m["AMOTA"] is None and m["AMOTP"] is None and m["Recall"] is None
