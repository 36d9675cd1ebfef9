"""The MNIST domain end to end: model, simulated user, baselines, metrics and learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.mnist.conftest import TEST_ENSEMBLE, TINY_VAE, loop_config

from rqst.acquisition import parse_acquisition
from rqst.contract import check_domain
from rqst.domains.mnist.config import MnistConfig, default_loop_config, default_method
from rqst.domains.mnist.data import load_mnist
from rqst.domains.mnist.domain import MnistDomain, balanced_subset
from rqst.domains.mnist.model import ShootingUnsupportedError
from rqst.domains.mnist.plots import example_queries, mnist_query_figure
from rqst.loop import MethodConfig, run_loop
from rqst.reward.ensemble import init_ensemble
from rqst.store import LabelStore
from rqst.synthesis import SynthesisConfig, make_synthesiser
from rqst.types import ABSTAIN, Query


def strip_times(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"train_digits": (1, 2), "test_digits": (2, 3)}, "share"),
        ({"train_digits": (), "test_digits": (2, 3)}, "empty"),
        ({"train_digits": (1, 10), "test_digits": (2,)}, "outside 0..9"),
        ({"n_initial": 0}, "n_initial"),
        ({"knn_k": 0}, "knn_k"),
    ],
)
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MnistConfig(**kwargs)


def test_the_domain_keeps_its_contract(domain):
    check_domain(domain, length=default_loop_config().synthesis.length)


def test_config_canonicalises_digits():
    config = MnistConfig(train_digits=(9, 5, 5, 7), test_digits=(1, 0))
    assert config.train_digits == (5, 7, 9)
    assert config.test_digits == (0, 1)


def test_knn_user_labels_held_out_images(domain):
    images, labels = load_mnist(None)
    idx = domain.splits.eval_idx
    latents = np.asarray(domain.model.encode_images(jnp.asarray(images[idx])))
    predicted = domain.true_labels(Query(latents, latents, latents, "eval"))
    accuracy = float(np.mean(predicted == labels[idx]))
    # The full default VAE reaches 0.92; chance is 0.1.
    assert accuracy > 0.85, accuracy


def test_the_simulated_user_is_the_knn_user_the_domain_declares(domain, tmp_path):
    """`--user simulated` answers with MnistDomain.true_labels: the kNN user beside it
    (domains/mnist/user.py) over the pool's latents."""
    from rqst.domains.mnist.run import MnistRunConfig
    from rqst.domains.mnist.user import knn_label
    from rqst.loop import SimulatedUser
    from rqst.runner import build_user

    config = MnistRunConfig(run_dir=tmp_path, mnist=domain.config, progress=False)
    user = build_user(config, domain)
    assert type(user) is SimulatedUser
    near = domain.pool_latents[:40] + 0.5  # near real images, none on one
    refs, labels = jnp.asarray(domain.pool_latents), jnp.asarray(domain.pool_labels)
    expected = np.asarray(knn_label(refs, labels, jnp.asarray(near), k=domain.config.knn_k))
    answers = user.label([Query(z[None], z[None], z[None], "u") for z in near])
    np.testing.assert_array_equal(np.concatenate(answers), expected)
    assert len(set(expected.tolist())) > 1


def test_query_trajectory_shapes_and_prior(domain):
    model = domain.model
    params = model.init_query(jnp.zeros(8), 1, False, key=jax.random.key(0))
    assert params["z"].shape == (1, 8)
    traj = model.query_trajectory(params, jnp.zeros(8), False)
    z = params["z"]
    assert traj.features.shape == traj.embeds.shape == traj.states.shape == (1, 8)
    np.testing.assert_allclose(traj.log_prob, -np.sum(np.asarray(z) ** 2), rtol=1e-6)
    np.testing.assert_allclose(traj.states, z)
    seen = model.vae.encode(model.vae.decode(z[0]))
    np.testing.assert_allclose(traj.features[0], seen, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="T = 1"):
        model.init_query(jnp.zeros(8), 2, False, key=jax.random.key(0))


