"""Where aflc-gym keeps what it builds once: curve tables, compiled packages."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["cache_dir", "written_beside"]


def cache_dir() -> Path:
    """``$AFLC_GYM_CACHE``, or ``~/.cache/aflc_gym``."""
    return Path(os.environ.get("AFLC_GYM_CACHE") or Path.home() / ".cache" / "aflc_gym")


@contextlib.contextmanager
def written_beside(path: Path):
    """A new temporary file's name beside ``path`` (its folder made if need
    be), renamed to ``path`` when the block ends and removed if it raises:
    no process reads a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=path.suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
