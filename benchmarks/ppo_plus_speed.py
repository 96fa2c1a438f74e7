"""PPO+'s update phase by phase: ppo_plus_continuous.py against a reference copy of its code before issue 26
(4aeb773), interleaved in one process, each phase beside the time of its own matmuls.

Each phase runs on an env's shapes with B full (--buffer-size transitions of random data) and the default flags:
  critic     one critic pass (B / minibatch steps: targets, the critics' loss, backward, fused Adam), per step
  advantage  the soft values of one rollout, V(s_t) and V(s'_t) at the cuts, each of 10 action samples (eq. 5)
  actor      one actor pass over the rollout, with its temperature steps
  rollout    --rollout-steps env steps of the real env
For each phase and variant it prints ms, the GFLOP/s of its matmuls and the floor ratio: the phase's time over the
time its own matmuls take alone. The matmuls' shapes are recorded by torch.profiler in this run, and each shape is
timed alone in this run, so the floor moves with the machine as the phase does. The last row of each env adds the
phases up to one update: num_steps rollout steps, then update_epochs times a critic pass, the soft values and an
actor pass (the advantages' other work, Q(s_t, a_t) and the GAE recursion, is left out).

    python benchmarks/ppo_plus_speed.py                          # Hopper-v5 and Ant-v5, one thread
    python benchmarks/ppo_plus_speed.py --envs Ant-v5 --profile  # and the op table of each phase
    python benchmarks/ppo_plus_speed.py --cuda                   # on the GPU (a matmul floor from CUDA's timings)
    python benchmarks/ppo_plus_speed.py --compile                # the current code with ppo_plus's --compile
    python benchmarks/ppo_plus_speed.py --plain tanh             # what one speed device buys: the current code
                                                                 # against itself with that device's plain code

--plain NAME [NAME ...] replaces the reference with the current code in which each named speed device is its plain
version (PLAIN below; the same parameters), so the speed-up column is what those devices buy.
"""

import os
import statistics
import sys
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Callable, Tuple

os.environ.setdefault("MKL_CBWR", "AUTO")  # as ppo_plus_continuous.py sets it, before torch loads MKL
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import tyro  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ppo_plus_continuous as ppo  # noqa: E402


@dataclass
class BenchArgs:
    envs: Tuple[str, ...] = ("Hopper-v5", "Ant-v5")
    """the envs whose observation and action shapes the phases use (the rollout steps the env itself)"""
    threads: int = 1
    """torch CPU threads"""
    repeats: int = 3
    """timed runs of each phase and variant, interleaved A B B A ...; the median is printed"""
    phases: Tuple[str, ...] = ("critic", "advantage", "actor", "rollout")
    """the phases to time (the update row needs all four)"""
    rollout_steps: int = 1000
    """env steps of the rollout phase"""
    profile: bool = False
    """print torch.profiler's op table (self time) of each phase and variant"""
    cuda: bool = False
    """run on the GPU"""
    compile: bool = False
    """the current code with --compile (its compile time is printed apart; the reference stays eager)"""
    seed: int = 1
    """seed of the random data and of both variants"""
    plain: Tuple[str, ...] = ()
    """speed devices (one-column, baddbmm, tanh, numpy-actor, chunk) switched to their plain code in the
    reference, which is then the current code otherwise (default: the reference is the code of 4aeb773)"""


# ---------------------------------------------------------------- the reference: the code before issue 26 (4aeb773)
class ReferenceBatchedLinear(ppo.BatchedLinear):
    def forward(self, x):
        return torch.matmul(x, self.weight) + self.bias


def as_reference(agent):
    """The networks as they were: torch's tanh, the bias added after the matmul (the same parameters)."""
    for net in (agent.actor.net, agent.critics.net):
        for i, layer in enumerate(net):
            if isinstance(layer, ppo.Tanh):
                net[i] = torch.nn.Tanh()
            elif isinstance(layer, ppo.BatchedLinear):
                layer.__class__ = ReferenceBatchedLinear
    return agent


