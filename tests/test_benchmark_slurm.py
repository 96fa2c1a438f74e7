"""benchmark.sh --slurm: the job array it writes and submits, its tasks run as local runs are, resubmissions, the
queue check, bad input (with stand-ins for sbatch, squeue and scontrol); then a real one-node Slurm running a tiny
sweep."""

import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BENCH, PY, ROOT, bench, checkout_code, commands, fake_env, read_records, read_scalars

ENV = "InvertedPendulum-v5"


def sweep_of(algos):
    return ["--algos", algos, "--envs", ENV, "--seeds", "1-2", "--total-timesteps", "300"]


FOUR = sweep_of("ppo sac")


def without_slurm_settings(env: dict) -> dict:
    """env less Slurm's variables, such as a job's SLURM_ARRAY_TASK_ID or a user's SBATCH_PARTITION."""
    return {k: v for k, v in env.items() if not k.startswith(("SLURM_", "SBATCH_", "SLURMD_"))}


def fake_tool(bin_dir: Path, name: str, body: str) -> None:
    (bin_dir / name).write_text("#!/bin/sh\n" + body)
    (bin_dir / name).chmod(0o755)


@pytest.fixture
def slurm_stand_ins(tmp_path):
    """(environment, sbatch's records file) for benchmark.sh with stand-ins first on PATH, in the folder the
    environment's FAKE_BIN names: sbatch (records its arguments and a copy of the script, warns, prints a job id;
    or fails with FAKE_SBATCH_FAIL), squeue (records its arguments in squeue-calls, prints FAKE_SQUEUE) and
    scontrol (prints FAKE_SCONTROL)."""
    bin_dir, calls = tmp_path / "bin", tmp_path / "sbatch-calls"
    bin_dir.mkdir()
    fake_tool(
        bin_dir,
        "sbatch",
        f"""
if [ -n "$FAKE_SBATCH_FAIL" ]; then echo "sbatch: error: $FAKE_SBATCH_FAIL" >&2; exit 1; fi
echo "$@" >> {calls}; for a in "$@"; do last="$a"; done; cp "$last" {calls}.script
echo "sbatch: warning: a warning" >&2; echo "4242;cluster"
""",
    )
    fake_tool(bin_dir, "squeue", f'echo "$@" >> {bin_dir}/squeue-calls; printf "%b" "$FAKE_SQUEUE"\n')
    fake_tool(bin_dir, "scontrol", 'printf "%b" "$FAKE_SCONTROL"\n')
    env = dict(
        without_slurm_settings(os.environ), PATH=f"{bin_dir}:{os.environ['PATH']}", PYTHON=PY, FAKE_BIN=str(bin_dir)
    )
    return env, calls


def submission(out: Path, job=None) -> Path:
    """The submission folder under out/slurm: the only one, or the one of Slurm job `job`."""
    folders = [
        f
        for f in (out / "slurm").iterdir()
        if job is None or (f / "job_id").is_file() and (f / "job_id").read_text() == f"{job}\n"
    ]
    (folder,) = folders
    return folder


def manifest_commands(folder: Path):
    return [ln.split("|", 4)[4] for ln in (folder / "manifest").read_text().splitlines()]


def sbatch_lines(folder: Path):
    return [ln for ln in (folder / "array.sbatch").read_text().splitlines() if ln.startswith("#SBATCH")]


def test_dry_run_writes_the_array_script_and_its_manifest_and_submits_nothing(tmp_path, slurm_stand_ins):
    env, calls = slurm_stand_ins
    out = tmp_path / "sweep"
    res = bench(
        *FOUR,
        "--out",
        str(out),
        "--slurm",
        "--dry-run",
        "--partition",
        "cpu,long",
        "--cpus-per-task",
        "2",
        "--time",
        "1-12:00:00",
        "--mem",
        "4G",
        "--gpus",
        "a100:1",
        "--workers",
        "3",
        "--signal-lead",
        "600",
        "--sbatch-args",
        "--account=rrg-me --qos=normal",
        "--",
        "--eval-episodes",
        "1",
        env=env,
    )
    assert res.returncode == 0, res.stderr
    folder = submission(out)
    assert re.fullmatch(r"\d{8}-\d{6}", folder.name)
    assert not calls.exists()  # nothing submitted
    options = [
        "--job-name=benchmark-sweep",
        "--array=1-4%3",
        f"--output={folder}/task-%A_%a.out",
        f"--chdir={out}",
        "--export=ALL",
        "--cpus-per-task=2",
        "--signal=B:USR1@600",
        "--requeue",
        "--open-mode=append",
        "--partition=cpu,long",
        "--time=1-12:00:00",
        "--mem=4G",
        "--gpus=a100:1",
        "--account=rrg-me",
        "--qos=normal",
    ]
    assert sbatch_lines(folder) == [f"#SBATCH {o}" for o in options]
    # the sbatch command to submit it by hand carries the options too (over a user's SBATCH_* variables)
    wrote, hand = res.stdout.splitlines()
    assert wrote == f"benchmark.sh: wrote a job array of 4 runs (0 already done) of {out}: {folder}/array.sbatch"
    assert hand.startswith("submit it with: ")
    assert shlex.split(hand.removeprefix("submit it with: ")) == ["sbatch", *options, f"{folder}/array.sbatch"]
    script = (folder / "array.sbatch").read_text()
    assert script.splitlines()[-1] == (
        f"exec {BENCH} --slurm-task {out} {folder}/manifest "
        '"${SLURM_ARRAY_TASK_ID:?submit this job array with sbatch}"'
    )
    assert "# benchmark.sh --algos ppo\\ sac --envs InvertedPendulum-v5" in script  # the command that wrote it
    # line i of the manifest is run i of the sweep, the very command a local sweep runs
    lines = (folder / "manifest").read_text().splitlines()
    assert [ln.split("|")[:4] for ln in lines] == [[a, a, ENV, s] for a in ("ppo", "sac") for s in ("1", "2")]
    assert manifest_commands(folder) == commands(*FOUR, "--out", str(tmp_path / "x"), "--", "--eval-episodes", "1")


