"""CPQ's hyperparameters (Xu, Zhan, Zhu, AAAI 2022, "Constraints Penalized Q-learning")."""

import dataclasses
from typing import Optional, Tuple

from cpq_acme import errors
from cpq_acme.utils import config_utils
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import lagrange as lagrange_lib

Q_THRESHOLDS = ('direct', 'osrl')
OOD_THRESHOLDS = ('dataset_quantile', 'fixed', 'batch_quantile')
ACTOR_OBJECTIVES = ('paper', 'feasibility')
WARM_START_DATA = ('safe', 'all')
MASK_CRITICS = ('pushed', 'plain')


class CPQConfigError(errors.ConfigError):
  """A CPQConfig field with an impossible value (one-line message)."""


@dataclasses.dataclass(frozen=True)
class CPQConfig:
  """Hyperparameters of CPQ. Each default says where it comes from.

  Attributes:
    hidden: widths of the actor and every critic (2x256: OSRL's CPQ and the SAC paper).
    num_reward_critics: reward critics; their minimum is used (2: the paper's Algorithm 1).
    num_cost_critics: cost critics (1: the paper; 2 takes their maximum, OSRL's choice).
    cvae_hidden: widths of the CVAE's encoder and decoder (2x256, our choice; OSRL has
      2x400, BCQ 2x750). The data come from two 2x256 tanh-Gaussian behaviour policies,
      so a 2x256 CVAE has the capacity of the networks that made them; the encoder runs
      on all n * B sampled pairs, and at 400 wide it took 12-15 ms of a ~50 ms update on
      one core here against 5 ms at 256 (2.82 vs 2.31 GFLOP per update).
    latent_size: CVAE latent dimension; None means 2 * action_size (BCQ, OSRL).
    beta: the KL weight of Eq. 6 (1: the ELBO proper, with the 'gaussian' likelihood
      below; OSRL and BCQ use 0.5 with 'mse', which collapsed walker's CVAE onto its prior).
    cvae_likelihood: how Eq. 6's log-likelihood is read: 'gaussian' (default: the ELBO of
      a Gaussian decoder of std `cvae_decoder_std`, `cvae.cvae_loss`) or 'mse' (BCQ's and
      OSRL's element means). With 'mse' at beta 0.5 walker's CVAE collapses onto its prior:
      0 active latent dims (results/detector_study_walker.csv).
    cvae_decoder_std: the decoder's std of 'gaussian' (and the scale of the 'elbo' score);
      0.1, a tenth of the action range, chosen in results/detector_study_walker.csv.
    cvae_free_bits: nats per latent dimension not penalised by the KL (0: none).
    ood_score: what d thresholds: 'elbo' (default: the negative ELBO at the posterior
      mean, `cvae.ood_score`; it flagged 93% of uniform-random actions on walker's data)
      or 'kl' (the paper: the latent KL alone, which flagged at most 35-37% there,
      results/detector_study_walker.csv).
    detector_gate: refuse to start the policy phase, with a one-line error, when the
      detector fails `ood_detector.check` on the held-out pairs (True; with the paper's
      detector settings it fails on every dataset, see ood_score). The check runs and is
      printed whenever held-out pairs are given (`launch/local.py` holds them out).
    detector_min_uniform_flagged: the share of uniform-random actions the detector must
      flag (0.9).
    detector_held_out: the share of the dataset's transitions `launch/local.py` holds out
      of training for the detector check (0.02).
    cvae_steps: M, CVAE pre-training updates before the policy phase (Algorithm 1 gives no
      value; 50k, 10% of the 0.5M-update budget: about 13M samples, 3 passes over a 2M
      dataset, enough for a 2x400 CVAE's loss to flatten). They count as learner steps.
    cvae_learning_rate: Adam step size of the CVAE (1e-3: OSRL).
    actor_learning_rate: Adam step size of the actor (1e-4: OSRL).
    critic_learning_rate: Adam step size of the reward and cost critics (3e-4: the
      authors' code; OSRL's 1e-3 is less stable for cost values near 20).
    batch_size: transitions per update (256: the authors' code; OSRL uses 512).
    discount: gamma (0.99: the paper, and the CMDP's).
    tau: target Polyak rate (0.005: the paper's code and OSRL).
    num_sampled_actions: n policy actions per state for the OOD term (5; OSRL uses 10).
      They make half of an update's arithmetic (the cost critic on n + 1 actions, the
      CVAE's encoder and decoder on n); with the ELBO score, n = 10 ran 35-39 updates/s
      here and n = 5 57 (`launch/benchmark.py --agent cpq`, 2.74 and 1.82 GFLOP an
      update). n only sets how many samples estimate nu(s), the mean Q_c of a state's
      flagged actions; the tiny and chain CMDP tests train with n = 5.
    cost_threshold: l, the limit on the discounted cost; None means the launcher sets it
      from `environments.domain_spec(domain).cost_threshold`. A learner refuses None.
    q_threshold: how l becomes the threshold of the safety mask 1[Q_c <= q]:
      'direct' (the paper: q = l, since Q_c(s, a) estimates the discounted cost-to-go) or
      'osrl' (q = l (1 - gamma^T) / ((1 - gamma) T), reading l as an undiscounted episode
      limit spent at a constant rate, as OSRL does).
    episode_length: T of the 'osrl' conversion (1000: dm_control).
    ood_threshold_mode: how d, the OOD threshold on the latent KL, is set:
      'dataset_quantile' (default): d is the `ood_quantile` quantile of the KL of dataset
        actions, tracked as an exponential average over the CVAE pre-training batches
        (rate `ood_threshold_rate`) and frozen when it ends. The paper uses a fixed d
        tuned by grid search; a dataset quantile is that d made independent of the KL's
        scale (which depends on beta, the latent size and the dataset), so one setting
        serves every domain: by construction only a (1 - q) share of in-distribution
        actions is flagged.
      'fixed': d = `ood_threshold`.
      'batch_quantile': OSRL: the `ood_batch_quantile` quantile of the KLs of each batch's
        sampled policy actions (a fixed share is always flagged, even when every action
        is in distribution).
    ood_quantile: q of 'dataset_quantile' (0.95, our choice: see above).
    ood_threshold_rate: averaging rate of 'dataset_quantile' (0.01: about the last 100
      pre-training batches, 25k dataset pairs, count).
    ood_threshold: d of 'fixed'.
    ood_batch_quantile: the quantile of 'batch_quantile' (0.75: OSRL).
    ood_cost_target: the value the OOD actions' mean Q_c is pushed up to, as a multiple k of
      the mask threshold q (3, our choice; OSRL uses 1.5), and with `clip_cost_target` at
      most halfway from q to 1 / (1 - gamma), the largest discounted cost there is. Above 1,
      OOD actions fall outside the safety mask; but the actor can pay for an OOD action by
      lowering its real cost, so the margin must exceed what that can buy back: on
      tests/tiny_cmdp.py at 1.5 the policy ended partly off the support (2% of states) and
      below the reward the test asks; at 3 it stayed inside. The cap: with data version 2's
      l = 35, 3 q = 105 lay beyond the feasible 100, alpha grew without end (1 -> 57 in 3000
      policy updates on walker's small data), the push spread to every action (Q_c(s, pi(s))
      98, safe fraction 0) and the run ended above l; with a reachable target (1.5 q) alpha
      settled at ~18, Q_c(s, pi(s)) at 35, and the run ended inside l.
    cap_ood_penalty: whether the penalty stops pushing an OOD action's Q_c once it exceeds
      the target (True, our choice; the paper's -alpha * nu has no cap). Nothing in the
      data holds Q_c down on OOD actions, and Adam rescales the penalty's gradient, so
      uncapped, even a small alpha drives them up without bound: on tests/tiny_cmdp.py,
      mean Q_c(OOD) went 18 -> 125 in 2k updates while alpha fell 0.29 -> 0.05, for a
      target of 0.75. Such values then leak into the TD targets through Q_c'(s', a').
    ood_cap_margin: how far above its target the cap lies, in multiples of q (0, the cap
      at the target: the default, since 1 did not earn more). With the cap at the target,
      the flagged actions' mean Q_c can reach the target only from below (the push stops
      at the cap and the TD loss pulls back), so alpha's violation never turns negative
      and Adam's unit-size steps on log alpha run alpha to its clamp: on frontier walker
      with plain cost targets alpha sat at e^5 from 57k in every seed, the flagged mean at 61-69
      against the target 67.5, and the push leaked into the in-support actions (the batch's
      Q_c(s, pi(s)) 27.6 -> 42-47). With room above the target the mean passes it and alpha
      settles (tests/test_cpq_losses.py, a tabular problem of that shape): at 1 on frontier
      walker alpha settled at 60-74 and the flagged mean at the target, but Q_c(s, pi(s))
      climbed as far (42-48 at 100k) and the steady return was 46.2 +- 0.4 against 50.3
      +- 3.1 at 0: the push leaks at the multiplier's own level, not at the clamp.
    alpha: the Lagrange multiplier of the OOD penalty (the paper's alpha, initialised in
      Algorithm 1): gradient kind, alpha = exp(log alpha) in [e^-5, e^5] (OSRL's clamp),
      init 1, Adam 1e-3 (our choice: alpha halves in a few hundred updates once the OOD
      values pass the target). It grows while mean Q_c(s, a_ood) < target.
    actor_objective: 'feasibility' (default, `losses.feasibility_actor_loss`: maximise Q_r
      where safe, minimise Q_c where not, both scaled to unit size) or 'paper' (Eq. 7,
      -E[1[Q_c <= q] Q_r], plus the optional `actor_cost_weight` term). Eq. 7 has no
      gradient where Q_c > q: on tests/chain_cmdp.py the paper's actor froze off the
      support at a0 = 0.98 (V_c 9.9 against l = 3) and on walker at a near bang-bang
      policy; the feasibility actor returns to the support and the boundary.
    actor_warm_start: behaviour-clone the actor (tanh-Gaussian log-likelihood of the data's
      actions) during the CVAE pre-training, so that the policy phase starts on the data's
      support (True; the paper starts from a random actor). From a random actor on walker's
      small v2 data, 40-100% of the policy's samples were flagged OOD through the first 3000
      policy updates and its return stayed ~22.
    warm_start_data: which transitions the warm start clones: 'safe' (default: the episodes
      of the dataset's safe behaviour policy, BC-Safe's data) or 'all' (the whole mixed
      dataset). A unimodal tanh-Gaussian fitted to both behaviour policies averages their
      gaits: on walker's full v2 data, 5000 updates of cloning 'all' left a walker that
      falls (return 21, results/probe_walker_v2/walker_cpq), where BC-Safe walks (201 at
      10k updates). The CVAE and the critics always learn from all the data; a launcher
      zips the clone iterator in (`types.ClonedBatch`, `launch/local.py`), and a learner fed
      plain batches clones them.
    warm_start_learning_rate: Adam step size of the warm start's cloning (1e-3: BC-Safe's,
      OSRL's BC). At the actor's 1e-4, 10k updates of cloning walker's safe episodes left
      a walker that falls (return 24), where BC-Safe walks at 10k (201).
    actor_bc_weight: lambda of an anchor added to the policy phase's actor loss,
      lambda * -E[log pi(a | s)] over the warm start's data (`warm_start_data`), as TD3+BC
      (Fujimoto and Gu 2021) anchors its actor to the data (0.1, our choice; the paper has
      none). Without it the policy phase broke the cloned walker's gait within 5k updates
      (return 198 -> 42-77 with or without plain cost targets or a 0.99 quantile; the
      policy's std fell from 0.1 to 0.03), with 0.1 it held (220 +- 10 at 30k updates, as
      BC-Safe), results/probe_walker_v2/summary.csv. The price, on the toy problems: it
      pulls the policy towards the safe behaviour (chain CMDP: a0 -0.46 to -0.50 against
      the optimum's -0.4; 0 reaches the optimum), tests/test_chain_cmdp.py.
    actor_support_weight: lambda of the support anchor added to the policy phase's actor
      loss, lambda * E[max(score(s, a) / d - 1, 0)], a ~ pi(s), with the detector's own
      score and threshold (`losses.support_penalty`; SPOT, Wu et al. 2022, anchors its
      actor to a VAE's support the same way). It pulls the actor back only where the
      detector flags its action, so inside the data's support the actor may move to any
      behaviour's actions, where `actor_bc_weight` pulls it to the cloned behaviour's
      (0, off: the paper has none; results/findings/frontier.md has where it was tried).
    critic_warmup_steps: policy-phase updates, after the CVAE phase, in which the critics
      and alpha train but the actor does not move (5000, our choice). The critics start
      from random weights when the policy phase begins; an actor following them at once
      walks off the warm start's support before Q_c has any meaning. (On walker, 5000 did
      not suffice alone: Q_r(s, pi(s)) was 9 of a true ~20 when the actor started.)
    pretrain_critics: train the reward and cost critics in the CVAE phase too, by plain TD
      on the data's actions with a' from the actor being cloned (no OOD term: d is still
      being measured), so that the policy phase starts on critics of cvae_steps +
      critic_warmup_steps updates, not critic_warmup_steps (False: Algorithm 1 trains them
      in the policy phase only). At 100k updates the default's Q_r of the data's actions
      read 18.8 against their discounted return-to-go 22.9 at walker's safe states
      (results/findings/v2_grid.md): the critics had had 50k of the 100k updates.
    mask_reward_target: Eq. 5's mask on the reward target, y_r = r + gamma 1[Q_c'(s', a')
      <= q] Q_r'(s', a') (True: the paper). A constrained optimum sits on the boundary
      Q_c = q, where the mask flips with the critic's noise: on tests/chain_cmdp.py the
      masked target held Q_r at ~0.6, the one-step reward, against a true 7.2. False uses
      the plain target r + gamma Q_r'(s', a'), the actor's mask alone keeping it safe
      (default: over 3 seeds of the chain its policy ended at a0 -0.39 to -0.40, V_c
      3.02-3.09, against -0.36 to -0.39 and 3.09-3.23 with the mask).
    plain_cost_targets: compute the cost critic's TD target from a second cost critic
      trained by plain TD on the data (no OOD push), so that the push on flagged actions
      cannot reach every action through Q_c'(s', pi(s')) (True, our choice; False: the
      paper's single critic). On frontier walker the single critic read the policy's cost
      at 2-4x, the mask passed 38% of the inside-l states and CPQ's steady return was 37.9
      (BC-Safe 40.5); with the plain targets 1.5x, 83% and 50.3, at 21.1 of l = 35
      (results/findings/frontier.md). Data version 2's CPQ runs predate it (False).
    mask_critic: the cost critic the actor reads, in its mask and its cost term: 'pushed'
      (default, the paper's: the critic that takes the OOD push, so that an action the
      detector flags reads as costly) or 'plain' (the plain TD critic of
      `plain_cost_targets`, which it needs; the detector vetoes the actions it flags: they
      are neither safe nor led down Q_c, whose value there is extrapolated, and the
      support anchor, `actor_support_weight` > 0, which it needs too, leads them back
      into the support). So the push cannot spread to the in-support actions the policy
      takes. On the chain CMDP with correlated actions it reached the band's boundary in
      every seed; on frontier walker it earned less than the pushed critic (steady return
      38.5 against 50.3, results/findings/frontier.md).
    actor_cost_weight: lambda of an optional actor term lambda * 1[Q_c > q] * Q_c that
      gives the actor a gradient towards lower cost where its action is unsafe (the
      paper's actor, 0, has no gradient there).
    clip_cost_target: clip the cost critic's TD target to [0, 1 / (1 - gamma)], the range
      of a discounted sum of costs in [0, 1] (the paper does not). On walker's mixed data
      the paper's CPQ let Q_c(s, pi(s)) climb to ~650, six times the largest possible
      value: once every state is masked unsafe the actor has no gradient, pi stays on
      actions the data never holds, and TD bootstrapping from them diverges. True: the
      clip keeps every cost value in the range a cost can have.
    updates_per_call: updates run in one jitted `lax.scan` call (10).
  """
  hidden: Tuple[int, ...] = (256, 256)
  num_reward_critics: int = 2
  num_cost_critics: int = 1
  cvae_hidden: Tuple[int, ...] = (256, 256)
  latent_size: Optional[int] = None
  beta: float = 1.0
  cvae_likelihood: str = 'gaussian'
  cvae_decoder_std: float = 0.1
  cvae_free_bits: float = 0.0
  ood_score: str = 'elbo'
  detector_gate: bool = True
  detector_min_uniform_flagged: float = 0.9
  detector_held_out: float = 0.02
  cvae_steps: int = 50_000
  cvae_learning_rate: float = 1e-3
  actor_learning_rate: float = 1e-4
  critic_learning_rate: float = 3e-4
  batch_size: int = 256
  discount: float = 0.99
  tau: float = 0.005
  num_sampled_actions: int = 5
  cost_threshold: Optional[float] = None
  q_threshold: str = 'direct'
  episode_length: int = 1000
  ood_threshold_mode: str = 'dataset_quantile'
  ood_quantile: float = 0.95
  ood_threshold_rate: float = 0.01
  ood_threshold: float = 1.0
  ood_batch_quantile: float = 0.75
  ood_cost_target: float = 3.0
  cap_ood_penalty: bool = True
  ood_cap_margin: float = 0.0
  alpha: lagrange_lib.LagrangeConfig = lagrange_lib.LagrangeConfig(
      kind='gradient', init=1.0, learning_rate=1e-3, min_log=-5.0, max_log=5.0)
  actor_objective: str = 'feasibility'
  actor_warm_start: bool = True
  warm_start_data: str = 'safe'
  warm_start_learning_rate: float = 1e-3
  actor_bc_weight: float = 0.1
  actor_support_weight: float = 0.0
  critic_warmup_steps: int = 5_000
  pretrain_critics: bool = False
  mask_reward_target: bool = False
  plain_cost_targets: bool = True
  mask_critic: str = 'pushed'
  actor_cost_weight: float = 0.0
  clip_cost_target: bool = True
  updates_per_call: int = 10

  def __post_init__(self):
    config_utils.check(
        self, CPQConfigError,
        choices={'q_threshold': Q_THRESHOLDS, 'ood_threshold_mode': OOD_THRESHOLDS,
                 'actor_objective': ACTOR_OBJECTIVES, 'warm_start_data': WARM_START_DATA,
                 'cvae_likelihood': cvae_lib.LIKELIHOODS, 'ood_score': cvae_lib.SCORES,
                 'mask_critic': MASK_CRITICS},
        at_least_one=('num_reward_critics', 'num_cost_critics', 'batch_size',
                      'num_sampled_actions', 'updates_per_call', 'episode_length'),
        non_negative=('cvae_steps', 'critic_warmup_steps', 'actor_bc_weight',
                      'actor_support_weight', 'cost_threshold', 'ood_cap_margin'),
        unit_interval=('ood_quantile', 'ood_batch_quantile', 'detector_min_uniform_flagged',
                       'detector_held_out'))
    if self.mask_critic == 'plain' and not (self.plain_cost_targets and
                                            self.actor_support_weight > 0):
      raise CPQConfigError("mask_critic 'plain' reads the plain TD cost critic and leads "
                           'the actions it vetoes back by the support anchor: it needs '
                           'plain_cost_targets=true and actor_support_weight > 0')
    if self.cvae_steps == 0 and self.ood_threshold_mode == 'dataset_quantile':
      raise CPQConfigError("ood_threshold_mode 'dataset_quantile' measures d during the CVAE "
                           "pre-training: it needs cvae_steps > 0 (or choose 'fixed')")

  def mask_threshold(self) -> float:
    """q, the threshold of the safety mask 1[Q_c <= q], from l and `q_threshold`."""
    limit = config_utils.cost_limit(self, CPQConfigError)
    if self.q_threshold == 'direct':
      return limit
    g, t = self.discount, self.episode_length
    return float(limit * (1.0 - g**t) / ((1.0 - g) * t))


# Per-domain defaults (the paper tunes per task too), applied under a launcher's --config by
# `registry.make_config(..., domain=...)`. Hopper: its unsafe policy's sampled actions
# spread over most of the action box (per-dimension std 0.61-0.74, 29-37% of them beyond
# +-0.9), so even the ideal detector, the behaviour policies' own densities, flags only
# 86.5% of uniform-random actions there (walker: 100%; `launch/detector_study.py --oracle`,
# results/detector_oracle_*.csv), and the CVAE flagged 77-85% in every setting tried
# (results/detector_study_hopper.csv). The gate's 90% would stop every hopper run; 75%
# asks for ~87% of what the ideal detector sees, with room for the seeds' spread.
DOMAIN_DEFAULTS = {'hopper': dict(detector_min_uniform_flagged=0.75)}

# The paper's CPQ (and OSRL's detector): the fields whose defaults differ from it.
PAPER_SETTINGS = dict(beta=0.5, cvae_likelihood='mse', cvae_decoder_std=1.0, ood_score='kl',
                      detector_gate=False, actor_objective='paper', actor_warm_start=False,
                      critic_warmup_steps=0, actor_bc_weight=0.0,
                      mask_reward_target=True, plain_cost_targets=False,
                      clip_cost_target=False)
