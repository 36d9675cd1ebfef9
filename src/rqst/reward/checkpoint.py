"""A fitted reward ensemble on disk: its leaves (Equinox serialisation) and, beside them,
a JSON sidecar holding what rebuilds its skeleton (the ensemble's config, input size and
classes) and what the caller adds (the run's class names and rewards, the evaluation
key, ...). Both are written through temporary names, so a kill leaves the previous file
whole, and the sidecar names the weights' size, so a weights file newer than its sidecar
is caught on load."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import equinox as eqx
import jax

from rqst.generative.checkpoint import CheckpointError
from rqst.reward.ensemble import EnsembleConfig, RewardEnsemble, init_ensemble

FORMAT = "rqst-reward-v1"
"""The format of a saved reward model; a sidecar of another is refused."""


def sidecar_path(path: Path) -> Path:
    """Where the metadata of the model at `path` is kept (`reward.eqx` → `reward.eqx.json`)."""
    return Path(f"{os.fspath(path)}.json")


def skeleton_meta(
    config: EnsembleConfig,
    in_dim: int,
    n_classes: int,
    prior_scale: float,
    comparisons: bool = False,
) -> dict[str, Any]:
    """What rebuilds the ensemble's skeleton: its config, input size, classes and β, and
    (only where it was fitted on comparisons, so a model of labels is saved as before)
    that it holds Bradley–Terry scales."""
    meta = {
        "config": dataclasses.asdict(config),
        "in_dim": int(in_dim),
        "n_classes": int(n_classes),
        "prior_scale": float(prior_scale),
    }
    if comparisons:
        meta["comparisons"] = True
    return meta


def save_ensemble(path: Path, ens: RewardEnsemble, meta: dict[str, Any]) -> None:
    """Writes `ens`'s leaves to `path` and `meta` (which must hold `ensemble`, from
    :func:`skeleton_meta`) to its sidecar, each to a temporary name first."""
    if "ensemble" not in meta:
        raise ValueError("save_ensemble needs meta['ensemble'] (see skeleton_meta).")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    eqx.tree_serialise_leaves(tmp, ens)
    payload = {"format": FORMAT, **meta, "weights_bytes": tmp.stat().st_size}
    sidecar_tmp = sidecar_path(tmp)
    sidecar_tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, path)
    os.replace(sidecar_tmp, sidecar_path(path))


def read_meta(path: Path, fix: str) -> dict[str, Any]:
    """The sidecar of the model at `path`, checked for its format.

    Raises:
        CheckpointError: no sidecar, or one that is unreadable or of another format
            (the message names the file and `fix`).
    """
    sidecar = sidecar_path(Path(path))
    try:
        meta = json.loads(sidecar.read_text())
        fmt = meta["format"]
    except FileNotFoundError as e:
        raise CheckpointError(f"{sidecar} is missing; {fix}.") from e
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{sidecar}: unreadable reward-model metadata ({e!r}); {fix}.") from e
    if fmt != FORMAT:
        raise CheckpointError(
            f"{sidecar}: format {fmt!r}, expected {FORMAT!r} (written by another rqst "
            f"version); {fix}."
        )
    return meta


def load_ensemble(path: Path, fix: str) -> tuple[RewardEnsemble, dict[str, Any]]:
    """Reads a model saved by :func:`save_ensemble`: the ensemble, rebuilt from its
    sidecar's skeleton, and the sidecar.

    Args:
        path: the model file (`reward.eqx`).
        fix: what the caller should do if it cannot be read (ends every message).

    Raises:
        CheckpointError: missing, unreadable, truncated, or of another shape.
    """
    path = Path(path)
    meta = read_meta(path, fix)
    try:
        skel = meta["ensemble"]
        config = EnsembleConfig(**{**skel["config"], "hidden": tuple(skel["config"]["hidden"])})
        in_dim, n_classes = int(skel["in_dim"]), int(skel["n_classes"])
        prior_scale = float(skel["prior_scale"])
        comparisons = bool(skel.get("comparisons", False))
        n_bytes = int(meta["weights_bytes"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(
            f"{sidecar_path(path)}: the ensemble's shape is missing or invalid ({e!r}); {fix}."
        ) from e
    if not path.is_file():
        raise CheckpointError(f"{path} is missing; {fix}.")
    if path.stat().st_size != n_bytes:
        raise CheckpointError(
            f"{path} has {path.stat().st_size} bytes, its metadata says {n_bytes} (truncated, "
            f"or of another model); {fix}."
        )
    like = eqx.filter_eval_shape(
        init_ensemble,
        in_dim,
        n_classes,
        config,
        key=jax.random.key(0),
        prior_scale=prior_scale,
        comparisons=comparisons,
    )
    try:
        ens = eqx.tree_deserialise_leaves(path, like)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read the reward model ({e!r}); {fix}.") from e
    return ens, meta
