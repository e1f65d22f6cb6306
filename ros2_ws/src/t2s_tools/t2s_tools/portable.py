"""Environment that gives the same floating-point results on every x86-64 machine.

Same seed, same numbers holds on one machine. Across machines, the last bits of a closed loop
differ: the numerical libraries pick their kernels by the CPU they find at run time (OpenBLAS
for NumPy's products, MKL and ATen for torch's, NumPy's own SIMD loops), and sums taken in
another order round differently. A learning controller amplifies that. One seeded 2 s t2s
episode gave a mean error 0.8 % apart on an AMD AVX2 machine and on an AVX-512 machine.

:data:`PORTABLE_ENV` pins each library to the same code path on every machine. It must be set
before the process imports NumPy or torch, so it is for child processes, or for the shell::

    env $(python -m t2s_tools.portable) python scripts/run_experiment.py ...

It costs speed (generic kernels, one thread), so the nodes do not use it. The golden closed-loop
test (``tests/test_mpc.py``) computes its figures under it: bit-identical natively on an AMD
EPYC (AVX2) and under ``qemu-x86_64 -cpu Skylake-Server`` (Intel, AVX2).
The MPC's network products run in the OpenBLAS that CasADi ships, a CORE2 build (no runtime
dispatch, no FMA): the same code on every machine without a variable. Still machine-dependent, and
left alone: glibc's ``sin``/``exp`` pick their FMA variant on CPUs
with FMA (every x86-64 CPU since 2013), and an older CPU gets other last bits.
"""
from __future__ import annotations

import os
import sys
from collections.abc import Mapping

#: Variable -> value. Each names the library it pins.
PORTABLE_ENV: dict[str, str] = {
    'OPENBLAS_CORETYPE': 'Prescott',       # NumPy's BLAS: the generic SSE3 kernels
    'OPENBLAS_NUM_THREADS': '1',
    'MKL_CBWR': 'COMPATIBLE',              # torch's MKL: conditional numerical reproducibility
    'MKL_NUM_THREADS': '1',
    'ATEN_CPU_CAPABILITY': 'default',      # torch's own vectorised kernels: no AVX2 / AVX-512
    'ONEDNN_MAX_CPU_ISA': 'SSE41',         # torch's oneDNN
    'OMP_NUM_THREADS': '1',
    'NPY_DISABLE_CPU_FEATURES': 'X86_V3,X86_V4,AVX512_ICL,AVX512_SPR',  # NumPy: its baseline loops
}


def portable_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with :data:`PORTABLE_ENV` set over it."""
    env = dict(os.environ if base is None else base)
    env.update(PORTABLE_ENV)
    return env


def main() -> int:
    """Print ``NAME=value`` lines, for ``env $(python -m t2s_tools.portable) command``."""
    sys.stdout.write(''.join(f'{k}={v}\n' for k, v in PORTABLE_ENV.items()))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
