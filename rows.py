"""The row cache that ablate.py and downstream.py share. A row is one CRISPConfig pretrained at one training
seed with a table's budget (ablate.TableConfig), its forecasts scored and its backbone finetuned for
detection; it lives in out_dir/rows/<row_key> and is trained once, by whichever program asks first.

    ROW_SOURCES                  the repository files a row's numbers depend on (sources.local_imports)
    row_key                      everything a row's numbers depend on, its code included
    train_row                    train.train for one row; an interrupted row resumes
    read_row, write_row          a finished row: row.json (written last) and det_preds.pt

A damaged entry is set aside (sources.set_aside) and recomputed.
"""
import hashlib
import json
import os
from dataclasses import asdict, replace

import torch

from checkpoint import CheckpointError, atomic_save, atomic_write_json
from pools import scene_config
from sources import local_imports, set_aside, source_hash
from train import train

# the files whose code a row's numbers depend on: ablate.py's rows (this file among them) and everything they
# run: model, data, world, training, finetuning
ROW_SOURCES = local_imports("ablate.py")


def row_key(cfg, tab, seed, render_history):
    """Everything a row's numbers depend on: rows with the same key (in any table, from either program) are
    trained once. The code (source_hash), the model config, the whole synthetic-world config (rendered at
    render_history), the budget and data of the table config `tab` (its detection label fraction included),
    the seeds, the device, the default dtype and the torch version."""
    run = {k: getattr(tab.run, k) for k in ("steps", "epochs", "batch_size", "lr", "weight_decay", "warmup",
                                            "grad_clip", "grad_accum", "device", "bf16")}
    pre = {k: getattr(tab.pre, k) for k in ("pretrain_interval", "lidar_sweeps", "img_ckpt", "img_ckpt_style")}
    world = asdict(scene_config(replace(cfg, history=render_history)))
    blob = json.dumps({"code": source_hash(ROW_SOURCES), "cfg": cfg.to_dict(), "world": world, "run": run,
                       "pre": pre, "data": asdict(tab.data), "det": asdict(tab.det), "det_steps": tab.det_steps,
                       "seed": seed, "base_seed": tab.run.seed, "render_history": render_history,
                       "dtype": str(torch.get_default_dtype()), "torch": torch.__version__}, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def train_row(cfg, tab, seed, pool, name, ckpt, log):
    """train.train for one row at training seed `seed`; an interrupted row (its ckpt.pt from --ckpt_every or a
    signal) resumes where it stopped, a finished one with 0 steps to go, a damaged ckpt.pt is set aside and the
    row starts over."""
    tab = replace(tab, run=replace(tab.run, seed=seed))
    resume = os.path.exists(ckpt)
    try:
        return train(cfg, tab, pool, name, ckpt, log, resume=resume)
    except CheckpointError as e:
        if not resume:
            raise
        log(f"[{name}] {e}: set aside as {ckpt}.damaged, the row starts over")
        os.replace(ckpt, ckpt + ".damaged")
        return train(cfg, tab, pool, name, ckpt, log)


ROW_FILES = ("row.json", "det_preds.pt")


def read_row(row_dir, tag, log):
    """(row.json, det_preds.pt) of a finished row, or None. A damaged entry (truncated, unreadable) is named in
    the log, set aside as *.damaged and recomputed."""
    files = [os.path.join(row_dir, f) for f in ROW_FILES]
    if not os.path.exists(files[0]):
        return None
    try:
        with open(files[0]) as f:
            res = json.load(f)
        return res, torch.load(files[1], map_location="cpu", weights_only=True)
    except Exception as e:                                # JSONDecodeError, EOFError, RuntimeError, OSError, ...
        set_aside(row_dir, files, e, tag, log)
        return None


def write_row(row_dir, res, dets):
    """A finished row: dets ({"preds", "gts"} of its detector) to det_preds.pt, then res to row.json, last: it
    marks the row finished."""
    atomic_save(dets, os.path.join(row_dir, ROW_FILES[1]))
    atomic_write_json(res, os.path.join(row_dir, ROW_FILES[0]), indent=None)
