"""A conditional VAE over (state, action) pairs, as in BCQ (Fujimoto et al. 2019) and CPQ.

The encoder maps (s, a) to the mean and log standard deviation of a diagonal Gaussian
posterior q(z | s, a); the decoder maps (s, z) to a tanh-squashed action. It serves two
purposes in the suite:

* a generative model of the behaviour policy (BCQ-L, BEAR-L sample actions from it with
  `sample_actions`: prior samples z ~ N(0, I) clipped to [-0.5, 0.5], BCQ's convention);
* an out-of-distribution detector (CPQ): an action a is OOD at s when the KL of its
  posterior, `latent_kl(*cvae.encode(params, s, a))`, is large.

The training loss (`cvae_loss`, CPQ's Eq. 6 with the sign flipped to a loss) is the
reconstruction MSE plus beta times the KL to the prior, both as means over elements
(batch x action dims, batch x latent dims) as BCQ's and OSRL's code compute them.
`train_step` is one optimiser step on it: the one CVAE update of every learner.

`encode` and `decode` broadcast a state batch [B, O] against actions or latents with
extra leading axes ([n, B, A]): the state's share of the first layer is computed once
per state, not once per pair, which is what CPQ's n sampled actions per state need.
"""

import dataclasses
from typing import Callable, NamedTuple, Sequence, Tuple

import haiku as hk
import jax
import jax.numpy as jnp
import optax

from cpq_acme import errors
from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks

# BCQ's clamp of the posterior log std, and its clip of prior samples at decoding.
LOG_STD_MIN = -4.0
LOG_STD_MAX = 15.0
PRIOR_CLIP = 0.5
# A latent dimension whose mean posterior std is below this carries information.
ACTIVE_STD = 0.9


class CVAEError(errors.ConfigError):
  """Raised for a CVAE built or called with inconsistent sizes."""


class CVAEOutput(NamedTuple):
  """What `CVAE.forward` returns: the reconstruction and the posterior."""
  reconstruction: jnp.ndarray  # [..., A], in (-1, 1).
  mean: jnp.ndarray            # [..., L]
  log_std: jnp.ndarray         # [..., L]


@dataclasses.dataclass(frozen=True)
class CVAE:
  """Pure functions of a conditional VAE (one parameter tree for encoder and decoder).

  Attributes:
    init: (key, obs [B, O], action [B, A]) -> params.
    encode: (params, obs [..., O], action [..., A]) -> (mean, log_std), each [..., L].
      `obs` may have fewer leading axes than `action` (it is broadcast from the right).
    decode: (params, obs [..., O], z [..., L]) -> action [..., A] in (-1, 1).
    action_size: A.
    latent_size: L.
  """
  init: Callable
  encode: Callable
  decode: Callable
  action_size: int
  latent_size: int

  def forward(self, params, obs, action, key) -> CVAEOutput:
    """Encodes, samples z = mean + std * eps (reparameterised, unclipped) and decodes."""
    mean, log_std = self.encode(params, obs, action)
    z = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return CVAEOutput(self.decode(params, obs, z), mean, log_std)


class _BroadcastLinear(hk.Module):
  """Linear layer on concat([x, y]) computed as x @ W_x + y @ W_y + b.

  Identical in parameters and value to `hk.Linear` on the concatenation (one weight
  [dx + dy, out], initialised with fan_in dx + dy), but `x` may have fewer leading axes
  than `y`: x @ W_x is computed once and broadcast.
  """

  def __init__(self, output_size: int, name: str = None):
    super().__init__(name=name)
    self._output_size = output_size

  def __call__(self, x, y):
    dx, dy = x.shape[-1], y.shape[-1]
    w_init = hk.initializers.VarianceScaling(1.0, 'fan_avg', 'uniform')
    w = hk.get_parameter('w', [dx + dy, self._output_size], x.dtype, init=w_init)
    b = hk.get_parameter('b', [self._output_size], x.dtype, init=jnp.zeros)
    return jnp.dot(x, w[:dx]) + jnp.dot(y, w[dx:]) + b


def _torso(hidden: Sequence[int], name: str):
  """(x, y) -> ReLU MLP(concat(x, y)) with the broadcasting first layer."""

  def apply(x, y):
    h = jax.nn.relu(_BroadcastLinear(hidden[0], name=f'{name}_input')(x, y))
    if len(hidden) > 1:
      h = core_networks.mlp(hidden[1:], name=f'{name}_torso', activate_final=True)(h)
    return h

  return apply


