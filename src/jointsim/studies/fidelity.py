"""`jointsim fidelity`: does the tool behave on the bench as it would on the real joint?

The same dynamic tool (the scenario's `[tool] kind = "nutrunner"`, with its program) runs twice:
on the real screw (`models/ideal_joint.xml`: the law as physics, through its callback) and on
the bench (drivetrain + controller emulating the law). The report is what the tool experienced
in each run, read from the tool itself: its program's result and shut-off instants, the torque
in its output shaft (peak and final), its socket's final angle, the snug angle its program
found; and the differences a tool test engineer reads: the largest difference between the two
torque-angle curves before and after snug, the final torque and final angle differences (in %
of the final target torque and of the target's angle past snug), and R2 of a dynamic tool: how
far the tool's socket stands, once both runs are at rest at the end, from where the real screw
holds it (limit 2 deg).

The torque-angle curves are the shaft torque over the socket's angle while it turns forward
(each run's samples at a new largest angle), so standstills and wind-back do not fold them;
"before" and "after snug" split them at the law's snug angle. The bench's curve is interpolated
on the real screw's angles where both exist.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jointsim.engines.nutrunner import (
    ToolRecord,
    run_on_ideal_joint,
    setpoint_table,
    simulate_nutrunner,
)
from jointsim.engines.simulation import n_control_samples
from jointsim.errors import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_REQUIREMENT_FAILED,
    OutputError,
    ScenarioError,
)
from jointsim.io.runs import check_creatable
from jointsim.io.scenario import MODELS_DIR, Scenario, build_bench, load_scenario, run_label
from jointsim.joints.laws import JointLaw, build_joint
from jointsim.storage import json_tree

R2_LIMIT_DEG = 2.0
"""SPEC R2: at standstill the screw stays within 2 deg of where it stopped."""
REPORT_NAME, RRD_NAME = "fidelity.json", "fidelity.rrd"
DEFAULT_SCENARIO = MODELS_DIR / "scenarios" / "nutrunner_two_stage_hard.toml"


@dataclass(frozen=True)
class ToolFigures:
    """What the tool experienced in one run (SI; angles of the socket from the start)."""

    result: str
    reason: str
    shut_offs: list[dict[str, Any]]
    snug_found_rad: float
    peak_torque_Nm: float
    final_torque_Nm: float
    final_angle_rad: float


@dataclass(frozen=True)
class Fidelity:
    """The two runs' figures and their differences (bench - ideal)."""

    ideal: ToolFigures
    bench: ToolFigures
    max_curve_difference_before_snug_Nm: float
    max_curve_difference_after_snug_Nm: float
    final_torque_difference_pct: float
    final_angle_difference_deg: float
    final_angle_difference_pct: float
    standstill_angle_difference_deg: float
    R2_pass: bool
    bench_status: str

    def as_json(self) -> dict[str, Any]:
        return json_tree(asdict(self))


def figures(record: ToolRecord) -> ToolFigures:
    """One run's figures from its tool record."""
    outcome = record.outcome
    shut_offs = [] if outcome is None else [
        {"step": s.name, "time_s": s.time_s, "angle_rad": s.angle_rad, "torque_Nm": s.torque_Nm}
        for s in outcome.shut_offs]
    return ToolFigures(
        result="no program" if outcome is None else outcome.result,
        reason="" if outcome is None else outcome.reason,
        shut_offs=shut_offs,
        snug_found_rad=math.nan if outcome is None or not outcome.snug_found
        else outcome.snug_angle_rad,
        peak_torque_Nm=float(np.max(record.shaft_torque_Nm)),
        final_torque_Nm=float(record.shaft_torque_Nm[-1]),
        final_angle_rad=float(record.output_angle_rad[-1]))


def forward_curve(record: ToolRecord) -> tuple[np.ndarray, np.ndarray]:
    """(socket angle rad, shaft torque Nm) at the samples where the socket reaches a new largest
    angle: the torque-angle curve of the tool turning forward."""
    angle = record.output_angle_rad
    previous = np.maximum.accumulate(np.r_[-np.inf, angle[:-1]])
    forward = angle > previous
    return angle[forward], record.shaft_torque_Nm[forward]


