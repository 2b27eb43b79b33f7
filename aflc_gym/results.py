"""Results as data: what a measuring command writes beside its CSVs.

Each command that measures writes, into its ``--out`` folder, every table it
prints as ``tables/NAME.md`` (Markdown) and ``run.json``: the command line,
the UTC date, aflc-gym's and torch's versions, the machine (CPU model, core
count, platform) and, when the package runs from a git checkout, its commit
and whether the tree had uncommitted changes. The docs' result blocks are
made from these files (``python docs/generate.py``), not typed by hand; the
runs they show are kept under ``docs/results/``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

from .cache import written_beside

__all__ = ["write_run", "Report", "machine"]


def machine() -> str:
    """This machine in a few words: CPU model, cores, OS and architecture."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu or 'unknown CPU'}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _changed_outside(out: Path) -> bool:
    """Whether a tracked file outside ``out`` differs from the commit: a run
    kept in the repository (``docs/results``) changes its own files."""
    root, changed = _git("rev-parse", "--show-toplevel"), _git("diff", "--name-only", "--no-renames", "HEAD")
    if root is None or changed is None:
        return True
    out = out.resolve()
    # The names are relative to the repository's root; a rename is its two ends.
    return any(not Path(root, name).resolve().is_relative_to(out) for name in changed.splitlines())


class Report(dict):
    """Tables by name, kept as a command prints them: ``say(name, text)``
    prints ``text`` and adds it, as a line, to table ``name``."""

    def say(self, name: str, text: str) -> None:
        print(text)
        self[name] = self.get(name, "") + text + "\n"


def write_run(out: Path, prog: str, argv: list[str] | None, tables: dict[str, str]) -> None:
    """Write ``tables`` (name -> Markdown, as printed) to ``out/tables/NAME.md``
    and the run's metadata to ``out/run.json``. The command line recorded is
    ``prog`` (e.g. "aflc-gym speed") and its arguments ``argv``, as the
    command's ``main`` got them (None: this process's)."""
    import torch

    from . import __version__

    for name, text in tables.items():
        with written_beside(Path(out) / "tables" / f"{name}.md") as tmp:
            Path(tmp).write_text(text.strip() + "\n")
    # Only a package that is itself a checkout's tracked files has a commit
    # (not a wheel installed into a virtual environment inside one).
    commit = _git("rev-parse", "HEAD") if _git("ls-files", "--error-unmatch", "__init__.py") is not None else None
    meta = {
        "command": shlex.join([*shlex.split(prog), *(sys.argv[1:] if argv is None else argv)]),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "aflc_gym": __version__,
        "torch": torch.__version__,
        "machine": machine(),
        "commit": commit,
        "uncommitted_changes": None if commit is None else _changed_outside(Path(out)),
        "tables": sorted(tables),
    }
    with written_beside(Path(out) / "run.json") as tmp:
        Path(tmp).write_text(json.dumps(meta, indent=2) + "\n")


def writable_dir(path, flag: str = "--out") -> Path:
    """Create ``path`` and check that a file can be written in it, before any
    work starts; a clear ``SystemExit`` otherwise."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise SystemExit(f"error: {flag} {path} is not a writable folder: {e.strerror or e}") from None
    return path
