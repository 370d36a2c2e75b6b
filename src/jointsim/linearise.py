"""The linearised bench: the loaded MJCF with the tool held still, plus the armature circuit.

The state is x = [q (every bench joint, rad), w (their speeds, rad/s), i (armature current, A)],
the input is the drive voltage v (V), all as deviations from an operating point. The matrices
come from MuJoCo itself: central finite differences of `mj_forward` with jointsim's circuit
callback installed, so whatever the file contains (extra masses, couplings, a gear, damping) is in
the model and nothing is re-derived in Python. "Tool held" means qacc_tool = 0: the bench
accelerations solve M_bb qacc_b = qfrc_smooth_b, which is exact also for coupled inertias.

Outputs: current_A, motor_angle_rad, motor_speed_rad_s, spring_torque_Nm (what the transducer
reads: stiffness x length of the sensor's tendon) and tool_torque_Nm (stiffness x length of
tendon `spring`, the torque the tool feels).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from . import callbacks
from .circuit import ArmatureCircuit
from .drivetrain import Drivetrain, mass_matrix, read_parameters, stiffness_matrix
from .drivetrain import tendon_coefficients as _coefficients
from .errors import ModelError

if TYPE_CHECKING:
    import control

OUTPUTS = ("current_A", "motor_angle_rad", "motor_speed_rad_s", "spring_torque_Nm",
           "tool_torque_Nm")


@dataclass(frozen=True)
class OperatingPoint:
    """A static state of the bench holding a torque on the still tool.

    qpos: every joint's angle (rad; the tool at 0), current_A and voltage_V that hold it."""

    qpos: np.ndarray
    current_A: float
    voltage_V: float


def _joint_names(train: Drivetrain, dofs: np.ndarray) -> list[str]:
    m = train.model
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(m.dof_jntid[k])) for k in dofs]


def preload_state(train: Drivetrain, tool_torque_Nm: float) -> OperatingPoint:
    """The static equilibrium in which the spring gives `tool_torque_Nm` to the tool held at 0.

    Solves K_bb q_b = e_rotor tau for the motor torque tau on the rotor joint that makes the
    spring's torque the asked one; every intermediate mass sits where its tendons balance."""
    m = train.model
    plant = read_parameters(train)
    bench = train.bench_dofs
    rotor = int(np.flatnonzero(bench == train.rotor_dof)[0])
    unit = np.zeros(len(bench))
    unit[rotor] = 1.0
    per_Nm = np.linalg.solve(stiffness_matrix(m)[np.ix_(bench, bench)], unit)
    spring = _coefficients(m, train.spring_tendon)[bench] * plant.spring_stiffness_Nm_per_rad
    tau = tool_torque_Nm / float(spring @ per_Nm)
    qpos = np.zeros(m.nq)
    qpos[bench] = per_Nm * tau  # hinges only: dof index = qpos index
    current = tau / (plant.torque_constant_Nm_per_A * plant.gear_ratio)
    return OperatingPoint(qpos=qpos, current_A=current, voltage_V=plant.resistance_ohm * current)


class _HeldToolDynamics:
    """f(x, v) of the bench with the tool held, evaluated by MuJoCo."""

    def __init__(self, train: Drivetrain, point: OperatingPoint):
        self.model = copy.deepcopy(train.model)
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        self.data = mujoco.MjData(self.model)
        self.bench = train.bench_dofs
        self.motor = train.motor_actuator
        self.act = train.current_act
        self.point = point
        mass = mass_matrix(self.model)
        self.mass_bb = mass[np.ix_(self.bench, self.bench)]

    def __call__(self, x: np.ndarray, voltage: float) -> np.ndarray:
        m, d, n = self.model, self.data, len(self.bench)
        d.qpos[:] = self.point.qpos
        d.qvel[:] = 0.0
        d.qpos[self.bench] += x[:n]
        d.qvel[self.bench] = x[n:2 * n]
        d.act[self.act] = self.point.current_A + x[2 * n]
        d.ctrl[self.motor] = self.point.voltage_V + voltage
        mujoco.mj_forward(m, d)
        qacc = np.linalg.solve(self.mass_bb, d.qfrc_smooth[self.bench])
        return np.concatenate([x[n:2 * n], qacc, [d.act_dot[self.act]]])


