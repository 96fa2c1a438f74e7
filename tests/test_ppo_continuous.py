"""Tests of ppo_continuous.py: the math (GAE, losses, normalisers), the data path (no reset transitions,
truncations bootstrap from the true final observation), the presets and every Figure 1 flag, runs on MuJoCo
and DM-Control, learning, determinism, bad input and save/load. Numbers in comments say why a threshold is
where it is."""

import math
import re
import signal
from dataclasses import asdict
from pathlib import Path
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
from gymnasium.wrappers.utils import RunningMeanStd as GymRunningMeanStd
from torch.distributions import Normal

import ppo_continuous as ppo

TINY = (
    "--num-steps 200 --total-timesteps 400 --update-epochs 2 --eval-episodes 1 "
    "--eval-every 200 --no-progress-bar --no-cuda"
).split()
LOSS_KEYS = {
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/old_approx_kl",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
    "charts/learning_rate",
    "charts/SPS",
    "eval/episodic_return",
    "time/rollout_s",
    "time/advantage_s",
    "time/update_s",
}


def run(*flags):
    """A tiny run; minibatches of 50 unless the flags choose them."""
    minibatch = [] if {"--minibatch-size", "--num-minibatches"} & set(flags) else ["--minibatch-size", "50"]
    return ppo.main([*TINY, *minibatch, *flags])


def check_run(out, hidden: int, layer_norms: int) -> dict:
    """The network shape a run built, and its scalars: every expected key, every value finite."""
    modules = [*out.agent.actor.modules(), *out.agent.critic.modules()]
    assert out.agent.actor.mean[0].out_features == out.agent.critic.net[0].out_features == hidden
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in modules) == layer_norms
    scalars = read_scalars(out.run_dir)
    assert LOSS_KEYS <= set(scalars)
    # explained variance is NaN where the returns have no variance, as in CleanRL
    assert all(math.isfinite(v) for tag in LOSS_KEYS - {"losses/explained_variance"} for _, v in scalars[tag])
    return scalars


def short_episodes(monkeypatch, steps=6):
    """Every env gets a short time limit so that truncations happen often."""
    real_make = gym.make
    monkeypatch.setattr(gym, "make", lambda env_id, **kw: real_make(env_id, max_episode_steps=steps, **kw))


# ---------------------------------------------------------------- 1. GAE and the losses
def test_gae_matches_a_plain_loop_with_terminations_truncations_and_the_rollout_cut():
    r, v, vn, term, trunc, gamma = gae_case()

    def as_t(x):
        return torch.tensor(x, dtype=torch.float64)

    for lam in (0.0, 0.7, 0.95, 1.0):
        adv, ret = ppo.gae(as_t(r), as_t(v), as_t(vn), as_t(term), as_t(np.maximum(term, trunc)), gamma, lam)
        ref = reference_gae(r, v, vn, term, trunc, gamma, lam)
        np.testing.assert_allclose(adv.numpy(), ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ret.numpy(), ref + v, rtol=1e-12, atol=1e-12)
    adv, _ = ppo.gae(as_t(r), as_t(v), as_t(vn), as_t(term), as_t(np.maximum(term, trunc)), gamma, 1.0)
    # a termination does not bootstrap, a truncation bootstraps from V(final obs), the cut from V(next obs)
    assert adv[3, 0].item() == pytest.approx(r[3, 0] - v[3, 0])
    assert adv[2, 1].item() == pytest.approx(r[2, 1] + gamma * vn[2, 1] - v[2, 1])
    assert adv[-1, 1].item() == pytest.approx(r[-1, 1] + gamma * vn[-1, 1] - v[-1, 1])


def test_policy_log_prob_and_gaussian_entropy_match_torch_normal():
    torch.manual_seed(0)
    mean, log_std, u = torch.randn(50, 3), torch.randn(50, 3) * 0.5, torch.randn(50, 3) * 3
    dist = Normal(mean, log_std.exp())
    torch.testing.assert_close(ppo.policy_log_prob(mean, log_std, u), dist.log_prob(u).sum(-1))
    torch.testing.assert_close(ppo.gaussian_entropy(log_std), dist.entropy().sum(-1))


