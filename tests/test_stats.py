"""Tests of stats.py: mean +- std, the percentile bootstrap (as its docstring states it, and how it covers),
Student's t against closed forms and a naive integration of its density, the seed-and-scene t interval
against its formula, its p-value against the interval, its coverage in the tables' regime (3 seeds x 24
scenes, where the percentile bootstrap undercovers), and Holm-Bonferroni against a transcription and a
textbook example."""
import math

import numpy as np
import pytest

from stats import (bootstrap_interval, holm, mean_std, paired_difference, paired_seed_scene, paired_summary,
                   seed_scene_interval, t_cdf, t_quantile)


def test_mean_std():
    assert mean_std([1.0, 3.0]) == (2.0, pytest.approx(2 ** 0.5))
    assert mean_std([5.0]) == (5.0, 0.0)


def test_paired_bootstrap_covers_the_true_difference_and_is_deterministic():
    rng = np.random.default_rng(0)
    true = 0.3
    covered, widths = 0, []
    for rep in range(40):
        scene = rng.normal(0, 1, 30)                                   # shared scene difficulty: pairing helps
        a = scene + rng.normal(0, 0.2, (3, 30)) + rng.normal(0, 0.01, (3, 1))
        b = scene + true + rng.normal(0, 0.2, (3, 30)) + rng.normal(0, 0.01, (3, 1))
        d, lo, hi = paired_difference(a, b, n_boot=400, seed=rep)
        assert lo <= d <= hi and d == pytest.approx((b - a).mean())
        covered += lo <= true <= hi
        widths.append(hi - lo)
    assert covered >= 34                                               # nominal 95%: 38 of 40
    # unpaired, the shared scene term (std 1 over 30 scenes) alone would give a width of ~1.0
    assert np.mean(widths) < 0.35
    a, b = rng.normal(0, 1, (2, 20)), rng.normal(0, 1, (2, 20))
    assert paired_difference(a, b, seed=5) == paired_difference(a, b, seed=5)
    assert paired_difference(a, b, seed=5) != paired_difference(a, b, seed=6)
    # the interval of a constant difference is that constant; the resampling covers seeds and scenes
    assert paired_difference(a, a + 1.5, n_boot=50) == pytest.approx((1.5, 1.5, 1.5))
    seen = set()
    bootstrap_interval(lambda si, ni: seen.update([(tuple(si), tuple(ni))]) or 0.0, 2, 3, n_boot=30, seed=1)
    assert len(seen) > 5 and all(len(si) == 2 and len(ni) == 3 for si, ni in seen)
    with pytest.raises(ValueError, match="n_seeds, n_scenes"):
        paired_difference(np.zeros(3), np.zeros(3))




def naive_paired_interval(d, n_boot, seed, level=0.95):
    """The docstring's bootstrap, written out: each resample draws n_seeds training seeds, then n_scenes
    held-out scenes, with replacement from numpy's default_rng(seed); its statistic is the mean of d over every
    drawn (seed, scene) pair, a seed or scene drawn twice counted twice; the interval is the percentile one."""
    rng = np.random.default_rng(seed)
    stats = []
    for _ in range(n_boot):
        seeds = rng.integers(d.shape[0], size=d.shape[0])
        scenes = rng.integers(d.shape[1], size=d.shape[1])
        total = 0.0
        for s in seeds:
            for n in scenes:
                total += d[s, n]
        stats.append(total / (len(seeds) * len(scenes)))
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(np.mean(d)), float(lo), float(hi)


def test_paired_difference_is_the_bootstrap_its_docstring_states():
    rng = np.random.default_rng(5)
    a = rng.normal(0, 1, (3, 7))
    b = a + rng.normal(0.3, 0.5, (3, 7)) + np.array([[0.0], [0.4], [-0.2]])      # seeds differ
    got = paired_difference(a, b, n_boot=300, seed=11)
    assert got == pytest.approx(naive_paired_interval(b - a, 300, 11), abs=1e-12)


