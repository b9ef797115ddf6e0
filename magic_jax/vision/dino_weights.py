"""Loading DINO checkpoints into the Flax ViT, without ever unpickling arbitrary objects.

Accepted files:

- ``.pth`` / ``.pt``: the official DINO files (``dino_deitsmall16_pretrain.pth`` and siblings, or a
  timm ``state_dict``), read with ``torch.load(..., weights_only=True)``; needs torch installed.
- ``.npz``: arrays keyed by the PyTorch names, read with ``np.load(allow_pickle=False)``;
  ``python -m experiments.convert_dino`` writes one from a ``.pth``.
- ``.safetensors``: read by the small reader below (no dependency).

Keys keep PyTorch's names and layouts (``blocks.0.attn.qkv.weight`` of shape (3d, d), ...). A
checkpoint with missing, misshapen or unexpected keys is rejected with a ValueError naming them.
Nothing here touches the network: the weights must already be on disk.

This is the only module of magic_jax that does file I/O.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from magic_jax.vision.vit import VIT_CONFIGS, ViTConfig, ViTEncoder

DINO_FILES = {
    "vit_small_patch16": "dino_deitsmall16_pretrain",
    "vit_small_patch8": "dino_deitsmall8_pretrain",
    "vit_base_patch16": "dino_vitbase16_pretrain",
    "vit_base_patch8": "dino_vitbase8_pretrain",
}
"""File stems of the official DINO v1 backbone checkpoints, per ViT configuration."""

DINO_URL = "https://dl.fbaipublicfiles.com/dino/{stem}/{stem}.pth"
WEIGHTS_DIR_ENV = "MAGIC_JAX_DINO_DIR"
DEFAULT_WEIGHTS_DIR = Path("checkpoints") / "dino"
WEIGHT_SUFFIXES = (".npz", ".safetensors", ".pth", ".pt")

_IGNORED = re.compile(r"^(head|fc_norm|head_drop)\.")  # classifier parts that timm/DINO files may carry


def weights_dir(path: str | os.PathLike | None = None) -> Path:
    """Where DINO weights are looked for: `path`, else $MAGIC_JAX_DINO_DIR, else ./checkpoints/dino."""
    if path is not None:
        return Path(path)
    return Path(os.environ.get(WEIGHTS_DIR_ENV, DEFAULT_WEIGHTS_DIR))


def find_dino_weights(model: str = "vit_small_patch16", directory: str | os.PathLike | None = None) -> Path | None:
    """The first of <stem>.npz, .safetensors, .pth, .pt present in the weights directory, else None."""
    if model not in DINO_FILES:
        raise ValueError(f"unknown DINO model {model!r}; expected one of {tuple(DINO_FILES)}")
    base = weights_dir(directory)
    for suffix in WEIGHT_SUFFIXES:
        candidate = base / (DINO_FILES[model] + suffix)
        if candidate.is_file():
            return candidate
    return None


def missing_weights_message(model: str = "vit_small_patch16", directory: str | os.PathLike | None = None) -> str:
    """What to do when no checkpoint is on disk (nothing is downloaded at run time)."""
    stem = DINO_FILES[model]
    base = weights_dir(directory)
    return (
        f"No DINO weights for {model}: expected {base / (stem + '.pth')} (or .npz / .safetensors). "
        f"On a machine with internet, download {DINO_URL.format(stem=stem)} and put it in {base}/ "
        f"(or point ${WEIGHTS_DIR_ENV} at its folder). Without torch, convert it first elsewhere: "
        f"python -m experiments.convert_dino {stem}.pth {stem}.npz. "
        "magic_jax never downloads weights.")


def _read_safetensors(path: Path) -> dict[str, np.ndarray]:
    dtypes = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "BF16": None}
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    try:
        if not 2 <= n <= len(raw) - 8:
            raise ValueError(f"header length {n} does not fit a {len(raw)}-byte file")
        header = json.loads(raw[8:8 + n])
        if not isinstance(header, dict):
            raise ValueError("the header is not a JSON object")
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a safetensors weights file ({e})") from None
    data = memoryview(raw)[8 + n:]
    out = {}
    for key, info in header.items():
        if key == "__metadata__":
            continue
        if info["dtype"] not in dtypes:
            raise ValueError(f"{path}: tensor {key!r} has unsupported dtype {info['dtype']}")
        start, end = info["data_offsets"]
        buf = data[start:end]
        if info["dtype"] == "BF16":
            bits = np.frombuffer(buf, np.uint16).astype(np.uint32) << 16
            arr = bits.view(np.float32)
        else:
            arr = np.frombuffer(buf, dtypes[info["dtype"]])
        out[key] = arr.reshape(info["shape"]).astype(np.float32)
    return out


def _read_pth(path: Path) -> dict[str, np.ndarray]:
    try:
        import torch
    except ImportError as err:
        raise ImportError(
            f"reading {path} needs torch; install it, or convert the file to .npz on a machine that has "
            f"torch: python -m experiments.convert_dino {path.name} {path.stem}.npz") from err
    import pickle

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError) as e:   # weights_only refuses objects
        raise ValueError(f"{path}: refused as a weights file: torch.load(weights_only=True) only reads tensors "
                         f"and plain containers, and this file holds something else or is corrupt "
                         f"({type(e).__name__}: {' '.join(str(e).split())[:200]})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(obj).__name__}")
    for wrapper in ("teacher", "state_dict", "model"):  # DINO full checkpoints keep the EMA teacher
        if wrapper in obj and isinstance(obj[wrapper], dict):
            obj = obj[wrapper]
            break
    return {k: v.detach().float().numpy() for k, v in obj.items() if hasattr(v, "detach")}


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a checkpoint file into {pytorch_key: float32 array}, by suffix; never unpickles objects."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        import zipfile

        try:
            f = np.load(path, allow_pickle=False)
            if not hasattr(f, "files"):
                raise ValueError("a bare array, not an .npz archive of named arrays")
            with f:
                return {k: f[k].astype(np.float32) for k in f.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            from magic_jax.validation import load_error_reason

            raise ValueError(f"{path}: refused as a weights file: {load_error_reason(e)}") from None
    if suffix == ".safetensors":
        return _read_safetensors(path)
    if suffix in (".pth", ".pt"):
        return _read_pth(path)
    raise ValueError(f"{path}: unsupported checkpoint suffix {suffix!r}; expected one of {WEIGHT_SUFFIXES}")


def clean_state_dict(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Strip DDP/DINO wrappers ('module.', 'backbone.') and drop classifier-head keys."""
    out = {}
    for key, value in state.items():
        for prefix in ("module.", "backbone."):
            if key.startswith(prefix):
                key = key[len(prefix):]
        if not _IGNORED.match(key):
            out[key] = np.asarray(value)
    return out


