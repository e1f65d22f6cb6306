"""Compiled CasADi functions and calls on fixed buffers (the MPC's and the estimator's).

:func:`compile_cached` turns CasADi functions into C with CasADi's code generator, compiles
them into one shared library cached under :func:`cache_dir` (keyed by a hash of the generated
source and the compiler command) and loads it with ``casadi.external``; where compiling fails the
caller keeps the graphs, which run in CasADi's virtual machine (the same numbers, several times
slower). :class:`BoundFunction` calls a function through CasADi's buffer interface on preallocated
numpy arrays, so that a call converts nothing.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shlex
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

#: Environment variable that overrides :func:`cache_dir`.
CACHE_ENV = 'T2S_CACHE_DIR'

_log = logging.getLogger(__name__)


def cache_dir() -> Path:
    """Directory of the compiled MPC libraries: ``$T2S_CACHE_DIR`` or ``~/.cache/t2s_mpc``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / '.cache' / 't2s_mpc'


def compile_cached(functions: list[ca.Function], compiler: str, flags: tuple[str, ...],
                   directory: Path | None = None) -> tuple[list[ca.Function], bool, float, Path]:
    """Code-generate ``functions`` into one C file (CasADi's ``CodeGenerator``), compile it into
    ``<dir>/t2s_mpc_<hash>.so`` unless that exists, and load them from it (``casadi.external``).
    Products that use CasADi's 'classic' BLAS plugin call the OpenBLAS that CasADi ships
    (:func:`_blas_link_args`).

    The hash covers the generated source, the compiler command, the CasADi version and the platform,
    so a changed model, horizon, weight layout or flag builds a new library; concurrent builders of
    the same library are safe (compile to a temporary name, atomic rename). A cached library that
    does not load is rebuilt once.

    Returns:
        (loaded functions in order, cache hit, compiler wall time s, library path).

    Raises:
        RuntimeError / OSError / subprocess errors when generating, compiling or loading fails.
    """
    directory = directory or cache_dir()
    gen = ca.CodeGenerator('t2s_mpc.c', {'with_header': False})
    for fn in functions:
        gen.add(fn)
    source = gen.dump()
    libs = _blas_link_args(source)
    names = [fn.name() for fn in functions]
    cmd = [*shlex.split(compiler), *flags, '-fPIC', '-shared']
    key = [ca.__version__, platform.system(), platform.machine(), *cmd, *libs, source]
    digest = hashlib.sha256('\0'.join(key).encode()).hexdigest()[:24]
    lib = directory / f't2s_mpc_{digest}.so'
    if lib.exists():
        try:
            return [ca.external(name, str(lib)) for name in names], True, 0.0, lib
        except RuntimeError:
            _log.warning('Mpc: cached library %s does not load; rebuilding it', lib)
    directory.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        src = Path(tmp) / f't2s_mpc_{digest}.c'
        src.write_text(source)
        out = Path(tmp) / lib.name
        proc = subprocess.run([*cmd, str(src), '-o', str(out), *libs, '-lm'], capture_output=True,
                              text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f'{shlex.join(cmd)} failed ({proc.returncode}): '
                               f'{proc.stderr.strip()[-2000:]}')
        os.replace(out, lib)
    compile_s = time.perf_counter() - t0
    return [ca.external(name, str(lib)) for name in names], False, compile_s, lib


#: The OpenBLAS that CasADi ships (its 'classic' BLAS plugin uses it), in the casadi package.
_CASADI_OPENBLAS = 'libcasadi-tp-openblas.so.0'
#: What generated C that calls BLAS through the 'classic' plugin contains.
_CLASSIC_BLAS_CALL = 'CASADI_BLAS_DGEMM('


def _blas_link_args(source: str) -> tuple[str, ...]:
    """Linker arguments for generated C that calls dgemm (CasADi's OpenBLAS, found at run time
    through the rpath), and that library set to one thread (small products on a loaded machine:
    no thread hand-off). Empty when the source calls no BLAS.
    """
    if _CLASSIC_BLAS_CALL not in source:
        return ()
    pkg = Path(ca.__file__).resolve().parent
    lib = pkg / _CASADI_OPENBLAS
    if not lib.exists():
        raise RuntimeError(f'the generated code calls BLAS, but {lib} does not exist')
    ctypes.CDLL(str(lib)).openblas_set_num_threads(1)
    return (f'-L{pkg}', f'-l:{lib.name}', f'-Wl,-rpath,{pkg}')


class BoundFunction:
    """A CasADi function called through its buffer interface on fixed numpy arrays (``trigger()``
    evaluates it on the arrays given at construction, in place; no conversion per call).
    """

    def __init__(self, fn: ca.Function, args: dict[str, np.ndarray],
                 results: dict[str, np.ndarray]) -> None:
        self.fn = fn
        self.buffer, self.trigger = fn.buffer()
        self._keep = (args, results)  # the buffer holds raw pointers into these arrays
        for name, arr in args.items():
            self.buffer.set_arg(fn.index_in(name), _checked(fn, arr, fn.nnz_in(name), name))
        for name, arr in results.items():
            self.buffer.set_res(fn.index_out(name), _checked(fn, arr, fn.nnz_out(name), name))


def _checked(fn: ca.Function, arr: np.ndarray, nnz: int, name: str) -> memoryview:
    if arr.dtype != np.float64 or not arr.flags.c_contiguous or arr.size != nnz:
        raise ValueError(f'{fn.name()}.{name}: need a contiguous float64 array of {nnz} values, '
                         f'got {arr.dtype} {arr.shape}')
    return memoryview(arr.reshape(-1))
