"""Tests of action_bounds_study.py (Revisiting PPO §3.2, Figure 2): the panel-a densities against quadrature and
10⁶ tanh samples, the panel-c closed forms against scipy, Monte Carlo and quadrature (the clipped KL's bound and
limits, the effective ratio where nothing is clipped, the naive ratio at the bound, the naive KL, the tanh pair's
ratio and KL), panel b on synthetic tensorboard sweeps, and the CLI's figure and summary with the numbers the issue
and docs/action_bounds.md quote. Seeded."""

import os
import re
import sys

import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from conftest import assert_one_error_line  # noqa: E402

import action_bounds_study as abs_  # noqa: E402

SIGMA = 0.5
DELTA = abs_.shift_for_kl(SIGMA, 0.2)
MUS = (-1.2, -DELTA / 2, 0.0, 0.6, 1.0, 1.4, 2.0)


def quad(f, a, b, **kw):
    return integrate.quad(f, a, b, epsabs=1e-12, epsrel=1e-12, limit=200, **kw)[0]


def assert_within_se(samples, expected, k=5.0):
    mean, se = np.mean(samples), np.std(samples) / np.sqrt(len(samples))
    assert abs(mean - expected) <= k * se + 1e-12, (mean, expected, se)


# ---------------------------------------------------------------- panel a
@pytest.mark.parametrize("mu, sigma", [(0.0, 0.5), (0.4, 0.3), (-0.7, 1.0)])
def test_densities_integrate_to_one(mu, sigma):
    assert quad(lambda x: abs_.gaussian_density(x, mu, sigma), -np.inf, np.inf) == pytest.approx(1, abs=1e-6)
    inside = quad(lambda x: abs_.clipped_density(x, mu, sigma), -1, 1)
    assert inside + sum(abs_.clipped_masses(mu, sigma)) == pytest.approx(1, abs=1e-6)
    assert quad(lambda x: abs_.tanh_density(x, mu, sigma), -1, 1) == pytest.approx(1, abs=1e-6)
    # nothing of either bounded density lies outside the Box
    assert abs_.clipped_density(np.array([-1.5, -1.0, 1.0, 2.0]), mu, sigma).tolist() == [0.0] * 4
    assert abs_.tanh_density(np.array([-1.0, 1.0, 1.5]), mu, sigma).tolist() == [0.0] * 3


def test_point_masses():
    lo, hi = abs_.clipped_masses(0.0, SIGMA)
    assert lo == pytest.approx(norm.cdf(-1 / SIGMA), rel=1e-12) and hi == pytest.approx(lo, rel=1e-12)
    assert 100 * (lo + hi) == pytest.approx(4.55, abs=0.005)  # "4.6 % in all"
    # off centre each bound gets its own tail: P(u ≤ -1) = Φ((-1 - μ)/σ), P(u ≥ 1) = Φ((μ - 1)/σ)
    u = np.random.default_rng(0).normal(0.4, 0.6, 400_000)
    lo, hi = abs_.clipped_masses(0.4, 0.6)
    assert lo == pytest.approx(norm.cdf((-1 - 0.4) / 0.6), rel=1e-12)
    assert hi == pytest.approx(norm.cdf((0.4 - 1) / 0.6), rel=1e-12)
    assert_within_se(u >= 1, hi)
    assert_within_se(u <= -1, lo)


def test_tanh_density_matches_samples():
    x = np.tanh(np.random.default_rng(1).normal(0.0, SIGMA, 1_000_000))
    edges = np.linspace(-1, 1, 41)
    counts, _ = np.histogram(x, edges)
    p = np.array([quad(lambda t: abs_.tanh_density(t, 0.0, SIGMA), a, b) for a, b in zip(edges[:-1], edges[1:])])
    expected = len(x) * p
    z = (counts - expected) / np.sqrt(np.maximum(expected * (1 - p), 1.0))
    assert np.max(np.abs(z)) < 5, z
    assert np.sum(z**2) < 40 + 5 * np.sqrt(2 * 40)  # chi² with 40 bins


