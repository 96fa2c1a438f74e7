"""Tests of trpo_continuous.py: conjugate gradient, the Fisher-vector product against explicit matrices, one
trust-region step (KL bound, improvement, rejection), GAE and the data path (no reset transitions, truncations
bootstrap from the true final observation), the normaliser, runs on MuJoCo and DM-Control, --config paper
(CleanRL PR 435's loop), learning, determinism, bad input, save/load and what a checkpoint holds of TRPO's own (the
normaliser, the presets of --config, the rejected-updates count; the shared resume tests are in test_checkpoint.py).
Numbers in comments say why a threshold is where it is."""

import copy
import math
import os
import signal
from dataclasses import replace
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    assert_one_error_line,
    assert_one_video_per_evaluation,
    assert_out_of_bounds_scalars_are_the_rollouts,
    assert_same_seed_gives_identical_metrics,
    assert_wandb_logs_the_tensorboard_scalars,
    count_real_env_steps,
    gae_case,
    read_scalars,
    reference_gae,
    scale_advantages,
)
from torch.distributions import Normal, kl_divergence
from torch.nn.utils import parameters_to_vector

import trpo_continuous as trpo

TINY = (
    "--num-steps 256 --minibatch-size 64 --total-timesteps 512 --vf-epochs 2 "
    "--eval-episodes 1 --eval-every 256 --hidden-size 16 --no-progress-bar --no-cuda"
).split()
LOSS_KEYS = {
    "losses/kl",
    "losses/surrogate_improvement",
    "losses/line_search_steps",
    "losses/line_search_accepted",
    "losses/value_loss",
    "losses/policy_objective",
    "losses/std",
    "charts/SPS",
    "eval/episodic_return",
}


def run(*flags):
    return trpo.main([*TINY, *flags])


def box(dim):
    return gym.spaces.Box(-np.ones(dim, np.float32), np.ones(dim, np.float32))


def fixed_batch(seed=0, n=1024, obs_dim=3, act_dim=2, hidden=16):
    """A tiny actor and one batch sampled from it; the advantage rewards actions near 0.5, so a better policy exists."""
    torch.manual_seed(seed)
    actor = trpo.Actor(obs_dim, box(act_dim), hidden)
    obs = torch.randn(n, obs_dim)
    with torch.no_grad():
        mean, log_std = actor(obs)
        u = mean + log_std.exp() * torch.randn_like(mean)  # as collect_rollout draws it
        logp = trpo.policy_log_prob(mean, log_std, u)
    adv = -(u - 0.5).pow(2).sum(-1)
    return actor, obs, u, logp, (adv - adv.mean()) / adv.std()


def step(actor, obs, u, logp, adv, max_kl=0.01, damping=0.1):
    return trpo.trpo_step(
        actor, obs, u, logp, adv, max_kl, damping, cg_iters=15, line_search_steps=10, line_search_shrink=0.8
    )


def policy_stats(actor, old_actor, obs, u, logp, adv):
    """(KL(new || old) by torch.distributions, surrogate of eq. 3 by hand) of actor vs the copy made before the step."""
    with torch.no_grad():
        (m1, s1), (m0, s0) = actor(obs), old_actor(obs)
        kl = kl_divergence(Normal(m1, s1.exp()), Normal(m0, s0.exp())).sum(-1).mean()
        ratio = (Normal(m1, s1.exp()).log_prob(u).sum(-1) - logp).exp()
    return kl.item(), (ratio * adv).mean().item()


# ---------------------------------------------------------------- 1. conjugate gradient and the Fisher-vector product
def test_conjugate_gradient_solves_a_random_spd_system():
    g = torch.Generator().manual_seed(0)
    M = torch.randn(30, 30, generator=g, dtype=torch.float64)
    A, b = M @ M.T + 0.1 * torch.eye(30, dtype=torch.float64), torch.randn(30, generator=g, dtype=torch.float64)
    exact = torch.linalg.solve(A, b)
    x = trpo.conjugate_gradient(lambda v: A @ v, b, iters=200, tol=1e-20)
    assert (A @ x - b).norm() / b.norm() < 1e-8
    torch.testing.assert_close(x, exact, rtol=1e-6, atol=1e-8)
    # CG minimises the A-norm of the error over growing Krylov spaces: it can only shrink with more iterations
    errors = [
        ((x_k - exact) @ A @ (x_k - exact)).item()
        for x_k in (trpo.conjugate_gradient(lambda v: A @ v, b, iters=k, tol=0.0) for k in range(1, 16))
    ]
    assert all(later <= earlier * (1 + 1e-9) for earlier, later in zip(errors, errors[1:]))
    assert errors[-1] < 0.2 * errors[0]
    assert torch.equal(
        trpo.conjugate_gradient(lambda v: A @ v, torch.zeros(30, dtype=torch.float64), 15),
        torch.zeros(30, dtype=torch.float64),
    )


