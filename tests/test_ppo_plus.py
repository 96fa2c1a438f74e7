"""Tests of ppo_plus_continuous.py: the math (log-prob, targets, soft GAE), the data path (no reset
transitions, truncation bootstraps), every ablation flag, runs on MuJoCo and DM-Control, learning,
determinism, bad input and save/load. Numbers in comments say why a threshold is where it is."""

import math
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    assert_one_error_line,
    assert_one_video_per_evaluation,
    assert_same_seed_gives_identical_metrics,
    assert_wandb_logs_the_tensorboard_scalars,
    count_real_env_steps,
    gae_case,
    read_scalars,
    reference_gae,
    scale_advantages,
)
from torch.distributions import Normal, TanhTransform, TransformedDistribution

import ppo_plus_continuous as ppo

TINY = (
    "--num-steps 200 --minibatch-size 50 --buffer-size 400 --total-timesteps 400 "
    "--update-epochs 2 --eval-episodes 1 --eval-every 200 --num-action-samples 2 "
    "--hidden-size 64 --no-progress-bar --no-cuda"
).split()
LOSS_KEYS = {
    "losses/qf_loss",
    "losses/qf_values",
    "losses/policy_loss",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/alpha",
    "losses/entropy",
    "charts/SPS",
    "eval/episodic_return",
    "time/critic_step_ms",
    "losses/explained_variance",
    "charts/critic_minibatches",
}


def run(*flags):
    return ppo.main([*TINY, *flags])


def box(low, high):
    return gym.spaces.Box(np.array(low, np.float32), np.array(high, np.float32))


def tiny_nets(obs_dim=3, act_dim=2, num_critics=2, seed=0, **kw):
    torch.manual_seed(seed)
    actor = ppo.Actor(obs_dim, box([-1] * act_dim, [1] * act_dim), 16, layer_norm=True, bounded=True, **kw)
    critics = ppo.Critics(obs_dim, act_dim, num_critics, 16, layer_norm=True)
    return actor, critics


# ---------------------------------------------------------------- 1. log-prob
def test_log_prob_is_finite_for_every_stored_u_and_matches_float64():
    # stored samples sit near their mean (|z| <= 1.5 here) while the mean itself may sit deep in saturation
    u = torch.linspace(-50, 50, 20001).unsqueeze(-1)
    mean, log_std = u + 1.2 * torch.sin(3 * u), torch.full_like(u, -0.2)
    logp = ppo.policy_log_prob(mean, log_std, u, bounded=True)
    assert torch.isfinite(logp).all()

    naive32 = (Normal(mean, log_std.exp()).log_prob(u) - torch.log(1 - torch.tanh(u) ** 2)).sum(-1)
    assert not torch.isfinite(naive32).all()  # the trap: log(1 - tanh^2) is log(0) in float32 from |u| ~ 9
    # float64 reference through log(1 - tanh(u)^2) = -2 log cosh(u), accurate and finite on all of [-50, 50]
    u64 = u.double()
    reference = (Normal(mean.double(), log_std.double().exp()).log_prob(u64) + 2 * torch.log(torch.cosh(u64))).sum(-1)
    assert torch.isfinite(reference).all()
    assert (logp.double() - reference).abs().max() < 1e-4


def test_log_prob_equals_torch_tanh_transformed_normal_of_the_policy_action():
    torch.manual_seed(0)
    mean, log_std = torch.randn(500, 2), torch.rand(500, 2) - 1.0
    dist = TransformedDistribution(Normal(mean.double(), log_std.double().exp()), [TanhTransform()])
    u = (torch.rand(500, 2) * 10 - 5) * 0.999  # |u| < 5
    ours = ppo.policy_log_prob(mean, log_std, u, bounded=True)
    reference = dist.log_prob(torch.tanh(u.double())).sum(-1)
    assert torch.allclose(ours.double(), reference, atol=1e-3)  # atanh(x) in the reference loses digits near |u|=5
    inner = torch.rand(500, 2) * 4 - 2  # |u| < 2, where the reference's atanh is exact to float64
    ours = ppo.policy_log_prob(mean, log_std, inner, bounded=True)
    reference = dist.log_prob(torch.tanh(inner.double())).sum(-1)
    assert torch.allclose(ours.double(), reference, atol=1e-5)


def test_log_prob_is_in_the_policy_units_whatever_the_env_bounds():
    """The same weights under +-0.4 and +-1 bounds give the same log pi: no -sum log(scale) term."""
    torch.manual_seed(0)
    narrow = ppo.Actor(3, box([-0.4] * 17, [0.4] * 17), 16, layer_norm=True, bounded=True)
    wide = ppo.Actor(3, box([-1] * 17, [1] * 17), 16, layer_norm=True, bounded=True)
    wide.load_state_dict(narrow.state_dict() | {k: v for k, v in wide.state_dict().items() if k.startswith("action")})
    obs = torch.randn(5, 3)
    torch.manual_seed(1)
    u, logp_narrow = narrow.sample(obs)
    torch.manual_seed(1)
    _, logp_wide = wide.sample(obs)
    torch.testing.assert_close(logp_narrow, logp_wide)
    assert torch.allclose(narrow.env_action(narrow.squash(u)), 0.4 * wide.env_action(wide.squash(u)))


