# TRPO for continuous control: the trust-region baseline of "Revisiting Proximal Policy Optimization" (§2.3,
# eqs. 3-4), after Schulman et al. 2015 and sb3-contrib's TRPO (sb3_contrib/trpo/trpo.py) with rl-baselines3-zoo's
# MuJoCo settings; --config paper is the paper's TRPO: CleanRL PR 435's trpo_continuous_action.py (commit 9bb4216f)
# with the values of the authors' launcher (kallel-mahdi/supersac run_experiments.py, commit 8f3bff1d), its
# line-search bug fixed (see CONFIGS).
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
from typing import Callable, Literal, Optional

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
from torch.nn.utils import parameters_to_vector, vector_to_parameters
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
    """whether to save actor, critic and normaliser statistics to `runs/{run_name}/{exp_name}.cleanrl_model`"""
    eval_checkpoint: Optional[str] = None
    """path of a saved model: evaluate it deterministically (normaliser frozen) for --eval-episodes episodes and exit"""
    progress_bar: bool = True
    """whether to show a progress bar with step, SPS and the last return; without it, one line per evaluation"""
    checkpoint_every: int = 100000
    """write `runs/{run_name}/checkpoint.pt` every this many env steps, after an iteration (0: only when stopped)"""
    resume: Optional[str] = None
    """a checkpoint, or a run folder holding one: go on with that run where it stopped, with its own flags"""

    # Algorithm specific arguments (defaults: rl-baselines3-zoo's trpo.yml for MuJoCo, except where noted;
    # paper: --config paper, CleanRL PR 435 with the authors' launcher, see CONFIGS)
    config: Literal["zoo", "paper"] = "zoo"
    """preset of defaults: `zoo` (sb3-zoo) or `paper` (CleanRL PR 435 + the authors' launcher); explicit flags win"""
    env_id: str = "Hopper-v5"
    """the id of the environment (MuJoCo-v5, or DM-Control as `dm_control/dog-stand-v0`)"""
    total_timesteps: int = 1000000
    """total timesteps of the experiments"""
    num_envs: int = 2
    """the number of parallel game environments (zoo: n_envs 2; paper: 1, the PR's default)"""
    num_steps: int = 2048
    """env steps per update, summed over all envs (zoo: n_steps 1024 per env x 2 envs; paper: 5120, the launcher's)"""
    gamma: float = 0.99
    """the discount factor gamma (also the discount of the reward normaliser's return)"""
    gae_lambda: float = 0.95
    """the lambda of GAE"""
    target_kl: float = 0.01
    """delta of eq. 4: the bound on the mean KL(pi_new || pi_old) over the rollout's states"""
    cg_damping: float = 0.1
    """damping added to the Fisher-vector products: CG solves (F + damping I) x = g"""
    cg_iters: int = 15
    """conjugate-gradient iterations for x ~ F^-1 g (the issue fixes 15; zoo: cg_max_steps 25; paper: 10, PR L360)"""
    line_search_steps: int = 10
    """the most backtracking steps of the line search (sb3: line_search_max_iter 10)"""
    line_search_shrink: float = 0.8
    """the factor each backtracking step shrinks the step by (sb3: line_search_shrinking_factor 0.8; paper: 0.5)"""
    learning_rate: float = 1e-3
    """the Adam learning rate of the value network (zoo: 1e-3; paper: 3e-4, the launcher's)"""
    anneal_lr: bool = False
    """anneal the value network's learning rate linearly to 0 over the run (paper: on, PR L263-266)"""
    adam_eps: float = 1e-8
    """the eps of the value network's Adam (zoo: torch's 1e-8, sb3's policy uses 1e-5; paper: 1e-5, PR L242)"""
    max_grad_norm: Optional[float] = None
    """clip the value network's gradient norm, that of 0.5 MSE as in the PR (paper: 0.5, PR L352); None: no clipping"""
    vf_epochs: int = 20
    """epochs of value-network minibatch updates per rollout (zoo: n_critic_updates 20; paper: update_epochs 10)"""
    minibatch_size: int = 128
    """the minibatch size of the value (and --policy-per-minibatch) updates (zoo: 128; paper: 5120 / 32 = 160)"""
    policy_per_minibatch: bool = False
    """a trust-region step on each value minibatch after its Adam step (paper: the PR's loop); off: one per rollout"""
    kl_early_stop: bool = False
    """with --policy-per-minibatch: stop the epochs once an epoch's last approx KL > --target-kl (paper: on, PR L388)"""
    hidden_size: int = 64
    """the width of the two tanh hidden layers of the actor and of the critic (sb3 default net_arch 64, 64)"""
    log_std_init: float = 0.0
    """the initial state-independent log-std of the Gaussian policy (sb3 default 0)"""
    norm_obs: bool = True
    """running mean/std observation normalisation, clipped to +-clip_obs (zoo: normalize true, as VecNormalize)"""
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return (zoo's normalize: true implies it in VecNormalize)"""
    clip_obs: float = 10.0
    """the bound on normalised observations (VecNormalize's clip_obs)"""
    clip_reward: float = 10.0
    """the bound on scaled rewards (VecNormalize's clip_reward)"""
    norm_adv: bool = True
    """advantages to zero mean and unit std over the rollout (sb3), or per minibatch with --policy-per-minibatch (PR)"""
    eval_every: int = 20000
    """evaluate the deterministic policy every this many env steps"""
    eval_episodes: int = 10
    """the number of evaluation episodes"""


# What --config paper takes from CleanRL PR 435 (cleanrl/trpo_continuous_action.py at 9bb4216f, "PR Lnnn" below) and
# the authors' launcher (supersac run_experiments.py at 8f3bff1d: num_steps 5120, gae_lambda 0.95, target_kl 0.01,
# learning_rate 3e-4, anneal_lr, update_epochs 10, num_minibatches 32, max_grad_norm 0.5, norm_adv). Each update of the
# PR (L326-390): for up to 10 epochs of 32 shuffled minibatches of 160, one Adam step of the value network on
# 0.5 MSE (gradient clipped to 0.5) and then one trust-region step (eqs. 3-4) of the policy on the same minibatch, its
# advantages normalised per minibatch; the epochs stop once the approx KL of an epoch's last minibatch, measured
# against the rollout policy before its step, exceeds target_kl. The PR's trust-region step: CG 10 iterations
# (L360) on F + 0.1 I (L103, L117), full step sqrt(2 delta / x^T (F + 0.1 I) x) x (L361), up to 10 halvings (L369, L381)
# until KL < delta and the surrogate improves (L379), else the parameters are restored (L382-384).
# Not taken: the launcher's clip_vloss and vf_coef are no-ops there (parsed at L63, L65, never read: the value loss is
# always the plain 0.5 MSE with its own optimizer), clip_coef only feeds the logged clipfrac (L341, L404), and the
# expected improvement (L367, L377) is computed but never checked (no Armijo test). The PR's line search (L375) compares
# (advantages[mb_inds] * ratio).mean() with the [num_steps, num_envs] = [N, 1] advantages before flattening and ratio
# of shape [N]: a [N, N] outer product whose mean is mean(A) mean(ratio), of the unnormalised advantages, against a
# surrogate of normalised ones (L356). Here the line search's surrogate is eq. 3 per sample with the advantages of the
# gradient (trpo_step). The PR's KL of the line search is KL(pi_old || pi_new) (L378); here it is eq. 4's
# KL(pi_new || pi_old) (equal to second order). Everything else (gamma 0.99, 64-64 tanh networks, log-std 0,
# observation and reward normalisation clipped at 10, damping 0.1, 10 line-search steps) is the same in both configs.
CONFIGS = {
    "zoo": {},
    "paper": dict(
        num_envs=1,
        num_steps=5120,
        minibatch_size=160,
        vf_epochs=10,
        learning_rate=3e-4,
        anneal_lr=True,
        adam_eps=1e-5,
        max_grad_norm=0.5,
        cg_iters=10,
        line_search_shrink=0.5,
        policy_per_minibatch=True,
        kl_early_stop=True,
    ),
}


def parse_args(argv=None) -> Args:
    """tyro twice: the first pass reads --config, the second parses on top of the preset so explicit flags win."""
    first = tyro.cli(Args, args=argv)
    preset = CONFIGS[first.config]
    return tyro.cli(Args, args=argv, default=replace(first, **preset)) if preset else first


def check_args(args: Args) -> None:
    """Refuses flag values that cannot work, with one line each, before anything is built."""
    problems = [
        (args.seed < 0, "--seed must be non-negative"),
        (args.threads is not None and args.threads < 1, "--threads must be at least 1"),
        (
            args.num_envs < 1 or args.minibatch_size < 1 or args.num_steps < 1,
            "--num-envs, --minibatch-size and --num-steps must be positive",
        ),
        (args.norm_adv and args.num_steps < 2, "--norm-adv needs --num-steps 2 or more (the std of one sample)"),
        (
            args.norm_adv and args.policy_per_minibatch and args.minibatch_size < 2,
            "--norm-adv with --policy-per-minibatch needs --minibatch-size 2 or more (the std of one sample)",
        ),
        (args.kl_early_stop and not args.policy_per_minibatch, "--kl-early-stop needs --policy-per-minibatch"),
        (not (args.learning_rate > 0 and args.adam_eps > 0), "--learning-rate and --adam-eps must be positive"),
        (args.max_grad_norm is not None and not args.max_grad_norm > 0, "--max-grad-norm must be positive"),
        (args.total_timesteps < args.num_steps, "--total-timesteps must be at least --num-steps"),
        (args.num_steps % max(args.num_envs, 1) != 0, "--num-steps must be divisible by --num-envs"),
        (
            args.num_steps % max(args.minibatch_size, 1) != 0,
            f"--num-steps {args.num_steps} is not divisible into minibatches of --minibatch-size {args.minibatch_size}",
        ),
        (not args.target_kl > 0, "--target-kl must be positive"),
        (args.cg_damping < 0, "--cg-damping must be non-negative"),
        (
            args.cg_iters < 1 or args.line_search_steps < 1 or args.vf_epochs < 1,
            "--cg-iters, --line-search-steps and --vf-epochs must be at least 1",
        ),
        (not 0.0 < args.line_search_shrink < 1.0, "--line-search-shrink must lie in (0, 1)"),
        (not 0.0 <= args.gae_lambda <= 1.0, "--gae-lambda must lie in [0, 1]"),
        (not 0.0 <= args.gamma < 1.0, "--gamma must lie in [0, 1)"),
        (args.hidden_size < 1, "--hidden-size must be positive"),
        (not math.isfinite(args.log_std_init), "--log-std-init must be finite"),
        (not (args.clip_obs > 0 and args.clip_reward > 0), "--clip-obs and --clip-reward must be positive"),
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
            f"error: {env_id} has a {type(env.action_space).__name__} action space; TRPO needs a continuous Box"
        )
    if not (np.isfinite(env.action_space.low).all() and np.isfinite(env.action_space.high).all()):
        raise SystemExit(f"error: {env_id} has unbounded actions; TRPO rescales actions to finite Box bounds")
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
def mlp(fan_in: int, fan_out: int, hidden: int, out_std: float) -> nn.Sequential:
    """fan_in -> hidden -> hidden -> fan_out with tanh activations, orthogonal init (sb3's ortho_init)."""
    layers = []
    for size_in, size_out, std in (
        (fan_in, hidden, math.sqrt(2)),
        (hidden, hidden, math.sqrt(2)),
        (hidden, fan_out, out_std),
    ):
        layer = nn.Linear(size_in, size_out)
        nn.init.orthogonal_(layer.weight, std)
        nn.init.zeros_(layer.bias)
        layers += [layer, nn.Tanh()]
    return nn.Sequential(*layers[:-1])


class Actor(nn.Module):
    """Gaussian policy N(mean(s), exp(log_std)) with a state-independent log-std (as sb3). Its sample u (drawn in
    collect_rollout) is the policy's action: it lives in the Box's [-1, 1]-normalised units and is clipped into the
    bounds only on its way into the env; no tanh (no squash), so the stored log pi(u|s) is the plain Gaussian's,
    finite for every u."""

    def __init__(self, obs_dim: int, action_space: gym.spaces.Box, hidden: int, log_std_init: float = 0.0):
        super().__init__()
        act_dim = int(np.prod(action_space.shape))
        self.mean = mlp(obs_dim, act_dim, hidden, out_std=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))
        low = torch.as_tensor(action_space.low, dtype=torch.float32)
        high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)

    def forward(self, obs: torch.Tensor):
        mean = self.mean(obs)
        return mean, self.log_std.expand_as(mean)

    def env_action(self, x: torch.Tensor) -> torch.Tensor:
        """The policy's action (u itself) -> env action: clipped into [-1, 1], then rescaled to the Box bounds."""
        return self.action_bias + self.action_scale * x.clamp(-1.0, 1.0)