def reference_critic_pass(agent, buffer, minibatches, alpha, args):
    """One critic step per minibatch: five gathers, a' ~ pi(.|s') drawn for this minibatch alone, the loss."""
    for idx in minibatches:
        obs_b, act_b, rew_b, next_obs_b, term_b = buffer.get(idx)
        with torch.no_grad():
            u, logp = agent.actor.sample(next_obs_b)
            q_next = agent.critics(next_obs_b, agent.actor.squash(u))
            targets = rew_b + args.gamma * (1.0 - term_b) * (q_next - alpha * logp)
        q_values = agent.critics(obs_b, act_b)
        qf_loss = F.mse_loss(q_values, targets, reduction="none").mean(1).sum()
        agent.critic_optimizer.zero_grad(set_to_none=True)
        qf_loss.backward()
        agent.critic_optimizer.step()


def reference_soft_values(critics, actor, obs, alpha, num_samples: int, chunk: int = 500):
    values = []
    for part in obs.split(chunk):
        u, logp = actor.sample(part, num_samples)
        q = critics(part.expand(num_samples, *part.shape), actor.squash(u)).mean(0)
        values.append((q - alpha * logp).mean(0))
    return torch.cat(values)


def reference_actor_pass(agent, D, advantages, target_entropy, args):
    actor, log_alpha = agent.actor, agent.log_alpha
    perm = torch.randperm(len(advantages), device=advantages.device)
    for start in range(0, len(advantages), args.minibatch_size):
        idx = perm[start : start + args.minibatch_size]
        mean, log_std = actor(D["obs"][idx])
        newlogp = actor.log_prob(mean, log_std, D["u"][idx])
        pg_loss, _, _ = ppo.ppo_policy_loss(newlogp, D["logp"][idx], advantages[idx], args.clip_coef)
        agent.actor_optimizer.zero_grad(set_to_none=True)
        pg_loss.backward()
        torch.nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
        agent.actor_optimizer.step()
        with torch.no_grad():
            entropy = -actor.log_prob(mean, log_std, mean + log_std.exp() * torch.randn_like(mean)).mean()
        alpha_loss = log_alpha * (entropy - target_entropy)
        agent.alpha_optimizer.zero_grad(set_to_none=True)
        alpha_loss.backward()
        agent.alpha_optimizer.step()
        with torch.no_grad():
            log_alpha.clamp_(min=np.log(args.alpha_min))


def reference_rollout(envs, actor, next_obs: np.ndarray, steps_per_env: int, device):
    """Algorithm 1 lines 3-9. Returns the on-policy batch D as [T, N, ...] tensors, the observation to continue
    from, and (return, length, env steps into the rollout) of every episode that ended. With SAME_STEP autoreset each
    stored transition is a real env step, and s' is the true final observation where an episode ended."""
    n = envs.num_envs
    obs_dim, act_dim = next_obs.shape[1], envs.single_action_space.shape[0]
    D = {
        "obs": np.zeros((steps_per_env, n, obs_dim), np.float32),
        "u": np.zeros((steps_per_env, n, act_dim), np.float32),
        "logp": np.zeros((steps_per_env, n), np.float32),
        "rewards": np.zeros((steps_per_env, n), np.float32),
        "next_obs": np.zeros((steps_per_env, n, obs_dim), np.float32),
        "terminations": np.zeros((steps_per_env, n), np.float32),
        "dones": np.zeros((steps_per_env, n), np.float32),
    }
    episodes = []
    for t in range(steps_per_env):
        with torch.inference_mode():
            u, logp = actor.sample(torch.as_tensor(next_obs, device=device))
            action = actor.env_action(actor.squash(u)).cpu().numpy()
        D["obs"][t] = next_obs
        D["u"][t], D["logp"][t] = u.cpu().numpy(), logp.cpu().numpy()
        next_obs, reward, terminated, truncated, infos = envs.step(action)
        D["rewards"][t], D["terminations"][t], D["dones"][t] = reward, terminated, terminated | truncated
        D["next_obs"][t] = next_obs
        if "_final_obs" in infos:
            for i in np.flatnonzero(infos["_final_obs"]):
                D["next_obs"][t, i] = infos["final_obs"][i]
                episode = infos["final_info"]["episode"]
                episodes.append((float(episode["r"][i]), int(episode["l"][i]), (t + 1) * n))
    batch = {k: torch.as_tensor(v, device=device) for k, v in D.items()}
    with torch.no_grad():
        batch["actions"] = actor.squash(batch["u"])
    return batch, next_obs, episodes


