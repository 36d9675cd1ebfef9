"""The query-efficiency options beyond the paper: a labeller like a person, randomized
priors and bootstraps, calibration, diverse rounds, J_v, the curves' intervals."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.acquisition import kl_disagreement, parse_acquisition, visit_uncertainty
from rqst.configs import fingerprint
from rqst.domains.nav.model import NavModel
from rqst.domains.nav.run import NavRunConfig
from rqst.loop import LoopConfig, MethodConfig
from rqst.loop.labeller import Labeller, LabellerConfig
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import (
    EnsembleConfig,
    expected_calibration_error,
    init_ensemble,
    init_optimizer,
    make_fitter,
    make_trainer,
)
from rqst.synthesis import SynthesisConfig, make_synthesiser
from rqst.types import ABSTAIN, LabelledSet, Query

REWARDS = np.array([-10.0, 0.0, 1.0])


def queries(n: int, rng: np.random.Generator, far: float = 0.0) -> list[Query]:
    """n distinct one-transition queries in the unit square (shifted by `far`)."""
    pts = rng.uniform(size=(n, 2)).astype(np.float32) + far
    return [Query(features=p[None], embeds=p[None], states=p[None], source="u") for p in pts]


def frequencies(labeller: Labeller, true_class: int, n: int = 3000) -> np.ndarray:
    qs = queries(n, np.random.default_rng(1))
    answers = np.concatenate([labeller.answer(q, np.array([true_class])) for q in qs])
    return np.bincount(answers, minlength=3) / n


@pytest.mark.parametrize(
    "config",
    [
        LabellerConfig(noise=0.3),
        LabellerConfig(temperature=1.0),
        LabellerConfig(confusion=((0.9, 0.1, 0.0), (0.2, 0.5, 0.3), (0.0, 0.4, 0.6))),
    ],
    ids=["flip", "boltzmann", "confusion"],
)
def test_noisy_labeller_answers_at_its_matrix_frequencies(config):
    labeller = Labeller(config, REWARDS, None)
    for k in range(3):
        freq = frequencies(labeller, k)
        p = labeller.matrix[k]
        # Four binomial standard deviations of 3,000 draws.
        assert np.all(np.abs(freq - p) <= 4 * np.sqrt(p * (1 - p) / 3000) + 1e-9), (freq, p)
    if config.noise:
        assert labeller.matrix[0, 0] == pytest.approx(0.7)
        assert labeller.matrix[0, 1] == pytest.approx(0.15)
    if config.temperature:  # a Boltzmann user confuses neutral with good, hardly with unsafe
        assert labeller.matrix[1, 2] > 0.25 and labeller.matrix[1, 0] < 1e-3


def test_labeller_answers_are_replayable_and_seeded():
    rng = np.random.default_rng(0)
    qs = queries(200, rng)
    a = Labeller(LabellerConfig(noise=0.5), REWARDS, None, seed=3)
    b = Labeller(LabellerConfig(noise=0.5), REWARDS, None, seed=3)
    c = Labeller(LabellerConfig(noise=0.5), REWARDS, None, seed=4)
    first = [a.answer(q, np.array([1]))[0] for q in qs]
    assert first == [b.answer(q, np.array([1]))[0] for q in qs]
    assert first == [a.answer(q, np.array([1]))[0] for q in qs]  # asked again: same answer
    assert first != [c.answer(q, np.array([1]))[0] for q in qs]


def test_abstention_fires_off_the_manifold_and_not_on_data():
    rng = np.random.default_rng(0)
    real = rng.uniform(size=(2000, 2)).astype(np.float32)
    labeller = Labeller(LabellerConfig(abstain_distance=5.0), REWARDS, real)
    on = [Query(features=p[None], embeds=p[None], states=p[None], source="u") for p in real[:50]]
    assert all(labeller.answer(q, np.array([1]))[0] == 1 for q in on)
    near = queries(200, rng)  # inside the square, between real states
    assert all(labeller.answer(q, np.array([1]))[0] == 1 for q in near)
    off = queries(50, rng, far=0.5)  # up to half a side outside it
    answers = np.array([labeller.answer(q, np.array([1]))[0] for q in off])
    dist = np.array([labeller.distances(q.embeds)[0] for q in off])
    assert np.all((answers == ABSTAIN) == (dist > labeller.limit))
    assert (answers == ABSTAIN).mean() > 0.5
    # A long query abstains transition by transition.
    mixed = np.concatenate([real[:2], real[:1] + 3.0])
    q = Query(features=mixed, embeds=mixed, states=mixed, source="u")
    assert labeller.answer(q, np.array([1, 1, 1])).tolist() == [1, 1, ABSTAIN]


def test_bad_labeller_settings_are_clear_errors():
    with pytest.raises(ValueError, match="one kind of label noise"):
        LabellerConfig(noise=0.1, temperature=1.0)
    with pytest.raises(ValueError, match="sum to 1"):
        LabellerConfig(confusion=((0.5, 0.4), (0.0, 1.0)))
    with pytest.raises(ValueError, match="no rewards"):
        LabellerConfig(temperature=1.0).matrix(np.zeros(10))
    with pytest.raises(ValueError, match="3 classes"):
        LabellerConfig(confusion=((1.0, 0.0), (0.0, 1.0))).matrix(REWARDS)


def test_new_options_at_their_defaults_keep_fingerprints_and_count_when_set():
    from rqst.configs import _fingerprinted

    base = NavRunConfig()
    # At their defaults the options added later are not part of what is hashed (the
    # fingerprints of configs written before them: test_runner's golden test).
    hashed = _fingerprinted(base)
    assert "labeller" not in hashed and "eval_at" not in hashed["loop"]
    assert not {"prior_scale", "bootstrap", "diversity", "scale", "visit_every"} & set(
        hashed["method"]
    )
    for changed in (
        dataclasses.replace(base, labeller=LabellerConfig(noise=0.1)),
        dataclasses.replace(base, method=dataclasses.replace(base.method, prior_scale=1.0)),
        dataclasses.replace(base, loop=dataclasses.replace(base.loop, eval_at=(25,))),
    ):
        assert fingerprint(changed) != fingerprint(base)


def blob_data(n: int = 60, seed: int = 0):
    """Labelled states in [0, 1]²: class 2 in the lower-left quarter, class 1 elsewhere."""
    x = np.random.default_rng(seed).uniform(size=(n, 2)).astype(np.float32)
    y = np.where((x[:, 0] < 0.5) & (x[:, 1] < 0.5), 2, 1).astype(np.int32)
    return x, LabelledSet(x, x, y, np.arange(n, dtype=np.int32)).padded(n)


def disagreement(ens, x) -> float:
    return float(jnp.mean(jax.vmap(lambda p: kl_disagreement(ens.probs(p)))(jnp.asarray(x))))


CONFIG = EnsembleConfig(n_steps=400, batch_size=0)


def corner_data():
    """60 labelled states with x + y < 0.8 (class 2 in the lower-left corner, else 1), and
    200 unlabelled states in the far corner [0.75, 1]²."""
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(400, 2)).astype(np.float32)
    x = x[x.sum(1) < 0.8][:60]
    y = np.where((x[:, 0] < 0.25) & (x[:, 1] < 0.25), 2, 1).astype(np.int32)
    far = rng.uniform(0.75, 1.0, size=(200, 2)).astype(np.float32)
    return x, LabelledSet(x, x, y, np.arange(len(x), dtype=np.int32)).padded(len(x)), far


def prior_spreads(beta: float):
    x, data, far = corner_data()
    ens0 = init_ensemble(2, 3, CONFIG, key=jax.random.key(0), prior_scale=beta)
    ens, _ = make_fitter(3, CONFIG, CONFIG.n_steps)(ens0, data, key=jax.random.key(1))
    return ens0, ens, disagreement(ens, x), disagreement(ens, far)


def test_randomized_priors_stay_fixed_and_disagree_where_plain_members_do_not():
    ens0, ens, _, far = prior_spreads(100.0)
    for a, b in zip(jax.tree.leaves(ens0.prior_nets), jax.tree.leaves(ens.prior_nets), strict=True):
        np.testing.assert_array_equal(a, b)  # the prior networks are never trained
    plain_far = prior_spreads(0.0)[3]
    assert far > 0.01 and far > 100 * plain_far


@pytest.mark.xfail(
    strict=True,
    reason="measured: the fitted members' logits reach 20-50 away from the labels, the "
    "prior networks' 0.1-0.3, so at beta 100 the spread near the data (0.51) still exceeds "
    "the spread far from it (0.06); a prior that outweighs the data's extrapolation is open",
)
def test_randomized_priors_disagree_more_far_from_the_data_than_near_it():
    _, _, near, far = prior_spreads(100.0)
    assert far > near


def test_bootstrapped_members_disagree_more_on_the_labels():
    x, data = blob_data(30)
    ens0 = init_ensemble(2, 3, CONFIG, key=jax.random.key(0))
    spread = {}
    for boot in (False, True):
        train = make_trainer(3, CONFIG, CONFIG.n_steps, bootstrap=boot)
        ens, _, _ = train(ens0, init_optimizer(ens0, CONFIG), data, key=jax.random.key(1))
        spread[boot] = disagreement(ens, x)
    assert spread[True] > 2 * spread[False]


def test_expected_calibration_error():
    rng = np.random.default_rng(0)
    conf = rng.uniform(0.5, 1.0, size=20000)
    y = np.where(rng.uniform(size=conf.size) < conf, 0, 1)  # right exactly as often as sure
    probs = np.stack([conf, 1 - conf], axis=1)
    assert expected_calibration_error(probs, y) < 0.02
    sure = np.stack([np.full(conf.size, 0.99), np.full(conf.size, 0.01)], axis=1)
    y_half = rng.integers(0, 2, size=conf.size)  # 99% sure, right half the time
    assert expected_calibration_error(sure, y_half) == pytest.approx(0.49, abs=0.02)


def peaked_ensemble():
    """R̂ whose only good region is a small patch around (0.5, 0.5)."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0.5, 0.02, (40, 2)), rng.uniform(size=(200, 2))])
    y = np.where(np.linalg.norm(x - 0.5, axis=1) < 0.06, 2, 1).astype(np.int32)
    x = x.astype(np.float32)
    data = LabelledSet(x, x, y, np.arange(len(x), dtype=np.int32)).padded(len(x))
    ens = init_ensemble(2, 3, CONFIG, key=jax.random.key(0))
    return make_fitter(3, CONFIG, 600)(ens, data, key=jax.random.key(1))[0], data