def test_an_effect_carried_by_one_seed_widens_the_interval_when_seeds_are_resampled():
    """Seed 0 alone moves (by 1 at every scene): resampling scenes alone would give the point interval
    [1/3, 1/3]; resampling seeds spans from no drawn seed 0 (0) to all three draws seed 0 (1)."""
    d = np.zeros((3, 10))
    d[0] = 1.0
    mean, lo, hi = paired_difference(np.zeros_like(d), d, n_boot=2000, seed=0)
    assert mean == pytest.approx(1 / 3) and lo == 0.0 and hi == 1.0


def closed_form_t_cdf(x, n):
    """Abramowitz & Stegun 26.7.3-4, integer n: A = P(|T| <= |x|) with theta = atan(|x| / sqrt(n));
    n odd: A = (2 / pi) (theta + sin cos (1 + 2/3 cos^2 + (2 4)/(3 5) cos^4 + ... up to cos^(n-3))) (n = 1:
    2 theta / pi); n even: A = sin (1 + 1/2 cos^2 + (1 3)/(2 4) cos^4 + ... up to cos^(n-2)). P = (1 +- A) / 2."""
    th = math.atan(abs(x) / math.sqrt(n))
    c, s = math.cos(th), math.sin(th)
    if n % 2:
        total, term = 0.0, 1.0
        for k in range(1, (n - 1) // 2 + 1):              # terms cos^0 .. cos^(n-3)
            total += term
            term *= (2 * k) / (2 * k + 1) * c * c
        a = 2 / math.pi * (th + (s * c * total if n > 1 else 0.0))
    else:
        total, term = 0.0, 1.0
        for k in range(1, n // 2 + 1):                    # terms cos^0 .. cos^(n-2)
            total += term
            term *= (2 * k - 1) / (2 * k) * c * c
        a = s * total
    return 0.5 + math.copysign(a / 2, x)


def naive_t_cdf(x, df, n=400001):
    """1/2 + the integral from 0 to x of Student's density Gamma((df+1)/2) / (sqrt(df pi) Gamma(df/2))
    (1 + t^2 / df)^(-(df+1)/2), by the trapezoid rule on n points."""
    t = np.linspace(0, x, n)
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    f = c * (1 + t * t / df) ** (-(df + 1) / 2)
    return 0.5 + float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(t)))


def test_t_cdf_and_quantile():
    for n in (1, 2, 3, 4, 5, 8, 23):
        for x in (-7.0, -1.3, 0.0, 0.4, 2.0, 4.3, 30.0):
            assert t_cdf(x, n) == pytest.approx(closed_form_t_cdf(x, n), abs=1e-12), (n, x)
    for df in (1.7, 2.5, 7.3):                            # real df: the density integrated naively
        for x in (-3.0, 0.5, 2.2):
            assert t_cdf(x, df) == pytest.approx(naive_t_cdf(x, df), abs=1e-9), (df, x)
    # textbook two-sided 95% and 99% critical values
    for q, df, want in ((0.975, 1, 12.7062), (0.975, 2, 4.3027), (0.975, 23, 2.0687), (0.995, 2, 9.9248),
                        (0.975, 1000, 1.9623)):
        assert t_quantile(q, df) == pytest.approx(want, abs=1e-4)
    for q, df in ((0.9, 3.3), (0.025, 2.5), (0.999, 1.0), (0.5, 4)):
        assert t_cdf(t_quantile(q, df), df) == pytest.approx(q, abs=1e-12)
    with pytest.raises(ValueError, match="df >= 1"):
        t_cdf(1.0, 0.5)
    with pytest.raises(ValueError, match="0 < q < 1"):
        t_quantile(1.0, 3)


