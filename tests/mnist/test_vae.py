"""The MNIST VAE: KL and ELBO against independent numpy values, fitting, checkpoints, figure."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.domains.mnist.data import load_mnist, make_splits
from rqst.generative.checkpoint import CheckpointError
from rqst.generative.vae import (
    Vae,
    VaeConfig,
    bernoulli_log_likelihood,
    data_fingerprint,
    gaussian_kl,
)
from rqst.generative.vae_cache import fit_or_load_vae, load_vae, save_vae
from rqst.generative.vae_figures import vae_figure
from rqst.generative.vae_train import evaluate_vae, fit_vae

SMALL = VaeConfig(
    encoder_hidden=(128,), decoder_hidden=(128,), batch_size=64, n_steps=400, steps_per_chunk=200
)
TINY = VaeConfig(latent_dim=3, encoder_hidden=(5,), decoder_hidden=(4,), image_size=6)


def test_gaussian_kl_hand_value():
    mu = jnp.array([1.0, 0.0])
    logvar = jnp.array([0.0, np.log(2.0)])
    # ½[(1 + 1 − 1 − 0) + (2 + 0 − 1 − ln 2)] = 1 − ln(2)/2
    np.testing.assert_allclose(gaussian_kl(mu, logvar), 1.0 - np.log(2.0) / 2, rtol=1e-6)
    assert float(gaussian_kl(jnp.zeros(3), jnp.zeros(3))) == 0.0


def test_gaussian_kl_monte_carlo():
    rng = np.random.default_rng(0)
    mu, logvar = np.array([0.5, -1.0, 2.0]), np.array([-0.5, 0.3, 1.0])
    std = np.exp(0.5 * logvar)
    z = mu + std * rng.standard_normal((400_000, 3))
    log_q = -0.5 * (((z - mu) / std) ** 2 + np.log(2 * np.pi) + logvar)
    log_p = -0.5 * (z**2 + np.log(2 * np.pi))
    mc = np.mean(np.sum(log_q - log_p, axis=1))
    np.testing.assert_allclose(gaussian_kl(jnp.array(mu), jnp.array(logvar)), mc, rtol=0.01)


def test_bernoulli_log_likelihood_matches_bce():
    x = np.array([0.0, 1.0, 0.3, 0.9])
    logits = np.array([-2.0, 3.0, 0.5, -40.0])
    p = 1.0 / (1.0 + np.exp(-logits))
    expected = np.sum(x * np.log(p) + (1 - x) * np.log1p(-p))
    np.testing.assert_allclose(bernoulli_log_likelihood(jnp.array(x), jnp.array(logits)), expected)


def test_elbo_is_reconstruction_minus_closed_form_kl():
    vae = Vae(TINY, key=jax.random.key(1))
    x = jnp.array([0.0, 0.2, 1.0, 0.7, 0.0, 0.5])
    key = jax.random.key(2)
    mu, logvar = (np.asarray(a, np.float64) for a in vae.encode_dist(x))
    z = mu + np.exp(0.5 * logvar) * np.asarray(jax.random.normal(key, (3,)), np.float64)
    p = np.asarray(vae.decode(jnp.asarray(z, jnp.float32)), np.float64)
    xn = np.asarray(x, np.float64)
    log_lik = np.sum(xn * np.log(p) + (1 - xn) * np.log1p(-p))
    kl = 0.5 * np.sum(np.exp(logvar) + mu**2 - 1 - logvar)

    got_log_lik, got_kl = vae.elbo_terms(x, key=key)
    np.testing.assert_allclose(got_kl, kl, rtol=1e-5)
    np.testing.assert_allclose(got_log_lik, log_lik, rtol=1e-4)
    np.testing.assert_allclose(vae.elbo(x, key=key), log_lik - kl, rtol=1e-4)
    assert vae.encode(x).shape == (3,)
    np.testing.assert_array_equal(vae.encode(x), mu.astype(np.float32))


@pytest.fixture(scope="module")
def mnist():
    images, labels = load_mnist(None)
    splits = make_splits(images, labels, seed=0)
    return images[splits.pool_idx[::4]], images[splits.eval_idx[::4]]


@pytest.fixture(scope="module")
def fitted(mnist):
    train, _ = mnist
    return fit_vae(train, SMALL, key=jax.random.key(0))


def test_short_fit_lowers_loss(mnist, fitted):
    _, held_out = mnist
    vae, history = fitted
    assert history["loss"].shape == (SMALL.n_steps,)
    np.testing.assert_allclose(history["loss"], history["recon"] + history["kl"], rtol=1e-5)
    before = evaluate_vae(Vae(SMALL, key=jax.random.key(0)), held_out, key=jax.random.key(1))
    after = evaluate_vae(vae, held_out, key=jax.random.key(1))
    assert before["loss"] > 500.0
    assert after["loss"] < 0.45 * before["loss"], (before, after)
    assert np.mean(history["loss"][-50:]) < 0.45 * np.mean(history["loss"][:10])
    z = jax.vmap(vae.encode)(jnp.asarray(held_out[:4]))
    assert z.shape == (4, SMALL.latent_dim)
    decoded = jax.vmap(vae.decode)(z)
    assert decoded.shape == (4, 784) and bool(jnp.all((decoded > 0) & (decoded < 1)))


def test_fit_is_deterministic_and_independent_of_chunking(mnist, fitted):
    train, _ = mnist
    _, history = fitted
    config = dataclasses.replace(SMALL, n_steps=150, steps_per_chunk=150)
    rechunked = dataclasses.replace(config, steps_per_chunk=40)
    progress = []
    _, h1 = fit_vae(train, config, key=jax.random.key(0))
    _, h2 = fit_vae(
        train, rechunked, key=jax.random.key(0), progress=lambda s, m: progress.append(s)
    )
    np.testing.assert_allclose(h1["loss"], history["loss"][:150], rtol=1e-4)
    np.testing.assert_allclose(h1["loss"], h2["loss"], rtol=1e-4)
    assert progress == [40, 80, 120, 150]


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_save_load_round_trip_and_errors(tmp_path, fitted):
    vae, _ = fitted
    path = tmp_path / "ckpt" / "vae.eqx"
    save_vae(path, vae, SMALL, "abc123")
    assert _leaves_equal(load_vae(path, SMALL, "abc123"), vae)

    other = dataclasses.replace(SMALL, latent_dim=4)
    with pytest.raises(
        CheckpointError, match=r"different VaeConfig \(latent_dim: saved 8, requested 4\)"
    ):
        load_vae(path, other, "abc123")
    with pytest.raises(CheckpointError, match=r"other data .*saved 'abc123', requested 'xyz'"):
        load_vae(path, SMALL, "xyz")

    payload = path.read_bytes()
    path.write_bytes(payload[: len(payload) // 2])
    with pytest.raises(CheckpointError, match=r"weights file truncated.*Delete .*vae\.eqx"):
        load_vae(path, SMALL, "abc123")
    flipped = bytearray(payload)
    flipped[-1] ^= 0xFF
    path.write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match=r"weights file corrupt"):
        load_vae(path, SMALL, "abc123")
    (tmp_path / "ckpt" / "vae.eqx.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"vae\.eqx\.json: unreadable checkpoint metadata"):
        load_vae(path, SMALL, "abc123")
    (tmp_path / "ckpt" / "vae.eqx.json").unlink()
    with pytest.raises(CheckpointError, match=r"vae\.eqx\.json: checkpoint file missing"):
        load_vae(path, SMALL, "abc123")


def test_fit_or_load_caches(tmp_path, mnist):
    train, _ = mnist
    config = dataclasses.replace(SMALL, n_steps=20, steps_per_chunk=20)
    calls = []
    vae, path = fit_or_load_vae(tmp_path, train, config, progress=lambda s, m: calls.append(s))
    again, again_path = fit_or_load_vae(
        tmp_path, train, config, progress=lambda s, m: calls.append(s)
    )
    assert calls == [20] and again_path == path and path.parent.name.startswith("vae-")
    assert _leaves_equal(vae, again)
    _, other_key = fit_or_load_vae(tmp_path, train, config, key=jax.random.key(5))
    _, other_data = fit_or_load_vae(tmp_path, train[:-1], config)
    assert len({path, other_key, other_data}) == 3
    assert data_fingerprint(train) != data_fingerprint(train[:-1])
    path.write_bytes(path.read_bytes()[:10])
    with pytest.raises(CheckpointError, match=r"truncated"):
        fit_or_load_vae(tmp_path, train, config)


def test_vae_figure_writes_png(tmp_path, mnist, fitted, saved_figures):
    _, held_out = mnist
    vae, _ = fitted
    path = vae_figure(vae, held_out, key=jax.random.key(0), path=tmp_path / "fig" / "vae.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = saved_figures["vae.png"]
    assert [ax.get_title() for ax in fig.axes] == ["images", "reconstructions", "prior samples"]
    originals = fig.axes[0].get_images()[0].get_array()
    assert float(originals.std()) > 0.05  # digits, not a blank mosaic


def test_load_builds_the_right_structure(tmp_path):
    vae = Vae(TINY, key=jax.random.key(3))
    save_vae(tmp_path / "t.eqx", vae, TINY, "f")
    loaded = load_vae(tmp_path / "t.eqx", TINY, "f")
    assert eqx.tree_equal(jax.tree.structure(loaded), jax.tree.structure(vae))
    assert _leaves_equal(loaded, vae)
