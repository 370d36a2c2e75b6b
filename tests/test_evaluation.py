"""`jointsim evaluate` in a reduced matrix, its resume after an interruption, determinism, and the
torque-step metrics against an analytic first-order response."""

import csv
import json
import math

import numpy as np
import pytest

from jointsim.cli import main
from jointsim.io.runs import run_scenario
from jointsim.io.scenario import load_scenario
from jointsim.results.metrics import pass_rate_lower_bound
from jointsim.studies.evaluation import (
    CORNERS,
    Case,
    StepSettings,
    build_matrix,
    case_scenario,
    case_values,
    corner_factors,
    corner_label,
    evaluation_base,
    run_case,
    step_response,
)

# A short hard-joint tightening (about 0.15 s simulated per run).
SHORT = ["joint.rundown_turns=0.5", "tool.ramp_up_s=0.02", "tool.pause_s=0.01",
         "tool.second_ramp_s=0.02", "tool.final_hold_s=0.01"]


def evaluate(out, *extra):
    args = ["evaluate", "--controllers", "pid,lqg", "--joints", "hard", "--rates", "20k",
            "--corners", "1", "--seeds", "1", "--no-torque-step", "--out", str(out)]
    for item in SHORT:
        args += ["--set", item]
    return main(args + list(extra))


def read_rows(out):
    return [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]