# ---------------------------------------------------------------- --plain: each speed device's plain version
class PlainOneColumn(ppo.BatchedLinear):
    """BatchedLinear without its one-column branch: every layer one baddbmm."""

    def forward(self, x):
        return torch.baddbmm(self.bias, x.expand(len(self.weight), *x.shape[-2:]), self.weight)


class PlainBias(ppo.BatchedLinear):
    """BatchedLinear with the bias added after the matmul (its one-column branch kept)."""

    def forward(self, x):
        if self.weight.shape[-1] == 1 and x.device.type == "cpu":
            return super().forward(x)
        return torch.matmul(x.expand(len(self.weight), *x.shape[-2:]), self.weight) + self.bias


class TorchPolicy:
    """NumpyActor's interface on the torch actor itself: one torch forward per env step."""

    def __init__(self, actor):
        self.actor = actor

    @torch.inference_mode()
    def __call__(self, obs):
        mean, log_std = self.actor(torch.as_tensor(obs, dtype=torch.float32))
        return mean.numpy(), log_std.numpy()

    @torch.inference_mode()
    def squash(self, u):
        return self.actor.squash(torch.as_tensor(u)).numpy()

    @torch.inference_mode()
    def env_action(self, x):
        return self.actor.env_action(torch.as_tensor(x)).numpy()


PLAIN = ("one-column", "baddbmm", "tanh", "numpy-actor", "chunk")


def as_plain(agent, plain: tuple):
    """The networks' devices among `plain` replaced by their plain code (the same parameters)."""
    linear = {("one-column", "baddbmm"): ReferenceBatchedLinear, ("one-column",): PlainOneColumn}
    linear[("baddbmm",)] = PlainBias
    chosen = linear.get(tuple(d for d in ("one-column", "baddbmm") if d in plain))
    for net in (agent.actor.net, agent.critics.net):
        for i, layer in enumerate(net):
            if isinstance(layer, ppo.Tanh) and "tanh" in plain:
                net[i] = torch.nn.Tanh()
            elif isinstance(layer, ppo.BatchedLinear) and chosen:
                layer.__class__ = chosen
    return agent


