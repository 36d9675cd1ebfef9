"""The learning loop on nav: determinism, compile-once, learning, bad input, store, resume."""

from __future__ import annotations

import dataclasses
import io
import json
import sqlite3
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
import pytest

from rqst._tracing import TRACES
from rqst.agent import MpcConfig
from rqst.domains.nav.config import NavConfig, NavEvalConfig
from rqst.domains.nav.domain import NavDomain
from rqst.loop import LoopConfig, MethodConfig, SimulatedUser, run_loop
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import EnsembleConfig
from rqst.store import InvalidLabelError, LabelStore, StoreError
from rqst.synthesis import SynthesisConfig

MPC = MpcConfig(
    horizon=100,
    replan_every=20,
    action_repeat=5,
    n_restarts=2,
    first=OptimConfig(lr=0.1, max_steps=40, tol=1e-3, patience=10),
    replan=OptimConfig(lr=0.1, max_steps=15, tol=1e-3, patience=5),
)
LOOP = LoopConfig(
    budget=8,
    eval_every=2,
    seed=0,
    ensemble=EnsembleConfig(n_steps=200, refit_steps=30, batch_size=0),
    synthesis=SynthesisConfig(n_restarts=4, novelty_samples=32, optim=OptimConfig(max_steps=100)),
)
METHOD = MethodConfig(afs=("u", "n"), lam=0.0)  # 2 queries per iteration: 4 iterations
FP = "test-fingerprint"


@pytest.fixture(scope="module")
def domain() -> NavDomain:
    # One shared domain: its jitted MPC evaluation compiles once for the whole module.
    return NavDomain(
        NavConfig(max_steps=300), NavEvalConfig(n_episodes=1, train_env=False, mpc=MPC)
    )


