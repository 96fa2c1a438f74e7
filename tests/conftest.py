import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = str(ROOT / "benchmark.sh")
PY = sys.executable
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["WANDB_MODE"] = "offline"
# one thread per test process: the runs here are tiny, and two OpenMP threads on a busy 2-core machine
# spin against each other (measured here: a 250x300x256 matmul went from 0.5 ms to 15 ms)
os.environ["OMP_NUM_THREADS"] = "1"
os.environ.setdefault("MKL_CBWR", "AUTO")  # as every script sets it, before torch loads MKL (the scripts say why)

import torch  # noqa: E402

torch.set_num_threads(1)


def checkout_code() -> str:
    """What benchmark.sh writes as `code` in its logs' header lines: this checkout's 7-digit commit, `+changes`
    where tracked files differ from it, `unknown` outside a git checkout."""
    git = ["git", "-C", str(ROOT)]
    sha = subprocess.run(git + ["rev-parse", "--short=7", "HEAD"], capture_output=True, text=True)
    if sha.returncode:
        return "unknown"
    same = subprocess.run(git + ["diff", "--quiet", "HEAD", "--"], capture_output=True).returncode == 0
    return sha.stdout.strip() + ("" if same else "+changes")


def read_scalars(run_dir) -> dict:
    """{tag: [(step, value), ...]} of every scalar in a tensorboard run folder."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "slurm: starts a one-node Slurm on localhost (installs Debian's slurm-wlm as root "
        "where it is missing); deselect with -m 'not slurm'",
    )


# ---- benchmark.sh, with the real interpreter or a stand-in
def bench(*args, timeout=300, python=PY, env=None):
    """benchmark.sh *args, with `python` as its interpreter unless env (the whole environment) is given."""
    env = dict(os.environ, PYTHON=python) if env is None else env
    return subprocess.run([BENCH, *args], capture_output=True, text=True, env=env, timeout=timeout)


def commands(*args):
    """The command lines `--dry-run` prints (comment lines dropped)."""
    out = bench("--dry-run", *args)
    assert out.returncode == 0, out.stderr
    return [line for line in out.stdout.splitlines() if not line.startswith("#")]


FAKE_PYTHON = """#!{python}
# stands in for the interpreter as the scripts behave: records how it was started, makes its run folder (or, with
# --resume FOLDER, goes on in that folder from its checkpoint.pt), "trains" for FAKE_SLEEP seconds in updates of
# 0.05 s, writing checkpoint.pt (the seconds trained) every FAKE_CHECKPOINT_EVERY seconds (0: never), and exits with
# FAKE_EXIT, removing its checkpoint when that is 0. SIGTERM or SIGINT: a checkpoint at the next update, then exit
# 143 or 130 with the scripts' message
import json, os, signal, sys, time
argv = sys.argv[1:]
val = lambda flag: argv[argv.index(flag) + 1]
record = lambda **kw: open(os.environ["FAKE_RECORD"], "a").write(json.dumps(dict(pid=os.getpid(), **kw)) + "\\n")
stop = []
def on_signal(signum, frame):  # the first signal is kept and later ones ignored, also while Python shuts down
    stop.append(signum)
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, signal.SIG_IGN)
for s in (signal.SIGTERM, signal.SIGINT):
    signal.signal(s, on_signal)
start, trained = time.time(), 0.0
record(event="start", argv=argv, omp=os.environ.get("OMP_NUM_THREADS"), cwd=os.getcwd(), time=start)
if "--resume" in argv:
    run_dir = val("--resume")
    try:
        trained = json.load(open(f"{{run_dir}}/checkpoint.pt"))["trained"]
    except (OSError, ValueError) as e:
        sys.exit(f"error: cannot --resume {{run_dir}}: {{e}}")
    print(f"resuming {{run_dir}} at step {{trained:.2f}}", flush=True)
else:
    env = val("--env-id").replace("/", "_")
    run_dir = f"runs/{{env}}__{{val('--exp-name')}}__{{val('--seed')}}__{{int(start * 1e6)}}"
    os.makedirs(run_dir)
ckpt = f"{{run_dir}}/checkpoint.pt"

def checkpoint():
    with open(f"{{ckpt}}.tmp", "w") as f:
        json.dump(dict(trained=trained, argv=argv), f)
    os.replace(f"{{ckpt}}.tmp", ckpt)

total, every = float(os.environ.get("FAKE_SLEEP", "0.4")), float(os.environ.get("FAKE_CHECKPOINT_EVERY", "0"))
while trained < total - 1e-9:
    time.sleep(min(0.05, total - trained))
    trained = min(total, trained + 0.05)
    if trained < total - 1e-9 and (stop or every and int(trained / every) > int((trained - 0.05) / every)):
        checkpoint()
    if stop and trained < total - 1e-9:
        record(event="stopped", signal=stop[0], trained=trained, time=time.time())
        name = signal.Signals(stop[0]).name
        print(f"stopped by {{name}} at step {{trained:.2f}}: go on with --resume {{run_dir}}", file=sys.stderr)
        sys.exit(128 + stop[0])
