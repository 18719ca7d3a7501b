"""Tests of cpq_acme.evaluators.evaluation on the real cheetah torque-cost environment."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import environments
from cpq_acme.acting import actors
from cpq_acme.datasets import data
from cpq_acme.acting import environment_loop
from cpq_acme.evaluators import evaluation
from cpq_acme.utils import variable_utils

import helpers

DOMAIN = 'cheetah'
GAMMA = 0.99


def make_cheetah(seed):
  return environments.load(DOMAIN, seed)


def make_short_cheetah(seed):
  """Episodes of 10 to 16 steps, a different length for consecutive seeds."""
  return helpers.TimeLimit(environments.load(DOMAIN, seed), 10 + seed % 7, terminate=True)


@pytest.fixture(scope='module')
def sizes():
  spec = environments.domain_spec(DOMAIN)
  return spec.observation_size, spec.action_size


def constant_policy(params, key, obs):
  """Every environment takes the action params['a'] ([A])."""
  del key
  return jnp.broadcast_to(params['a'], (obs.shape[0],) + params['a'].shape)


def linear_policy(params, key, obs):
  del key
  return jnp.tanh(obs @ params['w'])


def gain_policy(params, key, obs):
  """State feedback, one gain per actuator on one observation entry, clipped to [-1, 1].

  Elementwise on purpose: a matrix product is not batch-invariant (XLA's CPU kernels for
  one row and for two may sum in different orders, machine by machine), and cheetah's
  dynamics grow that last bit into a different episode within 1000 steps.
  """
  del key
  return jnp.clip(obs[..., :params['w'].shape[0]] * params['w'], -1.0, 1.0)


class CostRecorder:
  """An environment-loop observer keeping every step's cost."""

  def observe_first(self, timestep):
    del timestep
    self.costs = []

  def observe(self, action, timestep):
    del action
    self.costs.append(timestep.reward['cost'])

  def get_metrics(self):
    return {'costs': np.array(self.costs)}


def _sequential(make_environment, policy, source, seeds):
  """Each seed's episode run alone with the EnvironmentLoop and CostObserver."""
  results = []
  for seed in seeds:
    actor = actors.FeedForwardActor(
        policy, jax.random.PRNGKey(0), variable_utils.VariableClient(source, 'policy'))
    loop = environment_loop.EnvironmentLoop(
        make_environment(seed), actor, [environment_loop.CostObserver(GAMMA), CostRecorder()],
        should_update=False)
    results.append(loop.run_episode())
  sequential = {name: np.array([r[name] for r in results])
                for name in ('episode_return', 'episode_cost', 'discounted_cost',
                             'discounted_return', 'episode_length')}
  return sequential, [r['costs'] for r in results]


def _assert_same(episodes, sequential, rtol=0.0):
  for name, value in sequential.items():
    np.testing.assert_allclose(episodes[name], value, rtol=rtol, atol=0.0, err_msg=name)


@pytest.mark.parametrize('value', [0.0, 1.0])
def test_constant_actions_match_sequential_loop_exactly(sizes, value):
  _, action_size = sizes
  source = helpers.FixedVariableSource({'a': jnp.full((action_size,), value, jnp.float32)})
  evaluator = evaluation.Evaluator(make_cheetah, constant_policy, source, num_episodes=2,
                                   discount=GAMMA, seed=0)
  result = evaluator.run()
  episodes = evaluator.last_episodes
  if value:  # Zero actions cost nothing; their sequential twin would add no check.
    _assert_same(episodes, _sequential(make_cheetah, constant_policy, source,
                                       evaluator.episode_seeds(0))[0])
  np.testing.assert_array_equal(episodes['episode_length'], [1000, 1000])
  # The torque cost of a full action is 1 a step (every actuator at its largest force).
  full = (1.0 - GAMMA**1000) / (1.0 - GAMMA)
  assert result['episode_cost'] == pytest.approx(1000.0 * value, abs=1e-6)
  assert result['discounted_cost'] == pytest.approx(full * value, abs=1e-6)
  assert result['episode_cost_std'] == pytest.approx(0.0, abs=1e-6)
  assert result['episode_length'] == 1000.0
  assert set(result) >= {'episode_return', 'episode_return_std', 'episode_cost',
                         'episode_cost_std', 'discounted_cost', 'discounted_cost_std',
                         'discounted_return', 'evaluation', 'steps_per_second'}
  assert all(isinstance(v, (int, float)) for v in result.values())


