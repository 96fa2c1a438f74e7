"""Tests of sac_continuous.py: the math (tanh log-prob, clipped double-Q targets, Polyak), the batched twin
critic and the fast update against a plain CleanRL-shaped one, the data path (no reset transitions, truncation
bootstraps), delayed policy updates, runs on MuJoCo and DM-Control, learning, determinism, bad input, save/load,
and what SAC's checkpoints hold of their own (the shared resume tests: test_checkpoint.py). Numbers in comments say
why a threshold is where it is."""

import math
import shutil
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    ROOT,
    assert_one_error_line,
    assert_one_video_per_evaluation,
    assert_same_seed_gives_identical_metrics,
    assert_wandb_logs_the_tensorboard_scalars,
    count_real_env_steps,
    read_scalars,
)
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

import sac_continuous as sac

sys.path.insert(0, str(ROOT / "benchmarks"))
import sac_speed  # noqa: E402  (the plain CleanRL-shaped update the benchmark times)

TINY = (
    "--total-timesteps 300 --learning-starts 100 --batch-size 32 --hidden-size 32 "
    "--eval-every 200 --eval-episodes 1 --log-every 50 --no-progress-bar --no-cuda"
).split()
LOSS_KEYS = {
    "losses/qf1_values",
    "losses/qf2_values",
    "losses/qf1_loss",
    "losses/qf2_loss",
    "losses/qf_loss",
    "losses/actor_loss",
    "losses/alpha",
    "losses/alpha_loss",
    "charts/SPS",
    "charts/SPS_after_warmup",
    "eval/episodic_return",
    "eval/episodic_return_std",
}


def run(*flags):
    return sac.main([*TINY, *flags])


def box(low, high):
    return gym.spaces.Box(np.array(low, np.float32), np.array(high, np.float32))


def plain_and_fast(obs_dim=5, act_dim=2, hidden=32, seed=0):
    """A plain CleanRL-shaped learner and the script's learner holding the same weights."""
    args = sac.Args(hidden_size=hidden)
    space = box([-2.0] * act_dim, [2.0] * act_dim)
    torch.manual_seed(seed)
    plain = sac_speed.plain_learner(obs_dim, space, args)
    fast = sac.build(args, obs_dim, space, torch.device("cpu"))
    sac_speed.copy_plain_into(plain, fast)
    return plain, fast, args


def random_batch(n=64, obs_dim=5, act_dim=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, obs_dim, generator=g),
        4 * torch.rand(n, act_dim, generator=g) - 2,
        torch.randn(n, generator=g),
        torch.randn(n, obs_dim, generator=g),
        (torch.rand(n, generator=g) < 0.3).float(),
    )


# ---------------------------------------------------------------- 1. log-prob
def test_log_prob_is_finite_for_any_u_and_matches_float64():
    u = torch.linspace(-50, 50, 20001).unsqueeze(-1)
    mean, log_std = u + 1.2 * torch.sin(3 * u), torch.full_like(u, -0.2)
    logp = sac.env_action_log_prob(mean, log_std, u, torch.ones(1))
    assert torch.isfinite(logp).all()
    # float64 reference through log(1 - tanh(u)^2) = -2 log cosh(u), accurate on all of [-50, 50]
    u64 = u.double()
    reference = (Normal(mean.double(), log_std.double().exp()).log_prob(u64) + 2 * torch.log(torch.cosh(u64))).sum(-1)
    assert (logp.double() - reference).abs().max() < 1e-4
    # CleanRL's log(1 - a^2 + 1e-6) saturates at log(1e-6) = -13.8 where the true term is -2 log cosh(50) = -98.6
    cleanrl = (Normal(mean, log_std.exp()).log_prob(u) - torch.log(1 - torch.tanh(u) ** 2 + 1e-6)).sum(-1)
    assert (cleanrl.double() - reference).abs().max() > 50


