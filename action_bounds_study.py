# Figure 2 of "Revisiting Proximal Policy Optimization" (§3.2): what clipping an unbounded Gaussian policy to its Box
# does to the actions and to PPO's ratio. Panel a: the densities of N(0, σ = 0.5), of its clipped variant (with its
# point masses at the bounds) and of its tanh-squashed version; panel c: the log ratios PPO uses, the environment
# sees and a naive one, KL(clip N2 ‖ clip N1), the naive KL (a hypothesis for the paper's curve) and the tanh pair's
# KL, as the means move past the bound (closed forms and quadrature, never sampled); panel b (with --runs):
# out-of-bound actions over training from a benchmark.sh sweep. Usage: docs/action_bounds.md.
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MPLBACKEND", "Agg")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402
from scipy import integrate  # noqa: E402
from scipy.stats import norm  # noqa: E402

FIGURE_NAME = "figure2_action_bounds.png"
SUMMARY_NAME = "figure2_summary.md"
LOW, HIGH = -1.0, 1.0  # the Box in the policy's normalised units
FRACTION_TAG = "charts/out_of_bounds_fraction"
ERROR_TAG = "charts/out_of_bounds_error"
KINDS = ("ppo", "effective", "naive")
KIND_LABELS = {
    "ppo": "PPO's ratio π₂(u)/π₁(u) (unclipped; also the tanh pair's)",
    "effective": "effective ratio of a = clip(u)",
    "naive": "naive N₂(a)/N₁(a) at a = clip(u) (hypothesis)",
}


@dataclass
class Args:
    results_dir: str = "results/action_bounds_study"
    """folder that receives the Figure 2 style PNG and its markdown summary"""
    sigma: float = 0.5
    """standard deviation of every Gaussian (panel a and both policies of panel c; the paper: 0.5)"""
    kl: float = 0.2
    """KL(N2 ‖ N1) of the unclipped pair of panel c, δ²/(2σ²) (the paper: 0.2)"""
    clip_coef: float = 0.2
    """PPO's clip ε: the surrogate clips the ratio to [1 − ε, 1 + ε]"""
    mu_min: float = -1.0
    """panel c: the old policy's first mean μ (N1 = N(μ, σ²), N2 = N(μ + δ, σ²))"""
    mu_max: float = 2.5
    """panel c: the old policy's last mean μ"""
    num_mu: int = 351
    """panel c: means on the grid from --mu-min to --mu-max"""
    table_mus: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)
    """the summary table's means μ (−δ/2, where the pair straddles 0, is always added first)"""
    runs: tuple[str, ...] = ()
    """benchmark.sh sweep folders (each with runs/ and logs/) whose out-of-bounds scalars draw panel b"""
    include_unfinished: bool = False
    """panel b: also use runs of a sweep without a `logs/<config>/<env>__<seed>.done` (running, failed, killed)"""


def check_args(args: Args) -> None:
    """Refuses flag values that cannot work, with one line each, before anything is computed."""
    missing = [d for d in args.runs if not os.path.isdir(d)]
    problems = [
        (not args.sigma > 0, f"--sigma must be positive, got {args.sigma}"),
        (not args.kl > 0, f"--kl must be positive, got {args.kl}"),
        (not 0 < args.clip_coef < 1, f"--clip-coef must be in (0, 1), got {args.clip_coef}"),
        (not args.mu_min < args.mu_max, f"need --mu-min < --mu-max, got {args.mu_min} and {args.mu_max}"),
        (args.num_mu < 2, f"--num-mu must be at least 2, got {args.num_mu}"),
        (not all(map(math.isfinite, args.table_mus)), f"--table-mus must be finite, got {args.table_mus}"),
        (bool(missing), f"--runs: not a directory: {', '.join(missing)}"),
    ]
    for failed, message in problems:
        if failed:
            raise SystemExit(f"error: {message}")


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


# ---------------------------------------------------------------- panel a: densities
def gaussian_density(x, mu: float, sigma: float):
    """The density of N(μ, σ²) at x."""
    return norm.pdf(x, mu, sigma)


def clipped_density(x, mu: float, sigma: float, low: float = LOW, high: float = HIGH):
    """The absolutely continuous part of clip(u, low, high), u ~ N(μ, σ²): the Gaussian density strictly inside
    (low, high), 0 elsewhere. Its point masses at the bounds are clipped_masses."""
    x = np.asarray(x, dtype=np.float64)
    return np.where((x > low) & (x < high), norm.pdf(x, mu, sigma), 0.0)


def clipped_masses(mu: float, sigma: float, low: float = LOW, high: float = HIGH) -> tuple[float, float]:
    """The point masses of clip(u, low, high) at its bounds: (P(u ≤ low), P(u ≥ high)), u ~ N(μ, σ²)."""
    return float(norm.cdf(low, mu, sigma)), float(norm.sf(high, mu, sigma))


