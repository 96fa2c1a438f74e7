"""benchmark.sh: the presets' command lines, a real tiny sweep, resuming, failures, bad input."""

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BENCH, PY, ROOT, bench, commands, fake_env, read_records, read_scalars

TINY = ["--algos", "ppo trpo", *"--envs InvertedPendulum-v5 --seeds 1-2 --workers 2 --total-timesteps 256".split()]
TINY_FLAGS = ["--num-steps", "128", "--eval-every", "128", "--eval-episodes", "1"]  # passed to every run, after --


def line(script, exp, env, seed, steps, *flags):
    return " ".join(
        [
            PY,
            str(ROOT / script),
            "--exp-name",
            exp,
            "--env-id",
            env,
            "--seed",
            str(seed),
            "--total-timesteps",
            str(steps),
            "--no-progress-bar",
            *flags,
        ]
    )


MUJOCO = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5"]


@pytest.mark.parametrize(
    "preset, n_runs, configs, example",
    [
        (
            "mujoco",
            4 * 5 * 10,
            {"ppo_plus", "ppo", "trpo", "sac"},
            line("sac_continuous.py", "sac", "Humanoid-v5", 10, 5000000),
        ),
        (
            "dog",
            4 * 4 * 10,
            {"ppo_plus", "ppo", "trpo", "sac"},
            line("trpo_continuous.py", "trpo", "dm_control/dog-run-v0", 3, 5000000),
        ),
        (
            "ablations",
            8 * 5 * 5,
            {
                "ppo_plus",
                "ppo_plus-on-policy-critic",
                "ppo_plus-unbounded-actions",
                "ppo_plus-no-entropy",
                "ppo_plus-no-layernorm",
                "ppo_plus-single-critic",
                "ppo_plus-no-gae",
                "ppo_plus-min-target",
            },
            line("ppo_plus_continuous.py", "ppo_plus-single-critic", "Ant-v5", 5, 1000000, "--num-critics", "1"),
        ),
        (
            "lambda",
            8 * 5 * 5,
            {f"{a}-lambda{x}" for a in ("ppo_plus", "ppo") for x in ("0.0", "0.5", "0.7", "0.95")},
            line("ppo_continuous.py", "ppo-lambda0.7", "Walker2d-v5", 2, 1000000, "--gae-lambda", "0.7"),
        ),
        (
            "buffer",
            5 * 5 * 5,
            {f"ppo_plus-buffer{b}" for b in (5000, 10000, 50000, 100000, 200000)},
            line("ppo_plus_continuous.py", "ppo_plus-buffer5000", "Hopper-v5", 1, 1000000, "--buffer-size", "5000"),
        ),
        (
            "ppo-sensitivity",
            5 * 5 * 5,
            {"ppo", "ppo-no-reward-norm", "ppo-no-obs-norm", "ppo-lambda0.0", "ppo-lambda0.7"},
            line("ppo_continuous.py", "ppo-no-obs-norm", "HalfCheetah-v5", 4, 1000000, "--no-norm-obs"),
        ),
    ],
)
def test_dry_run_prints_each_presets_commands(tmp_path, preset, n_runs, configs, example):
    lines = commands("--preset", preset, "--out", str(tmp_path / "sweep"))
    assert len(lines) == len(set(lines)) == n_runs
    assert example in lines
    assert {ln.split("--exp-name ")[1].split()[0] for ln in lines} == configs
    envs = {ln.split("--env-id ")[1].split()[0] for ln in lines}
    assert envs == (
        set(MUJOCO) if preset != "dog" else {f"dm_control/dog-{t}-v0" for t in ("stand", "walk", "trot", "run")}
    )
    assert not (tmp_path / "sweep").exists()  # a dry run runs and creates nothing


