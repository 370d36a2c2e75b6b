"""R0 (torque error before snug) on a hand-made trace, against a plain loop over the samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jointsim.results.metrics import (
    compute_metrics,
    pass_rate_lower_bound,
    worst_error_from_snug_ms,
)
from jointsim.results.trace import Trace
from jointsim.tools.profile import SpeedProfile

SNUG_S = 0.4  # end of the "snug slowdown" segment of the profile below
T_FINAL = 50.0  # Nm: the R0 limit is 0.5 Nm


def _trace(error_Nm: np.ndarray, t: np.ndarray) -> tuple[Trace, SpeedProfile]:
    profile = SpeedProfile([("ramp up", 0.2, 0.0, 10.0), ("rundown", 0.1, 10.0, 10.0),
                            ("snug slowdown", 0.1, 10.0, 5.0), ("first stage", 0.2, 5.0, 5.0),
                            ("pause", 0.1, 0.0, 0.0), ("second stage", 0.3, 5.0, 5.0)])
    ideal = np.full_like(t, 5.0)
    zeros = np.zeros_like(t)
    fine = {"time_s": t, "tool_angle_rad": zeros, "tool_speed_rad_s": zeros,
            "tool_accel_rad_s2": zeros, "motor_angle_rad": (ideal + error_Nm) / 750.0,
            "motor_speed_rad_s": zeros, "current_A": zeros, "voltage_V": zeros,
            "spring_torque_Nm": ideal + error_Nm, "ideal_torque_Nm": ideal}
    control = {"time_s": t, "voltage_command_V": zeros}
    return Trace(fine=fine, control=control, control_index=np.arange(len(t)),
                 qpos=np.zeros((len(t), 2)), events=profile.events()), profile


def _max_before_snug(t: np.ndarray, error: np.ndarray) -> float:
    """The R0 figure by hand: the largest |error| of the samples strictly before snug."""
    peak = 0.0
    for time_s, e in zip(t, error, strict=True):
        if time_s < SNUG_S:
            peak = max(peak, abs(e))
    return peak


@pytest.mark.parametrize("burst_Nm, passes", [(0.3, True), (-0.7, False)])
def test_r0_is_the_largest_error_before_snug(burst_Nm, passes):
    t = np.arange(10001) * 1e-4
    rng = np.random.default_rng(3)
    error = 0.05 * rng.standard_normal(t.size)
    error[(t > 0.1) & (t < 0.102)] = burst_Nm   # before snug: counts for R0
    error[(t >= 0.45) & (t < 0.46)] = 4.0        # after snug: R1's business, not R0's
    trace, profile = _trace(error, t)
    m = compute_metrics(trace, profile, T_FINAL, 750.0, 300.0)
    expected = _max_before_snug(t, error)
    assert expected == pytest.approx(abs(burst_Nm))
    assert m["max_torque_error_before_snug_Nm"] == pytest.approx(expected, abs=1e-12)
    assert m["R0_pass"] is passes
    assert m["max_torque_error_after_snug_Nm"] == pytest.approx(4.0)  # R1 unaffected


def test_r0_fails_on_an_incomplete_run_and_needs_samples_before_snug():
    t = np.arange(10001) * 1e-4
    trace, profile = _trace(np.zeros_like(t), t)
    trace.status = "diverged"
    assert compute_metrics(trace, profile, T_FINAL, 750.0, 300.0)["R0_pass"] is False
    late = t[t >= SNUG_S]
    trace, profile = _trace(np.zeros_like(late), late)
    m = compute_metrics(trace, profile, T_FINAL, 750.0, 300.0)
    assert math.isnan(m["max_torque_error_before_snug_Nm"]) and m["R0_pass"] is False


def _first_peak_time(t: np.ndarray, error: np.ndarray, inside) -> float:
    """By hand: the first instant where |error| is largest among the samples `inside` admits."""
    best, when = -1.0, math.nan
    for time_s, e in zip(t, error, strict=True):
        if inside(time_s) and abs(e) > best:
            best, when = abs(e), time_s
    return when


def test_the_worst_errors_are_placed_where_a_plain_loop_finds_them():
    t = np.arange(10001) * 1e-4
    error = 0.05 * np.random.default_rng(5).standard_normal(t.size)
    error[(t > 0.1) & (t < 0.102)] = -0.45
    error[(t >= 0.55) & (t < 0.56)] = 1.5        # the first stage: after snug, the tool turns
    trace, profile = _trace(error, t)
    m = compute_metrics(trace, profile, T_FINAL, 750.0, 300.0)
    assert m["snug_s"] == pytest.approx(SNUG_S)
    before = _first_peak_time(t, error, lambda s: s < SNUG_S)
    after = _first_peak_time(t, error, lambda s: SNUG_S <= s < 0.6)
    assert 0.1 < before < 0.1002 and 0.55 <= after < 0.5502
    assert m["max_torque_error_before_snug_at_s"] == before
    assert m["max_torque_error_after_snug_at_s"] == after
    assert worst_error_from_snug_ms(m, "before") == pytest.approx(1e3 * (before - SNUG_S))
    assert math.isnan(worst_error_from_snug_ms({"max_torque_error_after_snug_Nm": 0.1}, "after"))


def test_pass_rate_bound_is_the_rate_at_which_so_many_passes_are_unlikely():
    from scipy.stats import binom

    # Every seed passing: the rate whose n-th power is 5 %.
    for runs in (5, 400):
        assert pass_rate_lower_bound(runs, runs) == pytest.approx(0.05 ** (1 / runs), rel=1e-12)
    # Some failing: at the bound, `passes` or more happen 5 % of the time, and more often at
    # any higher rate.
    for passes, runs in ((386, 400), (3, 10), (1, 2)):
        bound = pass_rate_lower_bound(passes, runs)
        assert binom.sf(passes - 1, runs, bound) == pytest.approx(0.05, rel=1e-9)
        assert binom.sf(passes - 1, runs, bound + 1e-3) > 0.05
    assert pass_rate_lower_bound(0, 7) == 0.0
    with pytest.raises(ValueError, match="passes must be in"):
        pass_rate_lower_bound(5, 4)


def test_pass_rate_bound_covers_the_true_rate_in_at_least_95_percent_of_campaigns():
    rng = np.random.default_rng(7)
    true_rate, runs = 0.97, 100
    campaigns = rng.binomial(runs, true_rate, size=2000)
    covered = np.mean([pass_rate_lower_bound(int(k), runs) <= true_rate for k in campaigns])
    assert covered >= 0.95