def tanh_density(x, mu: float, sigma: float):
    """The density of tanh(u), u ~ N(μ, σ²), on (−1, 1): φ(atanh x; μ, σ) / (1 − x²) (the Jacobian of atanh);
    0 outside."""
    x = np.asarray(x, dtype=np.float64)
    inside = np.abs(x) < 1
    xs = np.where(inside, x, 0.0)
    return np.where(inside, norm.pdf(np.arctanh(xs), mu, sigma) / (1 - xs**2), 0.0)


# ---------------------------------------------------------------- panel c: the ratios
def shift_for_kl(sigma: float, kl: float = 0.2) -> float:
    """The mean shift δ of two Gaussians of std σ with KL = δ²/(2σ²) = kl: δ = sqrt(2 kl) σ."""
    return math.sqrt(2 * kl) * sigma


def ppo_log_ratio(u, mu: float, sigma: float, delta: float):
    """log π2(u)/π1(u) of N2 = N(μ + δ, σ²) over N1 = N(μ, σ²) at the unclipped sample u (the ratio PPO uses):
    (2δ(u − μ) − δ²)/(2σ²)."""
    return (2 * delta * (np.asarray(u, dtype=np.float64) - mu) - delta**2) / (2 * sigma**2)


def tail_log_ratios(mu: float, sigma: float, delta: float, low: float = LOW, high: float = HIGH) -> tuple:
    """The log ratios of the clipped distributions' point masses, (log P2(u ≤ low)/P1(u ≤ low),
    log P2(u ≥ high)/P1(u ≥ high)), from log Φ so that they stay finite far from the bounds."""
    lo = norm.logcdf(low, mu + delta, sigma) - norm.logcdf(low, mu, sigma)
    hi = norm.logsf(high, mu + delta, sigma) - norm.logsf(high, mu, sigma)
    return float(lo), float(hi)


def effective_log_ratio(u, mu: float, sigma: float, delta: float, low: float = LOW, high: float = HIGH):
    """The log ratio of clip N2 over clip N1 at the executed action a = clip(u, low, high): PPO's log ratio where
    low < u < high, and the log ratio of the point masses (tail_log_ratios) where u is at or beyond a bound."""
    u = np.asarray(u, dtype=np.float64)
    lo, hi = tail_log_ratios(mu, sigma, delta, low, high)
    return np.where(u <= low, lo, np.where(u >= high, hi, ppo_log_ratio(u, mu, sigma, delta)))


def naive_log_ratio(u, mu: float, sigma: float, delta: float, low: float = LOW, high: float = HIGH):
    """The naive log ratio: the Gaussian densities taken at the clipped action, log N2(a)/N1(a), a = clip(u).
    At the upper bound it is (2δ(high − μ) − δ²)/(2σ²), unbounded as μ moves past the bound."""
    return ppo_log_ratio(np.clip(u, low, high), mu, sigma, delta)


def _pieces(kind: str, mu: float, sigma: float, delta: float, low: float = LOW, high: float = HIGH):
    """log ratio `kind` as a function of z = (u − μ)/σ ~ N(0, 1), piecewise: (a, b, c_lo, α, β, c_hi) with
    value c_lo for z ≤ a, αz + β for a < z < b, c_hi for z ≥ b. Each kind is non-decreasing in z."""
    alpha, beta = delta / sigma, -(delta**2) / (2 * sigma**2)
    if kind == "ppo":
        return -np.inf, np.inf, 0.0, alpha, beta, 0.0
    a, b = (low - mu) / sigma, (high - mu) / sigma
    if kind == "effective":
        c_lo, c_hi = tail_log_ratios(mu, sigma, delta, low, high)
    elif kind == "naive":
        c_lo, c_hi = alpha * a + beta, alpha * b + beta
    else:
        raise ValueError(f"unknown kind {kind!r}; choose from {', '.join(KINDS)}")
    return a, b, c_lo, alpha, beta, c_hi


def _phi(z):
    return norm.pdf(z)  # 0 at ±inf


def _z_phi(z):
    return 0.0 if np.isinf(z) else z * norm.pdf(z)


def _truncated_moments(a: float, b: float):
    """∫_a^b z^k φ(z) dz for k = 0, 1, 2 (a ≤ b, infinite ends allowed)."""
    m0 = norm.cdf(b) - norm.cdf(a)
    m1 = _phi(a) - _phi(b)
    m2 = m0 + _z_phi(a) - _z_phi(b)
    return m0, m1, m2


