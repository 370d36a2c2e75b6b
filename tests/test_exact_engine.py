"""The exact engine against independent solutions: an analytic forced oscillator for the
discretisation, `solve_ivp` on the SPEC's equations for the whole open-loop run, and the
refusal of drivetrains that are not linear.

The SPEC numbers are written out here on purpose: the tests must not read them from the code.
"""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jointsim import cli, compiled
from jointsim.engines.exact import discretise, exact_plant, exact_step, simulate_exact
from jointsim.engines.simulation import run_plant
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import MODELS_DIR, build_bench, load_scenario
from jointsim.physics.drivetrain import load_drivetrain
from jointsim.physics.linearise import AffineBench, linearity
from jointsim.tools.profile import SpeedProfile

R, L, K_M, J_M, B_M, K_S, V_MAX = 0.5, 2.0e-3, 1.0, 1.2e-3, 1.0e-3, 750.0, 300.0
DEFAULT = MODELS_DIR / "test_joint.xml"


# --- the discretisation against an analytic solution ------------------------------------------

def oscillator_reference(times, profile, omega, force):
    """x'' = omega^2 (theta_t(t) - x) + force from rest, by hand: within a piece of constant
    tool acceleration a, x = theta_t - a / omega^2 + force / omega^2 + e with e'' = -omega^2 e;
    at a jump of a, e jumps by the jump / omega^2 (x, x' and theta_t, w_t are continuous)."""
    theta, speed, _ = profile.sample(times)
    pieces = [(s.start_s, s.accel_rad_s2) for s in profile.segments] + [(profile.duration_s, 0.0)]
    out = np.zeros_like(times)
    e, de, start, accel = -force / omega**2 + pieces[0][1] / omega**2, 0.0, 0.0, pieces[0][1]
    for (begin, a), (end, _) in zip(pieces, pieces[1:] + [(math.inf, 0.0)], strict=True):
        if begin > 0.0:  # advance e to this piece's start, then apply the jump of a
            tau = begin - start
            e, de = (e * math.cos(omega * tau) + de / omega * math.sin(omega * tau),
                     -e * omega * math.sin(omega * tau) + de * math.cos(omega * tau))
            e, start, accel = e + (a - accel) / omega**2, begin, a
        inside = (times >= begin) & (times < end)
        tau = times[inside] - start
        homogeneous = e * np.cos(omega * tau) + de / omega * np.sin(omega * tau)
        out[inside] = theta[inside] - accel / omega**2 + force / omega**2 + homogeneous
    return out, speed


def test_discretisation_is_exact_for_a_forced_oscillator_across_segment_boundaries():
    omega, beta, offset, voltage = 2 * math.pi * 200.0, 3.0, -40.0, 25.0
    bench = AffineBench(A=np.array([[0.0, 1.0], [-omega**2, 0.0]]), B=np.array([0.0, beta]),
                        E=np.array([[0.0, 0.0], [omega**2, 0.0]]), f0=np.array([0.0, offset]),
                        bench_dofs=np.array([0]))
    # segment ends at 12.34567 ms, 20.00003 ms, 31.5 ms: inside steps of h = 1e-4 s
    profile = SpeedProfile([("ramp", 0.01234567, 0.0, 60.0), ("coast", 0.00765436, 60.0, 60.0),
                            ("stop", 0.01149997, 60.0, 0.0)])
    h, n_steps = 1e-4, 400
    plant = discretise(bench, profile, h, n_steps)
    x = np.zeros((n_steps + 1, 2))
    for k in range(n_steps):
        x[k + 1] = plant.phi @ x[k] + plant.gamma * voltage + plant.forcing[k]
    times = np.arange(n_steps + 1) * h
    angle, _ = oscillator_reference(times, profile, omega, beta * voltage + offset)
    scale = np.abs(angle).max()
    assert scale > 1.0
    assert np.abs(x[:, 0] - angle).max() < 1e-12 * scale
    # the tool angle and speed the plant carries are the profile's, exactly
    assert np.array_equal(plant.tool_angle_rad, profile.sample(times)[0])
    # a step treated with its mean acceleration (as the MuJoCo tool drive does) would be off by
    # about omega^2 (a1 - a2) h^2 / 8 per straddled step, far above the tolerance above
    assert omega**2 * (60.0 / 0.01234567) * h**2 / 8 > 1e3 * 1e-12 * scale


# --- the whole exact engine against solve_ivp on the SPEC's equations -----------------------

