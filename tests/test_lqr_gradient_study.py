"""Tests of lqr_gradient_study.py (Revisiting PPO §4.2, Appendix E, Figure 3): exact LQR closed forms
against Monte Carlo and finite differences, the gradient estimators and evaluate() against an exact critic,
critics trained at a small scale against the true gradient, what each configuration flag and --quick change,
check_args, the CLI's outputs, and the figure and summary (bootstrap CIs, zoomed axes, --plot-csv). Seeded; well under
two minutes on 2 cores."""

import csv
import dataclasses
import os
import re
import subprocess
import sys

import matplotlib.cbook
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
    args = dataclasses.replace(lqr.Args(), **{**base, **overrides})
    lqr.check_args(args)
    return args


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


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One tiny CLI run (2-D and 3-D, 2 runs, 2 evaluations), shared by the tests that read its outputs."""
    return run_cli(tmp_path_factory.mktemp("tiny"), "a")


def test_cli_writes_csv_and_figure_deterministically(tmp_path, tiny_run):
    proc, out = tiny_run
    assert proc.returncode == 0, proc.stderr
    with open(out / lqr.CSV_NAME) as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == lqr.CSV_COLUMNS
    # dims x configs x runs x evaluations x critics x estimators
    assert len(rows) == 2 * 4 * 2 * 2 * 2 * 2
    assert {r["configuration"] for r in rows} == set(lqr.CONFIGS)
    assert {int(r["interactions"]) for r in rows} == {1000, 2000}
    # Numbers only: this tiny run trains too little to point anywhere. That the gradients point the right way is
    # checked by test_evaluate_scores_the_exact_critic_as_the_true_gradient and test_trained_off_policy_critics_*.
    assert all(-1.0 <= float(r["cosine"]) <= 1.0 and float(r["relative_error"]) >= 0.0 for r in rows)
    with open(out / lqr.FIGURE_NAME, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(out / lqr.FIGURE_NAME) > 10000
    assert (out / lqr.SUMMARY_NAME).read_text() in proc.stdout  # the summary is printed and written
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


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(interactions_per_iter=0), "--interactions-per-iter must be positive"),
        (dict(eval_every=0), "--eval-every must be positive"),
        (dict(dims=()), "--dims must be positive"),
        (dict(gamma=0.0), "0 < --gamma < 1"),
        (dict(gamma=-0.5), "0 < --gamma < 1"),
        (dict(open_loop_radius=1.01), "--open-loop-radius < 1/sqrt(gamma)"),
        (dict(configs=("off-policy", "off-policy")), "lists a configuration twice"),
    ],
)
def test_check_args_names_the_first_problem(overrides, message):
    """Every condition of check_args is evaluated; those after the failing one must not crash on its value."""
    with pytest.raises(SystemExit, match=f"^error: .*{re.escape(message)}"):
        lqr.check_args(dataclasses.replace(lqr.Args(), **overrides))


def record_study(monkeypatch):
    """Wraps the study's pieces to record what main() really runs: per iteration the number of systems (runs) and
    interactions of the rollout and the TD minibatches (updates) that follow it; per dimension the ensemble's shape."""
    log = dict(rollouts=[], updates=[], first_layers=[])
    real_rollout, real_sample, real_ensemble = lqr.collect_rollout, lqr.ReplayBuffer.sample, lqr.make_ensemble

    def rollout(systems, K, sigma, gamma, num_steps, rng):
        log["rollouts"].append((len(systems), num_steps))
        log["updates"].append(0)
        return real_rollout(systems, K, sigma, gamma, num_steps, rng)

    def sample(self, *args, **kwargs):
        log["updates"][-1] += 1
        return real_sample(self, *args, **kwargs)

    def ensemble(args, n, generator=None):
        out = real_ensemble(args, n, generator)
        log["first_layers"].append(tuple(out[0].weights[0].shape))  # [models, n + m, hidden]
        return out

    monkeypatch.setattr(lqr, "collect_rollout", rollout)
    monkeypatch.setattr(lqr.ReplayBuffer, "sample", sample)
    monkeypatch.setattr(lqr, "make_ensemble", ensemble)
    return log


