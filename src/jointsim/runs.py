"""Run a scenario end to end and write its results: metrics.json, trace.csv, scenario.toml and
the rerun recording run.rrd (see recording.py).

Files are written whatever the run's outcome, so a run that diverged or was interrupted still
leaves what it produced.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .metrics import compute_metrics
from .scenario import Scenario, build_bench, resolved_toml
from .simulation import Bench, Listener, simulate
from .trace import Trace


@dataclass
class RunResult:
    scenario: Scenario
    bench: Bench
    trace: Trace
    metrics: dict[str, Any]


def run_scenario(scenario: Scenario, stream: Callable[[Bench], Listener] | None = None,
                 chunk_samples: int = 1000) -> RunResult:
    """Build the bench, simulate it and compute the metrics. `stream`, if given, is called with
    the built bench and returns a listener that gets the trace in chunks while the run goes on
    (live viewing)."""
    bench = build_bench(scenario)
    listener = stream(bench) if stream is not None else None
    return run_bench(scenario, bench, listener, chunk_samples)


def run_bench(scenario: Scenario, bench: Bench, listener: Listener | None = None,
              chunk_samples: int = 1000) -> RunResult:
    """Simulate an already built (possibly modified) bench of `scenario` and compute the
    metrics."""
    engine = simulate
    if bench.run.engine == "exact":
        from .exact import simulate_exact as engine  # imported (and compiled) only when used
    trace = engine(bench, listener=listener, chunk_samples=chunk_samples)
    plant = bench.drivetrain.parameters()
    metrics = compute_metrics(trace, bench.profile, scenario.joint.final_target_Nm,
                              plant.spring_stiffness_Nm_per_rad, plant.voltage_limit_V)
    return RunResult(scenario, bench, trace, metrics)


def default_out_dir(scenario: Scenario, root: Path = Path("runs")) -> Path:
    """runs/<scenario>-<YYYYmmdd-HHMMSS>[-N], never an existing folder."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    candidate = root / f"{scenario.name}-{stamp}"
    n = 1
    while candidate.exists():
        n += 1
        candidate = root / f"{scenario.name}-{stamp}-{n}"
    return candidate


def json_safe(value: Any) -> Any:
    """A value JSON can hold: non-finite floats become null, numpy scalars Python ones."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_metrics(path: Path, metrics: dict[str, Any]) -> None:
    safe = {k: json_safe(v) for k, v in metrics.items()}
    path.write_text(json.dumps(safe, indent=2) + "\n")


def write_run(result: RunResult, out_dir: Path, rrd: bool = True) -> list[Path]:
    """Write the run's files into `out_dir` (created) and return their paths; `rrd`: also the
    rerun recording run.rrd (off when a live session already wrote it, or with --no-rrd)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "scenario.toml", out_dir / "trace.csv", out_dir / "metrics.json"]
    paths[0].write_text(resolved_toml(result.scenario))
    result.trace.write_csv(paths[1])
    write_metrics(paths[2], result.metrics)
    if rrd:
        from .recording import RRD_NAME, write_recording  # rerun is imported only when needed

        paths.append(out_dir / RRD_NAME)
        write_recording(result.bench, result.trace, result.scenario.joint.final_target_Nm,
                        paths[-1], name=result.scenario.name)
    return paths
