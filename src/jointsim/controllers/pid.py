"""`pid`: PID on the motor-angle error against theta_r = theta_t_hat + T(theta_t_hat)/k_s.

With theta_t_hat = theta - T_m/k_s the error is (T(theta_t_hat) - T_m)/k_s: a torque loop seen
through the spring. The screw inertia term J_s a_t of T_ideal (a few mNm here) is left out, since
differentiating the noisy tool-angle estimate twice would cost far more than it gains.
The derivative acts on the filtered error; the integrator stops while the voltage saturates in
the direction that would wind it up (conditional integration anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..params import param
from ..sensors import Measurement
from .base import Controller, DesignContext, reference_motor_angle, tool_angle_from_twist


@dataclass(frozen=True)
class PIDParams:
    kp_V_per_rad: float = param(100.0, unit="V/rad", lo=0.0, hi=1e9)
    ki_V_per_rad_s: float = param(3.0e4, unit="V/(rad s)", lo=0.0, hi=1e12)
    kd_Vs_per_rad: float = param(0.0, unit="V s/rad", lo=0.0, hi=1e6)
    derivative_filter_hz: float = param(1000.0, unit="Hz", lo=0.0, hi=1e6, lo_open=True)


class PIDController(Controller):
    telemetry_keys = ("reference_motor_angle_rad", "reference_torque_Nm", "angle_error_rad")

    def __init__(self, context: DesignContext, params: PIDParams):
        super().__init__(context)
        self.params = params
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * params.derivative_filter_hz
                                     * context.period_s)
        self.reset()

    def reset(self) -> None:
        self._integral = 0.0
        self._filtered = None
        self._last_filtered = 0.0

    def update(self, measurement: Measurement) -> float:
        p, ctx = self.params, self.context
        k_s = ctx.plant.spring_stiffness_Nm_per_rad
        tool = tool_angle_from_twist(measurement, k_s)
        theta_r, torque_ref = reference_motor_angle(ctx.law, tool, k_s)
        error = theta_r - measurement.motor_angle_rad
        if self._filtered is None:
            self._filtered = self._last_filtered = error
        self._filtered += self._alpha * (error - self._filtered)
        derivative = (self._filtered - self._last_filtered) / ctx.period_s
        self._last_filtered = self._filtered
        unclamped = p.kp_V_per_rad * error + self._integral + p.kd_Vs_per_rad * derivative
        limit = ctx.plant.voltage_limit_V
        if abs(unclamped) < limit or unclamped * error < 0.0:
            self._integral += p.ki_V_per_rad_s * error * ctx.period_s
        self.telemetry.update(reference_motor_angle_rad=theta_r, reference_torque_Nm=torque_ref,
                              angle_error_rad=error)
        return unclamped
