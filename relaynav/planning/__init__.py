"""Image-trajectory planners.

- :func:`plan_two_view`: the optimal two-view plan (spec section 3);
- :func:`plan_relay`: through a chain of relay images (spec section 4);
- :func:`plan_potential_field`: with visibility and joint-limit constraints (spec section 6).
"""

from relaynav.planning.potential_field import LocalMinimumError, PotentialFieldPlan, plan_potential_field
from relaynav.planning.relay import RelayChainData, RelayPlan, plan_relay
from relaynav.planning.two_view import PlanDiagnostics, TwoViewPlan, plan_two_view

__all__ = ["PlanDiagnostics", "TwoViewPlan", "plan_two_view", "RelayChainData", "RelayPlan", "plan_relay",
           "LocalMinimumError", "PotentialFieldPlan", "plan_potential_field"]
