"""Steady-state Kalman estimators of the bench and of the tool motion.

The tool is a disturbance the controller cannot measure. It is modelled as theta_t' = w_t,
w_t' = a_t, a_t' = -a_t / tau + white jerk: between the jumps of its profile the tool's
acceleration is constant and, in a tightening, returns to zero after every ramp. With
1/tau = 0 this is a random-walk acceleration, which follows a sustained ramp without bias; a
finite tau (the lqg default, 1 ms) makes the estimate expect the acceleration to end, which cut
the error after snug (where the 650 -> 250 rpm ramp ends) from about 0.38 to 0.30 Nm noise-free
at the price of a small lag while a ramp lasts. It keeps the speed unbiased on the constant-speed
plateaus, unlike the study's filtered-noise model w_t = beta^2/(p+beta)^2 v1, whose speed
estimate is pulled back to zero on every plateau.

`bench_model` adds the motor (current i, angle theta, speed w) and a slowly varying torque
disturbance d on the rotor (friction or inertia error) to that tool model; it is measured
through the current, the motor angle and the spring torque. `tool_model` is the tool alone,
measured through theta - T_m / k_s, for the feedforward controllers.

The gains come from python-control's `dlqe` on the zero-order-hold model with the process noise
discretised exactly (Van Loan). The estimator runs as predict/correct:
x(k|k) = x(k|k-1) + M (y(k) - C x(k|k-1)),  x(k+1|k) = Ad x(k|k) + Bd u(k).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..params import param
from ..sensors import Measurement
from .base import DesignContext
from .design import (
    JointSidePlant,
    ReferenceState,
    SmoothedLaw,
    reference,
    reference_motor_angle_now,
    zoh,
)

BENCH_STATES = ("current_A", "motor_angle_rad", "motor_speed_rad_s", "tool_angle_rad",
                "tool_speed_rad_s", "tool_accel_rad_s2", "disturbance_Nm")
TOOL_STATES = ("tool_angle_rad", "tool_speed_rad_s", "tool_accel_rad_s2")


@dataclass(frozen=True)
class LinearModel:
    """dx/dt = A x + B u + G w (w white, spectral densities `process_psd`), y = C x + v with
    measurement variances `measurement_var`."""

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    C: np.ndarray
    process_psd: np.ndarray
    measurement_var: np.ndarray


def tool_block(n: int, first: int, accel_decay_per_s: float = 0.0) -> np.ndarray:
    """A (n x n) with the tool's chain theta_t' = w_t, w_t' = a_t, a_t' = -a_t / tau at states
    first..first+2 (accel_decay_per_s = 1/tau; 0: a random walk)."""
    A = np.zeros((n, n))
    A[first, first + 1] = 1.0
    A[first + 1, first + 2] = 1.0
    A[first + 2, first + 2] = -accel_decay_per_s
    return A


def bench_model(plant: JointSidePlant, tool_jerk_psd: float, disturbance_psd: float,
                voltage_psd: float, current_var: float, angle_var: float,
                torque_var: float, accel_decay_per_s: float = 0.0) -> LinearModel:
    """The 7-state model of BENCH_STATES, input v (V), outputs [i, theta, T_m].

    Process noise: the tool's jerk, the rate of the torque disturbance and a voltage error on
    the circuit (covering resistance and back-emf errors)."""
    J, b, K = plant.inertia_kgm2, plant.damping_Nms_per_rad, plant.torque_constant_Nm_per_A
    R, L, k_s = plant.resistance_ohm, plant.inductance_H, plant.spring_Nm_per_rad
    A = tool_block(7, 3, accel_decay_per_s)
    A[0, 0], A[0, 2] = -R / L, -K / L
    A[1, 2] = 1.0
    A[2, :] = [K / J, -k_s / J, -b / J, k_s / J, 0.0, 0.0, 1.0 / J]
    B = np.zeros((7, 1))
    B[0, 0] = 1.0 / L
    G = np.zeros((7, 3))
    G[5, 0], G[6, 1], G[0, 2] = 1.0, 1.0, 1.0 / L
    C = np.zeros((3, 7))
    C[0, 0], C[1, 1] = 1.0, 1.0
    C[2, 1], C[2, 3] = k_s, -k_s
    return LinearModel(A, B, G, C, np.array([tool_jerk_psd, disturbance_psd, voltage_psd]),
                       np.array([current_var, angle_var, torque_var]))


def tool_model(tool_jerk_psd: float, tool_angle_var: float) -> LinearModel:
    """The 3-state tool model of TOOL_STATES, no input, measured tool angle theta - T_m/k_s."""
    G = np.array([[0.0], [0.0], [1.0]])
    C = np.array([[1.0, 0.0, 0.0]])
    return LinearModel(tool_block(3, 0), np.zeros((3, 1)), G, C, np.array([tool_jerk_psd]),
                       np.array([tool_angle_var]))


def discrete_process_noise(A: np.ndarray, G: np.ndarray, psd: np.ndarray,
                           period_s: float) -> np.ndarray:
    """Q_d = integral_0^T e^{A s} G W G^T e^{A^T s} ds, by Van Loan's matrix exponential."""
    n = A.shape[0]
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = -A
    block[:n, n:] = G @ np.diag(psd) @ G.T
    block[n:, n:] = A.T
    phi = scipy.linalg.expm(block * period_s)
    Ad = phi[n:, n:].T
    q = Ad @ phi[:n, n:]
    return 0.5 * (q + q.T)


