"""The paper's ablation tables in miniature: every row x several training seeds, with paired intervals.

    python ablate.py --tiny --table component      # ViDAR -> + radar-enhanced TSA -> + multimodal rendering
                                                   # -> + enhanced radar encoder (= CRISP), 3 seeds
    python ablate.py --tiny --table radar_encoder  # PointPillars -> + Eq. (3) -> + Eq. (4)
    python ablate.py --tiny --table tsa            # standard TSA -> + gated radar conditioning -> + temporal gating
    python ablate.py --tiny --table rendering      # adaptive scalar weight / full gating / innovation gating
    python ablate.py --tiny --table history        # 0 s / 1 s / 3 s of history
    python ablate.py --tiny --table component --seeds 2 --det_boot 500    # faster, resolves less (see below)
    python ablate.py --ablation --data nuscenes --dataroot /data/nuscenes --table component   # at scale

Each row and seed is pretrained (train.train) on the same pool with the same budget, scored per held-out
scene (CD, AEE), and its backbone finetuned for detection on a fixed --label_fraction of the labels (tiny:
1/4; finetune.train_detector) and scored (mAP, NDS, mAVE, and mAVE_zero, the mAVE of the same boxes with zero
velocity). The table prints mean +- std over seeds and each row's paired difference from the row above with
two 95% intervals: the seed-and-scene t interval (stats.seed_scene_interval), which marks a primary column
(PRIMARY) resolved after Holm-Bonferroni over the table's primary tests, and the percentile bootstrap over
seeds and scenes jointly, shown for comparison (with 3 seeds it covers ~80% where seeds matter: test_stats
measures both).
Rows are cached under out_dir/rows/<key> (rows.py), so tables that share a row, and downstream.py's table,
train it once. The flags are TableConfig's (below) and CRISPConfig's.

Time, 2-core CPU, at the defaults (3 seeds, 2000 detection resamples, the bootstrap recomputing mAP on
each): 25-35 minutes a table, 34 for the component table (docs/ablations.md).
--seeds 2 --det_boot 500 is the faster setting; with 2 seeds the seed-to-seed t has 1 degree of freedom
(quantile 12.7), so only large effects resolve.
"""
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from checkpoint import git_commit, run_main, write_json
from cli import ABLATION_RECIPE, PAPER_RECIPE, DataConfig, RunConfig, positive, setup_run
from cli import parse_args as parse_flags
from finetune import DetectSetup, class_names_for, predict_detections, train_detector
from forecast_eval import evaluate
from heads.nuscenes_eval import DetectionMatches
from parallel import cpu_procs, fork_list_map, fork_map
from pools import DATA_FIELDS, make_pool
from rows import read_row, row_key, train_row, write_row
from stats import bootstrap_draws, holm_resolve, mean_std, paired_summary, percentile_interval, seed_scene_interval
from train import CAMERA_ONLY, PretrainSetup

# The paper's ablation tables (Sec. 4.4), row name -> CRISPConfig switches on top of the preset. Rows run
# in order; the paired differences compare each row with the one above it.
TABLES = {
    "component": {      # Table "ablation_main": cumulative
        "ViDAR (camera-only)": CAMERA_ONLY,
        "+ radar-enhanced TSA": dict(rendering="latent", ego_aware=False, calibrate=False),
        "+ multimodal feature rendering": dict(ego_aware=False, calibrate=False),
        "+ enhanced radar encoder": dict(),
    },
    "radar_encoder": {  # Table "ablation_radar_encoder": cumulative, the rest of CRISP as is
        "PointPillars": dict(ego_aware=False, calibrate=False),
        "+ ego-motion awareness": dict(calibrate=False),
        "+ residual spatial calibration": dict(),
    },
    "tsa": {            # Table "ablation_tsa": cumulative
        "standard TSA": dict(radar_prime=False, temporal_gate=False),
        "+ gated radar conditioning": dict(temporal_gate=False),
        "+ temporal gating": dict(),
    },
    "rendering": {      # Table "ablation_rendering": alternatives for the fusion in multimodal rendering
        "adaptive scalar weight": dict(fusion="scalar"),
        "full gating": dict(fusion="full"),
        "innovation gating": dict(),
    },
    "history": {        # the history horizons of Table "pc_forecasting" (frames 0.5 s apart)
        "0 s": dict(history=0),
        "1 s": dict(history=2),
        "3 s": dict(history=6),
    },
}


