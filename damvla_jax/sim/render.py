"""Rendering the tabletop scene.

1. `Renderer`: a pure-JAX ray caster of the scene's primitive geoms (plane, sphere, capsule,
   box) from the fixed third-person camera, with Lambert shading and a hard shadow from the
   scene's directional light. It runs inside the jitted, vmapped rollout on CPU and GPU alike
   (one primary ray per pixel, analytic intersections, no BVH: the scene has ~30 geoms).
2. `MujocoVideoRenderer`: MuJoCo's own OpenGL renderer (MUJOCO_GL=egl or osmesa) for
   rollout videos, with `write_video` (MP4 through imageio-ffmpeg when present, else GIF
   through pillow).
"""

from __future__ import annotations

import os

import numpy as np

import jax
import jax.numpy as jnp

from damvla_jax.sim import scene

_PLANE, _SPHERE, _CAPSULE, _BOX = 0, 2, 3, 6
_FAR = 1e3
_SKY_TOP = np.array([0.78, 0.80, 0.84], np.float32)
_SKY_BOTTOM = np.array([0.55, 0.55, 0.58], np.float32)


def camera_rays(image_size: int | tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
  """Origin float[3] and unit directions float[H*W, 3] (row-major, top row first) of the fixed
  third-person camera, with MuJoCo's pinhole convention (vertical fovy, looks along -z)."""
  h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
  xy = scene._look_xyaxes(scene.CAMERA_POS, scene.CAMERA_LOOKAT)
  x, y = xy[:3], xy[3:]
  z = np.cross(x, y)
  t = np.tan(np.deg2rad(scene.CAMERA_FOVY) / 2)
  u = (2 * (np.arange(w) + 0.5) / w - 1) * t * (w / h)
  v = (1 - 2 * (np.arange(h) + 0.5) / h) * t
  uu, vv = np.meshgrid(u, v)
  d = uu[..., None] * x + vv[..., None] * y - z
  d = d / np.linalg.norm(d, axis=-1, keepdims=True)
  return scene.CAMERA_POS.astype(np.float32), d.reshape(-1, 3).astype(np.float32)


def _hit_box(o, d, P, R, s):
  """o float[Rn,3] or [3], d float[Rn,3]; boxes P [B,3], R [B,3,3], s [B,3] -> t [Rn,B]."""
  ol = jnp.einsum("...k,bkj->...bj", o, R) - jnp.einsum("bk,bkj->bj", P, R)
  dl = jnp.einsum("rk,bkj->rbj", d, R)
  inv = 1.0 / jnp.where(jnp.abs(dl) < 1e-9, 1e-9, dl)
  t1, t2 = (-s - ol) * inv, (s - ol) * inv
  tmin = jnp.max(jnp.minimum(t1, t2), -1)
  tmax = jnp.min(jnp.maximum(t1, t2), -1)
  ok = (tmax >= tmin) & (tmin > 1e-4)
  return jnp.where(ok, tmin, _FAR)


def _hit_sphere(o, d, P, r):
  oc = o[..., None, :] - P  # [Rn,B,3] or [B,3]
  b = jnp.einsum("...bk,rk->rb", oc, d) if oc.ndim == 2 else jnp.einsum("rbk,rk->rb", oc, d)
  c = jnp.sum(oc * oc, -1) - r ** 2
  disc = b * b - c
  t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
  return jnp.where((disc >= 0) & (t > 1e-4), t, _FAR)


def _hit_capsule(o, d, P, R, s):
  r, h = s[:, 0], s[:, 1]
  ol = jnp.einsum("...k,bkj->...bj", o, R) - jnp.einsum("bk,bkj->bj", P, R)
  dl = jnp.einsum("rk,bkj->rbj", d, R)
  ol = jnp.broadcast_to(ol, dl.shape)
  a = dl[..., 0] ** 2 + dl[..., 1] ** 2
  b = 2 * (ol[..., 0] * dl[..., 0] + ol[..., 1] * dl[..., 1])
  c = ol[..., 0] ** 2 + ol[..., 1] ** 2 - r ** 2
  disc = b * b - 4 * a * c
  tc = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / (2 * jnp.maximum(a, 1e-12))
  zc = ol[..., 2] + tc * dl[..., 2]
  t = jnp.where((disc >= 0) & (a > 1e-12) & (jnp.abs(zc) <= h) & (tc > 1e-4), tc, _FAR)
  for sign in (-1.0, 1.0):
    oc = ol - jnp.stack([0 * h, 0 * h, sign * h], -1)
    bb = jnp.sum(oc * dl, -1)
    cc = jnp.sum(oc * oc, -1) - r ** 2
    dd = bb * bb - cc
    ts = -bb - jnp.sqrt(jnp.maximum(dd, 0.0))
    t = jnp.minimum(t, jnp.where((dd >= 0) & (ts > 1e-4), ts, _FAR))
  return t


def _hit_plane(o, d, P, R, s):
  n = R[:, :, 2]  # [B,3]
  dn = d @ n.T    # [Rn,B]
  on = jnp.einsum("...k,bk->...b", o, n) - jnp.sum(P * n, -1)
  t = -on / jnp.where(jnp.abs(dn) < 1e-9, -1e-9, dn)
  ok = (dn < 0) & (t > 1e-4)
  hit = o[..., None, :] + t[..., None] * d[:, None, :]
  loc = jnp.einsum("rbk,bkj->rbj", hit - P, R)
  finite = s[:, 0] > 0
  inside = (~finite) | ((jnp.abs(loc[..., 0]) <= s[:, 0]) & (jnp.abs(loc[..., 1]) <= s[:, 1]))
  return jnp.where(ok & inside, t, _FAR)


class Renderer:
  """Pure-JAX RGB renderer of the scene from the fixed camera.

  `render(geom_xpos float[G,3], geom_xmat float[G,3,3] or [G,9]) -> uint8[S, S, 3]` for one env;
  vmap it over envs. Geoms of other types than plane/sphere/capsule/box are skipped."""

  def __init__(self, image_size: int = 224, shadows: bool = True):
    m = scene.mj_model()
    self.image_size = int(image_size)
    self.shadows = shadows
    self._o, self._d = camera_rays(self.image_size)
    self._types = np.asarray(m.geom_type)
    self._size = np.asarray(m.geom_size, np.float32)
    self._rgb = np.asarray(m.geom_rgba[:, :3], np.float32)
    visible = np.asarray(m.geom_rgba[:, 3]) > 0
    self._groups = {t: np.nonzero((self._types == t) & visible)[0]
                    for t in (_PLANE, _SPHERE, _CAPSULE, _BOX)}
    light = -np.asarray(m.light_dir[0], np.float64)
    self._light = (light / np.linalg.norm(light)).astype(np.float32)

  def __hash__(self):
    return hash((self.image_size, self.shadows))

  def __eq__(self, other):
    return isinstance(other, Renderer) and (self.image_size, self.shadows) == (
        other.image_size, other.shadows)

  def _cast(self, o, d, xpos, xmat):
    """Nearest hit of rays (o [3] or [Rn,3], d [Rn,3]) -> (t [Rn], geom index [Rn])."""
    ts, ids = [], []
    for typ, idx in self._groups.items():
      if len(idx) == 0:
        continue
      P, R, s = xpos[idx], xmat[idx], jnp.asarray(self._size[idx])
      if typ == _BOX:
        t = _hit_box(o, d, P, R, s)
      elif typ == _SPHERE:
        t = _hit_sphere(o, d, P, s[:, 0])
      elif typ == _CAPSULE:
        t = _hit_capsule(o, d, P, R, s)
      else:
        t = _hit_plane(o, d, P, R, s)
      ts.append(t)
      ids.append(np.asarray(idx))
    t_all = jnp.concatenate(ts, -1)
    id_all = np.concatenate(ids)
    k = jnp.argmin(t_all, -1)
    return jnp.take_along_axis(t_all, k[:, None], -1)[:, 0], jnp.asarray(id_all)[k]

  def render(self, geom_xpos: jax.Array, geom_xmat: jax.Array) -> jax.Array:
    xpos = geom_xpos.astype(jnp.float32)
    xmat = geom_xmat.reshape(-1, 3, 3).astype(jnp.float32)
    o, d = jnp.asarray(self._o), jnp.asarray(self._d)
    t, g = self._cast(o, d, xpos, xmat)
    hit = t < _FAR * 0.5
    p = o + t[:, None] * d
    # normals of the winning geom, per type
    P, R = xpos[g], xmat[g]
    s = jnp.asarray(self._size)[g]
    typ = jnp.asarray(self._types)[g]
    loc = jnp.einsum("rk,rkj->rj", p - P, R)
    n_sphere = loc
    n_caps = loc - jnp.stack([0 * loc[:, 0], 0 * loc[:, 0], jnp.clip(loc[:, 2], -s[:, 1], s[:, 1])], -1)
    rel = jnp.abs(loc) / jnp.maximum(s, 1e-6)
    ax = jnp.argmax(rel, -1)
    n_box = jax.nn.one_hot(ax, 3) * jnp.sign(jnp.take_along_axis(loc, ax[:, None], -1))
    n_plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), loc.shape)
    tsel = typ[:, None]
    n_loc = jnp.where(tsel == _BOX, n_box, jnp.where(tsel == _CAPSULE, n_caps,
                      jnp.where(tsel == _SPHERE, n_sphere, n_plane)))
    n = jnp.einsum("rkj,rj->rk", R, n_loc)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    n = jnp.where(jnp.sum(n * d, -1, keepdims=True) > 0, -n, n)
    light = jnp.asarray(self._light)
    lam = jnp.maximum(jnp.sum(n * light, -1), 0.0)
    if self.shadows:
      ts, _ = self._cast(p + 2e-3 * n, jnp.broadcast_to(light, d.shape), xpos, xmat)
      lam = jnp.where(ts < _FAR * 0.5, 0.25 * lam, lam)
    base = jnp.asarray(self._rgb)[g]
    # a faint grid on the table plane so depth and motion are visible
    grid = ((jnp.floor(p[:, 0] / 0.1) + jnp.floor(p[:, 1] / 0.1)) % 2) * 0.05
    base = jnp.where((typ == _PLANE)[:, None], base * (0.95 + grid[:, None]), base)
    col = base * (0.45 + 0.6 * lam[:, None])
    sky = (_SKY_BOTTOM + (_SKY_TOP - _SKY_BOTTOM) * jnp.clip(d[:, 2:3] + 0.5, 0, 1))
    col = jnp.where(hit[:, None], col, sky)
    img = jnp.clip(col * 255.0 + 0.5, 0, 255).astype(jnp.uint8)
    return img.reshape(self.image_size, self.image_size, 3)


