"""The metrics of a resample from work done once: TrackingScenes, MotionMatches and summarise's resample path give
exactly (==, NaN equal to NaN) what evaluate_tracking, evaluate_motion and metrics_on compute afresh on the
resample's scenes or samples."""
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import stack_eval
from crisp import CRISPConfig
from data import SyntheticScenes
from heads.motion import MotionMatches, evaluate_motion
from heads.track import TrackingScenes, evaluate_tracking
from pools import scene_config
from road_users import CLASSES
from test_downstream import HW, oracle_output
from test_motion import random_scene


def same(a, b):
    """Exact equality of nested metric dicts / lists; NaN equals NaN, None only None."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if a is None or b is None:
        return a is b
    return a == b or (math.isnan(a) and math.isnan(b))


class Forgetful(dict):
    """A memo that keeps nothing: every scene's accumulation is recomputed at every threshold."""

    def __setitem__(self, key, value):
        pass


def tracking_scene(rng, n_classes=4):
    """One scene: objects of random classes moving straight, each GT present with probability 0.85 per frame (gaps
    for the interpolation); predictions near 80 % of them with a 15 % chance of another id (id switches), a few
    false positives, some with another class; scores rounded to 0.1 (ties)."""
    F, n = int(rng.integers(2, 8)), int(rng.integers(1, 8))
    pos, vel, lab = rng.uniform(-30, 30, (n, 2)), rng.normal(0, 1, (n, 2)), rng.integers(0, n_classes, n)
    preds, gts = [], []
    for f in range(F):
        xy = pos + f * vel
        gi = np.flatnonzero(rng.random(n) < 0.85)
        gts.append({"boxes": xy[gi], "labels": lab[gi], "track_ids": gi})
        pi = np.flatnonzero(rng.random(n) < 0.8)
        n_fp = int(rng.integers(0, 3))
        plab = np.where(rng.random(len(pi)) < 0.9, lab[pi], rng.integers(0, n_classes, len(pi)))
        near = xy[pi] + rng.normal(0, 0.7, (len(pi), 2))
        ids = 10 * pi + (rng.random(len(pi)) < 0.15)
        preds.append({"boxes": np.concatenate([near, rng.uniform(-30, 30, (n_fp, 2))]),
                      "labels": np.concatenate([plab, rng.integers(0, n_classes, n_fp)]),
                      "track_ids": np.concatenate([ids, 1000 + 10 * f + np.arange(n_fp)]),
                      "scores": rng.random(len(pi) + n_fp).round(1)})
    return preds, gts


def resamples(rng, n):
    """All scenes in order, the same shuffled, one scene alone, and draws with replacement (the first with scene 0
    twice)."""
    dup = [0, 0] + rng.integers(0, n, max(n - 2, 0)).tolist()
    return [list(range(n)), rng.permutation(n).tolist(), [n - 1], dup] + [rng.integers(0, n, n) for _ in range(3)]


def test_tracking_scenes_score_any_resample_as_evaluate_tracking_does():
    names = ("car", "truck", "pedestrian", "cyclist")
    counts, switches, partial = set(), 0, 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        scenes = [tracking_scene(rng) for _ in range(int(rng.integers(2, 6)))]
        P, G = [s[0] for s in scenes], [s[1] for s in scenes]
        ts = TrackingScenes(P, G, names)
        fresh = TrackingScenes(P, G, names)
        fresh.memo = Forgetful()
        for idx in resamples(rng, len(scenes)):
            got = ts.metrics(idx)                     # its memo kept from the resamples before
            assert same(got, evaluate_tracking([P[i] for i in idx], [G[i] for i in idx], names)), (seed, idx)
            assert same(got, fresh.metrics(idx)), (seed, idx)
            switches += got["IDS"] > 0
            partial += 0 < got["AMOTA"] < 1
        assert same(ts.metrics(), evaluate_tracking(P, G, names))
        counts |= {(seed,) + k[:2] for k in ts.memo if sum(j[:2] == k[:2] for j in ts.memo) > 1}
    # not degenerate: id switches, AMOTA strictly inside (0, 1), and a scene's class accumulated at several
    # numbers of kept predictions (a memo keyed on the scene and class alone would be wrong there)
    assert switches >= 15 and partial >= 30 and len(counts) >= 40


def test_tracking_scenes_refuse_bad_indices():
    P, G = tracking_scene(np.random.default_rng(0))
    ts = TrackingScenes([P], [G], ("car", "truck", "pedestrian", "cyclist"))
    for bad in ([], [1], [-1], [0.0]):
        with pytest.raises(ValueError, match="scene_indices"):
            ts.metrics(bad)


