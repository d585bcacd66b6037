"""Running on several processes: torchrun / DDP helpers and the forked-process map for CPU runs.

    dist_info, sync_batchnorm    torchrun's rank and world size; global-batch BatchNorm (CrossRankBatchNorm
                                 with gloo on CPU, torch's SyncBatchNorm on CUDA)
    StopSignals                  SIGTERM / SIGINT recorded, so that a training loop can finish its step and save
    fork_map, fork_list_map      jobs side by side in forked 1-thread processes: on 2 CPU cores two 1-thread
                                 trainings beat two 2-thread trainings in turn (small ops scale badly over threads)
"""
import contextlib
import os
import pickle
import queue as queue_mod
import signal
import threading
import time

import torch
import torch.distributed.nn as dist_nn
import torch.nn as nn
import torch.nn.functional as F

from checkpoint import CheckpointError, DivergedError, Interrupted


def dist_info():
    """(rank, world_size, local_rank) from torchrun's environment variables; (0, 1, 0) otherwise."""
    if "RANK" not in os.environ:
        return 0, 1, 0
    return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ.get("LOCAL_RANK", 0))


class CrossRankBatchNorm(nn.Module):
    """BatchNorm whose batch statistics are summed over all ranks (autograd-aware all_reduce), so
    that N processes compute exactly what one process computes on the global batch. Works with
    gloo on CPU, where torch's SyncBatchNorm does not; on CUDA train.py uses torch's."""

    def __init__(self, bn):
        super().__init__()
        self.eps, self.momentum = bn.eps, bn.momentum
        self.weight, self.bias = bn.weight, bn.bias
        self.register_buffer("running_mean", bn.running_mean)
        self.register_buffer("running_var", bn.running_var)
        self.register_buffer("num_batches_tracked", bn.num_batches_tracked)

    def forward(self, x):
        shape = (1, -1) + (1,) * (x.dim() - 2)
        if not self.training:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        dims = [0] + list(range(2, x.dim()))
        # (sum, sum of squares, count) per channel, summed over ranks: (2C + 1,)
        stats = torch.cat([x.sum(dims), (x * x).sum(dims), x.new_tensor([x.numel() / x.shape[1]])])
        stats = dist_nn.all_reduce(stats)
        C = x.shape[1]
        n = stats[-1].clamp(min=1)
        mean = stats[:C] / n
        var = (stats[C:2 * C] / n - mean * mean).clamp(min=0)
        with torch.no_grad():
            unbiased = var * n / (n - 1).clamp(min=1)
            self.running_mean.lerp_(mean, self.momentum)
            self.running_var.lerp_(unbiased, self.momentum)
            self.num_batches_tracked += 1
        return (x - mean.view(shape)) / torch.sqrt(var.view(shape) + self.eps) * self.weight.view(shape) \
            + self.bias.view(shape)


