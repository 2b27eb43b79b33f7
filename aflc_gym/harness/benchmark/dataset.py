"""The benchmark data schema: one CSV per trial and a ``manifest.json``.

Each CSV has the header ``time_s,mt_length_m,force_n,stimulus`` and one row
per sample: time (s, strictly increasing, uniform), musculotendon length
(m), measured tendon force (N) and 1 where a stimulus pulse falls, else 0.

``manifest.json`` holds ``synthetic`` (true or false), a ``description``,
``units``, optionally ``muscle`` (MuscleParams fields overriding the cat
soleus preset for the models, SI units) and ``trials``: a list of
``{file, displacement_mm, stimulation ("constant" or "random"), rate_hz}``
plus, for generated data, the seeds and the generator's version.

Real recordings in this schema run through the same benchmark with
``aflc-gym benchmark --data DIR``; nothing is dropped or resampled.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...data import folder as data_folder
from ...params import MuscleParams
from ...simulation import unit_hint

COLUMNS = ("time_s", "mt_length_m", "force_n", "stimulus")
_FORMATS = ("{:.3f}", "{:.9f}", "{:.6f}", "{:d}")


def shipped_data() -> Path:
    """The folder of the shipped synthetic benchmark set (``data/`` of the
    repository, installed as the package ``aflc_gym.data``)."""
    return data_folder()


class DataError(ValueError):
    """A file of the data set is malformed; the message names file, line and column."""


@dataclass
class Recording:
    """One trial as loaded: arrays of shape (T,)."""

    name: str
    displacement_mm: float
    stimulation: str
    rate_hz: float
    time: np.ndarray
    mt_length: np.ndarray
    force: np.ndarray
    stimulus: np.ndarray

    @property
    def dt(self) -> float:
        return float(self.time[1] - self.time[0])


def write_trial(path: Path, time, mt_length, force, stimulus) -> None:
    with open(path, "w", newline="") as f:
        f.write(",".join(COLUMNS) + "\n")
        for row in zip(time, mt_length, force, stimulus):
            f.write(
                ",".join(
                    fmt.format(v)
                    for fmt, v in zip(_FORMATS, (float(row[0]), float(row[1]), float(row[2]), int(row[3])))
                )
                + "\n"
            )


def write_manifest(path: Path, manifest: dict) -> None:
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def _read_csv(path: Path) -> np.ndarray:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise DataError(f"{path}, line 1: empty file; expected the header {','.join(COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    for col in COLUMNS:
        if col not in header:
            raise DataError(f"{path}, line 1: missing column '{col}' (header is {','.join(header)})")
    extra = [h for h in header if h not in COLUMNS]
    if extra:
        raise DataError(f"{path}, line 1: unknown column '{extra[0]}'; the columns are {','.join(COLUMNS)}")
    index = [header.index(c) for c in COLUMNS]
    if len(rows) < 3:
        raise DataError(f"{path}, line {len(rows) + 1}: a trial needs at least two samples")
    out = np.empty((len(rows) - 1, len(COLUMNS)))
    for lineno, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise DataError(f"{path}, line {lineno}: expected {len(header)} columns, got {len(row)} (truncated line?)")
        for j, (col, i) in enumerate(zip(COLUMNS, index)):
            cell = row[i].strip()
            try:
                value = float(cell)
            except ValueError:
                raise DataError(f"{path}, line {lineno}, column '{col}': {cell!r} is not a number") from None
            if not math.isfinite(value):
                raise DataError(f"{path}, line {lineno}, column '{col}': {cell} is not finite")
            out[lineno - 2, j] = value
    t = out[:, 0]
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if len(bad):
        raise DataError(f"{path}, line {bad[0] + 3}, column 'time_s': time {t[bad[0] + 1]} does not increase")
    uneven = np.flatnonzero(np.abs(steps - steps[0]) > 1e-6 * max(1.0, abs(steps[0])) + 1e-9)
    if len(uneven):
        raise DataError(
            f"{path}, line {uneven[0] + 3}, column 'time_s': sampling is not uniform "
            f"(step {steps[uneven[0]]:g} s, first step {steps[0]:g} s); resample before loading"
        )
    bad = np.flatnonzero(out[:, 1] <= 0)
    if len(bad):
        raise DataError(f"{path}, line {bad[0] + 2}, column 'mt_length_m': length must be positive")
    bad = np.flatnonzero(~np.isin(out[:, 3], (0.0, 1.0)))
    if len(bad):
        raise DataError(f"{path}, line {bad[0] + 2}, column 'stimulus': must be 0 or 1")
    return out


def load(directory) -> tuple[dict, list[Recording]]:
    """Read and validate a data set; raise :class:`DataError` on the first problem."""
    directory = Path(directory)
    mpath = directory / "manifest.json"
    if not mpath.exists():
        raise DataError(f"{mpath}: not found; a data set is a folder with manifest.json and one CSV per trial")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{mpath}, line {e.lineno}, column {e.colno}: {e.msg}") from None
    if not isinstance(manifest, dict):
        raise DataError(f"{mpath}: expected a JSON object at the top level, got {type(manifest).__name__}")
    for key in ("synthetic", "trials"):
        if key not in manifest:
            raise DataError(f"{mpath}: missing key '{key}'")
    if not isinstance(manifest["synthetic"], bool):
        raise DataError(f"{mpath}: 'synthetic' must be true or false, got {manifest['synthetic']!r}")
    if not isinstance(manifest["trials"], list) or not manifest["trials"]:
        raise DataError(
            f"{mpath}: 'trials' must be a non-empty list of trial objects, got {type(manifest['trials']).__name__}"
        )
    muscle = muscle_params(manifest, mpath)
    recordings = []
    for k, entry in enumerate(manifest["trials"]):
        where = f"{mpath}: trials[{k}]"
        if not isinstance(entry, dict):
            raise DataError(
                f"{where}: expected an object with file, displacement_mm, stimulation, rate_hz; got {entry!r}"
            )
        for key in ("file", "displacement_mm", "stimulation", "rate_hz"):
            if key not in entry:
                raise DataError(f"{where}: missing '{key}'")
        numbers = {}
        for key, lo in (("displacement_mm", 0.0), ("rate_hz", 0.0)):
            value = entry[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < lo:
                raise DataError(f"{where}.{key}: must be a non-negative number, got {value!r}")
            numbers[key] = float(value)
        if entry["stimulation"] not in ("constant", "random"):
            raise DataError(f"{where}.stimulation: must be 'constant' or 'random', got {entry['stimulation']!r}")
        if not isinstance(entry["file"], str) or not entry["file"]:
            raise DataError(f"{where}.file: must be a file name, got {entry['file']!r}")
        path = directory / entry["file"]
        if not path.exists():
            raise DataError(f"{path}: listed in the manifest (trials[{k}].file) but not found")
        if not path.is_file():
            raise DataError(f"{path}: listed in the manifest (trials[{k}].file) but is not a file")
        data = _read_csv(path)
        longest = int(np.argmax(data[:, 1]))
        hint = unit_hint(float(data[longest, 1]), muscle)
        if hint:
            raise DataError(f"{path}, line {longest + 2}, column 'mt_length_m': {data[longest, 1]:g} is {hint}")
        recordings.append(
            Recording(
                Path(entry["file"]).stem, numbers["displacement_mm"], entry["stimulation"], numbers["rate_hz"], *data.T
            )
        )
    return manifest, recordings


def muscle_params(manifest: dict, source="manifest.json") -> MuscleParams:
    """The muscle the models use: the cat-soleus preset with the manifest's
    ``muscle`` fields (SI units, :meth:`MuscleParams.to_dict` names) over it."""
    muscle = manifest.get("muscle", {})
    if not isinstance(muscle, dict):
        raise DataError(f"{source}: 'muscle' must be an object of MuscleParams fields, got {muscle!r}")
    try:
        return MuscleParams.from_dict({**MuscleParams.cat_soleus().to_dict(), **muscle}, source=f"{source}: muscle")
    except ValueError as e:
        raise DataError(str(e)) from None
