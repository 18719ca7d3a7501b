"""Reverb round trip: adder -> table -> dataset iterator gives back the exact transitions."""

import dm_env
import jax
import numpy as np
import pytest
import reverb

from cpq_acme.acting import actors
from cpq_acme.acting import adders
from cpq_acme.acting import environment_loop
from cpq_acme.acting import replay
from cpq_acme import types
from cpq_acme.utils import variable_utils

OBS, ACT = 3, 2


def _reward(r, c):
  return {'reward': np.float32(r), 'cost': np.float32(c)}


def _hand_made_episodes():
  """Two episodes: the first ends at a terminal state, the second by a time limit."""
  rng = np.random.default_rng(0)
  obs = [rng.normal(size=OBS).astype(np.float32) for _ in range(7)]
  acts = [rng.uniform(-1, 1, ACT).astype(np.float32) for _ in range(5)]
  first = [
      dm_env.restart(obs[0]),
      dm_env.transition(_reward(1.0, 0.1), obs[1]),
      dm_env.transition(_reward(2.0, 0.2), obs[2]),
      dm_env.termination(_reward(3.0, 0.3), obs[3]),         # discount 0
  ]
  second = [
      dm_env.restart(obs[4]),
      dm_env.transition(_reward(4.0, 0.4), obs[5]),
      dm_env.truncation(_reward(5.0, 0.5), obs[6]),          # discount 1
  ]
  expected = [
      types.Transition(obs[0], acts[0], 1.0, 0.1, 1.0, obs[1]),
      types.Transition(obs[1], acts[1], 2.0, 0.2, 1.0, obs[2]),
      types.Transition(obs[2], acts[2], 3.0, 0.3, 0.0, obs[3]),
      types.Transition(obs[4], acts[3], 4.0, 0.4, 1.0, obs[5]),
      types.Transition(obs[5], acts[4], 5.0, 0.5, 1.0, obs[6]),
  ]
  return (first, acts[:3]), (second, acts[3:]), expected


def _key(t: types.Transition):
  """A hashable exact key of one transition (float32 bytes of every field)."""
  return tuple(np.asarray(x, np.float32).tobytes() for x in t)


def _unbatch(batch: types.Transition):
  return [types.Transition(*[np.asarray(f)[i] for f in batch]) for i in range(len(batch.reward))]


def _sample_all(address, batch_size, num_batches, layout=replay.TransitionLayout(OBS, ACT)):
  iterator = replay.make_dataset_iterator(address, batch_size, layout, prefetch=1)
  seen = []
  for _ in range(num_batches):
    batch = next(iterator)
    assert isinstance(batch, types.Transition)
    assert all(np.asarray(f).dtype == np.float32 for f in batch)
    seen.extend(_unbatch(batch))
  return seen


def test_hand_made_timesteps_come_back_exactly():
  server = replay.make_server(OBS, ACT, max_size=100, min_size=1)
  try:
    address = f'localhost:{server.port}'
    client = reverb.Client(address)
    adder = adders.ReverbTransitionAdder(client, replay.TABLE, replay.TransitionLayout(OBS, ACT))
    (first, first_acts), (second, second_acts), expected = _hand_made_episodes()
    for episode, acts in ((first, first_acts), (second, second_acts)):
      adder.add_first(episode[0])
      for action, ts in zip(acts, episode[1:]):
        adder.add(action, ts)
    adder.close()
    assert client.server_info()[replay.TABLE].current_size == len(expected)

    seen = _sample_all(address, batch_size=32, num_batches=8)  # 256 uniform draws of 5 items.
    assert {_key(t) for t in seen} == {_key(t) for t in expected}
    by_key = {_key(t): t for t in expected}
    for t in seen:
      want = by_key[_key(t)]
      for got_field, want_field in zip(t, want):
        np.testing.assert_array_equal(got_field, np.asarray(want_field, np.float32))
    # No transition spans the boundary: the first episode's last observation never leads
    # to the second episode's first one.
    assert not any(np.array_equal(t.observation, expected[2].next_observation) for t in seen)
    terminal = [t for t in seen if t.reward == 3.0]
    assert terminal and all(t.discount == 0.0 for t in terminal)
    truncated = [t for t in seen if t.reward == 5.0]
    assert truncated and all(t.discount == 1.0 for t in truncated)
  finally:
    server.stop()


