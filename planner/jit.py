"""``njit`` for every kernel of the planner: numba's, with its cache in the folder
:mod:`planner.cachedir` chose (set before numba is first imported, so import ``njit``
from here, never numba's directly) and off when no folder is writable."""

from __future__ import annotations

import os
import sys

from .cachedir import CACHE_DIR

__all__ = ["njit"]

if CACHE_DIR is not None:
    os.environ["NUMBA_CACHE_DIR"] = str(CACHE_DIR)
    if "numba" in sys.modules:  # imported before us: numba read the environment already
        sys.modules["numba"].config.CACHE_DIR = str(CACHE_DIR)

import numba  # noqa: E402  (after the cache folder is set)

_CACHE = CACHE_DIR is not None


def njit(*args, **kwargs):
    """``numba.njit`` with ``cache`` on only when a cache folder is writable."""
    kwargs["cache"] = bool(kwargs.get("cache", False)) and _CACHE
    return numba.njit(*args, **kwargs)

