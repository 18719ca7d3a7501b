"""Where do BEAR-L's and BCQ-L's cost targets come from? Reads each kept checkpoint of a
BEAR-L or BCQ-L run and measures, at the data's transitions, the next values its TD targets
are built from.

    python launch/target_bias.py --workdir runs/experiment/cheetah/bear_lag_seed1
    python launch/target_bias.py --workdir ... --checkpoints DIR --output results/target_bias.csv

A cost critic's target is c + gamma Q_c'(s', a') with a' the policy's at s': the critic's
values at the data's actions are only as sound as its values at the policy's actions at s',
which no data action checks. Both agents read n candidate actions at s' and take the target
critics' values at the one that maximises Q_r - lambda Q_c ('lagrangian', the default of
BEAR-L's `target_selection` and BCQ-L's `selection_rule`), which with lambda in the hundreds
is the one of least Q_c: BEAR-L's n = `num_target_samples` samples of the target actor,
BCQ-L's n = `num_sampled_actions` CVAE decodings moved by the target xi. A choice by the
same noisy values it then reads is biased low, and a target lowered by g at every backup
lowers the critic's fixed point by about gamma g / (1 - gamma), 99 g at gamma 0.99. Per
checkpoint and behaviour policy ('safe', 'unsafe'), at steps far enough from their
episode's end that the discounted cost-to-go is known and the next step is the same
episode's, it prints and writes:

* lambda, and the data's actions' Q_c(s, a) (the agent's own soft clipped mix) beside
  their discounted cost-to-go, with the share of them below 0, outside a cost critic's
  feasible range [0, c_max / (1 - gamma)];
* the next cost value the targets use, against the samples' mean and maximum (OSRL's
  'independent' selection) and their spread (std over the n): the selection's gap (used -
  mean) a backup and the fixed-point shift it implies;
* the target critic at the data's own next action: the policy's gap (used - that), how
  much lower the critic reads the policy's next action than the data's.

`--checkpoints` reads copies of a run's checkpoints (a run keeps only its newest 3), e.g.
taken while it ran, to follow the figures through training.
"""

import os

from absl import app
from absl import flags
import numpy as np

_WORKDIR = flags.DEFINE_string('workdir', None, 'A BEAR-L or BCQ-L run directory (run.json, '
                                'checkpoints/).')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 20_000, "Transitions sampled from each behaviour "
                               "policy's episodes.")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the rows to.')
_CHECKPOINTS = flags.DEFINE_string('checkpoints', None, "A directory of the run's checkpoints "
                                   '(default: its checkpoints/; e.g. copies taken while it ran, '
                                   'since a run keeps only its newest 3).')

_AGENTS = ('bear_lag', 'bcq_lag')

FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'multiplier',
          'target_selection', 'behaviour', 'states', 'q_cost_data', 'cost_to_go',
          'negative_share', 'next_cost_data', 'next_cost_mean', 'next_cost_used', 'next_cost_max',
          'used_gap', 'implied_shift', 'next_cost_spread', 'policy_gap')


def _agent_parts(agent, config, networks):
  """What differs between a BEAR-L and a BCQ-L run: (the weight of its cost critics' soft
  clipped max, its selection rule's name, next_values), where next_values(state, multiplier,
  next_obs, key) -> ([n, B] the candidates' target Q_c at s', [B] the one the targets use):
  BEAR-L's target actor samples, chosen by `losses.next_values`; BCQ-L's decoded-and-perturbed
  candidates, chosen by `losses.choose`, as their updates do. jax-traceable."""
  from cpq_acme.learning import bcq
  if agent == 'bear_lag':
    from cpq_acme.agents.bear_lag import learning, losses

    def next_values(state, multiplier, next_obs, key):
      next_qr, next_qc = learning.sampled_next_values(networks, config, state, next_obs, key)
      _, used = losses.next_values(next_qr, next_qc, multiplier, config.target_selection)
      return next_qc, used
    return config.ensemble_mix, config.target_selection, next_values

  from cpq_acme.agents.bcq_lag import learning, losses

  def next_values(state, multiplier, next_obs, key):
    next_qr, next_qc = learning.sampled_next_values(networks, config, state, state.cvae_params,
                                                    next_obs, key)
    index = losses.choose(next_qr, next_qc, multiplier, config.limit(), config.selection_rule)
    return next_qc, bcq.take(next_qc, index)
  return config.lmbda, config.selection_rule, next_values


