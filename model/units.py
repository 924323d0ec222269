"""The Modelica source's unit strings in SI base units: what the FMUs declare and what the planner checks.

Input: unit strings as written in the Modelica source (Modelica/FMI unit
syntax: factors joined by '.', an optional '/' denominator, integer
exponents appended to the symbol, e.g. 'N.m.s/rad', 'kg.m2', 'm/s2').
Output: the SI base-unit exponents of each unit (FMI's <BaseUnit> attributes
kg, m, s, A, K, mol, cd, rad and a factor), the unit of a time derivative, and
why a variable's unit cannot be declared. Used by export/ (the FMUs'
<UnitDefinitions>, export/units.py) and planner/ (its SI-unit check of the
plant's variables, planner/dynamics.py), both downstream of this model layer.
"""
from __future__ import annotations

import math
import re


BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")

# symbol -> (factor, exponents over BASE); enough for mechanics and drives.
_SYMBOLS: dict[str, tuple[float, dict[str, int]]] = {
    "1": (1.0, {}),
    "kg": (1.0, {"kg": 1}),
    "g": (1e-3, {"kg": 1}),
    "m": (1.0, {"m": 1}),
    "mm": (1e-3, {"m": 1}),
    "s": (1.0, {"s": 1}),
    "ms": (1e-3, {"s": 1}),
    "min": (60.0, {"s": 1}),
    "h": (3600.0, {"s": 1}),
    "A": (1.0, {"A": 1}),
    "K": (1.0, {"K": 1}),
    "mol": (1.0, {"mol": 1}),
    "cd": (1.0, {"cd": 1}),
    "rad": (1.0, {"rad": 1}),
    "deg": (math.pi / 180.0, {"rad": 1}),
    "rev": (2.0 * math.pi, {"rad": 1}),
    "N": (1.0, {"kg": 1, "m": 1, "s": -2}),
    "J": (1.0, {"kg": 1, "m": 2, "s": -2}),
    "W": (1.0, {"kg": 1, "m": 2, "s": -3}),
    "Pa": (1.0, {"kg": 1, "m": -1, "s": -2}),
    "Hz": (1.0, {"s": -1}),
    "V": (1.0, {"kg": 1, "m": 2, "s": -3, "A": -1}),
}

_FACTOR = re.compile(r"^([A-Za-z]+|1)(-?\d+)?$")


class UnitError(ValueError):
    """A unit string that these symbols cannot express in SI base units."""


def base_units(unit: str) -> tuple[float, dict[str, int]]:
    """'N.m/rad' -> (1.0, {'kg': 1, 'm': 2, 's': -2, 'rad': -1})."""
    text = unit.strip()
    if not text:
        raise UnitError("empty unit string")
    num, _, den = text.partition("/")
    factor = 1.0
    exps: dict[str, int] = {}
    for part, sign in ((num, 1), (den, -1)):
        if sign < 0 and not den:
            continue
        for token in part.split("."):
            m = _FACTOR.match(token)
            if not m or m.group(1) not in _SYMBOLS:
                raise UnitError(f"unit '{unit}': unknown unit symbol '{token}'")
            f, e = _SYMBOLS[m.group(1)]
            power = sign * int(m.group(2) or 1)
            factor *= f**power
            for k, v in e.items():
                exps[k] = exps.get(k, 0) + v * power
    return factor, {k: v for k, v in exps.items() if v}


def same_unit(declared: str | None, unit: str) -> bool:
    """Whether a declared unit string is `unit` in SI base units ('N.m/rad' and 'kg.m2.s-2.rad-1' alike; no
    parentheses); False for none or one that base_units cannot express."""
    try:
        return declared is not None and base_units(declared) == base_units(unit)
    except UnitError:
        return False


def unit_problems(variables) -> list[str]:
    """Why variables (with .name, .kind, .unit) cannot be declared in the FMUs: no unit (every FMU variable
    has one: the README promises it, and an importer cannot convert or check a value without; a dimensionless
    one is unit="1"), or a unit string that base_units cannot express."""
    problems = []
    for v in variables:
        if not v.unit:
            problems.append(f"{v.kind} '{v.name}' has no unit: every FMU variable needs one "
                            f"(declare unit=..., unit=\"1\" if it is dimensionless)")
            continue
        try:
            base_units(v.unit)
        except UnitError as exc:
            problems.append(f"{v.kind} '{v.name}': {exc}")
    return problems


def derivative_unit(unit: str | None) -> str | None:
    """Unit of der(v) for a variable with `unit`: 'rad' -> 'rad/s', 'rad/s' -> 'rad/s2'."""
    if not unit:
        return None
    if unit == "1":
        return "1/s"
    num, slash, den = unit.partition("/")
    if not slash:
        return f"{unit}/s"
    m = re.fullmatch(r"(.*?)(?:^|\.)s(\d*)", den)
    if m:
        head = m.group(1)
        power = int(m.group(2) or 1) + 1
        return f"{num}/{head + '.' if head else ''}s{power}"
    return f"{num}/{den}.s"
