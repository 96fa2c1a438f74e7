# Learning curves and final-return tables from the tensorboard runs of the training scripts (and benchmark.sh).
#
# Reads:  every run folder `{env}__{exp_name}__{seed}__{time}` (what ppo_plus_continuous.py, ppo_continuous.py,
#         trpo_continuous.py and sac_continuous.py write under `runs/`) in each DIR, where DIR is either a sweep
#         directory of benchmark.sh (`results/benchmark/<name>`, whose `runs/` is read and `logs/` ignored) or a
#         directory of run folders itself; the scalar `--key` (default `eval/episodic_return`).
# Writes: per DIR, `<name>.png` (one panel per env, one line per exp: mean ± standard error over seeds of the
#         binned, rolling-mean-smoothed curves) and `<name>.md` (final returns and means of the last --last
#         values per exp and env; an aggregate over envs: IQM of min-max-normalised final returns with a
#         stratified-bootstrap 95% CI, as rliable does; one row per run: final, last, best, training return, wall
#         time, and, from a sweep's logs, --compile or eager and the commit), into `--out-dir` (default: DIR
#         itself). <name> is DIR's name, or the sweep's for a sweep's `runs/`.
#         With LABEL=DIR arguments (and --name NAME) instead: ONE `NAME.png` and `NAME.md` (default: into the current
#         directory) comparing the sweeps, each sweep's exp shown as LABEL, or as LABEL/exp where it has several (after
#         the `.done` filter, which reads each sweep's own `logs/`). An argument is split at its first `=` unless it is
#         an existing path (`./a=b` is the folder `a=b`; `lab=a=b` labels it); plain DIRs and LABEL=DIR do not mix;
#         labels and NAME are letters, digits and . _ + - (no `__`).
#         Panels and table columns go in Figure 4's order (Hopper, Walker2d, HalfCheetah, Ant, Humanoid), other
#         envs after them, sorted; each panel's title gives its env's budget (the `.done` marker's
#         --total-timesteps, else the largest logged step).
#         With --compare A B instead: writes nothing and prints, per DIR and env, config A minus config B on the
#         per-seed means of the last --last values, with a Welch 95% interval and a percentile bootstrap one.
# Usage:  python plot_results.py                                   # ./runs -> runs/runs.{png,md}
#         python plot_results.py results/benchmark/mujoco results/benchmark/dog --out-dir figures
#         python plot_results.py v1=results/benchmark/mujoco v2=results/benchmark/mujoco2 --name v1_vs_v2 --out-dir figs
#         python plot_results.py runs --key eval/episodic_return --window 1 --bin-size 10000
#         python plot_results.py docs/evidence/fig4 --compare ppo_plus ppo
import math
import re
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Dict, List, Literal, NamedTuple, Optional, Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402
import tyro  # noqa: E402


@dataclass
class Args:
    dirs: tyro.conf.Positional[Annotated[List[str], tyro.conf.arg(metavar="[DIR ... | LABEL=DIR ...]")]] = field(
        default_factory=lambda: ["runs"]
    )
    """sweep dirs (with a `runs/`) or dirs of run folders, a figure and table each; or LABEL=DIR ...: one for all"""
    key: str = "eval/episodic_return"
    """the tensorboard scalar to plot and tabulate"""
    window: int = 5
    """the trailing rolling mean over this many consecutive bins of each run (1: no smoothing)"""
    bin_size: Optional[int] = None
    """env steps per bin: s -> round(s / bin_size) * bin_size (halves up); default: the median logged eval spacing"""
    band: Literal["se", "std"] = "se"
    """the shaded band: standard error over seeds, or their standard deviation (the paper's Figs. 4-5 captions)"""
    out_dir: Optional[str] = None
    """where the figures and tables go (default: each DIR itself; with LABEL=DIR, the current directory)"""
    name: Optional[str] = None
    """with LABEL=DIR arguments (and only then, required): the combined outputs' name, NAME.png and NAME.md"""
    resamples: int = 10000
    """the number of bootstrap resamples of the aggregate's 95% confidence interval (and of --compare's)"""
    seed: int = 0
    """seed of the bootstraps"""
    include_unfinished: bool = False
    """in a benchmark.sh sweep, also use runs without a `logs/<config>/<env>__<seed>.done` (running, failed, killed)"""
    compare: Annotated[Optional[Tuple[str, str]], tyro.conf.arg(metavar="A B")] = None
    """print config A minus config B per env (Welch 95% CI, bootstrap CI) instead of writing the figure and table"""
    last: int = 5
    """each seed's score in --compare and in the table's last-values columns: the mean of its last this many values"""
    note: str = ""
    """a last line for the figure's title: what its reader must know that the runs do not say (a cut budget, say)"""
    code: List[str] = field(default_factory=list)
    """CHECKOUT=COMMIT ...: the commit of a sweep's runs whose log names none, by the folder their script ran from"""


class RunName(NamedTuple):
    env: str
    exp: str
    seed: int
    time: int


class Run(NamedTuple):
    name: RunName
    path: Path
    steps: np.ndarray  # the raw logged steps of --key, in step order
    values: np.ndarray  # the raw logged values of --key
    budget: Optional[int] = None  # --total-timesteps of its benchmark.sh `.done` marker, where it has one
    base: Optional[Path] = None  # its benchmark.sh logs/<exp>/<env>__<seed> (.log, .done), in a sweep


def warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


