# PPO+ for continuous control: "Revisiting Proximal Policy Optimization" (Algorithm 1, §4, Tables 1-2).
# CleanRL-style single file: everything PPO+ does, and every ablation flag of Figures 6-9, is in here.
# Usage, flags and what is logged: README.md.
import math
import os
import pickle
import random
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields, replace
from functools import partial
from types import SimpleNamespace
from typing import Optional

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for --capture-video
# MKL reads MKL_CBWR once, as torch loads it. AUTO fixes its code path, so that a matmul's roundings no longer depend
# on where its operands sit in memory: a same-seed run, a resumed run and a reloaded model then compute bitwise alike
# on any x86 CPU (without it, on an AMD EPYC, they did not; docs/checkpoints.md). Set MKL_CBWR yourself to override.
os.environ.setdefault("MKL_CBWR", "AUTO")

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be used when it is available"""
    threads: Optional[int] = None
    """the number of torch CPU threads; by default torch's own choice (one per core)"""
    compile: bool = False
    """torch.compile the critic loss and soft values: 1.2-1.5x cheaper updates after ~23 s of compiling at each start"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "ppo-plus"
    """the wandb's project name"""
    wandb_entity: Optional[str] = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to record videos of the first evaluation episode of each evaluation (in `videos/{run_name}`)"""
    save_model: bool = False
    """whether to save the agent to `runs/{run_name}/{exp_name}.cleanrl_model` at the end of training"""
    eval_checkpoint: Optional[str] = None
    """path of a saved model: evaluate it deterministically for --eval-episodes episodes and exit"""
    progress_bar: bool = True
    """whether to show a progress bar with step, SPS and the last return; without it, one line per evaluation"""
    checkpoint_every: int = 100000
    """write `runs/{run_name}/checkpoint.pt` every this many env steps, after an iteration (0: only when stopped)"""
    resume: Optional[str] = None
    """a checkpoint, or a run folder holding one: go on with that run where it stopped, with its own flags"""

    # Algorithm specific arguments (defaults: the paper's Table 2)
    env_id: str = "Hopper-v5"
    """the id of the environment (MuJoCo-v5, or DM-Control as `dm_control/dog-stand-v0`)"""
    total_timesteps: int = 1000000
    """total timesteps of the experiments"""
    learning_rate: float = 3e-4
    """the learning rate of the actor, the critics and the temperature (Adam)"""
    num_envs: int = 1
    """the number of parallel game environments"""
    num_steps: int = 5000
    """env steps per update, summed over all envs (Algorithm 1, N_e)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.5
    """the lambda of the soft GAE over V (0: the one-step advantage of eq. 5 with Q, "no GAE" of Fig. 7; Fig. 9)"""
    minibatch_size: int = 250
    """the minibatch size of both the critic and the actor updates"""
    update_epochs: int = 10
    """the number of epochs per update; each is one critic pass over B, then one actor pass over D"""
    min_critic_minibatches: int = 100
    """the critic takes at least this many minibatches per epoch, with replacement while B is small (authors' code)"""
    clip_coef: float = 0.25
    """the surrogate clipping coefficient"""
    max_grad_norm: float = 0.5
    """the maximum norm of the actor's gradient"""
    buffer_size: int = 50000
    """the capacity of the critic's FIFO replay buffer B (Fig. 8)"""
    num_critics: int = 2
    """the number of independently trained Q-critics (1: the single-critic ablation of Fig. 7)"""
    num_action_samples: int = 10
    """the number of actions a' ~ pi(.|s) averaged in the soft value V(s) (eq. 5)"""
    hidden_size: int = 256
    """the width of the two hidden layers of the actor and of each critic"""
    alpha: Optional[float] = None
    """a fixed entropy temperature; by default it is tuned automatically, starting at 1.0"""
    target_entropy_scale: float = 0.5
    """the target entropy of the temperature tuning is -scale * action_dim nats of x = tanh(u) (authors' code: 0.5)"""
    alpha_min: float = 1e-3
    """the lower bound of the tuned temperature"""
    eval_every: int = 20000
    """evaluate the deterministic policy every this many env steps"""
    eval_episodes: int = 10
    """the number of evaluation episodes"""

    # Ablations (each flag touches one place in the code)
    bounded_actions: bool = True
    """tanh-bounded Gaussian actor (§4.1); --no-bounded-actions: plain Gaussian, clipped only into the env (Fig. 6)"""
    off_policy_critic: bool = True
    """critics train on the replay buffer (§4.2); --no-off-policy-critic: only on the current rollout (Fig. 6)"""
    min_target: bool = False
    """bootstrap every critic from the min over the critics (Fig. 7)"""
    layer_norm: bool = True
    """LayerNorm after each hidden layer of actor and critics; --no-layer-norm ablates it (Fig. 6)"""
    entropy: bool = True
    """the maximum-entropy objective (§4.3); --no-entropy sets alpha = 0 with no tuning (Fig. 6)"""


def check_args(args: Args) -> None:
    """Refuses flag values that cannot work, with one line each, before anything is built."""
    problems = [
        (args.seed < 0, "--seed must be non-negative"),
        (args.threads is not None and args.threads < 1, "--threads must be at least 1"),
        (args.num_envs < 1 or args.num_steps < 1, "--num-envs and --num-steps must be positive"),
        (args.total_timesteps < args.num_steps, "--total-timesteps must be at least --num-steps"),
        (args.num_steps % max(args.num_envs, 1) != 0, "--num-steps must be divisible by --num-envs"),
        (args.minibatch_size < 1, "--minibatch-size must be positive"),
        (
            args.num_steps % max(args.minibatch_size, 1) != 0,
            f"--num-steps {args.num_steps} is not divisible into minibatches of --minibatch-size {args.minibatch_size}",
        ),
        (args.update_epochs < 1, "--update-epochs must be at least 1"),
        (
            not (args.learning_rate > 0 and args.max_grad_norm > 0),
            "--learning-rate and --max-grad-norm must be positive",
        ),
        (args.hidden_size < 1, "--hidden-size must be positive"),
        (not 0.0 <= args.gae_lambda <= 1.0, "--gae-lambda must lie in [0, 1]"),
        (not 0.0 <= args.gamma < 1.0, "--gamma must lie in [0, 1)"),
        (not args.clip_coef > 0, "--clip-coef must be positive"),
        (
            args.buffer_size < args.num_steps,
            f"--buffer-size {args.buffer_size} must hold at least one rollout (--num-steps {args.num_steps})",
        ),
        (args.num_critics < 1, "--num-critics must be at least 1"),
        (args.min_target and args.num_critics < 2, "--min-target needs --num-critics 2 or more"),
        (args.num_action_samples < 1, "--num-action-samples must be at least 1"),
        (args.min_critic_minibatches < 0, "--min-critic-minibatches must be non-negative"),
        (args.alpha is not None and not args.entropy, "--alpha and --no-entropy contradict each other"),
        (args.alpha is not None and args.alpha < 0, "--alpha must be non-negative"),
        (not args.alpha_min > 0, "--alpha-min must be positive (the tuned temperature is clamped at its log)"),
        (not math.isfinite(args.target_entropy_scale), "--target-entropy-scale must be finite"),
        (args.eval_every < 1 or args.eval_episodes < 1, "--eval-every and --eval-episodes must be positive"),
        (args.checkpoint_every < 0, "--checkpoint-every must be non-negative (0: no periodic checkpoints)"),
    ]
    for failed, message in problems:
        if failed:
            raise SystemExit(f"error: {message}")


