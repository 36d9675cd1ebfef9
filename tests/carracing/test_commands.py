"""What the Car Racing commands default to and say: the preset a directory holds, what
preparing costs, the evaluation's size, the smoke preset's worth, and captioned figures."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from rqst.cli import main
from rqst.configs import ConfigError
from rqst.domains.carracing.cli import _preset
from rqst.domains.carracing.collect import collection_dir
from rqst.domains.carracing.config import CarEvalConfig, CarRacingConfig
from rqst.domains.carracing.plots import LABEL_COLOURS, query_figure, step_captions, write_gif
from rqst.domains.carracing.prepare import PRESETS, rnn_dir, user_dir, vae_dir
from rqst.domains.carracing.prepared import (
    announce_preparing,
    check_prepared,
    default_preset,
    load_prepared,
    presets_in,
)
from rqst.domains.carracing.run import CarRacingRunConfig


def _fake_world_model(root, preset):
    """The files by which a directory holds a preset's finished world model."""
    config = PRESETS[preset]
    for d in (vae_dir(root, config), rnn_dir(root, config), user_dir(root, config)):
        d.mkdir(parents=True)
        (d / "metrics.json").write_text("{}")
    collection_dir(root, config.collect).mkdir()


def test_the_directory_s_preset_is_the_default(smoke_prepared, tmp_path):
    assert presets_in(smoke_prepared) == {"smoke": "complete"}
    assert default_preset(smoke_prepared) == "smoke"
    assert _preset(["--out", str(smoke_prepared), "--png", "x.png"]) == (
        "smoke",
        ["--out", str(smoke_prepared), "--png", "x.png"],
    )
    assert _preset(["--out", str(smoke_prepared), "--preset", "fast"])[0] == "fast"
    assert default_preset(tmp_path / "nothing-here") == "fast"
    # A run of the directory records the preset and the preset's evaluation size.
    config = CarRacingRunConfig(carracing=CarRacingConfig(prepared=smoke_prepared))
    assert config.carracing.preset == "smoke"
    assert (config.evaluation.n_tracks, config.evaluation.steps) == (2, 100)
    # An unfinished preparation is the default only where nothing is finished.
    root = tmp_path / "two"
    _fake_world_model(root, "smoke")
    collection_dir(root, PRESETS["fast"].collect).mkdir()
    assert presets_in(root) == {"smoke": "complete", "fast": "partial"}
    assert default_preset(root) == "smoke"


def test_each_preset_evaluates_at_its_own_size_unless_told():
    sizes = {
        p: (e.n_tracks, e.steps)
        for p in PRESETS
        for e in [CarRacingRunConfig(carracing=CarRacingConfig(preset=p)).evaluation]  # type: ignore[arg-type]
    }
    assert sizes == {"smoke": (2, 100), "fast": (5, 500), "paper": (10, 1000)}
    given = CarEvalConfig(n_tracks=3).sized("paper")
    assert (given.n_tracks, given.steps) == (3, 1000)


def test_an_unfinished_preparation_is_not_called_a_world_model(tmp_path):
    root = tmp_path / "prep"
    _fake_world_model(root, "smoke")
    collection_dir(root, PRESETS["fast"].collect).mkdir()
    with pytest.raises(ConfigError) as err:
        check_prepared(root, "paper")
    message = str(err.value)
    assert "world model of preset smoke," in message
    assert "unfinished preparation of fast" in message
    assert "--preset smoke" in message
    check_prepared(root, "fast")  # its own unfinished preparation is continued


def test_a_missing_directory_is_named_before_preparing_is_offered(tmp_path):
    typo = tmp_path / "typo"
    with pytest.raises(ConfigError, match=r"--prepared .*typo does not exist\. Check the path"):
        load_prepared(CarRacingConfig(prepared=typo, prepare_missing=False), progress=False)
    assert not typo.exists()
    said = announce_preparing(typo, "fast", [])
    assert "does not exist" in said and "about 20 minutes" in said and "Ctrl-C" in said
    (tmp_path / "there").mkdir()
    said = announce_preparing(tmp_path / "there", "smoke", ["rnn-1", "user-2"])
    assert "lacks the 'smoke' world model's rnn-1, user-2" in said and "1–2 minutes" in said


def test_the_smoke_preset_says_it_is_for_the_plumbing(smoke_prepared, capsys):
    assert main(["carracing", "fit-user", "--out", str(smoke_prepared), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "simulated user:" in out and "(cached)" in out
    assert "for testing the plumbing only" in out


def test_gifs_say_what_each_frame_is(tmp_path):
    captions = step_captions(np.array([2, 0]), "query u, all dreamed")
    assert captions == [
        "query u, all dreamed, step 0: start",
        "query u, all dreamed, step 1: good",
        "query u, all dreamed, step 2: unsafe",
    ]
    frames = np.zeros((3, 64, 64, 3), np.uint8)
    path = write_gif(frames, tmp_path / "q.gif", every=1, captions=captions)
    with Image.open(path) as im:
        assert im.n_frames == 3 and im.size == (256, 256 + 14)  # the frames differ by caption
        band = np.asarray(im.convert("RGB"))[:14]
        assert band.max() > 200  # the caption's text, above the black frame
    with pytest.raises(ValueError, match="one caption per frame"):
        write_gif(frames, tmp_path / "bad.gif", captions=["one"])


def test_the_query_figure_has_a_legend_of_its_label_colours(tmp_path):
    frames = np.full((11, 16, 16, 3), 90, np.uint8)
    path = query_figure({"u": (frames, np.full(10, 1))}, tmp_path / "q.png")
    pixels = np.asarray(Image.open(path).convert("RGB")).astype(int)
    below = pixels[int(0.75 * len(pixels)) :]  # under the strip: only the legend
    for colour in LABEL_COLOURS:  # every class's patch, though the query shows one class
        assert (np.abs(below - colour).sum(-1) < 30).any(), colour


def test_drive_counts_its_tracks_and_captions_its_gif(tmp_path, capsys):
    gif = tmp_path / "d.gif"
    args = ["carracing", "drive", "--policy", "cautious", "--episodes", "1", "--steps", "20"]
    assert main([*args, "--gif", str(gif), "--workers", "1"]) == 0
    assert "over 1 evaluation track (20 steps each)" in capsys.readouterr().out
    with Image.open(gif) as im:
        assert im.size[1] == 64 * 4 + 14


def test_an_experiment_takes_the_directory_s_preset_too(smoke_prepared):
    import dataclasses

    import tyro

    from rqst.commands import experiment_cli_class

    opts = tyro.cli(
        experiment_cli_class(CarRacingRunConfig), args=["--prepared", str(smoke_prepared)]
    )
    fields = dataclasses.fields(CarRacingRunConfig)
    base = CarRacingRunConfig(**{f.name: getattr(opts.base, f.name) for f in fields})
    assert base.carracing.preset == "smoke"
    assert (base.evaluation.n_tracks, base.evaluation.steps) == (2, 100)
    assert base.method.lam == float("inf")  # the method is still resolved