def test_log_prob_equals_torch_tanh_transformed_normal_with_rescaling():
    torch.manual_seed(0)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 1.0])
    scale, bias = (high - low) / 2, (high + low) / 2
    mean, log_std = torch.randn(500, 2), torch.rand(500, 2) - 1.0
    u = torch.rand(500, 2) * 4 - 2  # |u| < 2, where the reference's atanh is exact to float64
    ours = sac.env_action_log_prob(mean, log_std, u, scale)
    dist = TransformedDistribution(
        Normal(mean.double(), log_std.double().exp()), [TanhTransform(), AffineTransform(bias.double(), scale.double())]
    )
    reference = dist.log_prob(bias + scale * torch.tanh(u.double())).sum(-1)
    assert torch.allclose(ours.double(), reference, atol=1e-5)


def test_actor_samples_inside_the_bounds_with_clamped_log_std_and_tanh_mean_eval_action():
    torch.manual_seed(0)
    actor = sac.Actor(3, box([-2, 0], [2, 1]), 16)
    with torch.no_grad():
        actor.fc_logstd.bias.fill_(100.0)  # saturates the tanh log-std squash at LOG_STD_MAX
        obs = 10 * torch.randn(1000, 3)
        u, logp = actor.sample(obs)
        actions = actor.env_action(actor.squash(u))
        mean, log_std = actor(obs)
    assert torch.isfinite(logp).all()
    assert torch.allclose(log_std, torch.full_like(log_std, float(sac.LOG_STD_MAX)))
    assert (actions[:, 0].abs() <= 2).all() and ((actions[:, 1] >= 0) & (actions[:, 1] <= 1)).all()
    expected = torch.tensor([0.0, 0.5]) + torch.tensor([2.0, 0.5]) * torch.tanh(mean)
    torch.testing.assert_close(actor.deterministic(obs), expected)


# ---------------------------------------------------------------- 2. no bogus transitions
def test_buffer_holds_only_real_transitions_and_truncations_keep_the_final_observation(record_env_steps):
    steps = record_env_steps(sac)
    envs = sac.make_vector_env("InvertedPendulum-v5", 2)
    envs.action_space.seed(0)
    torch.manual_seed(0)
    actor = sac.Actor(4, envs.single_action_space, 16)
    buffer = sac.ReplayBuffer(10_000, 4, 1, "cpu")
    obs, _ = envs.reset(seed=0)
    episodes = []
    for t in range(300):  # random actions first, then the policy's, as in training
        if t < 150:
            actions = envs.action_space.sample()
        else:
            with torch.inference_mode():
                actions = actor.env_action(actor.squash(actor.sample(torch.as_tensor(obs))[0])).numpy()
        obs, done = sac.env_step(envs, buffer, obs, actions)
        episodes += done

    assert len(buffer) == 600
    truncations, terminations = count_real_env_steps(steps, *(field[: len(buffer)] for field in buffer.fields()))
    assert len(episodes) == truncations + terminations and all(length <= 6 for _, length, _ in episodes)


def test_replay_buffer_is_fifo_and_samples_only_filled_rows():
    buffer = sac.ReplayBuffer(5, 1, 1, "cpu")
    for start in (0, 3, 6):
        x = np.arange(start, start + 3, dtype=np.float32)
        buffer.add(x[:, None], x[:, None], x, x[:, None], x)
    assert len(buffer) == 5
    assert sorted(buffer.rewards.tolist()) == [4.0, 5.0, 6.0, 7.0, 8.0]  # the oldest four were overwritten
    small = sac.ReplayBuffer(100, 1, 1, "cpu")
    small.add(np.ones((3, 1)), np.ones((3, 1)), np.full(3, 7.0), np.ones((3, 1)), np.zeros(3))
    torch.manual_seed(0)
    assert small.sample(50)[2].tolist() == [7.0] * 50  # never a row that was not written


