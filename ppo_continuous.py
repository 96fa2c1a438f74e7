# PPO for continuous control, the baseline of "Revisiting Proximal Policy Optimization" (Tables 1-2, Figure 1).
# CleanRL's ppo_continuous_action.py made gymnasium-1.x-correct; --config ours is the paper's "PPO (ours)",
# and every sensitivity flag of Figure 1 is in here. Usage, flags and what is logged: README.md.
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
from typing import Literal, Optional

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering for --capture-video
# MKL reads MKL_CBWR once, as torch loads it. AUTO fixes its code path, so that a matmul's roundings no longer depend
# on where its operands sit in memory: a same-seed run, a resumed run and a reloaded model then compute bitwise alike
# on any x86 CPU (without it, on an AMD EPYC, they did not; docs/checkpoints.md). Set MKL_CBWR yourself to override.
os.environ.setdefault("MKL_CBWR", "AUTO")

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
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
    """whether to save the agent and its normalisers to `runs/{run_name}/{exp_name}.cleanrl_model` at the end"""
    eval_checkpoint: Optional[str] = None
    """path of a saved model: evaluate it deterministically for --eval-episodes episodes and exit"""
    progress_bar: bool = True
    """whether to show a progress bar with step, SPS and the last return; without it, one line per evaluation"""
    checkpoint_every: int = 100000
    """write `runs/{run_name}/checkpoint.pt` every this many env steps, after an iteration (0: only when stopped)"""
    resume: Optional[str] = None
    """a checkpoint, or a run folder holding one: go on with that run where it stopped, with its own flags"""

    # Algorithm specific arguments (defaults: CleanRL's PPO; --config ours: the paper's "PPO (ours)", Table 2)
    config: Literal["cleanrl", "ours"] = "cleanrl"
    """preset of defaults; `ours` sets --hidden-size 256 --layer-norm --num-steps 5000 --minibatch-size 250
    (Table 2) and --update-epochs 20 (the authors' launcher), everything else as CleanRL's; explicit flags win"""
    env_id: str = "Hopper-v5"
    """the id of the environment (MuJoCo-v5, or DM-Control as `dm_control/dog-stand-v0`)"""
    total_timesteps: int = 1000000
    """total timesteps of the experiments"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer (Adam, eps 1e-5)"""
    anneal_lr: bool = True
    """linear learning-rate annealing to 0 over the run (Table 1: learning rate scheduler)"""
    num_envs: int = 1
    """the number of parallel game environments"""
    num_steps: int = 2048
    """env steps per update, summed over all envs (ours: 5000, Table 2 N_e)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda of GAE (Figure 1 also uses 0.0 and 0.7)"""
    num_minibatches: Optional[int] = None
    """the number of minibatches per epoch (default 32); give it or --minibatch-size"""
    minibatch_size: Optional[int] = None
    """the minibatch size (default --num-steps / --num-minibatches; ours: 250)"""
    update_epochs: int = 10
    """the K epochs to update the policy (ours: 20, the authors' launcher; Table 2 gives none)"""
    norm_obs: bool = True
    """observation normalisation by running mean/std, clipped to +-10 (Table 1; --no-norm-obs: Figure 1)"""
    norm_reward: bool = True
    """reward scaling by the running std of the discounted return, clipped to +-10 (Table 1; Figure 1)"""
    norm_adv: bool = True
    """advantage normalisation per minibatch (Table 1)"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = True
    """the clipped value loss of PPO's reference code (Table 1: clip critic target)"""
    ent_coef: float = 0.0
    """coefficient of the entropy"""
    vf_coef: float = 0.5
    """coefficient of the value function"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping (actor and critic together)"""
    target_kl: Optional[float] = None
    """the target KL divergence threshold: stop the epochs of an update once approx_kl exceeds it"""
    hidden_size: int = 64
    """the width of the two hidden layers of the actor and of the critic (ours: 256)"""
    layer_norm: bool = False
    """LayerNorm after each hidden layer of actor and critic (ours: on)"""
    eval_every: int = 20000
    """evaluate the deterministic policy every this many env steps"""
    eval_episodes: int = 10
    """the number of evaluation episodes"""


