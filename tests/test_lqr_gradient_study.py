"""Tests of lqr_gradient_study.py (Revisiting PPO §4.2, Appendix E, Figure 3): exact LQR closed forms
against Monte Carlo and finite differences, the gradient estimators against an exact critic, what each
configuration flag changes, and the CLI's outputs. Seeded; well under two minutes on 2 cores."""

import csv
import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import lqr_gradient_study as lqr  # noqa: E402

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "lqr_gradient_study.py")
GAMMA, SIGMA = 0.9, 0.3


@pytest.fixture(scope="module")
def system2():
    """A 2-D system and a stabilising, non-optimal gain (a few Gauss-Newton steps away from K = 0)."""
    sys2 = lqr.make_system(2, [0, 2, 0], open_loop_radius=0.95, process_noise=0.05)
    K = np.zeros((1, 2))
    for _ in range(3):
        K = lqr.gain_step(sys2, K, GAMMA, 0.2)
    return sys2, K


def discounted_rollouts(sys_, K, x0, u0=None, horizon=260, seed=0):
    """Monte Carlo: per-rollout discounted cost Σ_t γ^t c_t and the average of Σ_t γ^t x_t x_tᵀ."""
    rng = np.random.default_rng(seed)
    x, total, second = x0.copy(), np.zeros(len(x0)), np.zeros((x0.shape[1],) * 2)
    Lw = np.linalg.cholesky(sys_.W)
    for t in range(horizon):
        u = x @ K.T + SIGMA * rng.standard_normal((len(x), K.shape[0])) if (t or u0 is None) else u0
        total += GAMMA**t * (np.einsum("ni,ij,nj->n", x, sys_.Q, x) + np.einsum("ni,ij,nj->n", u, sys_.R, u))
        second += GAMMA**t * x.T @ x / len(x)
        x = x @ sys_.A.T + u @ sys_.B.T + rng.standard_normal(x.shape) @ Lw.T
    return total, second


def assert_within_standard_errors(samples, expected, k=4.0):
    mean, se = samples.mean(), samples.std() / np.sqrt(len(samples))
    assert abs(mean - expected) < k * se, (mean, expected, se)


def test_value_and_q_match_monte_carlo(system2):
    sys2, K = system2
    N = 40000
    x0 = np.random.default_rng(1).standard_normal((N, 2)) @ np.linalg.cholesky(sys2.S0).T
    costs, second = discounted_rollouts(sys2, K, x0)
    assert_within_standard_errors(costs, lqr.expected_cost(sys2, K, SIGMA, GAMMA))
    # Σ_γ = Σ_t γ^t E[x_t x_tᵀ] (the closed form of discounted_state_cov), within a few percent.
    np.testing.assert_allclose(second, lqr.discounted_state_cov(sys2, K, SIGMA, GAMMA), rtol=0.03, atol=0.03)
    # Q^π(x, u): first action fixed, then the policy.
    x, u = np.array([[1.0, -0.5]]), np.array([[0.7]])
    P = lqr.lyapunov_P(sys2, K, GAMMA)
    z = np.concatenate([x, u], axis=1)[0]
    q_exact = z @ lqr.q_matrix(sys2, P, GAMMA) @ z + lqr.q_constant(sys2, P, SIGMA, GAMMA)
    q_costs, _ = discounted_rollouts(sys2, K, np.repeat(x, N, 0), np.repeat(u, N, 0), seed=2)
    assert_within_standard_errors(q_costs, q_exact)
    # V(x) = xᵀPx + c_K is the policy average of Q^π(x, ·).
    v_costs, _ = discounted_rollouts(sys2, K, np.repeat(x, N, 0), seed=3)
    assert_within_standard_errors(v_costs, x[0] @ P @ x[0] + lqr.value_constant(sys2, P, SIGMA, GAMMA))


def test_collected_states_follow_discounted_visitation(system2):
    """The (1 - γ) reset makes the visited states' second moment (1 - γ) Σ_γ."""
    sys2, K = system2
    s, a, cost, s2 = lqr.collect_rollout([sys2] * 50, np.stack([K] * 50), SIGMA, GAMMA, 4000, np.random.default_rng(4))
    empirical = np.einsum("rti,rtj->ij", s, s) / (s.shape[0] * s.shape[1])
    expected = (1 - GAMMA) * lqr.discounted_state_cov(sys2, K, SIGMA, GAMMA)
    np.testing.assert_allclose(empirical, expected, rtol=0.05, atol=0.02)
    noise = (s2 - s @ sys2.A.T - a @ sys2.B.T).reshape(-1, 2)  # s' is the true dynamics, no reset in it
    np.testing.assert_allclose(noise.T @ noise / len(noise), sys2.W, atol=0.003)


