"""Fitted VAEs saved with what they were fitted on (config and data fingerprints), and
loaded only where both match: `fit_or_load_vae` fits once per config and data."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.generative.checkpoint import (
    CheckpointError,
)
from rqst.generative.vae import (
    Vae,
    VaeConfig,
    config_dict,
    data_fingerprint,
)
from rqst.generative.vae_train import Progress, fit_vae

_FORMAT = "rqst-vae-v1"
_WEIGHTS = "vae.eqx"


def _sidecar(path: str | os.PathLike[str]) -> Path:
    return Path(f"{os.fspath(path)}.json")


def save_vae(
    path: str | os.PathLike[str], vae: Vae, config: VaeConfig, data_fingerprint: str
) -> None:
    """Saves the weights to `path` and the config and data fingerprint to `path + '.json'`.

    Both files are written to temporary names first and renamed, so an interrupted save
    leaves no half-written checkpoint under the final name.

    Args:
        path: weights file (equinox leaf serialisation).
        vae: the model.
        config: the config it was built and trained with.
        data_fingerprint: `data_fingerprint(images)` of its training images.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    eqx.tree_serialise_leaves(tmp, vae)
    payload = tmp.read_bytes()
    meta = {
        "format": _FORMAT,
        "config": config_dict(config),
        "data_fingerprint": data_fingerprint,
        "weights_bytes": len(payload),
        "weights_sha256": hashlib.sha256(payload).hexdigest(),
    }
    sidecar, sidecar_tmp = _sidecar(path), _sidecar(tmp)
    sidecar_tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    os.replace(tmp, path)
    os.replace(sidecar_tmp, sidecar)


def load_vae(path: str | os.PathLike[str], config: VaeConfig, data_fingerprint: str) -> Vae:
    """Loads a VAE saved by `save_vae`, after checking that it is the one requested.

    Args:
        path: weights file given to `save_vae`.
        config: the config the caller expects the model to have.
        data_fingerprint: fingerprint of the images the caller expects it trained on.

    Returns:
        The model.

    Raises:
        CheckpointError: a file is missing, truncated or corrupt, or the stored config or
            fingerprint differs from the one requested.
    """
    path, sidecar = Path(path), _sidecar(path)
    fix = f"Delete {path} and {sidecar} (or its cache directory) and refit the VAE."
    for file in (path, sidecar):
        if not file.is_file():
            raise CheckpointError(f"{file}: checkpoint file missing. {fix}")
    try:
        meta = json.loads(sidecar.read_text())
        stored_format = meta["format"]
        stored_config, stored_fp = meta["config"], meta["data_fingerprint"]
        n_bytes, sha = meta["weights_bytes"], meta["weights_sha256"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{sidecar}: unreadable checkpoint metadata ({e!r}). {fix}") from e
    if stored_format != _FORMAT:
        raise CheckpointError(f"{sidecar}: format {stored_format!r}, expected {_FORMAT!r}. {fix}")
    wanted = config_dict(config)
    diff = {
        k: (stored_config.get(k), wanted.get(k))
        for k in sorted(set(stored_config) | set(wanted))
        if stored_config.get(k) != wanted.get(k)
    }
    if diff:
        detail = ", ".join(f"{k}: saved {a!r}, requested {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(
            f"{path}: saved with a different VaeConfig ({detail}). Use the saved config, or "
            f"save to another path. {fix}"
        )
    if stored_fp != data_fingerprint:
        raise CheckpointError(
            f"{path}: trained on other data (fingerprint saved {stored_fp!r}, requested "
            f"{data_fingerprint!r}). Load the same images, or {fix[0].lower()}{fix[1:]}"
        )
    payload = path.read_bytes()
    if len(payload) != n_bytes or hashlib.sha256(payload).hexdigest() != sha:
        state = "truncated" if len(payload) < n_bytes else "corrupt"
        raise CheckpointError(
            f"{path}: weights file {state}: expected {n_bytes} bytes with sha256 {sha[:16]}…, "
            f"found {len(payload)} bytes. {fix}"
        )
    like = eqx.filter_eval_shape(Vae, config, key=jax.random.key(0))
    try:
        return eqx.tree_deserialise_leaves(path, like)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot deserialise the weights ({e!r}). {fix}") from e


def fit_or_load_vae(
    cache_dir: str | os.PathLike[str],
    images: Float[np.ndarray | Array, "N D"],
    config: VaeConfig,
    *,
    key: PRNGKeyArray | None = None,
    progress: Progress | None = None,
) -> tuple[Vae, Path]:
    """Loads the VAE cached for these images, config and key, or fits and caches it.

    The cache lives in `cache_dir/vae-<hash>/` where the hash covers the config, the data
    fingerprint and the key, so any change refits instead of reusing a stale model. The
    fingerprint stored in its sidecar is `<data_fingerprint(images)>-key<hash of the key>`.
    A corrupt cache entry is not silently replaced: the error says which directory to delete.

    Args:
        cache_dir: directory of cached models (created when absent).
        images: training images, `[N, D]` in [0, 1].
        config: architecture and training settings.
        key: training key, as for `fit_vae`; `None` uses `jax.random.key(config.seed)`.
        progress: passed to `fit_vae` when fitting.

    Returns:
        vae: the model.
        path: its weights file.

    Raises:
        CheckpointError: a cached model exists but is corrupt; the message names it.
    """
    if key is None:
        key = jax.random.key(config.seed)
    fingerprint = data_fingerprint(images)
    key_data = np.asarray(jax.random.key_data(key)).tolist()
    spec = json.dumps(
        {"config": config_dict(config), "data": fingerprint, "key": key_data}, sort_keys=True
    )
    entry = hashlib.sha256(spec.encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"vae-{entry}" / _WEIGHTS
    cache_fp = f"{fingerprint}-key{hashlib.sha256(str(key_data).encode()).hexdigest()[:8]}"
    if path.exists() or _sidecar(path).exists():
        return load_vae(path, config, cache_fp), path
    vae, _ = fit_vae(images, config, key=key, progress=progress)
    save_vae(path, vae, config, cache_fp)
    return vae, path
