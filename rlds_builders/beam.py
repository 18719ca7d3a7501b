"""The Apache Beam path of the mixed datasets: the same episodes, spread over Beam's workers.

`MixedBuilder` takes it when a build is given Beam options (`tfds build ...
--beam_pipeline_options=...`, or `mixed.build(..., beam_options=...)`); otherwise the
episodes come from `rollouts.generate_episodes` in local worker processes. Both roll out
the same `rollouts.plan_tasks` groups with a `rollouts.Roller` in a `rollouts.rollout_pool`
process, so the data are identical.

It also holds one workaround: without flax installed, haiku puts a non-module in
`sys.modules`, which Beam's DirectRunner cannot size (`_module_for_haiku_flax_shim`).
"""

import contextlib
import sys
import types
from typing import Dict

import tensorflow_datasets as tfds

import environments
from rlds_builders import rollouts


class _MissingFlax(types.ModuleType):
  """A real module standing for `haiku.experimental.flax` when flax is not installed."""

  def __getattr__(self, name):
    raise ImportError('`haiku.experimental.flax` features require `flax` to be installed.')


def _module_for_haiku_flax_shim() -> None:
  """Makes haiku's missing-flax shim a module, as Beam expects of `sys.modules`.

  Without flax, haiku puts an object in `sys.modules['haiku.experimental.flax']` whose
  every attribute raises ImportError; Beam's DirectRunner sizes objects with `objsize`,
  which calls `vars()` on every entry of `sys.modules` and so fails on it. The same
  behaviour (ImportError on any use) from a `types.ModuleType` passes `vars()`.
  """
  shim = sys.modules.get('haiku.experimental.flax')
  if shim is not None and not isinstance(shim, types.ModuleType):
    sys.modules['haiku.experimental.flax'] = _MissingFlax('haiku.experimental.flax')


def rollout_transform(domain: str, tasks, policy_paths: Dict[str, str], num_envs: int,
                      config_seed: int):
  """A PTransform from the pipeline's root to (episode_id, episode) of every episode of
  `tasks` (`rollouts.EpisodeTask`s), the groups spread over Beam's workers; each worker
  builds its environments and policies once (`setup`). Every episode must run its whole
  1000 steps, as it does on these time-limit-only domains: a shorter one is an error, not
  a silent shortfall, since the plan is made up front."""
  beam = tfds.core.lazy_imports.apache_beam
  _module_for_haiku_flax_shim()
  roller_args = (domain, dict(policy_paths), num_envs, config_seed)

  class RollOut(beam.DoFn):

    def setup(self):
      # The rollouts run in a process of their own, with the pinned matmul kernels
      # (rollouts.ROLLOUT_BLAS_CORE), whatever CPU the Beam worker has.
      self._stack = contextlib.ExitStack()
      self._pool = self._stack.enter_context(rollouts.rollout_pool(1, roller_args))
      _module_for_haiku_flax_shim()  # This worker imported haiku just now.

    def teardown(self):
      self._stack.close()

    def process(self, task):
      for episode in self._pool.submit(rollouts.run_in_worker, task).result():
        steps = len(episode['steps']['reward']) - 1
        if steps != environments.EPISODE_LENGTH:
          raise rollouts.DatasetConfigError(
              f"episode {episode['episode_id']} ended after {steps} of "
              f'{environments.EPISODE_LENGTH} steps: build without Beam, which tops up')
        yield int(episode['episode_id']), episode

  @beam.ptransform_fn
  def generate(root):
    # Reshuffle: spread the groups over workers instead of fusing them to one.
    return (root | 'Tasks' >> beam.Create(list(tasks)) | beam.Reshuffle()
            | 'RollOut' >> beam.ParDo(RollOut()))

  return generate()  # pylint: disable=no-value-for-parameter


def beam_episodes(domain: str, config: rollouts.RolloutConfig, policy_paths: Dict[str, str],
                  num_envs: int = rollouts.DEFAULT_NUM_ENVS):
  """The episodes of `config` as an Apache Beam PTransform of (episode_id, episode).

  The same episodes as `rollouts.generate_episodes`, with the groups of
  `rollouts.plan_tasks` spread over Beam's workers (`rollout_transform`); also returns
  those groups.
  """
  tasks, _ = rollouts.plan_tasks(config, num_envs)
  return rollout_transform(domain, tasks, policy_paths, num_envs, config.seed), tasks
