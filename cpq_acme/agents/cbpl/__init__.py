"""CBPL: Constrained Batch Policy Learning (Le, Voloshin, Yue, ICML 2019), BCQ best responses."""

from cpq_acme.agents.cbpl.builder import CBPLBuilder
from cpq_acme.agents.cbpl.config import CBPLConfig
from cpq_acme.agents.cbpl.config import CBPLConfigError
from cpq_acme.agents.cbpl.config import SCHEDULE_FIELDS
from cpq_acme.agents.cbpl.config import scaled_schedule
from cpq_acme.agents.cbpl.learning import CBPLLearner
from cpq_acme.agents.cbpl.learning import TrainingState
from cpq_acme.agents.cbpl.networks import CBPLNetworks
from cpq_acme.agents.cbpl.networks import make_networks
