"""The OOD detector's checks (cpq_acme/learning/ood_detector.py) and the CVAE's likelihood options."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import ood_detector

OBS, ACT = 3, 2


def _dataset(rng, n):
  """Actions a = (0.6 s_0, -0.4 s_1) + N(0, 0.05^2): a narrow behaviour policy."""
  obs = rng.uniform(-1, 1, (n, OBS)).astype(np.float32)
  act = np.stack([0.6 * obs[:, 0], -0.4 * obs[:, 1]], axis=-1)
  return obs, (act + 0.05 * rng.standard_normal(act.shape)).astype(np.float32)


def _fit(steps=600, **options):
  cvae = cvae_lib.make_cvae(ACT, hidden=(48, 48))
  rng = np.random.default_rng(0)
  obs, act = _dataset(rng, steps * 128)
  batches = obs.reshape(steps, 128, OBS), act.reshape(steps, 128, ACT)
  params = cvae.init(jax.random.PRNGKey(0), obs[:1], act[:1])
  opt = optax.adam(3e-3)
  beta = options.pop('beta')

  def step(carry, batch):
    params, opt_state, key = carry
    key, k = jax.random.split(key)
    params, opt_state, _ = cvae_lib.train_step(cvae, params, opt_state, opt, batch[0],
                                               batch[1], k, beta, **options)
    return (params, opt_state, key), None

  (params, _, _), _ = jax.jit(lambda c, b: jax.lax.scan(step, c, b))(
      (params, opt.init(params), jax.random.PRNGKey(1)), batches)
  return cvae, params


def _report(cvae, params, quantile=0.95, score='kl', decoder_std=1.0):
  rng = np.random.default_rng(5)
  obs, act = _dataset(rng, 20_000)
  scores = cvae_lib.ood_score(cvae, params, obs[:10_000], act[:10_000], score, decoder_std)
  threshold = float(np.quantile(np.asarray(scores), quantile))
  return ood_detector.measure(cvae, params, threshold, obs[10_000:], act[10_000:],
                              jax.random.PRNGKey(2), score=score, decoder_std=decoder_std)


def test_a_collapsed_cvae_is_caught():
  # BCQ's loss at a large beta: the KL price exceeds what encoding a 0.05-wide action buys.
  cvae, params = _fit(beta=5.0, likelihood='mse')
  report = _report(cvae, params)
  assert report.active_dims == 0, report
  failures = ood_detector.check(report, 0.95)
  assert any('active latent dims' in f for f in failures), failures


def test_the_kl_alone_misses_off_data_actions_the_elbo_sees():
  # The decoder's scale below the behaviour's 0.05 noise: the latent must encode it.
  cvae, params = _fit(beta=1.0, likelihood='gaussian', decoder_std=0.02)
  kl_report = _report(cvae, params)
  assert kl_report.active_dims >= 1, kl_report  # It encodes the actions...
  assert kl_report.uniform_flagged < 0.5, kl_report  # ...yet maps most uniform ones near the prior.
  report = _report(cvae, params, score='elbo', decoder_std=0.02)
  assert report.active_dims >= 1, report
  assert abs(report.data_flagged - 0.05) < 0.03, report  # 1 - q by construction of d.
  assert report.uniform_flagged >= 0.9, report
  assert ood_detector.check(report, 0.95) == []


def test_gaussian_loss_is_the_elbo_of_a_gaussian_decoder():
  """With a decoder that returns zeros and a prior posterior: the loss is sum a^2 / (2 s^2)."""
  cvae = cvae_lib.make_cvae(ACT, hidden=(4,))
  obs = jnp.zeros((3, OBS))
  act = jnp.array([[0.1, 0.2], [0.0, -0.3], [0.5, 0.0]])
  params = cvae.init(jax.random.PRNGKey(0), obs, act)
  params = jax.tree_util.tree_map(jnp.zeros_like, params)  # decode = tanh(0) = 0; N(0, I) posterior.
  loss, metrics = cvae_lib.cvae_loss(params, cvae, obs, act, jax.random.PRNGKey(1), beta=1.0,
                                     likelihood='gaussian', decoder_std=0.5)
  expected = np.mean(np.sum(np.square(np.asarray(act)), axis=-1)) / (2 * 0.25)
  np.testing.assert_allclose(loss, expected, rtol=1e-6)
  np.testing.assert_allclose(metrics['cvae_kl'], 0.0, atol=1e-7)


def test_free_bits_leave_small_kls_unpenalised():
  cvae = cvae_lib.make_cvae(ACT, hidden=(8,))
  rng = np.random.default_rng(0)
  obs, act = _dataset(rng, 64)
  params = cvae.init(jax.random.PRNGKey(0), obs, act)
  key = jax.random.PRNGKey(1)
  plain = cvae_lib.cvae_loss(params, cvae, obs, act, key, 1.0, 'gaussian', 0.1)[0]
  floored = cvae_lib.cvae_loss(params, cvae, obs, act, key, 1.0, 'gaussian', 0.1,
                               free_bits=10.0)[0]
  # Every dimension's KL is below 10 nats at initialisation: the KL term is 10 per dim.
  kl = cvae_lib.cvae_loss(params, cvae, obs, act, key, 1.0, 'gaussian', 0.1)[1]['cvae_kl']
  np.testing.assert_allclose(floored - plain, 10.0 * cvae.latent_size - kl, rtol=1e-4)


def test_unknown_likelihood_is_refused():
  cvae = cvae_lib.make_cvae(ACT, hidden=(8,))
  obs, act = _dataset(np.random.default_rng(0), 4)
  params = cvae.init(jax.random.PRNGKey(0), obs, act)
  with pytest.raises(cvae_lib.CVAEError, match='likelihood'):
    cvae_lib.cvae_loss(params, cvae, obs, act, jax.random.PRNGKey(0), 1.0, likelihood='l1')
