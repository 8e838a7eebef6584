"""Where numba keeps the compiled kernels, chosen before numba is first imported.

numba's ``cache=True`` writes next to the source (``__pycache__``) or in ``~/.cache``, and
when neither is writable (a read-only install run by a service user with no home) it
refuses at import: ``RuntimeError: cannot cache function``. Vantage picks the folder
itself, first writable of:

1. ``$NUMBA_CACHE_DIR`` (numba's own override),
2. ``$VANTAGE_CACHE_DIR/numba``,
3. ``$XDG_CACHE_HOME/vantage/numba``, else ``~/.cache/vantage/numba``,
4. ``<temp dir>/vantage-numba-<uid>``;

and when none is, compiles without a cache (every process pays the compile; said once
through :func:`cache_state`). Import :data:`njit` from here, never numba's directly, so
this runs first.
"""

from __future__ import annotations

import os
import sys

from .cachedir import CACHE_DIR, cache_state, kernels_cached

__all__ = ["njit", "CACHE_DIR", "cache_state", "kernels_cached"]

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

