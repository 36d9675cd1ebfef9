"""The gym domain's unlabelled data and fitted dynamics, collected and fitted once and
cached on disk under a hash of everything that determines them."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from rqst.domains.gym.config import GymConfig
from rqst.domains.gym.env import Task, Transitions
from rqst.domains.gym.model import Dynamics, Stats, fit_dynamics, held_out_metrics, init_dynamics
from rqst.domains.gym.targets import source_fingerprint
from rqst.errors import ConfigError

CACHE_FORMAT = "rqst-gym-dynamics-v1"
"""Written into every cache file and checked on load; raised when its contents change."""


class GymCacheError(ConfigError):
    """A cache file that cannot be read back (damaged, truncated, or of another key)."""


class Prepared(NamedTuple):
    """The collected episodes and the dynamics fitted on their training part."""

    data: Transitions
    """Every collected transition (train start first, then the broad start)."""
    held_out: np.ndarray
    """[N] whether each transition's episode was held out of the fit."""
    dynamics: Dynamics
    metrics: dict[str, float]
    """Held-out one-step errors (`held_out_metrics`) and the fit's wall time."""


def seed_of(*parts: int) -> int:
    """A 32-bit seed of integer parts (independent streams for each combination)."""
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def cache_key(config: GymConfig) -> str:
    """A hash of everything that determines the data and the fitted dynamics (the start
    functions by their source code; the labelling function plays no part)."""
    what = {
        "format": CACHE_FORMAT,
        "gymnasium": gymnasium.__version__,
        "env": config.env,
        "train_start": source_fingerprint(config.train_start),
        "broad_start": source_fingerprint(config.broad_start),
        "n_episodes": config.n_episodes,
        "n_broad_episodes": config.n_broad_episodes,
        "episode_steps": config.episode_steps,
        "max_hold": config.max_hold,
        "fit_steps": config.fit_steps,
        "holdout_every": config.holdout_every,
        "dynamics": asdict(config.dynamics),
        "data_seed": config.data_seed,
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()


def cache_path(config: GymConfig) -> Path:
    """Where `config`'s data and dynamics are cached."""
    env = "".join(c if c.isalnum() or c in "-_" else "_" for c in config.env)
    return Path(config.cache_dir) / f"gym-{env}-{cache_key(config)[:16]}.npz"


def collect(config: GymConfig, task: Task) -> Transitions:
    """Random-policy episodes: `n_episodes` from the train start, `n_broad_episodes`
    from the broad start, unlabelled."""
    parts = []
    for kind, (start, n) in enumerate(
        (("train", config.n_episodes), ("broad", config.n_broad_episodes))
    ):
        if n:
            seeds = [seed_of(config.data_seed, kind, i) for i in range(int(n or 0))]
            parts.append(
                task.random_episodes(start, seeds, int(config.episode_steps or 0), config.max_hold)[
                    0
                ]
            )
    return Transitions.concat(parts)


def prepare(config: GymConfig, task: Task, *, progress: bool = False) -> Prepared:
    """The cached data and dynamics of `config`, or (first) collected, fitted and cached.

    Raises:
        GymCacheError: the cache file exists but is damaged or of another key.
    """
    path = cache_path(config)
    if path.exists():
        return load_prepared(path, config, task)
    t0 = time.perf_counter()
    data = collect(config, task)
    held_out = data.episode % config.holdout_every == config.holdout_every - 1
    fit = ~held_out
    stats = Stats.of(data.obs[fit], data.actions[fit], data.next_obs[fit])
    k_init, k_fit = jax.random.split(jax.random.key(config.data_seed))
    template = init_dynamics(config.dynamics, task.obs_dim, task.action_dim, stats, key=k_init)
    if progress:
        print(
            f"gym: fitting the dynamics of {config.env} on {int(fit.sum())} transitions "
            f"({config.fit_steps} steps)...",
            file=sys.stderr,
            flush=True,
        )
    dynamics, _ = fit_dynamics(
        template,
        data.obs[fit],
        data.actions[fit],
        data.next_obs[fit],
        config.dynamics,
        int(config.fit_steps or 0),
        key=k_fit,
    )
    rows = held_out if held_out.any() else fit
    metrics = {
        k: float(v)
        for k, v in held_out_metrics(
            dynamics,
            jnp.asarray(data.obs[rows]),
            jnp.asarray(data.actions[rows]),
            jnp.asarray(data.next_obs[rows]),
        ).items()
    }
    metrics["fit_s"] = time.perf_counter() - t0
    prepared = Prepared(data, held_out, dynamics, metrics)
    save_prepared(path, config, prepared)
    return prepared


def save_prepared(path: Path, config: GymConfig, prepared: Prepared) -> None:
    """Writes the cache file atomically (a temporary name, then renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    leaves = jax.tree.leaves(eqx.filter(prepared.dynamics, eqx.is_array))
    arrays: dict[str, Any] = {
        f"data_{f}": np.asarray(getattr(prepared.data, f)) for f in Transitions._fields
    }
    arrays.update({f"leaf_{i}": np.asarray(v) for i, v in enumerate(leaves)})
    meta = {"format": CACHE_FORMAT, "key": cache_key(config), "n_leaves": len(leaves)}
    arrays["meta"] = np.asarray(json.dumps(meta))
    arrays["metrics"] = np.asarray(json.dumps(prepared.metrics))
    arrays["held_out"] = np.asarray(prepared.held_out)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def load_prepared(path: Path, config: GymConfig, task: Task) -> Prepared:
    """Reads a cache file written by `save_prepared` for `config`, checked.

    Raises:
        GymCacheError: the file is damaged, truncated, of another format or key, or holds
            arrays of other shapes than `config`'s model.
    """
    fix = f"Delete {path} to collect and fit again."
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
            files = {k: f[k] for k in f.files}
        meta = json.loads(str(files["meta"]))
        metrics = json.loads(str(files["metrics"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise GymCacheError(
            f"The gym cache file {path} is damaged ({type(err).__name__}: {err}). {fix}"
        ) from err
    if meta.get("format") != CACHE_FORMAT or meta.get("key") != cache_key(config):
        raise GymCacheError(
            f"The gym cache file {path} is of format {meta.get('format')!r}, key "
            f"{str(meta.get('key'))[:16]}, not this config's {CACHE_FORMAT!r}, "
            f"{cache_key(config)[:16]}. {fix}"
        )
    try:
        data = Transitions(*(files[f"data_{f}"] for f in Transitions._fields))
        fit = ~files["held_out"]
        stats = Stats.of(data.obs[fit], data.actions[fit], data.next_obs[fit])
        template = init_dynamics(
            config.dynamics, task.obs_dim, task.action_dim, stats, key=jax.random.key(0)
        )
        params, static = eqx.partition(template, eqx.is_array)
        flat, treedef = jax.tree.flatten(params)
        leaves = [files[f"leaf_{i}"] for i in range(int(meta["n_leaves"]))]
        if len(leaves) != len(flat) or any(
            a.shape != b.shape for a, b in zip(leaves, flat, strict=True)
        ):
            raise ValueError("its model's arrays do not have this config's shapes")
    except (KeyError, ValueError) as err:
        raise GymCacheError(f"The gym cache file {path} is damaged ({err}). {fix}") from err
    dynamics = eqx.combine(jax.tree.unflatten(treedef, [jnp.asarray(v) for v in leaves]), static)
    return Prepared(data, files["held_out"], dynamics, metrics)
