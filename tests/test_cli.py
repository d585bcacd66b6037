"""The programs' command lines (cli.py): each program's config holds exactly the flags it reads; a flag of
another program is refused by name before anything runs; every flag a program has reaches its config and is
read; the pretrained rows of downstream.py's table are ablate.py's (the same config, the same key, the same
pool); checkpoints whose stored train config has the layout of earlier code still load."""
import json
import os
from dataclasses import replace

import pytest
import torch

import ablate
import checkpoint
import cli
import downstream
import finetune
import rows
import train
from crisp import CRISP, CRISPConfig

PROGRAMS = {"train.py": (train, train.PretrainConfig), "finetune.py": (finetune, finetune.FinetuneConfig),
            "ablate.py": (ablate, ablate.TableConfig), "downstream.py": (downstream, downstream.StackRunConfig)}
FLAGS = {prog: set(cli.flag_fields(config)) for prog, (_, config) in PROGRAMS.items()}
MODEL = ["--bev_h", "8", "--bev_w", "8", "--dim", "16", "--heads", "2", "--layers", "1", "--ffn_dim", "32",
         "--mig_groups", "2", "--latent_bins", "4", "--occ_bins", "4", "--radar_pfn_dim", "8", "--img_h", "16",
         "--img_w", "32", "--n_cam", "2", "--n_future", "1", "--n_future_eval", "2"]
RUN = ["--train_scenes", "2", "--val_scenes", "1", "--steps", "2", "--batch_size", "2", "--log_every", "1",
       "--warmup", "1"]


