"""Car Racing speed figures for `make bench`: env steps/s, world-model training throughput,
and where a VAE step's time goes; with a prepared world model, ReQueST through it.

Used by `benchmarks/run.py`; alone, `python benchmarks/carracing_bench.py [--repeats 5]
[--prepared DIR [--preset NAME]] [--smoke]` prints the rows. `--smoke`: the same at the
smallest sizes (the `smoke` preset's networks, a few frames and steps, one repeat): a check
that it runs, not a timing.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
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


def env_rows(steps: int = 300, workers: int | None = None) -> list[Row]:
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
    n_workers = workers or len(available_cores())
    with tempfile.TemporaryDirectory() as tmp:
        config = CollectConfig(n_episodes=2 * n_workers, steps=steps)
        result = collect(config, Path(tmp), workers=n_workers, progress=False)
        every = config.n_episodes * steps / result.seconds
    return [
        ("carracing: env steps/s with rendering, one process", one, "rate"),
        (f"carracing: env steps/s collecting on {n_workers} workers", every, "rate"),
    ]


def vae_rows(repeats: int, smoke: bool = False) -> list[Row]:
    """Training frames/s of the default VAE (`smoke`: the smoke preset's) and its step split
    into forward and backward, and the cost of loading frames from episode files."""
    from rqst.domains.carracing.collect import Episode, load_episode, save_episode
    from rqst.domains.carracing.prepare import PRESETS
    from rqst.generative.vae import ConvVaeConfig
    from rqst.generative.vae_train import _batch_loss, _init_train_state, _run_chunk

    config = PRESETS["smoke"].vae if smoke else ConvVaeConfig()
    n_frames, length, n = (16, 20, 1) if smoke else (2000, 400, 5)
    rng = np.random.default_rng(0)
    frames = jnp.asarray(rng.integers(0, 256, (n_frames, config.image_size), dtype=np.uint8))
    params, static, opt = _init_train_state(config, jax.random.key(0))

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
        frames=rng.integers(0, 256, (length + 1, 64, 64, 3), dtype=np.uint8),
        actions=np.zeros((length, 3), np.float32),
        labels=np.ones(length, np.int8),
        track_seed=0,
        policy="competent",
        speeds=np.zeros(length + 1, np.float32),
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ep.npz"
        save_episode(path, ep, "k")
        load_s = _median(lambda: load_episode(path, "k"), repeats) / (length + 1)
    size = f"batch {config.batch_size}, {config.frame_size}×{config.frame_size}"
    return [
        (f"carracing: VAE training, frames/s ({size})", config.batch_size / step_s, "rate"),
        ("carracing: VAE step: forward (loss only)", fwd_s, ""),
        ("carracing: VAE step: forward + backward", both_s, ""),
        ("carracing: VAE step: whole Adam step", step_s, ""),
        ("carracing: frames loaded per second from episode files", 1.0 / load_s, "rate"),
    ]


def rnn_rows(repeats: int, smoke: bool = False) -> list[Row]:
    """Training sequences/s of the default MDN-RNN (32-step windows, batch 16; `smoke`:
    the smoke preset's)."""
    from rqst.domains.carracing.prepare import PRESETS
    from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
    from rqst.generative.mdnrnn_train import _optimizer, _train_chunk
    from rqst.generative.mdnrnn_windows import Data, init_streams

    config = PRESETS["smoke"].rnn if smoke else MdnRnnConfig()
    episodes, length, n = (2, 20, 1) if smoke else (8, 400, 10)
    rng = np.random.default_rng(0)
    mu = jnp.asarray(rng.normal(size=(episodes, length + 1, config.latent_dim)), jnp.float32)
    actions = jnp.asarray(rng.uniform(size=(episodes, length, 3)), jnp.float32)
    data = Data(mu, jnp.full_like(mu, -4.0), actions, jnp.zeros((episodes, length + 1)))
    model = MdnRnn(config, key=jax.random.key(0))
    streams = init_streams(model, data, config.batch_size, config.seq_len, jax.random.key(2))
    params, static = eqx.partition(model, eqx.is_array)
    opt = _optimizer(config).init(params)

    def chunk():
        out = _train_chunk(params, static, opt, streams, jax.random.key(1), data, config, n)
        jax.block_until_ready(out[0])

    step_s = _median(chunk, repeats) / n
    return [
        (
            f"carracing: MDN-RNN training, sequences/s ({config.seq_len} steps, batch "
            f"{config.batch_size})",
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


SMOKE_DRIVER = {"horizon": 8, "n_proposals": 4}
"""`--smoke`: the MPC driver's sizes (DriverConfig fields)."""


def domain_rows(
    repeats: int, prepared: Path, preset: str | None = None, smoke: bool = False
) -> list[Row]:
    """ReQueST through the world model under `prepared` (its preset, `fast` in an empty
    directory, which is prepared first): one 50-step query per AF, the MPC driver's control
    rate, one evaluation, one run (`run.py` times `car-q1 --seeds 3` with
    `EXPERIMENT_FLAGS`). `smoke`: a few labels, steps and tracks, a small driver."""
    from rqst.domains.carracing.agent import DriverConfig
    from rqst.domains.carracing.config import CarEvalConfig, CarRacingConfig
    from rqst.domains.carracing.run import CarRacingRunConfig, build
    from rqst.loop import make_source
    from rqst.reward.ensemble import init_ensemble
    from rqst.types import LabelledSet

    world = CarRacingConfig(prepared=prepared, preset=preset)  # type: ignore[arg-type]
    config = CarRacingRunConfig(carracing=world, progress=False)
    drivers, steps, evaluations = (1, 5), 100, ((5, 500), (10, 1000))
    driver = DriverConfig()
    if smoke:
        drivers, steps, evaluations = (1, 2), 10, ((1, 10), (2, 10))
        driver = DriverConfig(**SMOKE_DRIVER)  # type: ignore[arg-type]
        loop = config.loop
        config = dataclasses.replace(
            config,
            loop=dataclasses.replace(
                loop,
                budget=loop.synthesis.length,  # one query: labelled whole
                ensemble=dataclasses.replace(loop.ensemble, n_steps=10, refit_steps=5),
                synthesis=dataclasses.replace(
                    loop.synthesis,
                    optim=dataclasses.replace(loop.synthesis.optim, max_steps=5),
                ),
            ),
            evaluation=CarEvalConfig(n_tracks=1, steps=10, driver=driver),
        )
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
        domain.world.vae,
        domain.model,
        dataclasses.replace(driver, proposals="prior"),
        domain.world.prior,
    )
    for label, mpc in (("candidate plans", domain._driver), ("prior proposals", prior_driver)):
        for n in drivers:
            envs = domain._env_batch(n, steps)
            tracks = [100 + i for i in range(n)]

            def episode(envs=envs, tracks=tracks, mpc=mpc) -> None:
                mpc.drive_batch(envs, ens, domain.class_rewards, tracks)

            rate = n * steps / _median(episode, repeats)
            out.append(
                (
                    f"carracing: MPC control ({label}), env steps/s ({n} track(s) in lockstep)",
                    rate,
                    "≥ 30 /s" if n == 1 else "rate",
                )
            )
    for tracks, length in evaluations:
        domain.evaluation = CarEvalConfig(n_tracks=tracks, steps=length, driver=driver)
        t0 = time.perf_counter()
        domain.agent_metrics(ens)
        out.append(
            (
                f"carracing: one evaluation ({tracks} tracks × {length} steps), one run",
                time.perf_counter() - t0,
                "≤ 60 s" if (tracks, length) == (5, 500) else "",
            )
        )
    from rqst.runner import execute

    tracks, length = evaluations[0]
    run = dataclasses.replace(
        config,
        loop=dataclasses.replace(config.loop, eval_every=config.loop.budget),
        evaluation=CarEvalConfig(n_tracks=tracks, steps=length, driver=driver),
    )
    domain.evaluation = run.evaluation  # the timed loop above left it at its largest
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        execute(dataclasses.replace(run, run_dir=Path(tmp) / "run"), domain=domain)
    out.append(
        (
            f"carracing: one ReQueST run ({run.loop.budget:,} labels, evaluated at 0 and "
            f"{run.loop.budget:,} on {tracks} × {length}), one run",
            time.perf_counter() - t0,
            "",
        )
    )
    return out


def rows(
    repeats: int, prepared: Path | None = None, preset: str | None = None, smoke: bool = False
) -> list[Row]:
    """Every figure; ReQueST's through the world model only with `prepared`."""
    env = env_rows(steps=20, workers=1) if smoke else env_rows()
    out = [*env, *vae_rows(repeats, smoke), *rnn_rows(repeats, smoke)]
    if prepared is not None:
        out.extend(domain_rows(repeats, prepared, preset, smoke))
    return out


def main(argv: list[str] | None = None) -> int:
    from run import Rows, table

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--prepared", type=Path, help="ReQueST through this world model too")
    parser.add_argument("--preset", help="its preset (default: the directory's)")
    parser.add_argument("--smoke", action="store_true", help="the smallest sizes, one repeat")
    args = parser.parse_args(argv)
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(repeats=1)
        args = parser.parse_args(argv)
    measured = Rows()
    measured.extend(rows(args.repeats, args.prepared, args.preset, args.smoke))
    table(measured)
    return 0


if __name__ == "__main__":
    sys.exit(main())