@dataclass
class TableConfig:
    """ablate.py's flags besides CRISPConfig's: every row is pretrained (pre) and finetuned for detection (det)
    with the same budget (run) and data."""
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    pre: PretrainSetup = field(default_factory=PretrainSetup)
    det: DetectSetup = field(default_factory=DetectSetup)
    table: str = ""                  # a table of TABLES: component, radar_encoder, tsa, rendering, history
    seeds: int = 3                   # every row is trained at training seeds --seed, --seed + 1, ...
    det_steps: int = 0               # detection finetuning steps per row (0 = as many as pretraining)
    det_boot: int = 2000             # bootstrap resamples of the detection differences (mAP recomputed on each)

    def check(self, cfg, over=()):
        """Refuse flags that cannot work, before anything is trained or written -> (cfg, notes)."""
        self.run.check()
        cfg, notes = self.data.check(cfg, over)
        self.pre.check(cfg)
        self.det.check()
        if self.table not in TABLES:
            raise SystemExit(f"--table: expected one of {sorted(TABLES)}, got {self.table!r}")
        positive("seeds", self.seeds)
        if self.det_steps < 0:
            raise SystemExit(f"--det_steps: expected >= 0, got {self.det_steps}")
        if self.det_boot < 2:
            raise SystemExit(f"--det_boot: expected >= 2 resamples, got {self.det_boot}")
        return cfg, notes


# Budget per preset (flags override). tiny: 100 pretraining steps x batch 4 at lr 6e-3 (the quick start's lr,
# tuned at its own budget on validation seed 555, carried over unswept) and 40 detection steps at the same lr
# per row on the first 1/4 of 120 scenes. The nuScenes presets finetune on all of every 4th train sample
# (ablation: --detect_interval 4). 3 training seeds per row: with 2, the seed-to-seed t interval has 1 degree of
# freedom.
TABLE_BUDGET = {"tiny": dict(steps=100, warmup=10, lr=6e-3, train_scenes=120, det_steps=40, label_fraction=0.25,
                             out_dir="out/ablation"),
                "paper": PAPER_RECIPE, "ablation": ABLATION_RECIPE}


def parse_args(argv=None):
    """-> (preset, model flags given, TableConfig): ablate.py's command line (cli.parse_args)."""
    return parse_flags(argv, TableConfig, TABLE_BUDGET, "ablate.py", __doc__)


HORIZONS = (1.0, 2.0, 3.0)                           # the paper's CD / AEE columns, s
INTERVAL_NOTE = ("lo, hi, p: 95% seed-and-scene t interval (stats.seed_scene_interval: seed-to-seed and scene "
                 "standard errors, each times its t quantile, n_seeds - 1 and n_scenes - 1 df, in quadrature); "
                 "resolved: primary columns only, Holm-Bonferroni over the table's primary tests at alpha 0.05; "
                 "bootstrap: 95% percentile bootstrap over training seeds and held-out scenes jointly, for "
                 "comparison (it undercovers with few seeds)")


DET_COLUMNS = ("mAP", "NDS", "mAVE")
# The columns each table is judged on: CD at the paper's horizons and mAP. A primary column is called
# resolved only after Holm-Bonferroni over every primary test of the table (each step x each primary
# column, alpha 0.05); every other column is exploratory.
PRIMARY = ("CD@1s", "CD@2s", "CD@3s", "mAP")
ALPHA = 0.05


