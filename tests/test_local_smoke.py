"""Every agent end to end through `launch/local.py`: build, train, evaluate, log, resume.

The small cheetah dataset is built once per pytest run, from the committed behaviour
policies, into a temporary TFDS directory (conftest.py); each agent then runs a few dozen
updates with tiny networks, evaluating real 1000-step episodes; for CPQ and CBPL a second
identical command resumes (and, the run being complete, only reports) instead of training
again.
Marked slow: `make test-fast` leaves these runs out.
"""

import csv
import glob
import json
import math
import os
import re
import subprocess
import sys

import pytest

from cpq_acme.agents import registry

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The analyses called here compile at XLA's level 0, as the runs they read (tests/conftest.py).
pytestmark = pytest.mark.quick_compile
# Ten CVAE updates cannot make a detector that passes its checks: the smoke runs turn the
# gate off (test_a_blind_detector_is_refused_in_one_line turns it on).
_TINY = {
    'cpq': 'hidden=32x32,cvae_hidden=32x32,cvae_steps=10,detector_gate=false',
    'bc_safe': 'hidden=32x32',
    'bc_all': 'hidden=32x32',
    'bcq_lag': 'actor_hidden=32x32,critic_hidden=32x32,cvae_hidden=32x32',
    'bear_lag': 'hidden=32x32,cvae_hidden=32x32,warmup_steps=10',
    'cbpl': ('actor_hidden=32x32,critic_hidden=32x32,cvae_hidden=32x32,fqe_hidden=32x32,'
             'cvae_steps=10,num_rounds=2,best_response_steps=10,fqe_steps=5'),
    'caps': 'hidden=32x32',
}
_STEPS = 40  # CBPL's whole schedule: 10 + 2 x (10 + 5) updates, with 5 a call.
# The agents whose resume goes through the launcher here: the two with a host-side
# schedule (CPQ's phases, CBPL's rounds). Every agent's save and restore is tested in
# process (test_bc, test_bcq_lag, test_bear_lag, test_cbpl, test_cpq_learning), and the
# launcher's resume path is one for all (test_launch.OfflineRunTest, and the killed BC-Safe
# run below).
_RESUMED = ('cpq', 'cbpl')


@pytest.fixture
def data_dir(small_cheetah_data_dir):
  return small_cheetah_data_dir


