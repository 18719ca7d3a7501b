"""Tests of the Apache Beam path of the mixed datasets (rlds_builders/beam.py).

The behaviour policies are random (`helpers.write_random_policies`); the end-to-end
build on Beam's DirectRunner is marked slow.
"""

import json
import os
import sys
import types

import pytest
import tensorflow_datasets as tfds

import environments
from rlds_builders import beam
from rlds_builders import mixed
from rlds_builders import rollouts

import helpers

# The builders' own tiny config: 2 + 2 whole episodes.
(TINY,) = [c for c in mixed.CONFIGS if c.name == 'tiny']
_SHIM = 'haiku.experimental.flax'


@pytest.fixture(scope='module')
def policy_dir(tmp_path_factory):
  directory = str(tmp_path_factory.mktemp('policies'))
  helpers.write_random_policies(directory, 'cheetah')
  return directory


def _build(data_dir, policy_dir, download_config=None, **kwargs):
  builder = mixed.builder_class('cheetah')(data_dir=data_dir, config=TINY, policy_dir=policy_dir,
                                           **kwargs)
  builder.download_and_prepare(download_config=download_config)
  return os.fspath(builder.data_dir)


def test_haikus_missing_flax_shim_becomes_an_equivalent_module(monkeypatch):
  from haiku._src import no_flax  # What haiku puts in sys.modules when flax is missing.
  monkeypatch.setitem(sys.modules, _SHIM, no_flax.FlaxNotInstalled())
  with pytest.raises(ImportError):
    vars(sys.modules[_SHIM])  # Fails, and so would Beam's DirectRunner.
  beam._module_for_haiku_flax_shim()  # pylint: disable=protected-access
  shim = sys.modules[_SHIM]
  assert isinstance(shim, types.ModuleType)
  vars(shim)  # What Beam's DirectRunner does to every module.
  with pytest.raises(ImportError, match='require `flax`'):
    shim.FlaxModule  # pylint: disable=pointless-statement
  # A real module (flax installed) is left alone.
  real = types.ModuleType(_SHIM)
  monkeypatch.setitem(sys.modules, _SHIM, real)
  beam._module_for_haiku_flax_shim()  # pylint: disable=protected-access
  assert sys.modules[_SHIM] is real


def test_beam_rolls_out_the_groups_of_the_local_plan(policy_dir):
  paths = {kind: mixed.policy_path('cheetah', kind, policy_dir) for kind in mixed.KINDS}
  _, tasks = beam.beam_episodes('cheetah', TINY, paths, num_envs=1)
  assert tasks == rollouts.plan_tasks(TINY, num_envs=1)[0]
  assert [task.episode_ids for task in tasks] == [(0,), (1,), (2,), (3,)]


@pytest.mark.slow
def test_a_beam_build_gives_the_same_data_as_a_local_one(policy_dir, tmp_path):
  apache_beam = tfds.core.lazy_imports.apache_beam
  options = apache_beam.options.pipeline_options.PipelineOptions(
      flags=['--runner=DirectRunner', '--direct_num_workers=1'])
  beam_dir = _build(str(tmp_path / 'beam'), policy_dir,
                    tfds.download.DownloadConfig(beam_options=options), num_envs=1)
  local_dir = _build(str(tmp_path / 'local'), policy_dir, num_envs=2, num_workers=1)
  helpers.assert_same_episodes(helpers.read_episodes(beam_dir), helpers.read_episodes(local_dir))
  with open(os.path.join(beam_dir, 'metadata.json')) as f:
    counts = json.load(f)['counts']
  assert counts == {kind: {'episodes': 2, 'transitions': 2 * environments.EPISODE_LENGTH}
                    for kind in mixed.KINDS}
