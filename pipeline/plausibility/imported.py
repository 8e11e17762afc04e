"""Imported plausibility scores as the plausibility stage's backend: `ImportedScores`, "import:scores".

A scorer that ran elsewhere (V-JEPA-2, or anything else) wrote one s_vis per rollout video, lower
meaning more plausible (Eq. 3 is a discrepancy; negate a score where higher is better). Accepted files:

- JSON: a list ``[0.12, 0.31, ...]`` in the videos' natural order, an object ``{"rollout_0": 0.12, ...}``
  keyed by the video file stems (or file names), or either under ``"s_vis"``;
- ``.npy``: an ``(N,)`` float array in the videos' order;
- CSV: one ``score`` or ``name,score`` per line (a header line is skipped; names are video stems).

The backend returns the scores as they are: no per-anchor discrepancies (``per_anchor`` is ``(N, 0)``,
``anchors`` empty, C = M = 0 for "not known here"). The stage's diagnostics (first-frame error, camera
motion) are measured on the rollout videos by `score_rollouts` as for every backend.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.context import StageContext
from pipeline.core.types import Plausibility, RolloutSet
from pipeline.observation.files import SceneImportError

NAME = "import:scores"
FIELD = "scores"


@dataclass(frozen=True)
class ImportedScores:
    """The plausibility stage served from imported scores (no model runs).

    Args:
        s_vis: (N,) float64 by rollout index; lower is more plausible.
    """

    s_vis: np.ndarray
    name: str = NAME

    def score(self, rollouts: RolloutSet, ctx: StageContext) -> Plausibility:
        """The imported s_vis of every rollout of `rollouts` (which must be the N the scores were imported for)."""
        s = np.asarray(self.s_vis, dtype=np.float64)
        if rollouts.count != s.shape[0]:
            raise ValueError(f"{self.name}: {s.shape[0]} imported scores for {rollouts.count} rollouts; import the "
                             f"scores of these rollouts")
        idx = [int(r.index) for r in rollouts.rollouts]
        ctx.progress(1.0, f"{len(idx)} imported scores")
        return Plausibility(s_vis=s[idx], per_anchor=np.zeros((len(idx), 0)), anchors=np.zeros(0, dtype=np.int64),
                            context=0, predict=0, backend=self.name)


def _number(value: Any, file: Path, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneImportError(file, FIELD, f"{where}: {value!r} is not a number")
    v = float(value)
    if not np.isfinite(v):
        raise SceneImportError(file, FIELD, f"{where}: {value!r}; expected a finite number")
    return v


def _from_mapping(d: dict, names: Sequence[str], file: Path) -> list[float]:
    keys = {Path(str(k)).stem if Path(str(k)).stem in names else str(k): v for k, v in d.items()}
    missing = [n for n in names if n not in keys]
    unknown = sorted(k for k in keys if k not in names)
    if unknown:
        raise SceneImportError(file, FIELD, f"no video named {unknown[0]!r}; expected the video stems: "
                               f"{', '.join(names)}")
    if missing:
        raise SceneImportError(file, FIELD, f"no score for {missing[0]!r} ({len(missing)} of {len(names)} videos "
                               f"missing); expected one per video, keyed by file stem")
    return [_number(keys[n], file, repr(n)) for n in names]


def _from_list(values: Sequence[Any], names: Sequence[str], file: Path) -> list[float]:
    if len(values) != len(names):
        raise SceneImportError(file, FIELD, f"{len(values)} scores; expected N = {len(names)}, one per video in "
                               f"--rollouts (natural order)")
    return [_number(v, file, f"[{i}]") for i, v in enumerate(values)]


def _read_csv(file: Path, names: Sequence[str]) -> list[float]:
    rows = [r for r in csv.reader(file.read_text(encoding="utf-8-sig").splitlines()) if r and any(c.strip() for c in r)]
    if rows:
        try:
            float(rows[0][-1])
        except ValueError:
            rows = rows[1:]  # a header
    if not rows:
        raise SceneImportError(file, FIELD, "no score line (expected `score` or `name,score` per line)")
    widths = {len(r) for r in rows}
    if widths not in ({1}, {2}):
        raise SceneImportError(file, FIELD, f"lines of {sorted(widths)} columns; expected `score` or `name,score`")
    values: list[Any] = []
    for i, r in enumerate(rows):
        try:
            values.append(float(r[-1]))
        except ValueError:
            raise SceneImportError(file, FIELD, f"line {i + 1}: {r[-1]!r} is not a number") from None
    if widths == {1}:
        return _from_list(values, names, file)
    d = {r[0].strip(): v for r, v in zip(rows, values)}
    if len(d) != len(rows):
        raise SceneImportError(file, FIELD, "a video named twice")
    return _from_mapping(d, names, file)


def load_scores(path: str | Path, names: Sequence[str]) -> ImportedScores:
    """Read and validate imported s_vis scores for the videos named `names` (their stems, by rollout index).

    Raises:
        SceneImportError naming the file and what was expected.
    """
    file = Path(path)
    if not file.is_file():
        raise SceneImportError(file, FIELD, "no such file (expected .json, .npy or .csv)")
    ext = file.suffix.lower()
    if ext == ".json":
        try:
            data = json.loads(file.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            raise SceneImportError(file, FIELD, f"not valid JSON ({e})") from None
        if isinstance(data, dict) and "s_vis" in data:
            data = data["s_vis"]
        if isinstance(data, list):
            values = _from_list(data, names, file)
        elif isinstance(data, dict):
            values = _from_mapping(data, names, file)
        else:
            raise SceneImportError(file, FIELD, 'expected a list of numbers or {"video stem": score}')
    elif ext == ".npy":
        try:
            a = np.load(file, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise SceneImportError(file, FIELD, f"not a readable .npy ({e})") from None
        if a.ndim != 1 or not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise SceneImportError(file, FIELD, f"array of shape {a.shape} ({a.dtype}); expected (N,) real numbers")
        values = _from_list([float(x) for x in a], names, file)
    elif ext == ".csv":
        values = _read_csv(file, names)
    else:
        raise SceneImportError(file, FIELD, f"unknown format {ext or '(no extension)'}; expected .json, .npy or .csv")
    return ImportedScores(s_vis=np.asarray(values, dtype=np.float64))
