"""Rerun recordings of runs: time series, events, a torque-over-angle chart and a 3D drivetrain.

Everything that touches rerun lives here; the physics never imports it. A `RunRecorder` is a
simulation listener: it receives the trace in chunks (live, while the run goes on, or the whole
trace at once afterwards) and logs each chunk with batched `send_columns` calls on an explicit
`RecordingStream`, on the `sim_time` timeline (seconds).

What is logged at which rate:
- time series at the control rate, one row per control sample: exactly the rows of trace.csv
  (true states at the control instants, reference, torque error), plus the sensor readings, the
  voltage command and every controller telemetry key. The physics-step trace (5 steps per sample
  by default) is not logged: the metrics are computed from it, and the R1 violation events below
  carry the peak error found on it.
- the 3D drivetrain and the torque-over-angle curve at FRAME_PERIOD_S (1 kHz), enough for
  playback; a viewer shows at most a few hundred frames per second.
- events once: profile segment ends (snug, targets, stops), voltage saturation and R1 violation
  intervals (from the signals, at the end of the run).

The entity layout is described in README.md, section "Recordings (rerun)".
"""

from __future__ import annotations

import math
import re
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from .errors import JointsimError
from .metrics import R1_FRACTION, r1_window
from .screw import JointLaw
from .simulation import Bench
from .tool import SpeedProfile
from .trace import Trace

APP_ID = "jointsim"
TIMELINE = "sim_time"
RRD_NAME = "run.rrd"
FRAME_PERIOD_S = 1e-3
"""Period of the 3D frames and of the torque-over-angle curve pieces (s)."""
TWIST_GAIN = 10.0
"""The spring fibres in the 3D view show the twist magnified this many times."""
MERGE_GAP_S = 1e-3
"""Saturation or R1 violation intervals closer than this (s) are reported as one event."""


class RecordingError(JointsimError):
    """A recording cannot be written, read or shown (missing file, viewer unavailable)."""


# --------------------------------------------------------------------------- time series

@dataclass(frozen=True)
class Series:
    """One time series: entity path (below the run prefix), source column, legend, colour."""

    path: str
    column: str
    name: str
    color: tuple[int, int, int]


TABLE_SERIES = (
    Series("torque/spring", "spring_torque_Nm", "spring torque T_m [Nm]", (31, 119, 180)),
    Series("torque/ideal", "ideal_torque_Nm", "ideal torque T_ideal [Nm]", (255, 127, 14)),
    Series("torque/error", "torque_error_Nm", "error T_m - T_ideal [Nm]", (214, 39, 40)),
    Series("angle/tool", "tool_angle_rad", "tool angle [rad]", (44, 160, 44)),
    Series("angle/motor", "motor_angle_rad", "motor angle [rad]", (31, 119, 180)),
    Series("angle/reference", "reference_motor_angle_rad", "reference motor angle [rad]",
           (148, 103, 189)),
    Series("speed/tool", "tool_speed_rad_s", "tool speed [rad/s]", (44, 160, 44)),
    Series("speed/motor", "motor_speed_rad_s", "motor speed [rad/s]", (31, 119, 180)),
    Series("electrical/current", "current_A", "armature current [A]", (23, 190, 207)),
    Series("electrical/voltage", "voltage_V", "applied voltage [V]", (188, 189, 34)),
)
"""The trace.csv columns (control instants), from `Trace.control_table()`."""

CONTROL_SERIES = (
    Series("electrical/voltage_command", "voltage_command_V", "voltage command [V]",
           (140, 86, 75)),
    Series("sensors/current", "measured_current_A", "measured current [A]", (23, 190, 207)),
    Series("sensors/motor_angle", "measured_motor_angle_rad", "measured motor angle [rad]",
           (31, 119, 180)),
    Series("sensors/motor_speed", "measured_motor_speed_rad_s", "measured motor speed [rad/s]",
           (31, 119, 180)),
    Series("sensors/spring_torque", "measured_spring_torque_Nm", "measured spring torque [Nm]",
           (31, 119, 180)),
)
"""Control-sample signals from `Trace.control`; every other key there is controller telemetry."""

NOT_TELEMETRY = {"time_s"} | {s.column for s in CONTROL_SERIES}
LIMIT_COLOR = (127, 127, 127)


def telemetry_keys(control: dict[str, np.ndarray]) -> list[str]:
    """The controller's telemetry keys in a control table (whatever the controller defines)."""
    return [key for key in control if key not in NOT_TELEMETRY]


