"""The `jointsim` command line: every command's options, one-line errors, the exit status.

Importing this module is cheap: a command's module (and with it MuJoCo, python-control, rerun)
is imported only when that command runs, so `jointsim --help` and a mistyped option answer at
once. Errors are printed as one line without a traceback; SIGTERM is handled like Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from jointsim.errors import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_REQUIREMENT_FAILED,
    EXIT_STATUS_HELP,
    JointsimError,
)

if TYPE_CHECKING:
    from jointsim.io.runs import RunResult
from jointsim.io.viewer import LOOPBACK, VIEWER_PORT, WEB_VIEWER_PORT
from jointsim.io.workers import one_blas_thread

JOINTS = ("hard", "soft", "stiffest", "custom")
EVALUATE_CONTROLLERS = "pid,ff,ff_current,lqg"
EVALUATE_CONDITIONS = "nominal,model_error,noise"
MODEL_ERROR_CORNERS = 16


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the epilog's layout and shows every meaningful default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        hidden = default is None or isinstance(default, bool) or default == [] or \
            default is argparse.SUPPRESS
        if not hidden and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


def _command(module: str, function: str) -> Callable[[argparse.Namespace], int]:
    """A handler that imports jointsim.<module> only when the command runs."""
    def handler(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(f"jointsim.{module}"), function)(args)
    return handler


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port: it must be in [1, 65535]")
    return port


def _subparser(commands: argparse._SubParsersAction, name: str, summary: str,
               description: str = "") -> argparse.ArgumentParser:
    return commands.add_parser(name, help=summary, description=description or summary,
                               formatter_class=_HelpFormatter, epilog=EXIT_STATUS_HELP)


def _add_workers(parser: argparse.ArgumentParser, scheduler: bool = False) -> None:
    """The pool options of the commands that run many tightenings."""
    parser.add_argument("--workers", type=int, default=None,
                        help="local worker processes (default: one per processor)")
    if scheduler:
        parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                            help="run on the Dask distributed cluster at ADDRESS (e.g. "
                                 "tcp://127.0.0.1:8786) instead of local workers")


def _add_set(parser: argparse.ArgumentParser, what: str = "scenario") -> None:
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE",
                        help=f"override one {what} value, e.g. joint.name=soft (repeatable; a "
                             f"path is relative to the current folder)")


def _add_run(commands: argparse._SubParsersAction) -> None:
    run = _subparser(commands, "run", "simulate one tightening and write its results",
                     "Simulate one tightening: print a summary and write metrics.json, "
                     "trace.csv, scenario.toml and run.rrd into the run folder. Requirements: "
                     "R1, after snug while the tool turns |T_m - T_ideal| <= 1 % of T_final; "
                     "R2, at standstill the motor within 2 deg of where the stopped screw "
                     "holds it.")
    run.add_argument("scenario", nargs="?", default=None,
                     help="scenario TOML or drivetrain MJCF (default: "
                          "models/scenarios/two_stage_hard.toml)")
    run.add_argument("--joint", default=None, choices=JOINTS,
                     help="joint law (stiffest needs a slower tool: "
                          "models/scenarios/two_stage_stiffest.toml)")
    run.add_argument("--controller", default=None,
                     help="constant, pid, ff, ff_current, lqg (the default) or preview")
    _add_set(run)
    run.add_argument("--seed", type=int, default=None, help="seed of every random draw")
    run.add_argument("--out", type=Path, default=None,
                     help="run folder (default: runs/<scenario>-<joint>-<controller>-<rate>-"
                          "<timestamp>/); must be new or empty")
    run.add_argument("--force", action="store_true",
                     help="with --out: replace the run already in that folder (only the files "
                          "jointsim writes are removed)")
    run.add_argument("--no-rrd", action="store_true", help="do not write run.rrd")
    live = run.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true",
                      help="open the rerun viewer and stream to it while the run goes on")
    live.add_argument("--serve", action="store_true",
                      help=f"serve the rerun web viewer on {LOOPBACK} and stream to it; kept "
                           f"until Ctrl-C")
    live.add_argument("--connect", metavar="ADDR", default=None,
                      help="stream to a running viewer: PORT, HOST:PORT or rerun+http:// URL")
    run.set_defaults(handler=cmd_run)


def _add_viewing(commands: argparse._SubParsersAction) -> None:
    view = _subparser(commands, "view", "open a run folder or .rrd in the rerun viewer",
                      "Open a run's recording in the rerun viewer (needs a display), or with "
                      "--serve serve the web viewer on 127.0.0.1 and print the address that "
                      "opens the recording.")
    view.add_argument("path", help="run folder (with run.rrd) or .rrd file")
    view.add_argument("--serve", action="store_true",
                      help=f"serve the web viewer on {LOOPBACK} instead of opening a window "
                           f"(works without a display)")
    view.add_argument("--port", type=_port, default=VIEWER_PORT,
                      help="the viewer's data port (loopback)")
    view.add_argument("--web-port", type=_port, default=WEB_VIEWER_PORT,
                      help="with --serve: the web page's port (loopback)")
    view.set_defaults(handler=_command("io.viewer", "cmd_view"))
    compare = _subparser(commands, "compare",
                         "put several runs into one recording, each under its own prefix",
                         "Put several runs into one recording (each under its run folder's "
                         "name) and print a table of their max error, R1 and R2.")
    compare.add_argument("runs", nargs="+", help="run folders (with run.rrd) or .rrd files")
    compare.add_argument("--out", type=Path, required=True,
                         help="the comparison .rrd to write (replaced if it exists)")
    compare.set_defaults(handler=_command("io.viewer", "cmd_compare"))


def _add_evaluation(commands: argparse._SubParsersAction) -> None:
    ev = _subparser(commands, "evaluate", "the study's evaluation matrix of controllers",
                    "Run every controller under nominal, model-error and noise conditions "
                    "(one full run each) in a pool of worker processes, then the torque step. "
                    "Each finished run is stored at once in OUT/rows.jsonl; the same command "
                    "again resumes, skipping finished runs.")
    ev.add_argument("scenario", nargs="?", default=None,
                    help="base scenario TOML (default: two_stage_hard)")
    _add_set(ev, "base-scenario")
    ev.add_argument("--controllers", default=EVALUATE_CONTROLLERS,
                    help="comma-separated controllers to evaluate")
    ev.add_argument("--joints", default="hard,soft",
                    help=f"comma-separated, of {', '.join(JOINTS)}")
    ev.add_argument("--rates", default="10k,20k", help="control rates, e.g. 10k,20k or 20000")
    ev.add_argument("--delays", default=None,
                    help="computation delays in samples: 0, 1 or 0,1 (default: the "
                         "scenario's)")
    ev.add_argument("--conditions", default=EVALUATE_CONDITIONS,
                    help="nominal: exact design, no noise; model_error: J_m, R, L, k_m off by "
                         "+-10 %%; noise: exact design, sensor noise, several seeds")
    ev.add_argument("--corners", type=int, default=MODEL_ERROR_CORNERS,
                    help=f"how many of the {MODEL_ERROR_CORNERS} model-error corners to run")
    ev.add_argument("--seeds", type=int, default=5,
                    help="noise condition: how many seeds, from --first-seed on")
    ev.add_argument("--first-seed", type=int, default=0,
                    help="noise condition: the first seed (e.g. 2000 to check a design on "
                         "seeds its search never saw: jointsim design searches 0 on and "
                         "checks 1000 on)")
    _add_workers(ev)
    ev.add_argument("--no-torque-step", dest="torque_step", action="store_false",
                    help="skip the torque-step check after the matrix")
    ev.add_argument("--out", type=Path, default=Path("runs/evaluate"),
                    help="output folder: rows.jsonl, evaluate.csv, evaluate.json; given again, "
                         "finished runs are kept")
    ev.set_defaults(handler=_command("studies.evaluation", "cmd_evaluate"))
    st = _subparser(commands, "torque-step", "the motor check: tool held, torque stepped",
                    "Hold the tool still and step the reference torque: rise time, settling "
                    "time into the 2 % band, overshoot.")
    st.add_argument("scenario", nargs="?", default=None, help="scenario TOML")
    _add_set(st)
    st.add_argument("--controller", default=None, help="controller (default: the scenario's)")
    st.add_argument("--from", dest="from_Nm", type=float, default=0.0,
                    help="reference torque before the step, Nm")
    st.add_argument("--to", dest="to_Nm", type=float, default=50.0,
                    help="reference torque after the step, Nm")
    st.add_argument("--duration", type=float, default=0.05, help="simulated time, s")
    st.set_defaults(handler=_command("studies.evaluation", "cmd_torque_step"))


def _add_check(commands: argparse._SubParsersAction) -> None:
    check = _subparser(commands, "check", "validate a drivetrain MJCF and rate it",
                       "Validate a drivetrain against the naming contract (models/README.md) "
                       "and print what a bench designer needs: inertias, stiffness, "
                       "resonances, motor limits, which controllers accept it, and whether it "
                       "can drive the default tightening.")
    check.add_argument("model", type=Path, help="drivetrain MJCF file")
    _add_set(check, "default-scenario (joint, tool)")
    check.add_argument("--no-bound", action="store_true",
                       help="skip the physical bound (a linear program, about 10-30 s)")
    check.set_defaults(handler=_command("studies.check", "cmd_check"))


def _add_bound(commands: argparse._SubParsersAction) -> None:
    bound = _subparser(commands, "bound", "the physical bound on the torque error (an LP)",
                       "The smallest max |T_m - T_ideal| any controller could reach with this "
                       "motor and drivetrain at its voltage limit, as linear programs over the "
                       "held voltages (studies/bound.py): knowing the tool's motion; not knowing "
                       "whether the snug kink comes; and learning of each jump of the tool's "
                       "acceleration only through the noisy sensors (told apart at 3 sigma, "
                       "--detection-sigma). "
                       "Needs a linear drivetrain.")
    bound.add_argument("scenario", nargs="?", default=None,
                       help="scenario TOML or drivetrain MJCF (default: two_stage_hard)")
    bound.add_argument("--joint", default=None, choices=JOINTS, help="joint law")
    _add_set(bound)
    bound.add_argument("--lead-ms", type=float, default=20.0,
                       help="the window starts this long before snug, ms")
    bound.add_argument("--detection-sigma", type=float, default=3.0,
                       help="the unknown-tool figure tells a jump from its absence at this "
                            "distance, standard deviations of the sensor noise (a controller "
                            "that must be sure of each jump needs 4-6)")
    bound.add_argument("--detect-then-act", action="store_true",
                       help="also the figures of a controller that changes what it does only "
                            "once it is sure of a jump, its sign known and not (slower: "
                            "minutes on a fast profile)")
    bound.add_argument("--out", type=Path, default=None, help="write the bound as JSON here")
    bound.set_defaults(handler=_command("studies.bound", "cmd_bound"))


def _add_fidelity(commands: argparse._SubParsersAction) -> None:
    fidelity = _subparser(commands, "fidelity", "the same tool on the real screw and on the bench",
                          "Run the scenario's dynamic tool ([tool] kind = \"nutrunner\") twice, "
                          "on the real screw (models/ideal_joint.xml) and on the bench "
                          "(drivetrain + controller), and report what the tool experienced in "
                          "each: result, shut-offs, peak and final torque, final angle, snug "
                          "found, the torque-angle curve differences and R2 of a dynamic tool. "
                          "Writes fidelity.json and fidelity.rrd (both runs overlaid).")
    fidelity.add_argument("scenario", nargs="?", default=None,
                          help="scenario TOML with [tool] kind = \"nutrunner\" (default: "
                               "models/scenarios/nutrunner_two_stage_hard.toml)")
    _add_set(fidelity)
    fidelity.add_argument("--out", type=Path, default=None,
                          help="folder for fidelity.json and fidelity.rrd (default: "
                               "runs/fidelity-<scenario>-<joint>-<controller>-<rate>-<time>)")
    fidelity.add_argument("--force", action="store_true",
                          help="replace a fidelity report already in --out")
    fidelity.add_argument("--no-rrd", action="store_true", help="do not write fidelity.rrd")
    fidelity.set_defaults(handler=_command("studies.fidelity", "cmd_fidelity"))


def _add_sweep(commands: argparse._SubParsersAction) -> None:
    sweep = _subparser(commands, "sweep", "many runs over a grid or a random sample of keys",
                       "Run a base scenario over a grid or a seeded random sample of scenario "
                       "keys (and motor.* parameters) given in a sweep file, on the exact "
                       "engine where the drivetrain is linear, in a pool of worker processes "
                       "or on a Dask cluster. Each finished run is appended at once to "
                       "OUT/results.jsonl; the same command again resumes, skipping finished "
                       "runs. See README: Campaigns.")
    sweep.add_argument("sweep", help="sweep file (TOML: [sweep], [fixed], [[axis]])")
    sweep.add_argument("--out", type=Path, default=None,
                       help="output folder (default: runs/sweep-<sweep file name>); given "
                            "again, finished runs are kept")
    _add_workers(sweep, scheduler=True)
    sweep.add_argument("--force", action="store_true",
                       help="discard the results of a different sweep found in --out")
    sweep.set_defaults(handler=_command("studies.sweep", "cmd_sweep"))


def _add_size(commands: argparse._SubParsersAction) -> None:
    size = _subparser(commands, "size", "a motor sizing map: where R1 holds with margin",
                      "Sweep motor parameters (motor.rotor_inertia_kgm2, motor.inductance_H, "
                      "motor.torque_constant_Nm_per_A, motor.voltage_limit_V) and the control "
                      "rate for a joint, design the controller at each point and run it, and "
                      "report where R1 holds with margin, with the physical bound beside the "
                      "achieved error: a table, size.csv and a heat map size.png. Resumable "
                      "like sweep. See README: Campaigns.")
    size.add_argument("size", help="size file (TOML: [size], [fixed], [[axis]])")
    size.add_argument("--out", type=Path, default=None,
                      help="output folder (default: runs/size-<size file name>)")
    _add_workers(size, scheduler=True)
    size.add_argument("--force", action="store_true",
                      help="discard the results of a different sizing found in --out")
    size.set_defaults(handler=_command("studies.size", "cmd_size"))


def _add_design(commands: argparse._SubParsersAction) -> None:
    design = _subparser(commands, "design", "design lqg (or preview) for a drivetrain, joint "
                        "and timing",
                        "Choose lqg's LQ weights, estimator tool model and kink smoothing (and "
                        "preview's horizon) by minimising the worst max torque error (R0 and R1, "
                        "or R1 alone: --objective) over noise seeds, the +-10 % model-error "
                        "corners and three tool profiles, on the exact engine where the "
                        "drivetrain is linear (studies/design.py); check the winner on MuJoCo "
                        "and print the physical bound beside it.")
    design.add_argument("drivetrain", help="drivetrain MJCF (.xml), or a scenario (.toml) whose "
                        "[controller.<name>] section is the start")
    design.add_argument("--controller", default="lqg", choices=("lqg", "preview"),
                        help="the controller designed (default lqg)")
    design.add_argument("--joint", default=None, choices=JOINTS, help="joint law")
    design.add_argument("--rate", default=None,
                        help="control rate, Hz (default: the scenario's, 20000); a list "
                             "(20k,10k) designs one controller for every rate and --delay "
                             "listed, the first the written scenario's")
    design.add_argument("--delay", default=None,
                        help="computation delay, samples: 0 or 1 (default: the scenario's, "
                             "1); a list (1,0) as for --rate")
    _add_set(design)
    design.add_argument("--evaluations", type=int, default=60,
                        help="how many designs the search may try")
    design.add_argument("--seeds", type=int, default=2, help="noise seeds per tool profile")
    design.add_argument("--profiles", default="scenario,fast,accelerating",
                        help="tool profiles designed for: scenario (its own), fast (1000/400 "
                             "rpm), accelerating (snug after 250 -> 400 rpm)")
    design.add_argument("--corners", type=int, default=16,
                        help="how many of the worst model-error corners the search keeps")
    design.add_argument("--objective", default="both", choices=("both", "r1"),
                        help="what a case scores: both, its largest error before and after "
                             "snug (R0 and R1); r1, after snug only (the study's requirement)")
    design.add_argument("--statistic", default="worst", choices=("worst", "tail"),
                        help="a design's figure over its cases: worst, the worst case's score; "
                             "tail, the mean of the worst tenth (fits the searched seeds' noise "
                             "less)")
    design.add_argument("--max-saturation", type=float, default=1.0,
                        help="the largest share of a run's samples whose voltage may be at the "
                             "limit: a design above it in a case scores that case as failed "
                             "(1: no limit)")
    design.add_argument("--check-seeds", type=int, default=10,
                        help="check the start and the winner on this many noise seeds the "
                             "search never saw, per profile (0: no check)")
    design.add_argument("--no-bound", action="store_true",
                        help="do not compute the physical bound (its linear programs take "
                             "5-30 s)")
    design.add_argument("--out", type=Path, default=None,
                        help="output folder (default: runs/design-<label>/); must be new or "
                             "empty")
    design.set_defaults(handler=_command("studies.design", "cmd_design"))


def _add_capability(commands: argparse._SubParsersAction) -> None:
    capability = _subparser(
        commands, "capability", "ISO 5393-style capability: N tightenings, hard and soft joint",
        "Run N tightenings of the scenario's tool (run by a program) with seeded run-to-run "
        "scatter (transducer error, shut-off latency, speed: the scenario's [capability] "
        "section) on the ISO 5393 hard and soft joints, on the bench and, for a dynamic tool, "
        "on the real screw; report mean, standard deviation, Cm and Cmk of the peak output "
        "torque against the tolerance, the hard/soft mean shift, and how much the bench moves "
        "each figure. Writes capability.json, capability.csv, capability.txt, capability.png; "
        "resumable like sweep. See README: Capability.")
    capability.add_argument("scenario", nargs="?", default=None,
                            help="scenario TOML with a program tool (default: models/scenarios/"
                                 "nutrunner_two_stage_hard.toml)")
    _add_set(capability)
    capability.add_argument("--runs", type=int, default=25,
                            help="tightenings per joint and place")
    capability.add_argument("--tolerance-pct", type=float, default=10.0,
                            help="tolerance: LSL/USL = final target -/+ this %%")
    capability.add_argument("--lsl", type=float, default=None, help="lower limit (Nm)")
    capability.add_argument("--usl", type=float, default=None, help="upper limit (Nm)")
    capability.add_argument("--seed", type=int, default=None,
                            help="campaign seed (default: the scenario's [run] seed)")
    _add_workers(capability)
    capability.add_argument("--out", type=Path, default=None,
                            help="output folder (default: runs/capability-<scenario name>); "
                                 "given again, finished tightenings are kept")
    capability.add_argument("--force", action="store_true",
                            help="discard another campaign's tightenings found in --out")
    capability.set_defaults(handler=_command("studies.capability", "cmd_capability"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jointsim", formatter_class=_HelpFormatter, epilog=EXIT_STATUS_HELP,
        description="Simulate an electric-motor joint simulator: a servo motor behind a "
                    "torsion spring that makes a tightening tool feel a screw joint.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_run(commands)
    _add_viewing(commands)
    _add_evaluation(commands)
    _add_check(commands)
    _add_bound(commands)
    _add_fidelity(commands)
    _add_sweep(commands)
    _add_size(commands)
    _add_design(commands)
    _add_capability(commands)
    return parser


# --------------------------------------------------------------------------- jointsim run


def _verdict(ok: bool) -> str:
    return "pass" if ok else "FAIL"


def _peak_at(metrics: dict, side: str) -> str:
    """Where the worst error of one side of snug is, in s and in ms from snug ('' if none)."""
    from jointsim.results.metrics import worst_error_from_snug_ms

    ms = worst_error_from_snug_ms(metrics, side)
    if not math.isfinite(ms):
        return ""
    return f"  at {metrics[f'max_torque_error_{side}_snug_at_s']:.4f} s ({ms:+.2f} ms from snug)"


def summary(result: RunResult) -> str:
    """The short terminal summary of a run; an unfinished run's verdicts are 'not evaluated'."""
    from jointsim.io.scenario import joint_label, run_label
    from jointsim.results.metrics import R0_FRACTION, R1_FRACTION, R2_LIMIT_DEG

    s, m = result.scenario, result.metrics
    final = s.joint.final_target_Nm
    done = m["status"] == "completed"
    unfinished = f"not evaluated ({m['status']} at t = {m['sim_time_s']:.4f} s)"
    r0 = f"R0 {_verdict(m['R0_pass'])} (limit {R0_FRACTION * final:.2f} Nm)" if done else \
        f"R0 {unfinished}"
    r1 = f"R1 {_verdict(m['R1_pass'])} (limit {R1_FRACTION * final:.2f} Nm)" if done else \
        f"R1 {unfinished}"
    r2 = f"R2 {_verdict(m['R2_pass'])} (limit {R2_LIMIT_DEG:g} deg)" if done else \
        f"R2 {unfinished}"
    lines = [
        f"jointsim run: {run_label(s)}  (scenario {s.name}, drivetrain {s.drivetrain.name}, "
        f"joint {joint_label(s.joint)}, controller {s.controller}, "
        f"{s.run.control_rate_Hz / 1e3:g} kHz, delay {s.run.delay_samples} sample)",
        *_tool_lines(m),
        f"  max |T_m - T_ideal| before snug {m['max_torque_error_before_snug_Nm']:8.3f} Nm "
        f"({100 * m['max_torque_error_before_snug_Nm'] / final:.2f} % of T_final)   {r0}"
        f"{_peak_at(m, 'before')}",
        f"  max |T_m - T_ideal| after snug  {m['max_torque_error_after_snug_Nm']:8.3f} Nm "
        f"({m['max_torque_error_pct']:.2f} % of T_final)   {r1}{_peak_at(m, 'after')}",
        f"  rms error after snug            {m['rms_torque_error_after_snug_Nm']:8.3f} Nm",
        f"  standstill angle error          {m['standstill_max_angle_error_deg']:8.3f} deg"
        f"                    {r2}",
        f"  peak voltage {m['peak_voltage_V']:.1f} V (saturated "
        f"{100 * m['voltage_saturation_fraction']:.1f} % of samples), peak current "
        f"{m['peak_current_A']:.1f} A, peak tool torque {m['peak_tool_torque_Nm']:.2f} Nm",
        f"  simulated {m['sim_time_s']:.3f} s in {m['wall_time_s']:.2f} s wall "
        f"({m['real_time_factor']:.2f} x real time)",
    ]
    if "identification" in m:
        lines.append(_identification_line(m))
    if not done:
        lines.insert(1, f"  RUN {m['status'].upper()}: {m['message']}")
    return "\n".join(lines)


