"""The MDN-RNN: mixture density against scipy, the LSTM step against numpy, a tiny fit
that beats copying the last latent, and a resumed fit."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from rqst.generative.mdnrnn import Lstm, MdnRnn, MdnRnnConfig, Mixture
from rqst.generative.mdnrnn_eval import evaluate_mdnrnn
from rqst.generative.mdnrnn_train import fit_mdnrnn
from rqst.generative.mdnrnn_windows import Data


def test_mixture_log_density_matches_scipy():
    rng = np.random.default_rng(0)
    d, k = 3, 4
    logits, mu, log_sigma = rng.normal(size=(3, d, k))
    z = rng.normal(size=d)
    pi = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    expected = sum(
        np.log(
            sum(
                pi[j, i] * stats.norm.pdf(z[j], mu[j, i], np.exp(log_sigma[j, i])) for i in range(k)
            )
        )
        for j in range(d)
    )
    mix = Mixture(jnp.asarray(logits), jnp.asarray(mu), jnp.asarray(log_sigma))
    np.testing.assert_allclose(mix.log_prob(jnp.asarray(z)), expected, rtol=1e-5)


def test_temperature_scales_logits_and_variances():
    mix = Mixture(jnp.array([[1.0, -1.0]]), jnp.array([[0.0, 2.0]]), jnp.array([[0.0, 0.5]]))
    hot = mix.tempered(2.0)
    np.testing.assert_allclose(hot.logits, mix.logits / 2)
    np.testing.assert_allclose(jnp.exp(2 * hot.log_sigma), 2 * jnp.exp(2 * mix.log_sigma))
    np.testing.assert_allclose(mix.mode_mean(), [0.0])


def test_lstm_step_matches_a_numpy_step():
    cell = Lstm(3, 4, key=jax.random.key(0))
    rng = np.random.default_rng(1)
    x, h, c = rng.normal(size=3), rng.normal(size=4), rng.normal(size=4)
    w_ih, w_hh, b = (np.asarray(cell.weight_ih), np.asarray(cell.weight_hh), np.asarray(cell.bias))
    sig = lambda v: 1 / (1 + np.exp(-v))
    gates = w_ih @ x + w_hh @ h + b
    i, f, g, o = np.split(gates, 4)
    c_np = sig(f) * c + sig(i) * np.tanh(g)
    h_np = sig(o) * np.tanh(c_np)
    h_j, c_j = cell.step(cell.project(jnp.asarray(x)), (jnp.asarray(h), jnp.asarray(c)))
    np.testing.assert_allclose(h_j, h_np, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(c_j, c_np, rtol=1e-5, atol=1e-6)
    assert np.allclose(b[4:8], 1.0)  # forget-gate bias starts at 1


@pytest.mark.parametrize("residual", [False, True])
def test_sequence_log_prob_equals_stepping_one_at_a_time(residual):
    config = MdnRnnConfig(latent_dim=2, action_dim=1, hidden=8, n_mixtures=3, residual=residual)
    model = MdnRnn(config, key=jax.random.key(0))
    z = jax.random.normal(jax.random.key(1), (6, 2))
    a = jax.random.normal(jax.random.key(2), (5, 1))
    state, expected = model.initial_state(), []
    for t in range(5):
        state, mix = model.step(state, z[t], a[t])
        expected.append(mix.log_prob(z[t + 1]))
    np.testing.assert_allclose(model.sequence_log_prob(z, a), expected, rtol=1e-5)


def test_residual_means_are_relative_to_the_current_latent():
    config = MdnRnnConfig(latent_dim=2, action_dim=1, hidden=8)
    direct = MdnRnn(config, key=jax.random.key(0))
    residual = MdnRnn(dataclasses.replace(config, residual=True), key=jax.random.key(0))
    h, z = jnp.ones(8), jnp.array([0.5, -2.0])
    np.testing.assert_allclose(residual.mixture(h, z).mu, direct.mixture(h, z).mu + z[:, None])


def test_dream_equals_feeding_back_the_mixture_mean_step_by_step():
    config = MdnRnnConfig(latent_dim=2, action_dim=1, hidden=8, n_mixtures=3, temperature=0.5)
    model = MdnRnn(config, key=jax.random.key(0))
    a = jax.random.normal(jax.random.key(2), (6, 1))
    z0 = jnp.array([0.3, -0.1])
    state, z, expected = model.initial_state(), z0, []
    for t in range(6):
        state, mix = model.step(state, z, a[t])
        z = mix.tempered(0.5).mean()
        expected.append(z)
    got = model.dream(model.initial_state(), z0, a, temperature=0.5)
    np.testing.assert_allclose(got, np.stack(expected), rtol=1e-5, atol=1e-6)
    sampled = model.dream(model.initial_state(), z0, a, 0.5, jax.random.key(3))
    assert not np.allclose(sampled, got)


def test_windows_are_posterior_samples_or_means():
    from rqst.generative.mdnrnn_windows import window_batch

    mu = jnp.arange(2 * 11 * 2, dtype=jnp.float32).reshape(2, 11, 2)
    data = Data(mu, jnp.zeros_like(mu), jnp.zeros((2, 10, 1)), jnp.zeros((2, 11)))
    z = window_batch(data, jax.random.key(0), 4, 5, False, 3).z
    assert np.all(np.isin(np.asarray(z), np.asarray(mu)))  # exactly the means
    z = window_batch(data, jax.random.key(0), 4, 5, True, 3).z
    assert not np.any(np.isin(np.asarray(z), np.asarray(mu)))  # unit-variance noise added


def test_dream_starts_fit_the_episode():
    from rqst.generative.mdnrnn_eval import dream_starts

    starts, h = dream_starts(400, 50)
    assert h == 50 and starts.tolist() == [50, 100, 150, 200, 250, 300, 350]
    starts, h = dream_starts(60, 50)
    assert h == 50 and starts.tolist() == [10]
    starts, h = dream_starts(30, 50)
    assert h == 29 and starts.tolist() == [1]


TINY = MdnRnnConfig(
    latent_dim=2,
    action_dim=1,
    hidden=16,
    n_mixtures=2,
    seq_len=8,
    batch_size=8,
    lr=1e-2,
    n_steps=300,
    steps_per_chunk=100,
)


def _episodes(n: int, key: int):
    """z_{t+1} = 0.9 z_t + a_t (both dims), small noise; the action is random."""
    rng = np.random.default_rng(key)
    a = rng.uniform(-1, 1, size=(n, 30, 1))
    z = np.zeros((n, 31, 2))
    z[:, 0] = rng.normal(size=(n, 2))
    for t in range(30):
        z[:, t + 1] = 0.9 * z[:, t] + a[:, t] + 0.05 * rng.normal(size=(n, 2))
    return z.astype(np.float32), np.full_like(z, -8.0, np.float32), a.astype(np.float32)


def test_a_tiny_fit_predicts_better_than_copying_the_last_latent():
    mu, logvar, a = _episodes(20, 0)
    model, history = fit_mdnrnn(mu, logvar, a, TINY)
    assert np.isfinite(history["nll"]).all()
    held_mu, _, held_a = _episodes(5, 1)
    scores = evaluate_mdnrnn(model, held_mu, held_a, mu)
    assert scores["nll"] < scores["nll_copy"] - 0.5, scores
    assert scores["mse_mean"] < 0.5 * scores["mse_copy"], scores
    # Open loop, 10 steps ahead, the dream tracks the system better than holding still.
    assert scores["dream_mse_10"] < 0.5 * scores["hold_mse_10"], scores


class _Kill(Exception):
    pass


def test_a_killed_fit_resumes_to_the_same_model(tmp_path):
    mu, logvar, a = _episodes(6, 2)
    config = dataclasses.replace(TINY, n_steps=30, steps_per_chunk=10)
    whole, h_whole = fit_mdnrnn(mu, logvar, a, config)

    def kill(step, metrics):
        if step == 20:
            raise _Kill

    state = tmp_path / "state.eqx"
    with pytest.raises(_Kill):
        fit_mdnrnn(mu, logvar, a, config, checkpoint=state, progress=kill)
    resumed, h_resumed = fit_mdnrnn(mu, logvar, a, config, checkpoint=state)
    np.testing.assert_array_equal(h_resumed["nll"], h_whole["nll"])
    np.testing.assert_array_equal(resumed.head.weight, whole.head.weight)


def test_episodes_shorter_than_a_window_are_refused():
    mu, logvar, a = _episodes(2, 0)
    with pytest.raises(ValueError, match="seq_len"):
        fit_mdnrnn(mu, logvar, a, dataclasses.replace(TINY, seq_len=40))


def test_episode_windows_carry_the_state_and_equal_one_long_unroll():
    """Truncated backpropagation through whole episodes: consecutive windows from the
    carried (h, c) give exactly the states and log-likelihoods of one unroll of the whole
    episode from zeros; past the episode's end the stream starts another from zeros."""
    from rqst.generative.mdnrnn_train import window_loss
    from rqst.generative.mdnrnn_windows import Streams, advance_streams, stream_batch

    mu, logvar, a = _episodes(3, 4)  # 30 steps: windows of 8 are 8, 8, 8 and 6 (masked)
    config = dataclasses.replace(TINY, sample_latents=False, batch_size=1)
    model = MdnRnn(config, key=jax.random.key(5))
    data = Data(jnp.asarray(mu), jnp.asarray(logvar), jnp.asarray(a), jnp.zeros((3, 31)))
    zeros = jnp.zeros((1, config.hidden))
    streams = Streams(jnp.array([1], jnp.int32), jnp.array([0], jnp.int32), zeros, zeros)
    hs, nll_sum, steps = [], 0.0, 0
    for window in range(4):
        assert int(streams.offset[0]) == 8 * window and int(streams.episode[0]) == 1
        batch = stream_batch(streams, data, jax.random.key(window), 8, False)
        h_win, _ = jax.vmap(model.states)(batch.z[:, :-1], batch.a, batch.state)
        n = int(batch.mask.sum())
        assert n == (8 if window < 3 else 6)
        hs.append(np.asarray(h_win[0, :n]))
        nll, last = window_loss(model, batch, config)[1]
        nll_sum += float(nll) * n
        steps += n
        streams = advance_streams(streams, last, data, 8, jax.random.key(10 + window))
    whole_h = model.hidden_states(data.mu[1, :-1], data.actions[1], None)
    np.testing.assert_allclose(np.concatenate(hs), np.asarray(whole_h), rtol=1e-5, atol=1e-6)
    whole_nll = -float(jnp.mean(model.sequence_log_prob(data.mu[1], data.actions[1])))
    np.testing.assert_allclose(nll_sum / steps, whole_nll / config.latent_dim, rtol=1e-5)
    # The episode ended: the stream is at the start of one, from zeros.
    assert int(streams.offset[0]) == 0
    assert float(jnp.abs(streams.h).max()) == 0.0 and float(jnp.abs(streams.c).max()) == 0.0


