"""Seeded procedural terrain images, the paper's night / adversarial variants, and terrain photos from files.

The simulation of `sec:simulation` shows the vision encoder one 480 x 640 RGB image per terrain
(`fig:toy_environment`a). We cannot ship photographs, so the images are drawn here from a seed: the
paper's sand, grass and ice, and the concrete, flagstone and gravel grounds of the MJX scenes
(`envs.mjx_scenes`). This is the one image generator of every world. A researcher's own photo can
stand in for any of them: wherever a terrain image name is accepted, a path ending in .png, .jpg or
.jpeg is loaded from that file (`load_terrain_image`) instead of drawn.

Bit-for-bit reproducibility: every pixel is computed in float64 from the PCG64 stream of
``numpy.random.default_rng`` (platform-independent) with only +, -, *, /, sqrt, floor, abs,
min/max, indexing and sequential cumulative sums. No sin/exp/log, no BLAS, no FFT, no
normal sampling (those go through libm or SIMD kernels whose last bits differ between CPUs), so
the uint8 bytes do not depend on the machine. ``generate_terrain`` returns uint8 (h, w, 3);
``experiments/make_terrains.py`` writes them to ``assets/terrain/*.png``.
"""
from __future__ import annotations

import os

import numpy as np

TERRAIN_NAMES = ("sand", "grass", "ice")
"""Terrain ids used everywhere: 0 = sand, 1 = grass, 2 = ice."""

ADVERSARIAL_NAMES = ("sand_lookalike", "ice_changed")
"""Adversarial scenario (`fig:toy_model_adversarial`): a sand that looks like sand (deep-sand pit)
and an ice whose appearance was changed."""

GROUND_NAMES = ("concrete", "flagstone", "gravel")
"""The other grounds of the MJX scenes: the hard floor of system identification, and the grippy and
slipping slopes of `sec:experiments_mars_slopes_JPL`."""

GENERATOR_NAMES = TERRAIN_NAMES + ADVERSARIAL_NAMES + GROUND_NAMES

IMAGE_FILE_SUFFIXES = (".png", ".jpg", ".jpeg")
"""A terrain name ending in one of these (any case) is an image file, not a generator name."""

IMAGE_SHAPE = (480, 640)
"""The paper's terrain image size (h, w) (`sec:simulation`)."""

NIGHT_BRIGHTNESS = 0.3
"""Multiplicative brightness of the night scenario (the paper darkens each image uniformly)."""

_STREAM_ID = {name: i + 1 for i, name in enumerate(GENERATOR_NAMES)}


def _rng(name: str, seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), _STREAM_ID[name]]))


def _smoothstep(t: np.ndarray) -> np.ndarray:
    return t * t * (3.0 - 2.0 * t)


