"""`lqg`: LQ tracking-error feedback with integral action, model feedforward, Kalman estimator.

Feedforward (from the estimated tool state, through the controller's smoothed copy of the law):
i_ff = (J a_r + b w_r + T_ref - d_hat) / K and v_ff = R i_ff + K w_r + L di_ff/dt.
If the feedforward were exact, the tracking errors e = [i - i_ff, w - w_r, twist - T_ref/k_s]
would obey the clamped-tool motor model with no reference left in it, so the LQ gain is designed
(python-control `dlqr`, ZOH model at the control period) on e plus z, the integral of the
measured torque error, and the previous feedback voltage u_prev, for the input du (the change of
the feedback voltage per sample), with Bryson weights: each state divided by the error it may
have. v = v_ff + u, u = u_prev + du, du = -K_lq [e; z; u_prev].
The torque error the law sees is clamped (`error_limit_Nm`), so a large reference step is
approached at bounded speed instead of through a saturated overshoot.

Where the two-mass model is not the bench (more masses than rotor and tool, or the transducer in
another tendon than the spring; `chain.BenchChain.two_mass`), the gain and the estimator are
designed on the full chain (`chain_lq_problem`, `observer.chain_bench_model`): every mass, its
tendons' stiffness and damping, the transducer where it is; the feedforward keeps the lumped
inertia and the rotor-to-tool stiffness. One kernel runs both: the other joints are extra states
after the seven of the two-mass estimate. The feedback's zero is the shape the chain takes behind
the accelerating tool (`ChainModel.accelerating_twist_per_rad_s2`: the tendons before a mass carry
its inertia torque), and the integral compares the transducer with what it then reads: the spring
torque plus the inertia torque of the masses between it and the spring (three_mass: the flange's
J_f a, 1.26 Nm through the default slow-down).

The feedforward's tool acceleration has a Kalman filter of its own: the same model with a
much larger tool jerk density (`feedforward_jerk_psd`), fed the same measurements and voltage.
The feedback needs a quiet estimate, since its gains put estimation noise straight into the
voltage. The feedforward can take a noisy one: its noise reaches the spring torque only
through the rotor's inertia, which attenuates it above the rotor-spring resonance (126 Hz on
the default bench). So the motor follows each jump of the tool's acceleration (the corners of
the profile) sooner: noise-free it covers half of the default slow-down in 0.27 ms, the
estimator's own in 0.5 ms. On the default bench (`jointsim evaluate`, worst of
noise seeds and model-error corners, before or after snug) at 10 kHz with the delay the worst
error falls from 0.77 to 0.73 Nm, at 20 kHz from 0.55 to 0.46 Nm (with the disturbance density
of 1e2 it had then; controllers/README.md: lqg's feedforward filter, also for the choice of
its jerk density).

No linear filter tells a jump from noise within a fraction of a millisecond, so a third one,
the tool-jump detector (`controllers/jumps.py`, `jump_*` parameters; `jump_sigma = 0` turns it
off), tests its innovations for a step of the tool's acceleration and, where it finds one,
corrects the estimator and the feedforward's filter for what the step did to them. Both then
know of a jump some 0.5 ms after it happens (10 kHz), where the estimator alone would have
followed half of it after a millisecond. Telemetry `tool_jump_correction_rad_s2` is the
correction applied at each sample.

The estimator is the 7-state Kalman filter of `observer.bench_model`. Its fictitious voltage
process noise (`voltage_psd`) is loop-transfer recovery at the plant input: it brings the LQG's
robustness to input gain errors (J_m, k_m off) back towards the LQ's. With a one-sample delay the
command computed now acts from the next sample on, so the law is applied to the one-step
prediction x(k+1|k), built with the command already in the drive. The estimator is fed the
clamped voltage; the integral stops whenever the voltage or the error the law sees is clamped,
and the feedback's memory u_prev keeps what the clamped output really delivered (anti-windup).
With `constrained_horizon_s` set, a sample whose LQ plan over that horizon would leave the
supply takes the first voltage of the best plan within it instead (`controllers/constrained.py`:
the same cost, the limit as a constraint), so a rotor near its back-emf limit does not brake
longer than it can undo.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cached_property, partial

import numpy as np

from jointsim.compiled import KERNEL_SIGNATURE, jit
from jointsim.controllers.base import (
    SCHEDULE_SIZE,
    ControllerKernel,
    DesignContext,
    KernelController,
    scheduled_torque,
)
from jointsim.controllers.chain import ChainModel, bench_layout
from jointsim.controllers.constrained import constrained_block, planned_voltage
from jointsim.controllers.design import (
    SMOOTH_SIZE,
    JointSidePlant,
    SmoothedLaw,
    clamp,
    feedforward_current,
    reference_values,
    single_blas_thread,
    smoothed_derivatives,
    zoh,
)
from jointsim.controllers.identification import MotorFit, fit_motor
from jointsim.controllers.jumps import (
    jump_block,
    jump_block_size,
    jump_correct,
    jump_memory_size,
    jump_predict,
)
from jointsim.controllers.observer import (
    LinearModel,
    assumed_variances,
    bench_model,
    chain_bench_model,
    design_estimator,
    kalman_correct,
    kalman_form,
    kalman_predict,
    noise_param,
)
from jointsim.joints.laws import law_torque
from jointsim.params import param


def after_fit_param(replaced: str, unit: str, hi: float, note: str = "") -> float | None:
    """A density that replaces `replaced` once the motor fit has measured the motor."""
    return param(None, unit=unit, lo=0.0, lo_open=True, hi=hi, kind=float,
                 doc=f"{replaced} once the motor fit has measured the motor (None: "
                     f"unchanged){note}")


HAND_TUNED = {"weight_torque_Nm": 0.1, "weight_integral_Nms": 3e-3, "weight_voltage_step_V": 100.0,
              "tool_jerk_psd": 3e9, "tool_accel_decay_per_s": 1000.0,
              "feedforward_jerk_psd": 2e11, "disturbance_psd": 1e4, "voltage_psd": 100.0,
              "kink_smoothing_rad": 1e-2, "jump_sigma": 5.0, "jump_precision_rad_s2": 700.0}
"""lqg's searched defaults until 2026-12-24 (scripts/tune_controllers.py and scans of the
evaluation matrix), before they came from `jointsim design`; preview keeps them, and so do the
scenarios whose settings were chosen with them."""


@dataclass(frozen=True)
class LQGParams:
    """The `[controller.lqg]` section: LQ weights as tolerated errors, estimator noise levels.

    The searched defaults (the LQ torque, integral and voltage-step weights, the estimator's
    and the feedforward filter's tool models, the disturbance and voltage densities, the kink
    smoothing, the tool-jump detector's threshold and precision) are `jointsim design
    models/test_joint.xml --rate 20k,10k --delay 1,0 --profiles scenario --seeds 20 --corners
    4 --evaluations 80 --statistic tail --objective r1` (2026-12-24, to 3 significant digits):
    one set of weights for the evaluation matrix's four timings (controllers/README.md: the
    default weights). The rest is physical: the bench's sensor noise, a 5 Nm error clamp, the
    tool-jump detector's floor, window and first fraction (controllers/README.md: lqg's
    tool-jump detector)."""

    weight_current_A: float = param(10.0, unit="A", lo=0.0, lo_open=True, hi=1e6,
                                    doc="LQ: tolerated current tracking error")
    weight_speed_rad_s: float = param(1.0, unit="rad/s", lo=0.0, lo_open=True, hi=1e6,
                                      doc="LQ: tolerated motor speed tracking error")
    weight_torque_Nm: float = param(0.139, unit="Nm", lo=0.0, lo_open=True, hi=1e6,
                                    doc="LQ: tolerated spring torque error (twist x k_s)")
    weight_integral_Nms: float = param(2.59e-3, unit="Nm s", lo=0.0, lo_open=True, hi=1e6,
                                       doc="LQ: tolerated integral of the torque error")
    weight_voltage_V: float = param(100.0, unit="V", lo=0.0, lo_open=True, hi=1e6,
                                    doc="LQ: tolerated feedback voltage")
    weight_voltage_step_V: float = param(184.0, unit="V", lo=0.0, lo_open=True, hi=1e6,
                                         doc="LQ: tolerated change of the feedback voltage "
                                             "from one sample to the next")
    tool_jerk_psd: float = param(2.18e9, unit="(rad/s^3)^2/Hz", lo=0.0, lo_open=True, hi=1e20,
                                 doc="estimator: spectral density of the tool's jerk")
    tool_accel_decay_per_s: float = param(1070.0, unit="1/s", lo=0.0, hi=1e6,
                                          doc="estimator: 1/tau of the tool acceleration's "
                                              "return to zero (0: random walk)")
    feedforward_jerk_psd: float = param(3.64e11, unit="(rad/s^3)^2/Hz", lo=0.0, hi=1e20,
                                        doc="the feedforward's tool filter: the tool's jerk "
                                            "density of a second, faster Kalman filter whose "
                                            "tool acceleration the feedforward uses (0: the "
                                            "estimator's own)")
    feedforward_accel_decay_per_s: float | None = param(
        None, unit="1/s", lo=0.0, hi=1e6, kind=float,
        doc="the feedforward's tool filter: 1/tau of the tool acceleration's return to zero "
            "(0: random walk; default: the estimator's tool_accel_decay_per_s)")
    disturbance_psd: float = param(1.19e4, unit="(Nm/s)^2/Hz", lo=0.0, lo_open=True, hi=1e20,
                                   doc="estimator: spectral density of the torque disturbance rate")
    voltage_psd: float = param(88.6, unit="V^2/Hz", lo=0.0, lo_open=True, hi=1e10,
                               doc="estimator: spectral density of the circuit's voltage error")
    current_noise_A: float | None = noise_param("A", 100.0, "current sensor")
    angle_noise_rad: float | None = noise_param("rad", 1.0, "motor angle sensor")
    torque_noise_Nm: float | None = noise_param("Nm", 100.0, "torque sensor")
    error_limit_Nm: float = param(5.0, unit="Nm", lo=0.0, lo_open=True, hi=1e4,
                                  doc="the torque error the LQ law sees is clamped to this: a "
                                      "large step is approached at bounded speed, not by a "
                                      "saturated overshoot")
    kink_smoothing_rad: float = param(7.37e-3, unit="rad", lo=0.0, hi=1.0,
                                      doc="half width of the smoothed snug kink in the reference")
    jump_sigma: float = param(3.38, unit="standard deviations", lo=0.0, hi=100.0,
                              doc="the tool-jump detector's threshold (controllers/jumps.py): "
                                  "a jump of the tool's acceleration is declared, and the "
                                  "estimates corrected for it, when its likelihood ratio on the "
                                  "estimator's innovations passes this (0: no detector)")
    jump_min_rad_s2: float = param(1000.0, unit="rad/s^2", lo=0.0, hi=1e9,
                                   doc="the tool-jump detector: smaller jumps are left to the "
                                       "linear estimator")
    jump_window_s: float = param(2e-3, unit="s", lo=0.0, lo_open=True, hi=0.1,
                                 doc="the tool-jump detector: how far back it looks for the "
                                     "jump's instant")
    jump_precision_rad_s2: float = param(869.0, unit="rad/s^2", lo=0.0, lo_open=True,
                                         hi=1e9, doc="the tool-jump detector tests a jump only "
                                                     "on enough innovations to size it to this "
                                                     "(one standard deviation)")
    jump_first_fraction: float = param(0.5, lo=0.0, lo_open=True, hi=1.0,
                                       doc="the tool-jump detector: the share of a jump's "
                                           "first estimate applied when it is found (the "
                                           "rest comes as it is refined on the next samples)")
    constrained_horizon_s: float = param(0.0, unit="s", lo=0.0, hi=0.01,
                                         doc="plan the LQ law's voltages this far ahead with "
                                             "the supply's limit as a constraint, wherever "
                                             "the plain law's plan would leave it "
                                             "(controllers/constrained.py; 0: clamp the "
                                             "plain law's voltage)")
    jump_filter_jerk_psd: float = param(1e6, unit="(rad/s^3)^2/Hz", lo=0.0, lo_open=True,
                                        hi=1e20, doc="the tool-jump detector's filter: the "
                                                     "tool's jerk density")
    jump_filter_disturbance_psd: float = param(1e2, unit="(Nm/s)^2/Hz", lo=0.0, lo_open=True,
                                               hi=1e20, doc="the tool-jump detector's filter: "
                                                            "the torque disturbance's")
    jump_filter_voltage_psd: float = param(1.0, unit="V^2/Hz", lo=0.0, lo_open=True, hi=1e10,
                                           doc="the tool-jump detector's filter: the "
                                               "circuit's voltage error's")
    anticipation_bias_Nm: float = param(0.0, unit="Nm", lo=0.0, hi=100.0,
                                        doc="while the tool turns at a steady speed, track "
                                            "this much below the law, since the next jump of "
                                            "a turning tool is a braking one, which drives the "
                                            "error up (0: off; controllers/README.md: lqg's "
                                            "braking anticipation)")
    anticipation_speed_bias_Nms_per_rad: float = param(
        0.0, unit="Nm s/rad", lo=0.0, hi=10.0,
        doc="braking anticipation: the offset grows by this much per rad/s of the estimated "
            "tool speed, since a faster tool's slow-down is usually the harder braking (0: "
            "the same offset at every speed)")
    anticipation_hold_s: float = param(1e-3, unit="s", lo=0.0, hi=1.0,
                                       doc="braking anticipation: how long the tool's phase "
                                           "(steady or not) must last before the bias moves")
    anticipation_ramp_s: float = param(1e-3, unit="s", lo=0.0, lo_open=True, hi=1.0,
                                       doc="braking anticipation: the bias moves between 0 "
                                           "and its size in this time")
    anticipation_speed_rad_s: float = param(5.0, unit="rad/s", lo=0.0, hi=1e4,
                                            doc="braking anticipation: slower than this the "
                                                "tool stands (no bias)")
    anticipation_accel_rad_s2: float = param(2000.0, unit="rad/s^2", lo=0.0, lo_open=True,
                                             hi=1e9, doc="braking anticipation: an estimated "
                                                         "tool acceleration beyond this is "
                                                         "not a steady speed (no bias)")
    identify_s: float = param(0.05, unit="s", lo=0.0, hi=1e3,
                              doc="fit the motor's J_m, k_m, R and L (k_m, R and L where "
                                  "the transducer's torque is not the rotor's whole load) to "
                                  "the samples of the run's first identify_s seconds and "
                                  "redesign on them once (controllers/identification.py; 0: "
                                  "keep the believed model)")
    identify_window_s: float = param(5e-4, unit="s", lo=0.0, lo_open=True, hi=1.0,
                                     doc="the motor fit's integration window")
    identify_tolerance: float = param(0.03, lo=0.0, lo_open=True, hi=1.0,
                                      doc="the motor fit is used only if each parameter's "
                                          "relative standard error is below this")
    identify_deadband: float = param(0.03, lo=0.0, hi=1.0,
                                     doc="the motor fit redesigns only where a parameter is "
                                         "off the believed one by more than this (relative)")
    fitted_voltage_psd: float | None = after_fit_param(
        "voltage_psd", "V^2/Hz", 1e10, "; any fitted_* set makes the fit redesign even within "
                                       "identify_deadband")
    fitted_disturbance_psd: float | None = after_fit_param("disturbance_psd", "(Nm/s)^2/Hz",
                                                           1e20)
    fitted_jump_filter_voltage_psd: float | None = after_fit_param("jump_filter_voltage_psd",
                                                                   "V^2/Hz", 1e10)
    fitted_jump_filter_disturbance_psd: float | None = after_fit_param(
        "jump_filter_disturbance_psd", "(Nm/s)^2/Hz", 1e20)

    def after_fit(self) -> LQGParams | None:
        """These parameters with the fitted_* densities in place of the model-error densities
        they stand for; None where no fitted_* is set."""
        changes = {name: value for name in FIT_QUIETENED
                   if (value := getattr(self, f"fitted_{name}")) is not None}
        return replace(self, **changes) if changes else None


FIT_QUIETENED = ("voltage_psd", "disturbance_psd", "jump_filter_voltage_psd",
                 "jump_filter_disturbance_psd")
"""The estimators' densities that stand for the motor's model error (a voltage error on the
circuit, a torque disturbance on the rotor): once the motor fit has measured J_m, k_m, R and L,
that error is the fit's, and quieter filters (`LQGParams.fitted_*`) see the chain's torque
sooner. Before the fit they would not survive a +-10 % model error (controllers/README.md:
filters of the fitted motor)."""


@dataclass(frozen=True)
class LQProblem:
    """The discrete LQ problem of the feedback: x(k+1) = A x(k) + B du(k), cost
    sum x'Qx + du'R du; `torque_row` gives the spring torque error (Nm) the torque weight
    penalises, `order` the kernel's order of the gain."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    torque_row: np.ndarray
    order: tuple[int, ...]

    def solve(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, P): the gain and the Riccati solution, by python-control's `dlqr`, or by
        scipy's solver where slycot doubts its own (badly scaled full-chain models); solved
        once per problem (the gain, the preview gains and the voltage-limited plan share it)."""
        return self._solution

    @cached_property
    def _solution(self) -> tuple[np.ndarray, np.ndarray]:
        import control  # only when designing: importing python-control costs about 1 s

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                K, P, _ = control.dlqr(self.A, self.B, self.Q, self.R)
            return np.asarray(K), np.asarray(P)
        except (ArithmeticError, Warning):
            import scipy.linalg

            P = scipy.linalg.solve_discrete_are(self.A, self.B, self.Q, self.R)
            B = self.B
            return np.linalg.solve(self.R + B.T @ P @ B, B.T @ P @ self.A), P

    def gain(self) -> np.ndarray:
        """The LQ gain in the kernel's order."""
        return self.solve()[0][0][list(self.order)]


def lq_problem(plant: JointSidePlant, params: LQGParams, period_s: float) -> LQProblem:
    """The LQ problem on [e_i, e_w, e_twist, z, u_prev] (z' = k_s e_twist, the torque
    integral; u_prev the previous feedback voltage) for the input du = u - u_prev.

    Weighting the feedback voltage u_prev and its change du per sample separately keeps the
    law's bandwidth where the tracking needs it and rolls it off towards the sampling rate,
    where it would only turn torque-sensor noise into voltage noise (and saturation)."""
    A3, B3 = plant.clamped_tool_model()
    # Reorder [i, theta, w] -> [i, w, twist] and append z.
    order = [0, 2, 1]
    A = np.zeros((4, 4))
    A[:3, :3] = A3[np.ix_(order, order)]
    A[3, 2] = plant.spring_Nm_per_rad
    B = np.vstack([B3[order], [[0.0]]])
    Ad, Bd = zoh(A, B, period_s)
    Aa = np.block([[Ad, Bd], [np.zeros((1, 4)), np.ones((1, 1))]])
    Ba = np.vstack([Bd, [[1.0]]])
    p = params
    k_s = plant.spring_Nm_per_rad
    Q = np.diag([1.0 / p.weight_current_A**2, 1.0 / p.weight_speed_rad_s**2,
                 (k_s / p.weight_torque_Nm)**2, 1.0 / p.weight_integral_Nms**2,
                 1.0 / p.weight_voltage_V**2])
    R = np.array([[1.0 / p.weight_voltage_step_V**2]])
    return LQProblem(Aa, Ba, Q, R, np.array([0.0, 0.0, k_s, 0.0, 0.0]), tuple(range(5)))


def lq_gain(plant: JointSidePlant, params: LQGParams, period_s: float) -> np.ndarray:
    """The discrete LQ gain of `lq_problem`."""
    return lq_problem(plant, params, period_s).gain()


def chain_lq_problem(chain: ChainModel, params: LQGParams, period_s: float) -> LQProblem:
    """`lq_problem` on the full chain; the kernel's order is [e_i, e_w, e_twist, z, u_prev, the
    other joints' angle offsets..., their speed offsets...].

    The error coordinates are the current, the rotor's speed and twist (to the tool) and, for
    every other bench joint, how far its angle and speed are from the static shape the rotor's
    twist implies (zero in quasi-static tracking); the weights are `lq_problem`'s, the torque
    weight on the spring torque the tool feels and z the integral of what the transducer
    reads. On a two-mass bench this is `lq_problem`."""
    n = chain.joints
    others = n - 1
    A_b, B_b = chain.held_tool()
    twist = chain.static_twist_per_Nm()
    shape = twist[1:] / twist[0]
    positions, speeds = bench_layout(n)
    size = 2 * n + 1
    T = np.zeros((size, size))
    T[0, 0], T[1, speeds[0]], T[2, positions[0]] = 1.0, 1.0, 1.0
    for j in range(others):
        T[3 + j, positions[1 + j]], T[3 + j, positions[0]] = 1.0, -shape[j]
        T[3 + others + j, speeds[1 + j]], T[3 + others + j, speeds[0]] = 1.0, -shape[j]
    T_inv = np.linalg.inv(T)
    spring, transducer = np.zeros(size), np.zeros(size)
    spring[positions] = chain.spring_row_Nm_per_rad[:n]
    transducer[positions] = chain.transducer_row_Nm_per_rad[:n]
    A = np.zeros((size + 1, size + 1))
    A[:size, :size] = T @ A_b @ T_inv
    A[size, :size] = transducer @ T_inv  # z' = the torque the transducer reads
    B = np.vstack([T @ B_b, [[0.0]]])
    Ad, Bd = zoh(A, B, period_s)
    m = size + 2
    Aa = np.block([[Ad, Bd], [np.zeros((1, size + 1)), np.ones((1, 1))]])
    Ba = np.vstack([Bd, [[1.0]]])
    p = params
    rows = np.zeros((5, m))
    rows[0, 0] = 1.0 / p.weight_current_A
    rows[1, 1] = 1.0 / p.weight_speed_rad_s
    rows[2, :size] = (spring @ T_inv) / p.weight_torque_Nm
    rows[3, size] = 1.0 / p.weight_integral_Nms
    rows[4, size + 1] = 1.0 / p.weight_voltage_V
    R = np.array([[1.0 / p.weight_voltage_step_V**2]])
    torque_row = np.zeros(m)
    torque_row[:size] = spring @ T_inv
    return LQProblem(Aa, Ba, rows.T @ rows, R, torque_row,
                     (0, 1, 2, size, size + 1, *range(3, size)))


def preview_gains(problem: LQProblem, weight_torque_Nm: float, steps: int) -> np.ndarray:
    """The LQ tracking gains on the previewed torque deviation delta(k+1+j), j < steps.

    With delta = T_law - T_smooth (the true law's torque minus the smoothed copy's at the
    predicted tool angle), the torque error the cost weighs is torque_row x - delta. The
    optimal input is then du = -K x + (R + B'PB)^-1 B' sum_j (A - BK)'^j c delta(k+1+j) with
    c = torque_row' / weight^2 (the discrete LQ tracker with a known reference); its
    terms decay with the closed loop, so a horizon of a few closed-loop time constants holds
    all of it. lqg is this with no steps."""
    K, P = problem.solve()
    closed = problem.A - problem.B @ K
    B = problem.B
    scale = np.linalg.solve(problem.R + B.T @ P @ B, B.T)[0]
    carried = problem.torque_row / weight_torque_Nm**2
    gains = np.zeros(steps)
    for j in range(steps):
        gains[j] = scale @ carried
        carried = closed.T @ carried
    return gains


# Kernel parameters: [k_0 (the rotor-to-tool stiffness: k_s on a two-mass bench), J_s,
# period s, delay samples, J, b, K, R, L, v_max, error limit Nm, n_x (estimator states),
# n_o (bench joints other than the rotor), 1 if the feedforward has its own filter else 0,
# the transducer's inertia kg m^2 (`ChainModel.transducer_inertia_kgm2`; 0 on a two-mass bench),
# LQ gain (5 + 2 n_o), Kalman filter form (n_x states, 3 outputs), the feedforward's filter
# form (the same size), smoothed law form, schedule form, the other joints' static shape (n_o),
# their rest offsets (n_o), the accelerating shape (1 + n_o, rotor first;
# `ChainModel.accelerating_twist_per_rad_s2`; [0] on a two-mass bench), the jump detector's
# block (`jumps.jump_block`; [0]: none), the preview block (`previewed`; [0]: none), the
# voltage-limited law's block (`constrained.constrained_block`; [0]: none), the braking
# anticipation's block (`anticipation_bias`, the last ANTICIPATION_SIZE)];
# state: [estimate (n_x), torque integral, feedback voltage, command in the drive, started,
# the feedforward filter's estimate (n_x), the jump detector's memory, the braking
# anticipation's memory (the last ANTICIPATION_MEMORY)].
_STATES, _OTHERS, _SEPARATE, _TRANSDUCER_INERTIA, _GAIN = 11, 12, 13, 14, 15
ANTICIPATION_SIZE, ANTICIPATION_MEMORY = 6, 3
TOOL_ACCEL = 5  # BENCH_STATES' tool acceleration


@jit()
def _layout(n_x: int, n_o: int) -> tuple[int, int, int, int, int, int, int]:
    """(filter, feedforward filter, smoothed law, schedule, shape, offsets, end) offsets in the
    kernel parameters (the accelerating shape is the last 1 + n_o before end)."""
    filter_at = _GAIN + 5 + 2 * n_o
    feedforward_at = filter_at + n_x * n_x + n_x + 6 * n_x  # kalman_form_size(n_x, 3)
    smooth_at = feedforward_at + (feedforward_at - filter_at)
    schedule_at = smooth_at + SMOOTH_SIZE
    shape_at = schedule_at + SCHEDULE_SIZE
    return (filter_at, feedforward_at, smooth_at, schedule_at, shape_at, shape_at + n_o,
            shape_at + 3 * n_o + 1)


@jit()
def previewed(block: np.ndarray, smooth: np.ndarray, tool_angle_rad: float,
              tool_speed_rad_s: float, tool_accel_rad_s2: float) -> float:
    """The preview's voltage change: sum_j gain_j delta(k+1+j), delta = T_law - T_smooth at the
    tool angle the estimator's tool model predicts (block: [steps, the tool model's transition
    over one period (3 x 3), gains (steps)]; `preview_gains`). Causal: it extrapolates the
    estimated motion, it never reads the tool's profile."""
    steps = int(block[0])
    phi = block[1:10]
    gains = block[10:10 + steps]
    law = smooth[3:]
    angle, speed, accel = tool_angle_rad, tool_speed_rad_s, tool_accel_rad_s2
    total = 0.0
    for j in range(steps):
        angle, speed, accel = (phi[0] * angle + phi[1] * speed + phi[2] * accel,
                               phi[3] * angle + phi[4] * speed + phi[5] * accel,
                               phi[6] * angle + phi[7] * speed + phi[8] * accel)
        total += gains[j] * (law_torque(law, angle) - smoothed_derivatives(smooth, angle)[0])
    return total


@jit(inline=True)
def _predict(filter_form: np.ndarray, feedforward_form: np.ndarray, jump_params: np.ndarray,
             separate: bool, jumps: bool, n_x: int, x: np.ndarray, x_ff: np.ndarray,
             detector: np.ndarray, u: float, work: np.ndarray) -> None:
    """Every filter's one-step prediction with the voltage u (V) in the drive: the estimator,
    the feedforward's filter where it has its own (`separate`) and the jump detector's."""
    kalman_predict(filter_form, n_x, x, u, work)
    if separate:
        kalman_predict(feedforward_form, n_x, x_ff, u, work)
    if jumps:
        jump_predict(jump_params, n_x, detector, u, work)


@jit(inline=True)
def anticipation_bias(block: np.ndarray, memory: np.ndarray, speed_rad_s: float,
                      accel_rad_s2: float, period_s: float) -> float:
    """The braking anticipation's reference offset (Nm) this sample, from the estimated tool
    speed and acceleration: -(size + per speed x |speed|) while the tool turns at a steady
    speed, 0 while it stands, brakes or speeds up; it moves towards that target at the target's
    size per ramp once the phase (steady or not) has held for hold seconds (so the offset does
    not follow noise, and it does not move while a jump's error is at its peak). block: [size
    Nm, speed threshold rad/s, acceleration threshold rad/s^2, hold s, ramp s, per speed
    Nm/(rad/s)]; memory: [the offset, the phase (-1 steady, 0 not), how long it has held
    (s)]."""
    size, speed_min, accel_min, hold_s, ramp_s = block[0], block[1], block[2], block[3], block[4]
    per_speed = block[5]
    if size == 0.0 and per_speed == 0.0:
        return 0.0
    steady = abs(speed_rad_s) >= speed_min and abs(accel_rad_s2) <= accel_min
    phase = -1.0 if steady else 0.0
    if phase != memory[1]:
        memory[1], memory[2] = phase, 0.0
    memory[2] += period_s
    if memory[2] >= hold_s:
        full = size + per_speed * abs(speed_rad_s)
        target = -full if steady else 0.0
        step = full / ramp_s * period_s
        memory[0] += min(max(target - memory[0], -step), step)
    return memory[0]


@jit(KERNEL_SIGNATURE)
def lqg_update(params: np.ndarray, state: np.ndarray, measurement: np.ndarray,
               telemetry: np.ndarray) -> float:
    """The lqg kernel, for any number of bench joints; telemetry = LQGController.telemetry_keys.

    The estimate's first seven states are BENCH_STATES; the other joints' angles and speeds
    follow (`observer.chain_bench_model`). Their feedback acts on how far they are from the
    static shape the rotor's twist implies, so the clamp on the twist error clamps them too."""
    k_s, screw_inertia, period, delay = params[0], params[1], params[2], params[3]
    J, b, K, R, L, limit = params[4], params[5], params[6], params[7], params[8], params[9]
    n_x, n_o = int(params[_STATES]), int(params[_OTHERS])
    filter_at, feedforward_at, smooth_at, schedule_at, shape_at, offsets_at, end = \
        _layout(n_x, n_o)
    gain = params[_GAIN:filter_at]
    filter_form = params[filter_at:feedforward_at]
    feedforward_form = params[feedforward_at:smooth_at]
    separate = params[_SEPARATE] != 0.0
    smooth = params[smooth_at:schedule_at]
    schedule = params[schedule_at:shape_at]
    shape, offsets = params[shape_at:offsets_at], params[offsets_at:offsets_at + n_o]
    accelerating = params[offsets_at + n_o:end]
    integral, held, started = n_x, n_x + 2, n_x + 3
    preview_at = end + jump_block_size(params[end], n_x)
    jumps, jump_params = params[end] > 0.0, params[end:preview_at]
    constrained_at = preview_at + (int(params[preview_at]) + 10 if params[preview_at] > 0.0
                                   else 1)
    detector = state[2 * n_x + 4:]  # the jump detector's memory
    time_s, current, angle, torque = measurement[0], measurement[1], measurement[2], measurement[4]
    x = state[:n_x]
    x_ff = state[n_x + 4:2 * n_x + 4]  # the feedforward filter's estimate
    if state[started] == 0.0:
        x[:] = 0.0
        x[0], x[1], x[3] = current, angle, angle - torque / k_s
        for j in range(n_o):  # the other joints at rest where the measured torque puts them
            x[7 + j] = angle - torque * offsets[j]
        # The drive holds the voltage that keeps the preloaded rest current until the first
        # command lands.
        state[held] = R * current
        state[started] = 1.0
        x_ff[:] = x
        if jumps:
            detector[:n_x] = x
    y = np.array([current, angle, torque])
    work = np.empty(n_x)  # the filters' working space
    kalman_correct(filter_form, n_x, 3, x, y, work)
    if separate:
        kalman_correct(feedforward_form, n_x, 3, x_ff, y, work)
    jump = 0.0
    if jumps:
        jump = jump_correct(jump_params, n_x, detector, y, x, x_ff, work)
    tool_angle, tool_speed, tool_accel, disturbance = x[3], x[4], x[5], x[6]  # at this instant
    feedforward_accel_now = x_ff[5] if separate else tool_accel
    torque_now = (smoothed_derivatives(smooth, tool_angle)[0] + screw_inertia * tool_accel
                  + scheduled_torque(schedule, time_s))
    acting_time = time_s
    if delay != 0.0:
        _predict(filter_form, feedforward_form, jump_params, separate, jumps, n_x, x, x_ff,
                 detector, state[held], work)
        acting_time += period
    ahead = x  # where the command acts; x changes again only after its last use
    accel_ff = x_ff[5] if separate else ahead[5]
    # A turning tool brakes next, and a braking jump drives the error up: track below the law.
    bias = anticipation_bias(params[-ANTICIPATION_SIZE:], state[-ANTICIPATION_MEMORY:],
                             tool_speed, tool_accel, period)
    torque_now += bias
    torque_r, rate_r, speed_r, accel_r, jerk_r = reference_values(
        smooth, k_s, screw_inertia, ahead[3], ahead[4], accel_ff,
        scheduled_torque(schedule, acting_time) + bias)
    i_ff, di_ff = feedforward_current(J, b, K, torque_r, rate_r, speed_r, accel_r, jerk_r)
    i_ff -= ahead[6] / K
    v_ff = R * i_ff + K * speed_r + L * di_ff
    twist_error = ahead[1] - ahead[3] - torque_r / k_s - accelerating[0] * accel_ff
    twist_limit = params[10] / k_s
    errors = np.array([ahead[0] - i_ff, ahead[2] - speed_r, clamp(twist_error, twist_limit),
                       state[integral]])
    feedback = (1.0 - gain[4]) * state[integral + 1] - gain[:4] @ errors
    law_state = np.empty(gain.size)  # the LQ state in the gain's order
    law_state[:4], law_state[4] = errors, state[integral + 1]
    for j in range(n_o):
        angle_off = ((ahead[7 + j] - ahead[3]) - shape[j] * (ahead[1] - ahead[3])
                     - (accelerating[1 + j] - shape[j] * accelerating[0]) * accel_ff)
        speed_off = (ahead[7 + n_o + j] - ahead[4]) - shape[j] * (ahead[2] - ahead[4])
        feedback -= gain[5 + j] * angle_off + gain[5 + n_o + j] * speed_off
        law_state[5 + j], law_state[5 + n_o + j] = angle_off, speed_off
    preview = 0.0
    if params[preview_at] > 0.0:
        preview = previewed(params[preview_at:], smooth, ahead[3], ahead[4], ahead[5])
        feedback += preview
    if params[constrained_at] > 0.0:
        base = v_ff + preview
        planned = planned_voltage(params[constrained_at:], law_state, -limit - base,
                                  limit - base)
        if not np.isnan(planned):
            feedback = preview + planned
    unclamped = v_ff + feedback
    command = clamp(unclamped, limit)
    # What the feedback really delivered (anti-windup of its own memory).
    state[integral + 1] = command - v_ff
    # The transducer also reads the torque that accelerates the masses between it and the spring.
    torque_error = torque - (torque_now + params[_TRANSDUCER_INERTIA] * tool_accel)
    # Integrate only while neither the voltage nor the error the law sees is clamped.
    if abs(unclamped) < limit and abs(twist_error) < twist_limit:
        state[integral] += torque_error * period
    if delay != 0.0:
        state[held] = command
    else:
        _predict(filter_form, feedforward_form, jump_params, separate, jumps, n_x, x, x_ff,
                 detector, command, work)
    # Telemetry at the measurement instant, so that it lines up with the trace.
    telemetry[0], telemetry[1] = tool_angle + torque_now / k_s, torque_now
    telemetry[2], telemetry[3] = tool_angle, tool_speed
    telemetry[4], telemetry[5] = tool_accel, disturbance
    telemetry[6], telemetry[7] = v_ff, state[integral]
    telemetry[8], telemetry[9] = feedforward_accel_now, jump
    return command


class LQGController(KernelController):
    telemetry_keys = ("reference_motor_angle_rad", "reference_torque_Nm",
                      "estimated_tool_angle_rad", "estimated_tool_speed_rad_s",
                      "estimated_tool_accel_rad_s2", "estimated_disturbance_Nm",
                      "feedforward_voltage_V", "torque_integral_Nms",
                      "feedforward_tool_accel_rad_s2", "tool_jump_correction_rad_s2")

    def __init__(self, context: DesignContext, params: LQGParams):
        super().__init__(context)
        self.params = p = params
        chain = context.chain
        self.full_model = chain is not None and not chain.two_mass
        self.plant = plant = JointSidePlant.from_parameters(context.plant,
                                                            lumped_only=self.full_model)
        _, schedule = context.compiled_forms()
        law = SmoothedLaw(context.law, p.kink_smoothing_rad)
        self.measurement_variances = assumed_variances(
            context, (p.current_noise_A, p.angle_noise_rad, p.torque_noise_Nm))
        noise = (p.disturbance_psd, p.voltage_psd, *self.measurement_variances)
        self.separate_feedforward = separate = p.feedforward_jerk_psd > 0.0
        # (the tool's jerk density, its acceleration's decay) of the estimator and of the
        # feedforward's filter where it has its own
        tool_models = [(p.tool_jerk_psd, p.tool_accel_decay_per_s)]
        if separate:
            own_decay = p.feedforward_accel_decay_per_s
            tool_models.append((p.feedforward_jerk_psd, p.tool_accel_decay_per_s
                                if own_decay is None else own_decay))
        if self.full_model:
            full = chain.model(context.plant)
            twist = full.static_twist_per_Nm()
            stiffness = 1.0 / twist[0]
            transducer_inertia = full.transducer_inertia_kgm2()
            accelerating = full.accelerating_twist_per_rad_s2()
            shape, offsets = twist[1:] / twist[0], twist[0] - twist[1:]
            bench = partial(chain_bench_model, full)
            problem = chain_lq_problem(full, p, context.period_s)
        else:
            stiffness, shape, offsets = plant.spring_Nm_per_rad, np.zeros(0), np.zeros(0)
            transducer_inertia = 0.0
            accelerating = np.zeros(1)
            bench = partial(bench_model, plant)
            problem = lq_problem(plant, p, context.period_s)
        models = [bench(jerk, *noise, decay) for jerk, decay in tool_models]
        self.estimator_states = n_x = models[0].A.shape[0]
        # Without a filter of its own the feedforward's form is the estimator's, never read.
        designs = [design_estimator(model, context.period_s) for model in models]
        forms = [kalman_form(design) for design in designs]
        detector = self.jump_detector(bench, designs, context.period_s)
        kernel_params = np.concatenate([
            [stiffness, context.screw_inertia_kgm2, context.period_s,
             context.delay_samples, plant.inertia_kgm2, plant.damping_Nms_per_rad,
             plant.torque_constant_Nm_per_A, plant.resistance_ohm, plant.inductance_H,
             plant.voltage_limit_V, p.error_limit_Nm, n_x, len(shape), float(separate),
             transducer_inertia],
            problem.gain(), forms[0], forms[-1], law.form, schedule, shape, offsets, accelerating,
            detector, self.preview_block(problem), self.constrained_block(problem),
            [p.anticipation_bias_Nm, p.anticipation_speed_rad_s, p.anticipation_accel_rad_s2,
             p.anticipation_hold_s, p.anticipation_ramp_s,
             p.anticipation_speed_bias_Nms_per_rad]])
        memory = jump_memory_size(n_x, int(detector[0]))
        self.set_kernel(ControllerKernel(lqg_update, kernel_params,
                                         np.zeros(2 * n_x + 4 + memory + ANTICIPATION_MEMORY)))

    def jump_filter_noise(self) -> tuple[float, ...]:
        """The jump detector's filter: the tool's acceleration held between jumps, little
        process noise (so that its innovations keep a jump's signature), the sensors'."""
        p = self.params
        return (p.jump_filter_jerk_psd, p.jump_filter_disturbance_psd, p.jump_filter_voltage_psd,
                *self.measurement_variances, 0.0)

    def jump_detector(self, bench: Callable[..., LinearModel], designs: list,
                      period_s: float) -> np.ndarray:
        """The tool-jump detector's block (`jumps.jump_block`): testing the innovations of a
        filter of the model `bench` makes with the detector's noise, correcting it, the
        estimator and the feedforward's filter; [0] without one."""
        p = self.params
        window = round(p.jump_window_s / period_s) if p.jump_sigma > 0.0 else 0
        if window == 0:
            return np.zeros(1)
        design = design_estimator(bench(*self.jump_filter_noise()), period_s)
        return jump_block(design, designs[0], designs[-1], design.Ad, TOOL_ACCEL, window,
                          p.jump_sigma, p.jump_min_rad_s2, p.jump_precision_rad_s2,
                          p.jump_first_fraction)

    def constrained_block(self, problem: LQProblem) -> np.ndarray:
        """The voltage-limited law's block (`constrained.constrained_block`; [0] without)."""
        steps = round(self.params.constrained_horizon_s / self.context.period_s)
        if steps == 0:
            return np.zeros(1)
        _, riccati = problem.solve()
        return constrained_block(problem.A, problem.B, problem.Q, problem.R, riccati,
                                 problem.order[4], problem.order, steps)

    def preview_block(self, problem: LQProblem) -> np.ndarray:
        """The kernel's preview parameters (`previewed`): none for lqg."""
        return np.zeros(1)

    def _state_slots(self) -> np.ndarray:
        """Where the state is in the kernel's state array: the estimate, the integral, the
        feedback voltage, the command in the drive (state only with a computation delay) and
        the feedforward filter's estimate (only where it has its own)."""
        n_x = self.estimator_states
        slots = list(range(n_x + 2 + (1 if self.context.delay_samples else 0)))
        if self.separate_feedforward:
            slots += range(n_x + 4, 2 * n_x + 4)
        return np.array(slots)

    def state_vector(self) -> np.ndarray:
        return self.state[self._state_slots()].copy()

    def set_state_vector(self, state: np.ndarray) -> None:
        self.state[self._state_slots()] = state
        self.state[self.estimator_states + 3] = 1.0

    def adaptation_sample(self) -> int | None:
        """The sample at which the motor is fitted (`identify_s`); None without a fit."""
        if self.params.identify_s <= 0.0:
            return None
        return max(1, round(self.params.identify_s / self.context.period_s))

    def adapt(self, history: np.ndarray) -> np.ndarray | None:
        """Fit the motor to `history` and, where the fit is sound, go on as this controller
        designed with the fitted J_m, k_m, R and L (or k_m, R and L; its estimates carry
        over)."""
        with single_blas_thread(for_design=False):
            return self._adapted(history)

    def _adapted(self, history: np.ndarray) -> np.ndarray | None:
        context = self.context
        fit, refusal = self._motor_fit(history)
        self.adaptation = {"identified_at_s": history.shape[0] * context.period_s,
                           "identification": refusal or "applied"}
        if fit is not None:
            self.adaptation.update({f"identified_{name}": value
                                    for name, value in fit.as_parameters().items()})
        if refusal:
            return None
        after_fit = self.params.after_fit()
        if all(abs(ratio - 1.0) <= self.params.identify_deadband
               for ratio in fit.ratios(context.plant).values()):
            if after_fit is None:
                self.adaptation["identification"] = "confirmed the believed model: kept"
                return None
            self.adaptation["identification"] = "confirmed the believed model: applied"
        fitted = replace(context, plant=replace(context.plant, **fit.as_parameters()))
        with single_blas_thread():
            params = type(self)(fitted, after_fit or self.params).kernel_params
        self.use_params(params)
        return params

    def _motor_fit(self, history: np.ndarray) -> tuple[MotorFit | None, str]:
        """The fit and, where it is not to be used, why not ('' where it is)."""
        believed, period, chain = self.context.plant, self.context.period_s, self.context.chain
        if self.full_model:
            load_measured = chain.rotor_loaded_by_transducer
            lumped = chain.lumped_inertia_kgm2
        else:
            load_measured, lumped = believed.transducer_at_tool, 0.0
        fit = fit_motor(history, period, self.context.delay_samples, believed.voltage_limit_V,
                        believed.rotor_damping_Nms_per_rad,
                        max(1, round(self.params.identify_window_s / period)),
                        load_measured and believed.gear_ratio == 1.0, believed.gear_ratio,
                        lumped)
        if fit is None:
            return None, "not fitted: too few samples"
        ratios = fit.ratios(believed)
        for name, error in zip(fit.names, fit.relative_errors, strict=True):
            if not error <= self.params.identify_tolerance:
                return fit, f"not used: {name} fitted to {100 * error:.2g} % only"
            if not 0.5 <= ratios[name] <= 2.0:
                return fit, f"not used: {name} fitted {ratios[name]:.3g} x the believed value"
        return fit, ""
