"""How lcnav_core compiles its kernels (numba), shared by the estimator's and the safety
layer's: explicit signatures compiled once at import into numba's on-disk cache beside the
sources, never in the middle of a run; `fastmath` off, so IEEE semantics hold and a machine
gives bit-identical results run after run; numpy's float error model."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
from numba import types

_F = TypeVar("_F", bound=Callable[..., Any])
_f8, _i8, _b1 = types.float64, types.int64, types.boolean


def _arr(dtype: Any, ndim: int, *, readonly: bool = True) -> Any:
    return types.Array(dtype, ndim, "C", readonly=readonly)


F1, F2, F3 = _arr(_f8, 1), _arr(_f8, 2), _arr(_f8, 3)
I1, I2, B1, B2 = _arr(_i8, 1), _arr(_i8, 2), _arr(_b1, 1), _arr(_b1, 2)
B3 = _arr(_b1, 3)
F1W, F2W, F3W = (_arr(_f8, n, readonly=False) for n in (1, 2, 3))
I1W, I2W = _arr(_i8, 1, readonly=False), _arr(_i8, 2, readonly=False)
B1W, B2W, B3W = (_arr(_b1, n, readonly=False) for n in (1, 2, 3))


def kernel(signature: Any) -> Callable[[_F], _F]:
    """numba.njit with an explicit signature (eager), the on-disk cache, and numpy's float
    error model (x / 0 is inf or nan, as in numpy, not ZeroDivisionError)."""

    def wrap(fn: _F) -> _F:
        return cast(_F, numba.njit(signature, cache=True, nogil=True, error_model="numpy")(fn))

    return wrap


def call(compiled: Any, *args: Any) -> Any:
    """`compiled(*args)`; when an input has another dtype or layout (a list, a strided view,
    int32: numba raises TypeError), again with every array converted to the kernel's own
    argument type (C-contiguous, its dtype). Arrays that already match are passed as they are,
    so the outputs a caller allocated are written in place."""
    try:
        return compiled(*args)
    except TypeError:
        kinds = compiled.signatures[0]  # a numba dispatcher's explicit signature
        return compiled(*(np.ascontiguousarray(a, dtype=t.dtype.name)
                          if isinstance(t, types.Array) else a
                          for a, t in zip(args, kinds, strict=True)))


def helper(fn: _F) -> _F:
    """A function called only from kernels: compiled for the types they call it with, as
    part of their compilation."""
    return cast(_F, numba.njit(cache=True, nogil=True, error_model="numpy")(fn))
