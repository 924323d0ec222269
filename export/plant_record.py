"""The plant record (model/provenance.py) in the FMU's modelDescription.xml: what the FMU was exported from.

Both FMUs carry the record of the plant at its declared parameter values, every parameter's value and the
equations at the probe points, as JSON in a tool annotation, so that the co-simulation (cosim/run.py) tells an
FMU exported from another version of the Modelica source, whose equations may differ where its parameters'
start values do not:
- FMI 2.0: `<VendorAnnotations><Tool name="longest-pitch"><PlantRecord>JSON</PlantRecord></Tool>`, after
  `<DefaultExperiment>` (FMI 2.0 section 2.2.1's order of the elements);
- FMI 3.0: `<Annotations><Annotation type="longest-pitch"><PlantRecord>JSON</PlantRecord></Annotation>`, the last
  element of `<fmiModelDescription>` (FMI 3.0 section 2.4.1).
Both standards let a tool's annotation hold any XML; an importer skips the annotations of tools it does not know.
"""
from __future__ import annotations

import json

from lxml import etree

from model.provenance import plant_record

TOOL = "longest-pitch"


def record_annotation(plant, fmi_version: str) -> etree._Element:
    """The annotation element of `plant`'s record for an FMI `fmi_version` ("2.0" or "3.0") model description."""
    text = json.dumps(plant_record(plant, plant.parameter_vector()), separators=(",", ":"))
    if fmi_version.startswith("2."):
        top = etree.Element("VendorAnnotations")
        holder = etree.SubElement(top, "Tool", name=TOOL)
    else:
        top = etree.Element("Annotations")
        holder = etree.SubElement(top, "Annotation", type=TOOL)
    etree.SubElement(holder, "PlantRecord").text = text
    return top


def read_record(root: etree._Element) -> dict | None:
    """The plant record of a parsed modelDescription.xml, None if it has none (an FMU of another tool).
    ValueError if the record is there but is no JSON object."""
    el = root.find(f"VendorAnnotations/Tool[@name='{TOOL}']/PlantRecord")
    if el is None:
        el = root.find(f"Annotations/Annotation[@type='{TOOL}']/PlantRecord")
    if el is None:
        return None
    try:
        record = json.loads(el.text or "")
    except json.JSONDecodeError as exc:
        raise ValueError(f"<PlantRecord> (modelDescription.xml line {el.sourceline}) is not JSON: {exc}") from None
    if not isinstance(record, dict):
        raise ValueError(f"<PlantRecord> (modelDescription.xml line {el.sourceline}) is not a JSON object")
    return record
