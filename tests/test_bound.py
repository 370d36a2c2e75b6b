"""The physical bound (bound.py): the LP on a plant solved by hand, its trajectory against an
independent integration of the bench, and the bound against what a controller achieves."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jointsim.cli import main
from jointsim.engines.exact import linear_model
from jointsim.io.runs import run_bench
from jointsim.io.scenario import build_bench, load_scenario
from jointsim.joints.laws import ideal_torque
from jointsim.physics.drivetrain import tendon_coefficients
from jointsim.physics.sensors import SensorModel
from jointsim.studies.bound import (
    Alternative,
    TrackingProblem,
    bench_bound,
    figure_end_s,
    solve_tracking,
)


def kinked_ramp_bound(a: float, b: float, v_max: float, rho: float, lead: float,
                      tau: float) -> float:
    """The smallest max |r - x| for x' = -a x + b v, |v| <= V, x(0) = 0, tracking r(t) = 0 for
    t < t_s = lead and r = rho (t - t_s) for t_s <= t <= t_s + tau, with the future known.

    Let E be the max error. Lower bound: |e(t_s)| <= E gives x(t_s) <= E; the fastest rise from
    there (v = V, the comparison principle) reaches x(t_s + tau) <= E q + (bV/a)(1 - q), q =
    exp(-a tau); e(t_s + tau) <= E needs x >= rho tau - E. Together:
        E >= (rho tau - (bV/a)(1 - q)) / (1 + q).
    Achieved: hold x = E before t_s (v = aE/b <= V), having got there from 0 (possible when
    (bV/a)(1 - exp(-a t_s)) >= E), then v = V: e = rho s - E exp(-as) - (bV/a)(1 - exp(-as)) rises
    monotonically (e' > 0 when rho > bV - aE) from -E to +E. Without lead (t_s = 0) x(0) = 0
    is fixed instead of x(t_s) = E, so E = rho tau - (bV/a)(1 - q) (e rises from 0)."""
    q = np.exp(-a * tau)
    rise = b * v_max / a * (1.0 - q)
    if lead == 0.0:
        return rho * tau - rise
    bound = (rho * tau - rise) / (1.0 + q)
    assert b * v_max / a * (1.0 - np.exp(-a * lead)) >= bound  # the lead is long enough
    assert rho > b * v_max - a * bound and a * bound / b <= v_max
    return bound


@pytest.mark.parametrize("lead", [0.2, 0.0])
def test_first_order_plant_kinked_ramp_matches_the_analytic_bound(lead: float) -> None:
    """The plant discretised exactly with ZOH (phi = exp(-ah), gamma = b(1 - phi)/a); t_s and
    t_s + tau lie on the grid, where the analytic optimum's error peaks, and the optimal voltage
    is piecewise constant on control periods, so the discrete optimum is the continuous one: the
    tolerance is the LP solver's (1e-7), not a discretisation error."""
    a, b, v_max, rho, tau = 2.0, 2.0, 1.0, 3.0, 0.1
    h, substeps = 1e-3, 2
    n = round((lead + tau) / h) + 2 * substeps  # a whole number of periods past the end
    t = np.arange(n) * h
    reference = np.where(t >= lead, rho * (t - lead), 0.0)
    phi = np.exp(-a * h)
    problem = TrackingProblem(phi=np.array([[phi]]), gamma=np.array([b * (1 - phi) / a]),
                              forcing=np.zeros((n, 1)), output_row=np.array([-1.0]),
                              offset=reference, counted=t <= lead + tau + 1e-12,
                              substeps=substeps, x_init=np.zeros(1), v_max_V=v_max)
    solution = solve_tracking(problem)
    expected = kinked_ramp_bound(a, b, v_max, rho, lead, tau)
    assert solution.max_error == pytest.approx(expected, rel=1e-6)
    assert np.all(np.abs(solution.voltages_V) <= v_max * (1 + 1e-9))
    # the reported error is the plant's: step x by the held voltages independently
    x, error = 0.0, []
    for k in range(n):
        error.append(reference[k] - x)
        x = phi * x + b * (1 - phi) / a * solution.voltages_V[k // substeps]
    np.testing.assert_allclose(solution.error, error, atol=1e-9)


@pytest.mark.parametrize("alternative", ["flat", "down"])
def test_first_order_plant_causal_bound(alternative: str) -> None:
    """Causal: a second reference shares the voltages until t_s. If it stays at 0 (no kink),
    holding x(t_s) = E is allowed for it too (it returns inside [0, E] afterwards), so the bound
    is the anticipating one. If it ramps down (-rho (t - t_s)), x(t_s) = x_s needs
    E >= rho tau - rise + |x_s| q for one of the two (the lower bound above, mirrored), so
    x_s = 0 and E is the one without lead: rho tau - (bV/a)(1 - q). Shared: the periods that
    start before t_s (the continuous controller reacts at t_s), so the discrete optimum is the
    continuous one as above."""
    a, b, v_max, rho, tau, lead = 2.0, 2.0, 1.0, 3.0, 0.1, 0.2
    h, substeps = 1e-3, 2
    n = round((lead + tau) / h) + 2 * substeps
    t = np.arange(n) * h
    up = np.where(t >= lead, rho * (t - lead), 0.0)
    other = np.zeros(n) if alternative == "flat" else -up
    phi = np.exp(-a * h)
    problem = TrackingProblem(phi=np.array([[phi]]), gamma=np.array([b * (1 - phi) / a]),
                              forcing=np.zeros((n, 1)), output_row=np.array([-1.0]),
                              offset=up, counted=t <= lead + tau + 1e-12, substeps=substeps,
                              x_init=np.zeros(1), v_max_V=v_max,
                              alternatives=(Alternative(
                                  offset=other, shared_periods=round(lead / (h * substeps))),))
    expected = kinked_ramp_bound(a, b, v_max, rho, lead if alternative == "flat" else 0.0, tau)
    assert solve_tracking(problem).max_error == pytest.approx(expected, rel=1e-6)


@pytest.fixture(scope="module")
def bench():
    """The default bench at 10 kHz, without noise, on the exact engine (the LP's plant)."""
    scenario = load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact",
                                    "sensors.noise=false"])
    return scenario, build_bench(scenario)


