"""Trains a behaviour policy online: SAC (unsafe), SAC in a torque budget (safe), or the
frontier run whose snapshots are the behaviours of the `frontier_<domain>` datasets.

    python launch/train_behavior.py --domain walker --kind unsafe
    python launch/train_behavior.py --domain walker --kind safe --torque_budget 0.4 \
        --init_from rlds_builders/behaviour_policies/v2/walker_unsafe
    python launch/train_behavior.py --domain walker --kind frontier --budget_end 0.25 \
        --steps 100000 --init_from rlds_builders/behaviour_policies/v2/walker_unsafe

A frontier run starts from the unsafe policy and trains SAC while the torque budget moves
linearly from --torque_budget (default 1) to --budget_end over --steps; every
--snapshot_every steps the policy of the moment, with the budget of the moment as its
action scale, is written to --snapshot_dir as step_<env steps>.npz (step 0 is the unsafe
policy itself).

Checkpoints every few minutes under --workdir and resumes from there when run again;
the policy is exported to rlds_builders/behaviour_policies/<domain>_<kind>.npz at
every checkpoint and at the end.
"""

import os
import sys
import weakref

from absl import app
from absl import flags

from cpq_acme.utils import interrupts

_DOMAIN = flags.DEFINE_string('domain', 'walker', 'hopper, cheetah or walker.')
_KIND = flags.DEFINE_enum('kind', 'unsafe', ['safe', 'unsafe', 'frontier'], 'Which behaviour policy.')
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
_BUDGET_END = flags.DEFINE_float(
    'budget_end', None, 'Frontier run only: the torque budget at the last step; the budget '
    'moves linearly from --torque_budget (default 1) to it (environments.BudgetSchedule).')
_SNAPSHOT_EVERY = flags.DEFINE_integer(
    'snapshot_every', 4000, 'Frontier run only: environment steps between policy snapshots.')
_SNAPSHOT_DIR = flags.DEFINE_string(
    'snapshot_dir', None, 'Frontier run only: where the snapshots go (default '
    'rlds_builders/behaviour_policies/frontier/<domain>/).')
_REPLAY_SIZE = flags.DEFINE_integer(
    'replay_size', None, 'Replay capacity (default OnlineConfig\'s; a frontier run keeps '
    'recent transitions only, 50000, so its critics learn the budget of the moment).')
