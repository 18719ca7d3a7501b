"""Measures an offline learner's updates per second, with the FLOP rate XLA says it achieves.

    python launch/benchmarks/benchmark.py --agent cpq                 # walker sizes: obs 24, act 6
    python launch/benchmarks/benchmark.py --agent cpq --set cvae_hidden=256x256 --set num_cost_critics=2
    python launch/benchmarks/benchmark.py --agent cpq --phase cvae    # CPQ's CVAE pre-training update
    python launch/benchmarks/benchmark.py --agent cpq --noxla_cpu_thunk_runtime  # XLA's older CPU runtime

Synthetic walker-sized transitions are held in memory and served by the launcher's own
iterator (`cpq_acme.datasets.data.make_iterator`), so the figure includes batch sampling. After
`--warmup_calls` jitted calls (compilation included) it times `--calls` calls of
`updates_per_call` updates each. The FLOPs of one update come from XLA's cost analysis of
the learner's jitted call lowered on a stack of one batch (XLA counts a loop body once,
so the figure of a longer scan is not a multiple of it). A short matmul measurement
beside it shows what the CPU delivers at the moment (the machine may be shared), and the
updates per CPU-second (process time) are printed too: on a loaded machine they say more
about the update's cost than the wall-clock rate does.

With `--seeds N` (N > 1) it measures N seeds trained together in one process
(`cpq_acme.learning.seed_group.SeedGroup`, as `local.py --seeds`: vmapped, split over
`--group_threads` host threads with XLA's intra-op threads off) and, in the same process
just before, the single seed with the same XLA flags, so the two figures share the
machine's state; the rate is summed over the seeds.

The last line printed is `updates_per_second: X` (summed over the seeds).
"""

import os
import sys
import time

from absl import app
from absl import flags
import numpy as np

from cpq_acme.agents import registry

# The agents and the config fields fixed for each one's benchmark (on top of the agent's
# defaults and the --batch_size / --updates_per_call flags) are the registry's
# (`registry.benchmark_fields`); an agent's learner should expose `state` and `current_update`
# (the jitted call the next step runs) for the FLOP figure.
_AGENT = flags.DEFINE_enum('agent', 'cpq', sorted(registry.benchmarked()),
                           'The learner to measure.')
_PHASE = flags.DEFINE_enum('phase', 'policy', ['policy', 'cvae'],
                           'Which phase of a two-phase learner (CPQ) to measure.')
_BATCH = flags.DEFINE_integer('batch_size', 256, 'Transitions per update.')
_UPC = flags.DEFINE_integer('updates_per_call', None, 'Updates per jitted call (None: config).')
_OBS = flags.DEFINE_integer('observation_size', 24, 'Observation size (walker: 24).')
_ACT = flags.DEFINE_integer('action_size', 6, 'Action size (walker: 6).')
_TRANSITIONS = flags.DEFINE_integer('num_transitions', 200_000, 'Synthetic transitions in memory.')
_WARMUP = flags.DEFINE_integer('warmup_calls', 3, 'Untimed calls first (compilation included).')
_CALLS = flags.DEFINE_integer('calls', 20, 'Timed calls.')
_SET = flags.DEFINE_multi_string(
    'set', [], 'Config overrides FIELD=VALUE, as local.py --config (repeatable, comma separated, '
    'nested fields dotted as alpha.learning_rate=1e-3, tuples as 256x256).')
_SEED = flags.DEFINE_integer('seed', 0, 'Seed of the data, the sampling and the learner.')
_SEEDS = flags.DEFINE_integer('seeds', 1, 'Seeds trained as one vmapped group (summed rate).')
_GROUP_THREADS = flags.DEFINE_integer(
    'group_threads', None, 'Host threads of a group of seeds (cpq_acme.learning.seed_group; default: '
    "local.py's, min(seeds, CPUs)); above 1, XLA's intra-op threads are turned off.")
_THUNKS = flags.DEFINE_bool(
    'xla_cpu_thunk_runtime', True,
    "XLA's CPU runtime: the new thunk runtime (jax 0.4.34's default) or, with False, the "
    'older one (sets --xla_cpu_use_thunk_runtime=false in XLA_FLAGS before jax starts).')


def _synthetic(n: int, obs: int, act: int, seed: int):
  from cpq_acme import types
  rng = np.random.default_rng(seed)
  return types.Transition(
      observation=rng.standard_normal((n, obs), dtype=np.float32),
      action=rng.uniform(-1, 1, (n, act)).astype(np.float32),
      reward=rng.uniform(0, 1, n).astype(np.float32),
      cost=rng.uniform(0, 1, n).astype(np.float32),
      discount=(rng.uniform(0, 1, n) > 0.001).astype(np.float32),
      next_observation=rng.standard_normal((n, obs), dtype=np.float32))


def _flops(lowered) -> float:
  """FLOPs of a lowered (not yet optimised) computation, from XLA's HLO cost analysis.

  The lowered HLO is used, not the compiled one: XLA's older CPU runtime turns matmuls into
  library calls that its cost analysis of the compiled HLO no longer counts.
  """
  analysis = lowered.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0]
  return float(analysis.get('flops', float('nan'))) if analysis else float('nan')


def _matmul_rate(seconds: float = 1.0) -> float:
  """GFLOP/s of a jitted [2048, 256] x [256, 256] matmul chain right now."""
  import jax
  import jax.numpy as jnp
  x = jnp.ones((2048, 256), jnp.float32) * 0.01
  w = jnp.eye(256, dtype=jnp.float32)
  f = jax.jit(lambda x, w: jax.lax.fori_loop(0, 10, lambda i, h: jnp.tanh(h @ w), x))
  f(x, w).block_until_ready()
  calls, start = 0, time.perf_counter()
  while time.perf_counter() - start < seconds:
    f(x, w).block_until_ready()
    calls += 1
  return calls * 10 * 2 * 2048 * 256 * 256 / (time.perf_counter() - start) / 1e9


