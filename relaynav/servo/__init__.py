"""Image-based control (spec section 5): control laws, the servo loop, run metrics."""

from relaynav.servo.controllers import (CONTROLLERS, ControlOutput, IBVSController, PBVSController,
                                        PlannedController, ServoGains)
from relaynav.servo.interaction import interaction_matrix, limit_twist
from relaynav.servo.loop import STATUSES, ServoConfig, ServoResult, run_servo

__all__ = ["CONTROLLERS", "ControlOutput", "IBVSController", "PBVSController", "PlannedController",
           "ServoGains", "interaction_matrix", "limit_twist", "STATUSES", "ServoConfig", "ServoResult",
           "run_servo"]