# ---------------------------------------------------------------- reading
def parse_run_name(name: str) -> Optional[RunName]:
    """`{env}__{exp}__{seed}__{time}` -> RunName, or None if it does not parse. Env ids never contain `__`, exp
    names may (everything between the env and the seed), seed and time are integers."""
    parts = name.split("__")
    if len(parts) < 4 or not parts[0]:
        return None
    exp = "__".join(parts[1:-2])
    try:
        seed, stamp = int(parts[-2]), int(parts[-1])
    except ValueError:
        return None
    return RunName(parts[0], exp, seed, stamp) if exp else None


def resolve_dir(path: str) -> Tuple[Path, str]:
    """DIR -> (the folder holding the run folders, the name its figure and table get)."""
    d = Path(path)
    if not d.is_dir():
        raise SystemExit(f"error: {path} does not exist or is not a directory")
    if (d / "runs").is_dir():
        return d / "runs", d.resolve().name
    sweep = d.resolve().name == "runs" and (d.resolve().parent / "logs").is_dir()  # benchmark.sh's <sweep>/runs
    return d, (d.resolve().parent.name if sweep else d.resolve().name)


def read_scalar(run_dir: Path, key: str) -> Tuple[np.ndarray, np.ndarray]:
    """The (steps, values) of one scalar in a tensorboard run folder, sorted by step (stable); empty if absent."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    if key not in acc.Tags()["scalars"]:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    events = acc.Scalars(key)
    steps = np.array([e.step for e in events], dtype=np.int64)
    values = np.array([e.value for e in events], dtype=np.float64)
    order = np.argsort(steps, kind="stable")
    return steps[order], values[order]


def load_runs(run_root: Path, key: str) -> Dict[Tuple[str, str, int], Run]:
    """{(env, exp, seed): Run} of the run folders directly under run_root that have `key`. Folders whose names do
    not parse are skipped (one warning line); of duplicate (env, exp, seed) folders the latest time is kept (one
    warning line each); runs without `key` are skipped (one warning line)."""
    named, unparsable = {}, []
    for d in sorted(p for p in run_root.iterdir() if p.is_dir()):
        parsed = parse_run_name(d.name)
        if parsed is None:
            unparsable.append(d.name)
        else:
            named.setdefault((parsed.env, parsed.exp, parsed.seed), []).append((parsed, d))
    if unparsable:
        warn(
            f"skipped {len(unparsable)} folder(s) in {run_root} not named env__exp__seed__time: {', '.join(unparsable)}"
        )
    runs, missing = {}, []
    for ident, candidates in sorted(named.items()):
        candidates.sort(key=lambda c: (c[0].time, c[1].name))
        parsed, d = candidates[-1]
        if len(candidates) > 1:
            warn(
                f"{len(candidates)} folders for env={ident[0]} exp={ident[1]} seed={ident[2]}: keeping the latest, "
                f"{d.name}; ignoring {', '.join(c[1].name for c in candidates[:-1])}"
            )
        steps, values = read_scalar(d, key)
        if len(steps) == 0:
            missing.append(d.name)
        else:
            runs[ident] = Run(parsed, d, steps, values)
    if missing:
        warn(f"skipped {len(missing)} run(s) in {run_root} without {key!r}: {', '.join(missing)}")
    return runs


def finished_only(runs: Dict[Tuple[str, str, int], Run], logs: Path) -> Dict[Tuple[str, str, int], Run]:
    """The runs of a benchmark.sh sweep that finished, i.e. have `logs/<exp>/<env>__<seed>.done`; a running, failed
    or killed run would otherwise enter the tables with a last evaluation that is not its final one."""
    kept = {k: r for k, r in runs.items() if (logs / k[1] / f"{k[0]}__{k[2]}.done").is_file()}
    left = sorted(set(runs) - set(kept))
    if left:
        warn(
            f"left out {len(left)} unfinished run(s), with no .done in {logs} (--include-unfinished keeps them): "
            + ", ".join(f"{env} {exp} seed {seed}" for env, exp, seed in left)
        )
    return kept


def marker_budget(marker: Path) -> Optional[int]:
    """The --total-timesteps of the command a benchmark.sh `.done` marker records, or None (no marker, no flag)."""
    if not marker.is_file():
        return None
    found = re.search(r"--total-timesteps[= ](\d+)", marker.read_text())
    return int(found.group(1)) if found else None


def with_budgets(runs: Dict[Tuple[str, str, int], Run], logs: Path) -> Dict[Tuple[str, str, int], Run]:
    """The runs of a benchmark.sh sweep, each with its `logs/<exp>/<env>__<seed>` and the budget its `.done` marker
    records."""
    out = {}
    for (env, exp, seed), r in runs.items():
        base = logs / exp / f"{env}__{seed}"
        out[(env, exp, seed)] = r._replace(budget=marker_budget(base.with_name(base.name + ".done")), base=base)
    return out


def relabel(runs: Dict[Tuple[str, str, int], Run], label: str) -> Dict[Tuple[str, str, int], Run]:
    """A sweep's runs under its LABEL=DIR label: every exp becomes LABEL where the runs have one exp (over all
    envs), and LABEL/exp where they have several."""
    several = len({exp for _, exp, _ in runs}) > 1
    shown = {exp: f"{label}/{exp}" if several else label for _, exp, _ in runs}
    return {
        (env, shown[exp], seed): run._replace(name=run.name._replace(exp=shown[exp]))
        for (env, exp, seed), run in runs.items()
    }


# ---------------------------------------------------------------- what a run's folder and log say about it
EAGER_FALLBACK = "warning: --compile runs eager"  # ppo_plus_continuous.py's line where inductor cannot compile
CODE_IN_HEADER = re.compile(r"^# (?:in|resuming) .*?, code (\S+): ", re.M)  # benchmark.sh's log header lines


def wall_time(run_dir: Path) -> Tuple[float, int]:
    """(seconds, segments): the sum over the run folder's event files (one per start or resume) of the time from
    each file's first event to its last, so the time a stopped run spent stopped is left out."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    total, files = 0.0, sorted(run_dir.glob("events.out.tfevents.*"))
    for f in files:
        times = [e.wall_time for e in EventFileLoader(str(f)).Load()]
        total += max(times) - min(times) if times else 0.0
    return total, len(files)


