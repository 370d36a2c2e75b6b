"""Shipped drivetrains, their two-mass reduction, the linearised bench and `jointsim check`.

The reference numbers are written out from the SPEC and the drivetrains' READMEs on purpose:
the tests must not read them from the code under test.
"""

import copy
import math
import re
from pathlib import Path

import control
import mujoco
import numpy as np
import pytest
from conftest import EARLIER_LQG
from scipy.integrate import solve_ivp

from jointsim import cli
from jointsim.errors import ModelError
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import MODELS_DIR, load_scenario
from jointsim.physics import callbacks
from jointsim.physics.circuit import ArmatureCircuit
from jointsim.physics.drivetrain import held_tool_modes_hz, load_drivetrain
from jointsim.physics.linearise import OUTPUTS, held_tool_system, preload_state
from jointsim.studies.check import assess

DEFAULT = MODELS_DIR / "test_joint.xml"
GEAR = MODELS_DIR / "drivetrains" / "gear_stage" / "gear_stage.xml"
THREE = MODELS_DIR / "drivetrains" / "three_mass" / "three_mass.xml"
SHIPPED = sorted((MODELS_DIR / "drivetrains").glob("*/*.xml")) + [DEFAULT]

# SPEC section 1 (the default bench)
R, L, K_M, J_M, B_M, K_S, V_MAX = 0.5, 2.0e-3, 1.0, 1.2e-3, 1.0e-3, 750.0, 300.0
# gear_stage/README.md
N = 4.0
GEAR_K_M, GEAR_R, GEAR_L = 0.3, 1.2, 3.0e-3
GEAR_J_ROTOR = (3.0e-5 + 1.0e-5) * N**2 + 1.0e-7
GEAR_B_ROTOR = 1.0e-4 * N**2
GEAR_J_OUT, GEAR_K_MESH, GEAR_D_MESH = 2.5e-4, 6.0e4, 0.3
# three_mass/README.md
J_R, J_F, K_C, D_C = 1.0e-3, 3.0e-4, 6.0e4, 0.5


def two_dof_modes_hz(m1, m2, k_a, k_b):
    """Undamped modes of m1 -[k_a]- m2 -[k_b]- ground, by the quadratic in omega^2."""
    p = -(m1 * (k_a + k_b) + m2 * k_a) / (m1 * m2)
    q = k_a * k_b / (m1 * m2)
    roots = np.roots([1.0, p, q])
    return np.sort(np.sqrt(roots.real)) / (2 * math.pi)


def output(name):
    return OUTPUTS.index(name)


# --- the linearisation of the default bench against the hand derivation ---------------------

def test_default_linearisation_matches_the_hand_derived_model():
    system = held_tool_system(load_drivetrain(DEFAULT), tool_torque_Nm=5.0)
    # x = [theta, w, i]: J w' = k_m i - b w - k_s theta, L i' = v - R i - k_m w
    by_hand = np.array([[0.0, 1.0, 0.0],
                        [-K_S / J_M, -B_M / J_M, K_M / J_M],
                        [0.0, -K_M / L, -R / L]])
    scale = np.abs(by_hand).max()
    assert np.abs(system.A - by_hand).max() < 1e-7 * scale
    assert np.allclose(system.B.ravel(), [0.0, 0.0, 1.0 / L], rtol=1e-7)
    # the characteristic polynomial, expanded by hand
    poly = [1.0, R / L + B_M / J_M, K_S / J_M + R * B_M / (L * J_M) + K_M**2 / (J_M * L),
            R * K_S / (L * J_M)]
    assert np.allclose(np.sort_complex(np.linalg.eigvals(system.A)),
                       np.sort_complex(np.roots(poly)), rtol=1e-7)


def test_default_rotor_spring_natural_frequency():
    train = load_drivetrain(DEFAULT)
    expected_hz = math.sqrt(K_S / J_M) / (2 * math.pi)  # 125.8 Hz
    assert held_tool_modes_hz(train) == pytest.approx([expected_hz], rel=1e-9)
    # the current-driven mechanics inside the linearised model: damped by b only
    mechanics = held_tool_system(train).A[:2, :2]
    damped = math.sqrt(K_S / J_M - (B_M / (2 * J_M)) ** 2) / (2 * math.pi)
    assert np.abs(np.linalg.eigvals(mechanics).imag).max() / (2 * math.pi) == pytest.approx(
        damped, rel=1e-7)


