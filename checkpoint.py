"""Checkpoints that survive crashes and full disks, loading with errors that name the file, the NaN guard,
and the run folder: one run per --out_dir, JSON without NaN.

    atomic_save / save_checkpoint   write to PATH.tmp, fsync, rename: the previous checkpoint survives
    load_checkpoint                 torch.load(weights_only=True) with a one-line error for a wrong file
    check_step_finite               the NaN guard, called before every optimizer step
    lock_run_dir                    out_dir/run.lock (pid, host): a second run on the folder is refused
    atomic_write_json / write_json  strict JSON (undefined numbers as null), written as atomic_save writes;
                                    write_json adds the commit (git_commit) and the run's time
    run_main                        a script's entry point: its one-line errors exit 1, nothing written

Used by every program (train.py, finetune.py, ablate.py, downstream.py).
"""
import atexit
import contextlib
import errno
import json
import math
import os
import random
import socket
import time
import zipfile
from dataclasses import asdict

import numpy as np
import torch


# Version of the weight layout in checkpoints. 2: TSA's and SCA's sampling_offsets / attention_weights rows
# in BEVFormer's order (bev.py). Checkpoints without it hold the earlier order and would load into permuted rows.
CHECKPOINT_FORMAT = 2


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or written; the message names the path (one line)."""


class DivergedError(RuntimeError):
    """A non-finite loss or gradient: the run stopped before the optimizer step (one-line message)."""


class Interrupted(RuntimeError):
    """SIGTERM / SIGINT: the run saved a checkpoint after its current step and stopped (one-line message)."""


def os_reason(e):
    """'no space left on device (ENOSPC)' for an OSError anywhere in e's chain, else e's first line."""
    for x in (e, e.__cause__, e.__context__):
        if isinstance(x, OSError) and x.errno:
            return f"{os.strerror(x.errno).lower()} ({errno.errorcode.get(x.errno, x.errno)})"
    return (str(e).splitlines() or [type(e).__name__])[0]


def atomic_save(obj, path):
    """torch.save(obj) to path.tmp, flush + fsync it, rename it over path, fsync the folder: neither a
    crash nor a power loss while saving costs the previous file. On a failed write (disk full, file
    too large, read-only disk) the partial .tmp is removed and CheckpointError names path and reason."""
    tmp = path + ".tmp"
    try:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)     # make the rename itself durable
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except (OSError, RuntimeError) as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise CheckpointError(f"could not save the checkpoint {path}: {os_reason(e)}") from None


def describe_file(path):
    """What a file that torch.load(weights_only=True) refused looks like, for the error message."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(512)
    if size == 0:
        return "an empty file (0 bytes)"
    if head.startswith(b"PK\x03\x04"):
        if not zipfile.is_zipfile(path):
            return f"a truncated or damaged torch archive ({size} bytes)"
        with zipfile.ZipFile(path) as z:
            if any(n.endswith("data.pkl") for n in z.namelist()):
                return "a torch archive holding objects other than tensors (refused: weights_only loading)"
        return "a zip archive that is not a torch checkpoint"
    if head.startswith(b"\x93NUMPY"):
        return "a NumPy .npy file"
    if head.startswith(b"\x80"):
        return "a pickle file (refused: only torch.save archives of tensors are loaded)"
    try:
        head.decode("utf-8")
        return f"a text file ({size} bytes)"
    except UnicodeDecodeError:
        return f"not a torch.save file ({size} bytes)"


def describe_loaded(ckpt):
    """None for a pretraining checkpoint (a dict with 'model' and 'config'), else what it is."""
    if not isinstance(ckpt, dict):
        return f"a {type(ckpt).__name__}, not a dict"
    if ckpt.get("task") == "detect":
        return ("a detection checkpoint (written by finetune.py: CRISPDetector weights, no forecasting "
                "decoder; evaluate it with finetune.py --eval_only --init PATH)")
    if "model" in ckpt and "config" in ckpt:
        return None
    if ckpt and all(torch.is_tensor(v) for v in ckpt.values()):
        return f"a bare state dict of {len(ckpt)} tensors, without the 'config' it was trained with"
    if "state_dict" in ckpt:
        return "an mmdet / torchvision-style checkpoint ('state_dict'; an image encoder goes to --img_ckpt)"
    return f"a dict with keys {sorted(map(str, ckpt))[:8]}"


def load_checkpoint(path, device="cpu", flag="--init"):
    """torch.load(weights_only=True) of a train.py pretraining checkpoint. CheckpointError, one line naming
    `flag`, the path, what the file is and what was expected, for a missing, empty, truncated or
    foreign file, a bare state dict or a detection checkpoint."""
    expected = "expected a pretraining checkpoint written by train.py (ckpt.pt: a dict with 'model' and 'config')"
    if not os.path.isfile(path):
        raise CheckpointError(f"{flag} {path}: no such file; {expected}")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception:                                    # torch raises EOFError, KeyError, RuntimeError, ...
        raise CheckpointError(f"{flag} {path}: {describe_file(path)}; {expected}") from None
    what = describe_loaded(ckpt) or check_format(ckpt)
    if what:
        raise CheckpointError(f"{flag} {path}: {what}; {expected}")
    return ckpt


