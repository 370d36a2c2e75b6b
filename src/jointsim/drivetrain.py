"""Drivetrain MJCF files: load one, find the bench's elements by name, read its parameters.

The naming contract (models/README.md): joints `rotor` and `tool`, tendon `spring`, actuator
`motor` (dyntype user, activation = armature current), sensors `current`, `motor_angle`,
`motor_speed`, `spring_torque` (what the bench measures) and `tool_angle`, `tool_speed` (ground
truth). A new geometry is a new XML file that keeps these names.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from .errors import ModelError

MEASURED_SENSORS = ("current", "motor_angle", "motor_speed", "spring_torque")
TRUTH_SENSORS = ("tool_angle", "tool_speed")
INTEGRATORS = {
    "RK4": mujoco.mjtIntegrator.mjINT_RK4,
    "Euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
}


@dataclass(frozen=True)
class DrivetrainParameters:
    """The bench's physical parameters as read from the MJCF (SI units).

    rotor_inertia_kgm2 is the rotor dof's diagonal mass-matrix entry (body inertia plus armature)
    as reflected through the actuator gear; these are what a model-based controller is designed
    from."""

    spring_stiffness_Nm_per_rad: float
    rotor_inertia_kgm2: float
    rotor_damping_Nms_per_rad: float
    torque_constant_Nm_per_A: float
    resistance_ohm: float
    inductance_H: float
    voltage_limit_V: float
    gear_ratio: float = 1.0

    def scaled(self, **factors: float) -> DrivetrainParameters:
        """A copy with named parameters multiplied by factors (for model-error studies)."""
        values = dict(self.__dict__)
        for name, factor in factors.items():
            values[name] = values[name] * factor
        return DrivetrainParameters(**values)


def _require(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str, what: str,
             source: str) -> int:
    index = mujoco.mj_name2id(model, objtype, name)
    if index < 0:
        raise ModelError(f"{source}: no {what} named '{name}' (required by the jointsim naming "
                         f"contract, see models/README.md)")
    return index


@dataclass
class Drivetrain:
    """A compiled drivetrain with the indices of its named elements cached."""

    source: str
    model: mujoco.MjModel
    rotor_joint: int
    tool_joint: int
    spring_tendon: int
    motor_actuator: int
    sensor_adr: dict[str, int]

    @property
    def rotor_dof(self) -> int:
        return int(self.model.jnt_dofadr[self.rotor_joint])

    @property
    def tool_dof(self) -> int:
        return int(self.model.jnt_dofadr[self.tool_joint])

    @property
    def rotor_qpos(self) -> int:
        return int(self.model.jnt_qposadr[self.rotor_joint])

    @property
    def tool_qpos(self) -> int:
        return int(self.model.jnt_qposadr[self.tool_joint])

    @property
    def current_act(self) -> int:
        return int(self.model.actuator_actadr[self.motor_actuator])

    def parameters(self) -> DrivetrainParameters:
        return read_parameters(self)


def compile_model(path: Path) -> mujoco.MjModel:
    """Compile an MJCF file; must be called with no Python callback installed (STACK.md)."""
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        raise ModelError(f"{path}: MuJoCo could not load the model: {exc}") from None


def load_drivetrain(path: str | Path) -> Drivetrain:
    """Load a bench drivetrain MJCF and check it against the naming contract."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: drivetrain file not found")
    model = compile_model(path)
    src = str(path)
    obj = mujoco.mjtObj
    train = Drivetrain(
        source=src,
        model=model,
        rotor_joint=_require(model, obj.mjOBJ_JOINT, "rotor", "joint", src),
        tool_joint=_require(model, obj.mjOBJ_JOINT, "tool", "joint", src),
        spring_tendon=_require(model, obj.mjOBJ_TENDON, "spring", "tendon", src),
        motor_actuator=_require(model, obj.mjOBJ_ACTUATOR, "motor", "actuator", src),
        sensor_adr={
            name: int(model.sensor_adr[_require(model, obj.mjOBJ_SENSOR, name, "sensor", src)])
            for name in MEASURED_SENSORS + TRUTH_SENSORS
        },
    )
    _check_types(train)
    read_parameters(train)
    return train


