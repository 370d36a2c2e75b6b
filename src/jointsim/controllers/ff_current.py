"""`ff_current`: model feedforward with an inner PI current loop.

Outer loop (per sample): the current command i_cmd = (J a_r + b w_r + T_ref) / K plus a PID on
the motor-angle error theta_r - theta (A/rad), the reference coming from the Kalman tool estimate
through the controller's smoothed copy of the joint law.
Inner loop: v = K w_meas + R i_cmd + L di_ff/dt + PI(i_cmd - i): the back-emf is decoupled with
the measured speed, and the PI is placed by pole-zero cancellation, kp = L wc, ki = R wc, so the
current loop alone is a first-order lag of bandwidth wc (ignoring sampling and delay).
Anti-windup: the current integrator stops while the voltage saturates in its direction, and the
outer integrator stops as well then (its current would not be delivered).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..params import param
from ..sensors import Measurement
from .base import Controller, DesignContext
from .design import (
    JointSidePlant,
    PIDLoop,
    clamp,
    feedforward_current,
)
from .observer import EstimatedToolReference, ToolReferenceParams


@dataclass(frozen=True)
class FFCurrentParams(ToolReferenceParams):
    """The `[controller.ff_current]` section: current loop bandwidth, outer PID, estimator.
    Bandwidth and gains from `scripts/tune_controllers.py` (the same method as `pid`)."""

    current_bandwidth_hz: float = param(1000.0, unit="Hz", lo=0.0, lo_open=True, hi=1e6,
                                        doc="inner loop bandwidth wc / (2 pi)")
    kp_A_per_rad: float = param(2000.0, unit="A/rad", lo=0.0, hi=1e9)
    ki_A_per_rad_s: float = param(3.0e4, unit="A/(rad s)", lo=0.0, hi=1e12)
    kd_As_per_rad: float = param(3.0, unit="A s/rad", lo=0.0, hi=1e6)
    derivative_filter_hz: float = param(2000.0, unit="Hz", lo=0.0, hi=1e6, lo_open=True)


def current_pi_gains(plant: JointSidePlant, bandwidth_hz: float) -> tuple[float, float]:
    """(kp V/A, ki V/(A s)) cancelling the circuit's pole R/L and closing at wc."""
    wc = 2.0 * math.pi * bandwidth_hz
    return plant.inductance_H * wc, plant.resistance_ohm * wc


class FFCurrentController(Controller):
    telemetry_keys = EstimatedToolReference.TELEMETRY_KEYS + ("current_command_A",)

    def __init__(self, context: DesignContext, params: FFCurrentParams):
        super().__init__(context)
        self.params = params
        self.plant = JointSidePlant.from_parameters(context.plant)
        self.reference = EstimatedToolReference(context, self.plant, params)
        self.outer = PIDLoop(params.kp_A_per_rad, params.ki_A_per_rad_s, params.kd_As_per_rad,
                             params.derivative_filter_hz, context.period_s)
        kp, ki = current_pi_gains(self.plant, params.current_bandwidth_hz)
        self.inner = PIDLoop(kp, ki, 0.0, 1.0, context.period_s)

    def reset(self) -> None:
        self.reference.tool.reset()
        self.outer.reset()
        self.inner.reset()

    def state_vector(self) -> np.ndarray:
        return np.concatenate([self.reference.tool.state(), self.outer.state(), self.inner.state()])

    def set_state_vector(self, state: np.ndarray) -> None:
        self.reference.tool.set_state(state[:3])
        self.outer.set_state(*state[3:5])
        self.inner.set_state(*state[5:7])

    def update(self, measurement: Measurement) -> float:
        m, plant = measurement, self.plant
        now, theta_r, ref = self.reference.update(m)
        i_ff, di_ff = feedforward_current(plant, ref)
        angle_error = theta_r - m.motor_angle_rad
        i_cmd = i_ff + self.outer.output(angle_error)
        v_ff = (plant.torque_constant_Nm_per_A * m.motor_speed_rad_s
                + plant.resistance_ohm * i_cmd + plant.inductance_H * di_ff)
        unclamped = v_ff + self.inner.output(i_cmd - m.current_A)
        limit = plant.voltage_limit_V
        if abs(unclamped) < limit or (i_cmd - m.current_A) * unclamped < 0.0:
            self.inner.integrate()
        if abs(unclamped) < limit or angle_error * unclamped < 0.0:
            self.outer.integrate()
        self.telemetry.update(self.reference.telemetry(now, theta_r), current_command_A=i_cmd)
        return clamp(unclamped, limit)
