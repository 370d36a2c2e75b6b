"""jointsim capability: the ISO 5393 figures, the seeded scatter and the command."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from conftest import EARLIER_LQG

from jointsim.cli import main
from jointsim.io.scenario import MODELS_DIR, load_scenario
from jointsim.studies.capability import (
    Scatter,
    Tightening,
    capability_figures,
    draws,
    mean_shift,
    plan,
    report,
    run_tightening,
)

PROGRAM_SCENARIO = MODELS_DIR / "scenarios" / "two_stage_program.toml"
"""The two-stage program on the ideal speed-source tool: about 0.3 s a tightening (hard)."""


def test_cm_cmk_against_hand_computed_values():
    # 49, 50, 51, 52: mean 50.5; squares of deviations 2.25 + 0.25 + 0.25 + 2.25 = 5,
    # s = sqrt(5 / 3) = 1.290994; tolerance 45..55: Cm = 10 / (6 s) = 1.290994,
    # Cmk = min(4.5, 5.5) / (3 s) = 4.5 / 3.872983 = 1.161895
    f = capability_figures([49.0, 50.0, 51.0, 52.0], 45.0, 55.0)
    assert f["n"] == 4 and f["mean_Nm"] == pytest.approx(50.5, abs=1e-12)
    assert f["std_Nm"] == pytest.approx(1.290994, abs=1e-6)
    assert f["Cm"] == pytest.approx(1.290994, abs=1e-6)
    assert f["Cmk"] == pytest.approx(1.161895, abs=1e-6)
    # off centre below: 46, 47, 48 -> mean 47, s = 1, Cmk = (47 - 45) / 3 = 0.666667
    low = capability_figures([46.0, 47.0, 48.0], 45.0, 55.0)
    assert low["Cm"] == pytest.approx(10.0 / 6.0) and low["Cmk"] == pytest.approx(2.0 / 3.0)


def test_mean_shift_and_report_against_hand_computed_values():
    # hard 51, 52 (mean 51.5), soft 49, 50 (mean 49.5): shift 2 Nm, 2 / 50.5 = 3.960396 %
    assert mean_shift(51.5, 49.5)["mean_shift_Nm"] == pytest.approx(2.0)
    assert mean_shift(51.5, 49.5)["mean_shift_pct"] == pytest.approx(3.960396, abs=1e-6)
    rows = [{"joint": j, "where": w, "status": "completed", "peak_torque_Nm": v}
            for j, w, v in [("hard", "bench", 51.0), ("hard", "bench", 52.0),
                            ("soft", "bench", 49.0), ("soft", "bench", 50.0),
                            ("hard", "ideal", 50.0), ("hard", "ideal", 51.0),
                            ("soft", "ideal", 49.0), ("soft", "ideal", 50.0)]]
    rows.append({"joint": "soft", "where": "ideal", "status": "failed", "reason": "x"})
    summary = report(rows, 45.0, 55.0)
    # every pair has s = sqrt(0.5) = 0.707107: Cm = 10 / 4.242641 = 2.357023
    assert summary["figures"]["soft"]["ideal"]["failed"] == 1
    assert summary["figures"]["soft"]["ideal"]["n"] == 2
    assert summary["figures"]["hard"]["bench"]["Cm"] == pytest.approx(2.357023, abs=1e-6)
    # bench hard mean 51.5 vs ideal 50.5: +1; Cmk bench hard 3.5 / 2.12132 = 1.649916,
    # ideal hard 4.5 / 2.12132 = 2.121320 -> -0.471405
    moved = summary["bench_minus_ideal"]
    assert moved["hard"]["mean_Nm"] == pytest.approx(1.0)
    assert moved["hard"]["Cmk"] == pytest.approx(-0.471405, abs=1e-6)
    # shifts: bench 2 Nm, ideal 1 Nm (50.5 - 49.5) -> +1 Nm
    assert moved["mean_shift"]["mean_shift_Nm"] == pytest.approx(1.0)


def test_the_scatter_is_seeded_and_has_the_configured_spread():
    scatter = Scatter(transducer_noise_Nm=0.3, latency_jitter_s=5e-5, speed_variation_pct=3.0)
    first = [draws(7, "hard", k, scatter, 2e-4) for k in range(2000)]
    again = [draws(7, "hard", k, scatter, 2e-4) for k in range(2000)]
    other = [draws(8, "hard", k, scatter, 2e-4) for k in range(2000)]
    assert first == again and first != other
    assert first[:5] != [draws(7, "soft", k, scatter, 2e-4) for k in range(5)]
    offsets = np.array([d["offset_Nm"] for d in first])
    speeds = np.array([d["speed_factor"] for d in first])
    latency = np.array([d["latency_s"] for d in first])
    # 2000 normal draws: the sample s is within 5 % (3.2 sigma) of the configured one
    assert np.std(offsets, ddof=1) == pytest.approx(0.3, rel=0.05)
    assert np.std(speeds - 1.0, ddof=1) == pytest.approx(0.03, rel=0.05)
    assert np.std(latency, ddof=1) == pytest.approx(5e-5, rel=0.05)
    assert abs(np.mean(offsets)) < 4 * 0.3 / math.sqrt(2000) and latency.min() >= 0.0


def _rows(scenario, offsets, seed=1):
    return [run_tightening(Tightening(scenario, "hard", "bench", k, seed, off, 2e-4, 1.0))
            for k, off in enumerate(offsets)]


def test_a_transducer_offset_moves_the_true_peak_torque_by_minus_itself():
    # the program shuts off when reading = true torque + offset reaches its target, so the
    # true torque at shut-off (and the overshoot after it, the same motion) moves by -offset;
    # plus the difference of the bench's emulation errors at the two peaks (0.15-0.29 Nm each
    # with lqg's jump detector, which acts on the shut-off's jump a sample sooner or later)
    scenario = load_scenario(PROGRAM_SCENARIO, EARLIER_LQG)  # the errors above are theirs
    base, low, high = _rows(scenario, [0.0, -1.5, 1.0])
    assert low["peak_torque_Nm"] - base["peak_torque_Nm"] == pytest.approx(1.5, abs=0.15)
    assert high["peak_torque_Nm"] - base["peak_torque_Nm"] == pytest.approx(-1.0, abs=0.15)
    assert low["status"] == "completed" and base["program_result"] == "OK"


def test_the_peak_torque_scatters_as_the_transducer_noise_on_a_cheap_tool():
    scenario = load_scenario(PROGRAM_SCENARIO)
    scatter = Scatter(transducer_noise_Nm=0.5, latency_jitter_s=0.0, speed_variation_pct=0.0)
    tasks = [t for t in plan(scenario, scatter, 14, seed=3) if t.joint == "hard"]
    rows = [run_tightening(t) for t in tasks]
    peaks = np.array([r["peak_torque_Nm"] for r in rows])
    offsets = np.array([t.offset_Nm for t in tasks])
    # the peaks are (a constant) - offset, plus the bench's own sensor noise (a few 0.01 Nm)
    assert np.std(peaks, ddof=1) == pytest.approx(np.std(offsets, ddof=1), rel=0.1)
    assert np.corrcoef(peaks, offsets)[0, 1] < -0.99
    again = run_tightening(tasks[0])  # the same tightening again: bit-identical
    assert {**again, "wall_time_s": 0} == {**rows[0], "wall_time_s": 0}


@pytest.mark.parametrize("key,value", [("transducer_noise_Nm", -0.1),
                                       ("speed_variation_pct", 80.0),
                                       ("latency_jitter_s", "fast"), ("jitter", 1.0)])
def test_bad_capability_values_are_refused_with_the_field_named(tmp_path, capsys, key, value):
    text = PROGRAM_SCENARIO.read_text().replace('"programs/', f'"{MODELS_DIR}/programs/')
    text = text.replace('"../test_joint.xml"', f'"{MODELS_DIR}/test_joint.xml"')
    path = tmp_path / "bad.toml"
    path.write_text(text + f"\n[capability]\n{key} = {json.dumps(value)}\n")
    assert main(["capability", str(path), "--runs", "3", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "[capability]" in err and key in err and "Traceback" not in err


def test_the_command_writes_its_files_and_resumes(tmp_path, capsys):
    out = tmp_path / "cap"
    args = ["capability", str(PROGRAM_SCENARIO), "--set", "joint.rundown_turns=0.5",
            "--set", "tool.program=" + str(MODELS_DIR / "programs" / "tighten_to_torque.toml"),
            "--runs", "3", "--workers", "1", "--seed", "5", "--out", str(out)]
    assert main(args) == 0
    for name in ("capability.json", "capability.csv", "capability.txt", "capability.png",
                 "results.jsonl"):
        assert (out / name).is_file(), name
    with open(out / "capability.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {r["joint"] for r in rows} == {"hard", "soft"}
    summary = json.loads((out / "capability.json").read_text())
    assert summary["figures"]["hard"]["bench"]["n"] == 3
    assert (out / "capability.png").read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()
    assert main(args) == 0  # resumed: nothing left to run
    assert "6 of 6 tightenings already done" in capsys.readouterr().out


def test_a_tightening_that_cannot_run_is_a_row_with_its_reason(monkeypatch):
    from jointsim.errors import ModelError
    from jointsim.studies import capability

    def broken(scenario):
        raise ModelError(f"no bench for the {scenario.joint.name} joint")

    monkeypatch.setattr(capability, "build_bench", broken)
    task = Tightening(load_scenario(PROGRAM_SCENARIO), "soft", "bench", 4, 1, 0.0, 2e-4, 1.0)
    row = run_tightening(task)
    assert row["status"] == "failed" and row["reason"] == "no bench for the soft joint"
    assert row["run_id"] == "soft-bench-004"
