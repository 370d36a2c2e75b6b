"""`jointsim size`: a small sizing map end to end (the bound never above the achieved error, the
bound growing with the inductance), the map's cells from hand-made points, bad size files."""

import csv

import pytest
from conftest import SHORT_TIGHTENING, campaign_file

from jointsim.cli import main
from jointsim.studies.size import grids, point_rows, text_map
from jointsim.studies.sweep import parse_sweep

SHORT = SHORT_TIGHTENING


def size_file(tmp_path, head, axes, name="size.toml"):
    return campaign_file(tmp_path / name, "size", head, SHORT, axes)


AXES = [{"key": "motor.rotor_inertia_kgm2", "values": [6e-4, 2.4e-3]},
        {"key": "motor.inductance_H", "values": [1e-3, 4e-3]}]


def test_a_small_sizing_map_with_the_bound_beside_the_error(tmp_path, capsys):
    path = size_file(tmp_path, "margin = 0.2\nbound = true\nengine_check = 0",
                     AXES + [{"key": "run.control_rate_Hz", "values": [10000]}])
    out = tmp_path / "out"
    assert main(["size", str(path), "--out", str(out), "--workers", "2"]) == 0
    printed = capsys.readouterr().out
    assert "points meet R1 with 20% margin" in printed
    assert (out / "size.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "size.csv") as fh:
        points = list(csv.DictReader(fh))
    assert len(points) == 4
    by_motor = {}
    for p in points:
        error, bound = float(p["max_error_Nm"]), float(p["bound_Nm"])
        # No controller beats the physical bound (the runs even have sensor noise on).
        assert 0 < bound < error
        assert p["R1_with_margin"] == str(error <= 0.8 * 0.5)
        by_motor[(float(p["motor.rotor_inertia_kgm2"]), float(p["motor.inductance_H"]))] = bound
    # A larger inductance slows the current at the same voltage limit: a larger bound; so does
    # a heavier rotor (more torque to accelerate it at the snug kink).
    for inertia in (6e-4, 2.4e-3):
        assert by_motor[(inertia, 4e-3)] > by_motor[(inertia, 1e-3)]
    for inductance in (1e-3, 4e-3):
        assert by_motor[(2.4e-3, inductance)] > by_motor[(6e-4, inductance)]


def test_map_cells_take_the_best_point_over_the_keys_off_the_map(tmp_path):
    axes = AXES + [{"key": "motor.voltage_limit_V", "values": [150.0, 300.0]},
                   {"key": "run.control_rate_Hz", "values": [10000, 20000]}]
    spec = parse_sweep(size_file(tmp_path, "", axes), "size", {})
    rows = []
    for j in (6e-4, 2.4e-3):
        for lh in (1e-3, 4e-3):
            for v in (150.0, 300.0):
                for rate in (10000, 20000):
                    error = 1000 * j + 10 * lh + (0.1 if v == 150.0 else 0.0) + \
                        (0.05 if rate == 10000 else 0.0)
                    rows.append({"role": "run", "status": "completed", "run_id": "x",
                                 "max_torque_error_after_snug_Nm": error,
                                 "motor.rotor_inertia_kgm2": j, "motor.inductance_H": lh,
                                 "motor.voltage_limit_V": v, "run.control_rate_Hz": rate})
    rows.append({"role": "engine_check", "status": "completed", "run_id": "y"})
    keys = [a["key"] for a in axes]
    points = point_rows(rows, keys, 0.5, 0.2)
    assert len(points) == 16
    xs, ys, panels = grids(points, spec, keys[:2], "run.control_rate_Hz")
    assert xs == [6e-4, 2.4e-3] and ys == [1e-3, 4e-3] and len(panels) == 2
    title, fields = panels[1]
    assert "run.control_rate_Hz = 20000" in title and "best over motor.voltage_limit_V" in title
    # Best over v_max: the 300 V point, at 20 kHz no extra error.
    assert fields["max_error_Nm"][1, 0] == pytest.approx(1000 * 6e-4 + 10 * 4e-3)
    assert fields["max_error_Nm"][0, 1] == pytest.approx(1000 * 2.4e-3 + 10 * 1e-3)
    text = text_map(xs, ys, panels, keys[:2], 0.5, 0.2)
    cells = [line for line in text.splitlines() if line.lstrip().startswith("0.00")]
    assert len(cells) == 4 and not any("*" in line for line in cells)  # all above 0.4 Nm
    assert "0.640" in text and "0.690" in text  # the 20 kHz and 10 kHz best at (6e-4, 4e-3)
    # No bound was computed: no panel's title announces one (the second's did, a cell's NaN
    # bound having taken the name of the flag).
    titles = [line for line in text.splitlines() if line.startswith("max |T_m")]
    assert len(titles) == 2 and not any("[bound]" in line for line in titles)


@pytest.mark.parametrize("head, text", [
    ('mode = "random"\nsamples = 4', "'mode' must be grid"),
    ("margin = 1.5", "'margin' = 1.5 must be in [0, 1)"),
    ('map = ["motor.inductance_H", "run.seed"]', "'map' must name two different swept keys"),
    ("bound = 1", "'bound' must be"),
])
def test_bad_size_files_are_refused(tmp_path, capsys, head, text):
    path = size_file(tmp_path, head, AXES)
    assert main(["size", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert text in err and str(path) in err, err