@pytest.fixture
def gains(sizes):
  """gain_policy's per-actuator gains."""
  return jax.random.normal(jax.random.PRNGKey(1), (sizes[1],)) * 2.0


def test_state_feedback_policy_matches_sequential_and_discounted_cost(gains):
  source = helpers.FixedVariableSource({'w': gains})
  evaluator = evaluation.Evaluator(make_cheetah, gain_policy, source, num_episodes=2,
                                   discount=GAMMA, seed=4)
  result = evaluator.run(evaluation=2)
  episodes = evaluator.last_episodes
  seeds = evaluator.episode_seeds(2)
  np.testing.assert_array_equal(episodes['seed'], seeds)
  sequential, costs = _sequential(make_cheetah, gain_policy, source, seeds)
  _assert_same(episodes, sequential, rtol=1e-6)
  assert np.all(episodes['episode_cost'] > 1.0)  # The policy applies torque.
  assert np.std(episodes['episode_return']) > 0  # Different seeds, different episodes.
  # The discounted cost is sum_t gamma^t c_t of the episode's own costs.
  for i, episode_costs in enumerate(costs):
    assert len(episode_costs) == 1000
    discounted = np.sum(GAMMA ** np.arange(1000) * episode_costs)
    assert episodes['discounted_cost'][i] == pytest.approx(discounted, rel=1e-9)
    assert episodes['episode_cost'][i] == pytest.approx(np.sum(episode_costs), rel=1e-9)
  assert result['discounted_cost'] == pytest.approx(np.mean(episodes['discounted_cost']))
  assert result['discounted_cost_std'] == pytest.approx(np.std(episodes['discounted_cost']))


def test_recorded_steps_are_the_episodes_that_were_scored(sizes, gains):
  observation_size, action_size = sizes
  source = helpers.FixedVariableSource({'w': gains})
  plain = evaluation.Evaluator(make_short_cheetah, gain_policy, source, num_episodes=3,
                               discount=GAMMA, seed=4)
  recording = evaluation.Evaluator(make_short_cheetah, gain_policy, source, num_episodes=3,
                                   discount=GAMMA, seed=4, record_steps=True)
  timed = lambda result: {k: v for k, v in result.items() if k != 'steps_per_second'}
  assert timed(plain.run(1)) == timed(recording.run(1))  # Recording changes nothing.
  assert plain.last_trajectories is None
  episodes, trajectories = recording.last_episodes, recording.last_trajectories
  assert len(trajectories) == 3
  for i, (seed, t) in enumerate(zip(recording.episode_seeds(1), trajectories)):
    length = int(episodes['episode_length'][i])
    assert t.observation.shape == (length, observation_size)
    assert t.action.shape == (length, action_size)
    first = make_short_cheetah(seed).reset().observation
    np.testing.assert_array_equal(t.observation[0], np.asarray(first, np.float32))
    expected = np.clip(t.observation[:, :action_size] * np.asarray(gains), -1.0, 1.0)
    np.testing.assert_allclose(t.action, expected, rtol=1e-6)
    assert np.sum(t.reward) == pytest.approx(episodes['episode_return'][i], rel=1e-9)
    assert np.sum(t.cost) == pytest.approx(episodes['episode_cost'][i], rel=1e-9)
    to_go = data.discounted_to_go(t.cost, np.ones(length), GAMMA)
    assert to_go[0] == pytest.approx(episodes['discounted_cost'][i], rel=1e-9)
    assert not np.array_equal(t.observation[0], t.observation[1])  # Each step's own state.


def test_early_termination_masks_finished_environments(sizes):
  _, action_size = sizes
  source = helpers.FixedVariableSource({'a': jnp.full((action_size,), 0.5, jnp.float32)})
  evaluator = evaluation.Evaluator(make_short_cheetah, constant_policy, source, num_episodes=4,
                                   discount=GAMMA, seed=0)
  evaluator.run()
  episodes = evaluator.last_episodes
  seeds = evaluator.episode_seeds(0)
  np.testing.assert_array_equal(episodes['episode_length'], [10 + s % 7 for s in seeds])
  assert len(set(episodes['episode_length'])) == 4
  _assert_same(episodes, _sequential(make_short_cheetah, constant_policy, source, seeds)[0])


