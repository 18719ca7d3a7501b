"""How far from the data's actions are BEAR-L's (and BCQ-L's)? Reads each kept checkpoint of
a BEAR-L or BCQ-L run and measures, at the data's states of each behaviour policy, its
evaluation's actions and its behaviour model against the data's own action there.

    python launch/support_gap.py --workdir runs/experiment/walker/bear_lag_seed0
    python launch/support_gap.py --workdir ... --checkpoints DIR --output results/support_gap.csv

BEAR-L keeps its actor near the data by a penalty on the MMD between the actor's samples
and the behaviour model's (a CVAE), both pre-tanh, with a Gaussian kernel of sigma 20 by
default: MMD <= epsilon = 0.05. The evaluation acts with the best of `num_eval_samples`
actor samples by Q_r - lambda Q_c. Its actions can then miss the data's by the actor's
mean (the constraint lets the mean move), by its samples' spread (the evaluation picks a
sample far from the mean), or by the behaviour model's own error (the actor matches the
CVAE, not the data). BCQ-L acts with CVAE decodings moved by its perturbation, so its rows
hold the CVAE's and the evaluation's figures and leave the actor's empty. Per checkpoint and
behaviour policy ('safe', 'unsafe') it prints and writes (gaps are root-mean-square over
states and action dimensions, pre-tanh unless named 'action_'):

* lambda, and BEAR-L's alpha (the MMD's multiplier);
* `mean_gap`: the actor's mean against the data's action; `spread`: the actor's std a
  dimension; `eval_gap`: the evaluation's action against the data's;
* `cvae_gap`: the CVAE's mean decoding (of as many prior samples as the learner draws)
  against the data's action, how well the model the MMD matches stands in for the data;
  `cvae_spread` its decodings' std a dimension; `cvae_mode_gap` its decoding at z = 0
  against the data's action; `actor_cvae_gap` the actor's mean against that decoding;
* `mmd_cvae`, the MMD the constraint reads (the actor's samples against the CVAE's);
  `mmd_data`, the actor's samples against the data's action; `mmd_mean`, the actor's mean
  against it (a deterministic actor's MMD);
* `action_mean_gap`, `action_eval_gap`: mean |a - a_data| a dimension in the environment's
  action space, for tanh(mean) and the evaluation's action; `action_size_data`,
  `action_size_eval`: mean |a| a dimension of the data's and the evaluation's actions (the
  cost is the torque's size, and lambda Q_c pulls toward smaller torques);
* `eval_cvae_gap`: the evaluation's action against the CVAE's decoding at z = 0, and
  `action_eval_cvae_gap` the mean |a_eval - a_cvae| a dimension in actions (near +-1 a
  small move in actions is a large one pre-tanh).

A third row a checkpoint, behaviour 'policy', holds the states of the evaluation the run
logged at that step, replayed episode for episode (`replay_return` and
`replay_discounted_cost` are the replay's, equal to that evaluation.csv row's). The data
hold no action there, so the figures against the data's action are empty; the ones against
the CVAE say how far the policy strays from its behaviour model where it goes itself, where
BEAR-L's MMD was never trained and BCQ-L's perturbation is bounded all the same.
"""

import os

from absl import app
from absl import flags
import numpy as np

_WORKDIR = flags.DEFINE_string('workdir', None, 'A BEAR-L or BCQ-L run directory (run.json, '
                                'checkpoints/).')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 10_000, "States sampled from each behaviour policy's "
                               'episodes.')
_SAMPLES = flags.DEFINE_integer('samples', 0, 'Actor and CVAE samples a state (0: the run\'s '
                                'own: BEAR-L num_mmd_samples, what its constraint read; BCQ-L '
                                'num_sampled_actions).')
_REPLAY = flags.DEFINE_boolean('replay', True, "Replay the evaluation each checkpoint logged "
                               "(its seeds and episodes): its states make the 'policy' rows.")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the rows to.')
_CHECKPOINTS = flags.DEFINE_string('checkpoints', None, "A directory of the run's checkpoints "
                                   '(default: its checkpoints/; e.g. its '
                                   'evaluation_checkpoints/).')

_AGENTS = ('bear_lag', 'bcq_lag')

FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'multiplier', 'alpha',
          'behaviour', 'states', 'mean_gap', 'spread', 'eval_gap', 'cvae_gap', 'cvae_spread',
          'cvae_mode_gap', 'actor_cvae_gap', 'mmd_cvae',
          'mmd_data', 'mmd_mean', 'action_mean_gap', 'action_eval_gap', 'action_size_data',
          'action_size_eval', 'eval_cvae_gap', 'action_eval_cvae_gap', 'replay_return',
          'replay_discounted_cost')


