"""BEAR-Lagrangian: BEAR (Kumar et al., NeurIPS 2019) with a cost critic and a cost multiplier."""

from cpq_acme.agents.bear_lag.builder import BEARLagBuilder
from cpq_acme.agents.bear_lag.config import BEARLagConfig
from cpq_acme.agents.bear_lag.config import BEARLagConfigError
from cpq_acme.agents.bear_lag.learning import BEARLagLearner
from cpq_acme.agents.bear_lag.learning import TrainingState
from cpq_acme.agents.bear_lag.networks import make_networks