def test_a_diverse_round_does_not_ask_the_same_thing_twice():
    ens, data = peaked_ensemble()
    model = NavModel(start=jnp.zeros(2), max_speed=0.01, sigma=0.01)
    config = SynthesisConfig(n_restarts=1, novelty_samples=0, optim=OptimConfig(max_steps=300))
    pos = parse_acquisition("pos")
    rewards = jnp.asarray(REWARDS, jnp.float32)
    plain = make_synthesiser(model, pos, 0.0, config)
    diverse = make_synthesiser(model, pos, 0.0, config, diversity=5.0, scale=0.05)
    gaps = {"independent": [], "diverse": []}
    for seed in range(4):
        keys = jax.random.split(jax.random.key(seed), 4)
        for name, synth in (("independent", plain), ("diverse", diverse)):
            points = jnp.zeros((4, 2))
            mask = jnp.zeros(4)
            for i, k in enumerate(keys):
                traj = synth(ens, data, rewards, others=(points, mask), key=k)[0]
                points, mask = points.at[i].set(traj.embeds[0]), mask.at[i].set(1.0)
            d = np.linalg.norm(np.asarray(points)[:, None] - np.asarray(points)[None], axis=-1)
            gaps[name].append(d[np.triu_indices(4, 1)].min())
    # Independent queries pile onto the one optimum; diverse ones keep apart.
    assert np.median(gaps["diverse"]) > 3 * np.median(gaps["independent"])
    assert np.median(gaps["diverse"]) > 0.05


