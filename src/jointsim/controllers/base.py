"""The controller interface: a discrete controller from a Measurement to a voltage command.

A controller never reads MuJoCo state. It is designed from a `DesignContext` (the plant
parameters it believes, the joint law it must emulate, its sample period) and then fed one
Measurement per sample.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..drivetrain import DrivetrainParameters
from ..screw import JointLaw
from ..sensors import Measurement


@dataclass(frozen=True)
class DesignContext:
    """What a controller is designed from.

    plant: the parameters the controller believes (possibly wrong on purpose, for model-error
    studies); law and screw_inertia_kgm2: the joint to emulate; period_s: sample period;
    delay_samples: 0 or 1, whether a command takes effect one sample after its measurement;
    torque_schedule: an extra reference torque (Nm) as a function of time (s), added to the
    joint's torque (the torque-step check holds the tool still and steps it); None: none."""

    plant: DrivetrainParameters
    law: JointLaw
    screw_inertia_kgm2: float
    period_s: float
    delay_samples: int
    torque_schedule: Callable[[float], float] | None = None

    def scheduled_torque_Nm(self, time_s: float) -> float:
        """The extra reference torque at `time_s` (0 without a schedule)."""
        return 0.0 if self.torque_schedule is None else float(self.torque_schedule(time_s))


class Controller(ABC):
    """Discrete controller. `telemetry_keys` name the internal signals (with units in the name)
    that the simulation records every sample; `reference_motor_angle_rad` is always among them."""

    telemetry_keys: tuple[str, ...] = ("reference_motor_angle_rad",)

    def __init__(self, context: DesignContext):
        self.context = context
        self.telemetry: dict[str, float] = dict.fromkeys(self.telemetry_keys, 0.0)

    @abstractmethod
    def reset(self) -> None:
        """Clear all internal state (integrators, filters, estimates)."""

    @abstractmethod
    def update(self, measurement: Measurement) -> float:
        """The voltage command (V) for this sample."""

    def state_vector(self) -> np.ndarray:
        """The controller's internal state as a flat vector (for the linear closed-loop analysis
        of `controllers.analysis`, which differentiates through `update`)."""
        raise NotImplementedError(f"{type(self).__name__} does not expose its state")

    def set_state_vector(self, state: np.ndarray) -> None:
        """Restore a state taken by `state_vector`."""
        raise NotImplementedError(f"{type(self).__name__} does not expose its state")


def tool_angle_from_twist(measurement: Measurement, spring_stiffness_Nm_per_rad: float) -> float:
    """theta_t_hat = theta - T_m / k_s: the tool angle implied by the motor angle and the torque."""
    return measurement.motor_angle_rad - measurement.spring_torque_Nm / spring_stiffness_Nm_per_rad


def reference_motor_angle(law: JointLaw, tool_angle_rad: float,
                          spring_stiffness_Nm_per_rad: float, extra_torque_Nm: float = 0.0
                          ) -> tuple[float, float]:
    """(theta_r rad, T_ref Nm): the motor angle at which the spring gives the joint's torque."""
    torque = float(law.torque(tool_angle_rad)) + extra_torque_Nm
    return tool_angle_rad + torque / spring_stiffness_Nm_per_rad, torque
