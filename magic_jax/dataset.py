"""Driving logs for offline meta-learning: the dataset pytree, a collector, synthetic logs, and .npz I/O.

A ``DrivingLog`` holds N trajectories of (x, u, E, y) on a common time axis (shorter trajectories are
zero-padded, their true lengths in ``lengths``): x_t the body velocity, u_t the input held over
[t, t+1], E_t the terrain features and y_t the dynamics residual of that interval computed as on hardware
(finite differences of measured velocity, `eq:dyn_res_tracked_vehicle`, see ``magic_jax.residual``), unfiltered:
the controller filters y and the regressor alike (``check_unfiltered``).

Files are a single ``.npz`` whose ``__metadata__`` entry is a JSON string (dt, dimensions, how the log
was made), so training can be rerun from the file alone.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from magic_jax.residual import residuals_from_log

FORMAT_VERSION = 1
ARRAY_FIELDS = ("x", "u", "E", "y", "lengths")


@struct.dataclass
class DrivingLog:
    """N trajectories of T steps: x (N, T, x_dim), u (N, T, m), E (N, T, p), y (N, T, n), lengths (N,)."""

    x: jnp.ndarray
    u: jnp.ndarray
    E: jnp.ndarray
    y: jnp.ndarray
    lengths: jnp.ndarray
    dt: float = struct.field(pytree_node=False, default=0.05)

    @property
    def num_trajectories(self) -> int:
        return int(self.x.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.E.shape[2])

    def valid_steps(self) -> np.ndarray:
        """(N, T) bool: the steps inside each trajectory's length (the rest is padding)."""
        return np.arange(self.x.shape[1])[None, :] < np.asarray(self.lengths)[:, None]


def validate_log(log: DrivingLog) -> None:
    """Raise ValueError naming the field if shapes disagree, lengths are out of range, dt is not
    positive, or any value is NaN/inf. Runs on the host, before anything is traced."""
    if not (isinstance(log.dt, (int, float, np.floating)) and np.isfinite(log.dt) and log.dt > 0):
        raise ValueError(f"dt must be a finite number > 0, got {log.dt!r}")
    arrays = {}
    for name in ("x", "u", "E", "y"):
        a = np.asarray(getattr(log, name))
        if a.ndim != 3:
            raise ValueError(f"{name} must have shape (N, T, dim), got {a.shape}")
        arrays[name] = a
    N, T = arrays["x"].shape[:2]
    for name, a in arrays.items():
        if a.shape[:2] != (N, T):
            raise ValueError(f"{name} has shape {a.shape} but x has (N, T) = {(N, T)}")
    if N < 1 or T < 1:
        raise ValueError(f"log must hold at least one step of one trajectory, got (N, T) = {(N, T)}")
    if arrays["u"].shape[2] < 1 or arrays["y"].shape[2] < 1 or arrays["x"].shape[2] < 1:
        raise ValueError(f"x, u and y need at least one component, got x {arrays['x'].shape}, "
                         f"u {arrays['u'].shape}, y {arrays['y'].shape}")
    lengths = np.asarray(log.lengths)
    if lengths.shape != (N,) or not np.issubdtype(lengths.dtype, np.integer):
        raise ValueError(f"lengths must be an integer array of shape ({N},), got {lengths.dtype} {lengths.shape}")
    if (lengths < 1).any() or (lengths > T).any():
        raise ValueError(f"lengths must lie in [1, T = {T}], got {lengths.tolist()}")
    for name, a in arrays.items():
        bad = ~np.isfinite(a)
        if bad.any():
            n_, t_ = np.argwhere(bad)[0][:2]
            raise ValueError(f"{name} contains NaN or inf ({int(bad.sum())} values; first at trajectory {n_}, step {t_})")


def stack_trajectories(trajectories: list[dict], dt: float) -> DrivingLog:
    """A DrivingLog from a list of {'x', 'u', 'E', 'y'} arrays of possibly different lengths (zero-padded)."""
    if not trajectories:
        raise ValueError("trajectories must be a non-empty list")
    T = max(len(np.asarray(tr["x"])) for tr in trajectories)
    out = {}
    for name in ("x", "u", "E", "y"):
        parts = []
        for i, tr in enumerate(trajectories):
            a = np.asarray(tr[name], np.float32)
            if a.ndim != 2:
                raise ValueError(f"trajectory {i}: {name} must have shape (T, dim), got {a.shape}")
            parts.append(np.concatenate([a, np.zeros((T - len(a), a.shape[1]), np.float32)]))
        out[name] = np.stack(parts)
    lengths = np.array([len(np.asarray(tr["x"])) for tr in trajectories], np.int32)
    log = DrivingLog(lengths=lengths, dt=float(dt), **out)
    validate_log(log)
    return log