def detection_resamples(preds, gts, class_names, draws, procs=1):
    """The detection columns of every row and training seed, on all held-out scenes and on the scenes of
    each resample (mAP, NDS, mAVE are not means over scenes: each is recomputed). preds: per row, per seed,
    the per-scene predictions; gts: the per-scene ground truth; draws: stats.bootstrap_draws. Every seed is
    evaluated on every resample, so the rows share the resamples. procs: forked processes.
    -> (full (rows, seeds, columns), resampled (draws, rows, seeds, columns))."""

    # each scene's matches are computed once per row and seed (DetectionMatches); a resample only pools them
    matches = [[DetectionMatches(p, gts, class_names) for p in row] for row in preds]

    def on(ni):
        return np.array([[[m.metrics(ni)[k] for k in DET_COLUMNS] for m in row] for row in matches], np.float64)
    full = on(range(len(gts)))
    return full, np.array(fork_list_map(lambda d: on(d[1]), draws, procs, "bootstrap"))


def detection_step(full, resampled, draws, a, b, level=0.95):
    """Row b - row a of detection_resamples' arrays, per detection column: stats.seed_scene_interval of the
    per-seed differences on all scenes, with scene_var the variance over the resamples of the seed-mean
    difference (every seed, the resample's scenes), and bootstrap [lo, hi]: the percentile interval of the
    joint resamples (the mean over the resample's drawn seeds, a seed drawn twice counted twice)."""
    d_full, d_res = full[b] - full[a], resampled[:, b] - resampled[:, a]          # (seeds, cols), (draws, ..)
    lo, hi = percentile_interval([d_res[k, si].mean(0) for k, (si, _) in enumerate(draws)], level)
    n_scenes = len(draws[0][1])
    out = {}
    for j, k in enumerate(DET_COLUMNS):
        out[k] = seed_scene_interval(d_full[:, j], float(d_res[:, :, j].mean(1).var(ddof=1)), n_scenes, level)
        out[k]["bootstrap"] = [float(lo[j]), float(hi[j])]
    return out


def detection_difference(preds_a, preds_b, gts, class_names, n_boot=2000, seed=0, level=0.95, procs=1):
    """Paired differences b - a of the detection columns of two rows (preds_a / preds_b: per seed, the
    per-scene predictions) -> {metric: detection_step's dict}; the resamples are bootstrap_draws(seed)."""
    if n_boot < 2:
        raise ValueError(f"detection_difference: expected n_boot >= 2 resamples, got {n_boot}")
    draws = bootstrap_draws(len(preds_a), len(gts), n_boot, seed)
    full, res = detection_resamples([preds_a, preds_b], gts, class_names, draws, procs)
    return detection_step(full, res, draws, 0, 1, level)


def with_history(sample, h):
    """The sample with only its last h + 1 input frames (h history frames); the oldest kept frame's
    hist_cur_to_prev becomes the identity, as for a sample rendered with history h."""
    T = sample["images"].shape[0]
    if not 0 <= h < T:
        raise ValueError(f"with_history: expected 0 <= h < {T} input frames, got {h}")
    out = dict(sample)
    for k in ("images", "lidar2img", "ego_state"):
        out[k] = sample[k][T - h - 1:]
    out["radar"] = sample["radar"][T - h - 1:]
    hc = sample["hist_cur_to_prev"][T - h - 1:].clone()
    hc[0] = torch.eye(4)
    out["hist_cur_to_prev"] = hc
    return out


class HistoryView(torch.utils.data.Dataset):
    """A pool whose samples keep only h history frames (with_history), for the history table."""

    def __init__(self, pool, h):
        self.pool, self.h = pool, h

    def __len__(self):
        return len(self.pool)

    def __getitem__(self, i):
        return with_history(self.pool[i], self.h)


def _det_metrics(metrics):
    """The detection columns of the ablation tables from evaluate_detector's result."""
    return {k: float(metrics[k]) for k in ("mAP", "NDS", "mAVE", "mAVE_zero", "mATE", "mASE", "mAOE")}


