"""The simulation loop: MuJoCo physics at `timestep_s`, a discrete controller at its own rate.

At each control instant the sensors are read (noise and quantisation added), the controller
computes a voltage and the drive holds it (zero-order hold) from that instant, or from the next
one with a one-sample computation delay. Physics signals are recorded at every step.
A run that diverges, fails or is interrupted returns the trace it has so far, marked as such.
"""

from __future__ import annotations

import collections
import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from . import callbacks
from .circuit import ArmatureCircuit
from .controllers import Controller
from .drivetrain import INTEGRATORS, Drivetrain, tendon_coefficients
from .errors import ScenarioError
from .linearise import preload_state
from .params import param
from .screw import JointLaw, ideal_torque
from .sensors import SensorModel
from .tool import SpeedProfile
from .trace import Trace


@dataclass(frozen=True)
class RunSettings:
    """The `[run]` section: time step, integrator, control timing, seed, divergence bound."""

    timestep_s: float = param(1e-5, unit="s", lo=1e-8, hi=1e-2, doc="physics step")
    integrator: str = param("RK4", choices=("RK4", "Euler", "implicitfast", "implicit"))
    engine: str = param("mujoco", choices=("mujoco", "exact"),
                        doc="mujoco: MuJoCo integrates the MJCF; exact: the exactly discretised "
                            "linear model of a linear drivetrain (exact.py)")
    control_rate_Hz: float = param(20000.0, unit="Hz", lo=1.0, hi=1e7)
    delay_samples: int = param(1, lo=0, hi=1, doc="computation delay: 0 or 1 sample")
    seed: int = param(0, lo=0, hi=2**63 - 1, doc="seed of every random draw")
    preload: bool = param(True, doc="start at rest with the spring already giving T(0)")
    divergence_error_Nm: float = param(100.0, unit="Nm", lo=0.0, lo_open=True,
                                       doc="stop the run as diverged beyond this torque error")
    limit_cycle_window_s: float = param(0.02, unit="s", lo=0.0, hi=10.0,
                                        doc="stop the run as diverged when the voltage command "
                                            "stays saturated this long (a saturated limit "
                                            "cycle); 0 = never")

    def substeps(self) -> int:
        """Physics steps per control period; the period must be a whole number of steps."""
        ratio = 1.0 / (self.control_rate_Hz * self.timestep_s)
        steps = round(ratio)
        if steps < 1 or abs(ratio - steps) > 1e-9 * ratio:
            raise ScenarioError(
                f"[run]: the control period 1/control_rate_Hz = {1 / self.control_rate_Hz:g} s "
                f"must be a whole number (>= 1) of timestep_s = {self.timestep_s:g} s")
        return steps


@dataclass
class Bench:
    """Everything one run needs, already built and validated."""

    drivetrain: Drivetrain
    law: JointLaw
    screw_inertia_kgm2: float
    profile: SpeedProfile
    controller: Controller
    sensors: SensorModel
    run: RunSettings


class _Recorder:
    """Preallocated buffers for the physics-step and control-sample signals."""

    def __init__(self, n_samples: int, substeps: int, nq: int, nv: int, telemetry: tuple):
        n_fine = n_samples * substeps + 1
        self.qpos = np.zeros((n_fine, nq))
        self.qvel = np.zeros((n_fine, nv))
        self.time = np.zeros(n_fine)
        self.current = np.zeros(n_fine)
        self.voltage = np.zeros(n_fine)
        self.n_fine = 0
        self.measured = np.zeros((n_samples, 5))
        self.command = np.zeros(n_samples)
        self.telemetry = {key: np.zeros(n_samples) for key in telemetry}
        self.n_control = 0

    def step(self, d: mujoco.MjData, current_adr: int, voltage: float) -> None:
        k = self.n_fine
        self.qpos[k] = d.qpos
        self.qvel[k] = d.qvel
        self.time[k] = d.time
        self.current[k] = d.act[current_adr]
        self.voltage[k] = voltage
        self.n_fine = k + 1

    def sample(self, measurement, command: float, telemetry: dict[str, float]) -> None:
        k = self.n_control
        m = measurement
        self.measured[k] = (m.time_s, m.current_A, m.motor_angle_rad, m.motor_speed_rad_s,
                            m.spring_torque_Nm)
        self.command[k] = command
        for key, series in self.telemetry.items():
            series[k] = telemetry[key]
        self.n_control = k + 1


def initial_state(bench: Bench, d: mujoco.MjData) -> float:
    """Put the bench at rest at t = 0 (preloaded if asked) and return the matching voltage (V).

    Preloaded: every mass sits where its tendons balance with the spring giving T(0)."""
    d.time = 0.0
    if not bench.run.preload:
        return 0.0
    point = preload_state(bench.drivetrain, float(bench.law.torque(0.0)))
    d.qpos[:] = point.qpos
    d.act[bench.drivetrain.current_act] = point.current_A
    return point.voltage_V


