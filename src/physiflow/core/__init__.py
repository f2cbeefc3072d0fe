"""The reference text's reinforcement-learning math as small pure functions.

Every function is time-major (``[T, ...]``) and documented with the equation it implements.
"""

from physiflow.core.objectives import (
    clipped_surrogate,
    importance_ratio,
    reinforce_surrogate,
    value_loss,
)
from physiflow.core.returns import discounted_returns, gae, td_error, td_target
from physiflow.core.tabular import (
    TabularMDP,
    policy_evaluation,
    q_from_v,
    td0_update,
    td_q_update,
    v_from_q,
)

__all__ = [
    "TabularMDP",
    "clipped_surrogate",
    "discounted_returns",
    "gae",
    "importance_ratio",
    "policy_evaluation",
    "q_from_v",
    "reinforce_surrogate",
    "td0_update",
    "td_error",
    "td_q_update",
    "td_target",
    "v_from_q",
    "value_loss",
]
