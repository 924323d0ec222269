"""The FMU archive's entry permissions, as an importer unpacks them.

An importer that extracts with the archive's Unix modes (unzip, Python's shutil.unpack_archive) gives each file
the mode stored in its entry. CasADi's pack_fmu stores 0666 (world-writable, the shared library included, which
anyone on a shared install could then replace) and zipfile.writestr 0600 (a modelDescription.xml that other
users of a model library cannot read). `normalise_permissions` rewrites the archive with 0644 for files and 0755
for the shared libraries under binaries/ and for folders; `permission_problems` names the entries of any FMU
that are world-writable (`python -m export --check`).
Input: the path of an .fmu (a zip archive). Output: the archive rewritten in place (atomically: a temporary file
beside it, then os.replace), or a list of problems.
"""
from __future__ import annotations

import os
import stat
import tempfile
import zipfile
from pathlib import Path

UNIX = 3        # ZipInfo.create_system of an archive made on Unix: only there do the high bits hold a mode


def _mode(name: str) -> int:
    return 0o755 if name.endswith("/") or name.startswith("binaries/") else 0o644


def normalise_permissions(fmu_path: Path) -> None:
    """Rewrite the archive at `fmu_path` with the modes of `_mode`, its entries' names, order, times, compression
    and contents unchanged."""
    fmu_path = Path(fmu_path)
    fd, tmp = tempfile.mkstemp(prefix=f".{fmu_path.name}.", suffix=".tmp", dir=fmu_path.parent)
    os.close(fd)
    try:
        with zipfile.ZipFile(fmu_path) as src, zipfile.ZipFile(tmp, "w") as dst:
            for info in src.infolist():
                out = zipfile.ZipInfo(info.filename, date_time=info.date_time)
                out.compress_type = info.compress_type
                out.create_system = UNIX
                kind = stat.S_IFDIR if info.filename.endswith("/") else stat.S_IFREG
                out.external_attr = ((kind | _mode(info.filename)) << 16) | (0x10 if kind == stat.S_IFDIR else 0)
                dst.writestr(out, src.read(info.filename))
        # the archive file keeps its own mode (mkstemp's 0600 had made the FMU unreadable to other users)
        os.chmod(tmp, stat.S_IMODE(fmu_path.stat().st_mode))
        os.replace(tmp, fmu_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def permission_problems(zf: zipfile.ZipFile) -> list[str]:
    """The entries of an archive made on Unix that unpack world-writable (a shared library anyone could replace).
    An entry readable by its owner only (zipfile.writestr's 0600) is not named: an inconvenience on a shared
    install, and what many a Python-made FMU has."""
    problems = []
    for info in zf.infolist():
        mode = info.external_attr >> 16
        if info.create_system != UNIX or not mode:
            continue    # no Unix mode stored: the importer's umask decides
        if mode & stat.S_IWOTH:
            problems.append(f"archive entry {info.filename} unpacks world-writable (mode {stat.S_IMODE(mode):o})")
    return problems