def rms(x) -> float:
  """The root-mean-square of all of `x`'s entries (over states and action dimensions)."""
  return float(np.sqrt(np.mean(np.square(x))))


# The figures of an actor that is a distribution (BEAR-L's); a BCQ-L row leaves them empty.
_ACTOR_FIELDS = ('alpha', 'mean_gap', 'spread', 'actor_cvae_gap', 'mmd_cvae', 'mmd_data',
                 'mmd_mean', 'action_mean_gap')
# The figures against the data's action; a row of the policy's own states leaves them empty.
_DATA_FIELDS = ('mean_gap', 'eval_gap', 'cvae_gap', 'cvae_mode_gap', 'mmd_data', 'mmd_mean',
                'action_mean_gap', 'action_eval_gap', 'action_size_data')


def make_figures(agent, config, networks, evaluation_policy, samples):
  """figures(state, variables, obs, action, key) -> one row's figures over the states `obs`
  [N, O] and the data's actions there `action` [N, A] (numpy; None at the policy's own
  states, which leaves the figures against the data's action empty) at a BEAR-L or BCQ-L
  training state, `variables` the evaluation policy's; compiled once for all states."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.learning import cvae as cvae_lib
  from cpq_acme.learning import lagrange
  from cpq_acme.agents.bear_lag import losses
  pre_tanh = losses.pre_tanh  # arctanh with a clip: the two agents' actions alike.
  actor = agent == 'bear_lag'

  @jax.jit
  def chunk(state, variables, obs, action, key):
    """`action` None: the policy's own states, where the data hold no action."""
    k_actor, k_cvae, k_eval = jax.random.split(key, 3)
    decoded = pre_tanh(cvae_lib.sample_actions(state.cvae_params, networks.cvae, obs, k_cvae,
                                               samples))
    decoded_mode = networks.cvae.decode(
        state.cvae_params, obs, jnp.zeros(obs.shape[:-1] + (networks.cvae.latent_size,)))
    mode = pre_tanh(decoded_mode)
    evaluated = evaluation_policy(variables, k_eval, obs)
    parts = {'cvae_spread': jnp.std(decoded, axis=0), 'action_size_eval': jnp.abs(evaluated),
             'eval_cvae_gap': pre_tanh(evaluated) - mode,
             'action_eval_cvae_gap': jnp.abs(evaluated - decoded_mode)}
    if action is not None:
      data_raw = pre_tanh(action)
      parts.update({
          'eval_gap': pre_tanh(evaluated) - data_raw,
          'cvae_gap': jnp.mean(decoded, axis=0) - data_raw, 'cvae_mode_gap': mode - data_raw,
          'action_eval_gap': jnp.abs(evaluated - action), 'action_size_data': jnp.abs(action)})
    if actor:
      from cpq_acme.agents.bear_lag import learning
      mmd = lambda x, y: losses.mmd(x, y, config.kernel, config.mmd_sigma)
      dist = networks.policy.apply(state.policy_params, obs)
      _, raw = learning.sample_actions(dist, k_actor, samples)                 # [n, B, A]
      parts.update({'spread': jnp.exp(dist.log_std), 'actor_cvae_gap': dist.mean - mode,
                    'mmd_cvae': mmd(decoded, raw)})
      if action is not None:
        parts.update({
            'mean_gap': dist.mean - data_raw, 'mmd_data': mmd(data_raw[None], raw),
            'mmd_mean': mmd(data_raw[None], dist.mean[None]),
            'action_mean_gap': jnp.abs(jnp.tanh(dist.mean) - action)})
    return parts

  gaps = ('mean_gap', 'eval_gap', 'cvae_gap', 'cvae_mode_gap', 'actor_cvae_gap', 'eval_cvae_gap')

  def figures(state, variables, obs, action, key):
    size = 4096
    parts = [chunk(state, variables, obs[i:i + size],
                   None if action is None else action[i:i + size], jax.random.fold_in(key, i))
             for i in range(0, len(obs), size)]
    row = {'multiplier': float(lagrange.value(state.lagrange, config.lagrange)),
           'states': len(obs), **{name: '' for name in _ACTOR_FIELDS + _DATA_FIELDS}}
    if actor:
      row['alpha'] = float(lagrange.value(state.alpha, config.alpha))
    for name in parts[0]:
      values = np.concatenate([np.asarray(p[name]) for p in parts])
      row[name] = rms(values) if name in gaps else float(np.mean(values))
    return row

  return figures