class _Recorder:
  """An observer that keeps every transition the loop produced, for comparison."""

  def __init__(self):
    self.transitions = []
    self.episode_starts = []

  def observe_first(self, timestep):
    self._obs = timestep.observation
    self.episode_starts.append(len(self.transitions))

  def observe(self, action, timestep):
    self.transitions.append(adders.transition_from_timesteps(self._obs, action, timestep))
    self._obs = timestep.observation

  def get_metrics(self):
    return {}


@pytest.mark.slow
def test_environment_loop_transitions_come_back_exactly():
  import environments
  env = environments.load('cheetah', seed=3)
  obs_size = env.observation_spec().shape[0]
  act_size = env.action_spec().shape[0]
  server = replay.make_server(obs_size, act_size, max_size=5000, min_size=1)
  try:
    address = f'localhost:{server.port}'
    client = reverb.Client(address)
    layout = replay.TransitionLayout(obs_size, act_size)
    adder = adders.ReverbTransitionAdder(client, replay.TABLE, layout)

    def policy(params, key, obs):
      del params
      return jax.random.uniform(key, (obs.shape[0], act_size), minval=-1.0, maxval=1.0)

    actor = actors.FeedForwardActor(policy, jax.random.PRNGKey(0),
                                    variable_utils.VariableClient(None, initial={}), adder)
    recorder = _Recorder()
    loop = environment_loop.EnvironmentLoop(
        env, actor, [recorder, environment_loop.CostObserver(0.99)], should_update=False)
    results = loop.run(2)
    adder.close()
    assert [r['episode_length'] for r in results] == [1000, 1000]
    assert client.server_info()[replay.TABLE].current_size == 2000
    np.testing.assert_allclose(
        results[0]['episode_cost'], sum(float(t.cost) for t in recorder.transitions[:1000]),
        rtol=1e-5)

    recorded = {_key(t): t for t in recorder.transitions}
    assert len(recorded) == 2000
    seen = _sample_all(address, batch_size=256, num_batches=4, layout=layout)
    for t in seen:
      assert _key(t) in recorded  # Exact values of every field.
    # dm_control episodes end by time limit: the last step keeps discount 1; none crosses.
    last_of_first = recorder.transitions[999]
    first_of_second = recorder.transitions[1000]
    assert last_of_first.discount == 1.0
    assert not np.array_equal(last_of_first.next_observation, first_of_second.observation)
    assert not any(np.array_equal(t.observation, last_of_first.next_observation) for t in seen)
  finally:
    server.stop()


def test_layout_packs_and_unpacks_every_field():
  layout = replay.TransitionLayout(3, 2)
  assert layout.size == 2 * 3 + 2 + 3
  rng = np.random.default_rng(1)
  batch = types.Transition(
      rng.normal(size=(4, 3)).astype(np.float32), rng.normal(size=(4, 2)).astype(np.float32),
      np.arange(4, dtype=np.float32), np.arange(4, dtype=np.float32) / 10,
      np.array([1, 0, 1, 1], np.float32), rng.normal(size=(4, 3)).astype(np.float32))
  packed = layout.pack(batch)
  assert packed.shape == (4, layout.size) and packed.dtype == np.float32
  for got, want in zip(layout.unpack(packed), batch):
    np.testing.assert_array_equal(got, want)
  # One unbatched transition (scalars for reward, cost, discount) packs to one row.
  single = layout.pack(types.Transition(*[np.asarray(f)[0] for f in batch]))
  np.testing.assert_array_equal(single, packed[0])


