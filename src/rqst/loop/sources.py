"""Where queries come from: ReQueST's synthesis (one query per AF, with work sent ahead
for a person), or a domain's baseline (`Domain.baseline_source`)."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterator
from concurrent.futures import Executor, Future
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from rqst.acquisition import afs_without, symbols_needing
from rqst.domain import Domain, LearnerState, QuerySource
from rqst.errors import ConfigError
from rqst.loop.ahead import settle, take
from rqst.loop.config import LoopConfig, MethodConfig
from rqst.pairs import make_pair_synthesiser, parse_pair_acquisition, to_pair
from rqst.synthesis import SynthesisConfig, make_synthesiser, to_query
from rqst.types import Pair, Query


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
        has_agent = type(domain).agent_visits is not Domain.agent_visits
        if not np.any(domain.class_rewards):
            useless = [a.name for a in method.acquisitions if a.uses_reward]
            if useless:
                usable = afs_without("reward") if has_agent else afs_without("reward", "visits")
                raise ConfigError(
                    f"{useless} use predicted reward, but {domain.name!r} has no class "
                    f"rewards (R_c are all zero), so {symbols_needing('reward')} mean "
                    f"nothing there; use {usable}."
                )
        self.domain = domain
        self.diversity = method.diversity
        self.visit_every = method.visit_every
        scale = method.scale or domain.embed_scale
        self.synths = [
            make_synthesiser(
                domain.model, acq, lam, config, diversity=method.diversity, scale=scale
            )
            for acq, lam in zip(method.acquisitions, method.lambdas, strict=True)
        ]
        self.use_visits = any(acq.uses_visits for acq in method.acquisitions)
        if self.use_visits and not has_agent:
            blind = [a.name for a in method.acquisitions if a.uses_visits]
            raise ConfigError(
                f"{blind} read the states an agent would visit, and {domain.name!r} has no "
                f"agent to imagine them; use {afs_without('visits')}."
            )
        # A query that reads the labels, or (diverse rounds) the round's earlier queries,
        # cannot be made before the answers it depends on.
        self.use_data = [acq.uses_data or self.diversity > 0 for acq in method.acquisitions]
        self.length = config.length
        self.slots = len(method.afs) * config.length
        self._others: tuple[Any, Any] | None = None  # the round's earlier queries' states
        self._visits: tuple[Any, Any] | None = None  # the agent's imagined states (J_v)
        self._visits_for: int | None = None

    def _inputs(self) -> tuple[Any, Any]:
        """What a synthesis reads besides the learner's state, as it stands now: the
        round's earlier queries (diverse rounds) and the agent's imagined states (J_v)."""
        return (self._others if self.diversity else None), self._visits

    def _synthesise(
        self, i: int, state: LearnerState, key: PRNGKeyArray, inputs: tuple[Any, Any]
    ) -> Any:
        others, visits = inputs
        out = self.synths[i](
            state.ensemble,
            state.data,
            self.class_rewards,
            others=others,
            visits=visits,
            key=jax.random.fold_in(key, i),
        )
        return jax.block_until_ready(out)

    def _start_round(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """The round's empty set of earlier queries, and (J_v) the agent's visited states
        re-imagined on the current R̂ every `visit_every` iterations."""
        if self.diversity:
            e = state.data.embeds.shape[-1]
            self._others = (jnp.zeros((self.slots, e)), jnp.zeros((self.slots,)))
        window = state.iteration // self.visit_every
        if self.use_visits and self._visits_for != window:
            visits = self.domain.agent_visits(state.ensemble, key=jax.random.fold_in(key, 0x715175))
            assert visits is not None
            self._visits = (jnp.asarray(visits), jnp.ones((len(visits),)))
            self._visits_for = window

    def _asked(self, i: int, embeds: np.ndarray) -> None:
        """Query i's states join the round's earlier queries (diverse rounds)."""
        if self._others is None:
            return
        points, mask = self._others
        lo = i * self.length
        hi = lo + len(embeds)
        self._others = (points.at[lo:hi].set(jnp.asarray(embeds)), mask.at[lo:hi].set(1.0))

    def warm_up(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """Compiles every AF's synthesiser on `self.ahead`'s thread (one run each, results
        discarded), from the start of a run, while the loop fits R̂ on D."""
        assert self.ahead is not None
        self._start_round(state, key)  # the arguments' shapes, as a round will have them
        self._visits_for = None  # imagined on the unfitted R̂: the first round imagines anew
        for i in range(len(self.synths)):
            self._compiling[i] = self.ahead.submit(self._synthesise, i, state, key, self._inputs())

    def _work_ahead(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """On `self.ahead`'s thread, while the person answers: this iteration's queries
        whose AF reads only R̂ (not the labels, which the pending answer changes) are
        synthesised now. Synthesisers are pure functions of their arguments, and every
        argument is taken here, when the work is sent (the loop moves `state.data` on as
        labels come, and a later round its visits), so a query prepared ahead equals one
        made in turn whenever the work runs."""
        assert self.ahead is not None
        state, inputs = dataclasses.replace(state), self._inputs()
        self._prepared = {k: v for k, v in self._prepared.items() if k[0] == state.iteration}
        for i in range(1, len(self.synths)):
            if not self.use_data[i]:
                self._prepared[(state.iteration, i)] = self.ahead.submit(
                    self._synthesise, i, state, key, inputs
                )

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query]:
        self._start_round(state, key)
        for i, name in enumerate(self.names):
            settle(self._compiling.pop(i, None))
            future = self._prepared.get((state.iteration, i))
            if future is not None:
                out = take(future, self._synthesise, i, state, key, self._inputs())
                traj, value, steps, nonfinite = out
            else:
                traj, value, steps, nonfinite = self._synthesise(i, state, key, self._inputs())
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
            query = to_query(traj, name, value=float(value), steps=int(steps))
            self._asked(i, query.embeds)
            yield query


class PairSynthesisSource(QuerySource):
    """ReQueST's comparisons: one synthesised pair per AF (its pair form,
    :mod:`rqst.pairs`), each through the same model and λ as that AF's label query."""

    def __init__(
        self,
        domain: Domain,
        method: MethodConfig,
        config: SynthesisConfig,
        *,
        ahead: Executor | None = None,
    ) -> None:
        self.names = method.afs
        self.domain = domain
        self.ahead = ahead
        self._prepared: dict[tuple[int, int], Future] = {}  # (iteration, slot) → a pair
        self._compiling: dict[int, Future] = {}  # slot → a compile-only synthesis
        self.class_rewards = jnp.asarray(domain.class_rewards)
        scale = method.scale or domain.embed_scale
        acqs = [parse_pair_acquisition(a) for a in method.afs]
        has_agent = type(domain).agent_visits is not Domain.agent_visits
        if any("visits" in a.needs for a in acqs) and not has_agent:
            raise ConfigError(
                f"{domain.name!r} has no agent to imagine visited states; use pair AFs u, "
                "uvar, pos, neg or n."
            )
        self.use_visits = any("visits" in a.needs for a in acqs)
        self.visit_every = method.visit_every
        self._visits: tuple[Any, Any] | None = None
        self._visits_for: int | None = None
        # A pair whose AF reads no labels may be made while the person answers another.
        self.use_data = ["data" in a.needs for a in acqs]
        max_reward = float(np.max(np.abs(domain.class_rewards)))
        self.synths = [
            make_pair_synthesiser(
                domain.model, acq, lam, config, gap=method.pair_gap, scale=scale,
                max_reward=max_reward,
            )
            for acq, lam in zip(acqs, method.lambdas, strict=True)
        ]  # fmt: skip

    def warm_up(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """Compiles every AF's pair synthesiser on `self.ahead`'s thread (one run each,
        results discarded) while the loop fits R̂ on D (without it, the first pair of each
        AF waited 2–4 s on nav)."""
        assert self.ahead is not None
        self._imagine_visits(state, key)  # the arguments' shapes, as a round will have them
        self._visits_for = None  # imagined on the unfitted R̂: the first round imagines anew
        for i in range(len(self.synths)):
            self._compiling[i] = self.ahead.submit(self._synthesise, i, state, key, self._visits)

    def _imagine_visits(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """(Pair AFs of visited states) the agent's visits, re-imagined on the current R̂
        every `visit_every` iterations."""
        window = state.iteration // self.visit_every
        if self.use_visits and self._visits_for != window:
            visits = self.domain.agent_visits(state.ensemble, key=jax.random.fold_in(key, 0x715175))
            assert visits is not None
            self._visits = (jnp.asarray(visits), jnp.ones((len(visits),)))
            self._visits_for = window

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Pair]:
        self._imagine_visits(state, key)
        for i, name in enumerate(self.names):
            settle(self._compiling.pop(i, None))
            future = self._prepared.get((state.iteration, i))
            if future is not None:
                out = take(future, self._synthesise, i, state, key, self._visits)
            else:
                out = self._synthesise(i, state, key, self._visits)
                if self.ahead is not None and not self.use_data[i]:
                    done: Future = Future()
                    done.set_result(out)
                    self._prepared[(state.iteration, i)] = done  # an undo replays it
            if i == 0 and self.ahead is not None:
                self._work_ahead(state, key)
            a, b, value, gap, steps, nonfinite = out
            if bool(nonfinite):
                print(
                    f"warning: NaN/inf met while synthesising a {name!r} pair at iteration "
                    f"{state.iteration}; those steps were skipped.",
                    file=sys.stderr,
                )
            yield to_pair(a, b, name, value=float(value), gap=float(gap), steps=int(steps))

    def _synthesise(
        self, i: int, state: LearnerState, key: PRNGKeyArray, visits: tuple[Any, Any] | None
    ) -> Any:
        out = self.synths[i](
            state.ensemble,
            state.data,
            state.pairs,
            self.class_rewards,
            visits=visits,
            key=jax.random.fold_in(key, 0x9A1 + i),
        )
        return jax.block_until_ready(out)

    def _work_ahead(self, state: LearnerState, key: PRNGKeyArray) -> None:
        """While the person answers this iteration's first pair, the pairs whose AF reads
        only R̂ are synthesised on `self.ahead`'s thread, from arguments taken now (R̂
        does not change within an iteration, so each equals the pair made in turn)."""
        assert self.ahead is not None
        if any(k[0] == state.iteration for k in self._prepared if k[1] > 0):
            return  # sent already (an undo replays the iteration)
        state = dataclasses.replace(state)
        self._prepared = {k: v for k, v in self._prepared.items() if k[0] == state.iteration}
        for i in range(1, len(self.synths)):
            if not self.use_data[i]:
                self._prepared[(state.iteration, i)] = self.ahead.submit(
                    self._synthesise, i, state, key, self._visits
                )


class MixedSource(QuerySource):
    """Both kinds of feedback: every iteration, the label source's queries, then the
    comparison source's pairs."""

    def __init__(self, *sources: QuerySource) -> None:
        self.sources = sources

    def warm_up(self, state: LearnerState, key: PRNGKeyArray) -> None:
        for source in self.sources:
            source.warm_up(state, key)

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query | Pair]:
        for i, source in enumerate(self.sources):
            yield from source.propose(state, key=jax.random.fold_in(key, 0xB07 + i))


