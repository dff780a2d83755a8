"""Tolerances derived from the dtype of the arithmetic a test checks.

Which last bits a floating-point result gets depends on the CPU (SIMD width, FMA) and on the BLAS
kernels it picks (``OPENBLAS_CORETYPE`` is set on some processors of this machine kind), so a test
may assert a computed value only to the precision of the dtype it went through:

- a value carried through float32 arithmetic (a float32 fit, a float32 sum) is exact to a few hundred
  units of float32's epsilon at best (1.19e-7) — never assert it to 1e-9;
- a value computed in float64 agrees to a few units of 2.2e-16 through elementwise work and short
  products, and to much less through SVDs, linear solves and iterative solvers.

Exact comparisons (``atol=0``, ``assert_array_equal``) are kept only where exactness is the point: the
same code path on the same inputs (a rejected refinement returns the stitching it was given, a resume
is bit-identical, a storage round trip returns the bytes it stored).
"""

from __future__ import annotations

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 1.19e-07
EPS64 = float(np.finfo(np.float64).eps)  # 2.22e-16

# O(1) values through a float32 fit / reduction (Procrustes on float32 points, float32 means).
F32_ATOL = 128 * EPS32  # ~1.5e-05
# O(1) values through float64 solves, pose-graph solvers, iterations, near-degenerate fits: ~4e6 epsilons.
F64_ATOL = 2.0**22 * EPS64  # ~9.3e-10
F64_RTOL = F64_ATOL
# O(1) values through well-conditioned float64 work: a few products, a quaternion round trip, a k-d
# tree distance against a brute-force one, a well-conditioned SVD fit of exact correspondences.
F64_SHORT = 2.0**13 * EPS64  # ~1.8e-12
