"""Training checkpoints: orbax CheckpointManager (one directory per step) plus a JSON sidecar.

Layout of a checkpoint directory::

    <dir>/sidecar.json        architecture, feature dimension, normalisation, theta_r, converged theta,
                              training config, data hash, latest step (written atomically: tmp + rename)
    <dir>/<step>/state/       orbax pytree: params, optimiser state, step (to resume training)
    <dir>/<step>/model/       orbax pytree: params, normalisation statistics, theta_r, theta_converged
    <dir>/<step>/meta/        JSON: metric history up to this step

``load_basis`` rebuilds the MLP basis from the sidecar and the ``model`` item alone and checks it
against the world it is meant for.
"""
from __future__ import annotations

import json
import os
import tempfile
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from magic_jax import networks

SIDECAR = "sidecar.json"
FORMAT_VERSION = 1


def write_json_atomic(path: str, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file in the same directory and an atomic rename."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp_", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def read_sidecar(directory: str) -> dict:
    """The sidecar of a checkpoint directory; FileNotFoundError / ValueError with the path if missing or bad."""
    directory = os.fspath(directory)
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise ValueError(f"checkpoint {directory!r} is a file, not a checkpoint directory (orbax step folders "
                         f"with a {SIDECAR}); only such directories are read, never pickles")
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"checkpoint directory {directory!r} does not exist")
    path = os.path.join(directory, SIDECAR)
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint directory {directory!r} has no {SIDECAR}: not a magic-jax checkpoint "
                         f"(or its first save never completed)")
    try:
        with open(path, encoding="utf-8") as f:
            sidecar = json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"checkpoint sidecar {path!r} is corrupt (not JSON): {e}") from e
    if not isinstance(sidecar, dict):
        raise ValueError(f"checkpoint sidecar {path!r} is corrupt: a JSON {type(sidecar).__name__}, not an object")
    for key in ("architecture", "latest_step"):
        if key not in sidecar:
            raise ValueError(f"checkpoint sidecar {path!r} is corrupt: no {key!r} entry")
    return sidecar


def _versions() -> dict:
    import flax
    import optax
    return {"jax": jax.__version__, "flax": flax.__version__, "optax": optax.__version__,
            "orbax_checkpoint": getattr(ocp, "__version__", "unknown"), "numpy": np.__version__}


def _to_host(tree):
    return jax.tree.map(lambda a: np.asarray(a), tree)


def model_pytree(basis: networks.MLPBasis, theta_r, theta_converged) -> dict:
    """What the controller needs from a checkpoint, as a plain dict pytree."""
    return {"params": basis.params, "x_mean": basis.x_mean, "x_std": basis.x_std, "e_mean": basis.e_mean,
            "e_std": basis.e_std, "theta_r": np.asarray(theta_r, np.float32),
            "theta_converged": np.asarray(theta_converged, np.float32)}


class TrainCheckpointer:
    """Saves and restores training state for ``magic_jax.meta_learning.train``.

    Args:
      directory: checkpoint root (created if missing).
      run_info: JSON-able dict written into the sidecar (train_config, data {sha256, path, ...}, ...).
        When resuming, its ``train_config`` (minus ``resumable`` fields) and ``data.sha256`` must match
        the sidecar already in ``directory``.
      max_to_keep: number of step directories kept.
      resumable: config fields allowed to differ on resume.
    """

    def __init__(self, directory: str, run_info: dict, max_to_keep: int = 3,
                 resumable: tuple = ("steps", "log_every", "eval_every", "checkpoint_every")):
        self.directory = os.path.abspath(os.fspath(directory))
        self.run_info = json.loads(json.dumps(run_info))  # JSON-able copy
        self.resumable = tuple(resumable)
        os.makedirs(self.directory, exist_ok=True)
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                 enable_async_checkpointing=False,
                                                 cleanup_tmp_directories=True),
            item_names=("state", "model", "meta"),
        )

    @property
    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def _check_compatible(self) -> None:
        path = os.path.join(self.directory, SIDECAR)
        if not os.path.isfile(path):
            return
        old = read_sidecar(self.directory)
        old_cfg, new_cfg = old.get("train_config", {}), self.run_info.get("train_config", {})
        diff = sorted(k for k in set(old_cfg) | set(new_cfg)
                      if k not in self.resumable and old_cfg.get(k) != new_cfg.get(k))
        if diff:
            detail = ", ".join(f"{k}: checkpoint {old_cfg.get(k)!r} vs now {new_cfg.get(k)!r}" for k in diff)
            raise ValueError(f"checkpoint {self.directory!r} was made with a different training config "
                             f"({detail}); use a fresh output directory")
        old_hash = old.get("data", {}).get("sha256")
        new_hash = self.run_info.get("data", {}).get("sha256")
        if old_hash and new_hash and old_hash != new_hash:
            raise ValueError(f"checkpoint {self.directory!r} was trained on data {old_hash[:12]}... but the "
                             f"data now is {new_hash[:12]}...; use a fresh output directory")

    def restore(self, template) -> tuple[Any, list] | None:
        """(train state, history) from the latest step, shaped like ``template``; None if there is none."""
        step = self._manager.latest_step()
        if step is None:
            return None
        self._check_compatible()
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises many types for damaged files
            raise ValueError(f"checkpoint {self.directory!r} step {step} could not be restored "
                             f"(corrupt, or made by a different model): {type(e).__name__}: {e}") from e
        state = jax.tree.map(lambda t, a: np.asarray(a).astype(t.dtype).reshape(t.shape),
                             template, restored.state)
        return jax.tree.map(jax.numpy.asarray, state), list(restored.meta.get("history", []))

    def save(self, step: int, state, history: list, basis: networks.MLPBasis, theta_r, theta_converged) -> None:
        """Write step ``step`` (state, model, history), then the sidecar."""
        model = model_pytree(basis, theta_r, theta_converged)
        self._manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(_to_host(state)),
            model=ocp.args.StandardSave(_to_host(model)),
            meta=ocp.args.JsonSave({"step": int(step), "history": history})), force=True)
        self._manager.wait_until_finished()
        sidecar = dict(self.run_info)
        sidecar.update({
            "format_version": FORMAT_VERSION,
            "latest_step": int(step),
            "architecture": networks.architecture(basis),
            "feature_dim": basis.feature_dim,
            "normalisation": {k: np.asarray(getattr(basis, k)).tolist() for k in ("x_mean", "x_std", "e_mean", "e_std")},
            "theta_r": np.asarray(theta_r).tolist(),
            "theta_converged": np.asarray(theta_converged).tolist(),
            "last_metrics": history[-1] if history else {},
            "versions": _versions(),
        })
        write_json_atomic(os.path.join(self.directory, SIDECAR), sidecar)

    def close(self) -> None:
        self._manager.close()