def _identification_line(m: dict) -> str:
    """What the controller's motor fit found and whether it redesigned on it."""
    line = f"  motor fit at {m['identified_at_s'] * 1e3:g} ms: {m['identification']}"
    shown = [f"{label} {m[key] * scale:.4g} {unit}" for key, label, scale, unit in (
        ("identified_rotor_inertia_kgm2", "J_m", 1.0, "kg m^2"),
        ("identified_torque_constant_Nm_per_A", "k_m", 1.0, "Nm/A"),
        ("identified_resistance_ohm", "R", 1.0, "ohm"),
        ("identified_inductance_H", "L", 1e3, "mH")) if key in m]
    return line + (f" ({', '.join(shown)})" if shown else "")


def _tool_lines(m: dict) -> list[str]:
    """The tool's part of the summary: the profile's solved plateaus, or what the program
    did (result, snug found, each step's shut-off, peak and final torque, final angle), for a
    program tool or a nutrunner run by a program."""
    if m.get("tool_kind") not in ("program", "nutrunner"):
        return [f"  profile: rundown {m['profile_rundown_s'] * 1e3:.2f} ms, first stage "
                f"{m['profile_first_stage_s'] * 1e3:.2f} ms, second stage "
                f"{m['profile_second_stage_s'] * 1e3:.2f} ms"]
    reason = f" ({m['program_reason']})" if m["program_reason"] else ""
    found = f"snug found at {m['snug_angle_found_deg']:.2f} deg" if m["snug_found"] else \
        "snug not found" if m["snug_detection"] else "no snug detection"
    snug = f"{found} (the joint's {m['law_snug_angle_deg']:.2f} deg)"
    lines = [f"  program {m['program']}: {m['program_result']}{reason}, {snug}"]
    for key in [k for k in m if k.endswith("_shutoff_s")]:
        step = key.removesuffix("_shutoff_s")
        when = m[key]
        lines.append(f"    {step:28s} " + ("not reached" if when is None or when != when else
                     f"shut off at {when:.4f} s, {m[step + '_shutoff_angle_deg']:.2f} deg, "
                     f"reading {m[step + '_shutoff_torque_Nm']:.2f} Nm"))
    lines.append(f"  tool: peak torque {m['peak_felt_torque_Nm']:.2f} Nm (its transducer's "
                 f"peak reading {m['peak_torque_reading_Nm']:.2f} Nm), final torque "
                 f"{m['final_torque_Nm']:.2f} Nm (the screw law there: "
                 f"{m['final_law_torque_Nm']:.2f} Nm), final angle {m['final_angle_deg']:.2f} "
                 f"deg" + (f" ({m['final_angle_from_snug_deg']:.2f} deg from snug)"
                           if m["snug_found"] else ""))
    return lines


