"""numba's disk cache kept fresh for kernels that call kernels of other modules.

numba checks a cached function against its own file only, but a caller's machine code holds
its callees' (they are compiled, often inlined, into it). A package whose kernels span
several modules calls :func:`guard_kernel_cache` at import, before any kernel is loaded: the
package's cached kernels are dropped whenever any of its kernel modules changed since they
were cached, so an edit of one module recompiles them all instead of leaving stale callers.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from pathlib import Path


def sources_digest(sources: Iterable[Path]) -> str:
    """SHA-256 over the names and contents of ``sources`` (in name order)."""
    digest = hashlib.sha256()
    for path in sorted(sources, key=lambda p: p.name):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def drop_stale_cache(sources: Iterable[Path], cache_dir: Path, stamp_name: str) -> bool:
    """Delete numba's cache files in ``cache_dir`` unless they were made from ``sources``
    as they are now; True if the cache was stale.

    The digest is kept in ``cache_dir / stamp_name``; a cache that cannot be written (a
    read-only install, never edited) is left as it is.
    """
    digest = sources_digest(sources)
    stamp = cache_dir / stamp_name
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    try:
        for path in [*cache_dir.glob("*.nbi"), *cache_dir.glob("*.nbc")]:
            path.unlink()
        stamp.write_text(digest)
    except OSError:
        pass
    return True


def numba_cache_dir(anchor: Callable) -> Path | None:
    """Where numba caches the functions of ``anchor``'s source folder (numba's own choice:
    ``__pycache__`` beside it or under ``NUMBA_CACHE_DIR``), or None without numba."""
    try:
        from numba.core.caching import FunctionCache

        return Path(FunctionCache(anchor).cache_path)
    except Exception:  # no numba (the reference runs) or another caching layout
        return None


def guard_kernel_cache(anchor: Callable, sources: Iterable[Path], stamp_name: str) -> Path | None:
    """At a package's import: drop its cached kernels if any of ``sources`` changed since
    (``anchor``: a Python function of the package's folder); return the cache folder."""
    cache_dir = numba_cache_dir(anchor)
    if cache_dir is not None:
        drop_stale_cache(list(sources), cache_dir, stamp_name)
    return cache_dir
