"""ReQueST through the Car Racing world model, on the smoke preset (prepared once per
session): the query objective's gradients, compile-once, learning, resume, bad input."""

from __future__ import annotations

import hashlib
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from tests.web_helpers import ARTIFACTS, AskedQuery, browser_page, needs_chromium, wait_for_image

from rqst._tracing import TRACES
from rqst.acquisition import parse_acquisition
from rqst.configs import ConfigError
from rqst.contract import check_domain
from rqst.domains.carracing.agent import DriverConfig
from rqst.domains.carracing.config import CarEvalConfig, CarMethodConfig, CarRacingConfig
from rqst.domains.carracing.domain import CarRacingDomain, query_starts
from rqst.domains.carracing.prepare import PRESETS, rnn_dir
from rqst.domains.carracing.prepared import load_prepared
from rqst.domains.carracing.run import CarRacingRunConfig
from rqst.generative.checkpoint import CheckpointError
from rqst.loop import LoopConfig, run_loop
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import EnsembleConfig, init_ensemble
from rqst.runner import execute, resume
from rqst.store import LabelStore
from rqst.synthesis import SynthesisConfig
from rqst.types import LabelledSet

T = 10
DRIVER = DriverConfig(
    horizon=10,
    replan_every=5,
    n_restarts=2,
    first=OptimConfig(lr=0.1, max_steps=5, patience=5),
    replan=OptimConfig(lr=0.1, max_steps=3, patience=3),
)
EVAL = CarEvalConfig(n_tracks=1, steps=20, driver=DRIVER)
ENSEMBLE = EnsembleConfig(hidden=(32, 32), n_steps=200, refit_steps=50)
SYNTH = SynthesisConfig(length=T, optim=OptimConfig(lr=0.05, max_steps=40, patience=10))


def loop(budget: int = 4 * T, eval_every: int | None = None, **kw) -> LoopConfig:
    return LoopConfig(
        budget=budget,
        eval_every=eval_every or budget,
        ensemble=ENSEMBLE,
        synthesis=SYNTH,
        **kw,
    )


def run_config(root, run_dir, method=None, **loop_kw) -> CarRacingRunConfig:
    return CarRacingRunConfig(
        run_dir=run_dir,
        method=method or CarMethodConfig(),
        loop=loop(**loop_kw),
        carracing=CarRacingConfig(prepared=root, preset="smoke", n_starts=64),
        evaluation=EVAL,
        progress=False,
    )


@pytest.fixture(scope="module")
def domain(smoke_prepared):
    config = CarRacingConfig(prepared=smoke_prepared, preset="smoke", n_starts=64)
    return CarRacingDomain(
        config,
        EVAL,
        ensemble=ENSEMBLE,
        length=T,
        progress=False,
        prepared=load_prepared(config, progress=False),
    )


def test_query_starts_mix_reset_states_and_states_along_the_episodes():
    episodes = [np.full((5, 2), i, np.float32) + np.arange(5)[:, None] for i in range(3)]
    starts = query_starts(episodes, 10, 0.4)
    assert starts.shape == (10, 2)
    np.testing.assert_array_equal(starts[:4, 0], [0, 1, 2, 0])  # the first states, in turn
    assert starts[4, 0] == 0 and starts[-1, 0] == 2 + 4  # first and last of all states


def test_the_domain_keeps_its_contract(domain):
    check_domain(domain, length=T)  # shooting and collocation both


