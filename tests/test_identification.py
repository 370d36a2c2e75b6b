"""The motor fit (controllers/identification.py) against a bench integrated by solve_ivp with
known parameters, and in the loop: lqg designed 10 % off recovers the plant's parameters and
most of its accuracy, behind a gear the circuit alone gives k_m, R and L, on a chain whose rotor
the transducer loads it measures J_m, and it is the same whatever the run's chunking."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
from conftest import EARLIER_LQG

from jointsim.controllers.chain import BenchChain
from jointsim.controllers.identification import (
    CIRCUIT_FITTED,
    FITTED,
    applied_voltages,
    fit_motor,
)
from jointsim.controllers.lqg import FIT_QUIETENED
from jointsim.engines.simulation import simulate
from jointsim.io.runs import run_bench
from jointsim.io.scenario import build_bench, load_scenario
from jointsim.studies.sweep import redesign

PERIOD_S = 1e-4
TRUE = {"rotor_inertia_kgm2": 1.5e-3, "torque_constant_Nm_per_A": 0.8, "resistance_ohm": 0.7,
        "inductance_H": 3e-3}
FRICTION_NMS, SPRING_NM_PER_RAD = 2e-3, 600.0
WORST_CORNER = {"rotor_inertia_kgm2": 1.1, "torque_constant_Nm_per_A": 0.9}
DRIVETRAINS = Path(__file__).parents[1] / "models" / "drivetrains"
GEAR_STAGE = DRIVETRAINS / "gear_stage" / "gear_stage.xml"
THREE_MASS = DRIVETRAINS / "three_mass" / "three_mass.xml"
THREE_MASS_SCENARIO = DRIVETRAINS.parent / "scenarios" / "three_mass_two_stage_hard.toml"
# The earlier default weights: the worst corner misses R1 with them until the fit (the weights
# of now, from jointsim design, meet it there without: 0.44 Nm).
TEN_KHZ_DELAYED = ["run.control_rate_Hz=10000", "run.delay_samples=1", 'run.engine="exact"',
                   *EARLIER_LQG]


def _held_voltage_history(rhs, states: int, transducer_Nm, delay_samples: int, n: int,
                          seed: int) -> np.ndarray:
    """Rows [t, i, theta, w, T, command] of the bench `rhs(t, z, volts)` (z = [i, theta, w,
    ...], from rest) driven by random voltages held over each period (applied one period late
    with a delay): the continuous equations by solve_ivp, the transducer's torque
    `transducer_Nm(t, z)`, then the default sensor noise on i and T."""
    rng = np.random.default_rng(seed)
    applied = 40.0 * rng.standard_normal(n) + np.linspace(0.0, 60.0, n)
    z = [np.zeros(states)]
    for k in range(n - 1):
        z.append(scipy.integrate.solve_ivp(
            rhs, (k * PERIOD_S, (k + 1) * PERIOD_S), z[-1], args=(applied[k],),
            rtol=1e-10, atol=1e-12).y[:, -1])
    z = np.array(z)
    t = np.arange(n) * PERIOD_S
    commands = np.concatenate([applied[delay_samples:], np.zeros(delay_samples)])
    return np.column_stack([t, z[:, 0] + 0.05 * rng.standard_normal(n), z[:, 1], z[:, 2],
                            transducer_Nm(t, z) + 0.05 * rng.standard_normal(n), commands])


def _bench_history(delay_samples: int, n: int = 3000, seed: int = 1) -> np.ndarray:
    """`_held_voltage_history` of a motor behind a spring to a tool that accelerates."""
    J, K, R, L = (TRUE[name] for name in FITTED)

    def rhs(t, z, volts):
        i, theta, w = z
        twist = theta - 30.0 * t**2
        return [(volts - R * i - K * w) / L, w,
                (K * i - FRICTION_NMS * w - SPRING_NM_PER_RAD * twist) / J]

    def spring_torque(t, z):
        return SPRING_NM_PER_RAD * (z[:, 1] - 30.0 * t**2)

    return _held_voltage_history(rhs, 3, spring_torque, delay_samples, n, seed)


@pytest.mark.parametrize("delay", [0, 1])
def test_the_fit_recovers_the_parameters_of_an_independently_integrated_bench(delay):
    fit = fit_motor(_bench_history(delay), PERIOD_S, delay, 1e3, FRICTION_NMS, window=5)
    for name, value, error in zip(FITTED, fit.values, fit.relative_errors, strict=True):
        assert error < 0.02, name
        assert abs(value / TRUE[name] - 1.0) < max(4.0 * error, 2e-3), name


def test_the_circuit_alone_gives_k_m_r_l_and_reads_the_speed_after_the_gear():
    """Where the rotor's load is not measured, the circuit equation with k_m a third unknown:
    the same independently integrated bench, J_m not fitted; the motor speed measured on a
    joint behind a gear of ratio n is the motor's / n, so the same history read as geared
    gives k_m / n."""
    history = _bench_history(1)
    fit = fit_motor(history, PERIOD_S, 1, 1e3, FRICTION_NMS, window=5, load_measured=False)
    assert fit.names == CIRCUIT_FITTED and "rotor_inertia_kgm2" not in fit.as_parameters()
    for name, value, error in zip(fit.names, fit.values, fit.relative_errors, strict=True):
        assert error < 0.02, name
        assert abs(value / TRUE[name] - 1.0) < max(4.0 * error, 2e-3), name
    geared = fit_motor(history, PERIOD_S, 1, 1e3, FRICTION_NMS, window=5, load_measured=False,
                       gear_ratio=4.0)
    assert geared.values[0] == pytest.approx(fit.values[0] / 4.0, rel=1e-12)
    assert geared.values[1:] == fit.values[1:]


def _chain_history(n: int = 3000, seed: int = 2) -> tuple[np.ndarray, float, float]:
    """`_held_voltage_history` (delay 1) of a rotor tied by a transducer (stiffness, damping)
    to a flange that a spring ties to the accelerating tool; the transducer reads its own
    stiffness x twist. Returns (history, the rotor's inertia, the flange's)."""
    J, K, R, L = (TRUE[name] for name in FITTED)
    J_f, k_tr, d_tr = 4e-4, 2e4, 0.5

    def rhs(t, z, volts):
        i, theta, w, flange, w_f = z
        coupling = k_tr * (theta - flange) + d_tr * (w - w_f)
        spring = SPRING_NM_PER_RAD * (flange - 30.0 * t**2)
        return [(volts - R * i - K * w) / L, w, (K * i - FRICTION_NMS * w - coupling) / J,
                w_f, (coupling - spring) / J_f]

    def transducer_torque(t, z):
        return k_tr * (z[:, 1] - z[:, 3])

    return _held_voltage_history(rhs, 5, transducer_torque, 1, n, seed), J, J_f


def test_where_the_transducer_loads_the_rotor_the_fit_measures_it_and_adds_the_lumped_masses():
    """A chain rotor - transducer - flange - spring - tool: the rotor equation with the
    transducer's torque gives the rotor's inertia; the two-mass J_m that lumps the flange
    with it is that plus the flange's."""
    history, rotor, flange = _chain_history()
    fit = fit_motor(history, PERIOD_S, 1, 1e3, FRICTION_NMS, window=5,
                    lumped_inertia_kgm2=flange)
    assert fit.names == FITTED
    assert fit.values[0] == pytest.approx(rotor + flange, rel=0.01)
    for name, value in zip(FITTED[1:], fit.values[1:], strict=True):
        assert value == pytest.approx(TRUE[name], rel=0.01), name


