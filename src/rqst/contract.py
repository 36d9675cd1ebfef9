"""The contract a domain signs: every member the loop reads, checked once, cheaply, before
a run writes anything.

A plug-in domain whose model's `features` return three numbers while `feature_dim` says
two would otherwise fail deep inside the first fit, in JAX, after its run directory was
made, with a traceback that never names the domain's file. `check_domain` calls each data
member once on real data (the initial data and their true labels), traces the generative
model's start state and query abstractly (`jax.eval_shape`: shapes and dtypes, nothing
compiled or run), and raises :class:`DomainContractError` naming the member, what was
declared and what came back, and the domain's class and file.
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any, NoReturn

import jax
import numpy as np

from rqst.domain import Domain
from rqst.errors import ConfigError
from rqst.generative.base import GenerativeModel, QueryTrajectory
from rqst.types import ABSTAIN, Query


class DomainContractError(ConfigError):
    """A domain member whose shape, dtype or value breaks what the loop relies on."""


def check_domain(domain: Domain, *, length: int = 1, seed: int = 0) -> None:
    """Checks every declared member of `domain` against one call on real data.

    Args:
        domain: the built domain.
        length: T of a synthesised query (`SynthesisConfig.length`).
        seed: the run's seed: the initial data are those the run will label (their key
            is the loop's), and the programs the calls compile are the run's own.

    Raises:
        DomainContractError: the first member that breaks the contract.
    """
    fail = _Failer(domain)
    n_classes = _check_declarations(domain, fail)
    feature_dim = domain.feature_dim
    k_data, _, k_start, k_query = jax.random.split(jax.random.key(seed), 4)  # as the loop's

    pairs = domain.initial_data(key=k_data)
    if not isinstance(pairs, Sequence) or not pairs:
        fail(
            "initial_data()",
            f"returned {_kind(pairs)}; declared a non-empty list of (Query, labels)",
        )
    embed_dim = None
    total = 0
    for i, pair in enumerate(pairs):
        where = f"initial_data()[{i}]"
        if not (isinstance(pair, tuple) and len(pair) == 2 and isinstance(pair[0], Query)):
            fail(where, f"is {_kind(pair)}; declared a (Query, labels) pair")
        query, labels = pair
        embed_dim = _check_arrays(
            fail, where, query.features, query.embeds, query.states, feature_dim, embed_dim
        )
        if query.segments is not None:
            _expect(fail, f"{where}.segments", np.asarray(query.segments), (query.length,), "[T]")
        _check_labels(fail, f"{where} labels", labels, query.length, n_classes)
        total += query.length
    if total > domain.max_initial_transitions:
        fail(
            "initial_data()",
            f"holds {total} transitions; max_initial_transitions declares at most "
            f"{domain.max_initial_transitions}",
        )
    first = pairs[0][0]
    _check_labels(
        fail, "true_labels(initial query)", domain.true_labels(first), first.length, n_classes
    )

    model = domain.model
    if not isinstance(model, GenerativeModel):
        fail("model", f"is {_kind(model)}; declared a rqst.generative.base.GenerativeModel")
    # The model's members are traced, never compiled or run: shapes and dtypes only.
    z0 = jax.eval_shape(lambda key: model.sample_start(key=key), k_start)
    if getattr(z0, "ndim", None) != 1 or np.dtype(z0.dtype).kind != "f":
        fail(
            f"model.sample_start() ({fail.model(model)})",
            f"is {_describe(z0)}; declared [z] floats",
        )
    for shooting in (False, True) if model.supports_shooting else (False,):
        how = "shooting" if shooting else "collocation"

        def trajectory(key: Any, z0: Any, shooting: bool = shooting) -> Any:
            params = model.init_query(z0, length, shooting, key=key)
            return model.query_trajectory(params, z0, shooting)

        traj = jax.eval_shape(trajectory, k_query, z0)
        where = f"model.query_trajectory() ({fail.model(model)}, {how}, T = {length})"
        if not isinstance(traj, QueryTrajectory):
            fail(where, f"returned {_kind(traj)}; declared a QueryTrajectory")
        _check_arrays(
            fail, where, traj.features, traj.embeds, traj.states, feature_dim, embed_dim,
            length=length,
        )  # fmt: skip
        _expect(fail, f"{where}.log_prob", traj.log_prob, (), "[] (a scalar)")
        _numbers(fail, f"{where}.log_prob", traj.log_prob, floats=True)


class _Failer:
    """Raises the contract error for a member, naming the domain's class and file."""

    def __init__(self, domain: Domain) -> None:
        self.file = _source(type(domain))
        self.where = f"{type(domain).__name__} ({self.file})"

    def model(self, model: Any) -> str:
        """The model's class, and its file where that is not the domain's."""
        file = _source(type(model))
        return type(model).__name__ + ("" if file == self.file else f" in {file}")

    def __call__(self, member: str, problem: str) -> NoReturn:
        raise DomainContractError(f"Domain {self.where}: {member} {problem}.")


def _source(cls: type) -> str:
    try:
        return inspect.getsourcefile(cls) or "?"
    except TypeError:  # a class of no file (built in, or made at run time)
        return "?"


