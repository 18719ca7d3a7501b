"""Safe-control environments: dm_control hopper, cheetah and walker with a torque cost.

This layer knows only dm_control and dm_env.
"""

from environments.action_scale import ActionScaleWrapper
from environments.action_scale import BudgetSchedule
from environments.flat_observation import FlatObservationWrapper
from environments.suite import COST_THRESHOLDS
from environments.suite import DISCOUNT
from environments.suite import DOMAINS
from environments.suite import DomainSpec
from environments.suite import EPISODE_LENGTH
from environments.suite import UnknownDomainError
from environments.suite import check_domain
from environments.suite import discounted_threshold
from environments.suite import domain_spec
from environments.suite import episode_cost_limit
from environments.suite import load
from environments.torque_cost import COST_KEY
from environments.torque_cost import REWARD_KEY
from environments.torque_cost import TorqueCostWrapper
from environments.torque_cost import torque_cost