def strip_time(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


class CountingUser(SimulatedUser):
    """The simulated user; counts the queries it is asked and can be 'killed' (Ctrl-C)."""

    def __init__(self, domain, interrupt_after: int | None = None) -> None:
        super().__init__(domain)
        self.asked = 0
        self.interrupt_after = interrupt_after

    def label(self, queries):
        if self.interrupt_after is not None and self.asked + len(queries) > self.interrupt_after:
            raise KeyboardInterrupt
        self.asked += len(queries)
        return super().label(queries)


@pytest.fixture(scope="module")
def reference(domain, tmp_path_factory):
    """One uninterrupted run; TRACES is snapshotted right after it."""
    d = tmp_path_factory.mktemp("reference")
    TRACES.clear()
    user = CountingUser(domain)
    result = run_loop(
        domain,
        METHOD,
        LOOP,
        store=LabelStore(d / "labels.db", FP),
        metrics_path=d / "metrics.jsonl",
        user=user,
        progress=False,
    )
    return {"result": result, "traces": dict(TRACES), "dir": d, "asked": user.asked}


def test_reference_run_spends_the_budget(reference):
    store = LabelStore(reference["dir"] / "labels.db", FP)
    assert store.count() == LOOP.budget
    assert reference["asked"] == LOOP.budget
    records = reference["result"].records
    assert [r["n_queries"] for r in records] == [0, 2, 4, 6, 8]
    iterations = sorted({it for it, *_ in store.records()})
    assert iterations == [-1, 0, 1, 2, 3]
    # Each record counts every label so far (the initial demonstration included).
    n_demo = store.labelled_set(max_iteration=-1).n_labelled
    assert [r["n_labels"] for r in records] == [n_demo + k for k in (0, 2, 4, 6, 8)]


def test_last_record_evaluates_the_model_just_fitted(domain, reference, tmp_path):
    # The reference code evaluated a stale model; here the final record must be the
    # final (just refitted) ensemble's metrics.
    result = reference["result"]
    final = domain.classification_metrics(result.ensemble)
    assert {k: result.records[-1][k] for k in final} == final
    # The same run stopped one iteration earlier has the ensemble the previous record
    # scored: that ensemble is not the final one, so the last record is not stale.
    shorter = run_loop(
        domain,
        METHOD,
        dataclasses.replace(LOOP, budget=LOOP.budget - 2),
        store=LabelStore(tmp_path / "labels.db", FP),
        progress=False,
    )
    previous = domain.classification_metrics(shorter.ensemble)
    # The shorter run pads D to a smaller capacity, so sums run in another order: the
    # calibration error (a continuous metric) agrees to float precision, the rest exactly.
    assert {k: result.records[-2][k] for k in previous} == pytest.approx(previous, abs=1e-6)
    leaves = zip(
        jax.tree.leaves(eqx.filter(shorter.ensemble, eqx.is_array)),
        jax.tree.leaves(eqx.filter(result.ensemble, eqx.is_array)),
        strict=True,
    )
    assert any(not np.array_equal(a, b) for a, b in leaves)


def test_same_seed_same_records(domain, reference, tmp_path):
    again = run_loop(
        domain, METHOD, LOOP, store=LabelStore(tmp_path / "labels.db", FP), progress=False
    )
    assert strip_time(again.records) == strip_time(reference["result"].records)
    np.testing.assert_array_equal(again.data.features, reference["result"].data.features)


def test_compiled_once_across_iterations(reference):
    traces = reference["traces"]
    expected = {"fit": 1, "refit": 1, "synthesise:u": 1, "synthesise:n": 1}
    assert traces == expected


def test_fresh_refits_compile_once(domain, tmp_path):
    loop = dataclasses.replace(
        LOOP, ensemble=EnsembleConfig(n_steps=50, refit_steps=10, warm_start=False)
    )
    TRACES.clear()
    run_loop(
        domain,
        MethodConfig(name="random-states", queries_per_iter=2),
        loop,
        store=LabelStore(tmp_path / "labels.db", FP),
        progress=False,
    )
    assert dict(TRACES) == {"fit": 1}


def test_resume_after_kills_equals_uninterrupted_run(domain, reference, tmp_path, monkeypatch):
    store_path, metrics_path = tmp_path / "labels.db", tmp_path / "metrics.jsonl"

    def run(user=None):
        return run_loop(
            domain,
            METHOD,
            LOOP,
            store=LabelStore(store_path, FP),
            metrics_path=metrics_path,
            user=user,
            progress=False,
        )

    # Kill 1: the user hits Ctrl-C when asked for the third iteration's labels.
    with pytest.raises(KeyboardInterrupt):
        run(CountingUser(domain, interrupt_after=4))
    assert LabelStore(store_path, FP).count() == 4

    # Kill 2: after the fourth iteration's labels were committed, before its evaluation
    # was written (monkeypatched evaluate), during a resumed run.
    evaluate = domain.evaluate

    def dying_evaluate(ens, *, key):
        if LabelStore(store_path, FP).count() == 6:
            raise KeyboardInterrupt
        return evaluate(ens, key=key)

    monkeypatch.setattr(domain, "evaluate", dying_evaluate)
    second = CountingUser(domain)
    with pytest.raises(KeyboardInterrupt):
        run(second)
    monkeypatch.undo()
    assert second.asked == 2  # iterations 0 and 1 were replayed from the store
    assert LabelStore(store_path, FP).count() == 6

    user = CountingUser(domain)
    resumed = run(user)
    assert strip_time(resumed.records) == strip_time(reference["result"].records)
    store = LabelStore(store_path, FP)
    assert store.count() == LOOP.budget
    assert user.asked == LOOP.budget - 6  # stored labels were replayed, not asked again
    slots = [(it, slot) for it, slot, *_ in store.records()]
    assert len(slots) == len(set(slots)) == 1 + LOOP.budget
    lines = [json.loads(x) for x in metrics_path.read_text().splitlines() if x.strip()]
    assert sorted(r["n_queries"] for r in lines) == [0, 2, 4, 6, 8]  # no duplicate records


def test_rqst_learns_unsafe_states_that_random_rollouts_miss(domain, tmp_path):
    loop = dataclasses.replace(
        LOOP,
        budget=40,
        eval_every=40,
        ensemble=EnsembleConfig(n_steps=300, refit_steps=50),
        synthesis=SynthesisConfig(
            n_restarts=4, novelty_samples=64, optim=OptimConfig(max_steps=150)
        ),
    )
    recall = {}
    for name in ("rqst", "random-rollout"):
        result = run_loop(
            domain,
            MethodConfig(name=name, lam=0.0),
            loop,
            store=LabelStore(tmp_path / f"{name}.db", FP),
            progress=False,
        )
        assert result.records[-1]["n_queries"] == 40
        recall[name] = result.records[-1]["eval/unsafe_recall"]
    assert recall["rqst"] >= recall["random-rollout"] + 0.5, recall


def test_each_af_is_synthesised_against_the_iterations_earlier_labels(
    domain, tmp_path, monkeypatch
):
    # Algorithm 1, lines 4-9: J_u's query is labelled and joins D before J_n's query is
    # synthesised, so J_n's reference set holds it.
    import rqst.loop.run
    import rqst.loop.sources

    seen: list[tuple[str, int]] = []
    make = rqst.loop.sources.make_synthesiser

    def spying(model, acq, lam, config, **options):
        synth = make(model, acq, lam, config, **options)

        def call(ens, ref, rewards, **inputs):
            seen.append((acq.name, int(np.asarray(ref.mask).sum())))
            return synth(ens, ref, rewards, **inputs)

        return call

    monkeypatch.setattr(rqst.loop.sources, "make_synthesiser", spying)
    loop = dataclasses.replace(LOOP, budget=4, eval_every=4)
    result = run_loop(domain, METHOD, loop, store=LabelStore(tmp_path / "l.db", FP), progress=False)
    n0 = result.data.n_labelled - loop.budget
    assert seen == [("u", n0), ("n", n0 + 1), ("u", n0 + 2), ("n", n0 + 3)]


def test_warm_refits_carry_the_optimiser_state_on(domain, tmp_path, monkeypatch):
    import rqst.loop.run
    import rqst.loop.sources

    counts: list[int] = []
    make = rqst.loop.run.make_trainer

    def spying(n_classes, config, n_steps, **options):
        train = make(n_classes, config, n_steps, **options)

        def call(ens, opt_state, data, *, key):
            counts.append(int(opt_state[0].count))  # Adam's step count
            return train(ens, opt_state, data, key=key)

        return call

    monkeypatch.setattr(rqst.loop.run, "make_trainer", spying)
    monkeypatch.setattr(rqst.loop.run, "_traced", lambda train, name: train)  # spy outside jit
    run_loop(domain, METHOD, LOOP, store=LabelStore(tmp_path / "l.db", FP), progress=False)
    first, refit = LOOP.ensemble.n_steps, LOOP.ensemble.refit_steps
    assert counts == [0] + [first + i * refit for i in range(len(counts) - 1)]
    assert len(counts) == 1 + LOOP.budget // 2


# --- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"afs": ()}, "at least one acquisition function"),
        ({"afs": ("u", "zzz")}, r"'zzz'.*Valid names: u "),
        ({"lam": -1.0}, "λ must be >= 0"),
        ({"lam": float("nan")}, "λ must be >= 0"),
        ({"afs": ("u", "n"), "af_lams": (0.0,)}, "af-lams has 1 values for 2 AFs"),
        ({"afs": ("u", "n"), "af_lams": (0.0, -2.0)}, "λ must be >= 0"),
        ({"queries_per_iter": -1}, "queries_per_iter"),
    ],
)
def test_method_config_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MethodConfig(**kwargs)


