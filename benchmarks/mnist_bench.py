"""MNIST timings: VAE fit, one query's synthesis per AF, one run's wall time.

Used by `benchmarks/run.py`; alone, `python benchmarks/mnist_bench.py [--budget N]
[--cache-dir DIR] [--skip-run] [--smoke]` prints one JSON object. A fresh `--cache-dir`
makes the VAE fit count; a warm one times a load. `--smoke`: the same at the smallest sizes
(`SMOKE_VAE`, `smoke_loop`), one repeat: a check that it runs, not a timing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rqst.domains.mnist.config import (
    MNIST_ENSEMBLE,
    MNIST_SYNTHESIS,
    MnistConfig,
    default_loop_config,
    default_method,
)
from rqst.domains.mnist.domain import MnistDomain
from rqst.generative.vae import VaeConfig
from rqst.loop import LoopConfig, MethodConfig, run_loop
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import init_ensemble, make_fitter
from rqst.store import LabelStore
from rqst.synthesis import make_synthesiser

SMOKE_VAE = VaeConfig(
    encoder_hidden=(16,), decoder_hidden=(16,), batch_size=16, n_steps=10, steps_per_chunk=10
)
"""`--smoke`'s VAE: a few steps of a tiny net."""


def smoke_loop(budget: int = 2, eval_every: int = 2, seed: int = 0) -> LoopConfig:
    """`--smoke`'s loop: a tiny ensemble, few Adam steps, two labels."""
    return default_loop_config(
        budget=budget,
        eval_every=eval_every,
        seed=seed,
        ensemble=dataclasses.replace(MNIST_ENSEMBLE, hidden=(8,), n_steps=10, refit_steps=5),
        synthesis=dataclasses.replace(
            MNIST_SYNTHESIS, novelty_samples=16, optim=OptimConfig(lr=1e-2, max_steps=5)
        ),
    )


def time_queries(domain: MnistDomain, loop: LoopConfig, repeats: int = 7) -> dict[str, float]:
    """Median seconds of one synthesised query per AF (after compiling), on the initial D."""
    method = default_method()
    data = _initial_set(domain, loop)
    ens = init_ensemble(domain.feature_dim, domain.n_classes, loop.ensemble, key=jax.random.key(0))
    ens, _ = make_fitter(domain.n_classes, loop.ensemble, loop.ensemble.n_steps)(
        ens, data, key=jax.random.key(1)
    )
    rewards = jnp.asarray(domain.class_rewards)
    out = {}
    for af, acq, lam in zip(method.afs, method.acquisitions, method.lambdas, strict=True):
        synth = make_synthesiser(domain.model, acq, lam, loop.synthesis)
        jax.block_until_ready(synth(ens, data, rewards, key=jax.random.key(0)))
        times, steps = [], []
        for i in range(repeats):
            t0 = time.perf_counter()
            result = jax.block_until_ready(synth(ens, data, rewards, key=jax.random.key(i + 1)))
            times.append(time.perf_counter() - t0)
            steps.append(int(result[2]))
        out[f"query_s/{af}"] = float(np.median(times))
        out[f"query_steps/{af}"] = float(np.median(steps))
    return out


def _initial_set(domain: MnistDomain, loop: LoopConfig):
    from rqst.types import LabelledSet

    pairs = domain.initial_data(key=jax.random.key(0))
    feats = np.concatenate([q.features for q, _ in pairs])
    labels = np.concatenate([lab for _, lab in pairs])
    n = len(labels)
    return LabelledSet(feats, feats, labels, np.zeros(n, np.int32)).padded(
        domain.capacity(loop.budget)
    )


def time_runs(domain: MnistDomain, loop: LoopConfig, workdir: Path) -> dict[str, Any]:
    """Wall time and the test-accuracy curve of ReQueST and of the train-env baseline."""
    out: dict[str, Any] = {}
    for method in (default_method(), MethodConfig(name="random-rollout", queries_per_iter=2)):
        store = LabelStore(workdir / f"{method.name}.sqlite", method.label)
        t0 = time.perf_counter()
        result = run_loop(domain, method, loop, store=store, progress=True)
        out[f"run_s/{method.name}"] = time.perf_counter() - t0
        out[f"curve/{method.name}"] = [
            (r["n_queries"], round(r["eval/test_accuracy"], 3)) for r in result.records
        ]
        out[f"final/{method.name}"] = {
            k: v for k, v in result.records[-1].items() if k.startswith("eval/")
        }
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--budget", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-dir", default=None, help="VAE cache (default: a fresh one)")
    parser.add_argument("--skip-run", action="store_true", help="only VAE and query timings")
    parser.add_argument("--smoke", action="store_true", help="the smallest sizes, one repeat")
    args = parser.parse_args(argv)
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(budget=2, eval_every=2)
        args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        config = MnistConfig(cache_dir=args.cache_dir or str(Path(tmp) / "cache"))
        sizes = {"budget": args.budget, "eval_every": args.eval_every, "seed": args.seed}
        loop = default_loop_config(**sizes)
        if args.smoke:
            config, loop = dataclasses.replace(config, vae=SMOKE_VAE), smoke_loop(**sizes)
        t0 = time.perf_counter()
        domain = MnistDomain(config, ensemble=loop.ensemble)
        report: dict[str, Any] = {
            "vae_s": domain.vae_seconds,
            "domain_s": time.perf_counter() - t0,
        }
        report.update(time_queries(domain, loop, repeats=1 if args.smoke else 7))
        if not args.skip_run:
            report.update(time_runs(domain, loop, Path(tmp)))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
