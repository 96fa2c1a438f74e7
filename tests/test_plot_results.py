"""Tests of plot_results.py: run-name parsing, binning and smoothing, the curve statistics, the final-return and
aggregate (IQM, stratified bootstrap) tables, the figure (Figure 4's panel order, budgets, grid), duplicate and
unparsable run folders, LABEL=DIR comparisons of several sweeps, --compare's Welch and bootstrap intervals, and the
CLI's one-line errors -- on synthetic tensorboard event files with hand-computable values. Seeded; a few seconds."""

import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from conftest import ROOT, read_scalars
from torch.utils.tensorboard import SummaryWriter

import plot_results as pr

KEY = "eval/episodic_return"
ENVS = ("Hopper-v5", "dm_control_dog-run-v0")
EXPS = ("ppo", "ppo_plus")
SEEDS = (1, 2, 3)
PPO_STEPS = (20480, 40960, 61440, 81920, 98304)  # PPO/TRPO: evaluations land on rollout boundaries
PLUS_STEPS = (20000, 40000, 60000, 80000, 100000)  # PPO+/SAC: exact multiples of --eval-every
SCALE = {"Hopper-v5": 100.0, "dm_control_dog-run-v0": 10.0}
SHAPE = np.array([1.0, 3.0, 4.0, 6.0, 2.0])  # the last value is neither the max nor the smoothed curve's end


def value(env, exp, seed, k):
    """The k-th (1-based) evaluation of a synthetic run: scale * SHAPE[k], seeds scale/10 apart, ppo_plus +scale/2."""
    s = SCALE[env]
    return s * SHAPE[k - 1] + s / 10 * seed + (s / 2 if exp == "ppo_plus" else 0.0)