# ---------------------------------------------------------------- panel c
@pytest.mark.parametrize(
    "mu, sigma, delta", [(0.0, 0.5, DELTA), (1.3, 0.5, DELTA), (-0.4, 0.2, 0.05), (2.0, 1.5, -0.7)]
)
def test_ppo_log_ratio_matches_scipy(mu, sigma, delta):
    """log N(u; μ + δ, σ²) − log N(u; μ, σ²), from scipy's log densities, at samples and far out."""
    u = np.concatenate([np.random.default_rng(6).normal(mu, sigma, 1000), [mu - 30 * sigma, mu, mu + 30 * sigma]])
    expected = norm.logpdf(u, mu + delta, sigma) - norm.logpdf(u, mu, sigma)
    np.testing.assert_allclose(abs_.ppo_log_ratio(u, mu, sigma, delta), expected, rtol=1e-9, atol=1e-9)


def test_ppo_log_ratio_is_flat():
    """log r ~ N(-δ²/(2σ²), δ²/σ²) = N(-0.2, 0.4) whatever μ."""
    for mu in MUS:
        mean, std = abs_.log_ratio_moments("ppo", mu, SIGMA, DELTA)
        assert mean == pytest.approx(-0.2, abs=1e-12) and std == pytest.approx(np.sqrt(0.4), abs=1e-12)


@pytest.mark.parametrize("mu", MUS)
def test_log_ratio_moments_and_quantiles_match_monte_carlo(mu):
    u = np.random.default_rng([2, MUS.index(mu)]).normal(mu, SIGMA, 400_000)
    functions = dict(ppo=abs_.ppo_log_ratio, effective=abs_.effective_log_ratio, naive=abs_.naive_log_ratio)
    for kind, f in functions.items():
        values = f(u, mu, SIGMA, DELTA)
        mean, std = abs_.log_ratio_moments(kind, mu, SIGMA, DELTA)
        assert_within_se(values, mean)
        assert np.std(values) == pytest.approx(std, rel=0.01, abs=1e-3), kind
        for p in (0.1, 0.5, 0.9):
            # a p-quantile q: P(X < q) <= p <= P(X <= q) (both near p where X has no atom at q)
            q = float(abs_.log_ratio_quantile(kind, p, mu, SIGMA, DELTA))
            assert np.mean(values < q - 1e-12) <= p + 0.005 and np.mean(values <= q + 1e-12) >= p - 0.005, (kind, p)


@pytest.mark.parametrize("mu", MUS)
def test_decides_differently_matches_monte_carlo(mu):
    u = np.random.default_rng([3, MUS.index(mu)]).normal(mu, SIGMA, 400_000)
    r = np.exp(abs_.ppo_log_ratio(u, mu, SIGMA, DELTA))
    rho = np.exp(abs_.effective_log_ratio(u, mu, SIGMA, DELTA))

    def side(x):
        return np.where(x < 0.8, -1, np.where(x > 1.2, 1, 0))

    assert_within_se(side(r) != side(rho), abs_.decides_differently(mu, SIGMA, DELTA, 0.2))


def reference_clipped_kl(mu_p, mu_q, sigma):
    """KL(clip P ‖ clip Q) by quadrature inside the Box plus both point masses."""
    p, q = norm(mu_p, sigma), norm(mu_q, sigma)
    inside = quad(lambda u: p.pdf(u) * (p.logpdf(u) - q.logpdf(u)), -1, 1)
    return inside + p.cdf(-1) * np.log(p.cdf(-1) / q.cdf(-1)) + p.sf(1) * np.log(p.sf(1) / q.sf(1))


@pytest.mark.parametrize("mu", MUS)
def test_clipped_kl_matches_quadrature_and_monte_carlo(mu):
    c = abs_.panel_c([mu], SIGMA)
    assert c["clipped_kl"][0] == pytest.approx(reference_clipped_kl(mu + DELTA, mu, SIGMA), abs=1e-9)
    # KL(clip N2 ‖ clip N1) = E_{u ~ N2} log (clip N2 / clip N1)(clip u): the effective log ratio under the new policy
    u2 = np.random.default_rng([4, MUS.index(mu)]).normal(mu + DELTA, SIGMA, 400_000)
    assert_within_se(abs_.effective_log_ratio(u2, mu, SIGMA, DELTA), c["clipped_kl"][0])
    # the mean effective log ratio under the old policy is -KL(clip N1 ‖ clip N2)
    assert c["effective_mean"][0] == pytest.approx(-reference_clipped_kl(mu, mu + DELTA, SIGMA), abs=1e-9)
    assert c["effective_mean"][0] == pytest.approx(-abs_.clipped_kl(mu, mu + DELTA, SIGMA), abs=1e-12)


