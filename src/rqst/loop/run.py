"""Algorithm 1: propose → label → store → refit → evaluate, against interfaces only.

A Domain supplies the generative model, initial data, baselines and metrics; a
QuerySource proposes queries one at a time; a User labels each, and it joins D before
the next is proposed (Algorithm 1, lines 4–9); the LabelStore keeps every label
durably; the RewardEnsemble is refitted once per iteration and the model that was just
fitted is the one evaluated.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jaxtyping import PRNGKeyArray

from rqst._tracing import note_trace
from rqst.domain import Domain
from rqst.errors import ConfigError, NonFiniteError
from rqst.loop.ahead import settle
from rqst.loop.config import LoopConfig, MethodConfig
from rqst.loop.sources import LearnerState, make_source, pair_steps
from rqst.loop.user import SimulatedUser, Undo, User, answerer
from rqst.progress import Bar
from rqst.results import read_metrics
from rqst.reward.ensemble import RewardEnsemble, init_ensemble, init_optimizer, make_trainer
from rqst.reward.preference import ranking_metrics
from rqst.store import LabelStore, StoreError, validate_answer, validate_labels
from rqst.types import ComparisonSet, LabelledSet, PaddedPairs, PaddedSet, Pair, Query


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of a run, as `run_loop`'s `on_evaluation` sees it: its record, the
    R̂ it scored and the key it was scored with (`Domain.evaluate(ensemble, key=key)`
    gives the record's metrics again), and whether it was replayed from metrics.jsonl."""

    record: dict[str, Any]
    ensemble: RewardEnsemble
    key: PRNGKeyArray
    replayed: bool