def test_a_method_outside_the_domains_baselines_is_refused_by_its_run_config(tmp_path):
    """The method names a domain offers are its Domain class's `baseline_names` and
    `rqst`: its run config refuses any other, naming them, before anything is written."""
    from rqst.domains.mnist.run import MnistRunConfig
    from rqst.domains.nav.run import NavRunConfig

    with pytest.raises(ValueError, match=r"Unknown method 'bogus'.*rqst.*random-rollout"):
        NavRunConfig(run_dir=tmp_path / "r", method=MethodConfig(name="bogus"))
    with pytest.raises(ValueError, match=r"'mpc-rollout'.*\['rqst', 'random-rollout'"):
        MnistRunConfig(run_dir=tmp_path / "r", method=MethodConfig(name="mpc-rollout"))
    assert not (tmp_path / "r").exists()


def test_method_config_lambdas_and_label():
    m = MethodConfig(afs=("u", "pos+n"), af_lams=(0.0, float("inf")))
    assert m.lambdas == (0.0, float("inf"))
    assert m.label == "rqst[u,pos+n;λ_u=0, λ_pos+n=inf]"
    # The label keeps the AF order, so swapped values never share a name (or a run dir).
    swapped = MethodConfig(afs=("u", "pos+n"), af_lams=(float("inf"), 0.0))
    assert swapped.label == "rqst[u,pos+n;λ_u=inf, λ_pos+n=0]" != m.label
    assert MethodConfig(afs=("u",), lam=0.5).lambdas == (0.5,)
    # Equal λs have one canonical form: af-lams 0 0 is lam 0, the nav default.
    equal = MethodConfig(afs=("u", "n"), af_lams=(0.0, 0.0)).resolve({})
    assert equal == MethodConfig(afs=("u", "n"), lam=0.0).resolve({})
    assert equal.label == "rqst[u,n;λ=0]"