code = int(os.environ.get("FAKE_EXIT", "0"))
if code == 0 and os.path.exists(ckpt):
    os.remove(ckpt)
record(event="end", time=time.time())
sys.exit(code)
"""


@pytest.fixture
def fake_python(tmp_path):
    """(path of a stand-in interpreter, its records file): sweeps in seconds, with no training."""
    fake, records = tmp_path / "fake-python", tmp_path / "records.jsonl"
    fake.write_text(FAKE_PYTHON.format(python=PY))
    fake.chmod(0o755)
    return fake, records


def read_records(records):
    return [json.loads(ln) for ln in records.read_text().splitlines()] if records.exists() else []


def fake_env(fake, records, **extra):
    return dict(os.environ, PYTHON=str(fake), FAKE_RECORD=str(records), **extra)


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run in a fresh folder so `runs/`, `videos/` and `wandb/` land there."""
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    if "wandb" in sys.modules:  # wandb's process-wide state keeps the first run's folder: drop it between tests
        sys.modules["wandb"].teardown()


def gae_case():
    """A [T=12, N=2] rollout for GAE tests: env 0 terminates at t=3 and is truncated at t=7, env 1 is truncated at
    t=2 and terminates at t=9, and the rollout is cut after t=11. Returns r, v, v_next, term, trunc, gamma as NumPy;
    v_next[t] = v[t+1] inside an episode and an independent V(final or next observation) where the episode ends."""
    rng = np.random.default_rng(0)
    T, N, gamma = 12, 2, 0.99
    r, v, vn = (rng.normal(size=(T, N)) for _ in range(3))
    term, trunc = np.zeros((T, N)), np.zeros((T, N))
    term[3, 0], trunc[7, 0], trunc[2, 1], term[9, 1] = 1, 1, 1, 1
    cut = (term + trunc) > 0
    cut[-1] = True
    vn = np.where(cut, vn, np.roll(v, -1, axis=0))  # inside an episode s'_t is s_{t+1}
    return r, v, vn, term, trunc, gamma


def reference_gae(r, v, v_next, term, trunc, gamma, lam):
    """GAE as a per-env loop over the lambda-return in return form, G_t = r_t + gamma (1 - term_t)
    ((1 - lam) V(s'_t) + lam G_{t+1}), with G_{t+1} = V(s'_t) where the episode ends or the rollout is cut."""
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        G_next = None
        for t in reversed(range(T)):
            cut = term[t, n] or trunc[t, n] or t == T - 1
            tail = v_next[t, n] if cut else G_next
            G = r[t, n] + gamma * (1 - term[t, n]) * ((1 - lam) * v_next[t, n] + lam * tail)
            adv[t, n] = G - v[t, n]
            G_next = G
    return adv


def assert_same_seed_gives_identical_metrics(run, tmp_path, monkeypatch, *flags) -> None:
    """Two runs of run(*flags), each in a fresh folder, write identical scalars, timing scalars excepted."""
    runs = []
    for k in range(2):
        (tmp_path / str(k)).mkdir()
        monkeypatch.chdir(tmp_path / str(k))
        runs.append(read_scalars(tmp_path / str(k) / run(*flags).run_dir))

    def timing(tag):
        return tag.startswith("charts/SPS") or tag.startswith("time/")

    a, b = ({tag: v for tag, v in r.items() if not timing(tag)} for r in runs)
    assert a.keys() == b.keys() and len(a) > 10
    assert a == b


def scale_advantages(monkeypatch, module, name: str, sign: int) -> None:
    """Replaces module.name, a function with an `advantages` argument, by one that passes sign * advantages on: with
    sign -1 every policy step goes down its objective instead of up (a learning test's negative control); with +1 it
    is the unpatched call, number for number."""
    fn = getattr(module, name)
    signature = inspect.signature(fn)

    def scaled(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        bound.arguments["advantages"] = sign * bound.arguments["advantages"]
        return fn(*bound.args, **bound.kwargs)

    monkeypatch.setattr(module, name, scaled)


def assert_one_error_line(script: str, args, message: str) -> None:
    """`python script *args` exits non-zero with exactly one `error:` line, containing message, and no traceback."""
    proc = subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0], proc.stderr


