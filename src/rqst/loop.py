"""Algorithm 1: propose → label → store → refit → evaluate, against interfaces only.

A Domain supplies the generative model, initial data, baselines and metrics; a
QuerySource proposes queries one at a time; a User labels each, and it joins D before
the next is proposed (Algorithm 1, lines 4–9); the LabelStore keeps every label
durably; the RewardEnsemble is refitted once per iteration and the model that was just
fitted is the one evaluated.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from rqst._tracing import note_trace
from rqst.acquisition import Acquisition, parse_acquisition
from rqst.domain import Domain
from rqst.progress import Bar
from rqst.results import read_metrics
from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    init_ensemble,
    init_optimizer,
    make_trainer,
)
from rqst.store import LabelStore, StoreError, validate_labels
from rqst.synthesis import SynthesisConfig, check_lambda, make_synthesiser, to_query
from rqst.types import LabelledSet, PaddedSet, Query

MethodName = Literal["rqst", "mpc-rollout", "random-rollout", "random-states"]
METHOD_NAMES: tuple[str, ...] = get_args(MethodName)


@dataclass(frozen=True)
class MethodConfig:
    """Where queries come from: ReQueST with a set of AFs, or a baseline.

    λ per AF is `af_lams` if given, else `lam` for every AF if given, else each AF's
    default for the domain (`Domain.default_lams`; 0 where the domain names none). A run
    config resolves this when it is built, so `config.json` records the λ actually used.
    """

    offered: ClassVar[tuple[str, ...]] = METHOD_NAMES
    """The method names a domain offers (domains narrow this in a subclass)."""

    name: MethodName = "rqst"
    """`rqst` (synthesised queries) or a baseline: `mpc-rollout` (train-env rollouts of the
    MPC agent on the current R̂), `random-rollout` (train-env rollouts of a uniform random
    policy), `random-states` (random samples from the generative model)."""
    afs: tuple[str, ...] = ("u", "pos", "neg", "n")
    """ReQueST's AFs, one query each per iteration; hybrids like `pos+n` are allowed."""
    lam: float | None = None
    """λ for every AF (inf = shooting); None: each AF's default for the domain."""
    af_lams: tuple[float, ...] = ()
    """Per-AF λ overriding `lam`, one per entry of `afs` (empty: use `lam`)."""
    queries_per_iter: int = 0
    """Baselines: queries per iteration (0: as many as ReQueST's default AF count, 4)."""

    def __post_init__(self) -> None:
        if self.name not in self.offered:
            raise ValueError(
                f"Unknown method {self.name!r} for this domain; choose one of {list(self.offered)}."
            )
        if self.name == "rqst":
            if not self.afs:
                raise ValueError(
                    "ReQueST needs at least one acquisition function; pass e.g. "
                    "--method.afs u pos neg n."
                )
            for spec in self.afs:
                parse_acquisition(spec)
            if self.af_lams and len(self.af_lams) != len(self.afs):
                raise ValueError(
                    f"--method.af-lams has {len(self.af_lams)} values for "
                    f"{len(self.afs)} AFs {list(self.afs)}; give one λ per AF, or none "
                    "(then --method.lam, or each AF's default, applies)."
                )
            for lam in (*self.af_lams, *(() if self.lam is None else (self.lam,))):
                check_lambda(lam)
        if self.queries_per_iter < 0:
            raise ValueError("MethodConfig.queries_per_iter must be >= 0.")

    @classmethod
    def coerce(cls, method: MethodConfig) -> MethodConfig:
        """`method` as an instance of this class (validating its name against `offered`)."""
        if type(method) is cls:
            return method
        return cls(**{f.name: getattr(method, f.name) for f in dataclasses.fields(MethodConfig)})

    def resolve(self, defaults: Mapping[str, float]) -> MethodConfig:
        """The same method with its λ per AF made explicit, in one canonical form.

        Equal λs are written as `lam` alone (so `--method.af-lams 0 0` equals
        `--method.lam 0`); unequal ones as `af_lams`, with `lam` left as given (it is
        unused then; keeping it keeps the fingerprints of configs written before).
        """
        if self.af_lams:
            lams = self.af_lams
        elif self.lam is not None:
            lams = (self.lam,) * len(self.afs)
        else:
            lams = tuple(float(defaults.get(af, 0.0)) for af in self.afs)
        if len(set(lams)) <= 1:
            return dataclasses.replace(self, lam=lams[0] if lams else 0.0, af_lams=())
        return dataclasses.replace(self, af_lams=tuple(lams))

    @property
    def lambdas(self) -> tuple[float, ...]:
        """λ per AF (raises if neither `lam` nor `af_lams` is set: see :meth:`resolve`)."""
        if self.af_lams:
            return self.af_lams
        if self.lam is None:
            raise ValueError(
                "MethodConfig has no λ yet (lam=None means the domain's default per AF); "
                "call method.resolve(domain.default_lams) first."
            )
        return (self.lam,) * len(self.afs)

    @property
    def acquisitions(self) -> tuple[Acquisition, ...]:
        """The parsed AFs."""
        return tuple(parse_acquisition(s) for s in self.afs)

    @property
    def label(self) -> str:
        """A short name for tables, legends and run directories; λs keep the AF order."""
        if self.name != "rqst":
            return self.name

        def fmt(v: float) -> str:
            return "inf" if math.isinf(v) else f"{v:g}"

        lams = self.lambdas
        if len(set(lams)) == 1:
            lam = f"λ={fmt(lams[0])}"
        else:
            lam = ", ".join(f"λ_{af}={fmt(v)}" for af, v in zip(self.afs, lams, strict=True))
        return f"rqst[{','.join(self.afs)};{lam}]"