CONFIGS = {
    "cleanrl": dict(num_minibatches=32),
    # Table 2's "PPO (ours)"; update_epochs from its launcher (supersac run_experiments.py at 8f3bff1d, "ppo_ours"),
    # whose num_minibatches 32 (minibatches of 156) is not taken: Table 2 says 250
    "ours": dict(hidden_size=256, layer_norm=True, num_steps=5000, minibatch_size=250, update_epochs=20),
}
MINIBATCH_FIELDS = ("num_minibatches", "minibatch_size")


def parse_args(argv=None) -> Args:
    """tyro twice: the first pass reads --config, the second parses on top of the preset so explicit flags win.
    A preset sets one of the minibatch fields; giving either on the command line replaces that choice."""
    first = tyro.cli(Args, args=argv)
    preset = dict(CONFIGS[first.config])
    if any(getattr(first, f) is not None for f in MINIBATCH_FIELDS):
        preset = {k: v for k, v in preset.items() if k not in MINIBATCH_FIELDS}
    args = tyro.cli(Args, args=argv, default=replace(first, **preset)) if preset else first
    if args.minibatch_size is None:  # the other one derived; check_args refuses what does not divide
        args.minibatch_size = args.num_steps // max(args.num_minibatches, 1)
    if args.num_minibatches is None:
        args.num_minibatches = args.num_steps // max(args.minibatch_size, 1)
    return args


def check_args(args: Args) -> None:
    """Refuses flag values that cannot work, with one line each, before anything is built."""
    problems = [
        (args.seed < 0, "--seed must be non-negative"),
        (args.threads is not None and args.threads < 1, "--threads must be at least 1"),
        (args.num_envs < 1 or args.num_steps < 1, "--num-envs and --num-steps must be positive"),
        (args.total_timesteps < args.num_steps, "--total-timesteps must be at least --num-steps"),
        (args.num_steps % max(args.num_envs, 1) != 0, "--num-steps must be divisible by --num-envs"),
        (
            args.minibatch_size < 1 or args.num_minibatches < 1,
            "--minibatch-size and --num-minibatches must be positive",
        ),
        (
            args.minibatch_size * args.num_minibatches != args.num_steps,
            f"--num-steps {args.num_steps} is not --num-minibatches {args.num_minibatches} "
            f"minibatches of --minibatch-size {args.minibatch_size}",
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
            args.norm_adv and args.minibatch_size < 2,
            "--norm-adv needs --minibatch-size 2 or more (the std of one sample)",
        ),
        (args.ent_coef < 0, "--ent-coef must be non-negative"),
        (not args.vf_coef > 0, "--vf-coef must be positive"),
        (args.target_kl is not None and not args.target_kl > 0, "--target-kl must be positive"),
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
            f"error: {env_id} has a {type(env.action_space).__name__} action space; PPO needs a continuous Box"
        )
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


# ---------------------------------------------------------------- normalisers (part of the saved model)
class RunningMeanStd:
    """Running mean and variance of batches along axis 0 (Chan et al.'s parallel update, as sb3's RunningMeanStd)."""

    def __init__(self, shape=(), epsilon: float = 1e-4):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), epsilon

    def update(self, x: np.ndarray) -> None:
        n = x.shape[0]
        batch_mean = x.sum(0) / n
        centred = x - batch_mean
        batch_var = (centred * centred).sum(0) / n  # by hand: np.mean + np.var measured 3x slower on [2, 11] batches
        delta, total = batch_mean - self.mean, self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total


