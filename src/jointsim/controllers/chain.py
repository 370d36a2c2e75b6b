"""The drivetrain's full linear mechanics, for controllers designed on every mass of the bench.

`read_parameters` reduces a drivetrain to the two-mass model (motor, spring, tool). Where that is
not the bench (a compliant gear mesh, a transducer flange between two tendons, any MJCF chain of
masses), `BenchChain` keeps what the file says: every bench joint's inertia, the stiffness and
damping matrices of every tendon and joint, the spring's coefficients, the actuator gear and the
row the torque transducer reads. It is taken from the compiled model (`drivetrain.mass_matrix`,
`stiffness_matrix`, `damping_matrix`), exactly; `linearise.affine_bench`, which differentiates
MuJoCo itself, is the independent check (tests/test_design.py).

The bench joints are ordered rotor first (`names`), then the others in the file's order; the
tool is the last column of the matrices. `model(plant)` gives the continuous model for the
parameters a controller believes: a model-error study scales the two-mass parameters
(`DrivetrainParameters.scaled`), and the chain follows them: the rotor joint (the motor) carries
the change of the lumped inertia, the other masses keep theirs (J_m is the motor's inertia; a
transducer flange believed 10 % off is another error, one that the full-chain estimator does not
survive on three_mass), and k_s, R, L, k_m and the gear are the believed ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jointsim.physics.drivetrain import (
    Drivetrain,
    DrivetrainParameters,
    damping_matrix,
    mass_matrix,
    stiffness_matrix,
    tendon_coefficients,
)


def _matrix(values: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in np.atleast_2d(values))


@dataclass(frozen=True)
class BenchChain:
    """A drivetrain's linear mechanics (SI units; tuples so that the design inputs compare and
    pickle as values). Matrices are over [bench joints (rotor first)..., tool]."""

    nominal: DrivetrainParameters
    names: tuple[str, ...]
    inertia_kgm2: tuple[float, ...]
    stiffness_without_spring_Nm_per_rad: tuple[tuple[float, ...], ...]
    spring_coefficients: tuple[float, ...]
    damping_Nms_per_rad: tuple[tuple[float, ...], ...]
    transducer_coefficients: tuple[float, ...]
    transducer_is_spring: bool
    transducer_stiffness_Nm_per_rad: float

    @classmethod
    def from_drivetrain(cls, train: Drivetrain) -> BenchChain:
        m = train.model
        others = [int(k) for k in train.bench_dofs if k != train.rotor_dof]
        order = [train.rotor_dof, *others, train.tool_dof]
        names = tuple(m.joint(int(m.dof_jntid[k])).name for k in order[:-1])
        spring = tendon_coefficients(m, train.spring_tendon)
        k_s = float(m.tendon_stiffness[train.spring_tendon])
        stiffness = stiffness_matrix(m) - k_s * np.outer(spring, spring)
        index = np.ix_(order, order)
        return cls(
            nominal=train.parameters(), names=names,
            inertia_kgm2=tuple(float(v) for v in np.diag(mass_matrix(m))[order[:-1]]),
            stiffness_without_spring_Nm_per_rad=_matrix(stiffness[index]),
            spring_coefficients=tuple(float(v) for v in spring[order]),
            damping_Nms_per_rad=_matrix(damping_matrix(m)[index]),
            transducer_coefficients=tuple(
                float(v) for v in tendon_coefficients(m, train.transducer_tendon)[order]),
            transducer_is_spring=train.transducer_tendon == train.spring_tendon,
            transducer_stiffness_Nm_per_rad=train.transducer_stiffness_Nm_per_rad)

    @property
    def joints(self) -> int:
        """The number of bench joints (rotor included)."""
        return len(self.names)

    @property
    def two_mass(self) -> bool:
        """Whether the two-mass model is this bench: one bench joint, the transducer in the
        spring. Then the model-based controllers keep their two-mass design."""
        return self.joints == 1 and self.transducer_is_spring

    @property
    def rotor_loaded_by_transducer(self) -> bool:
        """Whether the transducer's torque is all the elastic torque on the rotor: its tendon
        is the only one at the rotor, whose angle it reads with coefficient 1 (the motor fit
        then measures J_m on the rotor equation)."""
        chain = self.model(self.nominal)
        row = chain.transducer_row_Nm_per_rad
        return bool(self.transducer_coefficients[0] == 1.0 and np.allclose(
            chain.stiffness_Nm_per_rad[0], row, rtol=1e-9, atol=1e-9 * abs(row[0])))

    @property
    def lumped_inertia_kgm2(self) -> float:
        """What the two-mass J_m lumps beyond the rotor joint's own inertia (kg m^2)."""
        return (self.nominal.rotor_inertia_kgm2 * self.nominal.gear_ratio**2
                - self.inertia_kgm2[0])

    def model(self, plant: DrivetrainParameters) -> ChainModel:
        """The chain's matrices for the parameters a controller believes."""
        nominal = self.nominal
        # The believed lumped inertia differs from the file's by the motor's own: the rotor
        # joint carries the difference, the other joints keep theirs.
        inertia = np.array(self.inertia_kgm2)
        inertia[0] += (plant.rotor_inertia_kgm2 * plant.gear_ratio**2
                       - nominal.rotor_inertia_kgm2 * nominal.gear_ratio**2)
        damping_factor = (plant.rotor_damping_Nms_per_rad / nominal.rotor_damping_Nms_per_rad
                          if nominal.rotor_damping_Nms_per_rad > 0.0 else 1.0)
        spring = np.array(self.spring_coefficients)
        k_s = plant.spring_stiffness_Nm_per_rad
        transducer = np.array(self.transducer_coefficients)
        k_tr = k_s if self.transducer_is_spring else self.transducer_stiffness_Nm_per_rad
        return ChainModel(
            inertia_kgm2=inertia,
            stiffness_Nm_per_rad=np.array(self.stiffness_without_spring_Nm_per_rad)
            + k_s * np.outer(spring, spring),
            damping_Nms_per_rad=np.array(self.damping_Nms_per_rad) * damping_factor,
            spring_row_Nm_per_rad=k_s * spring, transducer_row_Nm_per_rad=k_tr * transducer,
            torque_per_A=plant.torque_constant_Nm_per_A * plant.gear_ratio,
            resistance_ohm=plant.resistance_ohm, inductance_H=plant.inductance_H)