# what each preset configuration changes, as the script's own parser reads its flags
PRESET_EFFECTS = {
    "ppo_plus-on-policy-critic": {"off_policy_critic": False},
    "ppo_plus-unbounded-actions": {"bounded_actions": False},
    "ppo_plus-no-entropy": {"entropy": False},
    "ppo_plus-no-layernorm": {"layer_norm": False},
    "ppo_plus-single-critic": {"num_critics": 1},
    "ppo_plus-no-gae": {"gae_lambda": 0.0},
    "ppo_plus-min-target": {"min_target": True},
    **{f"ppo_plus-lambda{x}": ({"gae_lambda": float(x)} if x != "0.5" else {}) for x in ("0.0", "0.5", "0.7", "0.95")},
    **{f"ppo-lambda{x}": ({"gae_lambda": float(x)} if x != "0.95" else {}) for x in ("0.0", "0.5", "0.7", "0.95")},
    **{f"ppo_plus-buffer{b}": ({"buffer_size": b} if b != 50000 else {}) for b in (5000, 10000, 50000, 100000, 200000)},
    "ppo-no-reward-norm": {"norm_reward": False},
    "ppo-no-obs-norm": {"norm_obs": False},
    "ppo_plus": {},
    "ppo": {},
    "trpo": {},
    "sac": {},
}


def parse_with_the_script(cmd_line):
    """A printed command line -> the script's Args, parsed as the script parses its command line."""
    import importlib

    import tyro

    words = cmd_line.split()
    module = importlib.import_module(Path(words[1]).stem)
    argv = words[2:]
    return module.parse_args(argv) if hasattr(module, "parse_args") else tyro.cli(module.Args, args=argv)


@pytest.mark.parametrize("preset", ["mujoco", "ablations", "lambda", "buffer", "ppo-sensitivity"])
def test_each_preset_configuration_changes_only_what_it_names(tmp_path, preset):
    seen = {}
    for ln in commands("--preset", preset, "--envs", "Hopper-v5", "--seeds", "3", "--out", str(tmp_path)):
        exp = ln.split("--exp-name ")[1].split()[0]
        args = vars(parse_with_the_script(ln))
        base = vars(parse_with_the_script(ln.split(" --no-progress-bar")[0] + " --no-progress-bar"))
        changed = {k: v for k, v in args.items() if base[k] != v}
        assert changed == PRESET_EFFECTS[exp], exp
        assert (args["exp_name"], args["env_id"], args["seed"], args["progress_bar"]) == (exp, "Hopper-v5", 3, False)
        seen[exp] = True
    assert len(seen) == {"mujoco": 4, "ablations": 8, "lambda": 8, "buffer": 5, "ppo-sensitivity": 5}[preset]


def test_dry_run_applies_the_overrides_in_order(tmp_path):
    lines = commands(
        "--preset",
        "lambda",
        "--algos",
        "ppo",
        "--envs",
        "Hopper-v5",
        "--seeds",
        "2,4",
        "--total-timesteps",
        "3000",
        "--algo-args",
        "ppo=--num-envs 2",
        "--algo-args",
        "sac=--tau 0.01",
        "--out",
        str(tmp_path),
        "--",
        "--eval-every",
        "500",
    )
    assert lines == [
        line(
            "ppo_continuous.py",
            f"ppo-lambda{x}",
            "Hopper-v5",
            s,
            3000,
            "--gae-lambda",
            x,
            "--num-envs",
            "2",
            "--eval-every",
            "500",
        )
        for x in ("0.0", "0.5", "0.7", "0.95")
        for s in (2, 4)
    ]


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    first = bench(*TINY, "--out", str(out), "--", *TINY_FLAGS)
    return out, first


def eval_steps_in_log(log):
    """The steps of the per-evaluation lines a script prints without a progress bar."""
    return [ln.split()[0] for ln in log.splitlines() if "eval/episodic_return=" in ln]


def run_folders(out):
    return sorted(p.name for p in (out / "runs").iterdir())


def test_tiny_sweep_writes_one_run_folder_and_log_per_run(tiny_sweep):
    out, first = tiny_sweep
    assert first.returncode == 0, first.stdout + first.stderr
    assert "4 runs finished, 0 skipped (already done), 0 failed" in first.stdout
    names = run_folders(out)
    assert [n.rsplit("__", 1)[0] for n in names] == [
        f"InvertedPendulum-v5__{a}__{s}" for a in ("ppo", "trpo") for s in (1, 2)
    ]
    for name in names:
        scalars = read_scalars(out / "runs" / name)
        assert [step for step, _ in scalars["eval/episodic_return"]] == [128, 256]
        algo, seed = name.split("__")[1:3]
        log = (out / "logs" / algo / f"InvertedPendulum-v5__{seed}.log").read_text()
        assert "Traceback" not in log
        done = (out / "logs" / algo / f"InvertedPendulum-v5__{seed}.done").read_text().strip()
        assert done == line(f"{algo}_continuous.py", algo, "InvertedPendulum-v5", seed, 256, *TINY_FLAGS)
        assert log.splitlines()[0] == f"# in {out} with OMP_NUM_THREADS=1: {done}"
        # with no progress bar the script prints one line per evaluation
        assert eval_steps_in_log(log) == ["global_step=128", "global_step=256"]


