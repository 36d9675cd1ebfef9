"""The one registry of domains: name → lazy loader.

rqst's own domains are listed in :data:`BUILTIN`; any installed package can add one
through the `rqst.domains` entry-point group, without editing rqst::

    # in the other package's pyproject.toml
    [project.entry-points."rqst.domains"]
    line = "rqst_line:SPEC"

The entry point names a :class:`DomainSpec` (or a function of no arguments returning
one). Nothing is imported until a domain is asked for by name, so `rqst --help` stays
fast and a broken third-party domain only fails when it is used.

Commands of the form `rqst NAME ...` (rqst's own, a domain's like `rqst vae`, or another
package's through the `rqst.commands` group) are :class:`Command` entries of one table,
each naming the function that runs it as `module:function`, imported only when it runs.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rqst.errors import ConfigError
from rqst.plugins import entry_point_origin, load_plugin

if TYPE_CHECKING:
    from rqst.domain import Domain
    from rqst.experiments.spec import Experiment

ENTRY_POINT_GROUP = "rqst.domains"
COMMAND_GROUP = "rqst.commands"

BUILTIN: dict[str, str] = {
    "nav": "rqst.domains.nav.run:SPEC",
    "mnist": "rqst.domains.mnist.run:SPEC",
    "carracing": "rqst.domains.carracing.run:SPEC",
    "gym": "rqst.domains.gym.run:SPEC",
}
"""rqst's own domains: name → `module:attribute` of their DomainSpec."""


@dataclass(frozen=True)
class Command:
    """A command, `rqst NAME ...`.

    Attributes:
        usage: what follows the name in `rqst --help` (e.g. `fit|show [options]`).
        summary: one line saying what it does.
        run: `run(argv) -> exit status`, argv after the name, or where that function is
            (`module:function`), imported only when the command runs, so listing the
            commands imports nothing.
    """

    usage: str
    summary: str
    run: str | Callable[[list[str]], int]

    def __call__(self, argv: list[str]) -> int:
        run = _import_target(self.run) if isinstance(self.run, str) else self.run
        return run(argv)


BUILTIN_COMMANDS: dict[str, Command] = {
    "vae": Command(
        "fit|show [options]",
        "fit (once, cached) or inspect MNIST's VAE: a PNG of reconstructions and prior samples",
        "rqst.domains.mnist.cli:main",
    ),
    "carracing": Command(
        "STEP [opts]",
        "Car Racing: prepare the world model, collect labelled episodes, score the scripted "
        "drivers (`rqst carracing --help`)",
        "rqst.domains.carracing.cli:main",
    ),
}
"""The built-in domains' own commands (rqst's general ones are `rqst.cli.COMMANDS`)."""


@dataclass(frozen=True)
class DomainSpec:
    """Everything the command line needs to know about one domain. What the domain says
    of itself (its name, classes, metrics) is declared once, on its Domain class (the run
    config's `domain_class`), and read from there.

    Attributes:
        run_config: its run-config class (a `rqst.configs.RunConfig` subclass naming its
            Domain class in `domain_class`).
        build: `build(run_config) -> Domain`.
        summary: one line for `rqst --help`.
        experiments: its named experiments (`rqst experiment NAME`).
        run_figures: `run_figures(run_dir) -> [png paths]`, the domain's own figures of
            one run (e.g. where its queries went), drawn by `rqst plot RUN_DIR`.

    A domain's own commands (`rqst vae`) are entries of the command table
    (:data:`BUILTIN_COMMANDS`, or the `rqst.commands` entry-point group), so that
    `rqst --help` lists them without importing the domain.
    """

    run_config: type[Any]
    build: Callable[[Any], Domain]
    summary: str = ""
    experiments: tuple[Experiment, ...] = ()
    run_figures: Callable[[Path], list[Path]] | None = None

    def __post_init__(self) -> None:
        # Each experiment runs on this domain: its name is filled in here, not typed twice.
        name = getattr(getattr(self.run_config, "domain_class", None), "name", None)
        if name is None:
            return  # `get_domain` names what is missing
        for exp in self.experiments:
            if exp.domain not in ("", name):
                raise ValueError(
                    f"Experiment {exp.name!r} of domain {name!r} names {exp.domain!r}."
                )
        experiments = tuple(dataclasses.replace(e, domain=name) for e in self.experiments)
        object.__setattr__(self, "experiments", experiments)

    @property
    def domain_class(self) -> type[Domain]:
        """The Domain class, where the domain declares what it is."""
        return self.run_config.domain_class

    @property
    def name(self) -> str:
        """What `rqst run NAME` and `config.json`'s `domain` say."""
        return self.domain_class.name

    @property
    def class_names(self) -> tuple[str, ...]:
        """Its label classes in index order (`rqst labels export` names them)."""
        return tuple(self.domain_class.class_names)

    @property
    def metric_names(self) -> Mapping[str, str]:
        """Readable names of its metrics, for figures."""
        return self.domain_class.metric_names


