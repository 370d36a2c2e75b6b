"""lqg's braking anticipation: the offset's schedule against its definition, and in the loop on
the fast tool profile (noise-free, exact engine) the error it holds and what it buys."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import EARLIER_LQG

from jointsim.controllers.lqg import ANTICIPATION_MEMORY, anticipation_bias
from jointsim.io.runs import run_bench
from jointsim.io.scenario import build_bench, load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "models" / "scenarios"
FAST = SCENARIOS / "two_stage_hard_fast.toml"
QUIET = ["sensors.noise=false", "controller.lqg.current_noise_A=0.05",
         "controller.lqg.angle_noise_rad=1e-5", "controller.lqg.torque_noise_Nm=0.05",
         "run.engine=exact"]


def test_the_offset_waits_for_a_steady_phase_then_ramps_and_ignores_short_flickers():
    """Standing, then turning steadily, then braking: 0 while standing; while turning, 0 for
    the hold time, then down at size per ramp to -size; a flicker of the acceleration shorter
    than the hold does not move it; braking holds it for the hold time, then ramps it back."""
    period, size, hold, ramp = 1e-4, 0.3, 1e-3, 1e-3
    block = np.array([size, 5.0, 3000.0, hold, ramp, 0.0])
    memory = np.zeros(ANTICIPATION_MEMORY)
    phases = [(0.0, 0.0, 10), (40.0, 0.0, 40), (40.0, 5000.0, 3), (40.0, 0.0, 25),
              (30.0, -8000.0, 30)]
    offsets = [anticipation_bias(block, memory, speed, accel, period)
               for speed, accel, samples in phases for _ in range(samples)]
    offsets = np.array(offsets)
    steps = round(hold / period)
    assert np.all(offsets[:10] == 0.0)
    turning = offsets[10:50]
    assert np.all(turning[:steps - 1] == 0.0)
    expected = -np.minimum(size, size * period / ramp * np.arange(1, 40 - steps + 2))
    np.testing.assert_allclose(turning[steps - 1:], expected, atol=1e-12)
    np.testing.assert_allclose(offsets[50:78], -size, atol=1e-12)  # the flicker and after it
    braking = offsets[78:]
    np.testing.assert_allclose(braking[:steps - 1], -size, atol=1e-12)
    assert braking[-1] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(braking) >= -1e-15)


def test_the_speed_term_scales_the_target_and_speed_noise_does_not_restart_the_hold():
    """With the speed term the steady target is -(size + per speed x |speed|): the offset
    ramps to it at that size per ramp, follows the speed while the phase stays steady, and
    speed noise within the steady phase neither restarts the hold nor stops the ramp."""
    period, size, per_speed, hold, ramp = 1e-4, 0.05, 2e-3, 1e-3, 1e-3
    block = np.array([size, 5.0, 3000.0, hold, ramp, per_speed])
    memory = np.zeros(ANTICIPATION_MEMORY)
    rng = np.random.default_rng(1)
    speeds = 50.0 + rng.normal(0.0, 0.5, 60)  # steady at 50 rad/s, with noise
    offsets = np.array([anticipation_bias(block, memory, speed, 0.0, period)
                        for speed in speeds])
    steps = round(hold / period)
    assert np.all(offsets[:steps - 1] == 0.0)
    targets = size + per_speed * np.abs(speeds)
    # ramping: every step is that sample's target size per ramp, until the target is reached
    ramping = np.diff(np.concatenate([[0.0], offsets[steps - 1:steps + 8]]))
    np.testing.assert_allclose(ramping, -targets[steps - 1:steps + 8] * period / ramp,
                               rtol=1e-12)
    np.testing.assert_allclose(offsets[-20:], -targets[-20:], atol=1e-12)
    # braking from there: back to 0 after the hold
    after = [anticipation_bias(block, memory, 50.0, -8000.0, period) for _ in range(40)]
    assert after[steps - 2] == offsets[-1] and after[-1] == pytest.approx(0.0, abs=1e-12)


def test_the_loop_tracks_the_speed_scaled_offset_at_each_steady_speed():
    """At 10 kHz noise-free, before the snug slow-down (650 rpm) and before the 250 rpm stop,
    the error sits below the plain run's by the offset at that speed, size + per speed x
    speed, and the error at standstill (the pause) is the plain run's."""
    size, per_speed = 0.07, 0.0012
    runs = {}
    for settings in ((size, per_speed), (0.0, 0.0)):
        scenario = load_scenario(SCENARIOS / "two_stage_hard_10k.toml", QUIET + [
            f"controller.lqg.anticipation_bias_Nm={settings[0]}",
            f"controller.lqg.anticipation_speed_bias_Nms_per_rad={settings[1]}"])
        runs[settings] = run_bench(scenario, build_bench(scenario))
    biased, plain = runs[(size, per_speed)], runs[(0.0, 0.0)]
    profile = plain.bench.profile
    t = plain.trace.fine["time_s"]
    for segment in ("snug slowdown", "first stop"):
        start = profile.segment(segment).start_s
        before = (t > start - 3e-4) & (t <= start)
        speed = abs(float(np.mean(plain.trace.fine["tool_speed_rad_s"][before])))
        offset = biased.trace.torque_error_Nm[before] - plain.trace.torque_error_Nm[before]
        np.testing.assert_allclose(offset, -(size + per_speed * speed), atol=0.02)
    pause = profile.segment("pause")
    late = (t > pause.end_s - 5e-3) & (t <= pause.end_s)
    standing = [np.abs(run.trace.torque_error_Nm[late]).max() for run in (biased, plain)]
    assert standing[0] == pytest.approx(standing[1], abs=0.01)


@pytest.fixture(scope="module")
def fast_runs():
    """The fast profile noise-free with the earlier settings' anticipation and without it: the
    earlier weights and 5-sigma detector the anticipation was built with (the designed ones
    settle more slowly after snug, and hold 0.27-0.28 Nm of the 0.3 when the tool brakes)."""
    runs = {}
    for size in (0.3, 0.0):
        scenario = load_scenario(FAST, QUIET + EARLIER_LQG
                                 + [f"controller.lqg.anticipation_bias_Nm={size}"])
        runs[size] = run_bench(scenario, build_bench(scenario))
    return runs


def test_steady_turning_holds_the_error_at_the_offset_and_the_braking_error_falls(fast_runs):
    """Before the tool brakes at the end of its first stage the error sits 0.3 Nm below the
    plain run's (it tracks the offset), and the error the braking jump drives up after snug is
    lower by about the offset; at standstill (the pause) the error is the same."""
    anticipating, plain = fast_runs[0.3], fast_runs[0.0]
    profile = anticipating.bench.profile
    braking = profile.segment("first stop").start_s
    t = plain.trace.fine["time_s"]
    before = (t > braking - 2e-4) & (t <= braking)
    offset = anticipating.trace.torque_error_Nm[before] - plain.trace.torque_error_Nm[before]
    np.testing.assert_allclose(offset, -0.3, atol=0.02)
    r1 = {size: run.metrics["max_torque_error_after_snug_Nm"] for size, run in fast_runs.items()}
    assert r1[0.3] < r1[0.0] - 0.2
    assert r1[0.3] < 0.5
    pause = profile.segment("pause")
    late = (t > pause.end_s - 5e-3) & (t <= pause.end_s)
    standing = [np.abs(run.trace.torque_error_Nm[late]).max() for run in (anticipating, plain)]
    assert standing[0] == pytest.approx(standing[1], abs=0.01)