def _short(bench, **kwargs):
    """The bound over the snug kink: from 20 ms before snug to 3 ms after it."""
    snug = bench.profile.segment("snug slowdown").end_s
    return bench_bound(bench, end_s=snug + 3e-3, **kwargs)


def _errors_under(b, profile, x, start_s: float, voltages: np.ndarray, substeps: int
                  ) -> np.ndarray:
    """T_m - T_ideal at every physics step of the held voltages (one a period, from start_s)
    on the continuous affine bench with the tool on `profile`, from the state x (solve_ivp,
    period by period)."""
    model = linear_model(b.drivetrain)
    period = substeps * b.run.timestep_s
    coef = tendon_coefficients(b.drivetrain.model, b.drivetrain.spring_tendon)
    k_s = b.drivetrain.parameters().spring_stiffness_Nm_per_rad

    def rhs(t, x, v):
        angle, speed, _ = profile.sample(t)
        return model.A @ x + model.B * v + model.E @ [angle, speed] + model.f0

    errors = []
    for j, v in enumerate(voltages):
        start = start_s + j * period
        times = start + np.arange(substeps) * b.run.timestep_s
        sol = solve_ivp(rhs, (start, start + period), x, args=(v,), t_eval=times, rtol=1e-10,
                        atol=1e-12, method="DOP853")
        angle, _, accel = profile.sample(times)
        torque = k_s * (coef[model.bench_dofs] @ sol.y[:len(model.bench_dofs)] +
                        coef[b.drivetrain.tool_dof] * angle)
        errors.append(torque - ideal_torque(b.law, b.screw_inertia_kgm2, angle, accel))
        x = solve_ivp(rhs, (start, start + period), x, args=(v,), rtol=1e-10, atol=1e-12,
                      method="DOP853").y[:, -1]
    return np.concatenate(errors)


def test_bench_trajectory_matches_an_integration_of_the_continuous_model(bench) -> None:
    """The LP's error trace is what the held voltages do to the continuous affine bench
    (solve_ivp, period by period), starting in exact tracking (zero error, steady)."""
    _, b = bench
    result = _short(b)
    model = linear_model(b.drivetrain)
    x = result.solution.states[0]
    n = len(model.bench_dofs)
    _, tool_speed, _ = b.profile.sample(result.window_start_s)
    # exact tracking: turning with the tool, no acceleration (the voltage is the LP's)
    np.testing.assert_allclose(x[n:2 * n], tool_speed, rtol=1e-12)
    angle, speed, _ = b.profile.sample(result.window_start_s)
    rate = model.A @ x + model.E @ [angle, speed] + model.f0
    assert np.allclose(rate[n:2 * n], 0.0, atol=1e-6)
    errors = _errors_under(b, b.profile, x, result.window_start_s, result.solution.voltages_V,
                           result.substeps)
    np.testing.assert_allclose(errors, result.solution.error, atol=1e-4)
    assert abs(result.solution.error[0]) < 1e-9


