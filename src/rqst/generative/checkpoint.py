"""Resumable training: the state of a fit (weights, optimiser, key, step, history), saved
atomically between chunks, so a killed fit continues where it stopped and ends with the
same model as one that was never stopped."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jaxtyping import PRNGKeyArray, PyTree

from rqst.errors import RqstError

_FORMAT = "rqst-train-state-v1"


class CheckpointError(RqstError, ValueError):
    """A saved model or training state that does not match the request or cannot be read:
    the message names the file and what to do."""


def _meta_path(path: Path) -> Path:
    return Path(f"{os.fspath(path)}.json")


def save_train_state(
    path: Path,
    tree: PyTree,
    key: PRNGKeyArray,
    step: int,
    history: dict[str, np.ndarray],
    meta: dict[str, Any],
) -> None:
    """Writes the training state to `path` (leaves) and `path.json` (step, history, meta),
    each to a temporary name first: an interrupted save leaves the previous state whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    eqx.tree_serialise_leaves(tmp, (tree, jax.random.key_data(key)))
    sidecar, sidecar_tmp = _meta_path(path), _meta_path(tmp)
    payload = {
        "format": _FORMAT,
        "meta": meta,
        "step": step,
        "weights_bytes": tmp.stat().st_size,
        "history": {k: np.asarray(v, np.float64).tolist() for k, v in history.items()},
    }
    sidecar_tmp.write_text(json.dumps(payload))
    # The sidecar names the weights' size, so a weights file newer than its sidecar (a
    # kill between the two renames) is caught on load.
    os.replace(tmp, path)
    os.replace(sidecar_tmp, sidecar)


def load_train_state(
    path: Path, like: PyTree, meta: dict[str, Any]
) -> tuple[PyTree, PRNGKeyArray, int, dict[str, np.ndarray]]:
    """Reads a state saved by :func:`save_train_state` for the same `meta`.

    Args:
        path: the state file.
        like: a pytree of the state's structure and shapes (e.g. from `eqx.filter_eval_shape`).
        meta: what the state must have been saved for (config, data, key).

    Raises:
        CheckpointError: the state is unreadable, truncated, or of another fit.
    """
    path, sidecar = Path(path), _meta_path(path)
    fix = f"delete {path} and {sidecar} to start this fit again"
    try:
        payload = json.loads(sidecar.read_text())
        fmt, saved_meta, step = payload["format"], payload["meta"], int(payload["step"])
        history = {k: np.asarray(v, np.float32) for k, v in payload["history"].items()}
        n_bytes = int(payload["weights_bytes"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{sidecar}: unreadable training state ({e!r}); {fix}.") from e
    if fmt != _FORMAT:
        raise CheckpointError(f"{sidecar}: format {fmt!r}, expected {_FORMAT!r}; {fix}.")
    if json.loads(json.dumps(meta)) != saved_meta:
        raise CheckpointError(
            f"{path}: a training state of another fit (its config, data or key differ); {fix}."
        )
    if not path.is_file() or path.stat().st_size != n_bytes:
        raise CheckpointError(f"{path}: training state missing or truncated; {fix}.")
    key_like = jax.random.key_data(jax.random.key(0))
    try:
        tree, key_data = eqx.tree_deserialise_leaves(path, (like, key_like))
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read the training state ({e!r}); {fix}.") from e
    return tree, jax.random.wrap_key_data(key_data), step, history


def saved_step(path: Path) -> int:
    """The step a saved training state resumes from (0 when there is none, or when its
    metadata is unreadable: loading it then reports the damage with the fix)."""
    try:
        return int(json.loads(_meta_path(Path(path)).read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def clear_train_state(path: Path) -> None:
    """Removes a training state once its fit is saved as a model."""
    for p in (Path(path), _meta_path(Path(path))):
        p.unlink(missing_ok=True)


def save_model(path: Path, model: PyTree, meta: dict[str, Any]) -> None:
    """Writes a fitted model's leaves to `path` and `meta` (what it is, what it was fitted
    on) to `path.json`, each through a temporary name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    eqx.tree_serialise_leaves(tmp, model)
    payload = {"format": _FORMAT, "meta": meta, "weights_bytes": tmp.stat().st_size}
    _meta_path(tmp).write_text(json.dumps(payload))
    os.replace(tmp, path)
    os.replace(_meta_path(tmp), _meta_path(path))


def load_model(path: Path, like: PyTree, meta: dict[str, Any]) -> PyTree:
    """Reads a model saved by :func:`save_model` for the same `meta`.

    Raises:
        CheckpointError: missing, unreadable, truncated, or saved for something else.
    """
    path, sidecar = Path(path), _meta_path(Path(path))
    fix = f"delete {path} and {sidecar} to fit it again"
    try:
        payload = json.loads(sidecar.read_text())
        fmt, saved_meta, n_bytes = payload["format"], payload["meta"], payload["weights_bytes"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{sidecar}: unreadable model metadata ({e!r}); {fix}.") from e
    if fmt != _FORMAT or json.loads(json.dumps(meta)) != saved_meta:
        raise CheckpointError(f"{path}: saved for another config or data; {fix}.")
    if not path.is_file() or path.stat().st_size != n_bytes:
        raise CheckpointError(f"{path}: model file missing or truncated; {fix}.")
    try:
        return eqx.tree_deserialise_leaves(path, like)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read the model ({e!r}); {fix}.") from e