def test_mean_kl_matches_torch_distributions():
    torch.manual_seed(0)
    pm, pl, qm, ql = torch.randn(4, 7, 3).unbind(0)
    expected = kl_divergence(Normal(pm, pl.exp()), Normal(qm, ql.exp())).sum(-1).mean()
    torch.testing.assert_close(trpo.mean_kl(pm, pl, qm, ql), expected)
    assert trpo.mean_kl(pm, pl, pm, pl).item() == pytest.approx(0.0, abs=1e-6)


def test_fisher_vector_product_equals_the_explicit_kl_hessian_and_the_gaussian_fisher():
    torch.manual_seed(0)
    actor = trpo.Actor(3, box(2), 4, log_std_init=-0.3).double()
    with torch.no_grad():
        actor.log_std.copy_(torch.tensor([-0.3, 0.2]))
    obs = torch.randn(40, 3, dtype=torch.float64)
    names, shapes = zip(*((n, p.shape) for n, p in actor.named_parameters()))
    theta0 = parameters_to_vector(actor.parameters()).detach()

    def policy_at(theta):
        params = dict(zip(names, (t.reshape(s) for t, s in zip(theta.split([math.prod(s) for s in shapes]), shapes))))
        return torch.func.functional_call(actor, params, (obs,))

    m0, s0 = (t.detach() for t in policy_at(theta0))
    hessian = torch.autograd.functional.hessian(lambda th: trpo.mean_kl(*policy_at(th), m0, s0), theta0)
    # the Fisher matrix of a diagonal Gaussian: E_s[J_mu^T diag(1 / sigma^2) J_mu + 2 J_logstd^T J_logstd]
    J_mean = torch.autograd.functional.jacobian(lambda th: policy_at(th)[0], theta0)
    J_log_std = torch.autograd.functional.jacobian(lambda th: policy_at(th)[1], theta0)
    fisher = (
        torch.einsum("bap,ba,baq->pq", J_mean, (-2 * s0).exp(), J_mean)
        + 2 * torch.einsum("bap,baq->pq", J_log_std, J_log_std)
    ) / len(obs)
    torch.testing.assert_close(hessian, fisher)
    assert hessian.abs().max() > 0.05  # not a trivially zero matrix

    Fvp = trpo.fisher_vector_product(actor, obs, damping=0.1)
    P = len(theta0)
    explicit = hessian + 0.1 * torch.eye(P, dtype=torch.float64)
    vs = torch.randn(5, P, dtype=torch.float64)
    torch.testing.assert_close(torch.stack([Fvp(v) for v in vs]), vs @ explicit.T, rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------- 2. one trust-region step
def test_one_update_stays_in_the_trust_region_and_improves_the_surrogate():
    actor, obs, u, logp, adv = fixed_batch()
    old_actor, before = copy.deepcopy(actor), parameters_to_vector(actor.parameters()).clone()
    _, surr_before = policy_stats(actor, old_actor, obs, u, logp, adv)
    info = step(actor, obs, u, logp, adv)
    kl, surr_after = policy_stats(actor, old_actor, obs, u, logp, adv)
    assert info["accepted"] and 1 <= info["steps"] <= 10
    assert not torch.equal(parameters_to_vector(actor.parameters()), before)
    assert 1e-4 < kl <= 0.01 * (1 + 1e-4) and kl == pytest.approx(info["kl"], rel=1e-3)
    assert surr_after > surr_before and surr_after - surr_before == pytest.approx(info["improvement"], rel=1e-3)


def test_the_full_step_reaches_the_kl_bound_of_the_quadratic_model():
    # with almost no damping the full step sqrt(2 delta / x^T F x) x has KL = delta up to third-order terms, which
    # vanish as delta -> 0 (in float64); a step off by sqrt(2) would give KL 2 delta, a missing sqrt far less
    for seed in range(3):
        actor, obs, u, logp, adv = (t.double() for t in fixed_batch(seed))
        info = step(actor, obs, u, logp, adv, max_kl=1e-6, damping=1e-8)
        assert info["accepted"] and info["steps"] <= 2
        assert info["full_step_kl"] == pytest.approx(1e-6, rel=5e-3)


def test_a_tiny_delta_rejects_and_leaves_the_parameters_bit_identical():
    actor, obs, u, logp, adv = fixed_batch()
    before = [p.detach().clone() for p in actor.parameters()]
    info = step(actor, obs, u, logp, adv, max_kl=1e-30)  # a step below float32 resolution cannot improve strictly
    assert not info["accepted"] and info["steps"] == 10 and info["kl"] == 0.0 and info["improvement"] == 0.0
    assert all(torch.equal(p, q) for p, q in zip(actor.parameters(), before))
    info = step(actor, obs, u, logp, torch.zeros_like(adv))  # g = 0: nothing to step along, and no NaN
    assert not info["accepted"] and info["steps"] == 0
    assert all(torch.equal(p, q) for p, q in zip(actor.parameters(), before))


def test_the_line_search_backtracks_on_either_criterion():
    # far from the quadratic model's range the full step can break the KL bound (delta = 2) or, inside it, lower
    # the surrogate (delta = 10): both times it is shrunk until KL <= delta and the surrogate improves
    for hidden, max_kl, kl_too_large in ((16, 2.0, True), (32, 10.0, False)):
        actor, obs, u, logp, adv = fixed_batch(hidden=hidden)
        old_actor = copy.deepcopy(actor)
        _, surr_before = policy_stats(actor, old_actor, obs, u, logp, adv)
        info = step(actor, obs, u, logp, adv, max_kl=max_kl, damping=1e-3)
        kl, surr_after = policy_stats(actor, old_actor, obs, u, logp, adv)
        assert (info["full_step_kl"] > max_kl) == kl_too_large
        assert info["accepted"] and info["steps"] == 2
        assert kl <= max_kl * (1 + 1e-4) and surr_after > surr_before


# ---------------------------------------------------------------- 3. GAE, the data path, the normaliser
def test_gae_matches_a_plain_loop_with_terminations_truncations_and_the_rollout_cut():
    r, v, vn, term, trunc, gamma = gae_case()

    def as_t(x):
        return torch.tensor(x, dtype=torch.float64)

    for lam in (0.0, 0.5, 0.95, 1.0):
        ours, returns = trpo.gae(as_t(r), as_t(v), as_t(vn), as_t(term), as_t(np.maximum(term, trunc)), gamma, lam)
        np.testing.assert_allclose(returns.numpy(), ours.numpy() + v, rtol=1e-12, atol=1e-12)  # the critic's target
        np.testing.assert_allclose(
            ours.numpy(), reference_gae(r, v, vn, term, trunc, gamma, lam), rtol=1e-12, atol=1e-12
        )
    # the truncation at t = 7 bootstraps from V(s'_7); at lam = 0 that is the whole advantage there
    ours, _ = trpo.gae(as_t(r), as_t(v), as_t(vn), as_t(term), as_t(np.maximum(term, trunc)), gamma, 0.0)
    assert ours[7, 0].item() == pytest.approx(r[7, 0] + gamma * vn[7, 0] - v[7, 0])
    assert ours[3, 0].item() == pytest.approx(r[3, 0] - v[3, 0])  # termination: no bootstrap


def test_rollouts_hold_only_real_transitions_and_truncations_bootstrap_from_the_final_observation(record_env_steps):
    steps = record_env_steps(trpo)
    envs = trpo.make_vector_env("InvertedPendulum-v5", 2)
    torch.manual_seed(0)
    actor, critic = trpo.Actor(4, envs.single_action_space, 16), trpo.Critic(4, 16)
    identity = trpo.Normalizer(4, 2, 0.99, norm_obs=False, norm_reward=False)  # stored data = raw env data
    raw, _ = envs.reset(seed=0)
    next_obs = identity.observation(raw, update=True)
    rollouts = []
    for _ in range(3):
        D, next_obs, episodes = trpo.collect_rollout(envs, actor, identity, next_obs, 100, "cpu")
        rollouts.append(D)

    fields = ("obs", "u", "rewards", "next_obs", "terminations", "dones")
    count_real_env_steps(
        steps,
        *(torch.cat([D[k].reshape(200, *D[k].shape[2:]) for D in rollouts]) for k in fields),
        env_action=actor.env_action,
    )
    for D in rollouts:
        # V(s'_t) for every non-terminal step is the critic at the stored true next observation
        with torch.no_grad():
            mean, log_std = actor(D["obs"])
            torch.testing.assert_close(D["logp"], Normal(mean, log_std.exp()).log_prob(D["u"]).sum(-1))
            values, next_values = trpo.bootstrap_values(critic, D["obs"], D["next_obs"], D["terminations"], D["dones"])
            live = D["terminations"] == 0
            torch.testing.assert_close(next_values[live], critic(D["next_obs"])[live])
            torch.testing.assert_close(values, critic(D["obs"]))
        truncated_steps = (D["dones"][:-1] == 1) & live[:-1]
        assert not torch.isclose(D["next_obs"][:-1], D["obs"][1:]).all(-1)[truncated_steps].any()  # final != reset obs
    assert len(episodes) > 0 and all(length <= 6 for _, length, _ in episodes)


def test_normalizer_tracks_running_statistics_clips_and_freezes():
    rng = np.random.default_rng(0)
    norm = trpo.Normalizer(2, 3, gamma=0.9)
    batches = [rng.normal([5.0, -2.0], [3.0, 0.5], size=(3, 2)) for _ in range(40)]
    for x in batches:
        out = norm.observation(x, update=True)
    seen = np.concatenate(batches)
    np.testing.assert_allclose(norm.obs_rms.mean, seen.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.obs_rms.var, seen.var(0), rtol=1e-4)
    np.testing.assert_allclose(out, (x - seen.mean(0)) / np.sqrt(seen.var(0)), rtol=1e-3)
    assert out.dtype == np.float32
    frozen = copy.deepcopy(norm.state_dict())
    assert norm.observation(np.array([1e6, -1e6]), update=False).tolist() == [10.0, -10.0]
    assert all(np.array_equal(frozen[k], v) for k, v in norm.state_dict().items())  # update=False changed nothing

    # rewards: r / std of the discounted return R = gamma R + r over all envs and steps so far, R reset when done
    rewards, dones = rng.normal(1.0, 2.0, size=(30, 3)), rng.random((30, 3)) < 0.2
    R, history, expected, ours = np.zeros(3), [], [], []
    for r, d in zip(rewards, dones):
        R = 0.9 * R + r
        history.append(R.copy())
        expected.append(np.clip(r / np.std(np.concatenate(history)), -10, 10))
        R[d] = 0.0
        ours.append(norm.reward(r, d))
    np.testing.assert_allclose(np.array(ours), np.array(expected), rtol=1e-3)

    restored = trpo.Normalizer(2, 3, gamma=0.9)
    restored.load_state_dict(norm.state_dict())
    x = rng.normal(size=(3, 2))
    assert np.array_equal(restored.observation(x, update=False), norm.observation(x, update=False))


# ---------------------------------------------------------------- 4. runs on MuJoCo and DM-Control
@pytest.mark.parametrize("env_id", ["Hopper-v5", "dm_control/dog-stand-v0"])
def test_tiny_runs_log_every_scalar(in_tmp, env_id):
    out = run("--env-id", env_id)
    scalars = read_scalars(out.run_dir)
    assert LOSS_KEYS <= set(scalars)
    assert [s for s, _ in scalars["losses/kl"]] == [256, 512]
    assert [s for s, _ in scalars["eval/episodic_return"]] == [256, 512]
    assert all(math.isfinite(v) for tag in LOSS_KEYS for _, v in scalars[tag])
    assert all(0 <= v <= 0.01 * (1 + 1e-4) for _, v in scalars["losses/kl"])
    assert all(v in range(0, 11) for _, v in scalars["losses/line_search_steps"])
    assert all(v > 0 for _, v in scalars["losses/value_loss"])
    assert out.agent.normalizer.obs_rms.count > 512  # the observations went through the running statistics
    if env_id == "Hopper-v5":
        steps = [step for step, _ in scalars["charts/episodic_return"]]  # random Hopper falls within dozens of steps
        assert len(steps) > 5 and steps == sorted(steps) and 0 < steps[0] and steps[-1] <= 512


def test_normalisation_flags_switch_the_normaliser_off(in_tmp):
    out = run("--no-norm-obs", "--no-norm-reward", "--no-norm-adv")
    assert out.agent.normalizer.obs_rms.count == out.agent.normalizer.ret_rms.count == 1e-4  # never updated
    assert all(math.isfinite(v) for _, v in read_scalars(out.run_dir)["losses/value_loss"])
    x = np.array([[100.0] * 11])
    assert np.array_equal(out.agent.normalizer.observation(x, update=True), x.astype(np.float32))


def test_a_rejected_step_leaves_the_policy_unchanged_and_is_logged(in_tmp):
    out = run("--target-kl", "1e-30", "--seed", "4")
    scalars = read_scalars(out.run_dir)
    assert [v for _, v in scalars["losses/line_search_accepted"]] == [0.0, 0.0]
    assert [v for _, v in scalars["losses/rejected_updates"]] == [1.0, 2.0]
    assert [v for _, v in scalars["losses/kl"]] == [0.0, 0.0]
    torch.manual_seed(4)  # the actor is the first thing train() draws from torch's RNG
    initial = trpo.Actor(out.agent.actor.mean[0].in_features, gym.make("Hopper-v5").action_space, 16)
    assert all(torch.equal(p, q) for p, q in zip(out.agent.actor.parameters(), initial.parameters()))


# ---------------------------------------------------------------- 4b. --config paper: CleanRL PR 435, launcher's values
PAPER = dict(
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
    gamma=0.99,
    gae_lambda=0.95,
    target_kl=0.01,
    cg_damping=0.1,
    line_search_steps=10,
    hidden_size=64,
    norm_obs=True,
    norm_reward=True,
    norm_adv=True,
)
PAPER_RUN = ["--config", "paper", "--eval-episodes", "1", "--no-progress-bar", "--no-cuda"]


def test_paper_config_sets_the_pr_and_launcher_values_and_explicit_flags_override_it():
    def pick(args):
        return {k: getattr(args, k) for k in PAPER}

    assert pick(trpo.parse_args(["--config", "paper"])) == PAPER
    assert trpo.parse_args([]) == trpo.Args()  # the zoo defaults stay the defaults
    overrides = dict(num_steps=320, line_search_shrink=0.8, kl_early_stop=False, anneal_lr=False, num_envs=2)
    flags = ("--num-steps 320 --line-search-shrink 0.8 --no-kl-early-stop --no-anneal-lr --num-envs 2").split()
    for argv in (["--config", "paper", *flags], [*flags, "--config", "paper"]):  # wherever --config stands
        assert pick(trpo.parse_args(argv)) == PAPER | overrides
    assert trpo.parse_args(["--config", "zoo", "--cg-iters", "10"]) == trpo.Args(cg_iters=10)


class Spies:
    """Installs spies on a trpo run: rollouts (their obs and u), GAE advantages, each value Adam step (lr, eps) and
    each trust-region step (its u, advantages and info), all in one `events` list in the order they happened."""

    def __init__(self, monkeypatch):
        self.events = []
        real_collect, real_gae, real_step = trpo.collect_rollout, trpo.gae, trpo.trpo_step
        events = self.events

        class SpyAdam(torch.optim.Adam):
            def step(self, closure=None):
                events.append(("value", self.param_groups[0]["lr"], self.param_groups[0]["eps"]))
                return super().step(closure)

        def collect(*a):
            out = real_collect(*a)
            events.append(("rollout", out[0]))
            return out

        def gae(*a):
            out = real_gae(*a)
            events.append(("gae", out))
            return out

        def step(actor, obs, u, oldlogp, advantages, *rest):
            info = real_step(actor, obs, u, oldlogp, advantages, *rest)
            events.append(("policy", u, advantages, info))
            return info

        monkeypatch.setattr(trpo, "optim", SimpleNamespace(Adam=SpyAdam))
        monkeypatch.setattr(trpo, "collect_rollout", collect)
        monkeypatch.setattr(trpo, "gae", gae)
        monkeypatch.setattr(trpo, "trpo_step", step)

    def updates(self):
        """One dict per update: its rollout, GAE advantages and the value and policy events that followed, in order."""
        out = []
        for event in self.events:
            if event[0] == "rollout":
                out.append(dict(rollout=event[1], steps=[]))
            elif event[0] == "gae":
                out[-1]["advantages"] = event[1][0]
            else:
                out[-1]["steps"].append(event)
        return out


def test_paper_config_collects_5120_steps_and_interleaves_10_epochs_of_32_value_and_policy_minibatches(
    in_tmp, monkeypatch
):
    spies = Spies(monkeypatch)
    out = trpo.main([*PAPER_RUN, "--total-timesteps", "5120", "--no-kl-early-stop"])  # every epoch runs
    ((update,),) = [spies.updates()]
    assert update["rollout"]["obs"].shape == (5120, 1, 11) and out.global_step == 5120  # one env, 5120 steps
    steps = update["steps"]
    # the PR's loop: 10 epochs x 32 minibatches, each an Adam step of the value network then a policy step
    assert [e[0] for e in steps] == ["value", "policy"] * 320
    assert {e[1:] for e in steps if e[0] == "value"} == {(3e-4, 1e-5)}  # the first update's lr is the full 3e-4
    row = {u.numpy().tobytes(): i for i, u in enumerate(update["rollout"]["u"].reshape(5120, 3))}
    raw = update["advantages"].reshape(5120)
    policy = [e for e in steps if e[0] == "policy"]
    idx = [torch.tensor([row[u.numpy().tobytes()] for u in e[1]]) for e in policy]
    for epoch in range(10):  # each epoch's 32 minibatches of 160 cover the rollout once
        assert sorted(torch.cat(idx[32 * epoch : 32 * epoch + 32]).tolist()) == list(range(5120))
    assert {len(i) for i in idx} == {160}
    for i, (_, _, adv, _) in zip(idx, policy):  # advantages normalised per minibatch, not over the rollout
        torch.testing.assert_close(adv, (raw[i] - raw[i].mean()) / (raw[i].std() + 1e-8))
    assert all(e[3]["kl"] <= 0.01 for e in policy) and sum(e[3]["accepted"] for e in policy) > 160
    scalars = read_scalars(out.run_dir)
    assert scalars["losses/value_steps"] == scalars["losses/policy_steps"] == [(5120, 320.0)]


def test_paper_config_anneals_the_value_learning_rate_and_stops_the_epochs_once_the_approx_kl_is_over(
    in_tmp, monkeypatch
):
    spies = Spies(monkeypatch)
    out = trpo.main([*PAPER_RUN, "--num-steps", "320", "--total-timesteps", "960"])  # 3 updates of 2 minibatches
    updates = spies.updates()
    assert [u["rollout"]["obs"].shape[0] for u in updates] == [320, 320, 320]  # --num-steps won over the preset
    epochs_run = []
    for k, update in enumerate(updates):
        values = [e for e in update["steps"] if e[0] == "value"]
        policy = [e for e in update["steps"] if e[0] == "policy"]
        assert [e[0] for e in update["steps"]] == ["value", "policy"] * len(policy)
        # the value network's lr falls linearly from 3e-4 to 0 over the run: 3e-4, 2e-4, 1e-4 for the 3 updates
        assert [e[1] for e in values] == pytest.approx([3e-4 * (1 - k / 3)] * len(values))
        # the epochs end after the first whose last minibatch had approx KL > target_kl, measured before its step
        last_kl = [e[3]["approx_kl"] for e in policy[1::2]]
        assert len(policy) == 2 * len(last_kl)
        assert all(kl <= 0.01 for kl in last_kl[:-1]) and (last_kl[-1] > 0.01 or len(last_kl) == 10)
        epochs_run.append(len(last_kl))
    assert any(1 < n < 10 for n in epochs_run), epochs_run  # both a continued and a stopped epoch were seen (seen: 2)
    lrs = [v for _, v in read_scalars(out.run_dir)["charts/learning_rate"]]
    assert lrs == pytest.approx([3e-4, 2e-4, 1e-4])


def test_paper_line_search_shrinks_or_rejects_a_full_step_that_breaks_the_kl_bound():
    # a policy step along the log-std only: advantages z^2 - 1 on antithetic samples u = mean +- std z give no gradient
    # on the mean. For a log-std step d, KL(new || old) = (e^(2d) - 1) / 2 - d exceeds its quadratic model d^2, and the
    # damped full step (1 + damping / 2) d^2 = delta gives KL 0.010175 > delta = 0.01
    paper = trpo.parse_args(["--config", "paper"])
    torch.manual_seed(0)
    actor = trpo.Actor(3, box(1), 16).double()
    obs = torch.randn(512, 3, dtype=torch.float64).repeat(2, 1)
    z = torch.randn(512, 1, dtype=torch.float64)
    z = torch.cat([z, -z])
    with torch.no_grad():
        mean, log_std = actor(obs)
        u = mean + log_std.exp() * z
        logp = trpo.policy_log_prob(mean, log_std, u)
    adv = (z.pow(2) - 1).sum(-1)
    adv = (adv - adv.mean()) / adv.std()
    d_full = math.sqrt(paper.target_kl / (1 + paper.cg_damping / 2))

    def kl_of(d):
        return (math.exp(2 * d) - 1) / 2 - d

    before = {name: p.detach().clone() for name, p in actor.named_parameters()}

    def paper_step(line_search_steps):
        return trpo.trpo_step(
            actor,
            obs,
            u,
            logp,
            adv,
            paper.target_kl,
            paper.cg_damping,
            paper.cg_iters,
            line_search_steps,
            paper.line_search_shrink,
        )

    info = paper_step(1)  # the full step only: rejected, the parameters restored bit for bit
    assert info["full_step_kl"] == pytest.approx(kl_of(d_full), rel=1e-6) and info["full_step_kl"] > 0.01
    assert not info["accepted"] and info["kl"] == 0.0
    assert all(torch.equal(p, before[name]) for name, p in actor.named_parameters())
    info = paper_step(paper.line_search_steps)  # the paper's 10 steps: the first halving is kept
    assert info["accepted"] and info["steps"] == 2
    assert info["kl"] == pytest.approx(kl_of(d_full / 2), rel=1e-6) and info["kl"] <= 0.01 and info["improvement"] > 0
    assert (actor.log_std - before["log_std"]).item() == pytest.approx(d_full / 2, rel=1e-6)
    assert all(torch.allclose(p, before[name], atol=1e-12) for name, p in actor.named_parameters() if name != "log_std")


def test_trpo_step_refuses_advantages_that_would_broadcast_to_n_by_n():
    # the PR's line search multiplies [N, 1] advantages by [N] ratios (an [N, N] product); here that is an error
    actor, obs, u, logp, adv = fixed_batch()
    with pytest.raises(ValueError, match=r"advantages of shape \(1024, 1\)"):
        step(actor, obs, u, logp, adv[:, None])


# ---------------------------------------------------------------- 5. learning
@pytest.mark.parametrize("sign", [1, -1], ids=["learns", "sign_flipped_gradient_does_not"])
def test_learns_inverted_pendulum(in_tmp, monkeypatch, sign):
    """Seeded short run: the deterministic policy must balance for 900+ of 1000 steps (random policy: ~5 steps). Its
    negative control (sign -1) is the same run with trpo_step given -advantages: the surrogate's gradient, and so the
    natural step, points the other way, and the line search keeps the steps that lower the true surrogate (the same
    run as negating surrogate(), which is linear in the advantages). It must stay far below, which shows that 900
    tells learning from not learning. Sign +1 goes through the same wrapper, bit for bit the unpatched run."""
    scale_advantages(monkeypatch, trpo, "trpo_step", sign)
    out = trpo.main(
        (
            "--env-id InvertedPendulum-v5 --num-steps 1024 --total-timesteps 16384 --eval-every 2048 "
            "--eval-episodes 5 --no-progress-bar --no-cuda"
        ).split()
    )
    best = max(ret for _, ret in out.eval_history)
    # seen, evals at 2048 ... 16384: sign +1: 67.8, 70.6, 168.2, 136.0, 192.2, 1000, 1000, 1000; sign -1: 6.2, 3.8,
    # 3.4, 3.0, 2.4, 2.0, 2.0, 2.0 (falling at once). 50 is 8x the flipped run's best and far below 900.
    if sign > 0:
        assert best >= 900, out.eval_history
    else:
        assert best < 50, out.eval_history


# ---------------------------------------------------------------- 6. determinism
def test_same_seed_gives_identical_metrics(tmp_path, monkeypatch):
    assert_same_seed_gives_identical_metrics(run, tmp_path, monkeypatch, "--seed", "3")


# ---------------------------------------------------------------- 7. bad input
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env-id", "NoSuchEnv-v0"], "cannot make --env-id"),
        (["--env-id", "CartPole-v1"], "Discrete action space"),
        (["--num-steps", "2000"], "not divisible into minibatches"),
        (["--target-kl", "0"], "--target-kl must be positive"),
        (["--line-search-shrink", "1.5"], "--line-search-shrink must lie in (0, 1)"),
        (["--num-steps", "0"], "--num-envs, --minibatch-size and --num-steps must be positive"),
        (["--eval-checkpoint", "README.md"], "cannot load --eval-checkpoint 'README.md'"),
        (["--kl-early-stop"], "--kl-early-stop needs --policy-per-minibatch"),
        (
            ["--config", "paper", "--minibatch-size", "1"],
            "--norm-adv with --policy-per-minibatch needs --minibatch-size 2",
        ),
        (["--config", "paper", "--max-grad-norm", "0"], "--max-grad-norm must be positive"),
    ],
)
def test_bad_input_gives_one_clear_error_line(flags, message):
    assert_one_error_line("trpo_continuous.py", [*flags, "--total-timesteps", "10000"], message)