def test_windows_of_a_stream_mid_episode_start_from_the_carried_state():
    """Streams start at window boundaries with the state unrolled there from the episode's
    start, and a stream's window starts from that carried state, not from zeros."""
    from rqst.generative.mdnrnn_train import window_loss
    from rqst.generative.mdnrnn_windows import init_streams, stream_batch

    mu, logvar, a = _episodes(2, 6)
    config = dataclasses.replace(TINY, sample_latents=False, batch_size=4)
    model = MdnRnn(config, key=jax.random.key(7))
    data = Data(jnp.asarray(mu), jnp.asarray(logvar), jnp.asarray(a), jnp.zeros((2, 31)))
    streams = init_streams(model, data, 16, 8, jax.random.key(8))
    assert set(np.asarray(streams.offset).tolist()) <= {0, 8, 16, 24}
    for b in range(16):  # each state is the unroll from the episode's start to its offset
        e, off = int(streams.episode[b]), int(streams.offset[b])
        hs = model.hidden_states(data.mu[e, :-1], data.actions[e], None)
        want = np.zeros(config.hidden) if off == 0 else np.asarray(hs[off - 1])
        np.testing.assert_allclose(np.asarray(streams.h[b]), want, rtol=1e-5, atol=1e-6)
    mid = np.asarray(streams.offset) > 0
    assert mid.any() and not mid.all()
    batch = stream_batch(streams, data, jax.random.key(9), 8, False)
    np.testing.assert_array_equal(np.asarray(batch.state[0]), np.asarray(streams.h))
    _, (_, (h_last, _)) = window_loss(model, batch, config)
    zeros = jnp.zeros_like(streams.h)
    _, (_, (h_zero, _)) = window_loss(model, batch._replace(state=(zeros, zeros)), config)
    moved = np.abs(np.asarray(h_last) - np.asarray(h_zero)).max(axis=1)
    assert np.all(moved[mid] > 1e-4) and np.all(moved[~mid] < 1e-6)