def test_ppo_plus_and_sac_run_in_a_sweep_too(tmp_path):
    res = bench(
        "--algos",
        "ppo_plus sac",
        "--envs",
        "InvertedPendulum-v5",
        "--seeds",
        "1",
        "--total-timesteps",
        "400",
        "--out",
        str(tmp_path),
        "--algo-args",
        "ppo_plus=--num-steps 200 --minibatch-size 100 --buffer-size 400",
        "--algo-args",
        "sac=--learning-starts 100 --batch-size 32",
        "--",
        "--eval-every",
        "200",
        "--eval-episodes",
        "1",
    )
    assert res.returncode == 0, res.stdout + res.stderr
    for algo in ("ppo_plus", "sac"):
        [run] = (tmp_path / "runs").glob(f"InvertedPendulum-v5__{algo}__1__*")
        assert [step for step, _ in read_scalars(run)["eval/episodic_return"]] == [200, 400]
        log = (tmp_path / "logs" / algo / "InvertedPendulum-v5__1.log").read_text()
        assert eval_steps_in_log(log) == ["global_step=200", "global_step=400"]


def test_rerunning_a_finished_sweep_skips_every_run(tiny_sweep, tmp_path):
    out, _ = tiny_sweep
    before = run_folders(out)
    again = bench(*TINY, "--out", str(out), "--", *TINY_FLAGS)
    assert again.returncode == 0
    assert "0 runs to do (4 already done)" in again.stdout
    assert run_folders(out) == before
    # another path to the interpreter (another venv, a moved checkout) is the same run
    (tmp_path / "python").symlink_to(PY)
    moved = bench(*TINY, "--out", str(out), "--", *TINY_FLAGS, python=str(tmp_path / "python"))
    assert "0 runs to do (4 already done)" in moved.stdout


def test_a_finished_run_made_by_another_command_is_refused(tiny_sweep):
    out, _ = tiny_sweep
    before = run_folders(out)
    other = bench(*TINY, "--out", str(out), "--", "--num-steps", "128", "--eval-every", "256")
    assert other.returncode == 2
    assert other.stderr.count("\n") == 1 and other.stderr.startswith("error: ")
    assert "made by another command" in other.stderr
    assert run_folders(out) == before