def main(argv):
  del argv
  threads = _GROUP_THREADS.value or min(_SEEDS.value, os.cpu_count() or 1)
  if _SEEDS.value > 1 and threads > 1:  # Each thread's part holds one core.
    os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                               ' --xla_cpu_multi_thread_eigen=false').strip()
  if not _THUNKS.value:
    os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                               ' --xla_cpu_use_thunk_runtime=false').strip()
  import jax
  from cpq_acme.utils import config_utils
  from cpq_acme.datasets import data
  from cpq_acme.learning import learning_utils

  name = _AGENT.value
  fixed = registry.benchmark_fields(name, _PHASE.value)
  fixed['batch_size'] = _BATCH.value
  if _UPC.value is not None:
    fixed['updates_per_call'] = _UPC.value
  try:
    overrides = config_utils.parse_overrides(_SET.value)
    config = registry.make_config(name, overrides, **fixed)
    _, builder_cls, _ = registry.get(name)
  except (registry.UnknownAgentError, registry.AgentNotAvailableError,
          registry.ConfigOverrideError, ValueError) as e:
    raise SystemExit(f'error: {e}')
  builder = builder_cls(config, _OBS.value, _ACT.value)
  upc = config.updates_per_call

  transitions = _synthetic(_TRANSITIONS.value, _OBS.value, _ACT.value, _SEED.value)
  iterator = data.make_iterator(transitions, builder.iterator_batch_size, _SEED.value)
  learner = builder.make_learner(iterator, jax.random.PRNGKey(_SEED.value))

  flops = float('nan')
  if hasattr(learner, 'current_update') and hasattr(learner, 'state'):
    one = jax.tree_util.tree_map(lambda x: x[:_BATCH.value], next(iterator))
    flops = _flops(learner.current_update.lower(learner.state,
                                                learning_utils.stack_batches(one, 1)))

  single = _time(learner.step, upc)
  print(f'agent {name} ({_PHASE.value} phase), obs {_OBS.value}, act {_ACT.value}, '
        f'batch {_BATCH.value}, {upc} updates per call; overrides {overrides or "none"}')
  print(f'devices: {jax.devices()}, cpu count {os.cpu_count()}, '
        f'load average {os.getloadavg()[0]:.1f}, '
        f"XLA_FLAGS {os.environ.get('XLA_FLAGS', '') or 'none'}")
  print(f'XLA cost analysis: {flops / 1e9:.3f} GFLOP per update (one seed)')
  _report('1 seed', single, flops)
  rate = single['rate']
  if _SEEDS.value > 1:
    from cpq_acme.learning import seed_group
    seeds = [_SEED.value + i for i in range(_SEEDS.value)]
    group = seed_group.SeedGroup(
        [builder.make_learner(None, jax.random.PRNGKey(s)) for s in seeds],
        data.make_group_iterator(transitions, builder.iterator_batch_size, seeds),
        num_threads=threads)
    grouped = _time(group.step, upc * len(seeds))
    _report(f'{len(seeds)} seeds, one process ({threads} threads)', grouped, flops,
            cores=threads if threads > 1 else 1)
    print(f'single_seed_updates_per_second: {single["rate"]:.2f}')
    print(f'group_speedup: {grouped["rate"] / single["rate"]:.2f}x the single seed')
    rate = grouped['rate']
  print(f'updates_per_second: {rate:.2f}')
  # Exit at once: the tf.data prefetch threads and XLA's pools otherwise hold the process
  # in its interpreter shutdown (20-55 s measured) after the work is done.
  sys.stdout.flush()
  os._exit(0)


def _time(step, updates_per_step):
  """Warm-up calls, then timed calls of `step`: {'rate', 'wall', 'cpu', 'warmup'}."""
  import jax
  from cpq_acme.learning import learning_utils
  start = time.perf_counter()
  for _ in range(_WARMUP.value):
    metrics = step()
  jax.block_until_ready(metrics)
  warmup = time.perf_counter() - start
  start, cpu_start = time.perf_counter(), time.process_time()
  for _ in range(_CALLS.value):
    metrics = step()
  jax.block_until_ready(metrics)
  wall = time.perf_counter() - start
  cpu = time.process_time() - cpu_start
  if not learning_utils.all_finite(metrics):
    raise SystemExit('error: the learner produced non-finite metrics')
  return {'rate': _CALLS.value * updates_per_step / wall, 'wall': wall, 'cpu': cpu,
          'warmup': warmup, 'updates': _CALLS.value * updates_per_step}


def _report(label, timing, flops, cores=1):
  """Prints the figures; `cores`: threads the matmul probe's one-thread rate stands for."""
  ceiling = _matmul_rate() * cores
  rate = timing['rate']
  print(f"{label}: warm-up {_WARMUP.value} calls {timing['warmup']:.1f} s; timed "
        f"{_CALLS.value} calls {timing['wall']:.2f} s wall, {timing['cpu']:.2f} s CPU (all "
        f"threads, iterator included): {timing['updates'] / timing['cpu']:.2f} updates per "
        f'CPU-second; {rate:.2f} updates/s')
  probe = 'matmul rate now' if cores == 1 else f'one-thread matmul rate now x {cores} threads'
  print(f'{label}: achieved {rate * flops / 1e9:.1f} GFLOP/s; {probe}: {ceiling:.1f} '
        f'GFLOP/s ({100 * rate * flops / 1e9 / ceiling:.0f}% of it)')


if __name__ == '__main__':
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
