"""Fast calls of CasADi Functions: C code generation, compiled once, cached on disk, called via ctypes.

A plain CasADi ``Function`` call from Python costs some 10-30 us of argument conversion.
:func:`compile_function` turns a Function into a :class:`FastFunction` whose inputs and
outputs are preallocated float64 numpy buffers: write the inputs in place, call
:meth:`FastFunction.call`, read the outputs in place; one call costs about a microsecond.

The C code CasADi generates is compiled with ``gcc`` (``$EXOASSIST_CC`` or ``$CC``) into a
shared library kept in the cache directory (``$EXOASSIST_CACHE``, else
``$XDG_CACHE_HOME/exoassist``, else ``~/.cache/exoassist``) under a name holding a hash of
the generated C, the compiler command and the CasADi version, so the same code is never
compiled twice and a stale library is never loaded.  Libraries are written to a temporary
file and renamed into place, so processes may share the cache.  When no compiler is
available (or ``EXOASSIST_NO_COMPILE=1``) the same interface evaluates the CasADi Function
itself: slower, identical numbers.

Buffers hold the nonzeros of each input/output in CasADi's column-major order; outputs are
made dense first, so an ``n x m`` output is ``buffer.reshape((n, m), order="F")``.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

log = logging.getLogger(__name__)

#: Optimisation flags for the generated code (``-O2`` keeps compile times of large SX graphs short).
#: (``-ffp-contract=off``: no fused multiply-adds, so compiled results equal CasADi's own evaluation.)
CFLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")

_lock = threading.Lock()
_libraries: dict[Path, ctypes.CDLL] = {}
#: Functions already built in this process: id -> (the Function, kept alive so ids stay unique; library)
_built: dict[int, tuple[ca.Function, Path]] = {}


class CompileError(RuntimeError):
    """The C compiler failed on generated code (the message holds its output)."""


@dataclass(frozen=True)
class CompileInfo:
    """How a FastFunction came to be: ``compiled`` (ctypes) or not, the library path, compile seconds."""

    compiled: bool
    library: Path | None
    compile_seconds: float
    reason: str = ""


def cache_dir() -> Path:
    """The directory of compiled libraries (created on demand)."""
    env = os.environ.get("EXOASSIST_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "exoassist"


def compiler() -> str | None:
    """The C compiler command, or None when none is available or compiling is switched off."""
    if os.environ.get("EXOASSIST_NO_COMPILE", "") not in ("", "0"):
        return None
    cc = os.environ.get("EXOASSIST_CC") or os.environ.get("CC") or "gcc"
    return shutil.which(cc)


def _dense(f: ca.Function) -> ca.Function:
    """``f`` with every input and output dense (so buffers are plain column-major arrays)."""
    if all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and all(
        f.sparsity_out(i).is_dense() for i in range(f.n_out())
    ):
        return f
    sx = f.is_a("SXFunction")
    ins: list[Any] = [(ca.SX if sx else ca.MX).sym(f.name_in(i), f.size1_in(i), f.size2_in(i)) for i in range(f.n_in())]
    outs = f.call(ins)
    return ca.Function(f.name(), ins, [ca.densify(o) for o in outs], f.name_in(), f.name_out())


def _writable_cache_dir() -> Path:
    """:func:`cache_dir`, or a per-user directory under the system temp dir when that is not writable."""
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        if os.access(d, os.W_OK):
            return d
    except OSError:
        pass
    alt = Path(tempfile.gettempdir()) / f"exoassist-cache-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
    alt.mkdir(parents=True, exist_ok=True)
    log.warning("compile cache %s is not writable; using %s", d, alt)
    return alt


def _build_library(f: ca.Function, cc: str) -> tuple[Path, float]:
    """Generate C for ``f``, compile it unless cached; return (library path, compile seconds).

    Concurrent builders of the same library (e.g. parallel tuning workers) serialise on a lock
    file, so it is compiled once; the result is renamed into place atomically.
    """
    import time

    with tempfile.TemporaryDirectory(prefix="exoassist-cg-") as tmp:
        cname = f"{f.name()}.c"
        gen = ca.CodeGenerator(cname, {"with_header": False, "verbose": False})
        gen.add(f)
        gen.generate(tmp + os.sep)
        src = Path(tmp, cname).read_bytes()
        cmd = [cc, *CFLAGS]
        key = hashlib.sha256(src + repr(cmd).encode() + str(getattr(ca, "__version__", "?")).encode()).hexdigest()[:20]
        lib = cache_dir() / f"{f.name()}-{key}.so"
        if lib.exists():
            return lib, 0.0
        out_dir = _writable_cache_dir()
        lib = out_dir / lib.name
        with _file_lock(out_dir / f".{lib.name}.lock"):
            if lib.exists():  # built by another process while we waited
                return lib, 0.0
            fd, tmp_lib = tempfile.mkstemp(prefix=f".{f.name()}-", suffix=".so", dir=out_dir)
            os.close(fd)
            t0 = time.perf_counter()
            proc = subprocess.run([*cmd, "-o", tmp_lib, str(Path(tmp, cname)), "-lm"], capture_output=True, text=True)
            seconds = time.perf_counter() - t0
            if proc.returncode != 0:
                Path(tmp_lib).unlink(missing_ok=True)
                raise CompileError(f"{cc} failed on generated {cname}: {proc.stderr.strip()[:2000]}")
            os.replace(tmp_lib, lib)
        log.info("compiled %s in %.1f s -> %s", f.name(), seconds, lib)
        return lib, seconds


class _file_lock:
    """An exclusive advisory lock on ``path`` (fcntl; a no-op where fcntl is missing)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def __enter__(self) -> _file_lock:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return self
        self.fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is not None:
            import fcntl

            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