# ---------------------------------------------------------------- environments
def make_env(env_id: str, render_mode: Optional[str] = None) -> gym.Env:
    """One env with float32 observations; DM-Control tasks come through shimmy with flattened observations."""
    try:
        if env_id.startswith("dm_control/"):
            import shimmy

            gym.register_envs(shimmy)
        env = gym.make(env_id, render_mode=render_mode)
    except gym.error.Error as e:
        raise SystemExit(f"error: cannot make --env-id {env_id!r}: {e}")
    if not isinstance(env.action_space, gym.spaces.Box):
        raise SystemExit(
            f"error: {env_id} has a {type(env.action_space).__name__} action space; PPO+ needs a continuous Box"
        )
    if not (np.isfinite(env.action_space.low).all() and np.isfinite(env.action_space.high).all()):
        raise SystemExit(f"error: {env_id} has unbounded actions; PPO+ rescales actions to finite Box bounds")
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    space = env.observation_space
    float32_space = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
    env = gym.wrappers.TransformObservation(env, lambda obs: obs.astype(np.float32), float32_space)
    return gym.wrappers.RecordEpisodeStatistics(env)


def make_vector_env(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    """SAME_STEP autoreset: a done step returns the reset observation and the true final one in infos,
    so no transition ever starts from a final observation or ignores its action."""
    return gym.vector.SyncVectorEnv(
        [lambda: make_env(env_id) for _ in range(num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )


# ---------------------------------------------------------------- networks
class BatchedLinear(nn.Module):
    """`n` independent linear layers applied as one batched matmul: [B, in] or [n, B, in] -> [n, B, out]."""

    def __init__(self, n: int, fan_in: int, fan_out: int, std: float):
        super().__init__()
        weight = torch.empty(n, fan_in, fan_out)
        for w in weight:
            nn.init.orthogonal_(w, std)
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(torch.zeros(n, 1, fan_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.expand(len(self.weight), *x.shape[-2:])
        # speed: one addmm per network for one output column, 6-8% of an update (docs/results.md#ppo-speed-devices)
        if self.weight.shape[-1] == 1 and x.device.type == "cpu":
            return torch.stack([torch.addmm(b, xi, w) for xi, w, b in zip(x, self.weight, self.bias)])
        # speed: the bias inside the matmul, 2-9% of an update (docs/results.md#ppo-speed-devices)
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedLayerNorm(nn.Module):
    """LayerNorm with its own affine parameters for each of the `n` networks."""

    def __init__(self, n: int, size: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, size))
        self.bias = nn.Parameter(torch.zeros(n, 1, size))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:]), self.weight)


class Tanh(nn.Module):
    """tanh(x) = 2 sigmoid(2x) - 1 to 2e-7 (speed: 12-14% of an update, docs/results.md#ppo-speed-devices)"""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():  # inductor writes torch.tanh as the same form, with tanh's backward
            return torch.tanh(x)
        return torch.sigmoid(2.0 * x) * 2.0 - 1.0


def batched_mlp(n: int, fan_in: int, fan_out: int, hidden: int, layer_norm: bool, out_std: float) -> nn.Sequential:
    """`n` MLPs fan_in -> hidden -> hidden -> fan_out with tanh activations and optional LayerNorm (Table 2)."""
    layers = []
    for size_in in (fan_in, hidden):
        layers.append(BatchedLinear(n, size_in, hidden, std=math.sqrt(2)))
        if layer_norm:
            layers.append(BatchedLayerNorm(n, hidden))
        layers.append(Tanh())
    layers.append(BatchedLinear(n, hidden, fan_out, std=out_std))
    return nn.Sequential(*layers)


LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0


class Actor(nn.Module):
    """Gaussian over pre-squash samples u with state-dependent log-std; the policy's action is x = tanh(u)
    (§4.1) or x = u (--no-bounded-actions), and the env receives x rescaled to the Box bounds."""

    def __init__(self, obs_dim: int, action_space: gym.spaces.Box, hidden: int, layer_norm: bool, bounded: bool):
        super().__init__()
        act_dim = int(np.prod(action_space.shape))
        self.net = batched_mlp(1, obs_dim, 2 * act_dim, hidden, layer_norm, out_std=0.01)
        self.bounded = bounded
        low = torch.as_tensor(action_space.low, dtype=torch.float32)
        high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, obs: torch.Tensor):
        out = self.net(obs.reshape(-1, obs.shape[-1]))[0].reshape(*obs.shape[:-1], -1)
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def squash(self, u: torch.Tensor) -> torch.Tensor:
        return torch.tanh(u) if self.bounded else u

    def log_prob(self, mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return policy_log_prob(mean, log_std, u, self.bounded)

    def sample(self, obs: torch.Tensor, num_samples: Optional[int] = None):
        """u ~ N(mean, std) ([num_samples, B, A] when num_samples is given) and log pi of it."""
        mean, log_std = self(obs)
        shape = mean.shape if num_samples is None else (num_samples, *mean.shape)
        u = mean + log_std.exp() * torch.randn(shape, device=mean.device)
        return u, self.log_prob(mean, log_std, u)

    def env_action(self, x: torch.Tensor) -> torch.Tensor:
        """Policy action in [-1, 1] (unbounded: any real) -> env action; the unbounded one is clipped here only."""
        return (self.action_bias + self.action_scale * x).clamp(self.action_low, self.action_high)


def to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


class NumpyActor:
    """A NumPy snapshot of the actor for acting one env step at a time: the same function (float32, np.tanh).
    Speed: 4-5% of a PPO+ update (docs/results.md#ppo-speed-devices)."""

    def __init__(self, actor: Actor):
        self.layers = [(type(layer), [to_numpy(p[0]) for p in layer.parameters()]) for layer in actor.net]
        self.bounded = actor.bounded
        self.low, self.high, self.scale, self.bias = (
            to_numpy(b) for b in (actor.action_low, actor.action_high, actor.action_scale, actor.action_bias)
        )

    def __call__(self, obs: np.ndarray) -> tuple:
        """[N, obs] -> mean [N, act], log_std (broadcasting to it)."""
        x = obs.astype(np.float32)
        for kind, params in self.layers:
            if kind is BatchedLinear:
                x = x @ params[0] + params[1]
            elif kind is BatchedLayerNorm:
                centred = x - x.mean(-1, keepdims=True)
                x = centred / np.sqrt((centred * centred).mean(-1, keepdims=True) + 1e-5) * params[0] + params[1]
            else:
                x = np.tanh(x)
        mean, log_std = np.split(x, 2, axis=-1)
        return mean, np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def squash(self, u: np.ndarray) -> np.ndarray:
        return np.tanh(u) if self.bounded else u

    def env_action(self, x: np.ndarray) -> np.ndarray:
        """Actor.env_action: the policy's action x -> the env's."""
        return np.clip(self.bias + self.scale * x, self.low, self.high)


class Critics(nn.Module):
    """`num_critics` Q-networks Q_i(s, a) as one batched network, no target networks (Algorithm 1)."""

    def __init__(self, obs_dim: int, act_dim: int, num_critics: int, hidden: int, layer_norm: bool):
        super().__init__()
        self.net = batched_mlp(num_critics, obs_dim + act_dim, 1, hidden, layer_norm, out_std=1.0)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """[..., obs], [..., act] -> [num_critics, ...]"""
        lead = obs.shape[:-1]
        x = torch.cat([obs, action], dim=-1).reshape(-1, obs.shape[-1] + action.shape[-1])
        return self.net(x).reshape(-1, *lead)


# ---------------------------------------------------------------- the math of PPO+
def policy_log_prob(mean, log_std, u, bounded: bool) -> torch.Tensor:
    """log pi(x|s) of the policy's own action x = tanh(u) in [-1, 1]^d, from the stored pre-tanh sample u (§4.1):
    log N(u; mean, std) - sum log(1 - tanh(u)^2), with the stable identity log(1 - tanh(u)^2) = 2 (log 2 - u -
    softplus(-2u)); never atanh(x). Unbounded: x = u, no tanh term. The rescaling to the env's Box is left out,
    as in the authors' code: its constant -sum log(scale) cancels in the PPO ratio, and elsewhere it would add
    -alpha sum log(scale) to every soft reward and shift the entropy target (15.6 nats on Humanoid's +-0.4)."""
    z = (u - mean) * torch.exp(-log_std)
    logp = (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    if bounded:
        logp = logp - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
    return logp


def critic_targets(critics, actor, next_obs, rewards, terminations, gamma: float, alpha, min_target: bool):
    """Algorithm 1 line 13, one soft target per critic: y_i = r + gamma (1 - term) (Q_i(s', a') - alpha log pi(a'|s')),
    a' ~ pi(.|s'), from the current critics (no target network). --min-target bootstraps all from min_i Q_i."""
    with torch.no_grad():
        u, logp = actor.sample(next_obs)
        q_next = critics(next_obs, actor.squash(u))
        if min_target:
            q_next = q_next.min(0, keepdim=True).values.expand_as(q_next)
        return rewards + gamma * (1.0 - terminations) * (q_next - alpha * logp)


def critic_loss(critics, actor, minibatch, gamma: float, alpha, min_target: bool) -> tuple:
    """Algorithm 1 line 14: the sum over critics of the mean squared error to their targets; returns it and Q(s, a)."""
    obs, actions, rewards, next_obs, terminations = minibatch
    targets = critic_targets(critics, actor, next_obs, rewards, terminations, gamma, alpha, min_target)
    q_values = critics(obs, actions)
    return F.mse_loss(q_values, targets, reduction="none").mean(1).sum(), q_values


def soft_value(critics, actor, obs, alpha, num_samples: int) -> torch.Tensor:
    """Baseline of eq. 5: V(s) = mean over num_samples a' ~ pi(.|s) of mean_i Q_i(s, a') - alpha log pi(a'|s)."""
    u, logp = actor.sample(obs, num_samples)
    q = critics(obs.expand(num_samples, *obs.shape), actor.squash(u)).mean(0)
    return (q - alpha * logp).mean(0)


def soft_values(critics, actor, obs, alpha, num_samples: int, chunk: int = 500, value_fn=soft_value) -> torch.Tensor:
    """soft_value over `chunk` states at a time (speed: 5-26% of an update, docs/results.md#ppo-speed-devices)."""
    return torch.cat([value_fn(critics, actor, part, alpha, num_samples) for part in obs.split(chunk)])


def bootstrap_values(value_fn, obs, next_obs, terminations, dones):
    """V(s_t) and V(s'_t) over a [T, N] rollout, s'_t the true next observation. Inside an episode s'_t is s_{t+1},
    so V(s'_t) = V(s_{t+1}) is reused; it is evaluated apart only where the rollout is cut: on truncation (from the
    true final observation, not the reset one) and after the last step. Terminations do not bootstrap at all."""
    values = value_fn(obs)
    cut = dones.bool() & ~terminations.bool()
    cut[-1] = True
    next_values = torch.cat([values[1:], torch.zeros_like(values[:1])])
    next_values[cut] = value_fn(next_obs[cut])
    return values, next_values


def soft_gae(q_taken, alpha_logp, rewards, values, next_values, terminations, dones, gamma: float, lam: float):
    """Soft advantages over a rollout of [T, N] tensors (§4.3 and Algorithm 1 line 19), in the authors' two forms.

    q_taken = mean_i Q_i(s_t, a_t), alpha_logp = alpha log pi(a_t|s_t), values = V(s_t) (eq. 5's baseline),
    next_values = V(s'_t) where s'_t is the true next observation (the final one on truncation, next_obs after the
    last step); inside an episode s'_t is s_{t+1}, so next_values[t] must equal values[t + 1] there.
    lam > 0: GAE over soft TD residuals on V alone ("Can also use GAE-lambda"),
        delta_t = r_t - alpha_logp_t + gamma (1 - term_t) V(s'_t) - V(s_t),
        A_t = delta_t + gamma lam (1 - done_t) A_{t+1},
        and nothing continues past the rollout's last step; q_taken is not used.
    lam = 0: the estimator changes form, as in the authors' code: eq. 5 exactly (the "no GAE" of Fig. 7),
        A_t = q_taken_t - alpha_logp_t - V(s_t), which uses the critics' Q(s_t, a_t) and no reward."""
    if lam == 0.0:
        return q_taken - alpha_logp - values
    deltas = rewards - alpha_logp + gamma * (1.0 - terminations) * next_values - values
    # the backward recursion runs in NumPy: thousands of tiny torch ops would be slower
    deltas = deltas.cpu().numpy()
    decay = (gamma * lam * (1.0 - dones)).cpu().numpy()
    advantages = np.zeros_like(deltas)
    running = np.zeros_like(deltas[0])  # the rollout's cut: nothing continues past its last step
    for t in reversed(range(len(deltas))):
        running = deltas[t] + decay[t] * running
        advantages[t] = running
    return torch.as_tensor(advantages, device=rewards.device)


def ppo_policy_loss(newlogp, oldlogp, advantages, clip_coef: float):
    """Clipped surrogate (Algorithm 1 line 20) on the raw soft advantages: no normalisation (Table 1)."""
    logratio = newlogp - oldlogp
    ratio = logratio.exp()
    loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip_coef, 1 + clip_coef)).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return loss, approx_kl, clipfrac


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var(target - predicted) / Var(target) over the batch, as CleanRL logs it; nan where the target is constant.
    Var is the population variance, in float64: the ratio is the same for the unbiased one, and float64 keeps the
    float32 roundings of a large sum out of it."""
    predicted, target = predicted.double(), target.double()
    var = target.var(correction=0)
    return float("nan") if var == 0 else (1.0 - (target - predicted).var(correction=0) / var).item()


def out_of_bounds(x: torch.Tensor) -> tuple:
    """Fig. 2b: of the policy's actions x, in the Box's normalised units where the Box is [-1, 1], the share of
    components outside it and the mean distance |x - clip(x, -1, 1)| over all components (those inside count 0, so
    it is E|x - clip(x)|, what clipping moves a component by on average). Bounded (tanh) actions give 0 and 0."""
    excess = (x.abs() - 1.0).clamp_min(0.0)
    return (excess > 0).float().mean().item(), excess.mean().item()


def critic_minibatches(buffer_len: int, minibatch_size: int, min_minibatches: int, device) -> torch.Tensor:
    """Indices of one critic pass over B (Algorithm 1 lines 11-12, N_c) as [n, minibatch_size]: a shuffle of B cut
    into len(B) // minibatch_size minibatches, or, while that is fewer than min_minibatches, min_minibatches
    minibatches drawn uniformly with replacement, as the authors do "to maintain some fairness between the
    off-policy and on-policy critics"."""
    n = buffer_len // minibatch_size
    if n < min_minibatches:
        return torch.randint(buffer_len, (min_minibatches, minibatch_size), device=device)
    return torch.randperm(buffer_len, device=device)[: n * minibatch_size].reshape(n, minibatch_size)


