"""Runs one configured loop in a run directory, and resumes a killed one."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rqst.configs import ConfigError, config_to_dict, fingerprint, load_config_file
from rqst.domains.base import Domain
from rqst.loop import RunResult, User, run_loop
from rqst.store import LabelStore


class RunDirError(RuntimeError):
    """The run directory holds another run (or a finished one)."""


def build_domain(config: Any) -> Domain:
    """The Domain a run config describes."""
    if config.domain_name == "nav":
        from rqst.domains.nav.domain import NavDomain

        return NavDomain(config.nav, config.evaluation)
    builder = DOMAIN_BUILDERS.get(config.domain_name)
    if builder is None:
        raise ConfigError(f"No domain builder registered for {config.domain_name!r}.")
    return builder(config)


DOMAIN_BUILDERS: dict[str, Any] = {}
"""Domain name → `build(run_config) -> Domain`, for domains other than nav."""


def build_user(config: Any, domain: Domain) -> User | None:
    """The User a run config names (None: the domain's simulated user)."""
    if getattr(config, "user", "simulated") == "terminal":
        from rqst.users.terminal import TerminalUser

        return TerminalUser(domain.class_names, domain.describe_transition)
    return None


def is_complete(run_dir: Path) -> bool:
    """Whether the run in `run_dir` finished (its `done.json` exists)."""
    return (run_dir / "done.json").exists()


def execute(
    config: Any,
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
    """
    run_dir = Path(config.run_dir)
    config_path = run_dir / "config.json"
    fp = fingerprint(config)
    if config_path.exists():
        existing = load_config_file(config_path)
        if fingerprint(existing) != fp:
            raise RunDirError(
                f"{run_dir} holds a run of a different config (fingerprint "
                f"{fingerprint(existing)}, this one {fp}). Resume it with "
                f"`rqst run --resume {run_dir}`, or choose another --run-dir. Nothing was changed."
            )
        if not resume:
            raise RunDirError(
                f"{run_dir} already holds this run. Pass --resume to continue it, or choose "
                "another --run-dir."
            )
    # The domain (data, cached models) is built before anything is written, so bad data
    # leaves no half-made run directory behind.
    domain = domain or build_domain(config)
    if not config_path.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        config_path.write_text(json.dumps(config_to_dict(config), indent=2) + "\n")
    store = LabelStore(run_dir / "labels.sqlite", fp)
    user = user or build_user(config, domain)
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
    return result


def resume(run_dir: Path, *, progress: bool | None = None, user: User | None = None) -> RunResult:
    """Continues the run in `run_dir` from its config.json and label store."""
    config = load_config_file(Path(run_dir) / "config.json")
    config = replace(config, run_dir=Path(run_dir))
    if progress is not None:
        config = replace(config, progress=progress)
    return execute(config, resume=True, user=user)