def test_motion_matches_score_any_resample_as_evaluate_motion_does():
    matched = 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        samples = [random_scene(rng, int(rng.integers(1, 9)), int(rng.integers(0, 12)))
                   for _ in range(int(rng.integers(2, 7)))]
        P, G = [s[0] for s in samples], [s[1] for s in samples]
        mm = MotionMatches(P, G)
        for idx in resamples(rng, len(samples)):
            got = mm.metrics(idx)
            assert same(got, evaluate_motion([P[i] for i in idx], [G[i] for i in idx])), (seed, idx)
            matched += sum(r is not None and r["n_match"] > 0 and r["minADE"] not in (0.0, 1.0)
                           for t in got.values() for r in t.values())
        assert same(mm.metrics(), evaluate_motion(P, G))
    assert matched >= 40                                         # the forecast errors are not the no-match 1
    with pytest.raises(ValueError, match="indices"):
        mm.metrics([len(samples)])


def noisy_output(s, hw, pc_range, rng):
    """oracle_output made imperfect: boxes jittered (up to ~1 m), a quarter of them dropped, scores on a 0.1 grid
    (ties), a few track ids changed (id switches), the forecast off by a random walk."""
    o = oracle_output(s, hw, pc_range)
    K = len(s["boxes"])
    keep = torch.as_tensor(rng.random(K) < 0.75)
    boxes = s["boxes"].clone()
    boxes[:, :2] += torch.as_tensor(rng.normal(0, 0.4, (K, 2)), dtype=boxes.dtype)
    scores = torch.as_tensor(rng.integers(4, 11, K) / 10, dtype=torch.float32)
    ids = s["track_ids"] + 100 * torch.as_tensor(rng.random(K) < 0.1)
    traj = o["traj"] + torch.as_tensor(rng.normal(0, 0.5, o["traj"].shape).cumsum(-2), dtype=o["traj"].dtype)
    o["dets"] = {"boxes": boxes[keep], "scores": scores[keep], "labels": s["labels"][keep],
                 "attributes": s["attributes"][keep]}
    o["tracks"] = {"boxes": boxes[keep], "scores": scores[keep], "labels": s["labels"][keep], "track_ids": ids[keep]}
    o["traj"], o["mode_scores"] = traj[keep], o["mode_scores"][keep]
    return o


@pytest.fixture(scope="module")
def records():
    """Two rows x two seeds of noisy records on 4 synthetic scenes of 4 samples."""
    cfg = CRISPConfig.preset("tiny")
    ds = SyntheticScenes(replace(scene_config(cfg), map_hw=HW, n_future=1, n_keyframes=6), seed=5, n_scenes=4, stride=1)
    scenes = [[ds[i] for i in ds.scene_samples(c)] for c in range(4)]
    rng = np.random.default_rng(0)
    return {(r, s): [[stack_eval.frame_record(noisy_output(x, HW, cfg.pc_range, rng), x, cfg.pc_range, HW, 0.5, CLASSES)
                      for x in sc] for sc in scenes] for r in ("a", "b") for s in (0, 1)}


def test_summarise_resamples_are_metrics_on_afresh(records, monkeypatch):
    """summarise's table and each bootstrap resample (its per-row, per-seed metrics on the drawn scenes, in their
    order, repeats included) equal metrics_on recomputed from the records, its tracking without any memo."""
    seen = []

    def serial(fn, items, procs, name="job"):              # the resamples in this process, their results kept
        out = [fn(x) for x in items]
        seen.extend(zip(items, out))
        return out
    monkeypatch.setattr(stack_eval, "fork_list_map", serial)
    rows, seeds = ["a", "b"], [0, 1]
    summ = stack_eval.summarise(records, rows, seeds, 6, "uniad", log=lambda *_: None)

    def devkit_tracking(preds, gts, names):                # afresh: each scene accumulated at every threshold
        ts = TrackingScenes(preds, gts, names)
        ts.memo = Forgetful()
        return ts.metrics()
    monkeypatch.setattr(stack_eval, "evaluate_tracking", devkit_tracking)
    for r in rows:
        assert same(summ[r]["per_seed"], [stack_eval.metrics_on(records[r, s]) for s in seeds])
    assert len(seen) == 6
    assert any(len(set(d[1].tolist())) < len(d[1]) for d, _ in seen)          # a scene drawn twice
    assert any(list(d[1]) != sorted(d[1]) for d, _ in seen)                   # scenes out of order
    for draw, res in seen:
        for r in rows:
            want = [stack_eval.metrics_on([records[r, s][c] for c in draw[1]]) for s in seeds]
            assert same(res[r], want), (r, draw)
    # not degenerate: the tracking and motion columns vary over the resamples, strictly inside their ranges
    amota = {res[r][i]["AMOTA"] for _, res in seen for r in rows for i in range(2)}
    ade = {res[r][i]["minADE"] for _, res in seen for r in rows for i in range(2)}
    assert len(amota) > 5 and all(0 < v < 100 for v in amota) and len(ade) > 5 and all(0 < v < 1 for v in ade)