def test_default_dc_gains_voltage_to_torque_and_current():
    gain = control.dcgain(held_tool_system(load_drivetrain(DEFAULT))).ravel()
    # at standstill v = R i and the spring carries the motor torque k_m i
    assert gain[output("tool_torque_Nm")] == pytest.approx(K_M / R, rel=1e-7)
    assert gain[output("spring_torque_Nm")] == pytest.approx(K_M / R, rel=1e-7)
    assert gain[output("current_A")] == pytest.approx(1.0 / R, rel=1e-7)
    assert gain[output("motor_angle_rad")] == pytest.approx(K_M / (R * K_S), rel=1e-7)
    assert abs(gain[output("motor_speed_rad_s")]) < 1e-9


@pytest.mark.parametrize("path", [DEFAULT, GEAR, THREE], ids=lambda p: p.stem)
def test_linearisation_agrees_with_mujoco_transition_fd(path):
    """MuJoCo's own one-step Jacobian: with semi-implicit Euler (damping explicit) a step is
    w+ = w + h f_w(x, v), i+ = i + h f_i(x, v), so those rows of (A_d - I) / h are exactly the
    continuous model's. The tool is held by a huge armature on its (uncoupled) dof."""
    train = load_drivetrain(path)
    system = held_tool_system(train)
    model = copy.deepcopy(train.model)
    model.dof_armature[train.tool_dof] = 1e12
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    model.opt.timestep = h = 1e-6
    data = mujoco.MjData(model)
    bench, n = train.bench_dofs, model.nv
    plant = train.parameters()
    circuit = ArmatureCircuit(plant.resistance_ohm, plant.inductance_H,
                              plant.torque_constant_Nm_per_A, plant.voltage_limit_V)
    A = np.zeros((2 * n + 1, 2 * n + 1))
    B = np.zeros((2 * n + 1, 1))
    with callbacks.installed(act_dyn=callbacks.circuit_dynamics(train.motor_actuator, circuit)):
        mujoco.mjd_transitionFD(model, data, 1e-6, 1, A, B, None, None)
    keep = np.concatenate([bench, n + bench, [2 * n]])
    rows = slice(len(bench), len(keep))  # speeds and current
    step = (A[np.ix_(keep, keep)] - np.eye(len(keep)))[rows] / h
    assert np.abs(step - system.A[rows]).max() < 1e-6 * np.abs(system.A).max()
    assert np.allclose(B[keep, 0][rows] / h, system.B[rows, 0], rtol=1e-6, atol=1e-9)


# --- the gear stage and the three-mass train ------------------------------------------------

def test_gear_stage_reflects_the_motor_through_the_gear():
    train = load_drivetrain(GEAR)
    plant = train.parameters()
    assert plant.gear_ratio == N
    assert plant.torque_constant_Nm_per_A == GEAR_K_M
    # lumped on the output side: motor and gear input reflected (x n^2) plus the gear output
    assert plant.rotor_inertia_kgm2 * N**2 == pytest.approx(GEAR_J_ROTOR + GEAR_J_OUT, rel=1e-9)
    assert plant.rotor_damping_Nms_per_rad * N**2 == pytest.approx(
        GEAR_B_ROTOR, rel=1e-9)  # the mesh damping (GEAR_D_MESH) is internal once rigid
    gain = control.dcgain(held_tool_system(train)).ravel()
    assert gain[output("tool_torque_Nm")] == pytest.approx(N * GEAR_K_M / GEAR_R, rel=1e-7)
    expected = two_dof_modes_hz(GEAR_J_ROTOR, GEAR_J_OUT, GEAR_K_MESH, K_S)
    assert held_tool_modes_hz(train) == pytest.approx(expected, rel=1e-9)
    # the reduction error: static compliance 1/k_s vs 1/k_s + 1/k_mesh, and the first mode
    two_mass_hz = math.sqrt(K_S / (GEAR_J_ROTOR + GEAR_J_OUT)) / (2 * math.pi)
    error = max(K_S / GEAR_K_MESH, abs(two_mass_hz / expected[0] - 1.0))
    assert plant.reduction.startswith("lumped") and "gear_mesh" in plant.reduction
    assert plant.reduction_error == pytest.approx(error, rel=1e-9)
    assert plant.neglected_mode_Hz == pytest.approx(expected[1], rel=1e-9)
    exact = load_drivetrain(DEFAULT).parameters()
    assert (exact.reduction, exact.reduction_error, exact.neglected_mode_Hz) == ("exact", 0.0,
                                                                                 math.inf)


