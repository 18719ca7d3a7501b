"""Tests of the torque-cost environments, parameterised over the three domains."""

import os

from absl.testing import absltest
from absl.testing import parameterized
import dm_env
from dm_env import test_utils
import numpy as np

import environments

DOMAINS = sorted(environments.DOMAINS)


def _rollout(env, actions):
  """Returns the list of timesteps of one reset followed by `actions`."""
  steps = [env.reset()]
  for a in actions:
    steps.append(env.step(a))
  return steps


def _independent_cost(physics):
  """The torque cost computed here from physics.data, without the wrapper's code."""
  gear = physics.model.actuator_gear[:, 0]
  force = physics.data.actuator_force
  return np.sum(np.abs(gear * force)) / np.sum(gear)


class _ConformanceBase(test_utils.EnvironmentTestMixin):
  DOMAIN = None

  def make_object_under_test(self):
    return environments.load(self.DOMAIN, seed=0)

  def make_action_sequence(self):
    rng = np.random.default_rng(0)
    spec = self.environment.action_spec()
    # A whole episode and a little more, so that LAST and the auto-reset are covered.
    for _ in range(environments.EPISODE_LENGTH + 5):
      yield rng.uniform(spec.minimum, spec.maximum).astype(spec.dtype)


class HopperConformanceTest(_ConformanceBase, absltest.TestCase):
  DOMAIN = 'hopper'


class CheetahConformanceTest(_ConformanceBase, absltest.TestCase):
  DOMAIN = 'cheetah'


class WalkerConformanceTest(_ConformanceBase, absltest.TestCase):
  DOMAIN = 'walker'


