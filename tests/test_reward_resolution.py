"""The reward-resolution analysis' measurements (cpq_acme/analyses/reward_resolution.py) on a
real environment with fixed policies; its run end to end is in test_local_smoke."""

import numpy as np
import pytest

import environments
from cpq_acme.analyses import common
from cpq_acme.analyses import reward_resolution as rr

_GAMMA, _HORIZON = 0.99, 30


def _cheetah(seed=3):
  return lambda: environments.load('cheetah', seed=seed)


def _constant(value):
  return lambda obs: np.full(6, value, np.float32)


def test_discounted_sum():
  assert rr.discounted_sum(np.array([1.0, 1.0, 2.0]), 0.5) == pytest.approx(1 + 0.5 + 0.5)


def test_a_prefix_replays_the_episode_it_was_taken_from():
  pushed = lambda obs: np.tanh(obs[:6])  # A policy of the state: a replay must reach the same.
  whole = rr.run_episode(_cheetah(), pushed, steps=60)
  replay = rr.run_episode(_cheetah(), _constant(0.0), whole.action[:40], steps=60)
  np.testing.assert_array_equal(replay.observation[:41], whole.observation[:41])
  assert not np.array_equal(replay.observation[41:], whole.observation[41:])
  assert len(whole.reward) == 60 and rr.run_episode(_cheetah(), pushed).reward.shape == (1000,)


def test_the_policy_against_itself_has_no_advantage_and_another_has_one():
  critic = lambda obs, action: float(np.sum(action))  # Reads the action: its advantage is known.
  same = rr.branches(_cheetah(), _constant(0.3), _constant(0.3), critic, [0, 500], _GAMMA,
                     _HORIZON)
  figures = rr.summary(same)
  assert figures['branches'] == 2 and figures['advantage_abs'] == 0.0
  assert figures['at_stake'] == 0.0 and figures['critic_advantage_abs'] == 0.0
  assert figures['value'] == pytest.approx(np.mean([b.value for b in same]))
  other = rr.summary(rr.branches(_cheetah(), _constant(0.3), _constant(-1.0), critic, [0, 500],
                                 _GAMMA, _HORIZON))
  assert other['advantage_abs'] > 0 and other['at_stake'] != 0
  assert other['critic_advantage'] == pytest.approx(6 * (-1.0 - 0.3), rel=1e-5)
  assert other['value'] == figures['value']  # The same policy's episode either way.


def test_a_branch_past_the_episodes_end_and_an_environment_that_does_not_replay_are_refused():
  critic = lambda obs, action: 0.0
  with pytest.raises(common.AnalysisError, match='passes the episode'):
    rr.branches(_cheetah(), _constant(0.0), _constant(0.0), critic, [980], _GAMMA, _HORIZON)
  seeds = iter(range(100))
  fresh = lambda: environments.load('cheetah', seed=next(seeds))  # Another start each time.
  with pytest.raises(common.AnalysisError, match='does not replay'):
    rr.branches(fresh, _constant(0.0), _constant(0.0), critic, [10], _GAMMA, _HORIZON)


def test_summary_of_known_branches():
  found = [rr.Branch(t=0, value=1.0, one_step=1.5, other=3.0, q_policy=0.0, q_other=-1.0),
           rr.Branch(t=50, value=3.0, one_step=2.0, other=3.0, q_policy=1.0, q_other=0.0)]
  figures = rr.summary(found)
  assert figures['advantage'] == pytest.approx(-0.25) and figures['advantage_abs'] == 0.75
  assert figures['advantage_positive'] == 0.5 and figures['sign_agreement'] == 0.5
  assert figures['critic_error'] == pytest.approx(np.sqrt((1 + 4) / 2))
  assert figures['at_stake'] == 1.0 and figures['critic_advantage'] == -1.0