def _check_expected(directory: str, arch: dict, expected: dict) -> None:
    for key, want in expected.items():
        if want is not None and int(arch[key]) != int(want):
            raise ValueError(f"checkpoint {directory!r} has {key} = {arch[key]} but the world, law or arguments "
                             f"ask for {key} = {want}")


def load_basis(directory: str, *, world=None, law=None, n: int | None = None, m: int | None = None,
               feature_dim: int | None = None, n_theta: int | None = None, step: int | None = None):
    """Rebuild the trained MLP basis from a checkpoint directory.

    Args:
      directory: a directory written by TrainCheckpointer.
      world: optional World; its feature_dim must match the checkpoint.
      law: optional control law (`magic_jax.interfaces.VehicleLaw`); the n, m of its nominal model must match.
      n, m, feature_dim, n_theta: optional expected dimensions (override the world's and the law's).
      step: which step (default the latest).
    Returns:
      (basis, info) with info = {'theta_r', 'theta_converged', 'step', 'sidecar'}.
    Raises:
      FileNotFoundError if the directory does not exist; ValueError, naming both values, if it is
      corrupt or its dimensions disagree with the world's.
    """
    directory = os.path.abspath(os.fspath(directory))
    sidecar = read_sidecar(directory)
    arch = sidecar["architecture"]
    expected = {"n": n, "m": m, "feature_dim": feature_dim, "n_theta": n_theta}
    if world is not None and expected["feature_dim"] is None:
        expected["feature_dim"] = int(world.feature_dim)
    if law is not None:
        expected["n"] = int(law.n) if expected["n"] is None else expected["n"]
        expected["m"] = int(law.m) if expected["m"] is None else expected["m"]
    missing = [k for k in ("n", "m", "n_theta", "x_dim", "feature_dim", "hidden", "activation") if k not in arch]
    if missing:
        raise ValueError(f"checkpoint sidecar in {directory!r} is corrupt: architecture lacks {missing}")
    _check_expected(directory, arch, expected)
    manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=False),
                                    item_names=("state", "model", "meta"))
    try:
        steps = manager.all_steps()
        if not steps:
            raise ValueError(f"checkpoint directory {directory!r} holds no completed step")
        step = max(steps) if step is None else int(step)
        if step not in steps:
            raise ValueError(f"checkpoint directory {directory!r} has no step {step} (steps: {sorted(steps)})")
        template = networks.basis_from_architecture(arch, abstract=True)   # shapes only: nothing compiled
        abstract_model = jax.tree.map(ocp.utils.to_shape_dtype_struct, model_pytree(
            template, np.zeros(arch["n_theta"], np.float32), np.zeros(arch["n_theta"], np.float32)))
        try:
            model = manager.restore(step, args=ocp.args.Composite(model=ocp.args.StandardRestore(abstract_model))).model
        except Exception as e:
            raise ValueError(f"checkpoint {directory!r} step {step} could not be read (corrupt, or its shapes "
                             f"differ from the sidecar's architecture {arch}): {type(e).__name__}: {e}") from e
    finally:
        manager.close()
    got = jax.tree.map(lambda a: tuple(np.shape(a)), model)
    want = jax.tree.map(lambda a: tuple(a.shape), abstract_model)
    if got != want:
        raise ValueError(f"checkpoint {directory!r} step {step}: stored shapes {got} do not match the "
                         f"architecture's {want}")
    basis = template.replace(
        params=jax.tree.map(jax.numpy.asarray, model["params"]),
        **{k: jax.numpy.asarray(model[k]) for k in ("x_mean", "x_std", "e_mean", "e_std")})
    info = {"theta_r": np.asarray(model["theta_r"]), "theta_converged": np.asarray(model["theta_converged"]),
            "step": step, "sidecar": sidecar}
    return basis, info
