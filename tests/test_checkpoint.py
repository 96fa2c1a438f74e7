"""Checkpoints and --resume, the same for the four scripts: a run stopped by SIGTERM, SIGINT or SIGKILL and resumed
logs what the uninterrupted run logs, every evaluation once, from as many real env transitions; a kill never tears
a checkpoint; bad resumes and files that carry code are one error line."""

import glob
import importlib
import inspect
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import PY, ROOT, read_scalars

# each script's tiny Hopper-v5 run: 1000 env steps, an evaluation every 200, a checkpoint every 400
SCRIPTS = {
    "ppo_plus_continuous": "--num-steps 200 --minibatch-size 50 --buffer-size 400 --update-epochs 2 "
    "--num-action-samples 2 --hidden-size 64",
    "ppo_continuous": "--num-steps 200 --num-minibatches 4 --update-epochs 2",
    "trpo_continuous": "--num-steps 200 --minibatch-size 50 --vf-epochs 2 --hidden-size 16",
    "sac_continuous": "--learning-starts 100 --batch-size 32 --hidden-size 32 --log-every 50",
}
COMMON = "--env-id Hopper-v5 --total-timesteps 1000 --eval-every 200 --eval-episodes 1 --checkpoint-every 400 "
COMMON += "--no-progress-bar --no-cuda --seed 3"
BUDGET, EVAL_STEPS = 1000, [200, 400, 600, 800, 1000]
ENV = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")


def flags(name: str) -> list:
    return [*COMMON.split(), *SCRIPTS[name].split()]


def start(name: str, cwd, *extra) -> subprocess.Popen:
    cmd = [PY, str(ROOT / f"{name}.py"), *flags(name), *extra]
    return subprocess.Popen(cmd, cwd=cwd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_dir_of(cwd) -> str:
    (run_dir,) = glob.glob(f"{cwd}/runs/*")
    return run_dir


def wait_for_checkpoint(proc: subprocess.Popen, cwd, timeout=120) -> str:
    deadline = time.time() + timeout
    while not glob.glob(f"{cwd}/runs/*/checkpoint.pt"):
        assert proc.poll() is None, f"the run ended before its first checkpoint: {proc.communicate()}"
        assert time.time() < deadline, "no checkpoint in time"
        time.sleep(0.05)
    return run_dir_of(cwd)


def learning_scalars(run_dir) -> dict:
    """Every logged scalar but wall-clock ones."""
    return {k: v for k, v in read_scalars(run_dir).items() if not k.startswith(("time/", "charts/SPS"))}


_reference = {}


def reference(name: str, tmp_path_factory) -> dict:
    """The uninterrupted run's scalars (one run per script, shared by the tests here)."""
    if name not in _reference:
        cwd = tmp_path_factory.mktemp(f"ref-{name}")
        proc = start(name, cwd)
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        assert not glob.glob(f"{cwd}/runs/*/checkpoint.pt"), "a complete run leaves no checkpoint"
        _reference[name] = learning_scalars(run_dir_of(cwd))
    return _reference[name]


def count_env_steps(monkeypatch) -> dict:
    """Counts the real transitions of the training envs (SyncVectorEnv.step, one per env)."""
    counted = {"steps": 0}
    step = gym.vector.SyncVectorEnv.step

    def counting(self, actions):
        counted["steps"] += self.num_envs
        return step(self, actions)

    monkeypatch.setattr(gym.vector.SyncVectorEnv, "step", counting)
    return counted


def resume_in_process(name: str, run_dir: str, monkeypatch) -> int:
    """main(["--resume", run_dir]) here, in the run's folder; -> the env steps the resumed run took."""
    module = importlib.import_module(name)
    counted = count_env_steps(monkeypatch)
    monkeypatch.chdir(os.path.dirname(os.path.dirname(run_dir)))
    out = module.main(["--resume", run_dir])
    assert out.run_dir == run_dir
    if "wandb" in sys.modules:
        sys.modules["wandb"].teardown()
    return counted["steps"]


def assert_same_as_uninterrupted(run_dir: str, expected: dict):
    got = learning_scalars(run_dir)
    assert sorted(got) == sorted(expected)
    assert [step for step, _ in got["eval/episodic_return"]] == EVAL_STEPS  # each evaluation once
    for tag in expected:
        assert got[tag] == expected[tag], tag
    assert not os.path.exists(f"{run_dir}/checkpoint.pt")


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_run_stopped_by_sigterm_and_resumed_logs_what_the_uninterrupted_run_logs(
    name, tmp_path, tmp_path_factory, monkeypatch
):
    expected = reference(name, tmp_path_factory)
    proc = start(name, tmp_path)
    run_dir = wait_for_checkpoint(proc, tmp_path)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("stopped by SIGTERM at step ")]
    stopped_at = int(line.split("at step ")[1].split(":")[0])
    assert line.endswith(f"go on with --resume {run_dir.removeprefix(f'{tmp_path}/')}")
    assert 400 <= stopped_at < BUDGET
    saved = torch.load(f"{run_dir}/checkpoint.pt", weights_only=True)
    assert saved["global_step"] == stopped_at and saved["script"] == f"{name}.py"

    steps = resume_in_process(name, run_dir, monkeypatch)
    assert steps == BUDGET - stopped_at  # as many real transitions in all as the uninterrupted run
    assert_same_as_uninterrupted(run_dir, expected)


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_run_killed_with_sigkill_resumes_from_its_last_checkpoint(name, tmp_path, tmp_path_factory, monkeypatch):
    expected = reference(name, tmp_path_factory)
    proc = start(name, tmp_path)
    for line in proc.stdout:  # killed as it logs step 600: past the checkpoint at 400, before the end
        if line.startswith("global_step=600 "):
            proc.kill()
            break
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    run_dir = run_dir_of(tmp_path)
    saved_step = torch.load(f"{run_dir}/checkpoint.pt", weights_only=True)["global_step"]

    steps = resume_in_process(name, run_dir, monkeypatch)
    assert steps == BUDGET - saved_step
    assert_same_as_uninterrupted(run_dir, expected)