class Critic(nn.Module):
    """The separate value network V(s)."""

    def __init__(self, obs_dim: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden, out_std=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


# ---------------------------------------------------------------- the math of TRPO
def policy_log_prob(mean, log_std, u) -> torch.Tensor:
    """log pi(u|s) = log N(u; mean, diag(exp(2 log_std))), summed over the action dims: the policy's action is the
    Gaussian sample u itself, with no tanh (it is clipped only on its way into the env)."""
    z = (u - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def mean_kl(p_mean, p_log_std, q_mean, q_log_std) -> torch.Tensor:
    """E_s[KL(p || q)] of diagonal Gaussians, summed over action dims, averaged over the states (eq. 4 with p = pi',
    q = pi): log(sigma_q / sigma_p) + (sigma_p^2 + (mu_p - mu_q)^2) / (2 sigma_q^2) - 1/2."""
    kl = (
        q_log_std
        - p_log_std
        + (torch.exp(2 * p_log_std) + (p_mean - q_mean).pow(2)) / (2 * torch.exp(2 * q_log_std))
        - 0.5
    )
    return kl.sum(-1).mean()


def surrogate(newlogp, oldlogp, advantages) -> torch.Tensor:
    """Eq. 3: E_{s,a ~ pi}[pi'(a|s) / pi(a|s) A(s, a)], the importance-sampled advantage of the new policy."""
    return (torch.exp(newlogp - oldlogp) * advantages).mean()


def conjugate_gradient(Avp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int, tol: float = 1e-10):
    """x ~ A^-1 b for symmetric positive-definite A known only through v -> A v (Schulman et al. 2015, App. C);
    stops early once the squared residual |b - A x|^2 falls below tol. x = 0 for b = 0."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr < tol:
            break
        Ap = Avp(p)
        alpha = rr / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        rr, rr_old = r @ r, rr
        p = r + (rr / rr_old) * p
    return x


def flat_grad(output: torch.Tensor, params, **kw) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(output, params, **kw)])


def fisher_vector_product(actor: Actor, obs: torch.Tensor, damping: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """v -> (F + damping I) v, F the Fisher matrix of the policy on `obs` = the Hessian of
    theta -> mean KL(pi_theta || pi_theta0) at theta0, by double back-prop: grad_theta (grad_theta KL . v).
    The KL and its first gradient are built once and reused by every product (one per CG iteration)."""
    params = list(actor.parameters())
    mean, log_std = actor(obs)
    kl = mean_kl(mean, log_std, mean.detach(), log_std.detach())
    grad_kl = flat_grad(kl, params, create_graph=True)
    return lambda v: flat_grad(grad_kl @ v, params, retain_graph=True) + damping * v


def trpo_step(
    actor: Actor,
    obs,
    u,
    oldlogp,
    advantages,
    max_kl: float,
    damping: float,
    cg_iters: int,
    line_search_steps: int,
    line_search_shrink: float,
) -> dict:
    """One natural-gradient trust-region step on a fixed batch, in place on the actor's parameters:
    g = grad of the surrogate (eq. 3), x ~ (F + damping I)^-1 g by CG, full step sqrt(2 delta / x^T (F + damping I) x) x
    (the step on which the damped quadratic model of the KL reaches delta, eq. 4, as sb3; the undamped model then
    lies below delta, the true KL can lie on either side), then backtracking by line_search_shrink: the first
    step with mean KL <= delta and surrogate improvement > 0 is kept; if none is, the parameters are restored
    bit for bit. Returns kl and improvement of the kept step (0 when rejected), steps tried, accepted, the surrogate
    before the step, full_step_kl, the KL of the untruncated step (delta where damping is 0 and the quadratic model
    is exact), and approx_kl, CleanRL's estimate E[(r - 1) - log r] of KL(pi_oldlogp || pi) before the step.
    advantages, oldlogp and u's rows must match one for one: an [N, 1] advantage would broadcast into an [N, N]
    surrogate, the PR's line-search bug (see CONFIGS)."""
    if advantages.shape != oldlogp.shape:
        raise ValueError(f"advantages of shape {tuple(advantages.shape)} for log-probs of shape {tuple(oldlogp.shape)}")
    params = list(actor.parameters())
    with torch.no_grad():
        old_mean, old_log_std = actor(obs)
    mean, log_std = actor(obs)
    newlogp = policy_log_prob(mean, log_std, u)
    objective = surrogate(newlogp, oldlogp, advantages)
    g = flat_grad(objective, params)
    Fvp = fisher_vector_product(actor, obs, damping)
    x = conjugate_gradient(Fvp, g, cg_iters)
    xFx = (x @ Fvp(x)).item()
    with torch.no_grad():
        logratio = newlogp - oldlogp
        approx_kl = (logratio.exp() - 1 - logratio).mean().item()
    info = dict(
        kl=0.0,
        improvement=0.0,
        steps=0,
        accepted=False,
        objective=objective.item(),
        full_step_kl=0.0,
        approx_kl=approx_kl,
    )
    if not (math.isfinite(xFx) and xFx > 0):  # g = 0 (e.g. all advantages 0): no direction to step in
        return info
    full_step = math.sqrt(2 * max_kl / xFx) * x
    theta_old = parameters_to_vector(params).detach().clone()
    with torch.no_grad():
        for k in range(line_search_steps):
            vector_to_parameters(theta_old + line_search_shrink**k * full_step, params)
            new_mean, new_log_std = actor(obs)
            kl = mean_kl(new_mean, new_log_std, old_mean, old_log_std).item()
            improvement = (surrogate(policy_log_prob(new_mean, new_log_std, u), oldlogp, advantages) - objective).item()
            if k == 0:
                info["full_step_kl"] = kl
            if kl <= max_kl and improvement > 0:
                return info | dict(kl=kl, improvement=improvement, steps=k + 1, accepted=True)
        vector_to_parameters(theta_old, params)
    return info | dict(steps=line_search_steps)


def policy_step(actor: Actor, batch: dict, args: Args) -> dict:
    """A trust-region step (eqs. 3-4) on a batch of the rollout (obs, u, logp and advantages, these normalised
    first under --norm-adv): trpo_step()'s info."""
    advantages = normalized(batch["advantages"]) if args.norm_adv else batch["advantages"]
    trust_region = (args.target_kl, args.cg_damping, args.cg_iters, args.line_search_steps, args.line_search_shrink)
    return trpo_step(actor, batch["obs"], batch["u"], batch["logp"], advantages, *trust_region)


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

    next_values = V(s'_t): V(s_{t+1}) inside an episode, V(true final observation) where the episode was
    truncated, V(next observation) at the rollout's last step. delta_t = r_t + gamma (1 - term_t) V(s'_t) - V(s_t),
    A_t = delta_t + gamma lam (1 - done_t) A_{t+1}: a termination does not bootstrap, a truncation does, and no
    advantage flows across an episode end or past the rollout's cut. returns = A + V, the critic's target."""
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values
    # the backward recursion runs in NumPy: thousands of tiny torch ops would cost more than the update
    deltas_np = deltas.cpu().numpy()
    decay = (gamma * lam * (1.0 - dones)).cpu().numpy()
    advantages = np.zeros_like(deltas_np)
    running = np.zeros_like(deltas_np[0])
    for t in reversed(range(len(deltas_np))):
        running = deltas_np[t] + decay[t] * running
        advantages[t] = running
    advantages = torch.as_tensor(advantages, device=rewards.device)
    return advantages, advantages + values


def normalized(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean()) / (x.std() + 1e-8)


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
def collect_rollout(envs, actor: Actor, normalizer: Normalizer, next_obs: np.ndarray, steps_per_env: int, device):
    """One on-policy batch as [T, N, ...] tensors, from the normalised observation next_obs; returns it, the normalised
    observation to continue from, and (return, length, env steps into the rollout) of every episode that ended.
    With SAME_STEP autoreset each stored transition is a real env step, and s' is the true final observation where an
    episode ended (normalised with the statistics that include this step, as VecNormalize does)."""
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
    episodes = []
    for t in range(steps_per_env):
        # u ~ pi(.|s) is drawn here, not by an Actor.sample returning (u, logp) as in the other scripts: log pi_old(u|s)
        # comes after the rollout, for the whole batch in one pass (below), and a per-step one would round otherwise
        with torch.inference_mode():
            mean, log_std = actor(torch.as_tensor(next_obs, device=device))
            u = mean + log_std.exp() * torch.randn_like(mean)
            action = actor.env_action(u).cpu().numpy()
        D["obs"][t], D["u"][t] = next_obs, u.cpu().numpy()
        raw_obs, reward, terminated, truncated, infos = envs.step(action)
        dones = terminated | truncated
        D["rewards"][t], D["terminations"][t], D["dones"][t] = normalizer.reward(reward, dones), terminated, dones
        next_obs = normalizer.observation(raw_obs, update=True)
        D["next_obs"][t] = next_obs
        if "_final_obs" in infos:
            for i in np.flatnonzero(infos["_final_obs"]):
                D["next_obs"][t, i] = normalizer.observation(infos["final_obs"][i], update=False)
                episode = infos["final_info"]["episode"]
                episodes.append((float(episode["r"][i]), int(episode["l"][i]), (t + 1) * n))
    batch = {k: torch.as_tensor(v, device=device) for k, v in D.items()}
    with torch.no_grad():  # log pi_old(u|s) of the whole rollout at once: the policy did not change while collecting
        batch["logp"] = policy_log_prob(*actor(batch["obs"]), batch["u"])
    return batch, next_obs, episodes


EVAL_SEED_OFFSET = 10_000  # evaluation episodes never share reset seeds with training


def evaluate(actor: Actor, normalizer: Normalizer, eval_env, episodes: int, seed: int) -> list:
    """Deterministic evaluation, action = the mean clipped and rescaled, observations normalised with frozen statistics;
    episode i starts from reset(seed=seed + 10000 + i)."""
    returns = []
    for i in range(episodes):
        obs, _ = eval_env.reset(seed=seed + EVAL_SEED_OFFSET + i)
        done, total = False, 0.0
        while not done:
            with torch.inference_mode():
                obs = torch.as_tensor(normalizer.observation(obs, update=False), device=actor.action_scale.device)
                mean, _ = actor(obs)
                action = actor.env_action(mean).cpu().numpy()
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
    """The actor (its steps are trust-region steps, no optimiser), the critic with its Adam and the normaliser."""
    actor = Actor(obs_dim, action_space, args.hidden_size, args.log_std_init).to(device)
    critic = Critic(obs_dim, args.hidden_size).to(device)
    fused = dict(fused=True) if torch.device(device).type in ("cpu", "cuda") else {}
    return SimpleNamespace(
        actor=actor,
        critic=critic,
        critic_optimizer=optim.Adam(critic.parameters(), lr=args.learning_rate, eps=args.adam_eps, **fused),
        normalizer=Normalizer(
            obs_dim, args.num_envs, args.gamma, args.norm_obs, args.norm_reward, args.clip_obs, args.clip_reward
        ),
    )


def load_checkpoint(path: str, device):
    """Rebuilds actor, critic and normaliser (with its saved statistics) from a --save-model file; returns the agent
    with the training args."""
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
    """TRPO for --total-timesteps env steps, from scratch or from resume = (checkpoint, its path) on; a signal in stop
    (stop_signals()) ends the run after its current update, with a checkpoint."""
    run = Run(args, resume, stop)  # the run's name and folder, its counters, writer and checkpoints; seeds every RNG
    envs, eval_env = make_vector_env(args.env_id, args.num_envs), make_eval_env(args, run.name)
    agent = build(args, envs.single_observation_space.shape[0], envs.single_action_space, device)
    actor, critic, critic_optimizer, normalizer = agent.actor, agent.critic, agent.critic_optimizer, agent.normalizer
    counts = {"rejected_updates": 0}  # the trust-region steps whose line search kept no step, over the run
    next_obs, _ = envs.reset(seed=args.seed)
    # on resume all restored: the networks, Adam, the normaliser's statistics and returns, the normalised next_obs;
    # where the envs start from a reset instead, run.start hands the reset observation to the normaliser
    next_obs = run.start(envs, eval_env, next_obs, {"agent": agent, "counts": counts})
    steps_per_env, num_iterations = args.num_steps // args.num_envs, args.total_timesteps // args.num_steps

    for iteration in run.iterations(num_iterations, args.num_steps):
        if args.anneal_lr:  # linearly to 0 over the run (PR L263-266)
            critic_optimizer.param_groups[0]["lr"] = (1.0 - iteration / num_iterations) * args.learning_rate

        # ---- rollout with the current policy
        with run.timed("rollout"):
            D, next_obs, episodes = collect_rollout(envs, actor, normalizer, next_obs, steps_per_env, device)
        run.count(args.num_steps, episodes)

        # ---- advantages from the value network that collected the rollout (as sb3: policy step first, then critic)
        with run.timed("advantage"), torch.no_grad():
            values, next_values = bootstrap_values(critic, D["obs"], D["next_obs"], D["terminations"], D["dones"])
            advantages, returns = gae(
                D["rewards"], values, next_values, D["terminations"], D["dones"], args.gamma, args.gae_lambda
            )
        flat = {k: D[k].reshape(args.num_steps, *D[k].shape[2:]) for k in ("obs", "u", "logp")}
        flat["advantages"], returns = advantages.reshape(-1), returns.reshape(-1)
        infos = []  # trpo_step()'s info of each trust-region step of this update

        # ---- the policy step on the whole rollout, then the value network on the GAE returns (sb3); or, with
        # --policy-per-minibatch, a policy step after each of the value network's minibatch steps (the PR)
        with run.timed("actor"):
            if not args.policy_per_minibatch:
                infos.append(policy_step(actor, flat, args))
        # the value network: Adam on the MSE to the GAE returns A_t + V(s_t), --vf-epochs shuffled passes of
        # minibatches (sb3's critic update). With --policy-per-minibatch the actor's trust-region steps run in here,
        # one after each minibatch's Adam step (the PR's loop, L347-386), and the phase is timed as "critic_actor"
        with run.timed("critic_actor" if args.policy_per_minibatch else "critic"):
            value_loss, value_steps, kl_over = torch.zeros((), device=device), 0, False
            for _ in range(args.vf_epochs):
                perm = torch.randperm(args.num_steps, device=device)
                for start in range(0, args.num_steps, args.minibatch_size):
                    idx = perm[start : start + args.minibatch_size]
                    loss = F.mse_loss(critic(flat["obs"][idx]), returns[idx])
                    critic_optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if args.max_grad_norm is not None:  # the MSE's gradient is twice the PR's of 0.5 MSE (L349-352)
                        nn.utils.clip_grad_norm_(critic.parameters(), 2 * args.max_grad_norm)
                    critic_optimizer.step()
                    value_loss += loss.detach()
                    value_steps += 1
                    if args.policy_per_minibatch:
                        infos.append(policy_step(actor, {k: v[idx] for k, v in flat.items()}, args))
                        kl_over = args.kl_early_stop and infos[-1]["approx_kl"] > args.target_kl
                if kl_over:  # an epoch's last minibatch had approx KL > --target-kl: no further epoch (L388-390)
                    break
        info = {k: float(np.mean([i[k] for i in infos])) for k in infos[0]}  # the mean over this update's steps
        counts["rejected_updates"] += sum(not i["accepted"] for i in infos)

        # ---- log (CleanRL's keys, once per update), evaluate (a separate env, the normaliser frozen), checkpoint
        out_of_bounds_fraction, out_of_bounds_error = out_of_bounds(flat["u"])  # Fig. 2b; u is in the Box's units
        run.log(
            {
                "charts/out_of_bounds_fraction": out_of_bounds_fraction,
                "charts/out_of_bounds_error": out_of_bounds_error,
                "charts/learning_rate": critic_optimizer.param_groups[0]["lr"],
                "losses/policy_steps": len(infos),
                "losses/value_steps": value_steps,
                "losses/approx_kl": info["approx_kl"],
                "losses/kl": info["kl"],
                "losses/surrogate_improvement": info["improvement"],
                "losses/line_search_steps": info["steps"],
                "losses/line_search_accepted": info["accepted"],
                "losses/full_step_kl": info["full_step_kl"],
                "losses/rejected_updates": counts["rejected_updates"],
                "losses/policy_objective": info["objective"],
                "losses/value_loss": value_loss.item() / value_steps,
                "losses/std": actor.log_std.exp().mean().item(),
                "losses/explained_variance": explained_variance(values.reshape(-1), returns),
                "losses/advantage_std": advantages.std().item(),
            }
        )
        run.evaluate(lambda: evaluate(actor, normalizer, eval_env, args.eval_episodes, args.seed))
        run.end_iteration(next_obs)

    return run.finish(
        {"actor": actor.state_dict(), "critic": critic.state_dict(), "normalizer": normalizer.state_dict()}
    )


def main(argv=None):
    args, resume = parse_args(argv), None
    if args.resume:  # the run's stored args as they are (its preset applied when it started), not parse_args'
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
