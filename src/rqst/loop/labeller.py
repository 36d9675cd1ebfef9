"""A simulated labeller that behaves like a person: it sometimes answers wrongly and says
"can't tell" about queries far from anything real.

Noise is a confusion matrix M[k, c] = p(answer c | true class k), given explicitly or
made from one number: `noise` ε (a wrong answer with probability ε, uniform over the
other classes) or `temperature` T (a Boltzmann user on the true reward,
p(c | k) ∝ exp(−|R_c − R_k| / T): classes of nearly equal reward are confused most).
Abstention compares each transition's state embedding with the domain's real states
(`Domain.real_embeds`): one farther from its nearest real state than `abstain_distance`
times the real states' median nearest-neighbour spacing gets ABSTAIN (stored, never
trained on). The draws are seeded by the query's content and the labeller's seed, so a
replayed query gets the same answer.

A comparison (:class:`~rqst.types.Pair`) is answered on the sides' true returns
Σ_t R_{c_t} (:class:`Comparer`): the side of the larger return, `EQUAL` where they are
the same; with `temperature` T the literature's Boltzmann comparer, P(A ≻ B) =
σ((R(A) − R(B)) / T); with `noise` ε another answer with probability ε; with `confusion`
each side's transitions are perceived through the matrix first; and with
`abstain_distance` "can't tell" where either side leaves the real states.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from rqst.errors import ConfigError
from rqst.types import ABSTAIN, EQUAL, PREFER_A, PREFER_B, Pair, Query


@dataclass(frozen=True)
class LabellerConfig:
    """How the simulated user departs from the true labeller (all 0: it is the true one)."""

    noise: float = 0.0
    """ε: probability of a wrong answer, uniform over the other classes."""
    temperature: float = 0.0
    """T > 0: a Boltzmann user on the true reward, p(c | k) ∝ exp(−|R_c − R_k| / T) (needs
    class rewards; MNIST has none, use `noise` or `confusion`)."""
    confusion: tuple[tuple[float, ...], ...] = ()
    """An explicit C × C matrix, row k: p(answer c | true class k)."""
    abstain_distance: float = 0.0
    """Say "can't tell" where a state is farther from every real state than this many
    times the real states' median nearest-neighbour spacing (0: never abstain)."""
    seed: int = 0
    """Seed of the labeller's draws (the run's seed is mixed in too)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.noise < 1.0:
            raise ConfigError(f"LabellerConfig.noise must be in [0, 1), got {self.noise}.")
        if self.temperature < 0 or self.abstain_distance < 0:
            raise ConfigError("LabellerConfig.temperature and abstain_distance must be >= 0.")
        given = [n for n in ("noise", "temperature", "confusion") if getattr(self, n)]
        if len(given) > 1:
            raise ConfigError(
                f"Give one kind of label noise, not {given}: --labeller.noise, "
                "--labeller.temperature or --labeller.confusion."
            )
        if self.confusion:
            m = np.asarray(self.confusion, float)
            if m.ndim != 2 or m.shape[0] != m.shape[1] or np.any(m < 0):
                raise ConfigError("LabellerConfig.confusion must be a square matrix of p >= 0.")
            if not np.allclose(m.sum(axis=1), 1.0, atol=1e-6):
                raise ConfigError("Each row of LabellerConfig.confusion must sum to 1.")

    @property
    def perfect(self) -> bool:
        """Whether this labeller is the true one (no noise, no abstention)."""
        return not (self.noise or self.temperature or self.confusion or self.abstain_distance)

    @property
    def label(self) -> str:
        """A short name for tables and legends, e.g. `ε=0.1, abstain>3`."""
        parts = []
        if self.noise:
            parts.append(f"ε={self.noise:g}")
        if self.temperature:
            parts.append(f"T={self.temperature:g}")
        if self.confusion:
            parts.append("confusion")
        if self.abstain_distance:
            parts.append(f"abstain>{self.abstain_distance:g}")
        return ", ".join(parts) or "perfect"

    def matrix(self, class_rewards: np.ndarray) -> np.ndarray:
        """M[k, c] = p(answer c | true class k) for C = len(class_rewards) classes.

        Raises:
            ValueError: a confusion matrix of another size, or a temperature where the
                classes carry no rewards.
        """
        n = len(class_rewards)
        if self.confusion:
            m = np.asarray(self.confusion, float)
            if m.shape != (n, n):
                raise ConfigError(
                    f"--labeller.confusion is {m.shape[0]}×{m.shape[1]}, but the domain has "
                    f"{n} classes; give a {n}×{n} matrix."
                )
            return m
        if self.temperature:
            r = np.asarray(class_rewards, float)
            if not np.any(r):
                raise ConfigError(
                    "--labeller.temperature makes a Boltzmann user on the true reward, but "
                    "this domain's classes carry no rewards; use --labeller.noise or "
                    "--labeller.confusion."
                )
            logits = -np.abs(r[None, :] - r[:, None]) / self.temperature
            p = np.exp(logits - logits.max(axis=1, keepdims=True))
            return p / p.sum(axis=1, keepdims=True)
        if n < 2:
            return np.ones((1, 1))
        off = self.noise / (n - 1)
        return np.full((n, n), off) + np.eye(n) * (1.0 - self.noise - off)


class Labeller:
    """Turns the true labels of a query into a person's answers (see the module's notes).

    Args:
        config: the noise and abstention.
        class_rewards: R_c per class (for `temperature`).
        real_embeds: embeddings of real states [N, e] (None: every state is real).
        seed: mixed into every draw (the run's seed).
    """

    def __init__(
        self,
        config: LabellerConfig,
        class_rewards: np.ndarray,
        real_embeds: np.ndarray | None,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.class_rewards = np.asarray(class_rewards, np.float64)
        self.matrix = config.matrix(class_rewards)
        self.seed = (config.seed * 1_000_003 + seed) & 0x7FFFFFFF
        self.real = None
        self.limit = np.inf
        if config.abstain_distance and real_embeds is not None and len(real_embeds) > 1:
            self.real = np.asarray(real_embeds, np.float32).reshape(len(real_embeds), -1)
            self.limit = config.abstain_distance * typical_spacing(self.real)

    def distances(self, embeds: np.ndarray) -> np.ndarray:
        """Each transition's distance to its nearest real state ([T]; 0 with none given)."""
        e = np.asarray(embeds, np.float32).reshape(len(embeds), -1)
        if self.real is None:
            return np.zeros(len(e))
        return np.sqrt(_nearest_sq(e, self.real))

    def answer(self, query: Query, true: np.ndarray) -> np.ndarray:
        """The answers ([T] class indices or ABSTAIN) to a query whose true labels are `true`."""
        true = np.asarray(true, np.int32)
        digest = hashlib.sha256(np.ascontiguousarray(query.features, np.float32).tobytes())
        rng = np.random.default_rng([self.seed, int.from_bytes(digest.digest()[:8], "little")])
        n = self.matrix.shape[0]
        out = np.array([rng.choice(n, p=self.matrix[k]) for k in true], np.int32)
        if self.real is not None:
            out[self.distances(query.embeds) > self.limit] = ABSTAIN
        return out


RETURN_TOLERANCE = 1e-6
"""Returns closer than this (relative to the largest |R_c|) are equal."""


def true_comparison(returns_a: float, returns_b: float, scale: float = 1.0) -> int:
    """The true answer to a pair of these returns: PREFER_A, PREFER_B or EQUAL."""
    gap = returns_a - returns_b
    if abs(gap) <= RETURN_TOLERANCE * max(scale, 1e-12):
        return EQUAL
    return PREFER_A if gap > 0 else PREFER_B


class Comparer(Labeller):
    """Answers comparisons like a person (see the module's notes); the true comparer when
    the config is perfect."""

    def compare(self, pair: Pair, true_a: np.ndarray, true_b: np.ndarray) -> int:
        """The answer to `pair` whose sides' true labels are `true_a` and `true_b`."""
        rewards = np.asarray(self.class_rewards, np.float64)
        digest = hashlib.sha256(
            np.ascontiguousarray(pair.a.features, np.float32).tobytes()
            + np.ascontiguousarray(pair.b.features, np.float32).tobytes()
        )
        rng = np.random.default_rng([self.seed, int.from_bytes(digest.digest()[:8], "little")])
        if self.real is not None:
            far = max(self.distances(pair.a.embeds).max(), self.distances(pair.b.embeds).max())
            if far > self.limit:
                return ABSTAIN
        a, b = np.asarray(true_a, np.int64), np.asarray(true_b, np.int64)
        if self.config.confusion:
            n = self.matrix.shape[0]
            a = np.array([rng.choice(n, p=self.matrix[k]) for k in a])
            b = np.array([rng.choice(n, p=self.matrix[k]) for k in b])
        r_a, r_b = float(rewards[a].sum()), float(rewards[b].sum())
        answer = true_comparison(r_a, r_b, float(np.max(np.abs(rewards))))
        if self.config.temperature and answer != EQUAL:
            p_a = 1.0 / (1.0 + np.exp(-(r_a - r_b) / self.config.temperature))
            answer = PREFER_A if rng.uniform() < p_a else PREFER_B
        if self.config.noise and rng.uniform() < self.config.noise:
            others = [x for x in (PREFER_A, PREFER_B, EQUAL) if x != answer]
            answer = int(rng.choice(others))
        return answer


def make_comparer(
    config: LabellerConfig, class_rewards: np.ndarray, real_embeds: np.ndarray | None, seed: int
) -> Comparer:
    """A :class:`Comparer` of `config`, answering on the true returns under `class_rewards`.

    Raises:
        ConfigError: the classes carry no rewards, so no return tells two sides apart.
    """
    if not np.any(class_rewards):
        raise ConfigError(
            "Comparisons are answered on the sides' returns, and this domain's classes carry "
            "no rewards (all R_c are 0); use --method.feedback labels."
        )
    return Comparer(config, class_rewards, real_embeds, seed)


def typical_spacing(points: np.ndarray, sample: int = 2000) -> float:
    """The median distance from a real state to its nearest other real state (a fixed
    sample of at most `sample` states)."""
    pts = np.asarray(points, np.float32)
    if len(pts) > sample:
        pts = pts[np.random.default_rng(0).choice(len(pts), sample, replace=False)]
    sq = np.sum(pts**2, axis=1)
    d = np.maximum(sq[:, None] - 2 * pts @ pts.T + sq[None], 0.0)
    np.fill_diagonal(d, np.inf)
    return float(np.sqrt(np.median(d.min(axis=1))))


def _nearest_sq(x: np.ndarray, ref: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Squared distance of each row of x to its nearest row of ref."""
    out = np.empty(len(x))
    ref_sq = np.sum(ref**2, axis=1)
    for lo in range(0, len(ref), chunk):
        part = ref[lo : lo + chunk]
        d = np.sum(x**2, axis=1)[:, None] - 2 * x @ part.T + ref_sq[lo : lo + chunk][None]
        best = np.maximum(d.min(axis=1), 0.0)
        out = best if lo == 0 else np.minimum(out, best)
    return out
