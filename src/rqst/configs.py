"""Run configurations, their JSON form and fingerprints.

A run is described by one frozen dataclass per domain (domain settings, evaluation,
method, loop). It is written to `config.json` in the run directory; its fingerprint
(a hash of everything that changes results) guards the run directory and label store.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Self

import tyro

from rqst.domain import Domain
from rqst.errors import ConfigError as ConfigError  # raised here; defined for every layer
from rqst.fields import LATER, at_later_default
from rqst.loop import LoopConfig, MethodConfig
from rqst.loop.labeller import LabellerConfig
from rqst.registry import get_domain
from rqst.users.registry import check_user_kind

RESULTS_VERSION = 3
"""Raised whenever the same config gives different results (2: Algorithm 1's order,
per-member minibatches, carried optimiser state, the planner; 3: agents plan on R̂ at the
labelled data's class frequencies, Car Racing's world model, reward input and planner).
Part of every
fingerprint, so a run directory written by an earlier algorithm is refused on resume
instead of replayed into a mismatch."""


SHOWN = types.MappingProxyType({"fingerprint": False})
"""The metadata of a run-config field that changes where and how a run is shown or
labelled, never its results (`field(default=..., metadata=SHOWN)`): at any depth of a run
config it is left out of the fingerprint, by its declaration rather than by a list of
names, and a run config's own such fields may change on `rqst run --resume`."""


def not_fingerprinted(cls: type) -> tuple[str, ...]:
    """The fields of run-config class `cls` declared SHOWN, here or in a base class (a
    subclass that only changes such a field's default keeps it outside)."""
    shown = {
        name
        for base in cls.__mro__
        for name, f in getattr(base, "__dataclass_fields__", {}).items()
        if f.metadata.get("fingerprint") is False
    }
    return tuple(f.name for f in dataclasses.fields(cls) if f.name in shown)


@dataclass(frozen=True)
class RunConfig:
    """The fields every domain's run config shares; a domain subclasses it and adds its own.

    Class attributes a subclass sets: `domain_class` (its Domain class, which declares
    the domain's name, classes, metrics, baselines and default λs) and `method_class` (a
    MethodConfig subclass offering those methods as choices, with the domain's defaults).
    """

    domain_class: ClassVar[type[Domain]]
    method_class: ClassVar[type[MethodConfig]] = MethodConfig

    @property
    def domain_name(self) -> str:
        """The domain's registry name (its Domain class's `name`)."""
        return self.domain_class.name

    @property
    def class_names(self) -> tuple[str, ...]:
        """The label classes of this run, in index order: its Domain class's, unless the
        run's config names its own (the gym domain's `--gym.class-names`)."""
        return tuple(self.domain_class.class_names)

    @classmethod
    def load(cls, run_dir: Path) -> Self:
        """The run config in `run_dir`'s config.json, checked to be one of this class's.

        Raises:
            ConfigError: no valid config.json there, or one of another domain's run.
        """
        config = load_config_file(Path(run_dir) / "config.json")
        if not isinstance(config, cls):
            raise ConfigError(
                f"{run_dir} holds a {config.domain_name!r} run, not a "
                f"{cls.domain_class.name!r} one."
            )
        return config

    run_dir: Path = field(default=Path("runs/run"), metadata=SHOWN)
    """Where config.json, metrics.jsonl and labels.sqlite are written."""
    method: MethodConfig = field(default_factory=MethodConfig)
    """Where queries come from."""
    loop: LoopConfig = field(default_factory=LoopConfig)
    """Budget, schedule, ensemble and synthesis."""
    progress: bool = field(default=True, metadata=SHOWN)
    """Show a live progress line."""
    user: Annotated[str, tyro.conf.arg(metavar="KIND")] = field(default="simulated", metadata=SHOWN)
    """Who labels: `simulated` (the domain's simulated user), `terminal` (you, at a
    prompt), `web` (you, in a browser), or a kind added with
    `rqst.users.register_user_kind` or a package's `rqst.users` entry point (README, "Add
    a kind of user"). Not part of the fingerprint, so a run can be resumed by another
    kind."""
    labeller: LabellerConfig = field(default_factory=LabellerConfig, metadata=LATER)
    """`--user simulated`: how it departs from the true labeller (label noise, and "can't
    tell" far from real states); the default is the true labeller."""
    hints: bool = field(default=True, metadata=SHOWN)
    """Labelling by hand: show what the task knows beside each query (nav: the goal and
    trap); `--no-hints` shows the state alone. Not part of the fingerprint."""
    port: int = field(default=0, metadata=SHOWN)
    """`--user web`: the port of the labelling app (0: a free one)."""
    host: str = field(default="127.0.0.1", metadata=SHOWN)
    """`--user web`: the address it listens on. Anything but this machine's loopback lets
    others reach it (with the token) and prints a warning."""
    browser: bool = field(default=True, metadata=SHOWN)
    """`--user web`: open the page in a browser (`--no-browser`: only print its URL)."""
    log: Literal["none", "tensorboard"] = field(default="none", metadata=SHOWN)
    """Where every evaluation record goes besides metrics.jsonl: `tensorboard` writes
    each of its numbers to event files in RUN_DIR/tb (step: labelled queries; needs
    `pip install rqst[tensorboard]`). Not part of the fingerprint."""

    def __post_init__(self) -> None:
        # A method the domain does not offer, or a user of no known kind, fails here,
        # before any file is written, and λ per AF is made explicit so config.json records
        # the λ actually used.
        check_user_kind(self.user)
        offered = ("rqst", *self.domain_class.baseline_names)
        method = self.method_class.coerce(self.method, offered)
        method = method.resolve(self.domain_class.default_lams)
        refusal = self.domain_class.no_comparisons
        if method.feedback != "labels" and refusal:
            raise ConfigError(
                f"--method.feedback {method.feedback} asks a person to compare two "
                f"trajectories, but {refusal}"
            )
        self.loop.check_budget(method)
        object.__setattr__(self, "method", method)


