"""The `jointsim` command line. Errors are printed as one message, without a traceback."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from . import check, evaluation, viewer
from .errors import JointsimError
from .metrics import R1_FRACTION, R2_LIMIT_DEG
from .runs import RunResult, default_out_dir, run_scenario, write_run
from .scenario import load_scenario, shortcut_overrides


def _add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario TOML or drivetrain MJCF (default: two_stage_hard)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE", help="override one scenario value")
    parser.add_argument("--seed", type=int, default=None, help="seed of every random draw")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jointsim", description=(
        "Simulate an electric-motor joint simulator: a servo motor behind a torsion spring "
        "that makes a tightening tool feel a screw joint."))
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="simulate one tightening and write its results")
    _add_scenario_arguments(run)
    run.add_argument("--joint", default=None, help="hard, soft, stiffest or custom")
    run.add_argument("--controller", default=None, help="controller name")
    run.add_argument("--out", type=Path, default=None,
                     help="output folder (default runs/<scenario>-<timestamp>/)")
    viewer.add_run_arguments(run)
    run.set_defaults(handler=cmd_run)
    viewer.add_command(commands)
    evaluation.add_command(commands)
    check.add_command(commands)
    return parser


def _verdict(ok: bool) -> str:
    return "pass" if ok else "FAIL"


def summary(result: RunResult) -> str:
    """The short terminal summary of a run."""
    s, m = result.scenario, result.metrics
    final = s.joint.final_target_Nm
    lines = [
        f"jointsim run: {s.name}  (drivetrain {s.drivetrain.name}, joint {s.joint.name}, "
        f"controller {s.controller}, {s.run.control_rate_Hz / 1e3:g} kHz, "
        f"delay {s.run.delay_samples} sample)",
        f"  profile: rundown {m['profile_rundown_s'] * 1e3:.2f} ms, first stage "
        f"{m['profile_first_stage_s'] * 1e3:.2f} ms, second stage "
        f"{m['profile_second_stage_s'] * 1e3:.2f} ms",
        f"  max |T_m - T_ideal| after snug  {m['max_torque_error_after_snug_Nm']:8.3f} Nm "
        f"({m['max_torque_error_pct']:.2f} % of T_final)   R1 {_verdict(m['R1_pass'])} "
        f"(limit {R1_FRACTION * final:.2f} Nm)",
        f"  rms error after snug            {m['rms_torque_error_after_snug_Nm']:8.3f} Nm",
        f"  standstill angle error          {m['standstill_max_angle_error_deg']:8.3f} deg"
        f"                    R2 {_verdict(m['R2_pass'])} (limit {R2_LIMIT_DEG:g} deg)",
        f"  peak voltage {m['peak_voltage_V']:.1f} V (saturated "
        f"{100 * m['voltage_saturation_fraction']:.1f} % of samples), peak current "
        f"{m['peak_current_A']:.1f} A, peak tool torque {m['peak_tool_torque_Nm']:.2f} Nm",
        f"  simulated {m['sim_time_s']:.3f} s in {m['wall_time_s']:.2f} s wall "
        f"({m['real_time_factor']:.2f} x real time)",
    ]
    if m["status"] != "completed":
        lines.insert(1, f"  RUN {m['status'].upper()}: {m['message']}")
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    shortcuts = shortcut_overrides(joint=args.joint, controller=args.controller, seed=args.seed)
    scenario = load_scenario(args.scenario, shortcuts + args.overrides)
    out = args.out or default_out_dir(scenario)
    live = viewer.live_session(args, scenario.name, out)  # None unless streaming live
    with live or contextlib.nullcontext():
        stream = live.stream(scenario.joint.final_target_Nm) if live else None
        result = run_scenario(scenario, stream=stream)
        paths = write_run(result, out, rrd=not args.no_rrd and live is None)
        if live:
            paths += live.finish(result.trace)
        print(summary(result))
        print(f"  wrote {', '.join(str(p) for p in paths)}")
        if live:
            live.wait_while_serving()
    return 0 if result.metrics["status"] == "completed" else 1


def main(argv: Sequence[str] | None = None) -> Any:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except JointsimError as exc:
        print(f"jointsim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jointsim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