def test_quick_runs_the_documented_scale_and_explicit_flags_win(tmp_path, monkeypatch):
    """--quick is docs/lqr.md's smoke test: 2 runs, 40k interactions, 500 TD updates per iteration, 64 hidden units.
    What the study then really runs is recorded; flags given with --quick win (here, to keep it cheap: 1 run,
    iterations of 20,000 interactions, minibatches of 32, one configuration, no figure)."""
    parsed = lqr.parse_args(["--quick"])
    quick = (parsed.num_runs, parsed.total_interactions, parsed.td_updates_per_iter, parsed.hidden_size)
    assert quick == (2, 40000, 500, 64)
    assert (parsed.interactions_per_iter, parsed.eval_every, parsed.batch_size) == (5000, 20000, 250)  # defaults
    log = record_study(monkeypatch)
    monkeypatch.setattr(lqr, "plot_figure3", lambda *args, **kwargs: None)
    explicit = ["--num-runs", "1", "--interactions-per-iter", "20000", "--batch-size", "32", "--configs", "off-policy"]
    out = lqr.main(["--quick", *explicit, "--dims", "2", "--threads", "1", "--results-dir", str(tmp_path)])
    assert (out.args.num_runs, out.args.interactions_per_iter, out.args.batch_size) == (1, 20000, 32)
    assert log["rollouts"] == [(1, 20000)] * 2  # 1 run; 40,000 interactions in all
    assert log["updates"] == [500] * 2  # 500 TD updates after every rollout
    assert log["first_layers"] == [(1 * 1 * 2, 2 + 1, 64)]  # 1 run x 1 configuration x 2 critics, width 64
    with open(out.csv_path) as f:
        rows = list(csv.DictReader(f))
    assert {(r["run"], r["interactions"]) for r in rows} == {("0", "20000"), ("0", "40000")}
    assert len(rows) == 2 * 2 * 2  # evaluations x critics x estimators


def exact_ensemble_critic(systems, K, model_runs, gamma, reward_scale):
    """The exact reward_scale * Q^π of each model's run as a batched critic (states [M, N, n], actions [M, N, m])."""
    Ps = [lqr.lyapunov_P(s, k, gamma) for s, k in zip(systems, K)]
    H = torch.tensor(np.stack([lqr.q_matrix(s, P, gamma) for s, P in zip(systems, Ps)]), dtype=torch.float32)
    const = torch.tensor([lqr.q_constant(s, P, SIGMA, gamma) for s, P in zip(systems, Ps)], dtype=torch.float32)

    def critic(states, actions):
        z = torch.cat([states, actions], dim=-1)
        return -reward_scale * (((z @ H[model_runs]) * z).sum(-1) + const[model_runs, None])

    return critic


def visitation_states(systems, K, gamma, num_states, seed):
    """States whose empirical second moment is exactly (1 - γ) Σ_γ of each run: a critic equal to Q^π then gives
    E_D[∇_u Q^π(s, Ks) sᵀ] = -(1 - γ) ∇_K J to float precision, with no sampling error."""
    rng = np.random.default_rng(seed)
    out = []
    for s, k in zip(systems, K):
        z = rng.standard_normal((num_states, s.A.shape[0]))
        z = z @ np.linalg.inv(np.linalg.cholesky(z.T @ z / num_states)).T  # second moment exactly I
        out.append(z @ np.linalg.cholesky((1 - gamma) * lqr.discounted_state_cov(s, k, SIGMA, gamma)).T)
    return np.stack(out)


