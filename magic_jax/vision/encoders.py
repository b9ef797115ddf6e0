"""One place to get an encoder by name (`eq:rgb_vfm`), and the DINO-else-default choice.

Names:

- ``texture``: the weight-free default (`magic_jax.vision.default_encoder`), xi = 16, xi_f = 40.
- ``dino_vits16`` (the paper's: xi = 16, xi_f = 384), ``dino_vits8``, ``dino_vitb16``, ``dino_vitb8``:
  DINO v1 backbones; need the official checkpoint on disk (`magic_jax.vision.dino_weights`).
- ``random_vits16``, ``random_vits8``, ``random_vitb16``, ``random_vitb8``: the same ViTs with random
  weights (benchmarks, tests, and the "architecture without training" baseline of the analysis).

``default_encoder()`` (also ``load_encoder("auto")``) is the one choice every world makes when not told
otherwise, the analytic simulation study and the MJX scenes alike: DINO ViT-S/16 when its weights are
found, else the weight-free default.
"""
from __future__ import annotations

import logging
import os

from magic_jax.vision.default_encoder import TextureEncoder
from magic_jax.vision.dino_weights import find_dino_weights, load_dino_encoder, missing_weights_message
from magic_jax.vision.vit import random_vit_encoder

_VITS = {"vits16": "vit_small_patch16", "vits8": "vit_small_patch8",
         "vitb16": "vit_base_patch16", "vitb8": "vit_base_patch8"}
DINO_ENCODERS = {f"dino_{k}": v for k, v in _VITS.items()}
RANDOM_VIT_ENCODERS = {f"random_{k}": v for k, v in _VITS.items()}
DEFAULT_ENCODER = "texture"
ENCODER_NAMES = (DEFAULT_ENCODER, *DINO_ENCODERS, *RANDOM_VIT_ENCODERS)

_log = logging.getLogger(__name__)


def make_encoder(name: str, *, weights_path: str | os.PathLike | None = None,
                 weights_dir: str | os.PathLike | None = None, seed: int = 0):
    """The encoder called `name` (one of ENCODER_NAMES).

    Args:
      name: encoder name.
      weights_path: explicit DINO checkpoint file (DINO names only).
      weights_dir: folder searched for the official file names (default $MAGIC_JAX_DINO_DIR or
        ./checkpoints/dino).
      seed: initialisation seed of the random ViTs.
    Raises:
      ValueError for an unknown name; FileNotFoundError, saying where to put the file, when a DINO
      encoder is asked for and its weights are not on disk.
    """
    if name == DEFAULT_ENCODER:
        return TextureEncoder()
    if name in DINO_ENCODERS:
        return load_dino_encoder(DINO_ENCODERS[name], path=weights_path, directory=weights_dir)
    if name in RANDOM_VIT_ENCODERS:
        return random_vit_encoder(RANDOM_VIT_ENCODERS[name], seed=seed)
    raise ValueError(f"unknown encoder {name!r}; expected 'auto' or one of {ENCODER_NAMES}")


def default_encoder(*, weights_dir: str | os.PathLike | None = None):
    """The encoder every world uses unless told otherwise: DINO ViT-S/16 if its weights are on disk, else texture."""
    if find_dino_weights("vit_small_patch16", weights_dir) is not None:
        return make_encoder("dino_vits16", weights_dir=weights_dir)
    _log.info("%s Using the weight-free '%s' encoder.", missing_weights_message("vit_small_patch16", weights_dir),
              DEFAULT_ENCODER)
    return make_encoder(DEFAULT_ENCODER)


def load_encoder(name: str = "auto", *, weights_dir: str | os.PathLike | None = None, **kwargs):
    """`make_encoder(name)`, where "auto" means `default_encoder()`."""
    if name != "auto":
        return make_encoder(name, weights_dir=weights_dir, **kwargs)
    return default_encoder(weights_dir=weights_dir)
