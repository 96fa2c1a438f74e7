# SAC baseline: Soft Actor-Critic with automatic temperature (Haarnoja et al. 2018, "Soft Actor-Critic
# Algorithms and Applications"), the mathematics of CleanRL's `sac_continuous_action.py`, made correct for
# gymnasium >= 1.0, with a numerically stable tanh log-prob, the PPO+ evaluation protocol, and a faster update.
# CleanRL-style single file: it imports nothing from the other scripts. Usage, flags and what is logged: README.md.
import math
import os
import pickle
import random
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields, replace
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

    # Algorithm specific arguments (defaults: CleanRL's sac_continuous_action.py)
    env_id: str = "Hopper-v5"
    """the id of the environment (MuJoCo-v5, or DM-Control as `dm_control/dog-stand-v0`)"""
    total_timesteps: int = 1000000
    """total timesteps of the experiments"""
    num_envs: int = 1
    """the number of parallel game environments (one gradient step per vector step, as CleanRL)"""
    buffer_size: int = 1000000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """target smoothing coefficient (Polyak)"""
    batch_size: int = 256
    """the batch size of sample from the replay memory"""
    learning_starts: int = 5000
    """timestep to start learning; the steps before it take uniformly random actions"""
    policy_lr: float = 3e-4
    """the learning rate of the policy network optimizer"""
    q_lr: float = 1e-3
    """the learning rate of the Q network optimizer and of the temperature (as CleanRL)"""
    policy_frequency: int = 2
    """the frequency of training policy (delayed): every this many steps, this many actor updates"""
    target_network_frequency: int = 1
    """the frequency of updates for the target networks"""
    alpha: float = 0.2
    """entropy regularization coefficient (used only with --no-autotune)"""
    autotune: bool = True
    """automatic tuning of the entropy coefficient towards the target entropy -scale * action_dim"""
    target_entropy_scale: float = 1.0
    """the target entropy is -scale * action_dim nats of the env action (CleanRL: 1.0; the PPO+ authors' SAC: 0.5)"""
    hidden_size: int = 256
    """the width of the two hidden layers of the actor and of each critic"""
    eval_every: int = 20000
    """evaluate the deterministic policy every this many env steps"""
    eval_episodes: int = 10
    """the number of evaluation episodes"""
    log_every: int = 100
    """log the losses every this many vector steps (the only place the update leaves the tensors)"""


