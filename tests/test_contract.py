"""A domain's contract is checked before a run writes anything: a broken copy of the line
example (examples/line_domain) is refused with one line naming the member, the declared
and the actual shape, and the domain's class and file; rqst's own domains pass."""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest

from rqst import registry
from rqst.cli import main
from rqst.contract import DomainContractError, check_domain
from rqst.registry import DomainSpec, register_domain
from rqst.runner import build_domain

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples" / "line_domain" / "src"))
import rqst_line  # the example package, from its source


class WideFeatures(rqst_line.LineModel):
    """Features of three numbers where the domain declares one."""

    def features(self, z, a, z_next):
        return jnp.concatenate([z, a, z_next])


class StepLogProbs(rqst_line.LineModel):
    """log p(τ) per step, not summed."""

    def query_trajectory(self, params, z0, shooting):
        traj = super().query_trajectory(params, z0, shooting)
        return traj._replace(log_prob=jnp.zeros(traj.features.shape[0]))


class BrokenLine(rqst_line.LineDomain):
    """The line domain with a broken model or labeller."""

    name = "broken-line"

    def __init__(self, model: type[rqst_line.LineModel] = rqst_line.LineModel) -> None:
        super().__init__()
        self._model = model(start=self._model.start, max_speed=self.config.max_speed)


class NamedLabels(BrokenLine):
    """Labels as class names, not indices."""

    def true_labels(self, query):
        return np.asarray(self.class_names)[super().true_labels(query)]


@dataclass(frozen=True)
class BrokenRunConfig(rqst_line.LineRunConfig):
    domain_class: ClassVar = BrokenLine


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (
            lambda: BrokenLine(WideFeatures),
            "model.query_trajectory() (WideFeatures, collocation, T = 1).features is [1, 3] "
            "float32; declared [T, feature_dim] = [1, 1].",
        ),
        (
            lambda: BrokenLine(StepLogProbs),
            "model.query_trajectory() (StepLogProbs, collocation, T = 1).log_prob is [1] "
            "float32; declared [] (a scalar).",
        ),
        (
            NamedLabels,
            "initial_data()[0] labels are [8] <U7 ['neutral', 'neutral', 'neutral', "
            "'neutral']; declared integer class indices.",
        ),
    ],
    ids=["features", "log_prob", "labels"],
)
def test_a_broken_domain_is_refused_before_its_run_directory_is_made(
    make, message, tmp_path, capsys
):
    domain = make()
    register_domain("broken-line", DomainSpec(BrokenRunConfig, lambda config: domain))
    run_dir = tmp_path / "run"
    try:
        assert main(["run", "broken-line", "--run-dir", str(run_dir), "--no-progress"]) == 1
    finally:
        registry._EXTRA.pop("broken-line")
        registry._LOADED.pop("broken-line", None)
    err = capsys.readouterr().err
    cls = type(domain).__name__
    assert err == f"rqst: error: Domain {cls} ({__file__}): {message}\n"  # no traceback
    assert not run_dir.exists()


def test_shooting_is_checked_where_the_model_supports_it():
    class ShootingOnlyWide(rqst_line.LineModel):
        def query_trajectory(self, params, z0, shooting):
            traj = super().query_trajectory(params, z0, shooting)
            if shooting:
                return traj._replace(embeds=jnp.zeros((traj.features.shape[0], 2)))
            return traj

    with pytest.raises(DomainContractError, match=r"\(ShootingOnlyWide, shooting, T = 4\)"):
        check_domain(BrokenLine(ShootingOnlyWide), length=4)


def test_declared_members_are_checked_as_declared():
    class TwoRewards(BrokenLine):
        @property
        def class_rewards(self):
            return np.zeros(2, np.float32)

    with pytest.raises(
        DomainContractError, match=r"class_rewards is \[2\] float32; declared \[C\]"
    ):
        check_domain(TwoRewards())

    class ClaimsRqst(BrokenLine):
        baseline_names = ("rqst",)

    with pytest.raises(DomainContractError, match=r"baseline_names is .*other than 'rqst'"):
        check_domain(ClaimsRqst())

    class NanStart(BrokenLine):
        def initial_data(self, *, key):
            (query, labels), *rest = super().initial_data(key=key)
            features = query.features.copy()
            features[0] = np.nan
            return [(replace(query, features=features), labels), *rest]

    with pytest.raises(DomainContractError, match=r"\[0\]\.features holds non-finite values"):
        check_domain(NanStart())

    class WideEmbeds(rqst_line.LineModel):
        def embed(self, z_next):
            return jnp.concatenate([z_next, z_next])

    wide = r"embeds is \[1, 2\] float32; declared \[T, e\] \(e as in the initial data\) = \[1, 1\]"
    with pytest.raises(DomainContractError, match=wide):
        check_domain(BrokenLine(WideEmbeds))


def test_the_line_example_and_nav_keep_their_contract():
    check_domain(rqst_line.LineDomain(), length=4)
    from rqst.domains.nav.run import NavRunConfig

    config = NavRunConfig()
    check_domain(build_domain(config), length=config.loop.synthesis.length)
