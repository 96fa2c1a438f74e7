"""Env-steps-per-second of SAC after the random warm-up: a plain, CleanRL-shaped loop against sac_continuous.py's.

(a) plain: CleanRL's sac_continuous_action.py update as written there -- separate qf1/qf2/qf1_target/qf2_target
    nn.Sequential critics, default Adam, a per-parameter Polyak loop, torch.distributions.Normal, acting with
    autograd on, a NumPy replay buffer converted to tensors per batch;
(b) fast: sac_continuous.build / update / env_step (batched twin critic, fused Adam, _foreach_lerp_ Polyak,
    inference-mode acting, preallocated torch buffer).
Both run the same mathematics (the stable tanh log-prob in both; tests/test_sac_continuous.py checks that one
update of each gives the same weights) with the same seed and hyperparameters, interleaved A B B A ... in one
process; each timed run starts from the same initial weights after its own --warmup-steps random steps.

    OMP_NUM_THREADS=2 python benchmarks/sac_speed.py --steps 1000 --threads 2 --repeats 3
"""

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

os.environ.setdefault("MKL_CBWR", "AUTO")  # as sac_continuous.py sets it, before torch loads MKL
import torch  # noqa: E402
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sac_continuous as sac  # noqa: E402


@dataclass
class BenchArgs:
    env_id: str = "Hopper-v5"
    """the environment to step"""
    steps: int = 1000
    """timed env steps (one gradient step each) per run, after the warm-up"""
    warmup_steps: int = 5000
    """random-action steps that fill the buffer before each timed run (--learning-starts)"""
    threads: int = 2
    """torch CPU threads for both variants"""
    repeats: int = 3
    """timed runs of each variant, interleaved"""
    seed: int = 1
    """seed of both variants"""


# ---------------------------------------------------------------- (a) the plain CleanRL-shaped update
def soft_q_network(obs_dim: int, act_dim: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1)
    )


class PlainActor(sac.Actor):
    """CleanRL's Actor.forward as written there (out-of-place ReLUs); the same parameters as sac.Actor."""

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = sac.LOG_STD_MIN + 0.5 * (sac.LOG_STD_MAX - sac.LOG_STD_MIN) * (log_std + 1)
        return mean, log_std


def plain_get_action(actor: PlainActor, obs: torch.Tensor):
    """CleanRL's Actor.get_action through torch.distributions (with the stable tanh term of both variants)."""
    mean, log_std = actor(obs)
    normal = torch.distributions.Normal(mean, log_std.exp())
    u = normal.rsample()
    log_prob = normal.log_prob(u) - 2.0 * (sac.LOG2 - u - F.softplus(-2.0 * u)) - torch.log(actor.action_scale)
    return actor.env_action(actor.squash(u)), log_prob.sum(1)


def plain_learner(obs_dim: int, action_space, args: sac.Args) -> SimpleNamespace:
    act_dim = int(np.prod(action_space.shape))
    qfs = [soft_q_network(obs_dim, act_dim, args.hidden_size) for _ in range(4)]
    qfs[2].load_state_dict(qfs[0].state_dict())
    qfs[3].load_state_dict(qfs[1].state_dict())
    actor = PlainActor(obs_dim, action_space, args.hidden_size)
    log_alpha = torch.zeros(1, requires_grad=True)
    return SimpleNamespace(
        actor=actor,
        qf1=qfs[0],
        qf2=qfs[1],
        qf1_target=qfs[2],
        qf2_target=qfs[3],
        log_alpha=log_alpha,
        alpha=log_alpha.exp().item(),
        target_entropy=-float(act_dim),
        q_optimizer=optim.Adam(list(qfs[0].parameters()) + list(qfs[1].parameters()), lr=args.q_lr),
        actor_optimizer=optim.Adam(list(actor.parameters()), lr=args.policy_lr),
        a_optimizer=optim.Adam([log_alpha], lr=args.q_lr),
    )


def plain_update(P: SimpleNamespace, batch, update_policy: bool, update_target: bool, args: sac.Args) -> None:
    """The body of CleanRL's training step, line for line."""
    obs, actions, rewards, next_obs, dones = batch

    def qf(net, o, a):
        return net(torch.cat([o, a], 1))

    with torch.no_grad():
        next_state_actions, next_state_log_pi = plain_get_action(P.actor, next_obs)
        qf1_next_target = qf(P.qf1_target, next_obs, next_state_actions).view(-1)
        qf2_next_target = qf(P.qf2_target, next_obs, next_state_actions).view(-1)
        min_qf_next_target = torch.min(qf1_next_target, qf2_next_target) - P.alpha * next_state_log_pi
        next_q_value = rewards + (1 - dones) * args.gamma * min_qf_next_target
    qf1_a_values = qf(P.qf1, obs, actions).view(-1)
    qf2_a_values = qf(P.qf2, obs, actions).view(-1)
    qf_loss = F.mse_loss(qf1_a_values, next_q_value) + F.mse_loss(qf2_a_values, next_q_value)
    P.q_optimizer.zero_grad()
    qf_loss.backward()
    P.q_optimizer.step()
    if update_policy:
        for _ in range(args.policy_frequency):
            pi, log_pi = plain_get_action(P.actor, obs)
            min_qf_pi = torch.min(qf(P.qf1, obs, pi), qf(P.qf2, obs, pi)).view(-1)
            actor_loss = ((P.alpha * log_pi) - min_qf_pi).mean()
            P.actor_optimizer.zero_grad()
            actor_loss.backward()
            P.actor_optimizer.step()
            with torch.no_grad():
                _, log_pi = plain_get_action(P.actor, obs)
            alpha_loss = (-P.log_alpha.exp() * (log_pi + P.target_entropy)).mean()
            P.a_optimizer.zero_grad()
            alpha_loss.backward()
            P.a_optimizer.step()
            P.alpha = P.log_alpha.exp().item()
    if update_target:
        for online, target in ((P.qf1, P.qf1_target), (P.qf2, P.qf2_target)):
            for param, target_param in zip(online.parameters(), target.parameters()):
                target_param.data.copy_(args.tau * param.data + (1 - args.tau) * target_param.data)


