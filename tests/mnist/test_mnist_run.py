"""MNIST through the command line: λ per AF, the methods it offers, and resume after a
kill in a fresh process (which must find the domain from config.json alone)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import pytest
import tyro
from tests.conftest import InterruptingUser
from tests.mnist.conftest import TINY_VAE, loop_config

from rqst.cli import main
from rqst.domains.mnist.config import MnistConfig
from rqst.domains.mnist.run import MnistRunConfig
from rqst.runner import execute


def parse(*args: str) -> MnistRunConfig:
    return tyro.cli(MnistRunConfig, args=list(args))


def test_lambda_follows_the_af_list_and_the_flags():
    assert parse().method.lambdas == (0.1, 0.01)
    assert parse("--method.lam", "0.5").method.lambdas == (0.5, 0.5)
    assert parse("--method.afs", "u").method.lambdas == (0.1,)
    assert parse("--method.afs", "n", "u").method.lambdas == (0.01, 0.1)
    assert parse("--method.af-lams", "1", "2").method.lambdas == (1.0, 2.0)
    assert parse().method.label == "rqst[u,n;λ_u=0.1, λ_n=0.01]"
    swapped = parse("--method.af-lams", "0.01", "0.1").method.label
    assert swapped == "rqst[u,n;λ_u=0.01, λ_n=0.1]" != parse().method.label
    # The λ actually used is what config.json records.
    from rqst.configs import config_to_dict

    assert config_to_dict(parse("--method.lam", "0.5"))["method"]["lam"] == 0.5


def test_a_method_mnist_does_not_offer_is_refused_before_anything_is_written(tmp_path, capsys):
    run_dir = tmp_path / "r"
    with pytest.raises(SystemExit) as err:
        main(["run", "mnist", "--method.name", "mpc-rollout", "--run-dir", str(run_dir)])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "mpc-rollout" in message and "random-states" in message
    assert not run_dir.exists()
    with pytest.raises(SystemExit):
        main(["run", "mnist", "--help"])
    help_text = capsys.readouterr().out
    assert "{rqst,random-rollout,random-states}" in help_text and "mpc-rollout" not in help_text


def _records(run_dir):
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if not k.startswith("time/")} for x in lines]


@pytest.mark.slow  # a system test of several processes: `make test-slow`
def test_resume_after_a_kill_in_a_fresh_process(domain, cache_dir, tmp_path):
    config = MnistRunConfig(
        run_dir=tmp_path / "full",
        loop=loop_config(budget=6, eval_every=2),
        mnist=MnistConfig(vae=TINY_VAE, cache_dir=str(cache_dir), n_initial=20),
        progress=False,
    )
    execute(config)
    killed = replace(config, run_dir=tmp_path / "killed")
    with pytest.raises(KeyboardInterrupt):
        execute(killed, user=InterruptingUser(domain, after=3))
    proc = subprocess.run(
        [sys.executable, "-m", "rqst.cli", "run", "--resume", str(killed.run_dir)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert _records(killed.run_dir) == _records(config.run_dir)
    from rqst.configs import fingerprint
    from rqst.store import LabelStore

    store = LabelStore(killed.run_dir / "labels.sqlite", fingerprint(config))
    assert store.count() == 6
