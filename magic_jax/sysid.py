"""System identification of the first-order velocity model of `eq:dynamicsAB` from step responses.

Each channel of `eq:dynamicsAB` is a first-order lag with a process gain, v_dot = (-v + k u) / tau, so
k1, tau_v come from forward-speed steps (u_v) and k2, tau_omega from yaw-rate steps (u_omega). With u held
over each sample period dt (zero-order hold) the exact discretisation is

    v[t+1] = a v[t] + b u[t],   a = exp(-dt / tau),   b = k (1 - a).

``fit_first_order_ls`` solves that linear regression in closed form (equation error);
``fit_first_order_gn`` refines (k, log tau) by Gauss-Newton on the simulated output error, which is
unbiased under measurement noise where the regression is not. Several experiments (rows) share one model.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from magic_jax.vehicle import VehicleParams


@dataclasses.dataclass(frozen=True)
class FirstOrderFit:
    """A fitted first-order lag v_dot = (-v + gain u) / tau and how well it reproduces the data."""

    gain: float
    tau: float        # [s]
    rmse: float       # of the simulated (output-error) response against the data
    r2: float         # 1 - SSE / SST of the simulated response
    n_samples: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _as_batches(v, u, dt):
    """Validate and return v (E, T+1), u (E, T) float64 arrays."""
    v, u = np.asarray(v, np.float64), np.asarray(u, np.float64)
    if v.ndim == 1:
        v = v[None]
    if u.ndim == 1:
        u = u[None]
    if v.ndim != 2 or u.ndim != 2 or v.shape[0] != u.shape[0] or v.shape[1] != u.shape[1] + 1:
        raise ValueError(f"need v of shape (E, T+1) and u of shape (E, T), got {v.shape} and {u.shape}")
    if u.shape[1] < 2:
        raise ValueError("need at least 2 samples per experiment")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(u))):
        raise ValueError("v and u must be finite")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    if not np.any(u != 0):
        raise ValueError("u is zero everywhere: the gain is not identifiable")
    return v, u


def discretize_first_order(gain, tau, dt):
    """(a, b) of the exact zero-order-hold discretisation of v_dot = (-v + gain u) / tau."""
    a = jnp.exp(-dt / jnp.asarray(tau))
    return a, gain * (1.0 - a)


def simulate_first_order(gain, tau, u, dt, v0=0.0):
    """Response v (..., T+1) of the first-order lag to a held input sequence u (..., T), from v0."""
    a, b = discretize_first_order(gain, tau, dt)
    u = jnp.asarray(u)

    def f(v, ut):
        v = a * v + b * ut
        return v, v

    v0 = jnp.broadcast_to(jnp.asarray(v0, u.dtype), u.shape[:-1])
    _, vs = jax.lax.scan(f, v0, jnp.moveaxis(u, -1, 0))
    return jnp.moveaxis(jnp.concatenate([v0[None], vs], axis=0), 0, -1)


def _score(gain, tau, v, u, dt) -> tuple[float, float]:
    sim = np.asarray(simulate_first_order(gain, tau, jnp.asarray(u), dt, jnp.asarray(v[:, 0])))
    err = sim - v
    sse = float(np.sum(err ** 2))
    sst = float(np.sum((v - v.mean()) ** 2))
    return float(np.sqrt(sse / err.size)), (1.0 - sse / sst) if sst > 0 else float("nan")


def fit_first_order_ls(v, u, dt: float) -> FirstOrderFit:
    """Least squares on v[t+1] = a v[t] + b u[t] over all experiments; gain = b / (1 - a), tau = -dt / ln a.

    Args:
      v: (T+1,) or (E, T+1) measured response, v[0] the value before the first input sample.
      u: (T,) or (E, T) input held over each sample period.
      dt: sample period [s].
    """
    v, u = _as_batches(v, u, dt)
    X = np.stack([v[:, :-1].ravel(), u.ravel()], axis=1)
    y = v[:, 1:].ravel()
    (a, b), *_ = np.linalg.lstsq(X, y, rcond=None)
    if not 0.0 < a < 1.0:
        raise ValueError(f"data do not look like a stable first-order lag (fitted pole a = {a:.4g})")
    gain, tau = b / (1.0 - a), -dt / np.log(a)
    rmse, r2 = _score(gain, tau, v, u, dt)
    return FirstOrderFit(gain=float(gain), tau=float(tau), rmse=rmse, r2=r2, n_samples=int(y.size))


def fit_first_order_gn(v, u, dt: float, init: FirstOrderFit | None = None, iterations: int = 20,
                       damping: float = 1e-6) -> FirstOrderFit:
    """Gauss-Newton (Levenberg-damped) on the output error of the simulated response, over (gain, log tau).

    Starts from ``init`` or the least-squares fit; experiments start from their measured v[0].
    """
    v, u = _as_batches(v, u, dt)
    init = fit_first_order_ls(v, u, dt) if init is None else init
    vj, uj = jnp.asarray(v), jnp.asarray(u)

    def residual(z):
        return (simulate_first_order(z[0], jnp.exp(z[1]), uj, dt, vj[:, 0]) - vj).ravel()

    jac = jax.jacfwd(residual)
    z = jnp.array([init.gain, np.log(init.tau)], jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    cost = float(jnp.sum(residual(z) ** 2))
    lam = damping
    for _ in range(iterations):
        r, J = residual(z), jac(z)
        H = J.T @ J
        step = jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H) + 1e-12), -J.T @ r)
        z_new = z + step
        new_cost = float(jnp.sum(residual(z_new) ** 2))
        if np.isfinite(new_cost) and new_cost <= cost:
            converged = cost - new_cost <= 1e-10 * max(cost, 1e-30)
            z, cost, lam = z_new, new_cost, max(lam / 10, 1e-12)
            if converged:
                break
        else:
            lam *= 10.0
    gain, tau = float(z[0]), float(np.exp(z[1]))
    rmse, r2 = _score(gain, tau, v, u, dt)
    return FirstOrderFit(gain=gain, tau=tau, rmse=rmse, r2=r2, n_samples=int(u.size))


@dataclasses.dataclass(frozen=True)
class VehicleFit:
    """Fits of both channels of `eq:dynamicsAB`."""

    forward: FirstOrderFit   # k1, tau_v from u_v steps
    yaw: FirstOrderFit       # k2, tau_omega from u_omega steps

    def vehicle_params(self, x_icr: float = 0.0) -> VehicleParams:
        """The fitted model as `magic_jax.vehicle.VehicleParams` (A_n, B_n via `nominal_matrices`)."""
        return VehicleParams(tau_v=self.forward.tau, tau_omega=self.yaw.tau, k1=self.forward.gain,
                             k2=self.yaw.gain, x_icr=x_icr)

    def as_dict(self) -> dict:
        return {"k1": self.forward.gain, "tau_v": self.forward.tau, "k2": self.yaw.gain,
                "tau_omega": self.yaw.tau, "forward": self.forward.as_dict(), "yaw": self.yaw.as_dict()}


def fit_vehicle(v_forward, u_forward, v_yaw, u_yaw, dt: float, method: str = "gn") -> VehicleFit:
    """Fit k1, tau_v from forward-speed step responses and k2, tau_omega from yaw-rate step responses.

    Args:
      v_forward, u_forward: (E, T+1) measured v_x^B and (E, T) commanded u_v.
      v_yaw, u_yaw: (E, T+1) measured omega and (E, T) commanded u_omega.
      method: "ls" (closed form) or "gn" (least squares refined by Gauss-Newton on output error).
    """
    if method not in ("ls", "gn"):
        raise ValueError(f"method must be 'ls' or 'gn', got {method!r}")
    fit = fit_first_order_ls if method == "ls" else fit_first_order_gn
    return VehicleFit(forward=fit(v_forward, u_forward, dt), yaw=fit(v_yaw, u_yaw, dt))


# ------------------------------------------------------------------------------ the car's lateral model

@dataclasses.dataclass(frozen=True)
class CorneringFit:
    """The cornering stiffness C_y of `eq:simplified_dynamics_traxxas` fitted to logs at one speed."""

    C_y: float          # [N/rad] per axle
    v_x: float          # [m/s] mean forward speed of the logs
    rmse: float         # of the simulated response x = (v_y, omega)
    r2: float           # 1 - SSE / SST of the simulated response
    n_samples: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def discretize_lateral(v_x, C_y, m, I_z, L, dt):
    """(A_d, B_d): exact zero-order-hold discretisation of `eq:simplified_dynamics_traxxas` at speed v_x."""
    from magic_jax.ackermann import lateral_model

    A, B = lateral_model(v_x, C_y, m, I_z, L)
    M = jnp.zeros((3, 3), A.dtype).at[:2, :2].set(A).at[:2, 2:].set(B)
    E = jax.scipy.linalg.expm(M * dt)
    return E[:2, :2], E[:2, 2:]


def fit_cornering_stiffness(x, delta, v_x, dt: float, m: float, I_z: float, L: float,
                            bounds=(1.0, 1e5), iterations: int = 80) -> CorneringFit:
    """C_y minimising the output error of the simulated lateral response x_{k+1} = A_d(v_x,k, C_y) x_k + B_d delta_k.

    Output error (every experiment simulated from its measured x_0 with the measured inputs), not the one-step
    equation error: at 20 Hz the one-step prediction is dominated by the fast yaw transient and gives a C_y
    several times too soft for the steady response (for the MJX car, 240 vs about 800 N/rad at 1.5 m/s).

    Args:
      x: (E, T+1, 2) measured (v_y, omega); delta: (E, T) steering angle held over each period; v_x: (E, T)
      measured forward speed (the model is re-discretised at each sample's speed). The fit is a golden-section
      search over log C_y within ``bounds``.
    """
    x, delta, v_x = (np.asarray(a, np.float64) for a in (x, delta, v_x))
    if x.ndim == 2:
        x, delta, v_x = x[None], delta[None], v_x[None]
    if x.ndim != 3 or x.shape[-1] != 2 or delta.shape != (x.shape[0], x.shape[1] - 1) \
            or v_x.shape != delta.shape:
        raise ValueError(f"need x (E, T+1, 2), delta (E, T) and v_x (E, T); got {x.shape}, {delta.shape}, "
                         f"{v_x.shape}")
    if not np.all(v_x > 0):
        raise ValueError("the lateral model needs v_x > 0 in every sample")
    if not np.any(delta != 0):
        raise ValueError("delta is zero everywhere: C_y is not identifiable")
    xj, dj, vj = jnp.asarray(x), jnp.asarray(delta), jnp.asarray(v_x)

    @jax.jit
    def simulate(log_c):
        def one(x0, d, v):
            def f(xk, dv):
                Ad, Bd = discretize_lateral(dv[1], jnp.exp(log_c), m, I_z, L, dt)
                xn = Ad @ xk + Bd[:, 0] * dv[0]
                return xn, xn
            return jax.lax.scan(f, x0, jnp.stack([d, v], -1))[1]
        return jax.vmap(one)(xj[:, 0], dj, vj)

    def cost(log_c):
        return float(jnp.sum((simulate(jnp.asarray(log_c, xj.dtype)) - xj[:, 1:]) ** 2))

    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    for _ in range(iterations):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    log_c = 0.5 * (lo + hi)
    err = np.asarray(simulate(jnp.asarray(log_c, xj.dtype))) - x[:, 1:]
    sse, sst = float(np.sum(err ** 2)), float(np.sum((x[:, 1:] - x[:, 1:].mean((0, 1))) ** 2))
    return CorneringFit(C_y=float(np.exp(log_c)), v_x=float(v_x.mean()), rmse=float(np.sqrt(sse / err.size)),
                        r2=1.0 - sse / sst if sst > 0 else float("nan"), n_samples=int(delta.size))