@pytest.mark.parametrize("sigma", [0.1, 0.5, 1.0])
def test_clipped_kl_never_exceeds_the_unclipped_kl(sigma):
    delta = abs_.shift_for_kl(sigma, 0.2)
    kl = np.array([abs_.clipped_kl(mu + delta, mu, sigma) for mu in np.linspace(-3, 4, 141)])
    assert np.all(kl <= 0.2 + 1e-12) and np.all(kl >= 0) and kl.max() > 0.15


def test_clipped_kl_limits_at_small_sigma():
    c = abs_.panel_c([-0.3, 0.0, 2.0, 3.0], 0.1)
    assert c["clipped_kl"][:2] == pytest.approx([0.2, 0.2], abs=1e-9)  # far inside: nothing is clipped
    assert np.all(c["clipped_kl"][2:] < 1e-12)  # far past the bound: both are a point mass at a = 1
    assert c["effective_mean"][2:] == pytest.approx([0, 0], abs=1e-12)


def test_effective_ratio_is_ppos_where_nothing_is_clipped():
    u = np.random.default_rng(5).uniform(-0.999, 0.999, 10_000)
    for mu in MUS:
        assert np.array_equal(abs_.effective_log_ratio(u, mu, SIGMA, DELTA), abs_.ppo_log_ratio(u, mu, SIGMA, DELTA))
    c = abs_.panel_c([0.0], 0.1)  # σ = 0.1: 10 σ from both bounds
    for key in ("mean", "std", "q10", "q90"):
        assert c[f"effective_{key}"][0] == pytest.approx(c[f"ppo_{key}"][0], abs=1e-12)
    assert c["decides_differently"][0] < 1e-12 and c["out_of_bounds"][0] < 1e-20


def test_naive_log_ratio_at_the_bound():
    for mu in (0.0, 0.5, 1.0, 2.0, 5.0):
        expected = (2 * DELTA * (1 - mu) - DELTA**2) / (2 * SIGMA**2)
        assert abs_.naive_log_ratio(np.array([1.0, 1.3, 7.0]), mu, SIGMA, DELTA) == pytest.approx([expected] * 3)
        lower = (2 * DELTA * (-1 - mu) - DELTA**2) / (2 * SIGMA**2)
        assert abs_.naive_log_ratio(-4.0, mu, SIGMA, DELTA) == pytest.approx(lower)
        assert abs_.panel_c([mu], SIGMA)["naive_at_bound"][0] == pytest.approx(expected)
        # the effective ratio at the bound is the tail-mass ratio instead
        tail = norm.sf(1, mu + DELTA, SIGMA) / norm.sf(1, mu, SIGMA)
        assert abs_.effective_log_ratio(1.3, mu, SIGMA, DELTA) == pytest.approx(np.log(tail))


def reference_naive_kl(mu, sigma, delta):
    """−E_{u ~ N1}[log N2(a)/N1(a)], a = clip(u): quadrature inside the Box plus each bound's mass times the log ratio
    of the Gaussian densities at that bound."""
    p, q = norm(mu, sigma), norm(mu + delta, sigma)
    inside = quad(lambda u: p.pdf(u) * (q.logpdf(u) - p.logpdf(u)), -1, 1)
    return -(inside + p.cdf(-1) * (q.logpdf(-1) - p.logpdf(-1)) + p.sf(1) * (q.logpdf(1) - p.logpdf(1)))


@pytest.mark.parametrize("mu", MUS)
def test_naive_kl_matches_quadrature_and_monte_carlo(mu):
    kl = abs_.naive_kl(mu, SIGMA, DELTA)
    assert kl == pytest.approx(reference_naive_kl(mu, SIGMA, DELTA), abs=1e-9)
    u = np.random.default_rng([7, MUS.index(mu)]).normal(mu, SIGMA, 400_000)
    assert_within_se(-abs_.naive_log_ratio(u, mu, SIGMA, DELTA), kl)
    c = abs_.panel_c([mu], SIGMA)
    assert c["naive_kl"][0] == pytest.approx(kl, abs=1e-15) and c["naive_kl"][0] == -c["naive_mean"][0]


def test_naive_kl_is_no_divergence():
    """Negative where the mass piles up at the lower bound; past the upper bound it grows as −(naive log ratio at 1),
    by 1.26 per unit of μ at σ = 0.5, without limit."""
    assert abs_.naive_kl(-1.0, SIGMA, DELTA) == pytest.approx(-0.0523, abs=1e-4)
    for mu in (4.0, 6.0):
        at_bound = (2 * DELTA * (1 - mu) - DELTA**2) / (2 * SIGMA**2)
        assert abs_.naive_kl(mu, SIGMA, DELTA) == pytest.approx(-at_bound, abs=1e-9)
    assert abs_.naive_kl(6.0, SIGMA, DELTA) - abs_.naive_kl(5.0, SIGMA, DELTA) == pytest.approx(DELTA / SIGMA**2)