def make_source(
    domain: Domain, method: MethodConfig, loop: LoopConfig, *, ahead: Executor | None = None
) -> QuerySource:
    """The QuerySource a MethodConfig names (`ahead`: see SynthesisSource): its label
    queries, its comparisons, or both (`method.feedback`).

    Raises:
        ConfigError: comparisons in a domain whose trajectories cannot be compared.
    """
    if method.feedback != "labels" and domain.no_comparisons:
        raise ConfigError(
            f"--method.feedback {method.feedback} asks for comparisons, but {domain.no_comparisons}"
        )
    n = method.queries_per_iter or default_af_count(method)
    labels: QuerySource | None = None
    pairs: QuerySource | None = None
    if method.feedback != "comparisons":
        if method.name == "rqst":
            labels = SynthesisSource(domain, method, loop.synthesis, ahead=ahead)
        else:
            labels = domain.baseline_source(method.name, n)
    if method.feedback != "labels":
        if method.name == "rqst":
            steps = pair_steps(domain, method, loop)
            config = dataclasses.replace(loop.synthesis, length=steps)
            pairs = PairSynthesisSource(domain, method, config, ahead=ahead)
        else:
            if method.name not in domain.baseline_names:
                domain.baseline_source(method.name, n)  # the error naming the baselines
            pairs = domain.pair_baseline_source(method.name, n, pair_steps(domain, method, loop))
    if pairs is None:
        return labels  # type: ignore[return-value]  # labels alone: set above
    if labels is None:
        return pairs
    return MixedSource(labels, pairs)


def pair_steps(domain: Domain, method: MethodConfig, loop: LoopConfig) -> int:
    """Transitions of each side of a run's pairs: `method.pair_length`, else a label
    query's (ReQueST's synthesis length, or the domain's baseline segments)."""
    if method.pair_length:
        return method.pair_length
    return loop.synthesis.length if method.name == "rqst" else domain.baseline_length


def default_af_count(method: MethodConfig) -> int:
    """How many queries ReQueST asks per refit by default in the method's domain: the
    number of its default AFs (the `afs` default of the domain's method config), so a
    baseline and ReQueST refit after the same number of labels unless told otherwise."""
    (afs,) = (f for f in dataclasses.fields(method) if f.name == "afs")
    return len(afs.default)  # type: ignore[arg-type]