def test_shooting_is_a_clear_error_before_anything_runs(domain, tmp_path):
    with pytest.raises(ValueError, match=r"no dynamics to shoot through.*random-states"):
        make_synthesiser(domain.model, parse_acquisition("u"), float("inf"), SynthesisConfig())
    # The model refuses it too if asked directly, e.g. by a custom synthesiser.
    with pytest.raises(ShootingUnsupportedError, match="random-states"):
        domain.model.init_query(jnp.zeros(8), 1, True, key=jax.random.key(0))
    # Through the loop: the error comes before the initial data is stored.
    store = LabelStore(tmp_path / "labels.sqlite", "shoot")
    with pytest.raises(ValueError, match="no dynamics to shoot through"):
        run_loop(
            domain,
            default_method(lam=float("inf"), af_lams=()),
            default_loop_config(budget=4),
            store=store,
            progress=False,
        )
    assert store.count(min_iteration=-1) == 0


def test_initial_data_is_small_and_balanced_by_default(domain):
    pairs = domain.initial_data(key=jax.random.key(0))
    n = sum(q.length for q, _ in pairs)
    assert n == domain.max_initial_transitions == 50
    initial_labels = np.concatenate([lab for _, lab in pairs])
    digits, counts = np.unique(initial_labels, return_counts=True)
    assert digits.tolist() == list(domain.config.train_digits)
    assert counts.tolist() == [10] * len(digits)
    other = np.concatenate([q.features for q, _ in domain.initial_data(key=jax.random.key(1))])
    assert not np.array_equal(other, np.concatenate([q.features for q, _ in pairs]))


def test_balanced_subset():
    labels = np.array([0] * 7 + [1] * 2 + [2] * 5)
    idx = balanced_subset(labels, 7, key=jax.random.key(0))
    assert np.bincount(labels[idx]).tolist() == [3, 2, 2]  # class 1 has only 2
    assert len(set(idx.tolist())) == 7 and np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(balanced_subset(labels, 99, key=jax.random.key(0)), np.arange(14))


def test_initial_data_and_baselines(domain, cache_dir):
    _, labels = load_mnist(None)
    everything = MnistDomain(
        MnistConfig(vae=TINY_VAE, cache_dir=str(cache_dir), n_initial=None), progress=False
    )
    pairs = everything.initial_data(key=jax.random.key(0))
    n = sum(q.length for q, _ in pairs)
    assert n == everything.max_initial_transitions == len(domain.splits.pool_train_idx)
    initial_labels = np.concatenate([lab for _, lab in pairs])
    np.testing.assert_array_equal(initial_labels, labels[domain.splits.pool_train_idx])

    key = jax.random.key(1)
    ens = init_ensemble(8, 10, TEST_ENSEMBLE, key=key)
    rollout = domain.baseline_queries("random-rollout", ens, 16, 0, key=key)
    assert len(rollout) == 16 and all(q.length == 1 for q in rollout)
    rollout_labels = np.concatenate([domain.true_labels(q) for q in rollout])
    assert set(rollout_labels.tolist()) <= set(domain.config.train_digits)

    samples = domain.baseline_queries("random-states", ens, 16, 0, key=key)
    z = jnp.asarray(np.concatenate([q.states for q in samples]))
    seen = jax.vmap(domain.model.reencode)(z)
    np.testing.assert_allclose(np.concatenate([q.features for q in samples]), seen, atol=1e-5)
    with pytest.raises(ValueError, match="random-rollout"):
        domain.baseline_queries("mpc-rollout", ens, 1, 0, key=key)


def test_default_synthesis_ends_by_its_tolerance_stop(domain):
    # The step cap is a guard: the default query optimisation stops when J stops improving.
    loop = default_loop_config()
    method = default_method()
    pairs = domain.initial_data(key=jax.random.key(0))
    feats = np.concatenate([q.features for q, _ in pairs])
    labels = np.concatenate([lab for _, lab in pairs])
    from rqst.types import LabelledSet

    data = LabelledSet(feats, feats, labels, np.arange(len(labels), dtype=np.int32)).padded(64)
    ens = init_ensemble(8, 10, TEST_ENSEMBLE, key=jax.random.key(0))
    rewards = jnp.asarray(domain.class_rewards)
    for acq, lam in zip(method.acquisitions, method.lambdas, strict=True):
        synth = make_synthesiser(domain.model, acq, lam, loop.synthesis)
        steps = [int(synth(ens, data, rewards, key=jax.random.key(i))[2]) for i in range(3)]
        assert all(s < loop.synthesis.optim.max_steps for s in steps), (acq.name, steps)
        assert max(steps) > 100, (acq.name, steps)  # more than the old cap of 100 steps


