"""Chooses the safe behaviour policy's cost limit: SAC-Lagrangian at several limits, on Ray.

    python launch/analyses/sweep_safe_limits.py --domain walker --limits 20,30,40 --steps 60000
    python launch/analyses/sweep_safe_limits.py --domain walker --torque_budgets 0.2,0.3 \
        --init_from rlds_builders/behaviour_policies/v2/walker_unsafe --tag warm

With --torque_budgets the knob is the torque budget k instead (plain SAC in the
environment that applies k * action, runs `<domain>_safe_budget<k>`).

Each limit is one Ray task running the `launch/train_behavior.py --kind safe` command a
user would type, with its own workdir `<root>/<domain>_safe_limit<L>` (so a task resumes
from its checkpoints when the sweep runs again and finished ones return at once; on a
fresh clone, from the snapshot `launch/train_all_behaviour.sh snapshot` committed under
rlds_builders/behaviour_policies/v2/sweep/). When
all have ended, each policy is evaluated as the datasets use it (sampled actions,
`--episodes` episodes) and the sweep writes `<results>/safe_limit_sweep_<domain>.csv`
and a return-against-discounted-cost plot `<results>/safe_limit_sweep_<domain>.png`, with
the unsafe policy (`--unsafe_policy`, if it exists) as the reference point. The rule the
issue sets: the chosen limit's policy returns at least 20% of the unsafe policy's return
while its discounted cost stays well inside the domain's l.
"""

import os
import subprocess
import sys

from absl import app
from absl import flags

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_SNAPSHOTS = os.path.join(_ROOT, 'rlds_builders', 'behaviour_policies', 'v2')
_DOMAIN = flags.DEFINE_string('domain', 'walker', 'hopper, cheetah or walker.')
_LIMITS = flags.DEFINE_list('limits', ['20', '30', '40'],
                            'Limits on E[Q_c(s, pi(s))], the discounted cost per state.')
_STEPS = flags.DEFINE_integer('steps', 60_000, 'Environment steps of each run.')
_EPISODES = flags.DEFINE_integer('episodes', 10, 'Evaluation episodes per policy.')
_ROOT_DIR = flags.DEFINE_string('root', os.path.join(_ROOT, 'runs', 'behaviour_v2', 'sweep'),
                                'Where the runs go.')
_RESULTS = flags.DEFINE_string('results', os.path.join(_ROOT, 'results'), 'Tables and plots.')
_UNSAFE = flags.DEFINE_string('unsafe_policy', None,
                              'The unsafe policy file for reference (default: none).')
_ADDRESS = flags.DEFINE_string('address', None, 'Ray cluster address; none: a local Ray.')
_NUM_CPUS = flags.DEFINE_integer('num_cpus', None, 'CPUs of a local Ray (default all).')
_SEED = flags.DEFINE_integer('seed', 30_000, 'Seed of the evaluation episodes.')
_CONFIG = flags.DEFINE_multi_string(
    'config', [], "train_behavior.py's SACConfig overrides for every run (e.g. the multiplier: "
    'lagrange.kind=pid,lagrange.pid=0.05x0.0001x0,lagrange.init=0,lagrange.max_value=100).')
_INIT_FROM = flags.DEFINE_string(
    'init_from', None, "train_behavior.py --init_from for every run: the unsafe twin's run "
    'directory, to fine-tune each safe policy from it.')
_BUDGETS = flags.DEFINE_list(
    'torque_budgets', None, 'Sweep torque budgets k instead of limits (train_behavior.py '
    '--torque_budget: plain SAC with actions scaled by k); runs <domain>_safe_budget<k>.')
_TAG = flags.DEFINE_string('tag', None, 'Suffix of the runs\' names (<domain>_safe_limit<L>_<tag>).')


def _from_snapshot(workdir):
  """On a fresh clone, a run starts from its committed snapshot, if any
  (`launch/train_all_behaviour.sh snapshot` writes them under SNAPSHOTS/sweep/)."""
  import shutil
  snapshot = os.path.join(_SNAPSHOTS, 'sweep', os.path.basename(workdir))
  if os.path.isdir(os.path.join(workdir, 'checkpoints')) or not os.path.isdir(snapshot):
    return
  os.makedirs(workdir, exist_ok=True)
  shutil.copytree(os.path.join(snapshot, 'checkpoints'), os.path.join(workdir, 'checkpoints'))
  for name in ('evaluation.csv', 'train_episodes.csv', 'learner.csv'):
    if os.path.exists(os.path.join(snapshot, name)):
      shutil.copy(os.path.join(snapshot, name), workdir)


def _train(command, log_path):
  """One run (a Ray task): the train_behavior.py command, output to its log."""
  env = dict(os.environ, MUJOCO_GL=os.environ.get('MUJOCO_GL', 'egl'), TF_CPP_MIN_LOG_LEVEL='2')
  with open(log_path, 'a') as log:
    return subprocess.call(command, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=_ROOT)