def training_return(run: Run, span: int = 100_000) -> Tuple[float, int]:
    """(mean, episodes) of `charts/episodic_return` over the episodes that ended in the run's last `span` env steps:
    after its budget (else its last logged step) minus span. (nan, 0) where none did."""
    steps, values = read_scalar(run.path, "charts/episodic_return")
    end = run.budget if run.budget is not None else int(run.steps[-1])
    kept = values[steps > end - span]
    return (float(kept.mean()) if len(kept) else math.nan), len(kept)


def log_facts(run: Run, checkouts: Dict[str, str]) -> Tuple[str, str]:
    """(mode, code) of a sweep's run, from its `.done` marker (an unfinished run's: its log's header) and log.
    mode: `--compile` where its command has the flag and its log no EAGER_FALLBACK line, `eager (--compile fell
    back)` where it has one, else `eager`. code: the commit(s) its log's header lines name (benchmark.sh writes
    them), else checkouts[the folder its script ran from], else `?`. ("-", "-") for a run outside a sweep."""
    if run.base is None:
        return "-", "-"
    marker, log_path = (run.base.with_name(run.base.name + suffix) for suffix in (".done", ".log"))
    log = log_path.read_text(errors="replace") if log_path.is_file() else ""
    header = re.search(r"^# (?:in|resuming) .*?: (.*)$", log, re.M)  # an unfinished run's command (no marker)
    command = marker.read_text() if marker.is_file() else header.group(1) if header else ""
    compiled = "--compile" in command.split()
    mode = ("eager (--compile fell back)" if EAGER_FALLBACK in log else "--compile") if compiled else "eager"
    codes = list(dict.fromkeys(CODE_IN_HEADER.findall(log)))
    if not codes:
        script = next((Path(t) for t in command.split() if t.endswith(".py")), None)
        codes = [checkouts.get(str(script.parent), "?") if script else "?"]
    return mode, " + ".join(codes)


# ---------------------------------------------------------------- maths
PAPER_ORDER = ("Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid")  # Figure 4's panels, in the paper's order


def env_order(envs) -> List[str]:
    """The envs in panel and column order: the MuJoCo tasks in Figure 4's order (Hopper, Walker2d, HalfCheetah, Ant,
    Humanoid; any version, `Hopper-v5` or `Hopper-v4`), then every other env, sorted."""

    def rank(env):
        task = re.fullmatch(r"(\w+)-v\d+", env)
        task = task.group(1) if task else None
        return (PAPER_ORDER.index(task) if task in PAPER_ORDER else len(PAPER_ORDER), env)

    return sorted(set(envs), key=rank)


def env_budgets(runs) -> Dict[str, int]:
    """{env: its budget in env steps}: the largest over its runs of each run's `.done` --total-timesteps, or, for a
    run without one, its largest logged step."""
    out = {}
    for (env, _, _), run in runs.items():
        out[env] = max(out.get(env, 0), run.budget if run.budget is not None else int(run.steps[-1]))
    return out


def fmt_steps(n: int) -> str:
    """1000000 -> 1M, 2500000 -> 2.5M, 200000 -> 200k, 98304 -> 98,304."""
    if n >= 1_000_000 and n % 100_000 == 0:
        return f"{n / 1e6:g}M"
    return f"{n // 1000}k" if n % 1000 == 0 and n > 0 else f"{n:,}"


