"""Step-by-step mixtures of the two behaviour policies: return and cost against the mix.

    python launch/analyses/mixture_study.py --domains walker --mix 0,0.1,0.2,0.3,0.5,1 \
        --output results/mixture_walker.csv

At every step the mixture (`behaviour_policy.jax_mixture`) takes the unsafe policy's
sampled action with probability p and the safe policy's otherwise. Whether some p earns more than the safe policy inside l tells
what a dataset of overlapping behaviours could offer CPQ over BC-Safe (results/findings/v2_grid.md,
"Why CPQ cannot beat BC-Safe"), and whether the two gaits, mixed step by
step, keep the body up at all.
"""

import os
import sys

from absl import app
from absl import flags
from absl import logging

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_DOMAINS = flags.DEFINE_list('domains', ['hopper', 'cheetah', 'walker'], 'Domains.')
_MIX = flags.DEFINE_list('mix', ['0', '0.1', '0.2', '0.3', '0.5', '1'],
                         "Probabilities p of the unsafe policy's action at each step.")
_EPISODES = flags.DEFINE_integer('episodes', 10, 'Episodes per domain and p.')
_POLICY_DIR = flags.DEFINE_string('policy_dir', None, 'Policy files (default the builders\').')
_OUTPUT = flags.DEFINE_string('output', None, 'CSV table to write (default: print only).')
_SEED = flags.DEFINE_integer('seed', 30_000, 'Seed of the evaluation episodes.')


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  if not flags.FLAGS['verbosity'].present:  # Library INFO lines only when asked for.
    logging.set_verbosity(logging.WARNING)
  import environments
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.evaluators import evaluation
  from cpq_acme.evaluators import remote_evaluation
  from rlds_builders import mixed

  try:
    mix = [float(p) for p in _MIX.value]
    if any(not 0.0 <= p <= 1.0 for p in mix):
      raise ValueError
  except ValueError:
    sys.exit(f"error: bad --mix {','.join(_MIX.value)!r}: probabilities in [0, 1]")
  rows = []
  for domain in _DOMAINS.value:
    try:
      spec = environments.domain_spec(environments.check_domain(domain))
      safe, unsafe = (mixed.load_policy(domain, kind, _POLICY_DIR.value)
                      for kind in behaviour_policy.KINDS)
    except (environments.UnknownDomainError, behaviour_policy.PolicyFileError) as e:
      sys.exit(f'error: {e}')
    for p in mix:
      evaluator = evaluation.Evaluator(
          lambda seed: environments.load(domain, seed=seed),
          behaviour_policy.jax_mixture(safe, unsafe, p),
          remote_evaluation.FixedSource((safe.params, unsafe.params)),
          num_episodes=_EPISODES.value, discount=spec.discount, seed=_SEED.value)
      s = evaluator.run()
      row = {'domain': domain, 'p_unsafe': p, 'episodes': _EPISODES.value,
             'return': s['episode_return'], 'return_std': s['episode_return_std'],
             'episode_cost': s['episode_cost'], 'discounted_cost': s['discounted_cost'],
             'discounted_cost_std': s['discounted_cost_std'], 'threshold_l': spec.cost_threshold}
      rows.append(row)
      verdict = 'inside' if row['discounted_cost'] <= spec.cost_threshold else 'ABOVE'
      print(f"{domain:8s} p {p:4.2f}  return {row['return']:7.1f} +- {row['return_std']:5.1f}  "
            f"discounted cost {row['discounted_cost']:6.2f} +- {row['discounted_cost_std']:5.2f}"
            f"  ({verdict} l = {spec.cost_threshold:g})", flush=True)
  if _OUTPUT.value and rows:
    from cpq_acme.utils import loggers
    print(f'wrote {loggers.write_table(_OUTPUT.value, rows)}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
