"""Fitting the motor's parameters to what the bench measured: J_m, k_m, R and L.

A model-based controller is only as good as the rotor inertia, torque constant, resistance and
inductance it was designed with (the 16 +-10 % corners of `jointsim evaluate` are that error).
Every tightening starts by accelerating the rotor, which is enough excitation to measure them,
so a controller can fit them to its first samples and redesign itself once (`LQGParams.identify_s`).

The fit is linear least squares on the integrals of the two equations of a two-mass bench over
consecutive windows of `window` samples (integrals, not derivatives, so that the sensor noise
averages out instead of being differentiated):

    J_m (w(b) - w(a)) - k_m \\int i dt  = -\\int T dt - b_m \\int w dt       (rotor)
    L (i(b) - i(a)) + R \\int i dt      = \\int v dt - k_m \\int w dt        (circuit)

i, w and T are the measured current, motor speed and transducer torque (trapezoidal integrals
between samples), v the voltage the drive applied (the command clamped to the limit, held over
each period, one period later with a computation delay), b_m the believed viscous friction. The
rotor equation is solved first; its k_m is the back-emf constant of the circuit's. It holds where
the transducer's torque is the rotor's whole load: a two-mass drivetrain without gear, or a chain
whose rotor is tied to the rest only by the transducer's tendon (`three_mass`: the rotor equation
then gives the rotor's own inertia, and the masses the believed model lumps with it are added
back; the tendon's damping, d/k_tr times the torque's change, is left out).

Elsewhere (a gear, the transducer further down a chain) the rotor's load is not measured, but
the circuit does not see it: the circuit equation alone, with k_m a third unknown
(the back-emf of the rotor joint's speed, gear x k_m), gives k_m, R and L; J_m is left as
believed (`CIRCUIT_FITTED`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jointsim.controllers.base import MEASUREMENT_ORDER
from jointsim.physics.drivetrain import DrivetrainParameters

FITTED = ("rotor_inertia_kgm2", "torque_constant_Nm_per_A", "resistance_ohm", "inductance_H")
"""The DrivetrainParameters fields the fit gives where the rotor's load is measured."""
CIRCUIT_FITTED = FITTED[1:]
"""The fields the circuit alone gives (any drivetrain)."""

_CURRENT, _SPEED, _TORQUE = (MEASUREMENT_ORDER.index(name) for name in
                             ("current_A", "motor_speed_rad_s", "spring_torque_Nm"))


@dataclass(frozen=True)
class MotorFit:
    """The fitted parameters (SI, the DrivetrainParameters fields `names`: FITTED or
    CIRCUIT_FITTED) and the relative standard error of each (its least-squares standard
    deviation over its value)."""

    values: tuple[float, ...]
    relative_errors: tuple[float, ...]
    names: tuple[str, ...] = FITTED

    def as_parameters(self) -> dict[str, float]:
        """The fit as DrivetrainParameters fields."""
        return dict(zip(self.names, self.values, strict=True))

    def ratios(self, believed: DrivetrainParameters) -> dict[str, float]:
        """Each fitted value over the one `believed` has."""
        return {name: value / getattr(believed, name)
                for name, value in self.as_parameters().items()}


def applied_voltages(commands_V: np.ndarray, delay_samples: int, voltage_limit_V: float
                     ) -> np.ndarray:
    """The voltage the drive held over each period (V): the command clamped to the limit, one
    period later with a delay; NaN where the drive held something the commands do not tell."""
    held = np.clip(commands_V, -voltage_limit_V, voltage_limit_V)
    return np.concatenate([np.full(delay_samples, np.nan), held[:held.size - delay_samples]])


def _running_integral(values: np.ndarray, period_s: float) -> np.ndarray:
    """The trapezoidal integral from the first sample to each sample."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (values[1:] + values[:-1])) * period_s])


def _least_squares(columns: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The solution and the relative standard error of each of its entries."""
    solution = np.linalg.lstsq(columns, target, rcond=None)[0]
    residual = target - columns @ solution
    variance = residual @ residual / max(target.size - columns.shape[1], 1)
    spread = np.sqrt(variance * np.diag(np.linalg.pinv(columns.T @ columns)))
    with np.errstate(divide="ignore", invalid="ignore"):
        return solution, np.where(solution != 0.0, spread / np.abs(solution), np.inf)


def fit_motor(history: np.ndarray, period_s: float, delay_samples: int, voltage_limit_V: float,
              damping_Nms_per_rad: float, window: int, load_measured: bool = True,
              gear_ratio: float = 1.0, lumped_inertia_kgm2: float = 0.0) -> MotorFit | None:
    """Fit J_m, k_m, R, L to `history` (one row per control sample: the measurement in
    MEASUREMENT_ORDER, then the voltage command in V) over windows of `window` samples; where
    the transducer's torque is not the rotor's whole load (not `load_measured`), k_m, R, L from
    the circuit alone (the motor speed measured on the rotor joint, after the actuator's
    `gear_ratio`). `lumped_inertia_kgm2`: what the model's J_m lumps beyond the rotor the
    transducer loads, added to the fitted inertia. None when there are fewer than four
    windows."""
    applied = applied_voltages(history[:, len(MEASUREMENT_ORDER)], delay_samples,
                               voltage_limit_V)
    starts = np.arange(delay_samples, history.shape[0] - window, window)
    if starts.size < 4:
        return None
    ends = starts + window
    current, speed = history[:, _CURRENT], history[:, _SPEED]
    charge, angle, impulse = (_running_integral(history[:, column], period_s)
                              for column in (_CURRENT, _SPEED, _TORQUE))
    volt_seconds = np.concatenate([[0.0], np.cumsum(np.nan_to_num(applied))]) * period_s

    def over(integral: np.ndarray) -> np.ndarray:
        return integral[ends] - integral[starts]

    if not load_measured:
        circuit, errors = _least_squares(  # [R, L, gear k_m]
            np.column_stack([over(charge), current[ends] - current[starts], over(angle)]),
            over(volt_seconds))
        return MotorFit((float(circuit[2] / gear_ratio), *(float(v) for v in circuit[:2])),
                        (float(errors[2]), *(float(e) for e in errors[:2])), CIRCUIT_FITTED)
    rotor, rotor_errors = _least_squares(  # [J_m, k_m]
        np.column_stack([speed[ends] - speed[starts], -over(charge)]),
        -over(impulse) - damping_Nms_per_rad * over(angle))
    torque_constant = rotor[1]
    circuit, circuit_errors = _least_squares(  # [R, L]
        np.column_stack([over(charge), current[ends] - current[starts]]),
        over(volt_seconds) - torque_constant * over(angle))
    rotor[0] += lumped_inertia_kgm2
    return MotorFit(tuple(float(v) for v in (*rotor, *circuit)),
                    tuple(float(e) for e in (*rotor_errors, *circuit_errors)))
