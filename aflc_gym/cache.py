"""Where aflc-gym keeps what it builds once (curve tables, compiled
packages), and how long runs keep what each finished part produced."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

__all__ = ["cache_dir", "written_beside", "part_path"]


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


def part_path(folder: Path, key: dict, suffix: str) -> Path:
    """``folder/<hash of key><suffix>``: where a long run keeps one finished
    part (a fit, a rollout), named by everything that determines it, so a
    resumed run with other settings takes none of it. Values that are not
    JSON enter ``key`` by their ``repr``. The code is not in the key: after
    changing it, resume into a fresh folder."""
    text = json.dumps(key, sort_keys=True, default=repr)
    return Path(folder) / f"{hashlib.sha256(text.encode()).hexdigest()[:20]}{suffix}"