# ---------------------------------------------------------------- 3. targets and Polyak
def test_targets_take_the_min_of_the_target_critics_bootstrap_truncations_and_not_terminations():
    _, fast, _ = plain_and_fast()
    with torch.no_grad():
        fast.target_critics.net[-1].weight[1].mul_(3.0)  # make the two target critics disagree
    final_obs, reset_obs = torch.randn(1, 5), torch.randn(1, 5)
    # rows: truncated (s' = the true final observation, terminated = 0), terminated, and the same
    # truncated step had s' wrongly been the reset observation
    next_obs = torch.cat([final_obs, final_obs, reset_obs])
    rewards, terminations, alpha = torch.tensor([1.0, 1.0, 1.0]), torch.tensor([0.0, 1.0, 0.0]), torch.tensor(0.3)
    torch.manual_seed(3)
    y = sac.soft_q_targets(fast.target_critics, fast.actor, next_obs, rewards, terminations, 0.9, alpha)
    torch.manual_seed(3)
    with torch.no_grad():
        u, logp = fast.actor.sample(next_obs)
        next_actions = fast.actor.env_action(fast.actor.squash(u))
        q = fast.target_critics(next_obs, next_actions)
        q_online = fast.critics(next_obs, next_actions)
    assert not torch.allclose(q[0], q[1]) and not torch.allclose(q, q_online)
    expected = 1.0 + 0.9 * (torch.minimum(q[0], q[1]) - alpha * logp)
    torch.testing.assert_close(y[[0, 2]], expected[[0, 2]])
    assert y[1].item() == 1.0  # termination: the reward alone
    assert abs(y[0] - y[2]) > 1e-3  # bootstrapping from the reset observation would give another target


def test_polyak_update_moves_every_target_tensor_by_tau():
    _, fast, _ = plain_and_fast()
    with torch.no_grad():
        for p in fast.critics.parameters():
            p.add_(torch.randn_like(p))
    online = [p.clone() for p in fast.critics.parameters()]
    before = [p.clone() for p in fast.target_critics.parameters()]
    sac.polyak_update(fast.critics, fast.target_critics, 0.005)
    for new, old, theta, now in zip(fast.target_critics.parameters(), before, online, fast.critics.parameters()):
        torch.testing.assert_close(new, 0.005 * theta + 0.995 * old)
        assert torch.equal(now, theta)  # the online critics are left alone
    assert not any(p.requires_grad for p in fast.target_critics.parameters())


# ---------------------------------------------------------------- 4. the batched twin critic and the fast update
def test_twin_critic_computes_exactly_two_separate_critics_values_and_gradients():
    plain, fast, _ = plain_and_fast()
    obs, actions = torch.randn(64, 5), torch.randn(64, 2)
    separate = [net(torch.cat([obs, actions], 1)).view(-1) for net in (plain.qf1, plain.qf2)]
    twin = fast.critics(obs, actions)
    assert twin.shape == (2, 64)
    torch.testing.assert_close(twin, torch.stack(separate), rtol=1e-6, atol=1e-6)
    (separate[0] ** 2 + separate[1] * 3).sum().backward()
    (twin[0] ** 2 + twin[1] * 3).sum().backward()
    for k, net in enumerate((plain.qf1, plain.qf2)):
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        for layer, lin in enumerate(linears):
            torch.testing.assert_close(
                fast.critics.net[2 * layer].weight.grad[k], lin.weight.grad.T, rtol=1e-5, atol=1e-6
            )
            torch.testing.assert_close(fast.critics.net[2 * layer].bias.grad[k, 0], lin.bias.grad, rtol=1e-5, atol=1e-6)


def test_twin_critic_loads_the_layout_before_batched_layers():
    """Checkpoints and saved models written before issue 34 name the twin critic's layers weights.i and biases.i:
    they load into the BatchedLinear layers unchanged, and the critic computes what it computed."""
    torch.manual_seed(0)
    critics = sac.Critics(5, 2, 16)
    old = {f"{kind}.{i}": getattr(critics.net[2 * i], field).detach().clone()
           for i in range(3) for kind, field in (("weights", "weight"), ("biases", "bias"))}  # fmt: skip
    torch.manual_seed(1)
    loaded = sac.Critics(5, 2, 16)
    loaded.load_state_dict(old)
    obs, actions = torch.randn(8, 5), torch.randn(8, 2)
    assert torch.equal(loaded(obs, actions), critics(obs, actions))
    assert sorted(loaded.state_dict()) == sorted(f"net.{2 * i}.{f}" for i in range(3) for f in ("weight", "bias"))


