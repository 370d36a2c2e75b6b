"""Controller designs against independent properties: Riccati solutions from scipy, quadrature,
finite differences, hand-derived closed loops, noise-free estimation against the simulated truth,
the torque step settling, and divergence of a deliberately unstable gain."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from jointsim.controllers import CONTROLLERS, build_controller
from jointsim.controllers.analysis import (
    closed_loop,
    closed_loop_matrix,
    noise_response,
    spectral_radius,
)
from jointsim.controllers.base import Controller
from jointsim.controllers.design import JointSidePlant, PIDLoop, SmoothedLaw, reference, zoh
from jointsim.controllers.lqg import LQGParams, lq_gain
from jointsim.controllers.observer import (
    bench_model,
    design_estimator,
    discrete_process_noise,
)
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import build_bench, load_scenario
from jointsim.joints.laws import JointSettings, build_joint
from jointsim.physics.sensors import Measurement, SensorModel, SensorSettings
from jointsim.studies.evaluation import StepSettings, run_torque_step

# A short tightening: half a turn of rundown, short ramps and holds (about 0.15 s simulated).
SHORT = ["joint.rundown_turns=0.5", "tool.ramp_up_s=0.02", "tool.pause_s=0.01",
         "tool.second_ramp_s=0.02", "tool.final_hold_s=0.01"]


def bench_for(controller: str, *sets: str):
    return build_bench(load_scenario(None, [f'controller.name="{controller}"', *sets]))


def plant_of(bench) -> JointSidePlant:
    return JointSidePlant.from_parameters(bench.controller.context.plant)


def test_smoothed_law_equals_the_law_outside_and_is_smooth_inside():
    law = build_joint(JointSettings(name="hard"))
    width = 0.01
    smooth = SmoothedLaw(law, width)
    snug, k = law.snug_angle_rad, law.rate_Nm_per_rad
    for theta in (snug - 0.05, snug - width, snug + width, snug + 0.2):
        assert smooth.derivatives(theta)[0] == pytest.approx(float(law.torque(theta)), abs=1e-12)
    # At snug the copy sits 3 k w / 16 above the kink, the largest deviation of the blend.
    assert smooth.derivatives(snug)[0] - law.prevailing_Nm == pytest.approx(3 * k * width / 16)
    # Each derivative is the finite difference of the one before it.
    h = 1e-7
    for theta in np.linspace(snug - 0.9 * width, snug + 0.9 * width, 7):
        lo, hi = smooth.derivatives(theta - h), smooth.derivatives(theta + h)
        for order in range(3):
            numeric = (hi[order] - lo[order]) / (2 * h)
            assert numeric == pytest.approx(smooth.derivatives(theta)[order + 1],
                                            rel=1e-5, abs=1e-6 * k / width**order)


def test_reference_rates_are_the_time_derivatives_along_a_tool_motion():
    law = build_joint(JointSettings(name="hard"))
    smooth, k_s, J_s = SmoothedLaw(law, 0.01), 750.0, 1e-6
    accel = -4000.0

    def tool(t):  # constant deceleration through the smoothed kink
        return law.snug_angle_rad - 0.005 + 30.0 * t + 0.5 * accel * t * t, 30.0 + accel * t

    def at(t):
        angle, speed = tool(t)
        return reference(smooth, k_s, J_s, angle, speed, accel)

    def theta_r(t):
        return tool(t)[0] + at(t).torque_Nm / k_s

    h = 1e-8
    for t in (0.0, 1e-4, 2e-4, 3e-4):
        ref, lo, hi = at(t), at(t - h), at(t + h)
        rate = (hi.torque_Nm - lo.torque_Nm) / (2 * h)
        assert rate == pytest.approx(ref.torque_rate_Nm_s, rel=1e-5)
        assert (theta_r(t + h) - theta_r(t - h)) / (2 * h) == pytest.approx(ref.speed_rad_s,
                                                                            rel=1e-6)
        assert (hi.speed_rad_s - lo.speed_rad_s) / (2 * h) == pytest.approx(ref.accel_rad_s2,
                                                                            rel=1e-4)
        assert (hi.accel_rad_s2 - lo.accel_rad_s2) / (2 * h) == pytest.approx(
            ref.jerk_rad_s3, rel=1e-4, abs=1.0)


def test_van_loan_process_noise_matches_quadrature():
    plant = plant_of(bench_for("lqg"))
    model = bench_model(plant, 1e9, 1e2, 1e2, 0.05**2, 1e-10, 0.05**2)
    period = 5e-5
    W = model.G @ np.diag(model.process_psd) @ model.G.T

    def integrand(s):
        phi = scipy.linalg.expm(model.A * s)
        return phi @ W @ phi.T

    expected, _ = scipy.integrate.quad_vec(integrand, 0.0, period, epsabs=0.0, epsrel=1e-10)
    got = discrete_process_noise(model.A, model.G, model.process_psd, period)
    np.testing.assert_allclose(got, expected, rtol=1e-7, atol=1e-12 * np.abs(expected).max())


def test_kalman_gain_solves_the_filter_riccati_equation():
    plant = plant_of(bench_for("lqg"))
    model = bench_model(plant, 3e9, 1e2, 1e2, 0.05**2, 1e-10, 0.05**2)
    period = 5e-5
    design = design_estimator(model, period)
    Qd = discrete_process_noise(model.A, model.G, model.process_psd, period)
    Rd = np.diag(model.measurement_var)
    # Independent: scipy's DARE for the a-priori covariance, then the textbook filter gain.
    P = scipy.linalg.solve_discrete_are(design.Ad.T, model.C.T, Qd, Rd)
    gain = P @ model.C.T @ np.linalg.inv(model.C @ P @ model.C.T + Rd)
    np.testing.assert_allclose(design.gain, gain, rtol=1e-5, atol=1e-9 * np.abs(gain).max())
    error_dynamics = design.Ad @ (np.eye(7) - design.gain @ model.C)
    assert np.max(np.abs(np.linalg.eigvals(error_dynamics))) < 1.0


def test_lq_gain_is_the_scipy_riccati_solution_and_stabilises_the_error_model():
    bench = bench_for("lqg")
    plant, params, period = plant_of(bench), LQGParams(), 5e-5
    K = lq_gain(plant, params, period)
    A3, B3 = plant.clamped_tool_model()
    order = [0, 2, 1]
    A = np.zeros((4, 4))
    A[:3, :3] = A3[np.ix_(order, order)]
    A[3, 2] = plant.spring_Nm_per_rad
    Ad, Bd = zoh(A, np.vstack([B3[order], [[0.0]]]), period)
    Aa = np.block([[Ad, Bd], [np.zeros((1, 4)), np.ones((1, 1))]])
    Ba = np.vstack([Bd, [[1.0]]])
    Q = np.diag([1 / params.weight_current_A**2, 1 / params.weight_speed_rad_s**2,
                 (plant.spring_Nm_per_rad / params.weight_torque_Nm) ** 2,
                 1 / params.weight_integral_Nms**2, 1 / params.weight_voltage_V**2])
    R = np.array([[1 / params.weight_voltage_step_V**2]])
    P = scipy.linalg.solve_discrete_are(Aa, Ba, Q, R)
    expected = np.linalg.solve(R + Ba.T @ P @ Ba, Ba.T @ P @ Aa)[0]
    np.testing.assert_allclose(K, expected, rtol=1e-6)
    assert np.max(np.abs(np.linalg.eigvals(Aa - np.outer(Ba, K)))) < 1.0


class _AngleP(Controller):
    """v = -kp (theta - theta0): simple enough to write its closed loop by hand."""

    def __init__(self, context, kp):
        super().__init__(context)
        self.kp, self.theta0 = kp, 0.0

    def reset(self):
        pass

    def state_vector(self):
        return np.zeros(0)

    def set_state_vector(self, state):
        pass

    def update(self, m):
        return -self.kp * (m.motor_angle_rad - self.theta0)


@pytest.mark.parametrize("delay", [0, 1])
def test_closed_loop_analysis_matches_a_hand_derived_loop(delay):
    bench = bench_for("pid", f"run.delay_samples={delay}")
    ctx = bench.controller.context
    plant, kp = plant_of(bench), 50.0
    controller = _AngleP(replace(ctx, law=build_joint(JointSettings(name="hard"))), kp)
    tool = 1.0  # before snug: the law is flat, so the measured tool angle does not matter
    controller.theta0 = tool
    Ad, Bd = zoh(*plant.clamped_tool_model(), ctx.period_s)
    C = np.array([[0.0, 1.0, 0.0]])
    if delay:  # state [x, held]: held(k+1) = -kp theta(k), x(k+1) = Ad x + Bd held
        expected = np.block([[Ad, Bd], [-kp * C, np.zeros((1, 1))]])
    else:
        expected = np.block([[Ad - kp * Bd @ C, np.zeros((3, 1))],
                             [-kp * C, np.zeros((1, 1))]])
    got = closed_loop_matrix(controller, plant, tool)
    np.testing.assert_allclose(got, expected, atol=1e-7)


@pytest.mark.parametrize("name", ["pid", "ff", "ff_current", "lqg"])
@pytest.mark.parametrize("rate, delay", [(20000.0, 1), (10000.0, 0)])
def test_every_default_design_is_stable_before_and_after_snug(name, rate, delay):
    bench = bench_for(name, f"run.control_rate_Hz={rate}", f"run.delay_samples={delay}")
    law = bench.controller.context.law
    for angle in (law.snug_angle_rad - 0.1, law.snug_angle_rad + 0.1):
        assert spectral_radius(closed_loop_matrix(bench.controller, plant_of(bench),
                                                  angle)) < 1.0


def test_lqg_stays_stable_at_every_model_error_corner():
    bench = bench_for("lqg")
    ctx, plant = bench.controller.context, plant_of(bench)
    scenario = load_scenario(None, ['controller.name="lqg"'])
    for signs in np.ndindex(2, 2, 2, 2):
        f = [0.9 if s == 0 else 1.1 for s in signs]
        believed = ctx.plant.scaled(rotor_inertia_kgm2=f[0], resistance_ohm=f[1],
                                    inductance_H=f[2], torque_constant_Nm_per_A=f[3])
        controller = build_controller("lqg", scenario.controller_params,
                                      replace(ctx, plant=believed))
        matrix = closed_loop_matrix(controller, plant, ctx.law.snug_angle_rad + 0.1)
        assert spectral_radius(matrix) < 1.0


def test_noise_response_matches_a_monte_carlo_of_the_linear_loop():
    bench = bench_for("lqg")
    controller, plant = bench.controller, plant_of(bench)
    angle = controller.context.law.snug_angle_rad + 0.1
    std = (0.05, 1e-5, 0.0, 0.05)
    volts, torque = noise_response(controller, plant, angle, std)
    A, N = closed_loop(controller, plant, angle)
    rng = np.random.default_rng(1)
    z = np.zeros(A.shape[0])
    samples = []
    noise = np.asarray(std) * rng.standard_normal((100000, 4))
    for k in range(noise.shape[0]):
        z = A @ z + N @ noise[k]
        if k > 2000:
            samples.append((z[3], plant.spring_Nm_per_rad * z[1]))
    sim = np.std(np.array(samples), axis=0)
    assert sim[0] == pytest.approx(volts, rel=0.1)
    assert sim[1] == pytest.approx(torque, rel=0.1)


def test_pid_loop_integrates_only_when_not_winding_up():
    loop = PIDLoop(kp=1.0, ki=10.0, kd=0.0, derivative_filter_hz=100.0, period_s=0.1)
    loop.output(2.0)
    loop.integrate_unless_winding(unclamped=400.0, limit=300.0)  # saturated, error pushes on
    assert loop.integral == 0.0
    loop.output(-2.0)
    loop.integrate_unless_winding(unclamped=400.0, limit=300.0)  # error pulls back: integrate
    assert loop.integral == pytest.approx(-2.0)
    loop.output(1.0)
    loop.integrate_unless_winding(unclamped=10.0, limit=300.0)
    assert loop.integral == pytest.approx(-1.0)


def test_observer_estimates_converge_to_the_simulated_tool_without_noise():
    scenario = load_scenario(None, ['controller.name="lqg"', "sensors.noise=false", *SHORT])
    result = run_scenario(scenario)
    trace, profile = result.trace, result.bench.profile
    c, idx = trace.control, trace.control_index
    true_angle = trace.fine["tool_angle_rad"][idx]
    true_speed = trace.fine["tool_speed_rad_s"][idx]
    t = c["time_s"]
    rundown = profile.segment("rundown")
    plateau = (t > rundown.start_s + 0.5 * rundown.duration_s) & (t < rundown.end_s)
    assert plateau.sum() > 50
    # On a constant-speed plateau the random-walk model is exact: the estimate is the truth.
    assert np.max(np.abs(c["estimated_tool_speed_rad_s"] - true_speed)[plateau]) < 1e-3
    assert np.max(np.abs(c["estimated_tool_angle_rad"] - true_angle)[plateau]) < 1e-6
    assert np.max(np.abs(c["estimated_tool_accel_rad_s2"])[plateau]) < 1.0
    # Everywhere the estimate stays close (the ramps' acceleration jumps are the worst).
    assert np.max(np.abs(c["estimated_tool_angle_rad"] - true_angle)) < 2e-3


@pytest.mark.parametrize("name", ["lqg", "ff_current"])
def test_torque_step_settles_without_large_overshoot(name):
    scenario = load_scenario(None, [f'controller.name="{name}"'])
    result = run_torque_step(scenario, StepSettings(duration_s=0.04))
    assert result["status"] == "completed"
    assert result["settling_time_s"] < 0.02
    assert result["overshoot_pct"] < 25.0
    assert abs(result["final_error_Nm"]) < 0.5
    assert 0.0 < result["rise_time_s"] < result["settling_time_s"]


def test_unstable_gain_is_reported_as_divergence_with_a_partial_trace():
    sets = ['controller.name="pid"', "controller.pid.kp_V_per_rad=1e5", *SHORT]
    bench = build_bench(load_scenario(None, sets))
    # The linear analysis already says so ...
    law = bench.controller.context.law
    assert spectral_radius(closed_loop_matrix(bench.controller, plant_of(bench),
                                              law.snug_angle_rad - 0.1)) > 1.0
    # ... and the simulation stops the run, keeps what it has and marks it.
    result = run_scenario(load_scenario(None, sets))
    assert result.metrics["status"] == "diverged" and result.metrics["diverged"]
    assert result.trace.sim_time_s < 0.5 * result.bench.profile.duration_s
    assert len(result.trace.fine["time_s"]) > 1
    assert not result.metrics["R1_pass"]


def test_every_registered_controller_has_parameters_and_telemetry():
    for name in ("pid", "ff", "ff_current", "lqg"):
        params_cls, cls = CONTROLLERS[name]
        assert "reference_motor_angle_rad" in cls.telemetry_keys
    for name in ("ff", "ff_current", "lqg"):
        assert "estimated_tool_angle_rad" in CONTROLLERS[name][1].telemetry_keys
        assert "estimated_tool_speed_rad_s" in CONTROLLERS[name][1].telemetry_keys
    bench = bench_for("lqg")
    command = bench.controller.update(Measurement(0.0, 5.0, 5.0 / 750, 0.0, 5.0))
    assert abs(command) <= bench.controller.context.plant.voltage_limit_V


def test_lqg_runs_on_quantised_sensors_and_sees_only_quantised_values():
    counts, lsb = 2**18, 0.01
    sets = ['controller.name="lqg"', f"sensors.encoder_counts_per_rev={counts}",
            f"sensors.torque_lsb_Nm={lsb}", "sensors.current_lsb_A=0.02", *SHORT]
    result = run_scenario(load_scenario(None, sets))
    c = result.trace.control
    step = 2 * np.pi / counts
    angles = c["measured_motor_angle_rad"] / step
    np.testing.assert_allclose(angles, np.round(angles), atol=1e-6)
    torques = c["measured_spring_torque_Nm"] / lsb
    np.testing.assert_allclose(torques, np.round(torques), atol=1e-6)
    assert result.metrics["status"] == "completed"
    # Quantisation at these steps is far below the default noise: R1 still holds.
    assert result.metrics["max_torque_error_after_snug_Nm"] < 0.5


def test_sensor_error_variances_are_what_the_quantised_noisy_sensors_give():
    """The variance each channel's measurement error has (the estimators' assumption), against
    the sensor model's readings of slowly moving true signals."""
    settings = SensorSettings(current_noise_A=0.02, angle_noise_rad=1e-4, torque_noise_Nm=0.01,
                              encoder_counts_per_rev=4096, torque_lsb_Nm=0.05,
                              current_lsb_A=0.0)
    sensors = SensorModel(settings, np.random.default_rng(3))
    n = 40000
    truth = np.column_stack([np.linspace(1.0, 7.3, n), np.linspace(0.0, 40.0, n),
                             np.linspace(5.0, 51.7, n)])
    errors = np.array([[m.current_A, m.motor_angle_rad, m.spring_torque_Nm]
                       for m in (sensors.measure(0.0, i, a, 0.0, t) for i, a, t in truth)]) - truth
    expected = settings.error_variances()
    # Quantisation alone (encoder step 1.5 mrad >> 0.1 mrad noise) is step^2 / 12.
    assert expected[1] == pytest.approx((2 * np.pi / 4096)**2 / 12 + 1e-8)
    np.testing.assert_allclose(errors.var(axis=0), expected, rtol=0.03)
    assert settings.error_variances(noise=False)[0] == 0.0


