"""What MKL_CBWR costs: the PPO+ critic step and the SAC update with MKL's conditional numerical reproducibility
unset, AUTO and AUTO,STRICT, side by side, at one thread.

MKL reads MKL_CBWR once, when torch loads it, so each setting runs in its own child process. The children run in
turn, one setting after the other, for --rounds rounds (A B C A B C ...), so a drift of the machine's load falls on
all three alike. Each child builds the script's own networks (ppo_plus_continuous.build, sac_continuous.build) on
Ant-v5's shapes (105-D observations, 8-D actions), warms up, then times --steps steps and prints the median ms.

    python benchmarks/mkl_cbwr.py --rounds 5 --steps 200
"""

import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = {"unset": None, "AUTO": "AUTO", "AUTO,STRICT": "AUTO,STRICT"}
OBS_DIM, ACT_DIM = 105, 8  # Ant-v5


@dataclass
class BenchArgs:
    rounds: int = 5
    """child processes per setting, run in turn with the other settings'"""
    steps: int = 200
    """timed steps per child, after 20 untimed ones"""


def child(steps: int) -> dict:
    """Runs in a child process: the median ms of a PPO+ critic step and of a SAC update (actor step included)."""
    import gymnasium as gym
    import numpy as np
    import torch
    import torch.nn.functional as F

    sys.path.insert(0, str(ROOT))
    import ppo_plus_continuous as ppo_plus
    import sac_continuous as sac

    torch.set_num_threads(1)
    torch.manual_seed(1)
    box = gym.spaces.Box(-np.ones(ACT_DIM, np.float32), np.ones(ACT_DIM, np.float32))
    out = {}

    args = ppo_plus.Args()
    agent = ppo_plus.build(args, OBS_DIM, box, "cpu")
    buffer = ppo_plus.ReplayBuffer(args.buffer_size, OBS_DIM, ACT_DIM, "cpu")
    n = args.buffer_size
    buffer.add(torch.randn(n, OBS_DIM), torch.rand(n, ACT_DIM) * 2 - 1, torch.randn(n), torch.randn(n, OBS_DIM),
               (torch.rand(n) < 0.01).float())  # fmt: skip
    alpha = agent.log_alpha.detach().exp()

    def critic_step():
        idx = torch.randint(n, (args.minibatch_size,))
        obs_b, act_b, rew_b, next_obs_b, term_b = buffer.get(idx)
        targets = ppo_plus.critic_targets(
            agent.critics, agent.actor, next_obs_b, rew_b, term_b, args.gamma, alpha, False
        )
        loss = F.mse_loss(agent.critics(obs_b, act_b), targets, reduction="none").mean(1).sum()
        agent.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        agent.critic_optimizer.step()

    sargs = sac.Args()
    sagent = sac.build(sargs, OBS_DIM, box, "cpu")
    b = sargs.batch_size
    batch = (torch.randn(b, OBS_DIM), torch.rand(b, ACT_DIM) * 2 - 1, torch.randn(b), torch.randn(b, OBS_DIM),
             torch.zeros(b))  # fmt: skip

    def sac_update():
        sac.update(sagent, batch, update_policy=True, update_target=True, args=sargs)

    for name, fn in (("ppo_plus_critic_step", critic_step), ("sac_update", sac_update)):
        times = []
        for i in range(20 + steps):
            start = time.perf_counter()
            fn()
            if i >= 20:
                times.append(time.perf_counter() - start)
        out[name] = 1000 * statistics.median(times)
    return out


def main(argv=None):
    if argv is None and len(sys.argv) == 3 and sys.argv[1] == "--child":
        print(json.dumps(child(int(sys.argv[2]))))
        return
    args = tyro.cli(BenchArgs, args=argv)
    results = {name: [] for name in SETTINGS}
    for r in range(args.rounds):
        for name, value in SETTINGS.items():
            env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
            env["OMP_NUM_THREADS"] = "1"
            if value is not None:
                env["MKL_CBWR"] = value
            cmd = [sys.executable, __file__, "--child", str(args.steps)]
            res = json.loads(subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout)
            results[name].append(res)
            print(f"round {r + 1} {name:12s} " + " ".join(f"{k}={v:.3f} ms" for k, v in res.items()), flush=True)
    print("\nmedian over rounds (ms), and the ratio to unset")
    for key in ("ppo_plus_critic_step", "sac_update"):
        ms = {name: statistics.median(r[key] for r in runs) for name, runs in results.items()}
        print(f"{key:22s} " + "  ".join(f"{name} {t:.3f} ({t / ms['unset']:.3f}x)" for name, t in ms.items()))


if __name__ == "__main__":
    main()