def test_sigint_checkpoints_and_exits_130(tmp_path):
    proc = start("ppo_plus_continuous", tmp_path)
    run_dir = wait_for_checkpoint(proc, tmp_path)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130
    assert "Traceback" not in err and "stopped by SIGINT at step " in err
    assert torch.load(f"{run_dir}/checkpoint.pt", weights_only=True)["global_step"] >= 400


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_tracked_run_goes_on_in_its_own_wandb_run(name, tmp_path, monkeypatch):
    proc = start(name, tmp_path, "--track")  # offline: WANDB_MODE is set in conftest
    run_dir = wait_for_checkpoint(proc, tmp_path)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=120)
    assert proc.returncode == 143
    wandb_id = torch.load(f"{run_dir}/checkpoint.pt", weights_only=True)["wandb_id"]
    resume_in_process(name, run_dir, monkeypatch)
    folders = glob.glob(f"{tmp_path}/wandb/offline-run-*")  # offline-run-<date>_<time>-<id>, one per start
    assert wandb_id and folders and {f.rsplit("-", 1)[1] for f in folders} == {wandb_id}


# ---- bad resumes: one error line each
_stopped = {}


def stopped_run(name: str, tmp_path_factory) -> str:
    """The folder of a run of `name` stopped by SIGTERM after its first checkpoint (one per script)."""
    if name not in _stopped:
        cwd = tmp_path_factory.mktemp(f"stopped-{name}")
        proc = start(name, cwd)
        _stopped[name] = wait_for_checkpoint(proc, cwd)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=120)
        assert proc.returncode == 143
    return _stopped[name]


def one_error_line(name: str, *argv, cwd=None) -> str:
    out = subprocess.run(
        [PY, str(ROOT / f"{name}.py"), *argv], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120
    )
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.stderr
    return lines[0]