@pytest.mark.parametrize("lam", [0.0, 1.0, math.inf])
def test_query_objective_gradients_match_finite_differences(domain, lam):
    model = domain.model
    shooting = math.isinf(lam)
    ens = init_ensemble(domain.feature_dim, 3, ENSEMBLE, key=jax.random.key(0))
    query, labels = domain.initial_data(key=jax.random.key(0))[0]
    ref = LabelledSet.empty(domain.feature_dim, query.embeds.shape[1]).append(query, labels)
    af = parse_acquisition("pos").bind(ens, ref.padded(ref.size), jnp.asarray(domain.class_rewards))
    s0 = model.starts[3]

    def objective(params):
        traj = model.query_trajectory(params, s0, shooting)
        value = af(traj.features, traj.embeds)
        return value if shooting or lam == 0 else value + lam * traj.log_prob

    params = model.init_query(s0, T, shooting, key=jax.random.key(1))
    grad = jax.grad(objective)(params)
    direction = jax.tree.map(
        lambda g, k: jax.random.normal(k, g.shape),
        grad,
        dict(zip(grad, jax.random.split(jax.random.key(2), len(grad)), strict=True)),
    )
    eps = 1e-2
    plus = jax.tree.map(lambda p, d: p + eps * d, params, direction)
    minus = jax.tree.map(lambda p, d: p - eps * d, params, direction)
    numeric = (objective(plus) - objective(minus)) / (2 * eps)
    analytic = sum(
        jnp.vdot(g, d)
        for g, d in zip(jax.tree.leaves(grad), jax.tree.leaves(direction), strict=True)
    )
    np.testing.assert_allclose(float(analytic), float(numeric), rtol=0.05, atol=1e-3)


def test_huge_free_variables_give_a_finite_query(domain):
    params = {"actions": 1e4 * jax.random.normal(jax.random.key(3), (T, 3))}
    traj = domain.model.query_trajectory(params, domain.model.starts[0], True)
    assert np.all(np.isfinite(np.asarray(traj.features)))


def test_a_run_compiles_each_program_once(domain, tmp_path):
    """Two iterations of ReQueST: each AF's synthesiser and the refit trace once, as
    the labelled set grows inside its static capacity."""
    TRACES.clear()
    store = LabelStore(tmp_path / "labels.sqlite", "trace")
    result = run_loop(domain, CarMethodConfig(), loop(budget=12 * T), store=store, progress=False)
    assert result.data.size == 60 + 12 * T
    for af in ("u", "pos", "neg", "n"):
        assert TRACES[f"synthesise:{af}"] == 1, dict(TRACES)
    assert TRACES["refit"] == 1, dict(TRACES)


def test_the_simulated_user_is_the_frame_classifier_the_domain_declares(
    domain, smoke_prepared, tmp_path
):
    """`--user simulated` answers with CarRacingDomain.true_labels: the prepared classifier
    of frames (domains/carracing/user.py), its draw seeded by the query's content."""
    from rqst.loop import SimulatedUser
    from rqst.runner import build_user

    user = build_user(run_config(smoke_prepared, tmp_path / "run"), domain)
    assert type(user) is SimulatedUser
    ens = init_ensemble(domain.feature_dim, 3, ENSEMBLE, key=jax.random.key(0))
    queries = domain.baseline_queries("random-rollout", ens, 2, 0, key=jax.random.key(5))
    for query, answer in zip(queries, user.label(queries), strict=True):
        z = np.ascontiguousarray(query.states, np.float32)
        digest = hashlib.sha256(z.tobytes()).digest()
        seed = (int.from_bytes(digest[:4], "little") ^ domain.config.label_seed) & 0x7FFFFFFF
        drawn = domain.world.user.label_sequence(jnp.asarray(z), key=jax.random.key(seed))
        np.testing.assert_array_equal(answer, np.asarray(drawn))