def test_evaluate_scores_the_exact_critic_as_the_true_gradient():
    """evaluate() on the exact Q^π of each run: cosine 1 and relative error ~0 for the pathwise estimator, per row.
    A wrong sign, a missing factor (2, 1 - γ, reward_scale), a transpose or a truth taken from the wrong run breaks it;
    the two runs' true gradients point in clearly different directions, so a mix-up cannot pass."""
    n, gamma, reward_scale = 4, 0.9, 0.01
    args = small_args(dims=(n,), gamma=gamma, reward_scale=reward_scale, sigma=SIGMA, eval_chunk=700)
    systems = [lqr.make_system(n, [3, n, run]) for run in range(args.num_runs)]
    K = np.stack([lqr.gain_step(s, np.zeros((lqr.action_dim(n), n)), gamma, 0.5) for s in systems])
    truths = [lqr.target_gradient(s, k, SIGMA, gamma, reward_scale) for s, k in zip(systems, K)]
    assert lqr.cosine_similarity(*(torch.as_tensor(t) for t in truths)).item() < 0.9
    _, group_runs, _, _ = lqr.make_ensemble(args, n, torch.Generator().manual_seed(0))
    model_runs = group_runs.repeat_interleave(args.num_critics)
    critic = exact_ensemble_critic(systems, K, model_runs, gamma, reward_scale)
    states = visitation_states(systems, K, gamma, 3000, seed=6)
    rows = lqr.evaluate(args, n, 1000, critic, systems, K, states, group_runs, torch.Generator().manual_seed(7))
    assert len(rows) == len(model_runs) * 2
    assert [r["run"] for r in rows if r["estimator"] == "pathwise"] == model_runs.tolist()
    for r in rows:
        if r["estimator"] == "pathwise":
            assert r["cosine"] > 1 - 1e-5 and r["relative_error"] < 1e-3, r
        else:  # the score-function estimator is unbiased but noisy
            assert r["cosine"] > 0.95 and r["relative_error"] < 0.35, r
    flipped = lambda s, u: -critic(s, u)  # noqa: E731  a critic of the cost: exactly the opposite direction
    rows = lqr.evaluate(args, n, 1000, flipped, systems, K, states, group_runs, torch.Generator().manual_seed(7))
    assert all(r["cosine"] < -1 + 1e-5 for r in rows if r["estimator"] == "pathwise")


def test_trained_off_policy_critics_point_along_the_true_gradient():
    """End to end at a small seeded scale (2-D, γ = 0.9, 3 iterations of 1,000 interactions and 500 TD updates): the
    critics TD learns from the buffer must imply nearly the true gradient. A reward of the wrong sign or scale, a
    broken TD target or a wrong truth gives a cosine near -1 or a relative error far above the bound."""
    args = small_args(
        num_runs=1,
        configs=("off-policy",),
        interactions_per_iter=1000,
        eval_every=1000,
        total_interactions=3000,
        td_updates_per_iter=500,
        buffer_size=5000,
        batch_size=64,
        hidden_size=32,
        gamma=0.9,
    )
    rows = lqr.study_dimension(args, 2)
    last = [r for r in rows if r["interactions"] == 3000]
    assert len(last) == args.num_critics * 2
    for r in last:
        assert r["cosine"] > (0.98 if r["estimator"] == "pathwise" else 0.9), r
        assert r["relative_error"] < (0.25 if r["estimator"] == "pathwise" else 0.5), r


def test_fast_td_update_equals_the_autograd_reference():
    """td_update (hand-written backward into a reused workspace, fused Adam) is the same update as td_update_autograd
    (autograd through BatchedCritic.forward, torch.optim.Adam): on the same minibatches (same generator), after each of
    3 updates the same loss, gradients, parameters and Adam state, to float tolerance, for all four configurations
    (min-target's shared bootstrap and no-layernorm's switched-off LayerNorm included)."""
    n = 3
    args = small_args(dims=(n,), hidden_size=16, batch_size=48, interactions_per_iter=500, buffer_size=1500)
    systems = [lqr.make_system(n, [4, n, run]) for run in range(args.num_runs)]
    m, rng = lqr.action_dim(n), np.random.default_rng(8)
    K = np.stack([lqr.gain_step(s, np.zeros((m, n)), args.gamma, 0.5) for s in systems])
    buffer = lqr.ReplayBuffer(args.num_runs, args.buffer_size, n, m)
    for _ in range(2):  # the on-policy window (500) is then a strict part of the off-policy one (1000)
        s, a, cost, s2 = lqr.collect_rollout(systems, K, args.sigma, args.gamma, args.interactions_per_iter, rng)
        buffer.add(s, a, -args.reward_scale * cost, s2)
    critic, group_runs, windows, min_target = lqr.make_ensemble(args, n, torch.Generator().manual_seed(9))
    assert min_target.any() and not critic.layernorm.all()
    ref_critic = lqr.BatchedCritic(len(critic.layernorm), n + m, args.hidden_size, critic.layernorm)
    ref_critic.load_state_dict(critic.state_dict())
    ref_opt = torch.optim.Adam(ref_critic.parameters(), lr=args.learning_rate)
    fast_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, fused=True)
    K_groups = torch.as_tensor(K, dtype=torch.float32)[group_runs]
    for step in range(3):
        batch = (buffer, group_runs, windows, min_target, K_groups, args)
        ref_loss = lqr.td_update_autograd(ref_critic, ref_opt, *batch, torch.Generator().manual_seed(step))
        fast_loss = lqr.td_update(critic, fast_opt, *batch, torch.Generator().manual_seed(step))
        torch.testing.assert_close(fast_loss, ref_loss, rtol=1e-5, atol=0)
        for (name, p_ref), p in zip(ref_critic.named_parameters(), critic.parameters()):
            scale = p_ref.grad.abs().max()
            torch.testing.assert_close(p.grad, p_ref.grad, rtol=1e-4, atol=1e-5 * scale, msg=f"{name} gradient")
            torch.testing.assert_close(p, p_ref, rtol=0, atol=1e-6, msg=f"{name} after update {step + 1}")
            for key in ("exp_avg", "exp_avg_sq", "step"):
                ref_state = ref_opt.state[p_ref][key]
                torch.testing.assert_close(fast_opt.state[p][key], ref_state, rtol=1e-4, atol=1e-5 * ref_state.max())
    # the no-layernorm models' gain and bias get no gradient and stay at their initial values, in both
    plain = ~critic.layernorm
    assert (critic.ln_gain.grad[:, plain] == 0).all() and (critic.ln_gain[:, plain] == 1).all()
    assert (critic.ln_bias.grad[:, plain] == 0).all() and (critic.ln_bias[:, plain] == 0).all()


