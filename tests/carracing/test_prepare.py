"""The smoke preset end to end (collect → VAE → MDN-RNN → simulated user → figures),
caching, and damaged models."""

from __future__ import annotations

import json
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
import pytest

from rqst.cli import main
from rqst.domains.carracing.prepare import (
    PRESETS,
    PrepareConfig,
    fit_prior_step,
    fit_rnn_step,
    prior_dir,
    rnn_dir,
    user_dir,
    vae_dir,
)
from rqst.generative.checkpoint import CheckpointError

SMOKE = PRESETS["smoke"]


@pytest.fixture
def prepared(smoke_prepared):
    return smoke_prepared


def test_the_smoke_preset_makes_every_step_with_finite_figures(prepared):
    vae = json.loads((vae_dir(prepared, SMOKE) / "metrics.json").read_text())
    rnn = json.loads((rnn_dir(prepared, SMOKE) / "metrics.json").read_text())
    assert vae["train_frames"] == 3 * 61 and vae["held_out_frames"] == 61
    assert all(np.isfinite(v) for v in vae["held_out"].values())
    assert all(np.isfinite(v) for v in rnn["held_out"].values())
    response = rnn["action_response"]
    assert set(response) == {"gas", "brake", "coast", "left", "right", "wheel", "gas+brake"}
    assert all(np.isfinite(v) for r in response.values() for v in r.values())
    user = json.loads((user_dir(prepared, SMOKE) / "metrics.json").read_text())
    matrix = np.array(user["held_out_confusion"]["rows_true_cols_predicted"])
    assert matrix.sum() == 60 and matrix.shape == (3, 3)
    summary = json.loads((prepared / "prepare.json").read_text())
    assert list(summary["steps"]) == ["collect", "fit-vae", "fit-rnn", "fit-user", "fit-prior"]
    prior = json.loads((prior_dir(prepared, SMOKE) / "metrics.json").read_text())
    assert np.isfinite(prior["held_out"]["nll"]) and len(prior["held_out"]["action_mae"]) == 3
    # Reported per driver for the held-out episodes, though no model is told the driver.
    assert set(prior["held_out_per_driver"]) <= set(SMOKE.collect.policies)
    assert prior["train_transitions"] == 3 * 60 and prior["without"] == []
    with np.load(vae_dir(prepared, SMOKE) / "latents.npz") as z:
        assert z["mu"].shape == (4, 61, SMOKE.vae.latent_dim)
        assert z["actions"].shape == (4, 60, 3)


def test_a_finished_step_is_reused(prepared, capsys):
    assert (
        main(["carracing", "fit-rnn", "--preset", "smoke", "--out", str(prepared), "--no-progress"])
        == 0
    )
    out = capsys.readouterr().out
    assert "(cached)" in out


def test_a_changed_setting_makes_a_new_step_directory(prepared):
    import dataclasses

    other = dataclasses.replace(SMOKE, rnn=dataclasses.replace(SMOKE.rnn, hidden=8))
    assert rnn_dir(prepared, other) != rnn_dir(prepared, SMOKE)
    assert vae_dir(prepared, other) == vae_dir(prepared, SMOKE)


