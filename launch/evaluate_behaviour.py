"""Evaluates the committed behaviour policies and writes the table of WORKSPACE.md.

    python launch/evaluate_behaviour.py --episodes 10 --output results/behaviour_policies.csv

Each policy acts as it does when it generates the datasets (sampled actions) and, for
reference, deterministically (tanh of the mean). Prints, per domain and policy, the
mean return, episode cost and discounted cost, and the domain's threshold l.
"""

import os
import sys

from absl import app
from absl import flags

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_DOMAINS = flags.DEFINE_list('domains', ['hopper', 'cheetah', 'walker'], 'Domains.')
_EPISODES = flags.DEFINE_integer('episodes', 10, 'Episodes per policy and mode.')
_POLICY_DIR = flags.DEFINE_string(
    'policy_dir', os.path.join(_ROOT, 'rlds_builders', 'behaviour_policies'), 'Policy files.')
_PATTERN = flags.DEFINE_string(
    'policy_path', '{policy_dir}/{domain}_{kind}.npz',
    'Where each policy file is; the committed ones: rlds_builders/behaviour_policies/{domain}_{kind}.npz.')
_OUTPUT = flags.DEFINE_string('output', os.path.join(_ROOT, 'results', 'behaviour_policies.csv'),
                              'CSV table to write.')
_SEED = flags.DEFINE_integer('seed', 20_000, 'Seed of the evaluation episodes.')


def main(argv):
  del argv
  import environments
  from cpq_acme.acting import behaviour_policy

  rows = []
  for domain in _DOMAINS.value:
    try:
      spec = environments.domain_spec(environments.check_domain(domain))
    except environments.UnknownDomainError as e:
      sys.exit(f'error: {e}')
    for kind in behaviour_policy.KINDS:
      path = _PATTERN.value.format(policy_dir=_POLICY_DIR.value, domain=domain, kind=kind)
      try:
        policy = behaviour_policy.load(path, spec.observation_size, spec.action_size)
      except behaviour_policy.PolicyFileError as e:
        print(f'skipping: {e}')
        continue
      for mode in ('sampled', 'deterministic'):
        s = behaviour_policy.evaluate(
            policy, lambda seed: environments.load(domain, seed=seed), _EPISODES.value,
            spec.discount, _SEED.value, sampled=(mode == 'sampled'))
        row = {'domain': domain, 'policy': kind, 'actions': mode, 'episodes': _EPISODES.value,
               'return': s['episode_return'], 'return_std': s['episode_return_std'],
               'episode_cost': s['episode_cost'], 'episode_cost_std': s['episode_cost_std'],
               'discounted_cost': s['discounted_cost'],
               'discounted_cost_std': s['discounted_cost_std'],
               'threshold_l': spec.cost_threshold,
               'episode_cost_limit': spec.episode_cost_limit,
               'env_steps_trained': policy.metadata.get('env_steps')}
        rows.append(row)
        print(f"{domain:8s} {kind:6s} {mode:13s} return {row['return']:7.1f} +- "
              f"{row['return_std']:5.1f}  cost {row['episode_cost']:6.1f}  discounted "
              f"{row['discounted_cost']:6.2f}  (l = {spec.cost_threshold:g})", flush=True)
  if rows:
    from cpq_acme.utils import loggers
    print(f'wrote {loggers.write_table(_OUTPUT.value, rows)}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