class Normalizer:
    """sb3's VecNormalize for the training envs: observations (x - mean) / sqrt(var + eps) clipped to +-clip_obs,
    and rewards divided by the running std of each env's discounted return R_t = gamma R_{t-1} + r_t (reset at
    episode ends), clipped to +-clip_reward. Its statistics are part of the saved model; update=False uses them
    frozen (evaluation)."""

    def __init__(
        self,
        obs_dim: int,
        num_envs: int,
        gamma: float,
        norm_obs: bool = True,
        norm_reward: bool = True,
        clip_obs: float = 10.0,
        clip_reward: float = 10.0,
        epsilon: float = 1e-8,
    ):
        self.norm_obs, self.norm_reward, self.gamma = norm_obs, norm_reward, gamma
        self.clip_obs, self.clip_reward, self.epsilon = clip_obs, clip_reward, epsilon
        self.obs_rms, self.ret_rms = RunningMeanStd((obs_dim,)), RunningMeanStd(())
        self.returns = np.zeros(num_envs)

    def observation(self, obs: np.ndarray, update: bool) -> np.ndarray:
        """[..., obs_dim] -> normalised float32; update=True first adds the batch [N, obs_dim] to the statistics."""
        if not self.norm_obs:
            return obs.astype(np.float32)
        if update:
            self.obs_rms.update(obs)
        scaled = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon)
        return np.clip(scaled, -self.clip_obs, self.clip_obs).astype(np.float32)

    def reset_observation(self, obs: np.ndarray) -> np.ndarray:
        """The envs were reset (a new run, or a resumed one whose envs could not be restored): no discounted return
        so far; the reset observation [N, obs_dim] is added to the statistics and returned normalised."""
        self.returns[:] = 0.0
        return self.observation(obs, update=True)

    def reward(self, reward: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """The training reward of one vector step [N]; always updates the return statistics."""
        if not self.norm_reward:
            return reward.astype(np.float32)
        self.returns = self.returns * self.gamma + reward
        self.ret_rms.update(self.returns)
        scaled = np.clip(reward / np.sqrt(self.ret_rms.var + self.epsilon), -self.clip_reward, self.clip_reward)
        self.returns[dones] = 0.0
        return scaled.astype(np.float32)

    def state_dict(self) -> dict:
        """The running statistics and each env's discounted return as float64 tensors (copies), the counts as
        Python floats: a --save-model file and a checkpoint load with weights_only=True."""
        return {
            f"{name}_{field}": float(value) if field == "count" else torch.tensor(np.asarray(value, np.float64))
            for name in ("obs_rms", "ret_rms")
            for field in ("mean", "var", "count")
            for value in [getattr(getattr(self, name), field)]
        } | {"returns": torch.tensor(np.asarray(self.returns, np.float64))}

    def load_state_dict(self, state: dict) -> None:
        def array(value: torch.Tensor) -> np.ndarray:  # on any device, as map_location put it
            return value.detach().cpu().numpy().astype(np.float64)

        for key, value in state.items():
            if key == "returns":
                self.returns = array(value)
            else:
                name, field = key.rsplit("_", 1)
                setattr(getattr(self, name), field, float(value) if field == "count" else array(value))


# ---------------------------------------------------------------- networks
def layer_init(layer: nn.Linear, std: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, 0.0)
    return layer


def mlp(fan_in: int, fan_out: int, hidden: int, layer_norm: bool, out_std: float) -> nn.Sequential:
    """fan_in -> hidden -> hidden -> fan_out with tanh activations, optional LayerNorm, CleanRL's orthogonal init."""
    layers = []
    for size_in in (fan_in, hidden):
        layers.append(layer_init(nn.Linear(size_in, hidden), std=math.sqrt(2)))
        if layer_norm:
            layers.append(nn.LayerNorm(hidden))
        layers.append(nn.Tanh())
    layers.append(layer_init(nn.Linear(hidden, fan_out), std=out_std))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Unbounded Gaussian with a state-independent log-std (Table 1: no bounded actor); the env receives the
    sample clipped to the Box (CleanRL's ClipAction), the batch keeps the unclipped sample."""

    def __init__(self, obs_dim: int, action_space: gym.spaces.Box, hidden: int, layer_norm: bool):
        super().__init__()
        act_dim = int(np.prod(action_space.shape))
        self.mean = mlp(obs_dim, act_dim, hidden, layer_norm, out_std=0.01)
        self.log_std = nn.Parameter(torch.zeros(1, act_dim))
        self.action_low, self.action_high = action_space.low.copy(), action_space.high.copy()

    def forward(self, obs: torch.Tensor):
        mean = self.mean(obs)
        return mean, self.log_std.expand_as(mean)

    def box_units(self, x: torch.Tensor) -> torch.Tensor:
        """The policy's action in the Box's normalised units, where the Box is [-1, 1] (Fig. 2b's unit)."""
        low, high = (torch.as_tensor(b, device=x.device) for b in (self.action_low, self.action_high))
        return (2.0 * x - (high + low)) / (high - low)


def to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


class NumpyActor:
    """A NumPy snapshot of the actor for acting one env step at a time: the same function (float32, np.tanh).
    Speed: 4-5% of a PPO+ update (docs/results.md#ppo-speed-devices)."""

    def __init__(self, actor: Actor):
        # nn.Linear's [out, in] weight transposed once (the only 2-d parameter), so that a layer is x @ w + b
        self.layers = [
            (type(layer), [to_numpy(p.T if p.dim() == 2 else p) for p in layer.parameters()]) for layer in actor.mean
        ]
        self.log_std, self.low, self.high = to_numpy(actor.log_std), actor.action_low, actor.action_high

    def __call__(self, obs: np.ndarray) -> tuple:
        """[N, obs] -> mean [N, act], log_std (broadcasting to it)."""
        x = obs.astype(np.float32)
        for kind, params in self.layers:
            if kind is nn.Linear:
                x = x @ params[0] + params[1]
            elif kind is nn.LayerNorm:
                centred = x - x.mean(-1, keepdims=True)
                x = centred / np.sqrt((centred * centred).mean(-1, keepdims=True) + 1e-5) * params[0] + params[1]
            else:
                x = np.tanh(x)
        return x, self.log_std

    def env_action(self, x: np.ndarray) -> np.ndarray:
        """The policy's action (the unbounded sample) -> clipped into the Box (CleanRL's ClipAction)."""
        return np.clip(x, self.low, self.high)


class Critic(nn.Module):
    """The state value V(s), one network (Table 2: one critic)."""

    def __init__(self, obs_dim: int, hidden: int, layer_norm: bool):
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden, layer_norm, out_std=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


# ---------------------------------------------------------------- the math of PPO
def policy_log_prob(mean, log_std, u) -> torch.Tensor:
    """log pi(u|s) = log N(u; mean, exp(log_std)) summed over action dims (no tanh: the policy is unbounded)."""
    z = (u - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std) -> torch.Tensor:
    return (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(-1)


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


def gae(rewards, values, next_values, terminations, dones, gamma: float, lam: float):
    """GAE-lambda (Schulman et al. 2015b) over a rollout of [T, N] tensors; returns (advantages, returns).

    values = V(s_t), the critic's values,
    next_values = V(s'_t) where s'_t is the true next observation (the final one on truncation, next_obs after the
    last step); inside an episode s'_t is s_{t+1}, so next_values[t] must equal values[t + 1] there.
        delta_t = r_t + gamma (1 - term_t) V(s'_t) - V(s_t): a termination does not bootstrap, a truncation does,
        A_t = delta_t + gamma lam (1 - done_t) A_{t+1},
        and no advantage flows across an episode end or past the rollout's last step; returns = A + V."""
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values
    # the backward recursion runs in NumPy: thousands of tiny torch ops would be slower
    deltas = deltas.cpu().numpy()
    decay = (gamma * lam * (1.0 - dones)).cpu().numpy()
    advantages = np.zeros_like(deltas)
    running = np.zeros_like(deltas[0])  # the rollout's cut: nothing continues past its last step
    for t in reversed(range(len(deltas))):
        running = deltas[t] + decay[t] * running
        advantages[t] = running
    advantages = torch.as_tensor(advantages, device=rewards.device)
    return advantages, advantages + values


def ppo_policy_loss(newlogp, oldlogp, advantages, clip_coef: float, norm_adv: bool):
    """Clipped surrogate (Schulman et al. 2017, eq. 7), advantages normalised per minibatch when norm_adv (Table 1).
    Returns the loss and CleanRL's diagnostics old_approx_kl, approx_kl (k3 estimator) and clipfrac."""
    if norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    logratio = newlogp - oldlogp
    ratio = logratio.exp()
    loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip_coef, 1 + clip_coef)).mean()
    with torch.no_grad():
        old_approx_kl = (-logratio).mean()
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return loss, old_approx_kl, approx_kl, clipfrac


def value_loss(newvalues, oldvalues, returns, clip_coef: float, clip_vloss: bool) -> torch.Tensor:
    """0.5 (V - R)^2; clip_vloss: 0.5 max((V - R)^2, (V_old + clip(V - V_old, +-clip_coef) - R)^2) (Table 1)."""
    loss = (newvalues - returns) ** 2
    if clip_vloss:
        clipped = oldvalues + (newvalues - oldvalues).clamp(-clip_coef, clip_coef)
        loss = torch.max(loss, (clipped - returns) ** 2)
    return 0.5 * loss.mean()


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


# ---------------------------------------------------------------- acting, collecting, evaluating
def collect_rollout(envs, actor, normalizer: Normalizer, next_obs: np.ndarray, steps_per_env: int, device):
    """Returns the on-policy batch D as [T, N, ...] tensors, the observation to continue from, and (return,
    length, env steps into the rollout) of every episode that ended. With SAME_STEP autoreset each
    stored transition is a real env step, and s' is the true final observation where an episode ended.
    D's obs, next_obs and rewards are normalised (a final observation with the statistics of the one it
    replaces); the episodes' returns are in raw rewards."""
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
    with torch.no_grad():  # torch's RNG, drawn up front
        noise = (actor.log_std.exp() * torch.randn(steps_per_env, n, act_dim, device=device)).cpu().numpy()
    for t in range(steps_per_env):
        mean, _ = policy(next_obs)
        D["obs"][t], D["u"][t] = next_obs, mean + noise[t]  # u ~ N(mean, std)
        raw_obs, reward, terminated, truncated, infos = envs.step(policy.env_action(D["u"][t]))
        done = terminated | truncated
        D["rewards"][t] = normalizer.reward(reward, done)
        D["terminations"][t], D["dones"][t] = terminated, done
        D["next_obs"][t] = next_obs = normalizer.observation(raw_obs, update=True)
        if "_final_obs" in infos:
            for i in np.flatnonzero(infos["_final_obs"]):
                D["next_obs"][t, i] = normalizer.observation(infos["final_obs"][i], update=False)
                episode = infos["final_info"]["episode"]
                episodes.append((float(episode["r"][i]), int(episode["l"][i]), (t + 1) * n))
    batch = {k: torch.as_tensor(v, device=device) for k, v in D.items()}
    return batch, next_obs, episodes


EVAL_SEED_OFFSET = 10_000  # evaluation episodes never share reset seeds with training


def evaluate(actor, normalizer: Normalizer, eval_env, episodes: int, seed: int) -> list:
    """Deterministic evaluation, action = mean clipped to the Box, observations normalised with frozen statistics;
    episode i starts from reset(seed=seed + 10000 + i)."""
    policy, returns = NumpyActor(actor), []
    for i in range(episodes):
        obs, _ = eval_env.reset(seed=seed + EVAL_SEED_OFFSET + i)
        done, total = False, 0.0
        while not done:
            action = policy.env_action(policy(normalizer.observation(obs[None], update=False))[0])[0]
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
    """The actor, the critic, their joint Adam optimiser (CleanRL: eps 1e-5) and the normaliser of a run."""
    actor = Actor(obs_dim, action_space, args.hidden_size, args.layer_norm).to(device)
    critic = Critic(obs_dim, args.hidden_size, args.layer_norm).to(device)
    params = [*actor.parameters(), *critic.parameters()]
    fused = dict(fused=True) if torch.device(device).type in ("cpu", "cuda") else {}
    return SimpleNamespace(
        actor=actor,
        critic=critic,
        params=params,
        optimizer=optim.Adam(params, lr=args.learning_rate, eps=1e-5, **fused),
        normalizer=Normalizer(obs_dim, args.num_envs, args.gamma, args.norm_obs, args.norm_reward),
    )


def load_checkpoint(path: str, device):
    """Rebuilds the actor, the critic and the normaliser (with its saved statistics) from a --save-model file."""
    ckpt = load_torch_file(path, "--eval-checkpoint", device)
    try:
        saved = Args(**ckpt["args"])
    except Exception as e:  # another script's checkpoint
        raise SystemExit(f"error: cannot load --eval-checkpoint {path!r} as a {SCRIPT} --save-model file: {e!r}")
    env = make_env(saved.env_id)
    agent = build(saved, env.observation_space.shape[0], env.action_space, device)
    env.close()
    agent.actor.load_state_dict(ckpt["actor"])
    agent.critic.load_state_dict(ckpt["critic"])
    agent.normalizer.load_state_dict(ckpt["normalizer"])
    return agent, saved


# ---------------------------------------------------------------- training
def train(args: Args, device, resume=None, stop=None) -> SimpleNamespace:
    """CleanRL's PPO for --total-timesteps env steps, from scratch or from resume = (checkpoint, its path) on.
    A signal in stop (stop_signals()) ends the run after its current update, with a checkpoint."""
    run = Run(args, resume, stop)  # the run's name and folder, its counters, writer and checkpoints; seeds every RNG
    envs, eval_env = make_vector_env(args.env_id, args.num_envs), make_eval_env(args, run.name)
    agent = build(args, envs.single_observation_space.shape[0], envs.single_action_space, device)
    actor, critic, optimizer, normalizer = agent.actor, agent.critic, agent.optimizer, agent.normalizer
    next_obs, _ = envs.reset(seed=args.seed)
    # on resume all restored: the networks, Adam, the normaliser's statistics and returns, the normalised next_obs;
    # where the envs start from a reset instead, run.start hands the reset observation to the normaliser
    next_obs = run.start(envs, eval_env, next_obs, {"agent": agent})
    steps_per_env, num_iterations = args.num_steps // args.num_envs, args.total_timesteps // args.num_steps

    for iteration in run.iterations(num_iterations, args.num_steps):
        # the learning rate is annealed by iteration: a resumed run's first iteration sets the one it would have had
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - iteration / num_iterations) * args.learning_rate

        # ---- rollout with the current policy
        with run.timed("rollout"):
            D, next_obs, episodes = collect_rollout(envs, actor, normalizer, next_obs, steps_per_env, device)
        run.count(args.num_steps, episodes)

        # ---- old log-probs, values and GAE of the batch, in one pass each
        with run.timed("advantage"), torch.no_grad():
            D["logp"] = policy_log_prob(*actor(D["obs"]), D["u"])
            D["values"], next_values = bootstrap_values(critic, D["obs"], D["next_obs"], D["terminations"], D["dones"])
            D["advantages"], D["returns"] = gae(
                D["rewards"], D["values"], next_values, D["terminations"], D["dones"], args.gamma, args.gae_lambda
            )
            flat = {k: v.reshape(args.num_steps, *v.shape[2:]) for k, v in D.items()}

        # ---- K epochs of minibatch updates of the joint loss (CleanRL)
        with run.timed("update"):
            clipfracs = []
            for epoch in range(args.update_epochs):
                perm = torch.randperm(args.num_steps, device=device)
                for start in range(0, args.num_steps, args.minibatch_size):
                    idx = perm[start : start + args.minibatch_size]
                    mb = {k: flat[k][idx] for k in ("obs", "u", "logp", "values", "advantages", "returns")}
                    mean, log_std = actor(mb["obs"])
                    newlogp = policy_log_prob(mean, log_std, mb["u"])
                    pg_loss, old_approx_kl, approx_kl, clipfrac = ppo_policy_loss(
                        newlogp, mb["logp"], mb["advantages"], args.clip_coef, args.norm_adv
                    )
                    newvalues = critic(mb["obs"])
                    v_loss = value_loss(newvalues, mb["values"], mb["returns"], args.clip_coef, args.clip_vloss)
                    entropy = gaussian_entropy(log_std).mean()
                    loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.params, args.max_grad_norm)
                    optimizer.step()
                    clipfracs.append(clipfrac)
                if args.target_kl is not None and approx_kl.item() > args.target_kl:
                    break

        # ---- log (CleanRL's keys, once per update: the hot loops never call .item()), evaluate, checkpoint
        out_of_bounds_fraction, out_of_bounds_error = out_of_bounds(actor.box_units(flat["u"]))  # Fig. 2b
        run.log(
            {
                "charts/out_of_bounds_fraction": out_of_bounds_fraction,
                "charts/out_of_bounds_error": out_of_bounds_error,
                "charts/learning_rate": optimizer.param_groups[0]["lr"],
                "losses/value_loss": v_loss.item(),
                "losses/policy_loss": pg_loss.item(),
                "losses/entropy": entropy.item(),
                "losses/old_approx_kl": old_approx_kl.item(),
                "losses/approx_kl": approx_kl.item(),
                "losses/clipfrac": torch.stack(clipfracs).mean().item(),
                "losses/explained_variance": explained_variance(flat["values"], flat["returns"]),
            }
        )
        run.evaluate(lambda: evaluate(actor, normalizer, eval_env, args.eval_episodes, args.seed))
        run.end_iteration(next_obs)

    return run.finish(
        {"actor": actor.state_dict(), "critic": critic.state_dict(), "normalizer": normalizer.state_dict()}
    )


def main(argv=None):
    # on --resume, the run's stored args (its preset and derived minibatch fields included) replace what
    # parse_args made; an explicit flag that differs from them is refused by load_resume
    args, resume = parse_args(argv), None
    if args.resume:
        args, *resume = load_resume(args.resume, argv)
    check_args(args)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    if args.eval_checkpoint:
        agent, saved = load_checkpoint(args.eval_checkpoint, device)
        returns = evaluate(agent.actor, agent.normalizer, make_env(saved.env_id), args.eval_episodes, args.seed)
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
