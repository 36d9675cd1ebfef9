"""Runs one configured loop in a run directory, and resumes a killed one."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rqst.configs import (
    ConfigError,
    RunConfig,
    config_to_dict,
    fingerprint,
    load_config_file,
    not_fingerprinted,
)
from rqst.contract import check_domain
from rqst.domain import Domain
from rqst.errors import RqstError
from rqst.loop import RunResult, User, run_loop
from rqst.store import LabelStore
from rqst.users.registry import get_user_kind


class RunDirError(RqstError, RuntimeError):
    """The run directory holds another run (or a finished one)."""


def build_domain(config: RunConfig) -> Domain:
    """The Domain a run config describes (through the domain registry)."""
    from rqst.registry import get_domain

    return get_domain(config.domain_name).build(config)


def build_user(config: RunConfig, domain: Domain, store: LabelStore | None = None) -> User:
    """The User a run config names: its `user` kind's factory (rqst.users' table of kinds;
    `simulated`: the domain's simulated user).

    A user labelling by hand counts the run's queries (`query k of N`), starting after
    those already in `store`.
    """
    return get_user_kind(config.user).make(config, domain, store)


def is_complete(run_dir: Path) -> bool:
    """Whether the run in `run_dir` finished (its `done.json` exists)."""
    return (run_dir / "done.json").exists()


def execute(
    config: RunConfig,
    *,
    resume: bool = False,
    user: User | None = None,
    domain: Domain | None = None,
) -> RunResult:
    """Runs (or resumes) the loop described by `config` in `config.run_dir`.

    Writes `config.json`, appends to `metrics.jsonl`, stores every label in
    `labels.sqlite` and, at the end, `labels.npz` (the labelled set) and `done.json`.

    Raises:
        RunDirError: the directory holds a run of another config, or a run and `resume`
            is False. Nothing in it is modified.
        DomainContractError: a member of the domain breaks its contract
            (`rqst.contract.check_domain`); nothing is written.
    """
    run_dir = Path(config.run_dir)
    config_path = run_dir / "config.json"
    fp = fingerprint(config)
    if config_path.exists():
        existing = load_config_file(config_path)
        if fingerprint(existing) != fp:
            changed = ", ".join(config_diff(existing, config)[:4]) or "the domain"
            raise RunDirError(
                f"{run_dir} holds a run of a different config ({changed}). Continue that "
                f"run with `rqst run --resume {run_dir}`, or give this one another "
                "--run-dir. Nothing was changed."
            )
        if not resume:
            raise RunDirError(
                f"{run_dir} already holds this run. Continue it with "
                f"`rqst run --resume {run_dir}`, or choose another --run-dir."
            )
    # The domain (data, cached models) is built and its contract checked before anything
    # is written, so bad data or a member of the wrong shape leaves no half-made run
    # directory behind.
    domain = domain or build_domain(config)
    check_domain(domain, length=config.loop.synthesis.length, seed=config.loop.seed)
    if not config_path.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        config_path.write_text(json.dumps(config_to_dict(config), indent=2) + "\n")
    store = LabelStore(run_dir / "labels.sqlite", fp)
    user = user or build_user(config, domain, store)
    try:
        result = run_loop(
            domain,
            config.method,
            config.loop,
            store=store,
            metrics_path=run_dir / "metrics.jsonl",
            user=user,
            progress=config.progress,
            extra={"method": config.method.label, "seed": config.loop.seed},
        )
        data = result.data
        np.savez(
            run_dir / "labels.npz",
            features=data.features,
            embeds=data.embeds,
            labels=data.labels,
            traj_ids=data.traj_ids,
        )
        (run_dir / "done.json").write_text(json.dumps(result.records[-1], indent=2) + "\n")
    except BaseException:
        user.close(finished=False)
        raise
    user.close(finished=True)  # once the results are written: a page says where they are
    return result


def resume(
    run_dir: Path,
    *,
    progress: bool | None = None,
    user: User | None = None,
    options: Mapping[str, Any] | None = None,
) -> RunResult:
    """Continues the run in `run_dir` from its config.json and label store.

    Args:
        run_dir: the run directory.
        progress: show the progress line (None: as the run was started).
        user: who labels (None: as `config.user` says).
        options: other run-config fields to change, only those that are not part of the
            fingerprint (`user`, `hints`, `progress`): e.g. a simulated run finished by hand.

    Raises:
        ConfigError: an option that would change the run's results.
    """
    config = load_config_file(Path(run_dir) / "config.json")
    changes: dict[str, Any] = dict(options or {})
    allowed = [k for k in not_fingerprinted(type(config)) if k != "run_dir"]
    bad = sorted(set(changes) - set(allowed))
    if bad:
        raise ConfigError(
            f"{bad} cannot change on resume: they change the run's results. Only {allowed} "
            "may; start a new run with `rqst run DOMAIN ...` for anything else."
        )
    if progress is not None:
        changes["progress"] = progress
    config = replace(config, run_dir=Path(run_dir), **changes)
    return execute(config, resume=True, user=user)


def config_diff(old: Any, new: Any) -> list[str]:
    """The fingerprinted fields that differ between two run configs, as `key: old → new`."""
    a = _flatten(config_to_dict(old))
    b = _flatten(config_to_dict(new))
    out = []
    shown = not_fingerprinted(type(new))
    for key in sorted(set(a) | set(b)):
        if key.split(".")[0] in shown or a.get(key) == b.get(key):
            continue
        out.append(f"{key}: {a.get(key, '-')} → {b.get(key, '-')}")
    return out


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out