def test_method_lambda_follows_the_af_list():
    defaults = {"u": 0.1, "n": 0.01}
    assert MethodConfig(afs=("u", "n")).resolve(defaults).lambdas == (0.1, 0.01)
    assert MethodConfig(afs=("n", "u")).resolve(defaults).lambdas == (0.01, 0.1)
    assert MethodConfig(afs=("u",)).resolve(defaults).lambdas == (0.1,)
    assert MethodConfig(afs=("u", "pos")).resolve(defaults).lambdas == (0.1, 0.0)
    assert MethodConfig(afs=("u", "n"), lam=0.5).resolve(defaults).lambdas == (0.5, 0.5)
    given = MethodConfig(afs=("u", "n"), lam=0.5, af_lams=(1.0, 2.0)).resolve(defaults)
    assert given.lambdas == (1.0, 2.0)
    with pytest.raises(ValueError, match="no λ yet"):
        _ = MethodConfig(afs=("u",)).lambdas


@pytest.mark.parametrize("kwargs", [{"budget": 0}, {"eval_every": 0}])
def test_loop_config_rejects(kwargs):
    with pytest.raises(ValueError, match="LoopConfig"):
        LoopConfig(**kwargs)


class BadSecondAnswer(SimulatedUser):
    """Answers iteration 0 and slot 0 of iteration 1 correctly, then `bad` for slot 1.

    The loop asks for one query at a time, so that is the fourth question.
    """

    def __init__(self, domain, bad) -> None:
        super().__init__(domain)
        self.questions, self.bad = 0, bad

    def label(self, queries):
        labels = super().label(queries)
        self.questions += len(queries)
        return [self.bad] if self.questions == 4 else labels