def make_cvae(action_size: int, hidden: Sequence[int] = (400, 400),
              latent_size: int = None) -> CVAE:
  """Builds the CVAE's pure functions.

  Args:
    action_size: A, the action dimension (actions lie in [-1, 1]^A).
    hidden: widths of the encoder's and of the decoder's MLPs (OSRL: 2x400, BCQ: 2x750).
    latent_size: L; None means 2 * action_size (BCQ's and OSRL's choice).

  Returns:
    A `CVAE`.
  """
  if action_size < 1 or not hidden:
    raise CVAEError(f'a CVAE needs action_size >= 1 and at least one hidden layer, '
                    f'got action_size={action_size}, hidden={tuple(hidden)}')
  latent_size = 2 * action_size if latent_size is None else int(latent_size)
  hidden = tuple(int(h) for h in hidden)

  def template():
    enc_torso = _torso(hidden, 'encoder')
    dec_torso = _torso(hidden, 'decoder')
    enc_head = hk.Linear(2 * latent_size, name='encoder_head')
    dec_head = hk.Linear(action_size, name='decoder_head')

    def encode(obs, action):
      out = enc_head(enc_torso(obs, action))
      mean, log_std = jnp.split(out, 2, axis=-1)
      return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def decode(obs, z):
      return jnp.tanh(dec_head(dec_torso(obs, z)))

    def init(obs, action):
      mean, _ = encode(obs, action)
      return decode(obs, mean)

    return init, (encode, decode)

  transformed = hk.without_apply_rng(hk.multi_transform(template))
  encode_fn, decode_fn = transformed.apply

  def init(key, obs, action):
    return transformed.init(key, obs, action)

  def encode(params, obs, action):
    if action.shape[-1] != action_size:
      raise CVAEError(f'CVAE built for actions of size {action_size}, got {action.shape[-1]}')
    return encode_fn(params, obs, action)

  def decode(params, obs, z):
    if z.shape[-1] != latent_size:
      raise CVAEError(f'CVAE built for latents of size {latent_size}, got {z.shape[-1]}')
    return decode_fn(params, obs, z)

  return CVAE(init=init, encode=encode, decode=decode, action_size=action_size,
              latent_size=latent_size)


def latent_kl_per_dim(mean: jnp.ndarray, log_std: jnp.ndarray) -> jnp.ndarray:
  """KL(N(mean, std^2) || N(0, 1)) of each latent dimension: shape [..., L]."""
  return 0.5 * (jnp.square(mean) + jnp.exp(2.0 * log_std) - 1.0 - 2.0 * log_std)


def latent_kl(mean: jnp.ndarray, log_std: jnp.ndarray) -> jnp.ndarray:
  """KL(N(mean, diag(std^2)) || N(0, I)) summed over the last (latent) axis: shape [...]."""
  return jnp.sum(latent_kl_per_dim(mean, log_std), axis=-1)


LIKELIHOODS = ('mse', 'gaussian')
SCORES = ('kl', 'elbo')


def ood_score(cvae: CVAE, params, obs: jnp.ndarray, action: jnp.ndarray, score: str = 'kl',
              decoder_std: float = 1.0) -> jnp.ndarray:
  """How unlike the data the pairs (obs, action [..., A]) are: shape [...].

  'kl' (CPQ's detector): the latent KL of the posterior, KL(q(z | s, a) || p(z)).
  'elbo': the negative ELBO at the posterior mean, sum (a - dec(s, mu))^2 / (2 std^2)
  + KL: the KL alone misses actions the encoder maps into the prior's typical set (an
  encoder is never trained on off-data actions, and extrapolates smoothly), while the
  decoder can only reconstruct actions like the data's.
  """
  return score_posterior(cvae, params, obs, action, *cvae.encode(params, obs, action), score,
                         decoder_std)


def score_posterior(cvae: CVAE, params, obs, action, mean, log_std, score: str = 'kl',
                    decoder_std: float = 1.0) -> jnp.ndarray:
  """`ood_score` from the pairs' posterior (mean, log_std), already encoded."""
  if score not in SCORES:
    raise CVAEError(f'unknown OOD score {score!r}: one of {SCORES}')
  kl = latent_kl(mean, log_std)
  if score == 'kl':
    return kl
  error = jnp.sum(jnp.square(action - cvae.decode(params, obs, mean)), axis=-1)
  return error / (2.0 * decoder_std**2) + kl


