"""The tracked law through the generic control-law interface equals the pre-interface control step."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax.basis import constant_phi
from magic_jax.control import control, init_controller, make_controller
from magic_jax.networks import init_mlp_basis
from tests import legacy_control
from tests.helpers import obs_of, ref_of

A = jnp.array([[-2.0, 0.0], [0.0, -3.3]])
B = jnp.array([[2.0, 0.0], [0.0, 3.3]])
GAINS = dict(k_d=[0.05, 0.1], gamma0=0.01, R=0.1, Q=1.0, lam=0.01)


def _both(basis, theta0, **kw):
    new = make_controller(A, B, 0.05, basis, theta0=theta0, **GAINS, **kw)
    old = legacy_control.make_controller(A, B, 0.05, basis, theta0=theta0, **GAINS, **kw)
    return new, old


def _basis(kind):
    if kind == "constant":
        return constant_phi(), None
    basis = init_mlp_basis(jax.random.key(3), n=2, m=2, n_theta=4, x_dim=2, feature_dim=3, hidden=(16, 16))
    return basis, jnp.array([1.0, -0.5, 0.3, 0.8])


@pytest.mark.parametrize("law", ["full", "diagonal"])
@pytest.mark.parametrize("sign", [-1, 1])
@pytest.mark.parametrize("disc", ["exact", "euler"])
@pytest.mark.parametrize("kind", ["constant", "mlp"])
def test_tracked_law_equals_the_pre_interface_step(law, sign, disc, kind):
    """20 steps on random observations and references (clipping and the low-pass filter on)."""
    basis, theta0 = _basis(kind)
    new, old = _both(basis, theta0, law=law, gamma_sign=sign, discretisation=disc, u_min=-1.5, u_max=1.5,
                     lpf_alpha=0.6, gamma_max=50.0)
    s_new, s_old = init_controller(new), legacy_control.init_controller(old)
    step_new, step_old = jax.jit(control), jax.jit(legacy_control.control)
    rng = np.random.default_rng(0)
    for _ in range(20):
        v, v_ref, v_ref_dot = (jnp.asarray(rng.normal(size=2), jnp.float32) for _ in range(3))
        E = jnp.asarray(rng.normal(size=3), jnp.float32)
        u_n, s_new, i_n = step_new(new, s_new, obs_of(v, E), ref_of(v_ref, v_ref_dot))
        u_o, s_old, i_o = step_old(old, s_old, v, E, v_ref, v_ref_dot)
        np.testing.assert_allclose(u_n, u_o, rtol=1e-6, atol=1e-6)
        for name in ("s", "y", "theta", "Gamma", "phi_theta"):
            np.testing.assert_allclose(getattr(i_n, name), getattr(i_o, name), rtol=1e-5, atol=1e-6, err_msg=name)
        assert bool(i_n.singular) == bool(i_o.singular) and bool(i_n.saturated) == bool(i_o.saturated)
    np.testing.assert_allclose(s_new.adaptation.theta, s_old.adaptation.theta, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s_new.adaptation.Gamma, s_old.adaptation.Gamma, rtol=1e-5, atol=1e-6)
