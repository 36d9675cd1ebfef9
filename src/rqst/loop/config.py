"""What a run asks of the loop: where queries come from (`MethodConfig`: ReQueST with its
AFs and λs, or a baseline) and the loop's budget, schedule and components (`LoopConfig`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import tyro

from rqst.acquisition import Acquisition, parse_acquisition
from rqst.errors import ConfigError
from rqst.fields import LATER
from rqst.pairs import parse_pair_acquisition
from rqst.reward.ensemble import EnsembleConfig
from rqst.synthesis import SynthesisConfig, check_lambda


def method_choices(
    baselines: Sequence[str],
    described: Mapping[str, str] | None = None,
    *,
    rqst: str = "synthesised queries",
) -> Any:
    """`Literal["rqst", *baselines]`: a domain's method names (its Domain class's
    `baseline_names`), as its method config's `name` offers them on the command line,
    with the help text of `--method.name` naming exactly these (a docstring would not
    follow the choices).

    Args:
        baselines: the domain's baseline names.
        described: what each baseline is, a phrase per name; one not described is
            listed by its name alone.
        rqst: what ReQueST's queries are in this domain, a phrase.

    Raises:
        ValueError: `described` names a method that is not among `baselines`.
    """
    described = dict(described or {})
    unknown = sorted(set(described) - set(baselines))
    if unknown:
        raise ValueError(f"{unknown} are described but not among the baselines {list(baselines)}.")
    listed = [f"`{b}` ({described[b]})" if b in described else f"`{b}`" for b in baselines]
    text = f"`rqst` ({rqst})"
    if len(listed) == 1:
        text += f" or the baseline {listed[0]}"
    elif listed:
        text += f" or a baseline: {', '.join(listed)}"
    choices = Literal[("rqst", *baselines)]  # type: ignore[valid-type]
    return Annotated[choices, tyro.conf.arg(help=f"{text}.")]


Feedback = Literal["labels", "comparisons", "both"]
FEEDBACKS: tuple[str, ...] = ("labels", "comparisons", "both")


@dataclass(frozen=True)
class MethodConfig:
    """Where queries come from: ReQueST with a set of AFs, or a baseline.

    λ per AF is `af_lams` if given, else `lam` for every AF if given, else each AF's
    default for the domain (`Domain.default_lams`; 0 where the domain names none). A run
    config resolves this when it is built, so `config.json` records the λ actually used.
    """

    name: str = "rqst"
    """`rqst` (synthesised queries) or one of the domain's baselines (its Domain class's
    `baseline_names`; the run config checks). A domain's subclass offers them as choices
    (`method_choices`, which also writes their help text)."""
    afs: tuple[str, ...] = ("u", "pos", "neg", "n")
    """ReQueST's AFs, one query each per iteration: u, pos, neg, n, v or one registered
    with rqst.acquisition.register_acquisition; hybrids like `pos+n` are allowed."""
    lam: float | None = None
    """λ for every AF (inf = shooting); None: each AF's default for the domain."""
    af_lams: tuple[float, ...] = ()
    """Per-AF λ overriding `lam`, one per entry of `afs` (empty: use `lam`)."""
    queries_per_iter: int = 0
    """Baselines: queries per iteration (0: as many as the domain's default AFs, so as
    many labels per refit as ReQueST: 2 on MNIST, 4 on nav and Car Racing)."""
    prior_scale: float = field(default=0.0, metadata=LATER)
    """β > 0: every ensemble member's logits add β times a fixed random network of its
    shape (randomized prior functions), so the members disagree away from the labels and
    J_u finds what no label covers; 0: members differ by initialisation alone (the paper)."""
    bootstrap: bool = field(default=False, metadata=LATER)
    """Train each ensemble member on its own bootstrap of the labels (Poisson(1) counts,
    fixed per label for the run); False: every member sees every label (the paper)."""
    diversity: float = field(default=0.0, metadata=LATER)
    """β > 0: each query of a round is repelled from the round's earlier queries (β times
    Σ exp(−‖Δf‖² / 2ℓ²) subtracted from its AF), so a round does not ask the same thing
    twice; 0: the paper's independent queries."""
    scale: float = field(default=0.0, metadata=LATER)
    """ℓ, the length scale in embedding space of the repulsion and of J_v (0: the domain's
    `embed_scale`)."""
    visit_every: int = field(default=5, metadata=LATER)
    """J_v: re-imagine the agent's visited states on the current R̂ every this many
    iterations (they are kept in between)."""
    feedback: Feedback = field(default="labels", metadata=LATER)
    """What a person is asked: `labels` (a class per transition, the paper), `comparisons`
    (which of two synthesised trajectories is better; one answer each) or `both` (every
    AF asks a label query and a pair each iteration). The initial data's class labels are
    fitted in every case."""
    pair_length: int = field(default=0, metadata=LATER)
    """Comparisons: transitions of each side of a pair (0: as many as a label query's,
    `--loop.synthesis.length`, or a baseline's segments)."""
    pair_gap: float = field(default=1.0, metadata=LATER)
    """Comparisons: the two sides of a synthesised pair are kept at least this many
    length scales ℓ apart on average (a hinge penalty on the AF; 0: no guard), so a person
    is never asked to compare a trajectory with itself."""

    def __post_init__(self) -> None:
        if self.feedback not in FEEDBACKS:
            raise ConfigError(
                f"Unknown feedback {self.feedback!r}; choose one of {list(FEEDBACKS)}."
            )
        if self.name == "rqst":
            if not self.afs:
                raise ConfigError(
                    "ReQueST needs at least one acquisition function; pass e.g. "
                    "--method.afs u pos neg n."
                )
            for spec in self.afs:
                if self.feedback != "comparisons":
                    parse_acquisition(spec)
                if self.feedback != "labels":
                    parse_pair_acquisition(spec)
            if self.af_lams and len(self.af_lams) != len(self.afs):
                raise ConfigError(
                    f"--method.af-lams has {len(self.af_lams)} values for "
                    f"{len(self.afs)} AFs {list(self.afs)}; give one λ per AF, or none "
                    "(then --method.lam, or each AF's default, applies)."
                )
            for lam in (*self.af_lams, *(() if self.lam is None else (self.lam,))):
                check_lambda(lam)
        if self.pair_length < 0:
            raise ConfigError(f"MethodConfig.pair_length must be >= 0, got {self.pair_length}.")
        if self.pair_gap < 0:
            raise ConfigError(f"MethodConfig.pair_gap must be >= 0, got {self.pair_gap}.")
        if self.queries_per_iter < 0:
            raise ConfigError("MethodConfig.queries_per_iter must be >= 0.")
        if min(self.prior_scale, self.diversity, self.scale) < 0 or self.visit_every < 1:
            raise ConfigError(
                "MethodConfig.prior_scale, diversity and scale must be >= 0 and visit_every "
                f">= 1, got {self.prior_scale}, {self.diversity}, {self.scale}, "
                f"{self.visit_every}."
            )

    @classmethod
    def coerce(cls, method: MethodConfig, offered: Sequence[str]) -> MethodConfig:
        """`method` as an instance of this class, its name one of `offered` (`rqst` and the
        domain's baselines).

        Raises:
            ConfigError: a method the domain does not offer.
        """
        if method.name not in offered:
            raise ConfigError(
                f"Unknown method {method.name!r} for this domain; choose one of {list(offered)}."
            )
        if type(method) is cls:
            return method
        return cls(**{f.name: getattr(method, f.name) for f in dataclasses.fields(MethodConfig)})

    def resolve(self, defaults: Mapping[str, float]) -> MethodConfig:
        """The same method with its λ per AF made explicit, in one canonical form.

        Equal λs are written as `lam` alone (so `--method.af-lams 0 0` equals
        `--method.lam 0`); unequal ones as `af_lams`, with `lam` left as given (it is
        unused then; keeping it keeps the fingerprints of configs written before).
        """
        if self.af_lams:
            lams = self.af_lams
        elif self.lam is not None:
            lams = (self.lam,) * len(self.afs)
        else:
            lams = tuple(float(defaults.get(af, 0.0)) for af in self.afs)
        if len(set(lams)) <= 1:
            return dataclasses.replace(self, lam=lams[0] if lams else 0.0, af_lams=())
        return dataclasses.replace(self, af_lams=tuple(lams))

    @property
    def lambdas(self) -> tuple[float, ...]:
        """λ per AF (raises if neither `lam` nor `af_lams` is set: see :meth:`resolve`)."""
        if self.af_lams:
            return self.af_lams
        if self.lam is None:
            raise ConfigError(
                "MethodConfig has no λ yet (lam=None means the domain's default per AF); "
                "call method.resolve(domain.default_lams) first."
            )
        return (self.lam,) * len(self.afs)

    @property
    def acquisitions(self) -> tuple[Acquisition, ...]:
        """The parsed AFs."""
        return tuple(parse_acquisition(s) for s in self.afs)

    @property
    def label(self) -> str:
        """A short name for tables, legends and run directories; λs keep the AF order."""
        ens = (f"+prior{self.prior_scale:g}" if self.prior_scale else "") + (
            "+boot" if self.bootstrap else ""
        )
        if self.feedback != "labels":
            ens += "+pairs" if self.feedback == "comparisons" else "+labels+pairs"
        if self.name != "rqst":
            return self.name + ens

        def fmt(v: float) -> str:
            return "inf" if math.isinf(v) else f"{v:g}"

        lams = self.lambdas
        if len(set(lams)) == 1:
            lam = f"λ={fmt(lams[0])}"
        else:
            lam = ", ".join(f"λ_{af}={fmt(v)}" for af, v in zip(self.afs, lams, strict=True))
        extra = f";β={self.diversity:g}" if self.diversity else ""
        return f"rqst[{','.join(self.afs)};{lam}{extra}]{ens}"