# ----------------------------------------------------------------------------------------------------
# Collector


def piecewise_constant_inputs(key, num_steps: int, u_low, u_high, hold_min: int, hold_max: int):
    """(num_steps, m) inputs, each component's hold segments shared: values ~ U[u_low, u_high], hold
    durations ~ U{hold_min..hold_max} steps."""
    k_hold, k_val = jax.random.split(key)
    n_seg = num_steps // hold_min + 1
    holds = jax.random.randint(k_hold, (n_seg,), hold_min, hold_max + 1)
    ends = jnp.cumsum(holds)
    seg = jnp.searchsorted(ends, jnp.arange(num_steps), side="right")
    values = jax.random.uniform(k_val, (n_seg, u_low.shape[0]), minval=u_low, maxval=u_high)
    return values[seg]


@struct.dataclass
class OpenLoopInputs:
    """A driver that sends a fixed input sequence: u_world[k] at step k (random, steps, chirps...)."""

    u: jnp.ndarray  # (T, m_world)

    def init(self, obs):
        return jnp.zeros(())

    def act(self, state, obs, k):
        return self.u[k], state


@struct.dataclass
class Drive:
    """One driven trajectory: x and pose at the T + 1 control instants, and per interval the logged input, features
    and nominal model."""

    x: jnp.ndarray      # (T + 1, n) obs.x
    v: jnp.ndarray      # (T + 1, n_v) obs.v
    pose: jnp.ndarray   # (T, 3) at the start of each interval
    u: jnp.ndarray      # (T, m) adaptive input of each interval (``model.adaptive_input``)
    E: jnp.ndarray      # (T, p) features at the start of each interval
    A: jnp.ndarray      # (T, n, n) nominal model of each interval
    B: jnp.ndarray      # (T, n, m)


def drive(world, params, driver, reset_key, num_steps: int, model) -> Drive:
    """Drive ``world`` from ``reset(params, reset_key)`` for ``num_steps`` control periods with ``driver``.

    The one driver loop of the project (logs for training, system identification, waypoint drives): ``driver``
    is a pytree with ``init(obs) -> state`` and ``act(state, obs, k) -> (u_world, state)``; ``model`` is the
    vehicle's law (`magic_jax.interfaces.VehicleLaw`), which gives the logged input and each interval's
    nominal model. Pure and jit-able; vmap it over keys or drivers.
    """
    state = world.reset(params, reset_key)
    obs0 = world.observe(params, state)

    def step(carry, k):
        state, dstate = carry
        obs = world.observe(params, state)
        u_world, dstate = driver.act(dstate, obs, k)
        A_t, B_t = model.nominal(obs)
        out = (obs.x, obs.v, obs.pose, model.adaptive_input(obs, u_world), obs.features, A_t, B_t)
        return (world.step(params, state, u_world), dstate), out

    (state, _), (x, v, pose, u, E, A_t, B_t) = jax.lax.scan(step, (state, driver.init(obs0)), jnp.arange(num_steps))
    last = world.observe(params, state)
    return Drive(x=jnp.concatenate([x, last.x[None]]), v=jnp.concatenate([v, last.v[None]]), pose=pose, u=u,
                 E=E, A=A_t, B=B_t)


def drive_residuals(d: Drive, dt: float, alpha: float = 1.0, constant=None) -> jnp.ndarray:
    """(T, n) residuals of a drive (`eq:dyn_res_tracked_vehicle`), each interval with its nominal model, or with
    ``constant`` = (A_n, B_n) when the model does not change."""
    u = jnp.concatenate([d.u, d.u[-1:]])
    A, B = (d.A, d.B) if constant is None else constant
    return residuals_from_log(d.x, u, A, B, dt, alpha)


