"""How many updates does FQE (`cpq_acme.learning.fqe`) need before its cost value is right?

    python launch/analyses/fqe_convergence.py --domain hopper --taus 0.005,0.05 --steps 20000

FQE of the domain's unsafe behaviour policy on the mixed dataset (all of it, as CBPL fits
FQE): since that policy collected the unsafe half of the data, its value there is known
from the data, the discounted cost-to-go of the unsafe episodes' steps. Every
`--every` updates this prints, per Polyak rate tau, the mean FQE Q_c(s, a) of the data's
actions at those steps (those far enough from the end that the cut-off sum misses < 1%)
against their cost-to-go, and the tracked dataset-state estimate that CBPL's multiplier
reads. A soft-target FQE approaches its fixed point with a time constant of about
1 / (tau (1 - gamma)) updates (20k at tau = 0.005, gamma = 0.99), so a phase much shorter
than that under-reads every value; `--output` appends the figures as CSV rows.
"""

import os
import sys
import time

from absl import app
from absl import flags
from absl import logging
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_DOMAIN = flags.DEFINE_string('domain', 'hopper', 'hopper, cheetah or walker.')
_DATASET_CONFIG = flags.DEFINE_string('dataset_config', 'full', 'Config of mixed_<domain>.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_TAUS = flags.DEFINE_list('taus', ['0.005', '0.05'], 'Polyak rates of the FQE target network.')
_STEPS = flags.DEFINE_integer('steps', 20_000, 'FQE updates per tau.')
_EVERY = flags.DEFINE_integer('every', 2_000, 'Updates between readings.')
_STATES = flags.DEFINE_integer('states', 10_000, 'Unsafe-episode steps the reading averages.')
_LEARNING_RATE = flags.DEFINE_float('learning_rate', 3e-4, 'Adam step size (CBPL: 3e-4).')
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the readings to.')

FIELDS = ('domain', 'tau', 'learning_rate', 'updates', 'q_cost_data', 'cost_to_go',
          'estimate_cost', 'seconds')
_BATCH, _PER_CALL, _GAMMA = 256, 10, 0.99


def main(argv):
  del argv
  if not flags.FLAGS['verbosity'].present:
    logging.set_verbosity(logging.WARNING)
  sys.path.insert(0, _ROOT)
  import jax
  import jax.numpy as jnp
  import optax
  import environments
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.datasets import data
  from cpq_acme.learning import fqe
  from cpq_acme.learning import learning_utils
  from cpq_acme.utils import loggers
  from rlds_builders import mixed

  try:
    environments.check_domain(_DOMAIN.value)
    try:
      taus = [float(t) for t in _TAUS.value]
    except ValueError:
      taus = []
    if not taus or not all(0 < t <= 1 for t in taus):
      raise ValueError(f"bad --taus {','.join(_TAUS.value)!r}: numbers in (0, 1]")
    dataset_dir = mixed.build(_DOMAIN.value, _DATASET_CONFIG.value,
                              data_dir=_DATA_DIR.value or mixed.default_data_dir())
    policy = mixed.load_policy(_DOMAIN.value, 'unsafe')
  except (ValueError, data.DatasetError, mixed.DatasetConfigError,  # Unknown domains too.
          behaviour_policy.PolicyFileError) as e:
    raise SystemExit(f'error: {e}') from None
  act = behaviour_policy.jax_policy(policy)
  transitions = data.load_transitions(dataset_dir)
  unsafe = data.steps_to_go(data.load_episodes(dataset_dir, selection='unsafe'), _GAMMA)
  far = np.flatnonzero(unsafe.far_from_end)
  pick = np.random.default_rng(0).choice(far, min(_STATES.value, len(far)), replace=False)
  obs, actions = jnp.asarray(unsafe.transitions.observation[pick]), jnp.asarray(
      unsafe.transitions.action[pick])
  cost_to_go = float(np.mean(unsafe.cost_to_go[pick]))

  network = fqe.make_network()
  optimizer = optax.adam(_LEARNING_RATE.value)
  for tau in taus:
    update = fqe.make_update_step(network, act, optimizer, _GAMMA, tau, estimate_rate=0.01)

    call = fqe.make_scanned_evaluation(update, policy.params)
    q_cost = jax.jit(lambda p: jnp.mean(network.apply(p, obs, actions)[1]))
    carry = (fqe.init(network, optimizer, obs.shape[-1], actions.shape[-1],
                      jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    iterator = data.make_iterator(transitions, _BATCH * _PER_CALL, seed=0)
    start = time.time()
    for i in range(1, _STEPS.value // _PER_CALL + 1):
      carry, metrics = call(carry, learning_utils.stack_batches(next(iterator), _PER_CALL))
      if (i * _PER_CALL) % _EVERY.value == 0:
        row = {'domain': _DOMAIN.value, 'tau': tau, 'learning_rate': _LEARNING_RATE.value,
               'updates': i * _PER_CALL, 'q_cost_data': float(q_cost(carry[0].params)),
               'cost_to_go': cost_to_go, 'estimate_cost': float(metrics['fqe_cost_value']),
               'seconds': round(time.time() - start, 1)}
        print(f"tau {tau:g}: {row['updates']} updates, Q_c at the unsafe data "
              f"{row['q_cost_data']:.1f} vs cost-to-go {cost_to_go:.1f}; dataset-state "
              f"estimate {row['estimate_cost']:.1f} ({row['seconds']:.0f} s)", flush=True)
        if _OUTPUT.value:
          loggers.append_row(_OUTPUT.value, FIELDS, row)


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