OPEN_LOOP = ['controller.name="constant"', "controller.constant.voltage_V=40.0",
             "controller.constant.step_time_s=0.06", "controller.constant.step_voltage_V=-400.0",
             "run.delay_samples=0", "run.divergence_error_Nm=1e9", "sensors.noise=false",
             "joint.rundown_turns=0.3", "tool.ramp_up_s=0.02", "tool.pause_s=0.005",
             "tool.second_ramp_s=0.01", "tool.final_hold_s=0.005", "run.limit_cycle_window_s=0.0",
             'run.engine="exact"']


def spec_rhs(profile):
    """SPEC section 1 with the tool angle prescribed and the voltage clamped: state (i, theta,
    w)."""

    def rhs(t, x, voltage):
        i, theta, w = x
        spring = K_S * (theta - profile.state_at(t)[0])
        v = min(max(voltage, -V_MAX), V_MAX)
        return [(v - R * i - K_M * w) / L, w, (K_M * i - B_M * w - spring) / J_M]

    return rhs


def plain_python_run(scenario):
    """The same run with the exact step and the loop as plain Python (numba's Python form; the
    controller without its kernel), as with NUMBA_DISABLE_JIT=1."""
    bench = build_bench(scenario)
    bench.controller.kernel = lambda: None
    plant = dataclasses.replace(exact_plant(bench), step=compiled.python_twin(exact_step, {}))
    return run_plant(bench, plant)


