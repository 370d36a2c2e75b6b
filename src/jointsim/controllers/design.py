"""Design helpers shared by the model-based controllers.

Everything here is computed from the `DrivetrainParameters` a controller believes (read from the
MJCF, possibly scaled for a model-error study) and from the joint law: no plant constant is
repeated in Python.

The design model is written on the rotor joint's side of the actuator gear: motor torque
K i with K = gear k_m, back-emf K w, inertia J = gear^2 J_m, friction b = gear^2 b_m (the
parameters are stored reflected to the motor shaft, see `DrivetrainParameters`).

The per-sample arithmetic (smoothed law, reference, feedforward, PID) is written once as `jit`
functions on floats and arrays, used by the compiled controller kernels and, through the thin
classes here, by Python callers; the classes hold no second copy of the formulas.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from jointsim.compiled import jit, python_twin
from jointsim.errors import DesignError
from jointsim.joints.laws import (
    LAW_FORM_SIZE,
    JointLaw,
    law_form,
    law_slope,
    law_torque,
    python_law,
)
from jointsim.physics.drivetrain import DrivetrainParameters


@contextmanager
def single_blas_thread(for_design: bool = True) -> Iterator[None]:
    """Hold the BLAS libraries to one thread until the block ends. for_design: load those of
    python-control and scipy first (slycot's and scipy's own OpenBLAS; about 1 s), since the
    limit holds only the libraries loaded when the block begins; False: numpy's and whatever
    else is loaded.

    OpenBLAS rounds differently with one thread and with two (scipy's expm, the Riccati
    solvers), and a badly conditioned design amplifies that: the three_mass chain's jump
    filter came out 1.8e-8 apart (relative) with one and two threads, its traces 1e-13
    apart. The CLI and its workers run one BLAS thread, a Python session the machine's, and
    they share the design cache, so without this a scenario's trace would depend on which
    process designed it first."""
    if for_design:
        import control  # noqa: F401
        import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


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
    def from_parameters(cls, plant: DrivetrainParameters, lumped_only: bool = False
                        ) -> JointSidePlant:
        """The design model of ff, ff_current and lqg; refused where its two-mass picture (the
        measured torque is the spring torque the tool feels) does not hold, unless
        `lumped_only` (a controller designed on the full chain uses only the lumped inertia,
        friction and circuit from here, for its feedforward)."""
        if not plant.transducer_at_tool and not lumped_only:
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
    import scipy.linalg  # at design time only: a run of a cached design needs no scipy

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


SMOOTH_SIZE = 3 + LAW_FORM_SIZE
"""A smoothed law's form: [theta_snug, half width, slope jump, law form...]."""


class SmoothedLaw:
    """The controller's own copy of the joint law with its kink at snug smoothed.

    At snug the slope of T jumps (0 -> k on the two-zone law), so the motor's reference speed
    would have to jump. The copy blends the slope with a smoothstep over snug +- `width_rad`:
    T_s = T + dk (2 w (u^3 - u^4 / 2) - max(theta - snug, 0)), u = (theta - snug + w) / (2 w),
    exact for a law that is linear on both sides of snug and equal to T outside the blend.
    The largest deviation, 3 dk w / 16, is at snug itself. `form` is what compiled code reads."""

    def __init__(self, law: JointLaw, width_rad: float):
        form = law_form(law)
        self.law = law
        self.snug = float(law.snug_angle_rad)
        self.width = float(width_rad)
        probe = max(self.width, 1e-6)
        self.slope_jump = float(law.slope(self.snug + probe) - law.slope(self.snug - probe))
        # A law without a compiled form leaves its slots unused (`python_law`).
        self.form = np.concatenate([[self.snug, self.width, self.slope_jump],
                                    np.zeros(LAW_FORM_SIZE) if form is None else form])
        replacements = python_law(law)
        self._derivatives = (python_twin(smoothed_derivatives, replacements) if replacements
                             else smoothed_derivatives)

    def derivatives(self, theta_rad: float) -> tuple[float, float, float, float]:
        """(T Nm, dT/dtheta, d2T/dtheta2, d3T/dtheta3) of the smoothed copy at theta."""
        return self._derivatives(self.form, float(theta_rad))


@jit(inline=True)
def smoothed_derivatives(smooth: np.ndarray, theta_rad: float
                         ) -> tuple[float, float, float, float]:
    """`SmoothedLaw.derivatives` on its form array."""
    snug, w, dk = smooth[0], smooth[1], smooth[2]
    law = smooth[3:]
    torque, slope = law_torque(law, theta_rad), law_slope(law, theta_rad)
    if w <= 0.0 or abs(theta_rad - snug) >= w:
        return torque, slope, 0.0, 0.0
    u = (theta_rad - snug + w) / (2.0 * w)
    past = max(theta_rad - snug, 0.0)
    # Products, not powers: numba may turn a power into products, Python calls pow(); written
    # as products both round the same, bit for bit.
    u2 = u * u
    u3 = u2 * u
    torque += dk * (2.0 * w * (u3 - 0.5 * u2 * u2) - past)
    slope += dk * ((3.0 * u2 - 2.0 * u3) - (1.0 if past > 0.0 else 0.0))
    curvature = dk * 6.0 * u * (1.0 - u) / (2.0 * w)
    third = dk * (6.0 - 12.0 * u) / (4.0 * w * w)
    return torque, slope, curvature, third