class ReplayBuffer:
    """The critic's FIFO replay buffer B of (s, a, r, s', terminated), a = the policy action x (Algorithm 1 line 7)."""

    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminations")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = torch.zeros(capacity, obs_dim, device=device)
        self.actions = torch.zeros(capacity, act_dim, device=device)
        self.rewards = torch.zeros(capacity, device=device)
        self.next_obs = torch.zeros(capacity, obs_dim, device=device)
        self.terminations = torch.zeros(capacity, device=device)

    def __len__(self):
        return self.size

    def clear(self):
        self.size = self.pos = 0

    def add(self, obs, actions, rewards, next_obs, terminations):
        idx = (self.pos + torch.arange(len(obs), device=obs.device)) % self.capacity
        for store, value in zip(self.fields(), (obs, actions, rewards, next_obs, terminations)):
            store[idx] = value
        self.pos = (self.pos + len(obs)) % self.capacity
        self.size = min(self.size + len(obs), self.capacity)

    def fields(self):
        return tuple(getattr(self, name) for name in self.FIELDS)

    def get(self, idx):
        return tuple(store[idx] for store in self.fields())

    def state_dict(self) -> dict:
        """B up to its fill level (clones: a slice would save the whole capacity's storage)."""
        return {"pos": self.pos, "size": self.size, **{n: getattr(self, n)[: self.size].clone() for n in self.FIELDS}}

    def load_state_dict(self, state: dict) -> None:
        self.pos, self.size = state["pos"], state["size"]
        for name in self.FIELDS:
            getattr(self, name)[: self.size] = state[name]


