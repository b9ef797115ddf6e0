"""Host-side validation of user-facing inputs, run before anything is traced.

Each check raises ``ValueError`` naming the offending field, instead of a traceback from inside jit.
"""
from __future__ import annotations

import numpy as np


def array(name, x, allow_inf=False):
    """x as a float64 array, or ``ValueError`` naming ``name`` if it is not numeric or holds NaN (or inf)."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be numeric, got {x!r}") from e
    if np.isnan(a).any():
        raise ValueError(f"{name} contains NaN: {a}")
    if not allow_inf and np.isinf(a).any():
        raise ValueError(f"{name} contains inf: {a}")
    return a


def check_scalar(name, x, allow_inf=False):
    a = array(name, x, allow_inf)
    if a.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got shape {a.shape}")
    return a


def check_positive(name, x, allow_inf=False):
    a = array(name, x, allow_inf)
    if (a <= 0).any():
        raise ValueError(f"{name} must be > 0, got {a}")
    return a


def check_nonnegative(name, x):
    a = array(name, x)
    if not np.isfinite(a).all() or (a < 0).any():
        raise ValueError(f"{name} must be finite and >= 0, got {a}")
    return a


def check_spd(name, x, size=None):
    a = array(name, x)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {a.shape}")
    if size is not None and a.shape[0] != size:
        raise ValueError(f"{name} must be {size}x{size}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    if not (np.abs(a - a.T) <= 1e-9 + 1e-6 * np.abs(a.T)).all():  # = np.allclose(a, a.T, 1e-6, 1e-9), 5x cheaper
        raise ValueError(f"{name} must be symmetric, got\n{a}")
    if np.linalg.eigvalsh(a).min() <= 0:
        raise ValueError(f"{name} must be positive definite; smallest eigenvalue {np.linalg.eigvalsh(a).min():.3g}")
    return a


def check_shape(name, x, shape):
    a = array(name, x)
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {a.shape}")
    return a


def validate_controller(params) -> None:
    """Check a ControllerParams: the law's own gains (``law.validate()``), dt > 0, input limits, filter, theta0
    and basis shapes against the law's nominal model, Gamma0/Q/R SPD, no NaN."""
    from magic_jax.adaptation import DISCRETISATIONS, LAWS

    law = params.law
    if not all(hasattr(law, a) for a in ("nominal", "control", "nominal_shapes")):
        raise ValueError(f"law must be a VehicleLaw (magic_jax.interfaces), got {type(law).__name__}")
    law.validate()
    (n, n2), (n3, m) = law.nominal_shapes()
    if n != n2 or n3 != n:
        raise ValueError(f"the law's nominal model must have A (n, n) and B (n, m), got A {(n, n2)} and B {(n3, m)}")
    check_positive("dt", check_scalar("dt", params.dt))
    alpha = check_scalar("lpf_alpha", params.lpf_alpha)
    if not (0 < alpha <= 1):
        raise ValueError(f"lpf_alpha must be in (0, 1], got {alpha}")
    lo = array("u_min", params.u_min, allow_inf=True)
    hi = array("u_max", params.u_max, allow_inf=True)
    for name, a in (("u_min", lo), ("u_max", hi)):
        if a.shape not in ((), (m,)):
            raise ValueError(f"{name} must be a scalar or have shape ({m},), got {a.shape}")
    if (np.broadcast_to(lo, (m,)) >= np.broadcast_to(hi, (m,))).any():
        raise ValueError(f"u_min must be < u_max, got {lo} and {hi}")
    theta0 = array("theta0", params.theta0)
    if theta0.ndim != 1:
        raise ValueError(f"theta0 must be a vector, got shape {theta0.shape}")
    k = theta0.shape[0]
    check_shape("theta_prior", params.theta_prior, (k,))
    shape = tuple(getattr(params.basis, "shape", ()) or ())
    if shape and shape != (n, m, k):
        raise ValueError(f"basis shape {shape} does not match (n, m, n_theta) = {(n, m, k)} from the law's nominal "
                         f"model and theta0")
    g = params.adaptation
    gamma0 = check_spd("adaptation.gamma0", g.gamma0, k)
    check_spd("adaptation.Q", g.Q, k)
    check_spd("adaptation.R", g.R, n)
    check_nonnegative("adaptation.lam", check_scalar("adaptation.lam", g.lam))
    check_positive("adaptation.gamma_max", check_scalar("adaptation.gamma_max", g.gamma_max, allow_inf=True),
                   allow_inf=True)
    rho = check_scalar("adaptation.projection_rho", g.projection_rho, allow_inf=True)
    project = bool(np.isfinite(rho))
    if project and not 0 < rho < 1:
        raise ValueError(f"adaptation.projection_rho must be in (0, 1) when the projection is on, got {rho}")
    if project and n != m:
        raise ValueError(f"the control-matrix projection needs a square B_n; the law's B_n is {(n, m)}")
    c = params.config
    enabled = np.asarray(c.enabled)
    if enabled.shape != () or enabled.dtype != bool:
        raise ValueError(f"config.enabled must be a boolean (True: adapt), got {c.enabled!r}")
    if c.law not in LAWS:
        raise ValueError(f"config.law must be one of {LAWS}, got {c.law!r}")
    if c.discretisation not in DISCRETISATIONS:
        raise ValueError(f"config.discretisation must be one of {DISCRETISATIONS}, got {c.discretisation!r}")
    if c.gamma_sign not in (-1, 1):
        raise ValueError(f"config.gamma_sign must be -1 or +1, got {c.gamma_sign!r}")
    if c.law == "diagonal":
        for name, mat in (("adaptation.gamma0", gamma0), ("adaptation.Q", np.asarray(g.Q, np.float64))):
            if not np.allclose(mat, np.diag(np.diag(mat))):
                raise ValueError(f"{name} must be diagonal for the diagonal law (eq:adapt_law)")