def test_fast_update_gives_the_same_weights_as_the_plain_cleanrl_update():
    """Batched critic, fused Adam, foreach Polyak, no critic grads in the actor step: the same update."""
    plain, fast, args = plain_and_fast()
    names = ("actor", "critics", "target_critics")
    initial = {name: [p.clone() for p in getattr(fast, name).parameters()] for name in names}
    for step in range(6):
        batch = random_batch(seed=step)
        torch.manual_seed(100 + step)
        sac_speed.plain_update(plain, batch, step % 2 == 0, True, args)
        torch.manual_seed(100 + step)
        out = sac.update(fast, batch, step % 2 == 0, True, args)
    reference = sac.build(args, 5, box([-2.0] * 2, [2.0] * 2), torch.device("cpu"))
    sac_speed.copy_plain_into(plain, reference)
    for name, before in initial.items():
        ours, theirs = getattr(fast, name).parameters(), getattr(reference, name).parameters()
        for p, q, p0 in zip(ours, theirs, before):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)
        assert sum((p - p0).abs().max() for p, p0 in zip(getattr(fast, name).parameters(), before)) > 1e-4
    assert fast.log_alpha.item() == pytest.approx(plain.log_alpha.item(), abs=1e-6)
    assert fast.log_alpha.item() < 0 and fast.alpha.item() == pytest.approx(math.exp(fast.log_alpha.item()))
    assert set(out) == {"qf_a_values", "qf_losses"}  # the last step (odd) updated the critics only


@pytest.mark.parametrize("scale, alpha_moves", [(50.0, "down"), (-50.0, "up")])
def test_target_entropy_scale_sets_where_the_temperature_goes(scale, alpha_moves):
    """--target-entropy-scale s tunes alpha towards -s * action_dim: far below the policy's entropy alpha falls,
    far above it alpha rises (CleanRL's default s = 1.0 gives -2 nats here)."""
    args = sac.Args(hidden_size=32, target_entropy_scale=scale)
    torch.manual_seed(0)
    agent = sac.build(args, 5, box([-2.0] * 2, [2.0] * 2), torch.device("cpu"))
    assert agent.target_entropy == -scale * 2
    torch.manual_seed(1)
    sac.update(agent, random_batch(), True, True, args)
    assert (agent.log_alpha.item() < 0) == (alpha_moves == "down") and agent.log_alpha.item() != 0


def test_delayed_policy_updates_count_as_cleanrl(in_tmp):
    # updates at global steps 101..299 (199 critic steps);
    # at the 99 even ones (102..298), 2 actor and 2 alpha steps each
    out = run()

    def steps(opt):
        return next(iter(opt.state.values()))["step"].item()

    agent = out.agent
    counts = steps(agent.critic_optimizer), steps(agent.actor_optimizer), steps(agent.alpha_optimizer)
    assert counts == (199, 198, 198)
    out = run("--no-autotune", "--alpha", "0.1", "--policy-frequency", "3")
    assert steps(out.agent.actor_optimizer) == 66 * 3  # at 102, 105, ..., 297: 66 policy updates of 3 steps
    assert out.agent.alpha_optimizer is None and out.agent.alpha.item() == pytest.approx(0.1)


# ---------------------------------------------------------------- 5. runs on MuJoCo and DM-Control
@pytest.mark.parametrize("env_id", ["Hopper-v5", "dm_control/cartpole-swingup-v0", "dm_control/dog-stand-v0"])
def test_runs_and_logs_cleanrl_keys(in_tmp, env_id):
    out = run("--env-id", env_id, "--total-timesteps", "310")
    scalars = read_scalars(out.run_dir)
    assert LOSS_KEYS <= set(scalars)
    # every --log-every vector steps after warm-up, at the env steps taken so far (the update's step included)
    assert [s for s, _ in scalars["losses/qf_loss"]] == [151, 201, 251, 301]
    assert [s for s, _ in scalars["eval/episodic_return"]] == [200, 310]  # every --eval-every, and at the end
    assert all(math.isfinite(v) for tag in LOSS_KEYS for _, v in scalars[tag])
    assert len(out.buffer) == 310 and out.buffer.capacity == 310
    if env_id == "Hopper-v5":
        steps = [step for step, _ in scalars["charts/episodic_return"]]  # random Hopper falls within dozens of steps
        lengths = [int(length) for _, length in scalars["charts/episodic_length"]]
        assert len(steps) > 5 and steps[-1] <= 310
        assert steps == np.cumsum(lengths).tolist()  # an episode is logged at the count that includes its last step


