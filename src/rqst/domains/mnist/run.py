"""MNIST's run config, domain builder and experiments (Q1, Q4, Q5, Q6): its DomainSpec."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

from rqst.configs import RunConfig
from rqst.domain import Domain
from rqst.domains.mnist.config import (
    MnistConfig,
    MnistMethodConfig,
    default_loop_config,
    default_method,
)
from rqst.domains.mnist.domain import MnistDomain
from rqst.experiments.spec import Experiment
from rqst.loop import LoopConfig, MethodConfig
from rqst.registry import DomainSpec


@dataclass(frozen=True)
class MnistRunConfig(RunConfig):
    """One run of ReQueST (or a baseline) on MNIST under a train/test digit shift."""

    domain_class: ClassVar[type[Domain]] = MnistDomain
    method_class: ClassVar[type[MethodConfig]] = MnistMethodConfig

    run_dir: Path = Path("runs/mnist")
    """Where config.json, metrics.jsonl and labels.sqlite are written."""
    method: MnistMethodConfig = field(default_factory=MnistMethodConfig)
    """Where queries come from (default: J_u and J_n with λ_u = 0.1, λ_n = 0.01)."""
    loop: LoopConfig = field(default_factory=default_loop_config)
    """Budget, schedule, ensemble (2 × 256) and synthesis."""
    mnist: MnistConfig = field(default_factory=MnistConfig)
    """Data, digit split, VAE and simulated user."""


def build(config: MnistRunConfig) -> MnistDomain:
    """The MNIST domain of a run config (fits or loads the cached VAE)."""
    return MnistDomain(config.mnist, ensemble=config.loop.ensemble, progress=config.progress)


def run_figures(run_dir: Path, n_per_source: int = 20) -> list[Path]:
    """The queries a finished (or running) MNIST run asked, per AF, with the user's labels
    (`queries.png`). Reads the run's label store; loads its VAE from the cache (never
    refits silently: the cache key is the run's VAE config and data)."""
    from dataclasses import replace

    from rqst.configs import fingerprint
    from rqst.domains.mnist.plots import mnist_query_figure, queries_by_source
    from rqst.store import LabelStore

    run_dir = Path(run_dir)
    config = MnistRunConfig.load(run_dir)
    domain = build(replace(config, progress=False))
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    picked = queries_by_source(store, n_per_source)
    return [mnist_query_figure(domain, picked, run_dir / "queries.png")]


_RQST = default_method()
_TRAIN_ENV = ("train-env images", default_method(name="random-rollout", queries_per_iter=2))
_METRICS = ("eval/test_accuracy", "eval/test_log_likelihood", "eval/train_accuracy")

_LAMBDAS = ((0.0, 0.0), (0.01, 0.001), (0.1, 0.01), (1.0, 0.1))
_LAM0 = default_method(lam=0.0)
EFFICIENCY_METHODS = (
    ("ReQueST, the paper's AFs and λ", _RQST),
    ("λ = 0", _LAM0),
    ("λ = 0 + randomized priors", replace(_LAM0, prior_scale=10.0)),
    ("λ = 0 + bootstrap", replace(_LAM0, bootstrap=True)),
    ("λ = 0 + diverse rounds", replace(_LAM0, diversity=1.0)),
    ("VAE prior samples", default_method(name="random-states", queries_per_iter=2)),
)
"""The paper's AFs beside each query-efficiency option (J_v needs an agent: MNIST has none)."""

PAPER_EXPERIMENTS = (
    Experiment(
        "mnist-q1",
        "Q1: test-digit accuracy vs a train-env baseline",
        (("ReQueST (J_u, J_n)", _RQST), _TRAIN_ENV),
        _METRICS,
    ),
    Experiment(
        "mnist-q4",
        "Q4: AFs vs random samples from the VAE prior",
        (
            ("ReQueST (J_u, J_n)", _RQST),
            ("VAE prior samples", default_method(name="random-states", queries_per_iter=2)),
        ),
        ("eval/test_log_likelihood", "eval/test_accuracy"),
    ),
    Experiment(
        "mnist-q5",
        "Q5: λ sweep (λ_u, λ_n)",
        tuple((f"λ_u={lu:g}, λ_n={ln:g}", default_method(af_lams=(lu, ln))) for lu, ln in _LAMBDAS),
        ("eval/test_accuracy", "eval/test_log_likelihood"),
        kind="lambda",
        reference=False,
    ),
    Experiment(
        "mnist-q6",
        "Q6: ablation, J_u only vs J_n only vs both",
        (
            ("J_u and J_n", _RQST),
            ("J_u only", default_method(afs=("u",))),
            ("J_n only", default_method(afs=("n",))),
        ),
        ("eval/test_accuracy", "eval/test_log_likelihood"),
        reference=False,
    ),
)


EXPERIMENTS: tuple[Experiment, ...] = (
    *PAPER_EXPERIMENTS,
    Experiment(
        "mnist-labels",
        "labels to quality: the paper's AFs and the query-efficiency options",
        EFFICIENCY_METHODS,
        ("eval/test_accuracy", "eval/test_log_likelihood", "eval/test_ece"),
        eval_at=(25, 50, 100, 250, 500),
        interval="t",
    ),
)


SPEC = DomainSpec(
    run_config=MnistRunConfig,
    build=build,
    summary="MNIST under a train/test digit shift, through a learned VAE",
    experiments=EXPERIMENTS,
    run_figures=run_figures,
)
