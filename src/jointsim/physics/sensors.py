"""The bench's sensors as a controller sees them: sampled, noisy and quantised.

Noise is Gaussian with a standard deviation per channel, drawn from one seeded generator in a
fixed order (four numbers a sample), so the same seed gives the same measurements bit for bit;
the simulation draws a run's numbers in one block (`SensorModel.draws`), the same sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jointsim.compiled import jit
from jointsim.params import param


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

    @property
    def angle_step_rad(self) -> float:
        """The encoder's step (rad; 0: not quantised)."""
        counts = self.encoder_counts_per_rev
        return 2.0 * np.pi / counts if counts else 0.0

    def error_variances(self, noise: bool = True) -> tuple[float, float, float]:
        """The variance of one sample's error on each channel an estimator reads (current A^2,
        motor angle rad^2, transducer torque Nm^2): the noise's (where `noise`) plus the
        quantisation's, step^2 / 12 (the rounding error of a step small against the noise or
        the signal's change between samples is near uniform and white)."""
        stds = (self.current_noise_A, self.angle_noise_rad, self.torque_noise_Nm) if noise \
            else (0.0, 0.0, 0.0)
        steps = (self.current_lsb_A, self.angle_step_rad, self.torque_lsb_Nm)
        return tuple(std**2 + step**2 / 12.0 for std, step in zip(stds, steps, strict=True))


class SensorModel:
    """Turns the true sampled signals into a Measurement (noise, then quantisation).

    `form` holds the settings as compiled code reads them: [noise on, std of current, angle,
    speed, torque, current step, angle step, torque step] (a step of 0: not quantised)."""

    def __init__(self, settings: SensorSettings, rng: np.random.Generator):
        self.settings = settings
        self.rng = rng
        s = settings
        self.form = np.array([float(s.noise), s.current_noise_A, s.angle_noise_rad,
                              s.speed_noise_rad_s, s.torque_noise_Nm, s.current_lsb_A,
                              s.angle_step_rad, s.torque_lsb_Nm])

    def draws(self, n_samples: int) -> np.ndarray:
        """The noise draws of the next `n_samples` samples ((n, 4), zeros without noise): the
        same numbers, in the same order, as n calls of `measure`."""
        if not self.settings.noise:
            return np.zeros((n_samples, 4))
        return self.rng.standard_normal((n_samples, 4))

    def measure(self, time_s: float, current_A: float, motor_angle_rad: float,
                motor_speed_rad_s: float, spring_torque_Nm: float) -> Measurement:
        out = np.zeros(5)
        sensor_reading(self.form, self.draws(1)[0], time_s, current_A, motor_angle_rad,
                       motor_speed_rad_s, spring_torque_Nm, out)
        return Measurement(*out.tolist())


@jit()
def _quantise(value: float, step: float) -> float:
    return value if step <= 0.0 else step * np.rint(value / step)


@jit()
def sensor_reading(form: np.ndarray, draws: np.ndarray, time_s: float, current_A: float,
                   motor_angle_rad: float, motor_speed_rad_s: float, spring_torque_Nm: float,
                   out: np.ndarray) -> None:
    """What the controller measures, into `out` in the order of the Measurement fields:
    the true values plus std x `draws` (4 standard normal numbers), then quantised."""
    current, angle, speed, torque = current_A, motor_angle_rad, motor_speed_rad_s, spring_torque_Nm
    if form[0] != 0.0:
        current = current + form[1] * draws[0]
        angle = angle + form[2] * draws[1]
        speed = speed + form[3] * draws[2]
        torque = torque + form[4] * draws[3]
    out[0] = time_s
    out[1] = _quantise(current, form[5])
    out[2] = _quantise(angle, form[6])
    out[3] = speed
    out[4] = _quantise(torque, form[7])
