"""lqg on the full linear chain, and `jointsim design` (issue 11)."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import EARLIER_LQG_WEIGHTS

from jointsim import cli
from jointsim.controllers import build_controller
from jointsim.controllers.chain import BenchChain, bench_layout
from jointsim.controllers.design import zoh
from jointsim.controllers.lqg import FIT_QUIETENED, LQGParams
from jointsim.controllers.preview import PreviewParams
from jointsim.io.runs import run_bench
from jointsim.io.scenario import build_bench, load_scenario
from jointsim.physics.drivetrain import load_drivetrain, tendon_coefficients
from jointsim.physics.linearise import affine_bench, preload_state
from jointsim.physics.sensors import Measurement
from jointsim.studies import design

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = sorted((MODELS / "drivetrains").glob("*/*.xml")) + [MODELS / "test_joint.xml"]
THREE = MODELS / "drivetrains" / "three_mass" / "three_mass.xml"
SHORT = ["joint.rundown_turns=0.5", "tool.ramp_up_s=0.02", "tool.pause_s=0.01",
         "tool.second_ramp_s=0.02", "tool.final_hold_s=0.01", 'run.engine="exact"']


def _to_affine(train, chain: BenchChain) -> list[int]:
    """For each state of the chain's bench layout, its index in affine_bench's state."""
    n = chain.joints
    bench = list(train.bench_dofs)
    order = [train.rotor_dof] + [k for k in bench if k != train.rotor_dof]
    positions, speeds = bench_layout(n)
    where = [2 * n] + [0] * (2 * n)
    for r, dof in enumerate(order):
        where[positions[r]], where[speeds[r]] = bench.index(dof), n + bench.index(dof)
    return where


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_the_chain_is_the_bench_mujoco_linearises(path):
    """The chain's matrices, built from the mass, stiffness and damping matrices, against
    MuJoCo's own finite-difference linearisation (linearise.affine_bench)."""
    train = load_drivetrain(path)
    chain = BenchChain.from_drivetrain(train)
    A, B, E = chain.model(chain.nominal).with_tool()
    reference = affine_bench(train)
    where = _to_affine(train, chain)
    mujoco_A = reference.A[np.ix_(where, where)]
    assert np.abs(A - mujoco_A).max() <= 1e-9 * np.abs(mujoco_A).max()
    assert np.allclose(B[:, 0], reference.B[where], rtol=1e-9, atol=0.0)
    assert np.allclose(E, reference.E[where], rtol=1e-9, atol=1e-9 * np.abs(E).max())
    assert chain.two_mass == (path.stem in ("direct_drive", "soft_shaft", "stiff_shaft",
                                            "test_joint"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_the_accelerating_shape_is_the_one_the_chain_keeps(path):
    """Started in `accelerating_twist_per_rad_s2`'s shape behind a tool accelerating at a
    constant rate, driven by the torque that accelerates the whole chain, the chain (its own
    equations integrated by solve_ivp, damping off: it is the shape of inertia alone) keeps
    the spring torque at zero, and the transducer reads `transducer_inertia_kgm2` x a: the
    flange's J_f a on three_mass (its MJCF's flange inertia), nothing where the transducer is
    the spring."""
    from scipy.integrate import solve_ivp

    chain = BenchChain.from_drivetrain(load_drivetrain(path))
    full = chain.model(chain.nominal)
    n, accel = full.joints, -4189.0
    K, M = full.stiffness_Nm_per_rad, full.inertia_kgm2
    rigid = np.linalg.solve(K[:n, :n], -K[:n, n])
    motor_Nm = accel * float(M @ rigid**2) / rigid[0]  # power balance of the rigid motion
    start = full.accelerating_twist_per_rad_s2() * accel

    def rhs(t, z):
        tool = np.array([0.5 * accel * t * t])
        q = np.concatenate([z[:n], tool])
        force = -K[:n] @ q
        force[0] += motor_Nm
        return np.concatenate([z[n:], force / M])

    times = np.linspace(0.0, 5e-3, 51)
    sol = solve_ivp(rhs, (0.0, times[-1]), np.concatenate([start, np.zeros(n)]),
                    t_eval=times, rtol=1e-11, atol=1e-14, method="DOP853")
    q = np.vstack([sol.y[:n], 0.5 * accel * times**2])
    spring = full.spring_row_Nm_per_rad @ q
    transducer = full.transducer_row_Nm_per_rad @ q
    assert np.abs(spring).max() <= 1e-6
    expected = 3.0e-4 if path.stem == "three_mass" else 0.0
    assert full.transducer_inertia_kgm2() == pytest.approx(expected, abs=1e-12)
    assert np.abs(transducer - expected * accel).max() <= 1e-6


def _closed_loop_radius(controller, train, tool_angle_rad: float) -> float:
    """Spectral radius of one control period of (MuJoCo's linear bench, tool held at
    tool_angle_rad, ZOH + the delay, the controller's own update differenced)."""
    ctx = controller.context
    model = affine_bench(train)
    Ad, Bd = zoh(model.A, model.B.reshape(-1, 1), ctx.period_s)
    n = len(model.bench_dofs)
    rotor = int(np.flatnonzero(model.bench_dofs == train.rotor_dof)[0])
    k_tr = train.transducer_stiffness_Nm_per_rad
    row = k_tr * tendon_coefficients(train.model, train.transducer_tendon)
    bench_row, tool_coef = row[model.bench_dofs], row[train.tool_dof]
    # the rest state with the tool held and the spring giving the law's torque there (away
    # from the clamps); only the linear part of the step matters for the poles
    rest = preload_state(train, float(ctx.law.torque(tool_angle_rad)))
    x0 = np.concatenate([rest.qpos[model.bench_dofs] + tool_angle_rad, np.zeros(n),
                         [rest.current_A]])
    shift = x0.copy()

    def measure(x):
        return Measurement(0.0, x[2 * n], x[rotor], x[n + rotor],
                           bench_row @ x[:n] + tool_coef * tool_angle_rad)

    controller.reset()
    first = controller.update(measure(x0))
    z0 = np.concatenate([x0, [first], controller.state_vector()])

    def step(z):
        x, held = z[:2 * n + 1], z[2 * n + 1]
        controller.set_state_vector(z[2 * n + 2:])
        command = controller.update(measure(x))
        applied = held if ctx.delay_samples else command
        x_next = shift + Ad @ (x - shift) + Bd[:, 0] * applied
        return np.concatenate([x_next, [command], controller.state_vector()])

    columns = []
    for j in range(z0.size):
        h = 1e-7 * max(1.0, abs(z0[j]))
        dz = np.zeros(z0.size)
        dz[j] = h
        columns.append((step(z0 + dz) - step(z0 - dz)) / (2.0 * h))
    controller.reset()
    return float(np.max(np.abs(np.linalg.eigvals(np.column_stack(columns)))))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_lqg_closed_loop_is_stable_on_every_shipped_drivetrain(path):
    for timing in (["run.control_rate_Hz=20000.0", "run.delay_samples=1"],
                   ["run.control_rate_Hz=10000.0", "run.delay_samples=0"]):
        bench = build_bench(load_scenario(path, timing))
        snug = bench.law.snug_angle_rad
        for angle in (snug - 1.0, snug + 0.05):  # on the flat part and on the slope
            assert _closed_loop_radius(bench.controller, bench.drivetrain, angle) < 1.0


@pytest.mark.parametrize("name", ["three_mass", "gear_stage"])
def test_full_chain_lqg_survives_the_model_error_corners(name):
    """Designed with J_m, R, L, k_m all 10 % low or all high (J_m: the motor's rotor; the
    flange and gear masses are the file's), on the true plant."""
    bench = build_bench(load_scenario(MODELS / "drivetrains" / name / f"{name}.xml"))
    context = bench.controller.context
    for factor in (0.9, 1.1):
        believed = context.plant.scaled(**dict.fromkeys(
            ("rotor_inertia_kgm2", "resistance_ohm", "inductance_H",
             "torque_constant_Nm_per_A"), factor))
        controller = build_controller("lqg", LQGParams(), replace(context, plant=believed))
        angle = bench.law.snug_angle_rad + 0.05
        assert _closed_loop_radius(controller, bench.drivetrain, angle) < 1.0


def test_three_mass_meets_the_stated_error_against_the_ideal_torque():
    """Designed on its chain (transducer in the coupling, flange between), noise-free:
    within 0.9 Nm of the ideal torque after snug (the two-mass design refused it)."""
    scenario = load_scenario(THREE, SHORT + ["sensors.noise=false"])
    bench = build_bench(scenario)
    assert bench.controller.full_model and bench.controller.estimator_states == 9
    metrics = run_bench(scenario, bench).metrics
    assert metrics["status"] == "completed"
    assert metrics["max_torque_error_after_snug_Nm"] <= 0.9


def _jerk_problem() -> design.Problem:
    scenario = load_scenario(None, SHORT)
    return design.Problem({"scenario": scenario}, {"scenario": build_bench(scenario)},
                          [design.DesignCase("scenario", 0)], ("tool_jerk_psd",))


def test_design_finds_the_optimum_a_brute_force_grid_finds():
    """One searched value (the tool's jerk density), noise seed 0, a short profile: the search
    from 1e8 reaches the optimum of an independent grid over 1e8..1e12 (a factor sqrt(10)
    apart), no worse than the grid's best and within one grid step of its place."""
    problem = _jerk_problem()
    grid = np.geomspace(1e8, 1e12, 9)
    base = LQGParams(**EARLIER_LQG_WEIGHTS)  # a landscape with a clear interior optimum
    scores = [design.worst(design.evaluate(problem, replace(base, tool_jerk_psd=float(v))))
              for v in grid]
    best = int(np.argmin(scores))
    assert 0 < best < len(grid) - 1  # an interior optimum: there is something to find
    found, history = design.design(problem, replace(base, tool_jerk_psd=1e8), evaluations=16)
    found_score = min(entry["figure_Nm"] for entry in history)
    assert found_score <= scores[best] + 1e-6
    assert abs(np.log10(found.tool_jerk_psd / grid[best])) <= 0.5 + 1e-9


def test_a_case_saturated_beyond_the_limit_scores_as_failed():
    """--max-saturation: the same run scores its error while its voltage command is at the
    limit in no more than that share of the samples, and as failed (plus its error) above."""
    problem = replace(_jerk_problem(), objective="r1")
    [row] = design.evaluate(problem, LQGParams())
    assert 0.0 < row["saturation"] < 0.5 and row["score_Nm"] == row["R1_Nm"]
    strict = replace(problem, max_saturation=0.5 * row["saturation"])
    [limited] = design.evaluate(strict, LQGParams())
    assert limited["score_Nm"] == pytest.approx(design.FAILED_SCORE_NM + row["R1_Nm"])
    assert limited["R1_Nm"] == row["R1_Nm"]  # the run itself is the same


def test_a_failed_run_scores_worse_the_earlier_it_stops():
    early = {"status": "diverged", "sim_time_s": 0.1, "max_torque_error_after_snug_Nm": 3.0,
             "max_torque_error_before_snug_Nm": 1.0}
    late = dict(early, sim_time_s=0.4)
    done = dict(early, status="completed")
    assert design.score(done, 0.5) == 3.0
    assert design.score(early, 0.5) > design.score(late, 0.5) >= design.FAILED_SCORE_NM


def test_the_r1_objective_scores_after_snug_only():
    before_worse = {"status": "completed", "sim_time_s": 0.5,
                    "max_torque_error_after_snug_Nm": 0.3, "max_torque_error_before_snug_Nm": 0.7}
    assert design.score(before_worse, 0.5) == 0.7
    assert design.score(before_worse, 0.5, "r1") == 0.3
    diverged = dict(before_worse, status="diverged", sim_time_s=0.25)
    assert design.score(diverged, 0.5, "r1") >= design.FAILED_SCORE_NM


@pytest.mark.parametrize("option", [["--evaluations", "0"], ["--corners", "17"],
                                    ["--seeds", "0"], ["--check-seeds", "-1"],
                                    ["--max-saturation", "0"], ["--max-saturation", "1.5"]])
def test_design_refuses_bad_options(option, tmp_path, capsys):
    path = MODELS / "test_joint.xml"
    assert cli.main(["design", str(path), "--out", str(tmp_path / "d"), *option]) == 2
    assert "--evaluations must be in" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("option, message", [
    (["--delay", "1,2"], "--delay 1,2: each delay must be 0 or 1"),
    (["--rate", "20k,fast"], "--rate: 'fast' is not a rate"),
    (["--rate", "0"], "--rate: '0' must be a finite rate > 0 Hz")])
def test_design_refuses_bad_timings(option, message, tmp_path, capsys):
    path = MODELS / "test_joint.xml"
    assert cli.main(["design", str(path), "--out", str(tmp_path / "d"), *option]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_a_design_over_several_timings_runs_each_case_as_the_scenario_at_that_timing():
    """--rate 20k,10k --delay 1,0: every seed and the torque step at each of the four
    timings, and a case at 10 kHz without the delay gives the metrics of the scenario run
    at that timing by itself; the scenario's own timing is listed once, first."""
    path = MODELS / "scenarios" / "two_stage_hard.toml"
    start = load_scenario(path).controller_params
    timings = [(20000.0, 1), (20000.0, 0), (10000.0, 1), (10000.0, 0)]
    problem, _ = design.build_problem(path, [], 1, 0, start, (), lambda text: None,
                                      ("scenario",), "lqg", "both", "tail", timings=timings)
    assert problem.timings == ("", "20 kHz d0", "10 kHz d1", "10 kHz d0")
    labels = [case.label for case in problem.cases]
    assert "scenario, seed 0 @ 10 kHz d0" in labels and len(labels) == 8
    assert sum(case.profile == design.TORQUE_STEP for case in problem.cases) == 4
    for timing, (rate, delay) in zip(problem.timings, timings, strict=True):
        context = problem.benches[design.variant("scenario", timing)].controller.context
        assert (context.period_s, context.delay_samples) == (1.0 / rate, delay)
    case = design.DesignCase("scenario", 0, timing="10 kHz d0")
    row = design.evaluate(problem, start, [case])[0]
    alone = load_scenario(path, ['run.engine="exact"', "run.control_rate_Hz=10000",
                                 "run.delay_samples=0"])
    metrics = run_bench(alone, build_bench(alone)).metrics
    assert row["R0_Nm"] == metrics["max_torque_error_before_snug_Nm"]
    assert row["R1_Nm"] == metrics["max_torque_error_after_snug_Nm"]


def test_check_verdict_follows_the_bound():
    """check's verdict: a bound (with anticipation) above the R1 limit means no controller
    can meet R1 whatever the quasi-static demands say; without anticipation only informs, and
    an unknown-tool figure above it says that R1 needs the tool's motion known in advance."""
    from jointsim.studies.check import assess, format_report

    report = assess(MODELS / "test_joint.xml", bound=False)
    assert report.feasible and "not computed (--no-bound)" in format_report(report)
    limit = report.r1_limit_Nm
    only_causal = replace(report, bounds=(
        {"figure": "window", "anticipation": True, "bound_Nm": 0.5 * limit},
        {"figure": "causal", "anticipation": False, "bound_Nm": 2.0 * limit}))
    assert only_causal.feasible and "OUT OF REACH" in format_report(only_causal)
    assert "learns of its jumps through the sensors" not in format_report(only_causal)
    sensed = replace(report, bounds=(
        {"figure": "window", "anticipation": True, "bound_Nm": 0.5 * limit},
        {"figure": "unknown_tool", "anticipation": False, "bound_Nm": 1.02 * limit}))
    assert sensed.feasible
    assert "one that learns of its jumps through the sensors cannot keep" in \
        format_report(sensed)
    beyond = replace(report, bounds=(
        {"figure": "window", "anticipation": True, "bound_Nm": 1.2 * limit},))
    assert not beyond.feasible
    assert "no controller can meet R1 on this bench" in format_report(beyond)


def test_a_parameter_that_is_zero_in_the_start_is_not_searched():
    """The search runs in logarithms: a random-walk tool model (decay 0), a feedforward
    without a filter of its own (0) or no tool-jump detector (0) is kept, not a crash in
    log(0)."""
    start = LQGParams(tool_accel_decay_per_s=0.0, feedforward_jerk_psd=0.0, jump_sigma=0.0)
    names = design.searched_names(start)
    assert not {"tool_accel_decay_per_s", "feedforward_jerk_psd", "jump_sigma"} & set(names)
    # The feedforward filter's own decay, the braking anticipation and the filters after the
    # motor fit are searched where the start sets them.
    after_fit = {f"fitted_{name}": 1.0 for name in FIT_QUIETENED}
    unset = {"feedforward_accel_decay_per_s", "anticipation_bias_Nm",
             "anticipation_speed_bias_Nms_per_rad", *after_fit}
    assert set(design.searched_names(LQGParams())) == set(design.SEARCHED) - unset - {
        "horizon_s"}
    assert set(design.searched_names(PreviewParams())) == set(design.SEARCHED) - unset
    own = LQGParams(feedforward_accel_decay_per_s=300.0, anticipation_bias_Nm=0.1,
                    anticipation_speed_bias_Nms_per_rad=1e-3, **after_fit)
    assert unset <= set(design.searched_names(own))
    problem = design.Problem({}, {}, [], names)
    logs = np.array([math.log(getattr(start, name)) for name in names])
    assert problem.params(start, logs) == start


def test_design_preview_writes_a_scenario_that_runs_the_designed_preview(tmp_path):
    """`jointsim design --controller preview`: the search varies preview's horizon with lqg's
    weights, the report says what it searched, and the scenario it writes runs preview with
    the designed values, whose R0 / R1 on MuJoCo are the report's check; with --objective r1
    a case scores its R1 alone."""
    import json
    import tomllib

    out = tmp_path / "d"
    sets = [arg for setting in SHORT for arg in ("--set", setting)]
    assert cli.main(["design", str(MODELS / "test_joint.xml"), "--controller", "preview",
                     "--rate", "10000", "--evaluations", "2", "--seeds", "1", "--corners", "0",
                     "--profiles", "scenario", "--no-bound", "--objective", "r1",
                     "--check-seeds", "0", "--out", str(out), *sets]) == 0
    report = json.loads((out / "design.json").read_text())
    assert report["controller"] == "preview" and "horizon_s" in report["searched"]
    assert report["objective"] == "R1"
    assert all(row["score_Nm"] == row["R1_Nm"] for row in report["designed_rows"]
               if not row.get("guard"))
    assert report["designed"]["horizon_s"] > 0.0 and report["bounds"] == []
    written = tomllib.loads((out / "scenario.toml").read_text())
    assert written["controller"]["name"] == "preview"
    assert written["controller"]["preview"]["horizon_s"] == report["designed"]["horizon_s"]
    scenario = load_scenario(out / "scenario.toml", ['run.engine="mujoco"'])
    assert scenario.controller == "preview"
    metrics = run_bench(scenario, build_bench(scenario)).metrics
    check = report["mujoco_check"]
    assert metrics["max_torque_error_after_snug_Nm"] == pytest.approx(
        check["max_torque_error_after_snug_Nm"], rel=1e-9)


@pytest.mark.parametrize("name", ["direct_drive", "three_mass", "stiff_shaft"])
def test_shipped_designed_scenarios_run_every_seed_they_were_designed_for(name):
    """The scenarios with lqg designed for a drivetrain load it by its relative path, run the
    designed weights (not the defaults) and complete in design seeds 0, 1 and 8, within R2 and
    with R1 in the range their design reached (about 0.7 Nm; the default weights diverge or
    reach 0.9 Nm there; direct_drive's design on 6 seeds diverged in seed 8)."""
    path = MODELS / "scenarios" / f"{name}_two_stage_hard.toml"
    for seed in (0, 1, 8):
        scenario = load_scenario(path, [f"run.seed={seed}", 'run.engine="exact"'])
        assert scenario.drivetrain.name == f"{name}.xml"
        assert scenario.controller_params != LQGParams()
        metrics = run_bench(scenario, build_bench(scenario)).metrics
        assert metrics["status"] == "completed"
        assert metrics["max_torque_error_after_snug_Nm"] < 0.85
        assert metrics["standstill_max_angle_error_deg"] < 2.0


def test_check_rates_a_scenario_on_its_drivetrain_and_tool(tmp_path):
    """`assess` (jointsim check, and design's test whether a profile is drivable) given a
    scenario rates its drivetrain against its own tool, the overrides on top."""
    from jointsim.studies.check import assess

    scenario = tmp_path / "s.toml"
    drive = MODELS / "drivetrains" / "direct_drive" / "direct_drive.xml"
    scenario.write_text(f'name = "s"\n[model]\ndrivetrain = "{drive}"\n'
                        f'[tool]\nrundown_speed_rpm = 900.0\n')
    report = assess(scenario, ["tool.first_speed_rpm=300.0"], bound=False)
    assert report.plant.torque_constant_Nm_per_A == pytest.approx(3.0)
    assert (report.scenario.tool.rundown_speed_rpm, report.scenario.tool.first_speed_rpm) == \
        (900.0, 300.0)


def test_design_starts_from_a_scenarios_section(tmp_path, capsys):
    """Given a scenario instead of an MJCF, design starts from its [controller.lqg] (here a
    weight the defaults do not have) on its drivetrain; another file type is refused."""
    import json

    scenario = tmp_path / "start.toml"
    scenario.write_text(f'name = "start"\n[model]\ndrivetrain = "{MODELS / "test_joint.xml"}"\n'
                        f'[controller.lqg]\nweight_torque_Nm = 0.2\n')
    out = tmp_path / "d"
    sets = [arg for setting in SHORT for arg in ("--set", setting)]
    assert cli.main(["design", str(scenario), "--evaluations", "1", "--seeds", "1",
                     "--corners", "0", "--profiles", "scenario,fast", "--no-bound",
                     "--check-seeds", "3", "--out", str(out), *sets]) == 0
    report = json.loads((out / "design.json").read_text())
    assert report["start"]["weight_torque_Nm"] == 0.2
    # The held-out check: the written scenario on seeds the search never saw.
    held = report["held_out"]
    assert held["seeds"] == 3 and held["starting"] == held["designed"]
    runs = [run_bench(s, build_bench(s)).metrics for s in
            (load_scenario(out / "scenario.toml", [f"run.seed={held['first_seed'] + k}",
                                                   'run.engine="exact"']) for k in range(3))]
    check = held["designed"]["scenario"]
    assert check["runs"] == 3 and check["R1_pass"] == sum(m["R1_pass"] for m in runs)
    assert check["worst_R1_Nm"] == max(m["max_torque_error_after_snug_Nm"] for m in runs)
    # the search's figure (objective both, statistic worst) over every held-out run
    fast = [run_bench(s, build_bench(s)).metrics for s in
            (load_scenario(out / "scenario.toml", [*design.PROFILES["fast"],
                                                   f"run.seed={held['first_seed'] + k}",
                                                   'run.engine="exact"']) for k in range(3))]
    assert held["figure_designed_Nm"] == max(
        max(m["max_torque_error_before_snug_Nm"], m["max_torque_error_after_snug_Nm"])
        for m in runs + fast)
    assert held["designed_better"] is False  # one evaluation: the start is the design
    assert "held-out check, noise seeds 1000-1002" in capsys.readouterr().out
    assert report["drivetrain"].endswith("test_joint.xml")
    assert cli.main(["design", str(tmp_path / "start.csv"), "--out", str(tmp_path / "e")]) == 2
    assert "a drivetrain MJCF (.xml) or a scenario (.toml)" in capsys.readouterr().err


def test_the_report_warns_of_a_design_no_better_than_its_start_on_held_out_seeds():
    start = design.HeldOut({}, 0.80)
    assert "warning" not in design.held_out_verdict(start, design.HeldOut({}, 0.70), "tail")
    line = design.held_out_verdict(start, design.HeldOut({}, 0.85), "tail")
    assert "warning" in line and "no better than its start" in line
    assert "tail 0.8500 Nm against the start's 0.8000" in line


def test_the_shipped_10khz_scenario_meets_r0_more_often_than_the_20khz_detector_settings():
    """two_stage_hard_10k sets lqg's tool-jump detector for 10 kHz with the delay (4.8 sigma,
    the whole first estimate): on 20 noise seeds no design saw it meets R0 in more runs than
    the same scenario with the defaults (5 sigma, half), and R1 in no fewer, both without the
    scenario's braking anticipation."""
    path = MODELS / "scenarios" / "two_stage_hard_10k.toml"
    defaults = ["controller.lqg.jump_sigma=5.0", "controller.lqg.jump_first_fraction=0.5"]
    plain = ["controller.lqg.anticipation_bias_Nm=0.0",
             "controller.lqg.anticipation_speed_bias_Nms_per_rad=0.0"]
    passes = []
    for sets in (plain, [*plain, *defaults]):
        runs = [run_bench(s, build_bench(s)).metrics for s in
                (load_scenario(path, [f"run.seed={3000 + k}", 'run.engine="exact"', *sets])
                 for k in range(20))]
        assert all(m["status"] == "completed" for m in runs)
        passes.append((sum(m["R0_pass"] for m in runs), sum(m["R1_pass"] for m in runs)))
    (r0_set, r1_set), (r0_default, r1_default) = passes
    assert r0_set > r0_default and r1_set >= r1_default


def test_the_tail_statistic_averages_the_worst_tenth_of_the_cases():
    rows = [{"score_Nm": 0.1 * k} for k in range(1, 21)]  # 0.1 .. 2.0 Nm, 20 cases
    assert design.figure(rows) == design.worst(rows) == pytest.approx(2.0)
    assert design.figure(rows, "tail") == pytest.approx((2.0 + 1.9) / 2)
    assert design.figure(rows[:5], "tail") == pytest.approx(0.5)  # at least one case
    failed = rows + [{"score_Nm": design.FAILED_SCORE_NM}]  # 21 cases: the worst three
    assert design.figure(failed, "tail") == pytest.approx((10.0 + 2.0 + 1.9) / 3)


def test_the_shipped_three_mass_design_drives_the_fast_profile_without_a_limit_cycle():
    """Designed on the scenario's profile only, three_mass's lqg must still complete the
    1000/400 rpm tool (back-emf about 108 V of the 300 V): its design on 6 seeds, whose
    voltage noise saturated a quarter of the samples, went into a saturated limit cycle
    there in every seed."""
    path = MODELS / "scenarios" / "three_mass_two_stage_hard.toml"
    scenario = load_scenario(path, [*design.PROFILES["fast"], "run.seed=1001",
                                    'run.engine="exact"'])
    metrics = run_bench(scenario, build_bench(scenario)).metrics
    assert metrics["status"] == "completed", metrics["message"]
    assert metrics["voltage_saturation_fraction"] < 0.2


def test_the_shipped_stiffest_design_meets_r0_and_r1_on_seeds_it_never_saw():
    """The stiffest joint's scenario, lqg designed for it on seeds 0-29: R0 and R1 (0.5 Nm)
    on other seeds (the default weights reach 0.6-0.75 Nm there)."""
    path = MODELS / "scenarios" / "two_stage_stiffest.toml"
    for seed in (2000, 2001, 2002):
        scenario = load_scenario(path, [f"run.seed={seed}", 'run.engine="exact"'])
        metrics = run_bench(scenario, build_bench(scenario)).metrics
        assert metrics["R0_pass"] and metrics["R1_pass"], seed


def test_a_candidate_whose_torque_step_diverges_fails_the_design():
    """error_limit_Nm = 60 leaves a tightening as it is (its errors stay below the 5 Nm clamp)
    but lets the 50 Nm torque step of `jointsim evaluate` run away: the guard case fails that
    candidate, and a guard that passes does not enter the figure."""
    start = load_scenario(overrides=['run.engine="exact"']).controller_params
    problem, _ = design.build_problem(MODELS / "scenarios" / "two_stage_hard.toml", [], 1, 0,
                                      start, (), lambda text: None, ("scenario",), "lqg", "r1",
                                      "tail")
    clamped = design.evaluate(problem, start)
    unclamped = design.evaluate(problem, replace(start, error_limit_Nm=60.0))
    assert [row["status"] for row in clamped] == ["completed", "completed"]
    assert unclamped[0]["R1_Nm"] == pytest.approx(clamped[0]["R1_Nm"], abs=1e-9)
    assert unclamped[1]["guard"] and unclamped[1]["status"] == "diverged"
    assert design.figure(clamped, "tail") == clamped[0]["score_Nm"]
    assert design.figure(unclamped, "tail") >= design.FAILED_SCORE_NM


def test_design_runs_where_the_scenario_can_run():
    """The exact engine for a linear bench with the ideal speed source; MuJoCo where the tool is
    a nutrunner, whose drive limits the exact engine cannot simulate."""
    scenarios = MODELS / "scenarios"
    assert design._engine_for(load_scenario(scenarios / "two_stage_hard.toml")) == "exact"
    nutrunner = load_scenario(scenarios / "nutrunner_two_stage_hard.toml")
    assert design._engine_for(nutrunner) == "mujoco"