def run_row(cfg, tab, seed, pool, val_pool, det_pool, name, row_dir, log, class_names):
    """Pretrain one row with training seed `seed`, evaluate its forecasts per scene, finetune its backbone
    for detection on the first --label_fraction of det_pool and evaluate. Cached in row_dir (rows.write_row:
    row.json last, so a row without it is trained again)."""
    cached = read_row(row_dir, f"{name} seed {seed}", log)
    if cached is not None:
        return cached
    os.makedirs(row_dir, exist_ok=True)
    t0, c0 = time.time(), time.process_time()
    ckpt = os.path.join(row_dir, "ckpt.pt")
    model, train_s, _ = train_row(cfg, tab, seed, pool, f"{name} s{seed}", ckpt, log)
    t1 = time.time()
    fc, _ = evaluate({name: model}, val_pool, cfg, log=log)
    del model
    t2 = time.time()
    run = tab.run
    det_steps = tab.det_steps or (math.ceil(run.epochs * len(pool) / run.batch_size) if run.epochs > 0 else run.steps)
    run_det = replace(run, seed=seed, steps=det_steps, warmup=max(1, min(run.warmup, det_steps // 5)), epochs=0.0)
    det, r = train_detector(cfg, run_det, det_pool, val_pool, ckpt, tab.det.label_fraction, log,
                            tab.det.backbone_lr_mult, name=f"{name} s{seed} detect", class_names=class_names)
    preds, gts, _ = predict_detections(det, val_pool, run.batch_size)
    res = {"seed": seed, "cd": fc[name]["cd"], "aee": fc[name]["aee"], "cd_per_scene": fc[name]["cd_per_scene"],
           "aee_per_scene": fc[name]["aee_per_scene"], "static": fc["static"]["cd"],
           **_det_metrics(r["metrics"]), "labelled_scenes": r["labelled_scenes"], "detect_steps": det_steps,
           "pretrain_seconds": train_s, "eval_seconds": t2 - t1, "detect_seconds": time.time() - t2,
           "row_seconds": time.time() - t0, "row_cpu_seconds": time.process_time() - c0, "commit": git_commit()}
    write_row(row_dir, res, {"preds": preds, "gts": gts})
    return res, {"preds": preds, "gts": gts}


def table_pools(cfg, tab, rows, log):
    """One rendering for every row, with the rows' data settings (they must agree), at the largest history
    of the table (the history rows slice it: HistoryView). -> (render_history, pool, val_pool, det_pool).
    Detection finetunes on the first --label_fraction of det_pool: synthetic, the pretraining pool (tiny: 1/4
    of its scenes); nuScenes, every --detect_interval-th train sample (the ablation preset: 4, all labelled)."""
    row_cfgs = [replace(cfg, **sw) for sw in rows.values()]
    mixed = [f for f in DATA_FIELDS if f != "history" and len({json.dumps(getattr(c, f)) for c in row_cfgs}) > 1]
    if mixed:
        raise SystemExit(f"--table {tab.table}: its rows must share the data settings {mixed} (only history may "
                         f"differ: the rows are trained and scored on one rendering)")
    render_h = max(c.history for c in row_cfgs)
    base = replace(cfg, **{**{f: getattr(row_cfgs[0], f) for f in DATA_FIELDS}, "history": render_h})
    pool = make_pool(base, tab.run.seed, tab.data.train_scenes, log, tab, "train", interval=tab.pre.pretrain_interval,
                     lidar_sweeps=tab.pre.lidar_sweeps)
    val_pool = make_pool(base, tab.data.val_seed, tab.data.val_scenes, log, tab, "val")
    det_pool = pool
    if tab.data.data == "nuscenes":
        det_pool = make_pool(base, tab.run.seed, tab.data.train_scenes, log, tab, "train",
                             interval=tab.det.detect_interval)
    return render_h, pool, val_pool, det_pool


def summarise(rows, out_rows, preds, gts, cols, horizons, tab, class_names):
    """Per row: mean +- std over seeds of the paper's columns (and mAVE_zero beside mAVE), and the paired
    difference from the row above, both intervals per column (stats.paired_summary, detection_step); then
    stats.holm_resolve marks the primary columns."""
    names = list(rows)
    for name in names:
        per = out_rows[name]["seeds"]
        summ = {}
        for k in cols:
            summ[f"CD@{horizons[k]:g}s"] = mean_std([p["cd"][k] for p in per])
            summ[f"AEE@{horizons[k]:g}s"] = mean_std([p["aee"][k] for p in per])
        for m in DET_COLUMNS + ("mAVE_zero",):
            summ[m] = mean_std([p[m] for p in per])
        out_rows[name]["mean_std"] = summ
    if len(names) < 2:
        return
    # one set of resamples for every step: each row's metrics are computed once per resample
    draws = bootstrap_draws(len(preds[names[0]]), len(gts), tab.det_boot, seed=0)
    full, res = detection_resamples([preds[n] for n in names], gts, class_names, draws, cpu_procs(tab.run, 2))
    for j in range(1, len(names)):
        prev, per = out_rows[names[j - 1]]["seeds"], out_rows[names[j]]["seeds"]
        diff = {}
        for k in cols:
            for metric in ("cd", "aee"):
                a = np.array([p[f"{metric}_per_scene"][k] for p in prev])
                b = np.array([p[f"{metric}_per_scene"][k] for p in per])
                diff[f"{metric.upper()}@{horizons[k]:g}s"] = paired_summary(a, b, seed=j)
        diff.update(detection_step(full, res, draws, j - 1, j))
        out_rows[names[j]]["diff_vs_previous"] = diff
    holm_resolve([out_rows[n]["diff_vs_previous"] for n in names[1:]], PRIMARY, ALPHA)


def check_row_flags(rows, over, log):
    """A model flag given explicitly that a row sets to another value is refused (the row would silently
    override it); every row's switches are logged."""
    clash = [f"row '{name}' sets {k}={v!r}, the command line {k}={over[k]!r}" for name, sw in rows.items()
             for k, v in sw.items() if k in over and over[k] != v]
    if clash:
        raise SystemExit(f"--table: {'; '.join(clash)}. A table's rows set these switches themselves: drop the "
                         f"flag{'s' if len(clash) > 1 else ''}, or train that configuration with train.py")
    for name, sw in rows.items():
        log(f"row '{name}': " + (f"{json.dumps(sw)} on top of the config" if sw else "the config as logged"))


def run_table(cfg, tab, log, t_start, over=()):
    """--table NAME: every row of TABLES[NAME] x --seeds training seeds, same data and budget; prints the
    paper's columns and the paired differences; writes ablation_<NAME>.json. `over`: the model flags given
    explicitly (check_row_flags). Rows already finished in out_dir are reused, interrupted ones resumed."""
    class_names = class_names_for(tab.data)
    rows = TABLES[tab.table]
    check_row_flags(rows, over, log)
    horizons = [0.5 * (k + 1) for k in range(cfg.n_future_eval)]
    cols = [horizons.index(h) for h in HORIZONS if h in horizons]
    render_h, pool, val_pool, det_pool = table_pools(cfg, tab, rows, log)
    seeds = [tab.run.seed + k for k in range(tab.seeds)]
    jobs = {}                                            # (name, seed) -> the arguments of run_row
    for name, sw in rows.items():
        row_cfg = replace(cfg, **sw)
        tr, va, de = pool, val_pool, det_pool
        if row_cfg.history != render_h:
            tr, va, de = (HistoryView(p, row_cfg.history) for p in (pool, val_pool, det_pool))
        for s in seeds:
            d = os.path.join(tab.run.out_dir, "rows", row_key(row_cfg, tab, s, render_h))
            jobs[name, s] = (row_cfg, tab, s, tr, va, de, name, d)
    todo = [k for k, a in jobs.items() if read_row(a[-1], f"{k[0]} seed {k[1]}", log) is None]
    procs = cpu_procs(tab.run, len(todo))
    if procs > 1 and tab.run.device == "cpu":            # rows side by side, 1 thread each; results cached
        def task(a):
            return lambda lg: run_row(*a, lg, class_names) and None
        fork_map([(f"{k[0]} s{k[1]}", task(jobs[k])) for k in todo], procs, log)
    out_rows, preds = {}, {}
    for name, sw in rows.items():
        per_seed, preds[name] = [], []
        for s in seeds:
            res, p = run_row(*jobs[name, s], log, class_names)
            per_seed.append(res)
            preds[name].append(p["preds"])
            gts = p["gts"]                               # the same held-out scenes for every row
        out_rows[name] = {"switches": sw, "seeds": per_seed}
    summarise(rows, out_rows, preds, gts, cols, horizons, tab, class_names)
    print_ablation_table(tab.table, out_rows, cols, horizons, log)
    out = {"table": tab.table, "horizons_s": [horizons[k] for k in cols], "rows": out_rows, "seeds": seeds,
           "static_cd": out_rows[list(rows)[0]]["seeds"][0]["static"], "config": cfg.to_dict(),
           "train_config": asdict(tab), "val_seed": tab.data.val_seed, "val_scenes": len(val_pool),
           "train_scenes": len(pool), "primary": [k for k in PRIMARY if k in out_rows[list(rows)[-1]].get(
               "diff_vs_previous", {})], "interval": INTERVAL_NOTE}
    write_json(out, os.path.join(tab.run.out_dir, f"ablation_{tab.table}.json"), log, t_start)
    return out


def print_ablation_table(name, rows, cols, horizons, log=print):
    """Mean +- std over seeds (mAP, NDS in %; mAVE_zero: the mAVE of the same boxes with zero velocity),
    then each row minus the row above with its seed-and-scene t interval (* = a primary column resolved
    after Holm), then the same differences with the joint percentile bootstrap, for comparison."""
    diff_keys = [f"CD@{horizons[k]:g}s" for k in cols] + [f"AEE@{horizons[k]:g}s" for k in cols] + list(DET_COLUMNS)
    keys = diff_keys + ["mAVE_zero"]
    scale = {"mAP": 100, "NDS": 100}
    n = len(next(iter(rows.values()))["seeds"])
    log(f"Ablation '{name}': mean +- std over {n} seed(s); CD m^2, AEE m (lower is better), mAP / NDS % "
        f"(higher), mAVE m/s (lower), mAVE_zero m/s: mAVE had every predicted velocity been 0")
    head = f"{'variant':<32s}" + "".join(f"{k:>15s}" for k in keys)
    log(head)
    log("-" * len(head))
    for row, r in rows.items():
        log(f"{row:<32s}" + "".join(f"{r['mean_std'][k][0] * scale.get(k, 1):8.3f}"
                                    f"+-{r['mean_std'][k][1] * scale.get(k, 1):5.3f}" for k in keys))
    steps = {row: r["diff_vs_previous"] for row, r in rows.items() if "diff_vs_previous" in r}
    if not steps:
        return
    n_tests = sum(e.get("p_holm") is not None for d in steps.values() for e in d.values())
    first = next(iter(steps.values()))
    labels = [k if first[k]["role"] == "primary" else f"{k} (expl.)" for k in diff_keys]
    log(f"Paired difference from the row above, [95% seed-and-scene t interval]; * = resolved: a primary column "
        f"({', '.join(k for k in diff_keys if first[k]['role'] == 'primary')}) whose Holm-adjusted p <= {ALPHA} "
        f"over the table's {n_tests} primary tests; (expl.) = exploratory, not corrected, never marked"
        + ("; n/a: one seed gives no seed-to-seed interval" if n < 2 else ""))
    for title, interval in (("", lambda e: (e["lo"], e["hi"])),
                            ("The same differences, [95% percentile bootstrap over seeds and scenes jointly]: "
                             "shown for comparison, it undercovers with few seeds and marks nothing",
                             lambda e: tuple(e["bootstrap"]))):
        if title:
            log(title)
        log(f"{'variant':<32s}" + "".join(f"{k:>27s}" for k in labels))
        for row, d in steps.items():
            log(f"{row:<32s}" + "".join(_diff_cell(d[k], interval(d[k]), scale.get(k, 1), not title)
                                        for k in diff_keys))


def _diff_cell(e, interval, scale, mark):
    if interval[0] is None:
        return f"{e['mean'] * scale:+8.3f} {'[n/a]':<17s} "
    lo, hi = (v * scale for v in interval)
    return f"{e['mean'] * scale:+8.3f} [{lo:+7.3f},{hi:+7.3f}]{'*' if mark and e.get('resolved') else ' '}"


def main(argv=None):
    t_start = time.time()
    preset, over, tab = parse_args(argv)
    cfg, log = setup_run(preset, over, tab, "ablate.py")
    return run_table(cfg, tab, log, t_start, over)


if __name__ == "__main__":
    run_main(main, "ablate.py")