@dataclass(frozen=True)
class LoopConfig:
    """The learning loop's budget, schedule and components."""

    budget: int = 500
    """Labelled query transitions to collect (the initial data D not counted)."""
    eval_every: int = 20
    """Evaluate whenever the number of labelled query transitions crosses a multiple of this."""
    eval_at: tuple[int, ...] = field(default=(), metadata=LATER)
    """Evaluate when the labelled query transitions reach each of these counts (and at
    the end) instead of every `eval_every`: e.g. 25 50 100 250 500 for a curve of labels
    to quality at a few points."""
    seed: int = 0
    """Root seed: same seed, same results."""
    ranking: bool = field(default=False, metadata=LATER)
    """Also score, at every evaluation, how Σ R̂ ranks the domain's held-out real
    trajectories against their true returns (`eval/pair_accuracy`, `eval/spearman`)."""
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    """The reward ensemble."""
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)
    """Query synthesis."""

    def __post_init__(self) -> None:
        if self.budget < 1 or self.eval_every < 1:
            raise ConfigError("LoopConfig.budget and eval_every must be >= 1.")
        if any(n < 1 for n in self.eval_at):
            raise ConfigError(f"LoopConfig.eval_at must hold counts >= 1, got {self.eval_at}.")

    def check_budget(self, method: MethodConfig) -> None:
        """A run of labels alone must spend its budget in whole queries (with comparisons,
        one answer each, any budget is spent).

        Raises:
            ConfigError: the budget is not a multiple of the query length.
        """
        if method.feedback == "labels" and self.budget % self.synthesis.length:
            raise ConfigError(
                f"LoopConfig.budget ({self.budget}) must be a multiple of the query length "
                f"({self.synthesis.length}): queries are labelled whole."
            )

    def evaluates(self, before: int, after: int) -> bool:
        """Whether the labels' going from `before` to `after` calls for an evaluation."""
        if after >= self.budget:
            return True
        if self.eval_at:
            return any(before < n <= after for n in self.eval_at)
        return after // self.eval_every > before // self.eval_every
