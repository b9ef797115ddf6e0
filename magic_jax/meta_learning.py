"""Offline meta-learning of the basis Phi^w (Algorithm `alg:training-v2`).

Each step samples K windows (trajectory, length, start) of the driving logs, solves the ridge problem
`eq:theta-for-window` for each window's best constant theta* in closed form (Cholesky, differentiated
through), and takes an Adam step on the mean window cost `eq:training-objective`, followed by the
spectral normalisation of `line:specnorm`.

Two formulations of the minibatch cost, equal in value on the same windows:

* ``direct``: every window is gathered, padded to the longest possible window (l_max steps), masked,
  and Phi is evaluated on K * l_max points. Windows are sampled exactly as in Algorithm 1.
* ``prefix`` (default): per step, ``chunks_per_step`` contiguous chunks (``chunk_s`` seconds each, a
  random trajectory and a uniform start) are cut from the logs, Phi is evaluated once on every step of
  every chunk, and the windows are sampled inside the chunks (K / chunks_per_step each, length uniform
  in [l_min, l_max], start uniform inside the chunk). Every window statistic (sum of H'H, H'y, y'y) is
  a difference of two prefix sums, so the cost is one pass over the chunks whatever K is. Prefix sums
  are two-level (inclusive sums inside blocks of ``prefix_block`` steps plus a gather of the block totals
  the window spans), so no float32 cumulative sum ever grows beyond one block and window statistics
  keep the accuracy of a direct sum at any trajectory length.

The prefix sampler changes the window distribution in two documented ways: windows of one step share a
few chunks (correlated, like the overlapping windows of the paper's long trajectories, but fewer
independent ones per step), and windows within ``chunk_s`` of a trajectory's ends are sampled less
often than uniform (start density ramps up over the first chunk). ``chunk_s=None`` makes the chunk the
whole training segment, which recovers Algorithm 1's distribution exactly.

The minibatch cost is the mean over windows of J_k (Algorithm 1 sums; Adam is invariant to that scale).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from magic_jax import networks
from magic_jax.basis import regressor
from magic_jax.sharding import shard_leading

FORMULATIONS = ("prefix", "direct")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of Algorithm 1 (defaults from `tab:hyperparameters` where the paper gives them)."""

    steps: int = 3000
    seed: int = 0
    learning_rate: float = 1e-3          # beta
    batch_windows: int = 70              # K
    window_min_s: float = 1.2            # l_min
    window_max_s: float = 30.0           # l_max
    lambda_r: float = 0.1
    theta_r: float | tuple = 1.0         # scalar -> theta_r = value * ones(n_theta)
    n_theta: int = 4
    hidden: tuple = (200, 200)
    activation: str = "relu"
    spectral_bound: float = 1.0
    formulation: str = "prefix"
    chunk_s: float | None = 60.0         # prefix: chunk length; None = the whole training segment
    chunks_per_step: int = 8             # prefix: chunks per step (K windows are spread over them)
    prefix_block: int = 32               # prefix: block length of the two-level prefix sum
    direct_microbatch: int = 256         # direct: windows per rematerialised micro-batch
    val_fraction: float = 0.1            # the last fraction of every trajectory is held out
    val_windows: int = 512               # held-out windows (fixed, sampled once as in Algorithm 1)
    log_every: int = 50                  # steps per jit call; metrics reported this often
    eval_every: int = 250
    checkpoint_every: int = 500

    def __post_init__(self):
        # lists (from JSON or by hand) become tuples so the config is hashable (it is a jit static arg)
        object.__setattr__(self, "hidden", tuple(self.hidden))
        if isinstance(self.theta_r, list):
            object.__setattr__(self, "theta_r", tuple(self.theta_r))

    def replace(self, **kw) -> "TrainConfig":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        if isinstance(self.theta_r, tuple):
            d["theta_r"] = list(self.theta_r)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown TrainConfig fields: {sorted(unknown)}")
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        if isinstance(d.get("theta_r"), list):
            d["theta_r"] = tuple(d["theta_r"])
        return cls(**d)


# Fields that may change when a run is resumed (cadence and length); everything else must match.
RESUMABLE_FIELDS = ("steps", "log_every", "eval_every", "checkpoint_every")


