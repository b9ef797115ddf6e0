"""System identification of `eq:dynamicsAB`'s first-order channels on synthetic data from known parameters."""
import jax.numpy as jnp
import numpy as np
import pytest

from magic_jax.sysid import (fit_first_order_gn, fit_first_order_ls, fit_vehicle, simulate_first_order)
from magic_jax.vehicle import nominal_matrices

DT = 0.05


def steps(amplitudes, n=80, n_zero=4):
    u = np.zeros((len(amplitudes), n))
    u[:, n_zero:] = np.asarray(amplitudes)[:, None]
    return u


def test_simulate_matches_continuous_step_response():
    gain, tau = 0.8, 0.3
    u = np.ones(60)
    v = np.asarray(simulate_first_order(gain, tau, u, DT))
    t = np.arange(61) * DT
    np.testing.assert_allclose(v, gain * (1 - np.exp(-t / tau)), atol=1e-6)


def test_batched_simulation_equals_rows():
    u = steps([0.5, -1.0, 2.0])
    vb = np.asarray(simulate_first_order(0.7, 0.4, u, DT, jnp.array([0.0, 0.1, -0.2])))
    for i, v0 in enumerate([0.0, 0.1, -0.2]):
        np.testing.assert_allclose(vb[i], simulate_first_order(0.7, 0.4, u[i], DT, v0), atol=1e-6)


def test_least_squares_recovers_noise_free_parameters():
    u = steps([0.25, 0.5, 1.0])
    v = np.asarray(simulate_first_order(0.85, 0.42, u, DT))
    fit = fit_first_order_ls(v, u, DT)
    assert fit.gain == pytest.approx(0.85, rel=1e-4)
    assert fit.tau == pytest.approx(0.42, rel=1e-4)
    assert fit.r2 > 0.9999 and fit.rmse < 1e-4


def test_gauss_newton_beats_least_squares_under_measurement_noise():
    rng = np.random.default_rng(0)
    u = steps([0.3, 0.6, 0.9, 1.2], n=100)
    clean = np.asarray(simulate_first_order(0.6, 0.5, u, DT))
    v = clean + 0.02 * rng.standard_normal(clean.shape)
    ls, gn = fit_first_order_ls(v, u, DT), fit_first_order_gn(v, u, DT)
    assert gn.gain == pytest.approx(0.6, rel=0.02)
    assert gn.tau == pytest.approx(0.5, rel=0.08)
    # equation-error LS is biased by noise in the regressor v[t]; output-error GN is not
    assert abs(gn.tau - 0.5) < abs(ls.tau - 0.5)
    assert gn.rmse <= ls.rmse + 1e-9


def test_fit_vehicle_gives_nominal_matrices():
    uf, uy = steps([0.5, 1.0]), steps([1.0, 2.0])
    fit = fit_vehicle(simulate_first_order(0.95, 0.3, uf, DT), uf, simulate_first_order(0.5, 0.2, uy, DT), uy,
                      DT, method="ls")
    A, B = nominal_matrices(fit.vehicle_params())
    np.testing.assert_allclose(np.diag(np.asarray(A)), [-1 / 0.3, -1 / 0.2], rtol=1e-3)
    np.testing.assert_allclose(np.diag(np.asarray(B)), [0.95 / 0.3, 0.5 / 0.2], rtol=1e-3)


@pytest.mark.parametrize("v,u,msg", [
    (np.zeros((2, 11)), np.ones((3, 10)), "shape"),
    (np.zeros(11), np.zeros(10), "not identifiable"),
    (np.full(11, np.nan), np.ones(10), "finite"),
    (np.exp(0.2 * np.arange(11)), np.ones(10), "stable"),
])
def test_bad_input_raises(v, u, msg):
    with pytest.raises(ValueError, match=msg):
        fit_first_order_ls(v, u, DT)


def test_bad_method_and_dt():
    u = steps([1.0])
    v = np.asarray(simulate_first_order(1.0, 0.3, u, DT))
    with pytest.raises(ValueError, match="method"):
        fit_vehicle(v, u, v, u, DT, method="magic")
    with pytest.raises(ValueError, match="dt"):
        fit_first_order_ls(v, u, 0.0)


def test_cornering_stiffness_is_recovered_from_a_synthetic_lateral_log():
    """Logs of `eq:simplified_dynamics_traxxas` (exact ZOH) at two speeds with held random steering and small
    measurement noise: the output-error fit returns the C_y that made them."""
    from magic_jax.sysid import discretize_lateral, fit_cornering_stiffness

    m, I_z, L, dt, C_true = 15.32, 0.643, 0.531, 0.05, 300.0
    rng = np.random.default_rng(0)
    xs, ds, vs = [], [], []
    for v in (1.2, 2.5):
        Ad, Bd = (np.asarray(a, np.float64) for a in discretize_lateral(v, C_true, m, I_z, L, dt))
        d = np.repeat(rng.uniform(-0.05, 0.05, 20), 6)
        x = [np.zeros(2)]
        for dk in d:
            x.append(Ad @ x[-1] + Bd[:, 0] * dk)
        xs.append(np.array(x) + 1e-4 * rng.standard_normal((len(x), 2)))
        ds.append(d)
        vs.append(np.full(d.shape, v))
    fit = fit_cornering_stiffness(np.stack(xs), np.stack(ds), np.stack(vs), dt, m, I_z, L)
    assert fit.C_y == pytest.approx(C_true, rel=0.03)
    assert fit.r2 > 0.99
    with pytest.raises(ValueError, match="delta is zero"):
        fit_cornering_stiffness(np.stack(xs), np.zeros_like(np.stack(ds)), np.stack(vs), dt, m, I_z, L)
    with pytest.raises(ValueError, match="need x"):
        fit_cornering_stiffness(np.stack(xs)[:, :-1], np.stack(ds), np.stack(vs), dt, m, I_z, L)