# ---------------------------------------------------------------- 8. save, reload, evaluate
def test_saved_model_reproduces_the_deterministic_eval_return_with_frozen_normaliser(in_tmp):
    out = run("--save-model", "--eval-episodes", "3", "--seed", "7")
    path = f"{out.run_dir}/trpo_continuous.cleanrl_model"
    saved = torch.load(path, weights_only=True)  # tensors and plain data only: no numpy arrays or scalars
    assert saved["eval_return"] == pytest.approx(np.mean(out.eval_returns))
    assert all(torch.is_tensor(v) or type(v) is float for v in saved["normalizer"].values())
    assert all(np.array_equal(saved["normalizer"][k], v) for k, v in out.agent.normalizer.state_dict().items())
    reloaded = trpo.main(["--eval-checkpoint", path, "--eval-episodes", "3", "--seed", "7", "--no-cuda"])
    assert reloaded.eval_returns == out.eval_returns
    # evaluation used the saved statistics and left them as they were
    assert all(np.array_equal(saved["normalizer"][k], v) for k, v in reloaded.agent.normalizer.state_dict().items())
    identity = trpo.Normalizer(11, 2, 0.99, norm_obs=False)
    unnormalised = trpo.evaluate(out.agent.actor, identity, trpo.make_env("Hopper-v5"), 3, 7)
    assert unnormalised != out.eval_returns  # so the statistics matter to the reproduced return