def test_which_chains_have_their_rotor_loaded_by_the_transducer():
    """three_mass's transducer is the coupling at the rotor (the flange, 3e-4 kg m^2 in its
    MJCF, is lumped beyond it); gear_stage's sits behind the gear mesh."""
    three = BenchChain.from_drivetrain(build_bench(load_scenario(THREE_MASS)).drivetrain)
    gear = BenchChain.from_drivetrain(build_bench(load_scenario(GEAR_STAGE)).drivetrain)
    assert three.rotor_loaded_by_transducer and not gear.rotor_loaded_by_transducer
    assert three.lumped_inertia_kgm2 == pytest.approx(3e-4, rel=1e-9)


def test_on_three_mass_the_fit_finds_j_m_and_the_corner_runs_as_the_nominal_design():
    """lqg on three_mass (its scenario: the design on the full chain, 20 kHz, delay 1)
    designed with J_m 10 % low: the fit measures the lumped J_m within 2 %, and the run then
    scores as the design on the true parameters does, where without the fit it is 0.1 Nm
    worse."""
    corner = {"rotor_inertia_kgm2": 0.9, "resistance_ohm": 1.1, "inductance_H": 1.1,
              "torque_constant_Nm_per_A": 1.1}
    r1 = {}
    for label, identify_s, factors in (("nominal", 0.05, {}), ("fixed", 0.0, corner),
                                       ("fitted", 0.05, corner)):
        scenario = load_scenario(THREE_MASS_SCENARIO, overrides=[
            'run.engine="exact"', f"controller.lqg.identify_s={identify_s}"])
        bench = build_bench(scenario)
        truth = bench.drivetrain.parameters()
        if factors:
            redesign(bench, scenario.controller, scenario.controller_params, factors)
        metrics = run_bench(scenario, bench).metrics
        r1[label] = metrics["max_torque_error_after_snug_Nm"]
    assert metrics["identification"] == "applied"
    for name in FITTED:
        assert metrics[f"identified_{name}"] == pytest.approx(getattr(truth, name), rel=0.02)
    assert abs(r1["fitted"] - r1["nominal"]) < 0.02
    assert r1["fixed"] > r1["nominal"] + 0.1


