"""`jointsim bound SCENARIO`: the physical bound on the torque error, as a linear program.

The smallest max |T_m - T_ideal| over the R1 window (after snug, while the tool turns) that any
controller could reach with this motor and drivetrain at its voltage limit, knowing the tool's
whole motion in advance ("with anticipation": the true lower bound). No noise; the computation
delay does not matter: with the future known, a sequence delayed by one period is the same set of
sequences shifted by one period. Three figures (FIGURES): the max error over every step of the
window (the error before snug counts too: left free, an anticipating controller would buy a
near-zero R1 error with hundreds of Nm before snug); a causal one, "without anticipation":
a controller that cannot tell
before snug whether the kink comes must give the same voltages until snug (delay 0: the first
control instant after snug is the first that can react) to the real reference and to one whose
law stays at T(snug), and the max error is over both. A third figure, "unknown tool", has the
sensors' noise in it: a controller knows the law but learns of each jump of the tool's
acceleration (the corners of its profile) only from what it measures, so for every jump in the
window it gives the same voltages to the real motion and to the same motion with that jump
moved earlier or later (SHIFTS_S, and LATER_BY_S later), each until the two are told apart: the
first control instant at which the two sequences of measurements (current, motor angle,
transducer torque; the same voltages, so they differ only through the tool) are
DETECTION_SIGMA standard deviations of the white sensor errors apart (their Mahalanobis
distance); after that each motion has voltages of its own, and a motion whose jump comes later
keeps counting its error until its jump, so what a controller does while it cannot tell
(braking early for a jump that may come) it pays for where the jump comes later. Moving the
jump both ways keeps its instant unknown to the voltages. That is a model of a decision, not a
theorem over all controllers: a controller that acts on less evidence is more often wrong, one
that must be right in every run needs more; the figure is the worst jump's.

The plant is the exact engine's: `exact.discretise` of `exact.linear_model` gives, per physics
step h, x[k+1] = Phi x[k] + gamma v[k] + g[k] with the tool forcing g[k]. The decision variables
are the voltage held over each control period (ZOH at the scenario's control rate, |v| <= v_max),
the state at every control instant, and t:

    min t  s.t.  -t <= T_m[k] - T_ideal[k] <= t  at every physics step k of the R1 window,
                 x[j+1] = Phi^s x[j] + Gamma_s v[j] + F[j]  (s physics steps per period),

with the states inside a period written through x[j] and v[j] (so the error is bounded at every
physics step, as the metrics measure it). The window runs from `lead_s` before snug (rounded down
to a control instant) to end_s (the end of the final stop unless given; jointsim reports every
figure to the end of the first stop, REPORTED_UNTIL); it starts in the state of exact tracking
there: the bench turning with the tool at its constant speed, the spring giving T_ideal, the
current and voltage that hold it. Every physics step of the window is bounded, before snug too.
Solved by HiGHS (scipy.optimize.linprog) on sparse constraints.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from itertools import combinations
from typing import TYPE_CHECKING

import numpy as np
from scipy import optimize, sparse

from jointsim.engines.exact import discretise, linear_model
from jointsim.engines.simulation import Bench
from jointsim.errors import EXIT_OK, ModelError, ScenarioError
from jointsim.joints.laws import ideal_torque
from jointsim.physics.drivetrain import tendon_coefficients
from jointsim.physics.linearise import AffineBench
from jointsim.tools.profile import SpeedProfile

if TYPE_CHECKING:
    import argparse

DETECTION_SIGMA = 3.0
"""The distance, in standard deviations of the sensor noise, at which the unknown-tool figure's
controller tells a jump from its absence: a test that decides there is still wrong in 7 % of
cases (Phi(-3/2)), so a controller that must be right in every run needs more."""
FIGURES = {
    "window": "every physics step of the window (before snug, after it, standstills)",
    "causal": "every step of the window, for a controller that cannot tell before snug whether "
              "the kink comes: the same voltages until snug for the real law and for one that "
              "stays at T(snug)",
    "unknown_tool": "every step of the window, for a controller that learns of each jump of the "
                    "tool's acceleration only from its sensors: the same voltages for the real "
                    "motion and for the same motion with the jump moved earlier or later, each "
                    "until they are told apart at {sigma:g} standard deviations of the sensor "
                    "noise, a later jump's motion counted until its jump",
}
"""What each figure bounds: the max error over these steps ({sigma}: the detection's
distance, `BenchBound.bounds`)."""
DETECT_THEN_ACT_FIGURES = {
    "detect_then_act": "every step of the window, for a controller that changes what it does "
                       "only once it is sure of a jump: one voltage sequence while no jump is "
                       "sure, each motion's own once the sensors tell its jump (at instants "
                       "within 1.2 ms of the real one) at {sigma:g} standard deviations; the "
                       "jump's size and sign known",
    "detect_then_act_any_sign": "as detect_then_act, with each jump's mirror (the same size, "
                                "the other sign, at the same instants) among the motions: the "
                                "jump's sign unknown too",
}
"""The `jointsim bound --detect-then-act` figures (`detect_then_act_jump_bound`): the
unknown-tool figure's decision model made causal. There the alternatives share voltages with
the real motion only, so the real motion may brake at the instant its jump comes and a motion
whose jump comes later pays only until it is told from the real one (a relaxation). Here every
motion shares the voltages of the motion whose jump has not come until the sensors tell it
from that one, and any two motions until they tell those two apart. Neither is a lower bound
for every controller: a linear filter reacts in proportion to evidence weaker than the test's
(on the default bench at 10 and 20 kHz and on the 1000/400 rpm profile lqg's error is below
the any-sign figure at 3 sigma, above the sign-known one; README: Physical bound). They show
what a controller that acts only on sure detections can reach, and what knowing the jump's
sign is worth. Slower than unknown_tool: every motion's error counts over the whole window."""
METHODS = ("highs-ipm", "highs", "highs-ds")
"""scipy's HiGHS: its interior point (with crossover, so the optimum is a vertex: 5-10 times
faster than the dual simplex on the unknown-tool figure's LPs with many alternatives); where it
stops without a status, HiGHS's own choice, then its dual simplex alone (badly scaled chains,
stiff meshes)."""
REPORTED_UNTIL = "first stop"
"""Every figure jointsim reports (`bench_figures`: bound, check, design, the drivetrain
comparison) ends with this segment. The snug kink and the jumps around it are where the figures
bind, and a shorter window only lowers a bound. On the default bench the window figure to the
end of the final stop is the same to 1e-10 (tests/test_bound.py) and 40 times slower; over the
soft joint's 1.7 s second stage `jointsim bound` took more than 15 min against 30 s."""
LEAD_S = 0.02
"""Default time the window starts before snug (s)."""
UNANTICIPATED = ("causal", "unknown_tool", *DETECT_THEN_ACT_FIGURES)
"""The figures of a controller that does not know the future."""
LATER_BY_S = 2e-3
"""How much later the last alternative motion's jump comes (s): longer than any detection."""
SHIFTS_S = (1e-4, 2e-4, 3e-4, 5e-4, 8e-4, 1.2e-3)
"""The unknown-tool figure's other alternatives move the jump by these, both ways (s; rounded
to whole periods): from a period to about three times the time a jump takes to be told apart
on the default bench, denser near the jump, where they bind (moving it by every period up to
1 ms gives the same figure there, at 10 kHz in 2.5 times the time)."""
TAIL_S = 3e-3
"""How long each jump's window goes on after the jump is told apart (s)."""
JUMP_LEAD_S = 5e-3
"""How long before its jump each jump's window starts at the latest (s)."""


