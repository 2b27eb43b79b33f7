"""Real cat-soleus measurements digitized from published figures, and one
sampled recording (Herzog & Leonard 2002, :func:`load_recording`).

The files live in ``data/real/`` of the repository and are installed with the
package (``aflc_gym.data``); ``data/real/PROVENANCE.md`` names the papers,
figures, series and units, and the licences are beside it. They were
digitized by ``mjhmilla/DigitizedMusculotendonData`` (MIT): expect ~1-2 % of
the axis range as error, uneven spacing, unsorted x and a few points traced
twice.

Format: several series one after another, each a header line ``x,NAME``
followed by ``x,y`` rows; blank lines between series are allowed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .data import folder as data_folder

__all__ = ["DigitizedDataError", "real_data_dir", "load_digitized", "load_recording", "SOURCES"]

#: File stem -> the paper it was digitized from (cite it with any result).
SOURCES = {
    "RackWestbury1969_Figure8": "Rack & Westbury 1969, J Physiol 204:443-460, Fig. 8",
    "fig_ScottBrownLoeb1996_fig3": "Scott, Brown & Loeb 1996, J Muscle Res Cell Motil 17:207-219, Fig. 3A",
    "fig_ScottBrownLoeb1996_fig4": "Scott, Brown & Loeb 1996, J Muscle Res Cell Motil 17:207-219, Fig. 4A",
    "fig_BrownScottLoeb1996_fig3": "Brown, Scott & Loeb 1996, J Muscle Res Cell Motil 17:221-233, Fig. 3",
    "fig_BrownScottLoeb1996_fig7": "Brown, Scott & Loeb 1996, J Muscle Res Cell Motil 17:221-233, Fig. 7",
    "fig_BrownScottLoeb1996_Fig8": "Brown, Scott & Loeb 1996, J Muscle Res Cell Motil 17:221-233, Fig. 8",
    "fig_BrownScottLoeb1996_Fig9": "Brown, Scott & Loeb 1996, J Muscle Res Cell Motil 17:221-233, Fig. 9",
    "BrownChengLoeb1998_Fig2": "Brown, Cheng & Loeb 1998, Fig. 2",
    "fig_HerzogLeonard1997Fig1A_forces": "Herzog & Leonard 1997, J Biomech 30:865-872, Fig. 1A",
    "fig_HerzogLeonard1997Fig1A_length": "Herzog & Leonard 1997, J Biomech 30:865-872, Fig. 1A",
    "fig_KirschBoskovRymer1994_Fig3_gain": "Kirsch, Boskov & Rymer 1994, IEEE Trans Biomed Eng 41:758-770, Fig. 3",
    "fig_KirschBoskovRymer1994_Fig3_phase": "Kirsch, Boskov & Rymer 1994, IEEE Trans Biomed Eng 41:758-770, Fig. 3",
    "fig_KirschBoskovRymer1994_Fig3_coherence": "Kirsch, Boskov & Rymer 1994, IEEE Trans Biomed Eng 41:758-770, Fig. 3",
    "fig_KirschBoskovRymer1994_Fig12_K": "Kirsch, Boskov & Rymer 1994, IEEE Trans Biomed Eng 41:758-770, Fig. 12",
    "fig_KirschBoskovRymer1994_Fig12_D": "Kirsch, Boskov & Rymer 1994, IEEE Trans Biomed Eng 41:758-770, Fig. 12",
    "dataHerzogLeonard2002Figure7B": "Herzog & Leonard 2002, J Exp Biol 205:1275-1283, Fig. 7B (recordings)",
}


class DigitizedDataError(ValueError):
    """A digitized file is malformed; the message names the file and line."""


def real_data_dir() -> Path:
    """The folder of the shipped real data (``data/real/``)."""
    return data_folder() / "real"


def load_digitized(path) -> dict[str, np.ndarray]:
    """Series of a digitized file: name -> (k, 2) float array of (x, y) rows,
    in file order (not sorted, duplicates kept).

    ``path`` is a file path, or a file stem of :data:`SOURCES` for the shipped
    data. Raises :class:`DigitizedDataError` naming file and line.
    """
    path = Path(path)
    if path.suffix != ".csv" and not path.exists() and str(path) in SOURCES:
        path = real_data_dir() / f"{path}.csv"
    if not path.is_file():
        raise DigitizedDataError(f"{path}: not found (or not a file)")
    series: dict[str, list] = {}
    name = None
    with open(path, newline="") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line:
                continue
            cells = [c.strip() for c in line.split(",")]
            if len(cells) != 2:
                raise DigitizedDataError(
                    f"{path}, line {lineno}: expected two comma-separated cells, got {len(cells)}: {line!r}"
                )
            if cells[0] == "x":
                name = cells[1]
                if not name:
                    raise DigitizedDataError(f"{path}, line {lineno}: a series header 'x,NAME' needs a name")
                if name in series:
                    raise DigitizedDataError(f"{path}, line {lineno}: series {name!r} appears twice")
                series[name] = []
                continue
            if name is None:
                raise DigitizedDataError(f"{path}, line {lineno}: data before the first 'x,NAME' header")
            try:
                x, y = float(cells[0]), float(cells[1])
            except ValueError:
                raise DigitizedDataError(f"{path}, line {lineno}: {line!r} is not two numbers") from None
            if not (math.isfinite(x) and math.isfinite(y)):
                raise DigitizedDataError(f"{path}, line {lineno}: {line!r} is not finite")
            series[name].append((x, y))
    if not series:
        raise DigitizedDataError(f"{path}: no series (expected 'x,NAME' header lines followed by 'x,y' rows)")
    for n, rows in series.items():
        if not rows:
            raise DigitizedDataError(f"{path}: series {n!r} has no rows")
    return {n: np.array(rows, dtype=float) for n, rows in series.items()}


def load_recording(stem: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A shipped recording (sampled, not digitized; :data:`SOURCES`): its
    time (s) and each column by the name in its header, without the unit
    (``"F51 (N)"`` is ``"F51"``)."""
    path = real_data_dir() / f"{stem}.csv"
    if stem not in SOURCES or not path.is_file():
        raise DigitizedDataError(f"{path}: not a shipped recording")
    with open(path, newline="") as f:
        names = [cell.split(" (")[0].strip() for cell in f.readline().split(",")]
        values = np.loadtxt(f, delimiter=",", ndmin=2)
    if values.shape[1] != len(names) or names[0] != "Time":
        raise DigitizedDataError(f"{path}: expected a Time column and {len(names) - 1} more, got {values.shape[1]}")
    return values[:, 0], dict(zip(names[1:], values[:, 1:].T))
