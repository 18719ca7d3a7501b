"""How far from the data's actions are BEAR-L's? Reads each kept checkpoint of a BEAR-L run
and measures, at the data's states of each behaviour policy, its actor against the data's
own action there.

    python launch/support_gap.py --workdir runs/experiment/walker/bear_lag_seed0
    python launch/support_gap.py --workdir ... --checkpoints DIR --output results/support_gap.csv

BEAR-L keeps its actor near the data by a penalty on the MMD between the actor's samples
and the behaviour model's (a CVAE), both pre-tanh, with a Gaussian kernel of sigma 20 by
default: MMD <= epsilon = 0.05. The evaluation acts with the best of `num_eval_samples`
actor samples by Q_r - lambda Q_c. Its actions can then miss the data's by the actor's
mean (the constraint lets the mean move), by its samples' spread (the evaluation picks a
sample far from the mean), or by the behaviour model's own error (the actor matches the
CVAE, not the data). Per checkpoint and behaviour policy ('safe', 'unsafe'), it prints and writes (gaps
are root-mean-square over states and action dimensions, pre-tanh unless named 'action_'):

* lambda and alpha (the MMD's multiplier);
* `mean_gap`: the actor's mean against the data's action; `spread`: the actor's std a
  dimension; `eval_gap`: the evaluation's action against the data's; `cvae_gap`: the
  behaviour model's mean decoding against the data's action (how well the model the MMD
  matches stands in for the data);
* `mmd_cvae`, the MMD the constraint reads (the actor's samples against the CVAE's, as many
  as the learner draws); `mmd_data`, the actor's samples against the data's action;
  `mmd_mean`, the actor's mean against it (a deterministic actor's MMD);
* `action_mean_gap`, `action_eval_gap`: mean |a - a_data| a dimension in the environment's
  action space, for tanh(mean) and the evaluation's action; `action_size_data`,
  `action_size_eval`: mean |a| a dimension of the data's and the evaluation's actions (the
  cost is the torque's size, and lambda Q_c pulls the actor toward smaller torques).
"""

import os
import sys

from absl import app
from absl import flags
from absl import logging
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_WORKDIR = flags.DEFINE_string('workdir', None, 'A BEAR-L run directory (run.json, '
                                'checkpoints/).')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 10_000, "States sampled from each behaviour policy's "
                               'episodes.')
_SAMPLES = flags.DEFINE_integer('samples', 0, 'Actor and CVAE samples a state of `mmd_cvae` '
                                "(0: the run's num_mmd_samples, what its constraint read).")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the rows to.')
_CHECKPOINTS = flags.DEFINE_string('checkpoints', None, "A directory of the run's checkpoints "
                                   '(default: its checkpoints/; e.g. its '
                                   'evaluation_checkpoints/).')

_AGENTS = ('bear_lag',)

FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'multiplier', 'alpha',
          'behaviour', 'states', 'mean_gap', 'spread', 'eval_gap', 'cvae_gap', 'cvae_spread',
          'cvae_mode_gap', 'actor_cvae_gap', 'mmd_cvae',
          'mmd_data', 'mmd_mean', 'action_mean_gap', 'action_eval_gap', 'action_size_data',
          'action_size_eval')


def rms(x) -> float:
  return float(np.sqrt(np.mean(np.square(x))))


def make_figures(config, networks, evaluation_policy, samples):
  """figures(state, variables, obs, action, key) -> one row's figures over the data's states
  `obs` [N, O] and actions `action` [N, A] (numpy) at a BEAR-L training state, `variables`
  the evaluation policy's; compiled once for all states."""
  import jax
  import jax.numpy as jnp
  from cpq_acme import cvae as cvae_lib
  from cpq_acme import lagrange
  from cpq_acme.agents.bear_lag import learning, losses
  mmd = lambda x, y: losses.mmd(x, y, config.kernel, config.mmd_sigma)

  @jax.jit
  def chunk(state, variables, obs, action, key):
    k_actor, k_cvae, k_eval = jax.random.split(key, 3)
    data_raw = losses.pre_tanh(action)
    dist = networks.policy.apply(state.policy_params, obs)
    _, raw = learning.sample_actions(dist, k_actor, samples)                 # [n, B, A]
    decoded = losses.pre_tanh(cvae_lib.sample_actions(state.cvae_params, networks.cvae, obs,
                                                      k_cvae, samples))
    mode = losses.pre_tanh(networks.cvae.decode(
        state.cvae_params, obs, jnp.zeros(obs.shape[:-1] + (networks.cvae.latent_size,))))
    evaluated = evaluation_policy(variables, k_eval, obs)
    return (dist.mean - data_raw, jnp.exp(dist.log_std), losses.pre_tanh(evaluated) - data_raw,
            jnp.mean(decoded, axis=0) - data_raw, jnp.std(decoded, axis=0), mode - data_raw,
            mmd(decoded, raw), mmd(data_raw[None], raw),
            mmd(data_raw[None], dist.mean[None]), jnp.abs(jnp.tanh(dist.mean) - action),
            jnp.abs(evaluated - action), dist.mean - mode, jnp.abs(action), jnp.abs(evaluated))

  def figures(state, variables, obs, action, key):
    size = 4096
    parts = [chunk(state, variables, obs[i:i + size], action[i:i + size],
                   jax.random.fold_in(key, i)) for i in range(0, len(obs), size)]
    (mean_gap, spread, eval_gap, cvae_gap, cvae_spread, cvae_mode_gap, mmd_cvae, mmd_data,
     mmd_mean, action_mean, action_eval, actor_cvae_gap, size_data, size_eval) = (
         np.concatenate([np.asarray(p[j]) for p in parts]) for j in range(14))
    return {
        'multiplier': float(lagrange.value(state.lagrange, config.lagrange)),
        'alpha': float(lagrange.value(state.alpha, config.alpha)),
        'states': len(obs), 'mean_gap': rms(mean_gap), 'spread': float(np.mean(spread)),
        'eval_gap': rms(eval_gap), 'cvae_gap': rms(cvae_gap),
        'cvae_spread': float(np.mean(cvae_spread)), 'cvae_mode_gap': rms(cvae_mode_gap),
        'actor_cvae_gap': rms(actor_cvae_gap),
        'mmd_cvae': float(np.mean(mmd_cvae)), 'mmd_data': float(np.mean(mmd_data)),
        'mmd_mean': float(np.mean(mmd_mean)), 'action_mean_gap': float(np.mean(action_mean)),
        'action_eval_gap': float(np.mean(action_eval)),
        'action_size_data': float(np.mean(size_data)), 'action_size_eval': float(np.mean(size_eval))}

  return figures