def write_run(root, name, steps, values, key=KEY):
    w = SummaryWriter(str(root / name))
    for step, v in zip(steps, values):
        w.add_scalar(key, v, step)
    w.add_scalar("charts/SPS", 1.0, steps[-1])
    w.close()


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A benchmark.sh-shaped sweep dir `mujoco/`: 2 envs x 2 exps x 3 seeds, plus an older duplicate of
    (Hopper-v5, ppo_plus, 1) with wild values, an unparsable folder and a `logs/` folder to be ignored."""
    d = tmp_path_factory.mktemp("sweep") / "mujoco"
    runs = d / "runs"
    for env in ENVS:
        for exp in EXPS:
            steps = PPO_STEPS if exp == "ppo" else PLUS_STEPS
            for seed in SEEDS:
                write_run(
                    runs,
                    f"{env}__{exp}__{seed}__{1765700000 + seed}",
                    steps,
                    [value(env, exp, seed, k) for k in range(1, 6)],
                )
    write_run(runs, "Hopper-v5__ppo_plus__1__1765600000", PLUS_STEPS, [1e6] * 5)  # an older run, rerun since
    write_run(runs, "scratch", PLUS_STEPS, [-1e6] * 5)
    for env in ENVS:  # benchmark.sh's markers of finished runs
        for exp in EXPS:
            (d / "logs" / exp).mkdir(parents=True, exist_ok=True)
            for seed in SEEDS:
                (d / "logs" / exp / f"{env}__{seed}.done").write_text("cmd\n")
    (d / "logs" / "ppo" / "Hopper-v5__1.log").write_text("training log\n")
    return d


def expected_finals(env, exp):
    return np.array([value(env, exp, s, 5) for s in SEEDS])


def expected_normalised(exp):
    """Per env min-max over all 6 final returns of both exps, pooled over envs, computed independently."""
    out = []
    for env in ENVS:
        pooled = np.concatenate([expected_finals(env, e) for e in EXPS])
        out.append((expected_finals(env, exp) - pooled.min()) / (pooled.max() - pooled.min()))
    return out


# ---------------------------------------------------------------- parsing and reading
def test_parse_run_name():
    assert pr.parse_run_name("Hopper-v5__ppo_plus__3__1765700000") == ("Hopper-v5", "ppo_plus", 3, 1765700000)
    assert pr.parse_run_name("dm_control_dog-run-v0__ppo_plus-no-entropy__1__1765700001") == (
        "dm_control_dog-run-v0",
        "ppo_plus-no-entropy",
        1,
        1765700001,
    )
    assert pr.parse_run_name("Walker2d-v5__ppo.lam__0.7__12__99") == ("Walker2d-v5", "ppo.lam__0.7", 12, 99)
    for bad in (
        "scratch",
        "Hopper-v5__ppo__1",
        "Hopper-v5__ppo__one__17657",
        "Hopper-v5____1__17657",
        "__ppo__1__17657",
        "Hopper-v5__ppo__1__t17657",
    ):
        assert pr.parse_run_name(bad) is None, bad


def test_resolve_dir_names(tmp_path):
    (tmp_path / "mujoco" / "runs").mkdir(parents=True)
    (tmp_path / "mujoco" / "logs").mkdir()  # benchmark.sh's sweep: its runs/ is named after it
    (tmp_path / "hand" / "runs").mkdir(parents=True)
    (tmp_path / "loose").mkdir()
    assert pr.resolve_dir(str(tmp_path / "mujoco")) == (tmp_path / "mujoco" / "runs", "mujoco")
    assert pr.resolve_dir(str(tmp_path / "mujoco" / "runs")) == (tmp_path / "mujoco" / "runs", "mujoco")
    assert pr.resolve_dir(str(tmp_path / "loose")) == (tmp_path / "loose", "loose")
    assert pr.resolve_dir(str(tmp_path / "hand" / "runs")) == (tmp_path / "hand" / "runs", "runs")
    with pytest.raises(SystemExit, match="^error: .*does not exist"):
        pr.resolve_dir(str(tmp_path / "nope"))


def test_load_runs_keeps_latest_duplicate_and_skips_unparsable(sweep, capsys):
    runs = pr.load_runs(sweep / "runs", KEY)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(runs) == len(ENVS) * len(EXPS) * len(SEEDS)
    kept = runs[("Hopper-v5", "ppo_plus", 1)]
    assert kept.path.name == "Hopper-v5__ppo_plus__1__1765700001" and kept.name.time == 1765700001
    assert kept.values.tolist() == [value("Hopper-v5", "ppo_plus", 1, k) for k in range(1, 6)]
    assert runs[("Hopper-v5", "ppo", 2)].steps.tolist() == list(PPO_STEPS)
    dup = [line for line in err if "Hopper-v5__ppo_plus__1__1765600000" in line]
    assert len(dup) == 1 and dup[0].startswith("warning:") and "keeping the latest" in dup[0]
    assert len([line for line in err if "scratch" in line]) == 1
    assert len(err) == 2


# ---------------------------------------------------------------- maths
def test_bin_and_smooth_by_hand():
    steps = [0, 9000, 20480, 39000, 41000, 98304]
    values = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    bins, raw = pr.bin_and_smooth(steps, values, 20000, 1)
    # 0 and 9000 -> bin 0; 20480 -> 20000; 39000 and 41000 -> 40000; 98304 -> 100000
    assert bins.tolist() == [0, 20000, 40000, 100000]
    assert raw.tolist() == [1.5, 3.0, 4.5, 6.0]
    bins, smooth = pr.bin_and_smooth(steps, values, 20000, 2)  # trailing mean over consecutive bins of the run
    assert bins.tolist() == [0, 20000, 40000, 100000]
    np.testing.assert_allclose(smooth, [1.5, 2.25, 3.75, 5.25])
    _, smooth3 = pr.bin_and_smooth(steps, values, 20000, 3)
    np.testing.assert_allclose(smooth3, [1.5, 2.25, 3.0, 4.5])
    _, wide = pr.bin_and_smooth(steps, values, 20000, 100)  # min periods 1: a plain running mean
    np.testing.assert_allclose(wide, np.cumsum(raw) / np.arange(1, 5))
    assert pr.bin_and_smooth([10000, 30000], [0.0, 0.0], 20000, 1)[0].tolist() == [20000, 40000]  # halves go up


def test_ppo_steps_land_in_the_same_bins_as_exact_multiples():
    assert pr.bin_and_smooth(PPO_STEPS, np.ones(5), 20000, 5)[0].tolist() == list(PLUS_STEPS)


def test_curve_stats_equal_numpy():
    rng = np.random.default_rng(0)
    curves = [
        (np.array([0, 10, 20, 30]), rng.normal(size=4)),
        (np.array([0, 10, 20]), rng.normal(size=3)),
        (np.array([10, 20, 30, 40]), rng.normal(size=4)),
    ]
    bins, mean, se, n = pr.curve_stats(curves)
    assert bins.tolist() == [0, 10, 20, 30, 40]
    assert n.tolist() == [2, 3, 3, 2, 1]
    for j, b in enumerate(bins):
        x = np.array([v[list(c).index(b)] for c, v in curves if b in c])
        assert mean[j] == pytest.approx(x.mean())
        assert se[j] == pytest.approx(x.std(ddof=1) / math.sqrt(len(x)) if len(x) > 1 else 0.0)
    assert se[-1] == 0.0


def test_normalise_and_degenerate_env():
    finals = {
        ("A", "x"): {1: (10, 0.0), 2: (10, 10.0)},
        ("A", "y"): {1: (10, 5.0)},
        ("B", "x"): {1: (10, 3.0), 2: (10, 3.0)},
    }
    scores, degenerate = pr.normalise(finals)
    np.testing.assert_allclose(scores[("A", "x")], [0.0, 1.0])
    np.testing.assert_allclose(scores[("A", "y")], [0.5])
    np.testing.assert_allclose(scores[("B", "x")], [0.0, 0.0])
    assert degenerate == ["B"]


def test_iqm_with_ci():
    per_env = expected_normalised("ppo")
    point, low, high = pr.iqm_with_ci(per_env, resamples=2000, seed=0)
    assert point == pytest.approx(scipy.stats.trim_mean(np.concatenate(per_env), 0.25)) and point == pytest.approx(
        1 / 7
    )
    assert low <= point <= high and low < high
    assert pr.iqm_with_ci(per_env, resamples=2000, seed=0) == (point, low, high)  # seeded
    # degenerate: an env with one seed, or all scores equal -> no CI
    assert pr.iqm_with_ci([np.array([0.2, 0.4]), np.array([0.9])])[1:] == (None, None)
    assert pr.iqm_with_ci([np.array([0.5, 0.5]), np.array([0.5, 0.5])]) == (0.5, None, None)


# ---------------------------------------------------------------- outputs
@pytest.fixture(scope="module")
def outputs(sweep, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    written = pr.main([str(sweep), "--out-dir", str(out), "--resamples", "2000"])
    return out, written


def table_cells(text, header_start):
    """{(row, column): cell} of the markdown table whose header starts with header_start."""
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(header_start))
    header = [c.strip() for c in lines[i].strip("|").split("|")]
    cells = {}
    for line in lines[i + 2 :]:
        if not line.startswith("|"):
            break
        row = [c.strip() for c in line.strip("|").split("|")]
        cells.update({(row[0], h): c for h, c in zip(header[1:], row[1:])})
    return cells


def test_final_return_table(outputs):
    out, written = outputs
    assert written == [out / "mujoco.png", out / "mujoco.md"]
    text = (out / "mujoco.md").read_text()
    cells = table_cells(text, "| exp | Hopper-v5 | dm_control_dog-run-v0 |")
    # by hand: Hopper ppo finals 210, 220, 230 -> 220.0 ± 10/sqrt(3); dog ppo_plus 26, 27, 28 -> 27.0 ± 0.577
    assert cells[("ppo", "Hopper-v5")] == "220.0 ± 5.8 (3)"
    assert cells[("ppo_plus", "dm_control_dog-run-v0")] == "27.0 ± 0.6 (3)"
    for env in ENVS:
        for exp in EXPS:
            x = expected_finals(env, exp)
            assert cells[(exp, env)] == f"{x.mean():.1f} ± {x.std(ddof=1) / math.sqrt(3):.1f} (3)"
    # the step each final value was taken at: the runs' last logged step
    second = text[text.index("Env step of that final value") :]
    steps = table_cells(second, "| exp |")
    assert steps[("ppo", "Hopper-v5")] == "98304" and steps[("ppo_plus", "dm_control_dog-run-v0")] == "100000"


def test_aggregate_table(outputs):
    text = (outputs[0] / "mujoco.md").read_text()
    assert "min-max normalised per env" in text
    cells = table_cells(text, "| exp | IQM |")
    for exp in EXPS:
        scores = np.concatenate(expected_normalised(exp))
        iqm = float(cells[(exp, "IQM")])
        assert iqm == pytest.approx(scipy.stats.trim_mean(scores, 0.25), abs=5e-4)
        assert float(cells[(exp, "mean")]) == pytest.approx(scores.mean(), abs=5e-4)
        low, high = map(float, re.fullmatch(r"\[(\S+), (\S+)\]", cells[(exp, "95% CI")]).groups())
        assert low <= iqm <= high
        assert cells[(exp, "envs")] == "2" and cells[(exp, "runs")] == "6"
    assert float(cells[("ppo_plus", "IQM")]) == pytest.approx(6 / 7, abs=5e-4)


def test_degenerate_aggregate_gives_na(tmp_path):
    runs = tmp_path / "runs"
    write_run(runs, "Hopper-v5__a__1__1", PLUS_STEPS, [1.0, 2.0, 3.0, 4.0, 5.0])
    write_run(runs, "Hopper-v5__a__2__1", PLUS_STEPS, [1.0, 2.0, 3.0, 4.0, 7.0])
    write_run(runs, "Hopper-v5__b__1__1", PLUS_STEPS, [1.0, 2.0, 3.0, 4.0, 6.0])  # one seed: no CI
    write_run(runs, "Ant-v5__a__1__1", PLUS_STEPS, [9.0] * 5)  # all equal: normalised to 0.0
    write_run(runs, "Ant-v5__a__2__1", PLUS_STEPS, [9.0] * 5)
    loaded = pr.load_runs(runs, KEY)
    agg = pr.write_table(tmp_path / "t.md", "t", loaded, KEY, resamples=500)
    text = (tmp_path / "t.md").read_text()
    cells = table_cells(text, "| exp | IQM |")
    assert cells[("b", "95% CI")] == "n/a" and cells[("b", "IQM")] == "0.500" and cells[("b", "envs")] == "1"
    assert agg["b"]["low"] is None
    # a: Hopper scores 0, 1; Ant 0, 0 -> IQM of [0, 0, 0, 1] = 0; the CI is computable (not all equal)
    assert cells[("a", "IQM")] == "0.000" and cells[("a", "95% CI")] != "n/a"
    assert "no spread in Ant-v5 (one run, or equal values): every run there scores 0.0" in text
    assert table_cells(text, "| exp | Hopper-v5 | Ant-v5 |")[("b", "Ant-v5")] == "-"  # Figure 4's order


def test_png_and_figure(sweep, outputs):
    with open(outputs[0] / "mujoco.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    runs = pr.load_runs(sweep / "runs", KEY)
    fig = pr.plot("mujoco", runs, 20000, 5, KEY)
    assert len(fig.axes) == len(ENVS)
    # the markers say `cmd`, no --total-timesteps: each env's budget is its largest logged step, 100000
    assert [ax.get_title() for ax in fig.axes] == [f"{env}, 100k steps" for env in sorted(ENVS)]
    title = fig._suptitle.get_text()
    assert "mujoco" in title and "ppo 3" in title and "(seeds 1–3)" in title and "mean ± SE over seeds" in title
    assert "trailing mean over 5 evaluations (bins of 20000 steps)" in title
    colours = {}
    for ax, env in zip(fig.axes, sorted(ENVS)):
        assert [line.get_label() for line in ax.lines] == list(EXPS)
        for line, exp in zip(ax.lines, EXPS):
            # trailing mean (window 5 >= 5 points: the running mean) of value(k), then the mean over the seeds
            s = SCALE[env]
            running = np.cumsum(SHAPE) / np.arange(1, 6)
            expected = s * running + s / 10 * np.mean(SEEDS) + (s / 2 if exp == "ppo_plus" else 0.0)
            np.testing.assert_array_equal(line.get_xdata(), PLUS_STEPS)
            np.testing.assert_allclose(line.get_ydata(), expected, rtol=1e-6)
            colours.setdefault(exp, line.get_color())
            assert line.get_color() == colours[exp]
    assert colours["ppo"] != colours["ppo_plus"]
    # four envs: a 2 x 2 grid, window 2 against a hand-computed curve
    four = {
        (env, "x", 1): pr.Run(pr.RunName(env, "x", 1, 1), None, np.array(PLUS_STEPS), SHAPE)
        for env in ("A-v0", "B-v0", "C-v0", "D-v0")
    }
    fig = pr.plot("four", four, 20000, 2, KEY)
    assert [ax.get_title() for ax in fig.axes] == [f"{e}-v0, 100k steps" for e in "ABCD"]
    assert fig.axes[0].get_gridspec().get_geometry() == (2, 2)
    np.testing.assert_allclose(fig.axes[3].lines[0].get_ydata(), [1.0, 2.0, 3.5, 5.0, 4.0])


def test_band_is_the_standard_error_or_the_standard_deviation():
    runs = {
        ("A-v0", "x", s): pr.Run(pr.RunName("A-v0", "x", s, 1), None, np.array([20000, 40000]), np.array(v))
        for s, v in ((1, [0.0, 0.0]), (2, [2.0, 4.0]), (3, [4.0, 8.0]))
    }  # means 2, 4; stds 2, 4
    for band, factor in (("se", 1 / np.sqrt(3)), ("std", 1.0)):
        fig = pr.plot("b", runs, 20000, 1, KEY, band)
        ys = fig.axes[0].collections[0].get_paths()[0].vertices[:, 1]
        assert ys.max() == pytest.approx(4 + 4 * factor) and ys.min() == pytest.approx(2 - 2 * factor)
        assert ("± SE" if band == "se" else "± std") in fig._suptitle.get_text()
        pr.plt.close(fig)


def test_main_default_out_dir_is_the_dir(sweep, tmp_path, capsys):
    # a plain directory of run folders (here one named `runs`, not in a sweep) is named after itself and gets the files
    runs = tmp_path / "hand" / "runs"
    write_run(runs, "Hopper-v5__ppo_plus__1__1", PLUS_STEPS, [1.0, 2.0, 3.0, 4.0, 5.0])
    assert read_scalars(runs / "Hopper-v5__ppo_plus__1__1")[KEY][-1] == (100000, 5.0)
    pr.main([str(runs), "--resamples", "100"])
    assert capsys.readouterr().out.split() == [str(runs / "runs.png"), str(runs / "runs.md")]
    assert "5.0 ± 0.0 (1)" in (runs / "runs.md").read_text() and "n/a" in (runs / "runs.md").read_text()


# ---------------------------------------------------------------- LABEL=DIR: several sweeps in one figure and table
OFFSET = {"v1": 0.0, "v2": 1.0}  # v2's returns are v1's + the env's scale


@pytest.fixture(scope="module")
def versions(tmp_path_factory):
    """Two benchmark.sh-shaped sweeps `v1/` and `v2/` (two versions of one script) whose runs all log as exp
    ppo_plus: 2 envs x 3 seeds, all finished."""
    root = tmp_path_factory.mktemp("versions")
    for version, offset in OFFSET.items():
        for env in ENVS:
            (root / version / "logs" / "ppo_plus").mkdir(parents=True, exist_ok=True)
            for seed in SEEDS:
                write_run(
                    root / version / "runs",
                    f"{env}__ppo_plus__{seed}__{1765700000 + seed}",
                    PLUS_STEPS,
                    [value(env, "ppo_plus", seed, k) + offset * SCALE[env] for k in range(1, 6)],
                )
                (root / version / "logs" / "ppo_plus" / f"{env}__{seed}.done").write_text("cmd\n")
    return root


LABELS = ("m/ppo", "m/ppo_plus", "v1", "v2")  # the sweep `m` has two exps, v1 and v2 one each; sorted


def labelled_finals(env, label):
    if label.startswith("m/"):
        return expected_finals(env, label[2:])
    return expected_finals(env, "ppo_plus") + OFFSET[label] * SCALE[env]


@pytest.fixture(scope="module")
def compared(sweep, versions, tmp_path_factory):
    """main() on v1=, v2= and m= (the 2-exp `mujoco` sweep) with --name cmp; -> (out dir, written, the figure)."""
    out = tmp_path_factory.mktemp("compared")
    figures, plot = [], pr.plot
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pr, "plot", lambda *a, **k: figures.append(plot(*a, **k)) or figures[-1])
        written = pr.main(
            [
                f"v1={versions / 'v1'}",
                f"v2={versions / 'v2' / 'runs'}",
                f"m={sweep}",
                "--name",
                "cmp",
                "--out-dir",
                str(out),
                "--resamples",
                "2000",
            ]
        )
    assert len(figures) == 1
    return out, written, figures[0]


def test_labelled_sweeps_share_one_table(compared):
    out, written, _ = compared
    assert written == [out / "cmp.png", out / "cmp.md"] and sorted(p.name for p in out.iterdir()) == [
        "cmp.md",
        "cmp.png",
    ]
    text = (out / "cmp.md").read_text()
    assert text.startswith("# cmp: final")
    cells = table_cells(text, "| exp | Hopper-v5 | dm_control_dog-run-v0 |")
    assert sorted({row for row, _ in cells}) == list(LABELS)
    # by hand: Hopper v1 finals 260, 270, 280 -> 270.0; v2 = v1 + 100 -> 370.0; dog v2 26 + 10, ... -> 37.0
    assert cells[("v1", "Hopper-v5")] == "270.0 ± 5.8 (3)" and cells[("v2", "Hopper-v5")] == "370.0 ± 5.8 (3)"
    assert cells[("v2", "dm_control_dog-run-v0")] == "37.0 ± 0.6 (3)"
    for env in ENVS:
        for label in LABELS:
            x = labelled_finals(env, label)
            assert cells[(label, env)] == f"{x.mean():.1f} ± {x.std(ddof=1) / math.sqrt(3):.1f} (3)"
    # the aggregate normalises each env over the final returns of all four configurations of the three sweeps
    agg = table_cells(text, "| exp | IQM |")
    assert sorted({row for row, _ in agg}) == list(LABELS)
    for label in LABELS:
        scores = []
        for env in ENVS:
            pooled = np.concatenate([labelled_finals(env, other) for other in LABELS])
            scores.append((labelled_finals(env, label) - pooled.min()) / (pooled.max() - pooled.min()))
        scores = np.concatenate(scores)
        assert float(agg[(label, "IQM")]) == pytest.approx(scipy.stats.trim_mean(scores, 0.25), abs=5e-4)
        assert float(agg[(label, "mean")]) == pytest.approx(scores.mean(), abs=5e-4)
        assert agg[(label, "envs")] == "2" and agg[(label, "runs")] == "6"
    assert float(agg[("v2", "IQM")]) > float(agg[("v1", "IQM")])


def test_labelled_sweeps_share_one_figure(compared):
    out, _, fig = compared
    with open(out / "cmp.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert [ax.get_title() for ax in fig.axes] == [f"{env}, 100k steps" for env in sorted(ENVS)]
    assert fig._suptitle.get_text().startswith("cmp:") and "v1 3, v2 3" in fig._suptitle.get_text()
    assert [t.get_text() for t in fig.legends[0].get_texts()] == list(LABELS)
    for ax, env in zip(fig.axes, sorted(ENVS)):
        assert [line.get_label() for line in ax.lines] == list(LABELS)
        s = SCALE[env]
        for line, label in zip(ax.lines, LABELS):
            # the running mean (window 5) of each seed's values, then the mean over the seeds
            exp = label[2:] if label.startswith("m/") else "ppo_plus"
            expected = (
                s * np.cumsum(SHAPE) / np.arange(1, 6)
                + s / 10 * np.mean(SEEDS)
                + (s / 2 if exp == "ppo_plus" else 0.0)
                + OFFSET.get(label, 0.0) * s
            )
            np.testing.assert_array_equal(line.get_xdata(), PLUS_STEPS)
            np.testing.assert_allclose(line.get_ydata(), expected, rtol=1e-6)
    assert len({line.get_color() for line in fig.axes[0].lines}) == len(LABELS)


def test_labelled_sweeps_filter_unfinished_runs_by_their_own_logs(tmp_path, capsys):
    for version, finished in (("p1", (1, 2)), ("p2", (1,))):  # p2's seed 2 has no .done in p2/logs (p1's has one)
        (tmp_path / version / "logs" / "ppo").mkdir(parents=True)
        for seed in (1, 2):
            write_run(
                tmp_path / version / "runs",
                f"Hopper-v5__ppo__{seed}__1",
                PLUS_STEPS,
                [10.0 * seed + (100.0 if version == "p2" else 0.0)] * 5,
            )
        for seed in finished:
            (tmp_path / version / "logs" / "ppo" / f"Hopper-v5__{seed}.done").write_text("cmd\n")
    argv = [
        f"a={tmp_path / 'p1'}",
        f"b={tmp_path / 'p2'}",
        "--name",
        "c",
        "--out-dir",
        str(tmp_path),
        "--resamples",
        "100",
    ]
    pr.main(argv)
    left = [line for line in capsys.readouterr().err.splitlines() if "unfinished" in line]
    assert len(left) == 1 and "left out 1 unfinished run(s)" in left[0] and str(tmp_path / "p2" / "logs") in left[0]
    text = (tmp_path / "c.md").read_text()
    assert "| a | 15.0 ± 5.0 (2) |" in text and "| b | 110.0 ± 0.0 (1) |" in text
    pr.main(argv + ["--include-unfinished"])
    text = (tmp_path / "c.md").read_text()
    assert "| a | 15.0 ± 5.0 (2) |" in text and "| b | 115.0 ± 5.0 (2) |" in text


def test_a_dir_with_an_equals_sign(tmp_path, monkeypatch, capsys):
    """An existing path is a plain DIR, `=` or not; LABEL=DIR splits at the first `=`; the combined outputs go to
    the current directory by default."""
    write_run(tmp_path / "lam=0.9", "Hopper-v5__ppo__1__1", PLUS_STEPS, [1.0, 2.0, 3.0, 4.0, 5.0])
    monkeypatch.chdir(tmp_path)
    assert pr.main(["lam=0.9", "--resamples", "100"]) == [Path("lam=0.9/lam=0.9.png"), Path("lam=0.9/lam=0.9.md")]
    assert "| ppo | 5.0 ± 0.0 (1) |" in (tmp_path / "lam=0.9" / "lam=0.9.md").read_text()
    assert pr.main(["x=lam=0.9", "--name", "eq", "--resamples", "100"]) == [Path("eq.png"), Path("eq.md")]
    assert "| x | 5.0 ± 0.0 (1) |" in (tmp_path / "eq.md").read_text()


# ---------------------------------------------------------------- CLI errors
@pytest.mark.parametrize(
    "flags, message",
    [
        (["{tmp}/nope"], "does not exist"),
        (["{tmp}"], "no runs with 'eval/episodic_return'"),
        (["{tmp}", "--window", "0"], "--window"),
        (["{tmp}", "--bin-size", "0"], "--bin-size"),
        (["{tmp}", "a={tmp}", "--name", "x", "--out-dir", "{tmp}"], "not both"),
        (["a={tmp}", "--out-dir", "{tmp}"], "need --name NAME"),
        (["{tmp}", "--name", "x"], "--name names the combined outputs of LABEL=DIR"),
        (["a={tmp}", "b={tmp}", "a={tmp}", "--name", "x", "--out-dir", "{tmp}"], "label 'a' is given more than once"),
        (["={tmp}", "--name", "x", "--out-dir", "{tmp}"], "label '' must be"),
        (["a/b={tmp}", "--name", "x", "--out-dir", "{tmp}"], "label 'a/b' must be"),
        (["a__b={tmp}", "--name", "x", "--out-dir", "{tmp}"], "label 'a__b' must be"),
        (["a b={tmp}", "--name", "x", "--out-dir", "{tmp}"], "label 'a b' must be"),
        (["a={tmp}", "--name", "../x", "--out-dir", "{tmp}"], "--name '../x' must be"),
        (["a={tmp}/nope", "--name", "x", "--out-dir", "{tmp}"], "nope does not exist"),
        (["a={tmp}", "--name", "x", "--out-dir", "{tmp}"], "no runs with 'eval/episodic_return'"),
        (["{tmp}", "--compare", "ppo", "ppo"], "--compare needs two different configs"),
        (["{tmp}", "--compare", "ppo", "sac", "--key", "charts/episodic_return"], "--compare: no runs of sac in"),
        (["{tmp}", "--last", "0"], "--last must be at least 1"),
        (["{tmp}", "--code", "/co/de5"], "--code takes CHECKOUT=COMMIT pairs"),
    ],
)
def test_one_line_errors(tmp_path, flags, message):
    write_run(tmp_path, "Hopper-v5__ppo__1__1", PLUS_STEPS, np.ones(5), key="charts/episodic_return")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "plot_results.py"), *[f.format(tmp=tmp_path) for f in flags]],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error:") and message in last, proc.stderr
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.md"))


def test_unfinished_sweep_runs_are_left_out_unless_asked(tmp_path, capsys):
    d = tmp_path / "partial"
    for seed, finished in ((1, True), (2, True), (3, False)):  # seed 3 is still running (or failed)
        write_run(d / "runs", f"Hopper-v5__ppo__{seed}__1", PLUS_STEPS[: 5 if finished else 2], [10.0 * seed] * 5)
        if finished:
            (d / "logs" / "ppo").mkdir(parents=True, exist_ok=True)
            (d / "logs" / "ppo" / f"Hopper-v5__{seed}.done").write_text("cmd\n")
    pr.main([str(d), "--resamples", "100"])
    err = capsys.readouterr().err
    assert "left out 1 unfinished run(s)" in err and "Hopper-v5 ppo seed 3" in err
    assert "| ppo | 15.0 ± 5.0 (2) |" in (d / "partial.md").read_text()
    pr.main([str(d), "--resamples", "100", "--include-unfinished"])
    assert "| ppo | 20.0 ± 5.8 (3) |" in (d / "partial.md").read_text()


def test_the_interval_is_stratified_by_env():
    """Resampling within each env keeps one 0 and one 1 env, so every resample's IQM is 0.5; a bootstrap that pooled
    the envs would spread."""
    assert pr.iqm_with_ci([np.zeros(4), np.ones(4)], resamples=500) == (0.5, 0.5, 0.5)


# ---------------------------------------------------------------- the default bin: the logged eval spacing
SHORT_PPO_STEPS = (2048, 4096)  # ppo_continuous.py at --total-timesteps 6000 --eval-every 2000: whole rollouts of 2048
SHORT_PLUS_STEPS = (5000,)  # ppo_plus_continuous.py there: one rollout of 5000, one evaluation at its end


def main_figure(argv):
    """pr.main(argv) -> the one figure it plotted (still open)."""
    figures, plot = [], pr.plot
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pr, "plot", lambda *a, **k: figures.append(plot(*a, **k)) or figures[-1])
        pr.main(argv)
    assert len(figures) == 1
    return figures[0]


@pytest.fixture
def short_sweep(tmp_path):
    """The issue's sweep: `benchmark.sh --algos "ppo_plus ppo" --envs InvertedPendulum-v5 --seeds 1-2
    --total-timesteps 6000 -- --eval-every 2000`, with the steps its runs logged; value = 10 * seed + k (k-th eval)."""
    d = tmp_path / "short"
    for exp, steps in (("ppo", SHORT_PPO_STEPS), ("ppo_plus", SHORT_PLUS_STEPS)):
        (d / "logs" / exp).mkdir(parents=True)
        for seed in (1, 2):
            write_run(d / "runs", f"InvertedPendulum-v5__{exp}__{seed}__1", steps, [10.0 * seed + k for k in (1, 2)])
            (d / "logs" / exp / f"InvertedPendulum-v5__{seed}.done").write_text("cmd\n")
    return d


def test_a_short_sweep_gets_a_curve_with_markers(short_sweep, tmp_path):
    fig = main_figure([str(short_sweep), "--out-dir", str(tmp_path), "--resamples", "100"])
    (ax,) = fig.axes
    ppo, plus = ax.lines
    assert (ppo.get_label(), plus.get_label()) == ("ppo", "ppo_plus")
    # bin 2048: ppo's two evaluations are two points; ppo_plus's one (at 5000: round(2.44) -> 4096) is one point
    np.testing.assert_array_equal(ppo.get_xdata(), [2048, 4096])
    np.testing.assert_allclose(ppo.get_ydata(), [16.0, 16.5])  # seeds' running means 11, 11.5 and 21, 21.5
    np.testing.assert_array_equal(plus.get_xdata(), [4096])
    np.testing.assert_allclose(plus.get_ydata(), [16.0])
    assert ppo.get_marker() == "o" and plus.get_marker() == "o"  # a 1-point line shows only through its marker
    low, high = ax.get_xlim()
    assert low <= 2048 and high >= 4096  # the old fixed 20000 put every point in bin 0: x from -0.055 to 0.055
    assert "of 2048 steps" in fig._suptitle.get_text()
    pr.plt.close(fig)


def test_the_default_bin_is_the_lower_median_logged_eval_spacing(sweep, short_sweep):
    def runs(*step_lists):
        return {
            ("A-v0", "x", s): pr.Run(pr.RunName("A-v0", "x", s, 1), None, np.array(st), np.ones(len(st)))
            for s, st in enumerate(step_lists)
        }

    assert pr.eval_spacing(runs([2000, 4000, 6000])) == 2000  # --eval-every 2000, exact multiples (PPO+, SAC)
    assert pr.eval_spacing(runs([5000])) == 5000  # a lone evaluation: its step from 0
    assert pr.eval_spacing(runs(PPO_STEPS)) == 20480  # the truncated last rollout (16384) does not move the median
    assert pr.eval_spacing(runs([0, 0, 3000, 3000, 6000])) == 3000  # an eval at 0, repeated steps: no 0 spacing
    assert pr.eval_spacing(runs([0])) == 1
    assert pr.eval_spacing(runs(PPO_STEPS, PLUS_STEPS)) == 20000  # the sweep fixture's mix: the old default
    assert pr.eval_spacing(pr.load_runs(sweep / "runs", KEY)) == 20000
    assert pr.eval_spacing(pr.load_runs(short_sweep / "runs", KEY)) == 2048  # 2048 x 4 and 5000 x 2


def test_the_bin_follows_eval_every_unless_bin_size_is_given(tmp_path):
    steps = (2000, 4000, 6000, 8000, 10000)  # --eval-every 2000 at 10000 steps
    write_run(tmp_path / "runs", "Hopper-v5__sac__1__1", steps, [1.0, 2.0, 3.0, 4.0, 5.0])
    argv = [str(tmp_path / "runs"), "--out-dir", str(tmp_path), "--resamples", "100", "--window", "1"]
    fig = main_figure(argv)
    np.testing.assert_array_equal(fig.axes[0].lines[0].get_xdata(), steps)
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), [1.0, 2.0, 3.0, 4.0, 5.0])
    assert "of 2000 steps" in fig._suptitle.get_text()
    pr.plt.close(fig)
    fig = main_figure(argv + ["--bin-size", "4000"])  # 0.5 and 1 -> 4000; 1.5 and 2 -> 8000; 2.5 -> 12000
    assert "of 4000 steps" in fig._suptitle.get_text()
    np.testing.assert_array_equal(fig.axes[0].lines[0].get_xdata(), [4000, 8000, 12000])
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), [1.5, 3.5, 5.0])
    pr.plt.close(fig)


def test_markers_on_lines_of_at_most_20_points():
    runs = {
        ("A-v0", exp, 1): pr.Run(pr.RunName("A-v0", exp, 1, 1), None, np.arange(1, n + 1) * 1000, np.ones(n))
        for exp, n in (("few", 20), ("many", 21))
    }
    fig = pr.plot("m", runs, 1000, 1, KEY)
    few, many = fig.axes[0].lines
    assert (len(few.get_xdata()), len(many.get_xdata())) == (20, 21)
    assert few.get_marker() == "o" and many.get_marker() == "None"
    assert pr.MARKER_MAX_POINTS == 20
    pr.plt.close(fig)


# ---------------------------------------------------------------- Figure 4's panel order, budgets and grid
def test_env_order_is_figure_4s_then_the_rest_sorted():
    envs = [
        "dm_control/dog-run-v0",
        "Humanoid-v5",
        "Ant-v5",
        "Swimmer-v5",
        "HalfCheetah-v4",
        "Walker2d-v5",
        "Hopper-v5",
    ]
    assert pr.env_order(envs) == [
        "Hopper-v5",
        "Walker2d-v5",
        "HalfCheetah-v4",
        "Ant-v5",
        "Humanoid-v5",
        "Swimmer-v5",
        "dm_control/dog-run-v0",
    ]
    assert pr.env_order(["B-v0", "A-v0", "A-v0"]) == ["A-v0", "B-v0"]  # no MuJoCo task: sorted, as before
    assert pr.env_order(["HumanoidStandup-v5", "Humanoid-v5"]) == ["Humanoid-v5", "HumanoidStandup-v5"]


def test_fmt_steps():
    assert [pr.fmt_steps(n) for n in (1_000_000, 5_000_000, 2_500_000, 200_000, 100_000, 98_304)] == [
        "1M",
        "5M",
        "2.5M",
        "200k",
        "100k",
        "98,304",
    ]


def test_budgets_come_from_the_markers_else_the_last_step(tmp_path):
    """A marker's --total-timesteps is the budget (Humanoid here: 1M, though its runs logged up to 100k); an env
    whose markers have none gets its runs' largest logged step (PPO's 98304 and PPO+'s 100000: 100000)."""
    d = tmp_path / "mix"
    for env, exp, steps in (
        ("Humanoid-v5", "ppo_plus", PLUS_STEPS),
        ("Hopper-v5", "ppo_plus", PLUS_STEPS),
        ("Hopper-v5", "ppo", PPO_STEPS),
    ):
        write_run(d / "runs", f"{env}__{exp}__1__1", steps, [1.0] * 5)
        (d / "logs" / exp).mkdir(parents=True, exist_ok=True)
        cmd = "python ppo_plus_continuous.py --env-id Humanoid-v5 --total-timesteps 1000000 --no-progress-bar\n"
        (d / "logs" / exp / f"{env}__1.done").write_text(cmd if env == "Humanoid-v5" else "cmd\n")
    assert pr.marker_budget(d / "logs" / "ppo_plus" / "Humanoid-v5__1.done") == 1_000_000
    assert pr.marker_budget(d / "logs" / "ppo" / "Hopper-v5__1.done") is None
    assert pr.marker_budget(d / "logs" / "ppo" / "nope.done") is None
    fig = main_figure([str(d), "--out-dir", str(tmp_path), "--resamples", "100"])
    assert [ax.get_title() for ax in fig.axes] == ["Hopper-v5, 100k steps", "Humanoid-v5, 1M steps"]
    pr.plt.close(fig)


def test_five_mujoco_envs_go_in_3_rows_of_2_in_the_papers_order_with_the_legend_in_the_sixth_cell():
    envs = ("Humanoid-v5", "Ant-v5", "HalfCheetah-v5", "Walker2d-v5", "Hopper-v5")
    runs = {
        (env, exp, 1): pr.Run(pr.RunName(env, exp, 1, 1), None, np.array(PLUS_STEPS), SHAPE)
        for env in envs
        for exp in EXPS
    }
    fig = pr.plot("five", runs, 20000, 5, KEY, note="Humanoid-v5 ran 1M steps, a fifth of the authors' 5M")
    assert fig._suptitle.get_text().splitlines()[-1] == "Humanoid-v5 ran 1M steps, a fifth of the authors' 5M"
    titles = [ax.get_title().split(",")[0] for ax in fig.axes]
    assert titles == ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5"]
    assert fig.axes[0].get_gridspec().get_geometry() == (3, 2)
    assert fig.get_size_inches()[0] == pytest.approx(10.0)  # 2 columns: the width the README already shows well
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == list(EXPS)
    # the legend sits in the sixth cell, right of Humanoid's panel and below Ant's
    box = legend.get_window_extent(fig.canvas.get_renderer()).transformed(fig.transFigure.inverted())
    humanoid, ant = fig.axes[4].get_position(), fig.axes[3].get_position()
    assert box.x0 > humanoid.x1 and box.y1 < ant.y0
    pr.plt.close(fig)
    assert [pr.grid(n) for n in range(1, 9)] == [(1, 1), (1, 2), (1, 3), (2, 2), (3, 2), (3, 2), (4, 2), (4, 2)]


# ---------------------------------------------------------------- --compare: Welch and bootstrap intervals
def test_welch_interval_by_hand():
    """a = 1, 2, 3 (mean 2, s^2 1), b = 4, 6, 8 (mean 6, s^2 4): SE^2 = 1/3 + 4/3 = 5/3,
    df = (5/3)^2 / ((1/3)^2 / 2 + (4/3)^2 / 2) = 50/17, the interval -4 -/+ t(0.975, 50/17) * sqrt(5/3)."""
    diff, low, high, df, half = pr.welch_interval([1.0, 2.0, 3.0], [4.0, 6.0, 8.0])
    assert diff == -4.0 and df == pytest.approx(50 / 17)
    assert half == pytest.approx(scipy.stats.t.ppf(0.975, 50 / 17) * math.sqrt(5 / 3))
    assert (low, high) == pytest.approx((-4.0 - half, -4.0 + half))
    assert half == pytest.approx(4.1554, abs=1e-4)  # t(0.975, 2.94) = 3.2188 (df 3: 3.182, df 2: 4.303) * 1.2910
    # scipy's Welch test gives the same interval and df
    res = scipy.stats.ttest_ind([1.0, 2.0, 3.0], [4.0, 6.0, 8.0], equal_var=False)
    assert res.df == pytest.approx(df) and tuple(res.confidence_interval(0.95)) == pytest.approx((low, high))
    # unequal sizes, against scipy
    a, b = [3.0, 9.0, 4.0, 7.0], [1.0, 2.5]
    diff, low, high, df, _ = pr.welch_interval(a, b, level=0.9)
    res = scipy.stats.ttest_ind(a, b, equal_var=False)
    assert diff == pytest.approx(np.mean(a) - np.mean(b)) and df == pytest.approx(res.df)
    assert tuple(res.confidence_interval(0.9)) == pytest.approx((low, high))
    # no spread on either side: the point; fewer than 2 values a side: refused
    assert pr.welch_interval([2.0, 2.0], [1.0, 1.0])[:3] == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError):
        pr.welch_interval([1.0], [1.0, 2.0])


def test_welch_threshold_of_the_docs_hopper_claim():
    """docs/ppo_plus_evidence.md: Hopper-v5 at 1M, the last-5 means of 3 seeds a side (docs/results.md's table). The
    smallest gap these seeds detect at 95% is t * SE, about 1370, not 2 * SE, about 970."""
    plus, ppo = [2294.5, 3380.6, 2801.3], [3465.4, 3409.0, 2321.2]
    diff, low, high, df, half = pr.welch_interval(plus, ppo)
    se = math.sqrt(np.var(plus, ddof=1) / 3 + np.var(ppo, ddof=1) / 3)
    assert diff == pytest.approx(-239.7, abs=0.05) and se == pytest.approx(486.9, abs=0.05)
    assert df == pytest.approx(3.888, abs=1e-3) and half == pytest.approx(1367.4, abs=0.1)
    assert low < 0 < high


def test_bootstrap_interval_by_hand():
    """a = 5, 5, 5 against b = 1, 2, 3: a resampled difference is 5 - (mean of 3 draws from b); that mean is 1 or 3
    with probability 1/27 (3.7%) each, more than 2.5%, so the percentile interval is [5 - 3, 5 - 1] = [2, 4]. Welch's
    for the same samples (df 2) is far wider: with 3 seeds the bootstrap is too narrow."""
    low, high = pr.bootstrap_interval([5.0, 5.0, 5.0], [1.0, 2.0, 3.0], resamples=10000, seed=0)
    assert (low, high) == pytest.approx((2.0, 4.0))
    _, wlow, whigh, df, half = pr.welch_interval([5.0, 5.0, 5.0], [1.0, 2.0, 3.0])
    assert df == pytest.approx(2.0) and half == pytest.approx(scipy.stats.t.ppf(0.975, 2) / math.sqrt(3))
    assert wlow < low and whigh > high
    rng = np.random.default_rng(1)
    a, b = rng.normal(10, 2, 5), rng.normal(7, 1, 4)
    once = pr.bootstrap_interval(a, b, resamples=2000, seed=3)
    assert once == pr.bootstrap_interval(a, b, resamples=2000, seed=3)  # seeded
    assert once[0] < a.mean() - b.mean() < once[1]
    assert pr.bootstrap_interval([1.0, 1.0], [2.0, 2.0]) == (None, None)
    assert pr.bootstrap_interval([1.0], [2.0, 3.0]) == (None, None)


def test_last_means():
    runs = {
        ("A-v0", "x", s): pr.Run(pr.RunName("A-v0", "x", s, 1), None, np.arange(1, 8) * 1000, np.arange(7.0) + s)
        for s in (2, 1)
    }
    np.testing.assert_allclose(pr.last_means(runs, "A-v0", "x", 5), [5.0, 6.0])  # seed 1: mean of 3..7 = 5
    np.testing.assert_allclose(pr.last_means(runs, "A-v0", "x", 100), [4.0, 5.0])  # fewer values: all of them
    assert len(pr.last_means(runs, "A-v0", "y")) == 0


def test_compare_prints_welch_and_bootstrap_per_env_and_writes_nothing(sweep, tmp_path, capsys):
    """The sweep fixture: each seed's last 5 values average scale * mean(SHAPE) + scale / 10 * seed (+ scale / 2 for
    ppo_plus): ppo_plus - ppo = scale / 2 on each seed, both sides' seed scores scale / 10 apart (s^2 = (scale/10)^2),
    so SE = scale / 10 * sqrt(2 / 3), df = 4; Hopper: 50 -/+ t(0.975, 4) * 8.165 = [27.33, 72.67]."""
    out = tmp_path / "none"
    assert pr.main([str(sweep), "--compare", "ppo_plus", "ppo", "--out-dir", str(out), "--resamples", "2000"]) == []
    assert not out.exists()
    text = capsys.readouterr().out
    assert text.startswith("# mujoco: ppo_plus − ppo, each seed's mean of its last 5 evaluations")
    cells = table_cells(text, "| env |")
    assert [row for row, col in cells if col == "df"] == ["Hopper-v5", "dm_control_dog-run-v0"]
    for env in ENVS:
        s = SCALE[env]
        half = scipy.stats.t.ppf(0.975, 4) * s / 10 * math.sqrt(2 / 3)
        assert cells[(env, "ppo_plus − ppo")] == f"{s / 2:.1f}" and cells[(env, "df")] == "4.00"
        assert cells[(env, "Welch 95% CI")] == f"[{s / 2 - half:.1f}, {s / 2 + half:.1f}]"
        assert cells[(env, "t·SE")] == f"{half:.1f}" and cells[(env, "CI excludes 0")] == "yes, ppo_plus above"
        plus = s * SHAPE.mean() + s / 10 * np.array(SEEDS) + s / 2
        assert cells[(env, "ppo_plus: mean ± SE (seeds)")] == f"{plus.mean():.1f} ± {s / 10 / math.sqrt(3):.1f} (3)"
        low, high = map(
            float, re.fullmatch(r"\[(\S+), (\S+)\]", cells[(env, "bootstrap 95% CI (information only)")]).groups()
        )
        assert s / 2 - half < low < s / 2 < high < s / 2 + half
    assert cells[("Hopper-v5", "Welch 95% CI")] == "[27.3, 72.7]"
    assert "for information only" in text and "Welch–Satterthwaite" in text
    # the other way round: the interval flips, and --last 1 uses the final values only
    pr.main([str(sweep), "--compare", "ppo", "ppo_plus", "--last", "1", "--resamples", "100"])
    cells = table_cells(capsys.readouterr().out, "| env |")
    assert (
        cells[("Hopper-v5", "ppo − ppo_plus")] == "-50.0" and cells[("Hopper-v5", "CI excludes 0")] == "yes, ppo below"
    )
    assert cells[("Hopper-v5", "ppo: mean ± SE (seeds)")] == "220.0 ± 5.8 (3)"  # the final values 210, 220, 230


def write_segments(run_dir, segments):
    """One event file per segment, [(seconds it ran, [(key, value, step), ...])]: its scalars spread over its seconds,
    the last one at its end; each file's first event (the writer's own) is written at the segment's start."""
    for k, (seconds, scalars) in enumerate(segments):
        w = SummaryWriter(str(run_dir), filename_suffix=f".{k}")
        start = time.time()
        for j, (key, v, step) in enumerate(scalars):
            w.add_scalar(key, v, step, walltime=start + seconds * (j + 1) / len(scalars))
        w.close()


def test_runs_table_reads_each_runs_event_files_marker_and_log(tmp_path):
    """One row per run: final value (step), last-5 mean, training return over the last 100k steps of the marker's
    budget, wall time summed over the event files (one per start or resume, stops left out), and the mode and code
    from the marker and log: the code a log header names, else --code's for the script's folder, else `?`."""
    d, flags = tmp_path / "fig", "--total-timesteps 1000000 --no-progress-bar"
    evals = lambda values, first: [(KEY, v, first + 200_000 * k) for k, v in enumerate(values)]  # noqa: E731
    ep = "charts/episodic_return"
    runs = {  # (env, exp, seed): (segments, command, log)
        ("Humanoid-v5", "ppo_plus", 1): (
            [(900.2, evals([1, 2, 3], 200_000)), (300.1, [(ep, 100, 850_000), (ep, 10, 920_000), (ep, 30, 990_000)])],
            f"python /co/de5/ppo_plus_continuous.py {flags} --compile",
            "# in /x with OMP_NUM_THREADS=1, code abc1234: python ...\nresumed\n"
            "# resuming runs/r in /x with OMP_NUM_THREADS=1, code abc1234: python ... --resume runs/r\n",
        ),
        ("Humanoid-v5", "ppo_plus", 2): (
            [(60.2, evals([2, 2, 2, 2, 8], 200_000) + [(ep, 40, 990_000)])],
            f"python /co/de5/ppo_plus_continuous.py {flags} --compile",
            "# in /x with OMP_NUM_THREADS=1: python ...\nwarning: --compile runs eager: no C++ compiler\n",
        ),
        ("Hopper-v5", "ppo", 1): (
            [(10.1, [(KEY, v, 100_000 * k) for k, v in zip(range(4, 11), [1, 1, 9, 1, 1, 1, 7])])],
            f"python /elsewhere/ppo_continuous.py {flags}",
            "# in /x with OMP_NUM_THREADS=1: python ...\n",
        ),
    }
    for (env, exp, seed), (segments, command, log) in runs.items():
        write_segments(d / "runs" / f"{env}__{exp}__{seed}__1", segments)
        (d / "logs" / exp).mkdir(parents=True, exist_ok=True)
        (d / "logs" / exp / f"{env}__{seed}.done").write_text(command + "\n")
        (d / "logs" / exp / f"{env}__{seed}.log").write_text(log)
    pr.main([str(d), "--out-dir", str(tmp_path), "--resamples", "100", "--code", "/co/de5/=84a76ee", "/co/x=1"])
    text = (tmp_path / "fig.md").read_text()
    runs_part = text[text.index("## Runs") :].splitlines()
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in runs_part if ln.startswith("| ")][1:]
    assert rows == [
        ["ppo", "Hopper-v5", "1", "7.0 (1000000)", "3.8", "9.0 (600000)", "-", "10 s (1)", "eager", "?"],
        [
            "ppo_plus",
            "Humanoid-v5",
            "1",
            "3.0 (600000)",
            "2.0",
            "3.0 (600000)",
            "20.0 (2)",
            "1,200 s (2)",
            "--compile",
            "abc1234",
        ],
        [
            "ppo_plus",
            "Humanoid-v5",
            "2",
            "8.0 (1000000)",
            "3.2",
            "8.0 (1000000)",
            "40.0 (1)",
            "60 s (1)",
            "eager (--compile fell back)",
            "84a76ee",
        ],
    ]
    lasts = table_cells(text[text.index("Each seed's mean of its last 5") :], "| exp |")
    # by hand: Humanoid ppo_plus last-5 means 2.0 and 3.2 -> 2.6 ± 0.6; Hopper ppo 3.8 (one seed: SE 0)
    assert lasts[("ppo_plus", "Humanoid-v5")] == "2.6 ± 0.6" and lasts[("ppo", "Hopper-v5")] == "3.8 ± 0.0"
    assert lasts[("ppo", "Humanoid-v5")] == "-" and lasts[("ppo_plus", "Hopper-v5")] == "-"
