"""Images (SPEC §2): JPEG decode, resize to model.image_size, seeded training augmentation.

Augmentation as in Octo/OpenVLA: a random square crop of 90% of the area resized back, then
brightness +-0.2 (additive, on [0, 1]), contrast 0.8-1.2 (around the image mean), saturation
0.8-1.2 (blend with the grey image) and hue +-0.05 (a turn of the chroma plane by 0.05 * 2 pi in
YIQ space: the linear stand-in for an HSV hue shift), in that order, clipped to [0, 1]. All four
are affine in the pixel values, so they run as one 3 x 4 matrix per image (`jitter_matrix`) that
PIL applies in one pass; crop, resize and jitter stay in PIL until the one copy out. Every
random number comes from the `np.random.Generator` passed in, which Grain derives from the
pipeline seed and the element index, so a run is reproducible and a resumed run continues
with the same augmentations.
"""

from __future__ import annotations

import numpy as np
import simplejpeg
from PIL import Image

_RESAMPLE = {"lanczos": Image.LANCZOS, "bicubic": Image.BICUBIC, "bilinear": Image.BILINEAR}

# RGB <-> YIQ.
_RGB2YIQ = np.array([[0.299, 0.587, 0.114],
                     [0.595716, -0.274453, -0.321263],
                     [0.211456, -0.522591, 0.311135]], np.float32)
_YIQ2RGB = np.linalg.inv(_RGB2YIQ).astype(np.float32)
_RGB2YIQ64 = _RGB2YIQ.astype(np.float64)
_YIQ2RGB64 = np.linalg.inv(_RGB2YIQ64)


def decode_jpeg(data: bytes, where: str = "image",
                expected_shape: tuple[int, ...] | None = None) -> np.ndarray:
  """JPEG bytes -> uint8[H, W, 3] RGB; `expected_shape` (from features.json) is checked."""
  try:
    img = simplejpeg.decode_jpeg(bytes(data), colorspace="rgb")
  except Exception as e:  # simplejpeg raises ValueError with little context
    raise ValueError(f"{where}: cannot decode JPEG ({len(data)} bytes): {e}") from e
  if expected_shape is not None and tuple(img.shape) != tuple(expected_shape):
    raise ValueError(f"{where}: decoded image has shape {list(img.shape)}, features.json says "
                     f"{list(expected_shape)}")
  return img


def resize(image: np.ndarray, size: int, method: str = "lanczos",
           box: tuple[float, float, float, float] | None = None) -> np.ndarray:
  """uint8[H, W, 3] -> uint8[size, size, 3] (antialiased); `box` = (x0, y0, x1, y1) crop first."""
  if box is None and image.shape[:2] == (size, size):
    return image
  im = Image.fromarray(image)
  return np.asarray(im.resize((size, size), _RESAMPLE[method], box=box))


def random_crop_box(h: int, w: int, rng: np.random.Generator, area: float = 0.9) -> tuple[float, float, float, float]:
  """A square of `area` of the image's area (capped by the short side) at a random position."""
  side = min(np.sqrt(area * h * w), h, w)
  x0 = rng.uniform(0, w - side)
  y0 = rng.uniform(0, h - side)
  return (x0, y0, x0 + side, y0 + side)


def jitter_matrix(image_sum: float, num_values: int, rng: np.random.Generator, brightness: float = 0.2,
                  contrast: tuple[float, float] = (0.8, 1.2), saturation: tuple[float, float] = (0.8, 1.2),
                  hue: float = 0.05) -> tuple[float, ...]:
  """The colour jitter of the module doc as one affine map on uint8 RGB: a 12-tuple (3 x 4,
  rows = output channels, last column = offset) in PIL's `Image.convert(matrix=)` layout.

  With u the uint8 image, x = u / 255 + b after brightness and mu its mean, contrast gives
  c (x - mu) + mu = (c / 255) u + c b + (1 - c) mu, and saturation + hue are the 3 x 3 matrix M
  (YIQ), so out = 255 M x' = (c M) u + 255 M (c b + (1 - c) mu) 1. `image_sum` / `num_values`
  is the mean of u over all pixels and channels. Draws brightness, contrast, saturation, hue
  from `rng` in that order.
  """
  b = rng.uniform(-brightness, brightness)
  c = rng.uniform(*contrast)
  s = rng.uniform(*saturation)
  theta = rng.uniform(-hue, hue) * 2.0 * np.pi
  cos, sin = np.cos(theta), np.sin(theta)
  # Saturation scales the chroma (I, Q); hue turns it. One 3x3 matrix in RGB.
  chroma = np.array([[1, 0, 0], [0, s * cos, -s * sin], [0, s * sin, s * cos]])
  m = _YIQ2RGB64 @ chroma @ _RGB2YIQ64
  mu = image_sum / (255.0 * num_values) + b
  offset = 255.0 * (c * b + (1.0 - c) * mu) * m.sum(axis=1)
  return tuple(float(v) for v in np.concatenate([c * m, offset[:, None]], axis=1).ravel())


def _pil_sum(im: Image.Image) -> int:
  """Sum of all channel values of a uint8 PIL image, exact, from its histogram (one C pass)."""
  h = np.asarray(im.histogram(), np.int64).reshape(-1, 256)
  return int((h * np.arange(256)).sum())


def _jitter_pil(im: Image.Image, rng: np.random.Generator) -> Image.Image:
  mat = jitter_matrix(_pil_sum(im), im.width * im.height * 3, rng)
  # PIL applies it per pixel in float32: v = row . (r, g, b, 1) + 0.5, clamped to [0, 255] and
  # truncated, i.e. round(255 clip(x, 0, 1)) with halves up.
  return im.convert("RGB", mat)


def color_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
  """uint8[H, W, 3] -> uint8[H, W, 3]: brightness, contrast, saturation, hue (module doc), as
  one affine map per pixel (`jitter_matrix`), clipped to [0, 1] and rounded to uint8."""
  return np.asarray(_jitter_pil(Image.fromarray(np.ascontiguousarray(image)), rng))


def preprocess(data: bytes, size: int, rng: np.random.Generator | None = None, *, augment: bool = False,
               expected_shape: tuple[int, ...] | None = None, where: str = "image") -> np.ndarray:
  """JPEG bytes -> uint8[size, size, 3]: decode, (crop,) resize, (jitter).

  Training (augment=True) resizes with lanczos, evaluation with bicubic (SPEC §2, §1.1).
  `expected_shape` (from features.json) is checked after decoding.
  """
  return preprocess_decoded(decode_jpeg(data, where, expected_shape), size, rng, augment=augment)


def preprocess_decoded(img: np.ndarray, size: int, rng: np.random.Generator | None = None, *,
                       augment: bool = False) -> np.ndarray:
  """uint8[H, W, 3] -> uint8[size, size, 3]: (crop,) resize, (jitter); `preprocess` after decoding."""
  if not augment:
    return resize(img, size, "bicubic")
  if rng is None:
    raise ValueError("preprocess(augment=True) needs an rng")
  box = random_crop_box(img.shape[0], img.shape[1], rng)
  # Crop + resize and the jitter stay in PIL (one copy out at the end).
  im = Image.fromarray(img).resize((size, size), _RESAMPLE["lanczos"], box=box)
  return np.asarray(_jitter_pil(im, rng))