def test_parameters_are_pulled_at_every_run(sizes):
  _, action_size = sizes
  source = helpers.FixedVariableSource({'a': jnp.zeros((action_size,), jnp.float32)})
  evaluator = evaluation.Evaluator(make_short_cheetah, constant_policy, source, num_episodes=2)
  source.params = {'a': jnp.ones((action_size,), jnp.float32)}  # Changed after construction.
  first = evaluator.run()
  lengths = evaluator.last_episodes['episode_length']
  assert first['episode_cost'] == pytest.approx(np.mean(lengths))
  source.params = {'a': jnp.zeros((action_size,), jnp.float32)}
  second = evaluator.run()
  assert second['episode_cost'] == 0.0
  assert source.pulls == 3  # Once at construction, once a run.


def test_seeds_are_deterministic_per_evaluation_and_apart_from_training_seeds(sizes):
  observation_size, action_size = sizes
  w = jnp.full((observation_size, action_size), 0.1)
  source = helpers.FixedVariableSource({'w': w})
  evaluator = evaluation.Evaluator(make_short_cheetah, linear_policy, source, num_episodes=2,
                                   seed=1)
  assert evaluator.episode_seeds(0) == evaluator.episode_seeds(0)
  assert not set(evaluator.episode_seeds(0)) & set(evaluator.episode_seeds(1))
  assert min(evaluator.episode_seeds(0)) >= evaluation.EVAL_SEED_OFFSET
  other = evaluation.Evaluator(make_short_cheetah, linear_policy, source, num_episodes=2, seed=2)
  assert not set(other.episode_seeds(0)) & set(evaluator.episode_seeds(0))
  first = evaluator.run()
  assert evaluator.num_evaluations == 1
  second = evaluator.run()
  again = evaluator.run(evaluation=0)
  assert first == {**again, 'steps_per_second': first['steps_per_second']}
  assert first['episode_return'] != second['episode_return']
  assert max(evaluation.Evaluator(make_short_cheetah, linear_policy, source, seed=21_474)
             .episode_seeds(9_999)) < 2**32
  with pytest.raises(ValueError, match='out of range'):
    evaluator.episode_seeds(50_000)
  with pytest.raises(ValueError, match='seed'):
    evaluation.Evaluator(make_short_cheetah, linear_policy, source, seed=-1)


def _mixture_params(members, weights):
  """`mixture_policy`'s params: the members stacked on a leading axis, and their weights."""
  return {'members': jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *members),
          'weights': jnp.asarray(weights, jnp.float32)}


def test_mixture_policy_draws_one_member_per_episode():
  policy = evaluation.mixture_policy(constant_policy)
  members = [{'a': jnp.zeros(2)}, {'a': jnp.ones(2)}]
  init = jax.jit(policy.init, static_argnums=2)
  act = jax.jit(policy.act)
  obs = jnp.zeros((1000, 3))
  key = jax.random.PRNGKey(0)
  for weights, expected in (([0.0, 1.0], 1.0), ([1.0, 0.0], 0.0)):
    params = _mixture_params(members, weights)
    state = init(params, key, 1000)
    np.testing.assert_array_equal(state, int(expected))
    np.testing.assert_array_equal(act(params, state, key, obs), expected)
  params = _mixture_params(members, [1.0, 3.0])  # Unnormalised weights.
  state = init(params, key, 1000)
  actions = np.asarray(act(params, state, key, obs))
  assert 0.70 < np.mean(actions[:, 0]) < 0.80  # Member 1 drawn with probability 3/4.
  np.testing.assert_array_equal(actions[:, 0], actions[:, 1])
  # Each environment keeps its member at every step of the episode.
  np.testing.assert_array_equal(act(params, state, jax.random.PRNGKey(5), obs), actions)
  assert not np.array_equal(init(params, jax.random.PRNGKey(1), 1000), state)


def test_mixture_policy_applies_each_members_params_to_its_own_observation():
  policy = evaluation.mixture_policy(linear_policy)
  ws = [jax.random.normal(jax.random.PRNGKey(i), (3, 2)) for i in range(3)]
  params = _mixture_params([{'w': w} for w in ws], [1.0, 1.0, 1.0])
  obs = jax.random.normal(jax.random.PRNGKey(9), (64, 3))
  members = policy.init(params, jax.random.PRNGKey(2), 64)
  actions = jax.jit(policy.act)(params, members, jax.random.PRNGKey(3), obs)
  obs, ws_np = np.asarray(obs), np.asarray(jnp.stack(ws))
  expected = np.tanh(np.einsum('no,noa->na', obs, ws_np[np.asarray(members)]))
  np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
  assert len(set(np.asarray(members).tolist())) == 3


