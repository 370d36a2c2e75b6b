"""Conversions used only at the user-facing edges; everything inside is SI."""

import math

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
DEG_TO_RAD = math.pi / 180.0


def rpm_to_rad_s(rpm: float) -> float:
    return rpm * RPM_TO_RAD_S


def rad_to_deg(rad: float) -> float:
    return rad / DEG_TO_RAD


def deg_to_rad(deg: float) -> float:
    return deg * DEG_TO_RAD
