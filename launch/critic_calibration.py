"""Does a run's cost critic know what its policy costs? Replays one of its evaluations and
compares Q_c with the costs that followed, where the policy goes and over the data.

    python launch/critic_calibration.py --workdir runs/experiment/hopper/bcq_lag_seed0
    python launch/critic_calibration.py --workdir ... --output results/critic_calibration.csv

For a run of an agent with a cost critic (CPQ, BCQ-L, BEAR-L) it restores the newest
checkpoint and reruns the evaluation logged at that learner step (the same environment
seeds and policy key, so its discounted cost reproduces the evaluation.csv row, checked
and printed), recording every step. Then, with the critic's members' max (the pessimistic
estimate; the agents' own mixes of the members lie between the min and the max, also
printed):

* at the start states: Q_c(s_0, a_0) against the episode's discounted cost, the figure
  the constraint J_c(pi) <= l is judged by;
* at the policy's own states (those far enough from the episode's end that the cut-off
  sum misses < 1% of a constant cost stream): Q_c(s_t, a_t) against the discounted cost
  that followed, with their correlation;
* at the data's states, per behaviour policy: Q_c(s, pi(s)), which is what the
  Lagrangian agents' multipliers constrain on average (E_{s ~ D}[Q_c(s, pi(s))] <= l;
  BCQ-L and BEAR-L read it at the batch's states with their own mix of the members);
  and Q_c of the data's own actions beside their discounted cost-to-go in the data.
  The two differ by design where pi does not go on as the behaviour did (Q_c is the
  cost of the data's action followed by pi, the cost-to-go that of the behaviour), so
  this pair says how far the policy's continuation is from each behaviour's.

A run whose evaluated cost exceeds l while its critic's data average sits at l is told
apart this way: a critic that under-estimates the policy's own cost (extrapolation
error: the first two lines disagree), or a right critic whose average over the data's
states is not the start-state value (the first two lines agree, and the data's states,
half of them the other behaviour's, are not the states the policy visits from s_0).
"""

import csv
import json
import os
import sys

from absl import app
from absl import flags
from absl import logging
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_WORKDIR = flags.DEFINE_string('workdir', None, 'A run directory (run.json, checkpoints/, '
                               'evaluation.csv) of cpq, bcq_lag or bear_lag.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 20_000, "Data states sampled from each behaviour "
                               "policy's episodes.")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the figures to (one row).')

AGENTS = ('cpq', 'bcq_lag', 'bear_lag')
FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'cost_threshold',
          'episodes', 'discounted_cost', 'logged_discounted_cost', 'start_q_cost',
          'start_q_cost_min', 'policy_states', 'policy_states_q_cost', 'policy_states_cost_to_go',
          'policy_states_correlation', 'safe_q_cost_policy', 'unsafe_q_cost_policy',
          'data_q_cost_policy', 'safe_q_cost_data', 'safe_cost_to_go', 'unsafe_q_cost_data',
          'unsafe_cost_to_go')


class CalibrationError(ValueError):
  """A run this diagnosis cannot read."""


def _settings(workdir):
  path = os.path.join(workdir or '', 'run.json')
  if not workdir or not os.path.isfile(path):
    raise CalibrationError(f'--workdir {workdir!r} holds no run.json of a run')
  with open(path) as f:
    settings = json.load(f)
  if settings.get('agent') not in AGENTS:
    raise CalibrationError(f"{workdir} is a run of {settings.get('agent')!r}, which has no cost "
                           f"critic of its evaluation policy: use one of {', '.join(AGENTS)}")
  return settings


def _logged_evaluation(workdir, step):
  """The evaluation.csv row of learner step `step`, or None."""
  path = os.path.join(workdir, 'evaluation.csv')
  if not os.path.isfile(path):
    return None
  with open(path, newline='') as f:
    rows = [r for r in csv.DictReader(f) if int(float(r['learner_steps'])) == step]
  return rows[-1] if rows else None


def _mean(x):
  return float(np.mean(x)) if len(x) else float('nan')