@dataclass
class RunResult:
    """The records written to metrics.jsonl, and the final ensemble."""

    records: list[dict[str, Any]]
    ensemble: RewardEnsemble
    data: LabelledSet
    pairs: ComparisonSet | None = None
    """Every comparison (None in a run of labels alone)."""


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
    on_evaluation: Callable[[Evaluation], None] | None = None,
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
        on_evaluation: called at every evaluation, replayed ones too (e.g. to save R̂).

    Returns:
        All evaluation records (replayed ones included), the final ensemble and data.
    """
    method = method.resolve(domain.default_lams)
    loop.check_budget(method)
    user = user or SimulatedUser(domain)
    extra = dict(extra or {})
    # A person at a browser waits for each query: work ahead on a thread while they answer.
    ahead = ThreadPoolExecutor(1, "rqst-ahead") if user.work_ahead else None
    try:
        return _Run(
            domain, method, loop, user, ahead, store=store, metrics_path=metrics_path,
            progress=progress, extra=extra, on_record=on_record, on_evaluation=on_evaluation,
        ).run()  # fmt: skip
    finally:
        if ahead is not None:
            ahead.shutdown(wait=False, cancel_futures=True)


@dataclass
class LoopState:
    """Where a run stands between iterations: R̂ and its optimiser state, D (as a set and
    padded to the static capacity), the labelled query transitions so far and the
    iteration number. Each step of :class:`_Run` moves it on."""

    ensemble: RewardEnsemble
    opt_state: Any
    data: LabelledSet
    padded: PaddedSet
    n: int = 0
    iteration: int = 0
    pairs: ComparisonSet | None = None
    """Every comparison so far (None in a run of labels alone)."""


class _Run:
    """One run of the loop: what stays fixed for the run (the domain, the method, the
    user, the store, the jitted trainers, the keys) and its steps, `evaluate`, `ask`,
    `one_round` and `refit`, each a function of the explicit :class:`LoopState`."""

    def __init__(
        self,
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
        on_evaluation: Callable[[Evaluation], None] | None,
    ) -> None:
        self.domain, self.method, self.loop = domain, method, loop
        self.user, self.ahead, self.store = user, ahead, store
        self.metrics_path, self.extra, self.on_record = metrics_path, extra, on_record
        self.on_evaluation = on_evaluation
        self.done_evals = _read_records(metrics_path)
        self.records = list(self.done_evals.values())
        root = jax.random.key(loop.seed)
        self.k_data, self.k_init, self.k_fit0, self.k_loop = jax.random.split(root, 4)
        self.capacity = domain.capacity(loop.budget)
        self.n_classes = domain.n_classes
        self.compares = method.feedback != "labels"
        # Comparisons refit fresh: a warm refit of R̂ saturated on the demonstration barely
        # moves under the Bradley–Terry loss (through a saturated softmax its gradients
        # vanish; nav, 100 comparisons: held-out pair accuracy 0.41 warm, 0.91 fresh at 60).
        self.warm = loop.ensemble.warm_start and not self.compares
        if self.compares and type(user).compare is User.compare:
            user.compare([])  # this kind of user cannot compare: its error, before anything
        store.verify(self.n_classes)
        # Built first: a method the domain cannot serve fails before anything is stored.
        self.source = make_source(domain, method, loop, ahead=ahead)
        # The first fit and fresh refits start Adam afresh; warm refits carry its state on.
        ens_config = loop.ensemble
        trainer = functools.partial(  # with the run's bootstrap counts, if asked for
            make_trainer,
            self.n_classes,
            ens_config,
            bootstrap=method.bootstrap,
            bootstrap_key=jax.random.fold_in(self.k_init, 0xB007),
            class_rewards=domain.class_rewards if self.compares else None,
        )
        self.fit_first = _traced(trainer(ens_config.n_steps), "fit")
        self.fit_warm = _traced(trainer(ens_config.refit_steps), "refit")
        self.bar = Bar(
            f"{domain.name} {method.label} seed {loop.seed}",
            loop.budget,
            "queries",
            enabled=progress,
            start=store.count(),  # a resumed run's labels count from its first line on
            every_s=math.inf,  # off a terminal: a line per evaluation
        )
        self.shown = (domain.headline_metric, *domain.progress_metrics)
        self.ranking = domain.ranking_set() if loop.ranking else None
        if loop.ranking and self.ranking is None:
            raise ConfigError(
                f"--loop.ranking scores R̂'s ranking of held-out trajectories, and "
                f"{domain.name!r} keeps none (Domain.ranking_set); leave it off."
            )
        self.compiling_refit: Future | None = None
        self.t_start = time.perf_counter()

    def start(self) -> LoopState:
        """D (from the store, or made and stored), and R̂ fitted on it; with a person
        waiting, the first programs compile meanwhile on the thread ahead."""
        domain, loop = self.domain, self.loop
        data = _initial_data(domain, self.store, key=self.k_data)
        if data.size > self.capacity - loop.budget:
            raise ConfigError(
                f"The initial data ({data.size} transitions) exceed the domain's bound "
                f"({domain.max_initial_transitions})."
            )
        ens0 = self._fresh(self.k_init)
        padded = data.padded(self.capacity)  # D at the static capacity, re-padded only when D grows
        pairs = None
        if self.compares:
            steps = pair_steps(domain, self.method, loop)
            pairs = ComparisonSet.empty(steps, domain.feature_dim, data.embeds.shape[-1])
        self.padded_pairs = self._pad(pairs)
        if self.ahead is not None:  # compile what the person will wait for while R̂ fits on D
            learner = LearnerState(ens0, padded, 0, self.padded_pairs)
            self.source.warm_up(learner, self.k_loop)  # results discarded
            if self.warm:
                opt0 = init_optimizer(ens0, loop.ensemble)
                self.compiling_refit = self.ahead.submit(self._refit_ahead, ens0, opt0, padded)
        ens, opt_state, loss = self.fit_first(
            ens0, init_optimizer(ens0, loop.ensemble), padded, *self._pairs_arg(), key=self.k_fit0
        )
        _check_loss(loss, "the fit on the initial data", self.store)
        return LoopState(ens, opt_state, data, padded, pairs=pairs)

    def _fresh(self, key: PRNGKeyArray) -> RewardEnsemble:
        return init_ensemble(
            self.domain.feature_dim,
            self.n_classes,
            self.loop.ensemble,
            key=key,
            prior_scale=self.method.prior_scale,
            comparisons=self.compares,
        )

    def _pad(self, pairs: ComparisonSet | None) -> PaddedPairs | None:
        """The comparisons at their static capacity: one per answer of the budget."""
        return None if pairs is None else pairs.padded(self.loop.budget)

    def _pairs_arg(self) -> tuple[PaddedPairs, ...]:
        """The trainer's comparisons argument: none in a run of labels alone."""
        return () if self.padded_pairs is None else (self.padded_pairs,)

    def _refit_ahead(self, ens: RewardEnsemble, opt_state: Any, padded: PaddedSet) -> None:
        """Compiles the warm refit (result discarded; a fresh refit is the first fit's
        program)."""
        jax.block_until_ready(
            self.fit_warm(ens, opt_state, padded, *self._pairs_arg(), key=self.k_fit0)
        )

    def show(self, n: int, metrics: Mapping[str, Any] | None = None) -> None:
        figures = None
        if metrics is not None:
            figures = {k.split("/")[-1]: f"{metrics[k]:.2f}" for k in self.shown if k in metrics}
        self.bar.update(n, figures, force=metrics is not None)

    def evaluate(self, state: LoopState, iteration: int, key: PRNGKeyArray) -> None:
        """Scores the R̂ just fitted at `state.n` queries (replayed: the stored record)."""
        n = state.n
        if n in self.done_evals:
            if self.on_evaluation is not None:
                self.on_evaluation(Evaluation(self.done_evals[n], state.ensemble, key, True))
            self.show(n, self.done_evals[n])
            return
        t0 = time.perf_counter()
        metrics = self.domain.evaluate(state.ensemble, key=key)
        if self.ranking is not None:
            feats, returns = self.ranking
            metrics.update(
                ranking_metrics(state.ensemble, feats, returns, self.domain.class_rewards)
            )
        record = {
            **self.extra,
            "n_queries": n,
            "n_labels": state.data.n_labelled,
            "iteration": iteration,
            **metrics,
            "time/eval_s": time.perf_counter() - t0,
            "time/elapsed_s": time.perf_counter() - self.t_start,
        }
        self.records.append(record)
        self.done_evals[n] = record
        if self.metrics_path is not None:
            with self.metrics_path.open("a") as f:
                f.write(json.dumps(record) + "\n")
        if self.on_record is not None:
            self.on_record(record)
        if self.on_evaluation is not None:
            self.on_evaluation(Evaluation(record, state.ensemble, key, False))
        self.show(n, record)

    def ask(self, query: Query, iteration: int, slot: int, last: int | None) -> np.ndarray:
        """The user's labels of a new query, stored before they are used: an interrupted
        person loses at most the query they were answering. An `Undo` takes back this
        iteration's last stored answer (slot `last`) and propagates; with none (the refit
        has used every earlier one) the query is simply asked again."""
        if not np.all(np.isfinite(query.features)):
            raise NonFiniteError(
                f"A query from {query.source!r} at iteration {iteration} has non-finite "
                "features; nothing was stored for it. Lower the synthesis learning rate "
                "(--loop.synthesis.optim.lr)."
            )
        while True:
            try:
                answer = self.user.label([query])[0]
                break
            except Undo:
                if last is not None:
                    self.store.retract(iteration, last)
                    raise
        labels = validate_labels(query, answer, self.n_classes)
        self.store.add(iteration, slot, query, labels, answered_by=answerer(self.user))
        self.user.stored()
        return labels

    def ask_pair(self, pair: Pair, iteration: int, slot: int, last: int | None) -> int:
        """The user's answer to a comparison, stored before it is used (as `ask`)."""
        sides = (pair.a.features, pair.b.features)
        if not all(np.all(np.isfinite(f)) for f in sides):
            raise NonFiniteError(
                f"A pair from {pair.source!r} at iteration {iteration} has non-finite "
                "features; nothing was stored for it. Lower the synthesis learning rate "
                "(--loop.synthesis.optim.lr)."
            )
        while True:
            try:
                answer = self.user.compare([pair])[0]
                break
            except Undo:
                if last is not None:
                    self.store.retract(iteration, last)
                    raise
        answer = validate_answer(answer)
        self.store.add_comparison(iteration, slot, pair, answer, answered_by=answerer(self.user))
        self.user.stored()
        return answer

    def one_round(
        self, state: LoopState, key: PRNGKeyArray
    ) -> tuple[LabelledSet, PaddedSet, ComparisonSet | None, int]:
        """One iteration's queries, each answered (or replayed from the store) and added
        to D (a pair: to the comparisons) before the next is proposed; returns D, D
        padded, the comparisons and the answers added."""
        budget, iteration = self.loop.budget, state.iteration
        data, pairs = state.data, state.pairs
        learner = LearnerState(
            state.ensemble, data.padded(self.capacity), iteration, self._pad(pairs)
        )
        added, last = 0, None
        for slot, query in enumerate(self.source.propose(learner, key=key)):
            if state.n + added + query.length > budget:
                if not added:
                    raise ConfigError(
                        f"The next query has {query.length} transitions but only "
                        f"{budget - state.n} remain in the budget; make the budget a "
                        "multiple of the query length."
                    )
                break  # a query is never cut: one past the budget is dropped
            if isinstance(query, Pair):
                if pairs is None:
                    raise ConfigError(
                        f"{query.source!r} proposed a comparison in a run of labels alone; "
                        "set --method.feedback comparisons or both."
                    )
                kept = self.store.get_comparison(iteration, slot)
                if kept is not None:
                    _check_pair_replay(kept[0], query, iteration, slot, self.store)
                    query, answer = kept
                else:
                    answer = self.ask_pair(query, iteration, slot, last)
                last = slot
                pairs = pairs.append(query, answer)
                learner.pairs = self._pad(pairs)
                added += 1
                continue
            stored = self.store.get(iteration, slot)
            if stored is not None:
                _check_replay(stored[0], query, iteration, slot, self.store)
                query, labels = stored
            else:
                labels = self.ask(query, iteration, slot, last)
            last = slot
            data = data.append(query, labels)
            learner.data = data.padded(self.capacity)  # the next query sees this label
            added += query.length
        self.padded_pairs = learner.pairs
        return data, learner.data, pairs, added

    def refit(
        self, state: LoopState, padded: PaddedSet, key: PRNGKeyArray
    ) -> tuple[RewardEnsemble, Any]:
        """R̂ refitted on `padded` at `state.n` queries: warm (carrying Adam's state on)
        or fresh (a new ensemble from the run's key and `state.n`)."""
        loop = self.loop
        if self.warm:
            settle(self.compiling_refit)
            self.compiling_refit = None
            ens, opt_state, loss = self.fit_warm(
                state.ensemble, state.opt_state, padded, *self._pairs_arg(), key=key
            )
        else:
            fresh = self._fresh(jax.random.fold_in(self.k_init, state.n))
            fresh_state = init_optimizer(fresh, loop.ensemble)
            ens, _, loss = self.fit_first(fresh, fresh_state, padded, *self._pairs_arg(), key=key)
            opt_state = state.opt_state
        _check_loss(loss, f"iteration {state.iteration} ({state.n} queries)", self.store)
        return ens, opt_state

    def step(self, state: LoopState) -> LoopState:
        """One iteration: its round of queries, the refit, and an evaluation when the
        labels cross a multiple of `eval_every` (or spend the budget)."""
        k_prop, k_fit, k_eval = jax.random.split(
            jax.random.fold_in(self.k_loop, state.iteration), 3
        )
        while True:
            try:
                data, padded, pairs, added = self.one_round(state, k_prop)
                break
            except Undo:
                continue  # replayed from D before the round; the undone query is asked again
        previous = state.n
        state = dataclasses.replace(state, data=data, padded=padded, pairs=pairs, n=state.n + added)
        ens, opt_state = self.refit(state, padded, k_fit)
        state = dataclasses.replace(state, ensemble=ens, opt_state=opt_state)
        if self.loop.evaluates(previous, state.n):
            self.evaluate(state, state.iteration, k_eval)
        else:
            self.show(state.n)
        self.user.refitted(ens, data, list(self.records))
        return dataclasses.replace(state, iteration=state.iteration + 1)

    def run(self) -> RunResult:
        state = self.start()
        self.evaluate(state, -1, jax.random.fold_in(self.k_loop, 2**31))
        self.user.refitted(state.ensemble, state.data, list(self.records))
        while state.n < self.loop.budget:
            state = self.step(state)
        self.bar.close()
        records = sorted(self.records, key=lambda r: r["n_queries"])
        return RunResult(
            records=records, ensemble=state.ensemble, data=state.data, pairs=state.pairs
        )