def validate_terrain(terrain) -> None:
    """Check a TerrainMap: eta > 0 (eta <= 0 would flip or remove B), finite features, ids within eta."""
    eta = check_positive("terrain.eta", terrain.eta)
    ids = np.asarray(terrain.terrain_ids)
    if ids.size and (ids.min() < 0 or ids.max() >= eta.shape[0]):
        raise ValueError(f"terrain.terrain_ids must be in [0, {eta.shape[0] - 1}], got [{ids.min()}, {ids.max()}]")
    array("terrain.features", terrain.features)
    check_positive("terrain.cell_size", check_scalar("terrain.cell_size", terrain.cell_size))


def validate_reference(reference) -> None:
    """Check a reference's gains (PositionReference) or arrays (VelocityReference)."""
    gains = getattr(reference, "gains", None)
    if gains is not None:
        check_positive("reference.gains.k_p", gains.k_p)
        check_positive("reference.gains.k_psi", gains.k_psi)
        check_nonnegative("reference.gains.v_eps", gains.v_eps)
    if getattr(reference, "delay", None) is not None:
        check_nonnegative("reference.delay", reference.delay)
    if getattr(reference, "time_scale", None) is not None:
        check_positive("reference.time_scale", reference.time_scale)
    for name in ("v", "v_dot"):
        if hasattr(reference, name):
            array(f"reference.{name}", getattr(reference, name))


def validate_vehicle(vehicle) -> None:
    """Check VehicleParams: time constants and gains > 0, finite x_icr."""
    for name in ("tau_v", "tau_omega", "k1", "k2"):
        check_positive(f"vehicle.{name}", getattr(vehicle, name))
    x = array("vehicle.x_icr", vehicle.x_icr)
    if not np.isfinite(x).all():
        raise ValueError(f"vehicle.x_icr must be finite, got {x}")


def load_error_reason(e: BaseException) -> str:
    """Why ``np.load(..., allow_pickle=False)`` refused a file, in one line: pickled content is named as such
    (it is never loaded, whatever the file claims to be), anything else is the error's own text."""
    text = " ".join(str(e).split())
    if "pickle" in text.lower() or "object arrays" in text.lower():
        return "it holds pickled (object) data, which is never unpickled: only plain numeric arrays are read"
    return text or type(e).__name__
