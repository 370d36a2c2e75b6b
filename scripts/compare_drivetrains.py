"""Run the default scenario on every shipped drivetrain with one controller and compare.

    .venv/bin/python scripts/compare_drivetrains.py [--controller lqg] [--set SECTION.KEY=VALUE]...
        [--designs DIR] [--bounds]

Prints one row per drivetrain: run status, max |T_m - T_ideal| after snug (the R1 quantity),
peak voltage, share of saturated samples, peak current, and the two-mass reduction error the
controller was designed with; a drivetrain the controller refuses to be designed for is a row
"refused" with the reason. Drivetrains: models/test_joint.xml and models/drivetrains/*/*.xml.

--designs DIR: run each drivetrain with the controller `jointsim design` made for it, read from
DIR/<drivetrain>/scenario.toml (`jointsim design models/drivetrains/X/X.xml --out DIR/X`; the
default controller where there is none). --bounds: add the physical bound (`jointsim bound`,
with anticipation, without it, and with the tool unknown but through the sensors) of each
drivetrain, so that the controller's error can be read against what the motor could do at all
(linear programs, 20-150 s a drivetrain).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jointsim.errors import DesignError, JointsimError
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import MODELS_DIR, load_scenario, with_choices
from jointsim.results.metrics import R1_FRACTION


def shipped_drivetrains() -> list[Path]:
    return [MODELS_DIR / "test_joint.xml", *sorted((MODELS_DIR / "drivetrains").glob("*/*.xml"))]


def _scenario(path: Path, controller: str, overrides: list[str], designs: Path | None):
    designed = None if designs is None else designs / path.stem / "scenario.toml"
    if designed is not None and designed.is_file():
        return load_scenario(designed, overrides), "designed"
    return with_choices(load_scenario(path, overrides), controller=controller), "default"


def _bound_text(result) -> str:
    from jointsim.studies.bound import bench_figures

    try:
        figures = [bound.solution.max_error for bound in bench_figures(result.bench)]
    except JointsimError as exc:
        return f"{'-':>7s} {'-':>7s} {'-':>7s}  bound: {str(exc)[:40]}"
    return " ".join(f"{value:7.3f}" for value in figures)


def compare(controller: str, overrides: list[str], designs: Path | None = None,
            bounds: bool = False) -> list[str]:
    header = (f"{'drivetrain':<14s} {'weights':<8s} {'status':<10s} {'max err':>9s} {'R1':>4s} "
              f"{'peak V':>7s} {'sat':>6s} {'peak A':>7s} {'2-mass err':>10s}"
              + (f" {'bound':>7s} {'causal':>7s} {'unknown':>7s}" if bounds else "")
              + "  message")
    rows = [f"controller {controller}; max err = max |T_m - T_ideal| after snug (Nm)"
            + ("; bound / causal / unknown: the physical bound with / without anticipation "
               "of the kink / with the tool's jumps known only through the sensors (Nm)"
               if bounds else ""), header]
    for path in shipped_drivetrains():
        scenario, weights = _scenario(path, controller, overrides, designs)
        try:
            result = run_scenario(scenario)
        except DesignError as exc:  # the structure does not apply to this geometry: a result
            rows.append(f"{path.stem:<14s} {weights:<8s} {'refused':<10s} "
                        f"{str(exc).split(': ', 2)[-1]}")
            continue
        m = result.metrics
        plant = result.bench.drivetrain.parameters()
        r1 = "pass" if m["R1_pass"] else "FAIL"
        rows.append(
            f"{path.stem:<14s} {weights:<8s} {m['status']:<10s} "
            f"{m['max_torque_error_after_snug_Nm']:9.3f} "
            f"{r1:>4s} {m['peak_voltage_V']:7.1f} {100 * m['voltage_saturation_fraction']:5.1f}% "
            f"{m['peak_current_A']:7.1f} {100 * plant.reduction_error:9.2f}%"
            + (f" {_bound_text(result)}" if bounds else "") + f"  {m['message']}")
    limit = R1_FRACTION * load_scenario(overrides=overrides).joint.final_target_Nm
    rows.append(f"R1 limit {limit:g} Nm")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="lqg", help="controller name (default lqg)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override a default-scenario value")
    parser.add_argument("--designs", type=Path, default=None,
                        help="folder of jointsim design outputs, one per drivetrain name")
    parser.add_argument("--bounds", action="store_true", help="add the physical bounds")
    args = parser.parse_args()
    try:
        for row in compare(args.controller, args.overrides, args.designs, args.bounds):
            print(row, flush=True)
    except JointsimError as exc:
        print(f"compare_drivetrains: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