def check_args(args: Args) -> None:
    """Refuses flag values that cannot work, with one line each, before anything is built."""
    problems = [
        (args.seed < 0, "--seed must be non-negative"),
        (args.threads is not None and args.threads < 1, "--threads must be at least 1"),
        (args.num_envs < 1 or args.batch_size < 1, "--num-envs and --batch-size must be positive"),
        # updates start once the env steps before a vector step, iteration * num_envs, exceed --learning-starts
        (
            (-(-args.total_timesteps // max(args.num_envs, 1)) - 1) * args.num_envs <= args.learning_starts,
            f"--total-timesteps {args.total_timesteps} must exceed --learning-starts {args.learning_starts}: "
            "no update would run",
        ),
        (args.learning_starts < 0, "--learning-starts must be non-negative"),
        (
            args.buffer_size < max(args.batch_size, args.num_envs),
            f"--buffer-size {args.buffer_size} must hold one batch (--batch-size {args.batch_size}) "
            "and one row per env",
        ),
        (args.hidden_size < 1, "--hidden-size must be positive"),
        (
            args.policy_frequency < 1 or args.target_network_frequency < 1,
            "--policy-frequency and --target-network-frequency must be at least 1",
        ),
        (not 0.0 < args.tau <= 1.0, "--tau must lie in (0, 1]"),
        (not 0.0 <= args.gamma < 1.0, "--gamma must lie in [0, 1)"),
        (not (args.policy_lr > 0 and args.q_lr > 0), "--policy-lr and --q-lr must be positive"),
        (args.alpha < 0, "--alpha must be non-negative"),
        (not math.isfinite(args.target_entropy_scale), "--target-entropy-scale must be finite"),
        (
            args.eval_every < 1 or args.eval_episodes < 1 or args.log_every < 1,
            "--eval-every, --eval-episodes and --log-every must be positive",
        ),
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
            f"error: {env_id} has a {type(env.action_space).__name__} action space; SAC needs a continuous Box"
        )
    if not (np.isfinite(env.action_space.low).all() and np.isfinite(env.action_space.high).all()):
        raise SystemExit(f"error: {env_id} has unbounded actions; SAC rescales tanh actions to finite Box bounds")
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    space = env.observation_space
    float32_space = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
    env = gym.wrappers.TransformObservation(env, lambda obs: obs.astype(np.float32), float32_space)
    return gym.wrappers.RecordEpisodeStatistics(env)


def make_vector_env(env_id: str, num_envs: int) -> gym.vector.VectorEnv:
    """SAME_STEP autoreset: a done step returns the reset observation and the true final one in infos,
    so no stored transition ever starts from a final observation or ends in a reset one."""
    return gym.vector.SyncVectorEnv(
        [lambda: make_env(env_id) for _ in range(num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )


# ---------------------------------------------------------------- networks
def linear_init_(weight: torch.Tensor, bias: torch.Tensor, fan_in: int) -> None:
    """nn.Linear's default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias (CleanRL's)."""
    bound = 1.0 / math.sqrt(fan_in)
    nn.init.uniform_(weight, -bound, bound)
    nn.init.uniform_(bias, -bound, bound)


LOG_STD_MAX = 2
LOG_STD_MIN = -5


class Actor(nn.Module):
    """CleanRL's actor: 256x256 ReLU trunk, mean and log-std heads, log-std squashed into [LOG_STD_MIN, LOG_STD_MAX]
    by tanh; u ~ N(mean, std) reparameterised, the policy's action is x = tanh(u) and the env's bias + scale * x."""

    def __init__(self, obs_dim: int, action_space: gym.spaces.Box, hidden: int):
        super().__init__()
        act_dim = int(np.prod(action_space.shape))
        self.fc1 = nn.Linear(obs_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc_mean = nn.Linear(hidden, act_dim)
        self.fc_logstd = nn.Linear(hidden, act_dim)
        low = torch.as_tensor(action_space.low, dtype=torch.float32)
        high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, obs: torch.Tensor):
        x = self.fc2(self.fc1(obs).relu_()).relu_()
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # From SpinUp / Denis Yarats
        return self.fc_mean(x), log_std

    def sample(self, obs: torch.Tensor):
        """u = mean + std * eps, the reparameterised pre-tanh sample, and log pi(a|s) of its env action a."""
        return self.sample_from(*self(obs))

    def sample_from(self, mean: torch.Tensor, log_std: torch.Tensor):
        u = mean + log_std.exp() * torch.randn_like(mean)
        return u, env_action_log_prob(mean, log_std, u, self.action_scale)

    def squash(self, u: torch.Tensor) -> torch.Tensor:
        return torch.tanh(u)

    def env_action(self, x: torch.Tensor) -> torch.Tensor:
        """The policy's action x in [-1, 1] -> the env's, bias + scale * x, inside the Box bounds."""
        return self.action_bias + self.action_scale * x

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """The env action a ~ pi(.|s) for a batch of observations, without the log-prob acting does not need."""
        mean, log_std = self(torch.as_tensor(obs, device=self.action_scale.device))
        return self.env_action(self.squash(mean + log_std.exp() * torch.randn_like(mean))).cpu().numpy()

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action bias + scale * tanh(mean)."""
        return self.env_action(self.squash(self(obs)[0]))


class BatchedLinear(nn.Module):
    """`n` independent linear layers applied as one batched matmul: [B, in] or [n, B, in] -> [n, B, out]. Weight k is
    the k-th network's nn.Linear weight transposed, initialised as nn.Linear's (CleanRL's)."""

    def __init__(self, n: int, fan_in: int, fan_out: int):
        super().__init__()
        weight, bias = torch.empty(n, fan_in, fan_out), torch.empty(n, 1, fan_out)
        linear_init_(weight, bias, fan_in)
        self.weight, self.bias = nn.Parameter(weight), nn.Parameter(bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x.expand(len(self.weight), *x.shape[-2:]), self.weight)


class Critics(nn.Module):
    """Both soft Q-networks Q_1, Q_2 (256x256 ReLU, CleanRL's SoftQNetwork) as one network of batched layers over
    the critic index: (s, a) [B, obs], [B, act] -> [2, B]; Q_k is exactly the separate critic with weights k."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, num_critics: int = 2):
        super().__init__()
        sizes = [obs_dim + act_dim, hidden, hidden, 1]
        layers = []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            layers += [BatchedLinear(num_critics, fan_in, fan_out), nn.ReLU(inplace=True)]  # in place, as CleanRL's
        self.net = nn.Sequential(*layers[:-1])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # files written before issue 34 held the layers as weights.i and biases.i: the same tensors, renamed
        for i in range(len(self.net) // 2 + 1):
            for old, new in ((f"weights.{i}", f"net.{2 * i}.weight"), (f"biases.{i}", f"net.{2 * i}.bias")):
                if prefix + old in state_dict:
                    state_dict[prefix + new] = state_dict.pop(prefix + old)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


# ---------------------------------------------------------------- the math of SAC
LOG2 = math.log(2.0)


def env_action_log_prob(mean, log_std, u, action_scale) -> torch.Tensor:
    """log pi(a|s) of a = bias + scale * tanh(u), u ~ N(mean, std) (SAC's "enforcing action bounds", Haarnoja et
    al. 2018a, appendix C): log N(u; mean, std) - sum log(1 - tanh(u)^2) - sum log(scale). The Jacobian term uses
    the stable identity log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)); CleanRL's log(scale (1 - a^2) + 1e-6)
    is biased by the 1e-6 and saturates at log(1e-6) once tanh(u) rounds to +-1 in float32 (|u| > ~9)."""
    z = (u - mean) * torch.exp(-log_std)
    logp = (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    return logp - (2.0 * (LOG2 - u - F.softplus(-2.0 * u))).sum(-1) - torch.log(action_scale).sum()


def soft_q_targets(target_critics, actor, next_obs, rewards, terminations, gamma: float, alpha) -> torch.Tensor:
    """Clipped double-Q soft target of J_Q: y = r + gamma (1 - terminated) (min_k Qbar_k(s', a') - alpha log pi(a'|s')),
    a' ~ pi(.|s'). s' is the true next observation, the final one where an episode ended: a truncated step
    bootstraps from it, a terminated one does not bootstrap at all."""
    with torch.no_grad():
        u, next_log_pi = actor.sample(next_obs)
        next_actions = actor.env_action(actor.squash(u))
        min_q_next = target_critics(next_obs, next_actions).min(0).values - alpha * next_log_pi
        return rewards + (1.0 - terminations) * gamma * min_q_next


def polyak_update(online, target, tau: float) -> None:
    """theta_bar <- tau theta + (1 - tau) theta_bar, in place over all tensors at once."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


def update(agent: SimpleNamespace, batch, update_policy: bool, update_target: bool, args: Args) -> dict:
    """One SAC gradient step as CleanRL orders it: critics on J_Q; if update_policy, policy_frequency steps of
    actor (J_pi) and temperature (J(alpha)) on the same batch; then the Polyak step. Returns tensors for logging."""
    obs, actions, rewards, next_obs, terminations = batch
    actor, critics = agent.actor, agent.critics
    # ---- J_Q = sum_k mean (Q_k(s, a) - y)^2
    next_q_value = soft_q_targets(agent.target_critics, actor, next_obs, rewards, terminations, args.gamma, agent.alpha)
    qf_a_values = critics(obs, actions)
    qf_losses = (qf_a_values - next_q_value).pow(2).mean(1)
    qf_loss = qf_losses.sum()
    agent.critic_optimizer.zero_grad(set_to_none=True)
    qf_loss.backward()
    agent.critic_optimizer.step()
    losses = dict(qf_a_values=qf_a_values.detach(), qf_losses=qf_losses.detach())

    if update_policy:  # TD3-style delay, compensated by policy_frequency actor steps (CleanRL)
        # the actor's loss needs dQ/da only; the critics' grads would be discarded anyway
        critics.requires_grad_(False)
        mean, log_std = actor(obs)
        for k in range(args.policy_frequency):
            # ---- J_pi = mean alpha log pi(a~|s) - min_k Q_k(s, a~), a~ reparameterised. sample_from's steps, with a~
            # made before log pi (CleanRL's order): autograd then sums dJ_pi/du's four terms in CleanRL's order
            u = mean + log_std.exp() * torch.randn_like(mean)
            pi = actor.env_action(actor.squash(u))
            log_pi = env_action_log_prob(mean, log_std, u, actor.action_scale)
            actor_loss = (agent.alpha * log_pi - critics(obs, pi).min(0).values).mean()
            agent.actor_optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()
            agent.actor_optimizer.step()
            losses["actor_loss"] = actor_loss.detach()
            last = k == args.policy_frequency - 1
            if last and not agent.autotune:
                break
            # the updated actor's pi(.|s), shared by J(alpha) now and J_pi next: one forward pass, not two,
            # and the noise is drawn in CleanRL's order, so the values are CleanRL's
            with torch.set_grad_enabled(not last):
                mean, log_std = actor(obs)
            if agent.autotune:
                # ---- J(alpha) = mean -alpha (log pi(a|s) + target_entropy), a from the updated actor
                with torch.no_grad():
                    _, log_pi = actor.sample_from(mean, log_std)
                alpha_loss = (-agent.log_alpha.exp() * (log_pi + agent.target_entropy)).mean()
                agent.alpha_optimizer.zero_grad(set_to_none=True)
                alpha_loss.backward()
                agent.alpha_optimizer.step()
                agent.alpha = agent.log_alpha.detach().exp()
                losses["alpha_loss"] = alpha_loss.detach()
        critics.requires_grad_(True)

    if update_target:
        polyak_update(critics, agent.target_critics, args.tau)
    return losses


def loss_scalars(losses: dict, alpha: torch.Tensor) -> dict:
    """CleanRL's loss scalars of update()'s last losses ({} before the first update): the only place its tensors
    are read back, so the device syncs once per log, not once per step."""
    if "qf_losses" not in losses:
        return {}
    q_values, q_losses = losses["qf_a_values"], losses["qf_losses"]
    return {
        "losses/qf1_values": q_values[0].mean().item(),
        "losses/qf2_values": q_values[1].mean().item(),
        "losses/qf1_loss": q_losses[0].item(),
        "losses/qf2_loss": q_losses[1].item(),
        "losses/qf_loss": q_losses.sum().item() / 2.0,
        "losses/alpha": alpha.item(),
        **{f"losses/{key}": losses[key].item() for key in ("actor_loss", "alpha_loss") if key in losses},
    }


def sps_after_warmup(warmup: dict, env_steps: int, elapsed: float) -> dict:
    """charts/SPS_after_warmup: the env steps per second since the first update ({} until there is one); warmup
    holds that update's env step and the run's elapsed seconds then, env_steps counts as CleanRL's global_step."""
    steps = env_steps - warmup["step"] if warmup else 0
    return {"charts/SPS_after_warmup": int(steps / (elapsed - warmup["elapsed"]))} if steps > 0 else {}


class ReplayBuffer:
    """Preallocated FIFO replay memory of (s, a, r, s', terminated), a the env action, s' the true next observation."""

    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminations")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        self.capacity, self.size, self.pos = capacity, 0, 0
        # torch.empty: the pages of a large buffer are only touched as it fills
        self.obs = torch.empty(capacity, obs_dim, device=device)
        self.actions = torch.empty(capacity, act_dim, device=device)
        self.rewards = torch.empty(capacity, device=device)
        self.next_obs = torch.empty(capacity, obs_dim, device=device)
        self.terminations = torch.empty(capacity, device=device)

    def __len__(self):
        return self.size

    def fields(self):
        return tuple(getattr(self, name) for name in self.FIELDS)

    def add(self, obs, actions, rewards, next_obs, terminations):
        """One row per env; numpy arrays or tensors."""
        n = len(obs)  # a slice unless the rows wrap around: index_put with an index tensor costs more
        idx = (
            slice(self.pos, self.pos + n)
            if self.pos + n <= self.capacity
            else torch.arange(self.pos, self.pos + n) % self.capacity
        )
        for store, value in zip(self.fields(), (obs, actions, rewards, next_obs, terminations)):
            store[idx] = torch.as_tensor(np.asarray(value, dtype=np.float32)).to(store.device)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int):
        """Uniform with replacement, as CleanRL's buffer: (obs, actions, rewards, next_obs, terminations)."""
        idx = torch.randint(0, self.size, (batch_size,), device=self.obs.device)
        return tuple(store[idx] for store in self.fields())

    def state_dict(self) -> dict:
        """The memory up to its fill level (clones: a slice would save the whole capacity's storage)."""
        return {"pos": self.pos, "size": self.size, **{n: getattr(self, n)[: self.size].clone() for n in self.FIELDS}}

    def load_state_dict(self, state: dict) -> None:
        self.pos, self.size = state["pos"], state["size"]
        for name in self.FIELDS:
            getattr(self, name)[: self.size] = state[name]


# ---------------------------------------------------------------- acting, collecting, evaluating
def env_step(envs, buffer: ReplayBuffer, obs: np.ndarray, actions: np.ndarray):
    """One vector step; stores one real transition per env and returns the observation to act from next and
    (return, length, env steps into the step) of every episode that ended. SAME_STEP autoreset: where an episode
    ended, the returned observation is already the reset one and s' stored is the true final one, infos["final_obs"]."""
    next_obs, rewards, terminations, truncations, infos = envs.step(actions)
    real_next_obs = next_obs.copy()
    episodes = []
    if "_final_obs" in infos:
        for i in np.flatnonzero(infos["_final_obs"]):
            real_next_obs[i] = infos["final_obs"][i]
            episode = infos["final_info"]["episode"]
            episodes.append((float(episode["r"][i]), int(episode["l"][i]), envs.num_envs))
    buffer.add(obs, actions, rewards, real_next_obs, terminations)
    return next_obs, episodes


EVAL_SEED_OFFSET = 10_000  # evaluation episodes never share reset seeds with training (as PPO+)


def evaluate(actor, eval_env, episodes: int, seed: int) -> list:
    """Deterministic evaluation, action tanh(mean) rescaled; episode i starts from reset(seed=seed + 10000 + i)."""
    returns = []
    for i in range(episodes):
        obs, _ = eval_env.reset(seed=seed + EVAL_SEED_OFFSET + i)
        done, total = False, 0.0
        while not done:
            with torch.inference_mode():
                obs = torch.as_tensor(obs, device=actor.action_scale.device).unsqueeze(0)
                action = actor.deterministic(obs)[0].cpu().numpy()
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


def build(args: Args, obs_dim: int, action_space: gym.spaces.Box, device) -> SimpleNamespace:
    """The actor, the twin critics and their Polyak targets, the temperature, and their optimisers (fused Adam)."""
    act_dim, device = int(np.prod(action_space.shape)), torch.device(device)
    actor = Actor(obs_dim, action_space, args.hidden_size).to(device)
    critics = Critics(obs_dim, act_dim, args.hidden_size).to(device)
    target_critics = Critics(obs_dim, act_dim, args.hidden_size).to(device)
    target_critics.load_state_dict(critics.state_dict())
    target_critics.requires_grad_(False)
    fused = dict(fused=True) if device.type in ("cpu", "cuda") else {}
    # the temperature: tuned from log alpha = 0 (alpha = 1) with the critics' learning rate, as CleanRL, or fixed
    # by --no-autotune --alpha A, which has no log alpha
    log_alpha = torch.zeros(1, device=device, requires_grad=True) if args.autotune else None
    # the critics' weights, then their biases: the order of the layout before issue 34, so that an older checkpoint's
    # Adam state lands on the same tensors
    critic_params = [getattr(layer, kind) for kind in ("weight", "bias") for layer in critics.net[::2]]
    return SimpleNamespace(
        actor=actor,
        critics=critics,
        target_critics=target_critics,
        log_alpha=log_alpha,
        autotune=args.autotune,
        target_entropy=-args.target_entropy_scale * act_dim,
        alpha=log_alpha.detach().exp() if args.autotune else torch.tensor(args.alpha, device=device),
        critic_optimizer=optim.Adam(critic_params, lr=args.q_lr, **fused),
        actor_optimizer=optim.Adam(actor.parameters(), lr=args.policy_lr, **fused),
        alpha_optimizer=optim.Adam([log_alpha], lr=args.q_lr, **fused) if args.autotune else None,
    )


def load_checkpoint(path: str, device):
    """Rebuilds the agent from a --save-model file; returns it with the training args."""
    ckpt = load_torch_file(path, "--eval-checkpoint", device)
    try:
        saved = Args(**ckpt["args"])
    except Exception as e:  # another script's checkpoint
        raise SystemExit(f"error: cannot load --eval-checkpoint {path!r} as a {SCRIPT} --save-model file: {e!r}")
    env = make_env(saved.env_id)
    agent = build(saved, env.observation_space.shape[0], env.action_space, device)
    env.close()
    for name in ("actor", "critics", "target_critics"):
        getattr(agent, name).load_state_dict(ckpt[name])
    if saved.autotune:  # a fixed --alpha is rebuilt from the saved args
        with torch.no_grad():
            agent.log_alpha.copy_(ckpt["log_alpha"])
        agent.alpha = agent.log_alpha.detach().exp()
    return agent, saved


# ---------------------------------------------------------------- training
def train(args: Args, device, resume=None, stop=None) -> SimpleNamespace:
    """SAC as CleanRL runs it, for --total-timesteps env steps, from scratch or from resume = (checkpoint, its path)
    on; a signal in stop (stop_signals()) ends the run after its current step, with a checkpoint."""
    run = Run(args, resume, stop)  # the run's name and folder, its counters, writer and checkpoints; seeds every RNG
    envs, eval_env = make_vector_env(args.env_id, args.num_envs), make_eval_env(args, run.name)
    envs.action_space.seed(args.seed)  # the warm-up's uniformly random actions
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    agent = build(args, obs_dim, envs.single_action_space, device)
    actor = agent.actor
    buffer = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    # update()'s last losses, tensors read at log time (the actor's and the temperature's stay between their delayed
    # updates), and the env step and run.elapsed() of the first update, for charts/SPS_after_warmup
    losses, warmup = {}, {}
    next_obs, _ = envs.reset(seed=args.seed)
    next_obs = run.start(envs, eval_env, next_obs, dict(agent=agent, buffer=buffer, losses=losses, warmup=warmup))
    num_iterations = -(-args.total_timesteps // args.num_envs)  # ceil: the last vector step may pass the budget

    for iteration in run.iterations(num_iterations, args.num_envs):
        # ---- one vector step into the replay buffer: uniformly random actions during the warm-up, then a ~ pi(.|s).
        # Until run.count below, run.global_step is CleanRL's global_step: the env steps before this one
        with run.timed("rollout"):
            if run.global_step < args.learning_starts:
                actions = envs.action_space.sample()
            else:
                actions = actor.act(next_obs)
            next_obs, episodes = env_step(envs, buffer, next_obs, actions)

        # ---- once past the warm-up, one gradient step per vector step on a uniform batch (Haarnoja et al. 2018b,
        # Algorithm 1): the critics every step, the actor and the temperature every --policy-frequency steps (delayed,
        # as CleanRL), the targets every --target-network-frequency steps
        if run.global_step > args.learning_starts:
            if not warmup:
                warmup |= {"step": run.global_step, "elapsed": run.elapsed()}
            update_policy = iteration % args.policy_frequency == 0
            update_target = iteration % args.target_network_frequency == 0
            with run.timed("update"):
                losses |= update(agent, buffer.sample(args.batch_size), update_policy, update_target, args)
        # every event of this step is logged at the env steps taken so far, this one's included
        run.count(args.num_envs, episodes)

        # ---- log CleanRL's keys every --log-every steps; charts/SPS, and after the warm-up, also at the last step
        if iteration % args.log_every == 0 or run.last:
            sps = sps_after_warmup(warmup, iteration * args.num_envs, run.elapsed())
            run.log({**(loss_scalars(losses, agent.alpha) if iteration % args.log_every == 0 else {}), **sps})
        run.evaluate(lambda: evaluate(actor, eval_env, args.eval_episodes, args.seed))
        run.end_iteration(next_obs)

    model = {name: getattr(agent, name).state_dict() for name in ("actor", "critics", "target_critics")}
    if args.autotune:  # a fixed --alpha is in the args
        model["log_alpha"] = agent.log_alpha.detach()
    return run.finish(model)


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