def test_soft_rewards_targets_and_temperature_do_not_depend_on_the_action_bounds(in_tmp, monkeypatch):
    """Hopper behind RescaleAction to +-0.4 is the same task as Hopper at +-1 for a policy in tanh units: a seeded run
    logs the same alpha, entropy, Q values, critic loss and advantages (Humanoid-v5 has +-0.4 on 17 dims)."""
    runs, make_env = [], ppo.make_env
    for low in (-1.0, -0.4):

        def rescale(env_id, render_mode=None, low=low):
            return gym.wrappers.RescaleAction(make_env(env_id, render_mode), np.float32(low), np.float32(-low))

        monkeypatch.setattr(ppo, "make_env", rescale)
        (in_tmp / str(low)).mkdir()
        monkeypatch.chdir(in_tmp / str(low))  # runs started within one second share a run name
        out = run("--total-timesteps", "600", "--seed", "2")
        assert out.agent.actor.action_scale[0].item() == pytest.approx(-low)
        runs.append(read_scalars(out.run_dir))
    for key in (
        "losses/alpha",
        "losses/entropy",
        "losses/qf_values",
        "losses/qf_loss",
        "losses/advantage_mean",
        "losses/policy_loss",
        "eval/episodic_return",
    ):
        np.testing.assert_allclose(
            [v for _, v in runs[1][key]], [v for _, v in runs[0][key]], rtol=1e-4, atol=1e-5, err_msg=key
        )


# ---------------------------------------------------------------- 2. no bogus transitions
def test_buffer_holds_only_real_transitions_and_truncations_keep_the_final_observation(record_env_steps):
    steps = record_env_steps(ppo)
    envs = ppo.make_vector_env("InvertedPendulum-v5", 2)
    torch.manual_seed(0)
    actor = ppo.Actor(4, envs.single_action_space, 16, layer_norm=True, bounded=True)
    buffer = ppo.ReplayBuffer(10_000, 4, 1, "cpu")
    next_obs, _ = envs.reset(seed=0)
    for _ in range(3):
        D, next_obs, episodes = ppo.collect_rollout(envs, actor, next_obs, 100, "cpu")
        flat = {k: v.reshape(200, *v.shape[2:]) for k, v in D.items()}
        buffer.add(flat["obs"], flat["actions"], flat["rewards"], flat["next_obs"], flat["terminations"])

    assert len(buffer) == 600
    count_real_env_steps(steps, *(field[: len(buffer)] for field in buffer.fields()), env_action=actor.env_action)
    assert len(episodes) > 0 and all(length <= 6 for _, length, _ in episodes)


# ---------------------------------------------------------------- 3. soft GAE and eq. 5
def authors_soft_gae(alpha_logp, r, v, v_next, term, trunc, gamma, lam):
    """The authors' estimator as a plain per-env loop: GAE over the soft TD residuals on V alone,
    delta_t = r_t - alpha log pi_t + gamma (1 - term_t) V(s'_t) - V(s_t),
    A_t = delta_t + gamma lam (1 - done_t) A_{t+1},
    with our truncation handling (a truncated step bootstraps from V(s'_t) instead of getting advantage 0)."""
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        following = 0.0  # nothing continues past the rollout's last step
        for t in reversed(range(T)):
            delta = r[t, n] - alpha_logp[t, n] + gamma * (1 - term[t, n]) * v_next[t, n] - v[t, n]
            done = term[t, n] or trunc[t, n]
            adv[t, n] = delta + (0.0 if done else gamma * lam * following)
            following = adv[t, n]
    return adv


@pytest.mark.parametrize("lam", [0.5, 0.95, 1.0])
def test_soft_gae_is_the_authors_gae_over_v_with_terminations_truncations_and_the_rollout_cut(lam):
    r, v, vn, term, trunc, gamma = gae_case()
    q, alp = np.random.default_rng(1).normal(size=(2, *r.shape))

    def as_t(x):
        return torch.tensor(x, dtype=torch.float64)

    ours = ppo.soft_gae(
        as_t(q), as_t(alp), as_t(r), as_t(v), as_t(vn), as_t(term), as_t(np.maximum(term, trunc)), gamma, lam
    )
    np.testing.assert_allclose(
        ours.numpy(), authors_soft_gae(alp, r, v, vn, term, trunc, gamma, lam), rtol=1e-12, atol=1e-12
    )
    # the same as standard GAE on the soft reward r - alpha log pi, in return form; Q(s_t, a_t) plays no part
    np.testing.assert_allclose(
        ours.numpy(), reference_gae(r - alp, v, vn, term, trunc, gamma, lam), rtol=1e-12, atol=1e-12
    )
    other_q = ppo.soft_gae(
        as_t(q + 5.0), as_t(alp), as_t(r), as_t(v), as_t(vn), as_t(term), as_t(np.maximum(term, trunc)), gamma, lam
    )
    assert torch.equal(other_q, ours)
    # the last step of env 1 continues nothing: its advantage is the one-step soft TD error
    assert ours[-1, 1].item() == pytest.approx(r[-1, 1] - alp[-1, 1] + gamma * vn[-1, 1] - v[-1, 1])


