"""Fill the README's and the docs pages' result tables from the result files.

    python docs/generate.py            # rewrite the marked blocks
    python docs/generate.py --check    # exit 1, naming the files, if any block is stale

A block is marked in the Markdown as

    <!-- results: benchmark/largest_rmse benchmark/run_time -->
    ...
    <!-- /results -->

and becomes the named tables of ``docs/results/`` (``benchmark/largest_rmse``
is ``docs/results/benchmark/tables/largest_rmse.md``), then one line saying
which command made them, when, and on what (from the run's ``run.json``,
written by :func:`aflc_gym.results.write_run`). To update a table, run the
command its line names (it writes into ``docs/results/...``), then this.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
BLOCK = re.compile(r"(<!-- results: (?P<names>[^>]*?) -->\n)(?P<body>.*?)(<!-- /results -->)", re.S)


def _caption(run: dict) -> str:
    return (
        f"*Made by `{run['command']}` on {run['date']}: {run['machine']}, aflc-gym {run['aflc_gym']}, "
        f"torch {run['torch']}.*"
    )


def block(names: list[str]) -> str:
    """The Markdown of the named tables, each run's caption after its last table."""
    parts, runs = [], []
    for name in names:
        run, _, table = name.partition("/")
        path = RESULTS / run / "tables" / f"{table}.md"
        if not path.is_file():
            raise SystemExit(f"error: no result file {path.relative_to(ROOT)} (named in a results block)")
        if runs and runs[-1] != run:
            parts.append(_caption(json.loads((RESULTS / runs[-1] / "run.json").read_text())))
        runs.append(run)
        parts.append(path.read_text().strip())
    parts.append(_caption(json.loads((RESULTS / runs[-1] / "run.json").read_text())))
    return "\n\n".join(parts) + "\n"


def generate(text: str) -> str:
    return BLOCK.sub(lambda m: m.group(1) + "\n" + block(m.group("names").split()) + "\n" + m.group(4), text)


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a block is not what the files give")
    args = ap.parse_args(argv)
    stale = []
    for page in pages():
        text = page.read_text()
        new = generate(text)
        if new != text:
            stale.append(page.relative_to(ROOT))
            if not args.check:
                page.write_text(new)
    if stale:
        print(("stale: " if args.check else "updated: ") + ", ".join(map(str, stale)))
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
