"""The MPC-rollout baseline: its rollout cache belongs to one run, and it resumes exactly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tests.conftest import TINY_MPC, InterruptingUser

from rqst.domains.nav.config import NavConfig, NavEvalConfig
from rqst.domains.nav.domain import NavDomain
from rqst.loop import LoopConfig, MethodConfig, run_loop
from rqst.reward.ensemble import EnsembleConfig
from rqst.store import LabelStore

METHOD = MethodConfig(name="mpc-rollout", queries_per_iter=2)
LOOP = LoopConfig(budget=8, eval_every=4, ensemble=EnsembleConfig(n_steps=100, refit_steps=20))


def make_domain(rollout_every: int = 2) -> NavDomain:
    # rollout_every=2: iterations 0-1 share one rollout, 2-3 the next.
    evaluation = NavEvalConfig(
        n_episodes=1, train_env=False, mpc=TINY_MPC, rollout_every=rollout_every
    )
    return NavDomain(NavConfig(max_steps=150), evaluation)


@pytest.fixture(scope="module")
def domain() -> NavDomain:
    return make_domain()


def strip(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


def run(domain, path, seed=0, user=None, metrics=None):
    loop = dataclasses.replace(LOOP, seed=seed)
    result = run_loop(
        domain,
        METHOD,
        loop,
        store=LabelStore(path, "fp"),
        metrics_path=metrics,
        user=user,
        progress=False,
    )
    return result, LabelStore(path, "fp").records()


@pytest.mark.slow  # 25–40 s: second tier, the first being at its time limit
def test_two_runs_sharing_a_domain_never_share_rollouts(tmp_path):
    # One window for the whole run: the second run starts in the window the first ended
    # in, where a cache keyed without the run would hand it the first run's rollout.
    shared_domain = make_domain(rollout_every=10)
    run(shared_domain, tmp_path / "a.db", seed=0)
    _, shared = run(shared_domain, tmp_path / "b.db", seed=1)
    _, alone = run(make_domain(rollout_every=10), tmp_path / "c.db", seed=1)
    assert len(shared) == len(alone)
    for (_, _, q_shared, _), (_, _, q_alone, _) in zip(shared, alone, strict=True):
        np.testing.assert_array_equal(q_shared.features, q_alone.features)


def test_mpc_rollout_resume_equals_an_uninterrupted_run(domain, tmp_path):
    full, full_store = run(domain, tmp_path / "full.db", metrics=tmp_path / "full.jsonl")
    path, metrics = tmp_path / "killed.db", tmp_path / "killed.jsonl"
    with pytest.raises(KeyboardInterrupt):
        run(domain, path, user=InterruptingUser(domain, after=5), metrics=metrics)  # in window 1
    assert LabelStore(path, "fp").count() == 5
    user = InterruptingUser(domain, after=100)
    resumed, store = run(domain, path, user=user, metrics=metrics)
    assert user.asked == 3
    assert strip(resumed.records) == strip(full.records)
    assert len(store) == len(full_store)
    for (it_a, slot_a, q_a, lab_a), (it_b, slot_b, q_b, lab_b) in zip(
        store, full_store, strict=True
    ):
        assert (it_a, slot_a) == (it_b, slot_b)
        np.testing.assert_array_equal(q_a.features, q_b.features)
        np.testing.assert_array_equal(lab_a, lab_b)


def test_upper_bound_uses_the_runs_ensemble_config(tmp_path):
    from rqst.domains.nav.run import NavRunConfig, build
    from rqst.loop import LoopConfig
    from rqst.reward.ensemble import EnsembleConfig

    ensemble = EnsembleConfig(hidden=(8, 8), n_steps=50)
    domain = build(NavRunConfig(run_dir=tmp_path, loop=LoopConfig(ensemble=ensemble)))
    assert domain.ensemble_config == ensemble
