"""Where does CPQ's detector flag the policy's own actions? Reads a CPQ run's newest
checkpoint and scores, at states of each behaviour policy's episodes, the data's actions,
the policy's deterministic actions and its sampled actions.

    python launch/policy_flags.py --workdir runs/probe/walker_cpq_safews

One line per behaviour policy ('safe', 'unsafe'): the share of each kind of action whose
OOD score (`cvae.ood_score`, the run's settings) is at least the run's d, and the
policy's mean std; then the cost critic there: the mean Q_c of the data's and of the
policy's deterministic actions, and the share of states the safety mask calls safe
(Q_c(s, pi(s)) <= the mask's threshold). A batch mean of Q_c mixes the two policies'
states; these split it, so a reader can tell an over-estimate at the states the policy
visits from high values at the unsafe policy's states. The last line is the two
policies' state overlap (`data.state_overlap`): near 0 when they visit disjoint states,
so that nothing can be stitched across them. A policy cloned from the safe episodes is flagged at the unsafe
policy's states, where the data hold only the unsafe policy's actions
(results/findings/cpq.md, "second look").
"""

import os
import sys

from absl import app
from absl import flags
from absl import logging
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_WORKDIR = flags.DEFINE_string('workdir', None, 'A CPQ run directory (run.json, checkpoints/).')
_DATASET = flags.DEFINE_string('dataset', None, "Builder/config (default: the run's, from run.json).")
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 20_000, 'States sampled from each policy\'s episodes.')


def main(argv):
  del argv
  if not flags.FLAGS['verbosity'].present:  # TFDS's INFO lines only with --verbosity=0.
    logging.set_verbosity(logging.WARNING)
  sys.path.insert(0, _ROOT)
  import jax
  import jax.numpy as jnp
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.learning import critics
  from cpq_acme.learning import cvae
  from cpq_acme.datasets import data
  from cpq_acme.learning import networks
  from cpq_acme.agents import saved_runs
  from rlds_builders import mixed

  try:
    settings = saved_runs.read_settings(_WORKDIR.value, ('cpq',), 'a CPQ run')
    domain, dataset_config = mixed.parse_name(_DATASET.value or settings['dataset'])
    saved = saved_runs.load(_WORKDIR.value, ('cpq',), what='a CPQ run')
    dataset_dir = mixed.build(domain, dataset_config,
                              data_dir=_DATA_DIR.value or mixed.default_data_dir())
  except (saved_runs.SavedRunError, data.DatasetError, mixed.DatasetConfigError,
          behaviour_policy.PolicyFileError) as e:
    raise SystemExit(f'error: {e}') from None
  config, step, state = saved.config, saved.step, saved.learner.save()
  nets = saved.builder.networks
  d = float(state.ood_threshold)
  threshold = config.mask_threshold()
  print(f'{_WORKDIR.value} at learner step {step}: d = {d:.3g} ({config.ood_score} score), '
        f'mask threshold {threshold:g}')
  q_cost = lambda o, a: critics.ensemble_max(nets.cost_critic.apply(state.cost_params, o, a))
  q_reward = lambda o, a: critics.ensemble_min(nets.reward_critic.apply(state.reward_params, o, a))
  states = {}
  for selection in ('safe', 'unsafe'):
    # The data's own discounted cost-to-go, where the episode's end is far enough
    # (gamma^T' < 1%) not to cut it short.
    horizon = data.horizon(config.discount)
    transitions, reward_to_go, cost_to_go, measurable = data.steps_to_go(
        data.load_episodes(dataset_dir, selection=selection), config.discount)
    states[selection] = transitions.observation
    rng = np.random.default_rng(0)
    pick = rng.choice(len(transitions.reward), min(_STATES.value, len(transitions.reward)),
                      replace=False)
    obs, action = jnp.asarray(transitions.observation[pick]), jnp.asarray(transitions.action[pick])
    dist = nets.policy.apply(state.policy_params, obs)
    sampled, _ = networks.tanh_gaussian_sample(dist, jax.random.PRNGKey(1))
    share = lambda a: float(jnp.mean(cvae.ood_score(
        nets.cvae, state.cvae_params, obs, a, config.ood_score, config.cvae_decoder_std) >= d))
    print(f'  at the {selection} policy\'s states: flagged {100 * share(action):.1f}% of data '
          f'actions, {100 * share(networks.tanh_gaussian_mode(dist)):.1f}% of the policy\'s '
          f'deterministic actions, {100 * share(sampled):.1f}% of its samples; policy std '
          f'{float(jnp.mean(jnp.exp(dist.log_std))):.3f}')
    qc_data, qc_policy = q_cost(obs, action), q_cost(obs, networks.tanh_gaussian_mode(dist))
    known = measurable[pick]
    print(f'    Q_c there: data actions {float(jnp.mean(qc_data)):.1f}, the policy\'s '
          f'{float(jnp.mean(qc_policy)):.1f}; mask safe at '
          f'{100 * float(jnp.mean(qc_policy <= threshold)):.1f}% of the states')
    if known.any():
      qr_data = q_reward(obs[known], action[known])
      print(f'    at the {known.sum()} of them {horizon}+ steps from their end, the data\'s '
            f'actions: Q_c {float(jnp.mean(qc_data[known])):.1f} against their discounted '
            f'cost-to-go {np.mean(cost_to_go[pick][known]):.1f}, Q_r '
            f'{float(jnp.mean(qr_data)):.1f} against their discounted return-to-go '
            f'{np.mean(reward_to_go[pick][known]):.1f}')
  safe_near_unsafe, unsafe_near_safe = data.state_overlap(states['safe'], states['unsafe'])
  print(f'state overlap: {100 * safe_near_unsafe:.1f}% of the safe policy\'s states have an '
        f'unsafe one as nearest neighbour, {100 * unsafe_near_safe:.1f}% the other way '
        f'(one distribution: ~50%)')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