# ---------------------------------------------------------------- the update's two passes
def critic_pass(agent, buffer, minibatches, alpha, args) -> tuple:
    """Algorithm 1 lines 11-15: one critic step on each minibatch of B. Returns the last step's loss and Q(s, a)."""
    for idx in minibatches:
        minibatch = buffer.get(idx)
        qf_loss, q_values = agent.critic_loss(agent.critics, agent.actor, minibatch, args.gamma, alpha, args.min_target)
        agent.critic_optimizer.zero_grad(set_to_none=True)
        qf_loss.backward()
        agent.critic_optimizer.step()
    return qf_loss, q_values


def actor_pass(agent, D: dict, advantages, args) -> dict:
    """Algorithm 1 lines 16-21 on the flat rollout D: one shuffled pass of minibatches, not draws from U(D).
    Departure: no gamma_t weight in the objective of line 20 (as PPO implementations generally). After each actor
    step, one temperature step of SAC's loss (§4.4) on a fresh sample's entropy, not in Algorithm 1. Returns the last
    minibatch's losses."""
    actor, log_alpha = agent.actor, agent.log_alpha
    perm = torch.randperm(len(advantages), device=advantages.device)
    for start in range(0, len(advantages), args.minibatch_size):
        idx = perm[start : start + args.minibatch_size]
        mean, log_std = actor(D["obs"][idx])
        newlogp = actor.log_prob(mean, log_std, D["u"][idx])
        pg_loss, approx_kl, clipfrac = ppo_policy_loss(newlogp, D["logp"][idx], advantages[idx], args.clip_coef)
        agent.actor_optimizer.zero_grad(set_to_none=True)
        pg_loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
        agent.actor_optimizer.step()
        with torch.no_grad():
            u_fresh = mean + log_std.exp() * torch.randn_like(mean)
            entropy = -actor.log_prob(mean, log_std, u_fresh).mean()
        losses = {"policy_loss": pg_loss, "approx_kl": approx_kl, "clipfrac": clipfrac, "entropy": entropy}
        if agent.alpha_optimizer is not None:
            alpha_loss = log_alpha * (entropy - agent.target_entropy)
            agent.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            agent.alpha_optimizer.step()
            with torch.no_grad():
                log_alpha.clamp_(min=math.log(args.alpha_min))
            losses["alpha_loss"] = alpha_loss
    return losses


# ---------------------------------------------------------------- acting, collecting, evaluating
def collect_rollout(envs, actor, next_obs: np.ndarray, steps_per_env: int, device):
    """Returns the on-policy batch D as [T, N, ...] tensors, the observation to continue from, and (return,
    length, env steps into the rollout) of every episode that ended. With SAME_STEP autoreset each
    stored transition is a real env step, and s' is the true final observation where an episode ended.
    Algorithm 1 lines 3-9; D also holds each stored sample u_t's policy action x_t and log pi(x_t|s_t)."""
    n = envs.num_envs
    obs_dim, act_dim = next_obs.shape[1], envs.single_action_space.shape[0]
    D = {
        "obs": np.zeros((steps_per_env, n, obs_dim), np.float32),
        "u": np.zeros((steps_per_env, n, act_dim), np.float32),
        "rewards": np.zeros((steps_per_env, n), np.float32),
        "next_obs": np.zeros((steps_per_env, n, obs_dim), np.float32),
        "terminations": np.zeros((steps_per_env, n), np.float32),
        "dones": np.zeros((steps_per_env, n), np.float32),
    }
    episodes, policy = [], NumpyActor(actor)
    noise = torch.randn(steps_per_env, n, act_dim, device=device).cpu().numpy()  # torch's RNG, drawn up front
    for t in range(steps_per_env):
        mean, log_std = policy(next_obs)
        D["obs"][t], D["u"][t] = next_obs, mean + np.exp(log_std) * noise[t]  # u ~ N(mean, std)
        next_obs, reward, terminated, truncated, infos = envs.step(policy.env_action(policy.squash(D["u"][t])))
        D["rewards"][t], D["terminations"][t], D["dones"][t] = reward, terminated, terminated | truncated
        D["next_obs"][t] = next_obs
        if "_final_obs" in infos:
            for i in np.flatnonzero(infos["_final_obs"]):
                D["next_obs"][t, i] = infos["final_obs"][i]
                episode = infos["final_info"]["episode"]
                episodes.append((float(episode["r"][i]), int(episode["l"][i]), (t + 1) * n))
    batch = {k: torch.as_tensor(v, device=device) for k, v in D.items()}
    with torch.no_grad():  # log pi(x_t|s_t) of the stored u, by the torch actor the actor pass compares it with
        batch["logp"] = actor.log_prob(*actor(batch["obs"]), batch["u"])
        batch["actions"] = actor.squash(batch["u"])
    return batch, next_obs, episodes


EVAL_SEED_OFFSET = 10_000  # evaluation episodes never share reset seeds with training


def evaluate(actor, eval_env, episodes: int, seed: int) -> list:
    """Deterministic evaluation, action = tanh(mean) rescaled to the Box, observations as the env gives them;
    episode i starts from reset(seed=seed + 10000 + i)."""
    policy, returns = NumpyActor(actor), []
    for i in range(episodes):
        obs, _ = eval_env.reset(seed=seed + EVAL_SEED_OFFSET + i)
        done, total = False, 0.0
        while not done:
            action = policy.env_action(policy.squash(policy(obs[None])[0]))[0]
            obs, reward, terminated, truncated, _ = eval_env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def make_eval_env(args: Args, run_name: str) -> gym.Env:
    if not args.capture_video:
        return make_env(args.env_id)
    env = make_env(args.env_id, render_mode="rgb_array")
    return gym.wrappers.RecordVideo(env, f"videos/{run_name}", episode_trigger=lambda k: k % args.eval_episodes == 0)