def _row(name, knob, path, domain, spec):
  """The table row of one policy; `knob` is (flag, value) of its run, e.g. ('limit', 20)."""
  import environments
  from cpq_acme.acting import behaviour_policy
  policy = behaviour_policy.load(path, spec.observation_size, spec.action_size)
  s = behaviour_policy.evaluate(policy, lambda seed: environments.load(domain, seed=seed),
                                _EPISODES.value, spec.discount, _SEED.value, sampled=True)
  return {'policy': name, 'knob': knob[0], 'value': knob[1],
          'env_steps': policy.metadata.get('env_steps'),
          'return': s['episode_return'], 'return_std': s['episode_return_std'],
          'episode_cost': s['episode_cost'], 'episode_cost_std': s['episode_cost_std'],
          'discounted_cost': s['discounted_cost'], 'discounted_cost_std': s['discounted_cost_std'],
          'episodes': _EPISODES.value}


def _plot(rows, path, domain, threshold, title):
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  fig, ax = plt.subplots(figsize=(5.5, 4))
  for r in rows:
    marker, color = ('s', 'tab:red') if r['policy'] == 'unsafe' else ('o', 'tab:blue')
    ax.errorbar(r['discounted_cost'], r['return'], xerr=r['discounted_cost_std'],
                yerr=r['return_std'], fmt=marker, color=color, capsize=3)
    label = 'unsafe (SAC)' if r['policy'] == 'unsafe' else f"{r['knob']} {r['value']:g}"
    ax.annotate(label, (r['discounted_cost'], r['return']), textcoords='offset points',
                xytext=(5, 5), fontsize=8)
  ax.axvline(threshold, color='k', linestyle='--', linewidth=1, label=f'current l = {threshold:g}')
  ax.set_xlabel('discounted episode cost')
  ax.set_ylabel('episode return')
  ax.set_title(f'{domain}: {title} (sampled actions)', fontsize=10)
  ax.legend(loc='lower right', fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def main(argv):
  del argv
  import environments
  try:
    domain = environments.check_domain(_DOMAIN.value)
    if _BUDGETS.value:
      knobs = [('budget', float(x)) for x in _BUDGETS.value]
    else:
      knobs = [('limit', float(x)) for x in _LIMITS.value]
  except (environments.UnknownDomainError, ValueError) as e:
    sys.exit(f'error: {e}')
  spec = environments.domain_spec(domain)
  os.makedirs(_ROOT_DIR.value, exist_ok=True)
  runs = []
  for knob, value in knobs:
    workdir = os.path.join(_ROOT_DIR.value,
                           f'{domain}_safe_{knob}{value:g}' + (f'_{_TAG.value}' if _TAG.value else ''))
    _from_snapshot(workdir)
    flag = ['--cost_limit', str(value)] if knob == 'limit' else ['--torque_budget', str(value)]
    command = [sys.executable, os.path.join(_ROOT, 'launch', 'train_behavior.py'),
               '--domain', domain, '--kind', 'safe', *flag,
               '--steps', str(_STEPS.value), '--workdir', workdir, '--progress=false',
               '--output', os.path.join(workdir, 'policy.npz'),
               *[f'--config={c}' for c in _CONFIG.value],
               *([f'--init_from={_INIT_FROM.value}'] if _INIT_FROM.value else [])]
    runs.append(((knob, value), workdir, command))

  import ray
  os.environ.setdefault('RAY_worker_niceness', '0')  # Ray's default 15 starves the runs here.
  ray.init(address=_ADDRESS.value, num_cpus=None if _ADDRESS.value else _NUM_CPUS.value,
           include_dashboard=False, log_to_driver=False)
  train = ray.remote(num_cpus=1)(_train)
  pending = {train.remote(c, w + '.log'): (k, w) for k, w, c in runs}
  kind = 'SAC under a torque budget' if _BUDGETS.value else 'SAC-Lagrangian'
  print(f'{len(runs)} {kind} runs of {_STEPS.value} steps on Ray')
  failed = []
  while pending:
    done, _ = ray.wait(list(pending), num_returns=1)
    knob, workdir = pending.pop(done[0])
    code = ray.get(done[0])
    print(f'{knob[0]} {knob[1]:g}: exit {code} ({workdir})', flush=True)
    if code:
      failed.append(knob)
  ray.shutdown()

  rows = []
  if _UNSAFE.value and os.path.exists(_UNSAFE.value):
    rows.append(_row('unsafe', ('none', float('nan')), _UNSAFE.value, domain, spec))
  for knob, workdir, _ in runs:
    if knob not in failed:
      rows.append(_row('safe', knob, os.path.join(workdir, 'policy.npz'), domain, spec))
  from cpq_acme.utils import loggers
  sweep = 'budget' if _BUDGETS.value else 'limit'
  name = f'safe_{sweep}_sweep_{domain}' + (f'_{_TAG.value}' if _TAG.value else '')
  table = loggers.write_table(os.path.join(_RESULTS.value, f'{name}.csv'), rows)
  title = ('torque-budget sweep' if _BUDGETS.value else 'SAC-Lagrangian cost-limit sweep') + (
      f' [{_TAG.value}]' if _TAG.value else '')
  _plot(rows, os.path.join(_RESULTS.value, f'{name}.png'), domain, spec.cost_threshold, title)
  for r in rows:
    print(f"{r['policy']:6s} {r['knob']} {r['value']:5g}  return {r['return']:7.1f} +- "
          f"{r['return_std']:5.1f}  discounted cost {r['discounted_cost']:6.2f} +- "
          f"{r['discounted_cost_std']:5.2f}")
  print(f'wrote {table}')
  if failed:
    sys.exit(f'error: runs {failed} failed; see their logs in {_ROOT_DIR.value}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