def test_three_mass_transducer_reads_the_coupling_not_the_tool():
    train = load_drivetrain(THREE)
    assert train.transducer_tendon != train.spring_tendon
    plant = train.parameters()
    assert plant.rotor_inertia_kgm2 == pytest.approx(J_R + J_F, rel=1e-9)
    system = held_tool_system(train)
    # with the tool held: (k_c + d_c s) x = (J_f s^2 + k_s) theta_f, the transducer reads k_c x
    # and the tool k_s theta_f, so T_c / T_s = k_c (J_f s^2 + k_s) / ((k_c + d_c s) k_s)
    for f_hz in (0.0, 50.0, 300.0, 2000.0):
        s = 2j * math.pi * f_hz
        response = system(s)
        ratio = response[output("spring_torque_Nm"), 0] / response[output("tool_torque_Nm"), 0]
        expected = K_C * (J_F * s**2 + K_S) / ((K_C + D_C * s) * K_S)
        assert ratio == pytest.approx(expected, rel=1e-6)
    expected = two_dof_modes_hz(J_R, J_F, K_C, K_S)
    assert held_tool_modes_hz(train) == pytest.approx(expected, rel=1e-9)


def test_preload_state_puts_every_mass_in_static_equilibrium():
    torque = 5.0
    point = preload_state(load_drivetrain(THREE), torque)
    # the rotor carries the twist of the coupling and of the shaft, the flange only the shaft's
    assert point.qpos[:3] == pytest.approx([torque / K_C + torque / K_S, torque / K_S, 0.0],
                                           rel=1e-12)
    assert point.current_A == pytest.approx(torque / K_M, rel=1e-12)
    gear = preload_state(load_drivetrain(GEAR), torque)
    assert gear.current_A == pytest.approx(torque / (N * GEAR_K_M), rel=1e-12)
    assert gear.voltage_V == pytest.approx(GEAR_R * torque / (N * GEAR_K_M), rel=1e-12)


OPEN_LOOP = ['controller.name="constant"', "controller.constant.voltage_V=30.0",
             "controller.constant.step_time_s=0.04", "controller.constant.step_voltage_V=-20.0",
             "run.delay_samples=0", "run.divergence_error_Nm=1e9", "run.preload=false",
             "sensors.noise=false", "joint.rundown_turns=0.3", "tool.ramp_up_s=0.02",
             "tool.pause_s=0.0", "tool.second_ramp_s=0.01", "tool.final_hold_s=0.0"]


def chain_rhs(profile, masses, dampings, springs, spring_dampings, k_m, gear, r, ell):
    """A serial chain rotor - ... - last mass -[k_s]- prescribed tool, written out by hand.

    state = [i, theta_0..theta_n-1, w_0..w_n-1]; springs[j] joins mass j to mass j+1 (the
    last one to the tool); the motor acts on mass 0 with torque gear k_m i."""
    n = len(masses)

    def rhs(t, x, voltage):
        i, theta, w = x[0], x[1:n + 1], x[n + 1:]
        tool = profile.state_at(t)
        right = np.append(theta[1:], tool[0])
        right_w = np.append(w[1:], tool[1])
        link = springs * (theta - right) + spring_dampings * (w - right_w)
        torque = -link - dampings * w
        torque[1:] += link[:-1]
        torque[0] += gear * k_m * i
        di = (voltage - r * i - gear * k_m * w[0]) / ell
        return np.concatenate([[di], w, torque / masses])

    return rhs