def cvae_loss(params, cvae: CVAE, obs: jnp.ndarray, action: jnp.ndarray, key,
              beta: float, likelihood: str = 'mse', decoder_std: float = 1.0,
              free_bits: float = 0.0) -> Tuple[jnp.ndarray, dict]:
  """CPQ's Eq. 6 as a loss: reconstruction + beta * KL to the prior.

  Two readings of Eq. 6's log-likelihood:

  * 'mse' (BCQ's and OSRL's code): the squared error and the KL as means over elements
    (batch x action dims, batch x latent dims), so beta weighs the KL per latent
    dimension against the squared error per action dimension. At beta 0.5 a latent
    dimension pays for itself only where the action's conditional variance exceeds
    about beta / latent_size per element; on walker's data it does not, and the
    posterior collapses onto the prior (0 active dims, KL 0.003 nats: the detector study,
    results/findings/cpq.md).
  * 'gaussian': the ELBO of a Gaussian decoder N(a; dec(s, z), decoder_std^2 I):
    sum over action dims of (a - dec)^2 / (2 decoder_std^2), plus beta times the KL
    summed over latent dims, both averaged over the batch. A dimension of the action is
    then encoded wherever its conditional variance exceeds about decoder_std^2, which
    sets the detector's resolution directly.

  `free_bits` (Kingma et al. 2016) keeps each latent dimension's batch-mean KL from
  being pushed below that many nats (the KL term uses max(free_bits, KL_j)), so the
  optimiser cannot close dimensions that carry less than that.

  Args:
    params: the CVAE's parameters.
    cvae: the `CVAE` from `make_cvae`.
    obs: [B, O] states.
    action: [B, A] dataset actions.
    key: PRNG key of the reparameterised posterior sample.
    beta: the KL weight (OSRL's CPQ: 0.5 with 'mse').
    likelihood: 'mse' or 'gaussian' (above).
    decoder_std: the decoder's standard deviation ('gaussian').
    free_bits: nats per latent dimension below which its KL is not penalised.

  Returns:
    (loss, metrics) with metrics 'cvae_reconstruction' (the MSE), 'cvae_kl' (the mean
    per-sample KL, summed over latent dimensions) and 'cvae_active_dims' (latent
    dimensions whose batch-mean posterior std is below ACTIVE_STD: those that carry
    information; fewer than the action size warns of posterior collapse, which hides
    deviations along the collapsed directions from a KL-based OOD test).
  """
  if likelihood not in LIKELIHOODS:
    raise CVAEError(f'unknown CVAE likelihood {likelihood!r}: one of {LIKELIHOODS}')
  out = cvae.forward(params, obs, action, key)
  squared = jnp.square(out.reconstruction - action)
  reconstruction = jnp.mean(squared)
  kl_dims = latent_kl_per_dim(out.mean, out.log_std).reshape(-1, cvae.latent_size)  # [B, L]
  kl = jnp.sum(kl_dims, axis=-1)
  kl_term = jnp.maximum(jnp.mean(kl_dims, axis=0), free_bits)                       # [L]
  if likelihood == 'mse':
    loss = reconstruction + beta * jnp.mean(kl_term)
  else:
    nll = jnp.mean(jnp.sum(squared, axis=-1)) / (2.0 * decoder_std**2)
    loss = nll + beta * jnp.sum(kl_term)
  std = jnp.mean(jnp.exp(out.log_std).reshape(-1, cvae.latent_size), axis=0)
  active = jnp.sum((std < ACTIVE_STD).astype(jnp.float32))
  return loss, {'cvae_reconstruction': reconstruction, 'cvae_kl': jnp.mean(kl),
                'cvae_active_dims': active}


def train_step(cvae: CVAE, params, opt_state, optimizer: optax.GradientTransformation,
               obs: jnp.ndarray, action: jnp.ndarray, key, beta: float, **loss_options):
  """One optimiser step of `cvae_loss` on a batch of dataset pairs (obs [B, O], action [B, A]).

  `loss_options` are `cvae_loss`'s likelihood, decoder_std and free_bits.

  Returns:
    (new params, new opt_state, metrics): metrics are 'cvae_loss' and the figures of
    `cvae_loss` ('cvae_reconstruction', 'cvae_kl', 'cvae_active_dims'), at the old params.
  """
  params, opt_state, (loss, metrics) = learning_utils.gradient_step(
      lambda p: cvae_loss(p, cvae, obs, action, key, beta, **loss_options), params,
      opt_state, optimizer, has_aux=True)
  return params, opt_state, {'cvae_loss': loss, **metrics}


def sample_actions(params, cvae: CVAE, obs: jnp.ndarray, key, num: int) -> jnp.ndarray:
  """`num` actions per state decoded from clipped prior samples: [num, B, A].

  z ~ N(0, I) clipped to [-PRIOR_CLIP, PRIOR_CLIP] (BCQ's convention: stay where the
  prior has most of the encoded data).
  """
  z = jax.random.normal(key, (num,) + obs.shape[:-1] + (cvae.latent_size,), obs.dtype)
  return cvae.decode(params, obs, jnp.clip(z, -PRIOR_CLIP, PRIOR_CLIP))
