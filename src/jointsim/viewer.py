"""Viewing recordings: the rerun viewer on the loopback address, live streaming of a run, and
the `jointsim view` / `jointsim compare` commands. What is logged lives in recording.py."""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rerun as rr

from .recording import (
    RRD_NAME,
    RecordingError,
    RunRecorder,
    compare_runs,
    new_stream,
    rrd_of,
    run_blueprint,
)
from .simulation import Bench
from .trace import Trace

LOOPBACK = "127.0.0.1"
VIEWER_PORT = 9876
WEB_VIEWER_PORT = 9090


def rerun_command() -> list[str]:
    """The rerun viewer binary shipped with rerun-sdk (package rerun_cli). Called directly, not
    through the `rerun` script, which runs the binary as a child: terminating the script would
    leave the viewer running."""
    try:
        import rerun_cli
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None and rerun_cli.__file__:
        binary = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if binary.is_file():
            return [str(binary)]
    exe = shutil.which("rerun")
    if exe is None:
        raise RecordingError("the rerun viewer is not installed (it ships with rerun-sdk)")
    return [exe]


def viewer_command(target: str | None = None, serve: bool = False, port: int = VIEWER_PORT,
                   web_port: int = WEB_VIEWER_PORT) -> list[str]:
    """The rerun CLI command for a native viewer (or a web viewer if `serve`) that binds to the
    loopback address only (rerun's default bind is 0.0.0.0)."""
    cmd = rerun_command() + ([target] if target else [])
    cmd += ["--bind", LOOPBACK, "--port", str(port)]
    if serve:
        cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
    return cmd


def grpc_url(address: str) -> str:
    """A viewer address: a port, HOST:PORT or a rerun+http(s):// / rerun:// URL."""
    address = address.strip()
    if address.isdigit():
        return f"rerun+http://{LOOPBACK}:{address}/proxy"
    if re.fullmatch(r"[\w.\-]+:\d+", address):
        return f"rerun+http://{address}/proxy"
    if re.match(r"rerun(\+https?)?://", address):
        return address
    raise RecordingError(f"--connect {address!r}: expected a port, HOST:PORT or a "
                         f"rerun+http://HOST:PORT/proxy URL")


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((LOOPBACK, port)) == 0


def _wait_for_port(port: int, process: subprocess.Popen, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not _port_open(port):
        if process.poll() is not None or time.monotonic() > deadline:
            raise RecordingError(f"the rerun viewer did not start on {LOOPBACK}:{port} "
                                 f"(command: {' '.join(process.args)})")
        time.sleep(0.1)


def start_viewer(serve: bool, port: int = VIEWER_PORT, web_port: int = WEB_VIEWER_PORT,
                 target: str | None = None, detach: bool = False) -> subprocess.Popen | None:
    """Start a rerun viewer on the loopback address and wait until it listens; None if one is
    already listening on `port` (then it is reused, as rerun's own spawn does)."""
    if target is None and _port_open(port):
        return None
    cmd = viewer_command(target, serve, port, web_port)
    try:
        process = subprocess.Popen(cmd, start_new_session=detach, stdin=subprocess.DEVNULL)
    except OSError as exc:
        raise RecordingError(f"cannot start the rerun viewer ({' '.join(cmd)}): {exc}") from None
    if target is None:
        _wait_for_port(port, process)
    return process


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


class LiveSession:
    """Streams a run to a viewer while it runs (and to run.rrd at the same time).

    `spawn`: a native viewer on the loopback address; `serve`: a web viewer on the loopback
    address (kept until Ctrl-C after the run); `connect`: a viewer already running there."""

    def __init__(self, name: str, rrd_path: Path | None, spawn: bool = False,
                 serve: bool = False, connect: str | None = None):
        self.name, self.rrd_path = name, rrd_path
        self.spawn, self.serve, self.connect = spawn, serve, connect
        self.process: subprocess.Popen | None = None
        self.recorder: RunRecorder | None = None
        self.rec: rr.RecordingStream | None = None

    def __enter__(self) -> LiveSession:
        if self.connect:
            url = grpc_url(self.connect)
        else:
            self.process = start_viewer(self.serve, detach=self.spawn)
            url = f"rerun+http://{LOOPBACK}:{VIEWER_PORT}/proxy"
        sinks: list[Any] = [rr.GrpcSink(url)]
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.rrd_path)))
        self.rec = new_stream(self.name)
        self.rec.set_sinks(*sinks, default_blueprint=run_blueprint())
        return self

    def stream(self, final_target_Nm: float) -> Callable[[Bench], RunRecorder]:
        """What `run_scenario` calls with the built bench to get the live listener."""
        def listener_for(bench: Bench) -> RunRecorder:
            if self.rec is None:
                raise RecordingError("the live session is not open")
            self.rec.send_blueprint(run_blueprint(bench.drivetrain.model))
            self.recorder = RunRecorder(self.rec, bench, final_target_Nm)
            return self.recorder
        return listener_for

    def finish(self, trace: Trace) -> list[Path]:
        """Log the events, flush to the viewer and the file; returns the file written."""
        if self.recorder is not None:
            self.recorder.finish(trace)
        if self.rec is not None:
            self.rec.flush(timeout_sec=30.0)
        return [self.rrd_path] if self.rrd_path is not None else []

    def web_address(self) -> str:
        return (f"http://{LOOPBACK}:{WEB_VIEWER_PORT}/?url=rerun%2Bhttp%3A%2F%2F{LOOPBACK}"
                f"%3A{VIEWER_PORT}%2Fproxy")

    def wait_while_serving(self) -> None:
        """With --serve, keep the web viewer up until Ctrl-C."""
        if not (self.serve and self.process is not None):
            return
        print(f"  web viewer: {self.web_address()}  (Ctrl-C to stop)", flush=True)
        previous = signal.signal(signal.SIGTERM, _interrupt)  # a kill stops the server too
        try:
            with contextlib.suppress(KeyboardInterrupt):
                self.process.wait()
        finally:
            signal.signal(signal.SIGTERM, previous)

    def __exit__(self, *exc: object) -> None:
        if self.rec is not None:
            self.rec.disconnect()
        if self.serve and self.process is not None and self.process.poll() is None:
            self.process.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=5)