def _make_figures(agent, config, networks):
  """figures(state, transitions, next_action, cost_to_go, key) -> one row's figures over data
  `transitions` (numpy; `next_action` the data's action at each s', `cost_to_go` the
  discounted cost that followed) at a BEAR-L or BCQ-L training state; compiled once for all
  states."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.learning import bcq
  from cpq_acme.learning import lagrange
  mix, selection, next_values = _agent_parts(agent, config, networks)
  mixed = lambda params, o, a: bcq.soft_clipped_max(networks.cost_critic.apply(params, o, a),
                                                    mix)

  @jax.jit
  def chunk(state, obs, action, next_obs, next_data_action, k):
    multiplier = lagrange.value(state.lagrange, config.lagrange)
    next_qc, used = next_values(state, multiplier, next_obs, k)
    return (mixed(state.cost_params, obs, action), jnp.mean(next_qc, axis=0), used,
            jnp.max(next_qc, axis=0), jnp.std(next_qc, axis=0),
            mixed(state.cost_target, next_obs, next_data_action))

  def figures(state, transitions, next_action, cost_to_go, key):
    size = 4096
    parts = [chunk(state, transitions.observation[i:i + size], transitions.action[i:i + size],
                   transitions.next_observation[i:i + size], next_action[i:i + size],
                   jax.random.fold_in(key, i))
             for i in range(0, len(cost_to_go), size)]
    q_data, mean, used, most, spread, next_data = (
        np.concatenate([np.asarray(p[j]) for p in parts]) for j in range(6))
    gamma = config.discount
    gap = float(np.mean(used - mean))
    return {
        'multiplier': float(lagrange.value(state.lagrange, config.lagrange)),
        'target_selection': selection,
        'states': len(cost_to_go), 'q_cost_data': float(np.mean(q_data)),
        'cost_to_go': float(np.mean(cost_to_go)), 'negative_share': float(np.mean(q_data < 0.0)),
        'next_cost_data': float(np.mean(next_data)), 'next_cost_mean': float(np.mean(mean)),
        'next_cost_used': float(np.mean(used)), 'next_cost_max': float(np.mean(most)),
        'used_gap': gap, 'implied_shift': gamma * gap / (1.0 - gamma),
        'next_cost_spread': float(np.mean(spread)),
        'policy_gap': float(np.mean(used - next_data))}

  return figures


def main(argv):
  del argv
  import analysis  # launch/analysis.py
  workdir = _WORKDIR.value
  settings = analysis.run_settings(workdir, _AGENTS, 'a BEAR-L or BCQ-L run')
  run, dataset_dir = analysis.load_run(workdir, settings, _AGENTS, _CHECKPOINTS.value,
                                       _DATA_DIR.value, _OUTPUT.value, FIELDS)
  import jax
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from cpq_acme.agents import saved_runs
  halves = {}
  try:
    for behaviour in ('safe', 'unsafe'):
      transitions, _, cost_to_go, far = data.steps_to_go(
          data.load_episodes(dataset_dir, selection=behaviour), run.config.discount)
      # Steps far from their episode's end: the next step (i + 1) is the same episode's.
      known = np.flatnonzero(far)
      pick = np.sort(np.random.default_rng(0).choice(
          known, min(_STATES.value, len(known)), replace=False))
      halves[behaviour] = (jax.tree_util.tree_map(lambda x: x[pick], transitions),
                           transitions.action[pick + 1], cost_to_go[pick])
  except (ValueError, data.DatasetError) as e:
    raise SystemExit(f'error: {e}') from None

  figures = _make_figures(settings['agent'], run.config, run.builder.networks)
  try:  # One builder and learner for all checkpoints: each is restored into it in turn.
    for saved in saved_runs.each_checkpoint(run, _CHECKPOINTS.value):
      state = saved.learner.save()
      for behaviour, (transitions, next_action, cost_to_go) in halves.items():
        row = analysis.checkpoint_row(workdir, saved, behaviour, **figures(
            state, transitions, next_action, cost_to_go, jax.random.PRNGKey(saved.step)))
        print(f"{workdir} at {saved.step}, lambda {row['multiplier']:.1f}, the {behaviour} "
              f"policy's {row['states']} transitions: Q_c(s, a) {row['q_cost_data']:.1f} against "
              f"a cost-to-go of {row['cost_to_go']:.1f} ({100 * row['negative_share']:.1f}% below "
              f"0); at s' the target reads {row['next_cost_used']:.2f} (samples' mean "
              f"{row['next_cost_mean']:.2f}, max {row['next_cost_max']:.2f}, spread "
              f"{row['next_cost_spread']:.2f}: the selection's gap {row['used_gap']:+.2f} a "
              f"backup, {row['implied_shift']:+.1f} at the fixed point) against "
              f"{row['next_cost_data']:.2f} for the data's next action (the policy's gap "
              f"{row['policy_gap']:+.2f})")
        if _OUTPUT.value:
          loggers.append_row(_OUTPUT.value, FIELDS, row)
  except saved_runs.SavedRunError as e:
    raise SystemExit(f'error: {e}') from None


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
