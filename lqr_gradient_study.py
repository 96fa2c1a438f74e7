# Figure 3 of "Revisiting Proximal Policy Optimization" (§4.2, Appendix E): the policy gradient implied by TD-trained
# Q-critics against the exact ∇_K J of a random LQR with a linear Gaussian actor (all closed forms, never estimated).
# Four critic configurations, one shared trajectory per run, one batched ensemble. Usage and outputs: docs/lqr.md.
import csv
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace

# MKL reads MKL_CBWR once, as torch loads it. AUTO fixes its code path, so that a matmul's roundings no longer depend
# on where its operands sit in memory: a same-seed run, a resumed run and a reloaded model then compute bitwise alike
# on any x86 CPU (without it, on an AMD EPYC, they did not; docs/checkpoints.md). Set MKL_CBWR yourself to override.
os.environ.setdefault("MKL_CBWR", "AUTO")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.transforms  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402

# Appendix E: the default plus one variation at a time.
CONFIGS = ("off-policy", "on-policy", "min-target", "no-layernorm")
ESTIMATORS = ("pathwise", "score")
CSV_NAME = "lqr_gradient_study.csv"
FIGURE_NAME = "figure3_lqr_cosine.png"
SUMMARY_NAME = "figure3_summary.md"
BOOTSTRAP_RESAMPLES = 10000
CSV_COLUMNS = (
    "dimension",
    "configuration",
    "run",
    "interactions",
    "critic",
    "estimator",
    "cosine",
    "relative_error",
)


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (systems, trajectories, critic initialisation, minibatches)"""
    torch_deterministic: bool = True
    """if toggled, `torch.use_deterministic_algorithms(True)`"""
    threads: int = 2
    """torch.set_num_threads (the reference machine has 2 cores)"""
    results_dir: str = "results/lqr_gradient_study"
    """folder that receives the CSV, the Figure 3 style PNG and its markdown summary"""
    plot_csv: tuple[str, ...] = ()
    """instead of the study: redraw the figure and the summary from these CSVs of earlier runs (rows concatenated, e.g.
    one CSV per dimension) into --results-dir, without training. Dimensions, configurations, runs and interactions are
    read from the rows; the CSV does not store the width or the TD updates per iteration, so the title takes them from
    --hidden-size and --td-updates-per-iter (or --quick): give those the run used"""
    quick: bool = False
    """smoke-test scale (about a minute on 2 cores): 2 runs, 40000 interactions, 500 TD updates per iteration,
    width 64 (QUICK_OVERRIDES); flags given explicitly win"""
    dims: tuple[int, ...] = (2, 8, 16)
    """LQR state dimensions, one figure panel each (action dimension is max(1, n // 2))"""
    configs: tuple[str, ...] = CONFIGS
    """critic configurations of Appendix E: off-policy, on-policy, min-target, no-layernorm"""
    num_runs: int = 10
    """independent runs per dimension (a fresh random system, trajectory and critics each)"""
    num_critics: int = 2
    """critics per configuration (PPO+ uses two)"""
    interactions_per_iter: int = 5000
    """on-policy environment interactions collected per iteration (Appendix E: 5,000)"""
    td_updates_per_iter: int = 5000
    """TD updates of every critic per iteration (Appendix E: 5,000)"""
    eval_every: int = 20000
    """interactions between two gradient evaluations (Appendix E: 20,000)"""
    total_interactions: int = 100000
    """interactions per run (the paper does not state it; 100,000 gives 5 evaluation points)"""
    buffer_size: int = 50000
    """replay-buffer capacity of the off-policy configurations (PPO+ Table 2: 5e4)"""
    batch_size: int = 250
    """TD minibatch size (PPO+ Table 2: 250)"""
    learning_rate: float = 3e-4
    """Adam learning rate of the critics (PPO+ Table 2)"""
    gamma: float = 0.99
    """discount factor (PPO+ Table 2)"""
    hidden_size: int = 256
    """units of each of the two hidden layers of a critic (PPO+ Table 2: 256)"""
    sigma: float = 0.3
    """fixed exploration std of the linear Gaussian actor u = Kx + σε"""
    gain_step: float = 0.02
    """damped Gauss-Newton step of the shared gain per iteration: K <- K - step (R + γBᵀPB)⁻¹ ∇_K J Σ_γ⁻¹ / 2"""
    reward_scale: float = 0.01
    """rewards fed to TD are -reward_scale * cost (cosine is scale free; relative error compares to the scaled truth)"""
    open_loop_radius: float = 0.9
    """spectral radius of the random A (< 1, so the initial gain K = 0 is stabilising)"""
    process_noise: float = 0.01
    """process noise W = process_noise * I"""
    score_samples: int = 4
    """actions drawn per state by the score-function estimator (>= 2, leave-one-out baseline)"""
    eval_chunk: int = 1000
    """states per chunk when evaluating the critics' gradients (bounds memory)"""
    benchmark_td_update: bool = False
    """instead of the study: time one TD update of the whole ensemble at --hidden-size for each of --dims, the
    reference update and the fast one interleaved, and print the mean ms of each (docs/lqr.md)"""
    benchmark_updates: int = 50
    """--benchmark-td-update: timed updates per measurement (after 5 warm-up updates)"""
    benchmark_repeats: int = 3
    """--benchmark-td-update: measurements of each update, interleaved (old, new, old, new, ...)"""


# --quick: the smoke-test scale; parse_args puts it under the command line, so explicit flags win.
QUICK_OVERRIDES = dict(num_runs=2, total_interactions=40000, td_updates_per_iter=500, hidden_size=64)
POSITIVE_FIELDS = (
    "num_runs",
    "interactions_per_iter",
    "td_updates_per_iter",
    "eval_every",
    "total_interactions",
    "buffer_size",
    "batch_size",
    "hidden_size",
    "threads",
    "eval_chunk",
    "benchmark_updates",
    "benchmark_repeats",
)


def parse_args(argv=None) -> Args:
    """tyro twice: the first pass reads --quick, the second parses on top of QUICK_OVERRIDES so explicit flags win."""
    first = tyro.cli(Args, args=argv)
    return tyro.cli(Args, args=argv, default=replace(first, **QUICK_OVERRIDES)) if first.quick else first


def check_args(args: Args) -> None:
    """Refuses flag values that cannot work, with one line each, before anything is built."""
    unknown = [c for c in args.configs if c not in CONFIGS]
    problems = [
        (
            bool(unknown) or not args.configs,
            f"unknown configuration(s) {unknown or '(none given)'}; choose from {', '.join(CONFIGS)}",
        ),
        (len(set(args.configs)) != len(args.configs), "--configs lists a configuration twice"),
        *[
            (getattr(args, name) <= 0, f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
            for name in POSITIVE_FIELDS
        ],
        (not args.dims or min(args.dims) <= 0, f"--dims must be positive state dimensions, got {args.dims}"),
        (args.num_critics < 2 and "min-target" in args.configs, "min-target needs --num-critics >= 2"),
        (args.num_critics < 1 or args.score_samples < 2, "--num-critics must be >= 1 and --score-samples >= 2"),
        (
            args.eval_every % max(args.interactions_per_iter, 1) or args.total_interactions % max(args.eval_every, 1),
            "--eval-every must be a multiple of --interactions-per-iter, "
            "and --total-interactions a multiple of --eval-every",
        ),
        (
            args.buffer_size < args.interactions_per_iter,
            "--buffer-size must hold at least one iteration (--interactions-per-iter)",
        ),
        (
            not 0.0 < args.gamma < 1.0 or args.sigma <= 0 or args.learning_rate <= 0 or args.reward_scale <= 0,
            "need 0 < --gamma < 1 and positive --sigma, --learning-rate, --reward-scale",
        ),
        (
            not 0.0 < args.gain_step <= 1.0
            or not 0.0 < args.open_loop_radius < (1.0 / math.sqrt(args.gamma) if 0.0 < args.gamma < 1.0 else math.inf),
            "need 0 < --gain-step <= 1 and 0 < --open-loop-radius < 1/sqrt(gamma)",
        ),
    ]
    for failed, message in problems:
        if failed:
            raise SystemExit(f"error: {message}")


# ---------------------------------------------------------------- critic configurations, replay buffer, batched critics
def config_settings(config: str) -> dict:
    """What each Appendix E configuration changes relative to the default (off-policy)."""
    if config not in CONFIGS:
        raise SystemExit(f"error: unknown configuration {config!r}; choose from {', '.join(CONFIGS)}")
    return dict(on_policy=config == "on-policy", min_target=config == "min-target", layernorm=config != "no-layernorm")


def buffer_window(config: str, args: Args) -> int:
    """Newest transitions a configuration's critics may sample: only the current policy's
    interactions_per_iter for on-policy (older data discarded), the whole replay buffer otherwise."""
    return args.interactions_per_iter if config_settings(config)["on_policy"] else args.buffer_size


class ReplayBuffer:
    """FIFO storage of (s, a, r, s') per run, shared by all configurations of that run (the same data
    distribution, Appendix E); configurations differ only in the window of newest transitions
    they sample from (`buffer_window`)."""

    def __init__(self, num_runs: int, capacity: int, n: int, m: int):
        self.capacity, self.n, self.m = capacity, n, m
        self.data = torch.zeros(num_runs, capacity, 2 * n + m + 1)
        self.ptr, self.size = 0, 0

    def add(self, states, actions, rewards, next_states):
        rows = torch.cat(
            [
                torch.as_tensor(x, dtype=torch.float32)
                for x in (states, actions, np.asarray(rewards)[..., None], next_states)
            ],
            dim=-1,
        )
        rows = rows[:, -self.capacity :]  # more than capacity at once: only the newest survive
        self.data[:, (self.ptr + torch.arange(rows.shape[1])) % self.capacity] = rows
        self.ptr = int((self.ptr + rows.shape[1]) % self.capacity)
        self.size = min(self.size + rows.shape[1], self.capacity)

    def newest_indices(self, window: int) -> torch.Tensor:
        """Storage positions of the newest min(window, size) transitions, newest first."""
        return (self.ptr - 1 - torch.arange(min(window, self.size))) % self.capacity

    def contents(self, run: int, window: int) -> torch.Tensor:
        """The transitions a configuration with this window can see, as rows [s, a, r, s']."""
        return self.data[run, self.newest_indices(window)]

    def sample(self, group_runs: torch.Tensor, group_windows: torch.Tensor, batch_size: int, generator):
        """One minibatch per group (run, configuration), uniform over that group's window."""
        windows = torch.clamp(group_windows, max=self.size)
        offsets = (torch.rand(len(group_runs), batch_size, generator=generator) * windows[:, None]).long()
        flat = group_runs[:, None] * self.capacity + (self.ptr - 1 - offsets) % self.capacity
        rows = self.data.view(-1, self.data.shape[-1]).index_select(0, flat.flatten()).view(*flat.shape, -1)
        n, m = self.n, self.m
        return rows[..., :n], rows[..., n : n + m], rows[..., n + m], rows[..., n + m + 1 :]


class BatchedCritic(torch.nn.Module):
    """num_models independent PPO+ critics Q(s, a) as one batched-matmul network (weights
    [num_models, in, out], torch.baddbmm): Linear -> LayerNorm -> tanh, twice, then Linear -> 1.
    `layernorm` ([num_models] bool) switches LayerNorm off per model (the no-layernorm configuration)."""

    def __init__(self, num_models: int, in_dim: int, hidden: int, layernorm, generator=None):
        super().__init__()
        sizes = [in_dim, hidden, hidden, 1]
        self.weights, self.biases = torch.nn.ParameterList(), torch.nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):  # torch.nn.Linear's default initialisation
            bound = 1.0 / math.sqrt(fan_in)
            for plist, shape in (
                (self.weights, (num_models, fan_in, fan_out)),
                (self.biases, (num_models, 1, fan_out)),
            ):
                plist.append(torch.nn.Parameter((torch.rand(shape, generator=generator) * 2 - 1) * bound))
        self.ln_gain = torch.nn.Parameter(torch.ones(2, num_models, 1, hidden))
        self.ln_bias = torch.nn.Parameter(torch.zeros(2, num_models, 1, hidden))
        self.register_buffer("layernorm", torch.as_tensor(layernorm, dtype=torch.bool).reshape(num_models))

    def forward(self, states, actions):
        """states [num_models, N, n], actions [num_models, N, m] -> Q [num_models, N]."""
        h = torch.cat([states, actions], dim=-1)
        use_ln = self.layernorm[:, None, None]
        for i in range(2):
            h = torch.baddbmm(self.biases[i], h, self.weights[i])
            normed = torch.nn.functional.layer_norm(h, h.shape[-1:]) * self.ln_gain[i] + self.ln_bias[i]
            h = torch.tanh(torch.where(use_ln, normed, h))
        return torch.baddbmm(self.biases[2], h, self.weights[2]).squeeze(-1)


def make_ensemble(args: Args, n: int, generator=None):
    """One batched ensemble for all runs x configurations x critics of dimension n. Groups are
    (run, configuration), group = run * len(configs) + config; model = group * num_critics + critic.
    Returns the critic and, per group, its run, buffer window and min-target flag."""
    R, C = args.num_runs, args.num_critics
    settings = [config_settings(c) for c in args.configs] * R
    group_runs = torch.arange(R).repeat_interleave(len(args.configs))
    group_windows = torch.tensor([buffer_window(c, args) for c in args.configs] * R)
    min_target = torch.tensor([s["min_target"] for s in settings])
    layernorm = torch.tensor([s["layernorm"] for s in settings]).repeat_interleave(C)
    critic = BatchedCritic(len(settings) * C, n + action_dim(n), args.hidden_size, layernorm, generator)
    return critic, group_runs, group_windows, min_target


# ---------------------------------------------------------------- the math of the LQR
# Exact closed forms (float64 numpy). Cost c = xᵀQx + uᵀRu, reward = -c, x' = Ax + Bu + w, w ~ N(0, W),
# x₀ ~ N(0, S₀), actor u = Kx + σε, ε ~ N(0, I_m).
@dataclass
class LQRSystem:
    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    W: np.ndarray
    S0: np.ndarray


def action_dim(n: int) -> int:
    """Action dimension of the generated n-D systems: 1, 4, 8 for n = 2, 8, 16."""
    return max(1, n // 2)


def make_system(n: int, seed, open_loop_radius: float = 0.9, process_noise: float = 0.01) -> LQRSystem:
    """Seeded random system: A = ρ M / spectral_radius(M) with M_ij ~ N(0, 1) (so K = 0 is stabilising
    for ρ < 1/√γ), B_ij ~ N(0, 1/n) with m = action_dim(n) columns, Q = I_n, R = I_m,
    W = process_noise I_n, S₀ = I_n."""
    rng = np.random.default_rng(seed)
    m = action_dim(n)
    M = rng.standard_normal((n, n))
    A = open_loop_radius * M / np.max(np.abs(np.linalg.eigvals(M)))
    B = rng.standard_normal((n, m)) / np.sqrt(n)
    return LQRSystem(A=A, B=B, Q=np.eye(n), R=np.eye(m), W=process_noise * np.eye(n), S0=np.eye(n))


def closed_loop(sys: LQRSystem, K: np.ndarray, gamma: float) -> np.ndarray:
    """A_K = A + BK; raises ValueError unless γ ρ(A_K)² < 1 (finite discounted cost)."""
    AK = sys.A + sys.B @ K
    if gamma * np.max(np.abs(np.linalg.eigvals(AK))) ** 2 >= 1.0:
        raise ValueError("gain K does not stabilise the discounted system")
    return AK


def lyapunov_P(sys: LQRSystem, K: np.ndarray, gamma: float) -> np.ndarray:
    """P = Q + KᵀRK + γ A_Kᵀ P A_K (discounted Lyapunov equation), so V(x) = xᵀPx + c_K."""
    AK = closed_loop(sys, K, gamma)
    return scipy.linalg.solve_discrete_lyapunov(np.sqrt(gamma) * AK.T, sys.Q + K.T @ sys.R @ K)


def value_constant(sys: LQRSystem, P: np.ndarray, sigma: float, gamma: float) -> float:
    """c_K = [σ² tr(R + γBᵀPB) + γ tr(PW)] / (1 - γ): the noise part of V(x) = xᵀPx + c_K."""
    return (sigma**2 * np.trace(sys.R + gamma * sys.B.T @ P @ sys.B) + gamma * np.trace(P @ sys.W)) / (1.0 - gamma)


def q_matrix(sys: LQRSystem, P: np.ndarray, gamma: float) -> np.ndarray:
    """H with Q(x,u) = [x;u]ᵀ H [x;u] + q_constant: H = [[Q + γAᵀPA, γAᵀPB], [γBᵀPA, R + γBᵀPB]]."""
    A, B = sys.A, sys.B
    return np.block(
        [[sys.Q + gamma * A.T @ P @ A, gamma * A.T @ P @ B], [gamma * B.T @ P @ A, sys.R + gamma * B.T @ P @ B]]
    )


def q_constant(sys: LQRSystem, P: np.ndarray, sigma: float, gamma: float) -> float:
    """γ (tr(PW) + c_K): the action-independent constant of Q^π (cost convention)."""
    return gamma * (np.trace(P @ sys.W) + value_constant(sys, P, sigma, gamma))


def expected_cost(sys: LQRSystem, K: np.ndarray, sigma: float, gamma: float) -> float:
    """J(K) = E_{x₀~N(0,S₀)} V(x₀) = tr(P S₀) + c_K (discounted cost; the return is -J)."""
    P = lyapunov_P(sys, K, gamma)
    return float(np.trace(P @ sys.S0) + value_constant(sys, P, sigma, gamma))


def discounted_state_cov(sys: LQRSystem, K: np.ndarray, sigma: float, gamma: float) -> np.ndarray:
    """Σ_γ = Σ_t γ^t E[x_t x_tᵀ] (unnormalised discounted second moment). From
    E[x_{t+1}x_{t+1}ᵀ] = A_K E[x_t x_tᵀ] A_Kᵀ + σ²BBᵀ + W one gets (the issue's formula, verified, and
    tested by Monte Carlo): Σ_γ = S₀ + γ A_K Σ_γ A_Kᵀ + γ(σ²BBᵀ + W)/(1 - γ).
    The normalised visitation d^π_γ has second moment (1 - γ) Σ_γ."""
    AK = closed_loop(sys, K, gamma)
    noise = sigma**2 * sys.B @ sys.B.T + sys.W
    return scipy.linalg.solve_discrete_lyapunov(np.sqrt(gamma) * AK, sys.S0 + gamma * noise / (1.0 - gamma))


def gain_residual(sys: LQRSystem, P: np.ndarray, K: np.ndarray, gamma: float) -> np.ndarray:
    """E_K = (R + γBᵀPB)K + γBᵀPA: ½ ∇_u Q(x, Kx) = E_K x."""
    return (sys.R + gamma * sys.B.T @ P @ sys.B) @ K + gamma * sys.B.T @ P @ sys.A


def policy_gradient(sys: LQRSystem, K: np.ndarray, sigma: float, gamma: float) -> np.ndarray:
    """∇_K J = 2 E_K Σ_γ for the COST J (negate for the reward); zero at the discounted Riccati gain."""
    P = lyapunov_P(sys, K, gamma)
    return 2.0 * gain_residual(sys, P, K, gamma) @ discounted_state_cov(sys, K, sigma, gamma)


def riccati_gain(sys: LQRSystem, gamma: float) -> np.ndarray:
    """Optimal discounted gain K* = -γ(R + γBᵀP*B)⁻¹BᵀP*A, P* from the DARE of (√γA, √γB, Q, R);
    σ does not change it."""
    P = scipy.linalg.solve_discrete_are(np.sqrt(gamma) * sys.A, np.sqrt(gamma) * sys.B, sys.Q, sys.R)
    return -gamma * np.linalg.solve(sys.R + gamma * sys.B.T @ P @ sys.B, sys.B.T @ P @ sys.A)


def gain_step(sys: LQRSystem, K: np.ndarray, gamma: float, step: float) -> np.ndarray:
    """The documented improvement of the shared policy: a damped Gauss-Newton (natural-gradient) step
    K <- K - step (R + γBᵀPB)⁻¹ ∇_K J Σ_γ⁻¹ / 2 = K - step (R + γBᵀPB)⁻¹ E_K, i.e. a convex
    combination of K and the policy-iteration gain; it decreases J and keeps K stabilising for step <= 1."""
    P = lyapunov_P(sys, K, gamma)
    return K - step * np.linalg.solve(sys.R + gamma * sys.B.T @ P @ sys.B, gain_residual(sys, P, K, gamma))


def target_gradient(sys: LQRSystem, K: np.ndarray, sigma: float, gamma: float, reward_scale: float = 1.0):
    """What the estimators below converge to for the exact critic reward_scale * Q^π_reward on states
    drawn from d^π_γ (Figure 3's E_{s~d^π} ∇Q^π): -reward_scale (1 - γ) ∇_K J."""
    return -reward_scale * (1.0 - gamma) * policy_gradient(sys, K, sigma, gamma)


def exact_critic(sys: LQRSystem, K: np.ndarray, sigma: float, gamma: float, reward_scale: float = 1.0):
    """Critic callable (states [..., N, n], actions [..., N, m]) -> [..., N] returning the exact
    reward_scale * Q^π(s, a) of the reward -c (torch, differentiable)."""
    P = lyapunov_P(sys, K, gamma)
    H = q_matrix(sys, P, gamma)
    const = q_constant(sys, P, sigma, gamma)

    def critic(states, actions):
        z = torch.cat([states, actions], dim=-1)
        Ht = torch.as_tensor(H, dtype=z.dtype)
        return -reward_scale * (((z @ Ht) * z).sum(-1) + const)

    return critic


# ---------------------------------------------------------------- one TD update of the whole ensemble
# The study's hot loop: every iteration runs td_updates_per_iter of these. td_update computes the gradient autograd
# computes through BatchedCritic.forward, to float rounding (td_update_autograd, the update as it was first written,
# is kept as its reference and tested against it), but by hand: one pass over the [models, batch, hidden]
# activations per elementwise step, in place and into a reused workspace, no autograd graph, no torch.where over the
# activations, and the fused Adam of torch.optim. Speed: docs/lqr.md.
LN_EPS = 1e-5  # torch.nn.functional.layer_norm's default eps


def td_update_autograd(critic, optimizer, buffer, group_runs, group_windows, min_target, K_groups, args, gen):
    """One TD update of every critic, the reference: a minibatch per group (run, configuration) from its window,
    a' ~ π(s') and the targets under no-grad, then autograd through BatchedCritic.forward and optimizer.step().
    K_groups [G, m, n]: each group's gain. Returns the loss (sum over models of the mean squared TD error)."""
    G, C = len(group_runs), args.num_critics
    per_model = lambda x: x.repeat_interleave(C, dim=0)  # noqa: E731  [G, ...] -> [G*C, ...]
    bs, ba, br, bs2 = buffer.sample(group_runs, group_windows, args.batch_size, gen)
    with torch.no_grad():
        ba2 = bs2 @ K_groups.transpose(-1, -2) + args.sigma * torch.randn(ba.shape, generator=gen)
        q_next = critic(per_model(bs2), per_model(ba2)).view(G, C, -1)
        y = td_targets(br, q_next, args.gamma, min_target)
    q = critic(per_model(bs), per_model(ba)).view(G, C, -1)
    loss = ((q - y) ** 2).mean(-1).sum()  # independent critics: per-model losses summed
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.detach()


def _scratch(ws: dict | None, key, shape):
    """The buffer `key` of the workspace ws, (re)allocated when its shape changes; None (allocate) without ws.
    Writing into the same memory every update instead of into fresh allocations saved up to 30 % of td_update."""
    if ws is None:
        return None
    if key not in ws or ws[key].shape != shape:
        ws[key] = torch.empty(shape)
    return ws[key]


def critic_forward(critic: "BatchedCritic", x, saved: list | None = None, ws: dict | None = None):
    """BatchedCritic.forward(s, a) by hand on x = [s, a] ([num_models, N, in]) -> Q [num_models, N], in place and
    into the buffers of ws (a dict; see _scratch) where it can. LayerNorm with the biased variance and eps of torch's;
    it is switched off per model without a torch.where over the activations: mean = 0, rstd = 1, gain = 1, bias = 0
    there, so those models see the pre-activation itself, bit for bit. `saved` (a list) receives what
    critic_backward needs."""
    ln = critic.layernorm[:, None, None]
    h = x
    for i in range(2):
        shape = (*h.shape[:-1], critic.weights[i].shape[-1])
        a = torch.baddbmm(critic.biases[i], h, critic.weights[i], out=_scratch(ws, ("a", i), shape))
        xhat = a.sub_(torch.where(ln, a.mean(-1, keepdim=True), 0.0))
        var = torch.linalg.vector_norm(xhat, dim=-1, keepdim=True).square_().div_(xhat.shape[-1])
        rstd = torch.where(ln, var.add_(LN_EPS).rsqrt_(), 1.0)
        xhat.mul_(rstd)
        gain, bias = torch.where(ln, critic.ln_gain[i], 1.0), torch.where(ln, critic.ln_bias[i], 0.0)
        y = torch.addcmul(bias, xhat, gain, out=_scratch(ws, ("y", i), shape)).tanh_()
        if saved is not None:
            saved.append((h, xhat, rstd, gain, y))
        h = y
    if saved is not None:
        saved.append(h)
    return torch.baddbmm(critic.biases[2], h, critic.weights[2]).squeeze(-1)


def critic_backward(critic: "BatchedCritic", saved: list, dq, ws: dict | None = None) -> dict:
    """The gradient of Σ dq·Q w.r.t. every parameter of the critic (dq [num_models, N]), from critic_forward's `saved`
    (which it overwrites), into the buffers of ws where it can: the backward of Linear, tanh (∂p = ∂y (1 - y²)), gain
    and bias, and LayerNorm (∂a = rstd (g∂p - mean(g∂p) - x̂ mean(g∂p x̂)), means over the units, as bmm with
    gain / units). Models without LayerNorm get ∂a = ∂p and zero gradients of gain and bias, as through the
    torch.where of BatchedCritic.forward. Returns {parameter: gradient}."""
    ln = critic.layernorm[:, None, None]
    *layers, h = saved
    dq = dq.unsqueeze(-1)
    grads = {critic.weights[2]: torch.bmm(h.transpose(1, 2), dq), critic.biases[2]: dq.sum(1, keepdim=True)}
    # an outer product: a broadcast multiply, not a bmm with k = 1
    dh = torch.mul(dq, critic.weights[2].transpose(1, 2), out=_scratch(ws, ("dh", 1), h.shape))
    d_gain, d_bias = [None, None], [None, None]
    for i in (1, 0):
        h_in, xhat, rstd, gain, y = layers[i]
        dp = torch.ops.aten.tanh_backward.grad_input(dh, y, grad_input=dh)
        dp_xhat = torch.mul(dp, xhat, out=y)  # y is not needed any more
        d_bias[i] = torch.where(ln, dp.sum(1, keepdim=True), 0.0)
        d_gain[i] = torch.where(ln, dp_xhat.sum(1, keepdim=True), 0.0)
        unit_mean = gain.transpose(1, 2) / gain.shape[-1]
        c1 = torch.where(ln, torch.bmm(dp, unit_mean), 0.0)
        c2 = torch.where(ln, torch.bmm(dp_xhat, unit_mean), 0.0)
        da = torch.addcmul(c1.neg_(), dp, gain, out=dp).addcmul_(xhat, c2, value=-1.0).mul_(rstd)
        weight = critic.weights[i]
        grads[weight] = torch.bmm(h_in.transpose(1, 2), da, out=_scratch(ws, ("dW", i), weight.shape))
        grads[critic.biases[i]] = da.sum(1, keepdim=True)
        if i:
            dh = torch.bmm(da, weight.transpose(1, 2), out=_scratch(ws, ("dh", 0), h_in.shape))
    grads[critic.ln_gain], grads[critic.ln_bias] = torch.stack(d_gain), torch.stack(d_bias)
    return grads


@torch.no_grad()
def td_update(critic, optimizer, buffer, group_runs, group_windows, min_target, K_groups, args, gen):
    """One TD update of every critic: the same minibatch, a', targets, loss and gradient as td_update_autograd
    (the same draws from `gen`, in the same order), with the gradient from critic_backward, and the activations in a
    workspace kept on the critic (the targets' pass uses it before the critics' pass; the weights' .grad are buffers
    of it, overwritten by the next update). Returns the loss."""
    G, C = len(group_runs), args.num_critics
    ws = critic.__dict__.setdefault("td_workspace", {})
    bs, ba, br, bs2 = buffer.sample(group_runs, group_windows, args.batch_size, gen)
    ba2 = bs2 @ K_groups.transpose(-1, -2) + args.sigma * torch.randn(ba.shape, generator=gen)
    per_model = lambda s, a: torch.cat([s, a], -1)[:, None].expand(G, C, *s.shape[1:-1], -1).flatten(0, 1)  # noqa: E731
    y = td_targets(br, critic_forward(critic, per_model(bs2, ba2), ws=ws).view(G, C, -1), args.gamma, min_target)
    saved = []
    error = critic_forward(critic, per_model(bs, ba), saved, ws) - y.flatten(0, 1)
    grads = critic_backward(critic, saved, error * (2.0 / error.shape[-1]), ws)
    for p in critic.parameters():
        p.grad = grads[p]
    optimizer.step()
    return error.square().mean(-1).sum()


# ---------------------------------------------------------------- the math of the critics' gradients
def td_targets(rewards, q_next, gamma: float, min_target):
    """PPO+ critic targets without target network (Algorithm 1, line 12, computed under no-grad with
    the current critics). Plain (not soft) targets: for a fixed σ the entropy term only shifts Q^π by
    a constant and leaves ∇_K unchanged, so the exact Q^π above stays the regression target.
    rewards [G, B]; q_next [G, C, B] = Q_i(s', a'), a' ~ π(s'), for the C critics of group G;
    min_target [G] bool. Returns y [G, C, B]: r + γ Q_i(s', a'), or r + γ min_j Q_j(s', a') (min-target)."""
    boot_min = q_next.min(dim=1, keepdim=True).values.expand_as(q_next)
    boot = torch.where(torch.as_tensor(min_target, dtype=torch.bool)[:, None, None], boot_min, q_next)
    return rewards[:, None, :] + gamma * boot


def _chunks(states, chunk: int):
    return [states[..., i : i + chunk, :] for i in range(0, states.shape[-2], chunk)]


def pathwise_gradient(critic, states, K, chunk: int = 1000):
    """Deterministic (pathwise) estimate E_{s∈D}[∇_u Q̂(s, u)|_{u=Ks} sᵀ] (Figure 3's E_{s~d^π}∇Q^π).
    critic: callable (states, actions) -> Q; states [..., N, n]; K [..., m, n]. Returns [..., m, n]."""
    total = 0.0
    for s in _chunks(states, chunk):
        u = (s @ K.transpose(-1, -2)).detach().requires_grad_(True)
        (grad_u,) = torch.autograd.grad(critic(s, u).sum(), u)
        total = total + grad_u.transpose(-1, -2) @ s
    return total / states.shape[-2]


def score_gradient(critic, states, K, sigma: float, num_samples: int, generator=None, chunk: int = 1000):
    """Score-function (likelihood-ratio) estimate with baseline:
    E_{s∈D, a~π(s)}[(Q̂(s, a) - b(s)) ∇_K log π(a|s)], ∇_K log π(a|s) = (a - Ks)sᵀ/σ² = ε sᵀ/σ,
    num_samples actions per state and the leave-one-out baseline b(s) = mean of Q̂(s, ·) over the
    other actions (an unbiased V̂(s) = E_a Q̂(s, a)). Returns [..., m, n]."""
    total = 0.0
    with torch.no_grad():
        for s in _chunks(states, chunk):
            mean_u = s @ K.transpose(-1, -2)
            eps = torch.randn((num_samples, *mean_u.shape), generator=generator, dtype=s.dtype)
            q = torch.stack([critic(s, mean_u + sigma * e) for e in eps])
            adv = q - (q.sum(0, keepdim=True) - q) / (num_samples - 1)
            total = total + ((adv.unsqueeze(-1) * eps).sum(0).transpose(-1, -2) @ s)
    return total / (states.shape[-2] * num_samples * sigma)


def cosine_similarity(g, g_true):
    """Cosine between gradient matrices (flattened over the last two axes)."""
    g, g_true = g.flatten(-2), g_true.flatten(-2)
    return (g * g_true).sum(-1) / (g.norm(dim=-1) * g_true.norm(dim=-1)).clamp_min(1e-30)


def relative_error(g, g_true):
    """||g - g_true||_F / ||g_true||_F."""
    return (g - g_true).flatten(-2).norm(dim=-1) / g_true.flatten(-2).norm(dim=-1).clamp_min(1e-30)


# ---------------------------------------------------------------- collecting, evaluating, outputs
def collect_rollout(systems, K: np.ndarray, sigma: float, gamma: float, num_steps: int, rng: np.random.Generator):
    """One on-policy trajectory of num_steps interactions per system (vectorised over systems).
    After each step the episode ends with probability 1 - γ and the next state is redrawn from
    N(0, S₀); visited states are then distributed as the normalised discounted visitation d^π_γ, so
    E_D[∇_u Q^π(s, Ks) sᵀ] = (1 - γ) ∇_K J exactly. The reset is a sampling device, not a terminal
    state: the stored s' is always Ax + Bu + w and TD always bootstraps.
    K: [R, m, n]. Returns float64 arrays s [R, T, n], a [R, T, m], cost [R, T], s' [R, T, n]."""
    A, B, Qc, Rc = (np.stack([getattr(s, f) for s in systems]) for f in ("A", "B", "Q", "R"))
    Lw = np.stack([np.linalg.cholesky(s.W) for s in systems])
    L0 = np.stack([np.linalg.cholesky(s.S0) for s in systems])
    num_sys, n, m = B.shape
    eps = rng.standard_normal((num_steps, num_sys, m))
    noise = np.einsum("rij,trj->tri", Lw, rng.standard_normal((num_steps, num_sys, n)))
    fresh = np.einsum("rij,trj->tri", L0, rng.standard_normal((num_steps + 1, num_sys, n)))
    resets = rng.random((num_steps, num_sys)) > gamma
    states, actions = np.empty((num_sys, num_steps, n)), np.empty((num_sys, num_steps, m))
    next_states, costs = np.empty((num_sys, num_steps, n)), np.empty((num_sys, num_steps))
    x = fresh[-1]
    for t in range(num_steps):
        u = np.einsum("rmn,rn->rm", K, x) + sigma * eps[t]
        x2 = np.einsum("rij,rj->ri", A, x) + np.einsum("rij,rj->ri", B, u) + noise[t]
        states[:, t], actions[:, t], next_states[:, t] = x, u, x2
        costs[:, t] = np.einsum("ri,rij,rj->r", x, Qc, x) + np.einsum("ri,rij,rj->r", u, Rc, u)
        x = np.where(resets[t][:, None], fresh[t], x2)
    return states, actions, costs, next_states


def evaluate(args: Args, n: int, interactions: int, critic, systems, K, states, group_runs, gen) -> list:
    """Cosine / relative error of each critic's gradient estimates against the exact target
    -reward_scale (1 - γ) ∇_K J, on the current policy's interactions (states [R, T, n])."""
    C = args.num_critics
    truth = torch.as_tensor(
        np.stack([target_gradient(sys, k, args.sigma, args.gamma, args.reward_scale) for sys, k in zip(systems, K)]),
        dtype=torch.float32,
    )
    model_runs = group_runs.repeat_interleave(C)
    s = torch.as_tensor(states, dtype=torch.float32)[model_runs]
    Km = torch.as_tensor(K, dtype=torch.float32)[model_runs]
    estimates = dict(
        pathwise=pathwise_gradient(critic, s, Km, args.eval_chunk),
        score=score_gradient(critic, s, Km, args.sigma, args.score_samples, gen, args.eval_chunk),
    )
    rows = []
    for estimator, g in estimates.items():
        cos, rel = cosine_similarity(g, truth[model_runs]), relative_error(g, truth[model_runs])
        for model in range(len(model_runs)):
            group, critic_id = divmod(model, C)
            rows.append(
                dict(
                    dimension=n,
                    configuration=args.configs[group % len(args.configs)],
                    run=int(model_runs[model]),
                    interactions=interactions,
                    critic=critic_id,
                    estimator=estimator,
                    cosine=float(cos[model]),
                    relative_error=float(rel[model]),
                )
            )
    return rows


def write_csv(rows, path: str):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6f}" if isinstance(v, float) else v) for k, v in row.items()})


def read_csv(paths) -> list:
    """The rows of one or more study CSVs (e.g. one per dimension) concatenated, typed as evaluate() returns them.
    Uses the columns dimension, configuration, run, interactions, critic, estimator and cosine (relative_error is kept
    if present); refuses a missing column, a missing file and a row (all of those but cosine) found twice."""
    required, rows, seen = CSV_COLUMNS[:7], [], {}
    for path in paths:
        if not os.path.isfile(path):
            raise SystemExit(f"error: no such CSV {path}")
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in required if c not in (reader.fieldnames or ())]
            if missing:
                raise SystemExit(f"error: {path} lacks the column(s) {', '.join(missing)}")
            for raw in reader:
                row = {c: raw[c] for c in CSV_COLUMNS if c in raw}
                for c in ("dimension", "run", "interactions", "critic"):
                    row[c] = int(row[c])
                for c in ("cosine", "relative_error"):
                    if c in row:
                        row[c] = float(row[c])
                key = tuple(row[c] for c in required[:-1])
                if key in seen:
                    raise SystemExit(f"error: {path} repeats a row of {seen[key]}: {dict(zip(required, key))}")
                seen[key] = path
                rows.append(row)
    if not rows:
        raise SystemExit(f"error: no rows in {', '.join(paths)}")
    return rows


def dimensions_and_configs(rows):
    """The dimensions in the rows (ascending) and their configurations (in CONFIGS order)."""
    present = {r["configuration"] for r in rows}
    return sorted({r["dimension"] for r in rows}), [c for c in CONFIGS if c in present] + sorted(present - set(CONFIGS))


def cosines_after_first(rows, n: int, config: str, estimator: str = "pathwise") -> dict:
    """{run: the cosines of all its critics at its evaluations after the first}: the first evaluation (after only
    eval_every interactions) is left out. A run evaluated once has no entry."""
    by_run = {}
    for r in rows:
        if (r["dimension"], r["configuration"], r["estimator"]) == (n, config, estimator):
            by_run.setdefault(r["run"], []).append((r["interactions"], r["cosine"]))
    out = {}
    for run, evals in sorted(by_run.items()):
        first = min(i for i, _ in evals)
        if later := [c for i, c in evals if i > first]:
            out[run] = later
    return out


def run_means(rows, n: int, config: str, estimator: str = "pathwise") -> np.ndarray:
    """Each run's mean cosine over its critics and its evaluations after the first, runs in ascending order."""
    return np.array([np.mean(v) for v in cosines_after_first(rows, n, config, estimator).values()])


def bootstrap_ci(values, num_resamples: int = BOOTSTRAP_RESAMPLES, level: float = 0.95, seed: int = 0):
    """(mean, low, high): the mean of values (one per run) and its percentile bootstrap CI, num_resamples resamples of
    the values with replacement from numpy default_rng(seed). low = high = NaN below two values, all NaN for none."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return math.nan, math.nan, math.nan
    if len(values) < 2:
        return float(values.mean()), math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(num_resamples, len(values)))].mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(values.mean()), float(low), float(high)


def summarize(rows) -> dict:
    """{(dimension, configuration): {estimator: dict(mean, low, high, runs), "evaluations": [interactions used]}}:
    per estimator in the rows, the mean over runs of run_means and its 95 % bootstrap CI."""
    dims, configs = dimensions_and_configs(rows)
    estimators = [e for e in ESTIMATORS if any(r["estimator"] == e for r in rows)]
    stats = {}
    for n in dims:
        for config in configs:
            cell_rows = [r for r in rows if (r["dimension"], r["configuration"]) == (n, config)]
            if not cell_rows:
                continue
            cell = dict(evaluations=sorted({r["interactions"] for r in cell_rows})[1:])
            for e in estimators:
                means = run_means(cell_rows, n, config, e)
                cell[e] = dict(zip(("mean", "low", "high"), bootstrap_ci(means)), runs=len(means))
            stats[(n, config)] = cell
    return stats


def study_budget(rows, args: Args) -> dict:
    """What the runs cost: runs and interactions per dimension from the rows (distinct run ids, last evaluation); TD
    updates per iteration and width from args (not stored in the CSV)."""
    dims, _ = dimensions_and_configs(rows)
    return dict(
        td_updates_per_iter=args.td_updates_per_iter,
        hidden_size=args.hidden_size,
        runs={n: len({r["run"] for r in rows if r["dimension"] == n}) for n in dims},
        interactions={n: max(r["interactions"] for r in rows if r["dimension"] == n) for n in dims},
    )


def _per_dimension(values: dict) -> str:
    """'10' when every dimension has the same value, else '10 (8D) / 5 (16D)'."""
    if len(set(values.values())) == 1:
        return f"{next(iter(values.values())):,}"
    return " / ".join(f"{v:,} ({n}D)" for n, v in values.items())


def budget_text(budget: dict) -> str:
    return (
        f"{budget['td_updates_per_iter']:,} TD updates per iteration, width {budget['hidden_size']}, "
        f"{_per_dimension(budget['runs'])} runs, {_per_dimension(budget['interactions'])} interactions"
    )


def _ci_text(cell) -> str:
    if cell is None or math.isnan(cell["mean"]):
        return "n/a"
    ci = "CI n/a" if math.isnan(cell["low"]) else f"{cell['low']:.3f}, {cell['high']:.3f}"
    return f"{cell['mean']:.3f} [{ci}]"


def summary_markdown(stats: dict, budget: dict) -> str:
    """The summary as markdown: per dimension and configuration the pathwise mean cosine with its 95 % CI (the
    headline), the score-function one if the rows have it, and per dimension min-target against off-policy."""
    dims = sorted({n for n, _ in stats})
    has_score = any("score" in cell for cell in stats.values())
    lines = [
        "# Figure 3 (LQR): cosine similarity to the true gradient",
        "",
        f"Budget: {budget_text(budget)} (per dimension; runs and interactions from the CSV rows, TD updates per "
        "iteration and width from the flags, which the CSV does not store).",
        "",
        "Each run contributes its mean cosine over its critics and its evaluations after the first (the first "
        "evaluation is excluded); the table gives the mean over runs and a 95 % percentile bootstrap CI over runs "
        f"({BOOTSTRAP_RESAMPLES:,} resamples, numpy default_rng(0)). Headline: the pathwise estimator "
        "E[∇_u Q̂(s, Ks) sᵀ]" + ("; the score-function estimator is secondary." if has_score else "."),
        "",
        "| dimension | configuration | runs | evaluations used (interactions) | pathwise cosine: mean [95 % CI] |"
        + (" score-function cosine (secondary): mean [95 % CI] |" if has_score else ""),
        "|---|---|---|---|---|" + ("---|" if has_score else ""),
    ]
    for (n, config), cell in stats.items():
        evals = cell["evaluations"]
        used = f"{len(evals)} ({evals[0]:,} to {evals[-1]:,})" if evals else "none (a single evaluation)"
        runs = cell.get("pathwise", cell.get("score", dict(runs=0)))["runs"]
        lines.append(
            f"| {n}D | {config} | {runs} | {used} | {_ci_text(cell.get('pathwise'))} |"
            + (f" {_ci_text(cell.get('score'))} |" if has_score else "")
        )
    lines += ["", "min-target against off-policy (pathwise):", ""]
    for n in dims:
        mt, op = (stats.get((n, c), {}).get("pathwise") for c in ("min-target", "off-policy"))
        if mt is None or op is None or math.isnan(mt["mean"]) or math.isnan(op["mean"]):
            lines.append(f"- {n}D: not both configurations have pathwise results; no comparison.")
            continue
        below = "yes" if mt["mean"] < op["mean"] else "no"
        text = f"- {n}D: min-target's mean ({mt['mean']:.3f}) is below off-policy's ({op['mean']:.3f}): {below}. "
        if math.isnan(mt["low"]) or math.isnan(op["low"]):
            text += "Their CIs: n/a (fewer than two runs)."
        else:
            overlap = "yes" if mt["low"] <= op["high"] and op["low"] <= mt["high"] else "no"
            text += (
                f"Their 95 % CIs [{mt['low']:.3f}, {mt['high']:.3f}] and [{op['low']:.3f}, {op['high']:.3f}] "
                f"overlap: {overlap}."
            )
        lines.append(text)
    return "\n".join(lines) + "\n"


def plot_figure3(rows, budget: dict, path: str, stats: dict | None = None):
    """Figure 3 style: one panel per dimension, one box per configuration (pathwise estimator filled, score function
    hatched) of the cosine of each critic at each evaluation after the first, and over it a dot with an error bar:
    the mean over runs with its 95 % bootstrap CI (summarize). Each panel's y-axis is zoomed to the whiskers and CIs;
    values beyond it are counted at the axis edge ("▼ 3 below" / "▲ 1 above"). The title carries the budget.
    Returns the (closed) figure, whose axes, texts and limits can still be read."""
    dims, configs = dimensions_and_configs(rows)
    stats = summarize(rows) if stats is None else stats
    estimators = [e for e in ESTIMATORS if any(r["estimator"] == e for r in rows)]
    fig, axes = plt.subplots(
        1, len(dims), figsize=(max(5.5 * len(dims), 7.0), 4.8), squeeze=False, layout="constrained"
    )
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    width = 0.8 / len(estimators)
    for ax, n in zip(axes[0], dims):
        drawn, extent = [], []
        for e, estimator in enumerate(estimators):
            for c, config in enumerate(configs):
                values = [v for vs in cosines_after_first(rows, n, config, estimator).values() for v in vs]
                if not values:
                    continue
                pos = c + (e - (len(estimators) - 1) / 2) * width
                box = ax.boxplot(
                    [values],
                    positions=[pos],
                    widths=0.9 * width,
                    patch_artist=True,
                    manage_ticks=False,
                    flierprops=dict(marker=".", markersize=4, alpha=0.6),
                    medianprops=dict(color="black", lw=1),
                )
                box["boxes"][0].set(
                    facecolor=colors[c % len(colors)], alpha=0.8 if e == 0 else 0.35, hatch=None if e == 0 else "//"
                )
                extent += [y for line in box["whiskers"] for y in line.get_ydata()]
                cell = stats.get((n, config), {}).get(estimator)
                if cell is not None and not math.isnan(cell["mean"]):
                    mean, low, high = cell["mean"], cell["low"], cell["high"]
                    has_ci = not math.isnan(low)
                    ax.errorbar(
                        [pos],
                        [mean],
                        yerr=[[mean - low], [high - mean]] if has_ci else None,
                        fmt="o",
                        color="black",
                        markerfacecolor="black" if e == 0 else "white",
                        markersize=4.5,
                        capsize=3,
                        lw=1.2,
                        zorder=5,
                    )
                    extent += [mean] + ([low, high] if has_ci else [])
                drawn.append((pos, values))
        ax.axhline(1.0, color="gray", lw=0.5)
        ax.set_xticks(np.arange(len(configs)), configs, rotation=20)
        ax.set_xlim(-0.6, len(configs) - 0.4)
        lo, hi = (min(extent), max(extent)) if extent else (-1.0, 1.0)
        pad = max(0.08 * (hi - lo), 0.01)
        ylim = (lo - pad, hi + pad)
        ax.set_ylim(*ylim)
        edge = matplotlib.transforms.blended_transform_factory(ax.transData, ax.transAxes)
        for pos, values in drawn:
            below, above = sum(v < ylim[0] for v in values), sum(v > ylim[1] for v in values)
            for count, y, marker, word in ((below, 0.025, "v", "below"), (above, 0.975, "^", "above")):
                if count:
                    ax.plot([pos], [y], marker=marker, color="black", ls="none", transform=edge, clip_on=False)
                    ax.text(pos + 0.07, y, f"{count} {word}", transform=edge, fontsize=7, va="center", ha="left")
        title = f"{n}D LQR"
        if len(set(budget["runs"].values())) > 1 or len(set(budget["interactions"].values())) > 1:
            title += f" ({budget['runs'][n]} runs, {budget['interactions'][n]:,} interactions)"
        ax.set_title(title)
    axes[0][0].set_ylabel("cosine(estimated, true ∇_K J)")
    fig.suptitle(
        f"Figure 3, LQR: {budget_text(budget)}\n"
        "box: each critic's cosine at the evaluations after the first; dot and bar: mean over runs, 95 % bootstrap CI"
        + ("\nfilled: pathwise ∇_u Q̂ (headline), hatched: score function with baseline" if len(estimators) > 1 else ""),
        fontsize=9,
    )
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig


def write_figure_and_summary(rows, args: Args) -> SimpleNamespace:
    """The end of every run and all of --plot-csv: Figure 3 (FIGURE_NAME) and the markdown summary (SUMMARY_NAME,
    also printed) of the rows, into args.results_dir."""
    os.makedirs(args.results_dir, exist_ok=True)
    budget, stats = study_budget(rows, args), summarize(rows)
    summary = summary_markdown(stats, budget)
    figure_path, summary_path = (os.path.join(args.results_dir, name) for name in (FIGURE_NAME, SUMMARY_NAME))
    figure = plot_figure3(rows, budget, figure_path, stats)
    with open(summary_path, "w") as f:
        f.write(summary)
    print(summary, flush=True)
    return SimpleNamespace(figure_path=figure_path, summary_path=summary_path, summary=summary, figure=figure)


def plot_from_csv(args: Args, argv) -> SimpleNamespace:
    """--plot-csv: the figure and summary from existing CSVs, no training. The CSV lacks the width and the TD updates
    per iteration: the title takes --hidden-size and --td-updates-per-iter, with a note when neither they nor --quick
    were given (argv: the command line)."""
    rows = read_csv(args.plot_csv)
    given = {a.split("=")[0].replace("_", "-") for a in argv}
    for flag in ("--hidden-size", "--td-updates-per-iter"):
        if flag not in given and "--quick" not in given:
            value = getattr(args, flag[2:].replace("-", "_"))
            print(
                f"note: the CSV does not store {flag[2:]}; the title uses the default {flag} {value}", file=sys.stderr
            )
    out = write_figure_and_summary(rows, args)
    print(f"wrote {out.figure_path} and {out.summary_path} from {len(rows)} rows of {', '.join(args.plot_csv)}")
    return SimpleNamespace(args=args, rows=rows, **vars(out))


# ---------------------------------------------------------------- the study
def study_dimension(args: Args, n: int) -> list:
    """All runs and configurations of one state dimension, trained as one batched ensemble
    (Appendix E protocol). Returns CSV rows (dicts)."""
    m, R = action_dim(n), args.num_runs
    rng = np.random.default_rng([args.seed, n])
    gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    systems = [make_system(n, [args.seed, n, run], args.open_loop_radius, args.process_noise) for run in range(R)]
    K = np.zeros((R, m, n))  # K = 0 is stabilising: spectral_radius(A) < 1/√γ
    critic, group_runs, group_windows, min_target = make_ensemble(args, n, gen)
    optimizer = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, fused=True)
    buffer = ReplayBuffer(R, args.buffer_size, n, m)
    rows = []
    for it in range(args.total_interactions // args.interactions_per_iter):
        # Appendix E: interactions_per_iter on-policy interactions of the shared policy K ...
        s, a, cost, s2 = collect_rollout(systems, K, args.sigma, args.gamma, args.interactions_per_iter, rng)
        buffer.add(s, a, -args.reward_scale * cost, s2)
        K_groups = torch.as_tensor(K, dtype=torch.float32)[group_runs]
        # ... then td_updates_per_iter TD updates of every critic (each configuration from its window).
        for _ in range(args.td_updates_per_iter):
            td_update(critic, optimizer, buffer, group_runs, group_windows, min_target, K_groups, args, gen)
        interactions = (it + 1) * args.interactions_per_iter
        if interactions % args.eval_every == 0:  # Figure 3: evaluated every eval_every interactions
            rows += evaluate(args, n, interactions, critic, systems, K, s, group_runs, gen)
        # The shared policy improves by the documented step; every configuration sees the same states.
        K = np.stack([gain_step(sys, k, args.gamma, args.gain_step) for sys, k in zip(systems, K)])
    return rows


def benchmark_td_update(args: Args) -> dict:
    """--benchmark-td-update: the mean ms of one TD update of the whole ensemble (num_runs x configs x num_critics
    critics, minibatch batch_size, width hidden_size) for each of --dims, with the threads and deterministic
    algorithms of the study, on a full replay buffer of real rollouts. "old" is td_update_autograd with
    torch.optim.Adam and the NaN fill of new tensors that deterministic algorithms turn on (the study before the
    speed-up), "old, no fill" the same without that fill, "new" td_update with fused Adam (the study now); each on its
    own copy of one ensemble, interleaved (old, old no fill, new, old, ...) benchmark_repeats times, each measurement
    benchmark_updates updates after 5 warm-up ones. Prints and returns {(n, variant): [ms per measurement]}."""
    variants = {
        "old": (td_update_autograd, dict(), True),
        "old, no fill": (td_update_autograd, dict(), False),
        "new": (td_update, dict(fused=True), False),
    }
    fill_before, times = torch.utils.deterministic.fill_uninitialized_memory, {}
    omp = [f"{k}={os.environ[k]}" for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT") if k in os.environ]
    print(
        f"one TD update, {args.num_runs} runs x {len(args.configs)} configurations x {args.num_critics} critics, "
        f"minibatch {args.batch_size}, width {args.hidden_size}, {torch.get_num_threads()} torch threads"
        + "".join(f", {s}" for s in omp)
        + "; load average "
        + " ".join(f"{x:.2f}" for x in os.getloadavg())
    )
    for n in args.dims:
        m, R = action_dim(n), args.num_runs
        rng = np.random.default_rng([args.seed, n])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        systems = [make_system(n, [args.seed, n, run], args.open_loop_radius, args.process_noise) for run in range(R)]
        buffer = ReplayBuffer(R, args.buffer_size, n, m)
        s, a, cost, s2 = collect_rollout(systems, np.zeros((R, m, n)), args.sigma, args.gamma, args.buffer_size, rng)
        buffer.add(s, a, -args.reward_scale * cost, s2)
        critic, group_runs, group_windows, min_target = make_ensemble(args, n, gen)
        K_groups = torch.zeros(len(group_runs), m, n)
        state = {}
        for name, (_, adam, _) in variants.items():
            clone = BatchedCritic(len(critic.layernorm), n + m, args.hidden_size, critic.layernorm)
            clone.load_state_dict(critic.state_dict())
            state[name] = (clone, torch.optim.Adam(clone.parameters(), lr=args.learning_rate, **adam))
        for _ in range(args.benchmark_repeats):
            for name, (update, _, fill) in variants.items():
                torch.utils.deterministic.fill_uninitialized_memory = fill
                run = lambda k: [  # noqa: E731
                    update(*state[name], buffer, group_runs, group_windows, min_target, K_groups, args, gen)
                    for _ in range(k)
                ]
                run(5)
                start = time.perf_counter()
                run(args.benchmark_updates)
                times.setdefault((n, name), []).append(1e3 * (time.perf_counter() - start) / args.benchmark_updates)
        torch.utils.deterministic.fill_uninitialized_memory = fill_before
        for name in variants:
            ms = times[(n, name)]
            print(
                f"{n:>3}D {name:<13} {np.mean(ms):8.2f} ms per update, min {min(ms):7.2f}  (old / this: "
                f"{np.mean(times[(n, 'old')]) / np.mean(ms):.2f}; repeats {', '.join(f'{t:.1f}' for t in ms)})",
                flush=True,
            )
    print("load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    return times


def main(argv=None):
    args = parse_args(argv)
    check_args(args)
    if args.plot_csv:
        return plot_from_csv(args, sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.use_deterministic_algorithms(args.torch_deterministic)
    # Deterministic algorithms also fill every new tensor with NaN, a debugging aid for ops that read memory they did
    # not write (none here does); it cost the TD update 8-27 % of its time (docs/lqr.md).
    torch.utils.deterministic.fill_uninitialized_memory = False
    if args.benchmark_td_update:
        return benchmark_td_update(args)
    os.makedirs(args.results_dir, exist_ok=True)
    start, rows = time.time(), []
    for n in args.dims:
        rows += study_dimension(args, n)
        for config in args.configs:
            mean = {
                e: np.mean(
                    [
                        r["cosine"]
                        for r in rows
                        if (r["dimension"], r["configuration"], r["estimator"]) == (n, config, e)
                    ]
                )
                for e in ESTIMATORS
            }
            print(f"{n:>3}D {config:<13} mean cosine pathwise {mean['pathwise']:+.3f} score {mean['score']:+.3f}")
        print(f"    {n}D done after {time.time() - start:.0f}s", flush=True)
    csv_path = os.path.join(args.results_dir, CSV_NAME)
    write_csv(rows, csv_path)
    # The figure and summary from the CSV just written, exactly as --plot-csv redraws them later.
    out = write_figure_and_summary(read_csv([csv_path]), args)
    print(f"wrote {csv_path}, {FIGURE_NAME} and {SUMMARY_NAME} ({time.time() - start:.0f}s)")
    return SimpleNamespace(args=args, rows=rows, csv_path=csv_path, **vars(out))


if __name__ == "__main__":
    main()