def check_unfiltered(lpf_tau) -> None:
    """Raise ValueError unless ``lpf_tau`` is 0: a log holds the unfiltered residual of each interval.

    The controller (`magic_jax.control`) low-passes the residual y and the regressor H with one filter, so it
    regresses y_f = F[y] on H_f = F[H], which fit the same theta as (y, H). A log cannot hold H_f: training builds
    H = Phi(x, E) u from the basis it is learning, unfiltered. Filtering only the logged y would pair F[y] with H,
    which no theta fits once u varies (F[y] lags H theta). So the log holds the unfiltered (y, H) pairs, and the
    controller's ``lpf_alpha`` turns those same pairs into what it sees.
    """
    if not (isinstance(lpf_tau, (int, float, np.floating, np.integer)) and lpf_tau == 0):
        raise ValueError(f"lpf_tau must be 0, got {lpf_tau!r}: a log holds the unfiltered residual y, since "
                         "training pairs it with the unfiltered regressor H = Phi(x, E) u; filter in the "
                         "controller instead (lpf_alpha filters y and H alike)")


def log_from_drives(d: Drive, dt: float, lpf_tau: float = 0.0, constant=None) -> DrivingLog:
    """A DrivingLog from a batch of drives (leading axis: trajectories), unfiltered residuals as on hardware
    (``lpf_tau`` must be 0, see ``check_unfiltered``)."""
    check_unfiltered(lpf_tau)
    y = jax.vmap(lambda di: drive_residuals(di, dt, 1.0, constant))(d)
    N, T = d.u.shape[:2]
    log = DrivingLog(x=np.asarray(d.x[:, :-1], np.float32), u=np.asarray(d.u, np.float32),
                     E=np.asarray(d.E, np.float32), y=np.asarray(y, np.float32),
                     lengths=np.full((N,), T, np.int32), dt=float(dt))
    validate_log(log)
    return log


