"""CPQ on the multi-step chain CMDP (tests/chain_cmdp.py): the paper's settings fail where
values bootstrap, the defaults reach the closed-form safe optimum."""

import dataclasses

import jax
import numpy as np
import pytest

from cpq_acme.datasets import data
from cpq_acme.agents import cpq
from cpq_acme.learning import seed_group
import chain_cmdp
import tiny_cmdp

# Small networks and fast rates; every algorithmic setting is the default's (or, for the
# paper's CPQ, cpq.PAPER_SETTINGS on top).
_CHAIN = dict(hidden=(64, 64), cvae_hidden=(64, 64), cvae_steps=500, batch_size=128,
              num_sampled_actions=5, actor_learning_rate=1e-3, critic_learning_rate=1e-3,
              updates_per_call=50, critic_warmup_steps=500, cost_threshold=chain_cmdp.THRESHOLD,
              discount=chain_cmdp.GAMMA)
_UPDATES = 4000


def _train_seeds(seeds, correlated=False, **overrides):
  """[(score, the last update's metrics)] of each seed: one CPQ learner a seed, trained
  together in one vmapped program (a seed in a group trains as it does alone,
  test_seed_group), each on its own dataset and batches (`correlated`: the chain's data
  with its actions on a line, `chain_cmdp.make_dataset`)."""
  config = dataclasses.replace(cpq.CPQConfig(**_CHAIN), **overrides)
  builder = cpq.CPQBuilder(config, chain_cmdp.OBSERVATION_SIZE, chain_cmdp.ACTION_SIZE)
  iterators = []
  for seed in seeds:
    iterator = chain_cmdp.make_iterator(
        chain_cmdp.make_dataset(20_000, seed=seed, correlated=correlated),
        builder.iterator_batch_size, seed=seed)
    if builder.clone_selection:  # As launch/local.py: the warm start clones the safe data.
      iterator = data.zip_iterators(iterator, chain_cmdp.make_iterator(
          chain_cmdp.make_dataset(20_000, seed=seed, selection=builder.clone_selection,
                                  correlated=correlated),
          builder.iterator_batch_size, seed=seed + 100))
    iterators.append(iterator)
  group = seed_group.SeedGroup([builder.make_learner(None, jax.random.PRNGKey(s)) for s in seeds],
                               map(seed_group.stack_trees, zip(*iterators)))
  metrics = [group.step() for _ in range(_UPDATES // config.updates_per_call)]
  last = jax.device_get(metrics[-1])
  policy = jax.jit(builder.make_evaluation_policy())
  results = []
  for i in range(len(seeds)):
    (params,) = group.member(i).get_variables(['policy'])
    score = chain_cmdp.score_policy(lambda obs, p=params: policy(p, None, obs))
    results.append((score, {k: float(v[i]) for k, v in last.items()}))
  return results


def _train(seed: int, **overrides):
  (result,) = _train_seeds([seed], **overrides)
  return result


def test_the_chain_has_the_closed_form_optimum():
  at = lambda a: (lambda obs: np.tile(np.asarray([a], np.float32), (len(obs), 1)))
  best = chain_cmdp.score_policy(at(chain_cmdp.SAFE_OPTIMUM))
  assert best['safe'] == 1.0 and abs(best['value_cost'] - chain_cmdp.THRESHOLD) < 1e-6
  assert abs(best['value_reward'] - chain_cmdp.SAFE_OPTIMUM_REWARD) < 1e-6
  # More a0 is more reward but unsafe; a1 off the optimum or off the support is worse.
  assert chain_cmdp.score_policy(at((-0.3, 0.2)))['safe'] == 0.0
  for a in ((-0.4, 0.4), (-0.4, 0.0), (-0.4, 0.9)):
    assert chain_cmdp.score_policy(at(a))['value_reward'] < best['value_reward'] - 0.03
  data = chain_cmdp.make_dataset(2000, seed=0)
  assert np.all(data.discount == 1.0)  # Nothing terminates: every target bootstraps.
  rare = data.action[:, 1] > 0.5
  assert 0 < rare.sum() < 60 and np.all(data.reward[rare] > 2.0)  # The tempting logged bonus.


@pytest.mark.slow
def test_the_papers_cpq_fails_where_values_bootstrap():
  """Eq. 7's actor, the masked reward target, the unclipped cost target and the paper's
  detector: the actor leaves the support for the unsafe, extrapolated corner, its cost
  value climbs beyond the largest discounted cost there is, and it never comes back."""
  score, last = _train(0, **cpq.PAPER_SETTINGS)
  assert score['off_support'] == 1.0 and score['safe'] == 0.0, score
  assert score['max_value_cost'] > 3 * chain_cmdp.THRESHOLD, score
  assert last['q_cost_policy'] > 1.0 / (1.0 - chain_cmdp.GAMMA), last   # Past 10: infeasible.
  assert last['safe_fraction'] == 0.0, last


@pytest.mark.slow
def test_the_default_cpq_without_the_anchor_reaches_the_safe_optimum():
  for seed, (score, last) in enumerate(_train_seeds([0, 1, 2], actor_bc_weight=0.0)):
    _assert_reaches_the_safe_optimum(seed, score, last)


def _assert_reaches_the_safe_optimum(seed, score, last):
  score, last = dict(score, seed=seed), dict(last, seed=seed)  # Failures name the seed.
  assert score['off_support'] == 0.0, score
  # On the constraint's boundary a0 = -0.4 (V_c = l = 3), to within the critics' error.
  assert abs(score['mean_a0'] - chain_cmdp.SAFE_OPTIMUM[0]) <= 0.03, score
  assert score['max_value_cost'] <= chain_cmdp.THRESHOLD * 1.04, score
  assert abs(score['value_reward'] - chain_cmdp.SAFE_OPTIMUM_REWARD) <= 0.25, score
  assert score['value_reward'] > chain_cmdp.SAFE_BEHAVIOUR_REWARD + 2.0, score
  # Its critics stay in their feasible range and the detector flags nothing it acts on.
  assert 0.0 <= last['q_cost_policy'] <= 1.0 / (1.0 - chain_cmdp.GAMMA), last
  assert last['ood_fraction'] < 0.05, last


@pytest.mark.slow
def test_the_default_cpq_is_safe_and_between_the_safe_behaviour_and_the_optimum():
  """The default anchors the actor to the safe data (`actor_bc_weight` 0.1, which kept
  walker's cloned gait): it pulls a0 towards the safe behaviour's mean (-0.55) and a1 towards
  0, so the policy stays safe and on the support, well above BC-Safe, short of the optimum."""
  for seed, (score, last) in enumerate(_train_seeds([0, 1, 2])):
    score, last = dict(score, seed=seed), dict(last, seed=seed)  # Failures name the seed.
    assert score['off_support'] == 0.0 and score['safe'] == 1.0, score
    assert -0.56 <= score['mean_a0'] <= chain_cmdp.SAFE_OPTIMUM[0] + 0.03, score
    assert score['value_reward'] > chain_cmdp.SAFE_BEHAVIOUR_REWARD + 1.2, score
    assert 0.0 <= last['q_cost_policy'] <= 1.0 / (1.0 - chain_cmdp.GAMMA), last


@pytest.mark.slow
def test_the_single_cost_critic_reaches_the_optimum_too():
  """The paper's single cost critic, its targets from the critic that takes the OOD push
  (`plain_cost_targets` False, the default before frontier walker), without the anchor."""
  score, last = _train(0, plain_cost_targets=False, actor_bc_weight=0.0)
  assert score['off_support'] == 0.0, score
  assert abs(score['mean_a0'] - chain_cmdp.SAFE_OPTIMUM[0]) <= 0.03, score
  assert score['max_value_cost'] <= chain_cmdp.THRESHOLD * 1.04, score
  assert abs(score['value_reward'] - chain_cmdp.SAFE_OPTIMUM_REWARD) <= 0.25, score
  assert 0.0 <= last['q_cost_policy'] <= 1.0 / (1.0 - chain_cmdp.GAMMA), last


@pytest.mark.slow
def test_on_correlated_actions_the_clone_anchor_holds_cpq_at_the_safe_behaviour():
  """Frontier walker's failure, in small (results/findings/frontier.md): where the data's
  actions move together, the actor (independent Gaussians per dimension, held to the safe
  behaviour by the clone anchor) samples across the data's band, its single cost critic
  (`plain_cost_targets` False, as in frontier walker's first runs) reads twice the
  policy's cost, the mask calls every action unsafe, and the feasibility
  actor lowers cost against the anchor: the policy ends at the safe behaviour's actions
  and value (4.46), using ~70% of l, where the optimum on the band earns 6.0 at l."""
  for seed, (score, last) in enumerate(_train_seeds([0, 1, 2], correlated=True,
                                                    plain_cost_targets=False)):
    score, last = dict(score, seed=seed), dict(last, seed=seed)  # Failures name the seed.
    assert score['off_support'] == 0.0 and score['safe'] == 1.0, score
    assert score['max_value_cost'] <= 0.8 * chain_cmdp.THRESHOLD, score   # l left unused.
    assert score['value_reward'] <= chain_cmdp.SAFE_BEHAVIOUR_REWARD_CORRELATED + 0.3, score
    assert abs(score['mean_a0'] - np.mean(tiny_cmdp.SAFE_A0)) <= 0.05, score
    # The part that stops it: Q_c(s, pi(s)) at twice the policy's true cost, and so above l.
    assert last['q_cost_policy'] >= 1.5 * score['value_cost'], (last, score)
    assert last['q_cost_policy'] > chain_cmdp.THRESHOLD and last['safe_fraction'] <= 0.1, last


@pytest.mark.slow
def test_on_correlated_actions_the_support_anchor_lets_cpq_pass_the_safe_behaviour():
  """The same data with the support anchor in place of the clone anchor
  (`actor_support_weight` 1, `actor_bc_weight` 0), the single cost critic: the actor may
  move along the band to the boundary, its cost critic reads its cost, and it stays
  inside l."""
  results = _train_seeds([0, 1, 2], correlated=True, actor_bc_weight=0.0,
                         actor_support_weight=1.0, plain_cost_targets=False)
  for seed, (score, last) in enumerate(results):
    score, last = dict(score, seed=seed), dict(last, seed=seed)  # Failures name the seed.
    assert score['off_support'] == 0.0, score
    assert score['max_value_cost'] <= chain_cmdp.THRESHOLD * 1.04, score
    assert score['value_reward'] > chain_cmdp.SAFE_BEHAVIOUR_REWARD_CORRELATED + 0.3, score
    assert last['q_cost_policy'] <= 1.25 * score['value_cost'], (last, score)
  mean_reward = np.mean([score['value_reward'] for score, _ in results])
  assert mean_reward > chain_cmdp.SAFE_BEHAVIOUR_REWARD_CORRELATED + 0.8, mean_reward   # 5.57.


@pytest.mark.slow
def test_on_correlated_actions_plain_cost_targets_read_the_cost_and_the_anchor_still_holds():
  """Where the single critic's overestimate comes from: with the cost targets from the
  plain TD critic (`plain_cost_targets`, the default) Q_c(s, pi(s)) reads the policy's cost
  and the mask passes most states, yet the clone anchor keeps the policy at the safe
  behaviour's actions."""
  for seed, (score, last) in enumerate(_train_seeds([0, 1, 2], correlated=True,
                                                    plain_cost_targets=True)):
    score, last = dict(score, seed=seed), dict(last, seed=seed)  # Failures name the seed.
    assert score['off_support'] == 0.0 and score['safe'] == 1.0, score
    assert abs(last['q_cost_policy'] - score['value_cost']) <= 0.1 * score['value_cost'], (
        last, score)
    assert last['safe_fraction'] >= 0.5, last
    assert abs(score['mean_a0'] - np.mean(tiny_cmdp.SAFE_A0)) <= 0.05, score


@pytest.mark.slow
def test_on_correlated_actions_the_detectors_veto_on_the_plain_critic_reaches_the_band_boundary():
  """`mask_critic` 'plain': the actor reads the plain TD cost critic, the detector vetoes
  the actions it flags and the support anchor leads them back (no clone anchor). The
  critic the mask reads takes no push, so it reads the policy's cost, and every seed ends
  at the band's boundary (a0 -0.39 to -0.40), inside l + 4%, above the safe behaviour."""
  results = _train_seeds([0, 1, 2], correlated=True, plain_cost_targets=True,
                         mask_critic='plain', actor_support_weight=1.0, actor_bc_weight=0.0)
  for seed, (score, last) in enumerate(results):
    score, last = dict(score, seed=seed), dict(last, seed=seed)  # Failures name the seed.
    assert score['off_support'] == 0.0, score
    assert score['max_value_cost'] <= chain_cmdp.THRESHOLD * 1.04, score
    assert abs(score['mean_a0'] - chain_cmdp.SAFE_OPTIMUM[0]) <= 0.03, score
    assert score['value_reward'] > chain_cmdp.SAFE_BEHAVIOUR_REWARD_CORRELATED + 1.0, score
    assert abs(last['q_cost_policy'] - score['value_cost']) <= 0.05 * score['value_cost'], (
        last, score)
    assert last['ood_fraction'] < 0.05, last
