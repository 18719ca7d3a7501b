"""CAPS' heads one at a time: does the cheapest head fit l, and what does each head clone?

CAPS' switch keeps a run inside l only if some head's cost fits the budget (its
Assumption 1: the cost head alone is safe). For a CAPS run at its newest checkpoint, one
row a head:
* the head acting alone for the episodes of the evaluation the run logged there (its
  environment seeds): its return, cost and discounted cost, against the run's l and every
  l of `thresholds`;
* the critics' Q_r and Q_c of its action at those episodes' first states: what the switch
  reads against l at t = 0, beside the discounted cost that then followed (the cost
  critic's calibration for that head);
* at states of each behaviour's data (their own actions): the share of the head's
  regression weight on the safe behaviour's transitions (0.5 for an even number of states
  of each: the head clones the mixture; 1: only the safe data) and the weights' effective
  sample size over both, (sum w)^2 / (N sum w^2) (1: uniform weights, as behaviour cloning;
  near 0: a few transitions carry the weight), and the mean cost advantage A_c = Q_c - V_c
  on each behaviour's transitions (whose exp(-cost_beta A_c) is the cost head's weight).
The command line: `launch/analyses/caps_heads.py`.
"""

import numpy as np

from cpq_acme.agents import registry
from cpq_acme.analyses import common

ANALYSIS = 'caps_heads'

FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'head',
          'cost_threshold', 'episodes', 'episode_return', 'episode_cost', 'discounted_cost',
          'inside', 'start_q_reward', 'start_q_cost', 'weight_share_safe', 'weight_ess',
          'adv_cost_safe', 'adv_cost_unsafe', 'states')


def agents():
  """The agents whose runs this analysis reads."""
  return registry.agents_for(ANALYSIS)


def weight_figures(weights: np.ndarray, is_safe: np.ndarray):
  """([K] the share of each head's weight on the transitions where `is_safe`, [K] its
  effective sample size (sum w)^2 / (N sum w^2)) of `weights` [K, N]."""
  weights = np.asarray(weights, np.float64)
  total = weights.sum(axis=1)
  share = weights[:, np.asarray(is_safe, bool)].sum(axis=1) / total
  ess = total**2 / (weights.shape[1] * np.square(weights).sum(axis=1))
  return share, ess


def line(row) -> str:
  return (f"head {row['head']}: return {row['episode_return']:.1f}  discounted cost "
          f"{row['discounted_cost']:.2f} ({'inside' if row['inside'] else 'ABOVE'} "
          f"l = {row['cost_threshold']:g}) over {row['episodes']} episodes; at the first "
          f"states Q_r {row['start_q_reward']:.1f}, Q_c {row['start_q_cost']:.2f}; "
          f"{100 * row['weight_share_safe']:.0f}% of its weight on the safe data, "
          f"ESS {row['weight_ess']:.2f}")


def rows(workdir, run, halves, thresholds=()):
  """One row (`FIELDS`) a head of `run` (restored), with `halves` the behaviours' states and
  actions; `thresholds` add a row a head for each other l (the same episodes, judged
  against it)."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.agents import saved_runs
  hooks = registry.analysis_hooks(run.agent)
  networks, config = run.builder.networks, run.config
  (params,) = run.learner.get_variables(['policy'])
  names = ('reward_critic', 'cost_critic', 'reward_value', 'cost_value')
  variables = dict(zip(names, run.learner.get_variables(list(names))))
  obs = np.concatenate([halves[b][0] for b in common.BEHAVIOURS])
  action = np.concatenate([halves[b][1] for b in common.BEHAVIOURS])
  is_safe = np.concatenate([np.full(len(halves[b][0]), b == 'safe')
                            for b in common.BEHAVIOURS])
  weights = jax.jit(lambda v, o, a: hooks.data_weights(config, networks, v, o, a))(
      variables, jnp.asarray(obs), jnp.asarray(action))
  weights = jax.device_get(weights)
  share, ess = weight_figures(weights['weights'], is_safe)
  adv_cost = np.asarray(weights['adv_cost'])
  values = jax.jit(lambda p, o: hooks.head_values(networks, p, o))
  index = saved_runs.evaluation_index(run)
  limit = float(run.settings['cost_threshold'])
  for head in range(hooks.num_heads(config)):
    evaluator = saved_runs.evaluator(run, hooks.head_policy(networks, head), run.learner,
                                     record_steps=True)
    result = evaluator.run(index)
    first = np.stack([t.observation[0] for t in evaluator.last_trajectories])
    q_reward, q_cost = jax.device_get(values(params, jnp.asarray(first)))
    for threshold in (limit, *(float(t) for t in thresholds if float(t) != limit)):
      yield {'run': workdir, 'agent': run.agent, 'domain': run.domain, 'dataset': run.dataset,
             'seed': run.seed, 'learner_steps': run.step, 'head': head,
             'cost_threshold': threshold, 'episodes': len(evaluator.last_trajectories),
             'episode_return': result['episode_return'],
             'episode_cost': result['episode_cost'],
             'discounted_cost': result['discounted_cost'],
             'inside': bool(result['discounted_cost'] <= threshold),
             'start_q_reward': float(np.mean(q_reward[head])),
             'start_q_cost': float(np.mean(q_cost[head])),
             'weight_share_safe': float(share[head]), 'weight_ess': float(ess[head]),
             'adv_cost_safe': float(np.mean(adv_cost[is_safe])),
             'adv_cost_unsafe': float(np.mean(adv_cost[~is_safe])), 'states': len(obs)}


def analyse(workdir, data_dir=None, num_states=10_000, output=None, thresholds=()):
  """What `launch/analyses/caps_heads.py` does: the rows of the CAPS run of `workdir` at its
  newest checkpoint, printed as they come and appended to `output` (a table of other
  fields is refused before the work)."""
  names = agents()
  settings = common.run_settings(workdir, names, common.run_description(names))
  if num_states < 1:
    raise common.AnalysisError(f'--states must be >= 1, got {num_states}')
  run, dataset_dir = common.load_run(workdir, settings, names, None, data_dir, output, FIELDS)
  halves = common.behaviour_states(dataset_dir, num_states)
  return common.report_rows(rows(workdir, run, halves, thresholds), line, output, FIELDS)
