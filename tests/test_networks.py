"""MLP basis: shapes, pytree behaviour, normalisation, exact spectral normalisation (`line:specnorm`)."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from magic_jax import networks
from magic_jax.basis import ConstantBasis, regressor


def small_basis(key=0, n=3, m=2, n_theta=5, x_dim=3, feature_dim=7, hidden=(16, 16), **kw):
    return networks.init_mlp_basis(jax.random.key(key), n=n, m=m, n_theta=n_theta, x_dim=x_dim,
                                   feature_dim=feature_dim, hidden=hidden, **kw)


def test_paper_architecture_shapes():
    basis = networks.init_mlp_basis(jax.random.key(0), n=2, m=2, n_theta=4, x_dim=2, feature_dim=384)
    kernels = [basis.params[f"dense_{i}"]["kernel"].shape for i in range(3)]
    assert kernels == [(386, 200), (200, 200), (200, 16)]
    assert basis(jnp.zeros(2), jnp.zeros(384)).shape == (2, 2, 4)


def test_call_contract_matches_constant_basis_and_batches():
    """Same call contract as ConstantBasis (non-square n, m), and leading batch dims are kept."""
    basis = small_basis()
    x, E = jnp.ones(3), jnp.linspace(0, 1, 7)
    phi = basis(x, E)
    assert phi.shape == ConstantBasis(jnp.zeros((3, 2, 5)))(x, E).shape == (3, 2, 5)
    assert regressor(phi, jnp.ones(2)).shape == (3, 5)
    xb, Eb = jnp.stack([x, 2 * x]), jnp.stack([E, -E])
    batched = basis(xb, Eb)
    np.testing.assert_allclose(batched[1], basis(2 * x, -E), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(basis)(xb, Eb), batched, rtol=1e-5, atol=1e-6)


def test_basis_is_pytree_with_normalisation_leaves():
    basis = small_basis(x_mean=jnp.arange(3.0), x_std=2 * jnp.ones(3))
    leaves, treedef = jax.tree.flatten(basis)
    assert any(l.shape == (3,) and np.allclose(l, np.arange(3.0)) for l in leaves)
    rebuilt = jax.tree.unflatten(treedef, leaves)
    np.testing.assert_array_equal(rebuilt(jnp.ones(3), jnp.ones(7)), basis(jnp.ones(3), jnp.ones(7)))
    # the stats are applied: shifting x by the mean is the same as evaluating the unnormalised net at 0
    plain = basis.replace(x_mean=jnp.zeros(3), x_std=jnp.ones(3))
    np.testing.assert_allclose(basis(jnp.arange(3.0), jnp.zeros(7)), plain(jnp.zeros(3), jnp.zeros(7)), rtol=1e-6)
    np.testing.assert_allclose(basis(jnp.arange(3.0) + 2.0, jnp.zeros(7)), plain(jnp.ones(3), jnp.zeros(7)),
                               rtol=1e-5, atol=1e-6)
    # jit through the pytree
    assert jnp.allclose(jax.jit(lambda b: b(jnp.ones(3), jnp.ones(7)))(basis), basis(jnp.ones(3), jnp.ones(7)))


def test_normalisation_stats_masked():
    x = np.concatenate([np.random.default_rng(0).normal(3.0, 2.0, (500, 2)), 1e6 * np.ones((20, 2))])
    E = np.ones((520, 4))
    mask = np.arange(520) < 500
    x_mean, x_std, e_mean, e_std = networks.normalisation_stats(x, E, mask)
    np.testing.assert_allclose(x_mean, x[:500].mean(0), rtol=1e-5)
    np.testing.assert_allclose(x_std, x[:500].std(0), rtol=1e-4)
    np.testing.assert_array_equal(e_std, np.ones(4))  # constant features: std 1, never 0


@pytest.mark.parametrize("shape", [(386, 200), (200, 200), (200, 16), (5, 9)])
def test_spectral_norm_is_exact(shape):
    w = jax.random.normal(jax.random.key(1), shape) * 3.0
    np.testing.assert_allclose(networks.spectral_norm(w), np.linalg.norm(np.asarray(w, np.float64), 2), rtol=1e-5)


def test_spectral_project_bounds_and_leaves_small_kernels():
    params = {"a": {"kernel": 5.0 * jnp.eye(4)[:, :3], "bias": 10.0 * jnp.ones(3)},
              "b": {"kernel": 0.2 * jnp.eye(3), "bias": jnp.ones(3)}}
    out = networks.spectral_project(params, 1.5)
    assert abs(float(networks.spectral_norm(out["a"]["kernel"])) - 1.5) < 1e-5
    np.testing.assert_array_equal(out["b"]["kernel"], params["b"]["kernel"])  # inside the bound: untouched
    np.testing.assert_array_equal(out["a"]["bias"], params["a"]["bias"])      # biases unconstrained


def test_init_respects_bound_and_validates():
    basis = small_basis(spectral_bound=0.5, hidden=(64, 64))
    for sigma in networks.spectral_norms(basis.params).values():
        assert float(sigma) <= 0.5 + 1e-5
    with pytest.raises(ValueError, match="activation"):
        small_basis(activation="gelu")
    with pytest.raises(ValueError, match="x_std"):
        small_basis(x_std=jnp.zeros(3))
    with pytest.raises(ValueError, match="e_mean"):
        small_basis(e_mean=jnp.zeros(5))


def test_lipschitz_bound_holds_on_normalised_input():
    """With every ||W_i|| <= 1 and 1-Lipschitz activations, ||Phi(z1) - Phi(z2)|| <= ||z1 - z2||."""
    basis = small_basis(hidden=(32, 32), activation="tanh")
    big = jax.tree.map(lambda a: 5.0 * a, basis.params)
    basis = basis.replace(params=networks.spectral_project(big, 1.0))
    z = jax.random.normal(jax.random.key(3), (200, 10))
    dz = 1e-1 * jax.random.normal(jax.random.key(4), (200, 10))
    f = lambda zz: basis(zz[:, :3], zz[:, 3:]).reshape(200, -1)
    ratio = jnp.linalg.norm(f(z + dz) - f(z), axis=1) / jnp.linalg.norm(dz, axis=1)
    assert float(ratio.max()) <= 1.0 + 1e-4
    assert float(ratio.max()) > 0.05  # the bound is not met trivially by a dead network


def test_architecture_round_trip():
    basis = small_basis(activation="elu")
    arch = networks.architecture(basis)
    rebuilt = networks.basis_from_architecture(arch)
    assert jax.tree.map(jnp.shape, rebuilt) == jax.tree.map(jnp.shape, basis)
    assert rebuilt.activation == "elu" and rebuilt.shape == (3, 2, 5)


def test_the_first_layer_table_basis_is_the_mlp_on_means_of_two_cells():
    """`first_layer_table`: with T per cell as the features, Phi at the mean of two cells' T is the MLP's Phi at the
    mean of their features (the first layer is affine), to float32 rounding, for ReLU and tanh; bad inputs are
    ValueErrors."""
    from magic_jax.networks import FirstLayerTableBasis, first_layer_table

    fmap = jax.random.normal(jax.random.key(1), (6, 7, 5)) * 3.0 + 1.0
    x = jax.random.normal(jax.random.key(2), (10, 2))
    cells = jax.random.randint(jax.random.key(3), (10, 2, 2), 0, 6)
    for activation in ("relu", "tanh"):
        b = networks.init_mlp_basis(jax.random.key(0), n=2, m=2, n_theta=4, x_dim=2, feature_dim=5, hidden=(16, 8),
                                    activation=activation, x_std=jnp.array([0.5, 0.3]), e_mean=jnp.full(5, 1.0),
                                    e_std=jnp.full(5, 3.0))
        tb, table = first_layer_table(b, fmap)
        assert isinstance(tb, FirstLayerTableBasis) and table.shape == (6, 7, 16) and tb.feature_dim == 16
        mean = lambda m: 0.5 * (m[cells[:, 0, 0], cells[:, 0, 1]] + m[cells[:, 1, 0], cells[:, 1, 1]])  # noqa: E731
        want, got = b(x, mean(fmap)), tb(x, mean(table))
        assert got.shape == want.shape == (10, 2, 2, 4)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6 * float(np.abs(want).max()))
    with pytest.raises(ValueError, match="feature_dim"):
        first_layer_table(b, fmap[..., :4])
    with pytest.raises(ValueError, match="MLPBasis"):
        first_layer_table(tb, fmap)