def test_submits_the_array_with_sbatch_and_prints_the_job_id(tmp_path, slurm_stand_ins):
    env, calls = slurm_stand_ins
    out = tmp_path / "sweep"
    res = bench(*FOUR, "--out", str(out), "--slurm", env=env)
    assert res.returncode == 0, res.stderr
    folder = submission(out)
    # the script's options on the command line too, where they win over a user's SBATCH_* variables
    assert calls.read_text().split() == [
        "--parsable",
        *(ln.split()[1] for ln in sbatch_lines(folder)),
        f"{folder}/array.sbatch",
    ]
    assert Path(f"{calls}.script").read_text() == (folder / "array.sbatch").read_text()
    assert (
        res.stdout.splitlines()[0] == f"benchmark.sh: submitted Slurm job array 4242: 4 runs (0 already done) of {out}"
    )
    assert f"plot_results.py {out}" in res.stdout
    assert res.stderr == "sbatch: warning: a warning\n"  # sbatch's messages are shown
    assert (folder / "job_id").read_text() == "4242\n"
    assert sorted(p.name for p in folder.iterdir()) == ["array.sbatch", "job_id", "manifest"]
    # no --workers: no limit on the tasks at once; one CPU per task by default
    assert sbatch_lines(folder)[1:9] == [
        "#SBATCH --array=1-4",
        f"#SBATCH --output={folder}/task-%A_%a.out",
        f"#SBATCH --chdir={out}",
        "#SBATCH --export=ALL",
        "#SBATCH --cpus-per-task=1",
        # --signal-lead's default: USR1 to the batch shell 300 s before the limit, and a requeueable task
        "#SBATCH --signal=B:USR1@300",
        "#SBATCH --requeue",
        "#SBATCH --open-mode=append",
    ]


def array_task(folder: Path, index, fake, records, **extra):
    """Runs the array script as Slurm starts task `index` of job 77 on node7 with 3 CPUs."""
    env = dict(
        without_slurm_settings(fake_env(fake, records)),
        SLURM_ARRAY_JOB_ID="77",
        SLURM_CPUS_PER_TASK="3",
        SLURMD_NODENAME="node7",
        **extra,
    )
    if index is not None:
        env["SLURM_ARRAY_TASK_ID"] = str(index)
    return subprocess.run(
        ["bash", str(folder / "array.sbatch")], capture_output=True, text=True, env=env, cwd="/", timeout=60
    )


def test_an_array_task_runs_its_manifest_line_as_a_local_sweep_runs_it(tmp_path, fake_python):
    fake, records = fake_python
    out = tmp_path / "sweep"
    assert (
        bench(
            *FOUR, "--out", str(out), "--slurm", "--dry-run", "--cpus-per-task", "3", env=fake_env(fake, records)
        ).returncode
        == 0
    )
    folder = submission(out)
    cmd = manifest_commands(folder)[2]  # sac, seed 1
    res = array_task(folder, 3, fake, records)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[0] == f"[3/4] start sac {ENV} seed 1"  # Slurm's output: task-3.out
    [start] = [r for r in read_records(records) if r["event"] == "start"]
    assert start["omp"] == "3" and start["cwd"] == str(out)  # threads from the task's CPUs, started in the sweep
    assert " ".join([str(fake), *start["argv"]]) == cmd
    logs = out / "logs" / "sac"
    assert (logs / f"{ENV}__1.done").read_text() == cmd + "\n"
    assert (logs / f"{ENV}__1.log").read_text().splitlines()[
        0
    ] == f"# in {out} on node7, Slurm job 77_3 with OMP_NUM_THREADS=3, code {checkout_code()}: {cmd}"
    [run] = (out / "runs").iterdir()
    assert run.name.startswith(f"{ENV}__sac__1__")
    # the same task again (requeued, or the script submitted again by hand) leaves the finished run alone
    res = array_task(folder, 3, fake, records)
    assert res.returncode == 0 and res.stdout == f"[3] sac {ENV} seed 1 is already done\n"
    assert len(read_records(records)) == 2 and list((out / "runs").iterdir()) == [run]
    # a failing run: Slurm sees its exit status, the sweep its .failed marker
    res = array_task(folder, 4, fake, records, FAKE_EXIT="5")
    assert res.returncode == 5 and (logs / f"{ENV}__2.failed").read_text() == "5\n"
    assert not (logs / f"{ENV}__2.done").exists()
    # the script outside Slurm
    res = array_task(folder, None, fake, records)
    assert res.returncode != 0 and "submit this job array with sbatch" in res.stderr


