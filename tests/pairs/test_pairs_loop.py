"""Comparisons in the loop on nav: stored before use, replayed on resume, undone; the pair
AFs' gradients and the near-identical-pair guard; refusals."""

from __future__ import annotations

import sqlite3

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.conftest import TINY_MPC

from rqst.domains.mnist.run import MnistRunConfig
from rqst.domains.nav.config import NavConfig, NavEvalConfig, NavMethodConfig
from rqst.domains.nav.domain import NavDomain
from rqst.errors import ConfigError
from rqst.loop import LoopConfig, MethodConfig, SimulatedUser, run_loop
from rqst.loop.user import Undo
from rqst.optimize import OptimConfig
from rqst.pairs import (
    gap_penalty,
    make_pair_synthesiser,
    pair_distance,
    pair_information,
    parse_pair_acquisition,
)
from rqst.reward.ensemble import EnsembleConfig, init_ensemble
from rqst.store import LabelStore
from rqst.synthesis import SynthesisConfig
from rqst.types import ABSTAIN, EQUAL, PREFER_A, ComparisonSet, LabelledSet, Pair, Query

MPC = TINY_MPC
LOOP = LoopConfig(
    budget=6,
    eval_every=2,
    ensemble=EnsembleConfig(n_steps=100, refit_steps=20, batch_size=0),
    synthesis=SynthesisConfig(n_restarts=2, novelty_samples=16, optim=OptimConfig(max_steps=40)),
)
METHOD = MethodConfig(afs=("u", "pos"), lam=0.0, feedback="comparisons")
FP = "pairs-fingerprint"


@pytest.fixture(scope="module")
def domain() -> NavDomain:
    return NavDomain(
        NavConfig(max_steps=120), NavEvalConfig(n_episodes=1, train_env=False, mpc=MPC)
    )