def compiled(fns: tuple, device) -> tuple:
    """--compile (its gain and cost: Args.compile): torch.compile of fns. CPU inductor needs a C++ compiler: without
    one, fns stay eager, with a warning."""
    from torch._inductor import cpp_builder

    if torch.device(device).type == "cpu":
        try:
            cpp_builder.get_cpp_compiler()
        except Exception as e:
            print(f"warning: --compile runs eager: {e}", file=sys.stderr)
            return fns
    # torch's own draws, so a compiled run departs from an eager one by rounding only; tanh in Tanh's form, not Sleef's
    options = {"fallback_random": True, "cpp.use_decompose_tanh": True}
    return tuple(torch.compile(fn, options=options) for fn in fns)


def build(args: Args, obs_dim: int, action_space: gym.spaces.Box, device) -> SimpleNamespace:
    """The actor, the critics and the temperature of a run with these args, each with its Adam optimiser (Table 2),
    and the critic loss and soft value the update runs (compiled with --compile)."""
    act_dim = int(np.prod(action_space.shape))
    actor = Actor(obs_dim, action_space, args.hidden_size, args.layer_norm, args.bounded_actions).to(device)
    critics = Critics(obs_dim, act_dim, args.num_critics, args.hidden_size, args.layer_norm).to(device)
    fused = dict(fused=True) if torch.device(device).type in ("cpu", "cuda") else {}
    # the temperature alpha (§4.3-4.4) is one of three: tuned from 1.0 (the default), fixed (--alpha) or 0
    # (--no-entropy, the only place that flag acts); log alpha = -inf is alpha = 0, so alpha = exp(log alpha) always
    tuned = args.entropy and args.alpha is None
    alpha = 1.0 if tuned else args.alpha if args.entropy else 0.0
    log_alpha = torch.tensor(math.log(alpha) if alpha > 0 else -math.inf, device=device, requires_grad=tuned)
    fns = (critic_loss, soft_value)
    agent_critic_loss, agent_soft_value = compiled(fns, device) if args.compile else fns
    return SimpleNamespace(
        actor=actor,
        critics=critics,
        log_alpha=log_alpha,
        target_entropy=-args.target_entropy_scale * act_dim,
        actor_optimizer=optim.Adam(actor.parameters(), lr=args.learning_rate, betas=(0.9, 0.999), **fused),
        critic_optimizer=optim.Adam(critics.parameters(), lr=args.learning_rate, betas=(0.9, 0.999), **fused),
        alpha_optimizer=optim.Adam([log_alpha], lr=args.learning_rate) if tuned else None,  # None: not tuned
        critic_loss=agent_critic_loss,
        soft_value=agent_soft_value,
    )


def load_checkpoint(path: str, device):
    """Rebuilds the actor and the critics from a --save-model file; returns the agent with the training args."""
    ckpt = load_torch_file(path, "--eval-checkpoint", device)
    try:
        saved = Args(**ckpt["args"])
    except Exception as e:  # another script's checkpoint
        raise SystemExit(f"error: cannot load --eval-checkpoint {path!r} as a {SCRIPT} --save-model file: {e!r}")
    env = make_env(saved.env_id)
    agent = build(saved, env.observation_space.shape[0], env.action_space, device)
    env.close()
    agent.actor.load_state_dict(ckpt["actor"])
    agent.critics.load_state_dict(ckpt["critics"])
    return agent, saved