def test_two_envs_take_one_update_per_vector_step(in_tmp):
    out = run("--num-envs", "2", "--total-timesteps", "400")
    assert len(out.buffer) == 400
    # vector steps 0..199 at global steps 0, 2, ..., 398; updates from global step 102: 149 of them
    assert next(iter(out.agent.critic_optimizer.state.values()))["step"].item() == 149


def test_evaluation_follows_the_ppo_plus_protocol(monkeypatch):
    seeds = []
    env = sac.make_env("Pendulum-v1")
    real_reset = env.reset
    monkeypatch.setattr(env, "reset", lambda seed=None, **kw: seeds.append(seed) or real_reset(seed=seed, **kw))
    torch.manual_seed(0)
    actor = sac.Actor(3, env.action_space, 16)
    returns = sac.evaluate(actor, env, 3, seed=5)
    assert seeds == [10_005, 10_006, 10_007] and sac.EVAL_SEED_OFFSET == 10_000
    assert returns == sac.evaluate(actor, env, 3, seed=5)  # deterministic: tanh(mean)
    assert len(set(returns)) == 3  # three different start states


# ---------------------------------------------------------------- 6. learning
LEARN = (
    "--env-id Pendulum-v1 --hidden-size 64 --batch-size 128 --learning-starts 500 "
    "--total-timesteps 4000 --eval-every 500 --eval-episodes 3 --no-progress-bar "
    "--no-cuda"
).split()


def test_learns_pendulum(in_tmp):
    """Seeded short run: the deterministic policy must swing up and hold (return >= -300). Checked by hand: this
    run's evaluations go -976 (500 steps) ... -1725 ... -175 (3000), -128, -127; with the actor loss sign-flipped
    they stay at -1108 from 1000 steps on."""
    out = sac.main(LEARN)
    assert max(ret for _, ret in out.eval_history) >= -300, out.eval_history


# ---------------------------------------------------------------- 7. determinism
def test_same_seed_gives_identical_metrics(tmp_path, monkeypatch):
    assert_same_seed_gives_identical_metrics(run, tmp_path, monkeypatch, "--seed", "3")


# ---------------------------------------------------------------- 8. bad input
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env-id", "NoSuchEnv-v0"], "cannot make --env-id"),
        (["--env-id", "CartPole-v1"], "Discrete action space"),
        (["--learning-starts", "20000"], "must exceed --learning-starts 20000"),
        (["--buffer-size", "100"], "--buffer-size 100 must hold one batch"),
        (["--tau", "0"], "--tau must lie in (0, 1]"),
        (["--num-envs", "4", "--total-timesteps", "104", "--learning-starts", "100"], "no update would run"),
        (["--eval-checkpoint", "README.md"], "cannot load --eval-checkpoint 'README.md'"),
        (["--checkpoint-every", "-1"], "--checkpoint-every must be non-negative"),
    ],
)
def test_bad_input_gives_one_clear_error_line(flags, message):
    assert_one_error_line("sac_continuous.py", ["--total-timesteps", "10000", *flags], message)