def collect(world, params, key, *, num_trajectories: int, num_steps: int, model=None, A=None, B=None, u_low,
            u_high, hold_s=(0.5, 3.0), lpf_tau: float = 0.0, return_poses: bool = False):
    """Drive ``world`` (any object with the World protocol of envs/base.py) with random piecewise-constant
    inputs and log (x, u, E, y).

    Args:
      world, params: the world and its params pytree; only reset/step/observe/dt are used.
      key: PRNG key; trajectory i uses fold_in(key, i) (reset and inputs split from it).
      num_trajectories, num_steps: N and T of the log (T + 1 observations are simulated per trajectory).
      model: the vehicle's law (`magic_jax.interfaces.VehicleLaw`): its nominal model of each interval
        (``nominal(obs)``, evaluated at the interval's start) forms the residual y = LPF(x_dot) - (A_n x + B_n u),
        and ``adaptive_input`` picks the logged u out of the world input. Or give a constant ``A``, ``B``
        (n, n), (n, m) instead, with u the world input.
      u_low, u_high: bounds of the uniform distribution of the world's input (one bound per input, or scalars).
      hold_s: (min, max) seconds an input is held.
      lpf_tau: must be 0 (kept for configs that name it): the log holds the unfiltered residual, which training
        pairs with the unfiltered regressor; the controller filters y and H alike (``check_unfiltered``).
      return_poses: also return the (N, T, 3) poses driven (for coverage plots; not part of the log).
    Returns:
      (DrivingLog, metadata dict describing how it was made) [, poses]. The log's x is ``obs.x``.
    """
    from magic_jax.interfaces import ConstantNominal

    dt = float(world.dt)
    if model is None:
        if A is None or B is None:
            raise ValueError("collect needs the vehicle's model= (a VehicleLaw) or a constant A= and B=")
        A = np.asarray(A, np.float32)
        B = np.asarray(B, np.float32)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"A must have shape (n, n) and B (n, m), got {A.shape} and {B.shape}")
        model = ConstantNominal(A=jnp.asarray(A), B=jnp.asarray(B))
    elif A is not None or B is not None:
        raise ValueError("give either model= or A= and B=, not both")
    m_world = int(getattr(world, "m"))
    u_low = np.broadcast_to(np.asarray(u_low, np.float32), (m_world,))
    u_high = np.broadcast_to(np.asarray(u_high, np.float32), (m_world,))
    if not (u_low < u_high).all():
        raise ValueError(f"u_low must be < u_high componentwise, got {u_low} and {u_high}")
    if int(num_trajectories) < 1 or int(num_steps) < 2:
        raise ValueError(f"num_trajectories must be >= 1 and num_steps >= 2, got {num_trajectories}, {num_steps}")
    hold_min = max(1, int(round(hold_s[0] / dt)))
    hold_max = max(hold_min, int(round(hold_s[1] / dt)))
    if not 0 < hold_s[0] <= hold_s[1]:
        raise ValueError(f"hold_s must be (min, max) with 0 < min <= max, got {hold_s}")
    check_unfiltered(lpf_tau)
    constant = model.constant_nominal()
    # Shapes of x and of the logged u for this world and model, checked against the nominal model.
    obs = jax.eval_shape(lambda k: world.observe(params, world.reset(params, k)), key)
    u_shape = jax.eval_shape(lambda o: model.adaptive_input(o, jnp.zeros(m_world)), obs).shape
    n, m = int(obs.x.shape[-1]), int(u_shape[-1])
    (nA, nA2), (nB, mB) = model.nominal_shapes()
    if (nA, nA2) != (n, n):
        raise ValueError(f"A must have shape (n, n) = {(n, n)} for this world and model, got {(nA, nA2)}")
    if (nB, mB) != (n, m):
        raise ValueError(f"B must have shape (n, m) = {(n, m)} for this world and model, got {(nB, mB)}")

    def one(k):
        k_reset, k_u = jax.random.split(k)
        u_world = piecewise_constant_inputs(k_u, num_steps + 1, jnp.asarray(u_low), jnp.asarray(u_high),
                                            hold_min, hold_max)
        d = drive(world, params, OpenLoopInputs(u_world[:-1]), k_reset, num_steps, model)
        y = drive_residuals(d, dt, 1.0, constant)
        return d.x[:-1], d.u, d.E, y, d.pose

    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(num_trajectories))
    x, u, E, y, poses = jax.jit(jax.vmap(one))(keys)
    E = jnp.asarray(E, jnp.float32).reshape(num_trajectories, num_steps, -1)
    log = DrivingLog(x=np.asarray(x, np.float32), u=np.asarray(u, np.float32), E=np.asarray(E, np.float32),
                     y=np.asarray(y, np.float32), lengths=np.full((num_trajectories,), num_steps, np.int32), dt=dt)
    validate_log(log)
    meta = {
        "kind": "collector",
        "world": type(world).__name__,
        "num_trajectories": int(num_trajectories), "num_steps": int(num_steps),
        "u_low": u_low.tolist(), "u_high": u_high.tolist(), "hold_s": [float(h) for h in hold_s],
        "lpf_tau": float(lpf_tau), "model": type(model).__name__,
        **({"A": np.asarray(constant[0]).tolist(), "B": np.asarray(constant[1]).tolist()} if constant is not None
           else {}),
        "residual": "finite-difference x_dot minus nominal A_n x + B_n u of each interval "
                    "(magic_jax.residual.residuals_from_log)",
    }
    return (log, meta, np.asarray(poses)) if return_poses else (log, meta)


# ----------------------------------------------------------------------------------------------------
# Synthetic logs from a known basis (tests and benchmarks)


@struct.dataclass
class RandomFeatureBasis:
    """A known smooth Phi_true(x, E) = reshape(W2 tanh(W1 [x, E] + b1) + b2) of shape (n, m, n_theta)."""

    W1: jnp.ndarray
    b1: jnp.ndarray
    W2: jnp.ndarray
    b2: jnp.ndarray
    n: int = struct.field(pytree_node=False, default=2)
    m: int = struct.field(pytree_node=False, default=2)
    n_theta: int = struct.field(pytree_node=False, default=4)

    def __call__(self, x, features):
        z = jnp.concatenate([x, features], axis=-1)
        out = jnp.tanh(z @ self.W1 + self.b1) @ self.W2 + self.b2
        return out.reshape(out.shape[:-1] + (self.n, self.m, self.n_theta))


@functools.partial(jax.jit, static_argnames=("num_trajectories", "num_steps", "dt", "feature_dim", "n", "m",
                                              "n_theta", "n_terrains", "terrain_hold_s", "theta_hold_s",
                                              "theta_std", "noise_std", "hidden"))
