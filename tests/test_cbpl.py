"""CBPL: the game's pure pieces, and the whole schedule on the tiny CMDP (tests/tiny_cmdp.py).

The learning test runs every phase (CVAE, then K rounds of a BCQ best response and FQE)
with one-layer networks and the tiny-CVAE settings of tests/test_bcq_lag.py (beta 0.1 keeps
both action dimensions encoded). The learner's limit is 0.29, under the CMDP's 0.3: the
game's mixture meets the limit it is given up to O(1 / K) and FQE's error.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tiny_cmdp
from cpq_acme.utils import checkpointing
from cpq_acme.agents import cbpl
from cpq_acme.agents.cbpl import learning
from cpq_acme.agents.cbpl import losses

LIMIT = 0.29
ROUNDS = 8
_TINY = dict(actor_hidden=(32,), critic_hidden=(32,), cvae_hidden=(32,), fqe_hidden=(32,),
             beta=0.1, batch_size=128, num_sampled_actions=5, num_eval_actions=5, tau=0.02,
             updates_per_call=50, actor_learning_rate=3e-3, critic_learning_rate=3e-3,
             cvae_learning_rate=3e-3, fqe_learning_rate=3e-3, fqe_tau=0.05,
             fqe_estimate_rate=0.05, cvae_steps=300, num_rounds=ROUNDS,
             best_response_steps=250, fqe_steps=150, multiplier_bound=8.0,
             eg_learning_rate=2.0, cost_threshold=LIMIT)


# --- The game's pieces ---------------------------------------------------------------------

def test_multiplier_lies_in_zero_to_the_bound():
  np.testing.assert_allclose(losses.multiplier(jnp.zeros(()), 8.0), 4.0)  # B / 2 at theta 0.
  values = [float(losses.multiplier(jnp.asarray(t), 8.0)) for t in (-30.0, -1.0, 1.0, 30.0)]
  assert values == sorted(values) and 0.0 <= values[0] < 1e-6 and 8.0 - 1e-5 < values[-1] <= 8.0
  np.testing.assert_allclose(losses.multiplier(jnp.asarray(1.0), 5.0), 5.0 / (1.0 + np.exp(-1.0)),
                             rtol=1e-6)


def test_exponentiated_gradient_raises_lambda_on_violation():
  theta = jnp.zeros(())
  up = losses.eg_update(theta, losses.violation(jnp.asarray(30.0), 20.0, True), 1.0)
  down = losses.eg_update(theta, losses.violation(jnp.asarray(10.0), 20.0, True), 1.0)
  np.testing.assert_allclose(up, 0.5)
  np.testing.assert_allclose(down, -0.5)
  np.testing.assert_allclose(losses.violation(jnp.asarray(30.0), 20.0, False), 10.0)
  assert losses.multiplier(up, 8.0) > 4.0 > losses.multiplier(down, 8.0)


def test_best_response_target_and_reward():
  np.testing.assert_allclose(
      losses.lagrangian_reward(jnp.array([1.0, 2.0]), jnp.array([0.5, 1.0]), 2.0), [0.0, 0.0])
  next_q = jnp.array([[[1.0, 4.0], [3.0, 0.0]],    # critic 1: [n=2 candidates, B=2]
                      [[2.0, 4.0], [1.0, 0.0]]])   # critic 2
  # Soft clipped min per candidate: [[1.25, 4], [1.5, 0]]; best candidate per state.
  y = losses.bcq_target(jnp.array([1.0, 1.0]), jnp.array([1.0, 0.0]), 0.5, next_q, 0.75)
  np.testing.assert_allclose(y, [1.0 + 0.5 * 1.5, 1.0])  # No bootstrap at the terminal.


def test_duality_gap():
  mask = jnp.array([1.0, 0.0])
  # One feasible iterate at the limit: the game is solved.
  gap, r, c = losses.duality_gap(jnp.array([1.0, 9.0]), jnp.array([0.3, 9.0]),
                                 jnp.array([1.0, 9.0]), mask, 0.3, 8.0)
  assert float(gap) == pytest.approx(0.0, abs=1e-6)
  assert (float(r), float(c)) == pytest.approx((1.0, 0.3))
  # An unsafe mixture: the dual player's best answer is lambda = B.
  gap, _, _ = losses.duality_gap(jnp.array([1.0, 2.0]), jnp.array([0.5, 0.1]),
                                 jnp.array([1.0, 2.0]), jnp.ones(2), 0.3, 8.0)
  # R_hat 1.5, C_hat 0.3: dual 1.5; lambda_hat 1.5: L = 1 - 0.3 = 0.7 and 2 + 0.3 = 2.3.
  assert float(gap) == pytest.approx(2.3 - 1.5, rel=1e-5)


def test_the_game_against_a_bang_bang_best_response_averages_to_the_limit():
  # The tiny CMDP's exact best response: a0 = -0.8 (cost 0.1, reward 0.2) once lambda >= 2,
  # else a0 = 0.8 (cost 0.9, reward 1.8). The uniform mixture of the iterates must
  # approach the limit 0.3, and the duality gap must shrink.
  rounds = 200

  def play(theta, _):
    lam = losses.multiplier(theta, 8.0)
    cost = jnp.where(lam >= 2.0, 0.1, 0.9)
    theta = losses.eg_update(theta, losses.violation(cost, 0.3, True), 0.5)
    return theta, (lam, cost, 2.0 * cost)

  _, (lambdas, costs, rewards) = jax.lax.scan(play, jnp.zeros(()), None, length=rounds)
  gap = jax.jit(lambda mask: losses.duality_gap(rewards, costs, lambdas, mask, 0.3, 8.0)[0])
  first = gap((jnp.arange(rounds) < 2).astype(jnp.float32))
  last = gap(jnp.ones(rounds))
  assert abs(float(jnp.mean(costs)) - 0.3) < 0.01
  assert 0.0 <= float(last) < 0.5 * float(first)


def test_config_checks_and_schedule():
  config = cbpl.CBPLConfig(cost_threshold=20.0)
  assert config.total_updates() == 500_000
  with pytest.raises(cbpl.CBPLConfigError, match='num_rounds must be >= 1'):
    cbpl.CBPLConfig(num_rounds=0)
  builder = cbpl.CBPLBuilder(cbpl.CBPLConfig(**{**_TINY, 'cost_threshold': None}), 2, 2)
  with pytest.raises(cbpl.CBPLConfigError, match='cost_threshold is None'):
    builder.make_learner(iter([]), jax.random.PRNGKey(0))


# --- The whole schedule on the tiny CMDP ---------------------------------------------------

class _Replayable:
  """An iterator whose next batches can be set (to replay one after a restore)."""

  def __init__(self, iterator):
    self._iterator = iterator
    self.queue = []
    self.served = 0

  def __iter__(self):
    return self

  def __next__(self):
    self.served += 1
    return self.queue.pop(0) if self.queue else next(self._iterator)


@functools.lru_cache(maxsize=None)
def _trained():
  config = cbpl.CBPLConfig(**_TINY)
  builder = cbpl.CBPLBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  iterator = _Replayable(tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(20_000, seed=0),
                                                 builder.iterator_batch_size, seed=0))
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  initial = learner.get_variables(['policy'])[0]
  phases, checkpoint = [], None
  while learner.phase() != 'done':
    phases.append(learner.phase())
    if len(phases) == 17:  # Inside round 2's best response: keep a state to restore.
      checkpoint = (learner.save(), next(iterator))
      iterator.queue.append(checkpoint[1])
      checkpoint = checkpoint + (learner.step(),)
      continue
    learner.step()
  return builder, learner, iterator, initial, phases, checkpoint


def _member_scores(builder, mixture):
  member = jax.jit(builder.make_iterate_policy())
  scores = []
  for j in range(builder.config.num_rounds):
    params = jax.tree_util.tree_map(lambda x: x[j], mixture['members'])
    scores.append(tiny_cmdp.score_policy(
        lambda obs: np.asarray(member(params, jax.random.PRNGKey(j), jnp.asarray(obs)))))
  return scores


@pytest.mark.slow
def test_schedule_runs_every_phase_in_order_then_stops():
  builder, learner, iterator, initial, phases, _ = _trained()
  config = builder.config
  br, ev = config.calls(config.best_response_steps), config.calls(config.fqe_steps)
  expected = ['cvae'] * config.calls(config.cvae_steps) + (
      ['best_response'] * br + ['evaluation'] * ev) * ROUNDS
  assert phases == expected
  assert int(learner.state.steps) == config.total_updates()
  assert int(learner.state.num_iterates) == ROUNDS
  served = iterator.served
  metrics = learner.step()  # After the schedule: no update, no batch.
  assert iterator.served == served and int(learner.state.steps) == config.total_updates()
  assert set(learning.METRICS) <= set(metrics) and float(metrics['round']) == ROUNDS
  # Before the first round ended, the best response in progress was the only member.
  np.testing.assert_allclose(initial['weights'], np.eye(ROUNDS)[0])


@pytest.mark.slow
def test_mixture_of_iterates_is_safe_in_support_and_fqe_tracks_the_iterates():
  builder, learner, _, _, _, _ = _trained()
  mixture, values = learner.get_variables(['policy', 'iterate_values'])
  weights = np.asarray(mixture['weights'])
  np.testing.assert_allclose(weights, np.full(ROUNDS, 1.0 / ROUNDS), rtol=1e-6)
  scores = _member_scores(builder, mixture)
  cost = float(np.dot(weights, [s['mean_cost'] for s in scores]))
  reward = float(np.dot(weights, [s['mean_reward'] for s in scores]))
  assert cost <= tiny_cmdp.THRESHOLD, (cost, scores)
  assert reward > 0.45, (reward, scores)   # The safest supported action earns <= 0.325.
  assert max(s['off_support'] for s in scores) == 0.0, scores
  # FQE's cost value of each iterate is close to its true cost.
  np.testing.assert_allclose(values['cost'], [s['mean_cost'] for s in scores], atol=0.03)
  # The online learner: lambda rose after each round above the limit, fell after each below.
  lam, costs = np.asarray(values['multiplier']), np.asarray(values['cost'])
  np.testing.assert_array_equal(np.diff(lam) > 0, costs[:-1] > LIMIT)
  assert float(values['duality_gap']) >= 0.0
  # The evaluation policy draws one member per episode and acts in the action box.
  policy = builder.make_evaluation_policy()
  members = policy.init(mixture, jax.random.PRNGKey(0), 64)
  assert members.shape == (64,) and int(jnp.max(members)) < ROUNDS
  actions = policy.act(mixture, members, jax.random.PRNGKey(1), jnp.zeros((64, 2)))
  assert actions.shape == (64, 2) and float(jnp.max(jnp.abs(actions))) <= 1.0


@pytest.mark.slow
def test_restore_resumes_the_same_phase_and_update(tmp_path):
  _, learner, iterator, _, _, (saved, batch, first) = _trained()
  ckpt = checkpointing.Checkpointer(str(tmp_path))
  ckpt.save(0, saved)
  _, restored, _ = ckpt.restore_latest()
  final = learner.save()
  try:
    learner.restore(restored)
    assert learner.phase() == 'best_response'
    assert int(learner.state.num_iterates) == 1
    iterator.queue.append(batch)
    second = learner.step()
    for name in first:
      np.testing.assert_allclose(first[name], second[name], rtol=1e-5, err_msg=name)
  finally:
    learner.restore(final)  # The other tests share this learner.
  assert learner.phase() == 'done'


def test_the_schedule_scaled_to_a_budget_keeps_its_rounds_and_fills_it():
  from cpq_acme.utils import config_utils
  from cpq_acme.agents.cbpl import config as cbpl_config
  defaults = cbpl.CBPLConfig(cost_threshold=25.0)
  assert defaults.total_updates() == 500_000
  for steps in (100_000, 500_000, 30_000):
    scaled = config_utils.override(defaults, cbpl_config.scaled_schedule(steps))
    assert scaled.num_rounds == defaults.num_rounds
    assert scaled.total_updates() == steps, (steps, scaled)
    if steps == 100_000:
      assert (scaled.cvae_steps, scaled.best_response_steps, scaled.fqe_steps) == (
          10_000, 7_000, 2_000)
  # The overrides as launch/local.py reports them read back as the same overrides.
  overrides = cbpl_config.scaled_schedule(100_000)
  assert config_utils.parse_overrides([config_utils.format_overrides(overrides)]) == overrides
