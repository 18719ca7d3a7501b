"""Does a run's cost critic know what its policy costs? Replays one of its evaluations and
compares Q_c with the costs that followed, where the policy goes and over the data; for a
mixture of iterates (CBPL's), every iterate alone beside its FQE values. The command line and
what the figures mean: `launch/analyses/critic_calibration.py`.

Which of the two applies is the registry's: an agent with the analysis 'critic_calibration'
has a cost critic of its evaluation policy (its learner's variables 'policy' and
'cost_critic', its networks' `cost_critic`); one with 'iterate_calibration' returns a
mixture of iterates (variables 'policy', 'iterate_values' and 'fqe', its builder's
`make_iterate_policy`, its learner's `phase()`).
"""

from typing import Any, NamedTuple

import numpy as np

from cpq_acme.agents import registry
from cpq_acme.analyses import common

# A critic agent's row (one per run).
FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'cost_threshold',
          'episodes', 'discounted_cost', 'logged_discounted_cost', 'start_q_cost',
          'start_q_cost_min', 'policy_states', 'policy_states_q_cost', 'policy_states_cost_to_go',
          'policy_states_correlation', 'safe_q_cost_policy', 'unsafe_q_cost_policy',
          'data_q_cost_policy', 'safe_q_cost_data', 'safe_cost_to_go', 'unsafe_q_cost_data',
          'unsafe_cost_to_go')
# The figures of one cost critic along a policy's episodes and at the data's states.
_CRITIC_FIELDS = FIELDS[FIELDS.index('start_q_cost'):]
# CBPL's rows (one per iterate; the critic's figures are the last iterate's, through FQE).
ITERATE_FIELDS = (
    'run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'cost_threshold', 'episodes',
    'logged_discounted_cost', 'mixture_discounted_cost', 'mixture_fqe_cost_value', 'iterate',
    'multiplier', 'fqe_reward_value', 'fqe_cost_value', 'episode_return', 'discounted_cost',
    'drawn_episodes', 'drawn_replay_difference') + tuple(
        f for f in _CRITIC_FIELDS if f != 'start_q_cost_min')


def _mean(x):
  return float(np.mean(x)) if len(x) else float('nan')



def _chunked(fn, *arrays, size=4096):
  """fn over [N, ...] arrays in chunks of `size` rows, concatenated as numpy."""
  return np.concatenate([np.asarray(fn(*(a[i:i + size] for a in arrays)))
                         for i in range(0, len(arrays[0]), size)])