def _synthetic(key, *, num_trajectories, num_steps, dt, feature_dim, n, m, n_theta, n_terrains, terrain_hold_s,
               theta_hold_s, theta_std, noise_std, hidden):
    """The jitted body of `synthetic_log` (one compilation per shape)."""
    k_basis, k_feat, k_traj = jax.random.split(key, 3)
    d_in = n + feature_dim
    kw1, kb1, kw2, kb2 = jax.random.split(k_basis, 4)
    phi_true = RandomFeatureBasis(
        W1=jax.random.normal(kw1, (d_in, hidden)) * (1.5 / np.sqrt(d_in)),
        b1=jax.random.normal(kb1, (hidden,)) * 0.5,
        W2=jax.random.normal(kw2, (hidden, n * m * n_theta)) * (1.0 / np.sqrt(hidden)),
        b2=jax.random.normal(kb2, (n * m * n_theta,)) * 0.3,
        n=n, m=m, n_theta=n_theta)
    terrain_features = jax.random.normal(k_feat, (n_terrains, feature_dim))
    th_min, th_max = int(round(terrain_hold_s[0] / dt)), int(round(terrain_hold_s[1] / dt))
    theta_hold = max(1, int(round(theta_hold_s / dt)))
    alpha = dt / (dt + 1.0)

    def one(k):
        k_ter, k_jit, k_x, k_u, k_th, k_noise = jax.random.split(k, 6)
        n_seg = num_steps // max(th_min, 1) + 1
        holds = jax.random.randint(k_ter, (n_seg,), max(th_min, 1), max(th_max, 1) + 1)
        seg = jnp.searchsorted(jnp.cumsum(holds), jnp.arange(num_steps), side="right")
        terrain = jax.random.randint(jax.random.fold_in(k_ter, 1), (n_seg,), 0, n_terrains)[seg]
        E = terrain_features[terrain] + 0.05 * jax.random.normal(k_jit, (num_steps, feature_dim))
        drive = piecewise_constant_inputs(k_x, num_steps, -jnp.ones(n), jnp.ones(n), max(1, th_min // 2),
                                          max(1, th_max // 2))

        def lp(c, d):
            c = c + alpha * (d - c)
            return c, c

        _, x = jax.lax.scan(lp, jnp.zeros(n), drive)
        u = piecewise_constant_inputs(k_u, num_steps, -jnp.ones(m), jnp.ones(m), max(1, th_min // 4),
                                      max(1, th_max // 4))
        n_th = num_steps // theta_hold + 1
        thetas = 1.0 + theta_std * jax.random.normal(k_th, (n_th, n_theta))
        theta = thetas[jnp.arange(num_steps) // theta_hold]
        phi = jax.vmap(phi_true)(x, E)
        clean = jnp.einsum("tnmk,tk,tm->tn", phi, theta, u)
        y = clean + noise_std * jax.random.normal(k_noise, clean.shape)
        return x, u, E, y, theta, clean

    keys = jax.vmap(lambda i: jax.random.fold_in(k_traj, i))(jnp.arange(num_trajectories))
    x, u, E, y, theta, clean = jax.vmap(one)(keys)
    return phi_true, x, u, E, y, theta, clean


def synthetic_log(key, *, num_trajectories: int, num_steps: int, dt: float = 0.05, feature_dim: int = 8,
                  n: int = 2, m: int = 2, n_theta: int = 4, n_terrains: int = 3, terrain_hold_s=(2.0, 20.0),
                  theta_hold_s: float = 60.0, theta_std: float = 0.3, noise_std: float = 0.01,
                  hidden: int = 16) -> tuple[DrivingLog, dict, dict]:
    """A log whose residual is exactly y_t = Phi_true(x_t, E_t) theta_t u_t + noise.

    Terrains switch at random (piecewise-constant features, one random vector per terrain plus 5 %
    jitter); x is a low-passed random signal; u piecewise-constant uniform in [-1, 1]^m; theta is
    piecewise constant per trajectory (1 + N(0, theta_std^2), redrawn every ``theta_hold_s``).
    Returns (log, metadata, truth) with truth = {'basis': Phi_true, 'theta': (N, T, n_theta),
    'clean': (N, T, n) noise-free residual}.
    """
    phi_true, x, u, E, y, theta, clean = _synthetic(
        key, num_trajectories=int(num_trajectories), num_steps=int(num_steps), dt=float(dt),
        feature_dim=int(feature_dim), n=int(n), m=int(m), n_theta=int(n_theta), n_terrains=int(n_terrains),
        terrain_hold_s=tuple(float(h) for h in terrain_hold_s), theta_hold_s=float(theta_hold_s),
        theta_std=float(theta_std), noise_std=float(noise_std), hidden=int(hidden))
    log = DrivingLog(x=np.asarray(x, np.float32), u=np.asarray(u, np.float32), E=np.asarray(E, np.float32),
                     y=np.asarray(y, np.float32), lengths=np.full((num_trajectories,), num_steps, np.int32),
                     dt=float(dt))
    validate_log(log)
    meta = {"kind": "synthetic", "num_trajectories": int(num_trajectories), "num_steps": int(num_steps),
            "n_terrains": n_terrains, "terrain_hold_s": list(terrain_hold_s), "theta_hold_s": theta_hold_s,
            "theta_std": theta_std, "noise_std": noise_std, "hidden": hidden, "n_theta": n_theta}
    return log, meta, {"basis": phi_true, "theta": np.asarray(theta), "clean": np.asarray(clean)}


# ----------------------------------------------------------------------------------------------------
# Files


def metadata_of(log: DrivingLog, how: dict | None = None) -> dict:
    """The metadata stored with a log: dt, dimensions, and ``how`` it was made."""
    return {
        "format_version": FORMAT_VERSION,
        "dt": float(log.dt),
        "num_trajectories": int(log.x.shape[0]),
        "num_steps": int(log.x.shape[1]),
        "x_dim": int(log.x.shape[2]), "m": int(log.u.shape[2]), "n": int(log.y.shape[2]),
        "feature_dim": int(log.E.shape[2]),
        "made_by": how or {},
    }


def log_hash(log: DrivingLog) -> str:
    """sha256 of the log's content (arrays, dtypes, shapes and dt), independent of file layout."""
    h = hashlib.sha256()
    h.update(f"dt={float(log.dt)!r}".encode())
    for name in ARRAY_FIELDS:
        a = np.ascontiguousarray(np.asarray(getattr(log, name)))
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_log(path: str, log: DrivingLog, how: dict | None = None) -> dict:
    """Write the log and its metadata to one .npz atomically (temporary file, then rename).

    Returns the metadata written (with the content hash under 'sha256').
    """
    validate_log(log)
    meta = metadata_of(log, how)
    meta["sha256"] = log_hash(log)
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp_", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, x=np.asarray(log.x, np.float32), u=np.asarray(log.u, np.float32),
                     E=np.asarray(log.E, np.float32), y=np.asarray(log.y, np.float32),
                     lengths=np.asarray(log.lengths, np.int32), __metadata__=np.array(json.dumps(meta)))
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return meta


def load_log(path: str) -> tuple[DrivingLog, dict]:
    """Read a log written by ``save_log``; FileNotFoundError if missing, ValueError if malformed (never unpickles:
    a pickle or an object array in its place is refused)."""
    from magic_jax.validation import load_error_reason

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"driving log {path!r} does not exist")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"driving log {path!r} is not a readable log file: {load_error_reason(e)}") from e
    if not hasattr(z, "files"):
        raise ValueError(f"driving log {path!r} is not a readable log file: a bare array, not an .npz archive")
    with z:
        missing = [k for k in ARRAY_FIELDS + ("__metadata__",) if k not in z.files]
        if missing:
            raise ValueError(f"driving log {path!r} lacks entries {missing}")
        try:
            meta = json.loads(str(z["__metadata__"]))
            arrays = {k: z[k] for k in ARRAY_FIELDS}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"driving log {path!r} is not a readable log file: {load_error_reason(e)}") from e
    if "dt" not in meta:
        raise ValueError(f"driving log {path!r}: metadata lacks 'dt'")
    log = DrivingLog(dt=float(meta["dt"]), **arrays)
    validate_log(log)
    if int(meta.get("feature_dim", log.feature_dim)) != log.feature_dim:
        raise ValueError(f"driving log {path!r}: metadata feature_dim = {meta['feature_dim']} but E has "
                         f"{log.feature_dim} columns")
    if "sha256" in meta and meta["sha256"] != log_hash(log):
        raise ValueError(f"driving log {path!r}: content hash does not match its metadata (file corrupt?)")
    return log, meta

