"""Same-seed check of a refactor: the ten short seeded runs of docs/notebook.md's same-seed checks, once with the
scripts of each of two checkouts, every scalar tag of the two runs compared value for value (`time/*` and
`charts/SPS*` left out, since they measure the machine). A rename or a move must leave every value equal.

    git worktree add /tmp/before <commit>          # the scripts before the change
    python benchmarks/same_seed_check.py --before /tmp/before            # --after defaults to this checkout

Prints one row per configuration (tags and values compared, the tags that differ with their largest difference)
and exits 1 if any value differs by more than --tolerance. Each run: one thread, `--no-progress-bar
--eval-episodes 2`, from its own temporary folder, with this interpreter."""

import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

# (name, script, flags): docs/notebook.md's "Loop refactor" table
CONFIGS = (
    ("PPO+", "ppo_plus_continuous.py", "--total-timesteps 10000 --eval-every 5000"),
    ("PPO+ fixed alpha", "ppo_plus_continuous.py", "--total-timesteps 5000 --alpha 0.2 --num-critics 1 --gae-lambda 0"),
    (
        "PPO+ no entropy",
        "ppo_plus_continuous.py",
        "--total-timesteps 5000 --no-entropy --no-off-policy-critic --min-target",
    ),
    ("PPO+ alpha 0", "ppo_plus_continuous.py", "--total-timesteps 5000 --alpha 0 --no-bounded-actions --no-layer-norm"),
    ("PPO", "ppo_continuous.py", "--total-timesteps 8192 --eval-every 4096"),
    ("PPO ours", "ppo_continuous.py", "--config ours --total-timesteps 5000 --update-epochs 2 --target-kl 0.01"),
    ("TRPO", "trpo_continuous.py", "--total-timesteps 4096 --eval-every 2048"),
    ("TRPO paper", "trpo_continuous.py", "--config paper --total-timesteps 10240 --eval-every 5120"),
    ("SAC", "sac_continuous.py", "--total-timesteps 2000 --learning-starts 500 --eval-every 1000"),
    ("SAC fixed alpha", "sac_continuous.py", "--total-timesteps 1500 --learning-starts 500 --alpha 0.1 --no-autotune"),
)


@dataclass
class Check:
    before: str
    """a folder holding the scripts before the change (e.g. a git worktree at the older commit)"""
    after: str = str(Path(__file__).resolve().parents[1])
    """a folder holding the scripts after the change (default: this checkout)"""
    only: Optional[str] = None
    """run only the configurations whose name contains this text"""
    tolerance: float = 0.0
    """the largest absolute difference still counted as equal"""


def scalars(run_root: Path) -> dict:
    """{tag: [(step, value), ...]} of the one run folder under run_root/runs, machine-time tags left out."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run_dir,) = (run_root / "runs").iterdir()
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    tags = [t for t in acc.Tags()["scalars"] if not (t.startswith("time/") or t.startswith("charts/SPS"))]
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in tags}


def run(checkout: str, script: str, flags: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), WANDB_MODE="offline")
        cmd = [
            sys.executable,
            str(Path(checkout) / script),
            *flags.split(),
            "--no-progress-bar",
            "--eval-episodes",
            "2",
        ]
        out = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"error: {' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
        return scalars(Path(tmp))


def compare(before: dict, after: dict) -> tuple:
    """(tags compared, values compared, {tag: largest |difference|} of the tags that differ; a tag present on one
    side only, or at other steps, counts as differing by inf)."""
    differing, values = {}, 0
    for tag in sorted(set(before) | set(after)):
        b, a = before.get(tag), after.get(tag)
        if b is None or a is None or [s for s, _ in b] != [s for s, _ in a]:
            differing[tag] = float("inf")
            continue
        values += len(b)
        diff = max((abs(x - y) for (_, x), (_, y) in zip(b, a)), default=0.0)
        if diff != 0.0:
            differing[tag] = diff
    return len(set(before) | set(after)), values, differing


def main() -> None:
    check = tyro.cli(Check)
    print("| run | flags | tags, values compared | differing |\n|---|---|---|---|")
    failed = False
    for name, script, flags in CONFIGS:
        if check.only and check.only not in name:
            continue
        tags, values, differing = compare(run(check.before, script, flags), run(check.after, script, flags))
        failed |= any(d > check.tolerance for d in differing.values())
        shown = ", ".join(f"`{t}` ≤ {d:.2g}" for t, d in differing.items()) or "none"
        print(f"| {name} | `{flags}` | {tags}, {values} | {shown} |", flush=True)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