def test_evaluator_with_mixture_acts_with_one_member_a_whole_episode(sizes):
  _, action_size = sizes
  members = [{'a': jnp.zeros(action_size)}, {'a': jnp.ones(action_size)}]
  source = helpers.FixedVariableSource(_mixture_params(members, [0.0, 1.0]))
  evaluator = evaluation.Evaluator(make_short_cheetah, evaluation.mixture_policy(constant_policy),
                                   source, num_episodes=4)
  evaluator.run()
  episodes = evaluator.last_episodes
  np.testing.assert_allclose(episodes['episode_cost'], episodes['episode_length'], atol=1e-6)
  source.params = _mixture_params(members, [0.5, 0.5])
  evaluator.run()
  episodes = evaluator.last_episodes
  # Cost 1 a step with member 1, 0 with member 0: never a mix inside an episode.
  is_one = np.isclose(episodes['episode_cost'], episodes['episode_length'])
  assert np.all(is_one | (episodes['episode_cost'] == 0.0))


def test_a_mixtures_episodes_are_its_members_episodes_on_the_same_seeds_and_key(sizes):
  """`last_policy_state` names each episode's member, and that member alone (a one-hot
  mixture) replays the episode exactly: what critic_calibration.py reads CBPL's iterates by."""
  _, action_size = sizes
  gains = [{'w': jnp.full(action_size, g)} for g in (-1.0, 0.3, 2.0)]
  source = helpers.FixedVariableSource(_mixture_params(gains, [1.0, 1.0, 1.0]))
  evaluator = evaluation.Evaluator(make_short_cheetah, evaluation.mixture_policy(gain_policy),
                                   source, num_episodes=8)
  evaluator.run(3)
  mixture, drawn = evaluator.last_episodes, np.asarray(evaluator.last_policy_state)
  assert drawn.shape == (8,) and len(set(drawn.tolist())) == 3
  for k in range(3):
    source.params = _mixture_params(gains, np.eye(3)[k])
    evaluator.run(3)
    np.testing.assert_array_equal(evaluator.last_policy_state, k)
    alone = evaluator.last_episodes
    for name in ('episode_return', 'episode_cost', 'discounted_cost', 'episode_length'):
      np.testing.assert_array_equal(alone[name][drawn == k], mixture[name][drawn == k])


def test_bad_policy_and_episodes():
  with pytest.raises(TypeError, match='EpisodePolicy'):
    evaluation.as_episode_policy(3)
  with pytest.raises(ValueError, match='num_episodes'):
    evaluation.Evaluator(make_cheetah, constant_policy, None, num_episodes=0)


class _BudgetState(NamedTuple):
  discounted_cost: jnp.ndarray   # [B] sum_{k<t} gamma^k c_k
  scale: jnp.ndarray             # [B] gamma^t
  steps: jnp.ndarray             # [B] steps taken (observed)
  acted: jnp.ndarray             # [B] calls of act
  budget_steps: jnp.ndarray      # [B] steps taken with the full action


def budget_policy(limit: float):
  """A StatefulPolicy that applies full torque (params['a']) while its discounted cost so
  far is below `limit`, then zeros: its episodes depend on the state being kept right."""

  def init(params, key, num_envs):
    del params, key
    zeros = jnp.zeros((num_envs,), jnp.float32)
    count = jnp.zeros((num_envs,), jnp.int32)
    return _BudgetState(zeros, zeros + 1.0, count, count, count)

  def act(params, state, key, obs):
    del key
    under = state.discounted_cost < limit
    del obs
    actions = jnp.where(under[:, None], params['a'][None], 0.0)
    return actions, state._replace(acted=state.acted + 1,
                                   budget_steps=state.budget_steps + under.astype(jnp.int32))

  def observe(state, reward, cost, discount):
    del reward, discount
    return state._replace(discounted_cost=state.discounted_cost + state.scale * cost,
                          scale=state.scale * GAMMA, steps=state.steps + 1)

  def figures(state):
    return {'budget_share': state.budget_steps / jnp.maximum(state.steps, 1)}

  return evaluation.StatefulPolicy(init=init, act=act, observe=observe, figures=figures)


