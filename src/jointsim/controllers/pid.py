"""`pid`: PID on the motor-angle error against theta_r = theta_t_hat + T(theta_t_hat)/k_s.

With theta_t_hat = theta - T_m/k_s the error is (T(theta_t_hat) - T_m)/k_s: a torque loop seen
through the spring. The screw inertia term J_s a_t of T_ideal (a few mNm here) is left out, since
differentiating the noisy tool-angle estimate twice would cost far more than it gains.
The derivative acts on the filtered error; the integrator stops while the voltage saturates in
the direction that would wind it up (conditional integration anti-windup).

The default gains come from `scripts/tune_controllers.py`: of a grid, the gains whose closed
loop stays stable with every gain doubled at every +-10 % model corner (hard and soft, 20 kHz with
delay and 10 kHz without) and whose simulated max error after snug on `hard` is smallest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..params import param
from ..sensors import Measurement
from .base import Controller, DesignContext, reference_motor_angle, tool_angle_from_twist
from .design import PIDLoop, clamp


@dataclass(frozen=True)
class PIDParams:
    kp_V_per_rad: float = param(100.0, unit="V/rad", lo=0.0, hi=1e9)
    ki_V_per_rad_s: float = param(1.0e5, unit="V/(rad s)", lo=0.0, hi=1e12)
    kd_Vs_per_rad: float = param(0.3, unit="V s/rad", lo=0.0, hi=1e6)
    derivative_filter_hz: float = param(1000.0, unit="Hz", lo=0.0, hi=1e6, lo_open=True)


class PIDController(Controller):
    telemetry_keys = ("reference_motor_angle_rad", "reference_torque_Nm", "angle_error_rad")

    def __init__(self, context: DesignContext, params: PIDParams):
        super().__init__(context)
        self.params = params
        self.pid = PIDLoop(params.kp_V_per_rad, params.ki_V_per_rad_s, params.kd_Vs_per_rad,
                           params.derivative_filter_hz, context.period_s)

    def reset(self) -> None:
        self.pid.reset()

    def state_vector(self) -> np.ndarray:
        return np.array(self.pid.state())

    def set_state_vector(self, state: np.ndarray) -> None:
        self.pid.set_state(*state)

    def update(self, measurement: Measurement) -> float:
        ctx = self.context
        k_s = ctx.plant.spring_stiffness_Nm_per_rad
        tool = tool_angle_from_twist(measurement, k_s)
        theta_r, torque_ref = reference_motor_angle(ctx.law, tool, k_s,
                                                    ctx.scheduled_torque_Nm(measurement.time_s))
        error = theta_r - measurement.motor_angle_rad
        unclamped = self.pid.output(error)
        limit = ctx.plant.voltage_limit_V
        self.pid.integrate_unless_winding(unclamped, limit)
        self.telemetry.update(reference_motor_angle_rad=theta_r, reference_torque_Nm=torque_ref,
                              angle_error_rad=error)
        return clamp(unclamped, limit)