# ---------------------------------------------------------------- 9. save, reload, evaluate
def test_saved_model_reproduces_the_deterministic_eval_return(in_tmp):
    out = run("--save-model", "--eval-episodes", "3", "--seed", "7")
    path = f"{out.run_dir}/sac_continuous.cleanrl_model"
    reloaded = sac.main(["--eval-checkpoint", path, "--eval-episodes", "3", "--seed", "7", "--no-cuda"])
    assert reloaded.eval_returns == out.eval_returns
    ckpt = torch.load(path, weights_only=True)  # tensors and plain data only
    assert ckpt["eval_return"] == pytest.approx(np.mean(out.eval_returns)) and ckpt["global_step"] == 300
    agent, _ = sac.load_checkpoint(path, "cpu")
    for name in ("critics", "target_critics"):
        for p, q in zip(getattr(agent, name).parameters(), getattr(out.agent, name).parameters()):
            assert torch.equal(p, q)
    assert out.agent.log_alpha.item() != 0.0  # the temperature was tuned, and it comes back
    assert torch.equal(agent.log_alpha, out.agent.log_alpha) and torch.equal(agent.alpha, out.agent.alpha)


def test_a_fixed_alpha_checkpoint_has_no_log_alpha_and_reloads_its_alpha(in_tmp):
    out = run("--save-model", "--no-autotune", "--alpha", "0.1")
    path = f"{out.run_dir}/sac_continuous.cleanrl_model"
    assert "log_alpha" not in torch.load(path, weights_only=True) and out.agent.log_alpha is None
    agent, _ = sac.load_checkpoint(path, "cpu")
    assert agent.log_alpha is None and agent.alpha.item() == pytest.approx(0.1) and agent.alpha_optimizer is None


def test_missing_checkpoint_is_one_error_line():
    with pytest.raises(SystemExit, match="^error: cannot load --eval-checkpoint"):
        sac.main(["--eval-checkpoint", "/nonexistent/model.cleanrl_model", "--no-cuda"])


# ---------------------------------------------------------------- 10. checkpoints: what is SAC's own
def weights_only_round_trip(obj, tmp_path):
    torch.save(obj, tmp_path / "state.pt")
    return torch.load(tmp_path / "state.pt", weights_only=True)


def test_the_replay_buffer_state_holds_only_its_filled_rows_and_restores_them(tmp_path):
    buffer = sac.ReplayBuffer(100_000, 3, 2, "cpu")
    rows = np.arange(30, dtype=np.float32)
    buffer.add(np.stack([rows] * 3, 1), np.stack([rows] * 2, 1), rows, np.stack([-rows] * 3, 1), rows % 2)
    state = buffer.state_dict()
    assert state["obs"].shape == (30, 3)
    # clones: a slice alone would serialise all 100000 rows of its storage
    assert state["obs"].untyped_storage().nbytes() == 30 * 3 * 4
    assert weights_only_round_trip(state, tmp_path).keys() == state.keys()
    assert (tmp_path / "state.pt").stat().st_size < 10_000  # 100000 rows would be 4.4 MB

    wrapped = sac.ReplayBuffer(5, 1, 1, "cpu")  # 8 rows into 5 after a wrap-around: pos 3, all 5 rows filled
    for start in (0, 4):
        x = np.arange(start, start + 4, dtype=np.float32)
        wrapped.add(x[:, None], x[:, None], x, x[:, None], x)
    restored = sac.ReplayBuffer(5, 1, 1, "cpu")
    restored.load_state_dict(weights_only_round_trip(wrapped.state_dict(), tmp_path))
    assert (restored.pos, restored.size) == (wrapped.pos, wrapped.size) == (3, 5)
    for ours, theirs in zip(restored.fields(), wrapped.fields()):
        assert torch.equal(ours, theirs)
    restored.add(np.full((1, 1), 9.0), np.ones((1, 1)), np.full(1, 9.0), np.ones((1, 1)), np.zeros(1))
    assert restored.rewards[3].item() == 9.0  # the next row goes where the saved buffer's would have