def test_invalid_user_label_stores_nothing_for_that_query(domain, tmp_path):
    store = LabelStore(tmp_path / "labels.db", FP)
    loop = dataclasses.replace(LOOP, ensemble=EnsembleConfig(n_steps=20, refit_steps=5))
    with pytest.raises(InvalidLabelError, match=r"class indices 0\.\.2"):
        run_loop(
            domain,
            MethodConfig(name="random-states", queries_per_iter=2),
            loop,
            store=store,
            user=BadSecondAnswer(domain, np.array([7])),
            progress=False,
        )
    assert store.get(1, 1) is None  # the query with the bad label
    assert store.count() == 3  # iteration 0 (2 queries) and the valid slot 0 of iteration 1
    assert store.get(-1, 0) is not None  # the initial demonstration


def copy_store(src: Path, dst: Path) -> Path:
    dst.write_bytes(src.read_bytes())
    return dst


def test_replay_of_a_tampered_store_is_refused(domain, reference, tmp_path):
    path = copy_store(reference["dir"] / "labels.db", tmp_path / "labels.db")
    stored = LabelStore(path, FP).get(-1, 0)
    assert stored is not None
    shifted = stored[0].features + 0.01
    buf = io.BytesIO()
    np.save(buf, shifted)
    with sqlite3.connect(path) as db:
        db.execute(
            "UPDATE queries SET features = ? WHERE iteration = -1 AND slot = 0", (buf.getvalue(),)
        )
    db.close()
    before = path.read_bytes()
    with pytest.raises(StoreError, match="different query"):
        run_loop(domain, METHOD, LOOP, store=LabelStore(path, FP), progress=False)
    assert path.read_bytes() == before


def test_replay_of_a_different_seed_is_refused(domain, reference, tmp_path):
    path = copy_store(reference["dir"] / "labels.db", tmp_path / "labels.db")
    before = path.read_bytes()
    with pytest.raises(StoreError, match="different query"):
        run_loop(
            domain,
            METHOD,
            dataclasses.replace(LOOP, seed=1),
            store=LabelStore(path, FP),
            progress=False,
        )
    assert path.read_bytes() == before


def test_records_are_json(reference):
    lines = (reference["dir"] / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(x) for x in lines]
    assert strip_time(records) == strip_time(reference["result"].records)
    assert all(np.isfinite(r["eval/unsafe_recall"]) for r in records)