def test_lambda_zero_is_eq5_on_fixed_critics():
    actor, critics = tiny_nets()
    obs, alpha = torch.randn(6, 1, 3), torch.tensor(0.3)
    with torch.no_grad():
        u, _ = actor.sample(obs)
        mean, log_std = actor(obs)
        logp = actor.log_prob(mean, log_std, u)
        q_taken = critics(obs, actor.squash(u)).mean(0)
        torch.manual_seed(1)
        values = ppo.soft_values(critics, actor, obs, alpha, 10)
        noise = torch.rand(6, 1)
        adv = ppo.soft_gae(q_taken, alpha * logp, noise, values, noise, torch.zeros(6, 1), torch.zeros(6, 1), 0.99, 0.0)
        # eq. 5 written out: mean_i Q_i(s,a) - alpha log pi(a|s) - E_a'[mean_i Q_i(s,a') - alpha log pi(a'|s)]
        torch.manual_seed(1)
        u2, logp2 = actor.sample(obs, 10)
        baseline = torch.stack([critics(obs, actor.squash(u2[k])).mean(0) - alpha * logp2[k] for k in range(10)]).mean(
            0
        )
        eq5 = q_taken - alpha * logp - baseline
    torch.testing.assert_close(adv, eq5)


def test_policy_loss_is_minus_the_clipped_surrogate_with_no_gradient_where_the_clip_binds():
    """loss = -mean min(r A, clip(r) A) (Algorithm 1 line 20); d loss / d log pi = -r A / n, 0 where the clip binds."""
    torch.manual_seed(0)
    ratio = torch.tensor([0.5, 0.9, 1.1, 1.5] * 2, dtype=torch.float64)  # below, inside, inside, above [0.8, 1.2]
    adv = torch.tensor([2.0] * 4 + [-3.0] * 4, dtype=torch.float64)
    oldlogp = torch.randn(8, dtype=torch.float64)
    newlogp = (oldlogp + ratio.log()).requires_grad_()
    loss, approx_kl, clipfrac = ppo.ppo_policy_loss(newlogp, oldlogp, adv, 0.2)
    # min(r A, clip(r) A) by hand: A = 2 takes r A below the range and the clipped 1.2 A above it,
    # A = -3 takes the clipped 0.8 A below the range and r A above it
    surrogate = [1.0, 1.8, 2.2, 2.4, -2.4, -2.7, -3.3, -4.5]
    assert loss.item() == pytest.approx(-sum(surrogate) / 8, rel=1e-12)
    loss.backward()
    # d(r A)/d log pi = r A; where the clipped term is the min it is constant in pi: no gradient
    grad = [-1.0, -1.8, -2.2, 0.0, 0.0, 2.7, 3.3, 4.5]
    np.testing.assert_allclose(newlogp.grad.numpy(), np.array(grad) / 8, rtol=1e-12, atol=1e-15)
    assert clipfrac.item() == 0.5
    assert approx_kl.item() == pytest.approx(((ratio - 1) - ratio.log()).mean().item(), rel=1e-12)


