"""How lcnav_core compiles its kernels (numba), shared by the estimator's and the safety
layer's: explicit signatures compiled once at import into numba's on-disk cache beside the
sources, never in the middle of a run; `fastmath` off, so IEEE semantics hold and a machine
gives bit-identical results run after run; numpy's float error model.

numba stamps a cached function with its own source file only, so a kernel that calls a
helper from another module (the navigator's kernel calls the safety layer's `filter_robot`)
would keep its compiled code after that module changed and run the old helper. Every
lcnav_core kernel is stamped instead with one digest of all the package's modules that
numba compiles: a change to any of them compiles every kernel again."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import numba
import numpy as np
from numba import types
from numba.core import caching, config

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


def compiled_sources_digest(package: Path) -> bytes:
    """sha256 over every module of `package` that numba compiles (those that import numba
    or this module), in name order."""
    digest = hashlib.sha256()
    for path in sorted(package.glob("*.py")):
        text = path.read_bytes()
        if path.name == "kernels.py" or b"numba" in text or b"lcnav_core.kernels" in text:
            digest.update(path.name.encode() + b"\0" + text)
    return digest.digest()


SOURCES_DIGEST = compiled_sources_digest(Path(__file__).parent)


class _PackageStamp:
    """A numba cache locator's stamp: the package's digest, not the one file's."""

    def get_source_stamp(self) -> bytes:
        return SOURCES_DIGEST


# numba's own locators (NUMBA_CACHE_DIR, beside the sources, per user), in its order.
class UserProvidedLocator(_PackageStamp, caching.UserProvidedCacheLocator):
    pass


class InTreeLocator(_PackageStamp, caching.InTreeCacheLocator):
    pass


class UserWideLocator(_PackageStamp, caching.UserWideCacheLocator):
    pass


_LOCATORS = ",".join(f"{__name__}.{cls.__name__}"
                     for cls in (UserProvidedLocator, InTreeLocator, UserWideLocator))


def _njit(fn: _F, *signature: Any) -> _F:
    """numba.njit(fn), cached under the package's stamp (numba picks the locator as it
    decorates, so the setting is numba's for that moment only)."""
    settings: Any = config  # numba's stubs do not list every setting
    jit: Any = numba.njit
    saved = settings.CACHE_LOCATOR_CLASSES
    settings.CACHE_LOCATOR_CLASSES = _LOCATORS
    try:
        return cast(_F, jit(*signature, cache=True, nogil=True, error_model="numpy")(fn))
    finally:
        settings.CACHE_LOCATOR_CLASSES = saved


def kernel(signature: Any) -> Callable[[_F], _F]:
    """numba.njit with an explicit signature (eager), the on-disk cache, and numpy's float
    error model (x / 0 is inf or nan, as in numpy, not ZeroDivisionError)."""

    def wrap(fn: _F) -> _F:
        return _njit(fn, signature)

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
    return _njit(fn)
