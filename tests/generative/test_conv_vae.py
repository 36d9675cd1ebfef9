"""The convolutional VAE of frames: shapes, a tiny overfit, uint8 input, checkpoints."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import numpy as np
import pytest

from rqst.generative.checkpoint import CheckpointError
from rqst.generative.vae import ConvVaeConfig, Vae
from rqst.generative.vae_cache import load_vae, save_vae
from rqst.generative.vae_train import evaluate_vae, fit_vae

TINY = ConvVaeConfig(
    latent_dim=4,
    frame_size=16,
    image_size=16 * 16 * 3,
    channels=(4, 8),
    batch_size=8,
    n_steps=300,
    steps_per_chunk=150,
    lr=3e-3,
)


def _frames(n: int, size: int = 16) -> np.ndarray:
    """Frames of one coloured square on grey at a few positions (uint8, flattened)."""
    rng = np.random.default_rng(0)
    out = np.full((n, size, size, 3), 100, np.uint8)
    for i in range(n):
        r, c = rng.integers(0, size - 6, 2)
        out[i, r : r + 6, c : c + 6] = (255, 30, 30) if i % 2 else (30, 200, 30)
    return out.reshape(n, -1)


def test_shapes_of_both_decoders():
    x = jax.ShapeDtypeStruct((16 * 16 * 3,), np.float32)
    vae = eqx.filter_eval_shape(Vae, TINY, key=jax.random.key(0))
    z = eqx.filter_eval_shape(lambda m, x: m.encode(x), vae, x)
    assert z.shape == (4,)
    assert eqx.filter_eval_shape(lambda m, z: m.decode(z), vae, z).shape == (16 * 16 * 3,)
    wm = eqx.filter_eval_shape(Vae, ConvVaeConfig(decoder="transpose"), key=jax.random.key(0))
    frame = jax.ShapeDtypeStruct((64 * 64 * 3,), np.float32)
    z = eqx.filter_eval_shape(lambda m, x: m.encode(x), wm, frame)
    assert z.shape == (32,)
    assert eqx.filter_eval_shape(lambda m, z: m.decode(z), wm, z).shape == (64 * 64 * 3,)


def _pixel_error(vae: Vae, frames: np.ndarray) -> float:
    x = frames.astype(np.float32) / 255
    recon = np.asarray(jax.vmap(lambda xi: vae.decode(vae.encode(xi)))(x))
    return float(np.abs(recon - x).mean())


def test_a_tiny_conv_vae_overfits_a_few_frames():
    frames = _frames(8)
    init = Vae(TINY, key=jax.random.key(0))
    before = evaluate_vae(init, frames, key=jax.random.key(1))
    vae, history = fit_vae(frames, TINY, key=jax.random.key(0))
    after = evaluate_vae(vae, frames, key=jax.random.key(1))
    assert np.isfinite(history["loss"]).all()
    # Grey pixels keep a large Bernoulli floor, so the −ELBO only falls a little ...
    assert after["loss"] < before["loss"] - 10, (before, after)
    # ... while the reconstructions come close to the frames.
    err_before, err_after = _pixel_error(init, frames), _pixel_error(vae, frames)
    assert err_after < 0.5 * err_before and err_after < 0.08, (err_before, err_after)


def test_uint8_frames_train_as_their_float_values():
    frames = _frames(8)
    short = dataclasses.replace(TINY, n_steps=20, steps_per_chunk=20)
    _, h_u8 = fit_vae(frames, short, key=jax.random.key(0))
    _, h_f = fit_vae(frames.astype(np.float32) / 255, short, key=jax.random.key(0))
    np.testing.assert_allclose(h_u8["loss"], h_f["loss"], rtol=1e-4)


def test_batched_evaluation_equals_the_mean_over_images():
    frames = _frames(10)
    vae = Vae(TINY, key=jax.random.key(0))
    batched = evaluate_vae(vae, frames, key=jax.random.key(1), batch_size=4)
    whole = evaluate_vae(vae, frames, key=jax.random.key(1))
    # Different samples per image: equal in expectation; the KL term has none.
    np.testing.assert_allclose(batched["kl"], whole["kl"], rtol=1e-4)
    np.testing.assert_allclose(batched["recon"], whole["recon"], rtol=0.05)


def test_a_conv_checkpoint_round_trips_and_a_different_config_is_refused(tmp_path):
    vae = Vae(TINY, key=jax.random.key(0))
    path = tmp_path / "vae.eqx"
    save_vae(path, vae, TINY, "fp")
    loaded = load_vae(path, TINY, "fp")
    x = _frames(1)[0].astype(np.float32) / 255
    np.testing.assert_array_equal(loaded.encode(x), vae.encode(x))
    with pytest.raises(CheckpointError, match="channels"):
        load_vae(path, dataclasses.replace(TINY, channels=(4, 4)), "fp")


def test_bad_conv_configs_are_refused():
    with pytest.raises(ValueError, match="image_size"):
        ConvVaeConfig(frame_size=32)
    with pytest.raises(ValueError, match="decoder"):
        ConvVaeConfig(decoder="pixelcnn")


class _Kill(Exception):
    pass


def _kill_after(n_chunks: int):
    calls = []

    def progress(step, metrics):
        calls.append(step)
        if len(calls) == n_chunks:
            raise _Kill

    return progress


def test_a_killed_fit_resumes_from_its_last_chunk_to_the_same_model(tmp_path):
    frames = _frames(8)
    config = dataclasses.replace(TINY, n_steps=40, steps_per_chunk=10)
    whole, h_whole = fit_vae(frames, config, key=jax.random.key(0))
    state = tmp_path / "train-state.eqx"
    with pytest.raises(_Kill):
        fit_vae(frames, config, key=jax.random.key(0), checkpoint=state, progress=_kill_after(2))
    assert state.exists()
    steps = []
    resumed, h_resumed = fit_vae(
        frames,
        config,
        key=jax.random.key(0),
        checkpoint=state,
        progress=lambda step, m: steps.append(step),
    )
    assert steps == [30, 40]  # only the chunks after the last saved one ran
    np.testing.assert_array_equal(h_resumed["loss"], h_whole["loss"])
    x = frames[0].astype(np.float32) / 255
    np.testing.assert_array_equal(resumed.encode(x), whole.encode(x))
    assert not state.exists()  # removed once the fit is done


def test_a_damaged_or_foreign_training_state_is_refused(tmp_path):
    frames = _frames(8)
    config = dataclasses.replace(TINY, n_steps=40, steps_per_chunk=10)
    state = tmp_path / "train-state.eqx"
    with pytest.raises(_Kill):
        fit_vae(frames, config, key=jax.random.key(0), checkpoint=state, progress=_kill_after(1))
    other = dataclasses.replace(config, lr=1e-2)
    with pytest.raises(CheckpointError, match=r"another fit.*delete"):
        fit_vae(frames, other, key=jax.random.key(0), checkpoint=state)
    state.write_bytes(state.read_bytes()[:50])
    with pytest.raises(CheckpointError, match=r"train-state\.eqx.*truncated"):
        fit_vae(frames, config, key=jax.random.key(0), checkpoint=state)
