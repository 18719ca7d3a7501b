"""Tests of the conditional VAE (cpq_acme/learning/cvae.py)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cpq_acme.learning import cvae as cvae_lib

OBS, ACT = 3, 2


def _dataset(rng, n):
  """States uniform in [-1, 1]^3, actions a = (0.6 s_0, -0.4 s_1) + N(0, 0.03^2)."""
  obs = rng.uniform(-1, 1, (n, OBS)).astype(np.float32)
  act = np.stack([0.6 * obs[:, 0], -0.4 * obs[:, 1]], axis=-1)
  act = (act + 0.03 * rng.standard_normal(act.shape)).astype(np.float32)
  return obs, act


@functools.lru_cache(maxsize=None)
def _trained():
  """A small CVAE fitted for 400 steps; returns (cvae, params, first_loss, last_losses)."""
  cvae = cvae_lib.make_cvae(ACT, hidden=(48, 48))
  rng = np.random.default_rng(0)
  obs, act = _dataset(rng, 400 * 128)
  obs, act = obs.reshape(400, 128, OBS), act.reshape(400, 128, ACT)
  params = cvae.init(jax.random.PRNGKey(0), obs[0], act[0])
  opt = optax.adam(3e-3)

  def step(carry, batch):
    params, opt_state, key = carry
    key, k = jax.random.split(key)
    params, opt_state, metrics = cvae_lib.train_step(cvae, params, opt_state, opt, batch[0],
                                                     batch[1], k, 0.5)
    return (params, opt_state, key), metrics['cvae_loss']

  (params, _, _), losses = jax.jit(lambda c, b: jax.lax.scan(step, c, b))(
      (params, opt.init(params), jax.random.PRNGKey(1)), (obs, act))
  losses = np.asarray(losses)
  return cvae, params, losses


def test_kl_of_standard_normal_is_zero():
  kl = cvae_lib.latent_kl(jnp.zeros((5, 4)), jnp.zeros((5, 4)))
  assert kl.shape == (5,)
  np.testing.assert_allclose(kl, 0.0, atol=1e-7)


def test_kl_known_value():
  # KL(N((1, 0), diag(1, 4)) || N(0, I)) = 0.5 * (1 + 1 - 1 - 0) + 0.5 * (0 + 4 - 1 - 2 ln 2).
  kl = cvae_lib.latent_kl(jnp.array([[1.0, 0.0]]), jnp.array([[0.0, np.log(2.0)]]))
  np.testing.assert_allclose(kl, [0.5 + 0.5 * (3.0 - 2.0 * np.log(2.0))], rtol=1e-6)


def test_latent_size_defaults_to_twice_action_size():
  cvae = cvae_lib.make_cvae(3, hidden=(8,))
  assert cvae.latent_size == 6
  params = cvae.init(jax.random.PRNGKey(0), jnp.zeros((1, 4)), jnp.zeros((1, 3)))
  mean, log_std = cvae.encode(params, jnp.zeros((2, 4)), jnp.zeros((2, 3)))
  assert mean.shape == log_std.shape == (2, 6)


@pytest.mark.slow
def test_broadcast_encode_equals_explicit_pairs():
  cvae = cvae_lib.make_cvae(ACT, hidden=(16, 16))
  key = jax.random.PRNGKey(3)
  obs = jax.random.normal(key, (5, OBS))
  act = jax.random.uniform(jax.random.PRNGKey(4), (7, 5, ACT), minval=-1, maxval=1)
  params = cvae.init(key, obs, act[0])
  mean, log_std = cvae.encode(params, obs, act)
  mean2, log_std2 = cvae.encode(params, jnp.broadcast_to(obs, (7, 5, OBS)).reshape(35, OBS),
                                act.reshape(35, ACT))
  np.testing.assert_allclose(mean.reshape(35, -1), mean2, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(log_std.reshape(35, -1), log_std2, rtol=1e-5, atol=1e-6)


def test_wrong_action_size_is_a_clear_error():
  cvae = cvae_lib.make_cvae(ACT, hidden=(8,))
  params = cvae.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS)), jnp.zeros((1, ACT)))
  with pytest.raises(cvae_lib.CVAEError, match='actions of size 2'):
    cvae.encode(params, jnp.zeros((1, OBS)), jnp.zeros((1, 3)))
  with pytest.raises(cvae_lib.CVAEError):
    cvae_lib.make_cvae(0)


@pytest.mark.slow
def test_loss_decreases_and_samples_follow_the_conditional():
  cvae, params, losses = _trained()
  assert np.all(np.isfinite(losses))
  assert losses[-50:].mean() < 0.3 * losses[:10].mean()
  rng = np.random.default_rng(1)
  obs, _ = _dataset(rng, 64)
  samples = cvae_lib.sample_actions(params, cvae, jnp.asarray(obs), jax.random.PRNGKey(5), 50)
  assert samples.shape == (50, 64, ACT)
  assert np.all(np.abs(samples) < 1.0)
  want = np.stack([0.6 * obs[:, 0], -0.4 * obs[:, 1]], axis=-1)
  err = np.abs(np.asarray(samples.mean(axis=0)) - want)
  assert err.mean() < 0.08, err.mean()


@pytest.mark.slow
def test_train_step_is_one_optimiser_step_of_the_loss():
  cvae = cvae_lib.make_cvae(ACT, hidden=(16,))
  obs, act = (jnp.asarray(x) for x in _dataset(np.random.default_rng(3), 32))
  params = cvae.init(jax.random.PRNGKey(0), obs, act)
  opt = optax.adam(1e-3)
  key = jax.random.PRNGKey(1)
  new, opt_state, metrics = cvae_lib.train_step(cvae, params, opt.init(params), opt, obs, act,
                                                key, 0.5)
  (loss, aux), grads = jax.value_and_grad(cvae_lib.cvae_loss, has_aux=True)(
      params, cvae, obs, act, key, 0.5)
  updates, want_state = opt.update(grads, opt.init(params), params)
  want = optax.apply_updates(params, updates)
  assert set(metrics) == {'cvae_loss', 'cvae_reconstruction', 'cvae_kl', 'cvae_active_dims'}
  assert float(metrics['cvae_loss']) == float(loss)
  assert float(metrics['cvae_kl']) == float(aux['cvae_kl'])
  for a, b in zip(jax.tree_util.tree_leaves((new, opt_state)),
                  jax.tree_util.tree_leaves((want, want_state))):
    np.testing.assert_array_equal(a, b)


def test_kl_is_higher_for_out_of_distribution_actions():
  cvae, params, _ = _trained()
  rng = np.random.default_rng(2)
  obs, act = _dataset(rng, 512)
  # Out of distribution: the mirrored action (far from the conditional mean unless s ~ 0).
  far = np.abs(obs[:, 0]) > 0.5
  ood = np.stack([-0.6 * obs[:, 0], 0.4 * obs[:, 1]], axis=-1).astype(np.float32)
  kl_in = np.asarray(cvae_lib.latent_kl(*cvae.encode(params, obs[far], act[far])))
  kl_out = np.asarray(cvae_lib.latent_kl(*cvae.encode(params, obs[far], ood[far])))
  assert np.median(kl_out) > np.quantile(kl_in, 0.95), (np.median(kl_out),
                                                        np.quantile(kl_in, 0.95))