def _check_loss(loss: Any, where: str, store: LabelStore) -> None:
    if not np.isfinite(float(loss)):
        raise NonFiniteError(
            f"The reward ensemble's training loss became {float(loss)} in {where}. Every "
            f"label so far is stored in {store.path}; start a new run with a lower "
            "--loop.ensemble.lr."
        )


def _traced(train: Callable[..., Any], name: str) -> Callable[..., Any]:
    """Wraps a jitted training run so each trace is counted (`rqst._tracing.TRACES`)."""

    @eqx.filter_jit
    def traced(
        ens: RewardEnsemble, opt_state: Any, data: PaddedSet, *pairs: Any, key: PRNGKeyArray
    ):
        note_trace(name)
        return train(ens, opt_state, data, *pairs, key=key)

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


def _check_pair_replay(stored: Pair, fresh: Pair, iteration: int, slot: int, store: LabelStore):
    same = stored.source == fresh.source and all(
        s.features.shape == f.features.shape and np.allclose(s.features, f.features, atol=1e-5)
        for s, f in ((stored.a, fresh.a), (stored.b, fresh.b))
    )
    if not same:
        raise StoreError(
            f"Replaying iteration {iteration} proposed a different pair in slot {slot} than "
            f"the one stored in {store.path} (source {fresh.source!r} vs {stored.source!r}). "
            "The store was made by another version or configuration; start a new run "
            "directory (the stored answers are untouched)."
        )


def _read_records(path: Path | None) -> dict[int, dict[str, Any]]:
    if path is None or not path.exists():
        return {}
    return {int(r["n_queries"]): r for r in read_metrics(path)}
