"""Bus traffic log: every frame on the co-simulation bus, with co-simulation time stamps.

The format follows the file's suffix: `.blf` (Vector binary logging format,
python-can's BLFWriter) or `.asc` (Vector ASCII, ASCWriter). Frames carry the
co-simulation time of the tick at which they reached the bus (seconds from the
start of the run), not wall-clock time.

The log is written to a hidden temporary file next to the target and renamed
onto it by `close()`, so a failed run never leaves a half-written log under the
final name and an earlier log survives until the new one is complete;
`abort()` deletes the temporary file instead.

Reading uses python-can's own readers (`can.LogReader`, i.e. BLFReader /
ASCReader): `read_log(path) -> list[can.Message]`.
"""
from __future__ import annotations

import os
from pathlib import Path

import can

LOG_SUFFIXES = {".blf": can.BLFWriter, ".asc": can.ASCWriter}


class LogPathError(ValueError):
    """A log path python-can cannot write in a format this project supports."""


def check_log_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in LOG_SUFFIXES:
        raise LogPathError(f"bus log '{path}': the suffix must be one of {sorted(LOG_SUFFIXES)} (BLF or ASC), "
                           f"got '{path.suffix or '(none)'}'")
    if path.is_dir():   # found only at the rename after the whole run, which left the complete log hidden
        raise LogPathError(f"bus log '{path}' is a folder: give a file name")
    return path


class BusLogWriter:
    """Writes frames to a BLF or ASC file chosen by suffix; atomic rename on close()."""

    def __init__(self, path: str | Path):
        self.path = check_log_path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # the temporary name keeps the suffix so that the writer class matches the target format
        self.tmp_path = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self._writer = LOG_SUFFIXES[self.path.suffix.lower()](str(self.tmp_path))
        self.frames_logged = 0

    def log(self, frame: can.Message) -> None:
        self._writer.on_message_received(frame)
        self.frames_logged += 1

    def close(self) -> Path:
        self._writer.stop()
        os.replace(self.tmp_path, self.path)
        return self.path

    def abort(self) -> None:
        self._writer.stop()
        self.tmp_path.unlink(missing_ok=True)


def read_log(path: str | Path) -> list[can.Message]:
    """All frames of a BLF/ASC log, read by python-can's readers, in file order."""
    path = check_log_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"bus log '{path}' does not exist")
    with can.LogReader(str(path)) as reader:
        return list(reader)
