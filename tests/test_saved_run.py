"""A finished run's reward model, saved and loaded (`rqst.load_run`): it scores states as
the ensemble does, reproduces the run's final evaluation in a fresh process, and a missing
or damaged file is refused naming the fix; resuming a finished run writes nothing."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
import pytest

import rqst
from rqst.acquisition import disagreements
from rqst.cli import main
from rqst.domains.nav.run import NavRunConfig
from rqst.generative.checkpoint import CheckpointError
from rqst.runner import execute, is_complete, resume
from rqst.tblog import read_scalars, scalars_of
from rqst.types import ABSTAIN
from tests.conftest import _XLA_CACHE, tiny_nav_config

HAS_TENSORBOARDX = importlib.util.find_spec("tensorboardX") is not None

# Every test here reads a finished run (a fitted model and its agent's evaluation compiled):
# the second tier, since the first is near its time limit.
pytestmark = pytest.mark.slow


def _config(run_dir: Path) -> NavRunConfig:
    """The tiny nav run, logged to TensorBoard where tensorboardX is installed."""
    return replace(tiny_nav_config(run_dir), log="tensorboard" if HAS_TENSORBOARDX else "none")


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished tiny nav run, shared by the tests (those that change it, on a copy)."""
    config = _config(tmp_path_factory.mktemp("saved") / "run")
    execute(config)
    return config.run_dir


def _files(run_dir: Path) -> dict[str, tuple[bytes, int]]:
    return {
        str(p.relative_to(run_dir)): (p.read_bytes(), p.stat().st_mtime_ns)
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def _eval_metrics(record: dict) -> dict:
    return {k: v for k, v in record.items() if k.startswith("eval/")}


def test_a_run_saves_the_reward_model_of_every_evaluation(finished):
    meta = json.loads((finished / "reward.eqx.json").read_text())
    assert meta["n_queries"] == 8 and meta["class_names"] == ["unsafe", "neutral", "good"]
    assert meta["ensemble"]["in_dim"] == 2 and meta["ensemble"]["config"]["n_members"] == 4
    for n in (0, 4, 8):
        assert (finished / "checkpoints" / f"reward-{n}.eqx").is_file()
        assert (
            json.loads((finished / "checkpoints" / f"reward-{n}.eqx.json").read_text())["n_queries"]
            == n
        )
    final = (finished / "checkpoints" / "reward-8.eqx").read_bytes()
    assert (finished / "reward.eqx").read_bytes() == final
    assert (finished / "checkpoints" / "reward-4.eqx").read_bytes() != final
    assert not list(finished.rglob("*.tmp*"))


# A second process (JAX started, the domain built, its agent compiled).
def test_the_model_loaded_in_a_fresh_process_reproduces_the_final_evaluation(finished):
    code = (
        "import json, sys; import jax; "
        "jax.config.update('jax_compilation_cache_dir', sys.argv[2]); "
        "import rqst; run = rqst.load_run(sys.argv[1]); print(json.dumps(run.evaluate()))"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(rqst.__file__).parents[1])}
    out = subprocess.run(
        [sys.executable, "-c", code, str(finished), _XLA_CACHE[0]],
        capture_output=True, text=True, check=True, env=env,
    ).stdout  # fmt: skip
    again = json.loads(out.splitlines()[-1])
    final = json.loads((finished / "done.json").read_text())
    assert again == _eval_metrics(final) and len(again) >= 5


def test_the_loaded_model_scores_as_the_ensemble_does(finished):
    run = rqst.load_run(finished)
    assert run.config == _config(finished) and run.final["n_queries"] == 8
    assert [r["n_queries"] for r in run.metrics] == [0, 4, 8]
    assert run.labels.features.shape == (run.labels.size, 2)
    assert int(np.sum(run.labels.labels != ABSTAIN)) == run.final["n_labels"]
    x = np.random.default_rng(0).uniform(size=(5, 2)).astype(np.float32)
    ens, rewards = run.reward_model.ensemble, np.asarray(run.config.nav.class_rewards, np.float32)
    np.testing.assert_array_equal(run.reward_model.class_rewards, rewards)
    probs = run.reward_model.probs(x)
    assert probs.shape == (5, 3) and isinstance(probs, np.ndarray)
    np.testing.assert_allclose(probs, jax.vmap(ens.mean_probs)(x), rtol=1e-6)
    np.testing.assert_allclose(probs.sum(1), 1.0, rtol=1e-5)
    reward = run.reward_model.reward(x)
    assert reward.shape == (5,)
    np.testing.assert_allclose(reward, [ens.planning_reward(xi, rewards) for xi in x], rtol=1e-5)
    np.testing.assert_allclose(
        run.reward_model.reward(x, balanced=True), probs @ rewards, rtol=1e-5, atol=1e-6
    )
    u = run.reward_model.uncertainty(x)
    assert u.shape == (5,) and np.all(u >= 0)
    np.testing.assert_allclose(u, disagreements(ens, x), rtol=1e-5)
    # One state: the same numbers, without the leading axis.
    assert run.reward_model.probs(x[0]).shape == (3,)
    assert run.reward_model.reward(x[0]) == pytest.approx(reward[0])
    with pytest.raises(ValueError, match=r"features must be \[N, 2\]"):
        run.reward_model.probs(np.zeros((5, 3)))
    # nav's states are their own features.
    np.testing.assert_array_equal(run.features(x), x)