def test_tanh_log_ratio_is_ppos_through_the_jacobian():
    u = np.concatenate([np.random.default_rng(8).normal(0.5, 2.0, 10_000), [-40.0, -19.0, 19.0, 40.0]])
    for mu in MUS:
        ratio = abs_.tanh_log_ratio(u, mu, SIGMA, DELTA)
        assert np.all(np.isfinite(ratio))  # also where tanh(u) rounds to ±1
        np.testing.assert_allclose(ratio, abs_.ppo_log_ratio(u, mu, SIGMA, DELTA), rtol=1e-9, atol=1e-9)
    # the log density of a = tanh(u) from u is the log of panel a's tanh density at a, where that is not 0
    u = np.linspace(-3, 3, 61)
    for mu, sigma in ((0.0, 0.5), (1.0, 0.3), (-0.7, 1.0)):
        expected = np.log(abs_.tanh_density(np.tanh(u), mu, sigma))
        assert abs_.tanh_log_density(u, mu, sigma) == pytest.approx(expected, rel=1e-7, abs=1e-7)


def reference_tanh_kl(mu, sigma, delta):
    """KL(tanh N1 ‖ tanh N2) by quadrature over the actions a ∈ (−1, 1): panel a's tanh density of N1 times the log
    ratio of the two densities φ(atanh a)/(1 − a²), from scipy."""

    def log_density(a, m):
        return norm.logpdf(np.arctanh(a), m, sigma) - np.log1p(-(a**2))

    def integrand(a):
        return abs_.tanh_density(a, mu, sigma) * (log_density(a, mu) - log_density(a, mu + delta))

    return quad(integrand, -1, 1, points=(np.tanh(mu),))


@pytest.mark.parametrize("mu", MUS)
def test_tanh_kl_matches_quadrature_and_monte_carlo(mu):
    kl = abs_.tanh_kl(mu, SIGMA, DELTA)
    assert isinstance(kl, float) and kl == pytest.approx(0.2, abs=1e-12)
    assert kl == pytest.approx(reference_tanh_kl(mu, SIGMA, DELTA), abs=1e-8)
    a = np.tanh(np.random.default_rng([9, MUS.index(mu)]).normal(mu, SIGMA, 400_000))
    log_ratio = np.log(abs_.tanh_density(a, mu + DELTA, SIGMA) / abs_.tanh_density(a, mu, SIGMA))
    assert_within_se(-log_ratio, kl)


@pytest.mark.parametrize("sigma", [0.1, 0.5, 1.0])
def test_tanh_kl_is_the_gaussians_kl_at_every_mu(sigma):
    mus = np.linspace(-3, 4, 141)
    kl = abs_.tanh_kl(mus, sigma, abs_.shift_for_kl(sigma, 0.2))
    assert kl.shape == mus.shape and kl == pytest.approx(np.full(141, 0.2), abs=1e-12)
    assert abs_.panel_c(mus[:5], sigma)["tanh_kl"] == pytest.approx(np.full(5, 0.2), abs=1e-12)


# ---------------------------------------------------------------- panel b
def write_run(folder, fractions, errors, step=2048):
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(folder))
    for k, (f, e) in enumerate(zip(fractions, errors)):
        writer.add_scalar(abs_.FRACTION_TAG, f, (k + 1) * step)
        writer.add_scalar(abs_.ERROR_TAG, e, (k + 1) * step)
        writer.add_scalar("charts/other", 1.0, (k + 1) * step)
    writer.close()


@pytest.fixture
def sweep(tmp_path):
    """A benchmark.sh layout: Hopper-v5 and dm_control/dog-stand-v0 with PPO, 2 finished seeds each, and an unfinished
    third Hopper seed with values that would move every figure."""
    root = tmp_path / "sweep"
    values = {
        ("Hopper-v5", 1): ([0.10, 0.30, 0.20], [0.01, 0.05, 0.02]),
        ("Hopper-v5", 2): ([0.20, 0.10, 0.40], [0.03, 0.01, 0.06]),
        ("Hopper-v5", 3): ([0.90, 0.95, 0.99], [0.90, 0.90, 0.90]),
        ("dm_control_dog-stand-v0", 1): ([0.50, 0.25], [0.10, 0.20]),
        ("dm_control_dog-stand-v0", 2): ([0.70, 0.75], [0.30, 0.10]),
    }
    for (env, seed), (fractions, errors) in values.items():
        write_run(root / "runs" / f"{env}__ppo__{seed}__{1000 + seed}", fractions, errors)
        if seed != 3:
            (root / "logs" / "ppo").mkdir(parents=True, exist_ok=True)
            (root / "logs" / "ppo" / f"{env}__{seed}.done").touch()
    return root


