"""The voltage-limited LQ law (controllers/constrained.py): its unconstrained plan is the LQ law
(the Riccati gain from python-control), its box QP is scipy's bounded least squares, it changes
a run only where the plain law's plan leaves the supply, and on the heavy direct-drive rotor it
stops the plain law's braking overshoot."""

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from conftest import SHORT_TIGHTENING

from jointsim.controllers.constrained import box_qp, condensed_qp, constrained_block
from jointsim.controllers.design import JointSidePlant
from jointsim.controllers.lqg import LQGParams, chain_lq_problem, lq_problem
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import build_bench, load_scenario

MODELS = Path(__file__).resolve().parents[1] / "models"
THREE = MODELS / "drivetrains" / "three_mass" / "three_mass.xml"
DIRECT_DRIVE = MODELS / "scenarios" / "direct_drive_two_stage_hard.toml"
SHORT = [f"{key}={value}" for key, value in SHORT_TIGHTENING.items()]


def _problems():
    default = build_bench(load_scenario(None, []))
    plant = JointSidePlant.from_parameters(default.controller.context.plant)
    yield "two-mass", lq_problem(plant, LQGParams(), 5e-5)
    three = build_bench(load_scenario(str(THREE), []))
    context = three.controller.context
    yield "three_mass", chain_lq_problem(context.chain.model(context.plant), LQGParams(),
                                         5e-5)


@pytest.mark.parametrize("name, problem", list(_problems()))
def test_the_unconstrained_plan_starts_with_the_lq_law(name, problem):
    K, P = problem.solve()
    steps = 30
    block = constrained_block(problem.A, problem.B, problem.Q, problem.R, P,
                              problem.order[4], problem.order, steps)
    m = len(problem.order)
    plan_gain = block[1:1 + steps * m].reshape(steps, m)
    law = -problem.gain()
    law[4] += 1.0  # u_0 = u_prev - K x
    np.testing.assert_allclose(plan_gain[0], law, rtol=1e-5, atol=1e-9 * np.abs(law).max())


def test_the_box_qp_is_the_bounded_least_squares_solution():
    problem = next(_problems())[1]
    _, P = problem.solve()
    H, F = condensed_qp(problem.A, problem.B, problem.Q, problem.R, P, 4, 40)
    lower = np.linalg.cholesky(H)
    rng = np.random.default_rng(3)
    for _ in range(6):
        x = rng.normal(size=5) * np.array([5.0, 2.0, 1e-3, 1e-3, 50.0])
        g = F @ x
        plan = -np.linalg.solve(H, g)
        low, high = np.quantile(plan, [0.15, 0.85])
        solved = plan.copy()
        box_qp(H, g, low, high, solved)
        # 1/2 U'HU + g'U = 1/2 |L'U + L^-1 g|^2 + const
        target = -scipy.linalg.solve_triangular(lower, g, lower=True)
        expected = scipy.optimize.lsq_linear(lower.T, target, bounds=(low, high),
                                             method="bvls", tol=1e-14).x
        np.testing.assert_allclose(solved, expected, atol=1e-9 * np.abs(expected).max())


def _commands(scenario, *sets):
    result = run_scenario(load_scenario(scenario, ['run.engine="exact"', *sets]))
    return result.trace.control["voltage_command_V"], result.trace


def test_the_plan_changes_a_run_only_where_the_plain_law_meets_the_limit():
    sets = [*SHORT, "run.control_rate_Hz=10000", "tool.rundown_speed_rpm=1000.0",
            "tool.first_speed_rpm=400.0"]
    plain, _ = _commands(None, *sets)
    planned, _ = _commands(None, *sets, "controller.lqg.constrained_horizon_s=0.002")
    differ = np.nonzero(plain != planned)[0]
    assert differ.size, "the fast profile saturates: the plan must act somewhere"
    saturated = np.nonzero(np.abs(plain) >= 300.0 - 1e-9)[0]
    first = differ[0]
    # Bit-identical before; the first change no more than the horizon before a saturation.
    assert np.any((saturated >= first) & (saturated <= first + 20))
    assert np.max(np.abs(planned)) <= 300.0


def test_the_plan_stops_the_heavy_rotors_braking_overshoot():
    """direct_drive at 650 rpm: 204 V of back-emf leave 96 V to come back from braking. With the
    tool's deceleration held (decay 0) the plain law brakes at -300 V and then overshoots
    below the reference for a millisecond at +300 V; the plan brakes as long as it can undo."""
    sets = ["sensors.noise=false", "controller.lqg.tool_accel_decay_per_s=0",
            "controller.lqg.feedforward_accel_decay_per_s=0"]
    overshoots = []
    for horizon in (0.0, 0.002):
        _, trace = _commands(str(DIRECT_DRIVE), *sets,
                             f"controller.lqg.constrained_horizon_s={horizon}")
        time = trace.fine["time_s"]
        slowdown = (time > 0.2777) & (time < 0.2850)
        overshoots.append(-np.min(trace.torque_error_Nm[slowdown]))
    plain, planned = overshoots
    assert plain > 0.5
    assert planned < plain / 3.0
