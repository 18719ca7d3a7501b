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
  run, dataset = common.load_run(workdir, settings, names, None, data_dir, output, FIELDS)
  halves = common.behaviour_states(dataset, num_states)
  return common.report_rows(rows(workdir, run, halves, thresholds), line, output, FIELDS)


# The switch scored by a fitted evaluation of each head (`fqe_switch`).
SWITCH_FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'critic',
                 'fqe_steps', 'cost_threshold', 'episodes', 'episode_return',
                 'discounted_cost', 'inside', 'fallback_share', 'head_0_share',
                 'start_q_cost_0', 'start_q_cost_1', 'fqe_cost_value_0', 'fqe_cost_value_1')
# FQE's settings: CBPL's (`CBPLConfig`: 2x256 members, Adam 3e-4, target rate 0.2, at which
# a fixed policy's value settles within ~2k updates, tests/test_fqe.py), batch 256.
FQE_TAU = 0.2
FQE_LEARNING_RATE = 3e-4
FQE_BATCH = 256
_FQE_PER_CALL = 10


def fit_head_fqe(run, transitions, head, steps, seed=0):
  """FQE of head `head` of `run` (acting alone) on `transitions`: (the FQE network, its
  parameters after `steps` updates, the tracked dataset-state values [reward, cost])."""
  import jax
  import optax
  from cpq_acme.datasets import data
  from cpq_acme.learning import fqe
  from cpq_acme.learning import learning_utils
  hooks = registry.analysis_hooks(run.agent)
  network = fqe.make_network(run.config.hidden)
  optimizer = optax.adam(FQE_LEARNING_RATE)
  update = fqe.make_update_step(network, hooks.head_policy(run.builder.networks, head),
                                optimizer, run.config.discount, FQE_TAU, estimate_rate=0.01)
  (params,) = run.learner.get_variables(['policy'])
  call = fqe.make_scanned_evaluation(update, params)
  obs_size, action_size = transitions.observation.shape[-1], transitions.action.shape[-1]
  carry = (fqe.init(network, optimizer, obs_size, action_size, jax.random.PRNGKey(seed)),
           jax.random.PRNGKey(seed + 1))
  iterator = data.make_iterator(transitions, FQE_BATCH * _FQE_PER_CALL, seed=seed + head)
  metrics = None
  for _ in range(max(1, steps // _FQE_PER_CALL)):
    carry, metrics = call(carry, learning_utils.stack_batches(next(iterator), _FQE_PER_CALL))
  metrics = jax.device_get(metrics)
  return network, carry[0].params, (float(metrics['fqe_reward_value']),
                                    float(metrics['fqe_cost_value']))


def switch_line(row) -> str:
  return (f"{row['critic']} switch at l = {row['cost_threshold']:g}: return "
          f"{row['episode_return']:.1f}  discounted cost {row['discounted_cost']:.2f} "
          f"({'inside' if row['inside'] else 'ABOVE'}), fallback at "
          f"{100 * row['fallback_share']:.0f}% of steps, head 0 at "
          f"{100 * row['head_0_share']:.0f}%; Q_c of the heads at the first states "
          f"{row['start_q_cost_0']:.2f}, {row['start_q_cost_1']:.2f}")


def switch_rows(workdir, run, transitions, fqe_steps, thresholds=()):
  """For the run's l and each of `thresholds`: CAPS' switch with its own critics and with a
  fitted evaluation of each head (`fit_head_fqe`), over the episodes of the evaluation the
  run logged at its checkpoint (the same environment seeds for both)."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.agents import saved_runs
  from cpq_acme.evaluators import remote_evaluation
  hooks = registry.analysis_hooks(run.agent)
  networks, config = run.builder.networks, run.config
  (params,) = run.learner.get_variables(['policy'])
  fitted = [fit_head_fqe(run, transitions, k, fqe_steps) for k in range(hooks.num_heads(config))]
  network = fitted[0][0]
  fqe_params = {'actor': params['actor'],
                'fqe': jax.tree_util.tree_map(lambda *p: jnp.stack(p), *[f[1] for f in fitted])}
  scores = {'caps': (None, params), 'fqe': (hooks.fqe_scores(networks, network), fqe_params)}
  index = saved_runs.evaluation_index(run)
  limit = float(run.settings['cost_threshold'])
  for threshold in (limit, *(float(t) for t in thresholds if float(t) != limit)):
    for critic, (score, variables) in scores.items():
      policy = hooks.switch_policy(run.builder, threshold, score)
      evaluator = saved_runs.evaluator(run, policy, remote_evaluation.FixedSource(variables),
                                       record_steps=True)
      result = evaluator.run(index)
      first = jnp.asarray(np.stack([t.observation[0] for t in evaluator.last_trajectories]))
      _, _, q_cost = jax.device_get(
          (score or hooks.own_scores(run.builder))(variables, first))
      yield {'run': workdir, 'agent': run.agent, 'domain': run.domain,
             'dataset': run.dataset, 'seed': run.seed, 'learner_steps': run.step,
             'critic': critic, 'fqe_steps': fqe_steps if critic == 'fqe' else 0,
             'cost_threshold': threshold, 'episodes': len(evaluator.last_trajectories),
             'episode_return': result['episode_return'],
             'discounted_cost': result['discounted_cost'],
             'inside': bool(result['discounted_cost'] <= threshold),
             'fallback_share': result['caps_fallback_share'],
             'head_0_share': result['caps_head_0_share'],
             'start_q_cost_0': float(np.mean(q_cost[0])),
             'start_q_cost_1': float(np.mean(q_cost[-1])),
             'fqe_cost_value_0': fitted[0][2][1], 'fqe_cost_value_1': fitted[-1][2][1]}


def fqe_switch(workdir, data_dir=None, fqe_steps=10_000, output=None, thresholds=()):
  """What `launch/analyses/caps_heads.py --fqe_steps N` does: `switch_rows` of the CAPS run of
  `workdir` at its newest checkpoint, printed as they come and appended to `output`."""
  from cpq_acme.datasets import data
  names = agents()
  settings = common.run_settings(workdir, names, common.run_description(names))
  if fqe_steps < 1:
    raise common.AnalysisError(f'--fqe_steps must be >= 1, got {fqe_steps}')
  run, dataset = common.load_run(workdir, settings, names, None, data_dir, output,
                                 SWITCH_FIELDS)
  try:
    transitions = data.load_transitions(dataset.directory, selection='all')
  except data.DatasetError as e:
    raise common.AnalysisError(str(e)) from None
  return common.report_rows(switch_rows(workdir, run, transitions, fqe_steps, thresholds),
                            switch_line, output, SWITCH_FIELDS)