@pytest.mark.parametrize("bounded", [True, False])
def test_the_numpy_actor_is_the_torch_actor(bounded):
    """collect_rollout and evaluate act through NumpyActor: its mean, log-std and env action must be the torch
    actor's to float tolerance, LayerNorm and the clamp of log-std included."""
    torch.manual_seed(0)
    actor = ppo.Actor(6, box([-2, -1, 0], [2, 1, 3]), 32, layer_norm=True, bounded=bounded)
    with torch.no_grad():
        actor.net[-1].weight.mul_(3000.0)  # means and log-stds well past the clamp, and tanh saturated
        obs = torch.randn(64, 6)
        mean, log_std = actor(obs)
        u = mean + log_std.exp() * torch.randn_like(mean)
        action = actor.env_action(actor.squash(u))
    policy = ppo.NumpyActor(actor)
    np_mean, np_log_std = policy(obs.numpy().astype(np.float64))  # env observations come as float64
    assert np_mean.dtype == np.float32 and np_mean.shape == (64, 3)
    # the last layer's weights x 3000 turn the hidden layers' float32 roundings (1e-7 of ~1) into ~1e-4
    np.testing.assert_allclose(np_mean, mean.numpy(), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(np_log_std, log_std.numpy(), rtol=1e-5, atol=1e-3)
    assert (np_log_std == ppo.LOG_STD_MAX).any() and (np_log_std == ppo.LOG_STD_MIN).any()
    np.testing.assert_allclose(policy.env_action(policy.squash(u.numpy())), action.numpy(), rtol=1e-6, atol=1e-6)


def test_the_sigmoid_tanh_is_tanh_to_float_tolerance_forward_and_backward():
    x = torch.linspace(-20, 20, 400_001, dtype=torch.float64)
    y = ppo.Tanh()(x.float())
    assert (y.double() - torch.tanh(x)).abs().max() < 2.5e-7
    grad = torch.autograd.functional.jacobian(lambda v: ppo.Tanh()(v), x[::20_000].float()).diagonal()
    torch.testing.assert_close(grad.double(), 1 - torch.tanh(x[::20_000]) ** 2, atol=5e-7, rtol=0)


@pytest.mark.parametrize("fan_out", [1, 6])
def test_a_batched_linear_layer_is_each_networks_own_layer(fan_out, monkeypatch):
    """baddbmm for fan_out > 1, one addmm per network for fan_out = 1 (the critics' output): both are x @ W_i + b_i,
    with shared input [B, in] or per-network input [n, B, in], to float tolerance, and so are their gradients."""
    torch.manual_seed(0)
    layer = ppo.BatchedLinear(3, 7, fan_out, std=1.0)
    torch.nn.init.normal_(layer.bias)
    addmm_calls = []
    monkeypatch.setattr(torch, "addmm", lambda *a: addmm_calls.append(1) or torch.ops.aten.addmm(*a))
    shared, own = torch.randn(9, 7, dtype=torch.float64), torch.randn(3, 9, 7, dtype=torch.float64)
    for x in (shared, own):
        layer.zero_grad()
        out = layer(x.float())
        assert out.shape == (3, 9, fan_out)
        w, b = layer.weight.detach().double().requires_grad_(), layer.bias.detach().double().requires_grad_()
        expected = x @ w + b
        torch.testing.assert_close(out.double(), expected, atol=1e-5, rtol=1e-5)
        out.pow(2).sum().backward()
        expected.pow(2).sum().backward()
        torch.testing.assert_close(layer.weight.grad.double(), w.grad, atol=1e-4, rtol=1e-5)
        torch.testing.assert_close(layer.bias.grad.double(), b.grad, atol=1e-4, rtol=1e-5)
    assert len(addmm_calls) == (6 if fan_out == 1 else 0)  # one per network and input on the one-column path


def test_critic_targets_are_per_critic_soft_targets_and_min_target_takes_the_min():
    actor, critics = tiny_nets()
    next_obs, rewards, terms = torch.randn(8, 3), torch.randn(8), torch.tensor([0.0, 1.0] * 4)
    alpha = torch.tensor(0.2)
    torch.manual_seed(5)
    independent = ppo.critic_targets(critics, actor, next_obs, rewards, terms, 0.9, alpha, min_target=False)
    torch.manual_seed(5)
    minimum = ppo.critic_targets(critics, actor, next_obs, rewards, terms, 0.9, alpha, min_target=True)
    torch.manual_seed(5)
    with torch.no_grad():
        u, logp = actor.sample(next_obs)
        q = critics(next_obs, actor.squash(u))
    expected = rewards + 0.9 * (1 - terms) * (q - alpha * logp)
    torch.testing.assert_close(independent, expected)
    torch.testing.assert_close(minimum, rewards + 0.9 * (1 - terms) * (q.min(0).values - alpha * logp).expand(2, 8))
    assert not torch.allclose(independent[0], independent[1])  # two critics, two targets
    assert torch.equal(independent[:, 1::2], rewards[1::2].expand(2, 4))  # terminations do not bootstrap


def reference_critic_pass(agent, buffer, minibatches, alpha, gamma):
    """The critic pass before issue 26: per minibatch, five gathers, then the loss."""
    losses = []
    for idx in minibatches:
        obs_b, act_b, rew_b, next_obs_b, term_b = buffer.get(idx)
        with torch.no_grad():
            u, logp = agent.actor.sample(next_obs_b)
            targets = rew_b + gamma * (1.0 - term_b) * (agent.critics(next_obs_b, agent.actor.squash(u)) - alpha * logp)
        loss = torch.nn.functional.mse_loss(agent.critics(obs_b, act_b), targets, reduction="none").mean(1).sum()
        agent.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        agent.critic_optimizer.step()
        losses.append(loss.detach())
    return losses, [p.grad.clone() for p in agent.critics.parameters()]


def has_cpp_compiler() -> bool:
    from torch._inductor import cpp_builder

    try:
        return bool(cpp_builder.get_cpp_compiler())
    except Exception:
        return False


needs_cpp = pytest.mark.skipif(not has_cpp_compiler(), reason="--compile on CPU needs a C++ compiler (g++)")


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=needs_cpp)], ids=["eager", "compile"])
def test_the_critic_pass_matches_its_reference(compiled):
    """The networks compute tanh as 2 sigmoid(2x) - 1 with the bias inside the matmul; --compile fuses the loss and
    its backward. Each must match the step-by-step pass on torch's
    tanh to float tolerance, in each step's loss, the last gradients, the parameters and Adam's state after 5 steps."""
    args = ppo.Args(hidden_size=32, minibatch_size=16, buffer_size=400)
    obs_dim, act_dim = 5, 3
    agents, buffers = [], []
    for variant in (args, replace(args, compile=compiled)):
        torch.manual_seed(0)
        agents.append(ppo.build(variant, obs_dim, box([-1] * act_dim, [1] * act_dim), "cpu"))
        buffers.append(ppo.ReplayBuffer(400, obs_dim, act_dim, "cpu"))
        torch.manual_seed(1)
        buffers[-1].add(torch.randn(400, obs_dim), torch.rand(400, act_dim) * 2 - 1, torch.randn(400),
                        torch.randn(400, obs_dim), (torch.rand(400) < 0.1).float())  # fmt: skip
    assert (agents[1].critic_loss is ppo.critic_loss) is not compiled
    for net in (agents[0].actor.net, agents[0].critics.net):  # the reference's layers: torch's tanh, matmul + bias
        for i, layer in enumerate(net):
            if isinstance(layer, ppo.Tanh):
                net[i] = torch.nn.Tanh()
            elif isinstance(layer, ppo.BatchedLinear):
                layer.forward = lambda x, layer=layer: torch.matmul(x, layer.weight) + layer.bias
    minibatches = ppo.critic_minibatches(400, 16, 5, "cpu")[:5]
    alpha = torch.tensor(0.3)
    torch.manual_seed(2)
    ref_losses, ref_grads = reference_critic_pass(agents[0], buffers[0], minibatches, alpha, args.gamma)
    torch.manual_seed(2)
    losses, critic_loss = [], agents[1].critic_loss

    def recorded(*a):
        out = critic_loss(*a)
        losses.append(out[0].detach())
        return out

    agents[1].critic_loss = recorded
    ppo.critic_pass(agents[1], buffers[1], minibatches, alpha, args)
    torch.testing.assert_close(torch.stack(losses), torch.stack(ref_losses))
    torch.testing.assert_close([p.grad for p in agents[1].critics.parameters()], ref_grads)
    torch.testing.assert_close(list(agents[1].critics.parameters()), list(agents[0].critics.parameters()))
    adam = [agent.critic_optimizer.state_dict()["state"] for agent in agents]
    torch.testing.assert_close(adam[1], adam[0])
    assert len(adam[0]) == len(list(agents[0].critics.parameters())) and float(adam[0][0]["step"]) == 5


