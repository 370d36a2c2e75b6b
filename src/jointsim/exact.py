"""The exact engine (`[run] engine = "exact"`): the bench's affine model, stepped exactly.

The plant is `linearise.affine_bench`, x' = A x + B v + E [theta_t, w_t] + f0, taken from the MJCF
by MuJoCo itself (every mass, tendon, gear and the armature circuit). Over one physics step of
length h the drive holds the voltage and the tool follows its profile, whose acceleration is
constant within a segment, so theta_t is quadratic in time. The augmented state
z = [x, theta_t, w_t, a_t, v, 1] then obeys the autonomous linear z' = M z, and expm(M h) is the
exact step:

    x[k+1] = Phi x[k] + gamma v[k] + g[k]

where g[k], the tool's (and f0's) contribution over step k, is computed once from the profile. A
step that straddles a segment boundary is the composition of the exact maps of its pieces, so the
engine is exact for the profile (the MuJoCo engine's tool drive applies the step's mean
acceleration there instead). What is left is rounding. The voltage clamp is exact too: the applied
voltage is clamped before it is held.

Sensors (the same seeded noise draws in the same order), controller, delay, health checks and the
Trace are the MuJoCo engine's (simulation.py). A drivetrain that is not linear
(`linearise.linearity`) is refused.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
import scipy.linalg

from .circuit import ArmatureCircuit
from .drivetrain import Drivetrain, tendon_coefficients
from .errors import ModelError
from .linearise import AffineBench, linearity
from .simulation import (
    Bench,
    Listener,
    _build_trace,
    _ideal_torque_at,
    _Recorder,
    _SaturationWatch,
    _send_chunk,
    check_divergence,
    initial_state,
    n_control_samples,
)
from .tool import SpeedProfile
from .trace import Trace


def linear_model(train: Drivetrain) -> AffineBench:
    """The drivetrain's affine model; a drivetrain that is not linear is refused (one line
    naming the file and why)."""
    verdict = linearity(train)
    if not verdict.linear:
        raise ModelError(f"{train.source}: run.engine = \"exact\" needs a linear drivetrain, but "
                         f"this one has {verdict.reason()}; use run.engine = \"mujoco\"")
    return verdict.model


def _augmented(bench: AffineBench) -> np.ndarray:
    """M of z' = M z, z = [x, theta_t, w_t, a_t, v, 1]: the tool's angle and speed integrate its
    (piecewise constant) acceleration, the voltage and the constant 1 stay put."""
    nx = len(bench.A)
    M = np.zeros((nx + 5, nx + 5))
    M[:nx, :nx] = bench.A
    M[:nx, nx:nx + 2] = bench.E
    M[:nx, nx + 3] = bench.B
    M[:nx, nx + 4] = bench.f0
    M[nx, nx + 1] = 1.0
    M[nx + 1, nx + 2] = 1.0
    return M


@dataclass(frozen=True)
class ExactPlant:
    """The exactly discretised bench over n_steps physics steps of `timestep_s`.

    x[k+1] = phi @ x[k] + gamma * v[k] + forcing[k]; x = [bench qpos, bench qvel, current];
    tool_angle_rad / tool_speed_rad_s: the profile at every step start k h (n_steps + 1)."""

    phi: np.ndarray
    gamma: np.ndarray
    forcing: np.ndarray
    tool_angle_rad: np.ndarray
    tool_speed_rad_s: np.ndarray
    bench_dofs: np.ndarray
    timestep_s: float


def _straddled_pieces(boundaries: np.ndarray, h: float, n_steps: int
                      ) -> list[tuple[int, float, float]]:
    """(step k, piece start, piece end) of every constant-acceleration piece of the steps that
    contain segment boundaries strictly inside, in time order."""
    pieces = []
    for k in np.unique(np.floor(boundaries / h).astype(int)):
        start, end = k * h, (k + 1) * h
        inside = boundaries[(boundaries > start) & (boundaries < end)]
        if 0 <= k < n_steps and inside.size:
            cuts = [start, *inside, end]
            pieces += [(int(k), a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    return pieces


def discretise(bench: AffineBench, profile: SpeedProfile, timestep_s: float,
               n_steps: int) -> ExactPlant:
    """The exact step map of `bench` and the tool forcing of every step of the profile. Every
    matrix exponential (the step's and those of the pieces of straddled steps) is one batched
    call: small LAPACK calls one at a time cost milliseconds each on a loaded machine."""
    nx, h = len(bench.A), timestep_s
    M = _augmented(bench)
    boundaries = np.array([s.end_s for s in profile.segments])
    pieces = _straddled_pieces(boundaries, h, n_steps)
    durations = np.array([h] + [b - a for _, a, b in pieces])
    maps = scipy.linalg.expm(M * durations[:, None, None])[:, :nx]
    step = maps[0]
    times = np.arange(n_steps + 1) * h
    angle, speed, accel = profile.sample(times)
    forcing = np.column_stack([angle[:-1], speed[:-1], accel[:-1]]) @ step[:, nx:nx + 3].T + \
        step[:, nx + 4]
    for (k, start, _), piece in zip(pieces, maps[1:], strict=True):
        # what the earlier pieces of step k left, carried on by this piece's exact map
        carried = piece[:, :nx] @ forcing[k] if start > k * h else 0.0
        forcing[k] = carried + piece[:, nx:nx + 3] @ np.array(profile.state_at(start)) + \
            piece[:, nx + 4]
    return ExactPlant(phi=step[:, :nx], gamma=step[:, nx + 3], forcing=forcing,
                      tool_angle_rad=angle, tool_speed_rad_s=speed,
                      bench_dofs=bench.bench_dofs, timestep_s=h)


@dataclass(frozen=True)
class _PeriodMaps:
    """One control period of `substeps` steps at a held voltage, all steps at once:
    X[j] = powers[j] @ x + per_volt[j] * v + tool[p, j] for the j+1-th step of period p."""

    powers: np.ndarray
    per_volt: np.ndarray
    tool: np.ndarray


def _period_maps(plant: ExactPlant, substeps: int) -> _PeriodMaps:
    nx = len(plant.phi)
    powers = np.zeros((substeps, nx, nx))
    per_volt = np.zeros((substeps, nx))
    forcing = plant.forcing.reshape(-1, substeps, nx)
    tool = np.zeros_like(forcing)
    power, volt, accumulated = np.eye(nx), np.zeros(nx), np.zeros(forcing[:, 0].shape)
    for j in range(substeps):
        power = plant.phi @ power
        volt = plant.phi @ volt + plant.gamma
        accumulated = accumulated @ plant.phi.T + forcing[:, j]
        powers[j], per_volt[j], tool[:, j] = power, volt, accumulated
    return _PeriodMaps(powers=powers.reshape(-1, nx), per_volt=per_volt.ravel(), tool=tool)


class _Readout:
    """What the bench's sensors and the health check read from x and the tool angle: the
    transducer tendon's torque (stiffness x (length - rest length), as the MuJoCo sensor) and
    the spring's (k_s x length, as the trace)."""

    def __init__(self, train: Drivetrain, k_s: float):
        m, bench = train.model, train.bench_dofs
        tool = train.tool_dof
        n = len(bench)
        self.current, self.angle = 2 * n, int(np.flatnonzero(bench == train.rotor_dof)[0])
        self.speed = n + self.angle
        transducer = tendon_coefficients(m, train.transducer_tendon)
        stiffness = train.transducer_stiffness_Nm_per_rad
        self.transducer = stiffness * transducer[bench]
        self.transducer_tool = stiffness * transducer[tool]
        self.transducer_rest = stiffness * m.tendon_lengthspring[train.transducer_tendon, 0]
        spring = tendon_coefficients(m, train.spring_tendon)
        self.spring, self.spring_tool = k_s * spring[bench], k_s * spring[tool]
        self.n = n

    def transducer_Nm(self, x: np.ndarray, tool_angle_rad: float) -> float:
        return float(self.transducer @ x[:self.n] + self.transducer_tool * tool_angle_rad
                     - self.transducer_rest)

    def spring_Nm(self, x: np.ndarray, tool_angle_rad: float) -> float:
        return float(self.spring @ x[:self.n] + self.spring_tool * tool_angle_rad)


def _fill(rec: _Recorder, states: np.ndarray, plant: ExactPlant, start: int, end: int) -> None:
    """Copy the states of steps [start, end) into the recorder's MuJoCo-shaped buffers."""
    n = len(plant.bench_dofs)
    rec.qpos[start:end, plant.bench_dofs] = states[start:end, :n]
    rec.qvel[start:end, plant.bench_dofs] = states[start:end, n:2 * n]
    rec.current[start:end] = states[start:end, 2 * n]
    rec.n_fine = end


def simulate_exact(bench: Bench, listener: Listener | None = None,
                   chunk_samples: int = 200) -> Trace:
    """`simulation.simulate` on the exact plant: the same sampling, noise, controller, delay,
    health checks and trace; the drivetrain must be linear (refused otherwise)."""
    train, run = bench.drivetrain, bench.run
    model = linear_model(train)
    substeps, h = run.substeps(), run.timestep_s
    n_samples = n_control_samples(bench)
    n_steps = n_samples * substeps
    plant_params = train.parameters()
    circuit = ArmatureCircuit(plant_params.resistance_ohm, plant_params.inductance_H,
                              plant_params.torque_constant_Nm_per_A,
                              plant_params.voltage_limit_V)
    plant = discretise(model, bench.profile, h, n_steps)
    maps = _period_maps(plant, substeps)
    k_s = plant_params.spring_stiffness_Nm_per_rad
    readout = _Readout(train, k_s)
    spring_coef = tendon_coefficients(train.model, train.spring_tendon)
    ideal_at_samples = _ideal_torque_at(bench, n_steps, substeps)
    d = mujoco.MjData(train.model)
    held = initial_state(bench, d)
    bench.controller.reset()
    rec = _Recorder(n_samples, substeps, train.model.nq, train.model.nv,
                    bench.controller.telemetry_keys)
    rec.time[:] = np.concatenate([[0.0], np.cumsum(np.full(n_steps, h))])  # as MuJoCo sums
    rec.qpos[:, train.tool_qpos] = plant.tool_angle_rad
    rec.qvel[:, train.tool_dof] = plant.tool_speed_rad_s
    nx = len(plant.phi)
    states = np.zeros((n_steps + 1, nx))
    states[0] = np.concatenate([d.qpos[plant.bench_dofs], d.qvel[plant.bench_dofs],
                                [d.act[train.current_act]]])
    saturation = _SaturationWatch(plant_params.voltage_limit_V,
                                  round(run.limit_cycle_window_s * run.control_rate_Hz))
    status, message, done, sent = "completed", "", 0, 0
    wall_start = time.perf_counter()
    try:
        x = states[0]
        for sample in range(n_samples):
            k = sample * substeps
            measurement = bench.sensors.measure(
                rec.time[k], x[readout.current], x[readout.angle], x[readout.speed],
                readout.transducer_Nm(x, plant.tool_angle_rad[k]))
            command = bench.controller.update(measurement)
            if run.delay_samples == 0:
                held = command
            rec.sample(measurement, command, bench.controller.telemetry)
            applied = circuit.clamp(held)
            rec.voltage[k:k + substeps] = applied
            block = maps.powers @ x + maps.per_volt * applied + maps.tool[sample].ravel()
            states[k + 1:k + substeps + 1] = block.reshape(substeps, nx)
            done = k + substeps
            x = states[done]
            held = command
            error = readout.spring_Nm(x, plant.tool_angle_rad[done]) - \
                ideal_at_samples[sample + 1]
            status, message = check_divergence(rec.time[done], error, run.divergence_error_Nm,
                                                unstable=not np.all(np.isfinite(x)))
            if status == "completed":
                status, message = saturation.check(command, rec.time[done])
            if status != "completed":
                break
            if listener is not None and (sample + 1) % chunk_samples == 0:
                _fill(rec, states, plant, sent, done)
                sent = _send_chunk(listener, bench, rec, spring_coef, k_s, sent)
        rec.voltage[done] = circuit.clamp(held)
    except KeyboardInterrupt:
        status, message = "interrupted", "interrupted by the user"
    except Exception as exc:  # noqa: BLE001 - any failure keeps the partial trace
        status, message = "failed", f"{type(exc).__name__}: {exc}"
    _fill(rec, states, plant, 0, done + 1)
    if listener is not None:
        _send_chunk(listener, bench, rec, spring_coef, k_s, sent, status, message)
    trace = _build_trace(bench, rec, spring_coef, k_s, status, message)
    trace.extra["wall_time_s"] = time.perf_counter() - wall_start
    return trace

