"""Measures the online (behaviour-policy) training loop against its learner alone.

    python launch/benchmarks/benchmark_online.py --domain hopper
    python launch/benchmarks/benchmark_online.py --domain hopper --cost_limit 10    # SAC-Lagrangian

Two figures, in one process, on the real parts (dm_control, Reverb, the SAC learner):
- update-only: the learner's `step()` on batches sampled from a Reverb table pre-filled
  with random transitions (sampling included, nothing else running);
- the loop: `online_training.run` at one update per environment step (its defaults:
  lock-step environments, packed Reverb writes, asynchronous learner calls), timed over
  the last `--measure_steps` environment steps after `--warmup_steps`.
The ratio loop / update-only is how much of the learner's ceiling the loop keeps.

The last line printed is `env_steps_per_second: X`.
"""

import csv
import os
import shutil
import tempfile
import time

from absl import app
from absl import flags
import numpy as np

_DOMAIN = flags.DEFINE_string('domain', 'hopper', 'hopper, cheetah or walker.')
_COST_LIMIT = flags.DEFINE_float('cost_limit', None, 'Train SAC-Lagrangian with this limit.')
_NUM_ENVS = flags.DEFINE_integer('num_envs', 10, 'Environments in lock-step.')
_UPDATE_CALLS = flags.DEFINE_integer('update_calls', 30, 'Timed learner calls (update-only).')
_WARMUP = flags.DEFINE_integer('warmup_steps', 10_000, 'Environment steps before timing.')
_MEASURE = flags.DEFINE_integer('measure_steps', 10_000, 'Timed environment steps.')
_THREADS = flags.DEFINE_enum('xla_threads', 'one', ['one', 'all'],
                             "XLA's CPU threads: 'one' (how two runs share this machine) or all.")


def _update_only(builder, layout, seed=0):
  """Learner updates per second on batches sampled from a pre-filled Reverb table."""
  import jax
  import reverb
  from cpq_acme.acting import adders
  from cpq_acme.acting import replay
  from cpq_acme import types
  server = replay.make_server(builder.observation_size, builder.action_size, 100_000, min_size=1)
  try:
    address = f'localhost:{server.port}'
    adder = adders.ReverbTransitionAdder(reverb.Client(address), replay.TABLE, layout)
    rng = np.random.default_rng(seed)
    n, o, a = 20_000, builder.observation_size, builder.action_size
    adder.add_batch(types.Transition(
        rng.standard_normal((n, o), dtype=np.float32), rng.uniform(-1, 1, (n, a)).astype(np.float32),
        rng.uniform(0, 1, n).astype(np.float32), rng.uniform(0, 1, n).astype(np.float32),
        np.ones(n, np.float32), rng.standard_normal((n, o), dtype=np.float32)))
    adder.close()
    iterator = replay.make_dataset_iterator(address, builder.iterator_batch_size, layout)
    learner = builder.make_learner(iterator, jax.random.PRNGKey(seed))
    for _ in range(3):
      jax.block_until_ready(learner.step())
    start = time.perf_counter()
    for _ in range(_UPDATE_CALLS.value):
      metrics = learner.step()
    jax.block_until_ready(metrics)
    return _UPDATE_CALLS.value * builder.config.updates_per_call / (time.perf_counter() - start)
  finally:
    server.stop()


def main(argv):
  del argv
  if _THREADS.value == 'one':
    os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                               ' --xla_cpu_multi_thread_eigen=false').strip()
  import environments
  domain = environments.check_domain(_DOMAIN.value)
  spec = environments.domain_spec(domain)
  # The loop logs a learner row (the figure read below) at episode ends.
  if _WARMUP.value + _MEASURE.value < spec.episode_length * _NUM_ENVS.value:
    raise SystemExit(
        f'error: --warmup_steps + --measure_steps ({_WARMUP.value + _MEASURE.value}) must '
        f'reach the end of an episode, {spec.episode_length} steps an environment: at least '
        f'{spec.episode_length * _NUM_ENVS.value} with --num_envs {_NUM_ENVS.value}')
  from cpq_acme.experiments import online_training
  from cpq_acme.acting import replay
  from cpq_acme.agents import sac

  config = sac.SACConfig(cost_limit=_COST_LIMIT.value, updates_per_call=_NUM_ENVS.value)
  builder = sac.builder.SACBuilder(config, spec.observation_size, spec.action_size)
  layout = replay.TransitionLayout(spec.observation_size, spec.action_size)
  updates = _update_only(builder, layout)
  print(f'{domain} {"SAC-Lagrangian" if config.constrained else "SAC"}, '
        f'xla threads {_THREADS.value}, {_NUM_ENVS.value} environments')
  print(f'update_only_updates_per_second: {updates:.1f}')

  workdir = tempfile.mkdtemp(prefix='benchmark_online_')
  try:
    warmup = min(5_000, _WARMUP.value)  # Random actions, then updates from here on.
    run_config = online_training.OnlineConfig(
        total_steps=_WARMUP.value + _MEASURE.value, random_steps=warmup, min_replay=warmup,
        eval_every=10**12, eval_episodes=1, checkpoint_minutes=10**6, num_envs=_NUM_ENVS.value)
    online_training.run(builder, lambda seed: environments.load(domain, seed=seed), run_config,
                        workdir, progress=False)
    with open(os.path.join(workdir, 'learner.csv'), newline='') as f:
      rows = list(csv.DictReader(f))
    # The learner log's rate is over the interval since its previous row.
    last = rows[-1]
    steps_per_second = float(last['env_steps_per_second'])
    print(f"loop over env steps {int(float(last['env_steps'])) - _MEASURE.value}-"
          f"{int(float(last['env_steps']))}: {steps_per_second:.1f} env steps/s at one update "
          f'a step, {100 * steps_per_second / updates:.0f}% of update-only')
  finally:
    shutil.rmtree(workdir, ignore_errors=True)
  print(f'env_steps_per_second: {steps_per_second:.1f}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