def test_the_fit_reads_the_commands_with_the_computation_delay():
    history = _bench_history(1)
    wrong = fit_motor(history, PERIOD_S, 0, 1e3, FRICTION_NMS, window=5)
    assert abs(wrong.values[3] / TRUE["inductance_H"] - 1.0) > 0.05


def test_applied_voltages_are_clamped_and_delayed():
    held = applied_voltages(np.array([10.0, 500.0, -500.0]), 1, 300.0)
    assert np.isnan(held[0]) and held[1:].tolist() == [10.0, 300.0]


def test_too_short_a_history_gives_no_fit():
    assert fit_motor(_bench_history(0, n=30), PERIOD_S, 0, 1e3, FRICTION_NMS, 10) is None


def _designed_off(overrides=()):
    """The 10 kHz delayed bench with lqg designed at the worst corner, and its scenario."""
    scenario = load_scenario(overrides=[*TEN_KHZ_DELAYED, *overrides])
    bench = build_bench(scenario)
    redesign(bench, scenario.controller, scenario.controller_params, WORST_CORNER)
    return scenario, bench


def _corner_run(identify_s: float):
    return run_bench(*_designed_off([f"controller.lqg.identify_s={identify_s}"]))


def test_lqg_designed_off_fits_the_plant_and_meets_r1_at_the_worst_corner():
    fixed, fitted = _corner_run(0.0).metrics, _corner_run(0.05).metrics
    truth = build_bench(load_scenario()).drivetrain.parameters()
    assert fitted["identification"] == "applied" and "identification" not in fixed
    for name in FITTED:
        assert fitted[f"identified_{name}"] == pytest.approx(getattr(truth, name), rel=0.02)
    assert fixed["max_torque_error_after_snug_Nm"] > 0.5
    assert fitted["max_torque_error_after_snug_Nm"] < 0.5


def test_behind_a_gear_the_circuit_fit_finds_the_motor_and_rescues_the_worst_corner():
    """gear_stage (ratio 4, compliant mesh: the full-chain design) at 10 kHz with the delay,
    lqg designed at its worst corner: the circuit fit finds k_m, R and L of the file's motor
    within 2 %, leaves J_m as believed, and the redesign brings R1 from above 0.5 Nm to
    below."""
    corner = {"rotor_inertia_kgm2": 1.1, "resistance_ohm": 1.1, "inductance_H": 0.9,
              "torque_constant_Nm_per_A": 0.9}
    runs = {}
    for identify_s in (0.0, 0.05):
        scenario = load_scenario(GEAR_STAGE, overrides=[
            *TEN_KHZ_DELAYED, f"controller.lqg.identify_s={identify_s}"])
        bench = build_bench(scenario)
        truth = bench.drivetrain.parameters()
        redesign(bench, scenario.controller, scenario.controller_params, corner)
        runs[identify_s] = run_bench(scenario, bench).metrics
    fitted = runs[0.05]
    assert fitted["identification"] == "applied"
    assert "identified_rotor_inertia_kgm2" not in fitted
    for name in CIRCUIT_FITTED:
        assert fitted[f"identified_{name}"] == pytest.approx(getattr(truth, name), rel=0.02)
    assert runs[0.0]["max_torque_error_after_snug_Nm"] > 0.5
    assert fitted["max_torque_error_after_snug_Nm"] < 0.5


