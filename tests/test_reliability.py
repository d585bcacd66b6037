"""Bad input, a diverging run and a faulty machine: each case gets a one-line error naming the
input or file and what was expected, or behaves correctly. Tiny configs; the disk-full cases write to
/dev/full and under a file-size limit in a subprocess."""
import ast
import json
import math
import os
import signal
import stat
import subprocess
import sys

import numpy as np
import pytest
import torch

import nuscenes_files as nus
import nuscenes_fixture as fx
import checkpoint
import finetune
import train as train_mod
from cli import DataConfig, RunConfig
from crisp import CRISP, CRISPConfig
from data import SceneConfig, SyntheticScenes, collate

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the repository root
MODEL = dict(bev_h=8, bev_w=8, dim=16, heads=2, layers=1, ffn_dim=32, mig_groups=2, latent_bins=4, occ_bins=4,
             radar_pfn_dim=8, img_h=16, img_w=32, n_cam=2, n_future=1, w_tau=[1.0, 1.0], n_future_eval=2)
FLAGS = ["--tiny", "--bev_h", "8", "--bev_w", "8", "--dim", "16", "--heads", "2", "--layers", "1", "--ffn_dim", "32",
         "--mig_groups", "2", "--latent_bins", "4", "--occ_bins", "4", "--radar_pfn_dim", "8", "--img_h", "16",
         "--img_w", "32", "--n_cam", "2", "--n_future", "1", "--n_future_eval", "2", "--train_scenes", "2",
         "--val_scenes", "1", "--steps", "2", "--batch_size", "2", "--camera_baseline", "false", "--log_every", "1",
         "--warmup", "1"]
# finetune.py trains no camera-only model: it refuses --camera_baseline
DET_FLAGS = FLAGS[:FLAGS.index("--camera_baseline")] + FLAGS[FLAGS.index("--camera_baseline") + 2:]


def cfg_(**kw):
    return CRISPConfig.preset("tiny", **{**MODEL, **kw})


_BATCH = {}


def batch_(cfg):
    key = cfg.history
    if key not in _BATCH:
        sc = SceneConfig(pc_range=tuple(cfg.pc_range), history=cfg.history, n_future=cfg.n_future_eval,
                         n_cam=cfg.n_cam, img_hw=(cfg.img_h, cfg.img_w), n_sweeps=cfg.n_sweeps,
                         lidar_n_azimuth=60, lidar_n_beams=4)
        ds = SyntheticScenes(sc, 3, 2)
        _BATCH[key] = collate([ds[i] for i in range(2)])
    return dict(_BATCH[key])


def one_line(e):
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 500, msg
    return msg


# --------------------------------------------------------------------------- the model API (crisp.py)

def test_clean_batch_passes_the_checks():
    cfg = cfg_()
    out = CRISP(cfg)(batch_(cfg))
    assert torch.isfinite(out["loss"])


def test_uint8_images_are_refused_saying_so():
    cfg = cfg_()
    b = batch_(cfg)
    b["images"] = (b["images"] * 0.25 + 0.5).clamp(0, 1).mul(255).to(torch.uint8)
    with pytest.raises(ValueError, match=r"images: expected a floating-point tensor.*torch.uint8.*/ 255") as e:
        CRISP(cfg).backbone(b)
    one_line(e)


def test_images_resized_without_img_shape_are_refused():
    cfg = cfg_()
    b = batch_(cfg)
    B, T, N = b["images"].shape[:3]
    b["images"] = torch.nn.functional.interpolate(b["images"].flatten(0, 2), size=(24, 48)).view(B, T, N, 3, 24, 48)
    with pytest.raises(ValueError, match=r"img_shape: expected the images' \(H, W\) = \(24, 48\).*got \(16, 32\)"):
        CRISP(cfg).backbone(b)
    with pytest.raises(ValueError, match="img_shape: .*got None"):
        CRISP(cfg).backbone({k: v for k, v in batch_(cfg).items() if k != "img_shape"})


