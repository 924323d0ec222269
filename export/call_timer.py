"""Python driver of export/c/fmi_call_timer.c, a minimal independent FMI importer in C.

Input: an FMU (FMI 3.0 ME or FMI 2.0 CS built by this package), a number of
calls, variables to set before initialisation and to read afterwards (by name).
Output: seconds per FMI call (derivative evaluation for ME, fmi2DoStep for
CS) and the values read, from a C program that dlopens the FMU's binary with
no Python in the loop. Used by benchmarks/bench_fmu.py and the tests (as an
importer that shares no code with fmpy).
"""
from __future__ import annotations

import shutil
import subprocess
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import fmpy
from lxml import etree

from .errors import ExportError

SOURCE = Path(__file__).resolve().parent / "c" / "fmi_call_timer.c"
FMPY_HEADERS = Path(fmpy.__file__).resolve().parent / "c-code"


@dataclass
class TimerResult:
    seconds_per_call: float
    values: dict[str, float]
    derivatives: list[float]


def build_call_timer(work_dir: Path) -> Path:
    """Compile the C importer into `work_dir`; returns the executable."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise ExportError("gcc not found on PATH; needed to build the C FMI importer")
    exe = Path(work_dir) / "fmi_call_timer"
    proc = subprocess.run([gcc, "-O2", "-std=c99", "-Wall", f"-I{FMPY_HEADERS}", str(SOURCE), "-o", str(exe), "-ldl"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise ExportError(f"{SOURCE}: gcc failed:\n{proc.stderr.strip()}")
    return exe


def run_call_timer(exe: Path, fmu: Path, calls: int, step: float | None = None,
                   set_values: dict[str, float] | None = None, get: list[str] | None = None) -> TimerResult:
    """Run the C importer on `fmu` (ME: `calls` derivative evaluations; CS: `calls` steps of `step`)."""
    with zipfile.ZipFile(fmu) as zf, tempfile.TemporaryDirectory() as tmp:
        root = etree.fromstring(zf.read("modelDescription.xml"))
        if root.get("fmiVersion") == "3.0":
            mode, ident = "me", root.find("ModelExchange").get("modelIdentifier")
            token, binary = root.get("instantiationToken"), f"binaries/x86_64-linux/{ident}.so"
        else:
            mode, ident = "cs", root.find("CoSimulation").get("modelIdentifier")
            token, binary = root.get("guid"), f"binaries/linux64/{ident}.so"
        vr = {el.get("name"): el.get("valueReference") for el in root.find("ModelVariables")}
        lib = Path(tmp) / Path(binary).name
        lib.write_bytes(zf.read(binary))
        args = [str(exe), mode, str(lib), token, str(calls)]
        if mode == "cs":
            if step is None:
                raise ValueError("a CS run needs the communication step")
            args.append(repr(float(step)))
        args += [f"set:{vr[k]}={float(v)!r}" for k, v in (set_values or {}).items()]
        args += [f"get:{vr[k]}" for k in (get or [])]
        proc = subprocess.run(args, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise ExportError(f"{fmu}: C importer failed: {proc.stderr.strip()}")
    by_vr = {v: k for k, v in vr.items()}
    result = TimerResult(0.0, {}, [])
    for line in proc.stdout.splitlines():
        key, *rest = line.split()
        if key == "seconds_per_call":
            result.seconds_per_call = float(rest[0])
        elif key == "value":
            result.values[by_vr[rest[0]]] = float(rest[1])
        elif key == "der":
            result.derivatives.append(float(rest[1]))
    return result