def test_lqg_assumes_the_bench_sensors_and_so_runs_on_a_coarse_encoder():
    """A 4096-count encoder (1.5 mrad steps, the size of the torque limit's twist): the
    estimator designed for the default 1e-5 rad angle noise diverges; by default it assumes the
    sensors the scenario has, and meets R0 and R1."""
    sets = ["sensors.encoder_counts_per_rev=4096", 'run.engine="exact"']
    believed = run_scenario(load_scenario(None, [*sets, "controller.lqg.angle_noise_rad=1e-5"]))
    assert believed.metrics["diverged"]
    result = run_scenario(load_scenario(None, sets))
    assert result.metrics["status"] == "completed"
    assert result.metrics["R0_pass"] and result.metrics["R1_pass"]
    # Explicit levels still win over the bench's.
    bench = bench_for("lqg", "sensors.torque_noise_Nm=0.2")
    context = bench.controller.context
    assert bench.controller.measurement_variances[2] == pytest.approx(0.2**2)
    explicit = build_controller("lqg", LQGParams(torque_noise_Nm=0.05), context)
    default = bench_for("lqg").controller
    np.testing.assert_array_equal(explicit.kernel_params, default.kernel_params)


def _time_to_half(t: np.ndarray, estimate: np.ndarray, jump: float, after_s: float) -> float:
    """How long after `after_s` the estimate first covers half of a `jump` from zero (s)."""
    past_half = (t >= after_s) & (estimate / jump > 0.5)
    return float(t[np.flatnonzero(past_half)[0]] - after_s)