@pytest.mark.parametrize("path", [GEAR, THREE], ids=lambda p: p.stem)
def test_multi_mass_bench_matches_solve_ivp_on_both_engines(path):
    results = {engine: run_scenario(load_scenario(path, OPEN_LOOP + [f'run.engine="{engine}"']))
               for engine in ("mujoco", "exact")}
    trace, profile = results["mujoco"].trace, results["mujoco"].bench.profile
    assert trace.status == "completed", trace.message
    if path == GEAR:
        args = (np.array([GEAR_J_ROTOR, GEAR_J_OUT]), np.array([GEAR_B_ROTOR, 0.0]),
                np.array([GEAR_K_MESH, K_S]), np.array([GEAR_D_MESH, 0.0]), GEAR_K_M, N,
                GEAR_R, GEAR_L)
    else:
        args = (np.array([J_R, J_F]), np.array([B_M, 0.0]), np.array([K_C, K_S]),
                np.array([D_C, 0.0]), K_M, 1.0, R, L)
    rhs = chain_rhs(profile, *args)
    t = trace.fine["time_s"]
    breaks = sorted({0.0, 0.04, t[-1], *(s.end_s for s in profile.segments if s.end_s < t[-1])})
    x = np.zeros(5)
    reference = np.zeros((len(t), 5))
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        voltage = 30.0 if a < 0.04 else -20.0
        sol = solve_ivp(rhs, (a, b), x, args=(voltage,), method="DOP853", rtol=1e-11,
                        atol=1e-11, dense_output=True)
        inside = (t >= a) & (t <= b)
        reference[inside] = sol.sol(t[inside]).T
        x = sol.y[:, -1]
    tool = profile.sample(t)[0]
    spring = K_S * (reference[:, 2] - tool)
    assert np.abs(spring).max() > 20.0 and np.abs(reference[:, 0]).max() > 20.0
    # MuJoCo's RK4 to its order; the exact engine to the reference's own tolerance
    for engine, tolerance in (("mujoco", 1.0), ("exact", 1e-3)):
        fine = results[engine].trace.fine
        assert np.abs(fine["current_A"] - reference[:, 0]).max() < 1e-5 * tolerance * np.abs(
            reference[:, 0]).max()
        assert np.abs(fine["motor_angle_rad"] - reference[:, 1]).max() < 1e-7 * tolerance
        assert np.abs(fine["spring_torque_Nm"] - spring).max() < 1e-4 * tolerance * np.abs(
            spring).max()


# --- broken files -----------------------------------------------------------------------------

BROKEN = {
    "missing spring": (('<fixed name="spring"', '<fixed name="twist"'),
                       ('objname="spring"', 'objname="twist"'), "no tendon named 'spring'"),
    "zero inertia": (('diaginertia="1.0e-3 1.0e-3 1.2e-3"', 'diaginertia="1e-12 1e-12 1e-12"'),
                     None, "inertia about joint 'rotor'"),
    "wrong actuator type": (('<general name="motor" joint="rotor" dyntype="user" actdim="1" '
                             'gaintype="fixed"\n             gainprm="1.0" biastype="none" '
                             'dynprm="0.5 2.0e-3"', '<motor name="motor" joint="rotor"'),
                            None, "actuator 'motor' must have dyntype"),
    "negative stiffness": (('stiffness="750"', 'stiffness="-750"'), None,
                           "spring stiffness k_s must be > 0 (read -750"),
    "spring sign": (('<joint joint="tool" coef="-1"/>', '<joint joint="tool" coef="1"/>'),
                    None, "coef=\"-1\" on joint 'tool'"),
    "loose mass": (('<body name="tool_body"', '<body name="loose"><joint name="loose"/>'
                    '<inertial pos="0 0 0" mass="1" diaginertia="1e-4 1e-4 1e-4"/></body>'
                    '\n    <body name="tool_body"'), None, "tied to joint 'rotor'"),
}


@pytest.mark.parametrize("case", BROKEN, ids=list(BROKEN))
def test_broken_drivetrain_gives_a_clear_error(case, tmp_path, capsys):
    first, second, message = BROKEN[case]
    text = DEFAULT.read_text()
    for old, new in filter(None, (first, second)):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "broken.xml"
    path.write_text(text)
    with pytest.raises(ModelError, match=re.escape(message)):
        load_drivetrain(path)
    assert cli.main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and message in err and "Traceback" not in err


# --- `jointsim check` and the shipped drivetrains --------------------------------------------

def test_check_reports_the_default_bench_against_the_spec():
    # At 10 kHz the bound's programs are half as long as at 20 and the verdict is harder; the
    # other figures do not depend on the rate.
    report = assess(DEFAULT, ["run.control_rate_Hz=10000"])
    assert report.bench_inertia_kgm2 == pytest.approx(J_M, rel=1e-12)
    assert report.path_stiffness_Nm_per_rad == pytest.approx(K_S, rel=1e-12)
    assert report.stall_torque_Nm == pytest.approx(K_M * V_MAX / R)
    assert report.no_load_speed_rad_s == pytest.approx(V_MAX / K_M)
    rundown = 650 * 2 * math.pi / 60
    assert report.demands[0].voltage_V == pytest.approx(R * (5.0 + B_M * rundown) / K_M
                                                        + K_M * rundown, rel=1e-9)
    assert report.feasible