@pytest.mark.parametrize("prog", PROGRAMS)
def test_a_program_refuses_every_flag_it_does_not_read_by_name(prog, tmp_path):
    module = PROGRAMS[prog][0]
    others = sorted(set().union(*FLAGS.values()) - FLAGS[prog])
    assert others                                        # no program reads every flag
    for flag in others:
        with pytest.raises(SystemExit, match=rf"^{prog} does not use --{flag} \(python {prog} --help"):
            module.parse_args(["--tiny", f"--{flag}", "1"])
    with pytest.raises(SystemExit, match=rf"^{prog} does not use --{others[0]}, --{others[-1]} \("):
        module.main(["--tiny", f"--{others[0]}=1", f"--{others[-1]}", "x", "--out_dir", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()               # refused before anything is written


def test_the_flags_that_parsed_and_did_nothing_are_refused():
    for argv in (["--camera_baseline", "false"], ["--evaluate", "false"], ["--img_ckpt", "r50.pth"]):
        with pytest.raises(SystemExit, match=rf"^finetune.py does not use {argv[0]} "):
            finetune.parse_args(["--tiny", *argv])
    with pytest.raises(SystemExit, match=r"^downstream.py does not use --stop_at "):
        downstream.parse_args(["--tiny", "--stop_at", "5"])         # pretraining's
    with pytest.raises(SystemExit, match=r"^train.py does not use --label_fraction "):
        train.parse_args(["--tiny", "--label_fraction", "0.5"])     # finetuning's, and the tables'
    with pytest.raises(SystemExit, match=r"^train.py does not use --step "):
        train.parse_args(["--tiny", "--step", "3"])                 # no abbreviations: --step is not --steps


def test_downstream_table_refuses_the_init_it_would_ignore(tmp_path):
    """--table downstream finetunes from ablate.py's pretrained rows, so an --init would be read by nothing."""
    with pytest.raises(SystemExit, match=r"^--table downstream finetunes its rows from ablate.py's pretrained rows"):
        downstream.main(["--tiny", "--table", "downstream", "--init", "ckpt.pt", "--out_dir", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


def changed(default):
    """A value of the default's type that differs from it, and its text on the command line."""
    if isinstance(default, bool):
        return (not default), str(not default).lower()
    if isinstance(default, (int, float)):
        value = type(default)(default + 3) if not isinstance(default, float) else default / 2 + 0.25
        return value, str(value)
    return default + "_x", default + "_x"


@pytest.mark.parametrize("prog", PROGRAMS)
def test_every_flag_of_a_program_reaches_its_config(prog):
    module, config = PROGRAMS[prog]
    defaults = cli.flag_fields(config)
    for flag, default in defaults.items():
        value, text = changed(default)
        _, _, tc = module.parse_args(["--tiny", f"--{flag}", text])
        got = cli.flatten(tc)
        assert got[flag] == value, flag
        assert isinstance(tc, config) and set(got) == set(defaults)
    # the model flags are every program's, and a preset's budget yields to an explicit flag
    preset, over, tc = module.parse_args(["--ablation", "--bev_h", "40", "--lr", "0.5"])
    assert (preset, over, tc.run.lr) == ("ablation", {"bev_h": 40}, 0.5) and tc.data.data == "nuscenes"


def test_no_program_branches_on_a_program_name():
    """The shared command line knows no program: each program brings its config, budget and checks."""
    import ast
    tree = ast.parse(open(cli.__file__).read())
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    docstrings = {ast.get_docstring(n, clean=False) for n in ast.walk(tree)
                  if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef))}
    assert not [s for s in strings - docstrings if any(p in s for p in PROGRAMS)]


def test_finetune_reads_epochs(tmp_path):
    """--epochs sets finetuning's step count (it read --steps alone): ceil(1.5 x 4 samples / batch 2) = 3."""
    finetune.main(["--tiny", *MODEL, *RUN, "--train_scenes", "4", "--epochs", "1.5", "--out_dir", str(tmp_path)])
    with open(tmp_path / "results.json") as f:
        out = json.load(f)
    assert out["steps"] == 3 and "1.5 epochs of 4 samples = 3 steps" in (tmp_path / "log.txt").read_text()


# --------------------------------------------------------------------------- the rows ablate.py and downstream.py share

def test_downstream_pretrains_ablate_rows_with_their_config_and_key():
    cfg = CRISPConfig.preset("tiny")
    for preset, extra in (("tiny", []), ("ablation", ["--dataroot", "/data/nuscenes"])):
        _, _, tab = ablate.parse_args([f"--{preset}", "--table", "component", "--seed", "4", *extra])
        _, _, sc = downstream.parse_args([f"--{preset}", "--table", "downstream", "--seed", "4", *extra])
        mine = downstream.table_config(sc, preset)
        assert mine == replace(tab, table="")            # ablate.py's config at the preset, the table name aside
        assert mine.det.label_fraction == {"tiny": 0.25, "ablation": 1.0}[preset]
        for name in ("ViDAR (camera-only)", "+ enhanced radar encoder"):
            row = replace(cfg, **ablate.TABLES["component"][name])
            assert rows.row_key(row, mine, 5, row.history) == rows.row_key(row, tab, 5, row.history)
    # the key reads the label fraction of the config it is given
    quarter = ablate.parse_args(["--tiny", "--table", "component"])[2]
    half = replace(quarter, det=replace(quarter.det, label_fraction=0.5))
    assert rows.row_key(cfg, half, 0, cfg.history) != rows.row_key(cfg, quarter, 0, cfg.history)


def test_downstream_pretrains_its_rows_on_the_tables_pool(monkeypatch, tmp_path):
    """The rows are trained on the pool ablate.py renders for its config (here 120 scenes, not the stack's 2),
    each in the cache directory of its key."""
    made, trained = [], []
    monkeypatch.setattr(downstream, "make_pool", lambda cfg, seed, n, log, tc, split, **k:
                        made.append((seed, n, split, k)) or f"table pool {n}")
    monkeypatch.setattr(downstream, "train_row", lambda c, tab, s, pool, name, ckpt, log:
                        trained.append((tab, s, pool, ckpt)))
    monkeypatch.setattr(downstream, "run_jobs", lambda tasks, tc, log: {n: fn(log) for n, fn in tasks})
    _, _, sc = downstream.parse_args(["--tiny", "--table", "downstream", "--train_scenes", "2", "--seed", "1"])
    tab = downstream.table_config(sc, "tiny")
    tab = replace(tab, run=replace(tab.run, out_dir=str(tmp_path)))
    monkeypatch.setattr(downstream, "table_config", lambda tc, preset: tab)
    cfg = CRISPConfig.preset("tiny")
    ckpts = downstream.pretrained_rows(cfg, sc, "tiny", "stack pool", [1, 2], lambda *a: None)
    assert made == [(1, 120, "train", {"interval": 1, "lidar_sweeps": 2})]
    assert {(s, pool) for _, s, pool, _ in trained} == {(1, "table pool 120"), (2, "table pool 120")}
    for row, (pre, sw) in downstream.ROWS.items():
        for s in (1, 2):
            want = "" if pre is None else os.path.join(tmp_path, "rows", rows.row_key(replace(cfg, **sw), tab, s,
                                                                                       cfg.history), "ckpt.pt")
            assert ckpts[row, s] == want


# --------------------------------------------------------------------------- checkpoints of earlier code

def test_a_checkpoint_with_the_earlier_flat_train_config_loads(tmp_path):
    """Earlier code stored one flat dict of 41 fields as train_config; no loader reads it, so --eval_only,
    --init and --resume take such a checkpoint as they take one of this code."""
    cfg = CRISPConfig.preset("tiny", **train.parse_args(["--tiny", *MODEL])[1])
    model = CRISP(cfg)
    path = str(tmp_path / "old" / "ckpt.pt")
    os.makedirs(tmp_path / "old")
    checkpoint.save_checkpoint(path, model, torch.optim.AdamW(model.parameters()), 0, cfg, train.PretrainConfig())
    ckpt = torch.load(path, weights_only=True)
    ckpt["train_config"] = {**cli.flatten(train.PretrainConfig()), "label_fraction": 1.0, "table": "",
                            "det_steps": 0, "det_boot": 2000, "plan_metric": "uniad", "label_efficiency": False}
    torch.save(ckpt, path)
    train.main(["--tiny", *MODEL, *RUN, "--camera_baseline", "false", "--eval_only", "--init", path,
                "--evaluate", "false", "--out_dir", str(tmp_path / "ev")])
    assert f"the model config is the checkpoint's ({path})" in (tmp_path / "ev" / "log.txt").read_text()
    finetune.main(["--tiny", *MODEL, *RUN, "--steps", "1", "--init", path, "--out_dir", str(tmp_path / "det")])
    assert (tmp_path / "det" / "ckpt_detect.pt").exists()
    train.main(["--tiny", *MODEL, *RUN, "--camera_baseline", "false", "--evaluate", "false", "--resume",
                "--out_dir", str(tmp_path / "old")])
    resumed = torch.load(path, weights_only=True)
    assert resumed["step"] == 2 and resumed["train_config"]["run"]["steps"] == 2   # this code's layout now
