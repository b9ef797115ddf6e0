"""One array axis split over every device JAX sees: the runs of a Monte-Carlo call or a sweep chunk, the chunks of a
meta-training step.

With one device (the default on a CPU; see ``MAGIC_JAX_CPU_DEVICES`` in `magic_jax` for one device per core) nothing
changes. With several (GPUs, or CPU devices), ``shard_leading`` puts a sharding constraint on the leading axis, so
that everything computed along that axis (vmapped closed loops, the basis on a chunk's steps) is computed where its
slice lives, and XLA inserts the collectives the rest needs (a gradient's sum, a gather of prefix sums).
"""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "runs"


def device_mesh(devices=None) -> Mesh:
    """1-D mesh ``(AXIS,)`` over ``devices`` (default: every device JAX sees, all hosts included)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (AXIS,))


def shard_leading(x, mesh: Mesh | None = None):
    """``x`` split along its leading axis over ``mesh`` (default ``device_mesh()``) when the mesh has several devices
    and they divide that axis; else ``x`` unchanged. Under jit a sharding constraint (values are unchanged)."""
    mesh = device_mesh() if mesh is None else mesh
    n = int(mesh.devices.size)
    if n == 1 or x.ndim == 0 or x.shape[0] % n:
        return x
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, PartitionSpec(AXIS)))