def sync_batchnorm(module, device):
    """Make every BatchNorm compute global-batch statistics across ranks."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        if isinstance(child, nn.modules.batchnorm._BatchNorm):
            setattr(module, name, CrossRankBatchNorm(child))
        else:
            sync_batchnorm(child, device)
    return module


class StopSignals:
    """Within the block, SIGTERM (what a cluster scheduler sends) and SIGINT (Ctrl-C) are recorded in .signum
    instead of ending the process, and passed on to the pids that `children()` lists; the old handlers come
    back on exit. Handlers can only be set from the main thread; elsewhere nothing changes."""
    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, children=None):
        self.children, self.signum, self.old = children, None, {}

    def _handle(self, signum, frame):
        self.signum = signum
        for pid in self.children() if self.children else ():
            with contextlib.suppress(ProcessLookupError):           # a job that has just ended
                os.kill(pid, signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)

    @property
    def name(self):
        return signal.Signals(self.signum).name if self.signum else None


def _fork_child(queue, name, fn, threads):
    """Forked worker of fork_map: runs fn(log) with `threads` threads; log lines and the result go to the
    parent through the queue."""
    try:
        torch.set_num_threads(threads)
        result = fn(lambda msg: queue.put(("log", name, msg)))
        # plain pickle bytes: the queue's pickler would pass tensors as file descriptors of shared
        # memory, which die with this process before the parent reads them
        queue.put(("done", name, pickle.dumps(result)))
    except BaseException as e:                             # noqa: BLE001 -- re-raised by the parent
        import traceback
        try:
            pickle.dumps(e)
        except Exception:                                  # noqa: BLE001
            e = None
        queue.put(("error", name, (e, traceback.format_exc())))


def fork_map(tasks, procs, log=print):
    """Run tasks [(name, fn)] with fn(log) -> picklable result, `procs` at a time in forked
    processes with the threads split among them -> {name: result}. Forked children share the rendered
    pools copy-on-write; each task is a pure function of its seeds, as in one process. The one-line
    errors of a run (CheckpointError, DivergedError, Interrupted, SystemExit) are re-raised in the parent,
    after the other jobs were sent SIGTERM and have ended (a training job saves its checkpoint first).
    A SIGTERM / SIGINT of the parent is passed on to the running jobs. procs <= 1: the tasks run here, in
    turn: a fork that keeps the parent's whole thread pool can deadlock in the child's first parallel op."""
    if procs <= 1:
        return {name: fn(log) for name, fn in tasks}
    import multiprocessing as mp
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    threads = max(1, torch.get_num_threads() // procs)
    log(f"running {len(tasks)} jobs {procs} at a time in forked processes, {threads} thread(s) each")
    todo, running, results = list(tasks), {}, {}
    with StopSignals(children=lambda: [p.pid for p in running.values()]):
        while todo or running:
            while todo and len(running) < procs:
                name, fn = todo.pop(0)
                running[name] = ctx.Process(target=_fork_child, args=(queue, name, fn, threads))
                running[name].start()
            kind, name, payload = queue.get()
            if kind == "log":
                log(payload)
                continue
            running.pop(name).join()
            if kind == "error":
                _stop_all(running, queue, log)
                exc, tb = payload
                if isinstance(exc, (CheckpointError, DivergedError, Interrupted, SystemExit)):
                    raise exc                              # the one-line errors of a run, as in one process
                raise RuntimeError(f"job {name} failed in its process:\n{tb}")
            results[name] = pickle.loads(payload)
    return results


def _stop_all(running, queue, log, timeout=120):
    """SIGTERM to the running jobs, then wait for them (their log lines still reach the log)."""
    for p in running.values():
        p.terminate()
    deadline = time.time() + timeout
    while running and time.time() < deadline:
        with contextlib.suppress(queue_mod.Empty):
            kind, name, payload = queue.get(timeout=1)
            if kind == "log":
                log(payload)
        for n in [n for n, p in running.items() if not p.is_alive()]:
            running.pop(n).join()


def fork_list_map(fn, items, procs, name="job"):
    """[fn(x) for x in items], the items dealt round-robin to `procs` forked processes (fork_map):
    the same list, in the same order."""
    procs = max(1, min(procs, len(items)))
    if procs == 1:
        return [fn(x) for x in items]
    parts = [items[k::procs] for k in range(procs)]
    done = fork_map([(f"{name} {k}", lambda lg, p=p: [fn(x) for x in p]) for k, p in enumerate(parts)],
                    procs, log=lambda *_: None)
    out = [None] * len(items)
    for k in range(procs):
        out[k::procs] = done[f"{name} {k}"]
    return out


def cpu_procs(run, n_jobs):
    """How many jobs run side by side (run: a cli.RunConfig): --procs, else 2 on a CPU with >= 2 threads in
    one process."""
    procs = run.procs or (2 if run.device == "cpu" and dist_info()[1] == 1 and torch.get_num_threads() >= 2 else 1)
    return max(1, min(procs, n_jobs))