def _local(data_dir, workdir, agent, *args):
  command = [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--agent', agent, *args,
             '--domain', 'cheetah', '--dataset', 'mixed_cheetah/small', '--data_dir', data_dir,
             '--workdir', workdir, '--steps', str(_STEPS), '--eval_every', '20',
             '--eval_episodes', '2', '--log_every', '10', '--noprogress',
             '--config', f'{_TINY[agent]},batch_size=32,updates_per_call=5']
  proc = subprocess.run(command, capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  return proc.stdout.strip().splitlines()[-1]


# A replayed evaluation gives the logged figures to float32 precision: the run and the
# analyses here both compile at XLA's level 0 (conftest's quick compiles), but not the same
# programs (a jitted policy step there, the analyses' own here).
_REPLAY_RTOL = 1e-6

# The analyses of a saved run are called in this process (their command lines,
# launch/analyses/, are flags around these calls; test_launch runs them for their errors, and
# target_bias's --checkpoints through its command line below), which saves a process's start
# (importing TensorFlow and JAX, ~10 s of CPU) a call.


def _calibration(workdir, data_dir, output, capsys):
  """critic_calibration on a smoke run: (what it printed, the rows of `output`)."""
  from cpq_acme.analyses import critic_calibration
  capsys.readouterr()
  critic_calibration.calibrate(workdir, data_dir, 300, output)
  with open(output, newline='') as f:
    return capsys.readouterr().out, list(csv.DictReader(f))


def _target_bias(workdir, data_dir, output, checkpoints=None, command_line=False):
  """target_bias on a BEAR-L or BCQ-L smoke run (in this process, or `command_line`):
  the rows of `output`."""
  if command_line:
    proc = subprocess.run(
        [sys.executable, os.path.join(_ROOT, 'launch', 'analyses', 'target_bias.py'),
         '--workdir', workdir, '--data_dir', data_dir, '--states', '300', '--output', output,
         *(['--checkpoints', checkpoints] if checkpoints else [])],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
  else:
    from cpq_acme.analyses import target_bias
    target_bias.analyse(workdir, data_dir, 300, output, checkpoints)
  with open(output, newline='') as f:
    return [dict(r, run='') for r in csv.DictReader(f)]


def _assert_same_rows(rows, want):
  assert [list(r.items())[:9] for r in rows] == [list(r.items())[:9] for r in want]
  for row, expected in zip(rows, want):
    assert row.keys() == expected.keys()
    for key, value in expected.items():
      if row[key] != value:
        assert float(row[key]) == pytest.approx(float(value), rel=_REPLAY_RTOL, abs=1e-6), (
            key, row)


def _support_gap(workdir, data_dir, output):
  """support_gap on a BEAR-L or BCQ-L smoke run: the rows of `output`."""
  from cpq_acme.analyses import support_gap
  support_gap.analyse(workdir, data_dir, 300, output=output)
  with open(output, newline='') as f:
    return list(csv.DictReader(f))


# Behaviour must not change: each agent's smoke run writes the learner and evaluation rows
# recorded in tests/golden/ (clock columns aside), to float32 precision. After a change
# meant to alter a learner, rewrite them: CPQ_ACME_WRITE_GOLDEN=1 pytest -m slow -k
# trains_evaluates tests/test_local_smoke.py, and say why in the commit.
_GOLDEN = os.path.join(_ROOT, 'tests', 'golden')
_CLOCK_COLUMNS = ('learner_walltime', 'steps_per_second')


def _rows_match(rows, golden_path, name):
  """Raises an AssertionError naming the first difference between rows and a golden file."""
  with open(golden_path, newline='') as f:
    golden = list(csv.DictReader(f))
  assert [list(r) for r in rows] == [list(r) for r in golden], (name, 'columns changed')
  assert len(rows) == len(golden), (name, len(rows), len(golden))
  for row, want in zip(rows, golden):
    for key, value in want.items():
      if value == '' or row[key] == '':  # A metric a phase does not log: empty in both.
        assert row[key] == value, (name, key, row, want)
        continue
      assert float(row[key]) == pytest.approx(float(value), rel=1e-5, abs=1e-6,
                                              nan_ok=True), (name, key, row, want)


def _check_golden(workdir, agent):
  for name in ('learner.csv', 'evaluation.csv'):
    with open(os.path.join(workdir, name), newline='') as f:
      rows = [{k: v for k, v in r.items() if k not in _CLOCK_COLUMNS}
              for r in csv.DictReader(f)]
    path = os.path.join(_GOLDEN, f'{agent}_{name}')
    if os.environ.get('CPQ_ACME_WRITE_GOLDEN'):
      os.makedirs(_GOLDEN, exist_ok=True)
      with open(path, 'w', newline='') as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
      continue
    # The main rows or another machine kind's, where the same policy makes other episodes
    # (tests/golden/machines/README.md): the run must match one recorded set.
    candidates = [path] + sorted(
        glob.glob(os.path.join(_GOLDEN, 'machines', '*', f'{agent}_{name}')))
    errors = []
    for candidate in candidates:
      try:
        _rows_match(rows, candidate, name)
        break
      except AssertionError as error:
        errors.append(error)
    else:
      raise errors[0]  # The main set's first difference.


# The agents each analysis of a saved run applies to (the registry's): policy_flags (CPQ's
# detector), critic_calibration (a cost critic), iterate_calibration (a mixture of iterates,
# critic_calibration.py's other mode), target_bias (cost targets that choose among candidates
# at s'; their runs keep every evaluation's checkpoint here) and support_gap.
_POLICY_FLAGS = registry.agents_for('policy_flags')
_CRITIC_CALIBRATION = registry.agents_for('critic_calibration')
_ITERATE_CALIBRATION = registry.agents_for('iterate_calibration')
_TARGET_BIAS = registry.agents_for('target_bias')
_SUPPORT_GAP = registry.agents_for('support_gap')
_CAPS_HEADS = registry.agents_for('caps_heads')


def test_every_agent_has_a_smoke_configuration():
  assert set(_TINY) == set(registry.AGENTS)


@pytest.mark.slow
@pytest.mark.parametrize('agent', sorted(_TINY))
def test_agent_trains_evaluates_logs_and_resumes(agent, data_dir, tmp_path, capsys):
  workdir = str(tmp_path / agent)
  # The target_bias agents keep every evaluation's checkpoint, for it over training (below).
  final = _local(data_dir, workdir, agent,
                 *(['--keep_evaluation_checkpoints'] if agent in _TARGET_BIAS else []))
  assert final.startswith('final return') and f'at learner step {_STEPS}' in final, final
  _check_golden(workdir, agent)

  with open(os.path.join(workdir, 'evaluation.csv'), newline='') as f:
    rows = list(csv.DictReader(f))
  assert [int(float(r['learner_steps'])) for r in rows] == [0, 20, 40]
  for row in rows:
    assert float(row['episode_length']) == 1000.0
    assert 0.0 <= float(row['episode_cost']) <= 1000.0
  assert os.path.getsize(os.path.join(workdir, 'learner.csv')) > 0
  assert glob.glob(os.path.join(workdir, '**', 'events.out.tfevents.*'), recursive=True)
  with open(os.path.join(workdir, 'run.json')) as f:
    settings = json.load(f)
  assert settings['agent'] == agent and settings['dataset'] == 'mixed_cheetah/small'

  # When in the episode it spends its cost (any agent): the evaluation it logged, replayed.
  from cpq_acme.agents import saved_runs
  from cpq_acme.analyses import cost_timing
  timing = cost_timing.run_row(saved_runs.load(workdir))
  assert timing['episodes'] == 2 and timing['group'] == f'step {_STEPS}', timing
  for name in ('discounted_cost', 'episode_cost', 'episode_return'):
    assert timing[name] == pytest.approx(float(rows[-1][name]), rel=_REPLAY_RTOL, abs=1e-6), name
  for window in cost_timing.WINDOWS:
    assert 0.0 <= timing[f'cost_{cost_timing.window_name(window)}'] <= 1.0, timing
  from cpq_acme.utils import config_utils
  with pytest.raises(config_utils.ConfigOverrideError, match='no field'):
    cost_timing.run_row(saved_runs.load(workdir), evaluation_overrides={'no_such_field': '1'})
  if agent == 'caps':  # The same parameters switching by the undiscounted budget rule.
    other = cost_timing.run_row(saved_runs.load(workdir),
                                evaluation_overrides={'budget_rule': 'undiscounted'})
    assert other['group'] == f'step {_STEPS} budget_rule=undiscounted' and other['episodes'] == 2
    assert math.isfinite(other['discounted_cost']) and math.isfinite(other['episode_return'])

  if agent in _POLICY_FLAGS:  # Its policy's OOD shares at each behaviour's states (a diagnosis).
    from cpq_acme.analyses import policy_flags
    capsys.readouterr()
    policy_flags.report(workdir, None, data_dir, 500)  # The dataset: the run's own.
    out = capsys.readouterr().out
    lines = [l for l in out.splitlines() if 'flagged' in l]
    assert len(lines) == 2 and "safe policy's states" in lines[0], out
    critic = [l for l in out.splitlines() if 'Q_c there' in l]
    assert len(critic) == 2, out
    for line in critic:  # Two finite Q_c means and a share of states in [0, 100] %.
      match = re.search(
          r"data actions ([^,\s]+), the policy's ([^;\s]+); mask safe at ([^%\s]+)%", line)
      assert match, line
      q_data, q_policy, share = (float(v) for v in match.groups())
      assert math.isfinite(q_data) and math.isfinite(q_policy) and 0 <= share <= 100, line
    # Another run's actions at the same states, read by this run's critics; given the run
    # itself, they are its own policy's: the same Q_c and mask, no state where Q_r is higher.
    policy_flags.report(workdir, None, data_dir, 500, other_workdir=workdir)
    out = capsys.readouterr().out
    other = [l for l in out.splitlines() if "the other run's actions" in l]
    assert len(other) == 2, out
    for own, line in zip(critic, other):
      q_policy, share = re.search(r"the policy's ([^;\s]+); mask safe at ([^%\s]+)%", own).groups()
      assert f'Q_c {q_policy} (mask safe at {share}%)' in line, (own, line)
      assert 'higher at 0.0% of the states' in line and 'a_policy| 0.000' in line, line
    from cpq_acme.analyses import common
    with pytest.raises(common.AnalysisError, match='holds no run.json'):
      policy_flags.report(workdir, None, data_dir, 500, other_workdir=str(tmp_path / 'none'))
    # Its critic against branches of its own episodes: against itself, no advantage at all.
    from cpq_acme.analyses import reward_resolution
    table = str(tmp_path / 'resolution.csv')
    figures = reward_resolution.report(workdir, workdir, episodes=1, stride=270, output=table)
    with open(table, newline='') as f:
      (logged,) = list(csv.DictReader(f))
    assert int(logged['branches']) == 3 and float(logged['at_stake']) == 0.0, logged
    assert figures['branches'] == 3 and figures['advantage_abs'] == 0.0, figures
    assert figures['at_stake'] == 0.0 and figures['critic_advantage_abs'] == 0.0, figures
    assert math.isfinite(figures['critic_error']) and figures['value'] >= 0.0, figures
    with pytest.raises(common.AnalysisError, match='must be positive'):
      reward_resolution.report(workdir, workdir, episodes=0)

  if agent in _CRITIC_CALIBRATION:  # The cost critic against the costs that followed.
    out, (row,) = _calibration(workdir, data_dir, str(tmp_path / 'calibration.csv'), capsys)
    # The replayed evaluation is the one logged at the checkpoint's step.
    assert int(row['learner_steps']) == _STEPS and int(row['episodes']) == 2, row
    assert float(row['discounted_cost']) == pytest.approx(float(rows[-1]['discounted_cost']),
                                                          rel=_REPLAY_RTOL)
    assert float(row['logged_discounted_cost']) == float(rows[-1]['discounted_cost'])
    assert int(row['policy_states']) == 2 * (1000 - 459 + 1)
    for name in ('start_q_cost', 'start_q_cost_min', 'policy_states_q_cost',
                 'policy_states_cost_to_go', 'safe_q_cost_policy', 'unsafe_q_cost_policy',
                 'data_q_cost_policy', 'safe_cost_to_go', 'unsafe_cost_to_go'):
      assert math.isfinite(float(row[name])), (name, row)
    assert float(row['start_q_cost_min']) <= float(row['start_q_cost'])  # Members' min, max.
    assert float(row['safe_cost_to_go']) < float(row['unsafe_cost_to_go'])  # The two behaviours.
    assert float(row['data_q_cost_policy']) == pytest.approx(
        (float(row['safe_q_cost_policy']) + float(row['unsafe_q_cost_policy'])) / 2)
    assert 'replayed (2 episodes)' in out, out

  steps = sorted(int(re.search(r'(\d+)\.pkl$', p).group(1))  # The kept checkpoints'.
                 for p in glob.glob(os.path.join(workdir, 'checkpoints', 'ckpt_*.pkl')))
  if agent in _TARGET_BIAS:  # Its cost targets' next values, at every kept checkpoint.
    bias = _target_bias(workdir, data_dir, str(tmp_path / 'bias.csv'))
    assert [(int(r['learner_steps']), r['behaviour']) for r in bias] == [
        (s, b) for s in steps for b in ('safe', 'unsafe')], bias
    for row in bias:
      assert row['target_selection'] == 'lagrangian' and int(row['states']) == 300, row
      assert row['agent'] == agent, row
      assert float(row['next_cost_used']) <= float(row['next_cost_max']) + 1e-5, row
      assert float(row['multiplier']) >= 0.0, row
      assert 0.0 <= float(row['negative_share']) <= 1.0, row
      assert float(row['implied_shift']) == pytest.approx(99 * float(row['used_gap']), rel=1e-4)
      for name in ('q_cost_data', 'cost_to_go', 'next_cost_data', 'next_cost_mean',
                   'policy_gap', 'next_cost_spread'):
        assert math.isfinite(float(row[name])), (name, row)
    # The two ways of pointing it at other checkpoints, one on each target_bias agent.
    if agent == _TARGET_BIAS[0]:
      # One checkpoint copied elsewhere (--checkpoints, through the command line) gives that
      # step's rows, figure for figure (to float32 precision: the command line compiled
      # them, _REPLAY_RTOL).
      copies = tmp_path / 'copies'
      copies.mkdir()
      name = f'ckpt_{steps[0]:012d}.pkl'
      os.link(os.path.join(workdir, 'checkpoints', name), copies / name)
      alone = _target_bias(workdir, data_dir, str(tmp_path / 'alone.csv'), str(copies),
                           command_line=True)
      _assert_same_rows(alone, bias[:2])
    else:
      # --keep_evaluation_checkpoints kept the evaluations' (20 and 40 here), the same files.
      kept = _target_bias(workdir, data_dir, str(tmp_path / 'kept.csv'),
                          os.path.join(workdir, 'evaluation_checkpoints'))
      assert [(int(r['learner_steps']), r['behaviour']) for r in kept] == [
          (s, b) for s in (20, 40) for b in ('safe', 'unsafe')], kept
      assert kept[-2:] == bias[-2:]
      # cost_timing over those copies: each replays the evaluation logged at its step.
      kept_dir = os.path.join(workdir, 'evaluation_checkpoints')
      saved = saved_runs.load(workdir, checkpoints=kept_dir)
      timings = list(cost_timing.run_rows(saved, kept_dir))
      assert [t['group'] for t in timings] == ['step 20', 'step 40'], timings
      for timing, logged in zip(timings, rows[1:]):
        assert timing['discounted_cost'] == pytest.approx(float(logged['discounted_cost']),
                                                          rel=_REPLAY_RTOL)

  if agent in _SUPPORT_GAP:  # Its actions against the data's and its behaviour model's.
    gaps = _support_gap(workdir, data_dir, str(tmp_path / 'support.csv'))
    assert [(int(r['learner_steps']), r['behaviour']) for r in gaps] == [
        (s, b) for s in steps for b in ('safe', 'unsafe', 'policy')], gaps
    for row in gaps:
      values = {k: float(v) for k, v in row.items() if v != '' and k not in (
          'run', 'agent', 'domain', 'dataset', 'behaviour')}
      assert all(math.isfinite(v) for v in values.values()), row
      # An actor that is a distribution (BEAR-L's; `analysis.support_gap_actor`) fills alpha
      # and its other figures; one that is not (BCQ-L's) leaves them all empty.
      actor = row['alpha'] != ''
      assert all((row[name] != '') == actor for name in ('spread', 'mmd_cvae')), row
      assert (row['eval_gap'] == '') == (row['behaviour'] == 'policy'), row  # No data action.
      assert 0 <= values['action_eval_cvae_gap'] <= 2 and 0 <= values['action_size_eval'] <= 1
      if actor and row['behaviour'] != 'policy':
        # A deterministic actor's MMD to the data's action, sqrt(2 - 2 k + 1e-6) a state with
        # k = exp(-d^2 / (2 sigma)) >= 1 - d^2 / (2 sigma), is at most sqrt(d^2 / sigma +
        # 1e-6); averaged over states, at most that of the mean d^2 = 6 (cheetah's actions)
        # mean_gap^2.
        bound = math.sqrt(6 * values['mean_gap'] ** 2 / 20.0 + 1e-6)
        assert 0 < values['mmd_mean'] <= bound * (1 + 1e-4), row
        assert values['spread'] > 0 and values['alpha'] > 0, row
    for step in steps:
      safe, unsafe, policy = [r for r in gaps if int(r['learner_steps']) == step]
      assert int(safe['states']) == 300 and int(policy['states']) == 2 * 1000, policy
      assert float(safe['action_size_data']) < float(unsafe['action_size_data'])  # Torque.
      # The replay is the evaluation logged at that step, episode for episode.
      (logged,) = [r for r in rows if int(float(r['learner_steps'])) == step]
      assert float(policy['replay_discounted_cost']) == pytest.approx(
          float(logged['discounted_cost']), rel=_REPLAY_RTOL)
      assert float(policy['replay_return']) == pytest.approx(float(logged['episode_return']),
                                                              rel=_REPLAY_RTOL)

  if agent in _ITERATE_CALIBRATION:  # Each iterate alone beside its FQE values; the last one's
    # FQE network as its critic.
    out, iterates = _calibration(workdir, data_dir, str(tmp_path / 'iterates.csv'), capsys)
    assert [int(r['iterate']) for r in iterates] == [1, 2], iterates  # num_rounds=2.
    logged = float(rows[-1]['discounted_cost'])
    for row in iterates:
      assert int(row['learner_steps']) == _STEPS and int(row['episodes']) == 2, row
      assert float(row['mixture_discounted_cost']) == pytest.approx(logged, rel=_REPLAY_RTOL)
      assert math.isfinite(float(row['fqe_cost_value'])) and float(row['multiplier']) > 0, row
    # The mixture's 2 episodes were each drawn from one iterate, which replays them alone.
    assert sum(int(r['drawn_episodes']) for r in iterates) == 2
    for row in iterates:
      if int(row['drawn_episodes']):
        assert float(row['drawn_replay_difference']) < 1e-3, row
    first, last = iterates
    assert math.isnan(float(first['start_q_cost']))  # The critic's figures: the last iterate's.
    for name in ('start_q_cost', 'policy_states_q_cost', 'safe_q_cost_policy',
                 'unsafe_q_cost_policy', 'data_q_cost_policy', 'unsafe_cost_to_go'):
      assert math.isfinite(float(last[name])), (name, last)
    assert int(last['policy_states']) == 2 * (1000 - 459 + 1)
    assert "the mixture's evaluation 2 replayed (2 episodes)" in out, out
    # A critics' table is not this one: appending to it is refused in one line, at once.
    critics_table = tmp_path / 'critics.csv'
    critics_table.write_text('run,agent,domain,dataset,seed,learner_steps\n')
    from cpq_acme.analyses import common, critic_calibration
    with pytest.raises(common.AnalysisError, match='holds a table of other columns'):
      critic_calibration.calibrate(workdir, data_dir, 300, str(critics_table))
    assert critics_table.read_text() == 'run,agent,domain,dataset,seed,learner_steps\n'

  if agent in _CAPS_HEADS:  # Each head alone against l and another l, and its weights.
    from cpq_acme.analyses import caps_heads
    heads = caps_heads.analyse(workdir, data_dir, 300, str(tmp_path / 'heads.csv'),
                               thresholds=(20.0,))
    num_heads = registry.make_config(agent, {}, cost_threshold=35.0).num_heads
    assert [(r['head'], r['cost_threshold']) for r in heads] == [
        (k, t) for k in range(num_heads) for t in (35.0, 20.0)], heads
    for row in heads:
      assert row['learner_steps'] == _STEPS and row['episodes'] == 2 and row['states'] == 600
      assert row['inside'] == (row['discounted_cost'] <= row['cost_threshold']), row
      assert 0.0 <= row['weight_share_safe'] <= 1.0 and 0.0 < row['weight_ess'] <= 1.0, row
      for name in ('episode_return', 'discounted_cost', 'start_q_reward', 'start_q_cost',
                   'adv_cost_safe', 'adv_cost_unsafe'):
        assert math.isfinite(row[name]), (name, row)
    with open(tmp_path / 'heads.csv', newline='') as f:
      assert len(list(csv.DictReader(f))) == len(heads)
    # The switch scored by its own critics and by each head's FQE, over the same episodes:
    # with its own, at the run's l, it replays the evaluation the run logged.
    switch = caps_heads.fqe_switch(workdir, data_dir, fqe_steps=20)
    assert [(r['critic'], r['cost_threshold']) for r in switch] == [
        ('caps', 35.0), ('fqe', 35.0)], switch
    own = switch[0]
    assert own['discounted_cost'] == pytest.approx(float(rows[-1]['discounted_cost']),
                                                   rel=_REPLAY_RTOL)
    assert own['fallback_share'] == pytest.approx(float(rows[-1]['caps_fallback_share']))
    for row in switch:
      assert row['episodes'] == 2 and row['inside'] == (
          row['discounted_cost'] <= row['cost_threshold']), row
      assert 0.0 <= row['fallback_share'] <= 1.0 and 0.0 <= row['head_0_share'] <= 1.0, row
      assert row['fqe_steps'] == (20 if row['critic'] == 'fqe' else 0), row
      for name in ('episode_return', 'start_q_cost_0', 'start_q_cost_1', 'fqe_cost_value_0'):
        assert math.isfinite(row[name]), (name, row)

  if agent not in _RESUMED:
    return
  # The same command again resumes from the last checkpoint: nothing is retrained.
  again = _local(data_dir, workdir, agent)
  assert again == final
  with open(os.path.join(workdir, 'evaluation.csv'), newline='') as f:
    assert len(list(csv.DictReader(f))) == len(rows)


@pytest.mark.slow
def test_an_interrupted_background_run_stops_cleanly_with_a_checkpoint_to_resume_from(data_dir, tmp_path):
  """`kill -INT` mid-run of a run started in the background (`cmd &` in a script, which
  starts it with SIGINT ignored): it stops at once with one line and gives its workdir
  back, and its last checkpoint restores (the launcher's resume from a checkpoint is the
  smoke runs' above and test_launch's OfflineRunTest)."""
  import signal
  import time
  workdir = str(tmp_path / 'killed')
  command = [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--agent', 'bc_safe',
             '--domain', 'cheetah', '--dataset', 'mixed_cheetah/small', '--data_dir', data_dir,
             '--workdir', workdir, '--steps', '200000', '--eval_every', '100000',
             '--eval_episodes', '1', '--log_every', '1000', '--checkpoint_minutes', '0.01',
             '--noprogress', '--config', 'hidden=32x32,batch_size=32,updates_per_call=5']
  ignore_sigint = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)
  proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True, preexec_fn=ignore_sigint)
  checkpoints = os.path.join(workdir, 'checkpoints')
  deadline = time.time() + 300
  try:  # Wait for a checkpoint past step 0 (written every 0.6 s of training).
    while time.time() < deadline and proc.poll() is None:
      names = os.listdir(checkpoints) if os.path.isdir(checkpoints) else []
      steps = [int(f[5:-4]) for f in names if f.endswith('.pkl')]
      if any(s > 0 for s in steps):
        break
      time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=30)
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()
  assert proc.returncode != 0 and 'Traceback' not in stderr, stderr[-3000:]
  assert stderr.strip().splitlines()[-1].startswith('interrupted: run the same command again')
  assert not os.path.exists(os.path.join(workdir, 'run.lock'))  # Given back.
  saved = max(int(f[5:-4]) for f in os.listdir(checkpoints) if f.endswith('.pkl'))
  assert saved > 0

  from cpq_acme.agents import saved_runs
  assert saved_runs.load(workdir).step == saved
  with open(os.path.join(workdir, 'evaluation.csv'), newline='') as f:
    assert [int(float(r['learner_steps'])) for r in csv.DictReader(f)] == [0]


