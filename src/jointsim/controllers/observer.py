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
x(k|k) = x(k|k-1) + M (y(k) - C x(k|k-1)),  x(k+1|k) = Ad x(k|k) + Bd u(k), compiled
(`kalman_correct`, `kalman_predict` on the arrays of `kalman_form`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from jointsim.compiled import jit
from jointsim.controllers.base import SCHEDULE_SIZE, DesignContext, scheduled_torque
from jointsim.controllers.chain import ChainModel, bench_layout
from jointsim.controllers.design import (
    SMOOTH_SIZE,
    JointSidePlant,
    SmoothedLaw,
    reference_values,
    smoothed_derivatives,
    zoh,
)
from jointsim.errors import DesignError
from jointsim.params import param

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


def chain_bench_model(chain: ChainModel, tool_jerk_psd: float, disturbance_psd: float,
                      voltage_psd: float, current_var: float, angle_var: float,
                      torque_var: float, accel_decay_per_s: float = 0.0) -> LinearModel:
    """`bench_model` on the full chain: BENCH_STATES, then the other bench joints' angles and
    speeds (`chain.bench_layout` order); outputs [i, theta, T_transducer]. The first seven
    states mean what they mean in the two-mass model, so the lqg kernel reads them alike."""
    A_b, B_b, E_b = chain.with_tool()
    n = chain.joints
    size = 2 * n + 5
    where = [0, 1, 2, *range(7, size)]  # bench layout -> estimator layout
    A = tool_block(size, 3, accel_decay_per_s)
    A[np.ix_(where, where)] = A_b
    A[where, 3], A[where, 4] = E_b[:, 0], E_b[:, 1]
    A[2, 6] = 1.0 / chain.inertia_kgm2[0]
    B = np.zeros((size, 1))
    B[where, 0] = B_b[:, 0]
    G = np.zeros((size, 3))
    G[5, 0], G[6, 1], G[0, 2] = 1.0, 1.0, 1.0 / chain.inductance_H
    positions, _ = bench_layout(n)
    C = np.zeros((3, size))
    C[0, 0], C[1, 1] = 1.0, 1.0
    C[2, [where[k] for k in positions]] = chain.transducer_row_Nm_per_rad[:n]
    C[2, 3] = chain.transducer_row_Nm_per_rad[n]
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
    import scipy.linalg  # at design time only: a run of a cached design needs no scipy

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

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _, P, _ = control.dlqe(Ad, np.eye(n), model.C, Qd, Rd)
        P = np.asarray(P)
    except (ArithmeticError, Warning):
        # slycot doubts (or refuses) some full-chain models, a stiff coupling next to the
        # tool's integrators, as badly scaled; scipy's solver handles them, and the residual
        # says whether it did.
        P = _riccati_by_scipy(Ad, model.C, Qd, Rd)
    innovation = model.C @ P @ model.C.T + Rd
    gain = np.linalg.solve(innovation, model.C @ P).T
    return EstimatorDesign(Ad, Bd, model.C, gain, P, innovation)


def _riccati_by_scipy(Ad: np.ndarray, C: np.ndarray, Qd: np.ndarray, Rd: np.ndarray
                      ) -> np.ndarray:
    """The predictor Riccati equation's P by scipy, refused unless it solves the equation."""
    import scipy.linalg

    P = scipy.linalg.solve_discrete_are(Ad.T, C.T, Qd, Rd)
    innovation = C @ P @ C.T + Rd
    residual = Ad @ (P - P @ C.T @ np.linalg.solve(innovation, C @ P)) @ Ad.T + Qd - P
    if not np.abs(residual).max() <= 1e-6 * np.abs(P).max():
        raise DesignError("the Kalman filter's Riccati equation has no accurate solution for "
                          "this model (check the estimator noise levels)")
    return 0.5 * (P + P.T)


def kalman_form(design: EstimatorDesign) -> np.ndarray:
    """The running filter's matrices as one array for `kalman_correct` / `kalman_predict`:
    [Ad (n x n), Bd (n), C (p x n), gain transposed (p x n)]. The gain keeps its transposed
    (column-major) layout so that its product runs the same BLAS routine as in numpy."""
    return np.concatenate([design.Ad.ravel(), design.Bd[:, 0], design.C.ravel(),
                           design.gain.T.ravel()])


def kalman_form_size(n: int, p: int) -> int:
    return n * n + n + 2 * p * n


@jit(inline=True)
def kalman_correct(form: np.ndarray, n: int, p: int, x: np.ndarray, y: np.ndarray,
                   innovation: np.ndarray) -> np.ndarray:
    """x(k|k) = x(k|k-1) + M (y(k) - C x(k|k-1)), in place; the innovation y(k) - C x(k|k-1)
    goes into the first p elements of `innovation` (working space the caller owns: an array
    made here would cost an allocation every sample), which is returned. Written as loops: for
    these few states a BLAS call costs more than the products (tests/test_compiled.py checks
    the loops against the matrix products)."""
    c_at, m_at = n * n + n, n * n + n + p * n
    for i in range(p):
        value = 0.0
        for j in range(n):
            value += form[c_at + i * n + j] * x[j]
        innovation[i] = y[i] - value
    for j in range(n):
        value = 0.0
        for i in range(p):
            value += form[m_at + i * n + j] * innovation[i]
        x[j] += value
    return innovation


@jit(inline=True)
def kalman_predict(form: np.ndarray, n: int, x: np.ndarray, u: float, predicted: np.ndarray
                   ) -> None:
    """x(k+1|k) = Ad x(k|k) + Bd u(k), in place (loops, as kalman_correct); `predicted`: at
    least n elements of working space."""
    for i in range(n):
        value = 0.0
        for j in range(n):
            value += form[i * n + j] * x[j]
        predicted[i] = value
    for i in range(n):
        x[i] = predicted[i] + form[n * n + i] * u


FALLBACK_STD = (0.05, 1e-5, 0.05)
"""The measurement error (std) an estimator assumes on the current (A), the motor angle (rad) and
the transducer torque (Nm) where neither its parameters nor the bench give one (an exact
sensor, or a bench not known): the default bench's sensors."""


def assumed_variances(context: DesignContext, stds: tuple[float | None, ...]
                      ) -> tuple[float, float, float]:
    """The error variance an estimator assumes on the current (A^2), motor angle (rad^2) and
    transducer torque (Nm^2): the std its parameters give (`stds`, None: not given), else the
    bench's (`DesignContext.sensor_variances`: noise and quantisation), else FALLBACK_STD."""
    bench = context.sensor_variances or (0.0, 0.0, 0.0)
    return tuple(std**2 if std is not None else known if known > 0.0 else fallback**2
                 for std, known, fallback in zip(stds, bench, FALLBACK_STD, strict=True))


def noise_param(unit: str, hi: float, what: str) -> float | None:
    """An estimator's assumed sensor noise (std) as a parameter: by default the bench's."""
    return param(None, unit=unit, lo=0.0, lo_open=True, hi=hi, kind=float,
                 doc=f"assumed {what} noise (std); default: the bench's [sensors] (its std "
                     f"and quantisation step / sqrt(12) combined)")


@dataclass(frozen=True)
class ToolReferenceParams:
    """The tool estimator's and the reference's parameters of ff and ff_current."""

    tool_jerk_psd: float = param(1e9, unit="(rad/s^3)^2/Hz", lo=0.0, lo_open=True, hi=1e20,
                                 doc="tool estimator: spectral density of the tool's jerk")
    angle_noise_rad: float | None = noise_param("rad", 1.0, "motor angle")
    torque_noise_Nm: float | None = noise_param("Nm", 100.0, "torque sensor")
    kink_smoothing_rad: float = param(1e-2, unit="rad", lo=0.0, hi=1.0,
                                      doc="half width of the smoothed snug kink in the reference")


TOOL_REFERENCE_TELEMETRY = ("reference_motor_angle_rad", "reference_torque_Nm",
                            "estimated_tool_angle_rad", "estimated_tool_speed_rad_s",
                            "estimated_tool_accel_rad_s2")
TOOL_FORM_SIZE = kalman_form_size(3, 1)
TOOL_STATE_SIZE = 4
"""The tool estimate [theta_t, w_t, a_t] and a started flag."""
# The block of parameters `tool_reference` reads: [k_s, J_s, period s, delay samples,
# tool filter form, smoothed law form, schedule form].
_FILTER = 4
_SMOOTH = _FILTER + TOOL_FORM_SIZE
_SCHEDULE = _SMOOTH + SMOOTH_SIZE
TOOL_REFERENCE_SIZE = _SCHEDULE + SCHEDULE_SIZE


def tool_reference_block(context: DesignContext, plant: JointSidePlant,
                         params: ToolReferenceParams) -> np.ndarray:
    """The reference of ff and ff_current as a parameter block for `tool_reference`: the tool
    estimator's filter (from theta - T_m / k_s, a 3-state Kalman filter) and the controller's
    smoothed copy of the joint law."""
    k_s = plant.spring_Nm_per_rad
    _, angle, torque = assumed_variances(context, (None, params.angle_noise_rad,
                                                   params.torque_noise_Nm))
    variance = angle + (np.sqrt(torque) / k_s)**2  # the torque's error as a tool angle's
    design = design_estimator(tool_model(params.tool_jerk_psd, variance), context.period_s)
    _, schedule = context.compiled_forms()
    law = SmoothedLaw(context.law, params.kink_smoothing_rad)
    return np.concatenate([[k_s, context.screw_inertia_kgm2, context.period_s,
                            context.delay_samples], kalman_form(design), law.form, schedule])


@jit()
def tool_reference(block: np.ndarray, state: np.ndarray, measurement: np.ndarray,
                   telemetry: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """The reference of ff and ff_current: the tool's motion from the tool estimator, turned into
    the motor-angle reference at the measurement instant (theta_r, for the feedback) and into
    the reference where the command will act (one sample later with a delay).

    Returns (theta_r, T_ref, dT_ref/dt, w_r, a_r, j_r); writes TOOL_REFERENCE_TELEMETRY into the
    first telemetry entries. state: TOOL_STATE_SIZE entries."""
    k_s, screw_inertia, period, delay = block[0], block[1], block[2], block[3]
    filter_form = block[_FILTER:_SMOOTH]
    smooth = block[_SMOOTH:_SCHEDULE]
    schedule = block[_SCHEDULE:TOOL_REFERENCE_SIZE]
    time_s = measurement[0]
    x = state[:3]
    measured = measurement[2] - measurement[4] / k_s
    if state[3] == 0.0:
        x[0], x[1], x[2] = measured, 0.0, 0.0
        state[3] = 1.0
    work = np.empty(3)  # the filter's working space
    kalman_correct(filter_form, 3, 1, x, np.array([measured]), work)
    now = x.copy()
    kalman_predict(filter_form, 3, x, 0.0, work)
    acting = x if delay != 0.0 else now
    torque_now = (smoothed_derivatives(smooth, now[0])[0] + screw_inertia * now[2]
                  + scheduled_torque(schedule, time_s))
    theta_r = now[0] + torque_now / k_s
    acting_time = time_s + delay * period
    ref = reference_values(smooth, k_s, screw_inertia, acting[0], acting[1], acting[2],
                           scheduled_torque(schedule, acting_time))
    telemetry[0], telemetry[1] = theta_r, (theta_r - now[0]) * k_s
    telemetry[2], telemetry[3], telemetry[4] = now[0], now[1], now[2]
    return theta_r, ref[0], ref[1], ref[2], ref[3], ref[4]