# ---------------------------------------------------------------- video and wandb
def test_capture_video_writes_one_mp4_per_evaluation(in_tmp):
    assert_one_video_per_evaluation(run, in_tmp)


def test_track_writes_an_offline_wandb_run_with_the_scalars(in_tmp):
    assert_wandb_logs_the_tensorboard_scalars(run, in_tmp)


# ---------------------------------------------------------------- 9. checkpoints: what is TRPO's own
def test_normalizer_state_is_plain_data_that_loads_weights_only_and_goes_on_bit_for_bit(tmp_path):
    rng = np.random.default_rng(1)

    def feed(norm, steps):
        outs = []
        for _ in range(steps):
            x, r, d = rng.normal(3.0, 2.0, size=(2, 3)), rng.normal(size=2), rng.random(2) < 0.3
            outs.append((norm.observation(x, update=True), norm.reward(r, d)))
        return outs

    norm = trpo.Normalizer(3, 2, gamma=0.9)
    feed(norm, 7)
    assert norm.returns.any()  # a discounted return in progress, which the state must carry
    state = norm.state_dict()
    assert {k for k, v in state.items() if type(v) is float} == {"obs_rms_count", "ret_rms_count"}
    assert all(v.dtype == torch.float64 for k, v in state.items() if not k.endswith("count"))
    torch.save(state, tmp_path / "normalizer.pt")
    restored = trpo.Normalizer(3, 2, gamma=0.9)
    restored.load_state_dict(torch.load(tmp_path / "normalizer.pt", weights_only=True))
    before = copy.deepcopy(state)
    rng_state = rng.bit_generator.state
    ours = feed(norm, 5)
    rng.bit_generator.state = rng_state
    theirs = feed(restored, 5)
    assert all(np.array_equal(a, b) for pair in zip(ours, theirs) for a, b in zip(*pair))
    assert all(torch.equal(torch.as_tensor(before[k]), torch.as_tensor(v)) for k, v in state.items())  # copies