def test_baselines_label_real_segments_and_world_model_dreams(domain):
    ens = init_ensemble(domain.feature_dim, 3, ENSEMBLE, key=jax.random.key(0))
    for name in domain.baseline_names:
        queries = domain.baseline_queries(name, ens, 2, 0, key=jax.random.key(4))
        assert len(queries) == 2
        for q in queries:
            assert q.features.shape == (T, domain.feature_dim)
            assert q.states.shape == (T + 1, domain.model.latent_dim)
            labels = domain.true_labels(q)
            assert labels.shape == (T,) and set(labels.tolist()) <= {0, 1, 2}
            np.testing.assert_array_equal(labels, domain.true_labels(q))  # seeded by content
    # A person at a terminal is pointed at the query's decoded frames.
    text = domain.describe_transition(queries[0], 3)
    path = domain.frame_strip(queries[0])
    assert "step 4 of 10" in text and str(path) in text
    strip = np.asarray(Image.open(path))  # the query's frames, ten a row, drawn twice size
    cell = 2 * (domain.world.config.vae.frame_size + 2)
    rows = -(-len(queries[0].states) // 10)
    assert strip.shape == (rows * cell, 10 * cell, 3)
    assert strip.std() > 1  # decoded frames, not a blank grid


def test_reference_lines_score_the_upper_bound_random_policy_and_demonstrator(domain):
    lines = domain.reference_lines(key=jax.random.key(0))
    assert set(lines) == {"upper", "lower", "demonstrator", "prior"}
    for metrics in lines.values():
        steps = metrics["eval/unsafe_steps"] + metrics["eval/good_steps"]
        assert np.isfinite(metrics["eval/true_reward"]) and 0 <= steps <= EVAL.steps
    assert lines["demonstrator"]["eval/unsafe_steps"] == 0  # the cautious driver stays on
    assert "eval/unsafe_recall" in lines["upper"]
    assert "eval/unsafe_recall" not in lines["prior"]  # the control has no reward model


def test_the_planner_draws_from_the_evaluation_key(domain, monkeypatch):
    seeds = []
    monkeypatch.setattr(domain, "agent_metrics", lambda ens, seed=0: seeds.append(seed) or {})
    ens = domain.fit_upper_bound(key=jax.random.key(0))
    for k in (0, 1, 0):
        domain.evaluate(ens, key=jax.random.key(k))
    assert seeds[0] == seeds[2] != seeds[1]


def test_the_upper_bound_plans_on_its_data_class_frequencies(domain):
    """The upper bound is fitted on balanced classes; its R̂ is corrected to the class
    frequencies of all the training transitions it drew from."""
    ens = domain.fit_upper_bound(key=jax.random.key(0))
    y = np.concatenate([domain.world.latents.labels[i] for i in domain._train_idx])
    freqs = np.bincount(y, minlength=3) / len(y)
    present = freqs > 0
    np.testing.assert_allclose(
        np.exp(np.asarray(ens.log_prior[0]))[present], freqs[present], rtol=1e-5
    )


def test_the_evaluation_tracks_start_where_asked():
    assert CarEvalConfig(n_tracks=3).tracks == [100, 101, 102]
    assert CarEvalConfig(n_tracks=5, first_track=200).tracks == [200, 201, 202, 203, 204]
    with pytest.raises(ValueError, match="first_track"):
        CarEvalConfig(n_tracks=5, first_track=999_999)  # collected tracks start at 1,000,000
    with pytest.raises(ValueError, match="n_tracks"):
        CarEvalConfig(n_tracks=0)
    with pytest.raises(ValueError, match=r"n_tracks is not set.*sized"):
        _ = CarEvalConfig().tracks  # no size until a preset's is taken


def test_resume_after_a_kill_gives_identical_records(smoke_prepared, tmp_path):
    from tests.conftest import InterruptingUser

    whole = execute(run_config(smoke_prepared, tmp_path / "whole", budget=8 * T))
    config = run_config(smoke_prepared, tmp_path / "cut", budget=8 * T)
    from rqst.runner import build_domain

    dom = build_domain(config)
    with pytest.raises(KeyboardInterrupt):
        execute(config, domain=dom, user=InterruptingUser(dom, after=5))
    resumed = resume(tmp_path / "cut")
    strip = lambda rs: [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rs]
    assert strip(resumed.records) == strip(whole.records)

    # `rqst plot RUN_DIR` draws the last query per AF as frame strips and GIFs.
    from PIL import Image

    from rqst.cli import main

    assert main(["plot", str(tmp_path / "whole")]) == 0
    with Image.open(tmp_path / "whole" / "queries.png") as im:
        assert im.size[1] > 300  # four rows, one per AF
    with Image.open(tmp_path / "whole" / "query-neg.gif") as im:
        assert im.n_frames == T + 1


def test_bad_input_is_refused_and_no_label_is_touched(smoke_prepared, tmp_path):
    with pytest.raises(ValueError, match="λ must be >= 0"):
        CarMethodConfig(lam=-1.0)
    with pytest.raises(ValueError, match=r"(?i)unknown"):
        CarMethodConfig(afs=("u", "nope"))
    # A directory that holds another preset's world model.
    with pytest.raises(ConfigError, match=r"preset smoke.*--preset smoke"):
        load_prepared(CarRacingConfig(prepared=smoke_prepared, preset="fast"), progress=False)
    # A corrupt world model: a run that would use it fails before writing anything, and an
    # existing run's labels stay as they were.
    root = tmp_path / "copy"
    shutil.copytree(smoke_prepared, root)
    run = execute(run_config(root, tmp_path / "run", budget=4 * T))
    before = (tmp_path / "run" / "labels.sqlite").read_bytes()
    weights = rnn_dir(root, PRESETS["smoke"]) / "mdnrnn.eqx"
    weights.write_bytes(weights.read_bytes()[:64])
    with pytest.raises(CheckpointError, match="truncated"):
        execute(run_config(root, tmp_path / "other", budget=4 * T))
    assert not (tmp_path / "other").exists()
    # A finished run resumed reads only its own files (it says it is finished); one killed
    # before its end needs the world model, and is refused before its labels are touched.
    resume(tmp_path / "run", progress=False)
    (tmp_path / "run" / "done.json").unlink()
    with pytest.raises(CheckpointError):
        resume(tmp_path / "run")
    assert (tmp_path / "run" / "labels.sqlite").read_bytes() == before
    assert run.data.size == 60 + 4 * T


@needs_chromium()
def test_the_labelling_page_plays_a_query_and_labels_each_frame(domain):
    ens = init_ensemble(domain.feature_dim, 3, ENSEMBLE, key=jax.random.key(0))
    query = domain.baseline_queries("random-states", ens, 1, 0, key=jax.random.key(2))[0]
    asked = AskedQuery(domain, query)
    try:
        with browser_page() as page:
            page.goto(asked.url)
            wait_for_image(page)
            assert page.is_visible("#player")
            assert page.evaluate("document.getElementById('image').naturalWidth") == 4 * 64
            page.keyboard.press("ArrowRight")
            assert page.text_content("#frame") == f"showing step 2 of {T}"
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "web-carracing.png"))
            page.keyboard.press("u")  # step 1: unsafe
            page.wait_for_function("document.querySelector('#step').textContent.includes('(1 ')")
            wait_for_image(page)  # each step is labelled once its frame is shown
            page.keyboard.press("g")  # step 2: good
            page.wait_for_function("document.querySelector('#step').textContent.includes('(2 ')")
            wait_for_image(page)
            page.keyboard.press("r")  # the last label for the rest
            page.wait_for_function(
                "document.querySelector('#progress').textContent.startsWith('1 ')"
            )
        asked.thread.join(10)
        assert asked.got.tolist() == [0] + [2] * (T - 1)
    finally:
        asked.close()