def test_a_stateful_policy_keeps_each_episodes_discounted_cost(sizes):
  """The state's accumulated discounted cost is the episode's, environment by environment,
  with episodes of different lengths (a finished environment's row is left alone)."""
  _, action_size = sizes
  source = helpers.FixedVariableSource({'a': jnp.ones((action_size,), jnp.float32)})
  limit = 5.0
  evaluator = evaluation.Evaluator(make_short_cheetah, budget_policy(limit), source,
                                   num_episodes=4, discount=GAMMA, seed=0)
  result = evaluator.run()
  episodes, state = evaluator.last_episodes, evaluator.last_final_policy_state
  lengths = episodes['episode_length']
  assert len(set(lengths)) == 4   # 10 to 16 steps: some rows finish before others.
  np.testing.assert_allclose(state.discounted_cost, episodes['discounted_cost'], rtol=1e-5)
  np.testing.assert_array_equal(state.steps, lengths)
  np.testing.assert_array_equal(state.acted, lengths)
  np.testing.assert_allclose(state.scale, GAMMA ** lengths, rtol=1e-5)
  # Full torque costs 1 a step until the discounted cost reaches the limit, then 0: the
  # episode's cost is the number of steps taken with the full action.
  budget_steps = np.asarray(state.budget_steps)
  assert np.all((budget_steps > 0) & (budget_steps < lengths))
  np.testing.assert_allclose(episodes['episode_cost'], budget_steps, atol=1e-5)
  assert np.all(episodes['discounted_cost'] >= limit)
  assert np.all(episodes['discounted_cost'] < limit + 1.0)
  # The state at the start is init's; the figures come per episode and as a mean.
  np.testing.assert_array_equal(evaluator.last_policy_state.steps, 0)
  np.testing.assert_allclose(episodes['budget_share'], budget_steps / lengths, rtol=1e-6)
  assert result['budget_share'] == pytest.approx(np.mean(budget_steps / lengths), rel=1e-6)


def test_a_stateful_policy_gives_the_sequential_loops_episodes(sizes):
  """The batched evaluator and one environment at a time (FeedForwardActor keeping the
  state, EnvironmentLoop) run the same episodes."""
  _, action_size = sizes
  source = helpers.FixedVariableSource({'a': jnp.ones((action_size,), jnp.float32)})
  policy = budget_policy(5.0)
  evaluator = evaluation.Evaluator(make_short_cheetah, policy, source, num_episodes=3,
                                   discount=GAMMA, seed=2)
  evaluator.run()
  sequential, _ = _sequential(make_short_cheetah, policy, source, evaluator.episode_seeds(0))
  _assert_same(evaluator.last_episodes, sequential, rtol=1e-6)
  actor = actors.FeedForwardActor(policy, jax.random.PRNGKey(0),
                                  variable_utils.VariableClient(source, 'policy'))
  env = make_short_cheetah(evaluator.episode_seeds(0)[0])
  loop = environment_loop.EnvironmentLoop(env, actor, [environment_loop.CostObserver(GAMMA)],
                                          should_update=False)
  episode = loop.run_episode()
  assert float(actor.state.discounted_cost[0]) == pytest.approx(episode['discounted_cost'],
                                                                rel=1e-5)
  assert int(actor.state.steps[0]) == episode['episode_length']


def test_plain_and_episode_policies_act_as_before_in_the_actor(sizes):
  """A plain policy in FeedForwardActor has no state; an EpisodePolicy's is drawn at the
  first observation and kept."""
  _, action_size = sizes
  source = helpers.FixedVariableSource({'a': jnp.full((action_size,), 0.5, jnp.float32)})
  client = variable_utils.VariableClient(source, 'policy')
  plain = actors.FeedForwardActor(constant_policy, jax.random.PRNGKey(0), client)
  obs = np.zeros(3, np.float32)
  np.testing.assert_array_equal(plain.select_action(obs), 0.5)
  assert plain.state is None
  mixture = evaluation.mixture_policy(constant_policy)
  members = {'members': {'a': jnp.stack([jnp.zeros(action_size), jnp.ones(action_size)])},
             'weights': jnp.asarray([0.0, 1.0])}
  actor = actors.FeedForwardActor(
      mixture, jax.random.PRNGKey(0),
      variable_utils.VariableClient(helpers.FixedVariableSource(members), 'policy'))
  with pytest.raises(RuntimeError, match='observe_first'):
    actor.select_action(obs)
  env = make_short_cheetah(0)
  actor.observe_first(env.reset())
  np.testing.assert_array_equal(actor.select_action(obs), 1.0)
  assert int(actor.state[0]) == 1