def expected_shapes(config: ViTConfig) -> dict[str, tuple[int, ...]]:
    """PyTorch key -> shape of a DINO/timm ViT backbone of this configuration."""
    d, p, f = config.embed_dim, config.patch_size, config.mlp_dim
    shapes = {
        "cls_token": (1, 1, d),
        "pos_embed": (1, 1 + config.grid_size**2, d),
        "patch_embed.proj.weight": (d, 3, p, p),
        "patch_embed.proj.bias": (d,),
        "norm.weight": (d,),
        "norm.bias": (d,),
    }
    for i in range(config.depth):
        b = f"blocks.{i}."
        shapes.update({
            b + "norm1.weight": (d,), b + "norm1.bias": (d,),
            b + "attn.qkv.weight": (3 * d, d), b + "attn.qkv.bias": (3 * d,),
            b + "attn.proj.weight": (d, d), b + "attn.proj.bias": (d,),
            b + "norm2.weight": (d,), b + "norm2.bias": (d,),
            b + "mlp.fc1.weight": (f, d), b + "mlp.fc1.bias": (f,),
            b + "mlp.fc2.weight": (d, f), b + "mlp.fc2.bias": (d,),
        })
    return shapes


def validate_state_dict(state: dict[str, np.ndarray], config: ViTConfig) -> None:
    """Raise ValueError naming every missing, misshapen and unexpected key."""
    want = expected_shapes(config)
    missing = sorted(k for k in want if k not in state)
    unexpected = sorted(k for k in state if k not in want)
    misshapen = sorted(f"{k}: {tuple(np.shape(state[k]))} != {want[k]}"
                       for k in want if k in state and tuple(np.shape(state[k])) != want[k])
    problems = []
    if missing:
        problems.append(f"missing keys {missing}")
    if misshapen:
        problems.append(f"misshapen keys (checkpoint != expected) {misshapen}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected}")
    if problems:
        raise ValueError(f"checkpoint does not match {config}: " + "; ".join(problems))


def _linear(state, key):
    return {"kernel": jnp.asarray(state[key + ".weight"].T), "bias": jnp.asarray(state[key + ".bias"])}


def _norm(state, key):
    return {"scale": jnp.asarray(state[key + ".weight"]), "bias": jnp.asarray(state[key + ".bias"])}