def validate_config(config: TrainConfig) -> None:
    """Raise ValueError naming the field for any invalid hyperparameter."""
    def positive_int(name):
        v = getattr(config, name)
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")

    for name in ("steps", "batch_windows", "n_theta", "chunks_per_step", "prefix_block", "direct_microbatch",
                 "val_windows", "log_every", "eval_every", "checkpoint_every"):
        positive_int(name)
    for name in ("learning_rate", "window_min_s", "window_max_s", "lambda_r", "spectral_bound"):
        v = getattr(config, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    if config.window_min_s > config.window_max_s:
        raise ValueError(f"window_min_s ({config.window_min_s}) must be <= window_max_s ({config.window_max_s})")
    if config.formulation not in FORMULATIONS:
        raise ValueError(f"formulation must be one of {FORMULATIONS}, got {config.formulation!r}")
    if config.chunk_s is not None and not (config.chunk_s >= config.window_max_s):
        raise ValueError(f"chunk_s ({config.chunk_s}) must be >= window_max_s ({config.window_max_s}) or None")
    if not 0.0 < config.val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {config.val_fraction}")
    if config.activation not in networks.ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(networks.ACTIVATIONS)}, got {config.activation!r}")
    if isinstance(config.theta_r, tuple) and len(config.theta_r) != config.n_theta:
        raise ValueError(f"theta_r has {len(config.theta_r)} entries but n_theta = {config.n_theta}")


def theta_r_vector(config: TrainConfig) -> jnp.ndarray:
    """The regularisation target theta_r as an (n_theta,) array of the default float (float64 under x64)."""
    if isinstance(config.theta_r, (tuple, list)):
        return jnp.asarray(config.theta_r, jnp.result_type(float))
    return jnp.full((config.n_theta,), float(config.theta_r), jnp.result_type(float))


def window_steps(config: TrainConfig, dt: float) -> tuple[int, int]:
    """(l_min, l_max) in control steps for the window-length distribution L = U{l_min, ..., l_max}."""
    return max(1, int(round(config.window_min_s / dt))), max(1, int(round(config.window_max_s / dt)))


# ----------------------------------------------------------------------------------------------------
# Equations


def ridge_theta(HtH: jnp.ndarray, Hty: jnp.ndarray, lambda_r, theta_r) -> jnp.ndarray:
    """`eq:theta-for-window`: theta* = (sum H'H + lambda_r I)^-1 (sum H'y + lambda_r theta_r).

    Cholesky solve (the matrix is SPD for lambda_r > 0); jax differentiates through it. Batched over
    leading dimensions of HtH (..., k, k) and Hty (..., k).
    """
    k = HtH.shape[-1]
    M = HtH + lambda_r * jnp.eye(k, dtype=HtH.dtype)
    rhs = Hty + lambda_r * theta_r
    L = jnp.linalg.cholesky(M)
    z = jax.scipy.linalg.solve_triangular(L, rhs[..., None], lower=True)
    return jax.scipy.linalg.solve_triangular(jnp.swapaxes(L, -1, -2), z, lower=False)[..., 0]


def window_cost(H: jnp.ndarray, y: jnp.ndarray, theta: jnp.ndarray, mask: jnp.ndarray | None = None):
    """J_{n,l,s} of `eq:training-objective`: sum_t ||y_t - H_t theta||^2 over the (masked) window.

    H (T, n, k), y (T, n), theta (k,), mask (T,) bool.
    """
    r = y - jnp.einsum("tnk,k->tn", H, theta)
    sq = jnp.sum(r * r, axis=-1)
    return jnp.sum(sq if mask is None else jnp.where(mask, sq, 0.0))


def window_cost_from_statistics(HtH, Hty, yty, theta):
    """`eq:training-objective` expanded in the window statistics: y'y - 2 theta' H'y + theta' H'H theta."""
    return yty - 2.0 * jnp.sum(theta * Hty, -1) + jnp.einsum("...k,...kl,...l->...", theta, HtH, theta)


def window_statistics(H: jnp.ndarray, y: jnp.ndarray, mask: jnp.ndarray | None = None):
    """(sum H'H, sum H'y, sum y'y) over the masked timesteps of one window: (k, k), (k,), ()."""
    if mask is not None:
        H = jnp.where(mask[:, None, None], H, 0.0)
        y = jnp.where(mask[:, None], y, 0.0)
    return jnp.einsum("tnk,tnl->kl", H, H), jnp.einsum("tnk,tn->k", H, y), jnp.sum(y * y)


def regressors(basis, x, u, E) -> jnp.ndarray:
    """H_t = [Phi_1(x_t, E_t) u_t, ..., Phi_k u_t] for a batch of timesteps: (T, n, k)."""
    phi = jax.vmap(basis)(x, E)
    return jax.vmap(regressor)(phi, u)


# ----------------------------------------------------------------------------------------------------
# Window sampling


class Windows(NamedTuple):
    """Absolute windows [start, start + length) of trajectory ``traj``."""

    traj: jnp.ndarray    # (K,) int32
    start: jnp.ndarray   # (K,) int32
    length: jnp.ndarray  # (K,) int32


class ChunkWindows(NamedTuple):
    """Windows [start, start + length) relative to chunk ``chunk``."""

    chunk: jnp.ndarray
    start: jnp.ndarray
    length: jnp.ndarray