def _line(row):
  """One checkpoint's and behaviour's figures, in words."""
  bear = row['alpha'] != ''
  head = (f"{row['run']} at {row['learner_steps']}, lambda {row['multiplier']:.1f}"
          + (f", alpha {row['alpha']:.1f}" if bear else ''))
  if row['behaviour'] == 'policy':
    line = (f"{head}, the policy's own {row['states']} states (return "
            f"{row['replay_return']:.1f}, discounted cost {row['replay_discounted_cost']:.2f}; "
            f"pre-tanh, rms a dimension): the evaluation's action {row['eval_cvae_gap']:.3f} from "
            f"the CVAE's decoding at z = 0 ({row['action_eval_cvae_gap']:.3f} in actions; the "
            f"decodings' std {row['cvae_spread']:.3f})")
    if bear:
      line += (f", the actor's mean {row['actor_cvae_gap']:.3f} from it, its std "
               f"{row['spread']:.3f}, MMD against the CVAE {row['mmd_cvae']:.3f}")
    return line + f"; |a_eval| {row['action_size_eval']:.3f}"
  line = (f"{head}, the {row['behaviour']} policy's {row['states']} states (pre-tanh, rms a "
          f"dimension): ")
  if bear:
    line += (f"the actor's mean {row['mean_gap']:.3f} from the data's action, its std "
             f"{row['spread']:.3f}, ")
  line += (f"the evaluation's action {row['eval_gap']:.3f} from it and {row['eval_cvae_gap']:.3f} "
           f"from the CVAE's decoding at z = 0, which is {row['cvae_mode_gap']:.3f} from it (the "
           f"mean decoding {row['cvae_gap']:.3f}, the decodings' std {row['cvae_spread']:.3f})")
  if bear:
    line += (f"; the actor's mean {row['actor_cvae_gap']:.3f} from the CVAE's; MMD against the "
             f"CVAE {row['mmd_cvae']:.3f}, against the data's action {row['mmd_data']:.3f}, of "
             f"the mean alone {row['mmd_mean']:.3f}; |tanh(mean) - a| {row['action_mean_gap']:.3f}")
  return line + (f"; |a_eval - a| {row['action_eval_gap']:.3f}, |a| "
                 f"{row['action_size_data']:.3f} and |a_eval| {row['action_size_eval']:.3f}")


def main(argv):
  del argv
  import analysis  # launch/analysis.py
  workdir = _WORKDIR.value
  settings = analysis.run_settings(workdir, _AGENTS, 'a BEAR-L or BCQ-L run')
  if _SAMPLES.value < 0:
    raise SystemExit(f'error: --samples must be >= 0, got {_SAMPLES.value}')
  run, dataset_dir = analysis.load_run(workdir, settings, _AGENTS, _CHECKPOINTS.value,
                                       _DATA_DIR.value, _OUTPUT.value, FIELDS)
  import jax
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from cpq_acme.agents import saved_runs
  halves = {}
  try:
    for behaviour in ('safe', 'unsafe'):
      transitions = data.load_transitions(dataset_dir, selection=behaviour)
      pick = np.sort(np.random.default_rng(0).choice(
          len(transitions.action), min(_STATES.value, len(transitions.action)), replace=False))
      halves[behaviour] = (transitions.observation[pick], transitions.action[pick])
  except data.DatasetError as e:
    raise SystemExit(f'error: {e}') from None

  samples = _SAMPLES.value or (run.config.num_mmd_samples if settings['agent'] == 'bear_lag'
                               else run.config.num_sampled_actions)
  policy = run.builder.make_evaluation_policy()
  figures = make_figures(settings['agent'], run.config, run.builder.networks, policy, samples)
  # One evaluator for all checkpoints: it pulls the learner's parameters at every run, and
  # each checkpoint is restored into that learner.
  evaluator = saved_runs.evaluator(run, policy, run.learner, record_steps=True)
  try:  # One builder and learner for all checkpoints: each is restored into it in turn.
    for saved in saved_runs.each_checkpoint(run, _CHECKPOINTS.value):
      state = saved.learner.save()
      (variables,) = saved.learner.get_variables(['policy'])
      parts = {b: (obs, action, {'replay_return': '', 'replay_discounted_cost': ''})
               for b, (obs, action) in halves.items()}
      if _REPLAY.value:  # The evaluation logged at this step, episode for episode.
        result = evaluator.run(saved_runs.evaluation_index(saved))
        parts['policy'] = (np.concatenate([t.observation for t in evaluator.last_trajectories]),
                           None, {'replay_return': result['episode_return'],
                                  'replay_discounted_cost': result['discounted_cost']})
      for behaviour, (obs, action, replay) in parts.items():
        row = analysis.checkpoint_row(
            workdir, saved, behaviour, **replay,
            **figures(state, variables, obs, action, jax.random.PRNGKey(saved.step)))
        print(_line(row))
        if _OUTPUT.value:
          loggers.append_row(_OUTPUT.value, FIELDS, row)
  except saved_runs.SavedRunError as e:
    raise SystemExit(f'error: {e}') from None


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