def curve_differences(ideal: ToolRecord, bench: ToolRecord, snug_rad: float
                      ) -> tuple[float, float]:
    """The largest |bench - ideal| torque at equal angle before and after snug (Nm; NaN where
    the curves do not overlap)."""
    ideal_angle, ideal_torque = forward_curve(ideal)
    bench_angle, bench_torque = forward_curve(bench)
    overlap = (ideal_angle >= bench_angle[0]) & (ideal_angle <= bench_angle[-1])
    angle = ideal_angle[overlap]
    difference = np.abs(np.interp(angle, bench_angle, bench_torque) - ideal_torque[overlap])
    before, after = angle < snug_rad, angle >= snug_rad
    return (float(difference[before].max()) if before.any() else math.nan,
            float(difference[after].max()) if after.any() else math.nan)


def standstill_start_s(ideal: ToolRecord, bench: ToolRecord, hold_s: float) -> float:
    """When both tools are at rest at the end: the later program end, or (without a program)
    the start of the final hold."""
    ends = [r.outcome.end_s for r in (ideal, bench) if r.outcome is not None]
    if ends:
        return max(ends)
    return float(ideal.time_s[-1]) - hold_s


def standstill_difference_deg(ideal: ToolRecord, bench: ToolRecord, start_s: float) -> float:
    """max |socket angle on the bench - on the real screw| from `start_s` on (deg); NaN when
    a run never comes to rest (its program did not end)."""
    n = min(len(ideal.time_s), len(bench.time_s))
    window = ideal.time_s[:n] >= start_s
    if not math.isfinite(start_s) or not window.any():
        return math.nan
    gap = bench.output_angle_rad[:n][window] - ideal.output_angle_rad[:n][window]
    return float(np.degrees(np.max(np.abs(gap))))


def compare(ideal: ToolRecord, bench: ToolRecord, law: JointLaw, final_target_Nm: float,
            hold_s: float, bench_status: str = "completed") -> Fidelity:
    """The fidelity report of two runs of the same tool."""
    ideal_figures, bench_figures = figures(ideal), figures(bench)
    before, after = curve_differences(ideal, bench, law.snug_angle_rad)
    target_angle = law.angle_at_torque(final_target_Nm) - law.snug_angle_rad
    angle_difference = bench_figures.final_angle_rad - ideal_figures.final_angle_rad
    standstill = standstill_difference_deg(ideal, bench, standstill_start_s(ideal, bench, hold_s))
    return Fidelity(
        ideal=ideal_figures, bench=bench_figures,
        max_curve_difference_before_snug_Nm=before, max_curve_difference_after_snug_Nm=after,
        final_torque_difference_pct=100.0 * (bench_figures.final_torque_Nm
                                             - ideal_figures.final_torque_Nm) / final_target_Nm,
        final_angle_difference_deg=math.degrees(angle_difference),
        final_angle_difference_pct=100.0 * angle_difference / target_angle,
        standstill_angle_difference_deg=standstill,
        R2_pass=bool(standstill <= R2_LIMIT_DEG), bench_status=bench_status)


@dataclass
class FidelityRuns:
    """Both runs of a scenario and their comparison."""

    scenario: Scenario
    law: JointLaw
    ideal: ToolRecord
    bench: ToolRecord
    fidelity: Fidelity


def run_fidelity(scenario: Scenario, ideal: ToolRecord | None = None) -> FidelityRuns:
    """Run the scenario's dynamic tool on the real screw and on the bench, and compare;
    `ideal`: the real screw's run when already made (it does not depend on the bench)."""
    if scenario.tool.kind != "nutrunner":
        raise ScenarioError(f"{scenario.source} [tool]: fidelity needs a dynamic tool, kind = "
                            f"\"nutrunner\" (with model and program); got kind = "
                            f"\"{scenario.tool.kind}\"")
    bench = build_bench(scenario)
    law = build_joint(scenario.joint)
    run = scenario.run
    n_steps = n_control_samples(bench) * run.substeps()
    if ideal is None:
        ideal = run_on_ideal_joint(bench.nutrunner, law,
                                   setpoint_table(bench.profile, run.timestep_s, n_steps),
                                   run.timestep_s, run.integrator, run.preload)
    trace, on_bench = simulate_nutrunner(bench)
    result = compare(ideal, on_bench, law, scenario.joint.final_target_Nm,
                     scenario.tool.final_hold_s, trace.status)
    return FidelityRuns(scenario, law, ideal, on_bench, result)