# ---------------------------------------------------------------- training
def train(args: Args, device, resume=None, stop=None) -> SimpleNamespace:
    """Algorithm 1 for --total-timesteps env steps, from scratch or from resume = (checkpoint, its path) on.
    A signal in stop (stop_signals()) ends the run after its current update, with a checkpoint."""
    run = Run(args, resume, stop)  # the run's name and folder, its counters, writer and checkpoints; seeds every RNG
    envs, eval_env = make_vector_env(args.env_id, args.num_envs), make_eval_env(args, run.name)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    agent = build(args, obs_dim, envs.single_action_space, device)
    actor, critics, log_alpha = agent.actor, agent.critics, agent.log_alpha
    buffer = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)
    next_obs, _ = envs.reset(seed=args.seed)
    next_obs = run.start(envs, eval_env, next_obs, {"agent": agent, "buffer": buffer})  # on resume: all restored
    steps_per_env = args.num_steps // args.num_envs

    for _ in run.iterations(args.total_timesteps // args.num_steps, args.num_steps):
        # ---- rollout (Algorithm 1 lines 2-9): D is this rollout, B keeps the last buffer_size transitions
        with run.timed("rollout"):
            D, next_obs, episodes = collect_rollout(envs, actor, next_obs, steps_per_env, device)
            flat = {k: v.reshape(args.num_steps, *v.shape[2:]) for k, v in D.items()}
            if not args.off_policy_critic:
                buffer.clear()
            buffer.add(flat["obs"], flat["actions"], flat["rewards"], flat["next_obs"], flat["terminations"])
        run.count(args.num_steps, episodes)

        for epoch in range(args.update_epochs):
            # ---- critic pass over B (Algorithm 1 lines 11-15), its N_c the authors' (critic_minibatches)
            alpha = log_alpha.detach().exp()  # the temperature in effect: tuned, fixed, or 0 (--no-entropy)
            minibatches = critic_minibatches(len(buffer), args.minibatch_size, args.min_critic_minibatches, device)
            with run.timed("critic"):
                qf_loss, q_values = critic_pass(agent, buffer, minibatches, alpha, args)

            # ---- soft advantages on D (Algorithm 1 lines 17-19, eq. 5 and soft GAE) with the updated critics.
            # Departure: once per epoch, with the actor as the epoch starts, not inside the actor loop (as the
            # authors' code). The soft reward's alpha log pi(a_t|s_t) is the behaviour policy's, stored at collection
            # (as the authors do): the surrogate (eq. 3) estimates the advantage of the policy that collected D
            with run.timed("advantage"), torch.no_grad():
                n = args.num_action_samples
                soft_v = partial(soft_values, critics, actor, alpha=alpha, num_samples=n, value_fn=agent.soft_value)
                values, next_values = bootstrap_values(soft_v, D["obs"], D["next_obs"], D["terminations"], D["dones"])
                alpha_logp = alpha * D["logp"]
                q_taken = critics(D["obs"], D["actions"]).mean(0)
                gae_inputs = (q_taken, alpha_logp, D["rewards"], values, next_values, D["terminations"], D["dones"])
                advantages = soft_gae(*gae_inputs, args.gamma, args.gae_lambda).reshape(-1)

            # ---- actor pass over D (Algorithm 1 lines 16-21) and the temperature's steps (departures: actor_pass)
            with run.timed("actor"):
                actor_out = actor_pass(agent, flat, advantages, args)

        # ---- how well the critics fit D after the last critic pass: Q-bar(s_t, a_t) against the soft return
        # G_t = r_t - alpha log pi_t + gamma (1 - term_t) G_{t+1}, bootstrapped from V at cuts (soft GAE at lam = 1)
        with torch.no_grad():
            soft_return = values + soft_gae(*gae_inputs, args.gamma, 1.0)

        # ---- log (CleanRL's keys, once per update: the hot loops never call .item()), evaluate, checkpoint
        critic_steps = args.update_epochs * len(minibatches)
        out_of_bounds_fraction, out_of_bounds_error = out_of_bounds(flat["actions"])  # 0, 0 for the tanh actor
        run.log(
            {
                "charts/out_of_bounds_fraction": out_of_bounds_fraction,
                "charts/out_of_bounds_error": out_of_bounds_error,
                "losses/explained_variance": explained_variance(q_taken, soft_return),
                "charts/critic_minibatches": len(minibatches),
                "charts/learning_rate": args.learning_rate,
                "charts/buffer_size": len(buffer),
                "losses/qf_loss": qf_loss.item() / args.num_critics,
                "losses/qf_values": q_values.mean().item(),
                **{f"losses/{k}": v.item() for k, v in actor_out.items()},  # policy_loss ... entropy, alpha_loss
                "losses/alpha": log_alpha.exp().item(),
                "losses/advantage_mean": advantages.mean().item(),
                "losses/advantage_std": advantages.std().item(),
                "time/critic_step_ms": 1000 * run.timings["critic"] / critic_steps,
            }
        )
        run.evaluate(lambda: evaluate(actor, eval_env, args.eval_episodes, args.seed))
        run.end_iteration(next_obs)

    return run.finish({"actor": actor.state_dict(), "critics": critics.state_dict(), "log_alpha": log_alpha.detach()})


def main(argv=None):
    args, resume = tyro.cli(Args, args=argv), None
    if args.resume:
        args, *resume = load_resume(args.resume, argv)
    check_args(args)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    if args.eval_checkpoint:
        agent, saved = load_checkpoint(args.eval_checkpoint, device)
        returns = evaluate(agent.actor, make_env(saved.env_id), args.eval_episodes, args.seed)
        print(f"eval/episodic_return={np.mean(returns):.6f} std={np.std(returns):.6f} episodes={len(returns)}")
        return SimpleNamespace(eval_returns=returns, agent=agent)
    with stop_signals() as stop:
        return train(args, device, resume, stop)


# ============ run plumbing, the same text in every script: nothing below this line touches the algorithm ============
CHECKPOINT = "checkpoint.pt"
SCRIPT = os.path.basename(__file__)  # a checkpoint names the script that wrote it
# flags a resumed run may change: none of them touches the mathematics or the run's outputs
RESUME_MAY_CHANGE = ("resume", "progress_bar", "checkpoint_every", "track", "wandb_project_name", "wandb_entity")
# what a MuJoCo env reads of the previous step before it steps (Ant's and Humanoid's xpos and xipos, for their
# velocities): after mj_setState and mj_forward these would hold the restored step's kinematics, not the last one's
MUJOCO_DERIVED = tuple("xpos xquat xmat xipos ximat subtree_com cinert cvel cacc cfrc_int cfrc_ext".split())
# what a checkpoint keeps of a Run, by attribute name
RUN_COUNTERS = ("global_step", "next_eval", "eval_returns", "eval_history", "last_return", "wandb_id")


class Run:
    """One training run's bookkeeping, apart from its algorithm: the run's name and folder, the env-step counter, the
    evaluation and checkpoint schedules, the writer, wandb, the progress bar, the phase timings and the stop signal.
    train() hands start() the objects a checkpoint must hold and calls end_iteration() after each of its iterations
    (an update of PPO+, PPO or TRPO; one env step and its gradient step in SAC)."""

    def __init__(self, args, resume=None, stop=None):
        """A new run's name and folder, or the resumed one's (resume = (checkpoint, its path)); seeds every RNG.
        stop is stop_signals()' dict: once a signal sets stop["signal"], the run checkpoints and exits."""
        self.args, self.stop, self.timings = args, {} if stop is None else stop, {}
        self.ckpt, self.ckpt_path = resume or (None, None)
        if self.ckpt:
            self.name, self.dir = self.ckpt["run_name"], os.path.dirname(self.ckpt_path)
        else:
            self.name = f"{args.env_id.replace('/', '_')}__{args.exp_name}__{args.seed}__{int(time.time())}"
            self.dir = f"runs/{self.name}"
            self.ckpt_path = f"{self.dir}/{CHECKPOINT}"
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        torch.backends.cudnn.deterministic = args.torch_deterministic
        self.global_step, self.next_eval, self.eval_returns, self.eval_history = 0, args.eval_every, [], []
        self.last_return, self.wandb_id, self.last = float("nan"), None, False

    def start(self, envs, eval_env, next_obs: np.ndarray, state: dict) -> np.ndarray:
        """Takes the envs, their reset observation and `state`, the algorithm's stateful objects by name (build()'s
        agent, buffers, dicts of its own counters). On resume restores each of them, the envs, the counters and the RNGs
        from the checkpoint. Where the envs start from a reset (a new run, or a resumed one whose envs cannot be
        restored: not MuJoCo), each object of `state` with a reset_observation() (a normaliser) first maps the reset
        observation. Opens wandb and the writer. Returns the observation to act from."""
        self.envs, self.eval_env, self.state, elapsed, reset = envs, eval_env, state, 0.0, True
        if self.ckpt:  # the RNGs last, after build() drew from them
            missing = [name for name in state if name not in self.ckpt]
            if missing:
                older = f"it holds no {', '.join(missing)}: a checkpoint of an older {SCRIPT}"
                raise SystemExit(f"error: cannot resume from {self.ckpt_path!r}: {older}")
            for name, obj in state.items():
                set_state(obj, self.ckpt[name])
            next_obs = set_vector_env_state(envs, self.ckpt["envs"])
            reset = not all("mujoco" in env for env in self.ckpt["envs"]["envs"])
            for k in RUN_COUNTERS:
                setattr(self, k, self.ckpt[k])
            elapsed = self.ckpt["elapsed"]
            set_rng_states(self.ckpt["rng"])
            print(f"resuming {self.dir} at step {self.global_step}", flush=True)
        for obj in (o for v in state.values() for o in (vars(v).values() if isinstance(v, SimpleNamespace) else [v])):
            if reset and hasattr(obj, "reset_observation"):
                next_obs = obj.reset_observation(next_obs)
        args = self.args
        if args.track:
            import wandb

            # the event files' root is the run's folder, so wandb's keys are the tags (charts/SPS, not
            # {run name}/charts/SPS), and wandb does not wait 10 s to infer it. Patched anew for each run of a process.
            wandb.tensorboard.unpatch()
            wandb.tensorboard.patch(root_logdir=self.dir)
            self.wandb_id = wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                sync_tensorboard=True,
                config=vars(args),
                name=self.name,
                save_code=True,
                id=self.wandb_id,  # None: wandb makes a fresh run's id, and the checkpoint keeps it
                resume="allow",
            ).id
        # on resume, the events the stopped run logged after its checkpoint are dropped: no step appears twice
        self.writer = resumable_writer(self.dir, self.global_step if self.ckpt else None)
        if not self.ckpt:
            table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
            self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
        every = args.checkpoint_every
        self.next_checkpoint = (self.global_step // every + 1) * every if every else None
        self.start_time = time.time() - elapsed
        return next_obs

    def iterations(self, num_iterations: int, steps_per_iteration: int):
        """The iterations left to run, counted from 0, each of steps_per_iteration env steps; `last` marks the final."""
        total = num_iterations * steps_per_iteration
        self.bar = tqdm(total=total, initial=self.global_step, disable=not self.args.progress_bar, unit="step")
        for iteration in range(self.global_step // steps_per_iteration, num_iterations):
            self.last = iteration == num_iterations - 1
            yield iteration

    @contextmanager
    def timed(self, phase: str):
        """Adds the wall time of the block to the phase's seconds since the last log (logged as time/{phase}_s)."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[phase] = self.timings.get(phase, 0.0) + time.perf_counter() - start

    def elapsed(self) -> float:
        """The run's wall time in seconds, its stopped segments' included."""
        return time.time() - self.start_time

    def sps(self) -> int:
        return int(self.global_step / self.elapsed())

    def count(self, env_steps: int, episodes) -> None:
        """Logs each episode that ended, as (return, length, env steps into these env_steps), at the env step it ended
        on, then counts the env steps."""
        for ep_return, ep_length, steps_in in episodes:
            self.writer.add_scalar("charts/episodic_return", ep_return, self.global_step + steps_in)
            self.writer.add_scalar("charts/episodic_length", ep_length, self.global_step + steps_in)
            self.last_return = ep_return
        self.global_step += env_steps

    def log(self, scalars: dict) -> None:
        """Writes scalars, the phase timings since the last log and charts/SPS at the current env step."""
        timings = {f"time/{phase}_s": seconds for phase, seconds in self.timings.items()}
        for tag, value in {**scalars, **timings, "charts/SPS": self.sps()}.items():
            self.writer.add_scalar(tag, value, self.global_step)
        self.timings = {}
        self.show()

    def evaluate(self, policy_returns) -> None:
        """Every --eval-every env steps and at the end: logs the mean and std of policy_returns(), the returns of the
        deterministic evaluation episodes; without a progress bar, prints one line (benchmark.sh's logs)."""
        if self.global_step < self.next_eval and not self.last:
            return
        self.eval_returns = policy_returns()
        self.writer.add_scalar("eval/episodic_return", np.mean(self.eval_returns), self.global_step)
        self.writer.add_scalar("eval/episodic_return_std", np.std(self.eval_returns), self.global_step)
        self.eval_history.append((self.global_step, float(np.mean(self.eval_returns))))
        if not self.args.progress_bar:
            mean = np.mean(self.eval_returns)
            print(f"global_step={self.global_step} eval/episodic_return={mean:.2f} SPS={self.sps()}", flush=True)
        while self.next_eval <= self.global_step:
            self.next_eval += self.args.eval_every
        self.show()

    def show(self) -> None:
        """The progress bar: env steps, SPS, the last training episode's return and the last evaluation's."""
        self.bar.update(self.global_step - self.bar.n)
        last_eval = np.mean(self.eval_returns) if self.eval_returns else float("nan")
        self.bar.set_postfix(SPS=self.sps(), ret=f"{self.last_return:.1f}", eval=f"{last_eval:.1f}")

    def end_iteration(self, next_obs: np.ndarray) -> None:
        """A checkpoint every --checkpoint-every env steps and when a signal asks to stop; then, if one did, the exit
        (130 or 143). The last iteration does neither: the run ends, and finish() follows."""
        if self.last:
            return
        every = self.args.checkpoint_every
        if self.stop or (every and self.global_step >= self.next_checkpoint):
            self.write_checkpoint(next_obs)
            while every and self.next_checkpoint <= self.global_step:
                self.next_checkpoint += every
        if self.stop:
            name = signal.Signals(self.stop["signal"]).name
            print(f"stopped by {name} at step {self.global_step}: go on with --resume {self.dir}", file=sys.stderr)
            self.close()
            raise SystemExit(128 + self.stop["signal"])

    def write_checkpoint(self, next_obs: np.ndarray) -> None:
        start = time.perf_counter()
        self.writer.flush()  # the events up to this step are on disk before the checkpoint that purges the later ones
        save_atomic(
            {
                "script": SCRIPT,
                "args": asdict(self.args),
                "run_name": self.name,
                **{k: getattr(self, k) for k in RUN_COUNTERS},
                "elapsed": self.elapsed(),
                **{name: state_of(obj) for name, obj in self.state.items()},
                "envs": vector_env_state(self.envs, next_obs),
                "rng": rng_states(),
            },
            self.ckpt_path,
        )
        size, seconds = os.path.getsize(self.ckpt_path) / 1e6, time.perf_counter() - start
        tqdm.write(f"checkpoint at step {self.global_step}: {self.ckpt_path}, {size:.1f} MB in {seconds:.2f} s")

    def finish(self, model: dict) -> SimpleNamespace:
        """With --save-model, saves model (state dicts) with the args, the env steps and the last evaluation's mean
        return to runs/{run_name}/{exp_name}.cleanrl_model. Closes everything, removes the completed run's checkpoint
        (nothing is left to resume) and returns the run's outcome and the algorithm's objects, by start()'s names."""
        if self.args.save_model:
            path = f"{self.dir}/{self.args.exp_name}.cleanrl_model"
            saved = {"global_step": self.global_step, "eval_return": float(np.mean(self.eval_returns))}
            torch.save({"args": asdict(self.args), **model, **saved}, path)
            print(f"model saved to {path}")
        self.close()
        if os.path.exists(self.ckpt_path):
            os.remove(self.ckpt_path)
        outcome = dict(eval_returns=self.eval_returns, eval_history=self.eval_history, global_step=self.global_step)
        return SimpleNamespace(run_dir=self.dir, args=self.args, **outcome, **self.state)

    def close(self) -> None:
        self.bar.close()
        self.envs.close()
        self.eval_env.close()
        self.writer.close()
        if self.args.track:
            import wandb

            wandb.finish()


def load_torch_file(path: str, what: str, device="cpu") -> dict:
    """torch.load with weights_only=True: tensors, numbers, strings and plain containers only, so a file that
    carries code is refused and its code never runs. Any failure is one error line."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as e:  # it names what it refused: "... GLOBAL posix.system ..."
        refused = next((line.strip() for line in str(e).splitlines() if "GLOBAL" in line), None)
        if refused:
            raise SystemExit(f"error: refusing {what} {path!r}: it holds more than tensors and plain data ({refused})")
        raise SystemExit(f"error: cannot load {what} {path!r}: it is not a torch file, or it is torn")
    except Exception as e:  # no such file, or a torn one
        raise SystemExit(f"error: cannot load {what} {path!r}: {type(e).__name__}: {str(e).split('. ')[0]}")


def save_atomic(obj: dict, path: str) -> None:
    """Writes a temporary file, flushes and fsyncs it, then renames it over path: a kill at any moment leaves the
    old file or the new one, never a torn one."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a crash of the machine
    finally:
        os.close(dir_fd)


def state_of(obj):
    """A stateful object as plain data: build()'s namespace entry by entry, keeping what has a state (networks,
    optimisers, normalisers, tensors; the rest build() makes again from the args); a dict of the algorithm's own
    counters as it is; anything else by its state_dict()."""
    if isinstance(obj, SimpleNamespace):
        return {k: state_of(v) for k, v in vars(obj).items() if hasattr(v, "state_dict") or torch.is_tensor(v)}
    if isinstance(obj, dict):
        return {k: v.detach().clone() if torch.is_tensor(v) else v for k, v in obj.items()}
    return obj.state_dict() if hasattr(obj, "state_dict") else obj.detach().clone()


def set_state(obj, state) -> None:
    """Restores state_of(obj) into obj, in place."""
    if isinstance(obj, SimpleNamespace):
        for k, v in vars(obj).items():
            if hasattr(v, "state_dict") or torch.is_tensor(v):
                set_state(v, state[k])
    elif isinstance(obj, dict):
        obj.clear()
        obj.update(state)
    elif hasattr(obj, "load_state_dict"):
        obj.load_state_dict(state)
    else:
        with torch.no_grad():
            obj.copy_(state)


def numpy_rng_state(rng) -> dict:
    """A NumPy Generator's or RandomState's state as plain data (MT19937's key array as a list)."""
    state = rng.bit_generator.state if isinstance(rng, np.random.Generator) else rng.get_state(legacy=False)
    if "key" in state["state"]:
        state = {**state, "state": {**state["state"], "key": state["state"]["key"].tolist()}}
    return state


def set_numpy_rng_state(rng, state: dict) -> None:
    if "key" in state["state"]:
        state = {**state, "state": {**state["state"], "key": np.array(state["state"]["key"], dtype=np.uint32)}}
    if isinstance(rng, np.random.Generator):
        rng.bit_generator.state = state
    else:
        rng.set_state(state)


def rng_states() -> dict:
    """Python's, NumPy's and torch's global RNG states as plain data."""
    return {
        "python": random.getstate(),
        "numpy": numpy_rng_state(np.random.mtrand._rand),  # the RandomState behind np.random.*
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_states(state: dict) -> None:
    random.setstate(state["python"])
    set_numpy_rng_state(np.random.mtrand._rand, state["numpy"])
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def wrapper_chain(env: gym.Env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env
    yield env


def env_state(env: gym.Env) -> dict:
    """One training env as plain data: its RNG and its action space's, the TimeLimit and RecordEpisodeStatistics
    counters and, for MuJoCo, the physics: the integration state (mj_getState) and the derived arrays above."""
    from gymnasium.envs.mujoco import MujocoEnv

    state = {
        "np_random": numpy_rng_state(env.unwrapped.np_random),
        "action_space": numpy_rng_state(env.action_space.np_random),
    }
    for w in wrapper_chain(env):
        if isinstance(w, gym.wrappers.TimeLimit):
            state["elapsed_steps"] = w._elapsed_steps
        if isinstance(w, gym.wrappers.RecordEpisodeStatistics):
            queues = (w.time_queue, w.return_queue, w.length_queue)
            state["episode"] = (
                int(w.episode_count),
                float(w.episode_returns),
                int(w.episode_lengths),
                *([float(x) for x in queue] for queue in queues),
            )
    base = env.unwrapped
    if isinstance(base, MujocoEnv):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, physics, spec)
        state["mujoco"] = {
            "integration": torch.as_tensor(physics),
            **{k: torch.as_tensor(getattr(base.data, k).copy()) for k in MUJOCO_DERIVED},
        }
    return state


def set_env_state(env: gym.Env, state: dict) -> bool:
    """Restores env_state(); False where the env's own state cannot be restored (not MuJoCo): reset it then."""
    set_numpy_rng_state(env.unwrapped.np_random, state["np_random"])
    set_numpy_rng_state(env.action_space.np_random, state["action_space"])
    for w in wrapper_chain(env):
        if isinstance(w, gym.wrappers.TimeLimit):
            w._elapsed_steps = state["elapsed_steps"]
        if isinstance(w, gym.wrappers.RecordEpisodeStatistics):
            w.episode_count, w.episode_returns, w.episode_lengths, times, returns, lengths = state["episode"]
            for queue, values in zip((w.time_queue, w.return_queue, w.length_queue), (times, returns, lengths)):
                queue.clear()
                queue.extend(values)
            w.episode_start_time = time.perf_counter()
    if "mujoco" not in state:
        return False
    import mujoco

    base, saved = env.unwrapped, state["mujoco"]
    mujoco.mj_setState(base.model, base.data, saved["integration"].numpy(), mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(base.model, base.data)
    for k in MUJOCO_DERIVED:
        getattr(base.data, k)[...] = saved[k].numpy()
    return True


def vector_env_state(envs: gym.vector.SyncVectorEnv, obs: np.ndarray) -> dict:
    return {
        "obs": torch.as_tensor(obs),
        "action_space": numpy_rng_state(envs.action_space.np_random),
        "envs": [env_state(env) for env in envs.envs],
    }


def set_vector_env_state(envs: gym.vector.SyncVectorEnv, state: dict) -> np.ndarray:
    """Restores vector_env_state() and returns the observation to act from. Where an env cannot be restored exactly
    (DM-Control), all envs are reset from their restored RNGs: the episodes in progress are dropped, never stored."""
    set_numpy_rng_state(envs.action_space.np_random, state["action_space"])
    exact = all([set_env_state(env, s) for env, s in zip(envs.envs, state["envs"])])
    if exact:
        return state["obs"].numpy()
    print("resume: these envs cannot be restored exactly (not MuJoCo): their episodes in progress are dropped")
    obs, _ = envs.reset()
    return obs


def load_resume(path: str, argv) -> tuple:
    """--resume PATH (a checkpoint, or a run folder holding one) -> (the run's stored args, with only the flags of
    RESUME_MAY_CHANGE taken from the command line; the checkpoint; its path). Any other flag given on the command
    line that differs from the stored one, another script's checkpoint or a torn file is one error line."""
    ckpt_path = os.path.join(path, CHECKPOINT) if os.path.isdir(path) else path
    ckpt = load_torch_file(ckpt_path, "--resume")
    if not isinstance(ckpt, dict) or ckpt.get("script") != SCRIPT:
        other = ckpt.get("script", "no script") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise SystemExit(f"error: --resume {ckpt_path!r} is not a checkpoint of {SCRIPT} (it is of {other})")
    try:
        stored = Args(**ckpt["args"])
    except TypeError as e:
        raise SystemExit(f"error: --resume {ckpt_path!r} was written with other flags than this {SCRIPT} has: {e}")
    given = tyro.cli(Args, args=argv, default=stored)  # what is not on the command line keeps the stored value
    changed = [
        f.name
        for f in fields(Args)
        if f.name not in RESUME_MAY_CHANGE and getattr(given, f.name) != getattr(stored, f.name)
    ]
    if changed:
        flags = ", ".join(
            f"--{n.replace('_', '-')} {getattr(given, n)} (the run's: {getattr(stored, n)})" for n in changed
        )
        raise SystemExit(f"error: --resume continues a run with its own flags; these differ: {flags}")
    return replace(stored, **{n: getattr(given, n) for n in RESUME_MAY_CHANGE}), ckpt, ckpt_path


def resumable_writer(run_dir: str, checkpoint_step: Optional[int]) -> SummaryWriter:
    """The run's tensorboard writer; on resume it drops the events logged after the checkpoint (purge_step), and
    its file, named after the second it is made, must sort after the stopped run's: tensorboard reads in name order."""
    if checkpoint_step is None:
        return SummaryWriter(run_dir)
    made = [int(f.split(".")[3]) for f in os.listdir(run_dir) if f.startswith("events.out.tfevents.")]
    while made and max(made) >= int(time.time()):
        time.sleep(0.05)
    return SummaryWriter(run_dir, purge_step=checkpoint_step + 1)


@contextmanager
def stop_signals():
    """SIGTERM and SIGINT set stop["signal"]; the run checkpoints and exits at the end of its current iteration."""
    stop = {}
    previous = {
        s: signal.signal(s, lambda signum, frame: stop.setdefault("signal", signum))
        for s in (signal.SIGTERM, signal.SIGINT)
    }
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


if __name__ == "__main__":
    main()