def test_the_plain_gather_gives_what_one_gather_per_pass_gave():
    """critic_pass gathers each minibatch of B as it goes; until issue 34 it gathered the whole pass at once, a speed
    device that bought nothing (docs/results.md#ppo-speed-devices). The plain code must give that version's pass to
    float tolerance: the same losses and the same parameters after 5 steps."""

    def one_gather_per_pass(agent, buffer, minibatches, alpha, args):  # the device, as it was
        batch = buffer.get(minibatches)
        for k in range(len(minibatches)):
            minibatch = tuple(field[k] for field in batch)
            qf_loss, _ = agent.critic_loss(agent.critics, agent.actor, minibatch, args.gamma, alpha, args.min_target)
            agent.critic_optimizer.zero_grad(set_to_none=True)
            qf_loss.backward()
            agent.critic_optimizer.step()
        return qf_loss

    args = ppo.Args(hidden_size=32, minibatch_size=16, buffer_size=400)
    agents, buffer = [], ppo.ReplayBuffer(400, 5, 3, "cpu")
    torch.manual_seed(1)
    buffer.add(torch.randn(400, 5), torch.rand(400, 3) * 2 - 1, torch.randn(400), torch.randn(400, 5),
               (torch.rand(400) < 0.1).float())  # fmt: skip
    for _ in range(2):
        torch.manual_seed(0)
        agents.append(ppo.build(args, 5, box([-1] * 3, [1] * 3), "cpu"))
    minibatches, alpha = ppo.critic_minibatches(400, 16, 5, "cpu")[:5], torch.tensor(0.3)
    initial = agents[0].critics.net[0].weight.detach().clone()
    torch.manual_seed(2)
    plain_loss, _ = ppo.critic_pass(agents[0], buffer, minibatches, alpha, args)
    torch.manual_seed(2)
    device_loss = one_gather_per_pass(agents[1], buffer, minibatches, alpha, args)
    torch.testing.assert_close(plain_loss, device_loss)
    torch.testing.assert_close(list(agents[0].critics.parameters()), list(agents[1].critics.parameters()))
    assert not torch.equal(agents[0].critics.net[0].weight, initial)  # the pass did train


@needs_cpp
def test_compile_gives_the_eager_soft_values():
    """The compiled soft value draws torch's own actions (fallback_random): the same values as eager to float
    tolerance, over a rollout's [T, N] states in two chunks of 6 (one graph) and over the 2-D batch of states where
    the rollout is cut (a second)."""
    agent = ppo.build(ppo.Args(hidden_size=32, compile=True), 5, box([-1] * 3, [1] * 3), "cpu")
    assert agent.soft_value is not ppo.soft_value
    alpha = torch.tensor(0.3)
    for obs in (torch.randn(12, 2, 5), torch.randn(3, 5)):
        values = []
        for value_fn in (ppo.soft_value, agent.soft_value):
            torch.manual_seed(1)
            with torch.no_grad():
                values.append(ppo.soft_values(agent.critics, agent.actor, obs, alpha, 10, chunk=6, value_fn=value_fn))
        assert values[0].shape == obs.shape[:-1]
        torch.testing.assert_close(values[1], values[0])


def test_compile_without_a_cpp_compiler_warns_once_and_runs_eager(monkeypatch, capsys):
    from torch._inductor import config

    monkeypatch.setattr(config.cpp, "cxx", ("no-such-compiler++",))
    agent = ppo.build(ppo.Args(hidden_size=8, compile=True), 5, box([-1] * 3, [1] * 3), "cpu")
    assert agent.critic_loss is ppo.critic_loss and agent.soft_value is ppo.soft_value
    err = capsys.readouterr().err
    assert err.startswith("warning: --compile runs eager: ") and "no-such-compiler++" in err and err.count("\n") == 1


def test_explained_variance_on_a_hand_made_batch():
    target = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert ppo.explained_variance(target, target) == 1.0
    assert ppo.explained_variance(torch.full((4,), 2.5), target) == pytest.approx(0.0)  # the mean explains nothing
    # residuals [1, -1, 1, -1] (var 4/3) against Var(target) = 5/3
    assert ppo.explained_variance(target - torch.tensor([1.0, -1.0, 1.0, -1.0]), target) == pytest.approx(1 - 4 / 5)
    assert math.isnan(ppo.explained_variance(target, torch.ones(4)))