Listener = Callable[[Trace], None]
"""Called during a run with each new chunk of trace (a Trace of only the new steps/samples)."""


def simulate(bench: Bench, listener: Listener | None = None,
             chunk_samples: int = 200) -> Trace:
    """Run the bench through the whole tool profile and return its trace.

    `listener`, if given, receives the trace in chunks of `chunk_samples` control samples while
    the run goes on (for live streaming), and the remainder at the end."""
    train, run = bench.drivetrain, bench.run
    model = copy.deepcopy(train.model)
    model.opt.timestep = run.timestep_s
    model.opt.integrator = INTEGRATORS[run.integrator]
    substeps = run.substeps()
    n_samples = n_control_samples(bench)
    plant = train.parameters()
    circuit = ArmatureCircuit(plant.resistance_ohm, plant.inductance_H,
                              plant.torque_constant_Nm_per_A, plant.voltage_limit_V)
    drive = callbacks.ToolDrive(model, train.tool_joint, bench.profile, n_samples * substeps)
    spring_coef = tendon_coefficients(model, train.spring_tendon)  # hinges: dof = qpos
    k_s = plant.spring_stiffness_Nm_per_rad
    ideal_at_samples = _ideal_torque_at(bench, n_samples * substeps, substeps)
    d = mujoco.MjData(model)
    held = initial_state(bench, d)
    drive.start(d)
    bench.controller.reset()
    rec = _Recorder(n_samples, substeps, model.nq, model.nv, bench.controller.telemetry_keys)
    status, message = "completed", ""
    motor, current_adr = train.motor_actuator, train.current_act
    sensor_adr = train.sensor_adr
    saturation = _SaturationWatch(plant.voltage_limit_V,
                                  round(run.limit_cycle_window_s * run.control_rate_Hz))
    wall_start = time.perf_counter()
    with callbacks.installed(
        act_dyn=callbacks.circuit_dynamics(motor, circuit),
        sensor=callbacks.bench_sensors((sensor_adr["current"], current_adr),
                                       (sensor_adr["spring_torque"], train.transducer_tendon,
                                        train.transducer_stiffness_Nm_per_rad)),
    ) as warnings:
        try:
            step = sent = 0
            for sample in range(n_samples):
                measurement = _measure(bench, model, d)
                command = bench.controller.update(measurement)
                if run.delay_samples == 0:
                    held = command
                d.ctrl[motor] = held
                rec.sample(measurement, command, bench.controller.telemetry)
                applied = circuit.clamp(held)
                for _ in range(substeps):
                    rec.step(d, current_adr, applied)
                    drive.apply(d, step)
                    mujoco.mj_step(model, d)
                    step += 1
                held = command
                status, message = _check_health(d, spring_coef @ d.qpos * k_s
                                                - ideal_at_samples[sample + 1],
                                                run.divergence_error_Nm, warnings)
                if status == "completed":
                    status, message = saturation.check(command, d.time)
                if status != "completed":
                    break
                if listener is not None and (sample + 1) % chunk_samples == 0:
                    sent = _send_chunk(listener, bench, rec, spring_coef, k_s, sent)
            rec.step(d, current_adr, circuit.clamp(held))
        except KeyboardInterrupt:
            status, message = "interrupted", "interrupted by the user"
        except Exception as exc:  # noqa: BLE001 - any failure keeps the partial trace
            status, message = "failed", f"{type(exc).__name__}: {exc}"
    if listener is not None:
        _send_chunk(listener, bench, rec, spring_coef, k_s, sent, status, message)
    trace = _build_trace(bench, rec, spring_coef, k_s, status, message)
    trace.extra["wall_time_s"] = time.perf_counter() - wall_start
    return trace


def n_control_samples(bench: Bench) -> int:
    """Control samples of a run: enough periods to cover the whole profile."""
    period_s = bench.run.substeps() * bench.run.timestep_s
    return math.ceil(bench.profile.duration_s / period_s - 1e-9)


def _send_chunk(listener: Listener, bench: Bench, rec: _Recorder, spring_coef: np.ndarray,
                k_s: float, start: int, status: str = "running", message: str = "") -> int:
    """Give the listener the physics steps from `start` on; return where the next chunk starts."""
    end = rec.n_fine
    if end > start:
        listener(_build_trace(bench, rec, spring_coef, k_s, status, message, start))
    return end


def _ideal_torque_at(bench: Bench, n_steps: int, substeps: int) -> np.ndarray:
    """T_ideal on the profile at every control instant (Nm), for the divergence check."""
    times = np.arange(0, n_steps + 1, substeps) * bench.run.timestep_s
    angle, _, accel = bench.profile.sample(times)
    return ideal_torque(bench.law, bench.screw_inertia_kgm2, angle, accel)


