"""Acquisition functions against independent numpy references (SPEC.md, 'Acquisition functions')."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.reference import member_probs_np

from rqst.acquisition import (
    ACQUISITIONS,
    BUILTIN_AFS,
    Acquisition,
    AfContext,
    AfSpec,
    kl_disagreement,
    novelty,
    parse_acquisition,
    register_acquisition,
    reward_sum,
    safe_norm,
    uncertainty,
    unregister_acquisition,
)
from rqst.configs import fingerprint
from rqst.loop import MethodConfig
from rqst.reward.ensemble import EnsembleConfig, RewardEnsemble, init_ensemble
from rqst.store import LabelStore
from rqst.types import ABSTAIN, LabelledSet

CLASS_REWARDS = np.array([-10.0, 0.0, 1.0], np.float32)


def kl_np(p: np.ndarray) -> float:
    mean = p.mean(axis=0)
    return float(np.mean([np.sum(pi * np.log(pi / mean)) for pi in p]))


@pytest.fixture(scope="module")
def ens() -> RewardEnsemble:
    # Large-ish random weights so the members genuinely disagree.
    cfg = EnsembleConfig(n_members=3, hidden=(8,))
    e = init_ensemble(2, 3, cfg, key=jax.random.key(3))
    return jax.tree.map(lambda x: 3.0 * x if isinstance(x, jax.Array) else x, e)


def test_kl_disagreement_by_hand():
    p = np.array([[0.7, 0.2, 0.1], [0.1, 0.6, 0.3]], np.float32)
    # p̄ = (0.4, 0.4, 0.2)
    kl0 = 0.7 * np.log(0.7 / 0.4) + 0.2 * np.log(0.2 / 0.4) + 0.1 * np.log(0.1 / 0.2)
    kl1 = 0.1 * np.log(0.1 / 0.4) + 0.6 * np.log(0.6 / 0.4) + 0.3 * np.log(0.3 / 0.2)
    expected = (kl0 + kl1) / 2
    np.testing.assert_allclose(float(kl_disagreement(jnp.asarray(p))), expected, rtol=1e-5)
    np.testing.assert_allclose(float(kl_disagreement(jnp.asarray(p))), kl_np(p), rtol=1e-5)


def test_kl_disagreement_is_zero_when_members_agree():
    p = jnp.tile(jnp.array([[0.2, 0.5, 0.3]]), (4, 1))
    assert abs(float(kl_disagreement(p))) < 1e-6


def test_uncertainty_matches_numpy(ens):
    feats = np.array([[0.1, 0.2], [0.9, 0.4], [0.5, 0.5]], np.float32)
    expected = np.mean([kl_np(member_probs_np(ens, x)) for x in feats])
    assert expected > 1e-3  # the members disagree, so the check is not trivially 0 == 0
    np.testing.assert_allclose(float(uncertainty(ens, jnp.asarray(feats))), expected, rtol=1e-4)


def test_reward_sum_matches_numpy(ens):
    feats = np.array([[0.1, 0.2], [0.9, 0.4], [0.5, 0.5]], np.float32)
    expected = sum(member_probs_np(ens, x).mean(axis=0) @ CLASS_REWARDS for x in feats)
    got = float(reward_sum(ens, jnp.asarray(feats), jnp.asarray(CLASS_REWARDS)))
    np.testing.assert_allclose(got, expected, rtol=1e-4)


# --- novelty ---------------------------------------------------------------------------

# Three labelled trajectories of lengths 3, 1 and 4 (one abstained transition in the
# last), with non-consecutive ids, padded to capacity 12 with far-away garbage rows.
TRAJS = {
    0: np.array([[0.1, 0.1], [0.2, 0.15], [0.3, 0.1]]),
    4: np.array([[0.8, 0.9]]),
    2: np.array([[0.5, 0.5], [0.55, 0.6], [0.6, 0.7], [0.2, 0.9]]),
}
ABSTAINED = (2, 1)  # trajectory 2's second transition is an abstention


def labelled_set() -> LabelledSet:
    feats, ids, labels = [], [], []
    for tid, states in TRAJS.items():
        for t, s in enumerate(states):
            feats.append(s)
            ids.append(tid)
            labels.append(ABSTAIN if (tid, t) == ABSTAINED else 1)
    feats = np.asarray(feats, np.float32)
    return LabelledSet(feats, feats, np.asarray(labels, np.int32), np.asarray(ids, np.int32))


def padded_ref(capacity: int = 12):
    ref = labelled_set().padded(capacity)
    n = labelled_set().size
    # Padding rows: put garbage embeddings right next to the query so they would dominate
    # the value if they were not masked out.
    garbage = jnp.full((capacity - n, 2), 0.42)
    return type(ref)(
        features=ref.features,
        embeds=ref.embeds.at[n:].set(garbage),
        labels=ref.labels,
        traj_ids=ref.traj_ids,
        mask=ref.mask,
    )


def novelty_np(query: np.ndarray) -> float:
    """J_n by a direct double loop over the labelled trajectories (abstentions dropped)."""
    dists = []
    for tid, states in TRAJS.items():
        kept = [s for t, s in enumerate(states) if (tid, t) != ABSTAINED]
        total = 0.0
        for s in query:
            for s2 in kept:
                total += np.exp(-np.linalg.norm(np.asarray(s, np.float64) - s2))
        dists.append(-total / (len(query) * len(kept)))
    return float(np.mean(dists))


QUERY = np.array([[0.42, 0.42], [0.7, 0.3]], np.float32)


def test_novelty_matches_double_loop_over_all_labelled_data():
    got = float(novelty(jnp.asarray(QUERY), padded_ref()))
    np.testing.assert_allclose(got, novelty_np(QUERY), rtol=1e-5)
    # The reference set is ALL trajectories: dropping one changes the value.
    only_first = -np.mean(
        [np.exp(-np.linalg.norm(s - s2)) for s in QUERY.astype(np.float64) for s2 in TRAJS[0]]
    )
    assert abs(got - only_first) > 1e-2


def test_novelty_ignores_padding_capacity():
    a = float(novelty(jnp.asarray(QUERY), padded_ref(12)))
    b = float(novelty(jnp.asarray(QUERY), padded_ref(40)))
    np.testing.assert_allclose(a, b, rtol=1e-6)


def test_novelty_grows_with_new_trajectory_far_away():
    # J_n is higher (more novel) for a query far from everything labelled.
    near = float(novelty(jnp.asarray(TRAJS[0][:1], jnp.float32), padded_ref()))
    far = float(novelty(jnp.asarray([[1.0, 0.0]], jnp.float32), padded_ref()))
    assert far > near


def test_novelty_of_empty_reference_is_zero():
    ref = padded_ref()
    empty = type(ref)(ref.features, ref.embeds, ref.labels, ref.traj_ids, ref.mask & False)
    assert float(novelty(jnp.asarray(QUERY), empty)) == 0.0


def test_subsampled_novelty_is_unbiased(ens):
    ref = padded_ref()
    acq = parse_acquisition("n")
    rewards = jnp.asarray(CLASS_REWARDS)
    q = jnp.asarray(QUERY)

    @jax.jit
    def estimate(key):
        return acq.bind(ens, ref, rewards, n_ref_samples=3, key=key)(q, q)

    values = jax.vmap(estimate)(jax.random.split(jax.random.key(0), 4000))
    exact = novelty_np(QUERY)
    # Individual estimates vary (so sub-sampling really happens) but average to the exact value.
    assert float(jnp.std(values)) > 1e-3
    np.testing.assert_allclose(float(jnp.mean(values)), exact, rtol=0, atol=5e-3)
    # Without a key, bind uses every reference state.
    np.testing.assert_allclose(
        float(acq.bind(ens, ref, rewards, n_ref_samples=3)(q, q)), exact, rtol=1e-5
    )


def test_subsampling_uses_every_state_while_few_are_labelled(ens):
    # 7 valid states in a padded capacity of 12: 8 samples cover them all, so J_n is
    # exact for every key (drawing 8 with replacement from 7 would not be).
    ref = padded_ref(12)
    assert int(ref.mask.sum()) == 7
    acq = parse_acquisition("n")
    q = jnp.asarray(QUERY)

    @jax.jit
    def estimate(key):
        return acq.bind(ens, ref, jnp.asarray(CLASS_REWARDS), n_ref_samples=8, key=key)(q, q)

    values = np.asarray(jax.vmap(estimate)(jax.random.split(jax.random.key(0), 50)))
    np.testing.assert_allclose(values, novelty_np(QUERY), rtol=1e-5)


def test_hybrid_is_weighted_sum(ens):
    ref = padded_ref()
    rewards = jnp.asarray(CLASS_REWARDS)
    q = jnp.asarray(QUERY)
    hybrid = parse_acquisition("u+0.5*n+neg")
    expected = (
        float(uncertainty(ens, q))
        + 0.5 * float(novelty(q, ref))
        - float(reward_sum(ens, q, rewards))
    )
    np.testing.assert_allclose(float(hybrid(ens, ref, rewards, q, q)), expected, rtol=1e-5)


# --- parsing ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "terms", "name"),
    [
        ("u", ((1.0, "u"),), "u"),
        ("pos+n", ((1.0, "pos"), (1.0, "n")), "pos+n"),
        ("u+0.5*n", ((1.0, "u"), (0.5, "n")), "u+0.5*n"),
        (" neg + 2 * n ", ((1.0, "neg"), (2.0, "n")), "neg+2*n"),
    ],
)
def test_parse_acquisition(spec, terms, name):
    acq = parse_acquisition(spec)
    assert acq == Acquisition(terms=terms)
    assert acq.name == name
    assert parse_acquisition(acq.name) == acq


@pytest.mark.parametrize("spec", ["foo", "", "   ", "u+foo", "u+"])
def test_parse_acquisition_rejects_with_valid_names(spec):
    with pytest.raises(ValueError) as err:
        parse_acquisition(spec)
    message = str(err.value)
    for name in ACQUISITIONS:
        assert repr(name) in message or f"{name} (" in message, (name, message)


def test_uses_reward():
    assert parse_acquisition("pos+n").uses_reward
    assert parse_acquisition("neg").uses_reward
    assert not parse_acquisition("u+n").uses_reward


# --- the table of AFs, and one registered from outside ---------------------------------


def test_the_table_holds_rqsts_afs_with_what_each_needs():
    builtin = {spec.name: (spec.symbol, spec.needs) for spec in BUILTIN_AFS}
    assert builtin == {
        "u": ("J_u", ()),
        "pos": ("J_+", ("reward",)),
        "neg": ("J_-", ("reward",)),
        "n": ("J_n", ("data",)),
        "v": ("J_v", ("visits",)),
    }
    assert tuple(ACQUISITIONS)[:5] == tuple(builtin)
    assert all(ACQUISITIONS[spec.name] is spec for spec in BUILTIN_AFS)
    assert parse_acquisition("u+0.5*n").needs == {"data"}
    hybrid = parse_acquisition("neg+v")
    assert (hybrid.uses_reward, hybrid.uses_data, hybrid.uses_visits) == (True, False, True)


def test_an_acquisition_of_an_unknown_name_is_refused_not_taken_for_novelty():
    with pytest.raises(ValueError, match="Unknown acquisition function 'zz'") as err:
        Acquisition(terms=((1.0, "u"), (1.0, "zz")))
    assert all(f"{name} (" in str(err.value) for name in ACQUISITIONS)


def closeness(c: AfContext) -> jax.Array:
    """J_o: −Σ_t ‖f(s_t)‖, highest for queries whose states embed near the origin."""
    return -jnp.sum(safe_norm(c.embeds))


TOY = AfSpec(
    name="toy", symbol="J_o", description="−Σ‖f(s)‖: states near the origin", value=closeness
)


@pytest.fixture
def toy():
    """The README's recipe "Adding an acquisition function" (`closeness`, `TOY`), taken
    back after the test."""
    yield register_acquisition(TOY)
    unregister_acquisition("toy")


def test_a_registered_af_is_parsed_summed_and_valued_by_hand(ens, toy):
    acq = parse_acquisition("toy+0.5*u")
    assert acq.terms == ((1.0, "toy"), (0.5, "u")) and acq.needs == frozenset()
    assert MethodConfig(afs=("toy", "n+2*toy"), lam=0.0).acquisitions[1].name == "n+2*toy"
    with pytest.raises(ValueError, match=r"toy \(J_o: −Σ‖f\(s\)‖"):
        parse_acquisition("toy+zz")
    q = QUERY.astype(np.float64)
    expected = -np.sum(np.linalg.norm(q, axis=1)) + 0.5 * np.mean(
        [kl_np(member_probs_np(ens, x)) for x in QUERY]
    )
    got = acq(ens, padded_ref(), jnp.asarray(CLASS_REWARDS), jnp.asarray(QUERY), jnp.asarray(QUERY))
    np.testing.assert_allclose(float(got), expected, rtol=1e-5)


def test_registration_refuses_a_taken_or_malformed_name_and_can_be_undone():
    with pytest.raises(ValueError, match="exists already"):
        register_acquisition(AfSpec("n", "J_x", "another novelty", closeness))
    for bad in ("Toy", "2x", "a+b", "", "a b"):
        with pytest.raises(ValueError, match="lower-case letters"):
            AfSpec(bad, "J_x", "x", closeness)
    with pytest.raises(ValueError, match="needs"):
        AfSpec("x", "J_x", "x", closeness, needs=("labels",))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rqst's own"):
        unregister_acquisition("n")
    register_acquisition(AfSpec("near_2", "J_2", "x", closeness, needs=["data"]))  # type: ignore[arg-type]
    assert parse_acquisition("u+near_2").uses_data
    unregister_acquisition("near_2")
    with pytest.raises(ValueError, match="Unknown acquisition function 'near_2'"):
        parse_acquisition("near_2")
    with pytest.raises(ValueError, match="No AF is registered"):
        unregister_acquisition("near_2")


def test_rqst_runs_on_nav_with_a_registered_af(toy, tmp_path):
    """The README's recipe "Adding an acquisition function" end to end, on a budget of 2
    (the suite's tiny nav run, whose agent and ensemble programs other tests compile too)."""
    from tests.conftest import tiny_nav_config

    from rqst.domains.nav.config import NavMethodConfig
    from rqst.runner import execute

    config = tiny_nav_config(tmp_path / "run", budget=2, eval_every=2)
    config = dataclasses.replace(config, method=NavMethodConfig(afs=("toy",), lam=0.0))
    result = execute(config)
    assert [r["n_queries"] for r in result.records] == [0, 2]
    store = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config))
    queries = [query for iteration, _, query, _ in store.records() if iteration >= 0]
    assert [q.source for q in queries] == ["toy", "toy"]
    for q in queries:  # each was synthesised on J_o: its value is J_o of its states
        closeness_np = -np.sum(np.linalg.norm(q.embeds.astype(np.float64), axis=1))
        np.testing.assert_allclose(q.info["value"], closeness_np, rtol=1e-5)


def test_safe_norm_finite_gradient_at_zero():
    grad = jax.grad(lambda x: safe_norm(x))(jnp.zeros(2))
    assert bool(jnp.all(jnp.isfinite(grad)))
    np.testing.assert_allclose(float(safe_norm(jnp.array([3.0, 4.0]))), 5.0, rtol=1e-6)
    # Batched over a leading axis, and gradients match the plain norm away from 0.
    x = jnp.array([[3.0, 4.0], [1.0, 0.0]])
    np.testing.assert_allclose(np.asarray(safe_norm(x)), [5.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(jax.grad(lambda v: safe_norm(v))(jnp.array([3.0, 4.0]))), [0.6, 0.8], rtol=1e-5
    )
