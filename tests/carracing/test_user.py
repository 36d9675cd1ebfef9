"""The simulated user's input (latents with context), its class-balanced fit, and its
calibrated labels where the class is only partly visible."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rqst.domains.carracing.user import (
    UserConfig,
    UserModel,
    confusion,
    fit_user,
    report,
    transition_features,
)


def test_transition_features_show_the_reached_frame_and_the_ones_before():
    z = jnp.arange(5.0)[:, None] * jnp.ones((5, 2))  # latent t = (t, t)
    f = np.asarray(transition_features(z, context=3))
    assert f.shape == (4, 6)
    # step 0 (frame 0 → 1): frames 0, 0, 1 (the first repeated); step 3: frames 2, 3, 4
    np.testing.assert_array_equal(f[0], [0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(f[3], [2, 2, 3, 3, 4, 4])


def test_a_rare_class_is_learned_with_balanced_weights():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3000, 4)).astype(np.float32)
    y = np.where(x[:, 0] > 1.8, 2, np.where(x[:, 1] > 0, 1, 0))  # class 2 is ~4%
    config = UserConfig(width=32, depth=1, n_steps=600, batch_size=128, lr=3e-3, balanced=True)
    model, losses = fit_user(x, y, 3, config)
    xt = rng.normal(size=(3000, 4)).astype(np.float32)
    yt = np.where(xt[:, 0] > 1.8, 2, np.where(xt[:, 1] > 0, 1, 0))
    matrix, recall = confusion(model, xt, yt, 3)
    assert matrix.sum() == 3000
    assert recall.min() > 0.85, recall
    assert losses[-50:].mean() < losses[:50].mean()


def test_drawn_labels_keep_the_reward_where_the_class_is_a_coin_flip():
    """Class 2 ("good") on 30% of the x > 0 steps at random, as good fires on some steps
    of driving on new road and the frames cannot show which: the most probable class is
    never good, labels drawn from the calibrated probabilities are good 30% of the time."""
    rng = np.random.default_rng(0)

    def data(n):
        x = rng.normal(size=(n, 2)).astype(np.float32)
        y = np.where(x[:, 0] < -1.0, 0, np.where((x[:, 0] > 0) & (rng.random(n) < 0.3), 2, 1))
        return x, y

    x, y = data(4000)
    config = UserConfig(width=32, depth=1, n_steps=600, batch_size=128, lr=3e-3)
    model, _ = fit_user(x, y, 3, config)
    xt, yt = data(2000)
    r = report(model, xt, yt, [1000, 1000], ("unsafe", "neutral", "good"), np.array([-1, 0, 10]))
    assert r["frequency"]["most_probable"]["good"] < 0.02
    assert abs(r["frequency"]["sampled"]["good"] - r["frequency"]["true"]["good"]) < 0.03
    assert r["window"]["n"] == 40
    assert r["window"]["mae_sampled"] < 0.5 * r["window"]["mae_most_probable"], r["window"]
    assert r["accuracy"]["unsafe"] > 0.9


def test_label_sequence_draws_by_key_or_takes_the_most_probable_class():
    z = jax.random.normal(jax.random.key(0), (41, 3))
    drawn = UserModel(6, 3, UserConfig(context=2, width=8), key=jax.random.key(1))
    a = drawn.label_sequence(z, key=jax.random.key(2))
    assert a.shape == (40,)
    np.testing.assert_array_equal(a, drawn.label_sequence(z, key=jax.random.key(2)))
    assert not np.array_equal(a, drawn.label_sequence(z, key=jax.random.key(3)))
    most = UserModel(
        6, 3, UserConfig(context=2, width=8, labelling="argmax"), key=jax.random.key(1)
    )
    logits = most.logits(transition_features(z, 2))
    np.testing.assert_array_equal(most.label_sequence(z, key=jax.random.key(2)), logits.argmax(-1))
