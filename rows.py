"""The row cache that ablate.py and downstream.py share. A row is one CRISPConfig pretrained at one training
seed with a table's budget (ablate.TableConfig), its forecasts scored and its backbone finetuned for
detection; it lives in out_dir/rows/<row_key> and is trained once, by whichever program asks first.

    local_imports, source_hash   the repository files a program imports, and a hash of their source
    row_key                      everything a row's numbers depend on, its code included
    train_row                    train.train for one row; an interrupted row resumes
    read_row, write_row          a finished row: row.json (written last) and det_preds.pt
    set_aside                    a damaged cache entry named in the log and renamed *.damaged
"""
import ast
import hashlib
import json
import os
from dataclasses import asdict, replace

import torch

from checkpoint import CheckpointError, atomic_save, atomic_write_json
from pools import scene_config
from train import train

SOURCE_DIR = os.path.dirname(os.path.abspath(__file__))


def local_imports(start, root=SOURCE_DIR):
    """The repository files that `start` imports, directly or through each other (itself included), as paths
    relative to root (a head is "heads/track.py"), sorted: every file whose code a row's numbers can depend on,
    so that a new or moved module cannot be left out by hand."""
    def files_of(node):                                # the candidate files of one import statement
        if isinstance(node, ast.Import):
            return [a.name.replace(".", "/") + ".py" for a in node.names]
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            base = node.module.replace(".", "/")
            return [base + ".py"] + [f"{base}/{a.name}.py" for a in node.names]   # `from heads import track`
        return []
    seen, todo = set(), [start]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        with open(os.path.join(root, name)) as f:
            tree = ast.parse(f.read())
        todo += [p for n in ast.walk(tree) for p in files_of(n) if os.path.isfile(os.path.join(root, p))]
    return tuple(sorted(seen))


# the files whose code a row's numbers depend on: ablate.py's rows (this file among them) and everything they
# run: model, data, world, training, finetuning
ROW_SOURCES = local_imports("ablate.py")


def source_hash(files=ROW_SOURCES):
    """sha1 over the source of `files` (in SOURCE_DIR): a row trained by other code gets another key."""
    h = hashlib.sha1()
    for name in files:
        with open(os.path.join(SOURCE_DIR, name), "rb") as f:
            h.update(name.encode() + b"\0" + f.read())
    return h.hexdigest()


def row_key(cfg, tab, seed, render_history):
    """Everything a row's numbers depend on: rows with the same key (in any table, from either program) are
    trained once. The code (source_hash), the model config, the whole synthetic-world config (rendered at
    render_history), the budget and data of the table config `tab` (its detection label fraction included),
    the seeds, the device, the default dtype and the torch version."""
    run = {k: getattr(tab.run, k) for k in ("steps", "epochs", "batch_size", "lr", "weight_decay", "warmup",
                                            "grad_clip", "grad_accum", "device", "bf16")}
    pre = {k: getattr(tab.pre, k) for k in ("pretrain_interval", "lidar_sweeps", "img_ckpt", "img_ckpt_style")}
    world = asdict(scene_config(replace(cfg, history=render_history)))
    blob = json.dumps({"code": source_hash(), "cfg": cfg.to_dict(), "world": world, "run": run, "pre": pre,
                       "data": asdict(tab.data), "det": asdict(tab.det), "det_steps": tab.det_steps, "seed": seed,
                       "base_seed": tab.run.seed, "render_history": render_history,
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


def set_aside(entry, files, err, tag, log):
    """A damaged cache entry (the error `err` reading it): named in the log, its `files` renamed *.damaged so
    that the row is recomputed and the bad copy kept for a look."""
    log(f"[{tag}] damaged cache entry {entry} ({type(err).__name__}: {(str(err).splitlines() or [''])[0]}): "
        f"set aside as *.damaged, the row is recomputed")
    for f in files:
        if os.path.exists(f):
            os.replace(f, f + ".damaged")


def write_row(row_dir, res, dets):
    """A finished row: dets ({"preds", "gts"} of its detector) to det_preds.pt, then res to row.json, last: it
    marks the row finished."""
    atomic_save(dets, os.path.join(row_dir, ROW_FILES[1]))
    atomic_write_json(res, os.path.join(row_dir, ROW_FILES[0]), indent=None)