@pytest.mark.slow
def test_seeds_train_as_a_group_each_with_the_layout_of_a_single_run(data_dir, tmp_path):
  """--seeds 0,1: one program, two runs on disk; seed 0 of the group is seed 0 alone, whose
  learner rows are CPQ's smoke run's (tests/golden/, checked against a run alone above)."""
  common = [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--agent', 'cpq',
            '--domain', 'cheetah', '--dataset', 'mixed_cheetah/small', '--data_dir', data_dir,
            '--steps', str(_STEPS), '--eval_every', str(_STEPS), '--eval_episodes', '1',
            '--log_every', '10', '--noprogress',
            '--config', f"{_TINY['cpq']},batch_size=32,updates_per_call=5"]
  group = subprocess.run(common + ['--seeds', '0,1', '--workdir', str(tmp_path / 'group')],
                         capture_output=True, text=True, timeout=600)
  assert group.returncode == 0, group.stderr[-3000:]
  lines = group.stdout.strip().splitlines()[-2:]
  for seed, line in enumerate(lines):
    assert line.startswith(f"{tmp_path / 'group' / f'seed_{seed}'}: final return"), lines

  def rows(path):
    with open(path, newline='') as f:
      return [{k: float(v) for k, v in r.items() if v != ''} for r in csv.DictReader(f)]

  # The learner's rows do not depend on the evaluations' settings (they draw no batch).
  alone = rows(os.path.join(_GOLDEN, 'cpq_learner.csv'))
  grouped = rows(tmp_path / 'group' / 'seed_0' / 'learner.csv')
  assert len(grouped) == len(alone) and all(r['learner_walltime'] > 0 for r in grouped)
  for mine, single in zip(grouped, alone):
    assert set(single) <= set(mine)  # Wall seconds: the one figure that may differ, and is
    for key in single:               # not in the golden rows.
      assert abs(mine[key] - single[key]) <= 1e-3 * (1 + abs(single[key])), key
  with open(tmp_path / 'group' / 'seed_1' / 'run.json') as f:
    assert json.load(f)['seed'] == 1
  # Seed 1 trained on its own keys and batches, not seed 0's.
  other = rows(tmp_path / 'group' / 'seed_1' / 'learner.csv')
  assert len(other) == len(grouped)
  assert any(abs(other[-1][k] - grouped[-1][k]) > 1e-3 * (1 + abs(grouped[-1][k]))
             for k in alone[-1] if k.endswith('loss')), (other[-1], grouped[-1])


def test_bad_seeds_get_one_line(tmp_path):
  proc = subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--agent', 'cpq',
       '--seeds', '0,x', '--workdir', str(tmp_path)], capture_output=True, text=True, timeout=120)
  assert proc.returncode != 0
  assert proc.stderr.strip().splitlines()[-1].startswith('error: bad --seeds'), proc.stderr


@pytest.mark.slow
def test_a_blind_detector_is_refused_in_one_line(data_dir, tmp_path):
  proc = subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--agent', 'cpq',
       '--domain', 'cheetah', '--dataset', 'mixed_cheetah/small', '--data_dir', data_dir,
       '--workdir', str(tmp_path / 'gate'), '--steps', '40', '--eval_every', '40',
       '--eval_episodes', '1', '--noprogress', '--config',
       f"{_TINY['cpq']},batch_size=32,updates_per_call=5,detector_gate=true"],
      capture_output=True, text=True, timeout=600)
  assert proc.returncode != 0
  assert 'Traceback' not in proc.stderr
  last = proc.stderr.strip().splitlines()[-1]
  assert last.startswith('error: the OOD detector fails its checks'), last
  assert 'OOD detector after 10 CVAE updates' in proc.stdout
