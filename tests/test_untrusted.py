"""Untrusted files (issue 15, item 6): no loader unpickles. A crafted pickle (one that would create a file when
unpickled) in place of a driving log, a weights file, a checkpoint, a sweep chunk or a terrain image is refused
with a clear ValueError, and the payload never runs."""
import os
import pickle
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax import checkpoint as ck
from magic_jax import dataset, networks


class Payload:
    """Unpickling this calls open(marker, "w"): the marker file appears iff a loader unpickled it."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture
def evil(tmp_path):
    marker = str(tmp_path / "PAYLOAD_RAN")
    data = pickle.dumps(Payload(marker))

    def write(path):
        os.makedirs(os.path.dirname(str(path)), exist_ok=True)
        with open(path, "wb") as f:
            f.write(data)
        return str(path)

    yield write
    assert not os.path.exists(marker), "a loader unpickled the payload"


def _object_npz(path, marker, names):
    """An .npz whose arrays are object arrays holding the payload (np.savez pickles them)."""
    np.savez(path, **{k: np.array([Payload(marker)], dtype=object) for k in names})
    return str(path)


def test_driving_log(evil, tmp_path):
    with pytest.raises(ValueError, match=r"driving log .*log\.npz' is not a readable log file: it holds pickled "
                                         r"\(object\) data, which is never unpickled"):
        dataset.load_log(evil(tmp_path / "log.npz"))
    fields = list(dataset.ARRAY_FIELDS) + ["__metadata__"]
    path = _object_npz(tmp_path / "obj.npz", str(tmp_path / "PAYLOAD_RAN"), fields)
    with pytest.raises(ValueError, match=r"obj\.npz' is not a readable log file: it holds pickled"):
        dataset.load_log(path)


def test_weights_files(evil, tmp_path):
    from magic_jax.vision.dino_weights import load_dino_params, read_state_dict

    with pytest.raises(ValueError, match=r"w\.npz: refused as a weights file: it holds pickled \(object\) data"):
        read_state_dict(evil(tmp_path / "w.npz"))
    path = _object_npz(tmp_path / "o.npz", str(tmp_path / "PAYLOAD_RAN"), ["cls_token"])
    with pytest.raises(ValueError, match=r"o\.npz: refused as a weights file: it holds pickled"):
        load_dino_params(path)
    with pytest.raises(ValueError, match=r"w\.safetensors: not a safetensors weights file"):
        read_state_dict(evil(tmp_path / "w.safetensors"))
    try:
        import torch  # noqa: F401
    except ImportError:        # without torch a .pth is refused before it is opened
        with pytest.raises(ImportError, match="needs torch"):
            read_state_dict(evil(tmp_path / "w.pth"))
    else:
        with pytest.raises(ValueError, match=r"w\.pth: refused as a weights file: torch.load\(weights_only=True\)"):
            read_state_dict(evil(tmp_path / "w.pth"))


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # orbax's aborted reads
def test_checkpoints(evil, tmp_path):
    with pytest.raises(ValueError, match=r"checkpoint .*basis\.pkl' is a file, not a checkpoint directory"):
        ck.load_basis(evil(tmp_path / "basis.pkl"))
    basis = networks.init_mlp_basis(jax.random.key(2), n=2, m=2, n_theta=4, x_dim=2, feature_dim=5, hidden=(8,))
    c = ck.TrainCheckpointer(tmp_path / "c", {"train_config": {}})
    c.save(1, {"a": jnp.zeros(2)}, [], basis, np.ones(4), np.ones(4))
    c.close()
    ck.load_basis(tmp_path / "c")                                 # the genuine one loads
    shutil.copytree(tmp_path / "c", tmp_path / "side")
    evil(tmp_path / "side" / "sidecar.json")
    with pytest.raises(ValueError, match=r"sidecar .* is corrupt \(not JSON\)"):
        ck.load_basis(tmp_path / "side")
    with pytest.raises(ValueError, match=r"sidecar .* is corrupt \(not JSON\)"):
        ck.TrainCheckpointer(tmp_path / "side", {"train_config": {}}).restore({"a": jnp.zeros(2)})
    shutil.copytree(tmp_path / "c", tmp_path / "arrays")          # every stored file of the step a pickle
    for root, _, files in os.walk(tmp_path / "arrays" / "1"):
        for f in files:
            evil(os.path.join(root, f))
    with pytest.raises(ValueError, match=r"step 1 could not be read"):
        ck.load_basis(tmp_path / "arrays")
    with pytest.raises(ValueError, match=r"step 1 could not be restored"):
        ck.TrainCheckpointer(tmp_path / "arrays", {"train_config": {}}).restore({"a": jnp.zeros(2)})


def test_sweep_chunk_and_terrain_image(evil, tmp_path):
    from magic_jax.sweep import SweepStore
    from magic_jax.vision.terrain_images import load_terrain_image

    store = SweepStore(str(tmp_path / "chunks"), "fp")
    evil(store._path(0))
    with pytest.raises(ValueError, match=r"chunk_00000\.npz is refused: it holds pickled .*delete it"):
        store.load(0)
    with pytest.raises(ValueError, match=r"cannot read terrain image file .*sand\.png"):
        load_terrain_image(evil(tmp_path / "sand.png"))