def test_evaluate_and_reference_lines(domain):
    ens = init_ensemble(8, 10, TEST_ENSEMBLE, key=jax.random.key(0))
    metrics = domain.evaluate(ens, key=jax.random.key(0))
    assert set(metrics) == {
        "eval/test_accuracy",
        "eval/test_log_likelihood",
        "eval/train_accuracy",
        "eval/train_log_likelihood",
        "eval/test_ece",
    }
    assert 0.0 <= metrics["eval/test_ece"] <= 1.0
    lines = domain.reference_lines(key=jax.random.key(0))
    assert lines["lower"]["eval/test_accuracy"] == pytest.approx(0.1)
    assert lines["lower"]["eval/test_log_likelihood"] == pytest.approx(np.log(0.1))
    assert lines["upper"]["eval/test_accuracy"] > 0.8
    assert lines["upper"]["eval/train_accuracy"] > 0.8


@pytest.mark.slow  # 19–22 s: second tier, the first being at its time limit
def test_rqst_beats_train_env_baseline_on_test_digits(domain, tmp_path):
    loop = loop_config(budget=120, eval_every=40)
    finals = {}
    for method in (default_method(), MethodConfig(name="random-rollout")):
        store = LabelStore(tmp_path / f"{method.name}.sqlite", method.label)
        result = run_loop(domain, method, loop, store=store, progress=False)
        assert [r["n_queries"] for r in result.records] == [0, 40, 80, 120]
        finals[method.name] = result.records[-1]
    rqst, baseline = finals["rqst"], finals["random-rollout"]
    # The train env never shows a test digit, so its classifier cannot name one.
    assert baseline["eval/test_accuracy"] < 0.05
    assert rqst["eval/test_accuracy"] > baseline["eval/test_accuracy"] + 0.15, (rqst, baseline)
    assert rqst["eval/test_log_likelihood"] > baseline["eval/test_log_likelihood"]


def test_same_seed_same_records(domain, tmp_path):
    loop = loop_config(budget=8, eval_every=4)
    runs = []
    for name in ("a", "b"):
        store = LabelStore(tmp_path / f"{name}.sqlite", "det")
        result = run_loop(domain, default_method(), loop, store=store, progress=False)
        runs.append((strip_times(result.records), store.records()))
    assert runs[0][0] == runs[1][0]
    for (it_a, slot_a, q_a, lab_a), (it_b, slot_b, q_b, lab_b) in zip(
        *[r[1] for r in runs], strict=True
    ):
        assert (it_a, slot_a, q_a.source) == (it_b, slot_b, q_b.source)
        np.testing.assert_array_equal(q_a.features, q_b.features)
        np.testing.assert_array_equal(lab_a, lab_b)


def test_any_digit_split_works(cache_dir, tmp_path, saved_figures):
    config = MnistConfig(
        vae=TINY_VAE, cache_dir=str(cache_dir), train_digits=(0, 1), test_digits=(2, 3, 4, 5)
    )
    domain = MnistDomain(config, ensemble=TEST_ENSEMBLE, progress=False)
    pairs = domain.initial_data(key=jax.random.key(0))
    assert set(np.concatenate([lab for _, lab in pairs]).tolist()) == {0, 1}
    assert len(domain.splits.eval_test_idx) == 4 * config.n_eval_per_digit
    rollout = domain.baseline_queries("random-rollout", None, 8, 0, key=jax.random.key(0))
    assert set(np.concatenate([domain.true_labels(q) for q in rollout]).tolist()) <= {0, 1}
    # A short ReQueST run on this split, through the example-query helper and its figure.
    queries = example_queries(
        domain, tmp_path / "run", loop=loop_config(budget=6, eval_every=6), n_per_source=2
    )
    assert set(queries) == {"u", "n"}
    assert all(len(qs) == 2 for qs in queries.values())
    path = mnist_query_figure(domain, queries, tmp_path / "queries.png")
    titles = [ax.get_title() for ax in saved_figures["queries.png"].axes]
    labels = {
        s: " ".join(str(v) for q in qs for v in domain.true_labels(q)) for s, qs in queries.items()
    }
    assert titles == [f"{s} queries (user's labels: {labels[s]})" for s in queries]
    assert path.exists()


