"""Evaluation of LiDAR forecasts: the static-world baseline, per-scene Chamfer distance and AEE per horizon,
the table and the figure of one held-out scene, and the summary over several training seeds.

    static_forecast    the current LiDAR moved by the known ego motion and rendered along the query rays
    evaluate           CD / AEE per horizon for each model and the static baseline, per held-out scene
    seed_summary       mean +- std over training seeds and the paired differences, Holm over all of them
"""
import numpy as np
import torch
import torch.nn.functional as F

from data import collate
from losses import chamfer_distance, crop_to_range, in_range, occupancy_to_points, points_to_occupancy, ray_aee
from parallel import fork_list_map
from pools import to_device
from stats import holm, mean_std, paired_summary


def fut_to_cur(batch, tau):
    """(B, 4, 4): frame t+tau -> frame t, composing fut_cur_to_prev[0] @ ... @ fut_cur_to_prev[tau-1]."""
    T = torch.eye(4).expand(batch["fut_cur_to_prev"].shape[0], 4, 4)
    for k in range(tau):
        T = T @ batch["fut_cur_to_prev"][:, k]
    return T


def static_forecast(batch, n_future, cfg):
    """Static-world baseline: voxelise the current LiDAR into the model's occupancy grid, move it by
    the known future ego motion and render it along the same query rays with occupancy_to_points.
    A ray along which nothing is occupied (its largest logit is the free one) would land where the
    interpolated logit happens to peak, often far beyond anything; it gets instead the median depth of
    the frame's rays that hit (no ground truth used). The rule was chosen on the tuning seed 555, 24
    scenes, over keeping the peak and the farthest in-volume sample: CD at 1 s 1.529 vs 2.315 and 3.260."""
    occ_shape = (cfg.occ_bins, cfg.bev_h, cfg.bev_w)
    out = []
    for b, pts in enumerate(batch["lidar_points"]):
        per = []
        for tau in range(1, n_future + 1):
            cur_to_fut = torch.linalg.inv(fut_to_cur(batch, tau)[b])
            moved = pts[0] @ cur_to_fut[:3, :3].T + cur_to_fut[:3, 3]
            vol = points_to_occupancy(moved, cfg.pc_range, occ_shape)
            o, d = batch["lidar_origin"][b, tau], pts[tau] - batch["lidar_origin"][b, tau]
            points, depth, peak = occupancy_to_points(vol, o, d, cfg.pc_range, with_peak=True)
            hit = peak > 0
            if hit.any() and not hit.all():
                depth = torch.where(hit, depth, depth[hit].median())
                points = o + F.normalize(d.to(depth.dtype), dim=-1) * depth[:, None]
            per.append(points)
        out.append(per)
    return out


def score(forecasts, batch, pc_range):
    """Per-horizon CD (m^2) and AEE (m) of forecasts (list B of list T of (M, 3)), per sample."""
    n_future = len(forecasts[0])
    cd, aee = [[] for _ in range(n_future)], [[] for _ in range(n_future)]
    for b, per in enumerate(forecasts):
        for tau in range(1, n_future + 1):
            gt = batch["lidar_points"][b][tau]
            o = batch["lidar_origin"][b, tau]
            pred = per[tau - 1]
            # CD: both sets cropped to the range; AEE: the GT rays whose point lies inside it
            cd[tau - 1].append(float(chamfer_distance(crop_to_range(pred, pc_range), crop_to_range(gt, pc_range))))
            keep = in_range(gt, pc_range)
            aee[tau - 1].append(float(ray_aee(pred[keep], gt[keep], o)["aee"]))
    return cd, aee


@torch.no_grad()
def evaluate(models, val_pool, cfg, batch_size=4, log=print, procs=1):
    """CD / AEE per horizon for each named model plus the static baseline, on the held-out pool. With
    procs > 1 the batches are shared out to forked 1-thread processes (same numbers, in scene order)."""
    n_future = cfg.n_future_eval
    for m in models.values():
        m.eval()
    starts = list(range(0, len(val_pool), batch_size))
    per_batch = fork_list_map(lambda s: _evaluate_batch(models, val_pool, cfg, s, batch_size), starts, procs, "eval")
    example = per_batch[0][1]
    sums = {name: ([[] for _ in range(n_future)], [[] for _ in range(n_future)]) for name in [*models, "static"]}
    for batch_scores, _ in per_batch:
        for name, (cd, aee) in batch_scores.items():
            for tau in range(n_future):
                sums[name][0][tau] += cd[tau]
                sums[name][1][tau] += aee[tau]
    res = {name: {"cd": [float(np.mean(v)) for v in cd], "aee": [float(np.mean(v)) for v in aee],
                  "cd_per_scene": cd, "aee_per_scene": aee} for name, (cd, aee) in sums.items()}
    return res, example


def _evaluate_batch(models, val_pool, cfg, s, batch_size):
    """evaluate() on the batch starting at scene s: ({name: (cd, aee) per horizon and scene}, and for
    batch 0 the first scene's forecasts, for the figure; else {})."""
    n_future = cfg.n_future_eval
    batch = collate([val_pool[i] for i in range(s, min(s + batch_size, len(val_pool)))])
    runs = {name: m.forecast(to_device(batch, next(m.parameters()).device), n_future) for name, m in models.items()}
    runs["static"] = static_forecast(batch, n_future, cfg)
    scores, example = {}, {}
    for name, fc in runs.items():
        fc = [[p.cpu() for p in per] for per in fc]
        scores[name] = score(fc, batch, cfg.pc_range)
        if s == 0:
            example[name] = fc[0]
    if s == 0:
        example["ground truth"] = batch["lidar_points"][0][1:n_future + 1]
    return scores, example


