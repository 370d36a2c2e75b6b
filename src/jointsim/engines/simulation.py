"""The simulation loop: MuJoCo physics at `timestep_s`, a discrete controller at its own rate.

At each control instant the sensors are read (noise and quantisation added), the controller
computes a voltage and the drive holds it (zero-order hold) from that instant, or from the next
one with a one-sample computation delay. Physics signals are recorded at every step.
A run that diverges, fails or is interrupted returns the trace it has so far, marked as such.

One loop, written once (`run_samples`): numba compiles it when the controller has a compiled
kernel (`Controller.kernel()`), and it runs as plain Python otherwise (a user's Python
controller, or numba disabled), with the same arithmetic in the same order. The compiled loop
runs whole chunks of control samples without returning to Python; between chunks Python streams
the new trace to the listener and can be interrupted (Ctrl-C keeps the partial trace).

The plant is a function of the loop. The loop keeps the plant's state in four float arrays,
`qpos`, `qvel`, `act` and `clock` (time in s, one element), in MuJoCo's coordinates; it reads
the sensors from them (motor angle and speed, armature current, the transducer tendon's
twist), records them at every physics step, and advances the plant one physics step at a time
by calling

    step(ints, reals, table, qpos, qvel, act, clock, step_index, held_voltage_V)

(`compiled.PLANT_STEP_SIGNATURE`): it must advance all four arrays in place by one time step
from step number `step_index` with the drive holding `held_voltage_V` (raw: the circuit clamps
it). `ints`, `reals` and `table` are the plant's own constants. A `Plant` bundles the step, its
constants and arrays; `mujoco_plant` makes the MuJoCo one (`mujoco_step`: its arrays are views
of the MjData, and it calls the C `mj_step` directly).
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import mujoco
import numpy as np

from jointsim import compiled
from jointsim.compiled import call_c, jit, store_double
from jointsim.controllers import Controller
from jointsim.controllers.base import ControllerKernel
from jointsim.joints.laws import JointLaw, ideal_torque
from jointsim.params import param, whole_steps
from jointsim.physics import callbacks, mjlayout
from jointsim.physics.circuit import ArmatureCircuit, clamp_voltage
from jointsim.physics.drivetrain import INTEGRATORS, Drivetrain, tendon_coefficients
from jointsim.physics.linearise import preload_state
from jointsim.physics.program_drive import ACCEL, FELT, REFERENCE, STEP, ProgramDrive, drive_step
from jointsim.physics.sensors import Measurement, SensorModel, sensor_reading
from jointsim.results.trace import Trace
from jointsim.tools.nutrunner import NutrunnerTool
from jointsim.tools.profile import SpeedProfile
from jointsim.tools.program import ProgramTool


@dataclass(frozen=True)
class RunSettings:
    """The `[run]` section: time step, integrator, control timing, seed, divergence bound."""

    timestep_s: float = param(1e-5, unit="s", lo=1e-8, hi=1e-2, doc="physics step")
    integrator: str = param("RK4", choices=("RK4", "Euler", "implicitfast", "implicit"))
    engine: str = param("mujoco", choices=("mujoco", "exact"),
                        doc="mujoco: MuJoCo integrates the MJCF; exact: the exactly discretised "
                            "linear model of a linear drivetrain (engines/exact.py)")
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
        return whole_steps(self.control_rate_Hz, self.timestep_s, "[run] control_rate_Hz")


@dataclass
class Bench:
    """Everything one run needs, already built and validated. With a program `tool` the tool's
    motion is decided during the run (`program_drive`) and `profile` only bounds the run's
    length (one segment 'program', the longest the program can last)."""

    drivetrain: Drivetrain
    law: JointLaw
    screw_inertia_kgm2: float
    profile: SpeedProfile
    controller: Controller
    sensors: SensorModel
    run: RunSettings
    tool: ProgramTool | None = None
    nutrunner: NutrunnerTool | None = None



class _Recorder:
    """Preallocated tables of the physics-step and control-sample signals, filled by the loop.

    fine: one row per physics step, [time, current, voltage, qpos..., qvel...];
    control: one row per sample, [measurement (5), voltage command, telemetry...];
    counters: [next sample, next physics step, fine rows, control rows, saturation count,
    saturation history length, its next slot]; held: the voltage in the drive."""

    def __init__(self, n_samples: int, substeps: int, nq: int, nv: int, telemetry: tuple,
                 window: int):
        self.fine = np.zeros((n_samples * substeps + 1, 3 + nq + nv))
        self.control = np.zeros((n_samples, 6 + len(telemetry)))
        self.telemetry_keys = telemetry
        self.nq = nq
        self.counters = np.zeros(7, dtype=np.int64)
        self.held = np.zeros(1)
        self.saturated = np.zeros(max(window, 1))
        self.info = np.zeros(3)

    @property
    def n_fine(self) -> int:
        return int(self.counters[2])

    @property
    def n_control(self) -> int:
        return int(self.counters[3])

    @property
    def time(self) -> np.ndarray:
        return self.fine[:, 0]

    @property
    def current(self) -> np.ndarray:
        return self.fine[:, 1]

    @property
    def voltage(self) -> np.ndarray:
        return self.fine[:, 2]

    @property
    def qpos(self) -> np.ndarray:
        return self.fine[:, 3:3 + self.nq]

    @property
    def qvel(self) -> np.ndarray:
        return self.fine[:, 3 + self.nq:]

    @property
    def measured(self) -> np.ndarray:
        return self.control[:, :5]

    @property
    def command(self) -> np.ndarray:
        return self.control[:, 5]

    @property
    def telemetry(self) -> dict[str, np.ndarray]:
        return {key: self.control[:, 6 + j] for j, key in enumerate(self.telemetry_keys)}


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

RUNNING, COMPLETED, UNSTABLE, BEYOND_BOUND, SATURATED = 0, 1, 2, 3, 4
"""What `run_samples` returns: the chunk is done (more to come), or the run ended so."""

# run_samples' `setup` integers and reals.
_SUBSTEPS, _DELAY, _N_SAMPLES, _ROTOR_QPOS, _ROTOR_DOF, _CURRENT, _WINDOW = range(7)
_SPRING_K, _V_MAX, _BOUND, _TRANSDUCER_K, _TRANSDUCER_LENGTH0, _SATURATED_SHARE = range(6)
SATURATED_SHARE = 0.75
"""A saturated limit cycle: the voltage command at or beyond the limit in at least this share of
the last `limit_cycle_window_s` (a limit cycle swings from one limit to the other, so it is
saturated most, not all, of the time)."""
COMPILED_CHUNK_SAMPLES = 2000
"""Samples per compiled chunk without a listener: how often Python can see a Ctrl-C."""


@jit(compiled.PLANT_STEP_SIGNATURE)
def mujoco_step(ints: np.ndarray, reals: np.ndarray, table: np.ndarray, qpos: np.ndarray,
                qvel: np.ndarray, act: np.ndarray, clock: np.ndarray, step: int,
                held_V: float) -> None:
    """The MuJoCo plant: the drive's voltage into ctrl, the tool drive's force into
    qfrc_applied (`callbacks.tool_force`), then `mj_step`. ints = [mj_step address, mjModel
    address, mjData address, address of the motor's ctrl, of the tool's qfrc_applied, tool
    qpos index, tool dof]; reals = [tool inertia kg m^2, correction rad/s]; table = ToolDrive's.
    qpos, qvel, act and clock are views of the mjData that mj_step advances."""
    store_double(ints[3], held_V)
    store_double(ints[4], callbacks.tool_force(table, step, qpos[ints[5]], qvel[ints[6]],
                                               reals[0], reals[1]))
    call_c(ints[0], ints[1], ints[2])


@jit(compiled.PLANT_STEP_SIGNATURE)
def mujoco_program_step(ints: np.ndarray, reals: np.ndarray, table: np.ndarray,
                        qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray, clock: np.ndarray,
                        step: int, held_V: float) -> None:
    """The MuJoCo plant with a program tool: the program decides the tool's motion over this
    step from the spring torque the tool feels (`program_drive.drive_step`), then `mujoco_step`
    makes the tool follow it. ints = mujoco_step's, then nq; reals = mujoco_step's, then k_s,
    the spring tendon's coefficient of every qpos, then the packed program; table = the
    ProgramDrive's (its first rows are ToolDrive's)."""
    nq = ints[7]
    length = 0.0
    for j in range(nq):
        length += reals[3 + j] * qpos[j]
    drive_step(table, reals[3 + nq:], step, reals[2] * length)
    mujoco_step(ints, reals, table, qpos, qvel, act, clock, step, held_V)


@jit()
def _copy(target: np.ndarray, start: int, source: np.ndarray) -> None:
    """target[start:start + len(source)] = source, element by element (a slice assignment
    costs about 50 ns in compiled code, more than the copy of a few numbers)."""
    for j in range(source.shape[0]):
        target[start + j] = source[j]


@jit()
def _record_step(fine: np.ndarray, row: int, clock: np.ndarray, current: float, voltage: float,
                 qpos: np.ndarray, qvel: np.ndarray) -> None:
    record = fine[row]
    record[0], record[1], record[2] = clock[0], current, voltage
    _copy(record, 3, qpos)
    _copy(record, 3 + qpos.shape[0], qvel)


@jit()
def _torque_error(spring_coef: np.ndarray, qpos: np.ndarray, spring_k: float,
                  ideal_Nm: float) -> float:
    """For the divergence check only (the trace's torque is computed apart): a plain loop, as a
    compiled dot of a few numbers calls BLAS (about 150 ns)."""
    length = 0.0
    for j in range(qpos.shape[0]):
        length += spring_coef[j] * qpos[j]
    return length * spring_k - ideal_Nm


@jit()
def _all_finite(values: np.ndarray) -> bool:
    for value in values:
        if not math.isfinite(value):
            return False
    return True


def run_samples(update, controller_params: np.ndarray, controller_state: np.ndarray,
                plant_step, plant_ints: np.ndarray, plant_reals: np.ndarray,
                plant_table: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray,
                clock: np.ndarray, setup: np.ndarray, reals: np.ndarray, sensor_form: np.ndarray,
                draws: np.ndarray, ideal_Nm: np.ndarray, spring_coef: np.ndarray,
                transducer_qpos: np.ndarray, transducer_coef: np.ndarray, fine: np.ndarray,
                control: np.ndarray, telemetry: np.ndarray, counters: np.ndarray,
                held: np.ndarray, saturated: np.ndarray, warned: np.ndarray,
                bad_accel: np.ndarray, info: np.ndarray, stop: int) -> int:
    """Run control samples from counters[0] up to `stop`; the state of the run lives in the
    arrays (see _Recorder), so that consecutive calls continue it. Returns RUNNING when `stop`
    is reached before the end, else how the run ended (info: [time s, torque error Nm,
    saturated samples]). Divergence is checked once per control period, after its steps."""
    substeps, delay, n_samples = setup[_SUBSTEPS], setup[_DELAY], setup[_N_SAMPLES]
    window = setup[_WINDOW]
    v_max = reals[_V_MAX]
    measurement = np.zeros(5)
    status = RUNNING
    for sample in range(counters[0], stop):
        twist = 0.0
        for j in range(transducer_qpos.shape[0]):
            twist += transducer_coef[j] * qpos[transducer_qpos[j]]
        sensor_reading(sensor_form, draws[sample], clock[0], act[setup[_CURRENT]],
                       qpos[setup[_ROTOR_QPOS]], qvel[setup[_ROTOR_DOF]],
                       reals[_TRANSDUCER_K] * (twist - reals[_TRANSDUCER_LENGTH0]), measurement)
        command = update(controller_params, controller_state, measurement, telemetry)
        if delay == 0:
            held[0] = command
        row = control[sample]
        _copy(row, 0, measurement)
        row[5] = command
        _copy(row, 6, telemetry)
        counters[3] = sample + 1
        applied = clamp_voltage(held[0], v_max)
        for _ in range(substeps):
            _record_step(fine, counters[2], clock, act[setup[_CURRENT]], applied, qpos, qvel)
            counters[2] += 1
            plant_step(plant_ints, plant_reals, plant_table, qpos, qvel, act, clock,
                       counters[1], held[0])
            counters[1] += 1
        held[0] = command
        counters[0] = sample + 1
        error = _torque_error(spring_coef, qpos, reals[_SPRING_K], ideal_Nm[sample + 1])
        info[0], info[1] = clock[0], error
        if warned[0] != 0 or bad_accel[0] > 0 or not math.isfinite(error) \
                or not _all_finite(act):
            status = UNSTABLE
        elif abs(error) > reals[_BOUND]:
            status = BEYOND_BOUND
        elif window > 0:
            status = _watch_saturation(saturated, counters, window, abs(command) >= v_max,
                                       reals[_SATURATED_SHARE], info)
        if status != RUNNING:
            break
    if status == RUNNING and counters[0] == n_samples:
        status = COMPLETED
    if status != RUNNING:
        _record_step(fine, counters[2], clock, act[setup[_CURRENT]],
                     clamp_voltage(held[0], v_max), qpos, qvel)
        counters[2] += 1
    return status


@jit()
def _watch_saturation(history: np.ndarray, counters: np.ndarray, window: int, saturated: bool,
                      share: float, info: np.ndarray) -> int:
    """Push this sample into the ring of the last `window` samples; SATURATED when at least
    `share` of a full window is saturated."""
    if counters[5] == window:
        counters[4] -= int(history[counters[6]])
    history[counters[6]] = 1.0 if saturated else 0.0
    counters[6] = (counters[6] + 1) % window
    counters[5] = min(counters[5] + 1, window)
    counters[4] += 1 if saturated else 0
    info[2] = counters[4]
    if counters[5] == window and counters[4] >= share * window:
        return SATURATED
    return RUNNING


if compiled.ENABLED:
    _A, _I, _T = compiled.ARRAY, compiled.INT_ARRAY, compiled.TABLE
    _I32 = compiled.types.int32[::1]
    _compiled_run_samples = jit(compiled.types.int64(
        compiled.KERNEL_TYPE, _A, _A, compiled.PLANT_STEP_TYPE, _I, _A, _T, _A, _A, _A, _A,
        _I, _A, _A, _T, _A, _A, _I, _A, _T, _T, _A, _I, _A, _A, _I32, _I32, _A,
        compiled.types.int64))(run_samples)
else:  # pragma: no cover - exercised with NUMBA_DISABLE_JIT=1
    _compiled_run_samples = None


def python_update(controller: Controller) -> Callable:
    """A plain-Python controller in the kernel calling convention, for the Python loop."""
    keys = controller.telemetry_keys

    def update(params: np.ndarray, state: np.ndarray, measurement: np.ndarray,
               telemetry: np.ndarray) -> float:
        command = controller.update(Measurement(*measurement.tolist()))
        telemetry[:] = [controller.telemetry[key] for key in keys]
        return command

    return update


def _engine(controller: Controller) -> tuple[Callable, ControllerKernel]:
    """(loop, kernel): compiled with a compiled kernel, else the Python loop."""
    kernel = controller.kernel()
    if kernel is not None and compiled.ENABLED:
        return compiled.ready(_compiled_run_samples), kernel
    if kernel is None:
        kernel = ControllerKernel(python_update(controller), np.zeros(0), np.zeros(0))
    return run_samples, kernel


@dataclass
class Plant:
    """A plant for the loop (module docstring): its step function and constants, its state
    arrays in MuJoCo's coordinates, `failed` (int32[1], > 0 once its numerics failed: the run
    stops as unstable), the voltage the drive holds at t = 0, and `running()`, a context
    manager around the run that yields its callbacks.WarningLog. `owners` keeps alive what the
    raw addresses in `ints` point into. `drive`: a program tool's online table (None: the
    profile's tool). `model`: the model the arrays belong to when it is not the bench's own (a
    tool coupled to it: the bench's joints keep their indices, more follow). `end_sample(period)`
    of a plant whose tool decides when it is done (a program without `drive`): the control
    sample at which the run ends, None while it goes on; `hold_s` the standstill it keeps after
    the tool stopped (the run's chunks are shorter, so the end is seen in time)."""

    step: Callable
    ints: np.ndarray
    reals: np.ndarray
    table: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    clock: np.ndarray
    failed: np.ndarray
    held_V: float
    running: Callable[[], contextlib.AbstractContextManager[callbacks.WarningLog]]
    owners: tuple = ()
    drive: ProgramDrive | None = None
    model: mujoco.MjModel | None = None
    end_sample: Callable[[float], int | None] | None = None
    hold_s: float = 0.0


def n_control_samples(bench: Bench) -> int:
    """Control samples of a run: enough periods to cover the whole profile (with a program
    tool: the longest the program can last; with a nutrunner run by a program: that or the
    profile, whichever is longer)."""
    period_s = bench.run.substeps() * bench.run.timestep_s
    duration = bench.profile.duration_s
    tool = bench.nutrunner
    if tool is not None and tool.program is not None:
        duration = max(duration, tool.program.longest_run_s() + tool.hold_s)
    return math.ceil(duration / period_s - 1e-9)


def program_drive(bench: Bench) -> ProgramDrive | None:
    """The online tool table of a program tool's run (None for the profile's tool)."""
    if bench.tool is None:
        return None
    run = bench.run
    return ProgramDrive(bench.tool, bench.law, bench.screw_inertia_kgm2, run.timestep_s,
                        run.substeps(), n_control_samples(bench) * run.substeps())


def mujoco_plant(bench: Bench) -> Plant:
    """MuJoCo integrating the MJCF (`mujoco_step`): a copy of the model with the run's step and
    integrator, the tool drive, the compiled (or Python) circuit callback, at rest (preloaded)."""
    train, run = bench.drivetrain, bench.run
    model = copy.deepcopy(train.model)
    model.opt.timestep = run.timestep_s
    model.opt.integrator = INTEGRATORS[run.integrator]
    # The loop reads the sensors from the state itself: MuJoCo's sensor stage never runs.
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    n_steps = n_control_samples(bench) * run.substeps()
    plant = train.parameters()
    circuit = ArmatureCircuit(plant.resistance_ohm, plant.inductance_H,
                              plant.torque_constant_Nm_per_A, plant.voltage_limit_V)
    online = program_drive(bench)
    drive = callbacks.ToolDrive(model, train.tool_joint, bench.profile, n_steps,
                                table=None if online is None else online.table)
    d = mujoco.MjData(model)
    layout = mjlayout.derive(model)
    held = initial_state(bench, d)
    drive.start(d)
    motor = train.motor_actuator
    ints = np.array([mjlayout.function_address("mj_step"), model._address, d._address,
                     d.ctrl[motor:].ctypes.data, d.qfrc_applied[drive.dof:].ctypes.data,
                     drive.qpos, drive.dof], dtype=np.int64)
    clock = mjlayout.scalar_view(d._address + layout.data_time, ctypes.c_double)
    failed = mjlayout.scalar_view(
        d._address + layout.warning_number
        + layout.warning_stride * int(mujoco.mjtWarning.mjWARN_BADQACC), ctypes.c_int32)
    act_dyn = _circuit_callback(motor, circuit, layout)

    @contextlib.contextmanager
    def running() -> Iterator[callbacks.WarningLog]:
        with callbacks.installed(act_dyn=act_dyn) as warnings, \
                compiled.python_call(*ints[:3], lambda: mujoco.mj_step(model, d)):
            yield warnings

    step_function, reals = mujoco_step, np.array([drive.inertia_kgm2, drive.wn])
    if online is not None:
        step_function = mujoco_program_step
        spring = tendon_coefficients(model, train.spring_tendon)  # hinges: dof = qpos
        ints = np.append(ints, len(spring))
        reals = online.placed_after(np.concatenate(
            [reals, [train.parameters().spring_stiffness_Nm_per_rad], spring]))
    step = compiled.ready(step_function) if compiled.ENABLED else step_function
    return Plant(step=step, ints=ints, reals=reals,
                 table=drive.table, qpos=d.qpos, qvel=d.qvel, act=d.act, clock=clock,
                 failed=failed, held_V=held, running=running, owners=(model, d), drive=online)


def simulate(bench: Bench, listener: Listener | None = None,
             chunk_samples: int = 200) -> Trace:
    """Run the bench through the whole tool profile on MuJoCo and return its trace.

    `listener`, if given, receives the trace in chunks of `chunk_samples` control samples while
    the run goes on (for live streaming), and the remainder at the end."""
    if bench.nutrunner is not None:
        from jointsim.engines.nutrunner import simulate_nutrunner  # it builds on this module

        return simulate_nutrunner(bench, listener, chunk_samples)[0]
    return run_plant(bench, mujoco_plant(bench), listener, chunk_samples)


def run_plant(bench: Bench, plant: Plant, listener: Listener | None = None,
              chunk_samples: int = 200) -> Trace:
    """Run the loop on `plant` through the whole tool profile and return the trace (see
    `simulate`)."""
    train, run = bench.drivetrain, bench.run
    model = train.model if plant.model is None else plant.model
    substeps = run.substeps()
    n_samples = n_control_samples(bench)
    parameters = train.parameters()
    spring_coef = tendon_coefficients(model, train.spring_tendon)  # hinges: dof = qpos
    k_s = parameters.spring_stiffness_Nm_per_rad
    window = round(run.limit_cycle_window_s * run.control_rate_Hz)
    rec = _Recorder(n_samples, substeps, model.nq, model.nv, bench.controller.telemetry_keys,
                    window)
    rec.held[0] = plant.held_V
    bench.controller.reset()
    loop, kernel = _engine(bench.controller)
    sensors = _sensor_sources(train, model)
    setup = np.array([substeps, run.delay_samples, n_samples, sensors["rotor_qpos"],
                      sensors["rotor_dof"], train.current_act, window], dtype=np.int64)
    reals = np.array([k_s, parameters.voltage_limit_V, run.divergence_error_Nm,
                      train.transducer_stiffness_Nm_per_rad, sensors["length0"],
                      SATURATED_SHARE])
    draws = bench.sensors.draws(n_samples)
    drive = plant.drive
    ideal_at_samples = _ideal_torque_at(bench, n_samples * substeps, substeps) if drive is None \
        else drive.ideal_at_samples
    telemetry = np.zeros(len(bench.controller.telemetry_keys))
    controller_state = kernel.initial_state.copy()
    status, message = "completed", ""
    chunk = chunk_samples if listener is not None else COMPILED_CHUNK_SAMPLES
    period_s = substeps * run.timestep_s
    end_sample = drive.end_sample if drive is not None else plant.end_sample
    if end_sample is not None:  # the run ends with the program: see it before the hold is over
        hold_s = drive.tool.hold_s if drive is not None else plant.hold_s
        chunk = min(chunk, max(1, math.floor(hold_s / period_s)))
    controller_params = kernel.params.copy()  # an adaptation changes this run's copy only
    adapt_at = bench.controller.adaptation_sample()
    wall_start = time.perf_counter()
    with plant.running() as warnings:
        try:
            ended, sent = RUNNING, 0
            while ended == RUNNING:
                stop = min(setup[_N_SAMPLES], rec.counters[0] + chunk)
                if adapt_at is not None and rec.counters[0] < adapt_at:
                    stop = min(stop, adapt_at)
                ended = loop(kernel.update, controller_params, controller_state, plant.step,
                             plant.ints, plant.reals, plant.table, plant.qpos, plant.qvel,
                             plant.act, plant.clock, setup, reals, bench.sensors.form, draws,
                             ideal_at_samples, spring_coef, sensors["transducer_qpos"],
                             sensors["transducer_coef"], rec.fine, rec.control, telemetry,
                             rec.counters, rec.held, rec.saturated, warnings.raised,
                             plant.failed, rec.info, stop)
                if ended == RUNNING and rec.counters[0] == adapt_at:
                    _adapt(bench.controller, rec, controller_params)
                if end_sample is not None:
                    _end_with_the_program(end_sample, setup, rec.counters, period_s)
                if ended == RUNNING and listener is not None:
                    sent = _send_chunk(listener, bench, rec, spring_coef, k_s, sent, drive=drive)
            status, message = _ending(ended, rec.info, warnings, run,
                                      parameters.voltage_limit_V, window)
        except KeyboardInterrupt:
            status, message = "interrupted", "interrupted by the user"
        except Exception as exc:  # noqa: BLE001 - any failure keeps the partial trace
            status, message = "failed", f"{type(exc).__name__}: {exc}"
    if listener is not None:
        _send_chunk(listener, bench, rec, spring_coef, k_s, sent, status, message, drive)
    trace = _build_trace(bench, rec, spring_coef, k_s, status, message, drive=drive)
    trace.extra["wall_time_s"] = time.perf_counter() - wall_start
    trace.extra["adaptation"] = dict(bench.controller.adaptation)
    return trace


def _adapt(controller: Controller, rec: _Recorder, params: np.ndarray) -> None:
    """Hand the controller the samples so far; the loop goes on with the parameters it
    returns (a Python controller's own are changed by `adapt` itself)."""
    new = controller.adapt(rec.control[:rec.counters[0], :6])
    if new is not None and params.size:
        params[:] = new


def _end_with_the_program(end_sample: Callable[[float], int | None], setup: np.ndarray,
                          counters: np.ndarray, period_s: float) -> None:
    """Once the program has stopped the tool, the run ends after the hold: the loop completes
    at that sample (the chunks are shorter than the hold, so it is still ahead)."""
    end = end_sample(period_s)
    if end is not None:
        setup[_N_SAMPLES] = min(setup[_N_SAMPLES], max(end, counters[0]))


def _circuit_callback(actuator: int, circuit: ArmatureCircuit, layout: mjlayout.Layout):
    """The compiled circuit callback, or its Python twin when nothing is compiled."""
    if compiled.ENABLED:
        return callbacks.compiled_circuit_dynamics(actuator, layout)
    return callbacks.circuit_dynamics(actuator, circuit)


def _sensor_sources(train: Drivetrain, model: mujoco.MjModel) -> dict:
    """Where the loop reads each sensor in the state: the joint of `motor_angle` and
    `motor_speed`, and the transducer tendon's joints, coefficients (in MuJoCo's order, so the
    sum is the tendon length bit for bit) and rest length."""
    adr = train.sensor_adr
    sensor_of = {int(model.sensor_adr[s]): s for s in range(model.nsensor)}
    angle_joint = int(model.sensor_objid[sensor_of[adr["motor_angle"]]])
    speed_joint = int(model.sensor_objid[sensor_of[adr["motor_speed"]]])
    tendon = train.transducer_tendon
    wraps = range(int(model.tendon_adr[tendon]),
                  int(model.tendon_adr[tendon] + model.tendon_num[tendon]))
    return {"rotor_qpos": int(model.jnt_qposadr[angle_joint]),
            "rotor_dof": int(model.jnt_dofadr[speed_joint]),
            "transducer_qpos": np.array([model.jnt_qposadr[model.wrap_objid[w]] for w in wraps],
                                        dtype=np.int64),
            "transducer_coef": np.array([model.wrap_prm[w] for w in wraps]),
            "length0": float(model.tendon_lengthspring[tendon, 0])}


def _ending(ended: int, info: np.ndarray, warnings: list[str], run: RunSettings,
            limit_V: float, window: int) -> tuple[str, str]:
    """The run's status and message from how `run_samples` ended."""
    at = f"t = {info[0]:.6f} s"
    if ended == UNSTABLE:
        said = f" (MuJoCo: {warnings[0].strip()})" if warnings else ""
        return "diverged", f"unstable physics at {at}{said}"
    if ended == BEYOND_BOUND:
        return "diverged", (f"torque error {info[1]:.1f} Nm beyond the divergence bound "
                            f"{run.divergence_error_Nm:g} Nm at {at}")
    if ended == SATURATED:
        return "diverged", (f"saturated limit cycle: the voltage command was at the "
                            f"{limit_V:g} V limit in {int(info[2])} of the last {window} "
                            f"samples up to {at}")
    return "completed", ""


def _send_chunk(listener: Listener, bench: Bench, rec: _Recorder, spring_coef: np.ndarray,
                k_s: float, start: int, status: str = "running", message: str = "",
                drive: ProgramDrive | None = None) -> int:
    """Give the listener the physics steps from `start` on; return where the next chunk starts."""
    end = rec.n_fine
    if end > start:
        listener(_build_trace(bench, rec, spring_coef, k_s, status, message, start, drive))
    return end


def _ideal_torque_at(bench: Bench, n_steps: int, substeps: int) -> np.ndarray:
    """T_ideal on the profile at every control instant (Nm), for the divergence check."""
    times = np.arange(0, n_steps + 1, substeps) * bench.run.timestep_s
    angle, _, accel = bench.profile.sample(times)
    return ideal_torque(bench.law, bench.screw_inertia_kgm2, angle, accel)


def _tool_accel(bench: Bench, time_s: np.ndarray, speed_rad_s: np.ndarray) -> np.ndarray:
    """The tool's acceleration (rad/s^2): the profile's for the speed source, the derivative
    of the simulated speed for a dynamic tool."""
    if bench.nutrunner is None:
        return bench.profile.sample(time_s)[2]
    if len(time_s) < 2:
        return np.zeros_like(time_s)
    return np.gradient(speed_rad_s, time_s)


def _build_trace(bench: Bench, rec: _Recorder, spring_coef: np.ndarray, k_s: float,
                 status: str, message: str, start: int = 0,
                 drive: ProgramDrive | None = None) -> Trace:
    """The trace of physics steps [start, n_fine) and of the control samples among them (with a
    program tool, its columns too: `program_columns`)."""
    train = bench.drivetrain
    n = rec.n_fine
    qpos, qvel, t = rec.qpos[start:n], rec.qvel[start:n], rec.time[start:n]
    if drive is None:
        accel = _tool_accel(bench, t, qvel[:, train.tool_dof])
    else:
        accel = drive.table[ACCEL, start:n]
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
    events = bench.profile.events()
    if drive is not None:
        fine.update(program_columns(drive, start, n, int(rec.counters[1])))
        events = drive.outcome().events()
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
    trace = Trace(fine=fine, control=control, control_index=samples * substeps - start,
                  qpos=qpos, events=events, status=status, message=message)
    if drive is not None and start == 0 and n > 0:
        trace.windows, trace.tool_results = drive.judged(bench.law, t, tool_angle,
                                                         fine["spring_torque_Nm"])
    return trace


def program_columns(drive: ProgramDrive, start: int, end: int, decided: int
                    ) -> dict[str, np.ndarray]:
    """A program tool's signals at physics steps [start, end): its step (index from 0; the
    number of steps once the program is over), the speed reference (rad/s) and the torque the
    tool felt (Nm). Rows from `decided` on (the state after the run's last step, which no
    drive step saw) repeat the last decided one."""
    columns = {}
    for name, row in (("program_step", STEP), ("tool_speed_reference_rad_s", REFERENCE),
                      ("tool_felt_torque_Nm", FELT)):
        values = drive.table[row, start:end].copy()
        if 0 < decided < end:
            values[max(decided - start, 0):] = drive.table[row, decided - 1]
        columns[name] = values
    return columns
