"""Benchmark: wall time of the default run against bare MuJoCo stepping of the same model.

Prints the real-time factor of `jointsim run` (simulated s per wall s) and the ratio of its wall
time to a baseline measured in the same process: the same number of RK4 steps of the same MJCF
with no Python callback, no controller and no recording. The ratio is the price of the Python
callbacks (circuit), the prescribed tool, the controller and the per-step trace.

    python scripts/bench_run.py [--repeat 3] [--set section.key=value ...]
"""

from __future__ import annotations

import argparse
import time

import mujoco

from jointsim.runs import run_scenario
from jointsim.scenario import load_scenario


def bare_steps_wall_s(xml_path: str, n_steps: int) -> float:
    model = mujoco.MjModel.from_xml_path(xml_path)
    model.actuator_dyntype[:] = mujoco.mjtDyn.mjDYN_NONE  # no Python callback in the baseline
    model.actuator_actnum[:] = 0
    data = mujoco.MjData(model)
    start = time.perf_counter()
    for _ in range(n_steps):
        mujoco.mj_step(model, data)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    scenario = load_scenario(overrides=args.overrides)
    best_run, best_bare, sim_time, steps = float("inf"), float("inf"), 0.0, 0
    for _ in range(args.repeat):
        result = run_scenario(scenario)
        best_run = min(best_run, result.metrics["wall_time_s"])
        sim_time = result.metrics["sim_time_s"]
        steps = len(result.trace.fine["time_s"]) - 1
        best_bare = min(best_bare, bare_steps_wall_s(str(scenario.drivetrain), steps))
    print(f"scenario {scenario.name}: {steps} physics steps, {sim_time:.3f} s simulated")
    print(f"jointsim run loop : {best_run:.3f} s wall, real-time factor {sim_time / best_run:.2f}")
    print(f"bare mj_step      : {best_bare:.3f} s wall (same model, no callbacks)")
    print(f"ratio run / bare  : {best_run / best_bare:.1f}")


if __name__ == "__main__":
    main()