# ---------------------------------------------------------------- the phases, each as (reference, current)
def phases(env_id: str, bench: BenchArgs, device) -> dict:
    """name -> (work done per call, {variant: a callable doing one call of the phase})."""
    args = ppo.Args(env_id=env_id, compile=bench.compile)
    envs = ppo.make_vector_env(env_id, 1)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    torch.manual_seed(bench.seed)
    variant_args = {"reference": replace(args, compile=False), "current": args}
    agents = {v: ppo.build(a, obs_dim, envs.single_action_space, device) for v, a in variant_args.items()}
    agents["current"].actor.load_state_dict(agents["reference"].actor.state_dict())
    agents["current"].critics.load_state_dict(agents["reference"].critics.state_dict())
    as_plain(agents["reference"], bench.plain) if bench.plain else as_reference(agents["reference"])
    n = args.buffer_size
    buffer = ppo.ReplayBuffer(n, obs_dim, act_dim, device)
    buffer.add(torch.randn(n, obs_dim, device=device), torch.rand(n, act_dim, device=device) * 2 - 1,
               torch.randn(n, device=device), torch.randn(n, obs_dim, device=device),
               (torch.rand(n, device=device) < 0.01).float())  # fmt: skip
    minibatches = ppo.critic_minibatches(n, args.minibatch_size, args.min_critic_minibatches, device)
    alpha = torch.tensor(0.2, device=device)
    T = args.num_steps
    D = {  # a rollout of T steps of one env: about one episode end in 100 steps, half of them truncations
        "obs": torch.randn(T, obs_dim, device=device),
        "u": torch.randn(T, act_dim, device=device),
        "logp": torch.randn(T, device=device),
        "next_obs": torch.randn(T, 1, obs_dim, device=device),
        "terminations": (torch.rand(T, 1, device=device) < 0.005).float(),
    }
    D["dones"] = torch.maximum(D["terminations"], (torch.rand(T, 1, device=device) < 0.005).float())
    advantages = torch.randn(T, device=device)
    target_entropy = -args.target_entropy_scale * act_dim
    obs0 = {v: envs.reset(seed=bench.seed)[0] for v in ("reference", "current")}

    def advantage(variant):
        fn = reference_soft_values
        if variant == "current" or bench.plain:
            fn = partial(ppo.soft_values, value_fn=agents[variant].soft_value)
        if variant == "reference" and "chunk" in bench.plain:
            fn = partial(fn, chunk=args.num_steps)  # one pass over all states

        def soft_v(obs):
            return fn(agents[variant].critics, agents[variant].actor, obs, alpha, args.num_action_samples)

        with torch.no_grad():
            ppo.bootstrap_values(soft_v, D["obs"].unsqueeze(1), D["next_obs"], D["terminations"], D["dones"])

    def rollout(variant):
        fn = reference_rollout if variant == "reference" and not bench.plain else ppo.collect_rollout
        numpy_actor = ppo.NumpyActor
        if variant == "reference" and "numpy-actor" in bench.plain:
            ppo.NumpyActor = TorchPolicy
        # the NumPy actor dispatches on the current layer classes: it acts for the plain linear and tanh devices
        # from the current actor, whose parameters are the same
        numpy_acts = bench.plain and "numpy-actor" not in bench.plain
        actor = agents["current" if numpy_acts else variant].actor
        try:
            _, obs0[variant], _ = fn(envs, actor, obs0[variant], bench.rollout_steps, device)
        finally:
            ppo.NumpyActor = numpy_actor

    reference_critic = ppo.critic_pass if bench.plain else reference_critic_pass

    return {
        "critic": (
            len(minibatches),
            {
                "reference": lambda: reference_critic(agents["reference"], buffer, minibatches, alpha, args),
                "current": lambda: ppo.critic_pass(agents["current"], buffer, minibatches, alpha, args),
            },
        ),
        "advantage": (1, {v: partial_of(advantage, v) for v in agents}),
        "actor": (
            1,
            {
                "reference": (
                    (lambda: ppo.actor_pass(agents["reference"], D, advantages, args))
                    if bench.plain
                    else (lambda: reference_actor_pass(agents["reference"], D, advantages, target_entropy, args))
                ),
                "current": lambda: ppo.actor_pass(agents["current"], D, advantages, args),
            },
        ),
        "rollout": (bench.rollout_steps, {v: partial_of(rollout, v) for v in agents}),
    }


def partial_of(fn, variant):
    return lambda: fn(variant)


# ---------------------------------------------------------------- timing, the matmul floor, the op table
MATMULS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm")


def timed(fn: Callable, cuda: bool) -> float:
    if cuda:
        torch.cuda.synchronize()
    start = time.perf_counter()
    fn()
    if cuda:
        torch.cuda.synchronize()
    return time.perf_counter() - start