def test_reduced_matrix_writes_every_row_and_resumes_without_redoing(tmp_path, capsys):
    out = tmp_path / "ev"
    assert evaluate(out) == 0
    printed = capsys.readouterr().out
    rows = read_rows(out)
    assert len(rows) == 6  # 2 controllers x (nominal + 1 corner + 1 seed)
    document = json.loads((out / "evaluate.json").read_text())
    assert len(document["rows"]) == 6 and len(document["worst"]) == 6
    header = (out / "evaluate.csv").read_text().splitlines()[0].split(",")
    for key in ("controller", "joint", "rate_hz", "delay_samples", "condition", "case",
                "diverged", "max_torque_error_after_snug_Nm", "R1_pass", "R2_pass",
                "peak_voltage_V", "voltage_saturation_fraction", "peak_current_A"):
        assert key in header
    assert {r["condition"] for r in document["rows"]} == {"nominal", "model_error", "noise"}
    # Only noise seeds are a sample of tightenings that supports a pass rate.
    rated = {w["condition"] for w in document["worst"] if "R1_pass_rate_lower_bound" in w}
    assert rated == {"noise"}
    # Rows differ in their controller's own keys: lqg's motor fit is a column, empty for pid.
    with open(out / "evaluate.csv", newline="") as fh:
        fits = {(row["controller"], row["identification"]) for row in csv.DictReader(fh)}
    assert fits == {("pid", ""), ("lqg", "applied"), ("lqg", "confirmed the believed model: kept")}
    assert "Ranking" in printed and "lqg" in printed and "model_error" in printed
    by_key = {r["key"]: r for r in rows}
    # The LQG beats the PID on the hard joint by far (the study's ranking).
    lqg = by_key["lqg|hard|20000|1|nominal|exact model, no noise"]
    pid = by_key["pid|hard|20000|1|nominal|exact model, no noise"]
    assert lqg["max_torque_error_after_snug_Nm"] < 0.2 * pid["max_torque_error_after_snug_Nm"]

    # An interruption: the last finished row is lost and a half-written line is left behind.
    lines = (out / "rows.jsonl").read_text().splitlines()
    (out / "rows.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:20])
    assert evaluate(out) == 0
    printed = capsys.readouterr().out
    assert "5 of 6 cases already" in printed
    redone = read_rows_tolerant(out)
    assert len(redone) == 6
    # Same seed, same case: the redone run is bit-identical to the lost one (but its wall time).
    timing = {"wall_time_s", "real_time_factor", "case_wall_time_s"}
    lost = json.loads(lines[-1])
    again = {r["key"]: r for r in redone}[lost["key"]]
    assert {k: v for k, v in again.items() if k not in timing} == \
        {k: v for k, v in lost.items() if k not in timing}


def read_rows_tolerant(out):
    rows = {}
    for line in (out / "rows.jsonl").read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        rows[row["key"]] = row
    return list(rows.values())


def test_another_configuration_is_refused_in_the_same_folder(tmp_path, capsys):
    out = tmp_path / "ev"
    out.mkdir()
    (out / "configuration.json").write_text(json.dumps({"scenario": "something else"}))
    assert evaluate(out) == 2
    assert "different scenario or options" in capsys.readouterr().err


def test_corner_labels_name_sixteen_distinct_model_errors():
    labels = [corner_label(c) for c in CORNERS]
    assert len(set(labels)) == 16
    factors = [tuple(sorted(corner_factors(label).items())) for label in labels]
    assert len(set(factors)) == 16
    assert corner_factors("J_m+10% R-10% L+10% k_m-10%") == {
        "rotor_inertia_kgm2": pytest.approx(1.1), "resistance_ohm": pytest.approx(0.9),
        "inductance_H": pytest.approx(1.1), "torque_constant_Nm_per_A": pytest.approx(0.9)}


def test_matrix_conditions_set_design_noise_and_seed():
    base = evaluation_base(None, SHORT)
    cases = build_matrix(["pid"], ["soft"], [10000.0], [0], ["nominal", "noise"], 0, 2)
    assert [c.case for c in cases] == ["exact model, no noise", "seed 0", "seed 1"]
    nominal, _, second = (case_scenario(base, c) for c in cases)
    assert not nominal.sensors.noise and second.sensors.noise and second.run.seed == 1
    assert nominal.joint.name == "soft" and nominal.run.control_rate_Hz == 10000.0
    assert nominal.run.delay_samples == 0


def test_noise_seeds_from_a_first_seed_are_those_runs_and_another_first_seed_is_refused(
        tmp_path, capsys):
    noise_only = ["--controllers", "lqg", "--conditions", "noise", "--seeds", "2"]
    out = tmp_path / "held-out"
    assert evaluate(out, *noise_only, "--first-seed", "2000") == 0
    rows = {r["case"]: r for r in read_rows(out)}
    assert sorted(rows) == ["seed 2000", "seed 2001"]
    alone = run_scenario(load_scenario(None, SHORT + ["run.seed=2001"])).metrics
    assert rows["seed 2001"]["max_torque_error_after_snug_Nm"] == \
        alone["max_torque_error_after_snug_Nm"]
    printed = capsys.readouterr().out
    passes = [sum(r[f"{req}_pass"] for r in rows.values()) for req in ("R0", "R1")]
    assert f"({passes[0]} and {passes[1]} of 2 seeds)" in printed
    summary = json.loads((out / "evaluate.json").read_text())["worst"][0]
    assert summary["R1_pass_rate_lower_bound"] == pass_rate_lower_bound(passes[1], 2)
    # The same folder with other seeds would mix two evaluations.
    assert evaluate(out, *noise_only) == 2
    assert "different scenario or options" in capsys.readouterr().err
    # Seeds from 0 record what a folder written before --first-seed holds.
    plain, explicit = tmp_path / "plain", tmp_path / "explicit"
    assert evaluate(plain, *noise_only, "--seeds", "1") == 0
    assert evaluate(explicit, *noise_only, "--seeds", "1", "--first-seed", "0") == 0
    assert (plain / "configuration.json").read_text() == \
        (explicit / "configuration.json").read_text()
    assert evaluate(tmp_path / "bad", *noise_only, "--first-seed", "-1") == 2
    assert "--first-seed >= 0" in capsys.readouterr().err


def test_model_error_corners_are_design_factors_not_plant_changes():
    (case,) = build_matrix(["lqg"], ["hard"], [20000.0], [1], ["model_error"], 1, 0)
    values = dict(case_values(case))
    assert values["model_error.rotor_inertia_kgm2"] == pytest.approx(0.9)
    assert values["model_error.torque_constant_Nm_per_A"] == pytest.approx(0.9)
    plain = case_scenario(evaluation_base(None, SHORT), case)
    assert plain.drivetrain == load_scenario(None, SHORT).drivetrain


def test_a_diverging_case_is_a_row_not_a_crash():
    base = evaluation_base(None, SHORT + ['controller.name="pid"',
                                          "controller.pid.kp_V_per_rad=1e5"])
    row = run_case(base, Case("pid", "hard", 20000.0, 1, "nominal", "exact model, no noise"))
    assert row["diverged"] is True and row["status"] == "diverged"
    assert not row["R1_pass"] and row["message"]


def test_bad_options_are_refused_with_a_message(tmp_path, capsys):
    assert main(["evaluate", "--rates", "fast", "--out", str(tmp_path / "x")]) == 2
    assert "--rates" in capsys.readouterr().err
    assert main(["evaluate", "--controllers", "magic", "--out", str(tmp_path / "y")]) == 2
    assert "--controllers" in capsys.readouterr().err
    assert main(["torque-step", "--from", "5", "--to", "5"]) == 2
    assert "--from and --to must differ" in capsys.readouterr().err


def test_step_metrics_of_a_first_order_response():
    tau, settings = 2e-3, StepSettings(from_Nm=10.0, to_Nm=60.0, step_time_s=0.005,
                                       duration_s=0.05)
    t = np.arange(0.0, 0.05, 1e-6)
    y = np.where(t < 0.005, 10.0, 60.0 - 50.0 * np.exp(-(t - 0.005) / tau))
    result = step_response(t, y, settings)
    assert result["rise_time_s"] == pytest.approx(tau * math.log(9.0), rel=1e-3)
    assert result["settling_time_s"] == pytest.approx(tau * math.log(50.0), rel=1e-3)
    assert result["overshoot_pct"] == 0.0
    # An underdamped second-order response: overshoot exp(-pi zeta / sqrt(1 - zeta^2)).
    zeta, wn = 0.3, 2000.0
    wd = wn * math.sqrt(1 - zeta**2)
    s = np.clip(t - 0.005, 0.0, None)
    x = 1 - np.exp(-zeta * wn * s) * (np.cos(wd * s) + zeta / math.sqrt(1 - zeta**2)
                                      * np.sin(wd * s))
    result = step_response(t, 10.0 + 50.0 * x, settings)
    expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert result["overshoot_pct"] == pytest.approx(expected, rel=1e-3)


def test_torque_step_command_prints_the_step_metrics(capsys):
    assert main(["torque-step", "--set", 'controller.name="lqg"', "--duration", "0.03"]) == 0
    printed = capsys.readouterr().out
    assert "rise ms" in printed and "lqg" in printed and "completed" in printed