class Chunks(NamedTuple):
    """Contiguous chunks of trajectory ``traj`` starting at ``start``; ``length`` steps are usable."""

    traj: jnp.ndarray
    start: jnp.ndarray
    length: jnp.ndarray


def sample_windows(key, seg_offset, seg_length, num: int, l_min: int, l_max: int) -> Windows:
    """Algorithm 1's sampler: n ~ U{trajectories}, l ~ U{l_min..l_max}, s ~ U{0..len_n - l} (in the segment).

    Every sampler draws int32 (also under x64, where the default int is int64 and would draw other windows), so a
    float64 run trains on the same windows as a float32 run.
    """
    k_traj, k_len, k_start = jax.random.split(key, 3)
    traj = jax.random.randint(k_traj, (num,), 0, seg_offset.shape[0], dtype=jnp.int32)
    length = jax.random.randint(k_len, (num,), l_min, l_max + 1, dtype=jnp.int32)
    start = seg_offset[traj] + jax.random.randint(k_start, (num,), 0, seg_length[traj] - length + 1, dtype=jnp.int32)
    return Windows(traj.astype(jnp.int32), start.astype(jnp.int32), length.astype(jnp.int32))


def sample_chunks(key, seg_offset, seg_length, num: int, chunk_len: int) -> Chunks:
    """Chunks of min(chunk_len, segment length) steps: trajectory uniform, start uniform in the segment."""
    k_traj, k_start = jax.random.split(key)
    traj = jax.random.randint(k_traj, (num,), 0, seg_offset.shape[0], dtype=jnp.int32)
    length = jnp.minimum(chunk_len, seg_length[traj])
    start = seg_offset[traj] + jax.random.randint(k_start, (num,), 0, seg_length[traj] - length + 1, dtype=jnp.int32)
    return Chunks(traj.astype(jnp.int32), start.astype(jnp.int32), length.astype(jnp.int32))


def sample_windows_in_chunks(key, chunk_length, num: int, l_min: int, l_max: int) -> ChunkWindows:
    """Windows spread evenly over the chunks: l ~ U{l_min..l_max}, start uniform inside the chunk."""
    k_len, k_start = jax.random.split(key)
    chunk = jnp.arange(num, dtype=jnp.int32) % chunk_length.shape[0]
    length = jax.random.randint(k_len, (num,), l_min, l_max + 1, dtype=jnp.int32)
    start = jax.random.randint(k_start, (num,), 0, chunk_length[chunk] - length + 1, dtype=jnp.int32)
    return ChunkWindows(chunk, start.astype(jnp.int32), length.astype(jnp.int32))


def chunk_windows_to_absolute(chunks: Chunks, cw: ChunkWindows) -> Windows:
    """The same windows in trajectory coordinates (to evaluate them with the direct formulation)."""
    return Windows(chunks.traj[cw.chunk], chunks.start[cw.chunk] + cw.start, cw.length)


# ----------------------------------------------------------------------------------------------------
# Minibatch costs


class LogArrays(NamedTuple):
    """Device arrays of a driving log, each padded at the end of the time axis so fixed-size slices fit."""

    x: jnp.ndarray  # (N, T_pad, x_dim)
    u: jnp.ndarray  # (N, T_pad, m)
    E: jnp.ndarray  # (N, T_pad, p)
    y: jnp.ndarray  # (N, T_pad, n)


def _slice_time(a, traj, start, size):
    # One index dtype (int32): under x64 the callers' indices mix int32 and int64, which dynamic_slice refuses.
    index = (jnp.asarray(traj, jnp.int32), jnp.asarray(start, jnp.int32), jnp.zeros((), jnp.int32))
    return jax.lax.dynamic_slice(a, index, (1, size, a.shape[2]))[0]


def gather(arrays: LogArrays, traj, start, size: int) -> LogArrays:
    """Slices [start, start + size) of trajectories traj: each field (B, size, dim)."""
    f = jax.vmap(_slice_time, in_axes=(None, 0, 0, None))
    return LogArrays(*(f(a, traj, start, size) for a in arrays))