def test_critic_minibatches_have_a_floor_drawn_with_replacement():
    torch.manual_seed(0)
    small = ppo.critic_minibatches(5000, 250, 100, "cpu")
    assert small.shape == (100, 250) and 0 <= small.min() and small.max() < 5000
    assert 4900 < len(small.unique()) < 5000  # with replacement: 25000 draws from 5000 leave e^-5 = 0.7% unseen
    large = ppo.critic_minibatches(50_100, 250, 100, "cpu")
    assert large.shape == (200, 250) and len(large.unique()) == 50_000  # one shuffled pass, the remainder dropped
    assert ppo.critic_minibatches(5000, 250, 0, "cpu").shape == (20, 250)  # --min-critic-minibatches 0: no floor


@pytest.mark.parametrize(
    "flags, per_update",
    [([], [6, 8, 8]), (["--no-off-policy-critic"], [6, 6, 6]), (["--min-critic-minibatches", "0"], [4, 8, 8])],
)
def test_critic_steps_per_epoch_follow_the_floor(in_tmp, monkeypatch, flags, per_update):
    """TINY: rollouts of 200, minibatches of 50, B of 400, 2 epochs; a floor of 6 minibatches beats 200 // 50 = 4."""
    calls, critic_targets = [], ppo.critic_targets
    monkeypatch.setattr(ppo, "critic_targets", lambda *a: calls.append(1) or critic_targets(*a))
    out = run("--total-timesteps", "600", "--min-critic-minibatches", "6", *flags)
    logged = [v for _, v in read_scalars(out.run_dir)["charts/critic_minibatches"]]
    assert logged == per_update
    assert len(calls) == 2 * sum(per_update)  # one target computation per critic minibatch


@pytest.mark.parametrize("entropy_per_dim, alpha_moves", [(-0.3, "down"), (-0.8, "up")])
def test_temperature_is_tuned_towards_minus_half_a_nat_per_action_dim(
    in_tmp, monkeypatch, entropy_per_dim, alpha_moves
):
    """An actor whose entropy is pinned at entropy_per_dim nats of tanh(u) per dimension: alpha must fall above the
    default target -0.5 * action_dim and rise below it (a target of -1.0 per dim would make both fall)."""
    init = ppo.Actor.__init__

    def pinned(self, *a, **kw):
        init(self, *a, **kw)
        last, act_dim = self.net[-1], self.action_scale.numel()
        with torch.no_grad():  # mean 0 and a small std: tanh(u) ~ u, entropy ~ 0.5 log(2 pi e) + log std per dim
            last.weight.zero_()
            last.bias[..., act_dim:] = entropy_per_dim - 0.5 * math.log(2 * math.pi * math.e)

    monkeypatch.setattr(ppo.Actor, "__init__", pinned)
    out = run("--total-timesteps", "200", "--learning-rate", "1e-5")
    entropy = read_scalars(out.run_dir)["losses/entropy"][0][1]
    assert entropy == pytest.approx(3 * entropy_per_dim, abs=0.15)  # Hopper: 3 action dims
    assert (out.agent.log_alpha.item() < 0) == (alpha_moves == "down")


def test_explained_variance_is_logged_and_rises_as_the_critics_fit(in_tmp):
    out = ppo.main(
        (
            "--env-id InvertedPendulum-v5 --num-steps 1000 --minibatch-size 100 --buffer-size 10000 "
            "--total-timesteps 5000 --eval-every 5000 --eval-episodes 1 --no-progress-bar "
            "--no-cuda"
        ).split()
    )
    ev = [v for _, v in read_scalars(out.run_dir)["losses/explained_variance"]]
    assert len(ev) == 5 and all(v <= 1.0 for v in ev)
    # seeds 1-4 of this run: max(ev[2:]) 0.39-0.71 and ev[0] -0.72-0.17 (before issue 26 reordered the draws:
    # 0.30-0.56 and -0.31-0.19); the critics of the first update explain next to nothing
    assert max(ev[2:]) > 0.3 and max(ev[2:]) > ev[0] + 0.2


def test_replay_buffer_is_fifo():
    buffer = ppo.ReplayBuffer(5, 1, 1, "cpu")
    for start in (0, 3, 6):
        x = torch.arange(start, start + 3, dtype=torch.float32)
        buffer.add(x[:, None], x[:, None], x, x[:, None], x)
    assert len(buffer) == 5
    assert sorted(buffer.rewards.tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]  # the oldest four were overwritten


# ---------------------------------------------------------------- 4-5. every ablation, on MuJoCo and DM-Control
ABLATIONS = {
    "default": [],
    "unbounded": ["--no-bounded-actions"],
    "on-policy-critic": ["--no-off-policy-critic"],
    "min-target": ["--min-target"],
    "no-layer-norm": ["--no-layer-norm"],
    "small-buffer": ["--buffer-size", "200"],
    "no-gae": ["--gae-lambda", "0"],
    "single-critic": ["--num-critics", "1"],
    "no-entropy": ["--no-entropy"],
    "two-envs": ["--num-envs", "2"],
}


