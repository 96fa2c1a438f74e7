"""benchmark.sh: the presets' command lines, a real tiny sweep, resuming, failures, bad input."""

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BENCH, PY, ROOT, bench, checkout_code, commands, fake_env, read_records, read_scalars

import ppo_continuous
import trpo_continuous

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
            5 * 5 * 10,
            {"ppo_plus", "ppo", "ppo-ours", "trpo", "sac"},
            line("sac_continuous.py", "sac", "Humanoid-v5", 10, 5000000),
        ),
        (
            "dog",
            5 * 4 * 10,
            {"ppo_plus", "ppo", "ppo-ours", "trpo", "sac"},
            line("trpo_continuous.py", "trpo", "dm_control/dog-run-v0", 3, 5000000, "--config", "paper"),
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
            "bounds",
            1 * 5 * 5,
            {"ppo"},
            line("ppo_continuous.py", "ppo", "Humanoid-v5", 5, 5000000),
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
    "ppo-ours": {"config": "ours", **ppo_continuous.CONFIGS["ours"], "num_minibatches": 5000 // 250},
    "trpo": {"config": "paper", **trpo_continuous.CONFIGS["paper"]},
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


@pytest.mark.parametrize("preset", ["mujoco", "ablations", "lambda", "buffer", "ppo-sensitivity", "bounds"])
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
    assert (
        len(seen) == {"mujoco": 5, "ablations": 8, "lambda": 8, "buffer": 5, "ppo-sensitivity": 5, "bounds": 1}[preset]
    )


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
        assert log.splitlines()[0] == f"# in {out} with OMP_NUM_THREADS=1, code {checkout_code()}: {done}"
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
    # the runs table names each run's commit, read from the first line benchmark.sh wrote in its log
    rows = [ln for ln in table[table.index("## Runs") :].splitlines() if ln.startswith(("| ppo |", "| trpo |"))]
    assert len(rows) == 4 and all(ln.endswith(f"| eager | {checkout_code()} |") for ln in rows), rows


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


def wait_for_records(records, proc, predicate, what, timeout=60):
    """Polls the stand-in's records until predicate(records) holds; fails if proc exits or timeout passes first."""
    deadline = time.monotonic() + timeout
    while not predicate(read_records(records)):
        assert time.monotonic() < deadline and proc.poll() is None, what
        time.sleep(0.1)


def starts(records):
    return [r for r in read_records(records) if r["event"] == "start"]


def assert_resumed_in_their_folders(out, records, before, stopped):
    """A later sweep resumed each of the stopped runs (config ppo, env Hopper-v5) in the folder it stopped in, with
    the same command plus --resume runs/<that folder>, and finished it; each log says so."""
    resumed = {r["argv"][-1]: r for r in starts(records)[before:] if "--resume" in r["argv"]}
    assert sorted(resumed) == sorted(f"runs/{d.name}" for d in stopped)
    for d in stopped:
        r = resumed[f"runs/{d.name}"]
        assert r["argv"][-2] == "--resume" and "--resume" not in r["argv"][:-2] and r["cwd"] == str(out)
        assert not (d / "checkpoint.pt").exists()  # the run completed, so it removed its checkpoint
        seed = d.name.split("__")[2]
        base = out / "logs" / "ppo" / f"Hopper-v5__{seed}"
        log = base.with_suffix(".log").read_text().splitlines()
        first, cmd = log[0], base.with_suffix(".done").read_text().strip()
        assert first.endswith(f": {cmd}") and "--resume" not in cmd  # .done holds the sweep's own command
        header = f"# resuming runs/{d.name} in {out} with OMP_NUM_THREADS=1, code {checkout_code()}: {cmd}"
        assert f"{header} --resume runs/{d.name}" in log
        assert any(ln.startswith(f"resuming runs/{d.name} at step ") for ln in log)
        assert not base.with_suffix(".stopped").exists()


def test_ctrl_c_lets_every_run_checkpoint_and_the_next_sweep_resumes_them(tmp_path, fake_python):
    fake, records = fake_python
    out = tmp_path / "sweep"
    args = [BENCH, *"--algos ppo --envs Hopper-v5 --seeds 1-4 --workers 2 --out".split(), str(out)]
    proc = subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=fake_env(fake, records, FAKE_SLEEP="60"),
        start_new_session=True,
        # bash cannot trap a signal ignored when it starts, as it is where pytest runs in the background
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    wait_for_records(records, proc, lambda recs: len(recs) >= 2, "the runs never started")
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole foreground group
    stdout, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err
    recs = read_records(records)
    for r in recs:
        with pytest.raises(ProcessLookupError):
            os.kill(r["pid"], 0)
    # no run started after the interrupt, none finished: each wrote its checkpoint and stopped (SIGINT: 130)
    assert [r["event"] for r in recs].count("start") == 2 and not [r for r in recs if r["event"] == "end"]
    assert sorted(r["signal"] for r in recs if r["event"] == "stopped") == [signal.SIGINT, signal.SIGINT]
    stopped = sorted((out / "runs").iterdir())
    assert len(stopped) == 2 and all((d / "checkpoint.pt").exists() for d in stopped)
    assert not list((out / "logs").glob("*/*.done"))
    assert sorted(p.read_text() for p in (out / "logs").glob("*/*.stopped")) == ["130\n", "130\n"]
    for d in stopped:
        assert f"stopped ppo Hopper-v5 seed {d.name.split('__')[2]} (exit 130) at its checkpoint" in stdout
    # the same command again: the two stopped runs go on from their checkpoints, the two others start
    res = subprocess.run(args, capture_output=True, text=True, env=fake_env(fake, records, FAKE_SLEEP="1"), timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "4 runs finished, 0 skipped (already done), 0 failed" in res.stdout
    assert_resumed_in_their_folders(out, records, 2, stopped)
    assert len(list((out / "runs").iterdir())) == 4 and len(list((out / "logs").glob("*/*.done"))) == 4


@pytest.mark.parametrize("run_seconds, trap_seconds", [(0.2, 0.5), (0.5, 0.0)])
def test_a_worker_records_its_runs_own_exit_status_when_a_signal_interrupts_its_wait(run_seconds, trap_seconds):
    """A trapped signal ends bash's `wait` early with 128 + its number. Where the run ends while the trap runs (a
    Ctrl-C reaches the run and its worker at once), the status must still be the run's own: CI once recorded a run
    that exited 130 as 143, the TERM its worker had been sent. Here the run exits 7 at run_seconds and USR1 comes
    at 0.1 s, its trap taking trap_seconds."""
    text = Path(BENCH).read_text()
    wait_run = text[text.index("wait_run() {") : text.index("\n}\n", text.index("wait_run() {")) + 3]
    script = f"""{wait_run}
trap 'TRAPPED=1; sleep {trap_seconds}' USR1
sh -c 'sleep {run_seconds}; exit 7' & run=$!
(sleep 0.1; kill -USR1 $$) &
wait_run "$run"; echo "status $?"
"""
    res = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=30)
    assert res.stdout == "status 7\n", res.stderr


def test_a_sweep_stopped_by_sigterm_resumes_the_runs_with_a_checkpoint_and_restarts_the_others(tmp_path, fake_python):
    """kill <pid> (TERM to benchmark.sh alone): it passes the signal on, and each run checkpoints and stops. The next
    sweep resumes a run whose folder holds a checkpoint, removing that run's older folders, and restarts in a fresh
    folder a run that stopped before its first checkpoint."""
    fake, records = fake_python
    out = tmp_path / "sweep"
    args = [BENCH, *"--algos ppo --envs Hopper-v5 --seeds 1-2 --workers 2 --out".split(), str(out)]
    proc = subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=fake_env(fake, records, FAKE_SLEEP="60")
    )
    wait_for_records(records, proc, lambda recs: len(recs) >= 2, "the runs never started")
    os.kill(proc.pid, signal.SIGTERM)
    stdout, err = proc.communicate(timeout=30)
    assert proc.returncode == 143 and "interrupted" in err, stdout + err
    assert sorted(r["signal"] for r in read_records(records) if r["event"] == "stopped") == [15, 15]
    seed1, seed2 = (next((out / "runs").glob(f"Hopper-v5__ppo__{s}__*")) for s in (1, 2))
    assert "stopped by SIGTERM at step" in (out / "logs" / "ppo" / "Hopper-v5__1.log").read_text()
    # seed 2 as if it had stopped before its first checkpoint; seed 1 with an older attempt's folder beside its own
    (seed2 / "checkpoint.pt").unlink()
    older = out / "runs" / "Hopper-v5__ppo__1__1"
    older.mkdir()
    res = subprocess.run(args, capture_output=True, text=True, env=fake_env(fake, records, FAKE_SLEEP="1"), timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"[1/2] resume ppo Hopper-v5 seed 1 from runs/{seed1.name}/checkpoint.pt" in res.stdout
    assert "[2/2] start ppo Hopper-v5 seed 2" in res.stdout
    assert_resumed_in_their_folders(out, records, 2, [seed1])
    [restart] = [r for r in starts(records)[2:] if "--resume" not in r["argv"]]
    assert restart["argv"][restart["argv"].index("--seed") + 1] == "2"
    names = run_folders(out)
    assert seed1.name in names and older.name not in names and seed2.name not in names and len(names) == 2
    log2 = (out / "logs" / "ppo" / "Hopper-v5__2.log").read_text()
    assert log2.startswith("# in ") and "resuming" not in log2  # a fresh log for a fresh start


def test_a_run_stopped_on_its_own_is_reported_apart_from_failures(tmp_path, fake_python):
    """A run sent SIGTERM by hand while the sweep goes on: listed as stopped, not failed, and its checkpoint kept."""
    fake, records = fake_python
    out = tmp_path / "sweep"
    proc = subprocess.Popen(
        [BENCH, *"--algos ppo --envs Hopper-v5 --seeds 1 --out".split(), str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=fake_env(fake, records, FAKE_SLEEP="60"),
    )
    wait_for_records(records, proc, lambda recs: len(recs) >= 1, "the run never started")
    os.kill(read_records(records)[0]["pid"], signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=30)
    assert proc.returncode == 1
    log = out / "logs" / "ppo" / "Hopper-v5__1.log"
    assert "0 runs finished, 0 skipped (already done), 0 failed, 1 stopped" in stdout
    assert f"  stopped: ppo Hopper-v5 seed 1 (exit 143): {log}" in stdout
    assert not (out / "logs" / "ppo" / "Hopper-v5__1.failed").exists()
    [run] = (out / "runs").iterdir()
    assert (run / "checkpoint.pt").exists()


def test_a_failed_run_with_a_periodic_checkpoint_is_resumed_on_the_retry(tmp_path, fake_python):
    fake, records = fake_python
    out = tmp_path / "sweep"
    args = [BENCH, *"--algos ppo --envs Hopper-v5 --seeds 1 --out".split(), str(out)]
    crash = fake_env(fake, records, FAKE_SLEEP="0.5", FAKE_CHECKPOINT_EVERY="0.2", FAKE_EXIT="3")
    res = subprocess.run(args, capture_output=True, text=True, env=crash, timeout=60)
    assert res.returncode == 1 and "FAILED ppo Hopper-v5 seed 1 (exit 3)" in res.stdout
    [run] = (out / "runs").iterdir()
    assert (run / "checkpoint.pt").exists()
    res = subprocess.run(args, capture_output=True, text=True, env=fake_env(fake, records), timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert_resumed_in_their_folders(out, records, 1, [run])
    assert not (out / "logs" / "ppo" / "Hopper-v5__1.failed").exists()


def test_a_killed_sweep_resumes_where_it_stopped(tmp_path):
    """Kill the sweep (TERM) while its second run, PPO+, trains: the run checkpoints and stops. The rerun skips the
    first run and resumes the second in its own folder, which ends with each evaluation step exactly once."""
    args = [
        "--algos",
        "trpo ppo_plus",
        *"--envs InvertedPendulum-v5 --seeds 97 --workers 1 --total-timesteps 4000 --out".split(),
        str(tmp_path),
        "--algo-args",
        "trpo=--total-timesteps 256 --num-steps 128",
        "--algo-args",
        "ppo_plus=--num-steps 200 --minibatch-size 50 --buffer-size 400 --update-epochs 2 --num-action-samples 2 "
        "--hidden-size 64 --checkpoint-every 200",
        *"-- --eval-every 400 --eval-episodes 1".split(),
    ]
    proc = subprocess.Popen(
        [BENCH, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHON=PY),
        start_new_session=True,
    )
    deadline = time.monotonic() + 120
    while not list((tmp_path / "runs").glob("*__ppo_plus__97__*/checkpoint.pt")):  # the second run has checkpointed
        assert time.monotonic() < deadline and proc.poll() is None, "the second run never wrote a checkpoint"
        time.sleep(0.2)
    [partial] = [n for n in run_folders(tmp_path) if "__ppo_plus__" in n]
    second = bench(*args)  # the same folder while the sweep runs: refused, nothing touched
    assert second.returncode == 2 and second.stderr.startswith("error: another benchmark.sh is running in")
    assert [n for n in run_folders(tmp_path) if "__ppo_plus__" in n] == [partial]
    os.kill(proc.pid, signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, out + err
    assert "interrupted" in err
    log = tmp_path / "logs" / "ppo_plus" / "InvertedPendulum-v5__97.log"
    assert not log.with_suffix(".done").exists() and log.with_suffix(".stopped").read_text() == "143\n"
    [stopped_at] = [int(ln.split()[5].rstrip(":")) for ln in log.read_text().splitlines() if "stopped by SIGTERM" in ln]
    assert 200 <= stopped_at < 4000 and (tmp_path / "runs" / partial / "checkpoint.pt").exists()
    # no training process outlives the sweep
    seed97 = "ppo_plus_continuous.py --exp-name ppo_plus --env-id InvertedPendulum-v5 --seed 97"
    assert subprocess.run(["pgrep", "-f", seed97], capture_output=True).returncode == 1
    trpo_before = [n for n in run_folders(tmp_path) if "__trpo__" in n]
    res = bench(*args)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 runs to do (1 already done)" in res.stdout
    assert [n for n in run_folders(tmp_path) if "__trpo__" in n] == trpo_before
    assert [n for n in run_folders(tmp_path) if "__ppo_plus__" in n] == [partial]  # the same folder, resumed
    text = log.read_text()
    assert f"resuming runs/{partial} at step {stopped_at}" in text
    assert [ln.split()[0] for ln in text.splitlines() if "eval/episodic_return=" in ln] == [
        f"global_step={s}" for s in range(400, 4001, 400)
    ]
    scalars = read_scalars(tmp_path / "runs" / partial)
    assert [s for s, _ in scalars["eval/episodic_return"]] == list(range(400, 4001, 400))
    assert [s for s, _ in scalars["losses/policy_loss"]] == list(range(200, 4001, 200))
    assert not (tmp_path / "runs" / partial / "checkpoint.pt").exists()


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