def _check_declarations(domain: Domain, fail: _Failer) -> int:
    """The class attributes and properties; returns C."""
    names = domain.class_names
    if (
        not isinstance(names, tuple | list)
        or len(names) < 2
        or not all(isinstance(n, str) and n for n in names)
    ):
        fail("class_names", f"is {names!r}; declared a tuple of at least two names")
    n_classes = len(names)
    rewards = np.asarray(domain.class_rewards)
    if rewards.shape != (n_classes,) or rewards.dtype.kind not in "fiu":
        fail("class_rewards", f"is {_describe(rewards)}; declared [C] = [{n_classes}] numbers")
    if not np.all(np.isfinite(rewards)):
        fail("class_rewards", f"is {rewards.tolist()}; declared finite numbers")
    dim = domain.feature_dim
    if not isinstance(dim, int | np.integer) or isinstance(dim, bool) or dim < 1:
        fail("feature_dim", f"is {dim!r}; declared a positive int")
    bound = domain.max_initial_transitions
    if not isinstance(bound, int | np.integer) or isinstance(bound, bool) or bound < 1:
        fail("max_initial_transitions", f"is {bound!r}; declared a positive int")
    baselines = domain.baseline_names
    if (
        isinstance(baselines, str)
        or not isinstance(baselines, Sequence)
        or not all(isinstance(b, str) and b for b in baselines)
        or len(set(baselines)) != len(baselines)
        or "rqst" in baselines
    ):
        fail("baseline_names", f"is {baselines!r}; declared distinct names other than 'rqst'")
    if not isinstance(domain.headline_metric, str) or not domain.headline_metric:
        fail("headline_metric", f"is {domain.headline_metric!r}; declared a metric key")
    for attr in ("class_meanings", "default_lams", "metric_names"):
        if not isinstance(getattr(domain, attr), Mapping):
            fail(attr, f"is {_kind(getattr(domain, attr))}; declared a mapping")
    unknown = sorted(set(domain.class_meanings) - set(names))
    if unknown:
        fail("class_meanings", f"names {unknown}, which are not in class_names {list(names)}")
    for af, lam in domain.default_lams.items():
        if not isinstance(lam, numbers.Real) or math.isnan(lam) or lam < 0:
            fail(f"default_lams[{af!r}]", f"is {lam!r}; declared a λ >= 0 (or inf)")
    return n_classes


def _check_arrays(
    fail: _Failer,
    where: str,
    features: Any,
    embeds: Any,
    states: Any,
    feature_dim: int,
    embed_dim: int | None,
    *,
    length: int | None = None,
) -> int:
    """A query's features [T, d], embeds [T, e] (e as before, if known) and states
    (T or T + 1 rows), all numbers, finite where they are concrete; a traced query's
    features and embeds are floats (they are differentiated). Returns e."""
    traced = length is not None
    features, embeds, states = (_array(x) for x in (features, embeds, states))
    if length is None:
        if features.ndim != 2 or features.shape[0] < 1:
            fail(
                f"{where}.features", f"is {_describe(features)}; declared [T, feature_dim], T >= 1"
            )
        length = int(features.shape[0])
    t = length
    _expect(fail, f"{where}.features", features, (t, feature_dim), "[T, feature_dim]")
    _numbers(fail, f"{where}.features", features, floats=traced)
    if embeds.ndim != 2 or embeds.shape[0] != t:
        fail(f"{where}.embeds", f"is {_describe(embeds)}; declared [T, e] = [{t}, e]")
    e = embeds.shape[1]
    if embed_dim is not None:
        _expect(
            fail, f"{where}.embeds", embeds, (t, embed_dim), "[T, e] (e as in the initial data)"
        )
    _numbers(fail, f"{where}.embeds", embeds, floats=traced)
    rows = states.shape[0] if states.ndim else None
    if rows not in (t, t + 1):
        fail(
            f"{where}.states", f"is {_describe(states)}; declared T or T + 1 = {t} or {t + 1} rows"
        )
    _numbers(fail, f"{where}.states", states)
    return e


def _check_labels(fail: _Failer, where: str, labels: Any, length: int, n_classes: int) -> None:
    """[T] integer class indices, or ABSTAIN."""
    labels = np.asarray(labels)
    _expect(fail, where, labels, (length,), "[T]")
    integral = labels.dtype.kind == "f" and np.all(
        np.isfinite(labels) & (labels == np.round(labels))
    )
    if labels.dtype.kind not in "iu" and not integral:  # as the label store accepts them
        fail(
            where, f"are {_describe(labels)} {labels.tolist()[:4]}; declared integer class indices"
        )
    bad = (labels < ABSTAIN) | (labels >= n_classes)
    if np.any(bad):
        fail(
            where,
            f"hold {sorted(set(labels[bad].tolist()))}; declared class indices 0..{n_classes - 1} "
            f"or {ABSTAIN} (abstain)",
        )


def _expect(fail: _Failer, where: str, x: Any, shape: tuple[Any, ...], declared: str) -> None:
    """`x` is an array of `shape` (`declared` says it in the contract's terms)."""
    if tuple(getattr(x, "shape", ())) != shape or not hasattr(x, "dtype"):
        shown = "[" + ", ".join(str(s) for s in shape) + "]"
        fail(where, f"is {_describe(x)}; declared {declared}" + (f" = {shown}" if shape else ""))


def _numbers(fail: _Failer, where: str, x: Any, *, floats: bool = False) -> None:
    """`x` holds numbers, or floats if `floats` (finite, if concrete)."""
    if np.dtype(x.dtype).kind not in ("f" if floats else "fiu"):
        fail(where, f"is {_describe(x)}; declared {'floats' if floats else 'numbers'}")
    if isinstance(x, np.ndarray) and not np.all(np.isfinite(x)):
        fail(where, "holds non-finite values; declared finite floats")


def _array(x: Any) -> Any:
    """A concrete array as numpy; an abstract one (`jax.ShapeDtypeStruct`) as it is."""
    return x if isinstance(x, jax.ShapeDtypeStruct) else np.asarray(x)


def _describe(x: Any) -> str:
    shape = getattr(x, "shape", None)
    if shape is None:
        return _kind(x)
    return f"[{', '.join(str(s) for s in shape)}] {np.dtype(x.dtype)}"


def _kind(x: Any) -> str:
    return f"a {type(x).__name__}"
