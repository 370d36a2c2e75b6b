"""Start-up and many-run speed of the `jointsim` command, as ratios against baselines measured in
the same run (best of N wall times; the machine may be shared, so compare ratios, not seconds).

1. `jointsim --help` against `python -c "import mujoco, numpy"` (target <= 2x);
2. the `jointsim run` process against its own simulation loop (metrics.json `wall_time_s`;
   target <= 2x), with a cold design cache (first run) and a warm one (design_cache.py);
3. `jointsim evaluate` runs per minute with 1 and 2 workers on a 40-run matrix (lqg and
   ff_current on hard at 20 kHz: nominal, 16 model-error corners, 3 noise seeds; target: 2
   workers >= 1.8x one).

Usage: python scripts/bench_cli.py [--repeat 3] [--rounds 2] [--skip-evaluate] [--short]
(--short: a 0.15 s tightening instead of the default 0.5 s, for a quick look.)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

JOINTSIM = [sys.executable, "-m", "jointsim.cli"]
MATRIX = ["--controllers", "lqg,ff_current", "--joints", "hard", "--rates", "20k",
          "--corners", "16", "--seeds", "3", "--no-torque-step"]
MATRIX_RUNS = 40
SHORT = ["joint.rundown_turns=0.5", "tool.ramp_up_s=0.02", "tool.pause_s=0.01",
         "tool.second_ramp_s=0.02", "tool.final_hold_s=0.01"]


def wall(cmd: list[str], cwd: Path) -> float:
    """Wall time of one run of `cmd` (s); it must succeed."""
    start = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def best(cmd: list[str], cwd: Path, repeat: int) -> float:
    return min(wall(cmd, cwd) for _ in range(repeat))


def startup(work: Path, repeat: int) -> None:
    base = best([sys.executable, "-c", "import mujoco, numpy"], work, repeat)
    help_s = best(JOINTSIM + ["--help"], work, repeat)
    typo_s = min(_failing(JOINTSIM + ["rnu"], work) for _ in range(repeat))
    print(f"start-up (best of {repeat}):")
    print(f"  python -c 'import mujoco, numpy'  {base:6.3f} s   (baseline)")
    print(f"  jointsim --help                   {help_s:6.3f} s   {help_s / base:5.2f} x "
          f"baseline (target <= 2)")
    print(f"  jointsim rnu (a typo)             {typo_s:6.3f} s   {typo_s / base:5.2f} x baseline")


def _failing(cmd: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def run_process(work: Path, repeat: int) -> None:
    """The first run designs the controller (cold design cache), the others load it."""
    rows = []
    for n in range(max(2, repeat)):
        out = work / f"run{n}"
        process_s = wall(JOINTSIM + ["run", "--out", str(out)], work)
        loop_s = json.loads((out / "metrics.json").read_text())["wall_time_s"]
        rows.append((process_s / loop_s, process_s, loop_s))
    print("jointsim run, default scenario with run.rrd:")
    for what, (ratio, process_s, loop_s) in (("cold design cache", rows[0]),
                                             (f"warm, best of {len(rows) - 1}", min(rows[1:]))):
        print(f"  {what:<22} process {process_s:5.2f} s, loop {loop_s:5.2f} s: process = "
              f"{ratio:.2f} x loop (target <= 2); start-up, design and files "
              f"{process_s - loop_s:.2f} s")


def _children_cpu_s() -> float:
    """CPU time (s) of every finished child process and its descendants (the workers)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def evaluate(work: Path, short: bool, rounds: int) -> None:
    """1 and 2 workers alternately, `rounds` times each; the best rate of each counts (the
    machine may be shared: alternating exposes both to the same load)."""
    extra = [arg for item in SHORT for arg in ("--set", item)] if short else []
    rates: dict[int, list[float]] = {1: [], 2: []}
    for n in range(rounds):
        for workers in (1, 2):
            out = work / f"evaluate-{workers}-{n}"
            cpu_before = _children_cpu_s()
            seconds = wall(JOINTSIM + ["evaluate", *MATRIX, *extra, "--workers", str(workers),
                                       "--out", str(out)], work)
            cores = (_children_cpu_s() - cpu_before) / seconds
            rows = (out / "rows.jsonl").read_text().count("\n")
            assert rows == MATRIX_RUNS, rows
            rates[workers].append(60.0 * rows / seconds)
            print(f"  {workers} worker{'s' if workers > 1 else ' '}: {rows} runs in "
                  f"{seconds:6.1f} s = {rates[workers][-1]:6.1f} runs/min (whole command, "
                  f"start-up included); it obtained {cores:.2f} processors on average "
                  f"(CPU time / wall time; {os.getloadavg()[0]:.1f} load average)", flush=True)
    one, two = max(rates[1]), max(rates[2])
    print(f"  best: 1 worker {one:.1f} runs/min, 2 workers {two:.1f} runs/min: 2 workers / 1 "
          f"worker = {two / one:.2f} x (target >= 1.8; {os.cpu_count()} processors here)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--skip-evaluate", action="store_true")
    parser.add_argument("--rounds", type=int, default=2,
                        help="evaluate with 1 and 2 workers alternately this many times")
    parser.add_argument("--short", action="store_true", help="evaluate a 0.15 s tightening")
    args = parser.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    with tempfile.TemporaryDirectory(prefix="jointsim-bench-") as tmp:
        work = Path(tmp)
        os.environ.setdefault("MPLCONFIGDIR", str(work / "mpl"))
        os.environ["JOINTSIM_CACHE_DIR"] = str(work / "designs")  # starts cold
        startup(work, args.repeat)
        run_process(work, args.repeat)
        if not args.skip_evaluate:
            print(f"jointsim evaluate, {MATRIX_RUNS}-run matrix ({' '.join(MATRIX)}"
                  f"{', short tightening' if args.short else ''}):")
            evaluate(work, args.short, args.rounds)


if __name__ == "__main__":
    main()
