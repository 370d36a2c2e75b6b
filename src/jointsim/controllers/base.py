"""The controller interface: a discrete controller from a Measurement to a voltage command.

A controller never reads MuJoCo state. It is designed from a `DesignContext` (the plant
parameters it believes, the joint law it must emulate, its sample period) and then fed one
Measurement per sample.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from ..drivetrain import DrivetrainParameters
from ..screw import JointLaw
from ..sensors import Measurement


@dataclass(frozen=True)
class DesignContext:
    """What a controller is designed from.

    plant: the parameters the controller believes (possibly wrong on purpose, for model-error
    studies); law and screw_inertia_kgm2: the joint to emulate; period_s: sample period;
    delay_samples: 0 or 1, whether a command takes effect one sample after its measurement."""

    plant: DrivetrainParameters
    law: JointLaw
    screw_inertia_kgm2: float
    period_s: float
    delay_samples: int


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


def tool_angle_from_twist(measurement: Measurement, spring_stiffness_Nm_per_rad: float) -> float:
    """theta_t_hat = theta - T_m / k_s: the tool angle implied by the motor angle and the torque."""
    return measurement.motor_angle_rad - measurement.spring_torque_Nm / spring_stiffness_Nm_per_rad


def reference_motor_angle(law: JointLaw, tool_angle_rad: float,
                          spring_stiffness_Nm_per_rad: float, extra_torque_Nm: float = 0.0
                          ) -> tuple[float, float]:
    """(theta_r rad, T_ref Nm): the motor angle at which the spring gives the joint's torque."""
    torque = float(law.torque(tool_angle_rad)) + extra_torque_Nm
    return tool_angle_rad + torque / spring_stiffness_Nm_per_rad, torque