def test_seed_scene_interval_is_its_formula():
    """half = sqrt((t(q, S - 1) se_seed)^2 + (t(q, N - 1) se_scene)^2), q = (1 + level) / 2, written out; the
    paired form takes the per-seed means and the squared standard error of the per-scene seed means."""
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, (3, 24))
    b = a + 0.2 + rng.normal(0, 0.1, (3, 1)) + rng.normal(0, 0.3, (3, 24))
    d = b - a
    seed_means = [sum(d[s]) / 24 for s in range(3)]
    scene_means = [sum(d[:, n]) / 3 for n in range(24)]
    mean = sum(seed_means) / 3
    var_seed = sum((m - mean) ** 2 for m in seed_means) / 2 / 3
    var_scene = sum((m - mean) ** 2 for m in scene_means) / 23 / 24
    for level in (0.95, 0.9):
        q = (1 + level) / 2
        half = math.sqrt(t_quantile(q, 2) ** 2 * var_seed + t_quantile(q, 23) ** 2 * var_scene)
        got = paired_seed_scene(a, b, level)
        assert (got["mean"], got["lo"], got["hi"]) == pytest.approx((mean, mean - half, mean + half), abs=1e-12)
    assert seed_scene_interval(seed_means, var_scene, 24)["hi"] == pytest.approx(paired_seed_scene(a, b)["hi"])
    # scenes taken as fixed: the plain t interval over seeds, S - 1 df
    plain = seed_scene_interval(seed_means)
    assert plain["hi"] - mean == pytest.approx(t_quantile(0.975, 2) * math.sqrt(var_seed), abs=1e-12)
    both = paired_summary(a, b, n_boot=300, seed=1)
    assert both["bootstrap"] == pytest.approx(list(paired_difference(a, b, n_boot=300, seed=1)[1:]))
    with pytest.raises(ValueError, match="n_scenes >= 2"):
        seed_scene_interval([0.1, 0.2], 0.01, 1)


def test_the_p_value_is_the_level_at_which_the_interval_reaches_zero():
    """p < 1 - level exactly when the interval excludes 0; at level 1 - p an end of the interval is 0."""
    rng = np.random.default_rng(1)
    for k in range(12):
        per_seed = rng.normal(rng.uniform(-0.2, 0.2), 0.1, 3)
        scene_var = rng.uniform(0, 0.002)
        e = seed_scene_interval(per_seed, scene_var, 24)
        assert 0 < e["p"] < 1
        at_p = seed_scene_interval(per_seed, scene_var, 24, level=1 - e["p"])
        assert min(abs(at_p["lo"]), abs(at_p["hi"])) < 1e-9
        for level in (0.9, 0.95, 0.99):
            iv = seed_scene_interval(per_seed, scene_var, 24, level=level, with_p=False)
            assert (iv["lo"] > 0 or iv["hi"] < 0) == (e["p"] < 1 - level)
    # one seed: no seed-to-seed interval; a zero spread: the point interval
    assert seed_scene_interval([0.3], 0.01, 24) == {"mean": 0.3, "lo": None, "hi": None, "p": None}
    assert seed_scene_interval([0.3, 0.3]) == {"mean": 0.3, "lo": 0.3, "hi": 0.3, "p": 0.0}
    assert seed_scene_interval([0.0, 0.0])["p"] == 1.0


def simulate(rng, n_tables, seed_sd, scene_sd, noise_sd, delta, n_seeds=3, n_scenes=24):
    """Paired per-scene differences of n_tables tables: delta + seed effect (shared by a seed's scenes) +
    scene effect (shared by the seeds: the same held-out scenes) + seed x scene noise."""
    return (delta + rng.normal(0, seed_sd, (n_tables, n_seeds, 1)) + rng.normal(0, scene_sd, (n_tables, 1, n_scenes))
            + rng.normal(0, noise_sd, (n_tables, n_seeds, n_scenes)))


def coverage(interval, d, delta):
    hits = [lo <= delta <= hi for lo, hi in (interval(x) for x in d)]
    return float(np.mean(hits))