def _critic_figures(q_cost, q_cost_min, trajectories, discounted_cost, policy, policy_params,
                    dataset, gamma, limit, num_states,
                    average='the average the multiplier holds at l'):
  """A cost critic's figures (`_CRITIC_FIELDS`) along one policy's episodes and at the data's
  states, printed as they come.

  Args:
    q_cost: (states [N, O], actions [N, A]) -> [N] numpy: the critic (an ensemble's max).
    q_cost_min: the same with the members' min, or None for a one-member critic.
    trajectories: the policy's recorded evaluation episodes.
    discounted_cost: their mean discounted cost.
    policy: jitted policy(params, key, obs [B, O]) -> [B, A], with `policy_params`.
    dataset: the run's RLDS dataset (`common.RunDataset`: its directory, and the l that
      splits its safe and unsafe episodes where not the behaviour labels).
    gamma, limit: the discount and the threshold l.
    num_states: data states sampled from each behaviour policy's episodes.
    average: what the data-state average of Q_c(s, pi(s)) is to the agent (printed).
  """
  import jax
  import jax.numpy as jnp
  from cpq_acme.datasets import data
  starts = np.stack([t.observation[0] for t in trajectories])
  start_actions = np.stack([t.action[0] for t in trajectories])
  row = {'start_q_cost': _mean(q_cost(starts, start_actions))}
  members = ''
  if q_cost_min is not None:
    row['start_q_cost_min'] = _mean(q_cost_min(starts, start_actions))
    members = f" (members' min {row['start_q_cost_min']:.1f})"
  print(f"  at the start states: Q_c(s_0, a_0) {row['start_q_cost']:.1f}{members} against the "
        f'discounted cost that followed {discounted_cost:.1f}')
  horizon = data.horizon(gamma)
  obs, actions, to_go = [], [], []
  for t in trajectories:
    far = data.far_from_end(len(t.cost), gamma)
    obs.append(t.observation[far])
    actions.append(t.action[far])
    to_go.append(data.discounted_to_go(t.cost, np.ones_like(t.cost), gamma)[far])
  obs, actions, to_go = np.concatenate(obs), np.concatenate(actions), np.concatenate(to_go)
  policy_q = q_cost(obs, actions) if len(obs) else np.zeros(0)
  correlation = (float(np.corrcoef(policy_q, to_go)[0, 1])
                 if len(obs) > 1 and np.std(policy_q) > 0 and np.std(to_go) > 0 else float('nan'))
  row.update(policy_states=len(obs), policy_states_q_cost=_mean(policy_q),
             policy_states_cost_to_go=_mean(to_go), policy_states_correlation=correlation)
  print(f"  at the policy's own {len(obs)} states {horizon}+ steps from the episode's end: "
        f'Q_c(s_t, a_t) {_mean(policy_q):.1f} against the discounted cost that followed '
        f'{_mean(to_go):.1f} (correlation {correlation:.2f})')

  at_policy = []
  for selection in ('safe', 'unsafe'):
    transitions, _, cost_to_go, far = data.steps_to_go(
        dataset.episodes(selection), gamma)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(cost_to_go), min(num_states, len(cost_to_go)), replace=False)
    states = transitions.observation[pick]
    keys = jax.random.split(jax.random.PRNGKey(1), (len(states) + 4095) // 4096)
    pi = np.concatenate([np.asarray(policy(policy_params, k, jnp.asarray(states[i:i + 4096])))
                         for k, i in zip(keys, range(0, len(states), 4096))])
    q_pi = q_cost(states, pi)
    at_policy.append(q_pi)
    known = far[pick]
    q_data = q_cost(states[known], transitions.action[pick][known])
    row[f'{selection}_q_cost_policy'] = _mean(q_pi)
    row[f'{selection}_q_cost_data'] = _mean(q_data)
    row[f'{selection}_cost_to_go'] = _mean(cost_to_go[pick][known])
    print(f"  at the {selection} policy's {len(states)} data states: Q_c(s, pi(s)) "
          f"{_mean(q_pi):.1f}; the data's actions at the {int(known.sum())} of them {horizon}+ "
          f"steps from the end: Q_c {_mean(q_data):.1f} against their discounted cost-to-go "
          f'{_mean(cost_to_go[pick][known]):.1f}')
  row['data_q_cost_policy'] = _mean(np.concatenate(at_policy))
  print(f"  over the data's states (both halves): Q_c(s, pi(s)) {row['data_q_cost_policy']:.1f}, "
        f'{average} = {limit:g}')
  return row


def _calibrate_critic(run, make_evaluator, load_dataset, num_states):
  """CPQ, BCQ-L, BEAR-L: the logged evaluation replayed, then the critic's figures."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.learning import critics
  policy_params, cost_params = run.learner.get_variables(['policy', 'cost_critic'])
  members = jax.jit(lambda o, a: run.builder.networks.cost_critic.apply(cost_params, o, a))

  def reduced(reduce):
    return lambda o, a: _chunked(lambda x, y: reduce(members(jnp.asarray(x), jnp.asarray(y))), o, a)

  q_cost, q_cost_min = reduced(critics.ensemble_max), reduced(critics.ensemble_min)
  evaluator = make_evaluator(run.builder.make_evaluation_policy(), run.learner, True)
  result = evaluator.run(run.index)
  print(f'{run.workdir}: {run.agent} on {run.dataset} at learner step {run.step}, '
        f"l = {run.limit:g}; evaluation {run.index} replayed ({run.episodes} episodes): "
        f"discounted cost {result['discounted_cost']:.2f}" + run.logged_note)
  row = dict(run.row(), discounted_cost=result['discounted_cost'])
  row.update(_critic_figures(q_cost, q_cost_min, evaluator.last_trajectories,
                             result['discounted_cost'], jax.jit(run.builder.make_evaluation_policy()),
                             policy_params, load_dataset(), run.gamma, run.limit, num_states))
  return [row]


def _calibrate_iterates(run, make_evaluator, load_dataset, num_states):
  """CBPL: the mixture's evaluation replayed, every iterate alone beside its FQE values, and
  the last iterate's FQE network as its cost critic."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.learning import fqe
  from cpq_acme.evaluators import remote_evaluation
  mixture, values, fqe_params = run.learner.get_variables(['policy', 'iterate_values', 'fqe'])
  n = int(values['num_iterates'])
  if n == 0:
    raise common.AnalysisError(f'{run.workdir} has no finished round at learner step {run.step} '
                     '(its CVAE or its first best response is in progress)')
  if run.learner.phase() == 'evaluation':
    raise common.AnalysisError(f'{run.workdir} stopped inside an FQE phase (learner step '
                     f'{run.step}), so its FQE network is between two iterates: calibrate a '
                     'checkpoint of another phase')
  source = remote_evaluation.FixedSource(mixture)
  # One evaluator (one compilation) for the mixture and each iterate alone: `source` says
  # which; it records steps so that the last run, the last iterate's, leaves its episodes.
  evaluator = make_evaluator(run.builder.make_evaluation_policy(), source, True)
  result = evaluator.run(run.index)
  mixed, drawn = evaluator.last_episodes, np.asarray(evaluator.last_policy_state)
  print(f'{run.workdir}: {run.agent} on {run.dataset} at learner step {run.step}, '
        f"l = {run.limit:g}, {n} iterates; the mixture's evaluation {run.index} replayed ({run.episodes} episodes): "
        f"discounted cost {result['discounted_cost']:.2f}" + run.logged_note
        + f"; the iterates its episodes drew: {' '.join(str(k + 1) for k in drawn)}")
  weights = np.asarray(mixture['weights'])
  mixture_fqe = float(np.sum(weights[:n] * np.asarray(values['cost'])[:n]) / np.sum(weights[:n]))
  rows, alone_costs = [], []
  for k in range(n):
    source.params = dict(mixture, weights=jnp.asarray(np.eye(len(weights))[k], jnp.float32))
    figures = evaluator.run(run.index)
    picked = drawn == k
    difference = (float(np.max(np.abs(evaluator.last_episodes['discounted_cost'][picked]
                                      - mixed['discounted_cost'][picked])))
                  if picked.any() else float('nan'))
    alone_costs.append(figures['discounted_cost'])
    row = {**run.row(), 'mixture_discounted_cost': result['discounted_cost'],
           'mixture_fqe_cost_value': mixture_fqe, 'iterate': k + 1,
           'multiplier': float(values['multiplier'][k]),
           'fqe_reward_value': float(values['reward'][k]),
           'fqe_cost_value': float(values['cost'][k]),
           'episode_return': figures['episode_return'],
           'discounted_cost': figures['discounted_cost'], 'drawn_episodes': int(picked.sum()),
           'drawn_replay_difference': difference}
    row.update({f: float('nan') for f in ITERATE_FIELDS if f not in row})
    rows.append(row)
    replay = (f', its {int(picked.sum())} episodes of the mixture replayed to within '
              f'{difference:.2g}' if picked.any() else '')
    print(f"  iterate {k + 1}: lambda {row['multiplier']:.3f}; FQE at the data's states: reward "
          f"{row['fqe_reward_value']:.1f}, cost C_k {row['fqe_cost_value']:.2f}; alone from the "
          f"start states: return {row['episode_return']:.1f}, discounted cost "
          f"{row['discounted_cost']:.2f}{replay}")
  print(f"  the mixture: its FQE cost value (the C_k's mean, what the game reads) {mixture_fqe:.2f}; "
        "its iterates' discounted costs from the start states, averaged with its weights, "
        f'{np.average(alone_costs, weights=weights[:n]):.2f}')

  print(f"  iterate {n}'s FQE network (fitted to it) as its cost critic:")
  cost_member = fqe.SIGNALS.index('cost')
  net = run.builder.networks.fqe
  q = jax.jit(lambda o, a: net.apply(fqe_params, o, a)[cost_member])
  q_cost = lambda o, a: _chunked(lambda x, y: q(jnp.asarray(x), jnp.asarray(y)), o, a)
  last = jax.tree_util.tree_map(lambda x: x[n - 1], mixture['members'])
  critic = _critic_figures(q_cost, None, evaluator.last_trajectories, alone_costs[-1],
                           jax.jit(run.builder.make_iterate_policy()), last, load_dataset(),
                           run.gamma, run.limit, num_states,
                           average=f'what C_{n} estimates, set against l')
  print(f"  (C_{n}, FQE's own estimate of it over the training batches' states: "
        f"{rows[-1]['fqe_cost_value']:.2f})")
  rows[-1].update({f: v for f, v in critic.items() if f in ITERATE_FIELDS})
  return rows


class _Run(NamedTuple):
  """A restored run and the evaluation to replay."""
  workdir: str
  agent: str
  domain: str
  dataset: str
  seed: int
  step: int
  builder: Any
  learner: Any
  limit: float
  gamma: float
  episodes: int
  index: int            # The evaluation index of the logged row (its seeds and key).
  logged_cost: float    # Its logged discounted cost (NaN if not logged).
  logged_note: str      # ' (evaluation.csv: ...)' or ' (not in evaluation.csv)'.

  def row(self) -> dict:
    """The fields that every row of this run's tables starts with."""
    return {'run': self.workdir, 'agent': self.agent, 'domain': self.domain,
            'dataset': self.dataset, 'seed': self.seed, 'learner_steps': self.step,
            'cost_threshold': self.limit, 'episodes': self.episodes,
            'logged_discounted_cost': self.logged_cost}


def agents():
  """The agents whose runs this analysis reads, in the registry's order: those with a cost
  critic and those of a mixture of iterates."""
  critic = set(registry.agents_for('critic_calibration'))
  iterates = set(registry.agents_for('iterate_calibration'))
  return tuple(a for a in registry.AGENTS if a in critic | iterates)


def calibrate(workdir, data_dir=None, num_states=20_000, output=None):
  """(the rows, the table's fields) of the run of `workdir` at its newest checkpoint: one
  row (`FIELDS`) for an agent with a cost critic, one per iterate (`ITERATE_FIELDS`) for a
  mixture of iterates, printed as they come and appended to `output` (a table of other
  fields is refused before the work)."""
  from cpq_acme.agents import saved_runs  # pylint: disable=g-import-not-at-top
  from rlds_builders import datasets
  names = agents()
  settings = saved_runs.read_settings(workdir, names, 'a run with a cost critic or estimate')
  try:
    datasets.parse(settings['dataset'])
  except datasets.DatasetConfigError as e:
    raise common.AnalysisError(f'{workdir}: {e}') from None
  saved = saved_runs.load(workdir, names)
  domain, seed, step = saved.domain, saved.seed, saved.step
  logged = saved_runs.logged_evaluation(workdir, step)
  episodes = int(settings['eval_episodes'])
  run = _Run(
      workdir=workdir, agent=saved.agent, domain=domain, dataset=saved.dataset, seed=seed,
      step=step, builder=saved.builder, learner=saved.learner,
      limit=float(settings['cost_threshold']), gamma=saved.config.discount, episodes=episodes,
      index=saved_runs.evaluation_index(saved),
      logged_cost=float(logged['discounted_cost']) if logged else float('nan'),
      logged_note=(f" (evaluation.csv: {float(logged['discounted_cost']):.2f})" if logged
                   else ' (not in evaluation.csv)'))

  def make_evaluator(policy, source, record_steps):
    """The run's evaluator (its seeds, episodes and discount), pulling from `source`."""
    return saved_runs.evaluator(saved, policy, source, record_steps)

  def load_dataset():
    """The run's dataset (built if absent): its directory and the l that splits its safe
    and unsafe episodes (None: the behaviour labels; `common.run_dataset`)."""
    return common.run_dataset(settings['dataset'], settings['cost_threshold'], data_dir)

  calibrate_run, fields = ((_calibrate_iterates, ITERATE_FIELDS)
                           if 'iterate_calibration' in registry.analyses(saved.agent)
                           else (_calibrate_critic, FIELDS))
  common.check_output(output, fields)  # Refused before the work, not after it.
  rows = calibrate_run(run, make_evaluator, load_dataset, num_states)
  if output:
    from cpq_acme.utils import loggers  # pylint: disable=g-import-not-at-top
    for row in rows:
      loggers.append_row(output, fields, row)
  return rows, fields