@dataclass(frozen=True)
class LoopConfig:
    """The learning loop's budget, schedule and components."""

    budget: int = 500
    """Labelled query transitions to collect (the initial data D not counted)."""
    eval_every: int = 20
    """Evaluate whenever the number of labelled query transitions crosses a multiple of this."""
    seed: int = 0
    """Root seed: same seed, same results."""
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    """The reward ensemble."""
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)
    """Query synthesis."""

    def __post_init__(self) -> None:
        if self.budget < 1 or self.eval_every < 1:
            raise ValueError("LoopConfig.budget and eval_every must be >= 1.")
        if self.budget % self.synthesis.length:
            raise ValueError(
                f"LoopConfig.budget ({self.budget}) must be a multiple of the query length "
                f"({self.synthesis.length}): queries are labelled whole."
            )


@dataclass
class LearnerState:
    """What a QuerySource may look at when proposing.

    The loop replaces `data` after each query is labelled, so a source that reads it
    when proposing its next query sees every label given so far, this iteration's too.
    """

    ensemble: RewardEnsemble
    data: PaddedSet
    iteration: int


class QuerySource(abc.ABC):
    """Proposes the queries of one iteration, one at a time."""

    @abc.abstractmethod
    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query]:
        """Yields this iteration's queries; each is labelled and added to `state.data`
        before the next is asked for."""

    def warm_up(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """Compiles what the first proposal will need, while a person waits for the first
        fit anyway (the loop calls it only for a user that asks to `work_ahead`); the
        results are discarded. Default: nothing to compile ahead."""
        del state, key


class User(abc.ABC):
    """Labels queries: one class index (or -1, abstain) per transition.

    A subclass implements `label`; the hooks let a user that answers from elsewhere (a
    browser) follow the loop, and do nothing by default.
    """

    name: ClassVar[str] = ""
    """Who answers, as the label store records it (`simulated`, `terminal`, `web`);
    empty: the class's name."""
    work_ahead: ClassVar[bool] = False
    """Asks the loop to compile and synthesise what it can on a thread while this user
    answers (a person at a browser waits for each query; a program does not)."""

    @abc.abstractmethod
    def label(self, queries: Sequence[Query]) -> list[np.ndarray]:
        """The labels of each query, in order."""

    def stored(self) -> None:
        """The last answer is stored durably (a browser confirms it to the person only
        now). Default: nothing to confirm."""
        return None

    def refitted(self, ens: RewardEnsemble, data: LabelledSet, records: list[dict]) -> None:
        """R̂ was refitted on every label so far (`records`: the evaluations); answers given
        before it can no longer be undone."""
        del ens, data, records

    def close(self, finished: bool = True) -> None:
        """The run is over (`finished`: its results are written) or stopped: release what
        the user holds (a web server, which tells its page which). Default: nothing held."""
        del finished


class Undo(Exception):
    """Raised by a user's `label` to take back its last answer of this iteration (the
    refit has not used it yet): the loop moves those labels to the store's `retracted`
    table and replays the iteration, so the same query is asked again."""


def answerer(user: User) -> str:
    """Who a user is, as the label store records it: its `name`, else its class's name."""
    return user.name or type(user).__name__


class SimulatedUser(User):
    """A user that answers with the domain's ground-truth labeller."""

    name = "simulated"

    def __init__(self, domain: Domain) -> None:
        self.domain = domain

    def label(self, queries: Sequence[Query]) -> list[np.ndarray]:
        return [self.domain.true_labels(q) for q in queries]


class SynthesisSource(QuerySource):
    """ReQueST: one synthesised query per acquisition function."""

    def __init__(
        self,
        domain: Domain,
        method: MethodConfig,
        config: SynthesisConfig,
        *,
        ahead: Executor | None = None,
    ) -> None:
        self.names = method.afs
        self.ahead = ahead
        self._ahead_for: int | None = None  # the iteration work was last sent ahead for
        self._prepared: dict[tuple[int, int], Future] = {}  # (iteration, slot) → synthesis
        self._compiling: dict[int, Future] = {}  # slot → a compile-only synthesis
        self.class_rewards = jnp.asarray(domain.class_rewards)
        if not np.any(domain.class_rewards):
            useless = [a.name for a in method.acquisitions if a.uses_reward]
            if useless:
                raise ValueError(
                    f"{useless} use predicted reward, but {domain.name!r} has no class "
                    "rewards (R_c are all zero), so J_+ and J_- mean nothing there; use "
                    "u and n."
                )
        self.synths = [
            make_synthesiser(domain.model, acq, lam, config)
            for acq, lam in zip(method.acquisitions, method.lambdas, strict=True)
        ]
        self.use_data = [acq.uses_data for acq in method.acquisitions]

    def _synthesise(self, i: int, state: LearnerState, key: PRNGKeyArray) -> Any:
        synth = self.synths[i]
        out = synth(state.ensemble, state.data, self.class_rewards, key=jax.random.fold_in(key, i))
        return jax.block_until_ready(out)

    def warm_up(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """Compiles every AF's synthesiser on `self.ahead`'s thread (one run each, results
        discarded), from the start of a run, while the loop fits R̂ on D."""
        assert self.ahead is not None
        for i in range(len(self.synths)):
            self._compiling[i] = self.ahead.submit(self._synthesise, i, state, key)

    def _work_ahead(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """On `self.ahead`'s thread, while the person answers: this iteration's queries
        whose AF reads only R̂ (not the labels, which the pending answer changes) are
        synthesised now. Synthesisers are pure functions of their arguments, so a query
        prepared ahead equals one made in turn."""
        assert self.ahead is not None
        state = dataclasses.replace(state)  # the loop moves `state.data` on as labels come
        self._prepared = {k: v for k, v in self._prepared.items() if k[0] == state.iteration}
        for i in range(1, len(self.synths)):
            if not self.use_data[i]:
                self._prepared[(state.iteration, i)] = self.ahead.submit(
                    self._synthesise, i, state, key
                )

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query]:
        for i, name in enumerate(self.names):
            settle(self._compiling.pop(i, None))
            future = self._prepared.get((state.iteration, i))
            if future is not None:
                out = take(future, self._synthesise, i, state, key)
                traj, value, steps, nonfinite = out
            else:
                traj, value, steps, nonfinite = self._synthesise(i, state, key)
                if self.ahead is not None and not self.use_data[i]:
                    done: Future = Future()
                    done.set_result((traj, value, steps, nonfinite))
                    self._prepared[(state.iteration, i)] = done  # an undo replays it
            if i == 0 and self.ahead is not None and self._ahead_for != state.iteration:
                self._ahead_for = state.iteration
                self._work_ahead(state, key)
            if bool(nonfinite):
                print(
                    f"warning: NaN/inf met while synthesising a {name!r} query at iteration "
                    f"{state.iteration}; those steps were skipped.",
                    file=sys.stderr,
                )
            yield to_query(traj, name, value=float(value), steps=int(steps))


def take(future: Future, fn: Callable[..., Any], *args: Any) -> Any:
    """A job sent ahead: its result, or `fn(*args)` done here and now if the thread has
    not started it (it then never will), so the loop never waits behind a queue."""
    return fn(*args) if future.cancel() else future.result()


def settle(future: Future | None) -> None:
    """A compile sent ahead: dropped if not started (the caller compiles), else waited for
    (its program is then cached; compiling it twice at once would be slower)."""
    if future is not None and not future.cancel():
        future.result()


class BaselineSource(QuerySource):
    """A baseline from the domain (train-env rollouts, random generative samples)."""

    def __init__(self, domain: Domain, name: str, n: int) -> None:
        if name not in domain.baseline_names:
            raise ValueError(
                f"Domain {domain.name!r} has no baseline {name!r}; "
                f"choose one of {list(domain.baseline_names)}."
            )
        self.domain, self.name, self.n = domain, name, n
        self.cache: dict[Any, Any] = {}  # this run's own (e.g. a rollout reused per window)

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query]:
        yield from self.domain.baseline_queries(
            self.name, state.ensemble, self.n, state.iteration, key=key, cache=self.cache
        )


def make_source(
    domain: Domain, method: MethodConfig, loop: LoopConfig, *, ahead: Executor | None = None
) -> QuerySource:
    """The QuerySource a MethodConfig names (`ahead`: see SynthesisSource)."""
    if method.name == "rqst":
        return SynthesisSource(domain, method, loop.synthesis, ahead=ahead)
    return BaselineSource(domain, method.name, method.queries_per_iter or 4)


@dataclass
class RunResult:
    """The records written to metrics.jsonl, and the final ensemble."""

    records: list[dict[str, Any]]
    ensemble: RewardEnsemble
    data: LabelledSet


def run_loop(
    domain: Domain,
    method: MethodConfig,
    loop: LoopConfig,
    *,
    store: LabelStore,
    metrics_path: Path | None = None,
    user: User | None = None,
    progress: bool = True,
    extra: dict[str, Any] | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> RunResult:
    """Runs ReQueST or a baseline until the budget of labelled query transitions is spent.

    Resuming is replaying: the loop is deterministic given its seed, so every iteration
    already in `store` is replayed with its stored labels (the user is not asked again)
    and evaluations already in `metrics_path` are not repeated. The result is the same
    as that of an uninterrupted run.

    Args:
        domain: the task.
        method: where queries come from.
        loop: budget, schedule, ensemble and synthesis settings.
        store: the durable label store for this run.
        metrics_path: metrics.jsonl to append one record per evaluation to.
        user: who labels (default: the domain's simulated user).
        progress: show a live status line.
        extra: constant fields added to every record (method, seed, ...).
        on_record: called with each new record.

    Returns:
        All evaluation records (replayed ones included), the final ensemble and data.
    """
    method = method.resolve(domain.default_lams)
    user = user or SimulatedUser(domain)
    extra = dict(extra or {})
    # A person at a browser waits for each query: work ahead on a thread while they answer.
    ahead = ThreadPoolExecutor(1, "rqst-ahead") if user.work_ahead else None
    try:
        return _run(
            domain, method, loop, user, ahead, store=store, metrics_path=metrics_path,
            progress=progress, extra=extra, on_record=on_record,
        )  # fmt: skip
    finally:
        if ahead is not None:
            ahead.shutdown(wait=False, cancel_futures=True)


def _run(
    domain: Domain,
    method: MethodConfig,
    loop: LoopConfig,
    user: User,
    ahead: Executor | None,
    *,
    store: LabelStore,
    metrics_path: Path | None,
    progress: bool,
    extra: dict[str, Any],
    on_record: Callable[[dict[str, Any]], None] | None,
) -> RunResult:
    """run_loop's body, with `ahead` the thread working ahead for a person (or None)."""
    done_evals = _read_records(metrics_path)
    records = list(done_evals.values())
    root = jax.random.key(loop.seed)
    k_data, k_init, k_fit0, k_loop = jax.random.split(root, 4)
    capacity = domain.capacity(loop.budget)
    n_classes = domain.n_classes
    store.verify(n_classes)

    # Built first: a method the domain cannot serve fails before anything is stored.
    source = make_source(domain, method, loop, ahead=ahead)
    data = _initial_data(domain, store, key=k_data)
    n_initial = data.size
    if n_initial > capacity - loop.budget:
        raise ValueError(
            f"The initial data ({n_initial} transitions) exceed the domain's bound "
            f"({domain.max_initial_transitions})."
        )

    # The first fit and fresh refits start Adam afresh; warm refits carry its state on.
    fit_first = _traced(make_trainer(n_classes, loop.ensemble, loop.ensemble.n_steps), "fit")
    fit_warm = _traced(make_trainer(n_classes, loop.ensemble, loop.ensemble.refit_steps), "refit")
    ens0 = init_ensemble(domain.feature_dim, n_classes, loop.ensemble, key=k_init)
    padded = data.padded(capacity)  # D at the static capacity, re-padded only when D grows

    def refit_ahead(ens: RewardEnsemble, opt_state: Any, padded: PaddedSet) -> None:
        """Compiles the warm refit (result discarded; a fresh refit is the first fit's
        program)."""
        jax.block_until_ready(fit_warm(ens, opt_state, padded, key=k_fit0))

    compiling_refit: Future | None = None
    if ahead is not None:  # compile what the person will wait for while R̂ fits on D
        source.warm_up(LearnerState(ens0, padded, 0), k_loop)  # results are discarded
        if loop.ensemble.warm_start:
            opt0 = init_optimizer(ens0, loop.ensemble)
            compiling_refit = ahead.submit(refit_ahead, ens0, opt0, padded)
    ens, opt_state, loss = fit_first(ens0, init_optimizer(ens0, loop.ensemble), padded, key=k_fit0)
    _check_loss(loss, "the fit on the initial data", store)
    bar = Bar(
        f"{domain.name} {method.label} seed {loop.seed}",
        loop.budget,
        "queries",
        enabled=progress,
        start=store.count(),  # a resumed run's labels count from its first line on
        every_s=math.inf,  # off a terminal: a line per evaluation
    )
    shown = (domain.headline_metric, *domain.progress_metrics)

    def show(n: int, metrics: Mapping[str, Any] | None = None) -> None:
        figures = None
        if metrics is not None:
            figures = {k.split("/")[-1]: f"{metrics[k]:.2f}" for k in shown if k in metrics}
        bar.update(n, figures, force=metrics is not None)

    def evaluate(n: int, iteration: int, key: PRNGKeyArray) -> None:
        if n in done_evals:
            show(n, done_evals[n])
            return
        t0 = time.perf_counter()
        metrics = domain.evaluate(ens, key=key)
        record = {
            **extra,
            "n_queries": n,
            "n_labels": data.n_labelled,
            "iteration": iteration,
            **metrics,
            "time/eval_s": time.perf_counter() - t0,
        }
        records.append(record)
        done_evals[n] = record
        if metrics_path is not None:
            with metrics_path.open("a") as f:
                f.write(json.dumps(record) + "\n")
        if on_record is not None:
            on_record(record)
        show(n, record)

    def ask(query: Query, iteration: int, slot: int, last: int | None) -> np.ndarray:
        """The user's labels of a new query, stored before they are used: an interrupted
        person loses at most the query they were answering. An `Undo` takes back this
        iteration's last stored answer (slot `last`) and propagates; with none (the refit
        has used every earlier one) the query is simply asked again."""
        if not np.all(np.isfinite(query.features)):
            raise FloatingPointError(
                f"A query from {query.source!r} at iteration {iteration} has non-finite "
                "features; nothing was stored for it. Lower the synthesis learning rate "
                "(--loop.synthesis.optim.lr)."
            )
        while True:
            try:
                answer = user.label([query])[0]
                break
            except Undo:
                if last is not None:
                    store.retract(iteration, last)
                    raise
        labels = validate_labels(query, answer, n_classes)
        store.add(iteration, slot, query, labels, answered_by=answerer(user))
        user.stored()
        return labels

    def one_round(start: LabelledSet, iteration: int, key: PRNGKeyArray):
        """One iteration's queries, each labelled (or replayed from the store) and added
        to D before the next is proposed; returns D, D padded, and transitions added."""
        data = start
        state = LearnerState(ens, data.padded(capacity), iteration)
        added, last = 0, None
        for slot, query in enumerate(source.propose(state, key=key)):
            if n + added + query.length > loop.budget:
                if not added:
                    raise ValueError(
                        f"The next query has {query.length} transitions but only "
                        f"{loop.budget - n} remain in the budget; make the budget a multiple "
                        "of the query length."
                    )
                break  # a query is never cut: one past the budget is dropped
            stored = store.get(iteration, slot)
            if stored is not None:
                _check_replay(stored[0], query, iteration, slot, store)
                query, labels = stored
            else:
                labels = ask(query, iteration, slot, last)
            last = slot
            data = data.append(query, labels)
            state.data = data.padded(capacity)  # the next query sees this label
            added += query.length
        return data, state.data, added

    n = 0
    iteration = 0
    evaluate(0, -1, jax.random.fold_in(k_loop, 2**31))
    user.refitted(ens, data, list(records))
    while n < loop.budget:
        k_prop, k_fit, k_eval = jax.random.split(jax.random.fold_in(k_loop, iteration), 3)
        while True:
            try:
                data, padded, added = one_round(data, iteration, k_prop)
                break
            except Undo:
                continue  # replayed from D before the round; the undone query is asked again
        previous, n = n, n + added
        if loop.ensemble.warm_start:
            settle(compiling_refit)
            compiling_refit = None
            ens, opt_state, loss = fit_warm(ens, opt_state, padded, key=k_fit)
        else:
            fresh = init_ensemble(
                domain.feature_dim, n_classes, loop.ensemble, key=jax.random.fold_in(k_init, n)
            )
            fresh_state = init_optimizer(fresh, loop.ensemble)
            ens, _, loss = fit_first(fresh, fresh_state, padded, key=k_fit)
        _check_loss(loss, f"iteration {iteration} ({n} queries)", store)
        if n // loop.eval_every > previous // loop.eval_every or n >= loop.budget:
            evaluate(n, iteration, k_eval)
        else:
            show(n)
        user.refitted(ens, data, list(records))
        iteration += 1
    bar.close()
    return RunResult(records=sorted(records, key=lambda r: r["n_queries"]), ensemble=ens, data=data)


def _check_loss(loss: Any, where: str, store: LabelStore) -> None:
    if not np.isfinite(float(loss)):
        raise FloatingPointError(
            f"The reward ensemble's training loss became {float(loss)} in {where}. Every "
            f"label so far is stored in {store.path}; start a new run with a lower "
            "--loop.ensemble.lr."
        )


def _traced(train: Callable[..., Any], name: str) -> Callable[..., Any]:
    """Wraps a jitted training run so each trace is counted (`rqst._tracing.TRACES`)."""

    @eqx.filter_jit
    def traced(ens: RewardEnsemble, opt_state: Any, data: PaddedSet, *, key: PRNGKeyArray):
        note_trace(name)
        return train(ens, opt_state, data, key=key)

    return traced


def _initial_data(domain: Domain, store: LabelStore, *, key: PRNGKeyArray) -> LabelledSet:
    """D from the store (slot i of iteration -1), creating and storing it on a first run."""
    pairs = []
    for slot, (query, labels) in enumerate(domain.initial_data(key=key)):
        stored = store.get(-1, slot)
        if stored is None:
            labels = validate_labels(query, labels, domain.n_classes)
            store.add(-1, slot, query, labels, answered_by="simulated")
        else:
            _check_replay(stored[0], query, -1, slot, store)
            query, labels = stored
        pairs.append((query, labels))
    data = LabelledSet.empty(domain.feature_dim, pairs[0][0].embeds.shape[-1])
    for query, labels in pairs:
        data = data.append(query, labels)
    return data


def _check_replay(stored: Query, fresh: Query, iteration: int, slot: int, store: LabelStore):
    if (
        stored.source != fresh.source
        or stored.features.shape != fresh.features.shape
        or not np.allclose(stored.features, fresh.features, atol=1e-5)
    ):
        raise StoreError(
            f"Replaying iteration {iteration} proposed a different query in slot {slot} than "
            f"the one stored in {store.path} (source {fresh.source!r} vs {stored.source!r}). "
            "The store was made by another version or configuration; start a new run "
            "directory (the stored labels are untouched)."
        )


def _read_records(path: Path | None) -> dict[int, dict[str, Any]]:
    if path is None or not path.exists():
        return {}
    return {int(r["n_queries"]): r for r in read_metrics(path)}