def copy_plain_into(P: SimpleNamespace, learner: SimpleNamespace) -> None:
    """Gives the fast learner the plain one's weights: critic k's nn.Linear weight, transposed, is slice k."""
    with torch.no_grad():
        learner.actor.load_state_dict(P.actor.state_dict())
        learner.log_alpha.copy_(P.log_alpha)
        learner.alpha = learner.log_alpha.detach().exp()
        for twin, pair in ((learner.critics, (P.qf1, P.qf2)), (learner.target_critics, (P.qf1_target, P.qf2_target))):
            linears = [[m for m in net if isinstance(m, nn.Linear)] for net in pair]
            for layer, (weight, bias) in enumerate((m.weight, m.bias) for m in twin.net[::2]):
                for k in range(2):
                    weight[k].copy_(linears[k][layer].weight.T)
                    bias[k, 0].copy_(linears[k][layer].bias)


class NumpyReplayBuffer:
    """CleanRL's (SB3's) buffer shape: NumPy storage, NumPy indices, tensors made per sampled batch."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)

    def add(self, obs, actions, rewards, next_obs, dones):
        for store, value in zip(
            (self.obs, self.actions, self.rewards, self.next_obs, self.dones), (obs, actions, rewards, next_obs, dones)
        ):
            store[self.pos] = np.array(value).copy()[0]
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int):
        idx = np.random.randint(0, self.size, size=batch_size)
        return tuple(
            torch.tensor(store[idx]) for store in (self.obs, self.actions, self.rewards, self.next_obs, self.dones)
        )


# ---------------------------------------------------------------- the timed loop
def run(variant: str, bench: BenchArgs, args: sac.Args, init: SimpleNamespace) -> float:
    """Warm-up with random actions (untimed), then --steps of act, step, store, update; returns their SPS."""
    torch.manual_seed(bench.seed)
    np.random.seed(bench.seed)
    envs = sac.make_vector_env(bench.env_id, 1)
    envs.action_space.seed(bench.seed)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    P = plain_learner(obs_dim, envs.single_action_space, args)
    P.actor.load_state_dict(init.actor.state_dict())
    for name in ("qf1", "qf2", "qf1_target", "qf2_target"):
        getattr(P, name).load_state_dict(getattr(init, name).state_dict())
    if variant == "plain":
        buffer = NumpyReplayBuffer(bench.warmup_steps + bench.steps, obs_dim, act_dim)
    else:
        learner = sac.build(args, obs_dim, envs.single_action_space, torch.device("cpu"))
        copy_plain_into(P, learner)
        buffer = sac.ReplayBuffer(bench.warmup_steps + bench.steps, obs_dim, act_dim, "cpu")

    obs, _ = envs.reset(seed=bench.seed)
    start = None
    for step in range(bench.warmup_steps + bench.steps):
        if step == bench.warmup_steps:
            start = time.perf_counter()
        if step < bench.warmup_steps:
            actions = envs.action_space.sample()
        elif variant == "plain":
            actions = plain_get_action(P.actor, torch.Tensor(obs))[0].detach().cpu().numpy()
        else:
            actions = learner.actor.act(obs)
        if variant == "plain":
            next_obs, rewards, terminations, truncations, infos = envs.step(actions)
            real_next_obs = next_obs.copy()
            if "_final_obs" in infos:
                for i in np.flatnonzero(infos["_final_obs"]):
                    real_next_obs[i] = infos["final_obs"][i]
            buffer.add(obs, actions, rewards, real_next_obs, terminations)
            obs = next_obs
        else:
            obs, _ = sac.env_step(envs, buffer, obs, actions)
        if step > bench.warmup_steps:
            update_policy = step % args.policy_frequency == 0
            if variant == "plain":
                plain_update(P, buffer.sample(args.batch_size), update_policy, True, args)
            else:
                sac.update(learner, buffer.sample(args.batch_size), update_policy, True, args)
    envs.close()
    return bench.steps / (time.perf_counter() - start)


def main(argv=None):
    bench = tyro.cli(BenchArgs, args=argv)
    torch.set_num_threads(bench.threads)
    args = sac.Args(env_id=bench.env_id, seed=bench.seed, learning_starts=bench.warmup_steps)
    envs = sac.make_vector_env(bench.env_id, 1)
    torch.manual_seed(bench.seed)
    init = plain_learner(envs.single_observation_space.shape[0], envs.single_action_space, args)
    envs.close()
    sps = {"plain": [], "fast": []}
    print(
        f"{bench.env_id}: {bench.steps} steps after {bench.warmup_steps} warm-up steps, "
        f"torch threads {torch.get_num_threads()}, batch {args.batch_size}, hidden {args.hidden_size}"
    )
    for r in range(bench.repeats):
        for variant in ("plain", "fast") if r % 2 == 0 else ("fast", "plain"):
            sps[variant].append(run(variant, bench, args, init))
            print(f"  repeat {r} {variant:5s} {sps[variant][-1]:7.1f} SPS", flush=True)
    plain, fast = np.median(sps["plain"]), np.median(sps["fast"])
    print(f"median SPS: plain {plain:.1f}  fast {fast:.1f}  ratio {fast / plain:.2f}x")
    return SimpleNamespace(sps=sps, ratio=fast / plain)


if __name__ == "__main__":
    main()
