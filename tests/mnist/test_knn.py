"""The distance-weighted kNN user, by hand and on real MNIST images."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.domains.mnist.data import load_mnist, make_splits
from rqst.domains.mnist.user import knn_label, knn_predict_proba


def test_hand_computed_example():
    refs = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [5.0, 5.0]])
    labels = jnp.array([0, 1, 1, 2])
    query = jnp.array([[0.0, 1.0]])
    # k=3 picks refs 0, 1, 2 at distances 1, √2, 1 (ref 3 is far).
    w0, w1, w2 = 1.0, 1.0 / np.sqrt(2.0), 1.0
    expected = np.array([[w0, w1 + w2, 0.0]]) / (w0 + w1 + w2)
    got = knn_predict_proba(refs, labels, query, k=3, n_classes=3, eps=0.0)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    assert knn_label(refs, labels, query, k=3, n_classes=3).tolist() == [1]
    # k=1: the nearest is ref 0 (tie with ref 2 at distance 1 broken by lower index).
    np.testing.assert_allclose(
        knn_predict_proba(refs, labels, query, k=1, n_classes=3), [[1.0, 0.0, 0.0]]
    )


def test_query_on_a_reference_takes_its_label():
    refs = jnp.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1]])
    labels = jnp.array([7, 3, 3, 3])
    proba = knn_predict_proba(refs, labels, refs[:1], k=4)
    assert proba.shape == (1, 10)
    assert float(proba[0, 7]) > 0.999
    np.testing.assert_allclose(jnp.sum(proba, axis=1), 1.0, rtol=1e-6)


def test_jittable_and_batched():
    key_r, key_q, key_l = jax.random.split(jax.random.key(0), 3)
    refs = jax.random.normal(key_r, (50, 8))
    queries = jax.random.normal(key_q, (7, 8))
    labels = jax.random.randint(key_l, (50,), 0, 10)
    fn = jax.jit(lambda r, y, q: knn_predict_proba(r, y, q, k=4))
    proba = fn(refs, labels, queries)
    single = jnp.concatenate([fn(refs, labels, queries[i : i + 1]) for i in range(7)])
    np.testing.assert_allclose(proba, single, rtol=1e-6)
    np.testing.assert_allclose(jnp.sum(proba, axis=1), 1.0, rtol=1e-6)
    assert int(jnp.max(jnp.sum(proba > 0, axis=1))) <= 4


def test_k_larger_than_references():
    with pytest.raises(ValueError, match=r"k must be in 1\.\.2"):
        knn_predict_proba(jnp.zeros((2, 3)), jnp.zeros(2, jnp.int32), jnp.zeros((1, 3)), k=4)


def test_raw_pixel_accuracy_on_held_out_mnist():
    images, labels = load_mnist(None)
    splits = make_splits(images, labels, seed=0)
    predicted = knn_label(
        jnp.asarray(images[splits.pool_idx]),
        jnp.asarray(labels[splits.pool_idx]),
        jnp.asarray(images[splits.eval_idx]),
        k=4,
    )
    accuracy = float(np.mean(np.asarray(predicted) == labels[splits.eval_idx]))
    assert accuracy > 0.85, accuracy