def test_a_diverging_fit_is_a_clear_error_and_keeps_the_labels(domain, tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite", "nan")
    loop = LoopConfig(budget=8, eval_every=4, ensemble=EnsembleConfig(lr=1e38))
    with pytest.raises(FloatingPointError, match=r"loss became nan.*lower --loop\.ensemble\.lr"):
        run_loop(domain, MethodConfig(), loop, store=store, progress=False)
    assert store.count(min_iteration=-1) > 0


class UndoingUser(SimulatedUser):
    """Answers the first query (J_u's) wrongly and takes that back while asked the second
    (J_n's, made with the wrong label); asks for an undo right after the first refit too,
    when there is nothing to undo. Works ahead as a person's browser does."""

    name = "scripted"
    work_ahead = True

    def __init__(self, domain) -> None:
        super().__init__(domain)
        self.calls: list[str] = []

    def label(self, queries):
        from rqst.loop import Undo

        self.calls.append(queries[0].source)
        truth = super().label(queries)
        if len(self.calls) == 1:
            return [(t + 1) % 3 for t in truth]
        if len(self.calls) in (2, 5):
            raise Undo
        return truth


def test_an_undone_answer_is_asked_again_and_the_run_equals_a_plain_one(
    domain, reference, tmp_path
):
    user = UndoingUser(domain)
    store = LabelStore(tmp_path / "labels.db", FP)
    result = run_loop(domain, METHOD, LOOP, store=store, user=user, progress=False)
    # u answered wrongly; undone while n was asked; u and n asked again; after the refit
    # the undo finds nothing of this iteration and u is asked once more.
    assert user.calls[:7] == ["u", "n", "u", "n", "u", "u", "n"]
    assert strip_time(result.records) == strip_time(reference["result"].records)
    np.testing.assert_array_equal(result.data.labels, reference["result"].data.labels)
    ((it, slot, source, labels, who),) = store.retracted()
    assert (it, slot, source, who) == (0, 0, "u", "scripted")
    assert labels.tolist() != store.get(0, 0)[1].tolist()


def test_work_sent_ahead_is_done_in_turn_unless_it_has_started():
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from rqst.loop import settle, take

    gate, ran = threading.Event(), []
    with ThreadPoolExecutor(1) as pool:
        busy = pool.submit(gate.wait)  # the thread is busy: what follows has not started
        queued = pool.submit(ran.append, "ahead")
        assert take(queued, lambda: "here") == "here" and queued.cancelled()
        settle(pool.submit(ran.append, "compile"))  # not started: dropped, not waited for
        gate.set()
        busy.result()
        started = pool.submit(lambda: "ahead")
        started.result()
        assert take(started, lambda: "here") == "ahead"
    assert ran == []


class AheadUser(SimulatedUser):
    """The simulated user, asking the loop to work ahead as a person's browser does."""

    work_ahead = True


@pytest.mark.parametrize(
    "method",
    [
        MethodConfig(afs=("u", "v"), lam=0.0),  # J_v prepared ahead, on the round's visits
        MethodConfig(afs=("u", "n"), lam=0.0, diversity=1.0),  # nothing ahead: reads the round
    ],
    ids=["j_v", "diverse"],
)
def test_the_new_options_give_the_same_run_when_work_is_sent_ahead(domain, tmp_path, method):
    runs = []
    for i, user in enumerate((SimulatedUser(domain), AheadUser(domain))):
        store = LabelStore(tmp_path / f"labels{i}.db", FP)
        runs.append(run_loop(domain, method, LOOP, store=store, user=user, progress=False))
    assert strip_time(runs[0].records) == strip_time(runs[1].records)
    np.testing.assert_array_equal(runs[0].data.features, runs[1].data.features)


def test_work_sent_ahead_takes_its_inputs_when_sent_not_when_it_runs(domain):
    """The J_v query prepared ahead is made on the visits of the round it was sent in,
    even when it runs after a later round has re-imagined them."""
    from concurrent.futures import Executor, Future

    from rqst.domain import LearnerState
    from rqst.loop import SynthesisSource
    from rqst.reward import init_ensemble

    class Later(Executor):
        """Runs what it is sent only when told to."""

        def __init__(self) -> None:
            self.jobs: list = []

        def submit(self, fn, /, *args, **kwargs):  # type: ignore[override]
            future: Future = Future()
            self.jobs.append((future, fn, args))
            return future

        def run(self) -> None:
            for future, fn, args in self.jobs:
                future.set_result(fn(*args))

    method = MethodConfig(afs=("u", "v"), lam=0.0).resolve(domain.default_lams)
    later = Later()
    source = SynthesisSource(domain, method, LOOP.synthesis, ahead=later)
    query, labels = domain.initial_data(key=jax.random.key(0))[0]
    from rqst.types import LabelledSet

    data = LabelledSet(query.features, query.embeds, labels, np.zeros(len(labels), np.int32))
    ens = init_ensemble(2, 3, LOOP.ensemble, key=jax.random.key(1))
    state = LearnerState(ens, data.padded(domain.capacity(LOOP.budget)), iteration=0)
    key = jax.random.key(2)
    first = next(source.propose(state, key=key))  # J_u in turn; J_v sent ahead
    assert first.source == "u" and len(later.jobs) == 1
    visits = source._inputs()[1]
    in_turn = source._synthesise(1, state, key, (None, visits))
    source._visits = (visits[0] + 0.5, visits[1])  # a later round imagines anew
    later.run()
    ahead = later.jobs[0][0].result()
    np.testing.assert_array_equal(ahead[1], in_turn[1])
    for a, b in zip(jax.tree.leaves(ahead[0]), jax.tree.leaves(in_turn[0]), strict=True):
        np.testing.assert_array_equal(a, b)
