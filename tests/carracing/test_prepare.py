"""The smoke preset end to end (collect → VAE → MDN-RNN → simulated user → figures),
caching, and damaged models."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rqst.cli import main
from rqst.domains.carracing.prepare import (
    PRESETS,
    PrepareConfig,
    fit_rnn_step,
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
    assert list(summary["steps"]) == ["collect", "fit-vae", "fit-rnn", "fit-user"]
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
