"""Image-trajectory planners: the optimal two-view plan (spec section 3)."""

from relaynav.planning.two_view import PlanDiagnostics, TwoViewPlan, plan_two_view

__all__ = ["PlanDiagnostics", "TwoViewPlan", "plan_two_view"]
