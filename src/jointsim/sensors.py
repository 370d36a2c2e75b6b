"""The bench's sensors as a controller sees them: sampled, noisy and quantised.

Noise is Gaussian with a standard deviation per channel, drawn from one seeded generator in a
fixed order, so the same seed gives the same measurements bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import param


@dataclass(frozen=True)
class Measurement:
    """One sample of what the bench measures (SI units). The tool angle is not measured."""

    time_s: float
    current_A: float
    motor_angle_rad: float
    motor_speed_rad_s: float
    spring_torque_Nm: float


@dataclass(frozen=True)
class SensorSettings:
    """The `[sensors]` section: noise standard deviations and quantisation steps (0 = none)."""

    noise: bool = param(True, doc="add sensor noise (false: exact sampled values)")
    torque_noise_Nm: float = param(0.05, unit="Nm", lo=0.0, hi=100.0)
    angle_noise_rad: float = param(1e-5, unit="rad", lo=0.0, hi=1.0)
    speed_noise_rad_s: float = param(0.0, unit="rad/s", lo=0.0, hi=1e3)
    current_noise_A: float = param(0.05, unit="A", lo=0.0, hi=100.0)
    encoder_counts_per_rev: int = param(0, unit="counts/rev", lo=0, hi=2**40,
                                        doc="motor encoder resolution; 0 = not quantised")
    torque_lsb_Nm: float = param(0.0, unit="Nm", lo=0.0, hi=10.0, doc="torque ADC step")
    current_lsb_A: float = param(0.0, unit="A", lo=0.0, hi=10.0, doc="current ADC step")


def _quantise(value: float, step: float) -> float:
    return value if step <= 0.0 else step * round(value / step)


class SensorModel:
    """Turns the true sampled signals into a Measurement (noise, then quantisation)."""

    def __init__(self, settings: SensorSettings, rng: np.random.Generator):
        self.settings = settings
        self.rng = rng
        s = settings
        self._std = np.array([s.current_noise_A, s.angle_noise_rad, s.speed_noise_rad_s,
                              s.torque_noise_Nm]) if s.noise else None
        counts = s.encoder_counts_per_rev
        self._angle_step = 2.0 * np.pi / counts if counts else 0.0

    def measure(self, time_s: float, current_A: float, motor_angle_rad: float,
                motor_speed_rad_s: float, spring_torque_Nm: float) -> Measurement:
        values = np.array([current_A, motor_angle_rad, motor_speed_rad_s, spring_torque_Nm])
        if self._std is not None:
            values = values + self._std * self.rng.standard_normal(4)
        s = self.settings
        return Measurement(
            time_s=time_s,
            current_A=_quantise(float(values[0]), s.current_lsb_A),
            motor_angle_rad=_quantise(float(values[1]), self._angle_step),
            motor_speed_rad_s=float(values[2]),
            spring_torque_Nm=_quantise(float(values[3]), s.torque_lsb_Nm),
        )