def test_unknown_tool_voltages_keep_every_motion_within_the_figure(bench) -> None:
    """The unknown-tool LP is a strategy a controller could follow: the real motion and each
    alternative (the jump moved) get the same voltages until the sensors tell them apart and
    their own after, and on the continuous bench (solve_ivp) every motion's error stays within
    the figure while shared and, in a motion whose jump comes later, after they are told apart
    until its jump. A figure that counted an alternative's error only while the voltages were
    shared let the LP brake early for a jump that may come and never pay for it in the motion
    where it comes later (the slow-down's start at 10 kHz: 0.213 Nm then, the 2 ms later
    motion's error driven to 420 Nm once told apart)."""
    from jointsim.studies import bound as B

    _, quiet = bench
    b = replace(quiet, sensors=build_bench(load_scenario(None, [
        "run.control_rate_Hz=10000", "run.engine=exact"])).sensors)
    snug = b.profile.segment("snug slowdown").end_s
    window = B._window(b, B.LEAD_S, snug + B.LATER_BY_S + B.TAIL_S, None)
    (index, jump), = [(k, j) for k, j in B.tool_jumps(b.profile, 0.0, snug - 1e-3)
                      if j.segment == "snug slowdown"]
    found = B.jump_bound(window, index, jump, B.DETECTION_SIGMA, window.reference(b.profile))
    solution, result = found.bound.solution, found.bound
    figure = solution.max_error
    assert figure > 0.2
    period = 1.0 / result.control_rate_Hz
    start = solution.states[0]
    real = _errors_under(b, b.profile, start, result.window_start_s, solution.voltages_V,
                         result.substeps)
    assert np.abs(real).max() <= figure + 1e-4
    assert len(found.alternatives) == len(solution.alternative_voltages_V) > 2
    delay = b.run.delay_samples * period
    times = result.window_start_s + b.run.timestep_s * np.arange(len(real))
    for (moved, told, shift), voltages in zip(found.alternatives,
                                              solution.alternative_voltages_V, strict=True):
        errors = _errors_of_a_motion(b, result, moved, told, voltages)
        # while shared and, where the jump comes later, until it comes
        counted = times <= max(told + delay, jump.time_s + shift) + 1e-12
        assert np.abs(errors[counted]).max() <= figure + 1e-4, (shift, told)
        if shift >= B.LATER_BY_S:
            assert times[counted][-1] > told + 1e-3  # long after the motions are told apart

def test_bound_is_positive_below_lqg_and_grows_with_less_voltage(bench) -> None:
    """No controller beats the bound: lqg's max error over the same steps (same plant, same
    rate) is above it; the bound is not zero (the kink needs a jerk the voltage limits) and a
    lower voltage limit raises it."""
    scenario, b = bench
    result = _short(b)
    trace = run_bench(scenario, b).trace
    t = trace.fine["time_s"]
    inside = (t >= result.window_start_s - 1e-12) & (t < result.window_end_s - 1e-12)
    lqg = float(np.abs(trace.torque_error_Nm[inside]).max())
    assert 0.005 < result.solution.max_error < lqg
    lower = _short(b, voltage_limit_V=150.0)
    assert lower.solution.max_error > 1.2 * result.solution.max_error


def test_causal_bound_is_above_the_anticipating_one(bench) -> None:
    """Not knowing the kink comes costs: the causal bound is above the anticipating one, and
    with the one-sample delay above the one without."""
    _, b = bench
    anticipating = _short(b).solution.max_error
    causal = _short(b, figure="causal").solution.max_error
    assert causal > 2.0 * anticipating
    prompt = replace(b, run=replace(b.run, delay_samples=0))
    assert _short(prompt, figure="causal").solution.max_error < causal