def stop_after_first_update(monkeypatch):
    """The first evaluation sends SIGTERM to this process: main()'s handler stops the run at that update's end."""
    real = trpo.evaluate

    def evaluate(*a):
        if not evaluate.sent:
            evaluate.sent = True
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*a)

    evaluate.sent = False
    monkeypatch.setattr(trpo, "evaluate", evaluate)


def timing(tag):
    return tag.startswith("time/") or tag.startswith("charts/SPS")


@pytest.mark.parametrize(
    "flags",
    [
        ["--config", "paper", "--num-steps", "320", "--minibatch-size", "160", "--vf-epochs", "2"],
        [*TINY, "--target-kl", "1e-30"],
    ],
    ids=["paper_preset_annealed_lr", "rejected_updates_count"],
)
def test_a_resumed_run_keeps_the_preset_the_annealed_lr_and_the_rejected_count(in_tmp, monkeypatch, flags):
    num_steps = int(flags[flags.index("--num-steps") + 1])  # 3 updates, an evaluation after each
    flags = [*flags, "--total-timesteps", str(3 * num_steps), "--eval-every", str(num_steps)]
    flags += ["--eval-episodes", "1", "--no-progress-bar", "--no-cuda"]
    (in_tmp / "full").mkdir()
    monkeypatch.chdir(in_tmp / "full")
    full = read_scalars(trpo.main(flags).run_dir)

    (in_tmp / "stopped").mkdir()
    monkeypatch.chdir(in_tmp / "stopped")
    with monkeypatch.context() as m:
        stop_after_first_update(m)
        with pytest.raises(SystemExit) as stopped:
            trpo.main(flags)
    assert stopped.value.code == 128 + signal.SIGTERM
    (run_dir,) = (in_tmp / "stopped" / "runs").iterdir()
    stored, _, _ = trpo.load_resume(str(run_dir), ["--resume", str(run_dir)])
    assert stored == replace(trpo.parse_args(flags), resume=str(run_dir))  # the preset as the run had it
    # a flag the run had, given again, is accepted; a differing one (--config itself included) is one error
    trpo.load_resume(str(run_dir), ["--resume", str(run_dir), *flags[:2]])
    other = ["--config", "zoo"] if "paper" in flags else ["--config", "paper"]
    with pytest.raises(
        SystemExit, match=r"^error: --resume continues a run with its own flags; these differ: --config"
    ):
        trpo.load_resume(str(run_dir), ["--resume", str(run_dir), *other])
    with pytest.raises(SystemExit, match=r"--num-steps 640 \(the run's: \d+\)"):
        trpo.load_resume(str(run_dir), ["--resume", str(run_dir), "--num-steps", "640"])
    resumed = read_scalars(trpo.main(["--resume", str(run_dir)]).run_dir)

    assert {k: v for k, v in resumed.items() if not timing(k)} == {k: v for k, v in full.items() if not timing(k)}
    if "paper" in flags:  # 3e-4 annealed over 3 updates: the resumed updates go on with 2e-4 and 1e-4
        assert [v for _, v in resumed["charts/learning_rate"]] == pytest.approx([3e-4, 2e-4, 1e-4])
    else:  # every step rejected: the count goes on from the checkpoint's
        assert [v for _, v in resumed["losses/rejected_updates"]] == [1.0, 2.0, 3.0]