@dataclass(frozen=True)
class Alternative:
    """A second tool motion a causal controller cannot tell from the first during the first
    `shared_periods` periods: the LP gives both the same voltages there. `forcing` and
    `counted` default to the first reference's; its error counts at its `counted` steps."""

    offset: np.ndarray
    shared_periods: int
    forcing: np.ndarray | None = None
    counted: np.ndarray | None = None


@dataclass(frozen=True)
class TrackingProblem:
    """A minimax tracking LP over physics steps k = 0..n-1 of a window, in a plant stepped by
    x[k+1] = phi x[k] + gamma v + forcing[k] with v held for `substeps` steps.

    The error at step k is output_row @ x[k] + offset[k] (offset: the part that does not depend on
    x, e.g. minus the reference); it is bounded where `counted` is true. x_init: the state at k = 0
    (a control instant; None: free, the LP chooses it, the same for every reference, a
    relaxation, so the result stays a lower bound); v_max_V: the voltage limit. n must be a
    whole number of periods. `alternatives`: other references, each sharing the first's
    voltages for its first periods, and `pairs` any two references' for theirs; the LP bounds
    the max error over all of them (the solution's trajectory is the first's)."""

    phi: np.ndarray
    gamma: np.ndarray
    forcing: np.ndarray
    output_row: np.ndarray
    offset: np.ndarray
    counted: np.ndarray
    substeps: int
    x_init: np.ndarray | None
    v_max_V: float
    alternatives: tuple[Alternative, ...] = ()
    pairs: tuple[tuple[int, int, int], ...] = ()
    """(a, b, periods): references a and b (0 the first, then the alternatives) also share
    their first `periods` voltages."""

    def references(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(forcing, offset, counted) of the first reference and of every alternative."""
        return [(self.forcing, self.offset, self.counted)] + [
            (self.forcing if other.forcing is None else other.forcing, other.offset,
             self.counted if other.counted is None else other.counted)
            for other in self.alternatives]


@dataclass(frozen=True)
class TrackingSolution:
    """The LP's optimum: the smallest max |error| (the output's unit), the held voltages (V, one a
    period), the state at every control instant, the error at every physics step of the window,
    and the LP's size and solve time; the alternatives' voltages (V, one a period; equal to the
    first's while they share them)."""

    max_error: float
    voltages_V: np.ndarray
    states: np.ndarray
    error: np.ndarray
    n_variables: int
    n_constraints: int
    solve_s: float
    alternative_voltages_V: tuple[np.ndarray, ...] = ()


def _period_maps(p: TrackingProblem, forcing: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inside period j, x[j s + i] = Phi^i x_j + Gamma_i v_j + F[j, i] for i = 0..s: returns
    (Phi^i, Gamma_i, F) with shapes (s+1, nx, nx), (s+1, nx), (periods, s+1, nx)."""
    s, nx = p.substeps, len(p.phi)
    periods = len(forcing) // s
    powers, gammas = np.zeros((s + 1, nx, nx)), np.zeros((s + 1, nx))
    powers[0] = np.eye(nx)
    forced = np.zeros((periods, s + 1, nx))
    by_period = forcing[:periods * s].reshape(periods, s, nx)
    for i in range(s):
        powers[i + 1] = p.phi @ powers[i]
        gammas[i + 1] = p.phi @ gammas[i] + p.gamma
        forced[:, i + 1] = forced[:, i] @ p.phi.T + by_period[:, i]
    return powers, gammas, forced


def _scenario_rows(p: TrackingProblem, offset: np.ndarray, counted: np.ndarray, maps: tuple
                   ) -> tuple:
    """One reference's rows over its variables [x_0 .. x_N (nx each), v_0 .. v_{N-1}]: the
    dynamics (x_0 = x_init, x_{j+1} - Phi^s x_j - Gamma_s v_j = F[j, s]) and the error
    e_k = C Phi^i x_j + C Gamma_i v_j + C F[j, i] + d_k at the counted steps k = j s + i, as
    e_k <= t and -e_k <= t with t's column left out (its coefficient is -1 in every row)."""
    powers, gammas, forced = maps
    s, nx = p.substeps, len(p.phi)
    periods = len(forced)
    n_x = nx * (periods + 1)
    eq = _dynamics(periods, nx, powers[s], gammas[s], n_x, n_x + periods)
    eq_rhs = np.concatenate([np.zeros(nx) if p.x_init is None else p.x_init,
                             forced[:, s].ravel()])
    if p.x_init is None:  # x_0 is free
        eq, eq_rhs = eq[nx:], eq_rhs[nx:]
    steps = np.flatnonzero(counted[:periods * s])
    jj, ii = steps // s, steps % s
    coef_x = np.einsum("n,inm->im", p.output_row, powers)[ii]  # (m, nx)
    coef_v = (gammas @ p.output_row)[ii]
    free = np.einsum("n,mn->m", p.output_row, forced[jj, ii]) + offset[steps]
    m = len(steps)
    rows = np.repeat(np.arange(m), nx + 1)
    cols = np.column_stack([nx * jj[:, None] + np.arange(nx), n_x + jj]).ravel()
    values = np.column_stack([coef_x, coef_v]).ravel()
    ub = sparse.csr_matrix((np.concatenate([values, -values]),
                            (np.concatenate([rows, rows + m]), np.tile(cols, 2))),
                           shape=(2 * m, n_x + periods))
    return eq, eq_rhs, ub, np.concatenate([-free, free])


def solve_tracking(p: TrackingProblem) -> TrackingSolution:
    """Solve the minimax LP: one block of variables [x_0 .. x_N, v_0 .. v_{N-1}] per reference
    (the alternatives' after the first's, each with its first shared_periods voltages equal to
    the first's), then t."""
    s, nx = p.substeps, len(p.phi)
    if len(p.forcing) % s:
        raise ValueError("the window must be a whole number of control periods")
    periods = len(p.forcing) // s
    blocks, maps = [], []
    for forcing, offset, counted in p.references():
        maps.append(_period_maps(p, forcing))
        blocks.append(_scenario_rows(p, offset, counted, maps[-1]))
    n_x, n_block = nx * (periods + 1), nx * (periods + 1) + periods
    n_var = len(blocks) * n_block + 1
    equal = [sparse.block_diag([block[0] for block in blocks], format="csr")]
    for b, other in enumerate(p.alternatives, start=1):
        # Its shared voltages, and where the start is free, its start: the first's.
        columns = np.r_[n_x + np.arange(other.shared_periods),
                        np.arange(nx) if p.x_init is None else np.zeros(0, int)].astype(int)
        rows = np.arange(len(columns))
        equal.append(sparse.csr_matrix(
            (np.r_[np.ones(len(rows)), -np.ones(len(rows))],
             (np.tile(rows, 2), np.r_[columns, b * n_block + columns])),
            shape=(len(rows), n_var - 1)))
    links = _pair_links(p, periods)
    if links:
        a, b, period = np.array(links).T
        rows = np.arange(len(links))
        equal.append(sparse.csr_matrix(
            (np.r_[np.ones(len(rows)), -np.ones(len(rows))],
             (np.tile(rows, 2), np.r_[a * n_block + n_x + period, b * n_block + n_x + period])),
            shape=(len(rows), n_var - 1)))
    eq = sparse.vstack(equal, format="csr")
    eq_rhs = np.concatenate([block[1] for block in blocks] + [np.zeros(m.shape[0])
                                                              for m in equal[1:]])
    eq = sparse.hstack([eq, sparse.csr_matrix((eq.shape[0], 1))], format="csr")
    ub = sparse.block_diag([block[2] for block in blocks], format="csr")
    ub = sparse.hstack([ub, -np.ones((ub.shape[0], 1))], format="csr")
    ub_rhs = np.concatenate([block[3] for block in blocks])
    cost = np.zeros(n_var)
    cost[-1] = 1.0
    block_bounds = [(None, None)] * n_x + [(-p.v_max_V, p.v_max_V)] * periods
    bounds = np.array(block_bounds * len(blocks) + [(0, None)])
    start = time.perf_counter()
    for method in METHODS:
        result = optimize.linprog(cost, A_ub=ub, b_ub=ub_rhs, A_eq=eq, b_eq=eq_rhs,
                                  bounds=bounds, method=method)
        if result.status == 0:
            break
    solve_s = time.perf_counter() - start
    if result.status != 0:
        raise ModelError(f"the bound's linear program failed: {result.message}")
    powers, gammas, forced = maps[0]
    x = result.x[:n_x].reshape(periods + 1, nx)
    v = result.x[n_x:n_block]
    inside = np.einsum("inm,jm->jin", powers[:s], x[:-1]) + gammas[:s] * v[:, None, None] + \
        forced[:, :s]
    error = inside.reshape(-1, nx) @ p.output_row + p.offset[:periods * s]
    others = tuple(result.x[b * n_block + n_x:(b + 1) * n_block]
                   for b in range(1, len(blocks)))
    return TrackingSolution(max_error=float(result.x[-1]), voltages_V=v, states=x,
                            error=error, n_variables=n_var,
                            n_constraints=ub.shape[0] + eq.shape[0], solve_s=solve_s,
                            alternative_voltages_V=others)


def _pair_links(p: TrackingProblem, periods: int) -> list[tuple[int, int, int]]:
    """(a, b, period): the voltage equalities `pairs` adds that the others do not imply (per
    period, a spanning forest over the references the first's sharing leaves apart), so that
    the equality rows stay independent (the interior point method fails on dependent ones)."""
    links = []
    for period in range(periods):
        parent = [0] + [0 if period < other.shared_periods else b
                        for b, other in enumerate(p.alternatives, start=1)]
        for a, b, shared_periods in p.pairs:
            root_a, root_b = _root(parent, a), _root(parent, b)
            if period < shared_periods and root_a != root_b:
                parent[root_a] = root_b
                links.append((a, b, period))
    return links


def _root(parent: list[int], i: int) -> int:
    while parent[i] != i:
        i = parent[i]
    return i


def _dynamics(periods: int, nx: int, phi_s: np.ndarray, gamma_s: np.ndarray, v_col: int,
              n_var: int) -> sparse.csr_matrix:
    """Rows of x_0 = x_init and x_{j+1} - Phi^s x_j - Gamma_s v_j = F[j]."""
    identity = sparse.eye(nx * (periods + 1), n_var, format="csr")
    j = np.arange(periods)
    r = nx * (j[:, None, None] + 1) + np.arange(nx)[None, :, None]  # row of x_{j+1}
    c = nx * j[:, None, None] + np.arange(nx)[None, None, :]  # columns of x_j
    rows, cols = np.broadcast_arrays(r, c)
    transition = sparse.csr_matrix((-np.broadcast_to(phi_s, rows.shape).ravel(),
                                    (rows.ravel(), cols.ravel())), shape=(nx * (periods + 1),
                                                                          n_var))
    drive = sparse.csr_matrix((-np.tile(gamma_s, periods),
                               ((nx * (j[:, None] + 1) + np.arange(nx)).ravel(),
                                np.repeat(v_col + j, nx))), shape=(nx * (periods + 1), n_var))
    return identity + transition + drive


@dataclass(frozen=True)
class BenchBound:
    """The physical bound of a bench: which figure (FIGURES), the LP's solution and its window
    (s, absolute times of the run), the control rate (Hz) and the voltage limit (V)."""

    figure: str
    solution: TrackingSolution
    window_start_s: float
    window_end_s: float
    snug_s: float
    control_rate_Hz: float
    substeps: int
    voltage_limit_V: float
    jumps: tuple[ToolJump, ...] = ()
    worst_jump: str = ""
    detection_sigma: float = DETECTION_SIGMA

    @property
    def bounds(self) -> str:
        """What the figure bounds (FIGURES)."""
        described = {**FIGURES, **DETECT_THEN_ACT_FIGURES}[self.figure]
        return described.format(sigma=self.detection_sigma)

    @property
    def anticipation(self) -> bool:
        return self.figure not in UNANTICIPATED

    def max_error_before_snug_Nm(self) -> float | None:
        """The optimal sequence's max |error| before snug (Nm); None for a window that starts
        after snug (an unknown-tool figure whose worst jump is a later one)."""
        times = self.window_start_s + np.arange(len(self.solution.error)) / (
            self.control_rate_Hz * self.substeps)
        before = self.solution.error[times < self.snug_s]
        return float(np.abs(before).max()) if before.size else None

    def summary(self) -> str:
        """One line: the figure, the bound and the LP's size."""
        s = self.solution
        knows = "with anticipation" if self.anticipation else "without anticipation"
        before = self.max_error_before_snug_Nm()
        return (f"  {knows:20s} {self.figure:10s}: max |T_m - T_ideal| >= "
                f"{s.max_error:.3f} Nm over {self.window_start_s:.4f}-{self.window_end_s:.4f} s"
                f"   (its error before snug "
                f"{'-' if before is None else f'{before:.3f}'} Nm; bounds "
                f"{self.bounds}; "
                f"LP {s.n_variables} variables, {s.solve_s:.1f} s)" + self._jumps_told())

    def _jumps_told(self) -> str:
        if not self.jumps:
            return ""
        told = ", ".join(f"{j.segment} {(j.told_apart_s - j.time_s) * 1e3:.2f} ms"
                         for j in self.jumps)
        return (f"\n{'':33s}worst where the {self.worst_jump}; each jump told apart after: "
                f"{told}")

    def as_json(self) -> dict:
        s = self.solution
        return {"figure": self.figure, "bounds": self.bounds,
                "window_start_s": self.window_start_s, "window_end_s": self.window_end_s,
                "bound_Nm": s.max_error,
                "anticipation": self.anticipation,
                "max_error_before_snug_Nm": self.max_error_before_snug_Nm(),
                "voltage_saturation_fraction":
                    float(np.mean(np.abs(s.voltages_V) >= 0.999 * self.voltage_limit_V)),
                "lp_variables": s.n_variables, "lp_constraints": s.n_constraints,
                "lp_solve_s": s.solve_s,
                **({"detection_sigma": self.detection_sigma, "worst_jump": self.worst_jump,
                    "jumps": [{"segment": j.segment, "time_s": j.time_s,
                               "change_rad_s2": j.change_rad_s2,
                               "told_apart_after_s": j.told_apart_s - j.time_s}
                              for j in self.jumps]} if self.jumps else {})}


def _tracking_state(bench: Bench, A: np.ndarray, B: np.ndarray, E: np.ndarray, f0: np.ndarray,
                    spring_bench: np.ndarray, spring_tool: float, angle: float, speed: float,
                    torque_Nm: float) -> np.ndarray:
    """The state in which the bench turns with the tool at `speed` and the spring gives
    `torque_Nm`, held still in that frame: bench speeds = speed, accelerations and di/dt zero.
    Unknowns: the bench angles, the current and the voltage."""
    n = len(spring_bench)
    held = np.r_[n:2 * n + 1]  # acceleration rows and di/dt
    matrix = np.zeros((n + 2, n + 2))
    matrix[:n + 1, :n] = A[held, :n]
    matrix[:n + 1, n] = A[held, 2 * n]
    matrix[:n + 1, n + 1] = B[held]
    matrix[n + 1, :n] = spring_bench
    rhs = np.zeros(n + 2)
    rhs[:n + 1] = -(A[held, n:2 * n].sum(axis=1) * speed + E[held] @ [angle, speed] + f0[held])
    rhs[n + 1] = torque_Nm - spring_tool * angle
    q, current, _ = np.split(np.linalg.solve(matrix, rhs), [n, n + 1])
    return np.concatenate([q, np.full(n, speed), current])


def _shared_periods(instants_s: np.ndarray, until_s: float, delay_s: float) -> int:
    """Periods whose voltage is computed from what is known at or before until_s: the one
    starting at t_j is computed at t_j - delay."""
    return int(np.sum(instants_s - delay_s <= until_s + 1e-12))


@dataclass(frozen=True)
class _Window:
    """What every figure's LP shares: the exact plant over the window's physics steps k0..k1,
    its start in exact tracking and the error's output row (the spring torque's bench part)."""

    bench: Bench
    model: AffineBench
    phi: np.ndarray
    gamma: np.ndarray
    k0: int
    k1: int
    substeps: int
    x_init: np.ndarray | None
    output: np.ndarray
    spring_tool_Nm_per_rad: float
    v_max_V: float

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.k0, self.k1) * self.bench.run.timestep_s

    def reference(self, profile: SpeedProfile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tool forcing, error offset spring_tool theta_t - T_ideal, tool angle rad) of a tool
        motion over the window's steps."""
        h = self.bench.run.timestep_s
        exact = discretise(self.model, profile, h, self.k1)
        angle, _, accel = profile.sample(self.times)
        ideal = ideal_torque(self.bench.law, self.bench.screw_inertia_kgm2, angle, accel)
        return (exact.forcing[self.k0:self.k1], self.spring_tool_Nm_per_rad * angle - ideal,
                angle)

    def started_at(self, start_s: float) -> _Window:
        """The same window from the last control instant at or before start_s, if that is
        later than its own start, with a free starting state (a relaxation: the figure over it
        is still a lower bound)."""
        period = self.bench.run.timestep_s * self.substeps
        first = int(np.floor(start_s / period + 1e-9)) * self.substeps
        if first <= self.k0:
            return self
        return replace(self, k0=first, x_init=None)

    def ended_at(self, end_s: float) -> _Window:
        """The same window ending at the first control instant at or after end_s."""
        period = self.bench.run.timestep_s * self.substeps
        last = int(np.ceil(end_s / period - 1e-9))
        return replace(self, k1=min(self.k1, last * self.substeps))


def _start_index(bench: Bench, lead_s: float) -> int:
    """The window's first control instant: the last at or before lead_s before snug."""
    period = bench.run.timestep_s * bench.run.substeps()
    snug = bench.profile.segment("snug slowdown").end_s
    return int(np.floor((snug - lead_s) / period + 1e-9))


def _start_s(bench: Bench, lead_s: float) -> float:
    """The window's start (s): `_start_index`'s instant."""
    return _start_index(bench, lead_s) * (bench.run.timestep_s * bench.run.substeps())


def _window(bench: Bench, lead_s: float, end_s: float, voltage_limit_V: float | None
            ) -> _Window:
    """The window from `lead_s` before snug (rounded down to a control instant, where the
    bench tracks the tool at constant speed) to end_s (rounded up)."""
    train, run, profile = bench.drivetrain, bench.run, bench.profile
    h, s = run.timestep_s, run.substeps()
    period = h * s
    v_max = train.parameters().voltage_limit_V if voltage_limit_V is None else voltage_limit_V
    snug = profile.segment("snug slowdown").end_s
    first = _start_index(bench, lead_s)
    last = int(np.ceil(end_s / period - 1e-9))
    if first < 0:
        raise ScenarioError(f"bound: the lead {lead_s:g} s reaches before the start of the run "
                            f"(snug at {snug:g} s)")
    model = linear_model(train)
    t0 = first * period
    angle, speed, accel = (float(value) for value in profile.state_at(t0))
    if abs(accel) > 0 or abs(float(bench.law.slope(angle))) > 0:
        raise ScenarioError(f"bound: the window must start where the tool turns at constant "
                            f"speed on a flat part of the joint law; at {t0:g} s it does "
                            f"not (choose another lead than {lead_s:g} s)")
    coef = tendon_coefficients(train.model, train.spring_tendon)  # hinges: dof = qpos
    k_s = train.parameters().spring_stiffness_Nm_per_rad
    spring_bench, spring_tool = k_s * coef[model.bench_dofs], k_s * coef[train.tool_dof]
    ideal = float(ideal_torque(bench.law, bench.screw_inertia_kgm2, np.array([angle]),
                               np.array([accel]))[0])
    x_init = _tracking_state(bench, model.A, model.B, model.E, model.f0, spring_bench,
                             spring_tool, angle, speed, ideal)
    output = np.zeros(len(model.A))
    output[:len(spring_bench)] = spring_bench
    step = discretise(model, profile, h, 1)
    return _Window(bench, model, step.phi, step.gamma, first * s, last * s, s, x_init, output,
                   float(spring_tool), v_max)


def _solve(window: _Window, figure: str, forcing: np.ndarray, offset: np.ndarray,
           alternatives: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = (),
           counted: np.ndarray | None = None,
           pairs: Sequence[tuple[int, int, float]] = ()) -> BenchBound:
    """The LP of one window, with alternatives (forcing, offset, counted, shared_until_s) that
    share their voltages with the first reference for the periods computed at or before
    shared_until_s; counted: the first reference's counted steps (default: all); pairs:
    (a, b, shared_until_s), two references (0 the first) that also share theirs."""
    bench, s = window.bench, window.substeps
    h = bench.run.timestep_s
    times = window.times
    delay_s = bench.run.delay_samples * h * s
    others = tuple(Alternative(offset=offset_b, forcing=forcing_b, counted=counted_b,
                               shared_periods=_shared_periods(times[::s], until_s, delay_s))
                   for forcing_b, offset_b, counted_b, until_s in alternatives)
    problem = TrackingProblem(phi=window.phi, gamma=window.gamma, forcing=forcing,
                              output_row=window.output, offset=offset,
                              counted=np.ones(len(times), bool) if counted is None else counted,
                              substeps=s,
                              x_init=window.x_init, v_max_V=window.v_max_V,
                              alternatives=others,
                              pairs=tuple((a, b, _shared_periods(times[::s], until_s, delay_s))
                                          for a, b, until_s in pairs))
    return BenchBound(figure=figure, solution=solve_tracking(problem),
                      window_start_s=window.k0 * h, window_end_s=window.k1 * h,
                      snug_s=bench.profile.segment("snug slowdown").end_s,
                      control_rate_Hz=bench.run.control_rate_Hz, substeps=s,
                      voltage_limit_V=window.v_max_V)


def figure_end_s(bench: Bench) -> float:
    """Where the figures' windows end as jointsim reports them: with the REPORTED_UNTIL
    segment."""
    return bench.profile.segment(REPORTED_UNTIL).end_s


def bench_figures(bench: Bench, lead_s: float = LEAD_S,
                  detection_sigma: float = DETECTION_SIGMA, detect_then_act: bool = False
                  ) -> list[BenchBound]:
    """Every figure of FIGURES (and of DETECT_THEN_ACT_FIGURES with `detect_then_act`), each
    over its window (`figure_end_s`); detection_sigma: the figures' with noise
    (DETECTION_SIGMA)."""
    figures = [*FIGURES, *(DETECT_THEN_ACT_FIGURES if detect_then_act else ())]
    return [bench_bound(bench, figure, lead_s, figure_end_s(bench),
                        detection_sigma=detection_sigma) for figure in figures]


def bench_bound(bench: Bench, figure: str = "window", lead_s: float = LEAD_S,
                end_s: float | None = None, voltage_limit_V: float | None = None,
                detection_sigma: float = DETECTION_SIGMA) -> BenchBound:
    """The physical bound of `bench` (its drivetrain must be linear) over the window from
    `lead_s` before snug to end_s (default: the end of the final stop); `figure` (FIGURES) says
    which steps' error is bounded; voltage_limit_V: the drivetrain's unless given;
    detection_sigma: the unknown-tool figure's distance (standard deviations)."""
    profile = bench.profile
    end_s = profile.segment("final stop").end_s if end_s is None else end_s
    if figure == "unknown_tool" or figure in DETECT_THEN_ACT_FIGURES:
        longer = min(end_s + LATER_BY_S + TAIL_S, profile.duration_s)
        window = _window(bench, _unknown_tool_lead(bench, lead_s, end_s), longer,
                         voltage_limit_V)
        jump_lp = jump_bound if figure == "unknown_tool" else partial(
            detect_then_act_jump_bound, any_sign=figure == "detect_then_act_any_sign")
        return replace(unknown_tool_bound(window, end_s, detection_sigma,
                                          _start_s(bench, lead_s), jump_lp), figure=figure)
    window = _window(bench, lead_s, end_s, voltage_limit_V)
    forcing, offset, angle = window.reference(profile)
    if figure == "window":
        return _solve(window, figure, forcing, offset)
    if figure == "causal":
        _, _, accel = profile.sample(window.times)
        flat = ideal_torque(bench.law, bench.screw_inertia_kgm2,
                            np.minimum(angle, bench.law.snug_angle_rad), accel)
        alternative = (forcing, window.spring_tool_Nm_per_rad * angle - flat,
                       np.ones(len(angle), bool), profile.segment("snug slowdown").end_s)
        return _solve(window, figure, forcing, offset, [alternative])
    raise ValueError(f"unknown figure {figure!r}; choose among {', '.join(FIGURES)}")


def _unknown_tool_lead(bench: Bench, lead_s: float, end_s: float) -> float:
    """The unknown-tool LPs' lead before snug (s): lead_s, or more where a jump comes so soon
    after the window's start that a motion with that jump moved earlier (SHIFTS_S) would have
    it before the start. Every motion starts in the real one's exact tracking, which holds
    only where their tools have moved alike so far (the stiffest scenario's slow-down begins
    at its window's start: without this its figure was 1.615 Nm, above what lqg reaches)."""
    profile = bench.profile
    snug = profile.segment("snug slowdown").end_s
    period = bench.run.timestep_s * bench.run.substeps()
    jumps = tool_jumps(profile, _start_s(bench, lead_s), end_s)
    if not jumps:
        return lead_s
    earliest = min(jump.time_s for _, jump in jumps) - max(SHIFTS_S) - 2 * period
    return max(lead_s, snug - earliest)


@dataclass(frozen=True)
class ToolJump:
    """A jump of the tool's acceleration at a segment boundary: the segment that begins, when
    (s), by how much (rad/s^2), and when the sensors tell it from the alternative (s)."""

    segment: str
    time_s: float
    change_rad_s2: float
    told_apart_s: float = float("nan")


def tool_jumps(profile: SpeedProfile, start_s: float, end_s: float) -> list[tuple[int, ToolJump]]:
    """(index of the segment that ends, the jump) of every acceleration jump in
    (start_s, end_s]."""
    jumps = []
    segments = profile.segments
    for k, (before, after) in enumerate(zip(segments[:-1], segments[1:], strict=True)):
        change = after.accel_rad_s2 - before.accel_rad_s2
        if start_s < before.end_s <= end_s and change != 0.0:
            jumps.append((k, ToolJump(after.name, before.end_s, change)))
    return jumps


def later_jump(profile: SpeedProfile, index: int, later_by_s: float) -> SpeedProfile:
    """The profile whose segment `index` lasts later_by_s longer (at its own acceleration), the
    segments after it unchanged but for the speed they start from (a plateau stays a plateau):
    a tool motion identical to the profile until its jump at the end of that segment."""
    changed = profile.segments[index]
    return _with_segment(profile, index, changed.duration_s + later_by_s, changed.accel_rad_s2)


def _with_segment(profile: SpeedProfile, index: int, duration_s: float, accel_rad_s2: float
                  ) -> SpeedProfile:
    """The profile with segment `index` lasting duration_s at accel_rad_s2 from its own start
    speed, the segments after it unchanged but for the speed they start from (a plateau stays
    a plateau): identical to the profile until that segment."""
    pieces, carried = [], 0.0
    for k, seg in enumerate(profile.segments):
        duration = duration_s if k == index else seg.duration_s
        start = seg.start_speed_rad_s if k <= index else carried
        end = start + accel_rad_s2 * duration if k == index else (
            start if k > index and seg.accel_rad_s2 == 0.0 else seg.end_speed_rad_s)
        pieces.append((seg.name, duration, start, end))
        carried = end
    return SpeedProfile(pieces)


def _measurement_rows(window: _Window) -> tuple[np.ndarray, np.ndarray, float]:
    """The bench state's rows of the measured current, motor angle and transducer torque, their
    errors' standard deviations (noise and quantisation), and the transducer torque's
    coefficient on the tool angle."""
    train, settings = window.bench.drivetrain, window.bench.sensors.settings
    bench_dofs = list(window.model.bench_dofs)
    n = len(bench_dofs)
    rows = np.zeros((3, len(window.phi)))
    rows[0, -1] = 1.0
    rows[1, bench_dofs.index(train.rotor_dof)] = 1.0
    transducer = tendon_coefficients(train.model, train.transducer_tendon) * \
        train.transducer_stiffness_Nm_per_rad
    rows[2, :n] = transducer[bench_dofs]
    sigma = np.sqrt(settings.error_variances(noise=settings.noise))
    return rows, sigma, float(transducer[train.tool_dof])


def told_apart_at(window: _Window, first: tuple[np.ndarray, np.ndarray],
                  second: tuple[np.ndarray, np.ndarray], sigmas: float = DETECTION_SIGMA
                  ) -> float:
    """The first control instant (s) at which the measurements of two tool motions ((forcing,
    tool angle) over the window's steps) under the same voltages differ by `sigmas` standard
    deviations of the sensor noise: the Mahalanobis distance of the whole sequence of
    measurements so far, white errors (noise, quantisation) on the current, the motor angle and
    the transducer torque (the channels the controllers read); a channel without either tells
    them apart as soon as they differ at all (by more than rounding)."""
    rows, sigma, tool_coef = _measurement_rows(window)
    s = window.substeps
    difference = np.zeros(len(window.phi))
    distance = 0.0
    scale = np.array([1.0, 1.0, 1.0 + abs(tool_coef)])
    exact = sigma == 0.0
    for k in range(window.k1 - window.k0):
        if k % s == 0:
            seen = rows @ difference
            seen[2] += tool_coef * (first[1][k] - second[1][k])
            if np.any(np.abs(seen[exact]) > 1e-12 * scale[exact]):
                return float(window.times[k])
            distance += float(np.sum((seen[~exact] / sigma[~exact])**2))
            if distance >= sigmas**2:
                return float(window.times[k])
        difference = window.phi @ difference + first[0][k] - second[0][k]
    return float("inf")


def unknown_tool_bound(window: _Window, end_s: float, sigmas: float, from_s: float,
                       jump_lp: Callable[..., JumpBound] | None = None) -> BenchBound:
    """The unknown-tool figure: for every jump of the tool's acceleration in the window, the
    LP with the same motion with that jump moved (`jump_shifts`): each alternative shares the
    voltages computed until the sensors tell it from the real motion, and its error counts
    while it does and, where its jump comes later, until that jump (`jump_bound`). With the
    jump moved both ways (SHIFTS_S), the voltages cannot anticipate the jump's instant: a
    controller that brakes as soon as the jump may have come brakes for the motions whose jump
    comes later too. (With one alternative, the jump LATER_BY_S later, the LP could brake at
    half the rate exactly from the real jump's instant on, knowing when it would come.) The
    window of each jump ends TAIL_S after the last alternative is told apart. The figure is the
    worst jump's; `jumps` of the result lists every jump and when it is told from the same jump
    LATER_BY_S later. A jump more than JUMP_LEAD_S after the window's start has its LP start
    JUMP_LEAD_S before the earliest alternative's, in a free state (a relaxation), so that a
    long first stage (the soft joint's) does not make the LPs long. from_s: the first instant
    whose jumps count (the window may start earlier, to give the jumps' motions room:
    `_unknown_tool_lead`); jump_lp: each jump's LP (default `jump_bound`; the
    detect-then-act figures' `detect_then_act_jump_bound`)."""
    jump_lp = jump_bound if jump_lp is None else jump_lp
    profile = window.bench.profile
    worst, jumps = None, []
    reference = window.reference(profile)
    for index, jump in tool_jumps(profile, from_s, end_s):
        found = jump_lp(window, index, jump, sigmas, reference)
        jumps.append(found.jump)
        if worst is None or found.bound.solution.max_error > worst.solution.max_error:
            worst = replace(found.bound,
                            worst_jump=f"{jump.segment} begins at {jump.time_s:.4f} s")
    if worst is None:
        raise ScenarioError("bound: the tool's acceleration does not jump in the window")
    return replace(worst, jumps=tuple(jumps), detection_sigma=sigmas)


@dataclass(frozen=True)
class JumpBound:
    """One jump's unknown-tool LP: the jump (told_apart_s: from the same jump LATER_BY_S
    later), its figure over the jump's own window, and every alternative motion with the
    instant (s) the sensors tell it from the real one and how much later its jump comes (s;
    negative: earlier), in the LP's order."""

    jump: ToolJump
    bound: BenchBound
    alternatives: tuple[tuple[SpeedProfile, float, float], ...]


def jump_bound(window: _Window, index: int, jump: ToolJump, sigmas: float,
               reference: tuple[np.ndarray, np.ndarray, np.ndarray]) -> JumpBound:
    """The LP of the jump at the end of segment `index` (`unknown_tool_bound`); reference:
    the window's `reference` of the real motion. Once told apart, the controller knows which
    motion it has (its voltages are its own from then on), but in a motion whose jump comes
    later it still has to make up for what it did while it could not tell, before that jump
    comes: an alternative's error counts while the voltages are shared and, where its jump
    comes later, until its jump, so that a controller that brakes early for a jump that may
    come pays for it where the jump comes later (where it came earlier, braking early only
    helped)."""
    profile = window.bench.profile
    forcing, offset, angle = reference
    period = window.bench.run.timestep_s * window.substeps
    shifts = jump_shifts(profile, index, period)
    alternatives = []  # (motion, its forcing and error offset, told apart at, shift)
    for shift in shifts:
        moved = later_jump(profile, index, shift)
        forcing_b, offset_b, angle_b = window.reference(moved)
        told = told_apart_at(window, (forcing, angle), (forcing_b, angle_b), sigmas)
        alternatives.append((moved, forcing_b, offset_b, told, shift))
    last_told = max(min(told, jump.time_s + LATER_BY_S) for *_, told, _ in alternatives)
    short = window.started_at(jump.time_s + min(shifts) - JUMP_LEAD_S).ended_at(
        last_told + TAIL_S)
    steps = slice(short.k0 - window.k0, short.k1 - window.k0)
    delay = window.bench.run.delay_samples * period
    shared = [(forcing_b[steps], offset_b[steps],
               short.times <= max(told + delay, jump.time_s + shift) + 1e-12, told - 1e-9)
              for _, forcing_b, offset_b, told, shift in alternatives]
    bound = _solve(short, "unknown_tool", forcing[steps], offset[steps], shared)
    motions = tuple((moved, told, shift) for moved, _, _, told, shift in alternatives)
    return JumpBound(replace(jump, told_apart_s=alternatives[-1][3]), bound, motions)


def detect_then_act_jump_bound(window: _Window, index: int, jump: ToolJump, sigmas: float,
                               reference: tuple[np.ndarray, np.ndarray, np.ndarray],
                               any_sign: bool = False) -> JumpBound:
    """The detect-then-act figures' LP (DETECT_THEN_ACT_FIGURES) of the jump at the end of
    segment `index`. The trunk is the motion whose jump has not come (it comes LATER_BY_S
    later; its error counts until then); the branches are the real motion and the same jump
    moved both ways (`jump_shifts`), with any_sign also each one's mirror (`mirrored_jump`).
    Each branch has the trunk's voltages until the sensors tell it from the trunk, and any two
    branches each other's until the sensors tell them apart (jumps a period apart share long
    after each is told from the trunk); every branch's error counts over the whole window: a
    controller that brakes before it is sure of a jump does so in every motion, whether the
    jump comes then, later or the other way. Every pair the unknown-tool figure shares (the
    real motion and each moved one) shares here too, and more motions count for longer, so
    this figure is not below that one over the same window. reference: the window's
    `reference` of the real motion."""
    profile = window.bench.profile
    period = window.bench.run.timestep_s * window.substeps
    shifts = [0.0] + [shift for shift in jump_shifts(profile, index, period)
                      if shift != LATER_BY_S]
    trunk = window.reference(later_jump(profile, index, LATER_BY_S))
    motions, references = [], []
    for shift in shifts:
        moved = later_jump(profile, index, shift) if shift else profile
        for motion in (moved, mirrored_jump(moved, index)) if any_sign else (moved,):
            motions.append((motion, shift))
            references.append(reference if motion is profile else window.reference(motion))
    last = window.times[-1]
    # told_apart_at compares (forcing, tool angle): a reference's first and last
    told = [min(told_apart_at(window, trunk[::2], branch[::2], sigmas), last)
            for branch in references]
    # Two branches that the sensors tell apart later than each from the trunk share longer.
    pairs = []
    for i, j in combinations(range(len(references)), 2):
        apart = told_apart_at(window, references[i][::2], references[j][::2], sigmas)
        if apart > min(told[i], told[j]):
            pairs.append((i + 1, j + 1, min(apart, last) - 1e-9))
    short = window.started_at(jump.time_s + min(shifts) - JUMP_LEAD_S).ended_at(
        max(told) + TAIL_S)
    steps = slice(short.k0 - window.k0, short.k1 - window.k0)
    everywhere = np.ones(short.k1 - short.k0, bool)
    shared = [(forcing_b[steps], offset_b[steps], everywhere, told_b - 1e-9)
              for (forcing_b, offset_b, _), told_b in zip(references, told, strict=True)]
    bound = _solve(short, "detect_then_act", trunk[0][steps], trunk[1][steps], shared,
                   counted=short.times <= jump.time_s + LATER_BY_S + 1e-12, pairs=pairs)
    return JumpBound(replace(jump, told_apart_s=told[0]), bound,
                     tuple((motion, told_b, shift)
                           for (motion, shift), told_b in zip(motions, told, strict=True)))


def mirrored_jump(profile: SpeedProfile, index: int) -> SpeedProfile:
    """The profile whose acceleration jumps the other way, by as much, at the end of segment
    `index` (the next segment lasts as long; a plateau after it stays a plateau, at the speed
    it is reached at): identical to the profile until that jump."""
    before, after = profile.segments[index], profile.segments[index + 1]
    return _with_segment(profile, index + 1, after.duration_s,
                         2.0 * before.accel_rad_s2 - after.accel_rad_s2)


def jump_shifts(profile: SpeedProfile, index: int, period_s: float) -> list[float]:
    """How far the alternatives move the jump at the end of segment `index` (s): SHIFTS_S
    both ways in whole periods (earlier only while the segment still lasts), then LATER_BY_S
    (last: the motion whose jump has not come when the sensors tell)."""
    later = sorted({max(1, round(shift / period_s)) * period_s for shift in SHIFTS_S})
    room = profile.segments[index].duration_s
    return [-shift for shift in reversed(later) if shift < room] + later + [LATER_BY_S]


def cmd_bound(args: argparse.Namespace) -> int:
    from jointsim.io.scenario import build_bench, load_scenario, run_label, shortcut_overrides

    if not 0.0 < args.lead_ms <= 1000.0:
        raise ScenarioError(f"--lead-ms {args.lead_ms:g}: must be in (0, 1000] ms")
    if not 0.0 < args.detection_sigma <= 100.0:
        raise ScenarioError(f"--detection-sigma {args.detection_sigma:g}: must be in (0, 100] "
                            f"standard deviations")
    scenario = load_scenario(args.scenario, shortcut_overrides(joint=args.joint) + args.overrides)
    if scenario.tool.kind != "profile":
        raise ScenarioError(f"{scenario.source} [tool]: the bound needs the tool's motion in "
                            f"advance: kind = \"profile\" (a program decides it during the run)")
    bench = build_bench(scenario)
    bounds = bench_figures(bench, args.lead_ms * 1e-3, args.detection_sigma,
                           args.detect_then_act)
    window = bounds[0]
    print(f"jointsim bound: {run_label(scenario)}  (drivetrain {scenario.drivetrain.name}, "
          f"{window.control_rate_Hz / 1e3:g} kHz ZOH, |v| <= {window.voltage_limit_V:g} V; no "
          f"noise but in unknown_tool's detection; the delay does not matter with "
          f"anticipation, the figures without have the scenario's, "
          f"{bench.run.delay_samples} sample)")
    print(f"  window {window.window_start_s:.4f}-{window.window_end_s:.4f} s: "
          f"{(window.snug_s - window.window_start_s) * 1e3:.1f} ms before snug "
          f"({window.snug_s:.4f} s) to the end of the {REPORTED_UNTIL} (a lower bound of the "
          f"whole R1 window's), starting in exact tracking")
    for bound in bounds:
        print(bound.summary())
    if args.out is not None:
        report = {"scenario": str(scenario.source), "window_start_s": window.window_start_s,
                  "window_end_s": window.window_end_s, "snug_s": window.snug_s,
                  "window_starts_in": "exact tracking at the tool's constant speed",
                  "control_rate_Hz": window.control_rate_Hz,
                  "voltage_limit_V": window.voltage_limit_V, "noise": False,
                  "delay": "irrelevant with anticipation; the causal figure has the scenario's",
                  "delay_samples": bench.run.delay_samples,
                  "figures": [bound.as_json() for bound in bounds]}
        args.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"  wrote {args.out}")
    return EXIT_OK
