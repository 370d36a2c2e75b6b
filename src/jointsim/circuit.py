"""The motor's armature circuit: L di/dt = v - R i - k_m w, with the voltage clamped to +-v_max."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ArmatureCircuit:
    """A DC motor's armature: resistance (ohm), inductance (H), torque = back-emf constant
    (Nm/A = V s/rad) and the drive's voltage limit (V)."""

    resistance_ohm: float
    inductance_H: float
    torque_constant_Nm_per_A: float
    voltage_limit_V: float

    def clamp(self, voltage_V: float) -> float:
        """The voltage the drive can actually apply (V)."""
        limit = self.voltage_limit_V
        return limit if voltage_V > limit else -limit if voltage_V < -limit else voltage_V

    def current_rate(self, voltage_V: float, current_A: float, speed_rad_s: float) -> float:
        """di/dt (A/s) for the commanded voltage, the current and the motor shaft speed."""
        emf = self.torque_constant_Nm_per_A * speed_rad_s
        drop = self.resistance_ohm * current_A
        return (self.clamp(voltage_V) - drop - emf) / self.inductance_H