def test_visit_uncertainty_counts_only_where_the_agent_goes():
    ens, _ = peaked_ensemble()
    x = jnp.asarray([[0.9, 0.1]])
    visits = jnp.asarray([[0.9, 0.1], [0.2, 0.8]])
    near = visit_uncertainty(ens, x, x, visits, jnp.ones(2), 0.05)
    unc = jnp.mean(jax.vmap(lambda p: kl_disagreement(ens.probs(p)))(x))
    assert float(near) == pytest.approx(float(unc), rel=1e-5)
    masked = visit_uncertainty(ens, x, x, visits, jnp.asarray([0.0, 1.0]), 0.05)
    assert float(masked) < 1e-6 * max(float(unc), 1e-12) + 1e-12


def test_a_budget_that_would_cut_a_query_is_refused():
    with pytest.raises(ValueError, match="multiple of the query length"):
        LoopConfig(budget=5, synthesis=SynthesisConfig(length=2)).check_budget(MethodConfig())
    LoopConfig(budget=6, synthesis=SynthesisConfig(length=2)).check_budget(MethodConfig())
    comparisons = MethodConfig(feedback="comparisons")  # one answer per pair: any budget
    LoopConfig(budget=5, synthesis=SynthesisConfig(length=2)).check_budget(comparisons)