def _jacobians(f: _HeldToolDynamics, n_states: int, scales: np.ndarray, v_scale: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Central differences; the steps are small against each variable's natural scale."""
    x0 = np.zeros(n_states)
    A = np.zeros((n_states, n_states))
    for j in range(n_states):
        step = np.zeros(n_states)
        step[j] = 1e-6 * scales[j]
        A[:, j] = (f(x0 + step, 0.0) - f(x0 - step, 0.0)) / (2.0 * step[j])
    h = 1e-6 * v_scale
    B = ((f(x0, h) - f(x0, -h)) / (2.0 * h)).reshape(-1, 1)
    return A, B


def _outputs(train: Drivetrain, n_states: int) -> np.ndarray:
    m, bench = train.model, train.bench_dofs
    n = len(bench)
    rotor = int(np.flatnonzero(bench == train.rotor_dof)[0])
    C = np.zeros((len(OUTPUTS), n_states))
    C[0, 2 * n] = 1.0
    C[1, rotor] = 1.0
    C[2, n + rotor] = 1.0
    transducer = _coefficients(m, train.transducer_tendon)[bench]
    C[3, :n] = train.transducer_stiffness_Nm_per_rad * transducer
    spring = _coefficients(m, train.spring_tendon)[bench]
    C[4, :n] = m.tendon_stiffness[train.spring_tendon] * spring
    return C


def held_tool_system(train: Drivetrain, tool_torque_Nm: float = 0.0) -> control.StateSpace:
    """The continuous-time linear bench model (python-control) with the tool held, about the
    static point holding `tool_torque_Nm`. States q_<joint>, w_<joint>, i; input voltage_V."""
    plant = read_parameters(train)
    point = preload_state(train, tool_torque_Nm)
    if abs(point.voltage_V) >= plant.voltage_limit_V:
        raise ModelError(f"{train.source}: holding {tool_torque_Nm:g} Nm needs "
                         f"{point.voltage_V:g} V, beyond the voltage limit")
    dynamics = _HeldToolDynamics(train, point)
    names = _joint_names(train, train.bench_dofs)
    n_states = 2 * len(names) + 1
    gear = plant.gear_ratio
    current_scale = plant.voltage_limit_V / plant.resistance_ohm
    torque_scale = plant.torque_constant_Nm_per_A * gear * current_scale
    angle_scale = torque_scale / plant.spring_stiffness_Nm_per_rad
    speed_scale = plant.voltage_limit_V / (plant.torque_constant_Nm_per_A * gear)
    scales = np.array([angle_scale] * len(names) + [speed_scale] * len(names) + [current_scale])
    circuit = ArmatureCircuit(plant.resistance_ohm, plant.inductance_H,
                              plant.torque_constant_Nm_per_A, plant.voltage_limit_V)
    with callbacks.installed(act_dyn=callbacks.circuit_dynamics(train.motor_actuator, circuit)):
        A, B = _jacobians(dynamics, n_states, scales, plant.voltage_limit_V)
    states = [f"q_{j}_rad" for j in names] + [f"w_{j}_rad_s" for j in names] + ["i_A"]
    import control  # only for the linear model: importing python-control costs about 1 s

    return control.ss(A, B, _outputs(train, n_states), np.zeros((len(OUTPUTS), 1)),
                      states=states, inputs=["voltage_V"], outputs=list(OUTPUTS),
                      name=train.model.names.split(b"\0", 1)[0].decode() or "bench")


@dataclass(frozen=True)
class Mode:
    """One pole pair (or real pole) of a linear model: natural frequency (Hz), damping ratio."""

    frequency_Hz: float
    damping_ratio: float


def modes(system: control.StateSpace) -> list[Mode]:
    """The poles as natural frequency and damping ratio, one entry per conjugate pair, ascending;
    a pole at the origin (the free rotor angle of a tool-free model) has frequency 0."""
    result = []
    for pole in np.linalg.eigvals(system.A):
        if pole.imag < 0.0:
            continue
        wn = abs(pole)
        zeta = -pole.real / wn if wn > 0 else 1.0
        result.append(Mode(frequency_Hz=wn / (2.0 * np.pi), damping_ratio=float(zeta)))
    return sorted(result, key=lambda mode: mode.frequency_Hz)