def strip_time(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


class Comparer(SimulatedUser):
    """The simulated comparer; counts what it is asked and can be killed (Ctrl-C)."""

    def __init__(self, domain, interrupt_after=None, undo_at=None) -> None:
        super().__init__(domain)
        self.asked, self.interrupt_after, self.undo_at = 0, interrupt_after, undo_at

    def compare(self, pairs):
        if self.interrupt_after is not None and self.asked >= self.interrupt_after:
            raise KeyboardInterrupt
        self.asked += 1
        if self.asked == self.undo_at:
            raise Undo
        return super().compare(pairs)


def run(domain, path, user, method=METHOD, loop=LOOP):
    return run_loop(
        domain, method, loop, store=LabelStore(path / "l.db", FP),
        metrics_path=path / "m.jsonl", user=user, progress=False,
    )  # fmt: skip


@pytest.fixture(scope="module")
def reference(domain, tmp_path_factory):
    d = tmp_path_factory.mktemp("pairs")
    user = Comparer(domain)
    return {"result": run(domain, d, user), "dir": d, "asked": user.asked}


@pytest.mark.slow  # a run of the loop: its fit, synthesis and agent compile
def test_a_run_of_comparisons_stores_each_answer_and_fits_on_them(reference):
    store = LabelStore(reference["dir"] / "l.db", FP)
    records = store.comparison_records()
    assert len(records) == LOOP.budget == reference["asked"] == store.count()
    assert [(it, slot) for it, slot, *_ in records] == [(i, s) for i in range(3) for s in (0, 1)]
    assert {r[2].source for r in records} == {"u", "pos"}
    assert all(r[4] == "simulated" for r in records)
    result = reference["result"]
    assert result.pairs is not None and result.pairs.size == LOOP.budget
    assert [r["n_queries"] for r in result.records] == [0, 2, 4, 6]
    assert result.ensemble.bt_log_scale is not None  # the model fitted comparisons
    assert not store.records()[1:]  # only the demonstration's labels: no label query


@pytest.mark.slow  # a run of the loop: its fit, synthesis and agent compile
def test_resume_after_a_kill_equals_the_uninterrupted_run(domain, reference, tmp_path):
    with pytest.raises(KeyboardInterrupt):
        run(domain, tmp_path, Comparer(domain, interrupt_after=3))
    assert LabelStore(tmp_path / "l.db", FP).count() == 3
    user = Comparer(domain)
    resumed = run(domain, tmp_path, user)
    assert user.asked == LOOP.budget - 3  # the stored answers were replayed, not asked again
    assert strip_time(resumed.records) == strip_time(reference["result"].records)
    assert np.array_equal(resumed.pairs.answers, reference["result"].pairs.answers)


@pytest.mark.slow  # a run of the loop: its fit, synthesis and agent compile
def test_an_undone_comparison_is_kept_asked_again_and_the_run_is_unchanged(
    domain, reference, tmp_path
):
    user = Comparer(domain, undo_at=4)  # the 4th question: undo the 3rd answer (slot 0)
    result = run(domain, tmp_path, user)
    store = LabelStore(tmp_path / "l.db", FP)
    undone = store.retracted_comparisons()
    assert [(it, slot) for it, slot, *_ in undone] == [(1, 0)]
    assert strip_time(result.records) == strip_time(reference["result"].records)
    assert len(store.comparison_records()) == LOOP.budget


class AheadComparer(Comparer):
    work_ahead = True  # as a person at a browser: pairs are made while they answer


@pytest.mark.slow  # a run of the loop: its fit, synthesis and agent compile
def test_pairs_made_ahead_while_a_person_answers_are_the_pairs_made_in_turn(
    domain, reference, tmp_path
):
    result = run(domain, tmp_path, AheadComparer(domain))
    assert strip_time(result.records) == strip_time(reference["result"].records)
    assert np.array_equal(result.pairs.features_b, reference["result"].pairs.features_b)


def test_the_store_round_trips_comparisons_and_refuses_a_taken_slot(tmp_path):
    store = LabelStore(tmp_path / "s.db", FP)
    side = lambda x: Query(np.full((2, 2), x, np.float32), np.full((2, 2), x, np.float32),
                           np.full((3, 2), x, np.float32), "u")  # fmt: skip
    pair = Pair(side(0.1), side(0.9), "u", {"value": 0.5})
    store.add_comparison(0, 0, pair, PREFER_A, answered_by="web")
    store.add_comparison(0, 1, pair, ABSTAIN)
    got, answer = store.get_comparison(0, 0)
    assert answer == PREFER_A and got.info == {"value": 0.5}
    assert np.array_equal(got.b.states, pair.b.states)
    store.verify(3)
    with pytest.raises(Exception, match="already"):
        store.add_comparison(0, 1, pair, EQUAL)
    assert store.retract(0, 1).tolist() == [ABSTAIN]
    assert store.retracted_comparisons() == [(0, 1, "u", ABSTAIN, None)]
    assert store.count() == 1
    with pytest.raises(Exception, match="answer"):
        store.add_comparison(0, 1, pair, 7)
    assert store.count() == 1
    pairs = store.comparison_set(2, 2, 2)
    assert pairs.size == 1 and pairs.padded(4).mask.tolist() == [True, False, False, False]


def test_a_store_from_before_comparisons_opens_and_keeps_its_rows(tmp_path):
    path = tmp_path / "old.db"
    store = LabelStore(path, FP)
    q = Query(np.zeros((1, 2), np.float32), np.zeros((1, 2), np.float32),
              np.zeros((2, 2), np.float32), "u")  # fmt: skip
    store.add(0, 0, q, np.array([1], np.int32))
    with sqlite3.connect(path) as db:  # as a store written before comparisons existed
        db.execute("DROP TABLE comparisons")
        db.execute("DROP TABLE retracted_comparisons")
    old = LabelStore(path, FP, read_only=True)
    assert old.comparison_records() == [] and old.count() == 1
    reopened = LabelStore(path, FP)
    reopened.verify(3)
    assert reopened.count() == 1 and reopened.comparison_records() == []


def test_the_default_method_keeps_the_fingerprint_of_a_run_of_labels():
    from rqst.configs import _fingerprinted, fingerprint
    from rqst.domains.nav.run import NavRunConfig

    plain = NavRunConfig()
    payload = str(_fingerprinted(plain))
    for option in ("feedback", "pair_length", "pair_gap", "ranking"):
        assert option not in payload
    assert fingerprint(plain) == "1a113aa97b71a95a"  # as before comparisons existed
    pairs = NavRunConfig(method=NavMethodConfig(feedback="comparisons"))
    assert fingerprint(pairs) != fingerprint(plain)


def test_mnist_refuses_comparisons_before_anything_is_written(tmp_path):
    with pytest.raises(ConfigError, match="one step each"):
        MnistRunConfig(run_dir=tmp_path / "r", method=MethodConfig(feedback="comparisons"))
    assert not (tmp_path / "r").exists()


def test_an_unknown_pair_af_and_feedback_are_clear_errors():
    with pytest.raises(ConfigError, match="pair acquisition"):
        MethodConfig(afs=("u", "zz"), feedback="comparisons")
    with pytest.raises(ConfigError, match="feedback"):
        MethodConfig(feedback="pairs")


REWARDS = jnp.asarray([-10.0, 0.0, 1.0])


def fd_check(f, x, eps=1e-3):
    g = np.asarray(jax.grad(f)(x))
    flat = np.asarray(x).ravel()
    for i in range(0, flat.size, max(1, flat.size // 6)):
        up, down = flat.copy(), flat.copy()
        up[i] += eps
        down[i] -= eps
        num = (
            float(f(jnp.asarray(up.reshape(x.shape))))
            - float(f(jnp.asarray(down.reshape(x.shape))))
        ) / (2 * eps)
        assert g.ravel()[i] == pytest.approx(num, rel=0.05, abs=2e-3)


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("u", marks=pytest.mark.slow),  # compiles a Bradley–Terry pair AF's grad
        "uvar",
        "pos",
        pytest.param("n", marks=pytest.mark.slow),
    ],
)
def test_pair_af_gradients_match_finite_differences(name):
    ens = init_ensemble(
        2, 3, EnsembleConfig(hidden=(16, 16)), key=jax.random.key(1), comparisons=True
    )
    rng = np.random.default_rng(0)
    ref_e = jnp.asarray(rng.uniform(size=(8, 2)), jnp.float32)
    weights = jnp.full((8,), 1 / 8)
    af = parse_pair_acquisition(name).bind(ens, ref_e, weights, REWARDS, scale=0.05)
    fb = jnp.asarray(rng.uniform(size=(3, 2)), jnp.float32)
    fa = jnp.asarray(rng.uniform(size=(3, 2)), jnp.float32)
    fd_check(lambda a: af(a, a, fb, fb), fa)


def test_identical_sides_carry_no_information_whatever_the_members_say():
    ens = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(2), comparisons=True)
    x = jnp.asarray([[0.2, 0.4], [0.6, 0.1]])
    assert float(pair_information(ens, x, x, REWARDS)) == pytest.approx(0.0, abs=1e-6)
    assert float(pair_information(ens, x, x[::-1] * 0.3, REWARDS)) > 0


