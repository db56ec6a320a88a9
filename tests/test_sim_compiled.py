"""The simulator's compiled kernels where numba cannot keep a cache (a read-only installed image)."""

from __future__ import annotations

import pytest
from numba import njit
from numba.core import caching

from disastervc.common.sim import kernels


def test_a_kernel_compiles_uncached_where_no_cache_folder_is_writable(monkeypatch: pytest.MonkeyPatch) -> None:
    def add_one(value: float) -> float:
        return value + 1.0

    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])  # what numba sees on a read-only disk
    with pytest.raises(RuntimeError, match="no locator available"):
        njit(cache=True)(add_one)  # numba alone fails at import time there
    assert kernels.compiled(add_one)(1.0) == 2.0