@pytest.mark.parametrize("n", [2, 8])
def test_policy_gradient_matches_central_differences(n):
    sys_ = lqr.make_system(n, [0, n, 1])
    K = lqr.gain_step(sys_, np.zeros((lqr.action_dim(n), n)), 0.99, 0.3)
    grad = lqr.policy_gradient(sys_, K, SIGMA, 0.99)
    fd, h = np.zeros_like(K), 1e-6
    for idx in np.ndindex(*K.shape):
        E = np.zeros_like(K)
        E[idx] = h
        fd[idx] = (lqr.expected_cost(sys_, K + E, SIGMA, 0.99) - lqr.expected_cost(sys_, K - E, SIGMA, 0.99)) / (2 * h)
    assert np.linalg.norm(grad - fd) / np.linalg.norm(grad) < 1e-6


def test_gradient_vanishes_at_riccati_gain_and_gain_step_improves():
    sys_ = lqr.make_system(8, [0, 8, 2])
    K0 = np.zeros((lqr.action_dim(8), 8))
    Kstar = lqr.riccati_gain(sys_, 0.99)
    assert np.linalg.norm(lqr.policy_gradient(sys_, Kstar, SIGMA, 0.99)) < 1e-9 * np.linalg.norm(
        lqr.policy_gradient(sys_, K0, SIGMA, 0.99)
    )
    K1 = lqr.gain_step(sys_, K0, 0.99, 0.05)
    assert (
        lqr.expected_cost(sys_, Kstar, SIGMA, 0.99)
        < lqr.expected_cost(sys_, K1, SIGMA, 0.99)
        < lqr.expected_cost(sys_, K0, SIGMA, 0.99)
    )


@pytest.mark.parametrize("reward_scale", [1.0, 0.01])
def test_exact_critic_gives_cosine_one(system2, reward_scale):
    sys2, K = system2
    s, *_ = lqr.collect_rollout([sys2], K[None], SIGMA, GAMMA, 20000, np.random.default_rng(5))
    states, Kt = torch.as_tensor(s), torch.as_tensor(K)[None]
    truth = torch.as_tensor(lqr.target_gradient(sys2, K, SIGMA, GAMMA, reward_scale))[None]
    critic = lqr.exact_critic(sys2, K, SIGMA, GAMMA, reward_scale)
    pathwise = lqr.pathwise_gradient(critic, states, Kt, chunk=3000)
    score = lqr.score_gradient(critic, states, Kt, SIGMA, 4, torch.Generator().manual_seed(0), chunk=3000)
    for g, tol in ((pathwise, 1e-3), (score, 1e-2)):
        assert lqr.cosine_similarity(g, truth).item() > 1 - tol
        assert lqr.relative_error(g, truth).item() < 0.05
    flipped = lambda x, u: -critic(x, u)  # noqa: E731  a critic of the cost points the other way
    assert lqr.cosine_similarity(lqr.pathwise_gradient(flipped, states, Kt), truth).item() < -1 + 1e-3


def small_args(**overrides):
    base = dict(
        dims=(2,),
        num_runs=2,
        interactions_per_iter=500,
        eval_every=1000,
        total_interactions=2000,
        td_updates_per_iter=20,
        buffer_size=1500,
        batch_size=32,
        hidden_size=16,
    )
    return lqr.finalize_args(dataclasses.replace(lqr.Args(), **{**base, **overrides}))


def test_on_policy_window_holds_only_current_iteration():
    args = small_args()
    buf = lqr.ReplayBuffer(num_runs=2, capacity=args.buffer_size, n=2, m=1)
    T = args.interactions_per_iter
    for it in range(4):  # tag each iteration's transitions by its reward
        buf.add(np.zeros((2, T, 2)), np.zeros((2, T, 1)), np.full((2, T), float(it)), np.zeros((2, T, 2)))
        on = buf.contents(1, lqr.buffer_window("on-policy", args))[:, 3]
        off = buf.contents(1, lqr.buffer_window("off-policy", args))[:, 3]
        assert len(on) == T and set(on.tolist()) == {float(it)}
        assert len(off) == min(it + 1, 3) * T and set(off.tolist()) == {float(i) for i in range(max(0, it - 2), it + 1)}
    windows = torch.tensor([lqr.buffer_window(c, args) for c in ("on-policy", "off-policy")])
    _, _, rewards, _ = buf.sample(torch.tensor([0, 0]), windows, 4000, torch.Generator().manual_seed(0))
    assert set(rewards[0].tolist()) == {3.0} and set(rewards[1].tolist()) == {1.0, 2.0, 3.0}