def print_table(res, horizons, log=print, title=""):
    head = f"{'method':<30s}" + "".join(f"  CD@{h:.1f}s" for h in horizons) + "".join(f" AEE@{h:.1f}s" for h in horizons)
    log(title)
    log(head)
    log("-" * len(head))
    for name, r in res.items():
        log(f"{name:<30s}" + "".join(f"  {v:6.3f}" for v in r["cd"]) + "".join(f"  {v:7.3f}" for v in r["aee"]))


def save_figure(example, horizons, path, pc_range, log=print):
    """BEV scatter of ground truth and each method at three horizons, one held-out scene."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("matplotlib not installed: skipped the figure (pip install matplotlib)")
        return
    names = list(example)
    names = ["ground truth"] + [n for n in names if n != "ground truth"]
    picks = [i for i in (1, 3, 5) if i < len(horizons)]
    fig, axes = plt.subplots(len(picks), len(names), figsize=(3.2 * len(names), 3.2 * len(picks)), squeeze=False)
    for r, i in enumerate(picks):
        for c, name in enumerate(names):
            ax = axes[r][c]
            p = crop_to_range(example[name][i], pc_range).numpy()
            ground = p[:, 2] < 0.3                                           # ground returns in grey
            ax.scatter(p[ground, 0], p[ground, 1], c="0.8", s=0.3)
            ax.scatter(p[~ground, 0], p[~ground, 1], c=p[~ground, 2], s=1.5, cmap="plasma", vmin=0.3, vmax=3.0)
            ax.set_xlim(pc_range[0], pc_range[3])
            ax.set_ylim(pc_range[1], pc_range[4])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name)
            if c == 0:
                ax.set_ylabel(f"t + {horizons[i]:.1f} s")
    fig.suptitle("Forecast LiDAR of one held-out scene, bird's-eye view (x forward = right; ground grey, "
                 "objects coloured by height)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    log(f"figure -> {path}")


# --------------------------------------------------------------------------- several training seeds

HEADLINE_PAIRS = (("CRISP", "static"), ("CRISP", "camera-only"))     # (model, reference): model - reference


SEEDS_NOTE = ("mean_std: mean and sample std over training seeds of each seed's mean over held-out scenes; "
              "differences: lo, hi, p of the 95% seed-and-scene t interval (stats.seed_scene_interval), resolved "
              "after Holm-Bonferroni over every difference listed (alpha 0.05); bootstrap: 95% percentile "
              "bootstrap over seeds and scenes jointly, for comparison")


def seed_summary(per_seed, horizons, pairs=HEADLINE_PAIRS, n_boot=2000):
    """per_seed: {seed: evaluate()'s result}. -> dict(mean_std {method: {cd, aee: [(mean, std) per horizon]}},
    differences {"model - reference": {"CD@1s" ...: stats.paired_summary + p_holm, resolved}}): the paired
    differences over seeds x scenes of each pair present, Holm-Bonferroni over all of them (alpha 0.05)."""
    seeds, horizon_keys = list(per_seed), range(len(horizons))
    methods = list(per_seed[seeds[0]])
    spread = {m: {metric: [mean_std([per_seed[s][m][metric][k] for s in seeds]) for k in horizon_keys]
                  for metric in ("cd", "aee")} for m in methods}
    diffs = {}
    for model, ref in pairs:
        if model in methods and ref in methods:
            diffs[f"{model} - {ref}"] = {
                f"{metric.upper()}@{horizons[k]:g}s": paired_summary(
                    [per_seed[s][ref][f"{metric}_per_scene"][k] for s in seeds],
                    [per_seed[s][model][f"{metric}_per_scene"][k] for s in seeds], n_boot, seed=k)
                for metric in ("cd", "aee") for k in horizon_keys}
    entries = [e for d in diffs.values() for e in d.values()]
    for e, r, p in zip(entries, *holm([e["p"] for e in entries])):
        e.update(p_holm=p, resolved=r)
    return {"mean_std": spread, "differences": diffs}


def print_seed_summary(summary, seeds, horizons, log=print):
    """mean +- std over seeds per method and horizon, then each paired difference with its interval."""
    log(f"Forecasting over {len(seeds)} training seeds {seeds}: mean +- std over seeds (CD m^2, AEE m; lower is "
        f"better)")
    log(f"{'method':<22s}" + "".join(f"{f'{m}@{h:g}s':>14s}" for m in ("CD", "AEE") for h in horizons))
    for name, r in summary["mean_std"].items():
        log(f"{name:<22s}" + "".join(f"{v:7.3f}+-{sd:5.3f}" for m in ("cd", "aee") for v, sd in r[m]))
    n = sum(e["p"] is not None for d in summary["differences"].values() for e in d.values())
    log(f"Paired differences over seeds x scenes, [95% seed-and-scene t interval]; * = resolved after Holm over "
        f"the {n} differences below")
    log(f"{'difference':<28s}" + "".join(f"{f'@{h:g}s':>26s}" for h in horizons))
    for pair, d in summary["differences"].items():
        for m in ("CD", "AEE"):
            log(f"{pair + ' ' + m:<28s}" + "".join(f"{_interval_cell(d[f'{m}@{h:g}s']):>26s}" for h in horizons))


def _interval_cell(e):
    if e["lo"] is None:
        return f"{e['mean']:+7.3f} [n/a]  "
    return f"{e['mean']:+7.3f} [{e['lo']:+.3f},{e['hi']:+.3f}]{'*' if e['resolved'] else ' '}"