def run_exit_status(metrics: dict) -> int:
    """0 completed with R0, R1 and R2 met, 3 completed with one failed, 1 not completed."""
    if metrics["status"] != "completed":
        return EXIT_FAILED
    met = all(metrics[f"R{n}_pass"] for n in (0, 1, 2))
    return EXIT_OK if met else EXIT_REQUIREMENT_FAILED


def cmd_run(args: argparse.Namespace) -> int:
    from jointsim.io.runs import (
        check_run_folder,
        clear_run_folder,
        default_out_dir,
        run_bench,
        write_run,
    )
    from jointsim.io.scenario import build_bench, load_scenario, run_label, shortcut_overrides

    shortcuts = shortcut_overrides(joint=args.joint, controller=args.controller, seed=args.seed)
    scenario = load_scenario(args.scenario, shortcuts + args.overrides)
    if args.force and args.out is None:
        raise JointsimError("--force goes with --out (a default run folder is always new)")
    out = args.out or default_out_dir(scenario)
    check_run_folder(out, args.force)
    live = None
    if args.spawn or args.serve or args.connect:
        from jointsim.io import viewer  # rerun is imported only for live viewing

        live = viewer.live_session(args, run_label(scenario), out)
        live.check()  # a missing viewer or display, a busy port: refused before simulating
    bench = build_bench(scenario)
    if args.force:
        clear_run_folder(out)
    with live or contextlib.nullcontext():
        listener = live.stream(scenario.joint.final_target_Nm)(bench) if live else None
        result = run_bench(scenario, bench, listener)
        paths = write_run(result, out, rrd=not args.no_rrd and live is None)
        if live:
            paths += live.finish(result.trace)
        print(summary(result))
        print(f"  wrote {', '.join(str(p) for p in paths)}", flush=True)
        if live:
            live.wait_while_serving()
    return run_exit_status(result.metrics)


# --------------------------------------------------------------------------- entry point


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    previous = signal.signal(signal.SIGTERM, _interrupt)  # a kill ends like Ctrl-C
    one_blas_thread(os.environ)  # before numpy loads
    try:
        args = build_parser().parse_args(argv)
        return args.handler(args)
    except JointsimError as exc:
        print(f"jointsim: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print("jointsim: interrupted", file=sys.stderr)
        return EXIT_FAILED
    except BrokenPipeError:  # the reader went away (`jointsim ... | head`): nothing to report
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - no flush error at exit
        return EXIT_OK
    except OSError as exc:  # e.g. a disk full while writing: one line, not a traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"jointsim: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