def _time_column(times_s: np.ndarray) -> rr.TimeColumn:
    """sim_time in whole nanoseconds, rounded (rerun would truncate the accumulated float time,
    putting t = 0.00415 s at 4149999 ns)."""
    nanoseconds = np.rint(np.asarray(times_s, dtype=float) * 1e9).astype(np.int64)
    return rr.TimeColumn(TIMELINE, duration=nanoseconds.astype("timedelta64[ns]"))


def _send_scalars(rec: rr.RecordingStream, path: str, times_s: np.ndarray,
                  values: np.ndarray) -> None:
    if len(times_s):
        rec.send_columns(path, indexes=[_time_column(times_s)],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


# --------------------------------------------------------------------------- events

@dataclass(frozen=True)
class Event:
    """A marker on the timeline: time (s), level (INFO / WARN / ERROR) and text."""

    time_s: float
    level: str
    text: str


PROFILE_EVENTS = {
    "ramp up": "rundown speed reached",
    "rundown": "slow-down before snug starts",
    "snug slowdown": "snug: the joint starts tightening",
    "first stage": "first target reached, first stop starts",
    "first stop": "first stop: tool at standstill",
    "pause": "second stage ramp starts",
    "second ramp": "second speed reached",
    "second stage": "final target reached, final stop starts",
    "final stop": "final stop: tool at standstill",
    "final hold": "end of the tool profile",
}
"""Text of the event at the end of each profile segment (keyed by segment name)."""


def intervals(mask: np.ndarray, times_s: np.ndarray, merge_gap_s: float = MERGE_GAP_S
              ) -> list[tuple[int, int]]:
    """[first, last] index pairs of the runs of True in `mask`; runs separated by less than
    `merge_gap_s` are merged (so a chattering signal gives one interval, not hundreds)."""
    padded = np.concatenate(([False], np.asarray(mask, dtype=bool), [False]))
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    runs = [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    merged: list[tuple[int, int]] = []
    for first, last in runs:
        if merged and times_s[first] - times_s[merged[-1][1]] < merge_gap_s:
            merged[-1] = (merged[-1][0], last)
        else:
            merged.append((first, last))
    return merged


def profile_events(events: dict[str, float], t_end_s: float) -> list[Event]:
    """The profile segment ends that the run reached."""
    return [Event(t, "INFO", PROFILE_EVENTS.get(name, f"end of segment '{name}'"))
            for name, t in events.items() if t <= t_end_s + 1e-12]


def saturation_events(trace: Trace, voltage_limit_V: float) -> list[Event]:
    """Intervals where the controller commands at least the voltage limit (as in the metrics)."""
    t, command = trace.control["time_s"], trace.control["voltage_command_V"]
    result = []
    for first, last in intervals(np.abs(command) >= voltage_limit_V, t):
        sign = "+" if command[first] > 0 else "-"
        result.append(Event(float(t[first]), "WARN",
                            f"voltage saturation at {sign}{voltage_limit_V:g} V for "
                            f"{(t[last] - t[first]) * 1e3:.2f} ms"))
    return result


def r1_events(trace: Trace, profile: SpeedProfile, final_target_Nm: float) -> list[Event]:
    """Intervals of physics steps where R1 is violated: |T_m - T_ideal| > 1 % of T_final after
    snug while the tool turns. Each event names the peak error in its interval."""
    t, error = trace.fine["time_s"], trace.torque_error_Nm
    limit = R1_FRACTION * final_target_Nm
    result = []
    for first, last in intervals(r1_window(trace, profile) & (np.abs(error) > limit), t):
        peak = first + int(np.argmax(np.abs(error[first:last + 1])))
        result.append(Event(float(t[first]), "ERROR",
                            f"R1 violated for {(t[last] - t[first]) * 1e3:.2f} ms: "
                            f"|T_m - T_ideal| up to {abs(error[peak]):.3f} Nm at "
                            f"t = {t[peak]:.5f} s (limit {limit:.2f} Nm)"))
    return result


def run_events(trace: Trace, profile: SpeedProfile, final_target_Nm: float,
               voltage_limit_V: float) -> list[Event]:
    """Every event of a run, in time order."""
    t = trace.fine["time_s"]
    t_end = float(t[-1]) if len(t) else 0.0
    found = profile_events(trace.events, t_end)
    found += saturation_events(trace, voltage_limit_V)
    found += r1_events(trace, profile, final_target_Nm)
    if trace.status != "completed":
        found.append(Event(t_end, "ERROR", f"run {trace.status}: {trace.message}"))
    return sorted(found, key=lambda e: e.time_s)


# --------------------------------------------------------------------------- torque over angle

CHART_W, CHART_H = 160.0, 100.0
"""Size of the torque-over-angle chart in 2D view units (the axes are drawn by us)."""
CURVE_COLORS = {"ideal": (255, 127, 14), "spring": (31, 119, 180)}


def _nice_step(span: float, ticks: int = 6) -> float:
    raw = span / ticks
    power = 10.0 ** math.floor(math.log10(raw))
    return next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw)


class TorqueAngleChart:
    """Torque (Nm) over tool angle after snug (deg), drawn as 2D line strips with our own axes.

    The 2D view of rerun has image coordinates (y down, equal scales), so data are mapped into
    a CHART_W x CHART_H frame; the tick labels give the real values."""

    def __init__(self, law: JointLaw, profile: SpeedProfile, final_target_Nm: float):
        self.snug_rad = law.snug_angle_rad
        max_angle_deg = math.degrees(profile.segments[-1].end_angle_rad - self.snug_rad)
        span = max(max_angle_deg, 1.0)
        self.x0, self.x1 = -0.25 * span, 1.05 * span
        peak = float(np.max(law.torque(np.array([profile.segments[-1].end_angle_rad]))))
        self.y1 = 1.15 * max(final_target_Nm, peak)

    def to_chart(self, tool_angle_rad: np.ndarray, torque_Nm: np.ndarray) -> np.ndarray:
        x = (np.degrees(tool_angle_rad - self.snug_rad) - self.x0) / (self.x1 - self.x0)
        y = np.asarray(torque_Nm) / self.y1
        return np.column_stack([x * CHART_W, (1.0 - y) * CHART_H])

    def inside(self, tool_angle_rad: np.ndarray) -> np.ndarray:
        return np.degrees(tool_angle_rad - self.snug_rad) >= self.x0

    def log_axes(self, rec: rr.RecordingStream, root: str) -> None:
        """Frame, grid lines, tick labels and axis titles (static)."""
        x_step, y_step = _nice_step(self.x1 - self.x0), _nice_step(self.y1)
        x_ticks = np.arange(math.ceil(self.x0 / x_step), math.floor(self.x1 / x_step) + 1) * x_step
        y_ticks = np.arange(0.0, self.y1 + 1e-9, y_step)
        frame = [[0, 0], [CHART_W, 0], [CHART_W, CHART_H], [0, CHART_H], [0, 0]]
        grid = [self._vertical(x) for x in x_ticks] + [self._horizontal(y) for y in y_ticks]
        rec.log(f"{root}/frame", rr.LineStrips2D([frame], colors=[(200, 200, 200)], radii=0.25),
                static=True)
        rec.log(f"{root}/grid", rr.LineStrips2D(grid, colors=[(90, 90, 90)], radii=0.08),
                static=True)
        positions = [self._vertical(x)[0] + [0.0, 4.0] for x in x_ticks]
        positions += [self._horizontal(y)[0] - [8.0, 0.0] for y in y_ticks]
        labels = [f"{x:g}" for x in x_ticks] + [f"{y:g}" for y in y_ticks]
        positions += [[CHART_W / 2, CHART_H + 10.0], [-8.0, -6.0]]
        labels += ["tool angle after snug [deg]", "torque [Nm]"]
        rec.log(f"{root}/labels", rr.Points2D(positions, labels=labels, radii=0.01,
                                              colors=[(220, 220, 220)], show_labels=True),
                static=True)

    def _vertical(self, x_deg: float) -> np.ndarray:
        u = (x_deg - self.x0) / (self.x1 - self.x0) * CHART_W
        return np.array([[u, CHART_H], [u, 0.0]])

    def _horizontal(self, torque_Nm: float) -> np.ndarray:
        v = (1.0 - torque_Nm / self.y1) * CHART_H
        return np.array([[0.0, v], [CHART_W, v]])


# --------------------------------------------------------------------------- 3D drivetrain

def _entity_name(name: str, fallback: str) -> str:
    return rr.escape_entity_path_part(name) if name else fallback


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo quaternions are (w, x, y, z); rerun wants (x, y, z, w)."""
    return np.asarray(wxyz)[..., [1, 2, 3, 0]]


def _geom_archetype(model: mujoco.MjModel, g: int) -> Any | None:
    """The rerun primitive of a geom in its own frame (MuJoCo sizes are half sizes)."""
    kind, size = mujoco.mjtGeom(int(model.geom_type[g])), model.geom_size[g]
    color = np.clip(model.geom_rgba[g] * 255, 0, 255).astype(np.uint8)
    if model.geom_matid[g] >= 0:
        color = np.clip(model.mat_rgba[model.geom_matid[g]] * 255, 0, 255).astype(np.uint8)
    g_t = mujoco.mjtGeom
    if kind == g_t.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color],
                              fill_mode="solid")
    if kind == g_t.mjGEOM_CAPSULE:
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]],
                             translations=[[0, 0, -size[1]]], colors=[color])
    if kind == g_t.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], colors=[color], fill_mode="solid")
    if kind in (g_t.mjGEOM_SPHERE, g_t.mjGEOM_ELLIPSOID):
        radii = [size[0]] * 3 if kind == g_t.mjGEOM_SPHERE else size
        return rr.Ellipsoids3D(half_sizes=[radii], colors=[color], fill_mode="solid")
    if kind == g_t.mjGEOM_PLANE:
        half = [size[0] or 1.0, size[1] or 1.0, 1e-4]
        return rr.Boxes3D(half_sizes=[half], colors=[color], fill_mode="solid")
    if kind == g_t.mjGEOM_MESH:
        mesh = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        return rr.Mesh3D(vertex_positions=model.mesh_vert[v0:v0 + nv],
                         triangle_indices=model.mesh_face[f0:f0 + nf], albedo_factor=color)
    return None  # height fields and SDFs are not drawn


def _axial_extent(model: mujoco.MjModel, data: mujoco.MjData, body: int,
                  direction: np.ndarray) -> tuple[float, float] | None:
    """(min, max) of a body's geoms projected on `direction` (world frame), from their AABBs."""
    lo, hi = math.inf, -math.inf
    for g in np.flatnonzero(model.geom_bodyid == body):
        rot = data.geom_xmat[g].reshape(3, 3)
        center = data.geom_xpos[g] + rot @ model.geom_aabb[g, :3]
        half = float(np.abs(rot.T @ direction) @ model.geom_aabb[g, 3:])
        along = float(center @ direction)
        lo, hi = min(lo, along - half), max(hi, along + half)
    return (lo, hi) if lo <= hi else None


def camera(model: mujoco.MjModel) -> rrb.EyeControls3D:
    """The MJCF's own free camera (<visual><global azimuth elevation>) around the model's
    centre, at 1.2 x its extent (MuJoCo's stat.center and stat.extent)."""
    azimuth = math.radians(model.vis.global_.azimuth)
    elevation = math.radians(model.vis.global_.elevation)
    forward = np.array([math.cos(elevation) * math.cos(azimuth),
                        math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    center = np.array(model.stat.center)
    return rrb.EyeControls3D(position=center - 1.2 * model.stat.extent * forward,
                             look_target=center, eye_up=[0.0, 0.0, 1.0])


class DrivetrainScene:
    """The drivetrain drawn from its own MJCF: every body with its geoms, turning over time, and
    the spring as fibres between the bodies of the spring tendon's first two joints, twisted by
    TWIST_GAIN x the spring twist and coloured by |T_m| / T_final (blue 0 -> red >= 1)."""

    FIBRES, POINTS = 8, 12

    def __init__(self, model: mujoco.MjModel, spring_tendon: int, spring_stiffness: float,
                 final_target_Nm: float):
        self.model = model
        self.data = mujoco.MjData(model)
        self.k_s, self.final = spring_stiffness, final_target_Nm
        self.bodies = list(range(1, model.nbody))
        self.body_paths = [f"bodies/{_entity_name(model.body(b).name, f'body_{b}')}"
                           for b in self.bodies]
        adr, num = model.tendon_adr[spring_tendon], model.tendon_num[spring_tendon]
        self.coef = np.zeros(model.nq)
        joints = []
        for w in range(adr, adr + num):
            joint = int(model.wrap_objid[w])
            self.coef[model.jnt_qposadr[joint]] += model.wrap_prm[w]
            joints.append(joint)
        self.joints = joints[:2] if len(joints) >= 2 else joints * 2
        self.sign = float(np.sign(model.wrap_prm[adr]) or 1.0)
        mujoco.mj_kinematics(model, self.data)
        self._fibre_geometry()

    def _fibre_geometry(self) -> None:
        """End points and radius of the spring fibres, from the pose at qpos = 0: they span the
        gap between the geoms of the two bodies (or the bodies' origins if the geoms overlap)."""
        m, d = self.model, self.data
        body_a, body_b = (int(m.jnt_bodyid[j]) for j in self.joints)
        self.body_a, self.body_b = body_a, body_b
        start, end = d.xpos[body_a].copy(), d.xpos[body_b].copy()
        if np.linalg.norm(end - start) < 1e-9:
            end = start + 0.05 * d.xaxis[self.joints[0]]
        direction = (end - start) / np.linalg.norm(end - start)
        ext_a, ext_b = (_axial_extent(m, d, b, direction) for b in (body_a, body_b))
        s0 = ext_a[1] if ext_a else float(start @ direction)
        s1 = ext_b[0] if ext_b else float(end @ direction)
        if s1 - s0 < 1e-3:
            s0, s1 = float(start @ direction), float(end @ direction)
        base = start - (start @ direction) * direction
        # Fibre ends in body frames, so they follow the bodies if these move (not only turn).
        self.ends_world = (base + s0 * direction, base + s1 * direction)
        self.direction = direction
        self.radius = max(0.2 * (s1 - s0), 2e-3)
        helper = np.array([1.0, 0, 0]) if abs(direction[0]) < 0.9 else np.array([0, 1.0, 0])
        self.u = np.cross(direction, helper)
        self.u /= np.linalg.norm(self.u)
        self.v = np.cross(direction, self.u)
        axis = d.xaxis[self.joints[0]]
        self.turn = 1.0 if axis @ direction >= 0 else -1.0

    def log_static(self, rec: rr.RecordingStream, root: str) -> None:
        m = self.model
        rec.log(root, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for g in range(m.ngeom):
            shape = _geom_archetype(m, g)
            if shape is None:
                continue
            body = int(m.geom_bodyid[g])
            parent = "world" if body == 0 else self.body_paths[self.bodies.index(body)]
            path = f"{root}/{parent}/{_entity_name(m.geom(g).name, f'geom_{g}')}"
            rec.log(path, rr.Transform3D(translation=m.geom_pos[g],
                                         quaternion=_xyzw(m.geom_quat[g])), static=True)
            rec.log(path, shape, static=True)

    def log_frames(self, rec: rr.RecordingStream, root: str, times_s: np.ndarray,
                   qpos: np.ndarray) -> None:
        """Body poses and spring fibres at the given instants (one row per instant)."""
        if not len(times_s):
            return
        m, d = self.model, self.data
        n = len(times_s)
        pos = np.zeros((len(self.bodies), n, 3))
        quat = np.zeros((len(self.bodies), n, 4))
        angles = np.zeros((2, n))
        for k in range(n):
            d.qpos[:] = qpos[k]
            mujoco.mj_kinematics(m, d)
            pos[:, k] = d.xpos[1:]
            quat[:, k] = d.xquat[1:]
            angles[:, k] = [d.qpos[m.jnt_qposadr[j]] for j in self.joints]
        index = [_time_column(times_s)]
        for i, path in enumerate(self.body_paths):
            rec.send_columns(f"{root}/{path}", indexes=index, columns=rr.Transform3D.columns(
                translation=pos[i], quaternion=_xyzw(quat[i])))
        twist = qpos @ self.coef
        strips, colors = self._fibres(angles[0], twist)
        columns = rr.LineStrips3D.columns(strips=strips.reshape(-1, self.POINTS, 3),
                                          colors=colors.repeat(self.FIBRES, axis=0))
        rec.send_columns(f"{root}/spring_twist", indexes=index,
                         columns=columns.partition([self.FIBRES] * n))

    def _fibres(self, angle_a: np.ndarray, twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, FIBRES, POINTS, 3) fibre points and (n, 4) colours."""
        s = np.linspace(0.0, 1.0, self.POINTS)
        phase = 2 * np.pi * np.arange(self.FIBRES) / self.FIBRES
        psi = self.turn * (angle_a[:, None, None] + phase[None, :, None]
                           - TWIST_GAIN * self.sign * twist[:, None, None] * s[None, None, :])
        a, b = self.ends_world
        axial = a + s[:, None] * (b - a)
        ring = self.radius * (np.cos(psi)[..., None] * self.u + np.sin(psi)[..., None] * self.v)
        fraction = np.clip(np.abs(twist) * self.k_s / self.final, 0.0, 1.0)[:, None]
        low, high = np.array([60, 120, 230, 255]), np.array([230, 40, 30, 255])
        colors = (low + fraction * (high - low)).astype(np.uint8)
        return axial[None, None] + ring, colors


# --------------------------------------------------------------------------- the recorder

def _entity_prefix(prefix: str) -> str:
    prefix = prefix.strip("/")
    return f"/{prefix}/" if prefix else "/"


class RunRecorder:
    """Logs one run into `rec` under `prefix` (e.g. "" for a run, "pid/" in a comparison).

    Call it with each trace chunk (it is a simulation `Listener`), then `finish(trace)` with the
    whole trace for the events."""

    def __init__(self, rec: rr.RecordingStream, bench: Bench, final_target_Nm: float,
                 prefix: str = ""):
        self.rec, self.bench, self.final = rec, bench, final_target_Nm
        self.root = _entity_prefix(prefix)
        plant = bench.drivetrain.parameters()
        self.v_max, self.k_s = plant.voltage_limit_V, plant.spring_stiffness_Nm_per_rad
        self.snug_s = bench.profile.segment("snug slowdown").end_s
        self.period_s = bench.run.substeps() * bench.run.timestep_s
        self.frame_stride = max(1, round(FRAME_PERIOD_S / self.period_s))
        self.samples_seen = 0
        self.chart = TorqueAngleChart(bench.law, bench.profile, final_target_Nm)
        self.scene = DrivetrainScene(bench.drivetrain.model, bench.drivetrain.spring_tendon,
                                     self.k_s, final_target_Nm)
        self._last_chart_point: dict[str, tuple[float, float]] = {}
        self._styled_telemetry: set[str] = set()
        self._log_static()

    def path(self, relative: str) -> str:
        return f"{self.root}{relative}"

    def _log_static(self) -> None:
        rec, p = self.rec, self.path
        for s in TABLE_SERIES + CONTROL_SERIES:
            rec.log(p(s.path), rr.SeriesLines(colors=[s.color], names=[s.name]), static=True)
        band = f"R1 band +-{R1_FRACTION * 100:g} % T_final"
        for side in ("upper", "lower"):
            rec.log(p(f"torque/r1_band/{side}"), rr.SeriesLines(colors=[LIMIT_COLOR],
                                                                names=[f"{band} ({side})"]),
                    static=True)
            rec.log(p(f"electrical/voltage_limit/{side}"),
                    rr.SeriesLines(colors=[LIMIT_COLOR], names=[f"voltage limit ({side})"]),
                    static=True)
        rec.log(p("torque/events"), rr.SeriesPoints(colors=[(255, 215, 0)], markers=["diamond"],
                                                    marker_sizes=[8.0], names=["events"]),
                static=True)
        self.chart.log_axes(rec, p("torque_angle").rstrip("/"))
        self.scene.log_static(rec, p("drivetrain").rstrip("/"))

    def __call__(self, chunk: Trace) -> None:
        """Log one chunk of trace (only its control samples; see the module docstring)."""
        table = chunk.control_table()
        t = table["time_s"]
        if not len(t):
            return
        rec, p = self.rec, self.path
        for s in TABLE_SERIES:
            _send_scalars(rec, p(s.path), t, table[s.column])
        for s in CONTROL_SERIES:
            _send_scalars(rec, p(s.path), t, chunk.control[s.column])
        for key in telemetry_keys(chunk.control):
            if key not in self._styled_telemetry:
                rec.log(p(f"controller/{key}"), rr.SeriesLines(names=[key]), static=True)
                self._styled_telemetry.add(key)
            _send_scalars(rec, p(f"controller/{key}"), t, chunk.control[key])
        self._log_limits(t)
        first = self.samples_seen
        self.samples_seen += len(t)
        frames = np.flatnonzero((first + np.arange(len(t))) % self.frame_stride == 0)
        self.scene.log_frames(rec, p("drivetrain").rstrip("/"), t[frames],
                              chunk.qpos[chunk.control_index[frames]])
        for name, column in (("ideal", "ideal_torque_Nm"), ("spring", "spring_torque_Nm")):
            self._log_curve(name, t, table["tool_angle_rad"], table[column])

    def _log_limits(self, t: np.ndarray) -> None:
        """Constant lines as two points per chunk (chunks follow each other, so they join)."""
        ends = np.array([t[0], t[-1]])
        for side, sign in (("upper", 1.0), ("lower", -1.0)):
            _send_scalars(self.rec, self.path(f"electrical/voltage_limit/{side}"), ends,
                          np.full(2, sign * self.v_max))
        if t[-1] >= self.snug_s:
            band = np.array([max(t[0], self.snug_s), t[-1]])
            for side, sign in (("upper", 1.0), ("lower", -1.0)):
                _send_scalars(self.rec, self.path(f"torque/r1_band/{side}"), band,
                              np.full(2, sign * R1_FRACTION * self.final))

    def _log_curve(self, name: str, t: np.ndarray, angle: np.ndarray, torque: np.ndarray) -> None:
        """The torque-over-angle curve as one strip per frame period, each logged at its first
        instant: with the view's time range (-inf, cursor] the curve grows during playback."""
        previous = self._last_chart_point.get(name)
        self._last_chart_point[name] = (float(angle[-1]), float(torque[-1]))
        if previous is not None:
            angle, torque = np.r_[previous[0], angle], np.r_[previous[1], torque]
            t = np.r_[t[0], t]
        keep = self.chart.inside(angle)
        if not keep.any():
            return
        angle, torque, t = angle[keep], torque[keep], t[keep]
        points = self.chart.to_chart(angle, torque)
        starts = np.arange(0, max(len(points) - 1, 1), self.frame_stride)
        strips = [points[i:i + self.frame_stride + 1] for i in starts]
        # Colour and width go with every strip: a static value would hide the temporal strips.
        columns = rr.LineStrips2D.columns(strips=strips,
                                          colors=[CURVE_COLORS[name]] * len(strips),
                                          radii=[0.4] * len(strips))
        self.rec.send_columns(self.path(f"torque_angle/{name}"),
                              indexes=[_time_column(t[starts])],
                              columns=columns.partition([1] * len(strips)))

    def finish(self, trace: Trace) -> list[Event]:
        """Log the events of the whole run; returns them."""
        events = run_events(trace, self.bench.profile, self.final, self.v_max)
        if not events:
            return events
        times = np.array([e.time_s for e in events])
        self.rec.send_columns(self.path("events"), indexes=[_time_column(times)],
                              columns=rr.TextLog.columns(text=[e.text for e in events],
                                                         level=[e.level for e in events]))
        fine = trace.fine
        marker = np.interp(times, fine["time_s"], fine["spring_torque_Nm"])
        _send_scalars(self.rec, self.path("torque/events"), times, marker)
        return events


# --------------------------------------------------------------------------- blueprints

def _time_series(origin: str, contents: Sequence[str], name: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin=origin, contents=list(contents), name=name)


def run_views(prefix: str = "", title: str = "", eye: rrb.EyeControls3D | None = None
              ) -> rrb.Container:
    """The default layout of one run: torque and error on top, then angle, speed, electrical;
    on the right the 3D drivetrain, the torque-over-angle chart and events / sensors /
    controller tabs."""
    r = _entity_prefix(prefix)
    series = rrb.Vertical(
        _time_series(f"{r}torque", ["$origin/spring", "$origin/ideal", "$origin/events"],
                     "torque"),
        _time_series(f"{r}torque", ["$origin/error", "$origin/r1_band/**"], "torque error"),
        _time_series(f"{r}angle", ["$origin/**"], "angles"),
        _time_series(f"{r}speed", ["$origin/**"], "speeds"),
        _time_series(f"{r}electrical", ["$origin/**"], "electrical"),
        row_shares=[3, 2, 2, 2, 2],
    )
    chart = rrb.Spatial2DView(
        origin=f"{r}torque_angle", name="torque over tool angle",
        visual_bounds=rrb.VisualBounds2D(x_range=[-20.0, CHART_W + 10.0],
                                         y_range=[-12.0, CHART_H + 15.0]),
        time_ranges=[rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                          end=rrb.TimeRangeBoundary.cursor_relative())])
    side = rrb.Vertical(
        rrb.Spatial3DView(origin=f"{r}drivetrain", eye_controls=eye,
                          name=f"drivetrain (spring twist x{TWIST_GAIN:g})"),
        chart,
        rrb.Tabs(rrb.TextLogView(origin=f"{r}events", name="events"),
                 _time_series(f"{r}sensors", ["$origin/**"], "sensors"),
                 _time_series(f"{r}controller", ["$origin/**"], "controller / observer")),
        row_shares=[2, 2, 2],
    )
    return rrb.Horizontal(series, side, column_shares=[3, 2], name=title or None)


def run_blueprint(model: mujoco.MjModel | None = None) -> rrb.Blueprint:
    """The blueprint of one run; with the drivetrain model, the 3D view starts at its camera."""
    eye = camera(model) if model is not None else None
    return rrb.Blueprint(run_views(eye=eye), collapse_panels=False)


def comparison_blueprint(labels: Sequence[str]) -> rrb.Blueprint:
    """Errors and torques of all runs overlaid, then one tab per run with its usual layout."""
    roots = [_entity_prefix(label) for label in labels]
    overlay = rrb.Vertical(
        _time_series("/", [f"{r}torque/error" for r in roots] + [f"{roots[0]}torque/r1_band/**"],
                     "torque error, all runs"),
        _time_series("/", [f"{r}torque/spring" for r in roots] + [f"{roots[0]}torque/ideal"],
                     "spring torque, all runs"),
        _time_series("/", [f"{r}electrical/voltage" for r in roots], "voltage, all runs"),
        rrb.TextLogView(origin="/", contents=[f"{r}events" for r in roots], name="events"),
        row_shares=[3, 3, 2, 2], name="overlay",
    )
    tabs = [overlay] + [run_views(label, title=label) for label in labels]
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


# --------------------------------------------------------------------------- streams and files

def new_stream(name: str) -> rr.RecordingStream:
    """An explicit (non-global) stream with a fresh recording id, so that streams created in one
    process (tests, comparisons) never merge in a viewer."""
    rec = rr.RecordingStream(APP_ID, recording_id=str(uuid.uuid4()))
    rec.send_recording_name(name)
    return rec


def write_recording(bench: Bench, trace: Trace, final_target_Nm: float, path: Path,
                    name: str = "run") -> list[Event]:
    """Write the recording of a finished run (all of its trace as one chunk) to `path`."""
    rec = new_stream(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(path, default_blueprint=run_blueprint(bench.drivetrain.model))
    recorder = RunRecorder(rec, bench, final_target_Nm)
    recorder(trace)
    events = recorder.finish(trace)
    rec.flush()
    rec.disconnect()
    return events


def _run_label(run_dir: Path, taken: set[str]) -> str:
    label = re.sub(r"[^A-Za-z0-9_-]+", "_", run_dir.resolve().name) or "run"
    unique, n = label, 1
    while unique in taken:
        n += 1
        unique = f"{label}_{n}"
    taken.add(unique)
    return unique


def rrd_of(path: Path) -> Path:
    """The recording of a run folder, or `path` itself if it is an .rrd file."""
    rrd = path / RRD_NAME if path.is_dir() else path
    if not rrd.is_file():
        hint = " (was it run with --no-rrd?)" if path.is_dir() else ""
        raise RecordingError(f"{rrd}: no recording found{hint}")
    return rrd


def compare_runs(paths: Sequence[Path], out: Path) -> list[str]:
    """One recording with each run's recording under its own prefix (the run folder's name);
    returns the prefixes. Runs keep their layout; their errors get one colour per run."""
    if not paths:
        raise RecordingError("compare: give at least one run folder or .rrd file")
    taken: set[str] = set()
    sources = [(rrd_of(Path(p)), _run_label(Path(p), taken)) for p in paths]
    labels = [label for _, label in sources]
    rec = new_stream("comparison: " + ", ".join(labels))
    out.parent.mkdir(parents=True, exist_ok=True)
    rec.save(out, default_blueprint=comparison_blueprint(labels))
    palette = [(214, 39, 40), (31, 119, 180), (44, 160, 44), (255, 127, 14), (148, 103, 189),
               (140, 86, 75), (227, 119, 194), (23, 190, 207)]
    for i, (rrd, label) in enumerate(sources):
        try:
            chunks = RrdReader(rrd).stream().to_chunks()
        except Exception as exc:  # noqa: BLE001 - rerun raises several types for bad files
            raise RecordingError(f"{rrd}: not a readable rerun recording: {exc}") from None
        rec.send_chunks(c.with_entity_path(f"/{label}{c.entity_path}") for c in chunks)
        color = palette[i % len(palette)]
        for series, what in (("torque/error", "error"), ("torque/spring", "T_m"),
                             ("electrical/voltage", "voltage")):
            rec.log(f"/{label}/{series}", rr.SeriesLines(colors=[color],
                                                         names=[f"{label}: {what}"]),
                    static=True)
    rec.flush()
    rec.disconnect()
    return labels