@pytest.mark.parametrize("env_id", ["Hopper-v5", "dm_control/dog-stand-v0"])
@pytest.mark.parametrize("name", ABLATIONS)
def test_every_ablation_runs_and_logs(in_tmp, monkeypatch, env_id, name):
    seen = {"lam": set(), "min_target": set(), "num_envs": set()}  # what train() hands the functions
    soft_gae, critic_targets, make_vector_env = ppo.soft_gae, ppo.critic_targets, ppo.make_vector_env
    monkeypatch.setattr(ppo, "soft_gae", lambda *a: seen["lam"].add(a[-1]) or soft_gae(*a))
    monkeypatch.setattr(ppo, "critic_targets", lambda *a: seen["min_target"].add(a[-1]) or critic_targets(*a))
    monkeypatch.setattr(ppo, "make_vector_env", lambda *a: seen["num_envs"].add(a[-1]) or make_vector_env(*a))
    out = run("--env-id", env_id, "--total-timesteps", "600", *ABLATIONS[name])
    # lam 1.0: the soft return of losses/explained_variance
    assert seen == {
        "lam": {0.0 if name == "no-gae" else 0.5, 1.0},
        "min_target": {name == "min-target"},
        "num_envs": {2 if name == "two-envs" else 1},
    }
    scalars = read_scalars(out.run_dir)
    assert LOSS_KEYS <= set(scalars)
    assert [s for s, _ in scalars["losses/qf_loss"]] == [200, 400, 600]
    assert all(math.isfinite(v) for tag in LOSS_KEYS for _, v in scalars[tag])
    alphas = [v for _, v in scalars["losses/alpha"]]
    # run.timed() sums each phase over the update's epochs: the per-step time is the phase's over its steps
    (critic_s, minibatches, step_ms) = (
        scalars[k][-1][1] for k in ("time/critic_s", "charts/critic_minibatches", "time/critic_step_ms")
    )
    assert step_ms == pytest.approx(1000 * critic_s / (2 * minibatches), rel=1e-4) and critic_s > 0
    # the flag changes what it names
    ln_layers = [
        m for m in [*out.agent.actor.modules(), *out.agent.critics.modules()] if isinstance(m, ppo.BatchedLayerNorm)
    ]
    assert len(ln_layers) == (0 if name == "no-layer-norm" else 4)
    assert out.agent.actor.bounded == (name != "unbounded")
    assert out.agent.critics.net[0].weight.shape[0] == (1 if name == "single-critic" else 2)
    assert len(out.buffer) == {"on-policy-critic": 200, "small-buffer": 200}.get(name, 400)
    if name == "no-entropy":
        assert alphas == [0.0, 0.0, 0.0]
    else:
        assert alphas[0] != 1.0 and len(set(alphas)) == 3  # tuned once per actor minibatch, from 1.0
    if env_id == "Hopper-v5":
        steps = [step for step, _ in scalars["charts/episodic_return"]]  # random Hopper falls within dozens of steps
        assert len(steps) > 5 and steps == sorted(steps) and 0 < steps[0] and steps[-1] <= 600


def test_on_policy_critic_buffer_is_exactly_the_last_rollout(in_tmp):
    out = run("--no-off-policy-critic", "--total-timesteps", "600", "--buffer-size", "1000")
    assert len(out.buffer) == 200
    out = run("--total-timesteps", "600", "--buffer-size", "1000")
    assert len(out.buffer) == 600


def test_unbounded_actor_is_a_plain_gaussian_clipped_only_into_the_env():
    space = box([-2, -2], [2, 2])
    actor = ppo.Actor(3, space, 16, layer_norm=True, bounded=False)
    mean, log_std, u = torch.zeros(4, 2), torch.zeros(4, 2), torch.tensor([[3.0, -0.5]] * 4)
    expected = Normal(mean, log_std.exp()).log_prob(u).sum(-1)  # the density of x = u, in the policy's units
    torch.testing.assert_close(actor.log_prob(mean, log_std, u), expected)
    assert torch.equal(actor.squash(u), u)
    assert actor.env_action(u)[0].tolist() == [2.0, -1.0]  # 2*3 clipped to the bound, 2*(-0.5) kept


def test_out_of_bounds_figures_on_a_hand_made_batch():
    """Fig. 2b's two figures, in the Box's normalised units: 3 of 8 components lie outside [-1, 1], by 0.5, 2 and
    0.25, so the share is 3/8 and the mean distance over all 8 components (2.75 / 8)."""
    x = torch.tensor([[1.5, -0.2, 0.0, -3.0], [1.0, -1.0, 0.99, 1.25]])
    fraction, error = ppo.out_of_bounds(x)
    assert fraction == 3 / 8 and error == pytest.approx(2.75 / 8)
    assert ppo.out_of_bounds(torch.tanh(torch.tensor([[20.0, -20.0, 3.0]]))) == (0.0, 0.0)  # tanh(20) rounds to 1


def test_out_of_bounds_figures_are_logged_zero_for_the_tanh_actor_and_from_u_for_the_unbounded_one(in_tmp):
    """PPO+ logs them in both actors: the tanh actor's actions never leave the Box (0 and 0); the unbounded actor's
    rollout samples u are the policy actions and some leave it (its std starts at 1 with log-std 0's head)."""
    bounded = read_scalars(run().run_dir)
    assert [v for _, v in bounded["charts/out_of_bounds_fraction"]] == [0.0, 0.0]
    assert [v for _, v in bounded["charts/out_of_bounds_error"]] == [0.0, 0.0]
    unbounded = read_scalars(run("--no-bounded-actions").run_dir)
    fractions = [v for _, v in unbounded["charts/out_of_bounds_fraction"]]
    errors = [v for _, v in unbounded["charts/out_of_bounds_error"]]
    assert all(0.1 < f < 0.6 for f in fractions) and all(0.0 < e < 1.0 for e in errors), (fractions, errors)