def assert_one_video_per_evaluation(run, folder, *flags) -> None:
    """run("--capture-video", *flags) with two evaluations writes two non-empty mp4 files under folder/videos."""
    run("--capture-video", *flags)
    videos = list((folder / "videos").rglob("*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 1000 for v in videos)


def wandb_log_records(path):
    """The records of a wandb transaction log (`*.wandb`): a 7-byte header, then LevelDB's log format, 32 KiB
    blocks of chunks, each a 4-byte CRC, a 2-byte length, a type (1 whole record, 2 first, 3 middle, 4 last)."""
    from wandb.proto import wandb_internal_pb2

    data, pos, record = Path(path).read_bytes(), 7, b""
    assert data[:4] == b":W&B", f"{path} is not a wandb log"
    while pos + 7 <= len(data):
        if -pos % 32768 < 7:  # a block's tail too short for a chunk header is padding
            pos += -pos % 32768
            continue
        length, kind = int.from_bytes(data[pos + 4 : pos + 6], "little"), data[pos + 6]
        record += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            yield wandb_internal_pb2.Record.FromString(record)
            record = b""


def assert_wandb_logs_the_tensorboard_scalars(run, folder, *flags) -> None:
    """run("--track", *flags) writes one offline wandb run whose history keys include every tensorboard tag of the
    run, under the same name (charts/SPS, not {run_name}/charts/SPS)."""
    out = run("--track", *flags)
    # wandb.finish() asks wandb's service to close the run without waiting, and the log's last block is written
    # when it closes; teardown waits for the service to exit
    sys.modules["wandb"].teardown()
    (log,) = (folder / "wandb").glob("offline-run-*/*.wandb")
    history = [r.history for r in wandb_log_records(log) if r.WhichOneof("record_type") == "history"]
    keys = {item.key or "/".join(item.nested_key) for h in history for item in h.item}
    tags = set(read_scalars(out.run_dir))
    assert tags and tags <= keys, f"tensorboard tags missing from wandb: {sorted(tags - keys)[:5]}"


class Recorder(gym.Wrapper):
    """Logs every real env step as (obs, action, reward, next_obs, terminated, truncated)."""

    steps = []

    def reset(self, **kw):
        self.last_obs, info = self.env.reset(**kw)
        return self.last_obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        Recorder.steps.append((self.last_obs.copy(), np.array(action), reward, obs.copy(), terminated, truncated))
        self.last_obs = obs
        return obs, reward, terminated, truncated, info


@pytest.fixture
def record_env_steps(monkeypatch):
    """record_env_steps(script) makes every env of `script.make_env` a Recorder with a 6-step time limit (so that
    truncations and, with a random policy, terminations happen often) and returns the list the steps go to."""

    def install(script, max_episode_steps: int = 6):
        real_make, real_make_env = gym.make, script.make_env
        monkeypatch.setattr(
            gym, "make", lambda env_id, **kw: real_make(env_id, max_episode_steps=max_episode_steps, **kw)
        )
        monkeypatch.setattr(script, "make_env", lambda env_id, render_mode=None: Recorder(real_make_env(env_id)))
        Recorder.steps = []
        return Recorder.steps

    return install


def count_real_env_steps(steps, obs, actions, rewards, next_obs, terminations, dones=None, env_action=None):
    """Checks stored transitions (row k of each tensor) against the Recorder's steps: every row is a real env step
    (s, s') -- never a reset observation as s' -- with that env action (env_action(actions[k]) where the batch keeps
    a pre-clipping sample), reward, termination and done, and every env step was stored. Returns the counts of
    truncations and terminations among them, each at least 20 so that both cases were exercised."""
    recorded = {(o.tobytes(), n.tobytes()): (a, r, te, tr) for o, a, r, n, te, tr in steps}
    assert len(steps) == len(obs)  # the vector env took no step that was not stored
    truncations = terminated_steps = 0
    for k in range(len(obs)):
        key = (obs[k].numpy().tobytes(), next_obs[k].numpy().tobytes())
        assert key in recorded, "a stored transition is not a real env step (reset observation as s')"
        action, reward, terminated, truncated = recorded[key]
        assert np.allclose(np.asarray(actions[k] if env_action is None else env_action(actions[k])), action)
        assert rewards[k].item() == pytest.approx(reward) and terminations[k].item() == float(terminated)
        assert dones is None or dones[k].item() == float(terminated or truncated)
        truncations += truncated and not terminated
        terminated_steps += terminated
    assert truncations >= 20 and terminated_steps >= 20, (truncations, terminated_steps)
    return truncations, terminated_steps


def assert_out_of_bounds_scalars_are_the_rollouts(module, monkeypatch, start):
    """Fig. 2b's figures of a run started by start(), on a Box of [-1, 1]: each update's logged
    charts/out_of_bounds_{fraction, error} are those of its rollout's unclipped samples D["u"], computed here by hand
    (the share of components with |u| > 1, the mean of max(|u| - 1, 0) over all of them)."""
    rollouts, collect = [], module.collect_rollout

    def spy(*args, **kwargs):
        D, next_obs, episodes = collect(*args, **kwargs)
        rollouts.append(D["u"].numpy().copy())
        return D, next_obs, episodes

    monkeypatch.setattr(module, "collect_rollout", spy)
    scalars = read_scalars(start().run_dir)
    excess = [np.maximum(np.abs(u) - 1.0, 0.0) for u in rollouts]
    assert [v for _, v in scalars["charts/out_of_bounds_fraction"]] == pytest.approx([(e > 0).mean() for e in excess])
    assert [v for _, v in scalars["charts/out_of_bounds_error"]] == pytest.approx([e.mean() for e in excess])
    assert 0.1 < scalars["charts/out_of_bounds_fraction"][0][1] < 0.6  # N(~0, 1) samples: about 32 % leave [-1, 1]
