"""The tool-jump detector (controllers/jumps.py) against independent solutions: a step of the
tool's acceleration on the continuous bench integrated by solve_ivp, sensor noise alone, and in
the closed loop the profile's own acceleration jumps."""

import numpy as np
import pytest
import scipy.integrate
from conftest import EARLIER_LQG

from jointsim.controllers.design import JointSidePlant, zoh
from jointsim.controllers.jumps import jump_block, jump_correct, jump_memory_size, jump_predict
from jointsim.controllers.lqg import TOOL_ACCEL, LQGParams
from jointsim.controllers.observer import bench_model, design_estimator
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import build_bench, load_scenario

PERIOD_S = 1e-4
NOISE = np.array([0.05, 1e-5, 0.05])  # current A, motor angle rad, torque Nm (the defaults)


def _detector(sigma: float = 5.0, first_fraction: float = 1.0):
    plant = JointSidePlant.from_parameters(build_bench(load_scenario()).drivetrain.parameters())
    params = LQGParams()
    model = bench_model(plant, params.jump_filter_jerk_psd, params.jump_filter_disturbance_psd,
                        params.jump_filter_voltage_psd, *(NOISE**2), 0.0)
    tested = design_estimator(model, PERIOD_S)
    held_Ad = zoh(model.A, model.B, PERIOD_S)[0]
    block = jump_block(tested, tested, tested, held_Ad, TOOL_ACCEL, 20, sigma,
                       params.jump_min_rad_s2, params.jump_precision_rad_s2, first_fraction)
    return plant, block, model.A.shape[0]


def _run(block, n, measurements):
    """The corrections the detector applies, sample by sample, with no voltage."""
    memory = np.zeros(jump_memory_size(n, int(block[0])))
    scratch = np.empty(n)
    applied = []
    for y in measurements:
        applied.append(jump_correct(block, n, memory, y, np.zeros(n), np.zeros(n), scratch))
        jump_predict(block, n, memory, 0.0, scratch)
    return np.array(applied)


def _bench_at_rest_then_tool_step(plant, accel_rad_s2, start_s, times_s):
    """[i, theta, T_m] of the bench with no voltage while the tool, at rest until `start_s`,
    accelerates at `accel_rad_s2`: the continuous equations, by solve_ivp."""
    J, b, K = plant.inertia_kgm2, plant.damping_Nms_per_rad, plant.torque_constant_Nm_per_A
    R, L, k_s = plant.resistance_ohm, plant.inductance_H, plant.spring_Nm_per_rad

    def tool_angle(t):
        return 0.5 * accel_rad_s2 * max(t - start_s, 0.0)**2

    def rhs(t, z):
        i, theta, w = z
        return [(-R * i - K * w) / L, w, (K * i - b * w - k_s * (theta - tool_angle(t))) / J]

    sol = scipy.integrate.solve_ivp(rhs, (0.0, times_s[-1]), [0.0, 0.0, 0.0], t_eval=times_s,
                                    rtol=1e-11, atol=1e-14, max_step=1e-5)
    i, theta = sol.y[0], sol.y[1]
    twist = theta - np.array([tool_angle(t) for t in times_s])
    return np.stack([i, theta, k_s * twist], axis=1)


@pytest.mark.parametrize("start_samples, tolerance", [(20, 1e-6), (20.5, 0.04)])
def test_a_step_of_the_tool_acceleration_is_found_at_its_instant_and_size(start_samples,
                                                                          tolerance):
    plant, block, n = _detector()
    times = np.arange(60) * PERIOD_S
    measured = _bench_at_rest_then_tool_step(plant, -3000.0, start_samples * PERIOD_S, times)
    applied = _run(block, n, measured)
    found = np.nonzero(applied)[0]
    # Noise-free, the first window long enough to size it (jump_precision_rad_s2: 6 samples
    # at 10 kHz) finds it; then the same instant is refined, and the sum is the step the tool
    # made: exactly (to the ODE solver's accuracy) for a step at a sampling instant, where the
    # filter's discrete model is the continuous truth, within 4 % between two.
    assert 5 <= found[0] - start_samples <= 6
    assert applied.sum() == pytest.approx(-3000.0, rel=tolerance)


def test_sensor_noise_alone_is_no_jump_at_5_sigma_but_is_at_2():
    plant, block, n = _detector()
    _, loose, _ = _detector(sigma=2.0)
    rng = np.random.default_rng(7)
    noise = rng.standard_normal((20000, 3)) * NOISE  # 2 s at 10 kHz, the bench at rest
    assert np.count_nonzero(_run(block, n, noise)) == 0
    # the same noise at a 2 sigma threshold does set it off: the test can tell
    assert np.count_nonzero(_run(loose, n, noise)) > 0


@pytest.fixture(scope="module")
def noise_free_10kHz():
    # the detector's figures (README: lqg's tool-jump detector) are at its earlier 5 sigma and
    # 700 rad/s^2, with the weights of then
    sets = ["sensors.noise=false", "run.control_rate_Hz=10000.0", 'run.engine="exact"',
            *EARLIER_LQG]
    with_detector = run_scenario(load_scenario(None, sets))
    without = run_scenario(load_scenario(None, [*sets, "controller.lqg.jump_sigma=0.0"]))
    return with_detector, without


def test_in_the_loop_each_corner_of_the_profile_is_found_as_the_tool_made_it(noise_free_10kHz):
    trace = noise_free_10kHz[0].trace
    fine, control = trace.fine, trace.control
    # The profile's acceleration jumps, from the simulated tool's speed (the truth).
    accel = np.gradient(fine["tool_speed_rad_s"], fine["time_s"])
    corners = np.nonzero(np.abs(np.diff(accel)) > 500.0)[0][::2]
    steps = [accel[k + 3] - accel[k - 3] for k in corners]
    applied = control["tool_jump_correction_rad_s2"]
    for k, step in zip(corners[:4], steps[:4], strict=True):  # the slow-down's ends, the stop's
        start = fine["time_s"][k]
        near = (control["time_s"] >= start) & (control["time_s"] < start + 3e-3)
        found = control["time_s"][near][np.nonzero(applied[near])[0][0]]
        assert found - start < 1e-3
        assert applied[near].sum() == pytest.approx(step, rel=0.03)


def test_the_detector_lowers_the_error_before_snug_at_10kHz_with_the_delay(noise_free_10kHz):
    with_detector, without = (r.metrics["max_torque_error_before_snug_Nm"]
                              for r in noise_free_10kHz)
    assert with_detector < 0.97 * without