def test_policy_loss_clips_and_normalises_advantages_per_minibatch():
    oldlogp = torch.zeros(4)
    newlogp = torch.log(torch.tensor([1.5, 0.5, 1.1, 0.9]))
    adv = torch.tensor([1.0, -1.0, 2.0, -2.0])
    loss, _, approx_kl, clipfrac = ppo.ppo_policy_loss(newlogp, oldlogp, adv, 0.2, norm_adv=False)
    # min(r A, clip(r) A) per sample: 1.2, -0.8 (0.5 clipped up), 2.2, -1.8
    assert loss.item() == pytest.approx(-(1.2 - 0.8 + 2.2 - 1.8) / 4)
    assert clipfrac.item() == 0.5 and approx_kl.item() > 0
    normed, *_ = ppo.ppo_policy_loss(newlogp, oldlogp, adv * 10 + 3, 0.2, norm_adv=True)
    reference, *_ = ppo.ppo_policy_loss(newlogp, oldlogp, (adv - adv.mean()) / adv.std(), 0.2, norm_adv=False)
    assert normed.item() == pytest.approx(reference.item(), abs=1e-6)  # invariant to the advantages' scale and shift


def test_value_loss_clips_around_the_old_values():
    old, ret = torch.tensor([0.0, 0.0]), torch.tensor([1.0, -1.0])
    new = torch.tensor([0.5, 0.5])
    # sample 0 moves towards its target: the clipped value 0.2 is further, max takes (0.2 - 1)^2
    # sample 1 moves away: the unclipped error (0.5 + 1)^2 is the larger one
    assert ppo.value_loss(new, old, ret, 0.2, clip_vloss=True).item() == pytest.approx(0.5 * (0.64 + 2.25) / 2)
    assert ppo.value_loss(new, old, ret, 0.2, clip_vloss=False).item() == pytest.approx(0.5 * (0.25 + 2.25) / 2)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_the_numpy_actor_is_the_torch_actor(layer_norm):
    """collect_rollout and evaluate act through NumpyActor: its mean and log-std are the torch actor's to float
    tolerance, and its env action is the sample clipped into the Box."""
    torch.manual_seed(0)
    actor = ppo.Actor(11, gym.spaces.Box(-0.4, 0.4, (3,)), 64, layer_norm)
    torch.nn.init.normal_(actor.log_std)
    for m in actor.mean:
        if isinstance(m, torch.nn.LayerNorm):  # non-trivial affine parameters
            torch.nn.init.normal_(m.weight)
            torch.nn.init.normal_(m.bias)
    x = np.random.default_rng(0).normal(size=(5, 11)).astype(np.float32)
    policy = ppo.NumpyActor(actor)
    mean, log_std = policy(x)
    assert mean.dtype == np.float32 and mean.shape == (5, 3)
    with torch.no_grad():
        torch_mean, torch_log_std = actor(torch.from_numpy(x))
    np.testing.assert_allclose(mean, torch_mean.numpy(), atol=1e-6)
    np.testing.assert_array_equal(np.broadcast_to(log_std, (5, 3)), torch_log_std.detach().numpy())
    clipped = policy.env_action(np.array([[1.0, -0.1, -3.0]], np.float32))
    np.testing.assert_array_equal(clipped, np.array([[0.4, -0.1, -0.4]], np.float32))


# ---------------------------------------------------------------- 2. normalisers
def test_running_mean_std_matches_gymnasium_and_the_plain_moments():
    rng = np.random.default_rng(1)
    ours, theirs = ppo.RunningMeanStd((3,)), GymRunningMeanStd(shape=(3,))
    batches = [rng.normal(2.0, 3.0, size=(k, 3)) for k in (1, 5, 1, 17)]
    for batch in batches:
        ours.update(batch)
        theirs.update(batch)
    np.testing.assert_allclose(ours.mean, theirs.mean, rtol=1e-12)
    np.testing.assert_allclose(ours.var, theirs.var, rtol=1e-12)
    np.testing.assert_allclose(ours.mean, np.concatenate(batches).mean(0), rtol=1e-4)
    np.testing.assert_allclose(ours.var, np.concatenate(batches).var(0), rtol=1e-3)


def test_obs_normaliser_normalises_clips_and_is_the_identity_when_disabled():
    norm = ppo.Normalizer(2, 1, 0.99)
    data = np.array([[1.0, 100.0], [3.0, 300.0]], np.float32)
    norm.observation(data, update=True)
    out = norm.observation(np.array([[2.0, 1e6]], np.float32), update=False)
    assert out.dtype == np.float32 and out[0, 0] == pytest.approx(0.0, abs=1e-3) and out[0, 1] == 10.0
    off = ppo.Normalizer(2, 1, 0.99, norm_obs=False)
    assert np.array_equal(off.observation(data, update=True), data) and off.obs_rms.count == pytest.approx(1e-4)


