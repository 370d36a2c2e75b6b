"""The screw-joint torque law: the torque a real screw gives the tool as a function of its angle.

The law is a component with three methods (`torque`, `slope`, `angle_at_torque`) so that another
joint (alignment zone, yield, a measured torque-angle curve) is a new class, not an edit of the
simulation loop. The two-zone law of the design study is `TwoZoneJoint`.

Compiled controllers evaluate the law inside numba code: a law that has a compiled form gives
`compiled_form()`, a float array [kind, p1, p2, p3] that `law_torque` and `law_slope` evaluate
(kind TWO_ZONE: c, k, theta_snug; kind CONSTANT: c). A law without one still works everywhere:
the controllers then run the same update code as plain Python with the law's own methods
(`python_law`, `compiled.python_twin`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from .compiled import jit
from .errors import ScenarioError
from .params import param
from .units import deg_to_rad


class JointLaw(Protocol):
    """A screw-joint torque law T(theta): theta in rad from the start of rundown, torque in Nm."""

    snug_angle_rad: float

    def torque(self, theta_rad: ArrayLike) -> np.ndarray: ...

    def slope(self, theta_rad: ArrayLike) -> np.ndarray: ...

    def angle_at_torque(self, torque_Nm: float) -> float: ...


@dataclass(frozen=True)
class JointSettings:
    """The `[joint]` section of a scenario: which joint and its targets."""

    name: str = param("hard", choices=("hard", "soft", "stiffest", "custom"),
                      doc="named joint rate (SPEC section 2); 'custom' takes rate_Nm_per_rad")
    final_target_Nm: float = param(50.0, unit="Nm", lo=0.0, hi=1e4, lo_open=True,
                                   doc="final target torque T_final")
    first_target_Nm: float = param(16.0, unit="Nm", lo=0.0, hi=1e4, lo_open=True,
                                   doc="first target torque T_first")
    prevailing_Nm: float = param(None, unit="Nm", lo=0.0, hi=1e4, kind=float,
                                 doc="prevailing (rundown) torque c; default 0.1 T_final")
    rundown_turns: float = param(2.0, unit="rev", lo=0.0, hi=1e3, lo_open=True,
                                 doc="revolutions from start to snug, n_r")
    rate_Nm_per_rad: float = param(None, unit="Nm/rad", lo=0.0, hi=1e6, lo_open=True, kind=float,
                                   doc="joint rate k, only for name = 'custom'")
    screw_inertia_kgm2: float = param(1e-6, unit="kg m^2", lo=0.0, hi=1.0,
                                      doc="inertia J_s of the screw the bench emulates")


@dataclass(frozen=True)
class TwoZoneJoint:
    """The design study's law: constant prevailing torque c up to snug, then linear at rate k.

    T(theta) = c for theta <= theta_snug, and k theta + m beyond, with m = c - k theta_snug.
    """

    prevailing_Nm: float
    rate_Nm_per_rad: float
    snug_angle_rad: float

    @property
    def offset_Nm(self) -> float:
        """m = c - k theta_snug, the intercept of the tightening line."""
        return self.prevailing_Nm - self.rate_Nm_per_rad * self.snug_angle_rad

    def torque(self, theta_rad: ArrayLike) -> np.ndarray:
        theta = np.asarray(theta_rad, dtype=float)
        tight = self.rate_Nm_per_rad * theta + self.offset_Nm
        return np.where(theta <= self.snug_angle_rad, self.prevailing_Nm, tight)

    def slope(self, theta_rad: ArrayLike) -> np.ndarray:
        theta = np.asarray(theta_rad, dtype=float)
        return np.where(theta <= self.snug_angle_rad, 0.0, self.rate_Nm_per_rad)

    def angle_at_torque(self, torque_Nm: float) -> float:
        """The first angle at which the joint gives `torque_Nm` (rad); above c only."""
        if torque_Nm <= self.prevailing_Nm:
            raise ValueError(f"target {torque_Nm} Nm is not above the prevailing torque "
                             f"{self.prevailing_Nm} Nm")
        return (torque_Nm - self.offset_Nm) / self.rate_Nm_per_rad

    def compiled_form(self) -> np.ndarray:
        """[TWO_ZONE, c, k, theta_snug] for `law_torque` / `law_slope`."""
        return np.array([TWO_ZONE, self.prevailing_Nm, self.rate_Nm_per_rad,
                         self.snug_angle_rad])


TWO_ZONE, CONSTANT = 0.0, 1.0
"""Kinds of compiled law forms (the first entry of `compiled_form()`)."""
LAW_FORM_SIZE = 4


def law_form(law: JointLaw) -> np.ndarray | None:
    """The law's compiled form, or None if it has none."""
    form = getattr(law, "compiled_form", None)
    return None if form is None else np.asarray(form(), dtype=float)