def _measure(bench: Bench, model: mujoco.MjModel, d: mujoco.MjData):
    """Evaluate the sensors at the current instant and pass them through the sensor model.

    Sensors are disabled while stepping (nothing reads them there) and enabled only here."""
    flags = model.opt.disableflags
    model.opt.disableflags = flags & ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    mujoco.mj_forward(model, d)
    model.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    adr, data = bench.drivetrain.sensor_adr, d.sensordata
    return bench.sensors.measure(d.time, data[adr["current"]], data[adr["motor_angle"]],
                                 data[adr["motor_speed"]], data[adr["spring_torque"]])


class _SaturationWatch:
    """Flags a saturated limit cycle: the voltage command at or beyond the limit in at least
    SATURATED_SHARE of the last `window` control samples (a limit cycle swings from one limit to
    the other, so it is saturated most, not all, of the time)."""

    SATURATED_SHARE = 0.75

    def __init__(self, limit_V: float, window: int):
        self.limit_V, self.window = limit_V, window
        self.history = collections.deque(maxlen=max(window, 1))
        self.count = 0

    def check(self, command_V: float, time_s: float) -> tuple[str, str]:
        if not self.window:
            return "completed", ""
        if len(self.history) == self.window:
            self.count -= self.history[0]
        saturated = abs(command_V) >= self.limit_V
        self.history.append(saturated)
        self.count += saturated
        if len(self.history) == self.window and self.count >= self.SATURATED_SHARE * self.window:
            return "diverged", (f"saturated limit cycle: the voltage command was at the "
                                f"{self.limit_V:g} V limit in {self.count} of the last "
                                f"{self.window} samples up to t = {time_s:.6f} s")
        return "completed", ""


def _check_health(d: mujoco.MjData, torque_error_Nm: float, bound_Nm: float,
                  warnings: list[str]) -> tuple[str, str]:
    """Divergence: a MuJoCo instability warning, a non-finite state or a torque error beyond
    the bound."""
    unstable = bool(warnings) or d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0 or \
        not np.all(np.isfinite(d.act))
    said = f" (MuJoCo: {warnings[0].strip()})" if warnings else ""
    return check_divergence(d.time, torque_error_Nm, bound_Nm, unstable, said)


def check_divergence(time_s: float, torque_error_Nm: float, bound_Nm: float,
                     unstable: bool = False, said: str = "") -> tuple[str, str]:
    """The divergence verdict of either engine: unstable (or non-finite) physics, or a torque
    error beyond the bound; `said` adds what the physics engine reported."""
    if unstable or not math.isfinite(torque_error_Nm):
        return "diverged", f"unstable physics at t = {time_s:.6f} s{said}"
    if abs(torque_error_Nm) > bound_Nm:
        return "diverged", (f"torque error {torque_error_Nm:.1f} Nm beyond the divergence bound "
                            f"{bound_Nm:g} Nm at t = {time_s:.6f} s")
    return "completed", ""


def _build_trace(bench: Bench, rec: _Recorder, spring_coef: np.ndarray, k_s: float,
                 status: str, message: str, start: int = 0) -> Trace:
    """The trace of physics steps [start, n_fine) and of the control samples among them."""
    train = bench.drivetrain
    n = rec.n_fine
    qpos, qvel, t = rec.qpos[start:n], rec.qvel[start:n], rec.time[start:n]
    _, _, accel = bench.profile.sample(t)
    tool_angle = qpos[:, train.tool_qpos]
    fine = {
        "time_s": t,
        "tool_angle_rad": tool_angle,
        "tool_speed_rad_s": qvel[:, train.tool_dof],
        "tool_accel_rad_s2": accel,
        "motor_angle_rad": qpos[:, train.rotor_qpos],
        "motor_speed_rad_s": qvel[:, train.rotor_dof],
        "current_A": rec.current[start:n],
        "voltage_V": rec.voltage[start:n],
        "spring_torque_Nm": k_s * (qpos @ spring_coef),
        "ideal_torque_Nm": ideal_torque(bench.law, bench.screw_inertia_kgm2, tool_angle, accel),
    }
    substeps = bench.run.substeps()
    samples = np.arange(-(-start // substeps), rec.n_control)
    samples = samples[samples * substeps < n]
    measured = rec.measured[samples]
    control = {
        "time_s": measured[:, 0],
        "measured_current_A": measured[:, 1],
        "measured_motor_angle_rad": measured[:, 2],
        "measured_motor_speed_rad_s": measured[:, 3],
        "measured_spring_torque_Nm": measured[:, 4],
        "voltage_command_V": rec.command[samples],
        **{key: series[samples] for key, series in rec.telemetry.items()},
    }
    return Trace(fine=fine, control=control, control_index=samples * substeps - start,
                 qpos=qpos, events=bench.profile.events(), status=status, message=message)