@pytest.mark.parametrize("keep", [0, 1])
def test_input_frames_must_be_history_plus_one(keep):
    """T_in = 0 (used to be UnboundLocalError) and one frame where history=1 says two."""
    cfg = cfg_(history=1)
    b = batch_(cfg)
    for k in ("images", "lidar2img", "ego_state", "hist_cur_to_prev"):
        b[k] = b[k][:, 2 - keep:]
    b["radar"] = [r[2 - keep:] for r in b["radar"]]
    with pytest.raises(ValueError, match=rf"images: expected T_in = history \+ 1 = 2 .*got {keep}") as e:
        CRISP(cfg).backbone(b)
    one_line(e)


@pytest.mark.parametrize("key", ["images", "lidar2img", "ego_state", "hist_cur_to_prev", "fut_cur_to_prev",
                                 "lidar_points", "lidar_origin"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_input_is_refused_naming_the_key(key, bad):
    cfg = cfg_()
    b = batch_(cfg)
    if key == "lidar_points":
        pts = [list(p) for p in b["lidar_points"]]
        pts[1][1] = pts[1][1].clone()
        pts[1][1][7, 2] = bad
        b[key] = pts
    else:
        b[key] = b[key].clone()
        b[key].view(-1)[b[key].numel() // 2 + 1] = bad
    with pytest.raises(ValueError, match=rf"^{key}: expected finite values, got NaN or inf$"):
        CRISP(cfg)(b)


def test_forecast_checks_lidar_rays_beyond_the_training_horizon():
    cfg = cfg_()
    b = batch_(cfg)
    pts = [list(p) for p in b["lidar_points"]]
    pts[0][2] = torch.full_like(pts[0][2], math.nan)          # tau = 2: only the 2-step forecast reads it
    b["lidar_points"] = pts
    CRISP(cfg)(b)                                              # n_future = 1: not read, not refused
    with pytest.raises(ValueError, match="lidar_points: expected finite"):
        CRISP(cfg).eval().forecast(b, 2)
    with pytest.raises(ValueError, match=r"lidar_points: expected a list of 2 lists of >= 4"):
        CRISP(cfg).eval().forecast(b, 3)


# --------------------------------------------------------------------------- the nuScenes reader

def test_lidar_reader_drops_non_finite_points_like_the_radar_reader(tmp_path):
    pts = np.arange(40, dtype="<f4").reshape(8, 5)
    pts[2, 0], pts[5, 2], pts[6, 1] = np.nan, np.inf, -np.nan
    pts[7, 3] = np.nan                                         # intensity only: the point is kept
    path = tmp_path / "scan.pcd.bin"
    pts.tofile(path)
    out = nus.read_lidar_bin(str(path))
    np.testing.assert_array_equal(out[:, :3], pts[[0, 1, 3, 4, 7], :3])
    radar = np.zeros(3, nus.RADAR_DTYPE)
    radar["x"] = [1.0, np.nan, 2.0]
    fx.write_radar_pcd(str(tmp_path / "r.pcd"), radar)
    assert len(nus.read_radar_pcd(str(tmp_path / "r.pcd"))) == 2   # the same rule for both readers


def test_data_py_knows_nothing_of_nuscenes():
    tree = ast.parse(open(os.path.join(HERE, "data.py")).read())
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names} | \
        {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any("nuscenes" in (m or "") for m in mods), mods
    assert "nuscenes" not in open(os.path.join(HERE, "data.py")).read().lower()


# --------------------------------------------------------------------------- the command line

@pytest.mark.parametrize("flag,value", [("steps", "0"), ("steps", "-3"), ("batch_size", "0"), ("batch_size", "-2"),
                                        ("bev_h", "0"), ("train_scenes", "0"), ("val_scenes", "0"),
                                        ("log_every", "0"), ("grad_accum", "0")])
def test_non_positive_counts_are_refused_before_anything_runs(tmp_path, flag, value):
    out = tmp_path / "run"
    with pytest.raises(SystemExit, match=rf"^--{flag}: expected a positive integer, got {value}$"):
        train_mod.main([*FLAGS, f"--{flag}", value, "--out_dir", str(out)])
    assert not out.exists()                                    # no log, no results.json


def test_resume_without_a_checkpoint_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match=rf"--resume: no checkpoint \(ckpt\*\.pt\) in {tmp_path}"):
        train_mod.main([*FLAGS, "--resume", "--out_dir", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"^finetune.py does not use --resume \(python finetune.py --help"):
        finetune.main([*DET_FLAGS, "--resume", "--out_dir", str(tmp_path)])


def test_init_during_pretraining_is_refused_and_a_missing_file_named(tmp_path):
    ckpt = _checkpoint(tmp_path / "a")
    with pytest.raises(SystemExit, match="--init: pretraining starts from scratch and does not read --init"):
        train_mod.main([*FLAGS, "--init", ckpt, "--out_dir", str(tmp_path / "b")])
    for main, extra in ((train_mod.main, FLAGS), (train_mod.main, [*FLAGS, "--eval_only"]),
                        (finetune.main, DET_FLAGS)):
        with pytest.raises(SystemExit, match=rf"--init {tmp_path}/nope.pt: no such file"):
            main([*extra, "--init", str(tmp_path / "nope.pt"), "--out_dir", str(tmp_path / "b")])


def _checkpoint(out_dir, **kw):
    """A pretraining checkpoint as train.py writes it, without training."""
    cfg = cfg_(**kw)
    model = CRISP(cfg)
    tc = train_mod.PretrainConfig(run=RunConfig(out_dir=str(out_dir)))
    path = os.path.join(out_dir, "ckpt.pt")
    checkpoint.save_checkpoint(path, model, torch.optim.AdamW(model.parameters()), 0, cfg, tc)
    return path


def _foreign_files(d):
    """name -> (path, what the error must say the file is)."""
    os.makedirs(d, exist_ok=True)
    good = _checkpoint(d / "good")
    raw = open(good, "rb").read()
    files = {"empty": (b"", "an empty file"), "text": (b"lr: 0.001\nsteps: 200\n", "a text file"),
             "truncated": (raw[:len(raw) // 2], "a truncated or damaged torch archive"),
             "random": (bytes(range(7, 250)) * 4, "not a torch.save file")}
    out = {}
    for name, (data, what) in files.items():
        with open(d / f"{name}.pt", "wb") as f:
            f.write(data)
        out[name] = (str(d / f"{name}.pt"), what)
    torch.save({"w": torch.ones(2), "b": torch.zeros(1)}, d / "state_dict.pt")
    out["state_dict"] = (str(d / "state_dict.pt"), "a bare state dict of 2 tensors")
    torch.save({"state_dict": {"conv1.weight": torch.ones(1)}}, d / "mmdet.pth")
    out["mmdet"] = (str(d / "mmdet.pth"), "an mmdet / torchvision-style checkpoint")
    np.save(d / "arr.npy", np.ones(3))
    out["npy"] = (str(d / "arr.npy"), "a NumPy .npy file")
    return out


@pytest.mark.parametrize("mode", ["eval_only", "detect"])
def test_init_with_a_file_that_is_not_a_checkpoint_says_what_it_is(tmp_path, mode):
    main, extra = (train_mod.main, [*FLAGS, "--eval_only"]) if mode == "eval_only" else (finetune.main, DET_FLAGS)
    for name, (path, what) in _foreign_files(tmp_path).items():
        with pytest.raises(checkpoint.CheckpointError) as e:
            main([*extra, "--init", path, "--out_dir", str(tmp_path / "run")])
        msg = one_line(e)
        assert msg.startswith(f"--init {path}: {what}") and "expected a pretraining checkpoint" in msg, (name, msg)


def test_detection_checkpoint_to_eval_only_gets_one_line(tmp_path):
    cfg = cfg_()
    torch.save({"model": {"crisp.x": torch.ones(1)}, "config": cfg.to_dict(), "task": "detect"}, tmp_path / "d.pt")
    with pytest.raises(checkpoint.CheckpointError,
                       match=r"a detection checkpoint \(written by finetune.py.*expected a pretraining") as e:
        train_mod.main([*FLAGS, "--eval_only", "--init", str(tmp_path / "d.pt"), "--out_dir", str(tmp_path)])
    assert "Missing key" not in one_line(e)


def test_eval_only_says_the_checkpoint_config_wins_and_names_ignored_flags(tmp_path):
    ckpt = _checkpoint(tmp_path / "pre")
    train_mod.main([*FLAGS, "--eval_only", "--init", ckpt, "--bev_h", "16", "--dim", "16", "--evaluate", "false",
                    "--out_dir", str(tmp_path / "ev")])
    log = open(tmp_path / "ev" / "log.txt").read()
    line = next(ln for ln in log.splitlines() if ln.startswith("--eval_only"))
    assert f"the model config is the checkpoint's ({ckpt})" in line
    assert "--bev_h 16 vs 8" in line and "--dim" not in line    # --dim 16 equals the checkpoint's


def test_nuscenes_takes_n_cam_from_the_rig_and_refuses_only_an_explicit_conflict():
    tc = train_mod.PretrainConfig(data=DataConfig(data="nuscenes", dataroot="D", version="v1.0-mini"))
    cfg, notes = tc.check(cfg_(), {})                           # n_cam 2 from the preset, not the flag
    assert cfg.n_cam == 6 and any(n.startswith("n_cam 6: the cameras of the nuScenes rig") for n in notes)
    assert tc.check(cfg_(n_cam=6), {"n_cam": 6})[0].n_cam == 6
    with pytest.raises(SystemExit, match=r"--n_cam 4: --data nuscenes reads the 6 cameras"):
        tc.check(cfg_(n_cam=4), {"n_cam": 4})
    with pytest.raises(SystemExit, match="--data nuscenes needs --dataroot"):
        train_mod.PretrainConfig(data=DataConfig(data="nuscenes")).check(cfg_(), {})


def test_nuscenes_end_to_end_without_n_cam_and_no_synthetic_seed_in_the_log(tmp_path):
    root = str(tmp_path / "nus")
    fx.main(["--write_fixture", root, "--n_keyframes", "5", "--n_scenes", "2"])   # the fixture command
    flags = [f for f in FLAGS]
    i = flags.index("--n_cam")
    del flags[i:i + 2]
    flags[flags.index("--img_h") + 1], flags[flags.index("--img_w") + 1] = "45", "80"
    train_mod.main([*flags, "--steps", "1", "--data", "nuscenes", "--dataroot", root, "--version", "v1.0-mini",
                    "--n_sweeps", "2", "--out_dir", str(tmp_path / "run")])
    log = open(tmp_path / "run" / "log.txt").read()
    assert "n_cam 6: the cameras of the nuScenes rig" in log
    line = next(ln for ln in log.splitlines() if ln.startswith("evaluated"))
    assert "nuScenes v1.0-mini keyframes" in line and "seed" not in line, line


# --------------------------------------------------------------------------- faults

def test_nan_guard_unit():
    one = torch.tensor(1.0)
    checkpoint.check_step_finite(one, one, 3, "m")
    for loss, g in ((math.nan, 1.0), (1.0, math.inf), (1.0, math.nan)):
        with pytest.raises(checkpoint.DivergedError, match=r"^\[m\] step 3: non-finite .*out/ckpt.pt \(step 2\)"):
            checkpoint.check_step_finite(torch.tensor(loss), torch.tensor(g), 3, "m", ("out/ckpt.pt", 2))


def test_diverging_run_stops_keeps_the_last_good_checkpoint_and_writes_no_results(tmp_path):
    """lr 1e6 without clipping diverges within a few steps: exit 1, one line naming the step, ckpt.pt of
    the last good step with finite weights, no results.json."""
    cmd = [sys.executable, "train.py", *FLAGS, "--steps", "6", "--lr", "1e6", "--grad_clip", "1e9",
           "--ckpt_every", "1", "--out_dir", str(tmp_path)]
    proc = subprocess.run(cmd, cwd=HERE, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    err = proc.stderr.strip().splitlines()[-1]
    step = int(err.split("step ")[1].split(":")[0])
    assert 0 < step < 6 and "non-finite" in err and f"ckpt.pt (step {step})" in err, err
    ckpt = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert ckpt["step"] == step and len(ckpt["history"]) == step
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())
    assert not (tmp_path / "results.json").exists() and not (tmp_path / "ckpt.pt.tmp").exists()
    assert err.removeprefix("train.py: ") in open(tmp_path / "log.txt").read().splitlines()


def test_full_disk_while_saving_names_the_path_and_removes_the_partial_file(tmp_path):
    path = str(tmp_path / "ckpt.pt")
    checkpoint.atomic_save({"w": torch.ones(3)}, path)                    # the previous checkpoint
    os.symlink("/dev/full", path + ".tmp")                                # every write: ENOSPC
    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.atomic_save({"w": torch.zeros(100_000)}, path)
    assert one_line(e) == f"could not save the checkpoint {path}: no space left on device (ENOSPC)"
    assert not os.path.lexists(path + ".tmp")
    assert torch.equal(torch.load(path, weights_only=True)["w"], torch.ones(3))   # previous one intact
    with open(tmp_path / "file", "w"):
        pass
    with pytest.raises(checkpoint.CheckpointError, match=r"file/ckpt.pt: file exists \(EEXIST\)"):
        checkpoint.atomic_save({"w": torch.ones(1)}, str(tmp_path / "file" / "ckpt.pt"))


def test_file_size_limit_while_saving_names_the_path(tmp_path):
    """RLIMIT_FSIZE (EFBIG) in a subprocess, SIGXFSZ ignored as a shell's `ulimit -f` user would see it."""
    code = ("import resource, signal, torch, checkpoint\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))\n"
            f"checkpoint.atomic_save({{'w': torch.zeros(100000)}}, {str(tmp_path / 'ckpt.pt')!r})\n")
    proc = subprocess.run([sys.executable, "-c", f"exec({code!r})"], cwd=HERE, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0
    assert f"could not save the checkpoint {tmp_path / 'ckpt.pt'}: file too large (EFBIG)" in proc.stderr
    assert not os.path.lexists(tmp_path / "ckpt.pt.tmp") and not os.path.exists(tmp_path / "ckpt.pt")


def test_checkpoint_is_fsynced_before_and_after_the_rename(tmp_path, monkeypatch):
    calls = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):                                                        # records: is fd a directory?
        calls.append(("fsync", stat.S_ISDIR(os.fstat(fd).st_mode)))
        real_fsync(fd)

    def replace(a, b):
        calls.append(("replace", a, b))
        real_replace(a, b)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    path = _checkpoint(tmp_path)
    assert calls == [("fsync", False), ("replace", path + ".tmp", path), ("fsync", True)]


@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_resume_from_a_damaged_checkpoint_names_the_path(tmp_path, damage):
    path = _checkpoint(tmp_path)
    raw = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(b"" if damage == "empty" else raw[:len(raw) // 3])
    with pytest.raises(checkpoint.CheckpointError, match=rf"^--resume {path}: an? (empty|truncated)") as e:
        train_mod.main([*FLAGS, "--resume", "--out_dir", str(tmp_path)])
    one_line(e)


def test_resume_with_another_config_names_the_fields(tmp_path):
    _checkpoint(tmp_path, bev_h=16)
    with pytest.raises(checkpoint.CheckpointError, match=r"saved with another config .*'bev_h': \(16, 8\)"):
        train_mod.main([*FLAGS, "--resume", "--out_dir", str(tmp_path)])


def test_log_survives_kill_minus_9(tmp_path):
    """The log is written line by line: after SIGKILL, log.txt holds every line printed so far."""
    cmd = [sys.executable, "train.py", *FLAGS, "--steps", "1000", "--out_dir", str(tmp_path)]
    proc = subprocess.Popen(cmd, cwd=HERE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    printed = []
    try:
        for line in proc.stdout:
            printed.append(line.rstrip("\n"))
            if "step    1 |" in line:
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    assert "step    1 |" in printed[-1] and "step    0 |" in printed[-2]
    logged = open(tmp_path / "log.txt").read().splitlines()
    assert logged[:len(printed) - 1] == printed[:-1]          # a line is logged before the next is printed


def test_a_checkpoint_of_the_earlier_weight_layout_is_refused(tmp_path):
    """A checkpoint without format 2 holds TSA / SCA offset rows in the pre-BEVFormer order: loading it
    would permute them silently, so --init and --eval_only refuse it, naming the file and the reason."""
    path = _checkpoint(tmp_path / "a")
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["format"] == checkpoint.CHECKPOINT_FORMAT == 2
    del ckpt["format"]
    torch.save(ckpt, tmp_path / "old.pt")
    for main, extra in ((train_mod.main, [*FLAGS, "--eval_only"]), (finetune.main, DET_FLAGS)):
        with pytest.raises(checkpoint.CheckpointError, match=rf"^--init {tmp_path}/old.pt: weight layout format 1"):
            main([*extra, "--init", str(tmp_path / "old.pt"), "--out_dir", str(tmp_path / "run")])


# --------------------------------------------------------------------------- finetuning, tables, signals, folders

def strict_json(path):
    """json.load that refuses NaN / Infinity tokens (they are not JSON)."""
    def refuse(token):
        raise ValueError(f"{path}: non-JSON number {token}")
    with open(path) as f:
        return json.load(f, parse_constant=refuse)


def test_diverging_finetuning_stops_and_keeps_the_previous_detector(tmp_path):
    """finetune.py goes through train.fit's guard: a huge lr stops it at a named step, exit 1, and neither
    ckpt_detect.pt (an earlier run's stays byte for byte) nor results.json is written."""
    (tmp_path / "ckpt_detect.pt").write_bytes(b"an earlier detector")
    cmd = [sys.executable, "finetune.py", *DET_FLAGS, "--steps", "6", "--lr", "1e6", "--grad_clip", "1e9",
           "--out_dir", str(tmp_path)]
    proc = subprocess.run(cmd, cwd=HERE, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert "non-finite loss" in proc.stderr.strip().splitlines()[-1]
    assert (tmp_path / "ckpt_detect.pt").read_bytes() == b"an earlier detector"
    assert not (tmp_path / "results.json").exists()


def test_nan_in_training_boxes_is_refused_by_name():
    from heads.detect import detection_targets
    boxes = torch.tensor([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.1, float("nan"), 0.0]])
    with pytest.raises(ValueError, match=r"^boxes: sample 0: expected finite values"):
        detection_targets([boxes], [torch.zeros(1, dtype=torch.long)], [-8, -8, -2, 8, 8, 4], (8, 8), 4)


def test_img_ckpt_that_is_not_a_checkpoint_is_named_before_any_data_is_read(tmp_path, monkeypatch):
    monkeypatch.setattr(train_mod, "make_pool", lambda *a, **k: pytest.fail("data read before the check"))
    (tmp_path / "notes.txt").write_text("not weights")
    (tmp_path / "list.pt").write_bytes(b"")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    res = ["--img_backbone", "resnet50", "--n_levels", "3", "--img_style", "caffe", "--img_ckpt_style", "caffe"]
    cases = {"notes.txt": "torch.load cannot read it", "list.pt": "holds a list that is not a state dict",
             "missing.pt": "no such file"}
    for name, what in cases.items():
        path = str(tmp_path / name)
        with pytest.raises(SystemExit, match=rf"^--img_ckpt {path}: {what}") as e:
            train_mod.main([*FLAGS, *res, "--img_ckpt", path, "--out_dir", str(tmp_path / "run")])
        assert "\n" not in str(e.value)
    with pytest.raises(SystemExit, match=r"^--img_ckpt needs --img_ckpt_style"):
        train_mod.main([*FLAGS, *res[:6], "--img_ckpt", str(tmp_path / "list.pt"), "--out_dir", str(tmp_path / "r")])


def test_warmup_longer_than_the_run_is_shortened_and_logged(tmp_path):
    lines = []
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.AdamW(model.parameters(), lr=1.0)
    tc = RunConfig(steps=3, warmup=20, lr=0.5, batch_size=2, log_every=1)
    pool = [{"x": torch.ones(2)} for _ in range(4)]
    lrs = []

    def loss_fn(batch):
        lrs.append(opt.param_groups[0]["lr"])
        return {"loss": model(batch["x"]).sum()}
    train_mod.fit(model, opt, pool, tc, "m", torch.utils.data.default_collate, loss_fn, log=lines.append)
    assert "--warmup 20 > --steps 3: warm-up shortened to 3 steps" in lines[0]
    assert lrs[-1] == pytest.approx(0.5)                     # the lr reaches --lr by the last step


def test_sigterm_saves_after_the_step_exits_1_and_resume_is_exact(tmp_path):
    """SIGTERM (what a scheduler sends) mid-run: the log names the signal and the step, ckpt.pt holds that
    step, exit status 1; the same command with --resume then ends with the uninterrupted run's weights."""
    flags = [*FLAGS, "--steps", "40"]
    # the subprocess computes with this process's thread count, so that its steps round as the resumed ones do
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()))
    proc = subprocess.Popen([sys.executable, "train.py", *flags, "--out_dir", str(tmp_path / "a")], cwd=HERE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    for line in proc.stdout:
        if "step    3 |" in line:
            proc.send_signal(signal.SIGTERM)
            break
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in err, err[-2000:]
    log = open(tmp_path / "a" / "log.txt").read()
    step = torch.load(tmp_path / "a" / "ckpt.pt", weights_only=True)["step"]
    assert 4 <= step < 40 and f"SIGTERM received: stopped after step {step}" in log
    train_mod.main([*flags, "--resume", "--out_dir", str(tmp_path / "a")])
    train_mod.main([*flags, "--out_dir", str(tmp_path / "b")])
    a, b = (torch.load(tmp_path / d / "ckpt.pt", weights_only=True) for d in ("a", "b"))
    assert a["step"] == b["step"] == 40 and a["history"] == b["history"]
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in b["model"])


def test_a_second_run_on_the_same_out_dir_is_refused_and_a_stale_lock_replaced(tmp_path):
    import socket
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "run.lock").write_text(f"{holder.pid} {socket.gethostname()} 2026-01-01T00:00:00\n")
        with pytest.raises(SystemExit, match=rf"--out_dir {tmp_path}: in use by another run \(pid {holder.pid}"):
            train_mod.main([*FLAGS, "--out_dir", str(tmp_path)])
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone: its lock is stale and replaced; the run goes through and its lock names it
    train_mod.main([*FLAGS, "--evaluate", "false", "--out_dir", str(tmp_path)])
    assert open(tmp_path / "run.lock").read().split()[0] == str(os.getpid())
    (tmp_path / "run.lock").write_text("1 some-other-host 2026-01-01T00:00:00\n")
    with pytest.raises(SystemExit, match="another host"):
        finetune.main([*DET_FLAGS, "--out_dir", str(tmp_path)])


def test_every_json_the_runs_write_is_strict_json(tmp_path):
    """results.json of pretraining and of finetuning (whose TP errors can be undefined) parse with a parser
    that refuses NaN; json_safe turns undefined numbers into null."""
    assert checkpoint.json_safe({"a": [1.0, float("nan")], "b": float("inf")}) == {"a": [1.0, None], "b": None}
    train_mod.main([*FLAGS, "--out_dir", str(tmp_path / "p")])
    finetune.main([*DET_FLAGS, "--out_dir", str(tmp_path / "d")])
    for path in (tmp_path / "p" / "results.json", tmp_path / "d" / "results.json"):
        out = strict_json(path)
        assert out["commit"] is None or len(out["commit"].split("+")[0]) == 40
