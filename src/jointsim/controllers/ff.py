"""`ff`: the study's feedforward from the simplified motor model (L neglected) plus PID.

theta'' = -c1 theta' + c2 v - c3 T_m with c1 = (K^2/R + b)/J, c2 = K/(J R), c3 = 1/J gives
v_ff = (a_r + c1 w_r + c3 T_m) / c2, the voltage that would move the rotor along the reference
if the current followed the voltage at once. It lags by about L/R. The reference motion
(theta_r, w_r, a_r) comes from a Kalman estimate of the tool (`observer.ToolEstimator`) through the
controller's smoothed copy of the joint law; the PID acts on theta_r - theta (conditional
integration anti-windup against the voltage limit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..params import param
from ..sensors import Measurement
from .base import Controller, DesignContext
from .design import (
    JointSidePlant,
    PIDLoop,
    clamp,
)
from .observer import EstimatedToolReference, ToolReferenceParams


@dataclass(frozen=True)
class FFParams(ToolReferenceParams):
    """The `[controller.ff]` section: PID gains on the motor-angle error, tool estimator.
    Gains from `scripts/tune_controllers.py` (the same method as `pid`)."""

    kp_V_per_rad: float = param(100.0, unit="V/rad", lo=0.0, hi=1e9)
    ki_V_per_rad_s: float = param(1.0e4, unit="V/(rad s)", lo=0.0, hi=1e12)
    kd_Vs_per_rad: float = param(0.3, unit="V s/rad", lo=0.0, hi=1e6)
    derivative_filter_hz: float = param(1000.0, unit="Hz", lo=0.0, hi=1e6, lo_open=True)


class FFController(Controller):
    telemetry_keys = EstimatedToolReference.TELEMETRY_KEYS + ("feedforward_voltage_V",)

    def __init__(self, context: DesignContext, params: FFParams):
        super().__init__(context)
        self.params = params
        self.plant = JointSidePlant.from_parameters(context.plant)
        self.reference = EstimatedToolReference(context, self.plant, params)
        self.pid = PIDLoop(params.kp_V_per_rad, params.ki_V_per_rad_s, params.kd_Vs_per_rad,
                           params.derivative_filter_hz, context.period_s)
        p = self.plant
        J, K, R = p.inertia_kgm2, p.torque_constant_Nm_per_A, p.resistance_ohm
        self.c1 = (K * K / R + p.damping_Nms_per_rad) / J
        self.c2 = K / (J * R)
        self.c3 = 1.0 / J

    def reset(self) -> None:
        self.reference.tool.reset()
        self.pid.reset()

    def state_vector(self) -> np.ndarray:
        return np.concatenate([self.reference.tool.state(), self.pid.state()])

    def set_state_vector(self, state: np.ndarray) -> None:
        self.reference.tool.set_state(state[:3])
        self.pid.set_state(*state[3:5])

    def update(self, measurement: Measurement) -> float:
        m = measurement
        now, theta_r, ref = self.reference.update(m)
        v_ff = (ref.accel_rad_s2 + self.c1 * ref.speed_rad_s
                + self.c3 * m.spring_torque_Nm) / self.c2
        # The PID compares the reference and the motor at the same instant, the measurement's.
        unclamped = v_ff + self.pid.output(theta_r - m.motor_angle_rad)
        limit = self.plant.voltage_limit_V
        self.pid.integrate_unless_winding(unclamped, limit)
        self.telemetry.update(self.reference.telemetry(now, theta_r), feedforward_voltage_V=v_ff)
        return clamp(unclamped, limit)