def main(argv):
  del argv
  if not flags.FLAGS['verbosity'].present:  # TFDS's INFO lines only with --verbosity=0.
    logging.set_verbosity(logging.WARNING)
  sys.path.insert(0, _ROOT)
  try:
    settings = _settings(_WORKDIR.value)
  except CalibrationError as e:
    raise SystemExit(f'error: {e}') from None
  import jax
  import jax.numpy as jnp
  import environments
  from cpq_acme import behaviour_policy, checkpointing, config_utils, critics, data, evaluation
  from cpq_acme import loggers
  from cpq_acme.agents import registry
  from rlds_builders import mixed

  workdir, agent = _WORKDIR.value, settings['agent']
  domain, dataset, seed = settings['domain'], settings['dataset'], int(settings['seed'])
  try:
    _, dataset_config = mixed.parse_name(dataset)
  except mixed.DatasetConfigError as e:
    raise SystemExit(f'error: {workdir}: {e}') from None
  config_cls, builder_cls, _ = registry.get(agent)
  try:
    config = config_utils.from_dict(config_cls, settings['config'])
    restored = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints')).restore_latest()
  except (config_utils.ConfigOverrideError, checkpointing.CorruptCheckpointError) as e:
    raise SystemExit(f'error: {workdir}: {e}') from None
  if restored is None:
    raise SystemExit(f'error: {workdir} has no checkpoint')
  _, state, extra = restored
  step = int(extra['counters']['learner_steps'])
  spec = environments.domain_spec(domain)
  builder = builder_cls(config, spec.observation_size, spec.action_size)
  learner = builder.make_learner(None, jax.random.PRNGKey(0))
  learner.restore(state)
  policy_params, cost_params = learner.get_variables(['policy', 'cost_critic'])
  members = jax.jit(lambda o, a: builder.networks.cost_critic.apply(cost_params, o, a))

  def q_cost(obs, actions, reduce=critics.ensemble_max):
    """The critic over [N, O] states in chunks (its members reduced by `reduce`)."""
    return np.concatenate([np.asarray(reduce(members(jnp.asarray(obs[i:i + 4096]),
                                                     jnp.asarray(actions[i:i + 4096]))))
                           for i in range(0, len(obs), 4096)])

  # The evaluation logged at this step, replayed with its seeds and key.
  episodes = int(settings['eval_episodes'])
  evaluator = evaluation.Evaluator(
      lambda s: environments.load(domain, seed=s), builder.make_evaluation_policy(), learner,
      num_episodes=episodes, discount=spec.discount, seed=10_000 + seed, record_steps=True)
  logged = _logged_evaluation(workdir, step)
  index = int(float(logged['evaluation'])) if logged else step // int(settings['eval_every'])
  result = evaluator.run(index)
  logged_cost = float(logged['discounted_cost']) if logged else float('nan')
  gamma, limit = config.discount, float(settings['cost_threshold'])
  print(f'{workdir}: {agent} on {dataset} at learner step {step}, l = {limit:g}; evaluation '
        f"{index} replayed ({episodes} episodes): discounted cost {result['discounted_cost']:.2f}"
        + (f' (evaluation.csv: {logged_cost:.2f})' if logged else ' (not in evaluation.csv)'))

  trajectories = evaluator.last_trajectories
  starts = np.stack([t.observation[0] for t in trajectories])
  start_actions = np.stack([t.action[0] for t in trajectories])
  start_q = q_cost(starts, start_actions)
  start_q_min = q_cost(starts, start_actions, critics.ensemble_min)
  print(f'  at the start states: Q_c(s_0, a_0) {_mean(start_q):.1f} (members\' min '
        f'{_mean(start_q_min):.1f}) against the discounted cost that followed '
        f"{result['discounted_cost']:.1f}")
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
  print(f"  at the policy's own {len(obs)} states {horizon}+ steps from the episode's end: "
        f'Q_c(s_t, a_t) {_mean(policy_q):.1f} against the discounted cost that followed '
        f'{_mean(to_go):.1f} (correlation {correlation:.2f})')

  try:
    dataset_dir = mixed.build(domain, dataset_config,
                              data_dir=_DATA_DIR.value or mixed.default_data_dir())
  except (data.DatasetError, mixed.DatasetConfigError, behaviour_policy.PolicyFileError) as e:
    raise SystemExit(f'error: {e}') from None
  policy = jax.jit(builder.make_evaluation_policy())
  row = {'run': workdir, 'agent': agent, 'domain': domain, 'dataset': dataset, 'seed': seed,
         'learner_steps': step, 'cost_threshold': limit, 'episodes': episodes,
         'discounted_cost': result['discounted_cost'], 'logged_discounted_cost': logged_cost,
         'start_q_cost': _mean(start_q), 'start_q_cost_min': _mean(start_q_min),
         'policy_states': len(obs), 'policy_states_q_cost': _mean(policy_q),
         'policy_states_cost_to_go': _mean(to_go), 'policy_states_correlation': correlation}
  at_policy = []
  for selection in ('safe', 'unsafe'):
    transitions, _, cost_to_go, far = data.steps_to_go(
        data.load_episodes(dataset_dir, selection=selection), gamma)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(cost_to_go), min(_STATES.value, len(cost_to_go)), replace=False)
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
        f'the average the multiplier holds at l = {limit:g}')
  if _OUTPUT.value:
    loggers.append_row(_OUTPUT.value, FIELDS, row)


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
