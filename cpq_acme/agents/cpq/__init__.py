"""CPQ: Constraints Penalized Q-learning (Xu, Zhan, Zhu, AAAI 2022)."""

from cpq_acme.agents.cpq.builder import CPQBuilder
from cpq_acme.agents.cpq.config import CPQConfig
from cpq_acme.agents.cpq.config import CPQConfigError
from cpq_acme.agents.cpq.config import DOMAIN_DEFAULTS
from cpq_acme.agents.cpq.config import PAPER_SETTINGS
from cpq_acme.agents.cpq.learning import CPQLearner
from cpq_acme.agents.cpq.learning import TrainingState
from cpq_acme.agents.cpq.networks import make_networks