def _interp_axis(lattice: np.ndarray, n: int, cell: float, axis: int) -> np.ndarray:
    """Smoothstep interpolation of a lattice along one axis onto n pixels, lattice spacing `cell`."""
    pos = np.arange(n, dtype=np.float64) / cell
    i0 = np.floor(pos).astype(np.int64)
    t = _smoothstep(pos - i0)
    a = np.take(lattice, i0, axis=axis)
    b = np.take(lattice, i0 + 1, axis=axis)
    shape = [1] * lattice.ndim
    shape[axis] = n
    t = t.reshape(shape)
    return a + (b - a) * t


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth random field in [0, 1] with features of about `cell` pixels (smoothstep value noise)."""
    h, w = shape
    gh, gw = int(h / cell) + 2, int(w / cell) + 2
    lattice = rng.random((gh, gw))
    rows = _interp_axis(lattice, h, cell, axis=0)
    return _interp_axis(rows, w, cell, axis=1)


def fbm(rng: np.random.Generator, shape: tuple[int, int], cell: float, octaves: int = 4,
        gain: float = 0.5) -> np.ndarray:
    """Fractal sum of value noise, cells cell, cell/2, ...; rescaled to [0, 1] by its weight sum."""
    total = np.zeros(shape)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        total = total + amp * value_noise(rng, shape, max(cell / 2**k, 1.0))
        norm += amp
        amp *= gain
    return total / norm


def box_blur(img: np.ndarray, radius: int) -> np.ndarray:
    """Box blur of a (h, w) or (h, w, c) array with edge replication, via sequential cumulative sums."""
    if radius <= 0:
        return img
    out = img
    for axis in (0, 1):
        pad = [(0, 0)] * img.ndim
        pad[axis] = (radius + 1, radius)
        c = np.cumsum(np.pad(out, pad, mode="edge"), axis=axis)
        n = out.shape[axis]
        hi = np.take(c, np.arange(2 * radius + 1, 2 * radius + 1 + n), axis=axis)
        lo = np.take(c, np.arange(0, n), axis=axis)
        out = (hi - lo) / (2 * radius + 1)
    return out


def _unit_direction(rng: np.random.Generator) -> tuple[float, float]:
    while True:
        u = rng.random(2) * 2.0 - 1.0
        r2 = float(u[0] * u[0] + u[1] * u[1])
        if 0.04 < r2 <= 1.0:
            r = np.sqrt(r2)
            return float(u[0] / r), float(u[1] / r)


def _coords(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    h, w = shape
    y = np.arange(h, dtype=np.float64)[:, None] * np.ones((1, w))
    x = np.ones((h, 1)) * np.arange(w, dtype=np.float64)[None, :]
    return y, x


def _draw_strokes(shape, starts, vecs, keys_per_stroke, n_steps, width):
    """Rasterise straight strokes into a key image: each pixel keeps the max key drawn on it (-1 = none).

    Strokes are sampled at `n_steps` points; the key of point j of stroke i is i * n_steps + j, so
    later strokes cover earlier ones and the tip covers the base; max is order-independent.
    """
    h, w = shape
    t = np.arange(n_steps, dtype=np.float64) / max(n_steps - 1, 1)
    py = starts[:, 0:1] + vecs[:, 0:1] * t[None, :]
    px = starts[:, 1:2] + vecs[:, 1:2] * t[None, :]
    keys = keys_per_stroke[:, None] * n_steps + np.arange(n_steps)[None, :]
    img = np.full(h * w, -1, dtype=np.int64)
    for dx in range(width):
        iy = np.floor(py).astype(np.int64)
        ix = np.floor(px).astype(np.int64) + dx
        ok = (iy >= 0) & (iy < h) & (ix >= 0) & (ix < w)
        np.maximum.at(img, (iy * w + ix)[ok], keys[ok])
    return img.reshape(h, w)


def _sand(rng: np.random.Generator, shape, lookalike: bool = False) -> np.ndarray:
    """Beige sand: wind ripples with a warped crest line, dune-scale shading and grain speckle."""
    y, x = _coords(shape)
    dy, dx = _unit_direction(rng)
    wavelength = 26.0 if not lookalike else 29.0
    warp = fbm(rng, shape, 120.0, octaves=3)
    phase = (x * dx + y * dy) / wavelength + 2.5 * warp
    p = phase - np.floor(phase)
    # asymmetric ripple: slow rise on the windward side, steep lee face
    rise = np.minimum(p / 0.75, 1.0)
    fall = np.maximum((p - 0.75) / 0.25, 0.0)
    ripple = _smoothstep(rise) - _smoothstep(fall)
    dunes = fbm(rng, shape, 200.0, octaves=3)
    grain = rng.random(shape)
    coarse = box_blur(rng.random(shape), 1)
    base = np.array([0.80, 0.68, 0.48]) if not lookalike else np.array([0.79, 0.665, 0.465])
    shade = 0.84 + 0.12 * ripple + 0.16 * (dunes - 0.5) + 0.10 * (grain - 0.5) + 0.10 * (coarse - 0.5)
    img = base[None, None, :] * shade[:, :, None]
    # sparse dark and light grains
    speck = rng.random(shape)
    img = np.where((speck < 0.015)[:, :, None], img * 0.72, img)
    img = np.where((speck > 0.992)[:, :, None], np.minimum(img * 1.18, 1.0), img)
    return img


def _grass(rng: np.random.Generator, shape) -> np.ndarray:
    """Green grass: thousands of thin, mostly upright blades over dark soil, lighter at the tips."""
    h, w = shape
    soil = 0.55 + 0.45 * fbm(rng, shape, 40.0, octaves=3)
    img = np.array([0.20, 0.17, 0.08])[None, None, :] * soil[:, :, None]
    n_blades = int(h * w / 22)
    n_steps = 24
    length = 12.0 + 22.0 * rng.random(n_blades)
    lean = (rng.random(n_blades) - 0.5) * 1.1 + 0.25 * (rng.random() - 0.5)
    norm = np.sqrt(1.0 + lean * lean)
    vecs = np.stack([-length / norm, length * lean / norm], axis=1)  # blades grow upwards
    starts = np.stack([rng.random(n_blades) * (h + 30.0), rng.random(n_blades) * (w + 20.0) - 10.0], axis=1)
    keys = _draw_strokes(shape, starts, vecs, np.arange(n_blades), n_steps, width=2)
    blade = keys // n_steps
    tip = (keys % n_steps) / (n_steps - 1.0)
    hue = rng.random(n_blades)
    light = rng.random(n_blades)
    palette_dark = np.array([0.16, 0.36, 0.08])
    palette_yellow = np.array([0.42, 0.55, 0.14])
    b = np.maximum(blade, 0)
    col = palette_dark[None, None, :] + (palette_yellow - palette_dark)[None, None, :] * hue[b][:, :, None]
    col = col * (0.65 + 0.35 * light[b][:, :, None]) * (0.75 + 0.45 * tip[:, :, None])
    img = np.where((keys >= 0)[:, :, None], col, img)
    moist = fbm(rng, shape, 150.0, octaves=2)
    return img * (0.85 + 0.3 * (moist - 0.5))[:, :, None]


def _random_walk_strokes(rng, shape, n_cracks, n_segments, seg_len):
    """Crack polylines as strokes: random walks with a persistent heading."""
    h, w = shape
    starts, vecs = [], []
    for _ in range(n_cracks):
        p = np.array([rng.random() * h, rng.random() * w])
        d = np.array(_unit_direction(rng))
        for _ in range(n_segments):
            turn = (rng.random(2) - 0.5) * 0.9
            d = d + turn
            d = d / np.sqrt(d[0] * d[0] + d[1] * d[1])
            step = d * seg_len * (0.5 + rng.random())
            starts.append(p.copy())
            vecs.append(step)
            p = p + step
    return np.array(starts), np.array(vecs)


def _ice(rng: np.random.Generator, shape, changed: bool = False) -> np.ndarray:
    """Pale blue ice: smooth sheen, frosty clouds, thin white cracks and trapped bubbles.

    ``changed=True`` is the adversarial ice (`fig:toy_model_adversarial`): teal, darker, densely
    cracked with frost crystals, i.e. a distinct look for a terrain of similar dynamics.
    """
    h, w = shape
    y, x = _coords(shape)
    sheen = fbm(rng, shape, 260.0, octaves=2)
    frost = fbm(rng, shape, 60.0, octaves=4)
    frost = np.maximum(frost - 0.5, 0.0) * 2.0
    if not changed:
        deep = np.array([0.55, 0.70, 0.84])
        base = np.array([0.76, 0.86, 0.94])
        white = np.array([0.95, 0.97, 1.0])
        depth = _smoothstep(fbm(rng, shape, 180.0, octaves=3))
        img = deep[None, None, :] + (base - deep)[None, None, :] * depth[:, :, None]
        img = img * (0.94 + 0.12 * sheen)[:, :, None]
        img = img + (white - img) * (0.8 * frost)[:, :, None]
        n_cracks, n_seg, seg_len = int(h * w / 40000) + 4, 14, 16.0
    else:
        base = np.array([0.36, 0.60, 0.64])
        white = np.array([0.70, 0.88, 0.86])
        img = base[None, None, :] * (0.85 + 0.3 * sheen)[:, :, None]
        img = img + (white - img) * (0.6 * frost)[:, :, None]
        n_cracks, n_seg, seg_len = int(h * w / 5000) + 8, 10, 9.0
    starts, vecs = _random_walk_strokes(rng, shape, n_cracks, n_seg, seg_len)
    keys = _draw_strokes(shape, starts, vecs, np.arange(len(starts)), 16, width=1)
    crack = box_blur((keys >= 0).astype(np.float64), 1)
    crack_col = np.array([0.98, 0.99, 1.0]) if not changed else np.array([0.12, 0.25, 0.30])
    img = img + (crack_col - img) * np.minimum(crack * 1.8, 1.0)[:, :, None]
    bubbles = box_blur((rng.random(shape) < 0.0008).astype(np.float64), 1) * 9.0
    img = img + (white - img) * np.minimum(bubbles, 1.0)[:, :, None] * 0.7
    fine = box_blur(rng.random(shape), 2) - 0.5
    return img * (1.0 + 0.03 * fine)[:, :, None]


def _concrete(rng: np.random.Generator, shape) -> np.ndarray:
    """Smooth grey concrete with faint mottling."""
    lum = 0.9 + 0.1 * value_noise(rng, shape, 24.0) + 0.03 * rng.random(shape)
    return np.array([0.62, 0.62, 0.60])[None, None, :] * lum[:, :, None]


def _flagstone(rng: np.random.Generator, shape) -> np.ndarray:
    """Large stone slabs of varying tone separated by dark joints (Voronoi cells of 12 random centres)."""
    h, w = shape
    y, x = _coords(shape)
    centres = rng.random((12, 2)) * np.array([h, w], dtype=np.float64)
    dy, dx = y[:, :, None] - centres[:, 0], x[:, :, None] - centres[:, 1]
    d2 = dy * dy + dx * dx
    tone = 0.85 + 0.3 * rng.random(12)
    slab = tone[np.argmin(d2, axis=-1)]
    nearest = np.sqrt(np.sort(d2, axis=-1)[:, :, :2])
    joint = np.clip((nearest[:, :, 1] - nearest[:, :, 0]) / 3.0, 0.0, 1.0)
    lum = slab * (0.45 + 0.55 * joint) + 0.05 * value_noise(rng, shape, 6.0)
    return np.array([0.55, 0.45, 0.38])[None, None, :] * lum[:, :, None]


def _gravel(rng: np.random.Generator, shape) -> np.ndarray:
    """Dense small pebbles: high-frequency blobs of grey-brown."""
    lum = 0.55 + 0.5 * value_noise(rng, shape, 2.5) + 0.15 * rng.random(shape)
    return np.array([0.50, 0.47, 0.44])[None, None, :] * lum[:, :, None]


_GROUNDS = {"concrete": _concrete, "flagstone": _flagstone, "gravel": _gravel}


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.floor(np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _check_shape(shape) -> tuple[int, int]:
    if len(shape) != 2 or int(shape[0]) < 16 or int(shape[1]) < 16:
        raise ValueError(f"terrain image shape must be (h, w) with h, w >= 16, got {shape!r}")
    return int(shape[0]), int(shape[1])


MIN_SOURCE_PX = 16   # the smallest terrain photo accepted, per side (as the smallest tile of _check_shape)


def is_image_file(name) -> bool:
    """Whether a terrain image name is a path to an image file (ends in .png, .jpg or .jpeg, any case)."""
    return isinstance(name, (str, os.PathLike)) and os.fspath(name).lower().endswith(IMAGE_FILE_SUFFIXES)


def _read_rgb(path: str):
    """The file's pixels as a Pillow RGB image; 16-bit grey scaled to 8 bits (Pillow's convert would clip it)."""
    from PIL import Image  # Pillow is a requirement of matplotlib

    with Image.open(path) as im:
        im.load()
        if im.mode.startswith("I;16") or im.mode == "I":
            grey = np.floor(np.clip(np.asarray(im, np.float64) / 257.0, 0.0, 255.0) + 0.5).astype(np.uint8)
            return Image.fromarray(np.repeat(grey[:, :, None], 3, axis=2), "RGB")
        return im.convert("RGB")


def load_terrain_image(path, shape: tuple[int, int] = IMAGE_SHAPE) -> np.ndarray:
    """A terrain photo from a PNG or JPEG file of any size, as uint8 RGB (h, w, 3) like `generate_terrain`.

    The photo is centre-cropped to the aspect ratio of ``shape`` (so its texture is not stretched), then
    resized to ``shape``: area average when shrinking (Pillow's box filter), bilinear when enlarging. Both
    run in integer fixed point without transcendental functions, so a PNG gives the same bytes on every
    machine; JPEG decoding may differ between libjpeg builds. Alpha is dropped, grey becomes RGB.

    Raises:
      ValueError for a name without a .png/.jpg/.jpeg suffix, a missing file, one that cannot be read, or a photo
      smaller than ``MIN_SOURCE_PX`` pixels a side.
    """
    if not is_image_file(path):
        raise ValueError(f"terrain image file must end in one of {IMAGE_FILE_SUFFIXES}, got {path!r}")
    h, w = _check_shape(shape)
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"terrain image file {path!r} not found")
    from PIL import Image

    try:
        im = _read_rgb(path)
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        raise ValueError(f"cannot read terrain image file {path!r}: {e}") from e
    src_w, src_h = im.size
    if min(src_w, src_h) < MIN_SOURCE_PX:
        raise ValueError(f"terrain image file {path!r} is {src_w} x {src_h} pixels; a terrain photo must be at least "
                         f"{MIN_SOURCE_PX} x {MIN_SOURCE_PX} (a texture cannot be read from fewer)")
    if src_w * h > src_h * w:           # wider than the tile: crop the sides
        crop_w, crop_h = max(1, round(src_h * w / h)), src_h
    else:                               # taller: crop top and bottom
        crop_w, crop_h = src_w, max(1, round(src_w * h / w))
    left, top = (src_w - crop_w) // 2, (src_h - crop_h) // 2
    resample = Image.Resampling.BOX if crop_h > h else Image.Resampling.BILINEAR
    out = im.resize((w, h), resample=resample, box=(left, top, left + crop_w, top + crop_h))
    return np.asarray(out, np.uint8).reshape(h, w, 3)


def generate_terrain(name: str, seed: int = 0, shape: tuple[int, int] = IMAGE_SHAPE) -> np.ndarray:
    """One terrain image, uint8 RGB of shape (h, w, 3); same (name, seed, shape), same bytes.

    Args:
      name: one of GENERATOR_NAMES (sand, grass, ice, sand_lookalike, ice_changed, concrete, flagstone,
        gravel), or a path to a .png/.jpg/.jpeg file, loaded by `load_terrain_image` (seed unused).
      seed: any non-negative integer; different seeds give different images of the same terrain.
      shape: (h, w) in pixels; default the paper's 480 x 640.
    """
    from_file = is_image_file(name)
    if not from_file and name not in _STREAM_ID:
        raise ValueError(f"unknown terrain {name!r}; expected one of {GENERATOR_NAMES} "
                         f"or an image file ending in one of {IMAGE_FILE_SUFFIXES}")
    if int(seed) < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    shape = _check_shape(shape)
    if from_file:
        return load_terrain_image(name, shape)
    rng = _rng(name, seed)
    if name in _GROUNDS:
        img = _GROUNDS[name](rng, shape)
    elif name == "sand":
        img = _sand(rng, shape)
    elif name == "sand_lookalike":
        img = _sand(rng, shape, lookalike=True)
    elif name == "grass":
        img = _grass(rng, shape)
    elif name == "ice":
        img = _ice(rng, shape)
    else:
        img = _ice(rng, shape, changed=True)
    return _to_uint8(img)


def darken(image: np.ndarray, brightness: float = NIGHT_BRIGHTNESS) -> np.ndarray:
    """Night variant: every pixel scaled by `brightness` (uniform darkening, as in the paper), uint8 in/out."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"darken expects a uint8 image, got {image.dtype}")
    if not 0.0 < brightness <= 1.0:
        raise ValueError(f"brightness must be in (0, 1], got {brightness}")
    return np.floor(image.astype(np.float64) * brightness + 0.5).astype(np.uint8)


def to_float(image: np.ndarray) -> np.ndarray:
    """uint8 RGB -> float32 RGB in [0, 1], the encoders' input."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"to_float expects a uint8 image, got {image.dtype}")
    return image.astype(np.float32) / np.float32(255.0)


def terrain_image(name: str, seed: int = 0, shape: tuple[int, int] = IMAGE_SHAPE,
                  night: bool = False) -> np.ndarray:
    """Float32 RGB in [0, 1] of `generate_terrain` (optionally darkened), identical to the asset PNG's pixels."""
    img = generate_terrain(name, seed, shape)
    if night:
        img = darken(img)
    return to_float(img)


def crossing_mask(shape: tuple[int, int], seed: int = 0, band: float = 800.0) -> np.ndarray:
    """Fraction (h, w) in [0, 1] of the second terrain along a left-to-right crossing.

    Inside a central band of `band` pixels the second terrain appears in irregular islands whose
    share rises linearly from 0 to 1 (value noise thresholded at a ramp; the noise is equalised by
    its ranks so the share is exactly the ramp); left of the band is all first terrain, right all second.
    """
    h, w = _check_shape(shape)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 101]))
    noise = fbm(rng, (h, w), 48.0, octaves=3)
    ranks = np.empty(h * w)
    ranks[np.argsort(noise.ravel(), kind="stable")] = (np.arange(h * w) + 0.5) / (h * w)
    _, x = _coords((h, w))
    ramp = np.clip((x - (w - band) / 2.0) / band, 0.0, 1.0)
    return box_blur((ranks.reshape(h, w) < ramp).astype(np.float64), 2)