def direct_window_costs(basis, arrays: LogArrays, windows: Windows, l_max: int, lambda_r, theta_r,
                        microbatch: int | None = None):
    """Direct formulation: per window, gather l_max steps, mask past its length, solve and cost.

    Returns (J (K,), theta* (K, k)). With more than ``microbatch`` windows the batch is processed in
    rematerialised micro-batches (lax.map + checkpoint) so memory stays bounded at K = 4096.
    """
    def one_group(w: Windows):
        seg = gather(arrays, w.traj, w.start, l_max)
        mask = jnp.arange(l_max)[None, :] < w.length[:, None]

        def one(x, u, E, y, mk):
            H = regressors(basis, x, u, E)
            HtH, Hty, _ = window_statistics(H, y, mk)
            theta = ridge_theta(HtH, Hty, lambda_r, theta_r)
            return window_cost(H, y, theta, mk), theta

        return jax.vmap(one)(seg.x, seg.u, seg.E, seg.y, mask)

    K = windows.traj.shape[0]
    if microbatch is None or K <= microbatch:
        return one_group(windows)
    groups = -(-K // microbatch)
    pad = groups * microbatch - K
    padded = Windows(*(jnp.concatenate([a, jnp.repeat(a[:1], pad)]) for a in windows))  # valid dummies
    grouped = Windows(*(a.reshape(groups, microbatch) for a in padded))
    J, theta = jax.lax.map(jax.checkpoint(one_group), grouped)
    return J.reshape(-1)[:K], theta.reshape(-1, theta.shape[-1])[:K]


def step_statistics(H: jnp.ndarray, y: jnp.ndarray) -> jnp.ndarray:
    """Per-timestep statistics [vec(H_t'H_t), H_t'y_t, y_t'y_t] stacked: (T, k*k + k + 1)."""
    T, _, k = H.shape
    HtH = jnp.einsum("tnk,tnl->tkl", H, H).reshape(T, k * k)
    Hty = jnp.einsum("tnk,tn->tk", H, y)
    yty = jnp.sum(y * y, axis=-1, keepdims=True)
    return jnp.concatenate([HtH, Hty, yty], axis=-1)


class BlockPrefix(NamedTuple):
    """Two-level prefix sums of the centred step statistics of one contiguous sequence.

    theta0 (nb, k): per-block centring theta (gradient-stopped ridge fit of the block);
    exclusive (T + 1, D): prefix of the statistics of r0 = y - H theta0 inside each block (row T = 0);
    totals (nb, D): per-block sums.
    """

    theta0: jnp.ndarray
    exclusive: jnp.ndarray
    totals: jnp.ndarray


def block_prefix_sums(H: jnp.ndarray, y: jnp.ndarray, block: int, lambda_r, theta_r) -> BlockPrefix:
    """One pass over a sequence (T a multiple of ``block``) yielding every window's statistics.

    Each block j is centred on its own least-squares theta0_j: the statistics summed are those of
    r0_t = y_t - H_t theta0_j, so that sum H'r0 ~ 0 inside a block and the expanded window cost below
    has no cancellation; cumulative sums restart every block, so no float32 sum grows past one block.
    """
    T, n, k = H.shape
    if T % block:
        raise ValueError(f"chunk length {T} must be a multiple of prefix_block {block}")
    nb = T // block
    Hb, yb = H.reshape(nb, block, n, k), y.reshape(nb, block, n)
    theta0 = jax.lax.stop_gradient(ridge_theta(
        jnp.einsum("btnk,btnl->bkl", Hb, Hb), jnp.einsum("btnk,btn->bk", Hb, yb), lambda_r, theta_r))
    r0 = yb - jnp.einsum("btnk,bk->btn", Hb, theta0)
    S = step_statistics(H, r0.reshape(T, n)).reshape(nb, block, -1)
    inclusive = jnp.cumsum(S, axis=1)
    exclusive = jnp.concatenate([(inclusive - S).reshape(T, -1), jnp.zeros((1, S.shape[-1]), S.dtype)])
    return BlockPrefix(theta0, exclusive, inclusive[:, -1])


def window_block_sums(prefix: BlockPrefix, start: jnp.ndarray, length: jnp.ndarray, block: int, l_max: int):
    """Per-block pieces of every window [start, start + length): (K, nb_max, D) sums and block ids.

    With P(i) = (totals of the blocks before i's) + exclusive[i], the window's sum P(end) - P(start) is
    split by block: totals of blocks first..last-1, minus exclusive[start] (in block first), plus
    exclusive[end] (in block last). A window spans at most nb_max = l_max // block + 2 blocks.
    """
    nb, D = prefix.totals.shape
    nb_max = l_max // block + 2
    end = start + length
    first, last = start // block, end // block
    idx = first[:, None] + jnp.arange(nb_max)[None, :]
    totals = jnp.concatenate([prefix.totals, jnp.zeros((nb_max + 1, D), prefix.totals.dtype)])
    pieces = jnp.where((idx < last[:, None])[..., None], totals[idx], 0.0)
    pieces = pieces - jnp.where((jnp.arange(nb_max) == 0)[None, :, None], prefix.exclusive[start][:, None], 0.0)
    pieces = pieces + jnp.where((idx == last[:, None])[..., None], prefix.exclusive[end][:, None], 0.0)
    return pieces, jnp.minimum(idx, nb - 1)


def costs_from_block_sums(pieces, block_ids, theta0, k: int, lambda_r, theta_r):
    """`eq:theta-for-window` and `eq:training-objective` from the per-block pieces of each window.

    Piece j holds (A_j, b0_j, c0_j) = sums of (H'H, H'r0, r0'r0) with r0 = y - H theta0_j. Then
    H'y = sum_j (b0_j + A_j theta0_j) gives theta*, and with delta_j = theta* - theta0_j
    J = sum_j c0_j - 2 delta_j' b0_j + delta_j' A_j delta_j, exactly sum ||y - H theta*||^2.
    """
    K, nb_max, _ = pieces.shape
    A = pieces[..., : k * k].reshape(K, nb_max, k, k)
    b0 = pieces[..., k * k: k * k + k]
    c0 = pieces[..., -1]
    th0 = theta0[block_ids]                                            # (K, nb_max, k)
    theta = ridge_theta(A.sum(1), (b0 + jnp.einsum("wjkl,wjl->wjk", A, th0)).sum(1), lambda_r, theta_r)
    delta = theta[:, None, :] - th0
    J = window_cost_from_statistics(A, b0, c0, delta).sum(1)
    return J, theta


def prefix_window_costs(basis, chunk_data: LogArrays, cw: ChunkWindows, block: int, l_max: int,
                        lambda_r, theta_r):
    """Prefix-sum formulation: Phi once on every step of the chunks, every window from prefix sums.

    chunk_data fields are (n_chunks, C, dim) with C a multiple of ``block``; windows lie inside their
    chunk (chunks are laid end to end, a window never crosses into the next). Returns (J (K,), theta* (K, k)).
    """
    n_chunks, C = chunk_data.x.shape[:2]
    flat = LogArrays(*(a.reshape((n_chunks * C,) + a.shape[2:]) for a in chunk_data))
    H = regressors(basis, flat.x, flat.u, flat.E)
    prefix = block_prefix_sums(H, flat.y, block, lambda_r, theta_r)
    pieces, ids = window_block_sums(prefix, cw.chunk * C + cw.start, cw.length, block, l_max)
    return costs_from_block_sums(pieces, ids, prefix.theta0, H.shape[-1], lambda_r, theta_r)


def cost_summary(J: jnp.ndarray, length: jnp.ndarray, n: int) -> dict:
    """Minibatch cost (mean J over windows) and the per-component RMSE of the fitted residual."""
    return {"loss": jnp.mean(J), "rmse": jnp.sqrt(jnp.maximum(jnp.sum(J), 0.0) / (n * jnp.sum(length)))}


# ----------------------------------------------------------------------------------------------------
# Data preparation (host side, before anything is traced)


@dataclasses.dataclass
class Prepared:
    """Everything the jitted step needs, derived once from a log and a config."""

    arrays: LogArrays
    train_offset: jnp.ndarray   # (N,) first training step of every trajectory
    train_length: jnp.ndarray   # (N,)
    val_offset: jnp.ndarray
    val_length: jnp.ndarray
    l_min: int
    l_max: int
    chunk_len: int              # usable steps of a training chunk
    chunk_pad: int              # gathered steps (multiple of prefix_block)
    n: int
    m: int
    x_dim: int
    feature_dim: int
    dt: float
    norm: tuple                 # x_mean, x_std, e_mean, e_std


def _round_up(a: int, b: int) -> int:
    return -(-a // b) * b


def split_segments(lengths: np.ndarray, val_fraction: float):
    """Time split of every trajectory: the first (1 - val_fraction) trains, the rest is held out."""
    lengths = np.asarray(lengths, np.int64)
    train_len = np.floor(lengths * (1.0 - val_fraction)).astype(np.int64)
    return np.zeros_like(lengths), train_len, train_len, lengths - train_len


def prepare(config: TrainConfig, log) -> Prepared:
    """Validate config and log, split train/validation, pad arrays, compute normalisation statistics."""
    from magic_jax.dataset import validate_log

    validate_config(config)
    validate_log(log)
    l_min, l_max = window_steps(config, log.dt)
    lengths = np.asarray(log.lengths)
    t_off, t_len, v_off, v_len = split_segments(lengths, config.val_fraction)
    shortest = int(min(t_len.min(), v_len.min()))
    if l_max > shortest:
        raise ValueError(
            f"window_max_s = {config.window_max_s} s ({l_max} steps at dt = {log.dt}) is longer than the "
            f"shortest training/validation segment ({shortest} steps; trajectory lengths {lengths.tolist()}, "
            f"val_fraction = {config.val_fraction})")
    chunk_len = int(t_len.max()) if config.chunk_s is None else min(int(round(config.chunk_s / log.dt)),
                                                                     int(t_len.max()))
    chunk_pad = _round_up(chunk_len, config.prefix_block)
    val_pad = _round_up(int(v_len.max()), config.prefix_block)
    pad = max(chunk_pad, l_max, val_pad) + config.prefix_block
    T = log.x.shape[1]

    dtype = jnp.result_type(float)  # the default float: float32, float64 under x64

    def padded(a):
        a = np.asarray(a, dtype)
        return jnp.asarray(np.concatenate([a, np.zeros((a.shape[0], pad, a.shape[2]), dtype)], axis=1))

    mask = np.arange(T)[None, :] < t_len[:, None]
    norm = networks.normalisation_stats(np.asarray(log.x), np.asarray(log.E), mask)
    return Prepared(
        arrays=LogArrays(padded(log.x), padded(log.u), padded(log.E), padded(log.y)),
        train_offset=jnp.asarray(t_off, jnp.int32), train_length=jnp.asarray(t_len, jnp.int32),
        val_offset=jnp.asarray(v_off, jnp.int32), val_length=jnp.asarray(v_len, jnp.int32),
        l_min=l_min, l_max=l_max, chunk_len=chunk_len, chunk_pad=chunk_pad,
        n=log.y.shape[2], m=log.u.shape[2], x_dim=log.x.shape[2], feature_dim=log.E.shape[2], dt=float(log.dt),
        norm=tuple(norm),
    )


def init_basis(config: TrainConfig, prep: Prepared, key) -> networks.MLPBasis:
    """The MLP basis for this log's dimensions with the training set's normalisation statistics.

    Its weights and statistics are cast to the default float: float32, or float64 under x64 (then training runs
    in float64 from the same initial weights as a float32 run).
    """
    x_mean, x_std, e_mean, e_std = prep.norm
    basis = networks.init_mlp_basis(
        key, n=prep.n, m=prep.m, n_theta=config.n_theta, x_dim=prep.x_dim, feature_dim=prep.feature_dim,
        hidden=config.hidden, activation=config.activation, spectral_bound=config.spectral_bound,
        x_mean=x_mean, x_std=x_std, e_mean=e_mean, e_std=e_std)
    dtype = jnp.result_type(float)
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, basis)


# ----------------------------------------------------------------------------------------------------
# Validation set and dataset-wide ridge solution


class ValidationSet(NamedTuple):
    chunks: LogArrays        # (N, C_val, dim): every trajectory's held-out segment
    windows: ChunkWindows    # fixed windows inside them, sampled as in Algorithm 1


def make_validation_set(config: TrainConfig, prep: Prepared, key) -> ValidationSet:
    """The held-out segments as chunks and ``val_windows`` fixed windows drawn from them (Algorithm 1)."""
    c_val = _round_up(int(prep.val_length.max()), config.prefix_block)
    return _validation_set(prep.arrays, prep.val_offset, prep.val_length, key, c_val, int(config.val_windows),
                           int(prep.l_min), int(prep.l_max))


@functools.partial(jax.jit, static_argnums=(4, 5, 6, 7))
def _validation_set(arrays: LogArrays, val_offset, val_length, key, c_val: int, num: int, l_min: int,
                    l_max: int) -> ValidationSet:
    """``make_validation_set``'s slicing and sampling, in one program (integer draws and copies: the values are the
    ones computed op by op)."""
    chunks = gather(arrays, jnp.arange(val_offset.shape[0]), val_offset, c_val)
    w = sample_windows(key, jnp.zeros_like(val_offset), val_length, num, l_min, l_max)
    return ValidationSet(chunks, ChunkWindows(w.traj, w.start, w.length))


def validation_cost(basis, val: ValidationSet, config: TrainConfig, l_max: int):
    """Mean held-out window cost and RMSE (prefix formulation over the held-out segments)."""
    J, _ = prefix_window_costs(basis, val.chunks, val.windows, config.prefix_block, l_max,
                               config.lambda_r, theta_r_vector(config))
    return cost_summary(J, val.windows.length, val.chunks.y.shape[-1])


def dataset_ridge_theta(basis, arrays: LogArrays, offset, length, lambda_r, theta_r, block: int = 4096):
    """theta* of `eq:theta-for-window` over the union of the segments [offset, offset + length) of every
    trajectory (the "converged theta" the controller may start from). Summed block by block."""
    N, T = arrays.x.shape[:2]
    block = min(block, T)
    n_blocks = -(-T // block)

    def block_sums(args):
        traj, b = args
        rel = b * block + jnp.arange(block)
        idx = jnp.clip(offset[traj] + rel, 0, T - 1)
        mask = rel < length[traj]
        H = regressors(basis, arrays.x[traj, idx], arrays.u[traj, idx], arrays.E[traj, idx])
        HtH, Hty, _ = window_statistics(H, arrays.y[traj, idx], mask)
        return HtH, Hty

    trajs = jnp.repeat(jnp.arange(N), n_blocks)
    bs = jnp.tile(jnp.arange(n_blocks), N)
    # Steps past a segment's end are masked (their clipped indices read valid but unused data).
    HtH, Hty = jax.lax.map(block_sums, (trajs, bs))
    return ridge_theta(HtH.sum(0), Hty.sum(0), lambda_r, theta_r)


# ----------------------------------------------------------------------------------------------------
# Training


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: jnp.ndarray  # () int32


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    return optax.adam(config.learning_rate)


@dataclasses.dataclass(frozen=True)
class StepSpec:
    """The static (hashable) part of a training step: hyperparameters that shape the computation and
    the step counts derived from the log. Cadence fields and the seed are normalised away so that runs
    differing only in those share compiled code."""

    config: TrainConfig
    l_min: int
    l_max: int
    chunk_len: int
    chunk_pad: int
    n: int

    @classmethod
    def of(cls, config: TrainConfig, prep: Prepared) -> "StepSpec":
        cfg = config.replace(steps=1, seed=0, log_every=1, eval_every=1, checkpoint_every=1)
        return cls(cfg, prep.l_min, prep.l_max, prep.chunk_len, prep.chunk_pad, prep.n)


def minibatch_cost(params, basis_template, arrays: LogArrays, train_offset, train_length, key, spec: StepSpec):
    """Sample a minibatch of windows and return (mean J over windows `eq:training-objective`, metrics)."""
    config = spec.config
    theta_r = theta_r_vector(config)
    K = config.batch_windows
    basis = basis_template.replace(params=params)
    if config.formulation == "direct":
        w = sample_windows(key, train_offset, train_length, K, spec.l_min, spec.l_max)
        J, _ = direct_window_costs(basis, arrays, w, spec.l_max, config.lambda_r, theta_r, config.direct_microbatch)
    else:
        k_chunk, k_win = jax.random.split(key)
        chunks = sample_chunks(k_chunk, train_offset, train_length, config.chunks_per_step, spec.chunk_len)
        w = sample_windows_in_chunks(k_win, chunks.length, K, spec.l_min, spec.l_max)
        # Data parallel where JAX sees several devices that divide chunks_per_step: each computes the basis and the
        # prefix sums of its chunks; XLA gathers the (small) block sums the windows read and sums the gradient.
        data = jax.tree.map(shard_leading, gather(arrays, chunks.traj, chunks.start, spec.chunk_pad))
        J, _ = prefix_window_costs(basis, data, w, config.prefix_block, spec.l_max, config.lambda_r, theta_r)
    summary = cost_summary(J, w.length, spec.n)
    return summary["loss"], summary


@functools.partial(jax.jit, static_argnames=("spec", "n_steps"))
def run_steps(state: TrainState, basis_template, arrays: LogArrays, train_offset, train_length, train_key, *,
              spec: StepSpec, n_steps: int):
    """n_steps steps of Algorithm 1 in one lax.scan: sample, solve, cost, Adam step, spectral projection.

    Step keys are fold_in(train_key, step), so a run is a pure function of (initial state, step range)
    and resuming from a checkpoint reproduces the uninterrupted run exactly.
    """
    optimizer = make_optimizer(spec.config)
    grad_fn = jax.value_and_grad(minibatch_cost, has_aux=True)

    def one_step(state, _):
        key = jax.random.fold_in(train_key, state.step)
        (_, metrics), grads = grad_fn(state.params, basis_template, arrays, train_offset, train_length, key, spec)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        params = networks.spectral_project(params, spec.config.spectral_bound)  # line:specnorm
        metrics["grad_norm"] = optax.tree.norm(grads)
        return TrainState(params, opt_state, state.step + 1), metrics

    return jax.lax.scan(one_step, state, None, length=n_steps)


def make_train_steps(config: TrainConfig, prep: Prepared, basis_template, optimizer, train_key):
    """``run(state, arrays, train_offset, train_length, n_steps) -> (state, metrics)``: `run_steps` bound
    to this config, log and basis (``optimizer`` must be ``make_optimizer(config)``)."""
    del optimizer  # rebuilt inside run_steps from the config (kept in the signature for clarity)
    spec = StepSpec.of(config, prep)

    def run(state, arrays, t_off, t_len, n_steps):
        return run_steps(state, basis_template, arrays, t_off, t_len, train_key, spec=spec, n_steps=n_steps)

    return run


@functools.partial(jax.jit, static_argnames=("spec",))
def _validation_cost(params, basis_template, val: "ValidationSet", spec: StepSpec):
    return validation_cost(basis_template.replace(params=params), val, spec.config, spec.l_max)


@functools.partial(jax.jit, static_argnames=("spec",))
def _converged_theta(params, basis_template, arrays, offset, length, spec: StepSpec):
    return dataset_ridge_theta(basis_template.replace(params=params), arrays, offset, length,
                               spec.config.lambda_r, theta_r_vector(spec.config))


@dataclasses.dataclass
class TrainResult:
    basis: networks.MLPBasis
    state: TrainState
    history: list
    theta_r: np.ndarray
    theta_converged: np.ndarray
    wall_s: float


def _next_block(step: int, config: TrainConfig) -> int:
    """Steps until the next log/checkpoint boundary: a function of the step only, so interrupted and
    uninterrupted runs cut the step sequence into identical jit calls."""
    return min(config.log_every - step % config.log_every,
               config.checkpoint_every - step % config.checkpoint_every,
               config.steps - step)


def train(config: TrainConfig, log, progress_fn: Callable[[int, dict], None] | None = None,
          checkpointer=None) -> TrainResult:
    """Algorithm 1 on a DrivingLog.

    Args:
      config: hyperparameters.
      log: magic_jax.dataset.DrivingLog.
      progress_fn: called as progress_fn(step, metrics) on the host after every block of steps.
      checkpointer: optional object with ``restore(template_state) -> (state, history) | None`` and
        ``save(step, state, history, basis, theta_r, theta_converged)``
        (magic_jax.checkpoint.TrainCheckpointer); training resumes from its latest step.
    Returns:
      TrainResult with the trained basis (a pytree usable by the controller), the final train state,
      the metric history, theta_r and the dataset-wide ridge theta* ("converged theta").
    """
    t0 = time.perf_counter()
    prep = prepare(config, log)
    k_init, k_val, k_train = jax.random.split(jax.random.key(config.seed), 3)
    basis = init_basis(config, prep, k_init)
    optimizer = make_optimizer(config)
    state = TrainState(basis.params, optimizer.init(basis.params), jnp.zeros((), jnp.int32))
    history: list = []
    if checkpointer is not None:
        restored = checkpointer.restore(state)
        if restored is not None:
            state, history = restored
            history = [h for h in history if h["step"] <= int(state.step)]
    val = make_validation_set(config, prep, k_val)
    theta_r = theta_r_vector(config)
    spec = StepSpec.of(config, prep)
    run = make_train_steps(config, prep, basis, optimizer, k_train)

    def val_fn(params, val):
        return _validation_cost(params, basis, val, spec)

    cache = {}

    def converged_theta(state):
        step = int(state.step)
        if step not in cache:  # computed once per step (checkpoint and result share it)
            cache.clear()
            cache[step] = np.asarray(_converged_theta(state.params, basis, prep.arrays, prep.train_offset,
                                                      prep.train_length, spec))
        return cache[step]

    step = int(state.step)
    if step == 0 and not history:
        vm = jax.device_get(val_fn(state.params, val))
        entry = {"step": 0, "val_loss": float(vm["loss"]), "val_rmse": float(vm["rmse"]),
                 "wall_s": time.perf_counter() - t0}
        history.append(entry)
        if progress_fn is not None:
            progress_fn(0, dict(entry))
    while step < config.steps:
        n_steps = _next_block(step, config)
        tb = time.perf_counter()
        state, metrics = run(state, prep.arrays, prep.train_offset, prep.train_length, n_steps=n_steps)
        metrics = jax.device_get(metrics)
        elapsed = time.perf_counter() - tb
        step = int(state.step)
        entry = {"step": step, "loss": float(np.mean(metrics["loss"])), "rmse": float(np.mean(metrics["rmse"])),
                 "grad_norm": float(np.mean(metrics["grad_norm"])),
                 "windows_per_s": config.batch_windows * n_steps / elapsed, "wall_s": time.perf_counter() - t0}
        if not np.isfinite(entry["loss"]):
            raise FloatingPointError(f"training loss is not finite at step {step}: {entry['loss']}")
        if step % config.eval_every == 0 or step == config.steps:
            vm = jax.device_get(val_fn(state.params, val))
            entry["val_loss"], entry["val_rmse"] = float(vm["loss"]), float(vm["rmse"])
        history.append(entry)
        if progress_fn is not None:
            progress_fn(step, dict(entry))
        if checkpointer is not None and (step % config.checkpoint_every == 0 or step == config.steps):
            checkpointer.save(step, state, history, basis.replace(params=state.params), np.asarray(theta_r),
                              converged_theta(state))
    return TrainResult(basis=basis.replace(params=state.params), state=state, history=history,
                       theta_r=np.asarray(theta_r), theta_converged=converged_theta(state),
                       wall_s=time.perf_counter() - t0)