def _check_types(train: Drivetrain) -> None:
    m, src = train.model, train.source
    for name in ("rotor", "tool"):
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if m.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ModelError(f"{src}: joint '{name}' must be a hinge")
    act = train.motor_actuator
    if m.actuator_dyntype[act] != mujoco.mjtDyn.mjDYN_USER or m.actuator_actnum[act] != 1:
        raise ModelError(f"{src}: actuator 'motor' must have dyntype=\"user\" and actdim=\"1\" "
                         f"(its activation is the armature current)")
    if m.actuator_gaintype[act] != mujoco.mjtGain.mjGAIN_FIXED or \
            m.actuator_biastype[act] != mujoco.mjtBias.mjBIAS_NONE:
        raise ModelError(f"{src}: actuator 'motor' must have gaintype=\"fixed\" (gainprm = k_m) "
                         f"and biastype=\"none\"")
    if not m.actuator_ctrllimited[act]:
        raise ModelError(f"{src}: actuator 'motor' must be ctrllimited with ctrlrange = "
                         f"'-v_max v_max' (V)")
    sensors = {"current": (mujoco.mjtObj.mjOBJ_ACTUATOR, "motor"),
               "spring_torque": (mujoco.mjtObj.mjOBJ_TENDON, None)}
    for name, (objtype, objname) in sensors.items():
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)
        if m.sensor_type[sid] != mujoco.mjtSensor.mjSENS_USER or m.sensor_objtype[sid] != objtype:
            kind = "actuator" if objtype == mujoco.mjtObj.mjOBJ_ACTUATOR else "tendon"
            raise ModelError(f"{src}: sensor '{name}' must be a <user> sensor with "
                             f"objtype=\"{kind}\"{'' if objname is None else ' objname=motor'}")


def dof_inertia(model: mujoco.MjModel, dof: int) -> float:
    """The diagonal mass-matrix entry of a dof (kg m^2 for a hinge), armature included."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    return float(mass[dof, dof])


def _positive(value: float, what: str, where: str, src: str) -> float:
    if not np.isfinite(value) or value <= 0.0:
        raise ModelError(f"{src}: {what} must be > 0 (read {value:g} from {where})")
    return float(value)


def read_parameters(train: Drivetrain) -> DrivetrainParameters:
    """Read k_s, J_m, b_m, k_m, R, L and v_max from the named elements; refuse non-physical ones."""
    m, src = train.model, train.source
    act = train.motor_actuator
    gear = float(m.actuator_gear[act, 0])
    lo, hi = m.actuator_ctrlrange[act]
    if lo != -hi:
        raise ModelError(f"{src}: actuator 'motor' ctrlrange must be symmetric '-v_max v_max', "
                         f"got '{lo:g} {hi:g}'")
    damping = float(m.dof_damping[train.rotor_dof])
    if damping < 0.0:
        raise ModelError(f"{src}: joint 'rotor' damping (b_m) must be >= 0, got {damping:g}")
    return DrivetrainParameters(
        spring_stiffness_Nm_per_rad=_positive(m.tendon_stiffness[train.spring_tendon],
                                              "spring stiffness k_s", "tendon 'spring' stiffness",
                                              src),
        rotor_inertia_kgm2=_positive(dof_inertia(m, train.rotor_dof) / gear**2,
                                     "rotor inertia J_m", "body of joint 'rotor'", src),
        rotor_damping_Nms_per_rad=damping / gear**2,
        torque_constant_Nm_per_A=_positive(m.actuator_gainprm[act, 0], "torque constant k_m",
                                           "actuator 'motor' gainprm[0]", src),
        resistance_ohm=_positive(m.actuator_dynprm[act, 0], "resistance R",
                                 "actuator 'motor' dynprm[0]", src),
        inductance_H=_positive(m.actuator_dynprm[act, 1], "inductance L",
                               "actuator 'motor' dynprm[1]", src),
        voltage_limit_V=_positive(hi, "voltage limit v_max", "actuator 'motor' ctrlrange", src),
        gear_ratio=_positive(gear, "gear ratio", "actuator 'motor' gear", src),
    )
