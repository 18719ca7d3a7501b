"""CAPS: Constraint-Adaptive Policy Switching (Chemingui et al., AAAI 2025), its IQL form."""

from cpq_acme.agents.caps.builder import CAPSBuilder
from cpq_acme.agents.caps.builder import SwitchState
from cpq_acme.agents.caps.builder import switch_policy
from cpq_acme.agents.caps.config import CAPSConfig
from cpq_acme.agents.caps.config import CAPSConfigError
from cpq_acme.agents.caps.learning import CAPSLearner
from cpq_acme.agents.caps.learning import TrainingState
from cpq_acme.agents.caps.networks import CAPSNetworks
from cpq_acme.agents.caps.networks import make_networks
