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

The estimator is the 7-state Kalman filter of `observer.bench_model`. Its fictitious voltage
process noise (`voltage_psd`) is loop-transfer recovery at the plant input: it brings the LQG's
robustness to input gain errors (J_m, k_m off) back towards the LQ's. With a one-sample delay the
command computed now acts from the next sample on, so the law is applied to the one-step
prediction x(k+1|k), built with the command already in the drive. The estimator is fed the
clamped voltage; the integral stops whenever the voltage or the error the law sees is clamped,
and the feedback's memory u_prev keeps what the clamped output really delivered (anti-windup).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..params import param
from ..sensors import Measurement
from .base import Controller, DesignContext
from .design import JointSidePlant, SmoothedLaw, clamp, feedforward_current, reference, zoh
from .observer import KalmanEstimator, bench_model, design_estimator


@dataclass(frozen=True)
class LQGParams:
    """The `[controller.lqg]` section: LQ weights as tolerated errors, estimator noise levels.

    Defaults from `scripts/tune_controllers.py` (weights, jerk density and decay searched; the
    rest physical: the default sensor noise, a 5 Nm error clamp, a 10 mrad kink blend)."""

    weight_current_A: float = param(10.0, unit="A", lo=0.0, lo_open=True, hi=1e6,
                                    doc="LQ: tolerated current tracking error")
    weight_speed_rad_s: float = param(1.0, unit="rad/s", lo=0.0, lo_open=True, hi=1e6,
                                      doc="LQ: tolerated motor speed tracking error")
    weight_torque_Nm: float = param(0.1, unit="Nm", lo=0.0, lo_open=True, hi=1e6,
                                    doc="LQ: tolerated spring torque error (twist x k_s)")
    weight_integral_Nms: float = param(3e-3, unit="Nm s", lo=0.0, lo_open=True, hi=1e6,
                                       doc="LQ: tolerated integral of the torque error")
    weight_voltage_V: float = param(100.0, unit="V", lo=0.0, lo_open=True, hi=1e6,
                                    doc="LQ: tolerated feedback voltage")
    weight_voltage_step_V: float = param(100.0, unit="V", lo=0.0, lo_open=True, hi=1e6,
                                         doc="LQ: tolerated change of the feedback voltage "
                                             "from one sample to the next")
    tool_jerk_psd: float = param(3e9, unit="(rad/s^3)^2/Hz", lo=0.0, lo_open=True, hi=1e20,
                                 doc="estimator: spectral density of the tool's jerk")
    tool_accel_decay_per_s: float = param(1000.0, unit="1/s", lo=0.0, hi=1e6,
                                          doc="estimator: 1/tau of the tool acceleration's "
                                              "return to zero (0: random walk)")
    disturbance_psd: float = param(1e2, unit="(Nm/s)^2/Hz", lo=0.0, lo_open=True, hi=1e20,
                                   doc="estimator: spectral density of the torque disturbance rate")
    voltage_psd: float = param(1e2, unit="V^2/Hz", lo=0.0, lo_open=True, hi=1e10,
                               doc="estimator: spectral density of the circuit's voltage error")
    current_noise_A: float = param(0.05, unit="A", lo=0.0, lo_open=True, hi=100.0,
                                   doc="estimator: assumed current sensor noise (std)")
    angle_noise_rad: float = param(1e-5, unit="rad", lo=0.0, lo_open=True, hi=1.0,
                                   doc="estimator: assumed motor angle sensor noise (std)")
    torque_noise_Nm: float = param(0.05, unit="Nm", lo=0.0, lo_open=True, hi=100.0,
                                   doc="estimator: assumed torque sensor noise (std)")
    error_limit_Nm: float = param(5.0, unit="Nm", lo=0.0, lo_open=True, hi=1e4,
                                  doc="the torque error the LQ law sees is clamped to this: a "
                                      "large step is approached at bounded speed, not by a "
                                      "saturated overshoot")
    kink_smoothing_rad: float = param(1e-2, unit="rad", lo=0.0, hi=1.0,
                                      doc="half width of the smoothed snug kink in the reference")


def lq_gain(plant: JointSidePlant, params: LQGParams, period_s: float) -> np.ndarray:
    """The discrete LQ gain on [e_i, e_w, e_twist, z, u_prev] (z' = k_s e_twist, the torque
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
    import control  # only when designing: importing python-control costs about 1 s

    K, _, _ = control.dlqr(Aa, Ba, Q, R)
    return np.asarray(K)[0]


def bench_estimator(plant: JointSidePlant, params: LQGParams,
                    period_s: float) -> KalmanEstimator:
    """The 7-state Kalman filter of `observer.bench_model` with the parameters' noise levels."""
    p = params
    model = bench_model(plant, p.tool_jerk_psd, p.disturbance_psd, p.voltage_psd,
                        p.current_noise_A**2, p.angle_noise_rad**2, p.torque_noise_Nm**2,
                        p.tool_accel_decay_per_s)
    return KalmanEstimator(design_estimator(model, period_s))


