"""The simulated user's input (latents with context) and its class-balanced fit."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rqst.domains.carracing.user import UserConfig, confusion, fit_user, transition_features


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
    config = UserConfig(width=32, depth=1, n_steps=600, batch_size=128, lr=3e-3)
    model, losses = fit_user(x, y, 3, config)
    xt = rng.normal(size=(3000, 4)).astype(np.float32)
    yt = np.where(xt[:, 0] > 1.8, 2, np.where(xt[:, 1] > 0, 1, 0))
    matrix, recall = confusion(model, xt, yt, 3)
    assert matrix.sum() == 3000
    assert recall.min() > 0.85, recall
    assert losses[-50:].mean() < losses[:50].mean()