def test_exact_engine_matches_solve_ivp_on_the_spec_equations():
    scenario = load_scenario(overrides=OPEN_LOOP)
    result = run_scenario(scenario)
    trace, profile = result.trace, result.bench.profile
    assert trace.status == "completed", trace.message
    t = trace.fine["time_s"]
    breaks = sorted({0.0, 0.06, t[-1], *(s.end_s for s in profile.segments if s.end_s < t[-1])})
    x = np.array([5.0 / K_M, 5.0 / K_S, 0.0])  # preloaded at the prevailing torque c = 5 Nm
    reference = np.zeros((len(t), 3))
    for a, b in zip(breaks[:-1], breaks[1:], strict=True):
        sol = solve_ivp(spec_rhs(profile), (a, b), x, args=(40.0 if a < 0.06 else -400.0,),
                        method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
        inside = (t >= a) & (t <= b)
        reference[inside] = sol.sol(t[inside]).T
        x = sol.y[:, -1]
    spring = K_S * (reference[:, 1] - profile.sample(t)[0])
    current = np.abs(reference[:, 0]).max()
    # the run exercised the circuit, the spring and the voltage clamp
    assert current > 100.0 and np.abs(spring).max() > 30.0
    for run in (trace, plain_python_run(scenario)):
        fine = run.fine
        # far tighter than MuJoCo's RK4 (1e-6 relative in current, 1e-4 Nm): only rounding
        assert np.abs(fine["current_A"] - reference[:, 0]).max() < 1e-9 * current
        assert np.abs(fine["motor_angle_rad"] - reference[:, 1]).max() < 1e-10
        assert np.abs(fine["motor_speed_rad_s"] - reference[:, 2]).max() < 1e-7
        assert np.abs(fine["spring_torque_Nm"] - spring).max() < 1e-7
        assert np.abs(fine["tool_angle_rad"] - profile.sample(t)[0]).max() < 1e-12
        assert np.abs(fine["voltage_V"]).max() == V_MAX


# --- drivetrains that are not linear are named and refused -----------------------------------

ROTOR = '<joint name="rotor" damping="1.0e-3"/>'
NONLINEAR = {
    "friction loss": ((ROTOR, '<joint name="rotor" damping="1.0e-3" frictionloss="0.05"/>'),
                      "joint friction loss ('rotor')"),
    "joint limits": ((ROTOR, '<joint name="rotor" damping="1.0e-3" limited="true" '
                             'range="-100 100"/>'), "joint limits ('rotor')"),
    "polynomial stiffness": (('stiffness="750"', 'stiffness="750 0 2e5"'),
                             "nonlinear tendon stiffness ('spring')"),
    "contact": (('<flag contact="disable"/>', ""), "contact"),
    # the rotor's centre of mass off a horizontal axis: gravity gives a torque ~ sin(theta),
    # which only the comparison across operating points can see
    "gravity": (('<joint type="hinge" axis="0 0 1"/>', '<joint type="hinge" axis="1 0 0"/>'),
                "dynamics that change across the operating range"),
}


def nonlinear_variant(case: str, folder: Path) -> Path:
    (old, new), _ = NONLINEAR[case]
    text = DEFAULT.read_text()
    assert old in text
    text = text.replace(old, new)
    if case == "contact":
        text = text.replace('<geom contype="0" conaffinity="0" density="0"/>',
                            '<geom density="0"/>')
    if case == "gravity":
        text = text.replace('<inertial pos="0 0 0" mass="2.0" diaginertia="1.0e-3 1.0e-3 1.2e-3"',
                            '<inertial pos="0 0.01 0" mass="2.0" diaginertia="1.2e-3 1.0e-3 '
                            '1.0e-3"')
    path = folder / f"{case.replace(' ', '_')}.xml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("case", NONLINEAR, ids=list(NONLINEAR))
def test_check_names_what_makes_a_drivetrain_nonlinear(case, tmp_path, capsys):
    path = nonlinear_variant(case, tmp_path)
    verdict = linearity(load_drivetrain(path))
    assert not verdict.linear and NONLINEAR[case][1] in verdict.reason()
    assert cli.main(["check", str(path)]) == 0  # MuJoCo can still run it
    out = capsys.readouterr().out
    assert 'exact engine (run.engine = "exact"): NO, not linear: ' + NONLINEAR[case][1] in out


def test_the_exact_engine_refuses_a_nonlinear_drivetrain(tmp_path, capsys):
    path = nonlinear_variant("friction loss", tmp_path)
    assert cli.main(["run", str(path), "--set", 'run.engine="exact"', "--no-rrd", "--out",
                     str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert str(path) in err and "joint friction loss ('rotor')" in err and "mujoco" in err
    assert not (tmp_path / "run").exists()


def test_streamed_chunks_of_the_exact_engine_add_up_to_its_trace():
    chunks = []
    result = run_scenario(load_scenario(overrides=OPEN_LOOP), stream=lambda bench: chunks.append,
                          chunk_samples=500)
    trace = result.trace
    assert len(chunks) > 5 and chunks[-1].status == "completed"
    for table in ("fine", "control"):
        for key, series in getattr(trace, table).items():
            joined = np.concatenate([getattr(chunk, table)[key] for chunk in chunks])
            assert np.array_equal(joined, series), key


def test_the_torque_step_runs_on_the_scenarios_engine(monkeypatch):
    from jointsim.engines import exact
    from jointsim.studies.evaluation import StepSettings, run_torque_step

    exact_runs = []
    monkeypatch.setattr(exact, "simulate_exact",
                        lambda bench, *args: exact_runs.append(bench) or simulate_exact(bench))
    steps = {engine: run_torque_step(load_scenario(overrides=[f'run.engine="{engine}"',
                                                              "sensors.noise=false"]),
                                     StepSettings(duration_s=0.02))
             for engine in ("mujoco", "exact")}
    assert all(step["status"] == "completed" for step in steps.values())
    assert len(exact_runs) == 1 and exact_runs[0].run.engine == "exact"
    # the same response: rise and settling to one physics step, the same overshoot
    for key, tolerance in (("rise_time_s", 2e-5), ("settling_time_s", 2e-5),
                           ("overshoot_pct", 1e-3), ("final_error_Nm", 1e-3)):
        assert abs(steps["exact"][key] - steps["mujoco"][key]) <= tolerance, key
    assert 0.0 < steps["exact"]["rise_time_s"] < 0.01


def test_the_torque_step_holds_a_nutrunner_scenarios_tool_on_either_engine():
    """A nutrunner's drive is not linear, but the step holds the tool still, so the exact
    engine runs the nutrunner scenario's step and gives MuJoCo's response."""
    from jointsim.studies.evaluation import StepSettings, run_torque_step

    path = MODELS_DIR / "scenarios" / "nutrunner_two_stage_hard.toml"
    steps = {engine: run_torque_step(load_scenario(path, [f'run.engine="{engine}"',
                                                          "sensors.noise=false"]),
                                     StepSettings(duration_s=0.02))
             for engine in ("mujoco", "exact")}
    assert all(step["status"] == "completed" for step in steps.values())
    for key, tolerance in (("rise_time_s", 2e-5), ("settling_time_s", 2e-5),
                           ("overshoot_pct", 1e-3), ("final_error_Nm", 1e-3)):
        assert abs(steps["exact"][key] - steps["mujoco"][key]) <= tolerance, key
