"""The statistics of the reported tables: mean +- std over seeds, paired intervals, Holm's correction.

    mean_std                 mean and sample standard deviation over training seeds
    bootstrap_interval,      percentile bootstrap over training seeds and held-out scenes jointly; with 2-3
    paired_difference        seeds it undercovers (test_stats measures it), so it is shown, never used
                             to call an effect resolved
    t_cdf, t_quantile        Student's t distribution (real degrees of freedom >= 1)
    seed_scene_interval,     the interval that resolves an effect: the seed-to-seed and the scene sampling
    paired_seed_scene,       standard errors, each times its own t quantile (n_seeds - 1, n_scenes - 1 df),
    paired_summary           added in quadrature; its p-value; both intervals of a paired difference
    holm                     Holm-Bonferroni over a family of p-values

forecast_eval.py, ablate.py and downstream.py import this file.
"""
import functools
import math

import numpy as np

from parallel import fork_list_map


def mean_std(values):
    """Mean and sample standard deviation (ddof 1; 0 for a single value) of a list of numbers."""
    v = np.asarray(values, np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def bootstrap_draws(n_seeds, n_scenes, n_boot, seed=0):
    """The resamples of bootstrap_interval: n_boot pairs (seed indices (n_seeds,), scene indices (n_scenes,)),
    each drawn with replacement, seeds first, from numpy's default_rng(seed)."""
    rng = np.random.default_rng(seed)
    return [(rng.integers(n_seeds, size=n_seeds), rng.integers(n_scenes, size=n_scenes)) for _ in range(n_boot)]


def percentile_interval(vals, level=0.95):
    """(lo, hi): the (1 - level) / 2 and (1 + level) / 2 quantiles of bootstrap replicates vals (axis 0)."""
    vals = np.asarray(vals, np.float64)
    lo, hi = np.quantile(vals, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return (float(lo), float(hi)) if vals.ndim == 1 else (lo, hi)


def bootstrap_interval(stat, n_seeds, n_scenes, n_boot=2000, seed=0, level=0.95, procs=1):
    """Percentile bootstrap interval of stat(seed_idx, scene_idx) (a number, or an array of numbers:
    one interval each) over the resamples of bootstrap_draws (deterministic). procs > 1 evaluates the
    same resamples in forked processes (for a costly stat): the same interval."""
    draws = bootstrap_draws(n_seeds, n_scenes, n_boot, seed)
    return percentile_interval(fork_list_map(lambda d: stat(*d), draws, procs, "bootstrap"), level)


def paired_difference(a, b, n_boot=2000, seed=0, level=0.95):
    """Paired difference b - a of two rows' per-scene metrics a, b (n_seeds, n_scenes) (same seeds, same
    scenes): (mean, lo, hi), the interval from bootstrap_interval over seeds and scenes jointly."""
    d = _paired(a, b, "paired_difference")
    return (float(d.mean()),) + bootstrap_interval(lambda si, ni: d[np.ix_(si, ni)].mean(), *d.shape, n_boot,
                                                   seed, level)


def _paired(a, b, what):
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    if d.ndim != 2:
        raise ValueError(f"{what}: expected (n_seeds, n_scenes) arrays, got shape {d.shape}")
    return d


def _t_mass(theta, df):
    """P(0 <= T <= sqrt(df) tan(theta)) for Student's t with df degrees of freedom, 0 <= theta < pi / 2:
    with x = sqrt(df) tan(u) the density becomes c cos(u)^(df - 1), c = Gamma((df + 1) / 2) / (sqrt(pi)
    Gamma(df / 2)), bounded for df >= 1, so c * integral_0^theta cos(u)^(df - 1) du by Simpson's rule."""
    n = 2000                                             # even: Simpson's rule
    u = np.linspace(0.0, theta, n + 1)
    w = np.ones(n + 1)
    w[1:-1:2], w[2:-1:2] = 4, 2
    return _t_const(df) * float(np.dot(w, np.cos(u) ** (df - 1))) * theta / (3 * n)


def _t_const(df):
    return math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(math.pi)


def _check_df(df, what):
    if not df >= 1:
        raise ValueError(f"{what}: expected df >= 1 degrees of freedom, got {df}")


def t_cdf(x, df):
    """P(T <= x) for Student's t with df >= 1 degrees of freedom (real):
    1/2 + sign(x) _t_mass(atan(|x| / sqrt(df)))."""
    _check_df(df, "t_cdf")
    return 0.5 + math.copysign(_t_mass(math.atan(abs(x) / math.sqrt(df)), df), x)


@functools.lru_cache(maxsize=1024)
def t_quantile(q, df):
    """The x with t_cdf(x, df) = q, 0 < q < 1: Newton's method on theta = atan(|x| / sqrt(df)) for
    _t_mass(theta) = |q - 1/2|, from theta = 0. The mass is concave in theta, so the iterates rise
    monotonically to the root and never pass pi / 2."""
    _check_df(df, "t_quantile")
    if not 0 < q < 1:
        raise ValueError(f"t_quantile: expected 0 < q < 1, got {q}")
    target, theta = abs(q - 0.5), 0.0
    for _ in range(200):
        step = (target - _t_mass(theta, df)) / (_t_const(df) * math.cos(theta) ** (df - 1))
        theta = min(theta + step, math.nextafter(math.pi / 2, 0))
        if abs(step) < 1e-14:
            break
    return math.copysign(math.sqrt(df) * math.tan(theta), q - 0.5)


def seed_scene_interval(per_seed, scene_var=0.0, n_scenes=0, level=0.95, with_p=True):
    """The interval that resolves an effect: the expected difference over training seeds and held-out
    scenes. per_seed (S,): each training seed's difference on all n_scenes held-out scenes; scene_var: the
    variance of their mean from sampling the scenes (0: scenes taken as fixed). Each source's standard
    error gets its own t quantile, q = (1 + level) / 2, and the two half-widths add in quadrature:
        se_seed^2 = var(per_seed, ddof 1) / S,   se_scene^2 = scene_var,
        half = sqrt((t_quantile(q, S - 1) se_seed)^2 + (t_quantile(q, n_scenes - 1) se_scene)^2).
    With 2-3 seeds one t for both terms mis-sizes the interval: on S - 1 df it is far too wide where scenes
    dominate, on Welch-Satterthwaite's df too narrow where seeds do. This one covers in both regimes
    (test_stats measures it), conservatively where the seed x scene noise dominates (both terms hold it).
    with_p: the p-value that matches it, the 1 - level at which half = |mean| (bisection), so the
    interval excludes 0 exactly when p < 1 - level. -> dict(mean, lo, hi, p); one seed: no interval
    (lo, hi, p None); half 0: the point interval, p 1 for a zero mean, else 0."""
    m = np.asarray(per_seed, np.float64)
    if m.ndim != 1 or len(m) == 0 or not scene_var >= 0 or (scene_var > 0 and n_scenes < 2):
        raise ValueError(f"seed_scene_interval: expected per_seed (S,), scene_var >= 0, and n_scenes >= 2 with a "
                         f"scene_var, got shape {m.shape}, scene_var {scene_var}, n_scenes {n_scenes}")
    mean, S = float(m.mean()), len(m)
    if S < 2:
        return {"mean": mean, "lo": None, "hi": None, "p": None}
    se = (math.sqrt(float(m.var(ddof=1)) / S), math.sqrt(scene_var))

    def half(lvl):
        q = (1 + lvl) / 2
        return math.hypot(t_quantile(q, S - 1) * se[0], t_quantile(q, n_scenes - 1) * se[1] if se[1] else 0.0)
    h = half(level)
    out = {"mean": mean, "lo": mean - h, "hi": mean + h}
    if with_p:
        out["p"] = _p_by_inversion(half, abs(mean)) if h > 0 else (1.0 if mean == 0 else 0.0)
    return out


def _p_by_inversion(half, d):
    """The alpha in (0, 1) at which half(1 - alpha) = d (half falls from infinity to 0 as alpha rises)."""
    if d == 0:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if half(1 - mid) > d else (lo, mid)
    return (lo + hi) / 2


def paired_seed_scene(a, b, level=0.95, with_p=True):
    """seed_scene_interval of the paired difference d = b - a of per-scene metrics (n_seeds, n_scenes):
    per-seed differences d.mean(1); scene_var = var(d.mean(0), ddof 1) / n_scenes, the squared standard
    error of a mean over scenes of the seed-mean per-scene difference."""
    d = _paired(a, b, "paired_seed_scene")
    scene_var = float(d.mean(0).var(ddof=1)) / d.shape[1] if d.shape[1] > 1 else 0.0
    return seed_scene_interval(d.mean(1), scene_var, d.shape[1], level, with_p)


def paired_summary(a, b, n_boot=2000, seed=0, level=0.95):
    """Both intervals of the paired difference b - a of per-scene metrics (n_seeds, n_scenes):
    dict(mean, lo, hi, p) of paired_seed_scene (the one that resolves), and bootstrap [lo, hi], the joint
    percentile bootstrap of paired_difference (shown beside it)."""
    out = paired_seed_scene(a, b, level)
    out["bootstrap"] = list(paired_difference(a, b, n_boot, seed, level)[1:])
    return out


def holm(pvalues, alpha=0.05):
    """Holm-Bonferroni over one family of tests: sort the m p-values ascending, p_(1) <= ... <= p_(m);
    reject H_(1) ... H_(k-1) where k is the first index with p_(k) > alpha / (m - k + 1). Adjusted
    p_(i) = min(1, max_{j <= i} (m - j + 1) p_(j)); a hypothesis is rejected exactly when its adjusted
    p <= alpha. None (a test not made: one seed) is not rejected and not counted in m.
    -> (rejected, adjusted), lists in the input order (adjusted None where p is None)."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    order = sorted(idx, key=lambda i: pvalues[i])
    m = len(order)
    adjusted, running = [None] * len(pvalues), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        adjusted[i] = running
    return [a is not None and a <= alpha for a in adjusted], adjusted


def holm_resolve(diffs, primary, alpha=0.05):
    """Holm-Bonferroni over every primary test of a table. diffs: one dict per step, {column: entry with its
    p, or None}. Every entry gets role "exploratory" (its p uncorrected, never called resolved); the primary
    columns of every step, pooled into one family, get role "primary", p_holm and resolved (p_holm <= alpha).
    -> the number of tests made (entries whose p is not None)."""
    tests = [d[k] for d in diffs for k in primary if d.get(k) is not None]
    for d in diffs:
        for e in d.values():
            if e is not None:
                e["role"] = "exploratory"
    rejected, adjusted = holm([e["p"] for e in tests], alpha)
    for e, r, p in zip(tests, rejected, adjusted):
        e.update(role="primary", p_holm=p, resolved=bool(r))
    return sum(e["p"] is not None for e in tests)
