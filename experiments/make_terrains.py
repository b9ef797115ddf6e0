"""Regenerate the terrain images in assets/terrain/ from their seeds (bit for bit).

    python -m experiments.make_terrains            # writes assets/terrain/*.png
    python -m experiments.make_terrains --check    # exits 1 if a committed PNG differs from the generator

Images (480 x 640 RGB, seed 0): sand, grass, ice (`fig:toy_environment`); their night versions
<name>_night.png (uniformly darkened to 30 % brightness, `fig:toy_model_night`); and the adversarial
sand_lookalike.png and ice_changed.png (`fig:toy_model_adversarial`).
"""
from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from magic_jax.vision import terrain_images as ti

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets" / "terrain"


def asset_images(seed: int = 0) -> dict[str, np.ndarray]:
    """{file stem: uint8 image} of every committed terrain asset."""
    images = {}
    for name in ti.TERRAIN_NAMES:
        images[name] = ti.generate_terrain(name, seed)
        images[f"{name}_night"] = ti.darken(images[name])
    for name in ti.ADVERSARIAL_NAMES:
        images[name] = ti.generate_terrain(name, seed)
    return images


def write_png(image: np.ndarray, path: Path) -> None:
    """8-bit RGB PNG, maximum zlib compression, no metadata; written atomically."""
    import io

    from magic_jax.report import atomic_write_bytes

    buf = io.BytesIO()
    Image.fromarray(image, "RGB").save(buf, format="PNG", compress_level=9)
    atomic_write_bytes(str(path), buf.getvalue())


def read_png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def main(argv=None) -> int:
    from experiments.cli import tool_args

    args = tool_args(argv, __doc__, ASSET_DIR, "check", "compare the PNGs on disk with the generator")
    bad = 0
    for stem, image in asset_images().items():
        path = args.out / f"{stem}.png"
        digest = hashlib.sha256(image.tobytes()).hexdigest()[:16]
        if args.check:
            ok = path.is_file() and np.array_equal(read_png(path), image)
            bad += not ok
            print(f"{'ok  ' if ok else 'DIFF'} {path} pixels sha256 {digest}")
        else:
            write_png(image, path)
            print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB, pixels sha256 {digest})")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