def test_panel_b_table_from_a_sweep(sweep, capsys):
    runs = abs_.load_sweeps([str(sweep)])
    assert "left out 1 unfinished run" in capsys.readouterr().err
    assert sorted(runs) == [("Hopper-v5", "ppo", 1), ("Hopper-v5", "ppo", 2)] + [
        ("dm_control_dog-stand-v0", "ppo", s) for s in (1, 2)
    ]
    table = abs_.bounds_table(runs)
    hopper, dog = table[("Hopper-v5", "ppo")], table[("dm_control_dog-stand-v0", "ppo")]
    assert hopper["seeds"] == [1, 2] and hopper["last_steps"] == [6144, 6144]
    assert hopper["final_fraction"] == pytest.approx((0.20 + 0.40) / 2, abs=1e-6)
    assert hopper["peak_fraction"] == pytest.approx((0.30 + 0.40) / 2, abs=1e-6)
    assert hopper["final_error"] == pytest.approx((0.02 + 0.06) / 2, abs=1e-6)
    assert hopper["peak_error"] == pytest.approx((0.05 + 0.06) / 2, abs=1e-6)
    assert dog["final_fraction"] == pytest.approx(0.50, abs=1e-6) and dog["peak_fraction"] == pytest.approx(
        0.625, abs=1e-6
    )
    assert dog["final_error"] == pytest.approx(0.15, abs=1e-6) and dog["peak_error"] == pytest.approx(0.25, abs=1e-6)
    with_unfinished = abs_.bounds_table(abs_.load_sweeps([str(sweep)], include_unfinished=True))
    assert with_unfinished[("Hopper-v5", "ppo")]["final_fraction"] == pytest.approx((0.2 + 0.4 + 0.99) / 3, abs=1e-6)
    steps, mean, se, n = abs_.seed_curves([runs[("Hopper-v5", "ppo", s)][abs_.FRACTION_TAG] for s in (1, 2)])
    assert steps.tolist() == [2048, 4096, 6144] and n.tolist() == [2, 2, 2]
    assert mean == pytest.approx([0.15, 0.2, 0.3], abs=1e-6) and se == pytest.approx([0.05, 0.1, 0.1], abs=1e-6)


def test_panel_b_refuses_a_sweep_without_the_scalars(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(tmp_path / "runs" / "Hopper-v5__ppo__1__1"))
    writer.add_scalar("charts/other", 1.0, 1)
    writer.close()
    assert_one_error_line("action_bounds_study.py", ["--runs", str(tmp_path)], "logged charts/out_of_bounds_fraction")


def test_check_args_one_line_errors():
    for flags, message in (
        (["--sigma", "0"], "--sigma must be positive"),
        (["--mu-min", "2", "--mu-max", "1"], "need --mu-min < --mu-max"),
        (["--runs", "/nonexistent/sweep"], "not a directory"),
    ):
        with pytest.raises(SystemExit, match=f"^error: .*{re.escape(message)}"):
            abs_.check_args(abs_.tyro.cli(abs_.Args, args=flags))