@dataclass(frozen=True)
class EstimatorDesign:
    """Discrete model, filter gain M, the steady-state a-priori covariance P and the
    innovation covariance C P C^T + R."""

    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    gain: np.ndarray
    covariance: np.ndarray
    innovation: np.ndarray


def design_estimator(model: LinearModel, period_s: float) -> EstimatorDesign:
    """The steady-state Kalman filter of `model` sampled every `period_s` (ZOH input)."""
    Ad, Bd = zoh(model.A, model.B, period_s)
    Qd = discrete_process_noise(model.A, model.G, model.process_psd, period_s)
    Rd = np.diag(model.measurement_var)
    n = Ad.shape[0]
    # dlqe solves the predictor Riccati equation: P is the a-priori covariance x(k|k-1).
    import control  # only when designing: importing python-control costs about 1 s

    _, P, _ = control.dlqe(Ad, np.eye(n), model.C, Qd, Rd)
    P = np.asarray(P)
    innovation = model.C @ P @ model.C.T + Rd
    gain = np.linalg.solve(innovation, model.C @ P).T
    return EstimatorDesign(Ad, Bd, model.C, gain, P, innovation)


class KalmanEstimator:
    """The running filter: `start` from a first state, then `correct` and `predict` each sample."""

    def __init__(self, design: EstimatorDesign):
        self.design = design
        self.x = np.zeros(design.Ad.shape[0])

    def start(self, x0: np.ndarray) -> None:
        self.x = np.array(x0, dtype=float)

    def correct(self, y: np.ndarray) -> np.ndarray:
        d = self.design
        self.x = self.x + d.gain @ (y - d.C @ self.x)
        return self.x

    def predict(self, u: float) -> np.ndarray:
        d = self.design
        self.x = d.Ad @ self.x + d.Bd[:, 0] * u
        return self.x


