"""Design helpers shared by the model-based controllers.

Everything here is computed from the `DrivetrainParameters` a controller believes (read from the
MJCF, possibly scaled for a model-error study) and from the joint law: no plant constant is
repeated in Python.

The design model is written on the rotor joint's side of the actuator gear: motor torque
K i with K = gear k_m, back-emf K w, inertia J = gear^2 J_m, friction b = gear^2 b_m (the
parameters are stored reflected to the motor shaft, see `DrivetrainParameters`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..drivetrain import DrivetrainParameters
from ..errors import DesignError
from ..screw import JointLaw
from .base import DesignContext


@dataclass(frozen=True)
class JointSidePlant:
    """The motor, circuit and spring on the rotor joint's side of the gear (SI units)."""

    inertia_kgm2: float
    damping_Nms_per_rad: float
    torque_constant_Nm_per_A: float
    resistance_ohm: float
    inductance_H: float
    spring_Nm_per_rad: float
    voltage_limit_V: float

    @classmethod
    def from_parameters(cls, plant: DrivetrainParameters) -> JointSidePlant:
        """The design model of ff, ff_current and lqg; refused where its two-mass picture (the
        measured torque is the spring torque the tool feels) does not hold."""
        if not plant.transducer_at_tool:
            raise DesignError(
                "the model-based controllers (ff, ff_current, lqg) are designed from a two-mass "
                "model whose measured torque is the spring torque at the tool, but this "
                "drivetrain's 'spring_torque' sensor measures another tendon than 'spring' (a "
                "transducer away from the tool); use pid or constant, or put the transducer in "
                "the spring")
        gear = plant.gear_ratio
        return cls(inertia_kgm2=plant.rotor_inertia_kgm2 * gear**2,
                   damping_Nms_per_rad=plant.rotor_damping_Nms_per_rad * gear**2,
                   torque_constant_Nm_per_A=plant.torque_constant_Nm_per_A * gear,
                   resistance_ohm=plant.resistance_ohm, inductance_H=plant.inductance_H,
                   spring_Nm_per_rad=plant.spring_stiffness_Nm_per_rad,
                   voltage_limit_V=plant.voltage_limit_V)

    def clamped_tool_model(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of x = [i, theta, w] with the tool held at theta_t = 0, input v."""
        J, b, K = self.inertia_kgm2, self.damping_Nms_per_rad, self.torque_constant_Nm_per_A
        R, L, k_s = self.resistance_ohm, self.inductance_H, self.spring_Nm_per_rad
        A = np.array([[-R / L, 0.0, -K / L],
                      [0.0, 0.0, 1.0],
                      [K / J, -k_s / J, -b / J]])
        B = np.array([[1.0 / L], [0.0], [0.0]])
        return A, B


def zoh(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (Ad, Bd) of dx/dt = A x + B u."""
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = A, B
    phi = scipy.linalg.expm(block * period_s)
    return phi[:n, :n], phi[:n, n:]


@dataclass(frozen=True)
class ReferenceState:
    """What the spring should do now: T_ref (Nm), the motor speed w_r (rad/s), acceleration
    a_r (rad/s^2) and its rate j_r (rad/s^3) that make T_m follow T_ref, and dT_ref/dt."""

    torque_Nm: float
    torque_rate_Nm_s: float
    speed_rad_s: float
    accel_rad_s2: float
    jerk_rad_s3: float


class SmoothedLaw:
    """The controller's own copy of the joint law with its kink at snug smoothed.

    At snug the slope of T jumps (0 -> k on the two-zone law), so the motor's reference speed
    would have to jump. The copy blends the slope with a smoothstep over snug +- `width_rad`:
    T_s = T + dk (2 w (u^3 - u^4 / 2) - max(theta - snug, 0)), u = (theta - snug + w) / (2 w),
    exact for a law that is linear on both sides of snug and equal to T outside the blend.
    The largest deviation, 3 dk w / 16, is at snug itself."""

    def __init__(self, law: JointLaw, width_rad: float):
        self.law = law
        self.snug = float(law.snug_angle_rad)
        self.width = float(width_rad)
        probe = max(self.width, 1e-6)
        self.slope_jump = float(law.slope(self.snug + probe) - law.slope(self.snug - probe))

    def derivatives(self, theta_rad: float) -> tuple[float, float, float, float]:
        """(T Nm, dT/dtheta, d2T/dtheta2, d3T/dtheta3) of the smoothed copy at theta."""
        law = self.law
        torque, slope = float(law.torque(theta_rad)), float(law.slope(theta_rad))
        w = self.width
        if w <= 0.0 or abs(theta_rad - self.snug) >= w:
            return torque, slope, 0.0, 0.0
        dk = self.slope_jump
        u = (theta_rad - self.snug + w) / (2.0 * w)
        past = max(theta_rad - self.snug, 0.0)
        torque += dk * (2.0 * w * (u**3 - 0.5 * u**4) - past)
        slope += dk * ((3.0 * u**2 - 2.0 * u**3) - (1.0 if past > 0.0 else 0.0))
        curvature = dk * 6.0 * u * (1.0 - u) / (2.0 * w)
        third = dk * (6.0 - 12.0 * u) / (4.0 * w * w)
        return torque, slope, curvature, third


def reference(law: SmoothedLaw, spring_Nm_per_rad: float, screw_inertia_kgm2: float,
              tool_angle_rad: float, tool_speed_rad_s: float, tool_accel_rad_s2: float,
              extra_torque_Nm: float = 0.0) -> ReferenceState:
    """The reference for a tool at (theta_t, w_t, a_t), its jerk taken as zero.

    T_ref = T(theta_t) + J_s a_t; the motor follows theta_r = theta_t + T_ref / k_s, hence
    w_r = w_t (1 + T'/k_s), a_r = a_t (1 + T'/k_s) + T'' w_t^2 / k_s and
    j_r = (3 T'' w_t a_t + T''' w_t^3) / k_s."""
    torque, slope, curv, third = law.derivatives(tool_angle_rad)
    w, a, k_s = tool_speed_rad_s, tool_accel_rad_s2, spring_Nm_per_rad
    return ReferenceState(
        torque_Nm=torque + screw_inertia_kgm2 * a + extra_torque_Nm,
        torque_rate_Nm_s=slope * w,
        speed_rad_s=w * (1.0 + slope / k_s),
        accel_rad_s2=a * (1.0 + slope / k_s) + curv * w * w / k_s,
        jerk_rad_s3=(3.0 * curv * w * a + third * w**3) / k_s,
    )


def reference_motor_angle_now(law: SmoothedLaw, context: DesignContext, spring_Nm_per_rad: float,
                              tool_state: np.ndarray, time_s: float) -> float:
    """theta_r = theta_t + T_ref / k_s for a tool estimate [theta_t, w_t, a_t] at `time_s`."""
    torque = (law.derivatives(tool_state[0])[0] + context.screw_inertia_kgm2 * tool_state[2]
              + context.scheduled_torque_Nm(time_s))
    return float(tool_state[0] + torque / spring_Nm_per_rad)


def feedforward_current(plant: JointSidePlant, ref: ReferenceState) -> tuple[float, float]:
    """(i_ff A, di_ff/dt A/s): the current that makes the rotor follow the reference,
    i_ff = (J a_r + b w_r + T_ref) / K, and its rate (J j_r + b a_r + dT_ref/dt) / K."""
    J, b, K = plant.inertia_kgm2, plant.damping_Nms_per_rad, plant.torque_constant_Nm_per_A
    current = (J * ref.accel_rad_s2 + b * ref.speed_rad_s + ref.torque_Nm) / K
    rate = (J * ref.jerk_rad_s3 + b * ref.accel_rad_s2 + ref.torque_rate_Nm_s) / K
    return current, rate


def clamp(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)



class PIDLoop:
    """Discrete PID: proportional, integral (rectangle rule, from the previous samples) and a
    derivative of the first-order-filtered error. Anti-windup is the caller's: `integrate` is
    called only when the output is not saturated in the direction the integral would push."""

    def __init__(self, kp: float, ki: float, kd: float, derivative_filter_hz: float,
                 period_s: float):
        self.kp, self.ki, self.kd, self.period_s = kp, ki, kd, period_s
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * derivative_filter_hz * period_s)
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self._filtered: float | None = None
        self._error = 0.0

    def output(self, error: float) -> float:
        """kp e + integral + kd d(e_filtered)/dt for this sample's error."""
        if self._filtered is None:
            self._filtered = error
        last = self._filtered
        self._filtered += self.alpha * (error - self._filtered)
        self._error = error
        return (self.kp * error + self.integral
                + self.kd * (self._filtered - last) / self.period_s)

    def state(self) -> list[float]:
        """[integral, filtered error] (the filter starts on the first error)."""
        return [self.integral, self._error if self._filtered is None else self._filtered]

    def set_state(self, integral: float, filtered: float) -> None:
        self.integral, self._filtered = float(integral), float(filtered)

    def integrate(self) -> None:
        """Add this sample's error to the integral."""
        self.integral += self.ki * self._error * self.period_s

    def integrate_unless_winding(self, unclamped: float, limit: float, sign: float = 1.0) -> None:
        """Conditional integration: integrate unless |unclamped| >= limit and the error
        (times `sign`, the sign of d output / d integral) would push it further."""
        if abs(unclamped) < limit or sign * self._error * unclamped < 0.0:
            self.integrate()
