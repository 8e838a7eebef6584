"""Where numba keeps the compiled kernels, chosen with nothing heavy imported:
:mod:`planner.jit` gives it to numba before importing it, and a service or a command line
asks here whether the first plan will compile.

numba's ``cache=True`` writes next to the source (``__pycache__``) or in ``~/.cache``, and
when neither is writable (a read-only install run by a service user with no home) it
refuses at import: ``RuntimeError: cannot cache function``. Vantage picks the folder
itself, first writable of:

1. ``$NUMBA_CACHE_DIR`` (numba's own override),
2. ``$VANTAGE_CACHE_DIR/numba``,
3. ``$XDG_CACHE_HOME/vantage/numba``, else ``~/.cache/vantage/numba``,
4. ``<temp dir>/vantage-numba-<uid>``;

and when none is, the kernels compile without a cache (every process pays the compile;
:func:`cache_state` says so)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["CACHE_DIR", "cache_state", "kernels_cached", "drop_stale"]


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
            pass
        return True
    except OSError:
        return False


def _choose() -> tuple[Path | None, str]:
    env = os.environ
    candidates = []
    if env.get("NUMBA_CACHE_DIR"):
        candidates.append((Path(env["NUMBA_CACHE_DIR"]), "NUMBA_CACHE_DIR"))
    if env.get("VANTAGE_CACHE_DIR"):
        candidates.append((Path(env["VANTAGE_CACHE_DIR"]) / "numba", "VANTAGE_CACHE_DIR"))
    xdg = env.get("XDG_CACHE_HOME")
    if xdg:
        candidates.append((Path(xdg) / "vantage" / "numba", "XDG_CACHE_HOME"))
    home = env.get("HOME") or os.path.expanduser("~")
    if home and home != "~":
        candidates.append((Path(home) / ".cache" / "vantage" / "numba", "the home folder"))
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    candidates.append((Path(tempfile.gettempdir()) / f"vantage-numba-{uid}", "the temporary folder"))
    tried = []
    for folder, why in candidates:
        if _writable(folder):
            return folder, f"{folder} ({why})"
        tried.append(str(folder))
    return None, "nowhere writable (tried " + ", ".join(tried) + "): kernels are compiled in every process"


CACHE_DIR, _WHERE = _choose()


def cache_state() -> str:
    """Where the kernels are cached, or why they are not (one line)."""
    return _WHERE


def kernels_cached(module: str = "fast_kernels", function: str = "") -> bool:
    """Whether the cache holds compiled kernels of ``planner.<module>`` (a warm start),
    or of its one ``function`` when named."""
    if CACHE_DIR is None or not CACHE_DIR.is_dir():
        return False
    pattern = f"{module}.{function}-*.nbi" if function else f"{module}.*.nbi"
    return any(CACHE_DIR.rglob(pattern))


def drop_stale(folder, module: str, dependencies) -> bool:
    """Remove ``module``'s cached kernels from ``folder`` (numba's cache folder of that
    module's source) when the source files ``dependencies`` changed since they were cached.

    numba keys a cached kernel by its own source file only; a kernel that inlines or calls
    kernels of another file keeps their old machine code when that file changes. So a
    hash of the other files is kept beside the cache (``<module>.deps``), and on a
    mismatch the module's cache files go: numba compiles them again at first use. Returns
    whether it removed anything."""
    import hashlib

    folder = Path(folder)
    digest = hashlib.sha256()
    for source in dependencies:
        digest.update(Path(source).read_bytes())
    stamp = digest.hexdigest()
    mark = folder / f"{module}.deps"
    try:
        if mark.read_text() == stamp:
            return False
    except OSError:
        pass
    removed = False
    try:
        for f in folder.glob(f"{module}.*"):
            if f.suffix in (".nbi", ".nbc"):
                f.unlink(missing_ok=True)
                removed = True
        folder.mkdir(parents=True, exist_ok=True)
        mark.write_text(stamp)
    except OSError:
        pass  # a read-only cache: numba cannot write it either
    return removed