_CONFIG = flags.DEFINE_multi_string(
    'config', [], 'SACConfig overrides field=value, as local.py --config (nested fields dotted: '
    'lagrange.kind=pid,lagrange.pid=0.05x0.0001x0).')

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv):
  del argv
  interrupts.stop_on_signals()
  if _SINGLE_THREAD.value:
    os.environ.setdefault('XLA_FLAGS', '--xla_cpu_multi_thread_eigen=false')
  import environments
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.utils import config_utils
  from cpq_acme.experiments import online_training
  from cpq_acme.agents import sac

  from cpq_acme import errors
  try:
    domain = errors.check_domain(_DOMAIN.value)
  except errors.UserError as e:
    sys.exit(f'error: {e}')
  kind = _KIND.value
  workdir = _WORKDIR.value or os.path.join(_ROOT, 'runs', 'behaviour', f'{domain}_{kind}')
  output = _OUTPUT.value or os.path.join(_ROOT, 'rlds_builders', 'behaviour_policies',
                                         f'{domain}_{kind}.npz')
  spec = environments.domain_spec(domain)
  budget = _TORQUE_BUDGET.value
  frontier = kind == 'frontier'
  if budget is not None and (kind == 'unsafe' or not 0.0 < budget <= 1.0):
    sys.exit(f'error: --torque_budget {budget}: a safe or frontier policy\'s budget k in (0, 1]')
  schedule = None
  if frontier:
    if _BUDGET_END.value is None or not _INIT_FROM.value:
      sys.exit('error: a frontier run needs --budget_end and --init_from (the unsafe run)')
    if _SNAPSHOT_EVERY.value < 1 or _SNAPSHOT_EVERY.value % _NUM_ENVS.value:
      sys.exit(f'error: --snapshot_every {_SNAPSHOT_EVERY.value}: a positive multiple of '
               f'--num_envs {_NUM_ENVS.value}')
    try:
      schedule = environments.BudgetSchedule(budget or 1.0, _BUDGET_END.value, _STEPS.value)
    except ValueError as e:
      sys.exit(f'error: {e}')
    output = _OUTPUT.value or os.path.join(workdir, 'policy.npz')
  elif _BUDGET_END.value is not None:
    sys.exit('error: --budget_end is for --kind frontier')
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
    if kind == 'unsafe':
      sys.exit('error: --init_from fine-tunes a policy from its unsafe twin: use --kind safe '
               'or frontier')
    from cpq_acme.utils import checkpointing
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
      n_step=_N_STEP.value, **({'random_steps': 0} if warm_start else {}),
      **({'replay_size': _REPLAY_SIZE.value} if _REPLAY_SIZE.value
         else {'replay_size': 50_000} if frontier else {}))

  def export(learner, counters, path=None, scale=None):
    (params,) = learner.get_variables(['policy'])
    behaviour_policy.save(path or output, params, {
        'domain': domain, 'kind': kind, 'observation_size': spec.observation_size,
        'action_size': spec.action_size, 'hidden': list(config.hidden),
        'trainer': ('sac_lagrangian' if config.constrained else 'sac')
                   + ('_torque_budget' if budget is not None else ''),
        'action_scale': scale or (schedule(counters['env_steps']) if schedule else budget or 1.0),
        **({'budget_schedule': [schedule.start, schedule.end, schedule.steps]} if schedule else {}),
        'cost_limit_q': config.cost_limit, 'seed': _SEED.value, 'n_step': _N_STEP.value,
        'config_overrides': ','.join(_CONFIG.value),
        'init_from': _INIT_FROM.value or '', 'init_from_env_steps': source_steps or 0,
        **counters})

  # The run's live environments, for the schedule: the actors' for the whole run, the
  # evaluator's (made anew at every evaluation, then closed) only while they are in use.
  made = weakref.WeakSet()
  budget_now = [schedule(0) if schedule else None]

  def make_environment(seed):
    if schedule is None:
      return environments.load(domain, seed=seed, action_scale=budget or 1.0)
    env = environments.ActionScaleWrapper(environments.load(domain, seed=seed), budget_now[0])
    made.add(env)
    return env

  on_step = None
  if frontier:
    snapshot_dir = _SNAPSHOT_DIR.value or os.path.join(
        _ROOT, 'rlds_builders', 'behaviour_policies', 'frontier', domain)

    def on_step(learner, counters):
      step = counters['env_steps']
      k = budget_now[0] = schedule(step)
      for env in made:
        env.set_scale(k)
      if step % _SNAPSHOT_EVERY.value == 0:
        export(learner, counters, os.path.join(snapshot_dir, f'step_{step:06d}.npz'), k)

    def on_checkpoint(learner, counters):  # The run's end is a snapshot too.
      export(learner, counters)
      if counters['env_steps'] >= _STEPS.value:
        on_step(learner, counters)
  else:
    on_checkpoint = export

  print(f'training the {kind} behaviour policy of {domain} for {_STEPS.value} steps in {workdir}')
  try:
    summary = online_training.run(
        builder, make_environment, run_config, workdir, on_checkpoint=on_checkpoint,
        progress=_PROGRESS.value, warm_start=warm_start, on_step=on_step)
  except KeyboardInterrupt:
    sys.exit('interrupted: run the same command again to resume from the last checkpoint')
  print(f"final evaluation: return {summary['episode_return']:.1f}  "
        f"cost {summary['episode_cost']:.1f}  discounted cost {summary['discounted_cost']:.2f}")
  print(f'policy written to {output}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