def log_ratio_moments(kind: str, mu: float, sigma: float, delta: float, low=LOW, high=HIGH) -> tuple[float, float]:
    """(mean, std) of the log ratio `kind` ("ppo", "effective" or "naive") over u ~ N1 = N(μ, σ²), exactly: the
    point masses P1(u ≤ low), P1(u ≥ high) times their constant values plus the truncated-normal moments of the
    affine part inside."""
    a, b, c_lo, alpha, beta, c_hi = _pieces(kind, mu, sigma, delta, low, high)
    m0, m1, m2 = _truncated_moments(a, b)
    p_lo, p_hi = norm.cdf(a), norm.sf(b)
    mean = p_lo * c_lo + p_hi * c_hi + alpha * m1 + beta * m0
    second = p_lo * c_lo**2 + p_hi * c_hi**2 + alpha**2 * m2 + 2 * alpha * beta * m1 + beta**2 * m0
    return float(mean), float(math.sqrt(max(second - mean**2, 0.0)))


def log_ratio_quantile(kind: str, p, mu: float, sigma: float, delta: float, low=LOW, high=HIGH):
    """The p-quantile of the log ratio `kind` over u ~ N1, exactly: every kind is a non-decreasing function of u,
    so it is that function at u's p-quantile μ + σ Φ⁻¹(p)."""
    a, b, c_lo, alpha, beta, c_hi = _pieces(kind, mu, sigma, delta, low, high)
    z = norm.ppf(p)
    return np.where(z <= a, c_lo, np.where(z >= b, c_hi, alpha * z + beta))


def _clip_side(log_ratio, log_lo: float, log_hi: float):
    """−1 below 1 − ε, 0 inside [1 − ε, 1 + ε], +1 above 1 + ε (on log ratios)."""
    return np.where(log_ratio < log_lo, -1, np.where(log_ratio > log_hi, 1, 0))


def decides_differently(mu: float, sigma: float, delta: float, clip_coef: float = 0.2, low=LOW, high=HIGH) -> float:
    """P_{u ~ N1}(side(r) ≠ side(ρ)), exactly, where r is PPO's ratio, ρ the effective ratio (both at the same
    sample u) and side(x) is −1 for x < 1 − ε, 0 for 1 − ε ≤ x ≤ 1 + ε, +1 for x > 1 + ε: the share of samples on
    which PPO's clip at 1 ± ε decides differently, one ratio inside the clip range and the other outside, or the
    two clipped on different sides. r = ρ inside the Box, so only the tails count: in each, ρ is one constant and
    side(r) changes at the two z where r = 1 ± ε."""
    log_lo, log_hi = math.log(1 - clip_coef), math.log(1 + clip_coef)
    alpha, beta = delta / sigma, -(delta**2) / (2 * sigma**2)
    z_lo, z_hi = (log_lo - beta) / alpha, (log_hi - beta) / alpha  # side(r) = -1 | 0 | +1 on z < z_lo | .. | > z_hi
    regions = {-1: (-np.inf, z_lo), 0: (z_lo, z_hi), 1: (z_hi, np.inf)}
    a, b = (low - mu) / sigma, (high - mu) / sigma
    c_lo, c_hi = tail_log_ratios(mu, sigma, delta, low, high)

    def agree(t0, t1, side):  # P(t0 < z < t1 and side(r(z)) = side)
        r0, r1 = regions[side]
        lo_, hi_ = max(t0, r0), min(t1, r1)
        return norm.cdf(hi_) - norm.cdf(lo_) if hi_ > lo_ else 0.0

    lower = norm.cdf(a) - agree(-np.inf, a, int(_clip_side(c_lo, log_lo, log_hi)))
    upper = norm.sf(b) - agree(b, np.inf, int(_clip_side(c_hi, log_lo, log_hi)))
    return float(max(lower + upper, 0.0))  # the subtractions can leave -1e-17


def clipped_kl(mu_p: float, mu_q: float, sigma: float, low: float = LOW, high: float = HIGH) -> float:
    """KL(clip P ‖ clip Q) for P = N(μ_p, σ²), Q = N(μ_q, σ²) clipped to [low, high], exactly: the continuous part
    ∫_low^high p log(p/q) (log p/q is affine in u) plus both point masses P(u ≤ low) log(P/Q) and P(u ≥ high)
    log(P/Q). By the data-processing inequality it never exceeds (μ_p − μ_q)²/(2σ²)."""
    d = mu_p - mu_q
    # under P, w = (u - μ_p)/σ ~ N(0, 1) and log p(u)/q(u) = (d/σ) w + d²/(2σ²)
    m0, m1, _ = _truncated_moments((low - mu_p) / sigma, (high - mu_p) / sigma)
    inside = (d / sigma) * m1 + d**2 / (2 * sigma**2) * m0
    lp_lo, lq_lo = norm.logcdf(low, mu_p, sigma), norm.logcdf(low, mu_q, sigma)
    lp_hi, lq_hi = norm.logsf(high, mu_p, sigma), norm.logsf(high, mu_q, sigma)
    return float(inside + math.exp(lp_lo) * (lp_lo - lq_lo) + math.exp(lp_hi) * (lp_hi - lq_hi))