@dataclass(frozen=True)
class ChainModel:
    """The chain's matrices (over [bench joints, rotor first..., tool]) and its circuit:
    M q'' = -K q - D q' + e_rotor (K_t i + d) on the bench joints, L i' = v - R i - K_t w_rotor,
    the spring torque T_s = spring_row . q and the transducer's T_tr = transducer_row . q."""

    inertia_kgm2: np.ndarray
    stiffness_Nm_per_rad: np.ndarray
    damping_Nms_per_rad: np.ndarray
    spring_row_Nm_per_rad: np.ndarray
    transducer_row_Nm_per_rad: np.ndarray
    torque_per_A: float
    resistance_ohm: float
    inductance_H: float

    @property
    def joints(self) -> int:
        return len(self.inertia_kgm2)

    def static_twist_per_Nm(self) -> np.ndarray:
        """g: each bench joint's angle minus the tool's (rad) per Nm of spring torque, at rest
        (the motor's torque balanced by the chain, the tool held)."""
        n = self.joints
        unit = np.zeros(n)
        unit[0] = 1.0
        deflection = np.linalg.solve(self.stiffness_Nm_per_rad[:n, :n], unit)
        return deflection / float(self.spring_row_Nm_per_rad[:n] @ deflection)

    def accelerating_twist_per_rad_s2(self) -> np.ndarray:
        """h: each bench joint's angle minus the tool's (rad) per rad/s^2 of the tool's
        acceleration, with the spring torque zero and the whole chain moving as one (its rigid
        mode) at that acceleration: the twist the chain's own masses need between the motor
        and the spring."""
        n = self.joints
        K = self.stiffness_Nm_per_rad
        rigid = np.linalg.solve(K[:n, :n], -K[:n, n])  # the bench's motion per rad of the tool
        system = np.zeros((n + 1, n + 1))
        system[:n, :n] = K[:n, :n]
        system[0, n] = -1.0  # the motor's torque, on the rotor
        system[n, :n] = self.spring_row_Nm_per_rad[:n]
        rhs = np.concatenate([-self.inertia_kgm2 * rigid, [0.0]])
        return np.linalg.solve(system, rhs)[:n]

    def transducer_inertia_kgm2(self) -> float:
        """What the transducer reads beyond the spring torque per rad/s^2 of the tool's
        acceleration (kg m^2): the inertia of the masses between it and the spring; 0 where
        the transducer is the spring."""
        return float(self.transducer_row_Nm_per_rad[:self.joints]
                     @ self.accelerating_twist_per_rad_s2())

    def held_tool(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of the bench with the tool held at 0, x = [i, q_rotor, w_rotor, q_others...,
        w_others...] (the estimator's bench layout), input v."""
        A, B, _ = self.with_tool()
        return A, B

    def with_tool(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, E): x' = A x + B v + E [theta_t, w_t] + e_rotor d / J_rotor, x in the layout
        of `held_tool`; the last return is E (bench rows only)."""
        n = self.joints
        K, D = self.stiffness_Nm_per_rad, self.damping_Nms_per_rad
        inverse_mass = 1.0 / self.inertia_kgm2
        positions, speeds = bench_layout(n)
        size = 2 * n + 1
        A = np.zeros((size, size))
        A[0, 0] = -self.resistance_ohm / self.inductance_H
        A[0, speeds[0]] = -self.torque_per_A / self.inductance_H
        A[positions, speeds] = 1.0
        for row in range(n):
            A[speeds[row], positions] = -K[row, :n] * inverse_mass[row]
            A[speeds[row], speeds] = -D[row, :n] * inverse_mass[row]
        A[speeds[0], 0] = self.torque_per_A * inverse_mass[0]
        B = np.zeros((size, 1))
        B[0, 0] = 1.0 / self.inductance_H
        E = np.zeros((size, 2))
        E[speeds, 0] = -K[:n, n] * inverse_mass
        E[speeds, 1] = -D[:n, n] * inverse_mass
        return A, B, E


def bench_layout(n: int) -> tuple[list[int], list[int]]:
    """Where the bench joints' angles and speeds are in [i, q_rotor, w_rotor, q_others...,
    w_others...]: (angle indices, speed indices), rotor first."""
    positions = [1] + [3 + k for k in range(n - 1)]
    speeds = [2] + [3 + (n - 1) + k for k in range(n - 1)]
    return positions, speeds