def _pct(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{value:+.2f} %"


def summary(runs: FidelityRuns) -> str:
    """The report as the command prints it."""
    f, target = runs.fidelity, runs.scenario.joint.final_target_Nm
    rows = [("result", f.ideal.result + (f" ({f.ideal.reason})" if f.ideal.reason else ""),
             f.bench.result + (f" ({f.bench.reason})" if f.bench.reason else ""))]
    for a, b in zip(f.ideal.shut_offs, f.bench.shut_offs, strict=True):
        rows.append((f"shut-off {a['step']}", _instant(a), _instant(b)))
    rows += [("snug found", _deg(f.ideal.snug_found_rad), _deg(f.bench.snug_found_rad)),
             ("peak torque", f"{f.ideal.peak_torque_Nm:.3f} Nm",
              f"{f.bench.peak_torque_Nm:.3f} Nm"),
             ("final torque", f"{f.ideal.final_torque_Nm:.3f} Nm",
              f"{f.bench.final_torque_Nm:.3f} Nm"),
             ("final angle", _deg(f.ideal.final_angle_rad), _deg(f.bench.final_angle_rad))]
    width = max(len(r[0]) for r in rows)
    lines = [f"  {'':{width}}  {'real screw':>22}  {'bench':>22}"]
    lines += [f"  {name:{width}}  {a:>22}  {b:>22}" for name, a, b in rows]
    lines += [
        f"  torque-angle curves, max |bench - real|: before snug "
        f"{f.max_curve_difference_before_snug_Nm:.3f} Nm, after snug "
        f"{f.max_curve_difference_after_snug_Nm:.3f} Nm",
        f"  final torque difference {_pct(f.final_torque_difference_pct)} of {target:g} Nm; "
        f"final angle difference {f.final_angle_difference_deg:+.3f} deg "
        f"({_pct(f.final_angle_difference_pct)} of the target's angle past snug)",
        f"  R2 (dynamic tool): the socket at rest within "
        f"{f.standstill_angle_difference_deg:.3f} deg of where the real screw holds it   "
        f"{'pass' if f.R2_pass else 'FAIL'} (limit {R2_LIMIT_DEG:g} deg)"]
    if f.bench_status != "completed":
        lines.append(f"  the bench run {f.bench_status}")
    return "\n".join(lines)


def _deg(angle_rad: float) -> str:
    return "-" if not math.isfinite(angle_rad) else f"{math.degrees(angle_rad):.3f} deg"


def _instant(shut_off: dict[str, Any]) -> str:
    if not math.isfinite(shut_off["time_s"]):
        return "-"
    return f"{shut_off['time_s'] * 1e3:.2f} ms, {shut_off['torque_Nm']:.2f} Nm"


def _out_dir(scenario: Scenario, given: Path | None, force: bool) -> Path:
    out = given or Path("runs") / f"fidelity-{run_label(scenario)}-{time.strftime('%Y%m%d-%H%M%S')}"
    check_creatable(out)
    if not force and any((out / name).exists() for name in (REPORT_NAME, RRD_NAME)):
        raise OutputError(f"{out}: --out already holds a fidelity report; choose another "
                          f"folder or give --force to replace it")
    return out


def cmd_fidelity(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario or DEFAULT_SCENARIO, args.overrides)
    out = _out_dir(scenario, args.out, args.force)
    runs = run_fidelity(scenario)
    print(f"jointsim fidelity: {run_label(scenario)}  (the same tool on the real screw and on "
          f"the bench {scenario.drivetrain.name})")
    print(summary(runs))
    out.mkdir(parents=True, exist_ok=True)
    report = {"scenario": str(scenario.source), "final_target_Nm": scenario.joint.final_target_Nm,
              **runs.fidelity.as_json()}
    (out / REPORT_NAME).write_text(json.dumps(report, indent=2) + "\n")
    written = [out / REPORT_NAME]
    if not args.no_rrd:
        from jointsim.io.recording import record_fidelity

        record_fidelity(out / RRD_NAME, runs.law, scenario.joint.final_target_Nm,
                        {"real screw": runs.ideal, "bench": runs.bench}, summary(runs))
        written.append(out / RRD_NAME)
    print(f"  wrote {', '.join(str(p) for p in written)}")
    if runs.fidelity.bench_status != "completed":
        return EXIT_FAILED
    return EXIT_OK if runs.fidelity.R2_pass else EXIT_REQUIREMENT_FAILED
