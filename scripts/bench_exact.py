"""Benchmark: the exact engine against the MuJoCo engine on the same scenario, in the same process.

Prints, best of --repeat, for each engine: the loop's wall time (the trace's `wall_time_s`, as
`jointsim run` reports it) and the whole simulate call (the exact engine's setup included: the
linearity check, the linear model, its discretisation), the real-time factors, and the ratio
MuJoCo / exact. Targets (issue 9): exact >= 30x real time and >= 20x faster than MuJoCo.
The first exact run is reported apart: it includes any one-off compilation.

    python scripts/bench_exact.py [--repeat 5] [--set section.key=value ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from jointsim.exact import simulate_exact
from jointsim.scenario import build_bench, load_scenario
from jointsim.simulation import simulate


def timed(engine, scenario) -> tuple[float, float, float]:
    """(loop wall s, whole simulate call wall s, simulated s) of one run on a fresh bench."""
    bench = build_bench(scenario)
    start = time.perf_counter()
    trace = engine(bench)
    whole = time.perf_counter() - start
    assert trace.status == "completed", trace.message
    return trace.extra["wall_time_s"], whole, trace.sim_time_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    scenario = load_scenario(overrides=args.overrides)
    exact_scenario = dataclasses.replace(scenario,
                                         run=dataclasses.replace(scenario.run, engine="exact"))
    first = timed(simulate_exact, exact_scenario)
    best = {"mujoco": (float("inf"),) * 2, "exact": (float("inf"),) * 2}
    for _ in range(args.repeat):
        for name, engine, which in (("mujoco", simulate, scenario),
                                    ("exact", simulate_exact, exact_scenario)):
            loop, whole, sim = timed(engine, which)
            best[name] = (min(best[name][0], loop), min(best[name][1], whole))
    print(f"scenario {scenario.name}, controller {scenario.controller}: {sim:.3f} s simulated, "
          f"best of {args.repeat}")
    print(f"first exact run (compilation included): loop {first[0]:.4f} s, whole {first[1]:.4f} s")
    for name, (loop, whole) in best.items():
        print(f"{name:7s} loop {loop:.4f} s ({sim / loop:7.1f} x real time)   whole simulate "
              f"{whole:.4f} s ({sim / whole:7.1f} x real time)")
    ratio_loop = best["mujoco"][0] / best["exact"][0]
    ratio_whole = best["mujoco"][1] / best["exact"][1]
    print(f"mujoco / exact: loop {ratio_loop:.1f} x, whole simulate {ratio_whole:.1f} x "
          f"(targets: exact >= 30 x real time, >= 20 x faster)")


if __name__ == "__main__":
    main()
