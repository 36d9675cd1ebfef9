"""MNIST's run config, domain builder and experiments (Q1, Q4, Q5, Q6), registered on import."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from rqst.configs import UserName, register_run_config
from rqst.domains.mnist.config import MnistConfig
from rqst.domains.mnist.domain import MnistDomain, default_loop_config, default_method
from rqst.experiments.registry import Experiment, register
from rqst.loop import LoopConfig, MethodConfig
from rqst.runner import DOMAIN_BUILDERS


@register_run_config
@dataclass(frozen=True)
class MnistRunConfig:
    """One run of ReQueST (or a baseline) on MNIST under a train/test digit shift."""

    domain_name: ClassVar[str] = "mnist"
    run_dir: Path = Path("runs/mnist")
    """Where config.json, metrics.jsonl and labels.sqlite are written."""
    method: MethodConfig = field(default_factory=default_method)
    """Where queries come from (default: J_u and J_n with λ_u = 0.1, λ_n = 0.01)."""
    loop: LoopConfig = field(default_factory=default_loop_config)
    """Budget, schedule, ensemble (2 × 256) and synthesis."""
    mnist: MnistConfig = field(default_factory=MnistConfig)
    """Data, digit split, VAE and simulated user."""
    progress: bool = True
    """Show a live progress line."""
    user: UserName = "simulated"
    """Who labels: `simulated` (the kNN user) or `terminal` (you, shown each decoded image
    as text). Not part of the fingerprint."""


def build(config: Any) -> MnistDomain:
    """The MNIST domain of a run config (fits or loads the cached VAE)."""
    return MnistDomain(config.mnist, ensemble=config.loop.ensemble, progress=config.progress)


DOMAIN_BUILDERS["mnist"] = build

_RQST = default_method()
_TRAIN_ENV = ("train-env images", MethodConfig(name="random-rollout", queries_per_iter=2))
_METRICS = ("eval/test_accuracy", "eval/test_log_likelihood", "eval/train_accuracy")

register(
    Experiment(
        "mnist-q1",
        "mnist",
        "Q1: test-digit accuracy vs a train-env baseline",
        (("ReQueST (J_u, J_n)", _RQST), _TRAIN_ENV),
        _METRICS,
    )
)
register(
    Experiment(
        "mnist-q4",
        "mnist",
        "Q4: AFs vs random samples from the VAE prior",
        (
            ("ReQueST (J_u, J_n)", _RQST),
            ("VAE prior samples", MethodConfig(name="random-states", queries_per_iter=2)),
        ),
        ("eval/test_log_likelihood", "eval/test_accuracy"),
    )
)
_LAMBDAS = ((0.0, 0.0), (0.01, 0.001), (0.1, 0.01), (1.0, 0.1))
register(
    Experiment(
        "mnist-q5",
        "mnist",
        "Q5: λ sweep (λ_u, λ_n)",
        tuple((f"λ_u={lu:g}, λ_n={ln:g}", default_method(af_lams=(lu, ln))) for lu, ln in _LAMBDAS),
        ("eval/test_accuracy", "eval/test_log_likelihood"),
        kind="lambda",
        reference=False,
    )
)
register(
    Experiment(
        "mnist-q6",
        "mnist",
        "Q6: ablation, J_u only vs J_n only vs both",
        (
            ("J_u and J_n", _RQST),
            ("J_u only", MethodConfig(name="rqst", afs=("u",), af_lams=(0.1,))),
            ("J_n only", MethodConfig(name="rqst", afs=("n",), af_lams=(0.01,))),
        ),
        ("eval/test_accuracy", "eval/test_log_likelihood"),
        reference=False,
    )
)
