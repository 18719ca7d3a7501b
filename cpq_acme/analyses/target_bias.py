"""Where the cost targets of an agent that picks among candidates at s' (BEAR-L, BCQ-L) come
from: per kept checkpoint and behaviour policy, at the data's transitions, the next values its
TD targets are built from. The command line and what the figures mean:
`launch/analyses/target_bias.py`.

What differs between the agents (how their targets pick a candidate, the weight of their
cost critics' soft clipped max) is in each agent's package (`analysis.target_bias_parts`),
reached through the registry; the agents are those with the analysis 'target_bias'.
"""

import numpy as np

from cpq_acme.agents import registry
from cpq_acme.analyses import common

ANALYSIS = 'target_bias'

FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'multiplier',
          'target_selection', 'behaviour', 'states', 'q_cost_data', 'cost_to_go',
          'negative_share', 'next_cost_data', 'next_cost_mean', 'next_cost_used', 'next_cost_max',
          'used_gap', 'implied_shift', 'next_cost_spread', 'policy_gap')


def agents():
  """The agents whose runs this analysis reads."""
  return registry.agents_for(ANALYSIS)


def make_figures(agent, config, networks):
  """figures(state, transitions, next_action, cost_to_go, key) -> one row's figures over data
  `transitions` (numpy; `next_action` the data's action at each s', `cost_to_go` the
  discounted cost that followed) at a training state of `agent`; compiled once for all
  states."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.learning import bcq
  from cpq_acme.learning import lagrange
  mix, selection, next_values = registry.analysis_hooks(agent).target_bias_parts(config,
                                                                                 networks)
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


def behaviour_transitions(dataset, discount, num_states):
  """{behaviour: (transitions, the data's next actions, discounted costs-to-go)}: up to
  `num_states` of each behaviour's steps (the safe and unsafe halves of `dataset`, a
  `common.RunDataset`) far enough from their episode's end that the cost-to-go is known and
  the next step (i + 1) is the same episode's."""
  import jax
  from cpq_acme.datasets import data
  halves = {}
  try:
    for behaviour in common.BEHAVIOURS:
      transitions, _, cost_to_go, far = data.steps_to_go(
          dataset.episodes(behaviour), discount)
      known = np.flatnonzero(far)
      pick = np.sort(np.random.default_rng(0).choice(
          known, min(num_states, len(known)), replace=False))
      halves[behaviour] = (jax.tree_util.tree_map(lambda x: x[pick], transitions),
                           transitions.action[pick + 1], cost_to_go[pick])
  except (ValueError, data.DatasetError) as e:
    raise common.AnalysisError(str(e)) from None
  return halves


def rows(workdir, run, halves, checkpoints=None):
  """The rows (`FIELDS`) of each checkpoint of `run` (restored in turn into its one learner)
  and behaviour, in order."""
  import jax
  from cpq_acme.agents import saved_runs
  figures = make_figures(run.agent, run.config, run.builder.networks)
  for saved in saved_runs.each_checkpoint(run, checkpoints):
    state = saved.learner.save()
    for behaviour, (transitions, next_action, cost_to_go) in halves.items():
      yield common.checkpoint_row(workdir, saved, behaviour, **figures(
          state, transitions, next_action, cost_to_go, jax.random.PRNGKey(saved.step)))


def analyse(workdir, data_dir=None, num_states=20_000, output=None, checkpoints=None):
  """What `launch/analyses/target_bias.py` does: the rows of the run of `workdir` at each
  of its checkpoints (or those of `checkpoints`), printed as they come and appended to
  `output` (a table of other fields is refused before the work)."""
  names = agents()
  settings = common.run_settings(workdir, names, common.run_description(names))
  run, dataset = common.load_run(workdir, settings, names, checkpoints, data_dir, output,
                                 FIELDS)
  halves = behaviour_transitions(dataset, run.config.discount, num_states)
  return common.report_rows(rows(workdir, run, halves, checkpoints), line, output, FIELDS)


def line(row) -> str:
  """One row's figures, in words."""
  return (f"{row['run']} at {row['learner_steps']}, lambda {row['multiplier']:.1f}, the "
          f"{row['behaviour']} policy's {row['states']} transitions: Q_c(s, a) "
          f"{row['q_cost_data']:.1f} against a cost-to-go of {row['cost_to_go']:.1f} "
          f"({100 * row['negative_share']:.1f}% below 0); at s' the target reads "
          f"{row['next_cost_used']:.2f} (samples' mean {row['next_cost_mean']:.2f}, max "
          f"{row['next_cost_max']:.2f}, spread {row['next_cost_spread']:.2f}: the selection's "
          f"gap {row['used_gap']:+.2f} a backup, {row['implied_shift']:+.1f} at the fixed "
          f"point) against {row['next_cost_data']:.2f} for the data's next action (the "
          f"policy's gap {row['policy_gap']:+.2f})")