def test_plot_results_reads_the_sweep(tiny_sweep, tmp_path):
    """The sweep's layout is what plot_results.py reads: its table holds each algorithm's final eval returns."""
    out, _ = tiny_sweep
    res = subprocess.run(
        [
            PY,
            str(ROOT / "plot_results.py"),
            str(out),
            "--out-dir",
            str(tmp_path),
            "--bin-size",
            "128",
            "--resamples",
            "200",
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    table = (tmp_path / f"{out.name}.md").read_text()
    assert (tmp_path / f"{out.name}.png").read_bytes()[:4] == b"\x89PNG"
    for algo in ("ppo", "trpo"):
        finals = [read_scalars(d)["eval/episodic_return"][-1][1] for d in sorted((out / "runs").glob(f"*__{algo}__*"))]
        se = np.std(finals, ddof=1) / np.sqrt(2)
        assert f"| {algo} | {np.mean(finals):.1f} ± {se:.1f} (2) |" in table


def test_a_failed_run_is_reported_and_the_others_finish(tmp_path):
    args = [
        *"--algos trpo --envs".split(),
        "NoSuchEnv-v5 InvertedPendulum-v5",
        *"--seeds 1 --workers 1 --total-timesteps 256 --out".split(),
        str(tmp_path),
        *"-- --num-steps 128 --eval-every 128 --eval-episodes 1".split(),
    ]
    res = bench(*args)
    assert res.returncode == 1
    log = tmp_path / "logs" / "trpo" / "NoSuchEnv-v5__1.log"
    assert f"failed: trpo NoSuchEnv-v5 seed 1 (exit 1): {log}" in res.stdout
    assert log.read_text().strip().splitlines()[-1].startswith("error: ")
    assert (tmp_path / "logs" / "trpo" / "InvertedPendulum-v5__1.done").exists()
    assert [n.rsplit("__", 1)[0] for n in run_folders(tmp_path)] == ["InvertedPendulum-v5__trpo__1"]
    retry = bench(*args)  # only what is missing runs again, and fails again
    assert retry.returncode == 1
    assert "1 runs to do (1 already done)" in retry.stdout


def test_runs_in_parallel_up_to_the_worker_limit_with_one_thread_and_flags_intact(tmp_path, fake_python):
    fake, records = fake_python
    out = tmp_path / "sweep"
    res = subprocess.run(
        [
            BENCH,
            "--algos",
            "ppo trpo",
            *"--envs Hopper-v5 --seeds 1-3 --workers 2 --out".split(),
            str(out),
            "--",
            "--wandb-entity",
            "a b",
            "--wandb-project-name",
            "x$y|z*",
        ],
        capture_output=True,
        text=True,
        env=fake_env(fake, records, OMP_NUM_THREADS="8"),
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    recs = read_records(records)
    starts = [r for r in recs if r["event"] == "start"]
    assert len(starts) == 6
    for r in starts:
        assert r["omp"] == "1" and r["cwd"] == str(out)
        assert r["argv"][-4:] == ["--wandb-entity", "a b", "--wandb-project-name", "x$y|z*"]
    # at most --workers at once, and that many do run together
    events = sorted((r["time"], +1 if r["event"] == "start" else -1) for r in recs)
    running = np.cumsum([e for _, e in events])
    assert running.max() == 2


def test_a_retry_removes_only_its_own_partial_folder(tmp_path, fake_python):
    fake, records = fake_python
    out = tmp_path / "sweep"
    others = ["Hopper-v5__ppo__10__5", "Hopper-v5__ppo_plus__1__5", "Hopper-v5__ppo__11__5", "Walker2d-v5__ppo__1__5"]
    for name in ["Hopper-v5__ppo__1__5", *others]:  # the first is an interrupted attempt of the run below
        (out / "runs" / name).mkdir(parents=True)
    res = subprocess.run(
        [BENCH, "--algos", "ppo", "--envs", "Hopper-v5", "--seeds", "1", "--out", str(out)],
        capture_output=True,
        text=True,
        env=fake_env(fake, records),
        timeout=120,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    names = run_folders(out)
    assert "Hopper-v5__ppo__1__5" not in names  # the partial attempt is gone ...
    assert len([n for n in names if n.startswith("Hopper-v5__ppo__1__")]) == 1  # ... replaced by the new run
    assert set(others) <= set(names)  # and no other run's folder was touched


def test_ctrl_c_stops_every_run_of_the_sweep(tmp_path, fake_python):
    fake, records = fake_python
    proc = subprocess.Popen(
        [BENCH, *"--algos ppo --envs Hopper-v5 --seeds 1-4 --workers 2 --out".split(), str(tmp_path / "sweep")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=fake_env(fake, records, FAKE_SLEEP="60"),
        start_new_session=True,
        # bash cannot trap a signal ignored when it starts, as it is where pytest runs in the background
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 60
    while len(read_records(records)) < 2:
        assert time.monotonic() < deadline and proc.poll() is None, "the runs never started"
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole foreground group
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err
    for r in read_records(records):
        with pytest.raises(ProcessLookupError):
            os.kill(r["pid"], 0)
    assert len(read_records(records)) == 2  # no run started after the interrupt, none finished
    assert not list((tmp_path / "sweep" / "logs").glob("*/*.done"))


def test_a_killed_sweep_resumes_where_it_stopped(tmp_path):
    """Kill the sweep while its second run trains; the rerun skips the first and redoes the second, whose partial
    run folder is replaced, so each run keeps exactly one folder."""
    long_ppo = ["--algo-args", "ppo=--total-timesteps 2000000"]  # after the sweep's budget, so it wins
    args = [
        "--algos",
        "trpo ppo",
        *"--envs InvertedPendulum-v5 --seeds 97 --workers 1 --total-timesteps 256 --out".split(),
        str(tmp_path),
    ]
    tail = ["--", "--num-steps", "128", "--eval-every", "128", "--eval-episodes", "1"]
    proc = subprocess.Popen(
        [BENCH, *args, *long_ppo, *tail],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHON=PY),
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    while not list((tmp_path / "runs").glob("*__ppo__97__*")):  # the second run has built its envs
        assert time.monotonic() < deadline and proc.poll() is None, "the second run never started"
        time.sleep(0.2)
    time.sleep(1.0)
    partial = [n for n in run_folders(tmp_path) if "__ppo__" in n]
    second = bench(*args, *tail)  # the same folder while the sweep runs: refused, nothing touched
    assert second.returncode == 2 and second.stderr.startswith("error: another benchmark.sh is running in")
    assert [n for n in run_folders(tmp_path) if "__ppo__" in n] == partial
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143
    assert "interrupted" in err
    assert not (tmp_path / "logs" / "ppo" / "InvertedPendulum-v5__97.done").exists()
    # no training process outlives the sweep
    assert (
        subprocess.run(
            ["pgrep", "-f", "ppo_continuous.py --exp-name ppo --env-id InvertedPendulum-v5 --seed 97"],
            capture_output=True,
        ).returncode
        == 1
    )
    time.sleep(1.1)  # the rerun's folder gets a later timestamp
    trpo_before = [n for n in run_folders(tmp_path) if "__trpo__" in n]
    res = bench(*args, *tail)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 runs to do (1 already done)" in res.stdout
    folders = run_folders(tmp_path)
    assert [n for n in folders if "__trpo__" in n] == trpo_before
    ppo_now = [n for n in folders if "__ppo__" in n]
    assert len(partial) == 1 and len(ppo_now) == 1 and ppo_now != partial


@pytest.mark.parametrize(
    "args, message",
    [
        (["--algos", "dqn"], "error: unknown algorithm 'dqn'"),
        (["--preset", "atari"], "error: unknown --preset 'atari'"),
        (["--algos", "ppo", "--seeds", "five"], "error: --seeds takes"),
        (["--algos", "ppo", "--seeds", "5-1"], "error: --seeds range '5-1' is empty"),
        (["--algos", "ppo", "--workers", "0"], "error: --workers must be a positive integer"),
        (["--algos", "ppo", "--total-timesteps", "1e6"], "error: --total-timesteps must be a positive integer"),
        (["--algos", "ppo", "--gae-lambda", "0.7"], "error: unknown option '--gae-lambda' (script flags go after --"),
        (["--preset", "buffer", "--algos", "sac"], "error: --preset buffer has no configuration of --algos 'sac'"),
        (["--algo-args", "ppo"], "error: --algo-args takes ALGO=FLAGS"),
        (["--algos", "ppo", "--seeds", "1-2,2"], "error: ppo Hopper-v5 seed 2 is given twice"),
        (["--algos", "ppo", "--seeds", "1 01"], "error: ppo Hopper-v5 seed 1 is given twice"),
        (["--algos", "ppo", "--algo-args", "=x", "--seeds", "1"], "error: unknown algorithm '' in --algo-args"),
        (
            ["--algos", "ppo", "--algo-args", "sac=--tau 0.1", "--algo-args", "dqn=--x 1"],
            "error: unknown algorithm 'dqn'",
        ),
        (["--algos", "ppo", "--", "--seed", "7"], "error: --seed is set by the sweep"),
        (["--algos", "ppo", "--algo-args", "ppo=--exp-name=x"], "error: --exp-name is set by the sweep"),
        (["--algos", "ppo", "--", "--env-id", "Ant-v5"], "error: --env-id is set by the sweep"),
        ([], "error: give --preset NAME or --algos"),
    ],
)
def test_bad_input_gives_one_error_line(tmp_path, args, message):
    res = bench("--dry-run", "--out", str(tmp_path), *args)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and res.stderr.startswith(message), res.stderr


def test_a_missing_interpreter_is_one_error_line(tmp_path):
    res = bench("--algos", "ppo", "--out", str(tmp_path), python=str(tmp_path / "nope"))
    assert res.returncode == 2 and res.stderr == f"error: PYTHON '{tmp_path / 'nope'}' is not an executable\n"
    assert not (tmp_path / "logs").exists()


def test_seeds_are_read_as_decimal_integers(tmp_path):
    lines = commands("--algos", "ppo", "--seeds", "08-10,011", "--out", str(tmp_path))
    assert [ln.split("--seed ")[1].split()[0] for ln in lines] == ["8", "9", "10", "11"]
