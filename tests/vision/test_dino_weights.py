import dataclasses
import json

import numpy as np
import pytest

from magic_jax.vision import dino_weights as dw
from magic_jax.vision import vit
from magic_jax.vision.encoders import default_encoder, load_encoder
from tests.vision.torch_reference import dino_forward, import_timm, import_torch

SMALL = vit.VIT_CONFIGS["vit_small_patch16"]
TINY = dataclasses.replace(SMALL, depth=2)


def _perturbed_timm(timm, torch, **kwargs):
    """timm's vit_small_patch16_224 with random weights, every tensor (biases, LayerNorms too) perturbed."""
    torch.manual_seed(0)
    model = timm.create_model("vit_small_patch16_224", pretrained=False, **kwargs).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return model


def _normalised_nchw(torch, images):
    mean, std = np.asarray(vit.IMAGENET_MEAN, np.float32), np.asarray(vit.IMAGENET_STD, np.float32)
    return torch.from_numpy(((images - mean) / std).transpose(0, 3, 1, 2).copy())


def test_timm_parity_vit_small_patch16_224(tmp_path):
    """timm and our ViT, fed the same random weights through our .pth loader, give the same patch tokens."""
    torch = import_torch()
    timm = import_timm()
    model = _perturbed_timm(timm, torch)
    path = tmp_path / "vit_small_patch16_224.pth"
    torch.save(model.state_dict(), path)  # includes head.* (ignored by the loader)
    enc = dw.load_dino_encoder("vit_small_patch16", path=path)
    images = np.random.default_rng(0).random((2, 224, 224, 3)).astype(np.float32)
    with torch.no_grad():
        ref = model.forward_features(_normalised_nchw(torch, images))[:, 1:].numpy()
    ours = np.asarray(enc(images)).reshape(2, 196, 384)
    np.testing.assert_allclose(ours, ref, atol=1e-4)


def test_dino_parity_at_480x640(tmp_path):
    """At the paper's image size our ViT equals DINO's forward (its positional interpolation) in torch."""
    torch = import_torch()
    timm = import_timm()
    model = _perturbed_timm(timm, torch, depth=2)
    path = tmp_path / "tiny.npz"
    state = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    dw.save_npz(state, path)
    enc = vit.ViTEncoder(dw.load_dino_params(path, TINY), TINY)
    images = np.random.default_rng(1).random((1, 480, 640, 3)).astype(np.float32)
    with torch.no_grad():
        ref = dino_forward(torch, model, _normalised_nchw(torch, images), 16).numpy()
    np.testing.assert_allclose(np.asarray(enc(images)).reshape(1, 1200, 384), ref, atol=1e-4)


def _random_state(config, seed=0):
    return dw.params_to_state_dict(vit.init_vit_params(config, seed), config)


def test_state_dict_round_trip_through_npz(tmp_path):
    params = vit.init_vit_params(TINY, seed=3)
    state = dw.params_to_state_dict(params, TINY)
    assert set(state) == set(dw.expected_shapes(TINY))
    path = dw.save_npz(state, tmp_path / "w.npz")
    loaded = dw.load_dino_params(path, TINY)
    flat_a = {k: np.asarray(v) for k, v in _flatten(params).items()}
    flat_b = {k: np.asarray(v) for k, v in _flatten(loaded).items()}
    assert flat_a.keys() == flat_b.keys()
    for k in flat_a:
        np.testing.assert_array_equal(flat_a[k], flat_b[k])


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


def test_rejects_missing_and_misshapen_keys():
    state = _random_state(TINY)
    del state["blocks.1.mlp.fc2.bias"]
    state["blocks.0.attn.qkv.weight"] = state["blocks.0.attn.qkv.weight"][:, :100]
    with pytest.raises(ValueError) as err:
        dw.state_dict_to_params(state, TINY)
    msg = str(err.value)
    assert "blocks.1.mlp.fc2.bias" in msg and "missing" in msg
    assert "blocks.0.attn.qkv.weight" in msg and "(1152, 100)" in msg and "(1152, 384)" in msg


def test_rejects_a_deeper_checkpoint_naming_the_extra_keys():
    state = _random_state(dataclasses.replace(SMALL, depth=3))
    with pytest.raises(ValueError, match=r"unexpected keys \['blocks\.2\."):
        dw.state_dict_to_params(state, TINY)