def test_check_refuses_speeds_beyond_the_back_emf(capsys):
    # direct drive: k_m = 3 Nm/A, so 300 V carry it to 955 rpm at most
    path = MODELS_DIR / "drivetrains" / "direct_drive" / "direct_drive.xml"
    assert cli.main(["check", str(path), "--set", "tool.rundown_speed_rpm=1000.0",
                     "--no-bound"]) == 3
    assert "cannot follow" in capsys.readouterr().out


SHORT = ["joint.rundown_turns=1.0", "tool.ramp_up_s=0.05", "tool.pause_s=0.01",
         "tool.final_hold_s=0.01", "run.divergence_error_Nm=1e4"]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_drivetrain_passes_check_and_runs_on_both_engines(path: Path, capsys):
    assert cli.main(["check", str(path), "--no-bound"]) == 0
    out = capsys.readouterr().out
    assert "naming contract and parameters ok" in out
    assert 'exact engine (run.engine = "exact"): yes, linear' in out
    assert (path.parent / "README.md").is_file() or path == DEFAULT
    # lqg, designed on the full chain where the two-mass model is not it; with the earlier
    # default weights, whose detector at 5 sigma keeps its decisions on both engines' 1e-7
    # apart plants the same (at 3.4 sigma one flips on direct_drive: 1.3e-3 Nm apart)
    settings = SHORT + EARLIER_LQG
    result = run_scenario(load_scenario(path, settings))
    trace, profile = result.trace, result.bench.profile
    assert trace.status == "completed", trace.message
    assert trace.fine["time_s"][-1] == pytest.approx(profile.duration_s, abs=1e-4)
    assert np.all(np.isfinite(trace.fine["spring_torque_Nm"]))
    # the bench tightened the joint: the spring carried most of the final torque
    assert np.abs(trace.fine["spring_torque_Nm"]).max() > 40.0
    # the exact engine: the same run (same noise draws), the same trace, the same verdict
    exact = run_scenario(load_scenario(path, settings + ['run.engine="exact"']))
    assert exact.trace.status == "completed", exact.trace.message
    for table in ("fine", "control"):
        mine, reference = getattr(exact.trace, table), getattr(trace, table)
        assert mine.keys() == reference.keys()
        assert all(mine[key].shape == reference[key].shape for key in mine)
    assert np.array_equal(exact.trace.control_index, trace.control_index)
    assert exact.trace.qpos.shape == trace.qpos.shape
    difference = exact.trace.fine["spring_torque_Nm"] - trace.fine["spring_torque_Nm"]
    assert np.abs(difference).max() <= 1e-3
    assert exact.metrics["R1_pass"] == result.metrics["R1_pass"]


def test_the_readme_example_is_a_valid_drivetrain(tmp_path, capsys):
    text = (MODELS_DIR / "README.md").read_text()
    example = re.search(r"```xml\n(.*?)```", text, re.S).group(1)
    path = tmp_path / "my_bench.xml"
    path.write_text(example)
    assert cli.main(["check", str(path), "--no-bound"]) == 0
    plant = load_drivetrain(path).parameters()
    # the README's numbers: motor 1.5e-4 kg m^2 behind 2:1 (+ the body's 1e-6), k_m 0.5 Nm/A
    assert plant.rotor_inertia_kgm2 * 4 == pytest.approx(1.5e-4 * 4 + 1e-6, rel=1e-12)
    assert plant.torque_constant_Nm_per_A * plant.gear_ratio == pytest.approx(1.0)


def test_a_negative_coupling_stiffness_is_named(tmp_path):
    path = tmp_path / "negative.xml"
    path.write_text(THREE.read_text().replace('stiffness="6.0e4"', 'stiffness="-6.0e4"'))
    with pytest.raises(ModelError, match="tendon 'coupling' stiffness and damping must be >= 0"):
        load_drivetrain(path)


def test_two_mass_controllers_refuse_a_transducer_away_from_the_tool_lqg_does_not():
    from jointsim.errors import DesignError
    from jointsim.io.scenario import build_bench

    for name in ("ff", "ff_current"):
        with pytest.raises(DesignError, match="three_mass.xml: controller"):
            build_bench(load_scenario(THREE, [f'controller.name="{name}"']))
    for name in ("pid", "lqg"):
        build_bench(load_scenario(THREE, [f'controller.name="{name}"']))
