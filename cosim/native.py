"""Compiled helpers that keep the 1 kHz loop's per-tick Python work small.

Two things are compiled with the system C compiler and cached by content hash
(in `build/cosim-native/`, or `$COSIM_NATIVE_CACHE`):

- `FastFunction`: a CasADi `Function` with dense vector inputs/outputs turned
  into C by CasADi's code generator and called through ctypes with
  preallocated buffers (~1 us per call instead of ~15 us for a CasADi call).
  Used for the controller's internal robot model (gravity vector, mass-matrix
  diagonal). Without a compiler it falls back to calling CasADi.
- `rk4_library()`: a fixed-step RK4 over the Model-Exchange functions of an
  FMU, FMI 3.0 or FMI 2.0 (`rk4_kernel.c`), so that one ctypes call integrates one 1 ms
  communication step with all its sub-steps (the master-side integrator of the
  ME FMU; fmpy still loads, instantiates, parameterises and reads the FMU).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

_HERE = Path(__file__).resolve().parent


class NativeBuildError(RuntimeError):
    pass


def cache_dir() -> Path:
    env = os.environ.get("COSIM_NATIVE_CACHE")
    d = Path(env) if env else _HERE.parent / "build" / "cosim-native"
    d.mkdir(parents=True, exist_ok=True)
    return d


def compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def build_shared_library(source: str, stem: str) -> Path:
    """Compile C `source` into a shared library, cached by the hash of the source; returns its path."""
    cc = compiler()
    if cc is None:
        raise NativeBuildError("no C compiler found (set CC)")
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    lib = cache_dir() / f"{stem}_{digest}.so"
    if lib.exists():
        return lib
    with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
        src = Path(tmp) / f"{stem}.c"
        src.write_text(source)
        out = Path(tmp) / f"{stem}.so"
        proc = subprocess.run([cc, "-O2", "-fPIC", "-shared", "-o", str(out), str(src), "-lm"],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            raise NativeBuildError(f"compiling {stem} failed:\n{proc.stderr[-2000:]}")
        os.replace(out, lib)  # atomic: concurrent builders see a whole file or none
    return lib


class FastFunction:
    """A CasADi Function f(in_0, ..., in_k) -> (out_0, ..., out_m) of dense vectors, compiled to C.

    `inputs[i]` / `outputs[j]` are float64 numpy buffers: write the inputs in
    place, call `evaluate()`, read the outputs (they are overwritten by the next
    call).
    """

    def __init__(self, fn: ca.Function, *, compiled: bool = True):
        self.fn = fn
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(j)) for j in range(fn.n_out())]
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{fn.name()}: input {i} is not dense")
        self.compiled = False
        if compiled and compiler() is not None:
            try:
                self._build_native()
                self.compiled = True
            except NativeBuildError:
                self.compiled = False
        if not self.compiled:
            self.evaluate = self._evaluate_casadi

    def _build_native(self):
        fn = self.fn
        name = f"f_{fn.name()}"
        with tempfile.TemporaryDirectory() as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False, "casadi_int": "long long int"})
            cg.add(fn.expand() if fn.is_a("MXFunction") else fn)
            path = cg.generate(tmp + os.sep)
            source = Path(path).read_text()
        lib = ctypes.CDLL(str(build_shared_library(source, name)))
        cfun = getattr(lib, fn.name())
        cfun.restype = ctypes.c_int
        cfun.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._arg = (ctypes.c_void_p * max(fn.sz_arg(), 1))(*[b.ctypes.data for b in self.inputs])
        self._res = (ctypes.c_void_p * max(fn.sz_res(), 1))(*[b.ctypes.data for b in self.outputs])
        self._iw = np.zeros(max(fn.sz_iw(), 1), dtype=np.int64)
        self._w = np.zeros(max(fn.sz_w(), 1))
        self._lib = lib  # keep loaded
        args = (ctypes.addressof(self._arg), ctypes.addressof(self._res), self._iw.ctypes.data, self._w.ctypes.data, 0)
        self._cfun, self._args = cfun, args

    def evaluate(self) -> None:
        if self._cfun(*self._args):
            raise RuntimeError(f"{self.fn.name()}: evaluation failed")

    def _evaluate_casadi(self) -> None:
        res = self.fn.call([ca.DM(b) for b in self.inputs])
        for out, r in zip(self.outputs, res):
            out[:] = np.asarray(r).ravel()


_RK4 = None


def rk4_library():
    """The compiled `rk4_kernel.c` (see there), or None without a C compiler."""
    global _RK4
    if _RK4 is None:
        try:
            lib = ctypes.CDLL(str(build_shared_library((_HERE / "rk4_kernel.c").read_text(), "rk4_kernel")))
        except NativeBuildError:
            return None
        lib.me_rk4_step.restype = ctypes.c_int
        lib.me_rk4_step.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_double, ctypes.c_double, ctypes.c_int,
                                                              ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
        _RK4 = lib
    return _RK4
