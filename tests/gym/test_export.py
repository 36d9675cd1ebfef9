"""`rqst labels export` names a gym run's classes by its config's class names."""

import json

import numpy as np

from rqst.configs import config_to_dict, fingerprint
from rqst.domains.gym.config import GymConfig
from rqst.domains.gym.run import GymRunConfig
from rqst.export import export_labels
from rqst.runner import check_finished
from rqst.store import LabelStore
from rqst.types import Query


def test_export_names_the_classes_of_the_runs_gym_config(tmp_path):
    gym = GymConfig(
        preset="smoke", class_names=("good", "fine", "unsafe"), class_rewards=(1.0, 0.0, -3.0)
    )
    config = GymRunConfig(run_dir=tmp_path, gym=gym)
    (tmp_path / "config.json").write_text(json.dumps(config_to_dict(config)))
    store = LabelStore(tmp_path / "labels.sqlite", fingerprint(config))
    feats = np.zeros((3, 7), np.float32)
    query = Query(features=feats, embeds=feats[:, :3], states=np.zeros((4, 3)), source="x")
    store.add(0, 0, query, np.array([0, 1, 2], np.int32), answered_by="simulated")
    out = tmp_path / "labels.jsonl"
    with out.open("w") as f:
        export_labels(tmp_path, "jsonl", f)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["classes"] for r in rows] == [["good", "fine", "unsafe"]]


def test_a_finished_run_of_its_own_classes_is_checked_against_them(tmp_path):
    names = ("unsafe", "neutral", "good", "great")
    gym = GymConfig(preset="smoke", class_names=names, class_rewards=(-3.0, 0.0, 1.0, 2.0))
    config = GymRunConfig(run_dir=tmp_path, gym=gym)
    assert config.class_names == names
    store = LabelStore(tmp_path / "labels.sqlite", fingerprint(config))
    feats = np.zeros((1, 7), np.float32)
    query = Query(features=feats, embeds=feats[:, :3], states=np.zeros((2, 3)), source="x")
    store.add(-1, 0, query, np.array([3], np.int32), answered_by="simulated")
    (tmp_path / "metrics.jsonl").write_text(json.dumps({"n_queries": 0}) + "\n")
    # The class `great` (index 3) is one of the run's own: not a damaged store.
    assert check_finished(config) == {"n_queries": 0}