def test_normaliser_state_is_tensors_and_numbers_and_goes_on_exactly_after_a_weights_only_reload(tmp_path):
    """state_dict() holds float64 tensors and Python floats only (a weights_only load takes them), and a normaliser
    loaded from it normalises observations and scales rewards as the original goes on doing, bit for bit: the
    statistics and each env's discounted return (mid-episode here) are all of its state."""
    rng = np.random.default_rng(0)
    norm = ppo.Normalizer(3, 2, 0.99)
    for _ in range(5):
        norm.observation(rng.normal(size=(2, 3)), update=True)
        norm.reward(rng.normal(size=2), np.array([False, False]))
    state = norm.state_dict()
    assert all(isinstance(v, float) if k.endswith("_count") else v.dtype == torch.float64 for k, v in state.items())
    assert state["returns"].shape == (2,) and state["returns"].abs().min() > 0  # episodes in progress
    torch.save(state, tmp_path / "norm.pt")
    restored = ppo.Normalizer(3, 2, 0.99)
    restored.load_state_dict(torch.load(tmp_path / "norm.pt", weights_only=True))
    for _ in range(5):
        obs, reward, dones = rng.normal(size=(2, 3)), rng.normal(size=2), rng.random(2) < 0.3
        assert np.array_equal(norm.observation(obs, update=True), restored.observation(obs, update=True))
        assert np.array_equal(norm.reward(reward, dones), restored.reward(reward, dones))
    assert np.array_equal(norm.returns, restored.returns) and norm.obs_rms.count == restored.obs_rms.count


def test_reward_normaliser_scales_by_the_std_of_the_discounted_return_restarted_at_episode_end():
    rewards = np.array([[1.0, 2.0], [3.0, -1.0], [2.0, 0.5], [50.0, 1.0]])
    dones = np.array([[False, False], [True, False], [False, True], [False, False]])
    norm, gamma = ppo.Normalizer(1, 2, 0.9), 0.9
    reference, returns, seen = [], np.zeros(2), []
    for r, d in zip(rewards, dones):
        returns = gamma * returns + r
        seen.extend(returns)
        reference.append(np.clip(r / np.sqrt(np.var(seen) + 1e-8), -10, 10))  # the count's 1e-4 prior is negligible
        returns[d] = 0.0
        np.testing.assert_allclose(norm.reward(r, d), reference[-1], rtol=1e-3)
    constant = ppo.Normalizer(1, 2, 0.9)
    for _ in range(50):  # one-step episodes of reward 1: the return's variance goes to 0, 1 / std is clipped
        scaled = constant.reward(np.ones(2), np.ones(2, bool))
    assert scaled.tolist() == [10.0, 10.0] and constant.returns.tolist() == [0.0, 0.0]
    assert np.array_equal(ppo.Normalizer(1, 2, 0.9, norm_reward=False).reward(rewards[0], dones[0]), rewards[0])