@pytest.mark.slow  # four syntheses of 300 Adam steps, twice compiled
def test_the_guard_keeps_synthesised_sides_apart(domain):
    """J_n summed over two sides is largest with both at the state farthest from the data
    (the far corner): without the guard the sides meet there; with it they stay at least
    g·ℓ apart."""
    x = np.asarray([[0.1, 0.1], [0.12, 0.1]], np.float32)
    data = LabelledSet(x, x, np.array([1, 1], np.int32), np.zeros(2, np.int32)).padded(4)
    ens = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(0), comparisons=True)
    pairs = ComparisonSet.empty(1, 2, 2).padded(2)
    config = SynthesisConfig(
        n_restarts=1, novelty_samples=0, optim=OptimConfig(lr=0.02, max_steps=300)
    )
    gaps = {}
    for g in (0.0, 2.0):
        synth = make_pair_synthesiser(
            domain.model, parse_pair_acquisition("n"), 0.0, config,
            gap=g, scale=0.05, max_reward=10.0,
        )  # fmt: skip
        gaps[g] = sorted(
            float(synth(ens, data, pairs, REWARDS, key=jax.random.key(k))[3]) for k in range(4)
        )
    assert gaps[0.0][2] < 0.07  # most unguarded pairs are nearly one state twice
    assert gaps[2.0][0] > 0.95 * 2.0 * 0.05
    assert float(gap_penalty(jnp.float32(0.0), 0.1, 5.0)) == 5.0
    assert float(gap_penalty(jnp.float32(0.2), 0.1, 5.0)) == 0.0
    assert float(pair_distance(jnp.zeros((2, 2)), jnp.ones((2, 2)))) == pytest.approx(2**0.5)


