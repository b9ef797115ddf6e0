"""The paper's gain tables, one place, and the controllers every experiment builds from them.

Keys are the same in every table: ``k_d`` = (k_dx, k_domega) of K in `eq:main_controller`, ``k_p`` = (k_px, k_py)
and ``k_psi`` of the position reference (`eq:v_I_error`, `eq:kinematic_angle`), and the adaptation gains
``gamma0`` (Gamma_0 diag), ``Q``, ``R`` (diag) and ``lam`` (lambda).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# tab:control_coeffs_sim (the same for constant Phi and DNN Phi)
SIM = {"k_d": (0.05, 0.1), "gamma0": 0.01, "R": 0.1, "Q": 1.0, "lam": 0.01}
# tab:control_coeffs_slopes (both controllers; also used for the track degradation, which gives none of its own)
SLOPES = {"k_p": (0.8, 0.8), "k_d": (0.5, 1.6), "k_psi": 2.3, "gamma0": 0.2, "Q": 0.1, "R": 5.0, "lam": 0.01}
# tab:control_coeffs_ackermann (lateral control of the car; PD has no adaptation gains)
ACKERMANN = {"k_p": 1.0, "k_d": 1.0, "gamma0": 1.5, "Q": 1.0, "R": 0.01, "lam": 0.05}

TABLES = {"sim": SIM, "slopes": SLOPES, "ackermann": ACKERMANN}

ADAPTATION_GAINS = ("gamma0", "Q", "R", "lam")
# The control-matrix projection's size (docs/choices.md, "never worse than constant Phi"): at every step
# ||B_n^-1 Phi theta||_F <= 0.95, so B_hat keeps sigma_min >= 5 % of B_n's.
PROJECTION_RHO = 0.95
# Controllers that need the training statistics of the basis (`experiments.harness.basis_statistics`).
NEVER_WORSE = ("dnn_phi_aug", "dnn_phi_aug_proj", "dnn_phi_white", "dnn_phi_white_proj")


def table(name: str):
    """One gain table as a typed `experiments.config.Gains` (frozen; ``.replace(R=...)`` for a changed copy)."""
    from experiments.config import Gains

    if name not in TABLES:
        raise ValueError(f"unknown gain table {name!r}; expected one of {sorted(TABLES)}")
    return Gains(**TABLES[name])


# Every controller `tracked_controllers` builds (the car's experiments name a subset); checked by the sweep.
CONTROLLER_NAMES = ("pd", "constant_phi", "constant_phi_no_adapt", "constant_phi_diag", "constant_phi_full", "dnn_phi",
                    "dnn_phi_no_adapt", "dnn_phi_fixed_converged", "oracle_phi_no_adapt", "oracle_phi_full",
                    "oracle_phi", "oracle_phi_theta0_zero", "constant_phi_proj", *NEVER_WORSE)


def tracked_controllers(gains, A, B, dt, adaptation: dict, which, basis=None, info=None, u_min=-jnp.inf,
                        u_max=jnp.inf, oracle_basis=None, stats=None, rho: float = PROJECTION_RHO) -> dict:
    """The tracked vehicle's controllers by name, all with ``gains`` (a table above) and law `eq:main_controller`.

    Names: ``pd`` (constant Phi, theta = 0, no adaptation), ``constant_phi`` (`eq:constant_phi`, theta_0 = 0),
    ``constant_phi_no_adapt``, and with a trained ``basis`` and its training ``info``: ``dnn_phi`` (theta_0 =
    the training set's converged theta, damped towards it), ``dnn_phi_no_adapt`` (theta held at theta_r,
    `fig:toy_model_sim_adapt_coeffs`), ``dnn_phi_fixed_converged`` (theta held at the converged theta; not in
    the paper); with an ``oracle_basis`` (true control-matrix error per terrain, theta = 1 exact):
    ``oracle_phi_no_adapt``, ``oracle_phi_full``, ``oracle_phi`` (the configured law, theta_0 exact) and
    ``oracle_phi_theta0_zero`` (theta_0 = 0: the structure is known, the values are adapted). Not in the paper
    (docs/choices.md): ``constant_phi_proj`` (constant Phi with the control-matrix projection of
    `magic_jax.control.project_control_matrix`, rho = ``rho``), and with the basis's training ``stats``
    (`experiments.harness.BasisStatistics`): ``dnn_phi_aug`` (the augmented basis [Phi_dnn, Phi_const], theta_0 =
    [theta_converged, 0]), ``dnn_phi_white`` (the whitened DNN basis, theta_0 the converged theta in whitened
    coordinates) and their ``_proj`` forms (with the control-matrix projection). ``adaptation`` holds ``law``,
    ``gamma_sign`` and
    ``discretisation``; the suffixes ``_diag``/``_full`` fix the law. ``gains`` and ``adaptation`` are typed
    configs (`experiments.config.Gains`, `AdaptationChoice`) or mappings with the same keys.
    """
    from magic_jax.basis import AugmentedBasis, WhitenedBasis, constant_phi, whitening_transform
    from magic_jax.control import make_controller

    common = dict(A=A, B=B, dt=dt, k_d=list(gains["k_d"]), **{k: gains[k] for k in ADAPTATION_GAINS},
                  gamma_sign=adaptation["gamma_sign"], discretisation=adaptation["discretisation"],
                  u_min=u_min, u_max=u_max)
    law = adaptation.get("law", "full")

    # Where the whitened controllers run too, the DNN ones take the basis as WhitenedBasis(basis, I): the same Phi
    # (Phi I = Phi exactly, each entry one product with 1 plus products with 0), so DNN Phi and its whitened form
    # are one compiled loop.
    shares_white = any(w.startswith("dnn_phi_white") for w in which)

    def dnn(theta0, adapt):
        if basis is None:
            raise ValueError("DNN controllers need a trained basis")
        b = WhitenedBasis(basis, jnp.asarray(np.eye(basis.shape[-1]), jnp.float32)) if shares_white else basis
        return make_controller(basis=b, theta0=jnp.asarray(theta0, jnp.float32), adapt=adapt, law=law, **common)

    def never_worse(kind, project):
        if basis is None or stats is None:
            raise ValueError(f"{kind} controllers need a trained basis and its training statistics")
        theta_c = jnp.asarray(info["theta_converged"], jnp.float32)
        if kind == "aug":
            b = AugmentedBasis(basis, constant_phi(*B.shape))
            theta0 = jnp.concatenate([theta_c, jnp.zeros(B.size)])
        else:
            # each whitened direction carries the mean information of one constant-Phi direction
            T = whitening_transform(stats.F_dnn, scale=float(jnp.sqrt(jnp.trace(stats.F_const) / B.size)))
            b = WhitenedBasis(basis, T)
            theta0 = b.to_whitened(theta_c)
        return make_controller(basis=b, theta0=theta0, law=law, projection_rho=rho if project else jnp.inf, **common)

    builders = {
        "pd": lambda: make_controller(basis=constant_phi(), adapt=False, law=law, **common),
        "constant_phi": lambda: make_controller(basis=constant_phi(), law=law, **common),
        "constant_phi_no_adapt": lambda: make_controller(basis=constant_phi(), adapt=False, law=law, **common),
        "constant_phi_diag": lambda: make_controller(basis=constant_phi(), law="diagonal", **common),
        "constant_phi_full": lambda: make_controller(basis=constant_phi(), law="full", **common),
        "dnn_phi": lambda: dnn(info["theta_converged"], True),
        "dnn_phi_no_adapt": lambda: dnn(info["theta_r"], False),
        "dnn_phi_fixed_converged": lambda: dnn(info["theta_converged"], False),
        "oracle_phi_no_adapt": lambda: make_controller(basis=oracle_basis, theta0=jnp.ones(oracle_basis.shape[-1]),
                                                       adapt=False, law=law, **common),
        "oracle_phi_full": lambda: make_controller(basis=oracle_basis, theta0=jnp.ones(oracle_basis.shape[-1]),
                                                   law="full", **common),
        "oracle_phi": lambda: make_controller(basis=oracle_basis, theta0=jnp.ones(oracle_basis.shape[-1]), law=law,
                                              **common),
        "oracle_phi_theta0_zero": lambda: make_controller(basis=oracle_basis, law=law, **common),
        "constant_phi_proj": lambda: make_controller(basis=constant_phi(), law=law, projection_rho=rho, **common),
        "dnn_phi_aug": lambda: never_worse("aug", False),
        "dnn_phi_aug_proj": lambda: never_worse("aug", True),
        "dnn_phi_white": lambda: never_worse("white", False),
        "dnn_phi_white_proj": lambda: never_worse("white", True),
    }
    assert set(builders) == set(CONTROLLER_NAMES)
    if any(w.endswith("_proj") for w in which) and not 0.0 < float(rho) < 1.0:
        raise ValueError(f"projection_rho must be in (0, 1) for the projected controllers, got {rho}")
    unknown = [w for w in which if w not in builders]
    if unknown:
        raise ValueError(f"unknown controllers {unknown}; expected some of {sorted(builders)}")
    return {name: builders[name]() for name in which}