# ---------------------------------------------------------------- the figure and the summary
def test_bootstrap_ci_of_known_samples():
    """A constant sample: a zero-width CI at its value. Normal samples (standardised to mean 0.5, std 0.1): the CI
    covers the mean, is about ±1.96 standard errors wide and narrows as 1/√runs; the same call gives the same CI."""
    assert lqr.bootstrap_ci([0.7] * 8) == pytest.approx((0.7, 0.7, 0.7), abs=1e-12)
    rng, widths = np.random.default_rng(3), {}
    for runs in (10, 40, 160):
        z = rng.standard_normal(runs)
        sample = 0.5 + 0.1 * (z - z.mean()) / z.std(ddof=1)
        mean, low, high = lqr.bootstrap_ci(sample)
        assert mean == pytest.approx(sample.mean(), abs=1e-12)
        assert low < sample.mean() < high and low < 0.5 < high
        standard_error = sample.std(ddof=1) / np.sqrt(runs)
        assert 0.8 * 2 * 1.96 * standard_error < high - low < 1.1 * 2 * 1.96 * standard_error, (runs, low, high)
        widths[runs] = high - low
        assert lqr.bootstrap_ci(sample) == (mean, low, high)
    assert 1.7 < widths[10] / widths[40] < 2.3 and 1.7 < widths[40] / widths[160] < 2.3
    one = lqr.bootstrap_ci([0.3])  # one run: a mean, no interval
    assert one[0] == 0.3 and np.isnan(one[1]) and np.isnan(one[2])


def cosine_row(n, config, run, interactions, critic, cosine, estimator="pathwise"):
    return dict(
        dimension=n,
        configuration=config,
        run=run,
        interactions=interactions,
        critic=critic,
        estimator=estimator,
        cosine=cosine,
        relative_error=0.5,
    )


def test_each_run_contributes_its_mean_over_the_evaluations_after_the_first():
    """Hand-built rows, shuffled: the first evaluation (1,000 interactions) is left out, critics and later evaluations
    averaged per run; other configurations, dimensions and the other estimator do not mix in."""
    cosines = {  # run: {interactions: (critic 0, critic 1)}
        0: {1000: (-1.0, -1.0), 2000: (0.2, 0.4), 3000: (0.6, 0.8)},  # mean after the first: 0.5
        1: {1000: (1.0, 1.0), 2000: (0.1, 0.3), 3000: (0.5, 0.3)},  # 0.3
    }
    rows = [
        cosine_row(4, "off-policy", run, i, critic, c)
        for run, evals in cosines.items()
        for i, pair in evals.items()
        for critic, c in enumerate(pair)
    ]
    rows += [cosine_row(4, "min-target", 0, i, 0, 0.9) for i in (1000, 2000)]
    rows += [cosine_row(5, "off-policy", 0, i, 0, -0.9) for i in (1000, 2000)]
    rows += [cosine_row(4, "off-policy", run, i, 0, 0.05 * run, "score") for run in (0, 1) for i in (1000, 3000)]
    rows = [rows[i] for i in np.random.default_rng(0).permutation(len(rows))]
    np.testing.assert_allclose(lqr.run_means(rows, 4, "off-policy"), [0.5, 0.3], atol=1e-12)
    np.testing.assert_allclose(lqr.run_means(rows, 4, "off-policy", "score"), [0.0, 0.05], atol=1e-12)
    np.testing.assert_allclose(lqr.run_means(rows, 4, "min-target"), [0.9], atol=1e-12)
    stats = lqr.summarize(rows)
    assert stats[(4, "off-policy")]["evaluations"] == [2000, 3000]
    assert stats[(4, "off-policy")]["pathwise"]["runs"] == 2
    assert stats[(4, "off-policy")]["pathwise"]["mean"] == pytest.approx(0.4, abs=1e-12)
    assert stats[(5, "off-policy")]["pathwise"]["mean"] == pytest.approx(-0.9)


