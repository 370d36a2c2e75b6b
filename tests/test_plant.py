"""The MuJoCo bench against independent solutions of the SPEC's equations."""

import math

import mujoco
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jointsim.io.runs import run_scenario
from jointsim.io.scenario import load_scenario
from jointsim.joints.laws import JointSettings, build_joint
from jointsim.physics import callbacks
from jointsim.physics.ideal import simulate_ideal_joint
from jointsim.tools.profile import ToolSettings, two_stage_profile

# SPEC section 1 defaults, written out here on purpose: the test must not read them from the code.
R, L, K_M, J_M, B_M, K_S, V_MAX = 0.5, 2.0e-3, 1.0, 1.2e-3, 1.0e-3, 750.0, 300.0

OPEN_LOOP = [
    "controller.name=\"constant\"",
    "controller.constant.voltage_V=40.0",
    "controller.constant.step_time_s=0.15",
    "controller.constant.step_voltage_V=-25.0",
    "run.delay_samples=0",
    "run.divergence_error_Nm=1e9",
    "sensors.noise=false",
]


def spec_rhs(profile):
    """The SPEC equations with the tool angle prescribed: state (i, theta, w)."""

    def rhs(t, x, voltage):
        i, theta, w = x
        theta_t, _, _ = profile.state_at(t)
        spring = K_S * (theta - theta_t)
        v = min(max(voltage, -V_MAX), V_MAX)
        return [(v - R * i - K_M * w) / L, w, (K_M * i - B_M * w - spring) / J_M]

    return rhs


def solve_reference(profile, times, pieces, x0):
    """Integrate piece by piece (the voltage steps and the profile's acceleration jumps)."""
    breaks = sorted({0.0, times[-1], *(s.end_s for s in profile.segments if s.end_s < times[-1]),
                     *(t for t, _ in pieces if 0 < t < times[-1])})
    out = np.zeros((len(times), 3))
    x = np.array(x0, dtype=float)
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        voltage = [v for t, v in pieces if t <= a][-1]
        inside = (times >= a) & (times <= b)
        sol = solve_ivp(spec_rhs(profile), (a, b), x, args=(voltage,), method="DOP853",
                        rtol=1e-12, atol=1e-12, dense_output=True)
        out[inside] = sol.sol(times[inside]).T
        x = sol.y[:, -1]
    return out


@pytest.fixture(scope="module")
def open_loop():
    result = run_scenario(load_scenario(overrides=OPEN_LOOP))
    assert result.trace.status == "completed", result.trace.message
    return result


def test_open_loop_plant_matches_solve_ivp(open_loop):
    trace, profile = open_loop.trace, open_loop.bench.profile
    t = trace.fine["time_s"]
    x0 = (5.0 / K_M, 5.0 / K_S, 0.0)  # preloaded at the prevailing torque c = 5 Nm
    ref = solve_reference(profile, t, [(0.0, 40.0), (0.15, -25.0)], x0)
    spring_ref = K_S * (ref[:, 1] - profile.sample(t)[0])
    scale_i = np.abs(ref[:, 0]).max()
    assert np.abs(trace.fine["current_A"] - ref[:, 0]).max() < 1e-6 * scale_i
    assert np.abs(trace.fine["motor_angle_rad"] - ref[:, 1]).max() < 1e-7
    assert np.abs(trace.fine["motor_speed_rad_s"] - ref[:, 2]).max() < 1e-5
    assert np.abs(trace.fine["spring_torque_Nm"] - spring_ref).max() < 1e-4
    # the run must have exercised the circuit and the spring: large currents and torques
    assert scale_i > 50.0 and np.abs(spring_ref).max() > 30.0


def test_tool_follows_the_profile_exactly(open_loop):
    trace, profile = open_loop.trace, open_loop.bench.profile
    angle, speed, _ = profile.sample(trace.fine["time_s"])
    assert np.abs(trace.fine["tool_angle_rad"] - angle).max() < 1e-6
    assert np.abs(trace.fine["tool_speed_rad_s"] - speed).max() < 1e-2


def test_ideal_joint_model_gives_the_analytic_ideal_torque():
    settings = JointSettings()
    law = build_joint(settings)
    profile = two_stage_profile(ToolSettings(), law, settings.first_target_Nm,
                                settings.final_target_Nm)
    run = simulate_ideal_joint(law, profile)
    angle, _, accel = profile.sample(run.time_s)
    analytic = run.screw_inertia_kgm2 * accel + law.torque(angle)
    # the rigid coupling is a (stiff) MuJoCo constraint: its compliance costs a few mNm
    assert np.abs(run.felt_torque_Nm - analytic).max() < 5e-3
    assert np.abs(run.screw_angle_rad - angle).max() < 1e-4
    # and the torque law really acted: final torque near T_final, rundown at c
    assert run.felt_torque_Nm.max() > 0.99 * settings.final_target_Nm
    rundown = (run.time_s > 0.21) & (run.time_s < 0.27)
    assert np.allclose(run.felt_torque_Nm[rundown], 5.0, atol=5e-3)