def test_feedforward_filter_follows_the_tool_acceleration_faster_than_the_estimator():
    scenario = load_scenario(None, ['controller.name="lqg"', "sensors.noise=false",
                                    'run.engine="exact"', *SHORT])
    result = run_scenario(scenario)
    trace, profile = result.trace, result.bench.profile
    c = trace.control
    t = c["time_s"]
    slowdown = profile.segment("snug slowdown")
    jump = slowdown.accel_rad_s2
    assert jump < -1000.0
    fast = _time_to_half(t, c["feedforward_tool_accel_rad_s2"], jump, slowdown.start_s)
    slow = _time_to_half(t, c["estimated_tool_accel_rad_s2"], jump, slowdown.start_s)
    assert fast < 0.3e-3 and slow > 1.5 * fast
    # The decay of the tool model biases both towards zero; the faster filter less.
    late = (t > slowdown.start_s + 2e-3) & (t < slowdown.end_s)
    assert np.all(np.abs(c["feedforward_tool_accel_rad_s2"][late] / jump - 1.0) < 0.2)
    assert np.all(np.abs(c["estimated_tool_accel_rad_s2"][late] / jump - 1.0) > 0.2)
    # Both are estimates of the same tool: on the rundown plateau both see it at rest.
    rundown = profile.segment("rundown")
    plateau = (t > rundown.start_s + 0.5 * rundown.duration_s) & (t < rundown.end_s)
    assert np.max(np.abs(c["feedforward_tool_accel_rad_s2"][plateau])) < 1.0