def eval_spacing(runs) -> int:
    """The default --bin-size of a figure: the lower median of the spacings between consecutive logged steps, pooled
    over all its runs, each run's first logged step counting as its spacing from step 0 (the scripts first evaluate
    at --eval-every). So each bin holds about one evaluation per run, whatever --eval-every was: PPO+ at 20000,
    40000, ... and PPO at 20480, ..., 81920, 98304 (as many runs each) get 20000, the old fixed default. The lower
    median is a spacing some run logged (an integer), and the odd short one (a truncated last rollout) does not move
    it. 1 if no run has a positive step."""
    spacings = np.concatenate([np.diff(np.unique(np.concatenate([[0], r.steps]))) for r in runs.values()])
    spacings = np.sort(spacings[spacings > 0])
    return int(spacings[(len(spacings) - 1) // 2]) if len(spacings) else 1


def bin_and_smooth(steps, values, bin_size: int, window: int) -> Tuple[np.ndarray, np.ndarray]:
    """One run's curve: each step goes to the bin round(step / bin_size) * bin_size (halves up), values in one
    bin are averaged, then a trailing rolling mean over `window` consecutive bins of this run (min periods 1)."""
    steps, values = np.asarray(steps), np.asarray(values, dtype=np.float64)
    bins = np.floor(steps / bin_size + 0.5).astype(np.int64) * bin_size
    uniq, inverse = np.unique(bins, return_inverse=True)
    binned = np.bincount(inverse, weights=values) / np.bincount(inverse)
    csum = np.concatenate([[0.0], np.cumsum(binned)])
    hi = np.arange(1, len(binned) + 1)
    lo = np.maximum(hi - window, 0)
    return uniq, (csum[hi] - csum[lo]) / (hi - lo)


def curve_stats(curves: List[Tuple[np.ndarray, np.ndarray]]):
    """Seeds' (bins, values) curves -> (bins, mean, standard error, n) over the seeds that have each bin;
    SE = std(ddof=1) / sqrt(n), 0 where n = 1."""
    bins = np.unique(np.concatenate([b for b, _ in curves]))
    table = np.full((len(curves), len(bins)), np.nan)
    for k, (b, v) in enumerate(curves):
        table[k, np.searchsorted(bins, b)] = v
    n = np.sum(~np.isnan(table), axis=0)
    mean = np.nanmean(table, axis=0)
    dev = np.where(np.isnan(table), 0.0, table - mean) ** 2
    se = np.where(n > 1, np.sqrt(dev.sum(axis=0) / np.maximum(n - 1, 1)) / np.sqrt(n), 0.0)
    return bins, mean, se, n


def mean_se(x) -> Tuple[float, float]:
    x = np.asarray(x, dtype=np.float64)
    return float(x.mean()), (float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0)


def final_returns(runs: Dict[Tuple[str, str, int], Run]) -> Dict[Tuple[str, str], Dict[int, Tuple[int, float]]]:
    """{(env, exp): {seed: (step, value)}}: each run's last raw (unbinned, unsmoothed) logged value."""
    out = {}
    for (env, exp, seed), run in runs.items():
        out.setdefault((env, exp), {})[seed] = (int(run.steps[-1]), float(run.values[-1]))
    return out


def normalise(finals: Dict[Tuple[str, str], Dict[int, Tuple[int, float]]]):
    """Per env, (x - min) / (max - min) over the final returns of all runs of all exps in that env. An env where
    all final returns are equal (one run, say) gets 0.0 for every run.
    -> ({(env, exp): array of scores}, [degenerate envs])."""
    scores, degenerate = {}, []
    for env in sorted({env for env, _ in finals}):
        pooled = [v for (e, _), seeds in finals.items() if e == env for _, v in seeds.values()]
        lo, hi = min(pooled), max(pooled)
        if hi == lo:
            degenerate.append(env)
        for (e, exp), seeds in finals.items():
            if e == env:
                x = np.array([seeds[s][1] for s in sorted(seeds)], dtype=np.float64)
                scores[(env, exp)] = np.zeros_like(x) if hi == lo else (x - lo) / (hi - lo)
    return scores, degenerate


def iqm(x) -> float:
    return float(scipy.stats.trim_mean(np.asarray(x, dtype=np.float64), 0.25, axis=None))


def iqm_with_ci(per_env: List[np.ndarray], resamples: int = 10000, seed: int = 0):
    """IQM of the pooled scores and its stratified-bootstrap 95% percentile CI (rliable's method: seeds are
    resampled with replacement independently within each env -- scipy's bootstrap does that with one sample per
    env -- and the IQM is taken over the pooled resample). -> (iqm, low, high); low = high = None where no CI can
    be computed (an env with fewer than 2 seeds, or all scores equal)."""
    per_env = [np.asarray(x, dtype=np.float64) for x in per_env]
    pooled = np.concatenate(per_env)
    point = iqm(pooled)
    if min(len(x) for x in per_env) < 2 or np.all(pooled == pooled[0]):
        return point, None, None

    def statistic(*samples, axis=-1):
        return scipy.stats.trim_mean(np.concatenate(samples, axis=axis), 0.25, axis=axis)

    res = scipy.stats.bootstrap(
        per_env,
        statistic,
        n_resamples=resamples,
        vectorized=True,
        paired=False,
        confidence_level=0.95,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (np.isfinite(low) and np.isfinite(high)):
        return point, None, None
    return point, low, high


def last_means(runs, env: str, exp: str, last: int = 5) -> np.ndarray:
    """One score per seed of (env, exp), in seed order: the mean of that run's last `last` logged (raw) values."""
    return np.array([r.values[-last:].mean() for (e, x, _), r in sorted(runs.items()) if e == env and x == exp])


def welch_interval(a, b, level: float = 0.95):
    """Welch's t interval for mean(a) - mean(b), the two samples independent with unequal variances:
    SE = sqrt(s_a^2 / n_a + s_b^2 / n_b) (sample variances, ddof 1), Welch-Satterthwaite
    df = SE^4 / ((s_a^2 / n_a)^2 / (n_a - 1) + (s_b^2 / n_b)^2 / (n_b - 1)), and the interval
    difference -/+ t_{df, (1 + level) / 2} * SE (scipy.stats.t). -> (difference, low, high, df, t * SE); with
    SE = 0 the interval is the point and df is nan. Needs at least 2 values a side."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if min(len(a), len(b)) < 2:
        raise ValueError("Welch's interval needs at least 2 values a side")
    diff = float(a.mean() - b.mean())
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if se == 0:
        return diff, diff, diff, math.nan, 0.0
    df = float((va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1)))
    half = float(scipy.stats.t.ppf((1 + level) / 2, df) * se)
    return diff, diff - half, diff + half, df, half


def bootstrap_interval(a, b, resamples: int = 10000, seed: int = 0, level: float = 0.95):
    """Percentile bootstrap interval for mean(a) - mean(b): each sample resampled with replacement on its own
    (scipy.stats.bootstrap, unpaired), seeded. -> (low, high), (None, None) where it cannot be computed. With 3
    values a side a resampled mean takes at most 10 values and the interval is too narrow: for information only."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if min(len(a), len(b)) < 2 or (np.all(a == a[0]) and np.all(b == b[0])):
        return None, None

    def statistic(x, y, axis=-1):
        return x.mean(axis=axis) - y.mean(axis=axis)

    res = scipy.stats.bootstrap(
        (a, b),
        statistic,
        n_resamples=resamples,
        vectorized=True,
        paired=False,
        confidence_level=level,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return (low, high) if np.isfinite(low) and np.isfinite(high) else (None, None)


# ---------------------------------------------------------------- outputs
def seed_counts(runs) -> Dict[str, Tuple[int, int]]:
    """{exp: (fewest, most) seeds over its envs}."""
    per = {}
    for env, exp, _ in runs:
        per.setdefault(exp, {}).setdefault(env, 0)
        per[exp][env] += 1
    return {exp: (min(c.values()), max(c.values())) for exp, c in per.items()}


def fmt_count(lo_hi: Tuple[int, int]) -> str:
    return str(lo_hi[0]) if lo_hi[0] == lo_hi[1] else f"{lo_hi[0]} to {lo_hi[1]}"


def md_table(header: List[str], rows: List[List[str]]) -> List[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def write_table(
    path: Path, name: str, runs, key: str, resamples: int = 10000, seed: int = 0, last: int = 5, checkouts=None
) -> dict:
    """Writes the markdown tables of final returns, of the means of the last `last` values, of the aggregate over
    envs and of the runs (runs_table); returns the aggregate as {exp: {"iqm", "low", "high", "mean", "envs",
    "runs"}}."""
    finals = final_returns(runs)
    envs = env_order(env for env, _ in finals)
    exps = sorted({exp for _, exp in finals})
    lines = [f"# {name}: final `{key}`", ""]
    cells, steps = [], []
    for exp in exps:
        row, step_row = [exp], [exp]
        for env in envs:
            seeds = finals.get((env, exp))
            if seeds is None:
                row.append("-")
                step_row.append("-")
                continue
            m, se = mean_se([v for _, v in seeds.values()])
            row.append(f"{m:.1f} ± {se:.1f} ({len(seeds)})")
            step_row.append(f"{np.mean([s for s, _ in seeds.values()]):.0f}")
        cells.append(row)
        steps.append(step_row)
    lines += [
        "Final return: each seed's last logged (raw: unbinned, unsmoothed) value; `mean ± standard error "
        "(number of seeds)` over seeds.",
        "",
    ]
    lines += md_table(["exp"] + envs, cells)
    lines += ["", "Env step of that final value, mean over seeds:", ""]
    lines += md_table(["exp"] + envs, steps)
    lasts = [
        [exp]
        + [
            "-" if (env, exp) not in finals else "{:.1f} ± {:.1f}".format(*mean_se(last_means(runs, env, exp, last)))
            for env in envs
        ]
        for exp in exps
    ]
    lines += ["", f"Each seed's mean of its last {last} logged values, `mean ± standard error` over seeds:", ""]
    lines += md_table(["exp"] + envs, lasts)

    scores, degenerate = normalise(finals)
    aggregate, rows = {}, []
    for exp in exps:
        per_env = [scores[(env, exp)] for env in envs if (env, exp) in scores]
        point, low, high = iqm_with_ci(per_env, resamples, seed)
        pooled = np.concatenate(per_env)
        aggregate[exp] = dict(
            iqm=point, low=low, high=high, mean=float(pooled.mean()), envs=len(per_env), runs=len(pooled)
        )
        ci = "n/a" if low is None else f"[{low:.3f}, {high:.3f}]"
        rows.append([exp, f"{point:.3f}", ci, f"{pooled.mean():.3f}", str(len(per_env)), str(len(pooled))])
    caption = (
        f"Aggregate over envs: each final return is min-max normalised per env, (x - min) / (max - min) with "
        f"min and max over all runs of all exps in that env; IQM = interquartile mean "
        f"(scipy.stats.trim_mean(x, 0.25)) of an exp's normalised scores pooled over its envs, with a "
        f"stratified-bootstrap 95% percentile CI ({resamples} resamples, seeds resampled within each env, "
        f"seed {seed}); n/a where an env has fewer than 2 seeds of the exp or all its scores are equal. "
        f"An exp is aggregated over the envs it has runs in (`envs`)."
    )
    if degenerate:
        caption += (
            f" The final returns have no spread in {', '.join(degenerate)} (one run, or equal values): "
            "every run there scores 0.0."
        )
    lines += ["", "## Aggregate over envs", "", caption, ""]
    lines += md_table(["exp", "IQM", "95% CI", "mean", "envs", "runs"], rows)
    lines += ["", "## Runs", ""] + runs_table(runs, key, last, checkouts or {})
    path.write_text("\n".join(lines) + "\n")
    return aggregate


def runs_table(runs, key: str, last: int, checkouts: Dict[str, str]) -> List[str]:
    """The markdown lines of one row per run (exp, env in Figure 4's order, seed): its final value and step, the
    mean of its last `last` values, its training return over the last 100k steps (training_return), its wall time
    (wall_time), and its mode and code (log_facts); values and steps raw (unbinned, unsmoothed)."""
    rank = {env: k for k, env in enumerate(env_order(env for env, _, _ in runs))}
    rows = []
    for (env, exp, seed), run in sorted(runs.items(), key=lambda kv: (kv[0][1], rank[kv[0][0]], kv[0][2])):
        train, episodes = training_return(run)
        seconds, segments = wall_time(run.path)
        rows.append(
            [exp, env, str(seed), f"{run.values[-1]:.1f} ({run.steps[-1]})", f"{run.values[-last:].mean():.1f}"]
            + [f"{run.values.max():.1f} ({run.steps[np.argmax(run.values)]})"]
            + [f"{train:.1f} ({episodes})" if episodes else "-", f"{seconds:,.0f} s ({segments})"]
            + list(log_facts(run, checkouts))
        )
    caption = (
        f"Final `{key}` (its env step); the mean of the run's last {last} values; the best (its first env step); "
        f"training return: "
        f"`charts/episodic_return` averaged over the episodes that ended in the last 100k env steps (their number); "
        f"wall time: the sum over the run's event files (one per start or resume: segments) of the time from "
        f"each file's first event to its last, stops left out; mode: `--compile` unless the run ran eager (its "
        f"command had no `--compile`, or its log says `{EAGER_FALLBACK}`); code: the commit the log names, or the "
        f"one --code gives the script's folder (`?`: neither; `-`: not a benchmark.sh sweep)."
    )
    header = ["exp", "env", "seed", "final (step)", f"last {last}", "best (step)", "training return, last 100k"]
    header.append("wall time")
    return [caption, ""] + md_table(header + ["mode", "code"], rows)


def compare_table(name: str, runs, a: str, b: str, key: str, last: int = 5, resamples: int = 10000, seed: int = 0):
    """The markdown lines of --compare A B: per env (Figure 4's order) that has runs of A or B, each side's per-seed
    scores (last_means) as mean ± SE (seeds), A minus B, its Welch 95% interval (welch_interval), whether that
    excludes 0, and a percentile bootstrap interval (bootstrap_interval), for information only."""
    header = [
        "env",
        f"{a}: mean ± SE (seeds)",
        f"{b}: mean ± SE (seeds)",
        f"{a} − {b}",
        "Welch 95% CI",
        "df",
        "t·SE",
        "CI excludes 0",
        "bootstrap 95% CI (information only)",
    ]
    rows = []
    for env in env_order(e for e, x, _ in runs if x in (a, b)):
        xa, xb = last_means(runs, env, a, last), last_means(runs, env, b, last)
        side = [f"{mean_se(x)[0]:.1f} ± {mean_se(x)[1]:.1f} ({len(x)})" if len(x) else "-" for x in (xa, xb)]
        if min(len(xa), len(xb)) < 2:
            diff = f"{xa.mean() - xb.mean():.1f}" if min(len(xa), len(xb)) else "-"
            rows.append([env, *side, diff] + ["n/a (fewer than 2 seeds a side)"] + ["-"] * 4)
            continue
        diff, low, high, df, half = welch_interval(xa, xb)
        excludes = f"yes, {a} above" if low > 0 else f"yes, {a} below" if high < 0 else "no"
        blow, bhigh = bootstrap_interval(xa, xb, resamples, seed)
        boot = "n/a" if blow is None else f"[{blow:.1f}, {bhigh:.1f}]"
        rows.append([env, *side, f"{diff:.1f}", f"[{low:.1f}, {high:.1f}]", f"{df:.2f}", f"{half:.1f}", excludes, boot])
    caption = (
        f"Each seed's score is the mean of its last {last} logged (raw) `{key}` values. Welch: the difference of "
        f"the two means ± t(0.975, df) · SE, SE = sqrt(s_A²/n_A + s_B²/n_B) with sample variances, df by "
        f"Welch–Satterthwaite; the interval excludes 0 only where the difference exceeds t·SE. Bootstrap: percentile "
        f"interval, {resamples} resamples, each config's seeds resampled on their own, seed {seed}; with 3 seeds a "
        f"side a resampled mean takes at most 10 values, so it is too narrow: for information only."
    )
    lines = [f"# {name}: {a} − {b}, each seed's mean of its last {last} evaluations", ""]
    return lines + md_table(header, rows) + ["", caption]


MARKER_MAX_POINTS = 20  # a line of at most this many points also gets a marker at each (a 1-point line shows at all)


def grid(n: int) -> Tuple[int, int]:
    """(rows, columns) of n panels: one row of up to 3, two columns beyond that (5 panels: 3 rows of 2, the sixth
    cell holding the legend), so that each panel stays legible where the README shows the figure at its page's
    width."""
    ncols = n if n <= 3 else 2
    return math.ceil(n / ncols), ncols


def smoothing_text(runs, bin_size: int, window: int) -> str:
    """How the curves were smoothed: in evaluations where every bin holds at most one logged value of each run (the
    default --bin-size, the logged eval spacing, does that), else in bins."""
    single = all(len(np.unique(np.floor(r.steps / bin_size + 0.5))) == len(r.steps) for r in runs.values())
    if window == 1:
        return f"no smoothing (bins of {bin_size} steps)" if single else f"means within bins of {bin_size} steps"
    if single:
        return f"trailing mean over {window} evaluations (bins of {bin_size} steps)"
    return f"trailing mean over {window} bins of {bin_size} steps"


def seed_text(runs) -> str:
    """The seeds per config (fewest to most over its envs), and their ids where every config has the same in every
    env."""
    counts = seed_counts(runs)
    text = "seeds per env: " + ", ".join(f"{exp} {fmt_count(counts[exp])}" for exp in sorted(counts))
    ids = {}
    for env, exp, seed in runs:
        ids.setdefault((env, exp), set()).add(seed)
    same = {tuple(sorted(v)) for v in ids.values()}
    if len(same) == 1:
        (only,) = same
        if len(only) > 2 and only == tuple(range(only[0], only[-1] + 1)):
            text += f" (seeds {only[0]}–{only[-1]})"
        else:
            text += f" (seed{'s' if len(only) > 1 else ''} {', '.join(map(str, only))})"
    return text


def wrap_parts(parts: List[str], width: int) -> List[str]:
    """Lines of at most `width` characters joining the parts with `, `, breaking between parts (and inside a part
    only where it is longer than a line)."""
    lines = []
    for part in parts:
        if lines and len(lines[-1]) + 2 + len(part) <= width:
            lines[-1] += ", " + part
        else:
            lines += textwrap.wrap(part, width)
    return lines


def plot(
    name: str, runs, bin_size: int, window: int, key: str = "eval/episodic_return", band: str = "se", note: str = ""
):
    """One panel per env (env_order; grid), titled with its budget (env_budgets), one line per exp (same colour in
    every panel) with a ± SE (or ± std) band of the binned, smoothed curves over seeds; markers on a line of
    ≤ MARKER_MAX_POINTS points; the legend in a spare grid cell where there is one, else below; `note`, where
    given, as the title's last line(s). Returns the figure."""
    envs = env_order(env for env, _, _ in runs)
    exps = sorted({exp for _, exp, _ in runs})
    budgets = env_budgets(runs)
    palette = plt.get_cmap("tab10" if len(exps) <= 10 else "tab20")
    colours = {exp: palette(k % palette.N) for k, exp in enumerate(exps)}
    nrows, ncols = grid(len(envs))
    spare = nrows * ncols - len(envs)
    width = max(6.0, 5.0 * ncols)
    title = (
        wrap_parts(
            [f"{name}: mean ± {'SE' if band == 'se' else 'std'} over seeds", smoothing_text(runs, bin_size, window)],
            int(9 * width),
        )
        + textwrap.wrap(seed_text(runs), int(9 * width))
        + textwrap.wrap(note, int(9 * width))
    )
    legend_cols = min(len(exps), 2 * ncols)
    legend_inches = 0.0 if spare else 0.3 * math.ceil(len(exps) / legend_cols) + 0.15
    height = 3.6 * nrows + 0.25 * len(title) + 0.3 + legend_inches
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, height), squeeze=False)
    for ax, env in zip(axes.flat, envs):
        for exp in exps:
            curves = [
                bin_and_smooth(r.steps, r.values, bin_size, window)
                for (e, x, _), r in sorted(runs.items())
                if e == env and x == exp
            ]
            if not curves:
                continue
            bins, mean, se, n = curve_stats(curves)
            spread = se if band == "se" else se * np.sqrt(n)  # std(ddof=1) = SE * sqrt(n)
            marker = "o" if len(bins) <= MARKER_MAX_POINTS else None
            ax.plot(bins, mean, color=colours[exp], label=exp, lw=1.6, marker=marker, ms=4)
            ax.fill_between(bins, mean - spread, mean + spread, color=colours[exp], alpha=0.2, lw=0)
        ax.set_title(f"{env}, {fmt_steps(budgets[env])} steps")
        ax.set_xlabel("env steps")
        ax.set_ylabel(key.split("/")[-1].replace("_", " "))
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        ax.grid(alpha=0.3)
    fig.suptitle("\n".join(title))
    fig.tight_layout(rect=(0, legend_inches / height, 1, 1))
    handles = [plt.Line2D([], [], color=colours[exp], lw=2) for exp in exps]
    if spare:  # the legend goes where the spare cells were
        cells = [ax.get_position() for ax in axes.flat[len(envs) :]]
        box = (cells[0].x0, cells[0].y0, cells[-1].x1 - cells[0].x0, cells[0].y1 - cells[0].y0)
        fig.legend(handles, exps, loc="center", bbox_to_anchor=box, ncol=spare, frameon=False, fontsize="large")
    else:
        fig.legend(handles, exps, loc="lower center", ncol=legend_cols, frameon=False)
    for ax in axes.flat[len(envs) :]:
        fig.delaxes(ax)
    return fig


# ---------------------------------------------------------------- main
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")  # a file name and a run-name part (with no `__`)


def check_args(args: Args) -> None:
    """Refuses flag values that cannot work, with one line each, before anything is read."""
    problems = [
        (args.window < 1, "--window must be at least 1"),
        (args.bin_size is not None and args.bin_size <= 0, "--bin-size must be positive"),
        (args.resamples < 1, "--resamples must be positive"),
        (not args.dirs, "give at least one DIR"),
        (args.last < 1, "--last must be at least 1"),
        (args.compare is not None and len(set(args.compare or ())) < 2, "--compare needs two different configs"),
        (any(not re.fullmatch(r"[^=]+=\w+", c) for c in args.code), "--code takes CHECKOUT=COMMIT pairs"),
    ]
    for failed, message in problems:
        if failed:
            raise SystemExit(f"error: {message}")


def checkouts(args: Args) -> Dict[str, str]:
    """--code's CHECKOUT=COMMIT pairs as {CHECKOUT: COMMIT}, the checkout's trailing `/` dropped."""
    return {folder.rstrip("/"): commit for folder, _, commit in (given.partition("=") for given in args.code)}


def check_name(what: str, name: str) -> None:
    if not SAFE_NAME.fullmatch(name) or "__" in name:
        raise SystemExit(
            f"error: {what} {name!r} must be non-empty letters, digits and . _ + - (starting with a "
            f"letter or digit, no `__`)"
        )


def split_label(given: str) -> Optional[Tuple[str, str]]:
    """`LABEL=DIR` -> (LABEL, DIR), split at the first `=`; None for a plain DIR: one without `=`, or an existing
    path (`./a=b` is the folder `a=b` where it exists; `lab=a=b` labels it)."""
    return None if "=" not in given or Path(given).exists() else tuple(given.split("=", 1))


def labelled_dirs(args: Args) -> Optional[List[Tuple[str, str]]]:
    """[(LABEL, DIR)] of LABEL=DIR arguments, or None for plain DIRs. Refuses, with one line, a mix of the two,
    --name with plain DIRs or LABEL=DIR without it, and a label or NAME that is empty, repeated, or not SAFE_NAME."""
    split = [split_label(given) for given in args.dirs]
    if all(s is None for s in split):
        if args.name is not None:
            raise SystemExit(
                "error: --name names the combined outputs of LABEL=DIR arguments; plain DIRs are named after themselves"
            )
        return None
    if any(s is None for s in split):
        raise SystemExit(
            "error: give either plain DIRs or LABEL=DIR arguments, not both (a plain DIR: "
            + ", ".join(g for g, s in zip(args.dirs, split) if s is None)
            + ")"
        )
    if args.name is None:
        raise SystemExit("error: LABEL=DIR arguments need --name NAME for their combined figure and table")
    check_name("--name", args.name)
    for label, _ in split:
        check_name("label", label)
        if [s[0] for s in split].count(label) > 1:
            raise SystemExit(f"error: label {label!r} is given more than once")
    return split


def read_sweep(run_root: Path, args: Args) -> Dict[Tuple[str, str, int], Run]:
    """The runs of one DIR with --key; in a benchmark.sh sweep, only those its own `logs/` marks as finished (unless
    --include-unfinished). Refuses, with one line, a DIR left with none."""
    runs = load_runs(run_root, args.key)
    logs = run_root.parent / "logs"
    if run_root.name == "runs" and logs.is_dir():
        runs = with_budgets(runs if args.include_unfinished else finished_only(runs, logs), logs)
    if not runs:
        raise SystemExit(
            f"error: no runs with {args.key!r} in {run_root}"
            + ("" if args.include_unfinished else " (unfinished runs of a sweep need --include-unfinished)")
        )
    return runs


def write_outputs(runs, name: str, out: Path, args: Args) -> List[Path]:
    out.mkdir(parents=True, exist_ok=True)
    table = out / f"{name}.md"
    write_table(table, name, runs, args.key, args.resamples, args.seed, args.last, checkouts(args))
    bin_size = eval_spacing(runs) if args.bin_size is None else args.bin_size  # per figure, from its own runs
    fig = plot(name, runs, bin_size, args.window, args.key, args.band, args.note)
    figure = out / f"{name}.png"
    fig.savefig(figure, dpi=120)
    plt.close(fig)
    for p in (figure, table):
        print(p)
    return [figure, table]


def main(argv=None) -> List[Path]:
    args = tyro.cli(Args, args=argv)
    check_args(args)
    labelled = labelled_dirs(args)
    targets = []  # every DIR is checked and read before anything is written
    if labelled is not None:
        combined = {}
        for label, given in labelled:
            combined.update(relabel(read_sweep(resolve_dir(given)[0], args), label))
        targets.append((combined, args.name, Path(args.out_dir or ".")))
    for given in args.dirs if labelled is None else []:
        run_root, name = resolve_dir(given)
        out = Path(args.out_dir) if args.out_dir else Path(given)
        if args.compare is None and any(out.resolve() == o.resolve() and name == n for _, n, o in targets):
            raise SystemExit(f"error: two DIRs named {name!r} would write the same {out / name}.png")
        targets.append((read_sweep(run_root, args), name, out))
    if args.compare is not None:
        for runs, name, _ in targets:
            missing = [c for c in args.compare if c not in {exp for _, exp, _ in runs}]
            if missing:
                configs = ", ".join(sorted({exp for _, exp, _ in runs}))
                raise SystemExit(
                    f"error: --compare: no runs of {', '.join(missing)} in {name} (its configs: {configs})"
                )
        for runs, name, _ in targets:
            print("\n".join(compare_table(name, runs, *args.compare, args.key, args.last, args.resamples, args.seed)))
        return []
    return [path for runs, name, out in targets for path in write_outputs(runs, name, out, args)]


if __name__ == "__main__":
    main()