# ---------------------------------------------------------------- the CLI
def summary_rows(summary: str) -> dict:
    """{μ cell: {column header: cell}} of the summary's panel-c table."""
    lines = summary.splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("| μ |"))

    def cells(line):
        return [cell.strip() for cell in line.strip().strip("|").split("|")]

    header, rows = cells(lines[start]), {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        row = cells(line)
        rows[row[0]] = dict(zip(header, row))
    return rows


# the rows of docs/action_bounds.md's table, to 3 decimals (the KL to 4): mean and std per log ratio
DOCS_TABLE = {
    "-0.1581 (−δ/2)": dict(
        kl=0.1987, naive_kl=0.190, effective=(-0.199, 0.628), naive=(-0.190, 0.601), at_bound=1.265, decides=0.000
    ),
    "0": dict(kl=0.1975, naive_kl=0.200, effective=(-0.199, 0.631), naive=(-0.200, 0.607), at_bound=1.065, decides=0),
    "1": dict(
        kl=0.1313, naive_kl=0.452, effective=(-0.159, 0.609), naive=(-0.452, 0.369), at_bound=-0.200, decides=0.227
    ),
    "2": dict(
        kl=0.0116, naive_kl=1.470, effective=(-0.020, 0.258), naive=(-1.470, 0.048), at_bound=-1.465, decides=0.735
    ),
}


def mean_std(cell: str) -> tuple:
    mean, std = cell.split("±")
    return round(float(mean), 3), round(float(std), 3)


def test_main_writes_the_figure_and_the_issues_numbers(tmp_path, sweep):
    out = abs_.main(["--results-dir", str(tmp_path / "out"), "--num-mu", "36"])
    assert os.path.getsize(out.figure_path) > 20_000 and out.figure_path.endswith("figure2_action_bounds.png")
    with open(out.summary_path) as f:
        summary = f.read()
    assert summary == out.summary
    rows = summary_rows(summary)
    assert list(rows) == ["-0.1581 (−δ/2)", "0", "0.5", "1", "1.5", "2"]
    kl = {mu: float(row["KL(clip N2 ‖ clip N1)"]) for mu, row in rows.items()}
    assert round(kl["-0.1581 (−δ/2)"], 3) == 0.199  # the issue: 0.199 at μ = -δ/2
    assert round(kl["1"], 2) == 0.13 and round(kl["2"], 2) == 0.01  # 0.13 at μ = 1, 0.01 at μ = 2
    assert kl["0"] == pytest.approx(0.1975, abs=1e-4)
    for mu, expected in DOCS_TABLE.items():  # docs/action_bounds.md's table, cell by cell
        row = rows[mu]
        assert round(float(row["KL(clip N2 ‖ clip N1)"]), 4) == expected["kl"], mu
        assert round(float(row["naive KL"]), 3) == expected["naive_kl"], mu
        assert round(float(row["tanh KL"]), 3) == 0.200, mu
        assert row["log PPO ratio"] == "-0.2000 ± 0.6325"  # PPO's log ratio, whatever μ
        assert mean_std(row["log effective ratio"]) == expected["effective"], mu
        assert mean_std(row["log naive ratio"]) == expected["naive"], mu
        assert round(float(row["naive log ratio at a = 1"]), 3) == expected["at_bound"], mu
        assert round(float(row["decides differently"]), 3) == expected["decides"], mu
    decides = float(rows["1"]["decides differently"])
    assert decides == pytest.approx(norm.cdf((np.log(1.2) + 0.2) / np.sqrt(0.4)) - 0.5, abs=1e-4)
    # the naive KL is minus the mean naive log ratio, in every row
    for row in rows.values():
        assert float(row["naive KL"]) == -float(row["log naive ratio"].split("±")[0])
    # the docs' other panel-c numbers: the grid's ends, the limit of the decides-differently share
    c = out.panel_c
    assert c["mu"][-1] == 2.5 and round(c["naive_at_bound"][-1], 2) == -2.10 and round(c["naive_kl"][-1], 2) == 2.10
    assert "naive KL goes from -0.0523 to +2.0976 (at μ = 2.5)" in summary
    limit = 1 - (norm.cdf((np.log(1.2) + 0.2) / np.sqrt(0.4)) - norm.cdf((np.log(0.8) + 0.2) / np.sqrt(0.4)))
    assert round(limit, 3) == 0.758 and abs_.decides_differently(8.0, SIGMA, DELTA) == pytest.approx(limit, abs=1e-9)
    assert "Panel b" not in summary
    with_b = abs_.main(["--results-dir", str(tmp_path / "b"), "--num-mu", "36", "--runs", str(sweep)])
    assert "| Hopper-v5 | ppo | 2 | 6,144 | 30.00 % | 35.00 % | 0.0400 | 0.0550 |" in with_b.summary
    titles = [ax.get_title() for ax in with_b.figure.axes]
    assert [t[:3] for t in titles if t] == ["(a)", "(b)", "(c)"]
    # panel c draws the naive, tanh and clipped KLs
    labels = [line.get_label() for ax in with_b.figure.axes for line in ax.get_lines()]
    for label in ("naive KL", "tanh pair", "KL(clip N₂ ‖ clip N₁)"):
        assert any(label in text for text in labels), label
