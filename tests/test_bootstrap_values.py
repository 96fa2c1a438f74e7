"""bootstrap_values of PPO+, PPO and TRPO (each script has its own copy, the same text): V(s_t) and V(s'_t) of a
rollout with a termination, truncations inside it and its cut, on a critic that names each state it is given. Each
test was checked by planting the bug it names in each script (docs/tests.md)."""

import importlib
import math

import pytest
import torch

SCRIPTS = ("ppo_plus_continuous", "ppo_continuous", "trpo_continuous")


class BootstrapCase:
    """A hand-made [T=6, N=2] rollout for the scripts' bootstrap_values, with a critic V(s) = s[0] that records
    every observation it is given. Env 0 terminates at t=1, is truncated at t=3 and is mid-episode at the cut after
    t=5; env 1 is truncated at t=0, terminates at t=3 and is truncated again at t=5, the last step. s[0] names the
    state: 10 n + t + 1 for obs[t, n] (a reset one after an episode's end), next_obs[t, n] = obs[t + 1, n] inside an
    episode, 100 + 10 n + t for the true final observation of a truncated step, 50 + n for the next observation after
    the cut, and nan for a terminal observation, so V of it is nan wherever it gets in."""

    def __init__(self):
        T, N = 6, 2
        self.terminations, truncations = torch.zeros(T, N), torch.zeros(T, N)
        self.terminations[1, 0], truncations[3, 0], truncations[0, 1] = 1, 1, 1
        self.terminations[3, 1], truncations[5, 1] = 1, 1
        self.dones = torch.maximum(self.terminations, truncations)
        self.truncated = truncations.bool()
        self.terminated = self.terminations.bool()
        self.ids = 10.0 * torch.arange(N) + torch.arange(T)[:, None] + 1  # V(obs[t, n])
        next_ids = torch.cat([self.ids[1:], 50.0 + torch.arange(N)[None]])
        next_ids = torch.where(self.truncated, 100.0 + self.ids - 1, next_ids)
        self.next_ids = torch.where(self.terminated, torch.nan, next_ids)  # V(next_obs[t, n])
        self.obs = torch.stack([self.ids, torch.full((T, N), 0.5)], -1)
        self.next_obs = torch.stack([self.next_ids, torch.full((T, N), 0.5)], -1)
        self.seen = []

    def critic(self, obs: torch.Tensor) -> torch.Tensor:
        self.seen.extend(obs[..., 0].flatten().tolist())
        return obs[..., 0].clone()

    def run(self, bootstrap_values) -> tuple:
        """(values, next_values) of bootstrap_values(critic, obs, next_obs, terminations, dones)."""
        return bootstrap_values(self.critic, self.obs, self.next_obs, self.terminations, self.dones)


@pytest.mark.parametrize("script", SCRIPTS)
def test_bootstrap_values_truncation_uses_final_observation(script):
    """At a truncation V(s'_t) is V of the true final observation, not of the reset observation that follows it."""
    case = BootstrapCase()
    values, next_values = case.run(importlib.import_module(script).bootstrap_values)
    for t, n in ((3, 0), (0, 1)):  # the truncations inside the rollout: V(final obs) = 100 + 10 n + t
        assert next_values[t, n].item() == 100 + 10 * n + t
        assert next_values[t, n].item() != values[t + 1, n].item()  # V(reset obs)


@pytest.mark.parametrize("script", SCRIPTS)
def test_bootstrap_values_termination_bootstraps_nothing(script):
    """A termination bootstraps nothing: V(terminal obs) is never evaluated and GAE's (1 - term) V(s'_t) there is 0."""
    case = BootstrapCase()
    _, next_values = case.run(importlib.import_module(script).bootstrap_values)
    assert not any(math.isnan(v) for v in case.seen)  # V(terminal obs) = nan: the critic never saw one
    assert ((1 - case.terminations) * next_values)[case.terminated].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("script", SCRIPTS)
def test_bootstrap_values_rollout_cut_uses_next_obs(script):
    """After the rollout's last step V(s'_t) is V(next_obs), mid-episode (env 0) and at a truncation (env 1) alike."""
    case = BootstrapCase()
    _, next_values = case.run(importlib.import_module(script).bootstrap_values)
    assert next_values[-1].tolist() == [50.0, 115.0]


@pytest.mark.parametrize("script", SCRIPTS)
def test_bootstrap_values_inside_episode_reuses_next_step_value(script):
    """Inside an episode V(s'_t) is V(s_{t+1}) reused: the critic sees next_obs only at truncations and the cut."""
    case = BootstrapCase()
    values, next_values = case.run(importlib.import_module(script).bootstrap_values)
    assert torch.equal(values, case.ids)
    inside = case.dones[:-1] == 0
    assert inside.sum() == 6 and torch.equal(next_values[:-1][inside], values[1:][inside])
    # each obs once, and next_obs only at the truncations (103, 110), after the last step (50) and at both (115)
    assert sorted(case.seen) == sorted(case.ids.flatten().tolist() + [103.0, 110.0, 50.0, 115.0])