def add_run_arguments(run: argparse.ArgumentParser) -> None:
    """The recording flags of `jointsim run`."""
    run.add_argument("--no-rrd", action="store_true", help="do not write run.rrd")
    live = run.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true",
                      help="open the rerun viewer and stream to it while the run goes on")
    live.add_argument("--serve", action="store_true",
                      help=f"serve the rerun web viewer on {LOOPBACK} and stream to it")
    live.add_argument("--connect", metavar="ADDR", default=None,
                      help="stream to a running viewer: PORT, HOST:PORT or rerun+http:// URL")


def live_session(args: argparse.Namespace, name: str, out_dir: Path) -> LiveSession | None:
    """The live session the `run` flags ask for, or None."""
    if not (args.spawn or args.serve or args.connect):
        return None
    rrd = None if args.no_rrd else out_dir / RRD_NAME
    return LiveSession(name, rrd, spawn=args.spawn, serve=args.serve, connect=args.connect)


# --------------------------------------------------------------------------- commands

def cmd_view(args: argparse.Namespace) -> int:
    rrd = rrd_of(Path(args.path))
    cmd = viewer_command(str(rrd), serve=args.serve, port=args.port)
    if args.serve:
        print(f"jointsim view: web viewer on http://{LOOPBACK}:{WEB_VIEWER_PORT} "
              f"(Ctrl-C to stop)", flush=True)
    try:
        return subprocess.call(cmd)
    except OSError as exc:
        raise RecordingError(f"cannot start the rerun viewer ({' '.join(cmd)}): {exc}") from None


def cmd_compare(args: argparse.Namespace) -> int:
    labels = compare_runs([Path(p) for p in args.runs], args.out)
    print(f"jointsim compare: wrote {args.out} with runs {', '.join(labels)}")
    return 0


def add_command(commands: Any) -> None:
    """`jointsim view PATH` and `jointsim compare RUN... --out FILE.rrd`."""
    view = commands.add_parser("view", help="open a run folder or .rrd in the rerun viewer")
    view.add_argument("path", help="run folder (with run.rrd) or .rrd file")
    view.add_argument("--serve", action="store_true",
                      help=f"serve the web viewer on {LOOPBACK} instead of opening a window")
    view.add_argument("--port", type=int, default=VIEWER_PORT, help="viewer port (loopback)")
    view.set_defaults(handler=cmd_view)
    compare = commands.add_parser(
        "compare", help="put several runs into one recording, each under its own prefix")
    compare.add_argument("runs", nargs="+", help="run folders (with run.rrd) or .rrd files")
    compare.add_argument("--out", type=Path, required=True, help="the comparison .rrd to write")
    compare.set_defaults(handler=cmd_compare)
