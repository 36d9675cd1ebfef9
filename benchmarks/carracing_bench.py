"""Car Racing speed figures for `make bench`: env steps/s, world-model training throughput,
and where a VAE step's time goes."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

Row = tuple[str, float, str]


def _median(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def env_rows(steps: int = 300) -> list[Row]:
    """Steps per second with rendering: one process, and every core collecting."""
    from rqst.backends import available_cores
    from rqst.domains.carracing.collect import CollectConfig, collect
    from rqst.domains.carracing.drivers import make_driver
    from rqst.domains.carracing.env import LabelledCarRacing

    env = LabelledCarRacing()
    env.reset(seed=0)
    driver = make_driver("competent", 0)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(driver(env))
    one = steps / (time.perf_counter() - t0)
    env.close()
    n_workers = len(available_cores())
    with tempfile.TemporaryDirectory() as tmp:
        config = CollectConfig(n_episodes=2 * n_workers, steps=steps)
        result = collect(config, Path(tmp), workers=n_workers, progress=False)
        every = config.n_episodes * steps / result.seconds
    return [
        ("carracing: env steps/s with rendering, one process", one, "rate"),
        (f"carracing: env steps/s collecting on {n_workers} workers", every, "rate"),
    ]


def vae_rows(repeats: int) -> list[Row]:
    """Training frames/s of the default VAE and its step split into forward and backward,
    and the cost of loading frames from episode files."""
    from rqst.domains.carracing.collect import Episode, load_episode, save_episode
    from rqst.generative.vae import ConvVaeConfig
    from rqst.generative.vae_train import _batch_loss, _init_train_state, _run_chunk

    config = ConvVaeConfig()
    rng = np.random.default_rng(0)
    frames = jnp.asarray(rng.integers(0, 256, (2000, config.image_size), dtype=np.uint8))
    params, static, opt = _init_train_state(config, jax.random.key(0))
    n = 5

    def chunk():
        out = _run_chunk(params, static, opt, jax.random.key(1), frames, config, n)
        jax.block_until_ready(out[0])

    step_s = _median(chunk, repeats) / n
    x = frames[: config.batch_size].astype(jnp.float32) / 255
    vae = eqx.combine(params, static)
    fwd = eqx.filter_jit(lambda v, x: _batch_loss(v, x, jax.random.key(0))[0])
    both = eqx.filter_jit(
        eqx.filter_value_and_grad(lambda v, x: _batch_loss(v, x, jax.random.key(0))[0])
    )
    fwd_s = _median(lambda: jax.block_until_ready(fwd(vae, x)), repeats)
    both_s = _median(lambda: jax.block_until_ready(both(vae, x)), repeats)
    ep = Episode(
        frames=rng.integers(0, 256, (401, 64, 64, 3), dtype=np.uint8),
        actions=np.zeros((400, 3), np.float32),
        labels=np.ones(400, np.int8),
        track_seed=0,
        policy="competent",
        speeds=np.zeros(401, np.float32),
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ep.npz"
        save_episode(path, ep, "k")
        load_s = _median(lambda: load_episode(path, "k"), repeats) / 401
    return [
        ("carracing: VAE training, frames/s (batch 32, 64×64)", config.batch_size / step_s, "rate"),
        ("carracing: VAE step: forward (loss only)", fwd_s, ""),
        ("carracing: VAE step: forward + backward", both_s, ""),
        ("carracing: VAE step: whole Adam step", step_s, ""),
        ("carracing: frames loaded per second from episode files", 1.0 / load_s, "rate"),
    ]


def rnn_rows(repeats: int) -> list[Row]:
    """Training sequences/s of the default MDN-RNN (32-step windows, batch 16)."""
    from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
    from rqst.generative.mdnrnn_train import _optimizer, _train_chunk
    from rqst.generative.mdnrnn_windows import Data, init_streams

    config = MdnRnnConfig()
    rng = np.random.default_rng(0)
    mu = jnp.asarray(rng.normal(size=(8, 401, 32)), jnp.float32)
    actions = jnp.asarray(rng.uniform(size=(8, 400, 3)), jnp.float32)
    data = Data(mu, jnp.full_like(mu, -4.0), actions, jnp.zeros((8, 401)))
    model = MdnRnn(config, key=jax.random.key(0))
    streams = init_streams(model, data, config.batch_size, config.seq_len, jax.random.key(2))
    params, static = eqx.partition(model, eqx.is_array)
    opt = _optimizer(config).init(params)

    n = 10

    def chunk():
        out = _train_chunk(params, static, opt, streams, jax.random.key(1), data, config, n)
        jax.block_until_ready(out[0])

    step_s = _median(chunk, repeats) / n
    return [
        (
            "carracing: MDN-RNN training, sequences/s (32 steps, batch 16)",
            config.batch_size / step_s,
            "rate",
        ),
        ("carracing: MDN-RNN Adam step", step_s, ""),
    ]


EXPERIMENT_FLAGS = (
    "--evaluation.n-tracks",
    "5",
    "--evaluation.steps",
    "500",
    "--loop.eval-every",
    "1000",
)
"""The evaluation the Car Racing experiments are run with here (5 tracks × 500 steps,
at 0 and 1,000 labels): see the README."""


def domain_rows(repeats: int, prepared: Path) -> list[Row]:
    """ReQueST through the `fast` world model under `prepared` (prepared first if
    missing): one 50-step query per AF, the MPC driver's control rate, one evaluation,
    one run (`run.py` times `car-q1 --seeds 3` with `EXPERIMENT_FLAGS`)."""
    import dataclasses

    from rqst.domains.carracing.config import CarEvalConfig, CarRacingConfig
    from rqst.domains.carracing.run import CarRacingRunConfig, build
    from rqst.loop import make_source
    from rqst.reward.ensemble import init_ensemble
    from rqst.types import LabelledSet

    config = CarRacingRunConfig(carracing=CarRacingConfig(prepared=prepared), progress=False)
    domain = build(config)
    query, labels = domain.initial_data(key=jax.random.key(0))[0]
    data = LabelledSet.empty(domain.feature_dim, query.embeds.shape[1]).append(query, labels)
    padded = data.padded(domain.capacity(config.loop.budget))
    ens = init_ensemble(domain.feature_dim, 3, config.loop.ensemble, key=jax.random.key(1))
    source = make_source(domain, config.method, config.loop)
    out: list[Row] = []
    rewards = jnp.asarray(domain.class_rewards)
    for i, af in enumerate(config.method.afs):
        synth = source.synths[i]  # type: ignore[attr-defined]
        keys = iter(range(10_000))

        def one(synth=synth, rewards=rewards, keys=keys) -> None:
            jax.block_until_ready(synth(ens, padded, rewards, key=jax.random.key(next(keys))))

        out.append(
            (
                f"carracing: synthesise one 50-step query, J_{af} (λ = ∞)",
                _median(one, repeats),
                "≤ 2 s",
            )
        )
    from rqst.domains.carracing.agent import DriverConfig, MpcDriver

    prior_driver = MpcDriver(
        domain.world.vae, domain.model, DriverConfig(proposals="prior"), domain.world.prior
    )
    for label, driver in (("candidate plans", domain._driver), ("prior proposals", prior_driver)):
        for n in (1, 5):
            envs = domain._env_batch(n, 100)
            tracks = [100 + i for i in range(n)]

            def episode(envs=envs, tracks=tracks, driver=driver) -> None:
                driver.drive_batch(envs, ens, domain.class_rewards, tracks)

            rate = n * 100 / _median(episode, repeats)
            out.append(
                (
                    f"carracing: MPC control ({label}), env steps/s ({n} track(s) in lockstep)",
                    rate,
                    "≥ 30 /s" if n == 1 else "rate",
                )
            )
    for tracks, steps in ((5, 500), (10, 1000)):
        domain.evaluation = CarEvalConfig(n_tracks=tracks, steps=steps)
        t0 = time.perf_counter()
        domain.agent_metrics(ens)
        out.append(
            (
                f"carracing: one evaluation ({tracks} tracks × {steps} steps), one run",
                time.perf_counter() - t0,
                "≤ 60 s" if tracks == 5 else "",
            )
        )
    from rqst.runner import execute

    run = dataclasses.replace(
        config,
        loop=dataclasses.replace(config.loop, eval_every=config.loop.budget),
        evaluation=CarEvalConfig(n_tracks=5, steps=500),
    )
    domain.evaluation = run.evaluation  # the timed loop above left it at 10 × 1,000
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        execute(dataclasses.replace(run, run_dir=Path(tmp) / "run"), domain=domain)
    out.append(
        (
            "carracing: one ReQueST run (1,000 labels, evaluated at 0 and 1,000 on 5 × 500), "
            "one run",
            time.perf_counter() - t0,
            "",
        )
    )
    return out


def rows(repeats: int, prepared: Path | None = None) -> list[Row]:
    out = [*env_rows(), *vae_rows(repeats), *rnn_rows(repeats)]
    if prepared is not None:
        out.extend(domain_rows(repeats, prepared))
    return out