@pytest.mark.slow  # runs in their own processes: `make test-slow`
def test_a_run_of_comparisons_killed_with_sigkill_resumes_to_the_uninterrupted_run(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from rqst.results import read_metrics

    flags = [
        *("--method.feedback", "comparisons", "--method.afs", "u", "pos"),
        *("--loop.budget", "12", "--loop.eval-every", "6", "--nav.max-steps", "100"),
        *("--evaluation.n-episodes", "1", "--evaluation.no-train-env", "--no-progress"),
        *("--loop.ensemble.n-steps", "200"),
    ]
    code = "import sys; from rqst.cli import main; sys.exit(main(sys.argv[1:]))"

    def start(run_dir, resume=False):
        args = (
            ["run", "--resume", str(run_dir)]
            if resume
            else ["run", "nav", "--run-dir", str(run_dir), *flags]
        )
        return subprocess.Popen(
            [sys.executable, "-c", code, *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )

    def answers(run_dir) -> int:
        try:
            with sqlite3.connect(run_dir / "labels.sqlite") as db:
                return db.execute("SELECT COUNT(*) FROM comparisons").fetchone()[0]
        except sqlite3.Error:
            return 0

    killed, whole = tmp_path / "killed", tmp_path / "whole"
    proc = start(killed)
    try:
        deadline = time.monotonic() + 300
        while answers(killed) < 5 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert answers(killed) >= 5, proc.stderr.read() if proc.poll() is not None else ""
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=30)  # reaped, its pipe closed
    kept = answers(killed)
    assert 5 <= kept < 12
    for run_dir, resume in ((killed, True), (whole, False)):
        p = start(run_dir, resume)
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    assert answers(killed) == answers(whole) == 12

    def rows(run_dir):
        with sqlite3.connect(run_dir / "labels.sqlite") as db:
            return db.execute("SELECT iteration, slot, source, a, b, answer FROM comparisons"
                              " ORDER BY iteration, slot").fetchall()  # fmt: skip

    assert rows(killed) == rows(whole)
    strip = lambda rs: [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rs]
    assert strip(read_metrics(killed / "metrics.jsonl")) == strip(
        read_metrics(whole / "metrics.jsonl")
    )


@pytest.mark.slow  # two runs of 24 comparisons with a full evaluation each
def test_synthesised_comparisons_rank_trajectories_better_than_real_rollout_pairs(tmp_path):
    """On a small budget, comparisons alone teach R̂ the ranking of held-out trajectories
    (the trap's among them) far better than comparisons of train-env rollouts, which
    never go near the trap. Ranking, not the agent's success: see the README's results
    for why an agent on R̂ from comparisons alone does not reliably finish."""
    nav = NavDomain(NavConfig(max_steps=150), NavEvalConfig(n_episodes=1, train_env=False, mpc=MPC))
    loop = LoopConfig(budget=24, eval_every=24, ranking=True, seed=0)
    scores = {}
    for name, method in (
        (
            "synthesised",
            MethodConfig(afs=("u", "pos", "neg", "n"), lam=0.0, feedback="comparisons"),
        ),
        ("rollouts", MethodConfig(name="random-rollout", feedback="comparisons")),
    ):
        d = tmp_path / name
        d.mkdir()
        result = run_loop(nav, method, loop, store=LabelStore(d / "l.db", FP), progress=False)
        scores[name] = result.records[-1]["eval/pair_accuracy"]
    assert scores["synthesised"] > 0.8
    assert scores["synthesised"] > scores["rollouts"] + 0.2, scores
