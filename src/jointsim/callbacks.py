"""MuJoCo callbacks for one run: the armature circuit, the prescribed tool, the screw law, sensors.

MuJoCo's callbacks are process-global. `installed` is the only place that sets them: it refuses to
install over callbacks someone else left, and it always removes its own, even on an exception.
Models must be compiled before entering it (compiling with a Python callback installed fails).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import mujoco
import numpy as np

from .circuit import ArmatureCircuit
from .drivetrain import dof_inertia
from .screw import JointLaw
from .tool import SpeedProfile

_SETTERS = {
    "act_dyn": (mujoco.set_mjcb_act_dyn, mujoco.get_mjcb_act_dyn),
    "passive": (mujoco.set_mjcb_passive, mujoco.get_mjcb_passive),
    "sensor": (mujoco.set_mjcb_sensor, mujoco.get_mjcb_sensor),
}


class CallbackConflict(RuntimeError):
    """Callbacks are already installed in this process (another run is in progress)."""


@contextlib.contextmanager
def installed(**callbacks: Callable | None) -> Iterator[list[str]]:
    """Install the given MuJoCo callbacks (act_dyn, passive, sensor) for the duration of a block.

    Yields the list of MuJoCo warnings raised inside the block: they are collected instead of
    being printed and appended to MUJOCO_LOG.TXT in the working directory."""
    wanted = {name: fn for name, fn in callbacks.items() if fn is not None}
    busy = [name for name, (_, get) in _SETTERS.items() if get() is not None]
    if busy:
        raise CallbackConflict(f"MuJoCo callbacks already installed: {', '.join(busy)}")
    warnings: list[str] = []
    previous_warning = mujoco.get_mju_user_warning()
    try:
        mujoco.set_mju_user_warning(warnings.append)
        for name, fn in wanted.items():
            _SETTERS[name][0](fn)
        yield warnings
    finally:
        for name in wanted:
            _SETTERS[name][0](None)
        mujoco.set_mju_user_warning(previous_warning)


def circuit_dynamics(actuator: int, circuit: ArmatureCircuit) -> Callable:
    """mjcb_act_dyn for the motor actuator: returns di/dt from the raw ctrl (voltage)."""

    adr = None
    rate = circuit.current_rate

    def act_dyn(m: mujoco.MjModel, d: mujoco.MjData, i: int) -> float:
        nonlocal adr
        if i != actuator:
            return 0.0
        if adr is None:
            adr = int(m.actuator_actadr[i])
        return rate(d.ctrl[i], d.act[adr], d.actuator_velocity[i])

    return act_dyn


TOOL_ARMATURE_KGM2 = 1.0e3
"""Added to the tool dof so that forces from the drivetrain barely disturb the prescribed motion."""


class ToolDrive:
    """Makes a hinge follow a speed profile: an ideal speed source.

    Before each physics step the tool dof gets the applied force (inertia with TOOL_ARMATURE_KGM2
    added) x (the step's mean profile acceleration + a stiff correction towards the exact angle
    and speed). The mean acceleration makes the speed exact at every step end even across the
    profile's acceleration jumps; the spring or screw cannot slow the tool, the source supplies
    whatever torque it takes. The profile is sampled once on the step grid, not in the loop."""

    def __init__(self, model: mujoco.MjModel, joint: int, profile: SpeedProfile,
                 n_steps: int, correction_hz: float = 2000.0):
        self.dof = int(model.jnt_dofadr[joint])
        self.qpos = int(model.jnt_qposadr[joint])
        model.dof_armature[self.dof] += TOOL_ARMATURE_KGM2
        mujoco.mj_setConst(model, mujoco.MjData(model))  # armature is baked into constants
        self.inertia_kgm2 = dof_inertia(model, self.dof)
        h = model.opt.timestep
        self.angle_rad, self.speed_rad_s, _ = profile.sample(np.arange(n_steps + 1) * h)
        self.mean_accel = np.diff(self.speed_rad_s) / h
        self.wn = 2.0 * np.pi * correction_hz

    def start(self, d: mujoco.MjData) -> None:
        """Put the tool exactly on the profile's initial angle and speed."""
        d.qpos[self.qpos] = self.angle_rad[0]
        d.qvel[self.dof] = self.speed_rad_s[0]

    def apply(self, d: mujoco.MjData, step: int) -> None:
        """Set the tool force for physics step number `step` (from t = step * timestep)."""
        wn = self.wn
        correction = (wn * wn * (self.angle_rad[step] - d.qpos[self.qpos])
                      + 2.0 * wn * (self.speed_rad_s[step] - d.qvel[self.dof]))
        d.qfrc_applied[self.dof] = self.inertia_kgm2 * (self.mean_accel[step] + correction)


def screw_law_force(dof: int, qpos: int, law: JointLaw) -> Callable:
    """mjcb_passive applying a screw-joint law to a hinge: it resists with T(theta) (Nm)."""

    def passive(m: mujoco.MjModel, d: mujoco.MjData) -> None:
        d.qfrc_passive[dof] -= float(law.torque(d.qpos[qpos]))

    return passive


def bench_sensors(current_sensor: tuple[int, int], torque_sensor: tuple[int, int, float]
                  ) -> Callable:
    """mjcb_sensor filling the bench's <user> sensors.

    current_sensor = (sensordata address, actuator activation address): the armature current (A).
    torque_sensor = (sensordata address, tendon id, stiffness Nm/rad): the transducer torque (Nm),
    stiffness times the tendon's twist."""
    cur_adr, act_adr = current_sensor
    torque_adr, tendon, stiffness = torque_sensor

    def sensor(m: mujoco.MjModel, d: mujoco.MjData, stage: int) -> None:
        if stage == mujoco.mjtStage.mjSTAGE_POS:
            twist = d.ten_length[tendon] - m.tendon_lengthspring[tendon, 0]
            d.sensordata[torque_adr] = stiffness * twist
        elif stage == mujoco.mjtStage.mjSTAGE_VEL:
            d.sensordata[cur_adr] = d.act[act_adr]

    return sensor