def matmul_floor(fn: Callable, cuda: bool, device, table: bool, label: str):
    """(seconds, FLOPs) of the matmuls one call of fn makes, each shape timed alone; prints the op table if asked."""
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities, record_shapes=True) as prof:
        fn()
    if table:
        print(f"\n{label}\n" + prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    counts = {}
    for event in prof.events():
        if event.name in MATMULS and event.input_shapes:
            key = (event.name, tuple(tuple(s) for s in event.input_shapes[:3]))
            counts[key] = counts.get(key, 0) + 1
    seconds = flops = 0.0
    for (name, shapes), count in counts.items():
        run, f = standalone_matmul(name, shapes, device)
        for _ in range(3):
            run()
        reps = 20
        t = timed(lambda: [run() for _ in range(reps)], cuda) / reps
        seconds += count * t
        flops += count * f
    return seconds, flops


def standalone_matmul(name: str, shapes, device):
    """A callable doing the recorded matmul on random operands of its shapes, and its FLOPs."""
    if name in ("aten::addmm", "aten::baddbmm"):
        bias, a, b = (torch.randn(s, device=device) for s in shapes[:3])
        op = torch.addmm if name == "aten::addmm" else torch.baddbmm
        return (lambda: op(bias, a, b)), 2.0 * np.prod(a.shape) * b.shape[-1]
    a, b = (torch.randn(s, device=device) for s in shapes[:2])
    op = torch.mm if name == "aten::mm" else torch.bmm
    return (lambda: op(a, b)), 2.0 * np.prod(a.shape) * b.shape[-1]


def main():
    bench = tyro.cli(BenchArgs)
    unknown = [d for d in bench.plain if d not in PLAIN]
    if unknown:
        raise SystemExit(f"error: --plain takes {', '.join(PLAIN)}, not {', '.join(unknown)}")
    torch.set_num_threads(bench.threads)
    device = torch.device("cuda" if bench.cuda else "cpu")
    if bench.cuda and not torch.cuda.is_available():
        raise SystemExit("error: --cuda, but torch sees no GPU")
    print(f"# torch {torch.__version__}, {device}, {bench.threads} thread(s), MKL_CBWR={os.environ['MKL_CBWR']}")
    if bench.plain:
        print(f"# reference: the current code with plain {', '.join(bench.plain)}")
    columns = "env, phase, per, reference ms, current ms, speed-up, GFLOP/s ref / cur, floor ms, x floor ref / cur"
    print("| " + " | ".join(columns.split(", ")) + " |\n" + "|---" * 9 + "|")
    for env_id in bench.envs:
        args, update = ppo.Args(env_id=env_id), {"reference": 0.0, "current": 0.0}
        for name, (per, variants) in phases(env_id, bench, device).items():
            if name not in bench.phases:
                continue
            times = {v: [] for v in variants}
            for r in range(bench.repeats):
                for v in variants if r % 2 == 0 else reversed(list(variants)):
                    first = timed(variants[v], bench.cuda)  # not counted: warms caches, allocator and any lazy set-up
                    if r == 0 and v == "current" and bench.compile and name in ("critic", "advantage"):
                        print(f"# {env_id} {name}: first call, compile included, {first:.1f} s", flush=True)
                    times[v].append(timed(variants[v], bench.cuda) / per)
            floor = {}
            for v in variants:
                label = f"{env_id} {name} {v}"
                floor[v] = matmul_floor(variants[v], bench.cuda, device, bench.profile, label)
            med = {v: statistics.median(t) for v, t in times.items()}
            # one update: a rollout of num_steps env steps, then per epoch a critic pass, the soft values, an actor pass
            repeat = {"rollout": args.num_steps, "critic": args.update_epochs * per}.get(name, args.update_epochs)
            for v in update:
                update[v] += repeat * med[v]
            per_name = {"critic": "step", "rollout": "env step"}.get(name, "call")
            gflops = " / ".join(f"{floor[v][1] / per / med[v] / 1e9:.0f}" for v in variants)
            ratio = " / ".join(f"{med[v] / (floor[v][0] / per):.2f}" for v in variants)
            if name == "rollout":  # batch-1 matmuls, and the current actor's are NumPy's, which the profiler misses
                gflops = ratio = "-"
            print(
                f"| {env_id} | {name} | {per_name} | {1000 * med['reference']:.3f} | {1000 * med['current']:.3f} | "
                f"{med['reference'] / med['current']:.2f}x | {gflops} | {1000 * floor['current'][0] / per:.3f} | "
                f"{ratio} |",
                flush=True,
            )
        if len(bench.phases) < 4:
            continue
        print(
            f"| {env_id} | update | {args.num_steps} env steps | {1000 * update['reference']:.0f} | "
            f"{1000 * update['current']:.0f} | {update['reference'] / update['current']:.2f}x | | | |",
            flush=True,
        )


if __name__ == "__main__":
    main()