def test_the_redesign_does_not_depend_on_how_the_run_is_chunked():
    whole = simulate(_designed_off()[1])
    streamed = simulate(_designed_off()[1], listener=lambda chunk: None, chunk_samples=70)
    assert whole.extra["adaptation"]["identification"] == "applied"
    for key, values in whole.control.items():
        np.testing.assert_array_equal(values, streamed.control[key], err_msg=key)


def test_an_adaptation_lasts_one_run():
    bench = _designed_off(["sensors.noise=false"])[1]
    designed = bench.controller.kernel_params.copy()
    first, second = simulate(bench), simulate(bench)
    assert first.extra["adaptation"]["identification"] == "applied"
    np.testing.assert_array_equal(bench.controller.kernel_params, designed)
    np.testing.assert_array_equal(first.fine["spring_torque_Nm"], second.fine["spring_torque_Nm"])


def test_a_fit_that_confirms_the_design_keeps_it():
    scenario = load_scenario(overrides=TEN_KHZ_DELAYED)
    kept = simulate(build_bench(scenario))
    without = simulate(build_bench(load_scenario(overrides=[*TEN_KHZ_DELAYED,
                                                            "controller.lqg.identify_s=0"])))
    assert kept.extra["adaptation"]["identification"].startswith("confirmed")
    np.testing.assert_array_equal(kept.fine["spring_torque_Nm"], without.fine["spring_torque_Nm"])


QUIET = {"voltage_psd": 0.03, "disturbance_psd": 30.0, "jump_filter_voltage_psd": 1e-3,
         "jump_filter_disturbance_psd": 30.0}
"""Filters that hardly allow for a model error: three_mass's torque seen sooner
(controllers/README.md: filters of the fitted motor)."""


def _three_mass_corner(**params) -> dict:
    """three_mass (its scenario, 20 kHz, delay 1) designed with J_m 10 % low and R 10 % high,
    with the scenario's lqg parameters changed to `params` (its filters of the fitted motor
    unset unless given)."""
    scenario = load_scenario(THREE_MASS_SCENARIO, overrides=['run.engine="exact"'])
    unset = {f"fitted_{name}": None for name in FIT_QUIETENED}
    scenario = replace(scenario, controller_params=replace(scenario.controller_params,
                                                           **{**unset, **params}))
    bench = build_bench(scenario)
    redesign(bench, scenario.controller, scenario.controller_params,
             {"rotor_inertia_kgm2": 0.9, "resistance_ohm": 1.1})
    return run_bench(scenario, bench).metrics


def test_quiet_filters_need_the_fit_and_then_see_the_chains_torque_sooner():
    """Quiet filters from the start do not survive the corner; switched in after the fit they
    do, and the error after snug is then smaller than with the design's filters throughout."""
    design = _three_mass_corner()
    after_fit = _three_mass_corner(**{f"fitted_{name}": value for name, value in QUIET.items()})
    throughout = _three_mass_corner(**QUIET)
    assert design["status"] == after_fit["status"] == "completed"
    assert after_fit["identification"] == "applied"
    assert after_fit["max_torque_error_after_snug_Nm"] < \
        design["max_torque_error_after_snug_Nm"] - 0.05
    assert throughout["status"] != "completed" or \
        throughout["max_torque_error_after_snug_Nm"] > 2.0


def test_fitted_filters_apply_the_fit_even_where_it_confirms_the_belief():
    """Quiet filters need the measured motor: a fit within the deadband is applied with them
    (and kept without them, test_a_fit_that_confirms_the_design_keeps_it)."""
    scenario = load_scenario(overrides=[*TEN_KHZ_DELAYED, "controller.lqg.fitted_voltage_psd=1"])
    assert scenario.controller_params.after_fit().voltage_psd == 1.0
    trace = simulate(build_bench(scenario))
    assert trace.extra["adaptation"]["identification"] == "confirmed the believed model: applied"