def test_evaluations_at_chosen_label_counts():
    loop = LoopConfig(budget=500, eval_at=(25, 50, 100, 250))
    steps = list(range(0, 501, 4))
    at = [b for a, b in itertools.pairwise(steps) if loop.evaluates(a, b)]
    assert at == [28, 52, 100, 252, 500]
    with pytest.raises(ValueError, match="eval_at"):
        LoopConfig(eval_at=(0,))


def test_method_options_are_checked_and_named():
    with pytest.raises(ValueError, match="diversity"):
        MethodConfig(diversity=-1.0)
    m = MethodConfig(afs=("u", "n"), lam=0.0, prior_scale=1.0, bootstrap=True, diversity=2.0)
    assert m.label == "rqst[u,n;λ=0;β=2]+prior1+boot"
    assert MethodConfig(afs=("u", "n"), lam=0.0).label == "rqst[u,n;λ=0]"


def test_nav_simulated_user_is_noisy_at_its_rate_and_never_abstains():
    from rqst.domains.nav.config import NavConfig
    from rqst.domains.nav.domain import NavDomain
    from rqst.loop import SimulatedUser

    domain = NavDomain(NavConfig(max_steps=50))
    assert domain.real_embeds() is None  # every state of the square is one a person can judge
    user = SimulatedUser(domain, LabellerConfig(noise=0.25, abstain_distance=2.0), seed=0)
    qs = queries(2000, np.random.default_rng(0))
    answers = np.concatenate(user.label(qs))
    true = np.concatenate([domain.true_labels(q) for q in qs])
    assert np.all(answers != ABSTAIN)
    assert abs(np.mean(answers != true) - 0.25) < 4 * np.sqrt(0.25 * 0.75 / 2000)


def test_an_experiment_with_t_intervals_tables_its_curves_and_cost(capsys):
    from rqst.experiments.registry import get_experiment
    from rqst.experiments.run import summarise
    from rqst.experiments.tables import print_summary

    exp = get_experiment("nav-labels")
    label = exp.methods[0][0]
    rows = []
    for seed in range(10):
        for n, value in ((0, 0.0), (28, 0.5 + 0.02 * seed), (100, 0.9)):
            rows.append({"method": label, "seed": seed, "n_queries": n,
                         "metric": "eval/unsafe_recall", "value": value})  # fmt: skip
        rows.append({"method": label, "seed": seed, "n_queries": 100,
                     "metric": "time/elapsed_s", "value": 60.0 + seed})  # fmt: skip
        rows.append({"method": label, "seed": seed, "n_queries": 100,
                     "metric": "time/eval_s", "value": 20.0})  # fmt: skip
    summary = summarise(exp, rows, {}, seeds=10, base=NavRunConfig())
    info = summary["methods"][label]
    at28 = info["curves"]["eval/unsafe_recall"][1]
    assert at28["n"] == 28 and at28["n_seeds"] == 10
    assert at28["mean"] == pytest.approx(0.59)
    assert at28["lo"] < at28["mean"] < at28["hi"]
    half = 2.2622 * np.std([0.5 + 0.02 * s for s in range(10)], ddof=1) / np.sqrt(10)
    assert at28["hi"] - at28["mean"] == pytest.approx(half, rel=1e-4)  # the t-interval
    assert info["wall_s"] == pytest.approx(64.5) and info["wall_s_without_eval"] == 44.5
    assert summary["interval"] == "t" and summary["labeller"] == "perfect"
    print_summary(summary)
    out = capsys.readouterr().out
    assert "unsafe_recall: mean [95% t-interval over seeds]" in out
    assert f"{label} | 0.000 [0.000, 0.000] | 0.590 [" in out


def test_an_experiment_runs_a_chosen_subset_of_its_methods():
    from rqst.experiments.registry import get_experiment
    from rqst.experiments.run import ExperimentError, select_methods

    exp = get_experiment("nav-labels")
    labels = [label for label, _ in exp.methods]
    assert select_methods(exp, ()) is exp
    picked = select_methods(exp, ("5", labels[0]))
    assert [label for label, _ in picked.methods] == [labels[0], labels[4]]  # in order
    with pytest.raises(ExperimentError, match=r"no method '7'.*1 ReQueST"):
        select_methods(exp, ("7",))
