"""Run a scenario end to end and write its results: metrics.json, trace.csv, scenario.toml.

Files are written whatever the run's outcome, so a run that diverged or was interrupted still
leaves what it produced.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .metrics import compute_metrics
from .scenario import Scenario, build_bench, resolved_toml
from .simulation import Bench, simulate
from .trace import Trace


@dataclass
class RunResult:
    scenario: Scenario
    bench: Bench
    trace: Trace
    metrics: dict[str, Any]


def run_scenario(scenario: Scenario) -> RunResult:
    """Build the bench, simulate it and compute the metrics."""
    bench = build_bench(scenario)
    trace = simulate(bench)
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


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_metrics(path: Path, metrics: dict[str, Any]) -> None:
    safe = {k: _json_safe(v) for k, v in metrics.items()}
    path.write_text(json.dumps(safe, indent=2) + "\n")


def write_run(result: RunResult, out_dir: Path) -> list[Path]:
    """Write the run's files into `out_dir` (created) and return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "scenario.toml", out_dir / "trace.csv", out_dir / "metrics.json"]
    paths[0].write_text(resolved_toml(result.scenario))
    result.trace.write_csv(paths[1])
    write_metrics(paths[2], result.metrics)
    return paths