def test_a_second_copy_of_a_running_task_leaves_it_alone(tmp_path, fake_python):
    """The same array submitted twice: task 1 of the second copy starts while the first copy's runs."""
    fake, records = fake_python
    out = tmp_path / "sweep"
    assert bench(*FOUR, "--out", str(out), "--slurm", "--dry-run", env=fake_env(fake, records)).returncode == 0
    folder = submission(out)
    env = dict(without_slurm_settings(fake_env(fake, records, FAKE_SLEEP="3")), SLURM_ARRAY_TASK_ID="1")
    first = subprocess.Popen(["bash", str(folder / "array.sbatch")], stdout=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 60
    while not read_records(records):
        assert time.monotonic() < deadline and first.poll() is None, "the first copy never started"
        time.sleep(0.1)
    [run] = (out / "runs").iterdir()
    second = array_task(folder, 1, fake, records)
    assert second.returncode == 75 and second.stdout == f"[1/4] ppo {ENV} seed 1 is running elsewhere: left alone\n"
    assert first.wait(timeout=60) == 0
    assert list((out / "runs").iterdir()) == [run]  # the first copy's folder was not deleted under it
    assert (out / "logs" / "ppo" / f"{ENV}__1.done").exists() and len(read_records(records)) == 2


def test_a_resubmission_holds_only_the_runs_not_done(tmp_path, fake_python, slurm_stand_ins):
    fake, records = fake_python
    env, calls = slurm_stand_ins
    env = dict(env, PYTHON=str(fake), FAKE_RECORD=str(records))  # stand-ins for sbatch and for python
    out = tmp_path / "sweep"
    assert bench(*FOUR, "--out", str(out), "--slurm", env=env).returncode == 0
    first = submission(out)
    all_runs = (first / "manifest").read_text().splitlines()
    assert array_task(first, 1, fake, records).returncode == 0
    assert array_task(first, 4, fake, records, FAKE_EXIT="1").returncode == 1  # failed
    # task 2 is cut off by its time limit: Slurm TERMs the whole task, and its run checkpoints and stops (no .done)
    cut = subprocess.Popen(
        ["bash", str(first / "array.sbatch")],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        env=dict(without_slurm_settings(env), SLURM_ARRAY_TASK_ID="2", FAKE_SLEEP="60"),
    )
    deadline = time.monotonic() + 60
    while len(read_records(records)) < 5:  # the two runs before wrote start and end, this one its start
        assert time.monotonic() < deadline and cut.poll() is None, "task 2 never started"
        time.sleep(0.1)
    os.killpg(cut.pid, signal.SIGTERM)
    assert cut.wait(timeout=30) == 143
    [partial] = (out / "runs").glob(f"{ENV}__ppo__2__*")
    assert (partial / "checkpoint.pt").exists() and not (out / "logs" / "ppo" / f"{ENV}__2.done").exists()
    # and task 3 never ran
    res = bench(*FOUR, "--out", str(out), "--slurm", env=env)
    assert res.returncode == 0, res.stderr
    assert "3 runs (1 already done)" in res.stdout
    [second] = [f for f in (out / "slurm").iterdir() if f != first]
    assert (second / "manifest").read_text().splitlines() == all_runs[1:]
    assert "#SBATCH --array=1-3" in sbatch_lines(second)
    before = len(read_records(records))
    for i in (1, 2, 3):
        assert array_task(second, i, fake, records).returncode == 0
    # the cut run went on from its checkpoint in its own folder; the failed one (no checkpoint) started afresh
    assert list((out / "runs").glob(f"{ENV}__ppo__2__*")) == [partial] and not (partial / "checkpoint.pt").exists()
    again = [r["argv"] for r in read_records(records)[before:] if r["event"] == "start"]
    assert again[0] == [*manifest_commands(second)[0].split()[1:], "--resume", f"runs/{partial.name}"]
    assert "--resume" not in again[1] + again[2]
    assert len(list((out / "runs").glob(f"{ENV}__sac__2__*"))) == 1
    res = bench(*FOUR, "--out", str(out), "--slurm", env=env)
    assert res.returncode == 0 and res.stdout.startswith(
        f"benchmark.sh: nothing to submit: all 4 runs in {out} are done"
    )
    assert len(list((out / "slurm").iterdir())) == 2 and len(calls.read_text().splitlines()) == 2
    # and the local sweep agrees: nothing to do
    assert "0 runs to do (4 already done)" in bench(*FOUR, "--out", str(out), env=env).stdout


def test_the_time_limits_signal_checkpoints_the_run_and_the_task_requeues_itself(tmp_path, fake_python):
    """--signal-lead's USR1, which Slurm sends to the batch shell alone: the task passes it on to its run as TERM, the
    run checkpoints and stops, and the task calls `scontrol requeue <job>_<task>`; the requeued task resumes the run
    from its checkpoint. A TERM (scancel, or the limit itself) stops the run the same way but requeues nothing."""
    fake, records = fake_python
    out, bin_dir = tmp_path / "sweep", tmp_path / "bin"
    bin_dir.mkdir()
    fake_tool(bin_dir, "scontrol", f'echo "$@" >> {bin_dir}/scontrol-calls; echo "$SLURM_RESTART_COUNT"\n')
    assert bench(*FOUR, "--out", str(out), "--slurm", "--dry-run", env=fake_env(fake, records)).returncode == 0
    folder = submission(out)
    log = out / "logs" / "sac" / f"{ENV}__1.log"

    def start_task(sleep):
        env = dict(
            without_slurm_settings(fake_env(fake, records, FAKE_SLEEP=sleep)),
            PATH=f"{bin_dir}:{os.environ['PATH']}",
            SLURM_ARRAY_JOB_ID="77",
            SLURM_ARRAY_TASK_ID="3",
        )
        task = subprocess.Popen(
            ["bash", str(folder / "array.sbatch")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        n = len(read_records(records))
        deadline = time.monotonic() + 60
        while len(read_records(records)) <= n:  # the run has started (so the task's traps are set)
            assert time.monotonic() < deadline and task.poll() is None, "the task's run never started"
            time.sleep(0.1)
        return task

    task = start_task("60")
    os.kill(task.pid, signal.SIGUSR1)  # B:USR1 signals the batch shell only, which the array script exec'd into
    stdout, stderr = task.communicate(timeout=30)
    assert task.returncode == 143, stdout + stderr
    [stopped] = [r for r in read_records(records) if r["event"] == "stopped"]
    assert stopped["signal"] == signal.SIGTERM
    assert (bin_dir / "scontrol-calls").read_text() == "requeue 77_3\n"
    note = (
        "the time limit is near (--signal-lead): requeued as Slurm job 77_3, which resumes the run from its checkpoint"
    )
    assert f"[3/4] {note}" in stdout and log.read_text().splitlines()[-1] == f"# {note}"
    [run] = (out / "runs").iterdir()
    assert (run / "checkpoint.pt").exists() and not log.with_suffix(".done").exists()
    # the requeued task: the same script again, resuming; this time stopped by a TERM (scancel): no requeue
    task = start_task("60")
    os.kill(task.pid, signal.SIGTERM)
    stdout, _ = task.communicate(timeout=30)
    assert task.returncode == 143 and "requeue" not in stdout
    assert (bin_dir / "scontrol-calls").read_text() == "requeue 77_3\n"
    resumed = [r for r in read_records(records) if r["event"] == "start"][1]
    assert resumed["argv"][-2:] == ["--resume", f"runs/{run.name}"]
    assert stdout.startswith(f"[3/4] resume sac {ENV} seed 1 from runs/{run.name}/checkpoint.pt\n")
    # and a third start finishes the run in its folder
    res = array_task(folder, 3, fake, records)
    assert res.returncode == 0 and log.with_suffix(".done").exists() and list((out / "runs").iterdir()) == [run]
    assert not (run / "checkpoint.pt").exists()
    assert log.read_text().count("# resuming ") == 2


def test_runs_still_queued_in_an_array_of_the_folder_are_not_started_again(tmp_path, slurm_stand_ins):
    env, calls = slurm_stand_ins
    out, link = tmp_path / "sweep", tmp_path / "link"
    link.symlink_to(out)
    assert bench(*sweep_of("sac"), "--out", str(out), "--slurm", "--dry-run", env=env).returncode == 0
    queued = f"{link}/slurm/{submission(out).name}/array.sbatch"
    # squeue lists the sac array (submitted through a symlink to the folder) once per running task, another
    # folder's array, and an interactive job (no script: "bash")
    env["FAKE_SQUEUE"] = f"17|/elsewhere/slurm/x/array.sbatch\\n9|bash\\n4242|{queued}\\n4242|{queued}\\n"
    message = (
        f"error: sac {ENV} seed 1 is still in the queue, in Slurm job 4242 ({queued}): "
        "wait for it (squeue -j 4242) or cancel it (scancel 4242)\n"
    )
    for extra in (["--slurm"], ["--slurm", "--dry-run"], []):  # a resubmission, and a local sweep, of those runs
        res = bench(*FOUR, "--out", str(out), *extra, env=env)
        assert res.returncode == 2 and res.stderr == message
    assert not calls.exists() and not (out / "logs").exists() and len(list((out / "slurm").iterdir())) == 1
    # all the user's queued and running jobs, whatever SQUEUE_* variables would filter
    user = subprocess.run(["id", "-un"], capture_output=True, text=True).stdout.strip()
    assert (
        Path(env["FAKE_BIN"], "squeue-calls").read_text().splitlines()[0] == f"-a -h -t PD,R,CG,CF,S -u {user} -o %F|%o"
    )
    # the folder's runs that no queued array holds go ahead: ppo's, while sac's are queued
    res = bench(*sweep_of("ppo"), "--out", str(out), "--slurm", env=env)
    assert res.returncode == 0 and "submitted Slurm job array 4242: 2 runs (0 already done)" in res.stdout
    # a squeue that fails warns and stops nothing
    fake_tool(Path(env["FAKE_BIN"]), "squeue", "echo 'squeue: error: Unable to contact slurm controller' >&2; exit 1\n")
    res = bench(*FOUR, "--out", str(out), "--slurm", "--dry-run", env=env)
    assert res.returncode == 0 and res.stderr == (
        "benchmark.sh: warning: squeue failed (squeue: error: Unable to "
        f"contact slurm controller), so runs of {out} still queued in Slurm "
        "cannot be left out\n"
    )


def test_a_sweep_larger_than_the_clusters_arrays_is_refused(tmp_path, slurm_stand_ins):
    env, calls = slurm_stand_ins
    env["FAKE_SCONTROL"] = "MaxArraySize            = 4\\nMaxJobCount             = 10000\\n"
    res = bench(*FOUR, "--out", str(tmp_path), "--slurm", env=env)
    assert res.returncode == 2 and res.stderr == (
        "error: 4 runs are more tasks than a job array takes here "
        "(MaxArraySize = 4): submit the sweep in parts into the same --out, "
        "e.g. one --envs at a time\n"
    )
    assert not calls.exists() and not (tmp_path / "slurm").exists()
    env["FAKE_SCONTROL"] = "MaxArraySize            = 5\\n"  # indices 1-4 are below 5
    assert bench(*FOUR, "--out", str(tmp_path), "--slurm", env=env).returncode == 0


def test_a_file_system_without_locks_only_warns(tmp_path, slurm_stand_ins):
    env, _ = slurm_stand_ins
    fake_tool(Path(env["FAKE_BIN"]), "flock", "echo 'flock: 9: Function not implemented' >&2; exit 1\n")
    res = bench(*FOUR, "--out", str(tmp_path), "--slurm", env=env)
    assert res.returncode == 0 and "submitted Slurm job array 4242" in res.stdout
    assert res.stderr.splitlines()[0] == (
        f"benchmark.sh: warning: flock does not work in {tmp_path} (a file system "
        "without locks?), so nothing stops a second sweep there at the same time"
    )


def test_sbatch_refusing_the_array_shows_its_message_and_leaves_no_submission(tmp_path, slurm_stand_ins):
    env, _ = slurm_stand_ins
    out = tmp_path / "sweep"
    res = bench(
        *FOUR,
        "--out",
        str(out),
        "--slurm",
        "--partition",
        "gpu",
        env=dict(env, FAKE_SBATCH_FAIL="invalid partition specified: gpu"),
    )
    assert res.returncode == 2
    assert res.stderr == (
        "sbatch: error: invalid partition specified: gpu\n"
        "error: sbatch did not submit the job array (its message is above)\n"
    )
    assert list((out / "slurm").iterdir()) == []


def test_without_sbatch_only_a_dry_run_works(tmp_path):
    """A PATH with every tool of this machine but Slurm's."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for d in os.environ["PATH"].split(os.pathsep):
        for f in Path(d).glob("*") if Path(d).is_dir() else []:
            if f.name not in ("sbatch", "squeue", "scontrol") and not (bin_dir / f.name).exists():
                (bin_dir / f.name).symlink_to(f)
    env = dict(os.environ, PATH=str(bin_dir), PYTHON=PY)
    res = bench(*FOUR, "--out", str(tmp_path / "sweep"), "--slurm", env=env)
    assert res.returncode == 2 and res.stderr == (
        "error: sbatch is not on PATH: --slurm submits with Slurm's sbatch "
        "(with --dry-run it only writes the job array)\n"
    )
    assert bench(*FOUR, "--out", str(tmp_path / "sweep"), "--slurm", "--dry-run", env=env).returncode == 0
    assert len((submission(tmp_path / "sweep") / "manifest").read_text().splitlines()) == 4


@pytest.mark.parametrize(
    "args, message",
    [
        (["--partition", "cpu"], "error: --partition is an option of the Slurm jobs: it needs --slurm"),
        (["--sbatch-args", "--account=x"], "error: --sbatch-args needs --slurm"),
        (["--slurm", "--time", "2 days"], "error: --time takes MM, HH:MM:SS or D-HH:MM:SS, not '2 days'"),
        (["--slurm", "--time", "12:00:00:00"], "error: --time takes MM, HH:MM:SS or D-HH:MM:SS"),
        (
            ["--slurm", "--mem", "4GB"],
            "error: --mem takes megabytes, or a number with K, M, G or T (0: all of a node's), not '4GB'",
        ),
        (["--slurm", "--cpus-per-task", "0"], "error: --cpus-per-task takes a positive integer, not '0'"),
        (["--slurm", "--gpus", "a100"], "error: --gpus takes a count, or TYPE:COUNT, not 'a100'"),
        (["--slurm", "--partition", "a b"], "error: --partition takes a partition name"),
        (["--slurm", "--workers", "0"], "error: --workers must be a positive integer"),
        (
            ["--slurm", "--sbatch-args", "--array=1-3"],
            "error: --sbatch-args cannot set --array (--array): --slurm sets",
        ),
        (["--slurm", "--sbatch-args", "--arr=1-3"], "error: --sbatch-args cannot set --arr (--array): --slurm sets"),
        (["--slurm", "--sbatch-args", "--chdir=/"], "error: --sbatch-args cannot set --chdir (--chdir): --slurm sets"),
        (
            ["--slurm", "--sbatch-args", "--signal=B:TERM@60"],
            "error: --sbatch-args cannot set --signal (--signal): --slurm sets it, as --signal-lead says",
        ),
        (["--signal-lead", "60"], "error: --signal-lead is an option of the Slurm jobs: it needs --slurm"),
        (["--slurm", "--signal-lead", "5m"], "error: --signal-lead takes whole seconds from 0 (no signal) to 65535"),
        (["--slurm", "--signal-lead", "65536"], "error: --signal-lead takes whole seconds from 0 (no signal) to 65535"),
        (
            ["--slurm", "--time", "5", "--signal-lead", "300"],
            "error: --signal-lead 300 is not shorter than --time 5 (300 s): each task would be stopped at once",
        ),
        (
            ["--slurm", "--time", "2:30", "--signal-lead", "150"],
            "error: --signal-lead 150 is not shorter than --time 2:30",
        ),
        (["--slurm", "--time", "1:00:00", "--signal-lead", "3600"], "error: --signal-lead 3600 is not shorter than"),
        (["--slurm", "--time", "0-1", "--signal-lead", "3600"], "error: --signal-lead 3600 is not shorter than"),
        (["--slurm", "--time", "0-0:30", "--signal-lead", "1800"], "error: --signal-lead 1800 is not shorter than"),
        (["--slurm", "--time", "0-0:0:9", "--signal-lead", "9"], "error: --signal-lead 9 is not shorter than"),
        (["--slurm", "--sbatch-args", "-o x.out"], "error: --sbatch-args takes long sbatch options of one word each"),
        (["--slurm", "--sbatch-args", "-Ha1-9"], "error: --sbatch-args takes long sbatch options of one word each"),
        (
            ["--slurm", "--sbatch-args", "--account rrg"],
            "error: --sbatch-args takes long sbatch options of one word each",
        ),
        (
            ["--slurm", "--sbatch-args", "--comment=a#b"],
            "error: --sbatch-args cannot hold % # \\ ' or \" (sbatch reads",
        ),
    ],
)
def test_bad_slurm_input_gives_one_error_line(tmp_path, args, message):
    res = bench("--dry-run", "--algos", "ppo", "--out", str(tmp_path / "sweep"), *args)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and res.stderr.startswith(message), res.stderr
    assert not (tmp_path / "sweep").exists()


@pytest.mark.parametrize(
    "time_limit, lead, line",
    [
        ("2:30", "149", "#SBATCH --signal=B:USR1@149"),
        ("08:00:00", "0300", "#SBATCH --signal=B:USR1@300"),
        ("0-0:0:10", "9", "#SBATCH --signal=B:USR1@9"),
        ("1-00:00:00", "65535", "#SBATCH --signal=B:USR1@65535"),
        ("UNLIMITED", "600", "#SBATCH --signal=B:USR1@600"),
        ("10", "0", None),  # no signal, no requeue
    ],
)
def test_the_signal_lead_goes_to_the_array_script(tmp_path, time_limit, lead, line):
    res = bench(*FOUR, "--out", str(tmp_path), "--slurm", "--dry-run", "--time", time_limit, "--signal-lead", lead)
    assert res.returncode == 0, res.stderr
    options = sbatch_lines(submission(tmp_path))
    if line is None:
        assert not [o for o in options if "--signal" in o or "requeue" in o or "open-mode" in o]
    else:
        assert options[6:9] == [line, "#SBATCH --requeue", "#SBATCH --open-mode=append"]


@pytest.mark.parametrize("name", ["my sweep", "sweep#1", "100%", "it's"])
def test_an_out_path_sbatch_would_misread_is_refused(tmp_path, name):
    res = bench("--dry-run", "--algos", "ppo", "--slurm", "--out", str(tmp_path / name))
    assert res.returncode == 2 and res.stderr == (
        "error: --slurm needs an --out path without spaces, % # \\ ' or \" "
        f"(sbatch reads them in its own way), not '{tmp_path / name}'\n"
    )
    assert list(tmp_path.iterdir()) == []  # and it was not created


@pytest.mark.parametrize(
    "args, message",
    [
        ([], "error: --slurm-task takes OUT MANIFEST INDEX"),
        (["out", "manifest", "0"], "error: --slurm-task takes OUT MANIFEST INDEX"),
        (["out", "/nonexistent/manifest", "3"], "error: no line 3 in the manifest '/nonexistent/manifest'"),
    ],
)
def test_a_bad_array_task_is_one_error_line(args, message):
    res = bench("--slurm-task", *args)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and res.stderr.startswith(message), res.stderr


# ---- a real Slurm: Debian's slurm-wlm, one node on localhost

SLURM_TOOLS = ["munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo", "scontrol", "scancel"]
SLURM_PACKAGES = ["slurmctld", "slurmd", "slurm-client", "munge"]  # as .ci/run installs them
SEARCH = os.pathsep.join([os.environ["PATH"], "/usr/sbin", "/sbin"])


def slurm_tool(name):
    return shutil.which(name, path=SEARCH)


def install_slurm_or_skip():
    missing = [t for t in SLURM_TOOLS if not slurm_tool(t)]
    if not missing:
        return
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        pytest.skip(
            f"Slurm is not installed (no {', '.join(missing)}) and installing it needs root and apt-get: "
            f"apt-get install {' '.join(SLURM_PACKAGES)}"
        )
    apt = ["apt-get", "install", "-y", "--no-install-recommends", *SLURM_PACKAGES]
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    if subprocess.run(apt, capture_output=True, env=env, timeout=900).returncode != 0:
        subprocess.run(["apt-get", "update"], capture_output=True, env=env, timeout=900)
        res = subprocess.run(apt, capture_output=True, text=True, env=env, timeout=900)
        if res.returncode != 0:
            pytest.skip(f"Slurm cannot be installed here: {' '.join(apt)} failed: {res.stderr.strip()[-300:]}")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# cred_expire (default 120 s) is also how long a requeued job waits before it may start again, and the scheduler
# passes (60 s and 30 s) when it starts then: the requeue test's wait, cut from about 2.5 minutes to about 12 s
SLURM_CONF = """ClusterName=benchmark-test
SlurmctldHost=localhost
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket={d}/munge/munge.sock,cred_expire=10
StateSaveLocation={d}/state
SlurmdSpoolDir={d}/spool
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmctldLogFile={d}/slurmctld.log
SlurmdLogFile={d}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
MinJobAge=600
SchedulerParameters=sched_interval=2,bf_interval=1
NodeName=localhost NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=1000 State=UNKNOWN
PartitionName=test Nodes=localhost Default=YES MaxTime=INFINITE State=UP
"""


def stop(pid_files):
    """TERM, then KILL after 15 s, each daemon of these pid files."""
    pids = [int(p.read_text()) for p in pid_files if p.exists()]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + 15
    for pid in pids:
        while time.monotonic() < deadline and Path(f"/proc/{pid}").exists():
            time.sleep(0.2)
        if Path(f"/proc/{pid}").exists():
            os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def slurm():
    """The environment in which Slurm's commands talk to a one-node cluster on localhost: munged, slurmctld and
    slurmd started here on free ports, with their own config and state in a fresh folder, and stopped afterwards.
    Installs Debian's packages first where they are missing and this is root."""
    install_slurm_or_skip()
    if os.geteuid() != 0:
        pytest.skip("starting a test Slurm (slurmd) needs root")
    # munged wants its socket's folder open to all, which pytest's temporary folders are not
    d = Path(tempfile.mkdtemp(prefix="benchmark-slurm-"))
    d.chmod(0o755)
    for sub, mode in (("munge", 0o755), ("munge-key", 0o700), ("state", 0o755), ("spool", 0o755)):
        (d / sub).mkdir(mode=mode)
    key = d / "munge-key" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o600)
    # the CPUs slurmd finds on this machine: more in slurm.conf would drain the node
    found = subprocess.run([slurm_tool("slurmd"), "-C"], capture_output=True, text=True).stdout
    cpus = int(re.search(r"\bCPUs=(\d+)", found).group(1))
    conf = d / "slurm.conf"
    conf.write_text(SLURM_CONF.format(d=d, ctld_port=free_port(), slurmd_port=free_port(), cpus=cpus))
    env = dict(without_slurm_settings(os.environ), SLURM_CONF=str(conf), PYTHON=PY)
    pid_files = [d / "slurmd.pid", d / "slurmctld.pid", d / "munge" / "munged.pid"]
    logs = [d / "munge" / "munged.log", d / "slurmctld.log", d / "slurmd.log"]

    def tails():
        return "\n".join(
            f"--- {log}:\n" + "\n".join(log.read_text().splitlines()[-15:]) for log in logs if log.exists()
        )

    try:
        for cmd in (
            [
                slurm_tool("munged"),
                f"--socket={d}/munge/munge.sock",
                f"--key-file={key}",
                f"--pid-file={pid_files[2]}",
                f"--log-file={logs[0]}",
                f"--seed-file={d}/munge/seed",
            ],
            [slurm_tool("slurmctld")],
            [slurm_tool("slurmd"), "-N", "localhost"],
        ):
            res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)
            assert res.returncode == 0, f"{cmd[0]} did not start: {res.stderr}\n{tails()}"
        deadline = time.monotonic() + 60
        while (
            subprocess.run(["sinfo", "-h", "-N", "-o", "%t"], capture_output=True, text=True, env=env).stdout.strip()
            != "idle"
        ):
            assert time.monotonic() < deadline, f"the test node never became idle\n{tails()}"
            time.sleep(0.5)
        yield env
    finally:
        stop(pid_files)
        shutil.rmtree(d, ignore_errors=True)


def wait_out_of_queue(job, env, timeout):
    """Polls squeue until job `job` has left the queue; cancels it and fails after timeout seconds."""
    deadline = time.monotonic() + timeout
    while subprocess.run(
        ["squeue", "-h", "-j", job, "-o", "%i"], capture_output=True, text=True, env=env
    ).stdout.strip():
        if time.monotonic() > deadline:
            subprocess.run(["scancel", job], env=env)
            pytest.fail(f"Slurm job {job} did not leave the queue within {timeout} s")
        time.sleep(0.5)


def wait_for_array(job, env, timeout=300):
    """Waits for array job `job` to finish, then returns {task: (state, exit code)} from scontrol, which keeps
    finished jobs for MinJobAge (600 s here; there is no accounting for sacct)."""
    wait_out_of_queue(job, env, timeout)
    shown = subprocess.run(["scontrol", "-o", "show", "job", job], capture_output=True, text=True, env=env).stdout
    fields = [dict(f.split("=", 1) for f in ln.split() if "=" in f) for ln in shown.splitlines()]
    return {int(f["ArrayTaskId"]): (f["JobState"], f["ExitCode"]) for f in fields}


def slurmctld_log(env, lines=40):
    """The last lines of the test cluster's slurmctld log (beside its slurm.conf), for a failure's message: why
    Slurm started, requeued or held a job."""
    log = Path(env["SLURM_CONF"]).parent / "slurmctld.log"
    return "--- slurmctld.log:\n" + "\n".join(log.read_text().splitlines()[-lines:]) if log.exists() else ""


def submit(env, *args):
    res = bench(*args, env=env, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    return re.match(r"benchmark.sh: submitted Slurm job array (\d+): ", res.stdout).group(1), res.stdout


@pytest.mark.slurm
def test_a_sweep_runs_as_a_job_array_on_a_real_slurm(slurm, tmp_path):
    out = tmp_path / "sweep"
    options = [
        *"--algos ppo_plus --seeds 1-2 --total-timesteps 400 --out".split(),
        str(out),
        *"--slurm --time 00:10:00 --mem 100 --workers 2".split(),
    ]
    flags = "-- --num-steps 200 --minibatch-size 100 --buffer-size 400 --eval-every 200 --eval-episodes 1".split()
    sweep = [*options, *flags]
    # an array held in the queue: the real squeue shows it, so its runs cannot be submitted again
    held, _ = submit(slurm, "--envs", ENV, *options, "--sbatch-args", "--hold", *flags)
    again = bench("--envs", ENV, *sweep, env=slurm)
    assert again.returncode == 2 and f"is still in the queue, in Slurm job {held} " in again.stderr, again.stderr
    subprocess.run(["scancel", held], env=slurm, check=True)
    wait_out_of_queue(held, slurm, timeout=60)
    assert not (out / "logs").exists()  # no task of it ran

    job, printed = submit(slurm, "--envs", ENV, *sweep)
    assert wait_for_array(job, slurm) == {1: ("COMPLETED", "0:0"), 2: ("COMPLETED", "0:0")}, printed
    folder = submission(out, job)
    for task, seed in ((1, 1), (2, 2)):
        [run] = (out / "runs").glob(f"{ENV}__ppo_plus__{seed}__*")
        scalars = read_scalars(run)
        assert [step for step, _ in scalars["eval/episodic_return"]] == [200, 400]
        assert {"charts/SPS", "losses/policy_loss"} <= set(scalars)
        base = out / "logs" / "ppo_plus" / f"{ENV}__{seed}"
        cmd = manifest_commands(folder)[task - 1]
        assert base.with_suffix(".done").read_text() == cmd + "\n"
        log = base.with_suffix(".log").read_text().splitlines()
        # the node as Slurm names it (slurm.conf's NodeName), which is not this machine's hostname
        code = checkout_code()
        assert log[0] == f"# in {out} on localhost, Slurm job {job}_{task} with OMP_NUM_THREADS=1, code {code}: {cmd}"
        assert [ln.split()[0] for ln in log if "eval/episodic_return=" in ln] == ["global_step=200", "global_step=400"]
        assert (
            (folder / f"task-{job}_{task}.out")
            .read_text()
            .splitlines()[-1]
            .startswith(f"[{task}/2] done  ppo_plus {ENV} seed {seed}")
        )
    # plot_results.py reads the cluster's sweep as a local one: the table holds the two final returns
    plotted = subprocess.run(
        [PY, str(ROOT / "plot_results.py"), str(out), "--bin-size", "200", "--resamples", "200"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert plotted.returncode == 0, plotted.stderr
    finals = [read_scalars(d)["eval/episodic_return"][-1][1] for d in sorted((out / "runs").iterdir())]
    assert (
        f"| ppo_plus | {np.mean(finals):.1f} ± {np.std(finals, ddof=1) / np.sqrt(2):.1f} (2) |"
        in (out / "sweep.md").read_text()
    )
    finished = sorted(p.name for p in (out / "runs").iterdir())
    # the same sweep with one more env: only its two runs go to Slurm, and they fail there (no such env)
    job2, printed = submit(slurm, "--envs", f"{ENV} NoSuchEnv-v5", *sweep)
    assert "2 runs (2 already done)" in printed
    assert wait_for_array(job2, slurm) == {1: ("FAILED", "1:0"), 2: ("FAILED", "1:0")}
    assert [ln.split("|")[2:4] for ln in (submission(out, job2) / "manifest").read_text().splitlines()] == [
        ["NoSuchEnv-v5", "1"],
        ["NoSuchEnv-v5", "2"],
    ]
    for seed in (1, 2):
        base = out / "logs" / "ppo_plus" / f"NoSuchEnv-v5__{seed}"
        assert base.with_suffix(".failed").read_text() == "1\n"
        assert base.with_suffix(".log").read_text().splitlines()[-1].startswith("error: ")
    assert sorted(p.name for p in (out / "runs").iterdir()) == finished  # the finished runs were not touched


@pytest.mark.slurm
def test_a_task_at_its_time_limit_checkpoints_is_requeued_and_resumes_on_a_real_slurm(slurm, tmp_path):
    """--time 1 (Slurm's least) with --signal-lead 10: Slurm sends USR1 20 to 50 s into each start (it checks every
    30 s), so a start trains for at most about 45 s, and this run (60 s of training on 2 idle cores here, longer
    under load) is cut at least once: it checkpoints, the task requeues itself, and the requeued task resumes it,
    until it finishes with .done, each step logged once. Slurm's Restarts also counts the requeues Slurm makes on
    its own: a start that never ran the script (CI saw Restarts=3 beside one requeue of the task's; with cred_expire
    at 10 s a loaded slurmd may refuse a requeued start), so the starts are counted from the log."""
    out, budget = tmp_path / "sweep", 30000
    flags = (
        "-- --num-steps 200 --minibatch-size 50 --buffer-size 400 --update-epochs 2 --num-action-samples 2 "
        "--hidden-size 64 --eval-every 5000 --eval-episodes 1 --checkpoint-every 200"
    ).split()
    options = ["--algos", "ppo_plus", "--envs", "Hopper-v5", "--seeds", "1", "--total-timesteps", str(budget)]
    job, printed = submit(slurm, *options, "--out", str(out), "--slurm", "--time", "1", "--signal-lead", "10", *flags)
    folder = submission(out, job)
    assert "#SBATCH --signal=B:USR1@10" in sbatch_lines(folder)
    assert wait_for_array(job, slurm, timeout=900) == {1: ("COMPLETED", "0:0")}, printed
    shown = subprocess.run(["scontrol", "-o", "show", "job", job], capture_output=True, text=True, env=slurm).stdout
    restarts = int(re.search(r"\bRestarts=(\d+)", shown).group(1))
    [run] = (out / "runs").iterdir()
    base = out / "logs" / "ppo_plus" / "Hopper-v5__1"
    assert base.with_suffix(".done").read_text() == manifest_commands(folder)[0] + "\n"
    assert not (run / "checkpoint.pt").exists()
    log = base.with_suffix(".log").read_text().splitlines()
    # each start but the last was stopped (by the signal, or by Slurm's own requeue) and each start but the first
    # resumed where the one before it stopped; the task requeued itself only right after its run had stopped
    stops = [int(ln.split()[5].rstrip(":")) for ln in log if ln.startswith("stopped by SIGTERM at step ")]
    note = f"# the time limit is near (--signal-lead): requeued as Slurm job {job}_1"
    requeued = [i for i, ln in enumerate(log) if ln.startswith(note)]
    resumes = [int(ln.split()[-1]) for ln in log if ln.startswith(f"resuming runs/{run.name} at step ")]
    assert requeued, "the run finished before the time limit's signal: give it a larger budget"
    assert all(log[i - 1].startswith("stopped by SIGTERM at step ") for i in requeued)
    assert len(requeued) <= len(stops) == len(resumes) <= restarts and stops == resumes, slurmctld_log(slurm)
    header = f"# resuming runs/{run.name} in {out} on localhost, Slurm job {job}_1 "
    assert sum(ln.startswith(header) for ln in log) == len(resumes)
    assert stops == sorted(stops) and 0 < stops[0] and stops[-1] < budget
    # the tensorboard events, as tensorboard reads them: each evaluation and each update's step exactly once
    scalars = read_scalars(run)
    assert [step for step, _ in scalars["eval/episodic_return"]] == list(range(5000, budget + 1, 5000))
    assert [step for step, _ in scalars["losses/policy_loss"]] == list(range(200, budget + 1, 200))
    task_out = (folder / f"task-{job}_1.out").read_text()  # appended to by every start
    assert task_out.count("resume ppo_plus Hopper-v5 seed 1 from") == len(resumes)
    assert task_out.splitlines()[-1].startswith("[1/1] done  ppo_plus Hopper-v5 seed 1")