def _load(lib: Path) -> ctypes.CDLL:
    with _lock:
        handle = _libraries.get(lib)
        if handle is None:
            handle = _libraries[lib] = ctypes.CDLL(str(lib))
        return handle


class FastFunction:
    """A CasADi Function evaluated on preallocated buffers (compiled C via ctypes, or CasADi).

    ``inputs[i]`` / ``outputs[i]`` are float64 arrays of the nonzeros of input/output ``i``;
    :meth:`call` evaluates the function on the current inputs into the outputs.  Each
    instance owns its buffers and its solver memory, so instances are independent.
    """

    def __init__(self, f: ca.Function, *, compile: bool = True) -> None:
        orig = f
        f = _dense(f)
        self.function = f
        self.name: str = f.name()
        self.input_names: list[str] = list(f.name_in())
        self.output_names: list[str] = list(f.name_out())
        self.inputs: list[FloatArray] = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.outputs: list[FloatArray] = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._shape_out = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
        self._lib: ctypes.CDLL | None = None
        cc = compiler() if compile else None
        reason = "" if cc else ("compiling disabled" if compile else "compile=False")
        lib_path: Path | None = None
        seconds = 0.0
        if cc is not None:
            try:
                memo = _built.get(id(orig))
                if memo is not None and memo[0] is orig and memo[1].exists():
                    lib_path = memo[1]
                else:
                    lib_path, seconds = _build_library(f, cc)
                    with _lock:
                        _built[id(orig)] = (orig, lib_path)
                self._bind(_load(lib_path))
            except (CompileError, OSError, AttributeError) as exc:
                log.warning("falling back to CasADi for %s: %s", self.name, exc)
                reason = str(exc)
                self._lib = None
                lib_path = None
        self.info = CompileInfo(self._lib is not None, lib_path, seconds, reason)
        if self._lib is None:
            self.call = self._call_casadi  # type: ignore[method-assign]

    # -- compiled path -------------------------------------------------------------------------------
    def _bind(self, lib: ctypes.CDLL) -> None:
        n = self.name
        fn = getattr(lib, n)
        fn.restype = ctypes.c_int
        ci = ctypes.c_longlong
        if getattr(lib, f"{n}_casadi_int_size")() != ctypes.sizeof(ci):
            raise CompileError(f"{n}: unexpected casadi_int size")
        sz = [ci() for _ in range(4)]
        getattr(lib, f"{n}_work")(*(ctypes.byref(s) for s in sz))
        sz_arg, sz_res, sz_iw, sz_w = (max(1, s.value) for s in sz)
        dptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (dptr * sz_arg)()
        self._res = (dptr * sz_res)()
        for i, buf in enumerate(self.inputs):
            self._arg[i] = buf.ctypes.data_as(dptr)
        for i, buf in enumerate(self.outputs):
            self._res[i] = buf.ctypes.data_as(dptr)
        self._iw_buf = np.zeros(sz_iw, dtype=np.int64)
        self._w_buf = np.zeros(sz_w)
        self._iw = self._iw_buf.ctypes.data_as(ctypes.POINTER(ci))
        self._w = self._w_buf.ctypes.data_as(dptr)
        getattr(lib, f"{n}_incref")()
        self._mem = ctypes.c_int(getattr(lib, f"{n}_checkout")())
        self._fn = fn
        self._lib = lib
        self._release = getattr(lib, f"{n}_release")
        self._decref = getattr(lib, f"{n}_decref")

    def call(self) -> int:
        """Evaluate on the current input buffers into the output buffers; returns the C status (0 = ok)."""
        return int(self._fn(self._arg, self._res, self._iw, self._w, self._mem))

    def __del__(self) -> None:
        lib = getattr(self, "_lib", None)
        if lib is not None:
            try:
                self._release(self._mem)
                self._decref()
            except Exception:  # pragma: no cover - interpreter shutdown
                pass

    # -- fallback path -------------------------------------------------------------------------------
    def _call_casadi(self) -> int:
        res = self.function.call([ca.DM(b) for b in self._shaped_inputs()])
        for buf, r in zip(self.outputs, res, strict=True):
            buf[:] = np.asarray(ca.DM(r).full()).ravel(order="F")
        return 0

    def _shaped_inputs(self) -> list[FloatArray]:
        f = self.function
        return [b.reshape((f.size1_in(i), f.size2_in(i)), order="F") for i, b in enumerate(self.inputs)]

    # -- conveniences --------------------------------------------------------------------------------
    @property
    def compiled(self) -> bool:
        """True when calls go through the compiled C library."""
        return self._lib is not None

    def input(self, name: str) -> FloatArray:
        """The buffer of the input called ``name``."""
        return self.inputs[self.input_names.index(name)]

    def output(self, name: str) -> FloatArray:
        """The buffer of the output called ``name``."""
        return self.outputs[self.output_names.index(name)]

    def bind_input(self, name: str, array: FloatArray) -> None:
        """Make ``array`` (float64, C-contiguous, the input's size) the buffer of input ``name``.

        Chains compiled calls without copies: e.g. bind another FastFunction's output buffer.
        """
        i = self.input_names.index(name)
        if array.dtype != np.float64 or not array.flags.c_contiguous or array.size != self.inputs[i].size:
            raise ValueError(f"{self.name}.{name}: need a contiguous float64 array of {self.inputs[i].size} values")
        self.inputs[i] = array
        if self._lib is not None:
            self._arg[i] = array.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def __call__(self, *args: object) -> list[FloatArray]:
        """Copy ``args`` into the input buffers, evaluate, return copies of the outputs (shaped)."""
        if len(args) != len(self.inputs):
            raise TypeError(f"{self.name}: expected {len(self.inputs)} inputs, got {len(args)}")
        for buf, a in zip(self.inputs, args, strict=True):
            buf[:] = np.asarray(a, dtype=float).ravel(order="F")
        status = self.call()
        if status != 0:
            raise RuntimeError(f"{self.name}: evaluation failed (status {status})")
        return [o.reshape(s, order="F").copy() for o, s in zip(self.outputs, self._shape_out, strict=True)]


def compile_function(f: ca.Function, *, compile: bool = True) -> FastFunction:
    """A :class:`FastFunction` for ``f``: compiled C when a compiler is at hand, else CasADi itself."""
    return FastFunction(f, compile=compile)
