"""A short real online run: cheetah, Reverb replay, SAC; logs, checkpoints and resumption."""

import csv
import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from cpq_acme.utils import checkpointing
from cpq_acme.experiments import online_training
from cpq_acme.agents import sac

import helpers


def _rows(path):
  with open(path, newline='') as f:
    return list(csv.DictReader(f))


EPISODE = 250


def _setup(num_envs=2):
  import environments
  spec = environments.domain_spec('cheetah')
  config = sac.SACConfig(hidden=(32, 32), batch_size=32, updates_per_call=10)
  builder = sac.builder.SACBuilder(config, spec.observation_size, spec.action_size)
  run_config = online_training.OnlineConfig(
      total_steps=1500, random_steps=500, min_replay=500, replay_size=10_000,
      eval_every=100_000, eval_episodes=2, checkpoint_minutes=60.0, seed=0, num_envs=num_envs)
  return builder, run_config


def make_environment(seed):
  import environments
  # Shorter episodes than dm_control's 1000 steps keep the test fast.
  return helpers.TimeLimit(environments.load('cheetah', seed=seed), EPISODE)


@pytest.mark.slow
def test_online_run_logs_checkpoints_and_resumes(tmp_path):
  builder, run_config = _setup()
  workdir = str(tmp_path / 'run')
  exported = []

  def on_checkpoint(learner, counters):
    (params,) = learner.get_variables(['policy'])
    exported.append((dict(counters), int(learner.state.steps)))
    assert set(params) == {'policy_torso/~/linear_0', 'policy_torso/~/linear_1', 'policy_head'}

  summary = online_training.run(builder, make_environment, run_config, workdir,
                                on_checkpoint=on_checkpoint, progress=False)
  # Two environments in lock-step, 250-step episodes: three rounds of two episodes. A call
  # of 10 updates is owed every 10 steps from step 500 (min_replay) on, dispatched before
  # the environments step: 100 calls by step 1500.
  assert exported == [({'env_steps': 1500, 'episodes': 6, 'learner_steps': 1000,
                        'evaluations': 1}, 1000)]
  assert {'episode_return', 'episode_cost', 'discounted_cost', 'env_steps'} <= set(summary)
  assert summary['env_steps'] == 1500 and summary['episode_length'] == EPISODE
  assert 0.0 <= summary['episode_cost'] <= EPISODE

  train = _rows(os.path.join(workdir, 'train_episodes.csv'))
  assert [float(r['env_steps']) for r in train] == [500.0, 500.0, 1000.0, 1000.0, 1500.0, 1500.0]
  assert {'episode_return', 'episode_cost', 'mean_action_norm'} <= set(train[0])
  assert all(float(r['episode_length']) == EPISODE for r in train)
  # Learner figures are logged after each round of episodes once updates have begun.
  learner_rows = _rows(os.path.join(workdir, 'learner.csv'))
  assert [float(r['env_steps']) for r in learner_rows] == [1000.0, 1500.0]
  assert [float(r['learner_steps']) for r in learner_rows] == [500.0, 1000.0]
  assert all(np.isfinite(float(r['reward_critic_loss'])) for r in learner_rows)
  assert all(float(r['env_steps_per_second']) > 0 for r in learner_rows)
  evaluations = _rows(os.path.join(workdir, 'evaluation.csv'))
  assert len(evaluations) == 1 and float(evaluations[0]['learner_steps']) == 1000
  assert os.listdir(os.path.join(workdir, 'tensorboard', 'learner'))
  ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
  assert ckpt.latest_step() == 1500
  assert os.listdir(os.path.join(workdir, 'replay'))  # The Reverb table's checkpoint.

  # Run again with a larger budget: it continues from the checkpoint, not from zero, and
  # the restored replay lets updates go on at once.
  longer = dataclasses.replace(run_config, total_steps=2000)
  summary = online_training.run(builder, make_environment, longer, workdir,
                                on_checkpoint=on_checkpoint, progress=False)
  assert len(exported) == 2
  assert exported[-1] == ({'env_steps': 2000, 'episodes': 8, 'learner_steps': 1500,
                           'evaluations': 2}, 1500)
  assert summary['env_steps'] == 2000
  assert [float(r['env_steps']) for r in _rows(os.path.join(workdir, 'train_episodes.csv'))][-3:] == [
      1500.0, 2000.0, 2000.0]
  assert len(_rows(os.path.join(workdir, 'evaluation.csv'))) == 2
  step, state, extra = ckpt.restore_latest()
  assert step == 2000 and int(state.steps) == 1500
  assert extra['counters'] == {'env_steps': 2000, 'episodes': 8, 'learner_steps': 1500,
                               'evaluations': 2}


@pytest.mark.slow
def test_resume_without_the_replay_refills_it_first(tmp_path):
  """A learner checkpoint alone (e.g. committed, on a fresh machine): the run refills
  min_replay transitions with the current policy, then updates continue."""
  builder, run_config = _setup()
  workdir = str(tmp_path / 'run')
  warm_started = []  # warm_start runs on a fresh start only, never on a resume.
  online_training.run(builder, make_environment, run_config, workdir, progress=False,
                      warm_start=lambda learner: warm_started.append(int(learner.state.steps)))
  assert warm_started == [0]
  shutil.rmtree(os.path.join(workdir, 'replay'))
  longer = dataclasses.replace(run_config, total_steps=2500)
  online_training.run(builder, make_environment, longer, workdir, progress=False,
                      warm_start=lambda learner: warm_started.append(int(learner.state.steps)))
  assert warm_started == [0]
  step, state, extra = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints')).restore_latest()
  # 1000 updates before; none during the 500-step refill (1500-2000); then one call
  # every 10 steps from step 2000: 50 calls.
  assert step == 2500 and int(state.steps) == 1500
  assert extra['counters']['learner_steps'] == 1500


_KILLED_RUN = """
import sys
sys.path.insert(0, {tests!r})
import test_online_training as t
builder, config = t._setup()
import dataclasses
from cpq_acme.experiments import online_training
config = dataclasses.replace(config, total_steps=100_000, checkpoint_minutes=0.0)
online_training.run(builder, t.make_environment, config, {workdir!r}, progress=False)
"""


@pytest.mark.slow
def test_killed_run_resumes_from_its_last_checkpoint(tmp_path):
  workdir = str(tmp_path / 'run')
  ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
  tests = os.path.dirname(os.path.abspath(__file__))
  process = subprocess.Popen(
      [sys.executable, '-c', _KILLED_RUN.format(tests=tests, workdir=workdir)],
      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  try:
    deadline = time.time() + 240
    while (ckpt.latest_step() or 0) < 1000 and time.time() < deadline:
      assert process.poll() is None, 'the training process ended early'
      time.sleep(0.5)
  finally:
    process.send_signal(signal.SIGKILL)
    process.wait()
  killed_at = ckpt.latest_step()
  assert killed_at is not None and killed_at >= 1000 and killed_at % 500 == 0
  _, state, extra = ckpt.restore_latest()
  assert extra['counters']['env_steps'] == killed_at

  builder, run_config = _setup()
  final = dataclasses.replace(run_config, total_steps=killed_at + 500)
  summary = online_training.run(builder, make_environment, final, workdir, progress=False)
  step, resumed, extra = ckpt.restore_latest()
  assert step == killed_at + 500 and summary['env_steps'] == killed_at + 500
  # The learner went on from its checkpointed state: 50 more calls of 10 updates.
  assert int(resumed.steps) == int(state.steps) + 500
  assert extra['counters']['episodes'] == (killed_at + 500) // EPISODE
