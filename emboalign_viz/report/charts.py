"""The report's PNG charts: success per task and the failure-mode shares.

Drawn with OpenCV (matplotlib is not a dependency).
"""

from __future__ import annotations

import cv2
import numpy as np

from emboalign_viz.report.model import (
    BREAKDOWN_MODES,
    MODE_LABELS,
    TASK_LABELS,
    UNLABELLED,
    FailureBreakdown,
    SuccessTable,
)

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (40, 40, 40)
_GRID = (225, 225, 225)
_PALETTE = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
            (194, 119, 227), (127, 127, 127))  # BGR


def _put(img: np.ndarray, text: str, x: float, y: float, scale: float = 0.5, color=_INK, thick: int = 1,
         align: str = "left") -> None:
    """Text with its baseline at y; align left / center / right about x."""
    (w, _), _ = cv2.getTextSize(text, _FONT, scale, thick)
    x0 = x - w / 2 if align == "center" else x - w if align == "right" else x
    cv2.putText(img, text, (int(round(x0)), int(round(y))), _FONT, scale, color, thick, cv2.LINE_AA)


def _put_vertical(img: np.ndarray, text: str, x: int, y_center: int, scale: float = 0.5) -> None:
    (w, h), base = cv2.getTextSize(text, _FONT, scale, 1)
    tile = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(tile, text, (2, h + 2), _FONT, scale, _INK, 1, cv2.LINE_AA)
    tile = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)
    y0 = max(0, y_center - tile.shape[0] // 2)
    x0 = max(0, x)
    img[y0:y0 + tile.shape[0], x0:x0 + tile.shape[1]] = tile[: img.shape[0] - y0, : img.shape[1] - x0]


def success_chart(table: SuccessTable, title: str) -> np.ndarray:
    """Grouped bars: success rate per task (and Avg.), one colour per row, "k/n" under each bar."""
    cats = [*table.columns, "avg"]
    series = list(table.rows)
    bw = 36  # px per bar: room for "100%" above and "10/10" below at the label font
    group = bw * len(series) / 0.8
    left, right, top, bottom = 80, 30, 70, 120
    W, H = max(900, int(left + right + group * len(cats))), 560
    img = np.full((H, W, 3), 255, np.uint8)
    _put(img, title, W / 2, 32, 0.7, thick=2, align="center")
    ph, pw = H - top - bottom, W - left - right
    group = pw / len(cats)
    for p in range(0, 101, 20):
        y = top + ph - ph * p / 100
        cv2.line(img, (left, int(y)), (W - right, int(y)), _GRID, 1)
        _put(img, f"{p}%", left - 8, y + 5, 0.45, align="right")
    cv2.line(img, (left, top), (left, top + ph), _INK, 1)
    cv2.line(img, (left, top + ph), (W - right, top + ph), _INK, 1)
    _put_vertical(img, "success rate", 8, top + ph // 2)
    for i, cat in enumerate(cats):
        gx = left + group * i + (group - bw * len(series)) / 2
        for j, row in enumerate(series):
            if cat == "avg":
                rate, label = row.average, ""
            else:
                cell = row.cells[cat]
                rate, label = (None if cell.rate is None else 100 * cell.rate), str(cell) if cell.trials else ""
            x0 = gx + bw * j
            if rate is not None:
                y0 = top + ph - ph * rate / 100
                cv2.rectangle(img, (int(x0) + 2, int(y0)), (int(x0 + bw) - 2, top + ph), _PALETTE[j % len(_PALETTE)], -1)
                _put(img, f"{rate:.0f}%", x0 + bw / 2, y0 - 5, 0.36, align="center")
            _put(img, label, x0 + bw / 2, top + ph + 16, 0.36, align="center")
        if all((row.average if cat == "avg" else row.cells[cat].rate) is None for row in series):
            _put(img, "no trials", left + group * (i + 0.5), top + ph - 10, 0.4, (150, 150, 150), align="center")
        name = "Avg." if cat == "avg" else TASK_LABELS[cat]
        _put(img, name, left + group * (i + 0.5), top + ph + 40, 0.55, thick=1, align="center")
    _put(img, "task", left + pw / 2, top + ph + 64, 0.5, align="center")
    lx, ly = left, H - 18
    for j, row in enumerate(series):
        cv2.rectangle(img, (int(lx), ly - 11), (int(lx) + 14, ly + 1), _PALETTE[j % len(_PALETTE)], -1)
        _put(img, row.label, lx + 20, ly, 0.45)
        lx += 40 + cv2.getTextSize(row.label, _FONT, 0.45, 1)[0][0]
    return img


def failure_chart(b: FailureBreakdown, title: str) -> np.ndarray:
    """Horizontal bars: share of failed trials per failure mode, "xx.x% (n)" at each bar's end."""
    left, right, top = 230, 130, 70
    W, H = 900, top + 52 * len(BREAKDOWN_MODES) + 62
    img = np.full((H, W, 3), 255, np.uint8)
    _put(img, title, W / 2, 32, 0.7, thick=2, align="center")
    pw = W - left - right
    ph = 52 * len(BREAKDOWN_MODES)
    for p in range(0, 101, 25):
        x = left + pw * p / 100
        cv2.line(img, (int(x), top), (int(x), top + ph), _GRID, 1)
        _put(img, f"{p}%", x, top + ph + 18, 0.45, align="center")
    _put(img, "share of failed trials", left + pw / 2, top + ph + 42, 0.5, align="center")
    cv2.line(img, (left, top), (left, top + ph), _INK, 1)
    pct = b.percent
    for i, m in enumerate(BREAKDOWN_MODES):
        y = top + 52 * i + 10
        _put(img, MODE_LABELS[m], left - 10, y + 22, 0.5, align="right")
        x1 = left + pw * pct[m] / 100
        if b.counts[m]:
            colour = (160, 160, 160) if m == UNLABELLED else _PALETTE[i % len(_PALETTE)]
            cv2.rectangle(img, (left + 1, y), (int(x1), y + 32), colour, -1)
        _put(img, f"{pct[m]:.1f}% ({b.counts[m]})", x1 + 8, y + 22, 0.5)
    if not b.failed:
        _put(img, "no failed trials", left + pw / 2, top + ph / 2, 0.8, (120, 120, 120), 2, align="center")
    return img


def png_bytes(img: np.ndarray) -> bytes:
    """The image (BGR) as PNG file bytes."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("cv2.imencode failed to write a PNG")
    return buf.tobytes()