@pytest.mark.parametrize("name", SCRIPTS)
def test_bad_resumes_are_one_error_line(name, tmp_path, tmp_path_factory):
    run_dir = stopped_run(name, tmp_path_factory)
    other = "ppo_plus_continuous" if name != "ppo_plus_continuous" else "sac_continuous"
    line = one_error_line(name, "--resume", stopped_run(other, tmp_path_factory))
    assert f"not a checkpoint of {name}.py (it is of {other}.py)" in line
    changed = "--gamma" if name != "sac_continuous" else "--tau"
    line = one_error_line(name, "--resume", run_dir, changed, "0.5")
    assert f"{changed} 0.5 (the run's: " in line
    line = one_error_line(name, "--resume", run_dir, "--seed", "4")
    assert "--seed 4 (the run's: 3)" in line
    data = open(f"{run_dir}/checkpoint.pt", "rb").read()
    (tmp_path / "torn.pt").write_bytes(data[: len(data) // 2])
    assert "cannot load --resume" in one_error_line(name, "--resume", str(tmp_path / "torn.pt"))
    assert "cannot load --resume" in one_error_line(name, "--resume", str(tmp_path / "nowhere"))
    # the flags that do not touch the run's mathematics may change: here a copy of the run goes on and completes
    run_dir = shutil.copytree(run_dir, tmp_path / "runs" / os.path.basename(run_dir))
    ok = subprocess.run(
        [PY, str(ROOT / f"{name}.py"), "--resume", str(run_dir), *flags(name), "--checkpoint-every", "0"],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ok.returncode == 0, ok.stderr
    assert [step for step, _ in read_scalars(run_dir)["eval/episodic_return"]] == EVAL_STEPS


class Payload:
    """A pickle that runs code when it is loaded without weights_only."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_file_that_carries_code_is_refused_and_its_code_never_runs(name, tmp_path):
    marker = tmp_path / "the-code-ran"
    evil = tmp_path / "evil.pt"
    torch.save({"script": f"{name}.py", "args": {}, "actor": Payload(marker)}, evil)
    for flag in ("--resume", "--eval-checkpoint"):
        line = one_error_line(name, flag, str(evil), "--no-cuda")
        assert f"refusing {flag} " in line and "GLOBAL posix.system" in line
    assert not marker.exists()
    os.system(f"{PY} -c 'import torch; torch.load(\"{evil}\", weights_only=False)'")
    assert marker.exists()  # the payload is real: an unsafe load runs it


# ---- the pieces
WRITER = """
import os, torch
{source}
for i in range(1, 1_000_000):
    save_atomic({{"i": i, "x": torch.full((2_000_000,), float(i))}}, {path!r})  # 8 MB
    print(i, flush=True)
"""


def test_a_checkpoint_killed_at_random_moments_is_always_a_whole_one(tmp_path):
    import ppo_plus_continuous as pp

    path = str(tmp_path / "checkpoint.pt")
    writer = WRITER.format(source=inspect.getsource(pp.save_atomic), path=path)  # the script's own function
    rng = random.Random(0)
    seen = set()
    for _ in range(20):
        proc = subprocess.Popen([PY, "-c", writer], stdout=subprocess.PIPE, text=True, env=ENV)
        written = [int(proc.stdout.readline())]  # at least one whole file exists from here on
        time.sleep(rng.uniform(0.0, 0.3))
        proc.kill()
        written += [int(line) for line in proc.stdout.read().split()]
        proc.wait()
        saved = torch.load(path, weights_only=True)
        assert saved["i"] in written or saved["i"] == written[-1] + 1  # written, its print cut off by the kill
        assert torch.equal(saved["x"], torch.full((2_000_000,), float(saved["i"])))
        seen.add(saved["i"] - written[0])
    assert len(seen) > 1  # the kills did land at different moments


BANNER = "# ============ run plumbing, the same text in every script: nothing below this line touches the algorithm"


def test_the_run_plumbing_is_the_same_text_in_the_four_scripts_from_its_banner_to_the_end():
    """Everything from the banner on (checkpoints, resume, signals, logging, the Run object) is one text, copied
    into each script: a change to one copy that is not made to all fails here."""
    tails = {}
    for name in SCRIPTS:
        source = (ROOT / f"{name}.py").read_text()
        assert source.count(BANNER) == 1, name
        head, tail = source.split(BANNER)
        tails[name] = tail
        assert "class Run" in tail and "def train(" in head and "def main(" in head, name
        assert head.index("def train(") < head.index("def main("), name  # train() and main() come before it
    assert len(set(tails.values())) == 1, {name: len(tail) for name, tail in tails.items()}


def test_a_resumed_writer_is_read_after_the_stopped_runs_file(tmp_path):
    """Tensorboard reads a folder's event files in name order: <second made>.<host>.<pid>. A stopped run whose
    file was made this same second by a larger pid would otherwise be read after the resumed run's."""
    import ppo_plus_continuous as pp

    stopped = pp.SummaryWriter(str(tmp_path))
    for step in (1, 2, 3):
        stopped.add_scalar("x", step, step)
    stopped.close()
    (name,) = os.listdir(tmp_path)
    parts = name.split(".")
    parts[5] = "99999999"  # the pid
    os.rename(tmp_path / name, tmp_path / ".".join(parts))
    resumed = pp.resumable_writer(str(tmp_path), 1)  # the checkpoint at step 1
    for step in (2, 3):
        resumed.add_scalar("x", 10 * step, step)
    resumed.close()
    assert read_scalars(tmp_path)["x"] == [(1, 1.0), (2, 20.0), (3, 30.0)]


ENVS = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5", "Swimmer-v5", "Reacher-v5"]


def rollout(env, actions):
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        episode = info.get("episode", {})  # its "t" is wall time
        out.append((obs.tobytes(), reward, terminated, truncated, episode.get("r"), episode.get("l")))
        if terminated or truncated:
            env.reset()
    return out


@pytest.mark.parametrize("env_id", ENVS)
def test_a_restored_mujoco_env_steps_exactly_as_the_original(env_id, monkeypatch):
    """Across an episode's truncation at 1000 steps: the TimeLimit and episode counters, the RNG of the reset
    that follows, and Ant's and Humanoid's velocities from the previous step's kinematics are all restored."""
    import ppo_plus_continuous as pp

    rng = np.random.default_rng(0)
    original = pp.make_env(env_id)
    original.reset(seed=1)
    low, high = original.action_space.low, original.action_space.high
    actions = [low + (high - low) * rng.random(low.shape) for _ in range(1100)]
    for a in actions[:950]:
        if any(original.step(a)[2:4]):
            original.reset()
    state = pp.env_state(original)
    expected = rollout(original, actions[950:])

    restored = pp.make_env(env_id)
    restored.reset(seed=2)
    assert pp.set_env_state(restored, state)
    assert rollout(restored, actions[950:]) == expected

    if env_id in ("Ant-v5", "Humanoid-v5"):  # without the derived arrays the first reward differs
        monkeypatch.setattr(pp, "MUJOCO_DERIVED", ())
        bare = pp.make_env(env_id)
        bare.reset(seed=2)
        pp.set_env_state(bare, state)
        assert rollout(bare, actions[950:951])[0][1] != expected[0][1]


def test_a_dm_control_env_is_reset_on_resume(capsys):
    import ppo_plus_continuous as pp

    envs = pp.make_vector_env("dm_control/cartpole-swingup-v0", 1)
    obs, _ = envs.reset(seed=1)
    for _ in range(5):
        obs, *_ = envs.step(envs.action_space.sample())
    state = pp.vector_env_state(envs, obs)
    fresh = pp.make_vector_env("dm_control/cartpole-swingup-v0", 1)
    fresh.reset(seed=2)
    restart = pp.set_vector_env_state(fresh, state)
    assert "episodes in progress are dropped" in capsys.readouterr().out
    assert restart.shape == obs.shape and not np.array_equal(restart, obs)
    assert fresh.envs[0].episode_lengths == 0  # the dropped episode's steps are not counted


MKL_PROBE = """
import builtins, os, sys
seen = []
real_import = builtins.__import__
def probe(name, *args, **kwargs):
    if name.split(".")[0] == "torch" and "torch" not in sys.modules and not seen:
        seen.append(os.environ.get("MKL_CBWR"))
    return real_import(name, *args, **kwargs)
builtins.__import__ = probe
sys.path.insert(0, sys.argv[1])
__import__(sys.argv[2])
print(seen[0], os.environ["MKL_CBWR"])
"""


@pytest.mark.parametrize("name", [*SCRIPTS, "lqr_gradient_study"])
def test_each_script_sets_mkl_cbwr_before_torch_loads_mkl_and_a_users_setting_wins(name):
    """MKL reads MKL_CBWR once, as torch loads it: the scripts' exact resume and same-seed runs rest on AUTO being in
    effect then (without it, on an AMD EPYC, a resumed TRPO run logged another KL in the 8th digit)."""
    env = {k: v for k, v in ENV.items() if k != "MKL_CBWR"}
    out = subprocess.run([PY, "-c", MKL_PROBE, str(ROOT), name], env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["AUTO", "AUTO"], out.stderr
    out = subprocess.run(
        [PY, "-c", MKL_PROBE, str(ROOT), name], env=dict(env, MKL_CBWR="COMPATIBLE"), capture_output=True, text=True
    )
    assert out.stdout.split() == ["COMPATIBLE", "COMPATIBLE"], out.stderr
