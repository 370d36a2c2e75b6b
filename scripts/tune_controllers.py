"""Reproduce the default gains of `pid`, `ff` and `ff_current`, and the hand method `lqg`'s
weights came from before `jointsim design` (since 2026-12-24 lqg's defaults are that command's,
over the evaluation matrix's four timings; the lqg grid here varies four keys around them).

Method, the same for every structure:
1. A grid of candidate gains/weights.
2. Robustness screen, no simulation: for each candidate and each +-10 % corner of J_m, R, L,
   k_m (the controller designed with the wrong values, the plant nominal), on `hard` and `soft`
   and at (20 kHz, one-sample delay) and (10 kHz, no delay), the linear closed
   loop with the tool held still (`jointsim.controllers.analysis`, before and after snug) must be
   stable with margin: for the PID-type structures with every feedback gain doubled (6 dB gain
   margin); for `lqg` as designed, with every mode faster than OSCILLATION_HZ decaying at
   DECAY_RATE_MIN or faster, and with the stationary voltage noise the default sensor noise
   causes below VOLTAGE_NOISE_LIMIT of v_max. (A loop that rides the voltage limit on noise
   through a lightly damped mode falls into a saturated limit cycle: the fragility the issue
   warns about, found here at the J_m+10 % k_m-10 % corners before LTR and the du weight.)
3. Among the candidates that pass, simulation of the default scenario (hard joint, default
   noise) at 20 kHz with delay and at 10 kHz without (`lqg`: two seeds each, plus the corner
   with the largest voltage noise at 20 kHz with delay): the candidate with the smallest worst
   max torque error after snug wins, provided its torque step (0 -> 50 Nm, tool held, default
   noise, 20 kHz with delay) settles within 0.2 s (a saturated limit cycle never does).

    .venv/bin/python scripts/tune_controllers.py [--controllers pid,ff,ff_current,lqg] [--quick]

It prints each candidate's screen and score and, at the end, the winners as [controller.NAME]
TOML sections; the defaults of pid, ff and ff_current in src/jointsim/controllers/*.py are
these numbers.
A full run takes about 10 minutes for `lqg` and 10 for the other three together, on one core
(`--quick` tries four evenly spread candidates per structure).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import warnings
from dataclasses import replace
from typing import Any

import numpy as np

from jointsim.controllers import CONTROLLERS, build_controller
from jointsim.controllers.analysis import closed_loop_matrix, noise_response, spectral_radius
from jointsim.controllers.design import JointSidePlant
from jointsim.io.scenario import build_bench, load_scenario
from jointsim.params import from_mapping, to_mapping
from jointsim.studies.evaluation import (
    CORNERS,
    Case,
    StepSettings,
    corner_factors,
    corner_label,
    run_case,
    run_torque_step,
)

TIMINGS = ((20000.0, 1), (10000.0, 0))
JOINTS = ("hard", "soft")
VOLTAGE_NOISE_LIMIT = 0.5
DECAY_RATE_MIN = 500.0  # 1/s, for every closed-loop mode oscillating faster than 100 Hz
OSCILLATION_HZ = 100.0
NOISE_STD = (0.05, 1e-5, 0.0, 0.05)  # the default sensors: current A, angle rad, speed, torque Nm
GAIN_KEYS = {
    "pid": ("kp_V_per_rad", "ki_V_per_rad_s", "kd_Vs_per_rad"),
    "ff": ("kp_V_per_rad", "ki_V_per_rad_s", "kd_Vs_per_rad"),
    "ff_current": ("kp_A_per_rad", "ki_A_per_rad_s", "kd_As_per_rad"),
}

GRIDS: dict[str, dict[str, tuple]] = {
    "pid": {"kp_V_per_rad": (30.0, 100.0, 300.0, 1000.0),
            "ki_V_per_rad_s": (3e3, 1e4, 3e4, 1e5),
            "kd_Vs_per_rad": (0.0, 0.1, 0.3)},
    "ff": {"kp_V_per_rad": (30.0, 100.0, 300.0, 1000.0),
           "ki_V_per_rad_s": (3e3, 1e4, 3e4, 1e5),
           "kd_Vs_per_rad": (0.0, 0.1, 0.3)},
    "ff_current": {"current_bandwidth_hz": (500.0, 1000.0),
                   "kp_A_per_rad": (500.0, 1000.0, 2000.0, 4000.0),
                   "ki_A_per_rad_s": (3e4, 1e5, 3e5),
                   "kd_As_per_rad": (0.0, 1.0, 3.0)},
    "lqg": {"weight_torque_Nm": (0.05, 0.1),
            "weight_voltage_step_V": (30.0, 100.0),
            "tool_jerk_psd": (3e9, 1e10, 3e10),
            "tool_accel_decay_per_s": (0.0, 300.0, 1000.0, 2000.0)},
}


def candidates(name: str, quick: bool) -> list[dict[str, Any]]:
    grid = GRIDS[name]
    keys = list(grid)
    combos = [dict(zip(keys, values, strict=True)) for values in itertools.product(*grid.values())]
    return combos[:: max(1, len(combos) // 4)] if quick else combos


def _scenario_overrides(name: str, params: dict[str, Any], joint: str, rate: float,
                        delay: int) -> list[str]:
    sets = [f'controller.name="{name}"', f'joint.name="{joint}"',
            f"run.control_rate_Hz={rate}", f"run.delay_samples={delay}"]
    sets += [f"controller.{name}.{key}={value!r}" for key, value in params.items()]
    return sets


def slowest_oscillation_decay(matrix: np.ndarray, period_s: float) -> float:
    """Smallest decay rate (1/s) among the closed-loop modes oscillating above OSCILLATION_HZ."""
    poles = np.linalg.eigvals(matrix)
    fast = poles[np.abs(np.angle(poles)) > 2.0 * np.pi * OSCILLATION_HZ * period_s]
    return float(np.min(-np.log(np.abs(fast)) / period_s)) if fast.size else np.inf


def screen(name: str, params: dict[str, Any]) -> tuple[bool, float, float, str]:
    """(passes, worst spectral radius, worst voltage noise std / v_max, the corner of the worst
    noise) over corners, joints and timings."""
    worst_rho, worst_noise, noisiest = 0.0, 0.0, corner_label(CORNERS[0])
    checked = to_mapping(from_mapping(CONTROLLERS[name][0], params, f"grid of {name}"))
    if name in GAIN_KEYS:
        checked.update({key: 2.0 * checked[key] for key in GAIN_KEYS[name]})
    for joint, (rate, delay) in itertools.product(JOINTS, TIMINGS):
        scenario = load_scenario(None, _scenario_overrides(name, checked, joint, rate, delay))
        bench = build_bench(scenario)
        ctx = bench.controller.context
        true = JointSidePlant.from_parameters(ctx.plant)
        angles = (ctx.law.snug_angle_rad - 0.1, ctx.law.snug_angle_rad + 0.1)
        for signs in CORNERS:
            believed = ctx.plant.scaled(**corner_factors(corner_label(signs)))
            controller = build_controller(name, scenario.controller_params,
                                          replace(ctx, plant=believed))
            for angle in angles:
                matrix = closed_loop_matrix(controller, true, angle)
                rho = spectral_radius(matrix)
                worst_rho = max(worst_rho, rho)
                damped = name not in GAIN_KEYS and \
                    slowest_oscillation_decay(matrix, ctx.period_s) >= DECAY_RATE_MIN
                if rho >= 1.0 or not (damped or name in GAIN_KEYS):
                    return False, worst_rho, worst_noise, noisiest
            if name == "lqg":
                volts, _ = noise_response(controller, true, angles[1], NOISE_STD)
                if volts / true.voltage_limit_V > worst_noise:
                    worst_noise = volts / true.voltage_limit_V
                    noisiest = corner_label(signs)
                if worst_noise > VOLTAGE_NOISE_LIMIT:
                    return False, worst_rho, worst_noise, noisiest
    return True, worst_rho, worst_noise, noisiest


def score(name: str, params: dict[str, Any], noisiest: str) -> float:
    """Worst max |T_m - T_ideal| after snug (Nm) on hard, noise on, over the scoring cases."""
    seeds = (0, 1) if name == "lqg" else (0,)
    cases = [Case(name, "hard", rate, delay, "noise", f"seed {seed}")
             for (rate, delay), seed in itertools.product(TIMINGS, seeds)]
    if name == "lqg":
        cases.append(Case(name, "hard", 20000.0, 1, "model_error", noisiest))
    base = load_scenario(None, _scenario_overrides(name, params, "hard", 20000.0, 1))
    step = run_torque_step(base, StepSettings(duration_s=0.2))
    if step["status"] != "completed" or not np.isfinite(step["settling_time_s"]):
        return float("inf")
    worst = 0.0
    for case in cases:
        row = run_case(base, case)
        if row["status"] != "completed":
            return float("inf")
        worst = max(worst, row["max_torque_error_after_snug_Nm"])
    return worst


def tune(name: str, quick: bool) -> dict[str, Any] | None:
    best, best_score = None, float("inf")
    for params in candidates(name, quick):
        ok, rho, noise, noisiest = screen(name, params)
        text = f"  {name} {params}: worst pole |z| {rho:.6f}, voltage noise {noise:.3f} v_max"
        if not ok:
            print(text + "  -> rejected", flush=True)
            continue
        value = score(name, params, noisiest)
        print(text + f"  -> worst max error {value:.3f} Nm", flush=True)
        if value < best_score:
            best, best_score = params, value
    print(f"{name}: best {best} ({best_score:.3f} Nm)", flush=True)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controllers", default="pid,ff,ff_current,lqg")
    parser.add_argument("--quick", action="store_true", help="a few candidates per structure")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")  # scipy's ill-conditioning notes on the Lyapunov solve
    winners = {}
    for name in args.controllers.split(","):
        winners[name] = tune(name, args.quick)
    for name, params in winners.items():
        if params:
            print(f"\n[controller.{name}]")
            for key, value in params.items():
                print(f"{key} = {value!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
