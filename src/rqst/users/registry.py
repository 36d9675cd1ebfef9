"""The one table of user kinds: who answers a run's queries, by the name `--user` gives.

rqst's own kinds are in :data:`BUILTIN` (`simulated`, `terminal`, `web`). A researcher
adds one in a process with :func:`register_user_kind`; an installed package adds one for
the command line too through the `rqst.users` entry-point group::

    # in the other package's pyproject.toml
    [project.entry-points."rqst.users"]
    replay = "rqst_replay:KIND"

The entry point names a :class:`UserKind` (or a function of no arguments returning one).
A kind's factory imports what it needs (a web server, a terminal prompt) when it is
called, so listing the kinds, and checking a config's `user` against them, costs nothing.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from rqst.domain import Domain
from rqst.errors import ConfigError
from rqst.loop import SimulatedUser, User
from rqst.plugins import entry_point_origin, load_plugin
from rqst.store import LabelStore
from rqst.types import COMPARISON_ANSWERS

ENTRY_POINT_GROUP = "rqst.users"


@dataclass(frozen=True)
class UserKind:
    """One kind of user.

    Attributes:
        summary: one line saying who answers.
        make: `make(config, domain, store) -> User`: the user of one run, from its run
            config (a `rqst.configs.RunConfig`), its built domain, and its label store (None
            outside a run directory; it holds the labels given before a resume).
    """

    summary: str
    make: Callable[[Any, Domain, LabelStore | None], User]


class UserKindError(ConfigError):
    """An unknown kind of user, or a package's kind that does not load."""


def _simulated(config: Any, domain: Domain, store: LabelStore | None) -> User:
    del store
    return SimulatedUser(domain, config.labeller, seed=config.loop.seed)


def _counts(config: Any, domain: Domain, store: LabelStore | None) -> tuple[int, int | None]:
    """(queries already answered in `store`, queries in the whole run), for `query k of N`.

    A comparison is one query and costs one answer of the budget; with both kinds of
    feedback the run's number of queries is not shown (None)."""
    feedback = config.method.feedback
    if feedback == "comparisons":
        return (store.count() if store is not None else 0), config.loop.budget
    rqst = config.method.name == "rqst"
    length = config.loop.synthesis.length if rqst else domain.baseline_length
    if feedback == "both":
        if store is None:
            return 0, None
        queries = sum(1 for it, _, _, _ in store.records() if it >= 0)
        return queries + len(store.comparison_records()), None
    done = store.count() // length if store is not None else 0
    return done, config.loop.budget // length


def _note_labeller(config: Any) -> None:
    if not config.labeller.perfect:
        print(
            f"note: --labeller ({config.labeller.label}) shapes the simulated user's answers; "
            f"a person labelling (--user {config.user}) answers as they see fit.",
            file=sys.stderr,
        )


def _terminal(config: Any, domain: Domain, store: LabelStore | None) -> User:
    from rqst.users.terminal import TerminalUser

    _note_labeller(config)
    first, total = _counts(config, domain, store)
    return TerminalUser(
        domain.class_names,
        lambda query, t: domain.describe_transition(query, t, hints=config.hints),
        describe_pair=lambda pair: domain.describe_pair(pair, hints=config.hints),
        first=first,
        total=total,
    )


def _web(config: Any, domain: Domain, store: LabelStore | None) -> User:
    from rqst.users.web import HISTORY, View, WebUser

    _note_labeller(config)
    first, total = _counts(config, domain, store)
    asked: list[tuple[tuple[int, int], list[int] | str]] = []
    if store is not None:
        asked = [((it, slot), lab.tolist()) for it, slot, _, lab in store.records() if it >= 0]
        compared = store.comparison_records()
        if compared:  # a comparison's answer is shown as a word (`A`, `equal`, ...)
            asked += [((it, slot), COMPARISON_ANSWERS[a]) for it, slot, _, a, _ in compared]
            asked.sort(key=lambda answer: answer[0])
    return WebUser(
        View.of(domain, hints=config.hints),
        first=first,
        total=total,
        host=config.host,
        port=config.port,
        browser=config.browser,
        run_dir=config.run_dir,
        history=[(n, answer) for n, (_, answer) in enumerate(asked, 1)][-HISTORY:],
    )


BUILTIN: dict[str, UserKind] = {
    "simulated": UserKind(
        "the domain's simulated user (its `true_labels`), shaped by --labeller", _simulated
    ),
    "terminal": UserKind("you, at a prompt in this terminal", _terminal),
    "web": UserKind("you, in a browser (a local web app)", _web),
}
"""rqst's own kinds of user, by name."""

_EXTRA: dict[str, UserKind] = {}


def register_user_kind(name: str, kind: UserKind) -> None:
    """Adds a kind of user in this process, selectable as `user=name` (`--user name`).

    Raises:
        ValueError: the name is taken (by rqst, an earlier registration or a package's
            entry point).
        TypeError: `kind` is not a UserKind.
    """
    if not isinstance(kind, UserKind):
        raise TypeError(f"register_user_kind: kind must be a UserKind, got {type(kind).__name__}.")
    if name in user_kind_names():
        raise ValueError(
            f"register_user_kind: a user kind {name!r} exists already; choose another name "
            f"(taken: {user_kind_names()})."
        )
    _EXTRA[name] = kind


def unregister_user_kind(name: str) -> None:
    """Removes a kind added by :func:`register_user_kind` (rqst's own stay).

    Raises:
        ValueError: no kind of that name was registered.
    """
    if name not in _EXTRA:
        raise ValueError(f"unregister_user_kind: {name!r} was not registered in this process.")
    del _EXTRA[name]


def _entry_points() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def user_kind_names() -> list[str]:
    """Every kind of user that can be asked for, rqst's own, registered and installed
    packages', sorted (nothing is imported)."""
    return sorted({*BUILTIN, *_EXTRA, *_entry_points()})


def check_user_kind(name: str) -> None:
    """Raises UserKindError, naming the kinds, unless `name` is one (nothing is loaded;
    installed packages are looked at only for a name that is not rqst's or registered)."""
    if name not in BUILTIN and name not in _EXTRA and name not in _entry_points():
        raise _unknown(name)


def _unknown(name: str) -> UserKindError:
    return UserKindError(
        f"Unknown user {name!r}; choose one of {user_kind_names()}. A kind is added with "
        f"rqst.users.register_user_kind or the {ENTRY_POINT_GROUP!r} entry-point group "
        "(see the README, 'Add a kind of user')."
    )


def get_user_kind(name: str) -> UserKind:
    """The named kind of user (a package's is imported now).

    Raises:
        UserKindError: the name is unknown (listing the known ones), or its package fails
            to load or does not provide a UserKind.
    """
    if name in BUILTIN:
        return BUILTIN[name]
    if name in _EXTRA:
        return _EXTRA[name]
    ep = _entry_points().get(name)
    if ep is None:
        raise _unknown(name)
    kind = load_plugin(
        ep.load,
        UserKind,
        what=f"User kind {name!r}",
        origin=entry_point_origin(ep),
        public="rqst.users.UserKind",
        error=UserKindError,
    )
    return kind