def test_a_truncated_model_is_named_with_the_fix(prepared, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(prepared, root)
    weights = rnn_dir(root, SMOKE) / "mdnrnn.eqx"
    weights.write_bytes(weights.read_bytes()[:64])
    with pytest.raises(CheckpointError, match=r"mdnrnn\.eqx.*truncated.*delete"):
        fit_rnn_step(SMOKE, root, progress=False)


def test_inconsistent_prepare_configs_are_refused():
    import dataclasses

    with pytest.raises(ValueError, match="latent_dim"):
        PrepareConfig(rnn=dataclasses.replace(SMOKE.rnn, latent_dim=5))
    with pytest.raises(ValueError, match=r"probe_tracks must be >= 1, got 0"):
        dataclasses.replace(SMOKE, probe_tracks=0)


def test_the_presets_step_directories_keep_their_names():
    """A preparation made by an earlier version is found again: the MDN-RNN's and the
    prior's directories are keyed by the same config fields and values (the speed head's
    weight among the MDN-RNN's) as when they were made."""
    root = Path("r")
    names = {p: (rnn_dir(root, c).name, prior_dir(root, c).name) for p, c in PRESETS.items()}
    assert names == {
        "smoke": ("rnn-4800fb886c9f", "prior-459d4c1ca6ca"),
        "fast": ("rnn-c6b8464943c5", "prior-5e5269fba6df"),
        "paper": ("rnn-8014a2dc8c06", "prior-f7edf9be55e7"),
    }


def test_show_writes_the_figure_and_the_dream_gif(prepared, tmp_path):
    png, gif = tmp_path / "wm.png", tmp_path / "dream.gif"
    assert (
        main(
            [
                "carracing",
                "show",  # the directory's preset by default: smoke, nothing prepared
                "--out",
                str(prepared),
                "--png",
                str(png),
                "--gif",
                str(gif),
                "--no-progress",
            ]
        )
        == 0
    )
    from PIL import Image

    with Image.open(png) as im:
        assert im.size[0] > 500
    with Image.open(gif) as im:
        assert im.n_frames >= 40  # the 50-step dream (the smoke episodes are 60 steps)


def test_a_foreign_model_file_is_refused(prepared, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(prepared, root)
    rnn, user = rnn_dir(root, SMOKE), user_dir(root, SMOKE)
    for suffix in ("", ".json"):  # the simulated user's model where the MDN-RNN's belongs
        shutil.copy(user / f"user.eqx{suffix}", rnn / f"mdnrnn.eqx{suffix}")
    with pytest.raises(CheckpointError, match=r"mdnrnn\.eqx.*another config.*delete"):
        fit_rnn_step(SMOKE, root, progress=False)


def test_a_directory_without_the_prior_is_refused_with_the_fix_or_upgraded(prepared, tmp_path):
    import shutil

    from rqst.configs import ConfigError
    from rqst.domains.carracing.config import CarRacingConfig
    from rqst.domains.carracing.prepared import load_prepared

    root = tmp_path / "copy"
    shutil.copytree(prepared, root)
    shutil.rmtree(prior_dir(root, SMOKE))  # as prepared before the prior existed
    rnn_weights = rnn_dir(root, SMOKE) / "mdnrnn.eqx"
    before = rnn_weights.stat().st_mtime_ns
    config = CarRacingConfig(prepared=root, preset="smoke", prepare_missing=False)
    with pytest.raises(ConfigError, match=r"behaviour prior.*rqst carracing fit-prior"):
        load_prepared(config, progress=False)
    assert not prior_dir(root, SMOKE).exists()
    upgraded = load_prepared(
        CarRacingConfig(prepared=root, preset="smoke", prepare_missing=True), progress=False
    )
    assert (prior_dir(root, SMOKE) / "metrics.json").exists()
    assert rnn_weights.stat().st_mtime_ns == before  # nothing else refitted
    original = fit_prior_step(SMOKE, prepared, progress=False).model
    for a, b in zip(
        jax.tree.leaves(eqx.filter(upgraded.prior, eqx.is_array)),
        jax.tree.leaves(eqx.filter(original, eqx.is_array)),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)  # the same prior as a fresh preparation's


def test_a_killed_prior_fit_resumes_where_it_stopped(prepared, tmp_path, monkeypatch):
    import shutil

    import rqst.generative.policy as policy

    root = tmp_path / "copy"
    shutil.copytree(prepared, root)
    shutil.rmtree(prior_dir(root, SMOKE))
    real = policy._train_chunk
    calls = []

    def dies_on_the_second_chunk(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(policy, "_train_chunk", dies_on_the_second_chunk)
    with pytest.raises(KeyboardInterrupt):
        fit_prior_step(SMOKE, root, progress=False)
    assert (prior_dir(root, SMOKE) / "train-state.eqx").exists()
    assert not (prior_dir(root, SMOKE) / "metrics.json").exists()
    monkeypatch.setattr(policy, "_train_chunk", real)
    resumed = fit_prior_step(SMOKE, root, progress=False)
    assert resumed.metrics["fit_steps_resumed_from"] == SMOKE.prior.steps_per_chunk
    original = fit_prior_step(SMOKE, prepared, progress=False).model
    for a, b in zip(
        jax.tree.leaves(eqx.filter(resumed.model, eqx.is_array)),
        jax.tree.leaves(eqx.filter(original, eqx.is_array)),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