# ---------------------------------------------------------------- 3. no bogus transitions, the truncation bootstrap
class LoggingNormalizer(ppo.Normalizer):
    """Records each observation() call: (input, mean, var, output), the statistics as they normalised it."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.calls = []

    def observation(self, obs, update):
        out = super().observation(obs, update)
        self.calls.append((obs.copy(), self.obs_rms.mean.copy(), self.obs_rms.var.copy(), out.copy()))
        return out


def test_batch_holds_only_real_transitions_and_truncations_keep_the_final_observation(record_env_steps):
    steps = record_env_steps(ppo)
    envs = ppo.make_vector_env("InvertedPendulum-v5", 2)
    torch.manual_seed(0)
    actor = ppo.Actor(4, envs.single_action_space, 16, layer_norm=False)
    with torch.no_grad():
        actor.log_std.fill_(1.5)  # std 4.5: many sampled actions lie outside the Box [-3, 3]
    identity = ppo.Normalizer(4, 2, 0.99, norm_obs=False, norm_reward=False)
    next_obs, _ = envs.reset(seed=0)
    batches = []
    for _ in range(3):
        D, next_obs, episodes = ppo.collect_rollout(envs, actor, identity, next_obs, 100, "cpu")
        batches.append({k: v.reshape(200, *v.shape[2:]) for k, v in D.items()})
    flat = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}

    assert len(flat["obs"]) == 600
    # the env got the clipped sample, the batch kept the unclipped one
    count_real_env_steps(
        steps,
        *(flat[k] for k in ("obs", "u", "rewards", "next_obs", "terminations", "dones")),
        env_action=lambda a: np.clip(a.numpy(), -3, 3),
    )
    assert (flat["u"].abs() > 3).any(-1).sum() >= 100
    assert len(episodes) > 0 and all(length <= 6 for _, length, _ in episodes)


def test_final_observation_is_normalised_with_the_statistics_of_the_observation_it_replaces(monkeypatch):
    short_episodes(monkeypatch)
    envs = ppo.make_vector_env("Hopper-v5", 2)
    actor = ppo.Actor(11, envs.single_action_space, 16, layer_norm=False)
    normalizer = LoggingNormalizer(11, 2, 0.99)
    raw, _ = envs.reset(seed=0)
    D, _, _ = ppo.collect_rollout(envs, actor, normalizer, normalizer.observation(raw, update=True), 30, "cpu")
    batch_calls = [c for c in normalizer.calls if c[0].ndim == 2]  # [0]: the reset, [t + 1]: step t
    final_calls = [c for c in normalizer.calls if c[0].ndim == 1]  # one per ended episode, in (t, env) order
    ended = torch.nonzero(D["dones"]).tolist()
    assert len(final_calls) == len(ended) >= 8 and len(batch_calls) == 31  # 30 steps of 6-step episodes, two envs
    for (t, i), (_, mean, var, out) in zip(ended, final_calls):
        _, step_mean, step_var, step_out = batch_calls[t + 1]
        assert np.array_equal(mean, step_mean) and np.array_equal(var, step_var)  # the same statistics
        assert np.array_equal(D["next_obs"][t, i].numpy(), out)  # s'_t is the normalised final observation
        assert not np.array_equal(out, step_out[i])  # not the reset observation that replaced it
        if t + 1 < 30:
            assert np.array_equal(D["obs"][t + 1].numpy(), step_out)  # and that batch call was step t's


def test_train_bootstraps_truncations_from_the_final_observation(in_tmp, monkeypatch):
    short_episodes(monkeypatch, steps=10)
    critics, rollouts, captured = [], [], []
    real_critic, real_gae, real_collect = ppo.Critic, ppo.gae, ppo.collect_rollout

    class SpyCritic(real_critic):
        def __init__(self, *a):
            super().__init__(*a)
            critics.append(self)

    def spy_gae(rewards, values, next_values, terminations, dones, gamma, lam):
        D = rollouts[-1][0]
        with torch.no_grad():  # the critic as GAE sees it, before this update changes it
            captured.append((D, values, next_values, critics[0](D["obs"]), critics[0](D["next_obs"])))
        return real_gae(rewards, values, next_values, terminations, dones, gamma, lam)

    monkeypatch.setattr(ppo, "collect_rollout", lambda *a: rollouts.append(real_collect(*a)) or rollouts[-1])
    monkeypatch.setattr(ppo, "Critic", SpyCritic)
    monkeypatch.setattr(ppo, "gae", spy_gae)
    run("--total-timesteps", "200")
    ((D, values, next_values, v_obs, v_next_obs),) = captured
    dones, terms = D["dones"].bool(), D["terminations"].bool()
    truncated = dones & ~terms
    assert truncated.sum() >= 5 and terms.sum() >= 1, (
        truncated.sum(),
        terms.sum(),
    )  # Hopper falls (termination) or hits the 10-step limit
    torch.testing.assert_close(values, v_obs)
    inside = ~dones[:-1]
    assert torch.equal(next_values[:-1][inside], values[1:][inside])  # V(s'_t) = V(s_{t+1}) inside an episode
    torch.testing.assert_close(next_values[truncated], v_next_obs[truncated])  # V(true final obs) at truncations
    torch.testing.assert_close(next_values[-1], v_next_obs[-1])  # V(next obs) at the rollout's cut
    assert not torch.allclose(next_values[:-1][truncated[:-1]], values[1:][truncated[:-1]])  # not V(reset obs)


# ---------------------------------------------------------------- 4. presets and every Figure 1 flag
@pytest.mark.parametrize(
    "flags, expected",
    [
        (
            [],
            dict(
                hidden_size=64,
                layer_norm=False,
                num_steps=2048,
                num_minibatches=32,
                minibatch_size=64,
                update_epochs=10,
            ),
        ),
        (
            ["--config", "ours"],  # Table 2, and the authors' launcher's 20 epochs
            dict(
                hidden_size=256,
                layer_norm=True,
                num_steps=5000,
                num_minibatches=20,
                minibatch_size=250,
                update_epochs=20,
            ),
        ),
        (
            "--config ours --hidden-size 64 --no-layer-norm --num-steps 1000 --update-epochs 3".split(),
            dict(
                hidden_size=64, layer_norm=False, num_steps=1000, num_minibatches=4, minibatch_size=250, update_epochs=3
            ),
        ),
        (
            ["--num-steps", "1000", "--config", "ours", "--num-minibatches", "10"],
            dict(
                hidden_size=256,
                layer_norm=True,
                num_steps=1000,
                num_minibatches=10,
                minibatch_size=100,
                update_epochs=20,
            ),
        ),
        (
            ["--minibatch-size", "128"],
            dict(hidden_size=64, num_steps=2048, num_minibatches=16, minibatch_size=128, update_epochs=10),
        ),
    ],
)
def test_presets_and_explicit_flags_override_them(in_tmp, monkeypatch, flags, expected):
    args = ppo.parse_args(flags)
    assert {k: getattr(args, k) for k in expected} == expected
    assert (args.gae_lambda, args.learning_rate, args.norm_obs, args.norm_reward, args.norm_adv) == (
        0.95,
        3e-4,
        True,
        True,
        True,
    )
    # and train gets them: one update is update_epochs x num_minibatches Adam steps on minibatches of minibatch_size
    steps, sizes, policy_loss = [], [], ppo.ppo_policy_loss

    class SpyAdam(torch.optim.Adam):
        def step(self, closure=None):
            steps.append(1)
            return super().step(closure)

    monkeypatch.setattr(ppo, "optim", SimpleNamespace(Adam=SpyAdam))
    monkeypatch.setattr(ppo, "ppo_policy_loss", lambda *a: sizes.append(len(a[0])) or policy_loss(*a))
    out = ppo.main(
        [*flags, "--total-timesteps", str(args.num_steps), "--eval-episodes", "1", "--no-progress-bar", "--no-cuda"]
    )
    assert len(steps) == expected["update_epochs"] * expected["num_minibatches"] and set(sizes) == {args.minibatch_size}
    check_run(out, args.hidden_size, 4 if args.layer_norm else 0)


FLAGS = {
    "default": [],
    "no-norm-obs": ["--no-norm-obs"],
    "no-norm-reward": ["--no-norm-reward"],
    "no-norm-adv": ["--no-norm-adv"],
    "no-anneal-lr": ["--no-anneal-lr"],
    "no-clip-vloss": ["--no-clip-vloss"],
    "lambda-0.7": ["--gae-lambda", "0.7"],
    "lambda-0": ["--gae-lambda", "0"],
    "layer-norm": ["--layer-norm"],
    "hidden-size": ["--hidden-size", "32"],
    "num-steps": ["--num-steps", "100"],
    "minibatch-size": ["--minibatch-size", "100"],
    "num-minibatches": ["--num-minibatches", "8"],
    "ent-coef": ["--ent-coef", "10"],
}


@pytest.mark.parametrize("name", FLAGS)
def test_every_figure1_flag_changes_what_it_names(in_tmp, monkeypatch, name):
    seen = {"lam": set(), "norm_adv": set(), "clip_vloss": set(), "minibatch": set()}  # what train() hands on
    gae, policy_loss, value_loss = ppo.gae, ppo.ppo_policy_loss, ppo.value_loss
    monkeypatch.setattr(ppo, "gae", lambda *a: seen["lam"].add(a[-1]) or gae(*a))
    monkeypatch.setattr(
        ppo,
        "ppo_policy_loss",
        lambda *a: seen["norm_adv"].add(a[-1]) or seen["minibatch"].add(len(a[0])) or policy_loss(*a),
    )
    monkeypatch.setattr(ppo, "value_loss", lambda *a: seen["clip_vloss"].add(a[-1]) or value_loss(*a))
    out = run(*FLAGS[name])
    assert seen == {
        "lam": {{"lambda-0.7": 0.7, "lambda-0": 0.0}.get(name, 0.95)},
        "norm_adv": {name != "no-norm-adv"},
        "clip_vloss": {name != "no-clip-vloss"},
        "minibatch": {{"minibatch-size": 100, "num-minibatches": 25}.get(name, 50)},
    }
    scalars = check_run(out, hidden=32 if name == "hidden-size" else 64, layer_norms=4 if name == "layer-norm" else 0)
    assert [s for s, _ in scalars["losses/value_loss"]] == ([100, 200, 300, 400] if name == "num-steps" else [200, 400])
    lrs = [v for _, v in scalars["charts/learning_rate"]]
    assert lrs == pytest.approx(
        [3e-4, 3e-4]
        if name == "no-anneal-lr"
        else [3e-4, 1.5e-4]
        if name != "num-steps"
        else [3e-4, 2.25e-4, 1.5e-4, 0.75e-4]
    )
    norm = out.agent.normalizer
    assert norm.norm_obs == (name != "no-norm-obs") and norm.norm_reward == (name != "no-norm-reward")
    assert (norm.obs_rms.count > 400) == (name != "no-norm-obs")  # 401 observations seen, or none
    assert (norm.ret_rms.count > 400) == (name != "no-norm-reward")
    # 8 Adam steps at lr 3e-4, 8 at 1.5e-4: a dominant entropy bonus moves every log-std up by the full 0.0036
    # (seen: 0.0036 x3); without it the policy gradient moves them by less, in mixed directions (seen: |x| <= 0.0028)
    full_steps = torch.allclose(out.agent.actor.log_std.detach(), torch.full((1, 3), 0.0036), atol=1e-4)
    assert full_steps == (name == "ent-coef"), out.agent.actor.log_std


# ---------------------------------------------------------------- 5. both configs, on MuJoCo and DM-Control
@pytest.mark.parametrize("env_id", ["Hopper-v5", "dm_control/dog-stand-v0"])
@pytest.mark.parametrize("config", ["cleanrl", "ours"])
def test_both_configs_run_and_log(in_tmp, env_id, config):
    out = run("--env-id", env_id, "--config", config)  # TINY's --num-steps and --minibatch-size override the preset
    assert (out.args.num_steps, out.args.minibatch_size, out.args.num_minibatches) == (200, 50, 4)
    scalars = check_run(out, *((256, 4) if config == "ours" else (64, 0)))
    assert [s for s, _ in scalars["eval/episodic_return"]] == [200, 400]
    if env_id == "Hopper-v5":  # a random Hopper falls within dozens of steps; a dog episode lasts 1000
        steps = [step for step, _ in scalars["charts/episodic_return"]]
        assert len(steps) > 5 and steps == sorted(steps) and 0 < steps[0] and steps[-1] <= 400
    else:
        assert out.agent.normalizer.obs_rms.mean.shape == (223,) and out.agent.actor.log_std.shape == (1, 38)


# ---------------------------------------------------------------- 6. learning
@pytest.mark.parametrize("sign", [1, -1], ids=["learns", "sign_flipped_surrogate_does_not"])
def test_learns_inverted_pendulum(in_tmp, monkeypatch, sign):
    """Seeded short run: the deterministic policy must balance for 900+ of 1000 steps at the end (seen: 1000 from
    12k steps on, for seeds 1, 2 and 3; random policy: ~5 steps). Its negative control (sign -1) is the same run with
    ppo_policy_loss given -advantages, so that every step descends the surrogate: it must stay far below, which
    shows that 900 tells learning from not learning. Sign +1 goes through the same wrapper, the unpatched run."""
    scale_advantages(monkeypatch, ppo, "ppo_policy_loss", sign)
    out = ppo.main(
        (
            "--env-id InvertedPendulum-v5 --num-steps 1000 --minibatch-size 100 --total-timesteps 20000 "
            "--eval-every 4000 --eval-episodes 3 --no-progress-bar --no-cuda"
        ).split()
    )
    # seen, evals at 4k ... 20k: sign +1: 89.7, 136.7, 1000, 1000, 1000; sign -1: 4.0, 2.7, 2.3, 2.0, 2.0
    if sign > 0:
        assert out.eval_history[-1][1] >= 900, out.eval_history
    else:
        assert max(ret for _, ret in out.eval_history) < 50, out.eval_history


# ---------------------------------------------------------------- 7. determinism
def test_same_seed_gives_identical_metrics(tmp_path, monkeypatch):
    assert_same_seed_gives_identical_metrics(run, tmp_path, monkeypatch, "--seed", "3", "--total-timesteps", "600")


# ---------------------------------------------------------------- 8. bad input
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env-id", "NoSuchEnv-v0"], "cannot make --env-id"),
        (["--env-id", "CartPole-v1"], "Discrete action space"),
        (
            ["--num-minibatches", "30"],
            "--num-steps 2048 is not --num-minibatches 30 minibatches of --minibatch-size 68",
        ),
        (["--minibatch-size", "64", "--num-minibatches", "4"], "is not --num-minibatches 4 minibatches"),
        (["--gae-lambda", "1.5"], "--gae-lambda must lie in [0, 1]"),
        (["--num-minibatches", "0"], "--minibatch-size and --num-minibatches must be positive"),
        (["--num-envs", "0"], "--num-envs and --num-steps must be positive"),
        (["--num-steps", "64", "--minibatch-size", "1"], "--norm-adv needs --minibatch-size 2 or more"),
        (["--eval-checkpoint", "README.md"], "cannot load --eval-checkpoint 'README.md'"),
    ],
)
def test_bad_input_gives_one_clear_error_line(flags, message):
    assert_one_error_line("ppo_continuous.py", [*flags, "--total-timesteps", "10000"], message)


# ---------------------------------------------------------------- 9. save, reload, evaluate with frozen normalisers
def test_saved_model_restores_the_normaliser_and_reproduces_the_deterministic_eval_return(in_tmp, monkeypatch):
    out = run("--save-model", "--eval-episodes", "3", "--seed", "7")
    path = f"{out.run_dir}/ppo_continuous.cleanrl_model"
    updates = []
    monkeypatch.setattr(ppo.RunningMeanStd, "update", lambda self, x: updates.append(x))
    reloaded = ppo.main(["--eval-checkpoint", path, "--eval-episodes", "3", "--seed", "7", "--no-cuda"])
    assert reloaded.eval_returns == out.eval_returns
    assert updates == []  # evaluation never touches the statistics
    saved = out.agent.normalizer.state_dict()
    restored = reloaded.agent.normalizer.state_dict()
    assert restored["obs_rms_count"] == saved["obs_rms_count"] > 400  # the training statistics (401 observations)
    assert all(np.array_equal(restored[k], v) for k, v in saved.items()) and len(restored) == len(saved) == 7
    assert torch.load(path, weights_only=True)["eval_return"] == pytest.approx(np.mean(out.eval_returns))
    # without the statistics the same weights act differently: the normaliser is part of the model
    agent, saved_args = ppo.load_checkpoint(path, "cpu")
    fresh = ppo.evaluate(agent.actor, ppo.Normalizer(11, 1, 0.99), ppo.make_env(saved_args.env_id), 3, 7)
    assert fresh != out.eval_returns


# ---------------------------------------------------------------- video and wandb
def test_capture_video_writes_one_mp4_per_evaluation(in_tmp):
    assert_one_video_per_evaluation(
        run, in_tmp, "--env-id", "InvertedPendulum-v5"
    )  # its untrained policy falls within ~40 frames


def test_track_writes_an_offline_wandb_run_with_the_scalars(in_tmp):
    assert_wandb_logs_the_tensorboard_scalars(run, in_tmp, "--env-id", "InvertedPendulum-v5")


# ---------------------------------------------------------------- 10. --resume: the preset, the normaliser, the lr
def stopped_after_one_update(*flags) -> str:
    """A TINY run stopped as by SIGTERM after its first update -> its run folder, holding the checkpoint."""
    args = ppo.parse_args([*TINY, "--minibatch-size", "50", *flags])
    ppo.check_args(args)
    with pytest.raises(SystemExit) as stopped:
        ppo.train(args, torch.device("cpu"), None, {"signal": signal.SIGTERM})
    assert stopped.value.code == 143
    (run_dir,) = Path("runs").iterdir()
    assert (run_dir / ppo.CHECKPOINT).exists()
    return str(run_dir)


def test_resume_takes_the_stored_preset_args_and_refuses_a_flag_that_differs(in_tmp):
    """The stored args are the ones parse_args made (--config ours, its layer norm, the derived minibatch count):
    a resumed run gets exactly them, whatever parse_args would make of its command line; an explicit flag equal to
    the stored value passes, one that differs (the preset itself included) is refused."""
    run_dir = stopped_after_one_update("--config", "ours", "--hidden-size", "16", "--update-epochs", "2")
    stored = ppo.load_torch_file(f"{run_dir}/checkpoint.pt", "--resume")["args"]
    assert (stored["config"], stored["layer_norm"], stored["num_minibatches"], stored["hidden_size"]) == (
        "ours",
        True,
        4,
        16,
    )
    for same in ([], ["--layer-norm", "--num-minibatches", "4"], ["--config", "ours", "--hidden-size", "16"]):
        args, *_ = ppo.load_resume(run_dir, ["--resume", run_dir, *same])
        assert {k: v for k, v in asdict(args).items() if k not in ppo.RESUME_MAY_CHANGE} == {
            k: v for k, v in stored.items() if k not in ppo.RESUME_MAY_CHANGE
        }
    for differs, message in (
        (["--config", "cleanrl"], "--config cleanrl (the run's: ours)"),
        (["--no-layer-norm"], "--layer-norm False (the run's: True)"),
        (["--num-minibatches", "8"], "--num-minibatches 8 (the run's: 4)"),
    ):
        with pytest.raises(SystemExit, match=re.escape(message)):
            ppo.main(["--resume", run_dir, *differs])


def test_resume_goes_on_with_the_normaliser_and_the_annealed_learning_rate(in_tmp):
    """Stopped after update 1 of 2 and resumed: update 2 anneals from where the run was (lr 1.5e-4, not 3e-4), and
    the normaliser holds every observation and return of both updates (the reset and 400 steps), not 200."""
    run_dir = stopped_after_one_update()
    out = ppo.main(["--resume", run_dir])
    assert out.run_dir == run_dir and out.global_step == 400
    lrs = read_scalars(run_dir)["charts/learning_rate"]
    assert [s for s, _ in lrs] == [200, 400] and [v for _, v in lrs] == pytest.approx([3e-4, 1.5e-4])
    assert out.agent.normalizer.obs_rms.count == pytest.approx(1e-4 + 401, abs=1e-9)
    assert out.agent.normalizer.ret_rms.count == pytest.approx(1e-4 + 400, abs=1e-9)


def test_resume_of_a_dm_control_run_resets_the_envs_and_normalises_the_reset_observation(in_tmp, monkeypatch, capsys):
    """DM-Control envs cannot be restored exactly: they are reset, and the first observation the resumed run acts
    from is the reset one normalised (it joins the statistics, as a fresh start's does), with no discounted return
    carried over from the dropped episode."""
    run_dir = stopped_after_one_update("--env-id", "dm_control/cartpole-swingup-v0")
    resets, seen = [], []
    reset, collect = gym.vector.SyncVectorEnv.reset, ppo.collect_rollout

    def spy_reset(self, **kw):
        resets.append(reset(self, **kw))
        return resets[-1]

    def spy_collect(envs, actor, norm, obs, *a):  # the statistics as they are after the reset observation joined
        seen.append((obs, norm.observation(resets[-1][0], update=False), resets[-1][0], norm.returns.copy()))
        return collect(envs, actor, norm, obs, *a)

    monkeypatch.setattr(gym.vector.SyncVectorEnv, "reset", spy_reset)
    monkeypatch.setattr(ppo, "collect_rollout", spy_collect)
    out = ppo.main(["--resume", run_dir])
    assert "episodes in progress are dropped" in capsys.readouterr().out
    (obs, normalised, raw, returns), *_ = seen
    assert len(resets) == 2  # the fresh build's seeded reset, then the resume's
    assert np.array_equal(obs, normalised) and not np.allclose(obs, raw) and returns.tolist() == [0.0]
    assert out.agent.normalizer.obs_rms.count == pytest.approx(1e-4 + 402, abs=1e-9)  # two resets and 400 steps


def test_out_of_bounds_figures_on_a_hand_made_box():
    """Fig. 2b's unit is the Box's normalised one: on the Box [0, 4] x [-1, 1], u = 5 is 1.5 (0.5 outside) and
    u = -3 is -3 (2 outside), so 2 of 4 components are out, by 2.5 / 4 on average over all four."""
    actor = ppo.Actor(3, gym.spaces.Box(np.array([0.0, -1.0], np.float32), np.array([4.0, 1.0], np.float32)), 8, False)
    x = actor.box_units(torch.tensor([[5.0, 0.5], [2.0, -3.0]]))
    assert x.tolist() == [[1.5, 0.5], [0.0, -3.0]]
    assert ppo.out_of_bounds(x) == (0.5, 2.5 / 4)


def test_out_of_bounds_figures_are_logged_from_each_rollouts_unclipped_samples(in_tmp, monkeypatch):
    # Hopper-v5: the Box is [-1, 1], so u is already in its units
    assert_out_of_bounds_scalars_are_the_rollouts(ppo, monkeypatch, run)