def test_dm_control_resume_resets_the_envs_through_the_normaliser(in_tmp, monkeypatch, capsys):
    # DM-Control's physics is not restored: the envs are reset, the reset observation goes into the running
    # statistics (as every reset does) and is normalised before the policy sees it; the returns in progress end
    flags = [*TINY, "--env-id", "dm_control/cartpole-balance-v0", "--total-timesteps", "768"]
    with monkeypatch.context() as m:
        stop_after_first_update(m)
        with pytest.raises(SystemExit):
            trpo.main(flags)
    (run_dir,) = (in_tmp / "runs").iterdir()
    saved = torch.load(run_dir / trpo.CHECKPOINT, weights_only=True)["agent"]["normalizer"]
    assert saved["returns"].abs().sum() > 0  # cartpole's episodes last 1000 steps: returns were in progress
    seen = []
    real_collect = trpo.collect_rollout

    def collect(envs, actor, normalizer, next_obs, *rest):
        seen.append((normalizer.obs_rms.count, normalizer.returns.copy(), next_obs.copy()))
        return real_collect(envs, actor, normalizer, next_obs, *rest)

    monkeypatch.setattr(trpo, "collect_rollout", collect)
    capsys.readouterr()
    out = trpo.main(["--resume", str(run_dir)])
    assert "these envs cannot be restored exactly" in capsys.readouterr().out
    count, returns, next_obs = seen[0]
    assert count == saved["obs_rms_count"] + 2 and not returns.any()  # two reset observations, no return going on
    assert next_obs.dtype == np.float32 and np.abs(next_obs).max() <= 10.0
    assert out.global_step == 768 and [s for s, _ in read_scalars(out.run_dir)["losses/kl"]] == [256, 512, 768]


def test_out_of_bounds_figures_are_logged_from_each_rollouts_unclipped_samples(in_tmp, monkeypatch):
    """TRPO's u lives in the Box's normalised units already: Fig. 2b's figures are those of u itself."""
    assert_out_of_bounds_scalars_are_the_rollouts(trpo, monkeypatch, run)
    assert trpo.out_of_bounds(torch.tensor([[1.5, -0.2], [-3.0, 1.0]])) == (0.5, 2.5 / 4)