def test_further_world_models_are_fitted_at_their_seeds_beside_the_presets(
    domain, smoke_prepared, tmp_path
):
    from rqst.domains.carracing.prepare import fit_rnn_seeds

    root = tmp_path / "prepared"
    shutil.copytree(smoke_prepared, root)  # the shared world model stays as it was
    (other,) = fit_rnn_seeds(PRESETS["smoke"], root, [1], progress=False)
    assert not other.reused and other.directory != rnn_dir(root, PRESETS["smoke"])
    leaves = zip(jax.tree.leaves(other.model), jax.tree.leaves(domain.model.rnn), strict=True)
    assert any(not np.array_equal(a, b) for a, b in leaves)  # another fit, not a copy
    (again,) = fit_rnn_seeds(PRESETS["smoke"], root, [1], progress=False)
    assert again.reused
    model = domain.world_model_of(other.model)
    assert model.rnn is other.model and model.starts is domain.model.starts


def test_the_features_of_an_episode_are_those_the_domain_trains_on(domain):
    episode = next(iter(domain.world.collection.episodes([0])))
    t = 20
    features = domain.observation_features(episode.frames[: t + 1], episode.actions[:t])
    assert features.shape == (t, domain.feature_dim)
    np.testing.assert_allclose(features, domain._real_features[0][:t], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="need the episode"):
        domain.observation_features(episode.frames[:1])