class LQGController(Controller):
    telemetry_keys = ("reference_motor_angle_rad", "reference_torque_Nm",
                      "estimated_tool_angle_rad", "estimated_tool_speed_rad_s",
                      "estimated_tool_accel_rad_s2", "estimated_disturbance_Nm",
                      "feedforward_voltage_V", "torque_integral_Nms")

    def __init__(self, context: DesignContext, params: LQGParams):
        super().__init__(context)
        self.params = params
        self.plant = JointSidePlant.from_parameters(context.plant)
        self.law = SmoothedLaw(context.law, params.kink_smoothing_rad)
        self.gain = lq_gain(self.plant, params, context.period_s)
        p = params
        self.estimator = bench_estimator(self.plant, p, context.period_s)
        self.reset()

    def reset(self) -> None:
        self._started = False
        self._integral = 0.0
        self._last_command = 0.0
        self._feedback = 0.0

    def _start(self, m: Measurement) -> None:
        k_s = self.plant.spring_Nm_per_rad
        self.estimator.start([m.current_A, m.motor_angle_rad, 0.0,
                              m.motor_angle_rad - m.spring_torque_Nm / k_s, 0.0, 0.0, 0.0])
        # The drive holds the voltage that keeps the preloaded rest current until the first
        # command lands.
        self._last_command = self.plant.resistance_ohm * m.current_A
        self._started = True

    def state_vector(self) -> np.ndarray:
        # The command in the drive is state only with a computation delay.
        held = [self._last_command] if self.context.delay_samples else []
        return np.concatenate([self.estimator.x, [self._integral, self._feedback], held])

    def set_state_vector(self, state: np.ndarray) -> None:
        self.estimator.start(state[:7])
        self._integral, self._feedback = float(state[7]), float(state[8])
        if self.context.delay_samples:
            self._last_command = float(state[9])
        self._started = True

    def update(self, measurement: Measurement) -> float:
        m, ctx, plant = measurement, self.context, self.plant
        if not self._started:
            self._start(m)
        now = self.estimator.correct(np.array([m.current_A, m.motor_angle_rad,
                                               m.spring_torque_Nm])).copy()
        torque_now = self.law.derivatives(now[3])[0] + ctx.screw_inertia_kgm2 * now[5] \
            + ctx.scheduled_torque_Nm(m.time_s)
        acting_time = m.time_s
        if ctx.delay_samples:
            state = self.estimator.predict(self._last_command).copy()
            acting_time += ctx.period_s
        else:
            state = now.copy()
        k_s = plant.spring_Nm_per_rad
        ref = reference(self.law, k_s, ctx.screw_inertia_kgm2, state[3], state[4], state[5],
                        ctx.scheduled_torque_Nm(acting_time))
        i_ff, di_ff = feedforward_current(plant, ref)
        i_ff -= state[6] / plant.torque_constant_Nm_per_A
        v_ff = (plant.resistance_ohm * i_ff + plant.torque_constant_Nm_per_A * ref.speed_rad_s
                + plant.inductance_H * di_ff)
        twist_error = state[1] - state[3] - ref.torque_Nm / k_s
        twist_limit = self.params.error_limit_Nm / k_s
        errors = np.array([state[0] - i_ff, state[2] - ref.speed_rad_s,
                           clamp(twist_error, twist_limit), self._integral])
        gain = self.gain
        feedback = (1.0 - gain[4]) * self._feedback - float(gain[:4] @ errors)
        unclamped = v_ff + feedback
        limit = plant.voltage_limit_V
        command = clamp(unclamped, limit)
        # What the feedback really delivered (anti-windup of its own memory).
        self._feedback = command - v_ff
        torque_error = m.spring_torque_Nm - torque_now
        # Integrate only while neither the voltage nor the error the law sees is clamped.
        if abs(unclamped) < limit and abs(twist_error) < twist_limit:
            self._integral += torque_error * ctx.period_s
        if ctx.delay_samples:
            self._last_command = command
        else:
            self.estimator.predict(command)
        # Telemetry at the measurement instant, so that it lines up with the trace.
        self.telemetry.update(
            reference_motor_angle_rad=now[3] + torque_now / k_s,
            reference_torque_Nm=torque_now, estimated_tool_angle_rad=now[3],
            estimated_tool_speed_rad_s=now[4], estimated_tool_accel_rad_s2=now[5],
            estimated_disturbance_Nm=now[6], feedforward_voltage_V=v_ff,
            torque_integral_Nms=self._integral)
        return command
