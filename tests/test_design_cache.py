"""The design cache: a cached controller runs bit-identically to a freshly designed one, skips
python-control, and never serves a design made from other inputs or a damaged file."""

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from jointsim.controllers import cache as design_cache
from jointsim.io.runs import run_bench
from jointsim.io.scenario import build_bench, load_scenario

SHORT = ["joint.rundown_turns=0.5", "tool.ramp_up_s=0.02", "tool.pause_s=0.01",
         "tool.second_ramp_s=0.02", "tool.final_hold_s=0.01"]
EXACT = 'run.engine="exact"'


def _trace(bench, scenario):
    return run_bench(scenario, bench).trace


def test_a_cached_design_runs_bit_identically_to_a_fresh_one(tmp_path, monkeypatch):
    scenario = load_scenario(None, SHORT)
    monkeypatch.setenv("JOINTSIM_CACHE_DIR", "off")
    fresh = _trace(build_bench(scenario), scenario)
    monkeypatch.setenv("JOINTSIM_CACHE_DIR", str(tmp_path / "cache"))
    build_bench(scenario)  # designs and stores
    (stored,) = (tmp_path / "cache").iterdir()
    cached_bench = build_bench(scenario)  # loads
    assert cached_bench.controller is not None and stored.name.startswith("lqg-")
    cached = _trace(cached_bench, scenario)
    assert set(fresh.control) == set(cached.control)
    for name in fresh.control:
        assert np.array_equal(fresh.control[name], cached.control[name]), name
    assert np.array_equal(fresh.fine["spring_torque_Nm"], cached.fine["spring_torque_Nm"])


def test_other_inputs_are_other_designs_and_a_damaged_file_is_redesigned(tmp_path, monkeypatch):
    monkeypatch.setenv("JOINTSIM_CACHE_DIR", str(tmp_path))
    scenario = load_scenario(None, SHORT)
    context = build_bench(scenario).controller.context
    params = scenario.controller_params
    key = design_cache.design_key("lqg", params, context)
    assert key != design_cache.design_key("lqg", replace(params, weight_torque_Nm=0.2), context)
    assert key != design_cache.design_key("lqg", params, replace(context, period_s=1e-4))
    (stored,) = tmp_path.iterdir()
    stored.write_bytes(b"not a pickle")
    redesigned = design_cache.cached_controller("lqg", params, context)
    np.testing.assert_array_equal(redesigned.kernel().params,
                                  build_bench(scenario).controller.kernel().params)
    monkeypatch.setenv("JOINTSIM_CACHE_DIR", "off")
    assert design_cache.cache_dir() is None


@pytest.mark.parametrize("controller", ["lqg"])
def test_a_warm_run_does_not_import_python_control(tmp_path, controller):
    code = ("import sys, os\nfrom jointsim.io.scenario import build_bench, load_scenario\n"
            f"build_bench(load_scenario(None, ['controller.name=\"{controller}\"']))\n"
            "print('control' in sys.modules)")
    env = {"JOINTSIM_CACHE_DIR": str(tmp_path), "PATH": "/usr/bin:/bin",
           "HOME": str(tmp_path), "MPLCONFIGDIR": str(tmp_path / "mpl")}
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, timeout=120) for _ in range(2)]
    assert [r.stdout.strip() for r in runs] == ["True", "False"], [r.stderr for r in runs]


def test_a_stored_design_holds_compiled_functions_by_name_not_as_numba_pickles(tmp_path,
                                                                              monkeypatch):
    """Numba's own pickle of a dispatcher recompiles it from scratch when loaded (seconds)."""
    monkeypatch.setenv("JOINTSIM_CACHE_DIR", str(tmp_path))
    scenario = load_scenario(None, SHORT)
    build_bench(scenario)
    (stored,) = tmp_path.iterdir()
    payload = stored.read_bytes()
    assert b"lqg_update" in payload
    assert b"numba.core.serialize" not in payload


def test_a_design_does_not_depend_on_the_processs_blas_threads(tmp_path):
    """The CLI runs one BLAS thread, a Python session the machine's: the full-chain design, whose
    badly conditioned Riccati equations amplify OpenBLAS's thread-dependent rounding (1.8e-8
    relative in its jump filter before the fix), must come out bit-identical in both, and so
    must a run of it."""
    code = ("import hashlib, numpy as np\n"
            "from jointsim.io.runs import run_bench\n"
            "from jointsim.io.scenario import build_bench, load_scenario\n"
            "scenario = load_scenario('models/scenarios/three_mass_two_stage_hard.toml', "
            + repr([*SHORT, EXACT]) + ")\n"
            "bench = build_bench(scenario)\n"
            "torque = run_bench(scenario, bench).trace.fine['spring_torque_Nm']\n"
            "print(hashlib.sha256(bench.controller.kernel_params.tobytes()).hexdigest(),\n"
            "      hashlib.sha256(torque.tobytes()).hexdigest())")
    digests = []
    for threads in ("1", "2"):
        env = {**os.environ, "JOINTSIM_CACHE_DIR": "off", "OPENBLAS_NUM_THREADS": threads,
               "OMP_NUM_THREADS": threads}
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env=env, cwd=Path(__file__).parents[1], timeout=300)
        assert done.returncode == 0, done.stderr
        digests.append(done.stdout.strip())
    assert digests[0] == digests[1]
