"""Charts drawn with OpenCV (no plotting library needed): line and labelled scatter plots.

`draw_chart` puts series on round (1, 2, 2.5, 5 x 10^k) ticks, with a logarithmic y axis on
request, a legend with one colour per series (`PALETTE`) and an RGB uint8 image as the result,
written with `files.write_image`. The ablation report (`reproduce.py`) draws its AP-vs-latency and
training-curve plots with it.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
# One colour per series (the ablation report draws eleven: ten runs, the multi-task run's 2nd head).
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
            (0, 0, 128), (128, 128, 0))
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (30, 30, 30)
_GRID = (225, 225, 225)


def _ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
  """About `count` round tick values covering [lo, hi]."""
  raw = (hi - lo) / max(count - 1, 1)
  magnitude = 10 ** math.floor(math.log10(raw))
  step = min((m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw))
  return np.arange(math.floor(lo / step) * step, hi + step * 0.5, step)


def log_ticks(lo: float, hi: float) -> np.ndarray:
  """log10 of the round values 1, 2, 5 x 10^k within [10^lo, 10^hi] (of 1..9 x 10^k when those
  are fewer than three, evenly spaced log values when still fewer than two)."""
  for mantissas in ((1, 2, 5), range(1, 10)):
    values = [math.log10(m) + k for k in range(math.floor(lo), math.ceil(hi) + 1)
              for m in mantissas]
    ticks = [v for v in values if lo - 1e-9 <= v <= hi + 1e-9]
    if len(ticks) >= 3:
      return np.array(ticks)
  return np.array(ticks) if len(ticks) >= 2 else _ticks(lo, hi)


def _limits(values: list[float]) -> tuple[float, float]:
  """Axis limits around `values` with a margin; an axis of non-negative values starts at 0."""
  lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
  if hi - lo < 1e-9:
    lo, hi = lo - 1.0, hi + 1.0
  pad = 0.06 * (hi - lo)
  return (0.0 if 0 <= lo < pad else lo - pad), hi + pad


def draw_chart(series: list[tuple[str, list, list]], title: str, xlabel: str, ylabel: str, *,
               scatter: bool = False, log_y: bool = False,
               size: tuple[int, int] = (1000, 600)) -> np.ndarray:
  """A line (or labelled scatter) chart of `series` [(label, xs, ys)] as RGB uint8 [H, W, 3].

  With `log_y` the y axis is logarithmic (non-positive values are dropped).
  """
  width, height = size
  left, right, top, bottom = 80, 230, 50, 60
  image = np.full((height, width, 3), 255, np.uint8)
  kept = []
  for label, xs, ys in series:
    pts = [(float(x), float(y)) for x, y in zip(xs, ys)
           if math.isfinite(x) and math.isfinite(y) and (y > 0 or not log_y)]
    kept.append((label, [(x, math.log10(y) if log_y else y) for x, y in pts]))
  x_lo, x_hi = _limits([x for _, pts in kept for x, _ in pts])
  y_lo, y_hi = _limits([y for _, pts in kept for _, y in pts])
  plot_w, plot_h = width - left - right, height - top - bottom

  def to_px(x, y):
    return (int(round(left + (x - x_lo) / (x_hi - x_lo) * plot_w)),
            int(round(top + (y_hi - y) / (y_hi - y_lo) * plot_h)))

  for x in _ticks(x_lo, x_hi):
    if x_lo <= x <= x_hi:
      px, _ = to_px(x, y_lo)
      cv2.line(image, (px, top), (px, top + plot_h), _GRID, 1)
      cv2.putText(image, f'{x:.4g}', (px - 15, top + plot_h + 20), _FONT, 0.45, _INK, 1,
                  cv2.LINE_AA)
  for y in log_ticks(y_lo, y_hi) if log_y else _ticks(y_lo, y_hi):
    if y_lo <= y <= y_hi:
      _, py = to_px(x_lo, y)
      cv2.line(image, (left, py), (left + plot_w, py), _GRID, 1)
      text = f'{10 ** y:.3g}' if log_y else f'{y:.4g}'
      cv2.putText(image, text, (5, py + 5), _FONT, 0.45, _INK, 1, cv2.LINE_AA)
  cv2.rectangle(image, (left, top), (left + plot_w, top + plot_h), _INK, 1)
  cv2.putText(image, title, (left, 30), _FONT, 0.7, _INK, 2, cv2.LINE_AA)
  cv2.putText(image, xlabel, (left + plot_w // 2 - 60, height - 15), _FONT, 0.55, _INK, 1,
              cv2.LINE_AA)
  cv2.putText(image, ylabel + (' (log scale)' if log_y else ''), (left + 5, top + 18), _FONT,
              0.5, _INK, 1, cv2.LINE_AA)
  if not any(pts for _, pts in kept):
    cv2.putText(image, 'no data', (left + plot_w // 2 - 40, top + plot_h // 2), _FONT, 0.8,
                _INK, 2, cv2.LINE_AA)
  for i, (label, pts) in enumerate(kept):
    color = PALETTE[i % len(PALETTE)]
    pixels = [to_px(x, y) for x, y in pts]
    if scatter:
      for p in pixels:
        cv2.circle(image, p, 6, color, -1, cv2.LINE_AA)
        cv2.putText(image, label, (p[0] + 8, p[1] - 8), _FONT, 0.45, color, 1, cv2.LINE_AA)
    elif pixels:
      cv2.polylines(image, [np.array(pixels, np.int32)], False, color, 2, cv2.LINE_AA)
    legend_y = top + 10 + 22 * i
    cv2.rectangle(image, (width - right + 15, legend_y - 10), (width - right + 35, legend_y + 2),
                  color, -1)
    cv2.putText(image, label, (width - right + 42, legend_y), _FONT, 0.45, _INK, 1, cv2.LINE_AA)
  return image
