"""Collection: parallel, seeded, resumable after a kill; damaged files are named."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rqst.cli import main
from rqst.domains.carracing.collect import (
    EVAL_TRACK_SEEDS,
    TRACK_SEED_BASE,
    CollectConfig,
    EpisodeFileError,
    collect,
    collection_dir,
    episode_specs,
    load_episode,
)
from rqst.domains.carracing.env import EnvConfig
from rqst.domains.carracing.prepare import PRESETS

# The command line's collection is the default preset's (`fast`) with these overrides.
TINY = dataclasses.replace(
    PRESETS["fast"].collect, n_episodes=4, steps=15, env=EnvConfig(zoom_steps=5)
)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted collection of TINY."""
    return collect(TINY, tmp_path_factory.mktemp("ref"), workers=2, progress=False)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    ep = load_episode(path)
    return {"frames": ep.frames, "actions": ep.actions, "labels": ep.labels}


def test_episodes_are_stored_compactly_with_their_track_and_policy(reference):
    specs = episode_specs(TINY)
    assert [s.policy for s in specs] == ["competent", "cautious", "random", "noisy"]
    for spec, path in zip(specs, reference.paths(), strict=True):
        ep = load_episode(path, TINY.key())
        assert ep.frames.shape == (16, 64, 64, 3) and ep.frames.dtype == np.uint8
        assert ep.actions.shape == (15, 3) and ep.labels.dtype == np.int8
        assert (ep.track_seed, ep.policy) == (spec.track_seed, spec.policy)
    assert reference.summary()["n_frames"] == 4 * 16


def test_collected_tracks_never_include_an_evaluation_track():
    seeds = {s.track_seed for s in episode_specs(CollectConfig(n_episodes=500, seed=3))}
    assert min(seeds) >= TRACK_SEED_BASE > max(EVAL_TRACK_SEEDS)


def test_same_config_same_episodes_on_any_number_of_workers(reference, tmp_path):
    again = collect(TINY, tmp_path, workers=1, progress=False)
    for a, b in zip(reference.paths(), again.paths(), strict=True):
        for name, arr in _arrays(a).items():
            np.testing.assert_array_equal(arr, _arrays(b)[name], err_msg=name)
    other = collect(
        CollectConfig(n_episodes=1, steps=15, env=TINY.env, seed=1),
        tmp_path,
        workers=1,
        progress=False,
    )
    assert not np.array_equal(
        _arrays(other.paths()[0])["actions"], _arrays(reference.paths()[0])["actions"]
    )


@pytest.mark.slow  # a system test of several processes: `make test-slow`
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray's processes exec at once
@pytest.mark.filterwarnings("ignore::ResourceWarning")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_ray_drives_the_same_episodes(reference, tmp_path, capsys):
    pytest.importorskip("ray")
    argv = ["carracing", "collect", "--out", str(tmp_path), "--backend", "ray", "--workers", "2"]
    argv += ["--no-progress", "--collect.n-episodes", "4", "--collect.steps", "15"]
    assert main([*argv, "--collect.env.zoom-steps", "5"]) == 0
    assert "4 collected now" in capsys.readouterr().out
    again = collection_dir(tmp_path, TINY)
    for a in reference.paths():
        for name, arr in _arrays(a).items():
            np.testing.assert_array_equal(arr, _arrays(again / a.name)[name], err_msg=name)


@pytest.mark.slow  # a system test of several processes: `make test-slow`
def test_a_killed_collection_keeps_its_episodes_and_resumes_without_repeats(reference, tmp_path):
    config = dataclasses.replace(TINY, steps=80)
    cmd = [
        sys.executable,
        "-m",
        "rqst.cli",
        "carracing",
        "collect",
        "--out",
        str(tmp_path),
        "--workers",
        "1",
        "--no-progress",
        "--collect.n-episodes",
        "4",
        "--collect.steps",
        "80",
        "--collect.env.zoom-steps",
        "5",
    ]
    proc = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    directory = collection_dir(tmp_path, config)
    deadline = time.time() + 120
    while time.time() < deadline and not list(directory.glob("ep_*.npz")):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = sorted(directory.glob("ep_*.npz"))
    assert 1 <= len(kept) < 4, "the kill should land mid-collection"
    before = {p.name: (p.stat().st_mtime_ns, _arrays(p)) for p in kept}
    partial = directory / f".ep_00003.npz.{proc.pid}.tmp"  # a write the kill cut short
    partial.write_bytes(b"PK\x03")
    writing = directory / f".ep_00009.npz.{os.getpid()}.tmp"  # a live writer's own file
    writing.write_bytes(b"PK\x03")
    result = collect(config, tmp_path, workers=1, progress=False)
    assert result.newly_collected == 4 - len(kept)
    assert list(directory.glob(".ep_*.tmp")) == [writing]  # the dead writer's is removed
    for p in kept:  # finished episodes were kept, not driven again
        assert p.stat().st_mtime_ns == before[p.name][0]
    fresh = collect(config, tmp_path / "fresh", workers=2, progress=False)
    for a, b in zip(result.paths(), fresh.paths(), strict=True):
        np.testing.assert_array_equal(_arrays(a)["actions"], _arrays(b)["actions"])
        np.testing.assert_array_equal(_arrays(a)["labels"], _arrays(b)["labels"])


def test_a_truncated_episode_file_is_named_with_the_fix(reference, tmp_path):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(reference.directory, collection_dir(root, TINY))
    victim = collection_dir(root, TINY) / "ep_00002.npz"
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(EpisodeFileError, match=r"ep_00002\.npz.*delete"):
        collect(TINY, root, workers=1, progress=False)


def test_a_foreign_episode_file_is_refused(tmp_path):
    path = tmp_path / "ep_00000.npz"
    np.savez(path, frames=np.zeros((2, 64, 64, 3), np.uint8))
    with pytest.raises(EpisodeFileError, match="not an rqst Car Racing episode"):
        load_episode(path)
    with pytest.raises(EpisodeFileError, match="not a readable episode file"):
        load_episode(tmp_path / "missing.npz")


def test_an_episode_of_another_collection_is_refused(reference):
    with pytest.raises(EpisodeFileError, match="another collection"):
        load_episode(reference.paths()[0], key="0" * 12)


def test_bad_collect_configs_are_refused():
    with pytest.raises(ValueError, match="policies"):
        CollectConfig(policies=("reckless",))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_episodes"):
        CollectConfig(n_episodes=0)