def run_config_class(name: str) -> type[RunConfig]:
    """The run-config class of a registered domain.

    Raises:
        ConfigError: the domain is unknown or fails to load.
    """
    return get_domain(name).run_config


def to_jsonable(obj: Any) -> Any:
    """Dataclasses → dicts, tuples → lists, paths → strings, inf → "inf"."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


def from_jsonable(cls: Any, data: Any, where: str = "config") -> Any:
    """Rebuilds a (nested) dataclass from :func:`to_jsonable` output, checking keys and types."""
    origin = typing.get_origin(cls)
    if dataclasses.is_dataclass(cls):
        if not isinstance(data, dict):
            raise ConfigError(f"{where} must be a mapping, got {type(data).__name__}.")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(
                f"Unknown field(s) {unknown} in {where}; valid fields: {sorted(names)}."
            )
        kwargs = {k: from_jsonable(hints[k], v, f"{where}.{k}") for k, v in data.items()}
        try:
            return cls(**kwargs)  # type: ignore[operator]
        except (TypeError, ValueError) as err:
            raise ConfigError(f"Invalid {where}: {err}") from err
    if origin is tuple:
        args = typing.get_args(cls)
        if not isinstance(data, list | tuple):
            raise ConfigError(f"{where} must be a list, got {data!r}.")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(from_jsonable(args[0], v, where) for v in data)
        return tuple(from_jsonable(a, v, where) for a, v in zip(args, data, strict=False))
    if origin is typing.Literal:
        if data not in typing.get_args(cls):
            raise ConfigError(f"{where} must be one of {list(typing.get_args(cls))}, got {data!r}.")
        return data
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(cls):
            if arg is type(None) and data is None:
                return None
        for arg in typing.get_args(cls):
            if arg is not type(None):
                try:
                    return from_jsonable(arg, data, where)
                except ConfigError:
                    continue
        raise ConfigError(f"{where}: {data!r} fits none of {cls}.")
    if cls is Path:
        return Path(data)
    if cls is float:
        if isinstance(data, str) and data in ("inf", "-inf"):
            return float(data)
        if not isinstance(data, int | float) or isinstance(data, bool):
            raise ConfigError(f"{where} must be a number, got {data!r}.")
        return float(data)
    if cls is int:
        if not isinstance(data, int) or isinstance(data, bool):
            raise ConfigError(f"{where} must be an integer, got {data!r}.")
        return data
    if cls is bool:
        if not isinstance(data, bool):
            raise ConfigError(f"{where} must be true or false, got {data!r}.")
        return data
    if cls is str:
        if not isinstance(data, str):
            raise ConfigError(f"{where} must be a string, got {data!r}.")
        return data
    return data


def config_to_dict(config: RunConfig) -> dict[str, Any]:
    """The JSON form of a run config, with its domain name."""
    return {"domain": config.domain_name, **to_jsonable(config)}


def config_from_dict(data: dict[str, Any]) -> RunConfig:
    """Inverse of :func:`config_to_dict`.

    Raises:
        ConfigError: unknown domain, unknown field, wrong type or invalid value.
    """
    data = dict(data)
    name = data.pop("domain", None)
    if not isinstance(name, str):
        raise ConfigError(f"config must name its domain (a string), got {name!r}.")
    return from_jsonable(run_config_class(name), data)


def fingerprint(config: RunConfig) -> str:
    """A short hash of everything in a run config that changes results, and of the
    algorithm's version (:data:`RESULTS_VERSION`)."""
    data = {"domain": config.domain_name, **_fingerprinted(config)}
    for key in not_fingerprinted(type(config)):
        data.pop(key, None)
    text = json.dumps({"results_version": RESULTS_VERSION, **data}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _fingerprinted(obj: Any) -> Any:
    """:func:`to_jsonable` without the LATER options left at their defaults and without
    the fields declared SHOWN, at every depth."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: _fingerprinted(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if not at_later_default(f, getattr(obj, f.name))
            and f.metadata.get("fingerprint") is not False
        }
    if isinstance(obj, tuple | list):
        return [_fingerprinted(v) for v in obj]
    return to_jsonable(obj)


def load_config_file(path: Path) -> RunConfig:
    """Reads a config.json.

    Raises:
        ConfigError: if the file is missing, not JSON, or not a valid run config.
    """
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise ConfigError(f"No config.json in {path.parent}: is it a run directory?") from err
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path} is not valid JSON ({err}); fix or remove it.") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a JSON object.")
    return config_from_dict(data)