# ----------------------------------------------------------------------------------------
# MuJoCo's own renderer, for videos.
# ----------------------------------------------------------------------------------------
class MujocoVideoRenderer:
  """Renders recorded rollouts (qpos float[T, nq], mocap_pos float[T, nmocap, 3]) with
  MuJoCo's OpenGL renderer (video_renderer: the one per process, or None without GL)."""

  def __init__(self, height: int = 256, width: int = 256):
    import mujoco
    self._mujoco = mujoco
    self.model = scene.mj_model()
    self.data = mujoco.MjData(self.model)
    self.renderer = mujoco.Renderer(self.model, height, width)

  def frames(self, qpos: np.ndarray, mocap_pos: np.ndarray) -> np.ndarray:
    out = []
    for q, mp in zip(qpos, mocap_pos):
      self.data.qpos[:] = q
      self.data.mocap_pos[:] = mp
      self._mujoco.mj_forward(self.model, self.data)
      self.renderer.update_scene(self.data, camera="third_person")
      out.append(self.renderer.render().copy())
    return np.stack(out)


_VIDEO_RENDERERS: dict = {}


def video_renderer(height: int = 256, width: int = 256) -> "MujocoVideoRenderer | None":
  """The process's one MuJoCo video renderer of this size, or None without a headless GL
  backend. Made once and reused: a second GL context in the same process can abort it."""
  if (height, width) not in _VIDEO_RENDERERS:
    setup_gl()
    try:
      _VIDEO_RENDERERS[(height, width)] = MujocoVideoRenderer(height, width)
    except Exception:  # no GL backend: the caller falls back to the rollout's own frames
      _VIDEO_RENDERERS[(height, width)] = None
  return _VIDEO_RENDERERS[(height, width)]


def setup_gl() -> None:
  """Pick a headless GL backend before mujoco.Renderer is made (egl, else osmesa)."""
  os.environ.setdefault("MUJOCO_GL", "egl")
  os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def write_video(path: str, frames: np.ndarray, fps: int = 5) -> str:
  """frames uint8[T, H, W, 3] -> an MP4 (if imageio with ffmpeg is installed and path ends in
  .mp4) or a GIF (pillow). Returns the path written (the suffix may change to .gif)."""
  frames = np.asarray(frames, np.uint8)
  if path.endswith(".mp4"):
    try:
      import imageio.v2 as imageio
      imageio.mimwrite(path, list(frames), fps=fps)
      return path
    except Exception:  # no ffmpeg writer: fall back to GIF
      path = path[:-4] + ".gif"
  from PIL import Image
  imgs = [Image.fromarray(f) for f in frames]
  imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
  return path