def test_feedforward_filter_with_a_random_walk_tool_model_follows_a_ramp_without_bias():
    """feedforward_accel_decay_per_s = 0: the feedforward's filter models the tool's
    acceleration as a random walk, so on the snug slow-down's constant deceleration (the
    profile's, known exactly) its estimate settles on the truth, where the decaying model of
    the estimator (and by default of the filter) stays short of it. Unset, the filter takes
    the estimator's decay."""
    sets = ['controller.name="lqg"', "sensors.noise=false", 'run.engine="exact"', *SHORT]
    result = run_scenario(load_scenario(None, [
        *sets, "controller.lqg.feedforward_accel_decay_per_s=0.0"]))
    c, slowdown = result.trace.control, result.bench.profile.segment("snug slowdown")
    late = (c["time_s"] > slowdown.start_s + 3e-3) & (c["time_s"] < slowdown.end_s - 1e-3)
    jump = slowdown.accel_rad_s2
    assert np.all(np.abs(c["feedforward_tool_accel_rad_s2"][late] / jump - 1.0) < 0.02)
    assert np.all(np.abs(c["estimated_tool_accel_rad_s2"][late] / jump - 1.0) > 0.2)
    context = bench_for("lqg").controller.context
    decay = LQGParams().tool_accel_decay_per_s
    explicit = build_controller("lqg", LQGParams(feedforward_accel_decay_per_s=decay), context)
    np.testing.assert_array_equal(explicit.kernel_params,
                                  build_controller("lqg", LQGParams(), context).kernel_params)