def test_reward_afs_are_refused_where_rewards_mean_nothing(domain, tmp_path):
    store = LabelStore(tmp_path / "labels.sqlite", "pos")
    with pytest.raises(ValueError, match=r"J_\+ and J_- mean nothing there"):
        run_loop(
            domain,
            default_method(afs=("u", "pos"), af_lams=(0.1, 0.1)),
            default_loop_config(budget=4),
            store=store,
            progress=False,
        )
    assert store.count(min_iteration=-1) == 0


def test_a_person_like_user_abstains_on_far_latents_not_on_real_images(domain):
    from rqst.loop import SimulatedUser
    from rqst.loop.labeller import LabellerConfig

    user = SimulatedUser(domain, LabellerConfig(noise=0.2, abstain_distance=4.0), seed=1)
    real = domain.real_embeds()
    on = [Query(features=z[None], embeds=z[None], states=z[None], source="u") for z in real[:100]]
    far_z = real[:100] * 0 + 12.0  # every latent coordinate 12 prior deviations out
    off = [Query(features=z[None], embeds=z[None], states=z[None], source="u") for z in far_z]
    on_answers = np.concatenate(user.label(on))
    assert np.all(on_answers != ABSTAIN)
    true = np.concatenate([domain.true_labels(q) for q in on])
    assert 0.1 < np.mean(on_answers != true) < 0.3  # the noise, at its rate of 0.2
    assert np.all(np.concatenate(user.label(off)) == ABSTAIN)


def test_j_v_is_refused_where_there_is_no_agent(domain):
    from rqst.loop import LoopConfig, make_source

    method = default_method(afs=("v", "n"), lam=0.0)
    with pytest.raises(ValueError, match="no agent"):
        make_source(domain, method.resolve(domain.default_lams), LoopConfig(budget=10))


def test_a_baseline_asks_as_many_queries_per_refit_as_the_domains_default_afs():
    from rqst.domains.mnist.config import MnistMethodConfig
    from rqst.loop import LoopConfig, MethodConfig, make_source

    asked = []

    class Recorder:
        def baseline_source(self, name, n):
            asked.append((name, n))

    loop = LoopConfig(budget=10)
    make_source(Recorder(), MnistMethodConfig(name="random-rollout"), loop)  # type: ignore[arg-type]
    make_source(Recorder(), MethodConfig(name="random-rollout"), loop)  # type: ignore[arg-type]
    told = MnistMethodConfig(name="random-states", queries_per_iter=3)
    make_source(Recorder(), told, loop)  # type: ignore[arg-type]
    assert asked == [("random-rollout", 2), ("random-rollout", 4), ("random-states", 3)]


def test_the_features_of_real_images_are_their_vae_latents(domain):
    images, _ = load_mnist(domain.config.data_path)
    pool = images[domain.splits.pool_idx[:5]]
    np.testing.assert_allclose(
        domain.observation_features(pool), domain.pool_latents[:5], rtol=1e-5, atol=1e-6
    )
    as_bytes = np.round(pool * 255).astype(np.uint8).reshape(5, 28, 28)  # as a camera gives
    np.testing.assert_allclose(
        domain.observation_features(as_bytes), domain.pool_latents[:5], rtol=1e-4, atol=1e-5
    )
    with pytest.raises(ValueError, match=r"images \[N, 784\]"):
        domain.observation_features(pool[:, :100])