def test_fixed_alpha_stays_fixed(in_tmp):
    out = run("--alpha", "0.2")
    assert [round(v, 6) for _, v in read_scalars(out.run_dir)["losses/alpha"]] == [0.2, 0.2]


@pytest.mark.parametrize("flags, kind", [([], "tuned"), (["--alpha", "0.2"], "fixed"), (["--no-entropy"], "zero")])
def test_the_checkpoint_stores_the_log_alpha_the_run_used(in_tmp, flags, kind):
    """Tuned, fixed or zero: the saved log alpha is the one in effect (-inf for --no-entropy, never 0 = alpha 1), and
    only the tuned kind has a temperature optimiser."""
    out = run("--save-model", *flags)
    saved = torch.load(f"{out.run_dir}/ppo_plus_continuous.cleanrl_model", weights_only=False)["log_alpha"]
    last_logged = read_scalars(out.run_dir)["losses/alpha"][-1][1]
    assert saved.exp().item() == pytest.approx(last_logged, rel=1e-6, abs=0)
    assert out.agent.log_alpha.requires_grad == (kind == "tuned")
    expected = {"tuned": lambda v: 0 < v < 1, "fixed": lambda v: v == pytest.approx(0.2), "zero": lambda v: v == 0}
    assert expected[kind](saved.exp().item()), saved
    assert (saved.item() == -math.inf) == (kind == "zero")


# ---------------------------------------------------------------- 6. learning
@pytest.mark.parametrize("sign", [1, -1], ids=["learns", "sign_flipped_surrogate_does_not"])
def test_learns_inverted_pendulum(in_tmp, monkeypatch, sign):
    """Seeded short run: the deterministic policy must balance for 500+ steps (random policy: ~5 steps). Its negative
    control (sign -1) is the same run with ppo_policy_loss given -advantages, so that every actor step descends the
    clipped surrogate: it must stay far below, which shows that 500 tells learning from not learning. Sign +1 goes
    through the same wrapper, bit for bit the unpatched run."""
    scale_advantages(monkeypatch, ppo, "ppo_policy_loss", sign)
    out = ppo.main(
        (
            "--env-id InvertedPendulum-v5 --num-steps 1000 --minibatch-size 100 --buffer-size 10000 "
            "--total-timesteps 12000 --eval-every 2000 --eval-episodes 5 --no-progress-bar "
            "--no-cuda"
        ).split()
    )
    best = max(ret for _, ret in out.eval_history)
    # seen, evals at 2k ... 12k: sign +1: 44.4, 76.4, 1000, 1000, 280.2, 1000; sign -1: 2.0, 37.6, 60.0, 64.8, 68.4,
    # 68.6. The flipped run does not stay at 2: descending the soft advantage also descends its entropy term, so the
    # entropy collapses (-26.7 nats at 12k, alpha rising 1.0 -> 1.6) and the near-deterministic policy drifts to
    # ~70-step episodes, the range of the learning run's first evals. 200 is ~3x its best and 2.5x below 500.
    if sign > 0:
        assert best >= 500, out.eval_history
    else:
        assert best < 200, out.eval_history


# ---------------------------------------------------------------- 7. determinism
def test_same_seed_gives_identical_metrics(tmp_path, monkeypatch):
    assert_same_seed_gives_identical_metrics(run, tmp_path, monkeypatch, "--seed", "3", "--total-timesteps", "600")


# ---------------------------------------------------------------- 8. bad input
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env-id", "NoSuchEnv-v0"], "cannot make --env-id"),
        (["--env-id", "CartPole-v1"], "Discrete action space"),
        (["--buffer-size", "0"], "--buffer-size 0 must hold at least one rollout"),
        (["--num-steps", "5001"], "not divisible into minibatches"),
        (["--min-target", "--num-critics", "1"], "--min-target needs"),
        (["--num-steps", "0"], "--num-envs and --num-steps must be positive"),
        (["--eval-checkpoint", "README.md"], "cannot load --eval-checkpoint 'README.md'"),
    ],
)
def test_bad_input_gives_one_clear_error_line(flags, message):
    assert_one_error_line("ppo_plus_continuous.py", [*flags, "--total-timesteps", "10000"], message)


# ---------------------------------------------------------------- 9. save, reload, evaluate
def test_saved_model_reproduces_the_deterministic_eval_return(in_tmp):
    out = run("--save-model", "--eval-episodes", "3", "--seed", "7")
    path = f"{out.run_dir}/ppo_plus_continuous.cleanrl_model"
    reloaded = ppo.main(["--eval-checkpoint", path, "--eval-episodes", "3", "--seed", "7", "--no-cuda"])
    assert reloaded.eval_returns == out.eval_returns
    assert torch.load(path, weights_only=False)["eval_return"] == pytest.approx(np.mean(out.eval_returns))


# ---------------------------------------------------------------- video and wandb
def test_capture_video_writes_one_mp4_per_evaluation(in_tmp):
    assert_one_video_per_evaluation(run, in_tmp)


def test_track_writes_an_offline_wandb_run_with_the_scalars(in_tmp):
    assert_wandb_logs_the_tensorboard_scalars(run, in_tmp)