def test_metrics_see_every_physics_step(open_loop):
    trace = open_loop.trace
    per_period = np.diff(trace.control_index)
    assert per_period.min() >= 4
    assert len(trace.fine["time_s"]) == trace.control_index[-1] + per_period[0] + 1


def test_callbacks_are_removed_after_a_run_and_on_error():
    getters = (mujoco.get_mjcb_act_dyn, mujoco.get_mjcb_passive, mujoco.get_mjcb_sensor)
    assert all(get() is None for get in getters)
    with pytest.raises(RuntimeError, match="boom"):
        with callbacks.installed(passive=lambda m, d: None):
            assert mujoco.get_mjcb_passive() is not None
            raise RuntimeError("boom")
    assert all(get() is None for get in getters)


def test_installing_over_foreign_callbacks_is_refused():
    mujoco.set_mjcb_passive(lambda m, d: None)
    try:
        with pytest.raises(callbacks.CallbackConflict, match="passive"):
            with callbacks.installed(act_dyn=lambda m, d, i: 0.0):
                pass
        assert mujoco.get_mjcb_act_dyn() is None
    finally:
        mujoco.set_mjcb_passive(None)


def test_a_failing_controller_keeps_the_partial_trace(monkeypatch, tmp_path):
    from jointsim.controllers.constant import ConstantController

    def explode(self, measurement):
        if measurement.time_s > 0.01:
            raise ValueError("controller exploded")
        return 0.0

    monkeypatch.setattr(ConstantController, "update", explode)
    result = run_scenario(load_scenario(overrides=OPEN_LOOP))
    assert result.trace.status == "failed" and "exploded" in result.trace.message
    assert 0.009 < result.trace.sim_time_s < 0.0102
    assert result.metrics["R1_pass"] is False
    assert mujoco.get_mjcb_act_dyn() is None


def test_a_controller_failing_at_its_first_sample_still_writes_the_run(monkeypatch, tmp_path):
    import json

    from jointsim.controllers.constant import ConstantController
    from jointsim.io.runs import write_run

    def explode(self, measurement):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(ConstantController, "update", explode)
    result = run_scenario(load_scenario(overrides=OPEN_LOOP))
    assert result.trace.status == "failed" and result.trace.sim_time_s < 1e-4
    assert result.metrics["R1_pass"] is False and math.isnan(result.metrics["peak_voltage_V"])
    write_run(result, tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "division by zero" in metrics["message"]
    assert (tmp_path / "run" / "run.rrd").stat().st_size > 0


def test_unstable_gain_is_reported_as_divergence():
    result = run_scenario(load_scenario(overrides=[
        "controller.pid.kp_V_per_rad=5000.0", "controller.name=\"pid\""]))
    assert result.trace.status == "diverged"
    assert result.metrics["diverged"] is True
    assert result.trace.sim_time_s < 0.4
    assert math.isfinite(result.metrics["peak_current_A"])


def test_unstable_physics_is_divergence_and_writes_no_mujoco_log(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = run_scenario(load_scenario(overrides=[
        "controller.name=\"pid\"", "controller.pid.kp_V_per_rad=1e8",
        "run.divergence_error_Nm=1e300", "run.timestep_s=1e-3", "run.control_rate_Hz=1000",
        "run.integrator=\"Euler\""]))
    assert result.trace.status == "diverged" and "MuJoCo" in result.trace.message
    assert list(tmp_path.iterdir()) == []
    assert mujoco.get_mju_user_warning() is None


def test_saturated_limit_cycle_is_divergence():
    """An over-tuned PID swings between the voltage limits; with the torque-error bound out of
    the way, the saturation watch must stop it."""
    result = run_scenario(load_scenario(overrides=[
        "controller.name=\"pid\"", "controller.pid.kp_V_per_rad=1000.0",
        "run.divergence_error_Nm=1e6"]))
    assert result.trace.status == "diverged" and "limit cycle" in result.trace.message
    command = result.trace.control["voltage_command_V"]
    last = np.abs(command[-400:]) >= 300.0
    assert last.mean() >= 0.75


def test_r1_window_ends_with_the_profile(open_loop):
    from jointsim.results.metrics import r1_window

    trace, profile = open_loop.trace, open_loop.bench.profile
    window = r1_window(trace, profile)
    t = trace.fine["time_s"]
    assert t[-1] > profile.duration_s  # the last step ends just after the profile
    assert not window[t > profile.duration_s].any()
    assert window[(t > profile.segment("second stage").start_s)
                  & (t < profile.segment("second stage").end_s)].all()
