"""SAC and SAC-Lagrangian: the online learners of the behaviour policies."""

from cpq_acme.agents.sac.config import SACConfig
from cpq_acme.agents.sac.learning import SACLearner
from cpq_acme.agents.sac.learning import TrainingState
from cpq_acme.agents.sac.networks import make_networks
from cpq_acme.agents.sac import builder