def state_dict_to_params(state: dict[str, np.ndarray], config: ViTConfig) -> dict:
    """PyTorch state dict (validated) -> Flax params of `VisionTransformer(config)`.

    Linear weights (out, in) become kernels (in, out); the patch convolution (d, 3, xi, xi) becomes a
    dense kernel over patches flattened as (row, col, channel), matching `patchify`.
    """
    state = clean_state_dict(state)
    validate_state_dict(state, config)
    d, p = config.embed_dim, config.patch_size
    conv = state["patch_embed.proj.weight"].transpose(2, 3, 1, 0).reshape(p * p * 3, d)
    params = {
        "patch_embed": {"kernel": jnp.asarray(conv), "bias": jnp.asarray(state["patch_embed.proj.bias"])},
        "cls_token": jnp.asarray(state["cls_token"]),
        "pos_embed": jnp.asarray(state["pos_embed"]),
        "norm": _norm(state, "norm"),
    }
    for i in range(config.depth):
        b = f"blocks.{i}."
        params[f"blocks_{i}"] = {
            "norm1": _norm(state, b + "norm1"),
            "attn": {"qkv": _linear(state, b + "attn.qkv"), "proj": _linear(state, b + "attn.proj")},
            "norm2": _norm(state, b + "norm2"),
            "fc1": _linear(state, b + "mlp.fc1"),
            "fc2": _linear(state, b + "mlp.fc2"),
        }
    return params


def params_to_state_dict(params: dict, config: ViTConfig) -> dict[str, np.ndarray]:
    """Inverse of `state_dict_to_params` (Flax params -> PyTorch names and layouts)."""
    d, p = config.embed_dim, config.patch_size
    np_ = lambda x: np.asarray(x, np.float32)  # noqa: E731
    state = {
        "cls_token": np_(params["cls_token"]),
        "pos_embed": np_(params["pos_embed"]),
        "patch_embed.proj.weight": np_(params["patch_embed"]["kernel"]).reshape(p, p, 3, d).transpose(3, 2, 0, 1),
        "patch_embed.proj.bias": np_(params["patch_embed"]["bias"]),
        "norm.weight": np_(params["norm"]["scale"]),
        "norm.bias": np_(params["norm"]["bias"]),
    }
    for i in range(config.depth):
        blk, b = params[f"blocks_{i}"], f"blocks.{i}."
        for name, sub in (("norm1", blk["norm1"]), ("norm2", blk["norm2"])):
            state[b + name + ".weight"], state[b + name + ".bias"] = np_(sub["scale"]), np_(sub["bias"])
        for name, sub in (("attn.qkv", blk["attn"]["qkv"]), ("attn.proj", blk["attn"]["proj"]),
                          ("mlp.fc1", blk["fc1"]), ("mlp.fc2", blk["fc2"])):
            state[b + name + ".weight"], state[b + name + ".bias"] = np_(sub["kernel"]).T.copy(), np_(sub["bias"])
    return state


def save_npz(state: dict[str, np.ndarray], path: str | os.PathLike) -> Path:
    """Write a state dict as an uncompressed .npz (loadable with allow_pickle=False), atomically."""
    import io

    from magic_jax.report import atomic_write_bytes

    path = Path(path)
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v, np.float32) for k, v in state.items()})
    atomic_write_bytes(str(path), buf.getvalue())
    return path


def load_dino_params(path: str | os.PathLike, config: ViTConfig | str = "vit_small_patch16") -> dict:
    """Read and validate a checkpoint file and return Flax params for `config`."""
    config = VIT_CONFIGS[config] if isinstance(config, str) else config
    return state_dict_to_params(read_state_dict(path), config)


def load_dino_encoder(model: str = "vit_small_patch16", path: str | os.PathLike | None = None,
                      directory: str | os.PathLike | None = None) -> ViTEncoder:
    """The DINO encoder from `path`, or from the weights directory; FileNotFoundError says where to put it."""
    if model not in VIT_CONFIGS:
        raise ValueError(f"unknown DINO model {model!r}; expected one of {tuple(VIT_CONFIGS)}")
    if path is None:
        path = find_dino_weights(model, directory)
        if path is None:
            raise FileNotFoundError(missing_weights_message(model, directory))
    elif not Path(path).is_file():
        raise FileNotFoundError(f"{path} does not exist. " + missing_weights_message(model, directory))
    config = VIT_CONFIGS[model]
    return ViTEncoder(load_dino_params(path, config), config, name=f"dino_{model}")