def check_format(ckpt):
    """None for a checkpoint of this code's weight layout (CHECKPOINT_FORMAT), else why it is refused."""
    if ckpt.get("format", 1) != CHECKPOINT_FORMAT:
        return (f"weight layout format {ckpt.get('format', 1)}, this code reads {CHECKPOINT_FORMAT} (TSA / SCA "
                f"offset rows in BEVFormer's order since commit 9f42bfa; older checkpoints would load permuted)")
    return None


def save_checkpoint(path, model, opt, step, cfg, tc, history=()):
    """Atomic and durable (atomic_save): a crash, a power loss or a full disk while saving leaves the
    previous checkpoint intact. Everything in it loads with torch.load(weights_only=True). tc: the program's
    config (a dataclass), kept as train_config; no loader reads it back, so any layout of it loads."""
    state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "format": CHECKPOINT_FORMAT,
             "config": cfg.to_dict(), "train_config": asdict(tc), "history": list(history),
             "rng": {"torch": torch.get_rng_state(), "numpy": torch.from_numpy(np.random.get_state()[1].copy()),
                     "python": torch.tensor(random.getstate()[1], dtype=torch.int64)}}
    atomic_save(state, path)
    return path


def restore_rng(rng):
    torch.set_rng_state(rng["torch"])
    np.random.set_state(("MT19937", rng["numpy"].numpy().astype(np.uint32), 624, 0, 0.0))
    random.setstate((3, tuple(int(v) for v in rng["python"].tolist()), None))


def check_step_finite(loss, grad_norm, step, name, last_ckpt=None, log=None):
    """The NaN guard: DivergedError naming the step (also logged) unless the loss and the gradient norm
    are finite. Called before the optimizer step, so no non-finite value reaches the weights or a checkpoint."""
    if bool(torch.isfinite(loss) & torch.isfinite(grad_norm)):
        return
    kept = f"{last_ckpt[0]} (step {last_ckpt[1]}) is the last good checkpoint" if last_ckpt else \
        "no checkpoint was saved before it (--ckpt_every N saves every N steps)"
    msg = (f"[{name}] step {step}: non-finite loss {float(loss)} / gradient norm {float(grad_norm)}, "
           f"stopped before the optimizer step; {kept}; try a lower --lr or a longer --warmup")
    if log is not None:
        log(msg)
    raise DivergedError(msg)


# --------------------------------------------------------------------------- the run folder

def json_safe(obj):
    """obj with every NaN / inf float replaced by None (JSON null): the devkit leaves some TP errors
    undefined, and bare NaN tokens are not JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def atomic_write_json(obj, path, indent=1):
    """json.dump(json_safe(obj), allow_nan=False) to path.tmp, fsync, rename over path: a reader sees the
    old file or the whole new one, never a truncated one. CheckpointError names path and reason."""
    text = json.dumps(json_safe(obj), indent=indent, allow_nan=False)
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise CheckpointError(f"could not write {path}: {os_reason(e)}") from None


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:                              # another user's live process
        return True
    return True


def lock_run_dir(out_dir):
    """One run per output folder: create out_dir/run.lock (pid, host, start time) atomically (O_EXCL), removed
    when this process exits. A lock of a live process is refused with a SystemExit naming it; a lock of a dead
    process on this host, or one this process already holds (a script's main called again), is replaced. A lock
    from another host cannot be checked and is refused, with how to clear it."""
    path = os.path.join(out_dir, "run.lock")
    host, me = socket.gethostname(), os.getpid()
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                with open(path) as f:
                    pid, lock_host, started = f.read().split()[:3]
                pid = int(pid)
            except (OSError, ValueError):
                pid, lock_host, started = -1, host, "?"          # unreadable or half-written: stale
            if lock_host == host and (pid == me or pid < 0 or not _alive(pid)):
                with contextlib.suppress(FileNotFoundError):
                    os.remove(path)
                continue
            where = f"pid {pid} on {lock_host}" + ("" if lock_host == host else " (another host)")
            raise SystemExit(f"--out_dir {out_dir}: in use by another run ({where}, started {started}); wait for "
                             f"it to finish or pass another --out_dir (if that run is gone, remove {path})") from None
        with os.fdopen(fd, "w") as f:
            f.write(f"{me} {host} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        atexit.register(_unlock, path, me)
        return path
    raise SystemExit(f"--out_dir {out_dir}: could not take {path}")


def _unlock(path, pid):
    with contextlib.suppress(OSError, ValueError):
        with open(path) as f:
            if int(f.read().split()[0]) != pid:
                return
        os.remove(path)


_COMMIT = []


def git_commit():
    """The commit of the code that produced a result, "+dirty" when the tree has changes; None outside git.
    Read once per process, at its first call (setup_run makes it at the start of a run), so that a commit
    made while a long run goes on is not credited with its results."""
    if not _COMMIT:
        _COMMIT.append(_read_git_commit())
    return _COMMIT[0]


def _read_git_commit():
    import subprocess
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def write_json(out, path, log, t_start):
    """results / table JSON with the commit of the code that produced it (strict JSON, written atomically)."""
    out["commit"] = git_commit()
    out["total_seconds"] = time.time() - t_start
    atomic_write_json(out, path)
    log(f"total time {out['total_seconds']:.1f} s -> {path}")


def run_main(main, script):
    """A script's entry point: its one-line errors exit with status 1 and no results written."""
    try:
        main()
    except (CheckpointError, DivergedError, Interrupted) as e:
        raise SystemExit(f"{script}: {e}") from None