def test_feedforward_filter_of_the_estimators_jerk_density_is_the_estimator():
    sets = ['controller.name="lqg"', 'run.engine="exact"', *SHORT]
    traces = [run_scenario(load_scenario(None, [*sets, setting])).trace for setting in
              ("controller.lqg.feedforward_jerk_psd=0.0",
               f"controller.lqg.feedforward_jerk_psd={LQGParams().tool_jerk_psd}")]
    np.testing.assert_array_equal(traces[0].fine["voltage_V"], traces[1].fine["voltage_V"])
    own = traces[1].control
    np.testing.assert_array_equal(own["feedforward_tool_accel_rad_s2"],
                                  own["estimated_tool_accel_rad_s2"])


def test_feedforward_filter_lowers_the_error_at_10_khz_with_the_delay():
    sets = ['controller.name="lqg"', 'run.engine="exact"', "run.control_rate_Hz=10000.0"]
    worst = []
    for psd in (0.0, LQGParams().feedforward_jerk_psd):
        errors = []
        for seed in (0, 1):
            metrics = run_scenario(load_scenario(None, [
                *sets, f"run.seed={seed}", f"controller.lqg.feedforward_jerk_psd={psd}"])).metrics
            errors += [metrics["max_torque_error_before_snug_Nm"],
                       metrics["max_torque_error_after_snug_Nm"]]
        worst.append(max(errors))
    assert worst[1] < 0.9 * worst[0]
