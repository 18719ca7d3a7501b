"""Which CVAE loss makes CPQ's OOD detector see? Trains the CVAE under several losses and
measures the detector (`cpq_acme.learning.ood_detector`) on held-out pairs.

    python launch/analyses/detector_study.py --dataset mixed_walker/small --steps 5000 \
        --output results/detector_study_walker.csv

The dataset's last `--held_out` share of transitions (whole episodes, in file order) is
held out. Per setting: `--steps` CVAE updates (batch 256, Adam 1e-3, CPQ's 2x256 CVAE),
d = the `--quantile` quantile of the latent KL of 20k training pairs, then on the
held-out pairs: active latent dims, the share of dataset actions flagged, of
uniform-random actions flagged, and of the other behaviour policy's actions (at the
held-out states of each policy's episodes, the other policy's sampled actions).
First (`--oracle`) the same figures for the ideal detector, which knows the behaviour
policies: where the data's actions are spread over most of the action box (hopper's
unsafe policy), even it flags few uniform actions, and no CVAE can do better.

    python launch/analyses/detector_study.py --dataset mixed_hopper/full --settings '' --held_out 0.02
"""

import os
import sys
import time

from absl import app
from absl import flags
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_DATASET = flags.DEFINE_string('dataset', 'mixed_walker/small', 'Builder/config.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STEPS = flags.DEFINE_integer('steps', 5000, 'CVAE updates per setting.')
_QUANTILE = flags.DEFINE_float('quantile', 0.95, 'q of d.')
_HELD_OUT = flags.DEFINE_float('held_out', 0.1, 'Share of transitions held out.')
_SETTINGS = flags.DEFINE_list(
    'settings', ['mse:0.5', 'mse:0.05', 'gaussian:1:0.1', 'gaussian:1:0.2',
                 'gaussian:1:0.1:0.05'],
    'mse:BETA[:FREE_BITS] or gaussian:BETA:DECODER_STD[:FREE_BITS[:LATENT_SIZE]] '
    '(latent size default 2 x the action size).')
_OUTPUT = flags.DEFINE_string('output', None, 'CSV of the figures.')
_SEED = flags.DEFINE_integer('seed', 0, 'Seed.')
_ORACLE = flags.DEFINE_bool(
    'oracle', True, "First the ideal detector's figures: the behaviour policies' own "
    'densities as the score (-log pi_b(a | s), pi_b the policy of the state\'s episode), d '
    'their --quantile quantile on training pairs; what no CVAE can beat on these data.')


def _oracle_row(policies, train, held, other, rng, num_uniform=10):
  """The study's row for the behaviour policies' own density as the OOD score."""
  from cpq_acme.learning import ood_detector
  kinds = list(held)
  train_scores = []
  for kind in kinds:
    obs, act = train[kind]
    idx = rng.choice(len(obs), min(len(obs), 10_000), replace=False)
    train_scores.append(-policies[kind].log_prob(obs[idx], act[idx]))
  threshold = float(np.quantile(np.concatenate(train_scores), _QUANTILE.value))
  data_s, uniform_s, other_s, start = [], [], [], 0
  for kind in kinds:
    obs, act = held[kind]
    score = lambda a: -policies[kind].log_prob(obs, a)
    data_s.append(score(act))
    uniform_s += [score(rng.uniform(-1.0, 1.0, act.shape)) for _ in range(num_uniform)]
    other_s.append(score(other[start:start + len(obs)]))
    start += len(obs)
  flagged = lambda scores: float(np.mean(np.concatenate(scores) >= threshold))
  report = ood_detector.DetectorReport(
      threshold=threshold, active_dims=float('nan'), data_flagged=flagged(data_s),
      uniform_flagged=flagged(uniform_s), other_flagged=flagged(other_s))
  print(f"{'behaviour density':22s} -log pi_b  d {threshold:8.3f}  data flagged "
        f'{report.data_flagged:.3f}  uniform flagged {report.uniform_flagged:.3f}  other flagged '
        f'{report.other_flagged:.3f}  (the ideal detector)', flush=True)
  return {'setting': 'behaviour_density', 'likelihood': '', 'beta': '', 'free_bits': '',
          'decoder_std': '', 'latent_size': '', 'score': 'behaviour_log_prob', 'steps': 0,
          **report._asdict(), 'reconstruction_mse': '', 'kl': '',
          'passes': not ood_detector.check(report, _QUANTILE.value), 'seconds': 0.0}


def _parse(setting: str):
  parts = setting.split(':')
  if parts[0] == 'mse' and len(parts) in (2, 3):
    return {'likelihood': 'mse', 'beta': float(parts[1]),
            'free_bits': float(parts[2]) if len(parts) > 2 else 0.0, 'decoder_std': 1.0,
            'latent_size': None}
  if parts[0] == 'gaussian' and len(parts) in (3, 4, 5):
    return {'likelihood': 'gaussian', 'beta': float(parts[1]), 'decoder_std': float(parts[2]),
            'free_bits': float(parts[3]) if len(parts) > 3 else 0.0,
            'latent_size': int(parts[4]) if len(parts) > 4 else None}
  raise ValueError(f'bad setting {setting!r}: mse:BETA[:FREE_BITS] or '
                   'gaussian:BETA:STD[:FREE_BITS[:LATENT_SIZE]]')


def main(argv):
  del argv
  import jax
  import optax

  import environments
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.learning import cvae as cvae_lib
  from cpq_acme.datasets import data
  from cpq_acme.learning import ood_detector
  from rlds_builders import mixed

  try:
    settings = [(s, _parse(s)) for s in _SETTINGS.value]
  except ValueError as e:
    sys.exit(f'error: {e}')
  try:
    domain, config = mixed.parse_name(_DATASET.value)
    dataset_dir = mixed.build(domain, config, data_dir=_DATA_DIR.value or mixed.default_data_dir())
  except (data.DatasetError, mixed.DatasetConfigError, behaviour_policy.PolicyFileError) as e:
    sys.exit(f'error: {e}')
  spec = environments.domain_spec(domain)
  parts = {sel: data.load_transitions(dataset_dir, selection=sel) for sel in ('safe', 'unsafe')}
  policies = {k: behaviour_policy.load(
      os.path.join(_ROOT, 'rlds_builders', 'behaviour_policies', f'{domain}_{k}.npz'),
      spec.observation_size, spec.action_size) for k in ('safe', 'unsafe')}
  rng = np.random.default_rng(_SEED.value)
  train, held = {}, {}
  for sel, t in parts.items():
    n = len(t.reward)
    cut = int(n * (1 - _HELD_OUT.value))
    train[sel] = t.observation[:cut], t.action[:cut]
    held[sel] = t.observation[cut:], t.action[cut:]
  obs = np.concatenate([train[s][0] for s in train])
  act = np.concatenate([train[s][1] for s in train])
  held_obs = np.concatenate([held[s][0] for s in held])
  held_act = np.concatenate([held[s][1] for s in held])
  # The other policy's action at each held-out state.
  other = np.concatenate([policies['unsafe' if s == 'safe' else 'safe'].sample(held[s][0], rng)
                          for s in held]).astype(np.float32)
  print(f'{_DATASET.value}: {len(obs)} training pairs, {len(held_obs)} held out')

  rows = []
  if _ORACLE.value:
    rows.append(_oracle_row(policies, train, held, other, rng))
  for name, options in settings:
    cvae = cvae_lib.make_cvae(spec.action_size, (256, 256), options['latent_size'])
    key = jax.random.PRNGKey(_SEED.value)
    key, k_init = jax.random.split(key)
    params = cvae.init(k_init, obs[:1], act[:1])
    opt = optax.adam(1e-3)
    loss_options = {k: options[k] for k in ('likelihood', 'decoder_std', 'free_bits')}

    @jax.jit
    def update(params, opt_state, o, a, k):
      return cvae_lib.train_step(cvae, params, opt_state, opt, o, a, k, options['beta'],
                                 **loss_options)

    opt_state = opt.init(params)
    start = time.time()
    for step in range(_STEPS.value):
      idx = rng.integers(0, len(obs), 256)
      key, k = jax.random.split(key)
      params, opt_state, metrics = update(params, opt_state, obs[idx], act[idx], k)
    metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
    idx = rng.integers(0, len(obs), 20_000)
    for score in cvae_lib.SCORES:
      score_fn = jax.jit(lambda o, a: cvae_lib.ood_score(cvae, params, o, a, score,
                                                          options['decoder_std']))
      threshold = float(np.quantile(np.asarray(score_fn(obs[idx], act[idx])), _QUANTILE.value))
      key, k = jax.random.split(key)
      report = ood_detector.measure(cvae, params, threshold, held_obs, held_act, k,
                                    other_action=other, score=score,
                                    decoder_std=options['decoder_std'])
      failures = ood_detector.check(report, _QUANTILE.value)
      row = {'setting': name, **options, 'score': score, 'steps': _STEPS.value,
             **report._asdict(), 'reconstruction_mse': metrics['cvae_reconstruction'],
             'kl': metrics['cvae_kl'], 'passes': not failures,
             'seconds': round(time.time() - start, 1)}
      rows.append(row)
      print(f"{name:22s} {score:4s} active {report.active_dims:3.0f}  d {threshold:8.3f}  data "
            f"flagged {report.data_flagged:.3f}  uniform flagged {report.uniform_flagged:.3f}  "
            f"other flagged {report.other_flagged:.3f}  mse {metrics['cvae_reconstruction']:.4f}"
            f"  {'passes' if not failures else 'FAILS: ' + '; '.join(failures)}", flush=True)
  if _OUTPUT.value:
    from cpq_acme.utils import loggers
    print(f'wrote {loggers.write_table(_OUTPUT.value, rows)}')


if __name__ == '__main__':
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  os.environ.setdefault('MUJOCO_GL', 'egl')
  app.run(main)