def test_min_target_takes_min_over_the_twin_critics():
    rewards = torch.tensor([[1.0, -1.0], [0.5, 2.0]])
    q_next = torch.tensor([[[3.0, -2.0], [1.0, 4.0]], [[3.0, -2.0], [1.0, 4.0]]])  # [group, critic, batch]
    y = lqr.td_targets(rewards, q_next, 0.5, torch.tensor([True, False]))
    torch.testing.assert_close(y[0], torch.tensor([[1.5, -2.0], [1.5, -2.0]]))  # r + γ min_j Q_j, shared
    torch.testing.assert_close(y[1], torch.tensor([[2.0, 1.0], [1.0, 4.0]]))  # r + γ Q_i, per critic
    assert [lqr.config_settings(c)["min_target"] for c in lqr.CONFIGS] == [False, False, True, False]


def test_layernorm_present_only_where_configured():
    args = small_args(num_runs=1)
    critic, group_runs, windows, min_target = lqr.make_ensemble(args, 2, torch.Generator().manual_seed(0))
    expected = [c != "no-layernorm" for c in args.configs for _ in range(args.num_critics)]
    assert critic.layernorm.tolist() == expected
    assert windows.tolist() == [lqr.buffer_window(c, args) for c in args.configs]
    assert min_target.tolist() == [c == "min-target" for c in args.configs]
    x = torch.randn(len(expected), 7, 2, generator=torch.Generator().manual_seed(1))
    u = torch.randn(len(expected), 7, 1, generator=torch.Generator().manual_seed(2))
    before = critic(x, u)
    with torch.no_grad():  # LayerNorm makes the output invariant to scaling the first pre-activation
        critic.weights[0].mul_(3.0)
        critic.biases[0].mul_(3.0)
    changed = (critic(x, u) - before).abs().amax(-1) > 1e-4
    assert changed.tolist() == [not e for e in expected]


def run_cli(tmp_path, name, *flags):
    out = tmp_path / name
    cmd = [
        sys.executable,
        SCRIPT,
        "--dims",
        "2",
        "3",
        "--num-runs",
        "2",
        "--interactions-per-iter",
        "500",
        "--eval-every",
        "1000",
        "--total-interactions",
        "2000",
        "--td-updates-per-iter",
        "20",
        "--buffer-size",
        "1500",
        "--batch-size",
        "32",
        "--hidden-size",
        "16",
        "--threads",
        "1",
        "--results-dir",
        str(out),
        *flags,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return proc, out


def test_cli_writes_csv_and_figure_deterministically(tmp_path):
    proc, out = run_cli(tmp_path, "a")
    assert proc.returncode == 0, proc.stderr
    with open(out / lqr.CSV_NAME) as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == lqr.CSV_COLUMNS
    # dims x configs x runs x evaluations x critics x estimators
    assert len(rows) == 2 * 4 * 2 * 2 * 2 * 2
    assert {r["configuration"] for r in rows} == set(lqr.CONFIGS)
    assert {int(r["interactions"]) for r in rows} == {1000, 2000}
    assert all(-1.0 <= float(r["cosine"]) <= 1.0 and float(r["relative_error"]) >= 0.0 for r in rows)
    with open(out / lqr.FIGURE_NAME, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(out / lqr.FIGURE_NAME) > 10000
    same, out_same = run_cli(tmp_path, "b")
    assert same.returncode == 0
    assert (out_same / lqr.CSV_NAME).read_bytes() == (out / lqr.CSV_NAME).read_bytes()
    other, out_other = run_cli(tmp_path, "c", "--seed", "2")
    assert (out_other / lqr.CSV_NAME).read_bytes() != (out / lqr.CSV_NAME).read_bytes()


@pytest.mark.parametrize("flags", [("--configs", "bogus"), ("--num-runs", "0"), ("--eval-every", "700")])
def test_bad_input_is_one_clear_error_line(tmp_path, flags):
    proc, _ = run_cli(tmp_path, "bad", *flags)
    assert proc.returncode != 0
    assert proc.stderr.strip().startswith("error:") and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_quick_overrides_are_applied():
    quick = lqr.finalize_args(lqr.Args(quick=True))
    assert all(getattr(quick, k) == v for k, v in lqr.QUICK_OVERRIDES.items())
    assert quick.total_interactions // quick.eval_every >= 2