def python_law(law: JointLaw) -> dict:
    """For a law without a compiled form: Python stand-ins for `law_torque` and `law_slope`
    (see `compiled.python_twin`), which ignore the form and call the law; {} otherwise."""
    if law_form(law) is not None:
        return {}
    return {"law_torque": lambda form, theta_rad: float(law.torque(theta_rad)),
            "law_slope": lambda form, theta_rad: float(law.slope(theta_rad))}


@jit()
def law_torque(form: np.ndarray, theta_rad: float) -> float:
    """T(theta) (Nm) of a compiled law form: the same arithmetic as the law's `torque`."""
    if form[0] == CONSTANT:
        return form[1]
    prevailing, rate, snug = form[1], form[2], form[3]
    if theta_rad <= snug:
        return prevailing
    return rate * theta_rad + (prevailing - rate * snug)


@jit()
def law_slope(form: np.ndarray, theta_rad: float) -> float:
    """dT/dtheta (Nm/rad) of a compiled law form."""
    if form[0] == CONSTANT or theta_rad <= form[3]:
        return 0.0
    return form[2]


def named_rate_Nm_per_rad(settings: JointSettings, prevailing_Nm: float) -> float:
    """Joint rate k of the named joints of SPEC section 2 (ISO 5393 hard/soft, study bound)."""
    final = settings.final_target_Nm
    rates = {
        "hard": (final - prevailing_Nm) / deg_to_rad(30.0),
        "soft": (final - prevailing_Nm) / deg_to_rad(720.0),
        "stiffest": final / deg_to_rad(10.0),
    }
    if settings.name == "custom":
        if settings.rate_Nm_per_rad is None:
            raise ScenarioError("[joint]: name = 'custom' needs 'rate_Nm_per_rad' (Nm/rad, > 0)")
        return settings.rate_Nm_per_rad
    if settings.rate_Nm_per_rad is not None:
        raise ScenarioError(f"[joint]: 'rate_Nm_per_rad' is only for name = 'custom', "
                            f"not for the named joint '{settings.name}'")
    return rates[settings.name]


def build_joint(settings: JointSettings) -> TwoZoneJoint:
    """The two-zone law for the scenario's joint settings, with the ordering of targets checked."""
    prevailing = settings.prevailing_Nm
    if prevailing is None:
        prevailing = 0.1 * settings.final_target_Nm
    if not prevailing < settings.first_target_Nm < settings.final_target_Nm:
        raise ScenarioError(
            "[joint]: targets must satisfy prevailing_Nm < first_target_Nm < final_target_Nm, got "
            f"{prevailing:g} < {settings.first_target_Nm:g} < {settings.final_target_Nm:g}"
        )
    return TwoZoneJoint(
        prevailing_Nm=prevailing,
        rate_Nm_per_rad=named_rate_Nm_per_rad(settings, prevailing),
        snug_angle_rad=2.0 * math.pi * settings.rundown_turns,
    )


def ideal_torque(law: JointLaw, screw_inertia_kgm2: float, angle_rad: ArrayLike,
                 accel_rad_s2: ArrayLike) -> np.ndarray:
    """T_ideal = J_s dw_t/dt + T(theta_t): the torque a real screw would give the tool (Nm)."""
    return screw_inertia_kgm2 * np.asarray(accel_rad_s2, dtype=float) + law.torque(angle_rad)