def crossing_canvas(from_name: str, to_name: str, shape: tuple[int, int], seed: int = 0,
                    band: float = 800.0) -> tuple[np.ndarray, np.ndarray]:
    """A wide uint8 canvas (h, w, 3) turning from `from_name` into `to_name`, and its mask (`crossing_mask`).

    Like the flagstone-to-gravel drive of `fig:sequencial_images_dino`, the middle of the canvas mixes both.
    """
    shape = _check_shape(shape)
    a = generate_terrain(from_name, seed, shape).astype(np.float64)
    b = generate_terrain(to_name, seed + 1, shape).astype(np.float64)
    mask = crossing_mask(shape, seed, band)
    return _to_uint8((a + (b - a) * mask[:, :, None]) / 255.0), mask


def crossing_sequence(from_name: str, to_name: str, n_images: int = 45,
                      image_shape: tuple[int, int] = IMAGE_SHAPE, step: int = 32,
                      seed: int = 0, band: float = 800.0) -> tuple[np.ndarray, np.ndarray]:
    """Frames (n, h, w, 3) uint8 of a camera sliding `step` pixels per frame across a crossing, and their masks (n, h, w)."""
    if n_images < 2:
        raise ValueError(f"n_images must be >= 2, got {n_images}")
    h, w = _check_shape(image_shape)
    canvas, mask = crossing_canvas(from_name, to_name, (h, w + (n_images - 1) * step), seed, band)
    frames = np.stack([canvas[:, k * step:k * step + w] for k in range(n_images)])
    masks = np.stack([mask[:, k * step:k * step + w] for k in range(n_images)])
    return frames, masks