def naive_kl(mu: float, sigma: float, delta: float, low: float = LOW, high: float = HIGH) -> float:
    """The naive KL, −E_{u ~ N1}[log N2(a)/N1(a)] at a = clip(u, low, high): the Gaussian densities at the clipped
    action used as if clip N1 and clip N2 had no point masses, i.e. the negated mean of naive_log_ratio, exactly
    (log_ratio_moments). A hypothesis for the paper's "clipped KL" curve. It is no divergence: it can be negative
    (where mass piles up at the lower bound) and it grows without limit as μ moves past the upper bound, where the
    naive log ratio at a = high is (2δ(high − μ) − δ²)/(2σ²)."""
    return -log_ratio_moments("naive", mu, sigma, delta, low, high)[0]


def tanh_log_density(u, mu: float, sigma: float):
    """log density of the action a = tanh(u) under tanh N(μ, σ²), at its pre-tanh sample u (tanh is one-to-one):
    log φ(u; μ, σ) − log(1 − tanh² u), with the Jacobian in its stable form log(1 − tanh² u) = 2(log 2 − u −
    softplus(−2u)), finite where tanh u rounds to ±1."""
    u = np.asarray(u, dtype=np.float64)
    log_phi = -0.5 * ((u - mu) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    return log_phi - 2 * (math.log(2) - u - np.logaddexp(0.0, -2 * u))


def tanh_log_ratio(u, mu: float, sigma: float, delta: float):
    """The tanh pair's log ratio, log tanh N2(a)/tanh N1(a) at the executed action a = tanh(u), from
    tanh_log_density: the Jacobians cancel, so it is PPO's log ratio at the pre-tanh sample u."""
    return tanh_log_density(u, mu + delta, sigma) - tanh_log_density(u, mu, sigma)


def tanh_kl(mu, sigma: float, delta: float):
    """The tanh pair's KL as naive_kl is defined, −E_{u ~ N1}[log tanh N2(a)/tanh N1(a)] at a = tanh(u), i.e.
    KL(tanh N1 ‖ tanh N2), by adaptive quadrature (scipy's quad_vec, at every μ of mu at once) of tanh_log_ratio
    over z = (u − μ)/σ ~ N(0, 1) on |z| ≤ 12 (the rest weighs < 10⁻³²). tanh is one-to-one, so it equals
    KL(N1 ‖ N2) = δ²/(2σ²) at every μ. A float for a scalar mu, else an array."""
    mus = np.asarray(mu, dtype=np.float64)

    def integrand(z):
        return norm.pdf(z) * tanh_log_ratio(mus + sigma * z, mus, sigma, delta)

    kl = -integrate.quad_vec(integrand, -12.0, 12.0, points=(0.0,), epsabs=1e-13, epsrel=1e-12, limit=200)[0]
    return float(kl) if kl.ndim == 0 else kl


def panel_c(mus, sigma: float, kl: float = 0.2, clip_coef: float = 0.2, low=LOW, high=HIGH) -> dict:
    """Every panel-c quantity at each old-policy mean μ in mus (N1 = N(μ, σ²), N2 = N(μ + δ, σ²), δ = shift_for_kl):
    per kind of log ratio its mean, std and 10 % / 90 % quantiles over u ~ N1; the naive log ratio at the upper
    bound; P1(out of the Box); the decides-differently fraction; KL(clip N2 ‖ clip N1); the naive KL; the tanh
    pair's KL."""
    mus = np.asarray(mus, dtype=np.float64)
    delta = shift_for_kl(sigma, kl)
    out = dict(mu=mus, delta=delta, sigma=sigma, kl=kl, clip_coef=clip_coef)
    for kind in KINDS:
        moments = np.array([log_ratio_moments(kind, m, sigma, delta, low, high) for m in mus])
        out[f"{kind}_mean"], out[f"{kind}_std"] = moments[:, 0], moments[:, 1]
        for p in (0.1, 0.9):
            out[f"{kind}_q{round(100 * p)}"] = np.array(
                [float(log_ratio_quantile(kind, p, m, sigma, delta, low, high)) for m in mus]
            )
    out["naive_at_bound"] = ppo_log_ratio(high, mus, sigma, delta)
    out["out_of_bounds"] = np.array([sum(clipped_masses(m, sigma, low, high)) for m in mus])
    out["decides_differently"] = np.array([decides_differently(m, sigma, delta, clip_coef, low, high) for m in mus])
    out["clipped_kl"] = np.array([clipped_kl(m + delta, m, sigma, low, high) for m in mus])
    out["naive_kl"] = np.array([naive_kl(m, sigma, delta, low, high) for m in mus])
    out["tanh_kl"] = tanh_kl(mus, sigma, delta)
    return out


# ---------------------------------------------------------------- panel b: out-of-bound actions in a sweep
def parse_run_folder(name: str):
    """`{env}__{config}__{seed}__{time}` -> (env, config, seed, time), or None if it does not parse. Env ids have
    "/" replaced by "_" and never contain "__"; the config is everything between the env and the seed."""
    parts = name.split("__")
    if len(parts) < 4 or not parts[0]:
        return None
    try:
        seed, stamp = int(parts[-2]), int(parts[-1])
    except ValueError:
        return None
    config = "__".join(parts[1:-2])
    return (parts[0], config, seed, stamp) if config else None


def read_bounds_scalars(run_dir) -> dict:
    """{tag: (steps, values)} of the two out-of-bounds scalars in one tensorboard run folder, sorted by step
    (stable); a tag the run did not log is absent."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    out = {}
    for tag in (FRACTION_TAG, ERROR_TAG):
        if tag in acc.Tags()["scalars"]:
            events = acc.Scalars(tag)
            steps = np.array([e.step for e in events], dtype=np.int64)
            values = np.array([e.value for e in events], dtype=np.float64)
            order = np.argsort(steps, kind="stable")
            out[tag] = (steps[order], values[order])
    return out


def load_sweeps(dirs, include_unfinished: bool = False) -> dict:
    """{(env, config, seed): {tag: (steps, values)}} of the run folders under each DIR/runs (or DIR itself when it
    has no runs/) that logged both out-of-bounds scalars. Where DIR has a logs/ folder, runs without
    `logs/<config>/<env>__<seed>.done` are left out with a warning unless include_unfinished. Of folders with the
    same (env, config, seed) the latest time is kept (a warning). No such run at all: a one-line SystemExit."""
    found = {}
    for d in map(Path, dirs):
        run_root = d / "runs" if (d / "runs").is_dir() else d
        logs = d / "logs" if run_root != d else d.parent / "logs"
        unfinished, without = [], []
        for folder in sorted(p for p in run_root.iterdir() if p.is_dir()):
            parsed = parse_run_folder(folder.name)
            if parsed is None:
                continue
            env, config, seed, stamp = parsed
            scalars = read_bounds_scalars(folder)
            if set(scalars) != {FRACTION_TAG, ERROR_TAG}:
                without.append(folder.name)
                continue
            if logs.is_dir() and not include_unfinished and not (logs / config / f"{env}__{seed}.done").is_file():
                unfinished.append(folder.name)
                continue
            previous = found.get((env, config, seed))
            if previous is not None:
                older, newer = sorted([previous, (stamp, folder, scalars)], key=lambda c: (c[0], str(c[1])))
                warn(f"two folders for env={env} config={config} seed={seed}: keeping {newer[1]}, ignoring {older[1]}")
                found[(env, config, seed)] = newer
            else:
                found[(env, config, seed)] = (stamp, folder, scalars)
        if without:
            warn(
                f"skipped {len(without)} run(s) in {run_root} without both out-of-bounds scalars: {', '.join(without)}"
            )
        if unfinished:
            warn(
                f"left out {len(unfinished)} unfinished run(s), with no .done in {logs} (--include-unfinished keeps "
                f"them): {', '.join(unfinished)}"
            )
    if not found:
        raise SystemExit(
            f"error: no finished run under {', '.join(map(str, dirs))} logged {FRACTION_TAG} and {ERROR_TAG} "
            "(train with --no-bounded-actions; unfinished runs need --include-unfinished)"
        )
    return {key: scalars for key, (_, _, scalars) in sorted(found.items())}


def seed_curves(curves) -> tuple:
    """Seeds' (steps, values) -> (steps, mean, standard error, n) over the seeds that logged each step (the union
    of their steps); SE = std(ddof=1)/sqrt(n), 0 where n = 1."""
    steps = np.unique(np.concatenate([s for s, _ in curves]))
    table = np.full((len(curves), len(steps)), np.nan)
    for k, (s, v) in enumerate(curves):
        table[k, np.searchsorted(steps, s)] = v
    n = np.sum(~np.isnan(table), axis=0)
    mean = np.nanmean(table, axis=0)
    dev = np.where(np.isnan(table), 0.0, table - mean) ** 2
    se = np.where(n > 1, np.sqrt(dev.sum(axis=0) / np.maximum(n - 1, 1)) / np.sqrt(n), 0.0)
    return steps, mean, se, n


def bounds_table(runs: dict) -> dict:
    """{(env, config): row} with, for the fraction and the error, the final (each seed's last logged value) and
    the peak (each seed's maximum), each averaged over seeds, and the seeds and their last steps."""
    groups = {}
    for (env, config, seed), scalars in runs.items():
        groups.setdefault((env, config), {})[seed] = scalars
    table = {}
    for key, seeds in sorted(groups.items()):
        row = dict(seeds=sorted(seeds), last_steps=[int(seeds[s][FRACTION_TAG][0][-1]) for s in sorted(seeds)])
        for tag, name in ((FRACTION_TAG, "fraction"), (ERROR_TAG, "error")):
            row[f"final_{name}"] = float(np.mean([seeds[s][tag][1][-1] for s in seeds]))
            row[f"peak_{name}"] = float(np.mean([seeds[s][tag][1].max() for s in seeds]))
        table[key] = row
    return table


# ---------------------------------------------------------------- summary and figure
def summary_markdown(c: dict, table_mus, bounds: dict | None = None) -> str:
    """The panel-c quantities at table_mus (−δ/2 first) and, with a sweep, the panel-b table, as markdown."""
    mus = [-c["delta"] / 2, *table_mus]
    at = panel_c(mus, c["sigma"], c["kl"], c["clip_coef"])
    eps = c["clip_coef"]
    lines = [
        "# Figure 2: clipping an unbounded Gaussian policy to the Box [−1, 1]",
        "",
        f"Panel c: N1 = N(μ, σ²) (old policy, samples u ~ N1), N2 = N(μ + δ, σ²), σ = {c['sigma']:g}, "
        f"δ = sqrt(2 · {c['kl']:g}) σ = {c['delta']:.4f}, KL(N2 ‖ N1) = {c['kl']:g}; PPO's clip ε = {eps:g}. "
        "Exact (closed forms over u ~ N1; the tanh KL by adaptive quadrature). Log ratios as mean ± std; "
        "'decides differently': share of samples whose PPO ratio and effective ratio fall on different sides of "
        f"[{1 - eps:g}, {1 + eps:g}]. 'naive KL': −E_N1[log N2(a)/N1(a)] at a = clip(u), the negated mean of the "
        "log naive ratio (the Gaussian densities used as if the clipped policies had no point masses; a hypothesis "
        "for the paper's curve). 'tanh KL': the same for the tanh-bounded pair, −E_N1[log of the tanh densities' "
        "ratio at a = tanh(u)]; its log ratio is PPO's, at the pre-tanh sample u.",
        "",
        "| μ | P1(u out of Box) | KL(clip N2 ‖ clip N1) | naive KL | tanh KL | log PPO ratio | log effective ratio "
        "| log naive ratio | naive log ratio at a = 1 | decides differently |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, mu in enumerate(at["mu"]):
        name = f"{mu:.4f} (−δ/2)" if k == 0 else f"{mu:g}"
        cells = [f"{at[f'{kind}_mean'][k]:+.4f} ± {at[f'{kind}_std'][k]:.4f}" for kind in KINDS]
        lines.append(
            f"| {name} | {at['out_of_bounds'][k]:.4f} | {at['clipped_kl'][k]:.4f} | {at['naive_kl'][k]:+.4f} "
            f"| {at['tanh_kl'][k]:.4f} | {' | '.join(cells)} "
            f"| {at['naive_at_bound'][k]:+.4f} | {at['decides_differently'][k]:.4f} |"
        )
    lines += [
        "",
        f"KL(clip N2 ‖ clip N1) ≤ KL(N2 ‖ N1) = {c['kl']:g} at every μ (data-processing inequality); its maximum on "
        f"the grid μ ∈ [{c['mu'][0]:g}, {c['mu'][-1]:g}] is {c['clipped_kl'].max():.4f}. On that grid the naive KL "
        f"goes from {c['naive_kl'][0]:+.4f} to {c['naive_kl'][-1]:+.4f} (at μ = {c['mu'][-1]:g}), and the tanh KL "
        f"stays within {np.abs(c['tanh_kl'] - c['kl']).max():.0e} of {c['kl']:g}.",
    ]
    if bounds:
        lines += [
            "",
            "## Panel b: out-of-bound actions over training",
            "",
            "Per task and config, over seeds: final = each seed's last logged value, peak = each seed's maximum, "
            "both averaged over seeds. Fraction: share of action components outside [−1, 1]; error: mean "
            "|u − clip(u)| over all components.",
            "",
            "| task | config | seeds | last step | final fraction | peak fraction | final error | peak error |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for (env, config), row in bounds.items():
            steps = sorted(set(row["last_steps"]))
            last = f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,} to {steps[-1]:,}"
            lines.append(
                f"| {env} | {config} | {len(row['seeds'])} | {last} | {100 * row['final_fraction']:.2f} % "
                f"| {100 * row['peak_fraction']:.2f} % | {row['final_error']:.4f} | {row['peak_error']:.4f} |"
            )
    return "\n".join(lines) + "\n"


def _draw_panel_a(ax, sigma: float):
    x = np.linspace(-2.0, 2.0, 2001)
    inside = np.linspace(LOW, HIGH, 2001)[1:-1]
    ax.plot(x, gaussian_density(x, 0.0, sigma), color="C0", lw=1.5, label=f"Gaussian N(0, σ = {sigma:g})")
    ax.plot(inside, clipped_density(inside, 0.0, sigma), color="C1", lw=2.2, ls="--", label="clipped to [−1, 1]")
    ax.plot(inside, tanh_density(inside, 0.0, sigma), color="C2", lw=1.5, label="tanh-bounded")
    lo, hi = clipped_masses(0.0, sigma)
    top = 1.15 * gaussian_density(0.0, 0.0, sigma)
    masses = ax.twinx()
    masses.stem([LOW, HIGH], [lo, hi], linefmt="C1-", markerfmt="C1o", basefmt=" ")
    masses.set_ylim(0, max(lo, hi) / 0.6)
    masses.set_ylabel("point mass of the clipped variant", color="C1")
    masses.tick_params(axis="y", colors="C1")
    for x0, m, ha in ((LOW, lo, "left"), (HIGH, hi, "right")):
        offset = (4 if ha == "left" else -4, 6)
        masses.annotate(
            f"P = {100 * m:.2f} %", (x0, m), xytext=offset, textcoords="offset points", ha=ha, color="C1", fontsize=8
        )
    ax.plot([], [], "C1o-", label=f"point masses at ±1 (right axis): {100 * (lo + hi):.1f} % in all")
    for b in (LOW, HIGH):
        ax.axvline(b, color="gray", lw=0.8, ls=":")
    ax.set_ylim(0, top)
    ax.set_xlabel("action x (Box [−1, 1])")
    ax.set_ylabel("density")
    ax.set_title(f"(a) densities of x ~ N(0, σ = {sigma:g}) and its bounded versions", fontsize=10)
    ax.legend(loc="upper left", fontsize=7.5)


def _draw_panel_b(axes, runs: dict):
    groups = {}
    for (env, config, seed), scalars in runs.items():
        groups.setdefault((env, config), []).append(scalars)
    several = len({config for _, config in groups}) > 1
    for k, ((env, config), seeds) in enumerate(sorted(groups.items())):
        label = f"{env} ({config})" if several else env
        for ax, tag, scale in ((axes[0], FRACTION_TAG, 100.0), (axes[1], ERROR_TAG, 1.0)):
            steps, mean, se, _ = seed_curves([s[tag] for s in seeds])
            ax.plot(steps, scale * mean, color=f"C{k % 10}", lw=1.3, label=f"{label}, {len(seeds)} seeds")
            ax.fill_between(steps, scale * (mean - se), scale * (mean + se), color=f"C{k % 10}", alpha=0.25, lw=0)
    axes[0].set_title("(b) out-of-bound actions over training (mean ± SE over seeds)", fontsize=10)
    axes[0].set_ylabel("out-of-bound action components (%)")
    axes[1].set_ylabel("mean out-of-bound error |u − clip(u)|")
    axes[1].set_xlabel("env steps")
    axes[0].legend(fontsize=7.5)
    for ax in axes:
        ax.grid(alpha=0.3)


def _draw_panel_c(axes, c: dict):
    ax, kls, shares = axes
    mu = c["mu"]
    styles = {"ppo": ("C0", "-"), "effective": ("C3", "-"), "naive": ("C4", "--")}
    for kind in KINDS:
        color, ls = styles[kind]
        ax.plot(mu, c[f"{kind}_mean"], color=color, ls=ls, lw=2.0, label=KIND_LABELS[kind])
        for sign in (-1, 1):
            ax.plot(mu, c[f"{kind}_mean"] + sign * c[f"{kind}_std"], color=color, ls=ls, lw=0.8, alpha=0.8)
    ax.plot(mu, c["naive_at_bound"], color="black", ls=":", lw=1.2, label="naive log ratio at a = 1")
    eps = c["clip_coef"]
    for y in (math.log(1 - eps), math.log(1 + eps)):
        ax.axhline(y, color="gray", lw=0.7, ls="-.")
    ax.plot([], [], color="gray", lw=0.7, ls="-.", label=f"PPO's clip: log(1 ± {eps:g})")
    ax.plot([], [], color="gray", lw=0.8, label="thin lines: mean ± std")
    ax.set_ylabel("log ratio over u ~ N₁ (thick: mean)")
    low, high = ax.get_ylim()
    ax.set_ylim(low - 0.3 * (high - low), high)  # room for the legend
    ax.set_title(
        f"(c) log ratios, KLs: N₁ = N(μ, σ²), N₂ = N(μ + δ, σ²), σ = {c['sigma']:g}, KL(N₂‖N₁) = {c['kl']:g}",
        fontsize=9.5,
    )
    ax.legend(fontsize=7, loc="lower left")
    kls.plot(mu, c["naive_kl"], color="C4", ls="--", lw=1.8, label="naive KL −E₁[log N₂(a)/N₁(a)] (hypothesis)")
    kls.plot(mu, c["tanh_kl"], color="C2", lw=4.0, alpha=0.5, label="tanh pair: KL(tanh N₁ ‖ tanh N₂)")
    kls.plot(mu, c["clipped_kl"], color="C3", lw=1.6, label="KL(clip N₂ ‖ clip N₁)")
    kls.axhline(c["kl"], color="black", lw=0.8, ls=":", label=f"KL(N₂ ‖ N₁) = {c['kl']:g} (bounds the clipped KL)")
    kls.set_ylabel("KL (nats)")
    kls.legend(fontsize=7, loc="upper left")
    shares.plot(mu, c["decides_differently"], color="C5", lw=1.4, label="PPO's clip decides differently")
    shares.plot(mu, c["out_of_bounds"], color="gray", lw=1.0, ls="--", label="P₁(u outside the Box)")
    shares.set_ylim(-0.05, 1.05)
    shares.set_xlabel("old policy's mean μ")
    shares.set_ylabel("share of samples u ~ N₁")
    shares.legend(fontsize=7, loc="upper left")
    for a in axes:
        a.axvline(HIGH, color="black", lw=1.0)
        a.grid(alpha=0.3)
    for a in axes[:-1]:
        a.tick_params(labelbottom=False)
    bound = dict(xycoords=("data", "axes fraction"), xytext=(3, -12), textcoords="offset points", fontsize=8)
    ax.annotate("bound a = 1", (HIGH, 1), **bound)


def plot_figure2(c: dict, path: str, runs: dict | None = None):
    """Figure 2 style: (a) the densities, (b) with runs the out-of-bound fraction and error over training, (c) the
    log ratios (mean ± std over u ~ N1) against μ, below them the clipped, naive and tanh KLs, and at the bottom
    the decides-differently share and P1(out of the Box). Returns the (closed) figure."""
    columns = 3 if runs else 2
    fig = plt.figure(figsize=(6.2 * columns, 8.0), layout="constrained")
    grid = fig.add_gridspec(1, columns)
    _draw_panel_a(fig.add_subplot(grid[0, 0]), c["sigma"])
    if runs:
        rows = grid[0, 1].subgridspec(2, 1, height_ratios=(1.6, 1.0))
        top = fig.add_subplot(rows[0])
        _draw_panel_b((top, fig.add_subplot(rows[1], sharex=top)), runs)
    rows = grid[0, columns - 1].subgridspec(3, 1, height_ratios=(1.6, 1.0, 0.8))
    top = fig.add_subplot(rows[0])
    _draw_panel_c((top, fig.add_subplot(rows[1], sharex=top), fig.add_subplot(rows[2], sharex=top)), c)
    fig.suptitle("Figure 2: a Gaussian policy clipped to its Box [−1, 1] (Revisiting PPO, §3.2)", fontsize=11)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig


def main(argv=None):
    args = tyro.cli(Args, args=argv)
    check_args(args)
    start = time.time()
    runs = load_sweeps(args.runs, args.include_unfinished) if args.runs else None
    c = panel_c(np.linspace(args.mu_min, args.mu_max, args.num_mu), args.sigma, args.kl, args.clip_coef)
    bounds = bounds_table(runs) if runs else None
    os.makedirs(args.results_dir, exist_ok=True)
    figure_path, summary_path = (os.path.join(args.results_dir, n) for n in (FIGURE_NAME, SUMMARY_NAME))
    summary = summary_markdown(c, args.table_mus, bounds)
    with open(summary_path, "w") as f:
        f.write(summary)
    figure = plot_figure2(c, figure_path, runs)
    print(summary, flush=True)
    print(f"wrote {figure_path} and {summary_path} ({time.time() - start:.1f}s)")
    return SimpleNamespace(
        args=args,
        panel_c=c,
        runs=runs,
        bounds=bounds,
        summary=summary,
        figure=figure,
        figure_path=figure_path,
        summary_path=summary_path,
    )


if __name__ == "__main__":
    main()