def test_summary_compares_min_target_with_off_policy_plainly():
    """Per dimension: whether min-target's mean is below off-policy's and whether their 95 % CIs overlap; pathwise is
    the headline column, the score-function one is labelled secondary."""
    ci = lambda mean, low, high: dict(mean=mean, low=low, high=high, runs=10)  # noqa: E731
    stats = {
        (8, "off-policy"): dict(evaluations=[40000], pathwise=ci(0.80, 0.75, 0.85), score=ci(0.1, 0.0, 0.2)),
        (8, "min-target"): dict(evaluations=[40000], pathwise=ci(0.78, 0.70, 0.84), score=ci(0.1, 0.0, 0.2)),
        (16, "off-policy"): dict(evaluations=[40000], pathwise=ci(0.60, 0.55, 0.65), score=ci(0.1, 0.0, 0.2)),
        (16, "min-target"): dict(evaluations=[40000], pathwise=ci(0.75, 0.70, 0.80), score=ci(0.1, 0.0, 0.2)),
    }
    budget = dict(td_updates_per_iter=5000, hidden_size=64, runs={8: 10, 16: 10}, interactions={8: 40000, 16: 40000})
    text = lqr.summary_markdown(stats, budget)
    assert "- 8D: min-target's mean (0.780) is below off-policy's (0.800): yes." in text
    assert "[0.700, 0.840] and [0.750, 0.850] overlap: yes." in text
    assert "- 16D: min-target's mean (0.750) is below off-policy's (0.600): no." in text
    assert "[0.700, 0.800] and [0.550, 0.650] overlap: no." in text
    assert "| pathwise cosine: mean [95 % CI] | score-function cosine (secondary): mean [95 % CI] |" in text
    assert "| 8D | min-target | 10 | 1 (40,000 to 40,000) | 0.780 [0.700, 0.840] | 0.100 [0.000, 0.200] |" in text


def synthetic_rows(runs_per_dim, outlier=True):
    """Cosines near 0.9 for every configuration and estimator, 3 evaluations of 2 critics per run; with outlier, one
    pathwise cosine of -1 (min-target, 8-D, run 2, a later evaluation)."""
    rng, rows = np.random.default_rng(11), []
    for n, runs in runs_per_dim.items():
        for config in lqr.CONFIGS:
            for run in range(runs):
                for i in (2000, 4000, 6000):
                    for critic in (0, 1):
                        for estimator in lqr.ESTIMATORS:
                            c = float(0.9 + 0.02 * rng.standard_normal())
                            rows.append(cosine_row(n, config, run, i, critic, c, estimator))
    if outlier:
        (far,) = [
            r
            for r in rows
            if (r["dimension"], r["configuration"], r["run"], r["interactions"], r["critic"])
            == (8, "min-target", 2, 4000, 1)
            and r["estimator"] == "pathwise"
        ]
        far["cosine"] = -1.0
    return rows