def test_the_resolving_interval_covers_in_the_tables_regime_where_the_bootstrap_does_not():
    """3 training seeds x 24 held-out scenes, seed-to-seed sd 0.1 and per-scene sd 0.1 (0.07 shared by the
    seeds, 0.07 not), true difference 0.3. The seed-and-scene t interval covers at least at its nominal
    95% within Monte Carlo error (3 standard errors; over these 2000 tables it covers 95.7%), and is not
    grossly wider (<= 98.5%). The percentile bootstrap over seeds and scenes covers 77% of the first 400
    (80% with 2000 resamples): far below the same bound, so this test fails for it. (The t interval over
    the per-seed differences alone covers 94.8% here; the next test shows where it does not.)"""
    rng = np.random.default_rng(7)
    nominal, K = 0.95, 2000
    d = simulate(rng, K, 0.1, 0.07, 0.07, 0.3)
    zero = np.zeros_like(d[0])

    def resolving(x):
        e = paired_seed_scene(zero, x, with_p=False)
        return e["lo"], e["hi"]
    cov = coverage(resolving, d, 0.3)
    bound = nominal - 3 * math.sqrt(nominal * (1 - nominal) / K)
    assert bound <= cov <= 0.985, cov
    Kb = 400                                              # the bootstrap is slower: fewer tables, its own bound
    cov_boot = coverage(lambda x: paired_difference(zero, x, n_boot=200, seed=0)[1:], d[:Kb], 0.3)
    assert cov_boot < nominal - 3 * math.sqrt(nominal * (1 - nominal) / Kb), cov_boot


def test_the_scene_term_is_what_covers_when_scenes_dominate():
    """Seed sd 0.02, shared scene sd 0.3: a t interval over the per-seed differences alone takes the
    held-out scenes as fixed and covers the true difference 61% of the time; with the scene term the
    interval covers at least at 95% within Monte Carlo error (96.7%)."""
    rng = np.random.default_rng(8)
    K = 2000
    d = simulate(rng, K, 0.02, 0.3, 0.1, -0.1)
    zero = np.zeros_like(d[0])
    full = coverage(lambda x: (lambda e: (e["lo"], e["hi"]))(paired_seed_scene(zero, x, with_p=False)), d, -0.1)
    seeds_only = coverage(lambda x: (lambda e: (e["lo"], e["hi"]))(seed_scene_interval(x.mean(1), with_p=False)),
                          d, -0.1)
    assert full >= 0.95 - 3 * math.sqrt(0.95 * 0.05 / K) and seeds_only < 0.8


def naive_holm(p, alpha):
    """Holm's step-down procedure as its definition reads: visit the p-values in ascending order; the i-th
    (1-based) of m is rejected while p <= alpha / (m - i + 1); the first failure keeps it and all after."""
    order = sorted(range(len(p)), key=lambda i: p[i])
    rejected = [False] * len(p)
    for i, j in enumerate(order, start=1):
        if p[j] > alpha / (len(p) - i + 1):
            break
        rejected[j] = True
    return rejected


def test_holm_textbook_example_and_transcription():
    # the textbook example (Wikipedia, Holm-Bonferroni method): four tests, alpha 0.05: H4 (0.005) is
    # rejected at 0.05 / 4, H1 (0.01) at 0.05 / 3, H3 (0.03) is not at 0.05 / 2, so H3 and H2 are kept
    rejected, adjusted = holm([0.01, 0.04, 0.03, 0.005], 0.05)
    assert rejected == [True, False, False, True]
    assert adjusted == pytest.approx([0.03, 0.06, 0.06, 0.02])
    rng = np.random.default_rng(3)
    for _ in range(200):
        m = int(rng.integers(1, 12))
        p = list(rng.uniform(0, 0.08, m) ** rng.uniform(0.5, 2))
        got, adj = holm(p, 0.05)
        assert got == naive_holm(p, 0.05)
        assert all((a <= 0.05) == r for a, r in zip(adj, got)) and all(a >= q for a, q in zip(adj, p))
    # a test not made (one seed) is neither rejected nor counted
    assert holm([0.02, None, 0.03], 0.05) == ([True, False, True], [0.04, None, 0.04])
    assert holm([], 0.05) == ([], [])
