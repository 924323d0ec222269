"""The FMU's shared library for this platform, checked before it is loaded.

Input: an FMU's FMI version and model identifier (`platform_binary`), or the path of an extracted shared
library (`truncation`, `check_binary`).
Output: the archive path of the binary that fmpy loads on this platform, and for an ELF file cut short (a
broken download or copy) a description of what is missing. dlopen maps an ELF file by its own headers, so
a file shorter than they say is not refused with an error: touching the missing pages kills the process with
SIGBUS. Shared by the co-simulation's FMU load (cosim/fmu_plant.py) and `python -m export --check`.

Only ELF (Linux) is checked. A truncated Mach-O (macOS) or PE (Windows) binary is not detected here; the
project ships Linux x86-64 binaries only, and another platform rebuilds them from the FMU's sources.
An empty or non-ELF file is left to dlopen, which refuses it with a message ("file too short",
"invalid ELF header").
"""
from __future__ import annotations

import contextlib
import os
import struct
from pathlib import Path

import fmpy

from .errors import ExportError

PT_LOAD = 1
_ELF_MAGIC = b"\x7fELF"
# (ELF header, program header, section header) layouts, by EI_CLASS (1: 32-bit, 2: 64-bit), System V gABI
_LAYOUT = {
    1: ("16sHHIIIIIHHHHHH", "IIIIIIII", "IIIIIIIIII"),
    2: ("16sHHIQQQIHHHHHH", "IIQQQQQQ", "IIQQQQIIQQ"),
}


class BinaryError(ExportError):
    """The FMU's shared library cannot be loaded safely (truncated); the message names the FMU and the binary."""


def platform_binary(fmi_version: str, model_identifier: str) -> str:
    """Archive path of the binary fmpy loads here: binaries/<platform>/<id>.so (FMI 2.0: 'linux64',
    FMI 3.0: the platform tuple 'x86_64-linux'), the names fmpy's FMU classes build the path from."""
    folder = fmpy.platform if fmi_version.startswith("2.") else fmpy.platform_tuple
    return f"binaries/{folder}/{model_identifier}{fmpy.sharedLibraryExtension}"


def truncation(path: Path) -> str | None:
    """What an ELF file at `path` lacks of the length its own headers give (None: complete, or not ELF).

    The file must reach the end of its program header table, of its section header table
    (e_shoff + e_shnum * e_shentsize) and of every PT_LOAD segment (p_offset + p_filesz)."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        ident = f.read(16)
        if len(ident) < 6 or ident[:4] != _ELF_MAGIC or ident[4] not in _LAYOUT or ident[5] not in (1, 2):
            return None
        end = "<" if ident[5] == 1 else ">"
        eh_fmt, ph_fmt, sh_fmt = (end + fmt for fmt in _LAYOUT[ident[4]])
        f.seek(0)
        head = f.read(struct.calcsize(eh_fmt))
        if len(head) < struct.calcsize(eh_fmt):
            return f"the file has {size} bytes, shorter than its ELF header ({struct.calcsize(eh_fmt)} bytes)"
        (_, _, _, _, _, phoff, shoff, _, _, phentsize, phnum, shentsize, shnum, _) = struct.unpack(eh_fmt, head)

        def table_entry(offset, fmt):
            f.seek(offset)
            data = f.read(struct.calcsize(fmt))
            return struct.unpack(fmt, data) if len(data) == struct.calcsize(fmt) else None

        need = []  # (bytes needed, what needs them)
        if shoff:
            if shnum == 0 or phnum == 0xFFFF:
                # extended numbering (>= 0xff00 sections, 0xffff segments): the counts are in section 0
                sec0 = table_entry(shoff, sh_fmt)
                if sec0 is None:
                    return f"the file has {size} bytes, its section header table starts at byte {shoff}"
                shnum = sec0[5] if shnum == 0 else shnum
                phnum = sec0[7] if phnum == 0xFFFF else phnum
            need.append((shoff + shnum * shentsize, "section header table"))
        if phoff and phnum:
            table_end = phoff + phnum * phentsize
            if table_end > size:
                return f"the file has {size} bytes, its program header table ends at byte {table_end}"
            for k in range(phnum):
                p_type, *rest = table_entry(phoff + k * phentsize, ph_fmt)
                # 32-bit: p_offset, p_vaddr, p_paddr, p_filesz...; 64-bit: p_flags, p_offset, p_vaddr, p_paddr, p_filesz...
                p_offset, p_filesz = (rest[0], rest[3]) if ident[4] == 1 else (rest[1], rest[4])
                if p_type == PT_LOAD:
                    need.append((p_offset + p_filesz, f"loadable segment {k}"))
    short = [(n, what) for n, what in need if n > size]
    if not short:
        return None
    n, what = max(short)
    return f"the file has {size} bytes, its {what} ends at byte {n}"


def check_binary(path: Path, fmu: Path, member: str) -> None:
    """BinaryError naming the FMU and its binary if the extracted binary at `path` (archive member `member`) is
    missing or truncated."""
    path = Path(path)
    if not path.is_file():
        binaries = path.parent.parent
        platforms = sorted(p.name for p in binaries.iterdir() if p.is_dir()) if binaries.is_dir() else []
        raise BinaryError(f"FMU {fmu} has no binary {member} for this platform (binaries for: "
                          f"{', '.join(platforms) or 'none'})")
    defect = truncation(path)
    if defect:
        raise BinaryError(f"FMU {fmu}: its binary {member} is truncated ({defect}); it cannot be loaded, "
                          "rebuild the FMU or copy it again")


@contextlib.contextmanager
def restored_cwd():
    """Around fmpy's FMU constructors: they chdir into binaries/<platform> to load the library and, when loading
    fails, raise without changing back, leaving the process in the unzipped copy that is removed next."""
    cwd = os.getcwd()
    try:
        yield
    finally:
        os.chdir(cwd)