def test_a_finished_run_resumed_writes_nothing_and_says_it_is_finished(finished, capsys):
    before = _files(finished)
    assert main(["run", "--resume", str(finished)]) == 0
    out = capsys.readouterr().out
    assert f"{finished} is finished (8 queries labelled)" in out
    assert "test-env success rate" in out and '"n_queries": 8' in out
    result = resume(finished, progress=False)  # the library's resume reads it too
    assert [r["n_queries"] for r in result.records] == [0, 4, 8]
    assert _files(finished) == before
    # A larger budget is a new run: refused, saying so, before anything is read or written.
    assert main(["run", "--resume", str(finished), "--loop.budget", "16"]) == 2
    err = capsys.readouterr().err
    assert "--loop.budget would change the run's results" in err and "--run-dir NEW_DIR" in err
    assert _files(finished) == before


def test_missing_or_damaged_reward_models_are_refused_naming_the_fix(finished, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    model, sidecar = run_dir / "reward.eqx", run_dir / "reward.eqx.json"
    good_model, good_sidecar = model.read_bytes(), sidecar.read_text()
    model.write_bytes(good_model[:-8])
    with pytest.raises(CheckpointError, match=rf"{model} has .* bytes.*delete {model}"):
        rqst.load_run(run_dir)
    model.write_bytes(good_model)
    sidecar.write_text(good_sidecar.replace("rqst-reward-v1", "rqst-reward-v0"))
    with pytest.raises(CheckpointError, match=r"format 'rqst-reward-v0'.*rqst run --resume"):
        rqst.load_run(run_dir)
    meta = json.loads(good_sidecar)
    meta["ensemble"]["config"]["hidden"] = [16, 16]  # another shape than the file holds
    meta["ensemble"]["config"]["n_members"] = 16
    sidecar.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=rf"cannot read the reward model.*delete {model}"):
        rqst.load_run(run_dir)
    model.unlink()
    sidecar.unlink()
    with pytest.raises(CheckpointError, match=rf"{model} is missing.*rqst run --resume {run_dir}"):
        rqst.load_run(run_dir)


# Replays the run (its agent's evaluation compiled again).
def test_a_run_finished_without_a_reward_model_saves_it_when_resumed(finished, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    model, sidecar = run_dir / "reward.eqx", run_dir / "reward.eqx.json"
    good_model, good_sidecar = model.read_bytes(), sidecar.read_text()
    # A run finished by an earlier rqst has none: the replay of its labels saves it.
    model.unlink()
    sidecar.unlink()
    shutil.rmtree(run_dir / "checkpoints")
    with pytest.raises(CheckpointError, match=rf"{model} is missing.*rqst run --resume {run_dir}"):
        rqst.load_run(run_dir)
    metrics = (run_dir / "metrics.jsonl").read_bytes()
    resume(run_dir, progress=False)
    assert model.read_bytes() == good_model and json.loads(sidecar.read_text()) == json.loads(
        good_sidecar
    )
    assert (run_dir / "checkpoints" / "reward-4.eqx").read_bytes() == (
        finished / "checkpoints" / "reward-4.eqx"
    ).read_bytes()
    assert (run_dir / "metrics.jsonl").read_bytes() == metrics
    assert rqst.load_run(run_dir).final == json.loads((finished / "done.json").read_text())


def test_an_unfinished_run_is_refused_naming_resume(finished, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    (run_dir / "done.json").unlink()
    with pytest.raises(CheckpointError, match=rf"unfinished run.*rqst run --resume {run_dir}"):
        rqst.load_run(run_dir)


def _tensorboard_points(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """What metrics.jsonl says the event files should hold: each tag's (step, value)."""
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    points: dict[str, list[tuple[int, float]]] = {}
    for record in records:
        for tag, value in scalars_of(record).items():
            points.setdefault(tag, []).append((record["n_queries"], value))
    return points


# Replays the run (its agent's evaluation compiled again).
@pytest.mark.skipif(not HAS_TENSORBOARDX, reason="tensorboardX is not installed")
def test_every_metric_is_logged_once_at_its_step_even_when_evaluations_are_replayed(
    finished, tmp_path
):
    expected = _tensorboard_points(finished)
    assert {"eval/test_success", "eval/unsafe_recall", "time/eval_s", "n_labels"} <= set(expected)
    assert [s for s, _ in expected["eval/test_success"]] == [0, 4, 8]

    def check(run_dir: Path) -> None:
        logged = read_scalars(run_dir / "tb")
        assert set(logged) == set(expected)
        for tag, points in expected.items():
            assert [s for s, _ in logged[tag]] == [s for s, _ in points], tag  # each once
            np.testing.assert_array_equal(
                [v for _, v in logged[tag]], np.float32([v for _, v in points]), err_msg=tag
            )

    check(finished)
    # Killed after its last record, before done.json: the resume replays all three.
    run_dir = tmp_path / "run"
    shutil.copytree(finished, run_dir)
    for name in ("done.json", "reward.eqx", "reward.eqx.json"):
        (run_dir / name).unlink()
    resume(run_dir)
    assert is_complete(run_dir)
    check(run_dir)