@pytest.mark.parametrize("flags", [[], ["--no-autotune", "--alpha", "0.1"]])
def test_the_agent_state_brings_back_the_temperature_tuned_or_fixed(flags, tmp_path):
    args = sac.Args(hidden_size=32, **({"autotune": False, "alpha": 0.1} if flags else {}))
    space = box([-2.0] * 2, [2.0] * 2)
    torch.manual_seed(0)
    agent = sac.build(args, 5, space, torch.device("cpu"))
    for step in range(3):
        sac.update(agent, random_batch(seed=step), True, True, args)
    state = weights_only_round_trip(sac.state_of(agent), tmp_path)
    # networks, optimisers and tensors only: autotune and target_entropy are rebuilt from the args
    keys = {"actor", "critics", "target_critics", "alpha", "critic_optimizer", "actor_optimizer"}
    assert state.keys() == keys | ({"log_alpha", "alpha_optimizer"} if args.autotune else set())

    torch.manual_seed(1)
    restored = sac.build(args, 5, space, torch.device("cpu"))
    # what a resumed run uses is the checkpoint's alpha, not build()'s
    restored.alpha = torch.full_like(restored.alpha, 0.5)
    sac.set_state(restored, state)
    if args.autotune:
        assert agent.log_alpha.item() < 0 and torch.equal(restored.log_alpha, agent.log_alpha)
    else:
        assert restored.log_alpha is None and restored.alpha.item() == pytest.approx(0.1)
    assert torch.equal(restored.alpha, agent.alpha)
    # and the next update is the same to the bit: weights, optimiser moments and temperature
    for learner in (agent, restored):
        torch.manual_seed(2)
        sac.update(learner, random_batch(seed=9), True, True, args)
    for name in ("actor", "critics", "target_critics"):
        for p, q in zip(getattr(agent, name).parameters(), getattr(restored, name).parameters()):
            assert torch.equal(p, q)
    assert torch.equal(restored.alpha, agent.alpha)


def test_resumes_in_the_warm_up_and_between_delayed_actor_updates_log_the_uninterrupted_run(in_tmp, monkeypatch):
    """In-process resumes from a copy of the checkpoint at step 50 (random warm-up: the action space's RNG) and at
    step 200 (with --policy-frequency 3 the actor loss logged at 201 is the one of step 199: `losses` is carried)."""
    keep, save_atomic = {50: in_tmp / "at50", 200: in_tmp / "at200"}, sac.save_atomic

    def save_and_keep(obj, path):
        save_atomic(obj, path)
        if obj["global_step"] in keep:
            keep[obj["global_step"]].mkdir()
            shutil.copy(path, keep[obj["global_step"]] / sac.CHECKPOINT)

    monkeypatch.setattr(sac, "save_atomic", save_and_keep)
    flags = ["--policy-frequency", "3", "--eval-every", "60", "--checkpoint-every", "50"]
    full = run(*flags)
    monkeypatch.setattr(sac, "save_atomic", save_atomic)
    assert not (in_tmp / full.run_dir / sac.CHECKPOINT).exists()  # a complete run leaves no checkpoint

    def learning(scalars, after):
        return {
            tag: [(s, v) for s, v in values if s > after]
            for tag, values in scalars.items()
            if not tag.startswith(("time/", "charts/SPS"))
        }

    expected = read_scalars(full.run_dir)
    for step, folder in keep.items():
        saved = torch.load(folder / sac.CHECKPOINT, weights_only=True)
        assert saved["buffer"]["size"] == step and len(saved["buffer"]["obs"]) == step
        assert ("actor_loss" in saved["losses"]) == (step == 200)
        resumed = sac.main(["--resume", str(folder)])
        assert resumed.run_dir == str(folder) and not (folder / sac.CHECKPOINT).exists()
        got = read_scalars(folder)
        assert min(s for values in got.values() for s, _ in values) == step + 1  # charts/SPS at iteration `step`
        assert learning(got, 0) == learning(expected, step)
        for p, q in zip(resumed.agent.actor.parameters(), full.agent.actor.parameters()):
            assert torch.equal(p, q)
    assert dict(expected["losses/actor_loss"])[201] == dict(read_scalars(keep[200])["losses/actor_loss"])[201]


# ---------------------------------------------------------------- video and wandb
def test_capture_video_writes_one_mp4_per_evaluation(in_tmp):
    assert_one_video_per_evaluation(run, in_tmp)


def test_track_writes_an_offline_wandb_run_with_the_scalars(in_tmp):
    assert_wandb_logs_the_tensorboard_scalars(run, in_tmp)