@dataclasses.dataclass(frozen=True)
class _WithTarget(MdnRnnConfig):
    """A domain's config with an auxiliary target, as a subclass sets one."""

    @property
    def aux_weight(self) -> float:
        return 1.0

    @property
    def aux_scale(self) -> float:
        return 20.0


def test_an_auxiliary_head_learns_its_target_and_needs_one():
    mu, logvar, a = _episodes(20, 3)
    target = (20.0 * np.abs(mu[..., 0]) + 5.0).astype(np.float32)
    config = _WithTarget(**dataclasses.asdict(TINY))
    with pytest.raises(ValueError, match="aux_target"):
        fit_mdnrnn(mu, logvar, a, config)
    model, _ = fit_mdnrnn(mu, logvar, a, config, aux_target=target)
    held_mu, _, held_a = _episodes(5, 11)
    held_v = 20.0 * np.abs(held_mu[..., 0]) + 5.0
    hs = jax.vmap(lambda z, x: model.hidden_states(z[:-1], x, None))(held_mu, held_a)
    pred = np.asarray(jax.vmap(jax.vmap(model.aux))(hs)) * config.aux_scale
    err = np.mean((pred - held_v[:, 1:]) ** 2)
    assert err < 0.5 * np.var(held_v[:, 1:]), (err, np.var(held_v[:, 1:]))
    plain = MdnRnn(TINY, key=jax.random.key(0))
    assert plain.aux_head is None
    with pytest.raises(ValueError, match="auxiliary head"):
        plain.aux(jnp.zeros(TINY.hidden))
