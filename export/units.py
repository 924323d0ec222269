"""FMI <UnitDefinitions> of the Modelica source's unit strings (their SI base units: model/units.py).

Both FMI 2.0 and FMI 3.0 use the same <Unit name><BaseUnit .../></Unit> form,
so one function serves both FMUs.
"""
from __future__ import annotations

from lxml import etree

from model.units import BASE, base_units


def unit_definitions(units: list[str]) -> etree._Element:
    """<UnitDefinitions> with one <Unit> per distinct unit string (order kept)."""
    root = etree.Element("UnitDefinitions")
    seen = set()
    for unit in units:
        if not unit or unit in seen:
            continue
        seen.add(unit)
        factor, exps = base_units(unit)
        el = etree.SubElement(root, "Unit", name=unit)
        attrs = {k: str(exps[k]) for k in BASE if k in exps}
        if factor != 1.0:
            attrs["factor"] = repr(factor)
        etree.SubElement(el, "BaseUnit", **attrs)
    return root