class DomainRegistryError(ConfigError):
    """An unknown domain name, or a domain package that does not load."""


_EXTRA: dict[str, Callable[[], Any]] = {}
_LOADED: dict[str, DomainSpec] = {}


def register_domain(name: str, loader: Callable[[], Any] | DomainSpec) -> None:
    """Adds a domain in this process (entry points are the way for installed packages)."""
    _EXTRA[name] = loader if callable(loader) else (lambda: loader)
    _LOADED.pop(name, None)


def _import_target(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def _loaders() -> dict[str, tuple[str, Callable[[], Any]]]:
    """name → (where it comes from, loader); rqst's own names cannot be overridden."""
    loaders: dict[str, tuple[str, Callable[[], Any]]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        origin = entry_point_origin(ep)
        loaders[ep.name] = (origin, ep.load)
    for name, loader in _EXTRA.items():
        loaders[name] = (f"register_domain({name!r})", loader)
    for name, target in BUILTIN.items():
        loaders[name] = (target, functools.partial(_import_target, target))
    return loaders


def domain_names() -> list[str]:
    """Every domain that can be asked for, rqst's own and installed packages', sorted."""
    return sorted(_loaders())


def get_domain(name: str) -> DomainSpec:
    """The named domain's spec, imported on first use.

    Raises:
        DomainRegistryError: the name is unknown (listing the known ones), or its package
            fails to load or does not provide a valid DomainSpec.
    """
    if name in _LOADED:
        return _LOADED[name]
    loaders = _loaders()
    if name not in loaders:
        raise DomainRegistryError(
            f"Unknown domain {name!r}; choose one of {sorted(loaders)}. A package adds a "
            f"domain through the {ENTRY_POINT_GROUP!r} entry-point group (see the README)."
        )
    origin, loader = loaders[name]
    spec = load_plugin(
        loader,
        DomainSpec,
        what=f"Domain {name!r}",
        origin=origin,
        public="rqst.registry.DomainSpec",
        error=DomainRegistryError,
    )
    from rqst.domain import Domain

    domain_class = getattr(spec.run_config, "domain_class", None)
    if not (isinstance(domain_class, type) and issubclass(domain_class, Domain)):
        raise DomainRegistryError(
            f"Domain {name!r} ({origin}): its run config {spec.run_config.__name__} names no "
            "Domain class; set `domain_class: ClassVar = YourDomain` on it."
        )
    if spec.name != name:
        raise DomainRegistryError(
            f"Domain {name!r} ({origin}) calls itself {spec.name!r} (its Domain class's "
            "`name`); the two names must agree."
        )
    _LOADED[name] = spec
    return spec


def loadable_domains() -> tuple[list[DomainSpec], dict[str, str]]:
    """Every domain that loads, and those that fail to (name → error), so one broken
    package hides nothing of the others."""
    specs: list[DomainSpec] = []
    broken: dict[str, str] = {}
    for name in domain_names():
        try:
            specs.append(get_domain(name))
        except DomainRegistryError as err:
            broken[name] = str(err)
    return specs, broken


def all_experiments() -> tuple[dict[str, Experiment], dict[str, str]]:
    """Every loadable domain's experiments by name, and the domains that failed to load
    (name → error), so one broken package does not hide the others' experiments."""
    specs, broken = loadable_domains()
    return {exp.name: exp for spec in specs for exp in spec.experiments}, broken


def domain_commands() -> dict[str, Command]:
    """The commands domains add (`rqst NAME ...`): the built-in domains', then each
    installed package's (a `rqst.commands` entry point naming a :class:`Command`; its
    module is imported to list it, so it should import little at its top). One that fails
    to load is listed with its error, and hides none of the others."""
    commands = dict(BUILTIN_COMMANDS)
    for ep in entry_points(group=COMMAND_GROUP):
        if ep.name in commands:
            continue
        try:
            commands[ep.name] = load_plugin(
                ep.load,
                Command,
                what=f"Command {ep.name!r}",
                origin=entry_point_origin(ep),
                public="rqst.registry.Command",
                error=DomainRegistryError,
            )
        except DomainRegistryError as err:
            commands[ep.name] = Command("", f"(fails to load: {err})", _refuse(err))
    return commands


def _refuse(err: DomainRegistryError) -> Callable[[list[str]], int]:
    """A command that did not load: running it raises why (the command line prints it)."""

    def run(argv: list[str]) -> int:
        raise err

    return run