def test_strips_wrappers_and_ignores_the_head():
    state = {f"module.backbone.{k}": v for k, v in _random_state(TINY).items()}
    state["module.head.weight"] = np.zeros((10, 384), np.float32)
    params = dw.state_dict_to_params(state, TINY)
    assert params["blocks_1"]["fc2"]["kernel"].shape == (1536, 384)


def test_reads_safetensors(tmp_path):
    state = _random_state(TINY)
    header, blobs, offset = {}, [], 0
    for k, v in state.items():
        b = np.ascontiguousarray(v, np.float32).tobytes()
        header[k] = {"dtype": "F32", "shape": list(v.shape), "data_offsets": [offset, offset + len(b)]}
        blobs.append(b)
        offset += len(b)
    raw = json.dumps(header).encode()
    path = tmp_path / "w.safetensors"
    path.write_bytes(len(raw).to_bytes(8, "little") + raw + b"".join(blobs))
    loaded = dw.read_state_dict(path)
    for k in state:
        np.testing.assert_array_equal(loaded[k], state[k])


def test_pth_is_read_with_weights_only(tmp_path):
    """A .pth holding a pickled non-tensor object is refused (weights_only=True), not executed."""
    torch = import_torch()
    path = tmp_path / "evil.pth"
    torch.save({"cls_token": torch.zeros(1, 1, 384), "payload": _Payload()}, path)
    with pytest.raises(Exception, match="(?i)weights.only|unsupported|global"):
        dw.read_state_dict(path)


class _Payload:
    pass


def test_missing_weights_message_says_where(tmp_path):
    with pytest.raises(FileNotFoundError) as err:
        dw.load_dino_encoder("vit_small_patch16", directory=tmp_path)
    msg = str(err.value)
    assert str(tmp_path) in msg and "dino_deitsmall16_pretrain.pth" in msg and dw.WEIGHTS_DIR_ENV in msg
    with pytest.raises(ValueError, match="unsupported checkpoint suffix"):
        (tmp_path / "w.bin").write_bytes(b"")
        dw.read_state_dict(tmp_path / "w.bin")


def test_auto_picks_dino_when_the_file_is_there(tmp_path, monkeypatch):
    monkeypatch.delenv(dw.WEIGHTS_DIR_ENV, raising=False)
    assert load_encoder("auto", weights_dir=tmp_path).name == "texture"
    assert default_encoder(weights_dir=tmp_path).name == "texture"
    dw.save_npz(_random_state(SMALL), tmp_path / "dino_deitsmall16_pretrain.npz")
    enc = load_encoder("auto", weights_dir=tmp_path)
    assert enc.name == "dino_vit_small_patch16" and (enc.patch_size, enc.feature_dim) == (16, 384)
    monkeypatch.setenv(dw.WEIGHTS_DIR_ENV, str(tmp_path))
    assert load_encoder("auto").name == "dino_vit_small_patch16"
    # the one default of every world: the MJX scenes pick DINO too (the analytic world's load_encoder("auto"))
    from envs.mjx_scenes import flat_scene

    assert default_encoder().name == "dino_vit_small_patch16"
    assert flat_scene(np.zeros((2, 2), np.int32), terrain_names=("concrete",)).feature_images.shape[-1] == 384


def test_converter_command(tmp_path, capsys):
    """experiments.convert_dino: official name -> model, .pth -> validated .npz; bad files exit 1 with the reason."""
    torch = import_torch()
    from experiments import convert_dino

    state = {k: torch.from_numpy(np.array(v)) for k, v in _random_state(SMALL).items()}
    src = tmp_path / "dino_deitsmall16_pretrain.pth"
    torch.save(state, src)
    dst = tmp_path / "out.npz"
    assert convert_dino.main([str(src), str(dst)]) == 0
    loaded = dw.read_state_dict(dst)
    np.testing.assert_array_equal(loaded["blocks.11.mlp.fc1.weight"], state["blocks.11.mlp.fc1.weight"].numpy())
    del state["norm.bias"]
    torch.save(state, src)
    assert convert_dino.main([str(src), str(tmp_path / "bad.npz")]) == 1
    assert "norm.bias" in capsys.readouterr().err
    assert not (tmp_path / "bad.npz").exists()
