"""Position-embedding grids resampled to another patch grid: bicubic with torch's semantics
(align_corners=False, with or without antialias), as HF, timm and Prismatic resize them.
"""

from __future__ import annotations

import math

import numpy as np

from damvla_jax.convert.readers import ConversionError


def _cubic(x: np.ndarray, a: float) -> np.ndarray:
  """Keys cubic convolution kernel with parameter a (torch: -0.75 plain, -0.5 antialias)."""
  x = np.abs(x)
  return np.where(x < 1.0, ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0,
                  np.where(x < 2.0, (((x - 5.0) * x + 8.0) * x - 4.0) * a, 0.0))


def bicubic_weights(in_size: int, out_size: int, antialias: bool) -> np.ndarray:
  """[out_size, in_size] matrix W with out = W @ in, equal to torch's 1-D bicubic resampling
  (`F.interpolate(mode="bicubic", align_corners=False, antialias=...)` given `size`)."""
  scale = in_size / out_size
  w = np.zeros((out_size, in_size), np.float64)
  if not antialias:
    for i in range(out_size):
      src = scale * (i + 0.5) - 0.5
      x0 = math.floor(src)
      t = src - x0
      coeffs = _cubic(np.array([t + 1.0, t, 1.0 - t, 2.0 - t]), -0.75)
      for k, c in enumerate(coeffs):
        w[i, min(max(x0 - 1 + k, 0), in_size - 1)] += c  # border replicate
    return w
  support = 2.0 * scale if scale >= 1.0 else 2.0
  invscale = 1.0 / scale if scale >= 1.0 else 1.0
  for i in range(out_size):
    center = scale * (i + 0.5)
    xmin = max(int(center - support + 0.5), 0)
    xmax = min(int(center + support + 0.5), in_size)
    j = np.arange(xmin, xmax)
    ww = _cubic((j - center + 0.5) * invscale, -0.5)
    total = ww.sum()
    w[i, xmin:xmax] = ww / total if total != 0 else ww
  return w


def resample_pos_embed(pos: np.ndarray, new_grid: tuple[int, int], antialias: bool = True) -> np.ndarray:
  """Resamples a patch position embedding grid: pos [gh, gw, D] -> [nh, nw, D] (float32).

  Matches torch `F.interpolate(pos.permute(2, 0, 1)[None], size=new_grid, mode="bicubic",
  align_corners=False, antialias=antialias)`. antialias=True is what HF
  (Dinov2WithRegisters.interpolate_pos_encoding) and timm (`resample_abs_pos_embed`, used by
  Prismatic/CogACT when building DINOv2 at 224 px) do; antialias=False is plain bicubic.
  """
  gh, gw, _ = pos.shape
  nh, nw = new_grid
  if (gh, gw) == (nh, nw):
    return np.asarray(pos, np.float32)
  wh = bicubic_weights(gh, nh, antialias)
  ww = bicubic_weights(gw, nw, antialias)
  x = np.asarray(pos, np.float64)
  out = np.einsum("oh,hwd->owd", wh, x)
  out = np.einsum("pw,owd->opd", ww, out)
  return out.astype(np.float32)


def grid_of(n: int, what: str) -> int:
  g = int(round(math.sqrt(n)))
  if g * g != n:
    raise ConversionError(f"{what}: {n} position rows are not a square grid")
  return g


def grid_of_or_none(n: int):
  g = int(round(math.sqrt(max(n, 0))))
  return g if g * g == n and n > 0 else None
