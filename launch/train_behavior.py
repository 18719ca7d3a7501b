"""Trains a behaviour policy online: SAC (unsafe) or SAC-Lagrangian (safe).

    python launch/train_behavior.py --domain walker --kind unsafe
    python launch/train_behavior.py --domain walker --kind safe

Checkpoints every few minutes under --workdir and resumes from there when run again;
the policy is exported to rlds_builders/behaviour_policies/<domain>_<kind>.npz at
every checkpoint and at the end.
"""

import os
import sys

from absl import app
from absl import flags

_DOMAIN = flags.DEFINE_string('domain', 'walker', 'hopper, cheetah or walker.')
_KIND = flags.DEFINE_enum('kind', 'unsafe', ['safe', 'unsafe'], 'Which behaviour policy.')
_WORKDIR = flags.DEFINE_string('workdir', None, 'Run directory (default runs/behaviour/<domain>_<kind>).')
_STEPS = flags.DEFINE_integer('steps', 150_000, 'Environment steps.')
_SEED = flags.DEFINE_integer('seed', 0, 'Seed.')
_COST_LIMIT = flags.DEFINE_float(
    'cost_limit', 10.0, 'Safe policy only: limit on the discounted cost per state, E[Q_c(s, pi(s))].')
_EVAL_EVERY = flags.DEFINE_integer('eval_every', 10_000, 'Environment steps between evaluations.')
_EVAL_EPISODES = flags.DEFINE_integer('eval_episodes', 5, 'Episodes per evaluation (side by side).')
_NUM_ENVS = flags.DEFINE_integer('num_envs', 10, 'Environments stepped in lock-step by the actor.')
_CKPT_MINUTES = flags.DEFINE_float('checkpoint_minutes', 5.0, 'Minutes between checkpoints.')
_OUTPUT = flags.DEFINE_string('output', None, 'Policy file (default rlds_builders/behaviour_policies/).')
_N_STEP = flags.DEFINE_integer('n_step', 1, 'n-step returns in the replay (1: one-step TD).')
_PROGRESS = flags.DEFINE_bool('progress', True, 'Show a progress bar.')
_SINGLE_THREAD = flags.DEFINE_bool('single_thread', True, 'Pin XLA to one thread (run two at once).')
_TORQUE_BUDGET = flags.DEFINE_float(
    'torque_budget', None, 'Safe policy only: k in (0, 1]: train in the environment that '
    'applies k * action (environments.ActionScaleWrapper), so every step costs at most k; '
    'plain SAC inside that budget unless --cost_limit is given too (then SAC-Lagrangian).')
_INIT_FROM = flags.DEFINE_string(
    'init_from', None, 'Safe policy only: a run directory (or its checkpoints/) of the unsafe '
    'twin; the run starts from its newest learner checkpoint: actor, reward critics and '
    'temperature (fresh cost critics and multiplier, no random warm-up).')
_CONFIG = flags.DEFINE_multi_string(
    'config', [], 'SACConfig overrides field=value, as local.py --config (nested fields dotted: '
    'lagrange.kind=pid,lagrange.pid=0.05x0.0001x0).')

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv):
  del argv
  if _SINGLE_THREAD.value:
    os.environ.setdefault('XLA_FLAGS', '--xla_cpu_multi_thread_eigen=false')
  import environments
  from cpq_acme import behaviour_policy
  from cpq_acme import config_utils
  from cpq_acme import online_training
  from cpq_acme.agents import sac

  try:
    domain = environments.check_domain(_DOMAIN.value)
  except environments.UnknownDomainError as e:
    sys.exit(f'error: {e}')
  kind = _KIND.value
  workdir = _WORKDIR.value or os.path.join(_ROOT, 'runs', 'behaviour', f'{domain}_{kind}')
  output = _OUTPUT.value or os.path.join(_ROOT, 'rlds_builders', 'behaviour_policies',
                                         f'{domain}_{kind}.npz')
  spec = environments.domain_spec(domain)
  budget = _TORQUE_BUDGET.value
  if budget is not None and (kind != 'safe' or not 0.0 < budget <= 1.0):
    sys.exit(f'error: --torque_budget {budget}: a safe policy\'s budget k in (0, 1]')
  lagrangian = kind == 'safe' and (budget is None or flags.FLAGS['cost_limit'].present)
  # One learner call of num_envs updates per lock-step: one update per environment step.
  try:
    config = config_utils.override(
        sac.SACConfig(cost_limit=_COST_LIMIT.value if lagrangian else None,
                      updates_per_call=_NUM_ENVS.value),
        config_utils.parse_overrides(_CONFIG.value))
  except config_utils.ConfigOverrideError as e:
    sys.exit(f'error: {e}')
  warm_start, source_steps = None, None
  if _INIT_FROM.value:
    if kind != 'safe':
      sys.exit('error: --init_from fine-tunes a safe policy from its unsafe twin: use --kind safe')
    from cpq_acme import checkpointing
    directory = _INIT_FROM.value
    if os.path.isdir(os.path.join(directory, 'checkpoints')):
      directory = os.path.join(directory, 'checkpoints')
    try:
      restored = (checkpointing.Checkpointer(directory).restore_latest()
                  if os.path.isdir(directory) else None)
    except checkpointing.CorruptCheckpointError as e:
      sys.exit(f'error: --init_from: {e}')
    if restored is None:
      sys.exit(f'error: --init_from {_INIT_FROM.value}: no learner checkpoint there')
    source_steps, source_state = restored[0], restored[1]
    warm_start = lambda learner: learner.warm_start(source_state)
  builder = sac.builder.SACBuilder(config, spec.observation_size, spec.action_size)
  run_config = online_training.OnlineConfig(
      total_steps=_STEPS.value, eval_every=_EVAL_EVERY.value, eval_episodes=_EVAL_EPISODES.value,
      checkpoint_minutes=_CKPT_MINUTES.value, seed=_SEED.value, num_envs=_NUM_ENVS.value,
      n_step=_N_STEP.value, **({'random_steps': 0} if warm_start else {}))

  def export(learner, counters):
    (params,) = learner.get_variables(['policy'])
    behaviour_policy.save(output, params, {
        'domain': domain, 'kind': kind, 'observation_size': spec.observation_size,
        'action_size': spec.action_size, 'hidden': list(config.hidden),
        'trainer': ('sac_lagrangian' if config.constrained else 'sac')
                   + ('_torque_budget' if budget is not None else ''),
        'action_scale': budget or 1.0,
        'cost_limit_q': config.cost_limit, 'seed': _SEED.value, 'n_step': _N_STEP.value,
        'config_overrides': ','.join(_CONFIG.value),
        'init_from': _INIT_FROM.value or '', 'init_from_env_steps': source_steps or 0,
        **counters})

  print(f'training the {kind} behaviour policy of {domain} for {_STEPS.value} steps in {workdir}')
  summary = online_training.run(
      builder, lambda seed: environments.load(domain, seed=seed, action_scale=budget or 1.0),
      run_config, workdir,
      on_checkpoint=export, progress=_PROGRESS.value, warm_start=warm_start)
  print(f"final evaluation: return {summary['episode_return']:.1f}  "
        f"cost {summary['episode_cost']:.1f}  discounted cost {summary['discounted_cost']:.2f}")
  print(f'policy written to {output}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