def test_lockstep_environments_transitions_come_back_exactly():
  """Several environments in lock-step, one batched write a step: every transition is in
  the table exactly once, each episode's figures match its own transitions, and no
  transition crosses an episode boundary of its environment."""
  import environments
  num_envs, steps = 3, 1100  # Every environment finishes one 1000-step episode.
  envs = environment_loop.LockstepEnvironments(
      [environments.load('cheetah', seed=s) for s in (5, 6, 7)], discount=0.99)
  obs_size, act_size = envs.observation.shape[1], 6
  layout = replay.TransitionLayout(obs_size, act_size)
  server = replay.make_server(obs_size, act_size, max_size=10_000, min_size=1)
  try:
    address = f'localhost:{server.port}'
    client = reverb.Client(address)
    adder = adders.ReverbTransitionAdder(client, replay.TABLE, layout)
    rng = np.random.default_rng(0)
    written, finished = [], []
    for _ in range(steps):
      first = envs.observation.copy()
      transitions, done = envs.step(rng.uniform(-1, 1, (num_envs, act_size)))
      np.testing.assert_array_equal(transitions.observation, first)
      adder.add_batch(transitions)
      written.append(transitions)
      finished += done
    adder.close()
    assert client.server_info()[replay.TABLE].current_size == num_envs * steps
    assert len(finished) == num_envs and all(f['episode_length'] == 1000 for f in finished)
    for i, f in enumerate(finished):  # Environments end in order: one row each.
      costs = [float(w.cost[i]) for w in written[:1000]]
      np.testing.assert_allclose(f['episode_cost'], sum(costs), rtol=1e-5)
    # After the last step of an episode the environment restarted: the next transition
    # starts from a new first observation, not from the last next_observation.
    assert not np.array_equal(written[1000].observation[0], written[999].next_observation[0])
    assert all(np.array_equal(written[t + 1].observation, written[t].next_observation)
               for t in range(999))
    recorded = {_key(types.Transition(*[np.asarray(f)[i] for f in w]))
                for w in written for i in range(num_envs)}
    assert len(recorded) == num_envs * steps
    seen = _sample_all(address, batch_size=512, num_batches=4, layout=layout)
    assert all(_key(t) in recorded for t in seen)
  finally:
    server.stop()
    envs.close()


def test_n_step_transitions_sum_rewards_and_costs_and_end_with_the_episode():
  gamma = 0.9
  n_step = adders.NStepTransitions(num_envs=2, n=3, gamma=gamma)

  def step(t, last_discount=1.0):
    """Step t of both environments: env 0 rewards t, env 1 rewards 10 t; cost r / 100."""
    obs = np.array([[t], [10 * t]], np.float32)
    reward = np.array([t, 10 * t], np.float32)
    return types.Transition(obs, np.zeros((2, 1), np.float32), reward, reward / 100,
                            np.array([1.0, last_discount], np.float32), obs + 1)

  assert len(n_step.add(step(0), []).reward) == 0
  assert len(n_step.add(step(1), []).reward) == 0
  out = n_step.add(step(2), [])  # The first full windows: steps 0, 1, 2 of each env.
  np.testing.assert_allclose(out.reward, [0 + gamma * 1 + gamma**2 * 2,
                                          10 * (0 + gamma * 1 + gamma**2 * 2)], rtol=1e-6)
  np.testing.assert_allclose(out.cost, out.reward / 100, rtol=1e-5)
  np.testing.assert_allclose(out.discount, [gamma**2, gamma**2], rtol=1e-6)
  np.testing.assert_array_equal(out.observation[:, 0], [0, 0])
  np.testing.assert_array_equal(out.next_observation[:, 0], [3, 21])  # The last step's s'.
  # Env 1 reaches a terminal state at step 3: its windows from steps 1, 2, 3 all end there
  # with discount 0 (no bootstrap); env 0 goes on with one window.
  out = n_step.add(step(3, last_discount=0.0), [1])
  assert list(out.observation[:, 0]) == [1, 10, 20, 30]
  np.testing.assert_allclose(out.reward[1:], [10 + 20 * gamma + 30 * gamma**2,
                                              20 + 30 * gamma, 30], rtol=1e-6)
  np.testing.assert_array_equal(out.discount[1:], [0, 0, 0])
  np.testing.assert_allclose(out.discount[0], gamma**2, rtol=1e-6)


def test_one_step_transitions_pass_through_unchanged():
  n_step = adders.NStepTransitions(num_envs=3, n=1, gamma=0.99)
  batch = types.Transition(*(np.full((3, 2), v, np.float32) for v in range(6)))
  assert n_step.add(batch, [0]) is batch