def test_cli_bound_writes_json_and_refuses_bad_input(tmp_path, capsys) -> None:
    out = tmp_path / "bound.json"
    assert main(["bound", "--set", "run.control_rate_Hz=2000", "--detect-then-act", "--out",
                 str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum("max |T_m - T_ideal| >=" in line for line in lines) == 5
    figures = {f["figure"]: f for f in json.loads(out.read_text())["figures"]}
    assert list(figures) == ["window", "causal", "unknown_tool", "detect_then_act",
                             "detect_then_act_any_sign"]
    assert figures["window"]["bound_Nm"] <= figures["causal"]["bound_Nm"]
    sure_of_sign, any_sign = (figures[name]["bound_Nm"] for name in
                              ("detect_then_act", "detect_then_act_any_sign"))
    assert any_sign >= sure_of_sign > 0
    assert "mirror" in figures["detect_then_act_any_sign"]["bounds"]
    assert main(["bound", "--lead-ms", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--lead-ms" in err[0]
    assert main(["bound", "--detection-sigma", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--detection-sigma -1: must be in (0, 100]" in err[0]


def test_alternative_given_as_forcing_is_the_same_problem() -> None:
    """The causal 'down' case again, with the alternative's reference moved into its forcing:
    x~ = x - r obeys x~[k+1] = phi x~[k] + gamma v + (phi r[k] - r[k+1]) exactly, and its error
    is -x~; the LP must give the hand-derived bound. Counting the alternative's error only while
    the voltages are shared leaves the first reference alone: the bound with anticipation."""
    a, b, v_max, rho, tau, lead = 2.0, 2.0, 1.0, 3.0, 0.1, 0.2
    h, substeps = 1e-3, 2
    n = round((lead + tau) / h) + 2 * substeps
    t = np.arange(n + 1) * h
    up = np.where(t >= lead, rho * (t - lead), 0.0)
    down = -up
    phi = np.exp(-a * h)
    counted = t[:n] <= lead + tau + 1e-12
    common = dict(phi=np.array([[phi]]), gamma=np.array([b * (1 - phi) / a]),
                  forcing=np.zeros((n, 1)), output_row=np.array([-1.0]), offset=up[:n],
                  counted=counted, substeps=substeps, x_init=np.zeros(1), v_max_V=v_max)
    alternative = partial(Alternative, offset=np.zeros(n),
                          forcing=(phi * down[:n] - down[1:])[:, None],
                          shared_periods=round(lead / (h * substeps)))
    moved = solve_tracking(TrackingProblem(**common, alternatives=(alternative(counted=counted),)))
    assert moved.max_error == pytest.approx(kinked_ramp_bound(a, b, v_max, rho, 0.0, tau),
                                            rel=1e-6)
    early = solve_tracking(TrackingProblem(
        **common, alternatives=(alternative(counted=t[:n] < lead - 1e-12),)))
    assert early.max_error == pytest.approx(kinked_ramp_bound(a, b, v_max, rho, lead, tau),
                                            rel=1e-6)


@pytest.mark.parametrize("shift_s", [2e-3, -2e-4])
def test_moved_jump_is_the_profile_until_its_jump_and_continuous(shift_s: float) -> None:
    """An alternative motion: the same as the profile until the earlier of its and the
    profile's jump, the segment that ends there prolonged (shortened) at its own acceleration,
    the next one's acceleration after, speed continuous at every boundary."""
    from jointsim.studies.bound import later_jump, tool_jumps

    scenario = load_scenario(None, [])
    profile = build_bench(scenario).profile
    jumps = tool_jumps(profile, 0.0, profile.duration_s)
    assert [j.segment for _, j in jumps][:3] == ["rundown", "snug slowdown", "first stage"]
    for index, jump in jumps:
        moved = later_jump(profile, index, shift_s)
        before = np.linspace(0.0, jump.time_s + min(shift_s, 0.0), 200, endpoint=False)
        for ours, theirs in zip(profile.sample(before), moved.sample(before), strict=True):
            np.testing.assert_allclose(theirs, ours, rtol=0, atol=1e-12)
        ended, begun = profile.segments[index], profile.segments[index + 1]
        between = jump.time_s + 0.5 * shift_s
        _, speed, accel = moved.sample(np.array([between]))
        expected_accel = ended.accel_rad_s2 if shift_s > 0 else begun.accel_rad_s2
        assert accel[0] == pytest.approx(expected_accel, rel=1e-12, abs=1e-9)
        if shift_s > 0:
            assert speed[0] == pytest.approx(ended.end_speed_rad_s + 0.5 * shift_s
                                             * ended.accel_rad_s2, rel=1e-12)
        for left, right in zip(moved.segments[:-1], moved.segments[1:], strict=True):
            assert right.start_speed_rad_s == pytest.approx(left.end_speed_rad_s, abs=1e-12)


def _difference_distance(b, first, second, start_s, times, sigma):
    """The measurements' Mahalanobis distance of two tool motions under the same voltages, by
    solve_ivp on the continuous difference system d(dx)/dt = A dx + E [d theta_t, d w_t]
    (zero voltage difference, dx = 0 at the window's start)."""
    model = linear_model(b.drivetrain)
    train = b.drivetrain
    dofs = list(model.bench_dofs)
    coef = tendon_coefficients(train.model, train.transducer_tendon) * \
        train.transducer_stiffness_Nm_per_rad

    def tool(t):
        a1, w1, _ = first.sample(np.array([t]))
        a2, w2, _ = second.sample(np.array([t]))
        return np.array([a1[0] - a2[0], w1[0] - w2[0]])

    def rhs(t, dx):
        return model.A @ dx + model.E @ tool(t)

    sol = solve_ivp(rhs, (start_s, times[-1]), np.zeros(len(model.A)), t_eval=times,
                    rtol=1e-11, atol=1e-14, method="DOP853", max_step=2e-5)
    current = sol.y[-1]
    angle = sol.y[dofs.index(train.rotor_dof)]
    torque = coef[dofs] @ sol.y[:len(dofs)] + coef[train.tool_dof] * np.array(
        [tool(t)[0] for t in times])
    seen = np.vstack([current, angle, torque]) / np.asarray(sigma)[:, None]
    return np.sqrt(np.cumsum(np.sum(seen**2, axis=0)))


def test_told_apart_matches_an_independent_integration(bench) -> None:
    """When the sensors tell a jump of the tool's acceleration from its later alternative: the
    first control instant at which the Mahalanobis distance of the measurement sequences,
    integrated independently, reaches DETECTION_SIGMA; without noise, the first instant after
    the jump."""
    from jointsim.studies import bound as B

    scenario, quiet = bench
    b = replace(quiet, sensors=build_bench(load_scenario(None, [
        "run.control_rate_Hz=10000", "run.engine=exact"])).sensors)
    end = b.profile.segment(B.REPORTED_UNTIL).end_s
    window = B._window(b, B.LEAD_S, end, None)
    forcing, _, angle = window.reference(b.profile)
    settings = b.sensors.settings
    sigma = (settings.current_noise_A, settings.angle_noise_rad, settings.torque_noise_Nm)
    period = 1.0 / b.run.control_rate_Hz
    instants = window.times[::window.substeps]
    for index, jump in B.tool_jumps(b.profile, instants[0], end - 2e-3):
        later = B.later_jump(b.profile, index, B.LATER_BY_S)
        forcing_b, _, angle_b = window.reference(later)
        told = B.told_apart_at(window, (forcing, angle), (forcing_b, angle_b))
        distance = _difference_distance(b, b.profile, later, instants[0], instants, sigma)
        expected = instants[np.argmax(distance >= B.DETECTION_SIGMA)]
        assert told == pytest.approx(expected, abs=1e-9), jump
        assert 1e-4 < told - jump.time_s < 1e-3  # a few samples: the noise hides the start
        quiet_window = B._window(quiet, B.LEAD_S, end, None)
        first_after = instants[instants > jump.time_s + 1e-12][0]
        assert B.told_apart_at(quiet_window, (forcing, angle), (forcing_b, angle_b)) == \
            pytest.approx(first_after, abs=1e-9)
    assert period == pytest.approx(instants[1] - instants[0])


def test_unknown_tool_figure_is_above_anticipation_and_grows_with_the_noise(bench) -> None:
    """Not knowing the tool costs: the figure is above the anticipating bound over the same
    steps; more sensor noise (later detection) does not lower it, and it stays below lqg's
    error over the same steps."""
    from jointsim.studies import bound as B

    scenario, quiet = bench
    noisy = build_bench(load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact"]))
    end = noisy.profile.segment("first stage").end_s - 1e-4  # the first stop begins after
    figure = B.bench_bound(noisy, "unknown_tool", end_s=end)
    assert [j.segment for j in figure.jumps] == ["snug slowdown", "first stage"]
    anticipating = B.bench_bound(noisy, "window", end_s=figure.window_end_s).solution.max_error
    assert figure.solution.max_error > 1.5 * anticipating
    louder = replace(noisy, sensors=SensorModel(replace(noisy.sensors.settings,
                                                        torque_noise_Nm=0.2),
                                                np.random.default_rng(0)))
    assert B.bench_bound(louder, "unknown_tool", end_s=end).solution.max_error > \
        figure.solution.max_error
    trace = run_bench(scenario, noisy).trace
    t = trace.fine["time_s"]
    inside = (t >= figure.window_start_s - 1e-12) & (t < figure.window_end_s - 1e-12)
    assert float(np.abs(trace.torque_error_Nm[inside]).max()) > figure.solution.max_error


def test_a_surer_detection_tells_each_jump_later_and_raises_the_figure() -> None:
    """At 5 instead of 3 standard deviations the sensors tell every jump later, and the
    alternatives share the voltages longer, so the figure is higher; the report says which
    distance it used."""
    from jointsim.studies import bound as B

    noisy = build_bench(load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact"]))
    end = noisy.profile.segment("first stage").end_s - 1e-4
    figures = [B.bench_bound(noisy, "unknown_tool", end_s=end, detection_sigma=sigma)
               for sigma in (3.0, 5.0)]
    for sure, unsure in zip(figures[1].jumps, figures[0].jumps, strict=True):
        assert sure.told_apart_s > unsure.told_apart_s
    assert figures[1].solution.max_error > figures[0].solution.max_error
    assert [f.as_json()["detection_sigma"] for f in figures] == [3.0, 5.0]
    assert "at 5 standard deviations" in figures[1].bounds


def test_moving_the_jump_both_ways_takes_away_the_known_instant(monkeypatch) -> None:
    """With one alternative, the jump LATER_BY_S later, the LP brakes exactly from the real
    jump's instant at a compromise rate: it knows when the jump would come. With the jump also
    moved both ways, from a period to 1.2 ms, the voltages are shared with motions whose jump
    comes at other instants, and the figure rises."""
    from jointsim.studies import bound as B

    noisy = build_bench(load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact"]))
    end = noisy.profile.segment("snug slowdown").end_s - 1e-4  # the slowdown's jump only
    family = B.bench_bound(noisy, "unknown_tool", end_s=end)
    index, = [k for k, j in B.tool_jumps(noisy.profile, 0.0, end) if j.segment == "snug slowdown"]
    assert [j.segment for j in family.jumps] == ["snug slowdown"]
    shifts = B.jump_shifts(noisy.profile, index, 1e-4)
    assert shifts[-1] == B.LATER_BY_S and min(shifts) == pytest.approx(-1.2e-3)
    assert sorted(abs(x) for x in shifts[:-1]) == pytest.approx(
        sorted(2 * [1e-4, 2e-4, 3e-4, 5e-4, 8e-4, 1.2e-3]))
    monkeypatch.setattr(B, "jump_shifts", lambda *args: [B.LATER_BY_S])
    single = B.bench_bound(noisy, "unknown_tool", end_s=end)
    assert family.solution.max_error > 1.3 * single.solution.max_error


def test_lp_falls_back_to_the_other_highs_methods(monkeypatch) -> None:
    """Where HiGHS's default stops without a status (gear_stage's stiff mesh did), the interior
    point method, then the dual simplex, are tried; the answer is still the hand-derived one,
    and an LP that no method solves is a ModelError naming the failure."""
    from scipy import optimize

    from jointsim.errors import ModelError
    from jointsim.studies import bound as B

    a, b, v_max, rho, tau = 2.0, 2.0, 1.0, 3.0, 0.1
    h, substeps = 1e-3, 2
    n = round(tau / h) + 4
    t = np.arange(n) * h
    phi = np.exp(-a * h)
    problem = TrackingProblem(phi=np.array([[phi]]), gamma=np.array([b * (1 - phi) / a]),
                              forcing=np.zeros((n, 1)), output_row=np.array([-1.0]),
                              offset=rho * t, counted=t <= tau + 1e-12, substeps=substeps,
                              x_init=np.zeros(1), v_max_V=v_max)
    real = optimize.linprog
    tried = []

    def flaky(*args, method, **kwargs):
        tried.append(method)
        if method != "highs-ds":
            return optimize.OptimizeResult(status=4, message="HiGHS Status 0: Not Set")
        return real(*args, method=method, **kwargs)

    monkeypatch.setattr(B.optimize, "linprog", flaky)
    assert solve_tracking(problem).max_error == pytest.approx(
        kinked_ramp_bound(a, b, v_max, rho, 0.0, tau), rel=1e-6)
    assert tried == list(B.METHODS)
    monkeypatch.setattr(B.optimize, "linprog", lambda *args, **kwargs: optimize.OptimizeResult(
        status=4, message="HiGHS Status 0: Not Set"))
    with pytest.raises(ModelError, match="Not Set"):
        solve_tracking(problem)


def test_free_start_is_the_bound_with_a_long_enough_lead() -> None:
    """x_init None leaves the LP the start state: on the kinked ramp without lead, it starts
    at x(0) = E, as a long lead would have let it get there, so the bound is the one with lead,
    (rho tau - (bV/a)(1 - q)) / (1 + q), not the one from x(0) = 0."""
    a, b, v_max, rho, tau = 2.0, 2.0, 1.0, 3.0, 0.1
    h, substeps = 1e-3, 2
    n = round(tau / h) + 2 * substeps
    t = np.arange(n) * h
    phi = np.exp(-a * h)
    problem = TrackingProblem(phi=np.array([[phi]]), gamma=np.array([b * (1 - phi) / a]),
                              forcing=np.zeros((n, 1)), output_row=np.array([-1.0]),
                              offset=rho * t, counted=t <= tau + 1e-12, substeps=substeps,
                              x_init=None, v_max_V=v_max)
    q = np.exp(-a * tau)
    expected = (rho * tau - b * v_max / a * (1.0 - q)) / (1.0 + q)
    assert solve_tracking(problem).max_error == pytest.approx(expected, rel=1e-6)


def test_unknown_tool_figure_does_not_need_the_whole_lead(bench, monkeypatch) -> None:
    """Each jump's LP starting JUMP_LEAD_S before it in a free state gives the figure of the
    LPs that start in exact tracking at the window's start (the relaxation is not below it by
    more than the solver's tolerance here, and never above it)."""
    from jointsim.studies import bound as B

    noisy = build_bench(load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact"]))
    end = noisy.profile.segment("first stage").end_s - 1e-4
    monkeypatch.setattr(B, "SHIFTS_S", (2e-4,))  # fewer alternatives: shorter LPs
    short = B.bench_bound(noisy, "unknown_tool", end_s=end).solution.max_error
    monkeypatch.setattr(B, "JUMP_LEAD_S", 1.0)
    whole = B.bench_bound(noisy, "unknown_tool", end_s=end).solution.max_error
    assert short <= whole + 1e-7
    assert short == pytest.approx(whole, rel=1e-3)


def test_a_figure_whose_window_starts_after_snug_reports_no_error_before_it(
        bench, monkeypatch) -> None:
    """The unknown-tool figure of the jumps whose LPs start after snug only (the pause's, more
    than JUMP_LEAD_S after it): its error before snug is none (null in the JSON, '-' in the
    summary), not a crash; the other figures start before snug and have one."""
    from jointsim.studies import bound as B

    noisy = build_bench(load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact"]))
    every_jump = B.tool_jumps
    after = noisy.profile.segment("snug slowdown").end_s + B.JUMP_LEAD_S + 1e-3
    monkeypatch.setattr(B, "tool_jumps", lambda *args: [
        (index, jump) for index, jump in every_jump(*args) if jump.time_s > after])
    monkeypatch.setattr(B, "SHIFTS_S", (2e-4,))
    figure = B.bench_bound(noisy, "unknown_tool", end_s=B.figure_end_s(noisy))
    assert figure.window_start_s > figure.snug_s
    assert figure.max_error_before_snug_Nm() is None
    assert figure.as_json()["max_error_before_snug_Nm"] is None
    assert "its error before snug - Nm" in figure.summary()
    causal = B.bench_bound(noisy, "causal", end_s=B.figure_end_s(noisy))
    assert causal.max_error_before_snug_Nm() > 0.0


def test_the_reported_window_figure_is_the_whole_windows_on_the_default_bench():
    """jointsim reports every figure to the end of the first stop (REPORTED_UNTIL): a lower
    bound of the figure over the whole R1 window, and on the default bench the same, because
    it binds at the snug kink."""
    from jointsim.studies import bound as B

    b = build_bench(load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact"]))
    whole = B.bench_bound(b, "window").solution.max_error
    reported = B.bench_bound(b, "window", end_s=B.figure_end_s(b)).solution.max_error
    assert B.figure_end_s(b) < b.profile.segment("final stop").end_s
    assert reported <= whole + 1e-9
    assert reported == pytest.approx(whole, rel=1e-6)


def test_an_unknown_tool_figure_does_not_depend_on_how_long_before_its_jumps_it_starts():
    """Every motion starts in the real one's exact tracking, which is right only where the
    tools have moved alike: the stiffest scenario's slow-down begins at the window's start, so
    its motions with that jump moved earlier need the window to start before them. Started
    there or 5 ms sooner (constant speed, where exact tracking costs nothing) the figure is the
    same; before the window made room for them it was 1.615 Nm at 20 ms (0.202 at 25)."""
    path = Path(__file__).parents[1] / "models" / "scenarios" / "two_stage_stiffest.toml"
    bench = build_bench(load_scenario(path))
    end_s = figure_end_s(bench)
    at_snug_lead, sooner = (bench_bound(bench, "unknown_tool", lead, end_s).solution.max_error
                            for lead in (0.02, 0.025))
    assert at_snug_lead == pytest.approx(sooner, abs=1e-6)
    assert at_snug_lead < 0.5


def test_mirrored_jump_is_the_profile_until_its_jump_then_jumps_the_other_way() -> None:
    """The mirror of a jump: the same motion until it, the acceleration after it as far on the
    other side of the one before, speed continuous, a plateau after it still a plateau."""
    from jointsim.studies.bound import mirrored_jump, tool_jumps

    profile = build_bench(load_scenario(None, [])).profile
    for index, jump in tool_jumps(profile, 0.0, profile.segment("first stop").end_s):
        mirror = mirrored_jump(profile, index)
        before = np.linspace(0.0, jump.time_s, 200, endpoint=False)
        for ours, theirs in zip(profile.sample(before), mirror.sample(before), strict=True):
            np.testing.assert_allclose(theirs, ours, rtol=0, atol=1e-12)
        after = mirror.segments[index + 1]
        assert after.accel_rad_s2 - profile.segments[index].accel_rad_s2 == pytest.approx(
            -jump.change_rad_s2, rel=1e-12)
        for left, right in zip(mirror.segments[:-1], mirror.segments[1:], strict=True):
            assert right.start_speed_rad_s == pytest.approx(left.end_speed_rad_s, abs=1e-12)
        if index + 2 < len(profile.segments) and profile.segments[index + 2].accel_rad_s2 == 0:
            assert mirror.segments[index + 2].accel_rad_s2 == 0.0


FEW_SHIFTS_S = (1e-4, 3e-4, 8e-4)


@pytest.fixture(scope="module")
def detect_then_act():
    """The slow-down's jump at 10 kHz (noisy sensors) in the three structures, with fewer
    moved instants (the test's time): the unknown-tool figure, the detect-then-act one, the
    detect-then-act one with mirrors, and the last one's LP with its motions."""
    from jointsim.studies import bound as B

    noisy = build_bench(load_scenario(None, ["run.control_rate_Hz=10000", "run.engine=exact"]))
    end = noisy.profile.segment("snug slowdown").end_s - 1e-4  # the slowdown's jump only
    (index, jump), = B.tool_jumps(noisy.profile, B._start_s(noisy, B.LEAD_S), end)
    window = B._window(noisy, B._unknown_tool_lead(noisy, B.LEAD_S, end),
                       end + B.LATER_BY_S + B.TAIL_S, None)
    lp = partial(B.detect_then_act_jump_bound, window, index, jump, B.DETECTION_SIGMA,
                 window.reference(noisy.profile))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(B, "SHIFTS_S", FEW_SHIFTS_S)
        found = lp(any_sign=True)
        figures = {"detect_then_act_any_sign": found.bound.solution.max_error,
                   "detect_then_act": lp(any_sign=False).bound.solution.max_error,
                   "unknown_tool": B.jump_bound(window, index, jump, B.DETECTION_SIGMA,
                                                window.reference(noisy.profile)
                                                ).bound.solution.max_error}
    return noisy, figures, index, jump, found


def test_detect_then_act_voltages_keep_every_motion_within_the_figure(detect_then_act) -> None:
    """The detect-then-act LP is a strategy a controller could follow: one voltage sequence (the
    trunk's, the motion whose jump has not come) shared by every motion until the sensors tell
    it from the trunk, its own after; on the continuous bench (solve_ivp) every motion's error,
    its mirror's too, stays within the figure over the whole window, the trunk's until its
    jump."""
    from jointsim.studies import bound as B

    b, _, index, jump, found = detect_then_act
    solution, result = found.bound.solution, found.bound
    figure = solution.max_error
    start = solution.states[0]
    trunk = _errors_under(b, B.later_jump(b.profile, index, B.LATER_BY_S), start,
                          result.window_start_s, solution.voltages_V, result.substeps)
    times = result.window_start_s + b.run.timestep_s * np.arange(len(trunk))
    assert np.abs(trunk[times <= jump.time_s + B.LATER_BY_S]).max() <= figure + 1e-4
    assert len(found.alternatives) == 2 * (1 + 2 * len(FEW_SHIFTS_S))
    for (motion, told, shift), voltages in zip(found.alternatives,
                                               solution.alternative_voltages_V, strict=True):
        errors = _errors_of_a_motion(b, result, motion, told, voltages)
        assert np.abs(errors).max() <= figure + 1e-4, (shift, told)


def _errors_of_a_motion(b, result, motion, told: float, voltages: np.ndarray) -> np.ndarray:
    """A motion's error (solve_ivp) under its voltages in the LP `result`, having checked that
    they are the first motion's until the sensors tell the two apart (told, s) and differ
    after."""
    from jointsim.studies import bound as B

    solution = result.solution
    period = 1.0 / result.control_rate_Hz
    instants = result.window_start_s + period * np.arange(len(solution.voltages_V))
    shared = B._shared_periods(instants, told - 1e-9, b.run.delay_samples * period)
    assert 0 < shared < len(voltages)
    np.testing.assert_allclose(voltages[:shared], solution.voltages_V[:shared], atol=1e-6)
    return _errors_under(b, motion, solution.states[0], result.window_start_s, voltages,
                         result.substeps)


def test_not_knowing_the_sign_costs_at_least_what_the_jump_does_before_it_is_seen(
        detect_then_act) -> None:
    """Under the same voltages the real motion and its mirror differ by 2 d(t), d what the jump
    alone does to the error (solve_ivp of both motions under one voltage sequence; any other
    shared sequence moves both alike), so one of them has |error| >= |d| at every step before
    its own voltages act: the any-sign figure is at least that, and above the figure that knows
    the sign, which may brake ahead of a jump whose direction it knows. The detect-then-act
    figure is at least the unknown-tool one, whose later motions pay for such braking only
    until told from the real motion."""
    from jointsim.studies import bound as B

    b, figures, _, _, found = detect_then_act
    solution, result = found.bound.solution, found.bound
    (real, told_real, _), (mirror, told_mirror, _) = found.alternatives[:2]
    assert real is b.profile
    start, voltages = solution.states[0], solution.voltages_V
    e_real, e_mirror = (_errors_under(b, motion, start, result.window_start_s, voltages,
                                      result.substeps) for motion in (real, mirror))
    period = 1.0 / result.control_rate_Hz
    instants = result.window_start_s + period * np.arange(len(voltages))
    acting = instants[B._shared_periods(instants, min(told_real, told_mirror) - 1e-9,
                                        b.run.delay_samples * period)]
    times = result.window_start_s + b.run.timestep_s * np.arange(len(e_real))
    jump_alone = 0.5 * np.abs(e_real - e_mirror)[times <= acting + 1e-12].max()
    assert jump_alone > 0.1
    assert figures["detect_then_act_any_sign"] >= jump_alone - 1e-4
    assert figures["detect_then_act_any_sign"] > 1.3 * figures["detect_then_act"]
    assert figures["detect_then_act"] >= figures["unknown_tool"] - 1e-6
