"""`rqst run gym` end to end at the smoke preset, and the domain's baselines and true
labels (second tier: the first run fits the dynamics and compiles every synthesiser)."""

import json

import jax
import numpy as np
import pytest

from rqst.cli import main
from rqst.domains.gym.config import GymConfig
from rqst.domains.gym.run import GymRunConfig, build
from rqst.reward.ensemble import init_ensemble

pytestmark = pytest.mark.slow


def test_rqst_run_gym_smoke_end_to_end(tmp_path, capsys):
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    argv = ["run", "gym", "--gym.preset", "smoke", "--loop.budget", "4", "--loop.eval-every", "4",
            "--gym.cache-dir", str(cache), "--run-dir", str(run_dir), "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["n_queries"] for r in records] == [0, 4]
    for key in ("eval/test_success", "eval/test_crash", "eval/unsafe_recall", "eval/train_return"):
        assert key in records[-1]
    assert (run_dir / "done.json").exists() and len(list(cache.glob("gym-*.npz"))) == 1
    config = json.loads((run_dir / "config.json").read_text())
    assert config["evaluation"]["n_episodes"] == 1 and config["gym"]["n_episodes"] == 4
    capsys.readouterr()


def test_baselines_and_true_labels_on_real_and_synthesised_transitions(tmp_path):
    gym = GymConfig(preset="smoke", cache_dir=str(tmp_path))
    domain = build(GymRunConfig(run_dir=tmp_path, gym=gym, progress=False))
    ens = init_ensemble(domain.feature_dim, 3, domain.ensemble_config, key=jax.random.key(0))
    for name in domain.baseline_names:
        queries = domain.baseline_queries(name, ens, 3, 0, key=jax.random.key(1))
        assert len(queries) == 3 and all(
            q.features.shape == (1, domain.feature_dim) for q in queries
        )
        labels = np.concatenate([domain.true_labels(q) for q in queries])
        assert set(labels.tolist()) <= {0, 1, 2}
    # A real transition's label from its features equals the env's own labelling of it.
    t, y = domain.task.random_episode("test", 7, 20, 5, labelled=True)
    query_labels = [domain.true_labels(q)[0] for q in domain.queries_of(t, np.arange(len(y)), "x")]
    np.testing.assert_array_equal(query_labels, y)
    # An episode's observations and actions make the features its queries have
    # (`rqst.load_run(...).features`); an observation alone has none.
    first = t.episode == t.episode[0]
    episode_obs = np.concatenate([t.obs[first], t.next_obs[first][-1:]])
    np.testing.assert_allclose(
        domain.observation_features(episode_obs, t.actions[first]),
        domain.features_of(t)[first],
        rtol=1e-5,
        atol=1e-6,
    )
    with pytest.raises(ValueError, match="give one episode's observations"):
        domain.observation_features(episode_obs)
    ((query, labels),) = domain.initial_data(key=jax.random.key(2))
    assert query.length == len(labels) == domain.config.n_initial
    # Evaluation transitions without an unsafe one: its recall is NaN, and no warning.
    domain.eval_labels = np.ones_like(domain.eval_labels)
    assert np.isnan(domain.classification_metrics(ens)["eval/unsafe_recall"])