def test_figure_zooms_past_a_far_outlier_and_counts_it_at_the_edge(tmp_path):
    """One cosine of -1 among values near 0.9 (written to a CSV and read back): the panel's y-axis holds every whisker
    and every CI but not the outlier, and the one edge annotation, at min-target's pathwise box, reports 1."""
    path = tmp_path / "far.csv"
    lqr.write_csv(synthetic_rows({8: 6}), str(path))
    rows = lqr.read_csv([str(path)])
    stats = lqr.summarize(rows)
    fig = lqr.plot_figure3(rows, lqr.study_budget(rows, lqr.Args()), str(tmp_path / "far.png"), stats)
    (ax,) = fig.axes
    low, high = ax.get_ylim()
    assert -1.0 < 0.5 < low and high < 1.05
    whiskers = [
        stat[end]
        for n, config in stats
        for e in lqr.ESTIMATORS
        for stat in matplotlib.cbook.boxplot_stats(sum(lqr.cosines_after_first(rows, n, config, e).values(), []))
        for end in ("whislo", "whishi")
    ]
    cis = [v for cell in stats.values() for e in lqr.ESTIMATORS for v in (cell[e]["low"], cell[e]["high"])]
    assert low <= min(whiskers + cis) and max(whiskers + cis) <= high
    assert min(cis) < 0.88  # the outlier's run pulls min-target's CI down: the zoom is not to the boxes alone
    (note,) = ax.texts
    assert note.get_text() == "1 below"
    assert 1.5 < note.get_position()[0] < 2.0  # beside min-target's (third) pathwise (left) box
    clean = synthetic_rows({8: 6}, outlier=False)
    fig = lqr.plot_figure3(clean, lqr.study_budget(clean, lqr.Args()), str(tmp_path / "clean.png"))
    assert not fig.axes[0].texts  # nothing beyond the axis, nothing counted


def test_title_carries_the_budget(tmp_path):
    """TD updates per iteration and width from the args, runs and interactions from the rows (per dimension when they
    differ), in the title and in the summary."""
    rows = synthetic_rows({8: 6, 16: 3}, outlier=False)
    args = dataclasses.replace(lqr.Args(), td_updates_per_iter=1234, hidden_size=48, num_runs=99)
    budget = lqr.study_budget(rows, args)
    fig = lqr.plot_figure3(rows, budget, str(tmp_path / "title.png"))
    title = fig._suptitle.get_text()
    assert "1,234 TD updates per iteration, width 48, 6 (8D) / 3 (16D) runs, 6,000 interactions" in title
    assert [ax.get_title() for ax in fig.axes] == [
        "8D LQR (6 runs, 6,000 interactions)",
        "16D LQR (3 runs, 6,000 interactions)",
    ]
    same = [r for r in rows if r["dimension"] == 8]
    fig = lqr.plot_figure3(same, lqr.study_budget(same, args), str(tmp_path / "title8.png"))
    assert "1,234 TD updates per iteration, width 48, 6 runs, 6,000 interactions" in fig._suptitle.get_text()
    assert "Budget: 1,234 TD updates per iteration, width 48, 6 runs" in lqr.summary_markdown(
        lqr.summarize(same), lqr.study_budget(same, args)
    )


def test_plot_csv_redraws_the_figure_and_summary_of_a_run(tiny_run, tmp_path):
    """--plot-csv on the tiny run's CSV split into one file per dimension (so rows of two CSVs are concatenated), with
    the run's width and TD updates: the same summary and the same PNG, byte for byte, without training. A CSV given
    twice is refused."""
    proc, out = tiny_run
    assert proc.returncode == 0, proc.stderr
    lines = (out / lqr.CSV_NAME).read_text().splitlines(keepends=True)
    parts = []
    for n in ("2", "3"):
        parts.append(tmp_path / f"d{n}.csv")
        parts[-1].write_text(lines[0] + "".join(line for line in lines[1:] if line.split(",")[0] == n))
    flags = ["--hidden-size", "16", "--td-updates-per-iter", "20", "--results-dir", str(tmp_path / "redrawn")]
    result = lqr.main(["--plot-csv", *map(str, parts), *flags])
    summary = (tmp_path / "redrawn" / lqr.SUMMARY_NAME).read_text()
    assert summary == (out / lqr.SUMMARY_NAME).read_text() == result.summary
    assert "Budget: 20 TD updates per iteration, width 16, 2 runs, 2,000 interactions" in summary
    assert all(f"| {n}D | {c} | 2 | 1 (2,000 to 2,000) |" in summary for n in (2, 3) for c in lqr.CONFIGS)
    assert (tmp_path / "redrawn" / lqr.FIGURE_NAME).read_bytes() == (out / lqr.FIGURE_NAME).read_bytes()
    assert [ax.get_title() for ax in result.figure.axes] == ["2D LQR", "3D LQR"]
    with pytest.raises(SystemExit, match="repeats a row"):
        lqr.main(["--plot-csv", str(parts[0]), str(parts[0]), *flags])