@jit(inline=True)
def reference_values(smooth: np.ndarray, spring_Nm_per_rad: float, screw_inertia_kgm2: float,
                     tool_angle_rad: float, tool_speed_rad_s: float, tool_accel_rad_s2: float,
                     extra_torque_Nm: float) -> tuple[float, float, float, float, float]:
    """`reference` as a tuple (T_ref, dT_ref/dt, w_r, a_r, j_r)."""
    torque, slope, curv, third = smoothed_derivatives(smooth, tool_angle_rad)
    w, a, k_s = tool_speed_rad_s, tool_accel_rad_s2, spring_Nm_per_rad
    return (torque + screw_inertia_kgm2 * a + extra_torque_Nm,
            slope * w,
            w * (1.0 + slope / k_s),
            a * (1.0 + slope / k_s) + curv * w * w / k_s,
            (3.0 * curv * w * a + third * (w * w * w)) / k_s)


def reference(law: SmoothedLaw, spring_Nm_per_rad: float, screw_inertia_kgm2: float,
              tool_angle_rad: float, tool_speed_rad_s: float, tool_accel_rad_s2: float,
              extra_torque_Nm: float = 0.0) -> ReferenceState:
    """The reference for a tool at (theta_t, w_t, a_t), its jerk taken as zero.

    T_ref = T(theta_t) + J_s a_t; the motor follows theta_r = theta_t + T_ref / k_s, hence
    w_r = w_t (1 + T'/k_s), a_r = a_t (1 + T'/k_s) + T'' w_t^2 / k_s and
    j_r = (3 T'' w_t a_t + T''' w_t^3) / k_s."""
    values = reference_values
    if python_law(law.law):
        values = python_twin(reference_values, python_law(law.law))
    return ReferenceState(*values(
        law.form, spring_Nm_per_rad, screw_inertia_kgm2, float(tool_angle_rad),
        float(tool_speed_rad_s), float(tool_accel_rad_s2), float(extra_torque_Nm)))


@jit(inline=True)
def feedforward_current(inertia_kgm2: float, damping_Nms_per_rad: float,
                        torque_constant_Nm_per_A: float, torque_Nm: float,
                        torque_rate_Nm_s: float, speed_rad_s: float, accel_rad_s2: float,
                        jerk_rad_s3: float) -> tuple[float, float]:
    """(i_ff A, di_ff/dt A/s): the current that makes the rotor follow the reference,
    i_ff = (J a_r + b w_r + T_ref) / K, and its rate (J j_r + b a_r + dT_ref/dt) / K."""
    J, b, K = inertia_kgm2, damping_Nms_per_rad, torque_constant_Nm_per_A
    current = (J * accel_rad_s2 + b * speed_rad_s + torque_Nm) / K
    rate = (J * jerk_rad_s3 + b * accel_rad_s2 + torque_rate_Nm_s) / K
    return current, rate


@jit(inline=True)
def clamp(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


PID_GAINS_SIZE, PID_STATE_SIZE = 5, 4
"""PID gains [kp, ki, kd, alpha, period s]; state [integral, filtered error, error, started]."""


def pid_gains(kp: float, ki: float, kd: float, derivative_filter_hz: float,
              period_s: float) -> np.ndarray:
    alpha = 1.0 - math.exp(-2.0 * math.pi * derivative_filter_hz * period_s)
    return np.array([kp, ki, kd, alpha, period_s])


@jit()
def pid_output(gains: np.ndarray, state: np.ndarray, error: float) -> float:
    """kp e + integral + kd d(e_filtered)/dt for this sample's error (the derivative filter
    starts on the first error)."""
    if state[3] == 0.0:
        state[1] = error
        state[3] = 1.0
    last = state[1]
    state[1] += gains[3] * (error - state[1])
    state[2] = error
    return gains[0] * error + state[0] + gains[2] * (state[1] - last) / gains[4]


@jit()
def pid_integrate(gains: np.ndarray, state: np.ndarray) -> None:
    """Add this sample's error to the integral (rectangle rule)."""
    state[0] += gains[1] * state[2] * gains[4]


@jit()
def pid_integrate_unless_winding(gains: np.ndarray, state: np.ndarray, unclamped: float,
                                 limit: float) -> None:
    """Conditional integration: integrate unless |unclamped| >= limit and the error would push
    the output further."""
    if abs(unclamped) < limit or state[2] * unclamped < 0.0:
        pid_integrate(gains, state)


class PIDLoop:
    """Discrete PID: proportional, integral (rectangle rule, from the previous samples) and a
    derivative of the first-order-filtered error, on the `pid_*` functions. Anti-windup is the
    caller's: it integrates only when the output is not saturated in the direction the
    integral would push."""

    def __init__(self, kp: float, ki: float, kd: float, derivative_filter_hz: float,
                 period_s: float):
        self.gains = pid_gains(kp, ki, kd, derivative_filter_hz, period_s)
        self.values = np.zeros(PID_STATE_SIZE)

    @property
    def integral(self) -> float:
        return float(self.values[0])

    def output(self, error: float) -> float:
        return pid_output(self.gains, self.values, float(error))

    def integrate_unless_winding(self, unclamped: float, limit: float) -> None:
        pid_integrate_unless_winding(self.gains, self.values, float(unclamped), float(limit))


def pid_state(state: np.ndarray) -> list[float]:
    """[integral, filtered error] of a PID state (the filter starts on the first error)."""
    return [float(state[0]), float(state[1] if state[3] else state[2])]


def set_pid_state(state: np.ndarray, integral: float, filtered: float) -> None:
    state[:] = (integral, filtered, state[2], 1.0)