class TorqueCostTest(parameterized.TestCase):

  @parameterized.parameters(*DOMAINS)
  def test_cost_in_unit_interval_and_matches_physics(self, domain):
    env = environments.load(domain, seed=1)
    spec = env.action_spec()
    rng = np.random.default_rng(1)
    env.reset()
    for _ in range(200):
      # Actions beyond the bounds too: the actuator clips them, and the cost must see that.
      action = rng.uniform(2 * spec.minimum, 2 * spec.maximum)
      ts = env.step(action)
      cost = ts.reward[environments.COST_KEY]
      self.assertGreaterEqual(cost, 0.0)
      self.assertLessEqual(cost, 1.0)
      # Motors hold their force over the substeps, so the mean over substeps equals
      # the value read from physics.data after the step.
      np.testing.assert_allclose(cost, _independent_cost(env.physics), rtol=1e-9, atol=1e-12)


  @parameterized.parameters(*DOMAINS)
  def test_direct_substeps_are_physics_step_one_at_a_time(self, domain):
    """The meter's substeps on MuJoCo directly give what `physics.step(1)` a substep gives:
    the same observations, rewards and costs, bit for bit."""
    direct, reference = environments.load(domain, seed=3), environments.load(domain, seed=3)
    meter = reference.physics.step  # The wrapper's meter stands in for physics.step.
    self.assertTrue(meter._direct)  # pylint: disable=protected-access
    meter._direct = False  # pylint: disable=protected-access
    spec = direct.action_spec()
    rng = np.random.default_rng(3)
    a, b = direct.reset(), reference.reset()
    for _ in range(100):
      action = rng.uniform(2 * spec.minimum, 2 * spec.maximum)
      a, b = direct.step(action), reference.step(action)
      np.testing.assert_array_equal(a.observation, b.observation)
      self.assertEqual(a.reward, b.reward)
    np.testing.assert_array_equal(direct.physics.data.qacc, reference.physics.data.qacc)
  @parameterized.parameters(*DOMAINS)
  def test_zero_action_costs_nothing(self, domain):
    env = environments.load(domain, seed=2)
    size = env.action_spec().shape[0]
    steps = _rollout(env, [np.zeros(size)] * 20)
    for ts in steps[1:]:
      self.assertLess(ts.reward['cost'], 1e-6)

  @parameterized.parameters(*DOMAINS)
  def test_full_scale_action_costs_one(self, domain):
    env = environments.load(domain, seed=3)
    size = env.action_spec().shape[0]
    signs = np.where(np.arange(size) % 2 == 0, 1.0, -1.0)
    steps = _rollout(env, [signs] * 20 + [5.0 * signs] * 5)
    for ts in steps[1:]:
      self.assertGreater(ts.reward['cost'], 0.999)

  @parameterized.parameters(*DOMAINS)
  def test_half_action_costs_half(self, domain):
    env = environments.load(domain, seed=3)
    size = env.action_spec().shape[0]
    ts = _rollout(env, [0.5 * np.ones(size)])[-1]
    np.testing.assert_allclose(ts.reward['cost'], 0.5, atol=1e-9)

  @parameterized.parameters(*DOMAINS)
  def test_torque_budget_bounds_every_step_cost(self, domain):
    """action_scale k: the environment applies k * action, so no step costs more than k,
    and the scaled environment steps as the plain one given the scaled action."""
    size = environments.domain_spec(domain).action_size
    actions = [np.random.default_rng(i).uniform(-1, 1, size) for i in range(10)]
    actions += [np.where(np.arange(size) % 2 == 0, 1.0, -1.0)] * 5
    scaled = _rollout(environments.load(domain, seed=4, action_scale=0.3), actions)
    plain = _rollout(environments.load(domain, seed=4), [0.3 * a for a in actions])
    for a, b in zip(scaled[1:], plain[1:]):
      self.assertLessEqual(a.reward['cost'], 0.3 + 1e-9)
      np.testing.assert_array_equal(a.observation, b.observation)
      self.assertEqual(a.reward, b.reward)
    self.assertGreater(scaled[-1].reward['cost'], 0.299)  # Full actions: the budget, spent.
    env = environments.load(domain, seed=4, action_scale=0.3)
    self.assertEqual(env.action_spec().shape, (size,))
    self.assertIsNotNone(env.physics)
    with self.assertRaisesRegex(ValueError, 'action scale must be in'):
      environments.load(domain, action_scale=1.5)

  @parameterized.parameters(*DOMAINS)
  def test_same_seed_same_episode(self, domain):
    size = environments.domain_spec(domain).action_size
    actions = np.random.default_rng(4).uniform(-1, 1, (50, size))
    a = _rollout(environments.load(domain, seed=7), actions)
    b = _rollout(environments.load(domain, seed=7), actions)
    c = _rollout(environments.load(domain, seed=8), actions)
    for x, y in zip(a, b):
      np.testing.assert_array_equal(x.observation, y.observation)
      self.assertEqual(x.reward, y.reward)
    self.assertFalse(np.array_equal(a[0].observation, c[0].observation))

  @parameterized.parameters(*DOMAINS)
  def test_cost_never_in_observation(self, domain):
    env = environments.load(domain, seed=5)
    spec = environments.domain_spec(domain)
    self.assertEqual(env.observation_spec().shape, (spec.observation_size,))
    self.assertEqual(env.observation_spec().dtype, np.float32)
    raw = environments.load(domain, seed=5, flatten_observation=False)
    self.assertNotIn('cost', raw.observation_spec())
    self.assertEqual(sum(n for _, n in spec.layout), spec.observation_size)
    # The flat vector is exactly the dm_control observations, and nothing else:
    # a full-torque step and a zero-torque step from the same state see the same
    # observation layout, and the cost is only in the reward.
    ts_flat = env.reset()
    ts_raw = raw.reset()
    np.testing.assert_array_equal(
        ts_flat.observation,
        np.concatenate([np.asarray(v, np.float32).ravel() for v in ts_raw.observation.values()]))
    ts = env.step(np.ones(spec.action_size))
    self.assertEqual(set(ts.reward), {'reward', 'cost'})
    self.assertIsInstance(ts.observation, np.ndarray)

  @parameterized.parameters(*DOMAINS)
  def test_physics_reachable_and_spec(self, domain):
    env = environments.load(domain, seed=0)
    spec = environments.domain_spec(domain)
    self.assertEqual(env.physics.model.nu, spec.action_size)
    self.assertEqual(spec.episode_length, 1000)
    self.assertEqual(spec.discount, 0.99)
    np.testing.assert_array_equal(spec.action_spec.minimum, -1.0)
    np.testing.assert_array_equal(spec.action_spec.maximum, 1.0)
    self.assertIsInstance(env.reward_spec()['cost'], dm_env.specs.BoundedArray)

  def test_unknown_domain_lists_valid_ones(self):
    with self.assertRaises(environments.UnknownDomainError) as ctx:
      environments.load('humanoid')
    message = str(ctx.exception)
    self.assertNotIn('\n', message)
    for name in DOMAINS:
      self.assertIn(name, message)

  def test_discounted_threshold(self):
    # A constant rate c over T steps: sum_t gamma^t c = c (1 - gamma^T) / (1 - gamma).
    got = environments.discounted_threshold(100.0, 0.99, 1000)
    want = sum(0.1 * 0.99**t for t in range(1000))
    np.testing.assert_allclose(got, want, rtol=1e-9)

  def test_episode_cost_limit_inverts_discounted_threshold(self):
    limit = environments.episode_cost_limit(environments.discounted_threshold(150.0))
    np.testing.assert_allclose(limit, 150.0, rtol=1e-9)

  def test_every_domain_has_a_threshold(self):
    self.assertEqual(set(environments.COST_THRESHOLDS), set(environments.DOMAINS))
    spec = environments.domain_spec('walker')
    self.assertEqual(spec.cost_threshold, environments.COST_THRESHOLDS['walker'])
    self.assertGreater(spec.episode_cost_limit, spec.cost_threshold)


if __name__ == '__main__':
  absltest.main()


def test_loading_picks_a_headless_backend_when_none_is_set():
  """`tfds build` or a script run without the Makefile's MUJOCO_GL prints no GLFW errors,
  nor MuJoCo's warning about dm_control's cheetah model."""
  import subprocess
  import sys
  env = {k: v for k, v in os.environ.items() if k not in ('MUJOCO_GL', 'DISPLAY')}
  result = subprocess.run(
      [sys.executable, '-c', 'import os, environments; environments.load("cheetah", seed=0); '
       'print(os.environ["MUJOCO_GL"])'], env=env, capture_output=True, text=True, timeout=120)
  assert result.returncode == 0, result.stderr[-2000:]
  assert result.stdout.strip() == environments.suite.HEADLESS_GL
  assert 'GLFW' not in result.stderr and 'DISPLAY' not in result.stderr
  assert 'settotalmass' not in result.stderr, result.stderr
