"""Runs one configured loop in a run directory, and resumes a killed one."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import jax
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
from rqst.generative.checkpoint import CheckpointError
from rqst.loop import Evaluation, RunResult, User, run_loop
from rqst.results import read_metrics
from rqst.reward.checkpoint import load_ensemble, save_ensemble, sidecar_path, skeleton_meta
from rqst.store import LabelStore
from rqst.tblog import TB_DIR, TensorBoardLog, require_tensorboardx
from rqst.types import LabelledSet
from rqst.users.registry import get_user_kind

REWARD_FILE = "reward.eqx"
"""The run's final reward model (its metadata beside it, `reward.eqx.json`)."""
CHECKPOINTS = "checkpoints"
"""The reward model of every evaluation, `checkpoints/reward-<n_queries>.eqx`."""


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


def checkpoint_path(run_dir: Path, n_queries: int) -> Path:
    """Where the reward model evaluated at `n_queries` is saved."""
    return Path(run_dir) / CHECKPOINTS / f"reward-{n_queries}.eqx"


def stored_result(run_dir: Path) -> RunResult:
    """A finished run's result as its files hold it (metrics.jsonl, labels.npz and
    reward.eqx), read without writing anything.

    Raises:
        CheckpointError: the run has no readable reward.eqx (the message says how to get it).
    """
    run_dir = Path(run_dir)
    ensemble, _ = load_ensemble(run_dir / REWARD_FILE, reward_fix(run_dir))
    records = sorted(read_metrics(run_dir / "metrics.jsonl"), key=lambda r: r["n_queries"])
    return RunResult(records=records, ensemble=ensemble, data=stored_labels(run_dir))


def check_finished(config: RunConfig) -> dict[str, Any]:
    """The final record of the finished run in `config.run_dir`, once its label store and
    metrics.jsonl read whole (a damaged run is refused as a resume would refuse it);
    nothing is written.

    Raises:
        StoreError: a damaged label store, or one of another run.
        ResultsError: a damaged metrics.jsonl.
    """
    run_dir = Path(config.run_dir)
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    store.verify(len(config.class_names))
    return max(read_metrics(run_dir / "metrics.jsonl"), key=lambda r: r["n_queries"])


def stored_labels(run_dir: Path) -> LabelledSet:
    """The labelled set a finished run ended with (its labels.npz)."""
    with np.load(Path(run_dir) / "labels.npz") as z:
        return LabelledSet(z["features"], z["embeds"], z["labels"], z["traj_ids"])


def reward_fix(run_dir: Path) -> str:
    """What to do about a finished run's damaged reward.eqx: the replay saves it again."""
    path = Path(run_dir) / REWARD_FILE
    return (
        f"delete {path} and {sidecar_path(path)}, then `rqst run --resume {run_dir}` replays "
        "the run's stored labels (asking nothing) and saves it again"
    )


def has_reward_model(run_dir: Path) -> bool:
    """Whether a finished run holds its final reward model (runs finished by an earlier
    rqst, which did not save it, do not)."""
    return (Path(run_dir) / REWARD_FILE).is_file()


def execute(
    config: RunConfig,
    *,
    resume: bool = False,
    user: User | None = None,
    domain: Domain | None = None,
) -> RunResult:
    """Runs (or resumes) the loop described by `config` in `config.run_dir`.

    Writes `config.json`, appends to `metrics.jsonl`, stores every label in
    `labels.sqlite`, saves the reward model of each evaluation in `checkpoints/` and, at
    the end, `reward.eqx` (the final reward model), `labels.npz` (the labelled set) and
    `done.json`; with `config.log == "tensorboard"`, each record in `tb/` too. Resuming a
    finished run that holds its reward model reads its result and writes nothing.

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
        if is_complete(run_dir) and has_reward_model(run_dir):
            check_finished(config)
            if user is not None:
                user.close(finished=True)
            return stored_result(run_dir)
    if config.log == "tensorboard":
        require_tensorboardx()  # missing, it stops the run before anything is written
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
    saver = _RewardSaver(config, domain, fp)
    log = None
    try:
        if config.log == "tensorboard":
            log = TensorBoardLog(run_dir / TB_DIR)
            if (run_dir / "metrics.jsonl").exists():  # points of an earlier process, if missing
                for record in read_metrics(run_dir / "metrics.jsonl"):
                    log.write(record)
        result = run_loop(
            domain,
            config.method,
            config.loop,
            store=store,
            metrics_path=run_dir / "metrics.jsonl",
            user=user,
            progress=config.progress,
            extra={"method": config.method.label, "seed": config.loop.seed},
            on_record=None if log is None else log.write,
            on_evaluation=saver.save,
        )
        saver.save_final()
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
    finally:
        if log is not None:
            log.close()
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


class _RewardSaver:
    """Saves the reward model of each evaluation of a run (a replayed one only where its
    file is missing: the replay fitted the same model), and the last as reward.eqx."""

    def __init__(self, config: RunConfig, domain: Domain, fp: str) -> None:
        self.run_dir = Path(config.run_dir)
        skeleton = skeleton_meta(
            config.loop.ensemble,
            domain.feature_dim,
            domain.n_classes,
            config.method.prior_scale,
            comparisons=config.method.feedback != "labels",
        )
        self.base = {
            "domain": config.domain_name,
            "fingerprint": fp,
            "class_names": list(domain.class_names),
            "class_rewards": np.asarray(domain.class_rewards, np.float64).tolist(),
            "ensemble": skeleton,
        }
        self.last: Evaluation | None = None

    def meta(self, ev: Evaluation) -> dict[str, Any]:
        record = ev.record
        return {
            **self.base,
            "n_queries": int(record["n_queries"]),
            "n_labels": int(record["n_labels"]),
            "iteration": int(record["iteration"]),
            "eval_key": np.asarray(jax.random.key_data(ev.key)).tolist(),
        }

    def save(self, ev: Evaluation) -> None:
        self.last = ev
        path = checkpoint_path(self.run_dir, int(ev.record["n_queries"]))
        if not ev.replayed or not path.exists():
            save_ensemble(path, ev.ensemble, self.meta(ev))

    def save_final(self) -> None:
        if self.last is None:
            raise CheckpointError(f"{self.run_dir}: the run ended without an evaluation.")
        save_ensemble(self.run_dir / REWARD_FILE, self.last.ensemble, self.meta(self.last))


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