class ToolEstimator:
    """The tool's angle, speed and acceleration from theta - T_m / k_s (a 3-state Kalman filter).

    `update` returns the corrected estimate now and the estimate at the instant the next
    command takes effect (the same without computation delay, the one-step prediction with)."""

    def __init__(self, spring_Nm_per_rad: float, tool_jerk_psd: float, angle_noise_rad: float,
                 torque_noise_Nm: float, period_s: float, delay_samples: int):
        self.spring = spring_Nm_per_rad
        variance = angle_noise_rad**2 + (torque_noise_Nm / spring_Nm_per_rad)**2
        self.filter = KalmanEstimator(design_estimator(tool_model(tool_jerk_psd, variance),
                                                       period_s))
        self.delay_samples = delay_samples
        self.started = False

    def reset(self) -> None:
        self.started = False

    def state(self) -> np.ndarray:
        return self.filter.x.copy()

    def set_state(self, state: np.ndarray) -> None:
        self.filter.start(state)
        self.started = True

    def update(self, motor_angle_rad: float, spring_torque_Nm: float
               ) -> tuple[np.ndarray, np.ndarray]:
        """([theta_t, w_t, a_t] now, the same where the next command acts)."""
        measured = motor_angle_rad - spring_torque_Nm / self.spring
        if not self.started:
            self.filter.start([measured, 0.0, 0.0])
            self.started = True
        now = self.filter.correct(np.array([measured])).copy()
        ahead = self.filter.predict(0.0)
        return now, (ahead.copy() if self.delay_samples else now)


@dataclass(frozen=True)
class ToolReferenceParams:
    """The tool estimator's and the reference's parameters of ff and ff_current."""

    tool_jerk_psd: float = param(1e9, unit="(rad/s^3)^2/Hz", lo=0.0, lo_open=True, hi=1e20,
                                 doc="tool estimator: spectral density of the tool's jerk")
    angle_noise_rad: float = param(1e-5, unit="rad", lo=0.0, lo_open=True, hi=1.0,
                                   doc="tool estimator: assumed motor angle noise (std)")
    torque_noise_Nm: float = param(0.05, unit="Nm", lo=0.0, lo_open=True, hi=100.0,
                                   doc="tool estimator: assumed torque sensor noise (std)")
    kink_smoothing_rad: float = param(1e-2, unit="rad", lo=0.0, hi=1.0,
                                      doc="half width of the smoothed snug kink in the reference")


class EstimatedToolReference:
    """The reference of ff and ff_current: the tool's motion from a ToolEstimator, turned into
    the motor-angle reference at the measurement instant (theta_r, for the feedback) and into
    the reference state where the command will act (one sample later with a delay)."""

    TELEMETRY_KEYS = ("reference_motor_angle_rad", "reference_torque_Nm",
                      "estimated_tool_angle_rad", "estimated_tool_speed_rad_s",
                      "estimated_tool_accel_rad_s2")

    def __init__(self, context: DesignContext, plant: JointSidePlant,
                 params: ToolReferenceParams):
        self.context, self.spring_Nm_per_rad = context, plant.spring_Nm_per_rad
        self.law = SmoothedLaw(context.law, params.kink_smoothing_rad)
        self.tool = ToolEstimator(plant.spring_Nm_per_rad, params.tool_jerk_psd,
                                  params.angle_noise_rad, params.torque_noise_Nm,
                                  context.period_s, context.delay_samples)

    def update(self, m: Measurement) -> tuple[np.ndarray, float, ReferenceState]:
        """(tool estimate now [angle, speed, accel], theta_r now rad, reference where the
        command acts)."""
        ctx, k_s = self.context, self.spring_Nm_per_rad
        now, acting = self.tool.update(m.motor_angle_rad, m.spring_torque_Nm)
        theta_r = reference_motor_angle_now(self.law, ctx, k_s, now, m.time_s)
        acting_time = m.time_s + ctx.delay_samples * ctx.period_s
        ref = reference(self.law, k_s, ctx.screw_inertia_kgm2, acting[0], acting[1], acting[2],
                        ctx.scheduled_torque_Nm(acting_time))
        return now, theta_r, ref

    def telemetry(self, now: np.ndarray, theta_r: float) -> dict[str, float]:
        return dict(reference_motor_angle_rad=theta_r,
                    reference_torque_Nm=(theta_r - now[0]) * self.spring_Nm_per_rad,
                    estimated_tool_angle_rad=now[0], estimated_tool_speed_rad_s=now[1],
                    estimated_tool_accel_rad_s2=now[2])