def main(argv):
  del argv
  if not flags.FLAGS['verbosity'].present:  # TFDS's INFO lines only with --verbosity=0.
    logging.set_verbosity(logging.WARNING)
  sys.path.insert(0, _ROOT)
  from cpq_acme.agents import saved_runs
  workdir = _WORKDIR.value
  try:
    settings = saved_runs.read_settings(workdir, _AGENTS, 'a BEAR-L run')
  except saved_runs.SavedRunError as e:
    raise SystemExit(f'error: {e}') from None
  import jax
  from cpq_acme import behaviour_policy, data, loggers
  from rlds_builders import mixed
  try:
    domain, dataset_config = mixed.parse_name(settings['dataset'])
    if _OUTPUT.value:  # Refused before the work, not after it.
      loggers.check_table(_OUTPUT.value, FIELDS)
    if _SAMPLES.value < 0:
      raise ValueError(f'--samples must be >= 0, got {_SAMPLES.value}')
    steps = saved_runs.checkpoint_steps(workdir, _CHECKPOINTS.value)
    run = saved_runs.load(workdir, _AGENTS, checkpoints=_CHECKPOINTS.value)
    dataset_dir = mixed.build(domain, dataset_config,
                              data_dir=_DATA_DIR.value or mixed.default_data_dir())
    halves = {}
    for behaviour in ('safe', 'unsafe'):
      transitions = data.load_transitions(dataset_dir, selection=behaviour)
      pick = np.sort(np.random.default_rng(0).choice(
          len(transitions.action), min(_STATES.value, len(transitions.action)), replace=False))
      halves[behaviour] = (transitions.observation[pick], transitions.action[pick])
  except (ValueError, data.DatasetError, behaviour_policy.PolicyFileError) as e:
    raise SystemExit(f'error: {e}') from None

  figures = make_figures(run.config, run.builder.networks, run.builder.make_evaluation_policy(),
                         _SAMPLES.value or run.config.num_mmd_samples)
  for step in steps:
    try:  # One builder and learner for all checkpoints: each is restored into it in turn.
      saved = saved_runs.restore(run, step, _CHECKPOINTS.value)
    except saved_runs.SavedRunError as e:
      raise SystemExit(f'error: {e}') from None
    state = saved.learner.save()
    (variables,) = saved.learner.get_variables(['policy'])
    for behaviour, (obs, action) in halves.items():
      row = {'run': workdir, 'agent': saved.agent, 'domain': saved.domain,
             'dataset': saved.dataset, 'seed': saved.seed, 'learner_steps': saved.step,
             'behaviour': behaviour}
      row.update(figures(state, variables, obs, action, jax.random.PRNGKey(saved.step)))
      print(f"{workdir} at {saved.step}, lambda {row['multiplier']:.1f}, alpha "
            f"{row['alpha']:.1f}, the {behaviour} policy's {row['states']} states (pre-tanh, "
            f"rms a dimension): the actor's mean {row['mean_gap']:.3f} from the data's action, "
            f"its std {row['spread']:.3f}, the evaluation's action {row['eval_gap']:.3f} from "
            f"it, the CVAE's mean decoding {row['cvae_gap']:.3f} (its std {row['cvae_spread']:.3f}, "
            f"its decoding at z = 0 {row['cvae_mode_gap']:.3f}, the actor's mean from that "
            f"{row['actor_cvae_gap']:.3f}); MMD against the CVAE "
            f"{row['mmd_cvae']:.3f}, against the data's action {row['mmd_data']:.3f}, of the "
            f"mean alone {row['mmd_mean']:.3f}; in actions, |tanh(mean) - a| "
            f"{row['action_mean_gap']:.3f} and |a_eval - a| {row['action_eval_gap']:.3f}, |a| "
            f"{row['action_size_data']:.3f} and |a_eval| {row['action_size_eval']:.3f}")
      if _OUTPUT.value:
        loggers.append_row(_OUTPUT.value, FIELDS, row)


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
