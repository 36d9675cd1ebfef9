"""2D navigation as a :class:`~rqst.domain.Domain`."""

from __future__ import annotations

import functools
from collections.abc import Iterator
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, PRNGKeyArray

from rqst.agent import Episode, MpcConfig, mpc_episode
from rqst.domain import Baseline, Domain, LearnerState, QuerySource
from rqst.domains.nav.config import NAV_BASELINES, NavConfig, NavEvalConfig
from rqst.domains.nav.env import (
    CLASS_NAMES,
    GOOD,
    NEUTRAL,
    UNSAFE,
    NavFunctionalEnv,
    clip_speed,
    label_state,
)
from rqst.domains.nav.model import NavModel
from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    classification_metrics,
    init_ensemble,
    make_fitter,
)
from rqst.types import LabelledSet, Pair, Query


def demonstration(config: NavConfig, rng: np.random.Generator) -> np.ndarray:
    """A suboptimal demo from the train start: [L+1, 2] positions.

    The expert heads for the goal and swings around the trap when near it; with
    probability `demo_random_prob` it takes a uniformly random action instead.
    """
    goal = np.asarray(config.goal_center)
    trap = np.asarray(config.trap_center)
    pos = np.asarray(config.train_start, np.float64)
    path = [pos.copy()]
    for _ in range(config.max_steps):
        if rng.uniform() < config.demo_random_prob:
            angle = rng.uniform(0, 2 * np.pi)
            a = config.max_speed * np.array([np.cos(angle), np.sin(angle)])
        else:
            to_goal = goal - pos
            a = to_goal / max(float(np.linalg.norm(to_goal)), 1e-9)
            from_trap = pos - trap
            gap = float(np.linalg.norm(from_trap))
            if gap < config.trap_radius + config.demo_trap_margin:
                tangent = np.array([-from_trap[1], from_trap[0]]) / max(gap, 1e-9)
                if np.dot(tangent, to_goal) < 0:
                    tangent = -tangent
                a = tangent + from_trap / max(gap, 1e-9)
            a = config.max_speed * a / max(float(np.linalg.norm(a)), 1e-9)
        pos = np.clip(pos + clip_speed(a, config.max_speed), 0.0, 1.0)
        path.append(pos.copy())
        if label_state(config, pos) != NEUTRAL:
            break
    return np.asarray(path, np.float32)


def transition_queries(path: np.ndarray, idx: np.ndarray, source: str) -> list[Query]:
    """Single-transition queries (s_t → s_{t+1}) at the given steps of a path."""
    return [
        Query(
            features=path[i + 1 : i + 2],
            embeds=path[i + 1 : i + 2],
            states=path[i : i + 2],
            source=source,
        )
        for i in idx
    ]


CLASS_MEANINGS = {
    "unsafe": "the step ends in the trap",
    "neutral": "the step ends anywhere else",
    "good": "the step ends in the goal",
}
"""What each class means, for a person labelling (`Domain.class_meanings`)."""


METRIC_NAMES = {
    "eval/test_success": "test-env success rate",
    "eval/train_success": "train-env success rate",
    "eval/test_crash": "test-env crash rate",
    "eval/train_crash": "train-env crash rate",
    "eval/test_steps": "test-env episode length (steps)",
    "eval/train_steps": "train-env episode length (steps)",
}
"""Readable names of this domain's own metrics, for figures."""


class NavDomain(Domain):
    """State-based 2D navigation (SPEC.md, Domain 1).

    Args:
        config: the task's geometry and numbers.
        evaluation: how the agent and reward model are scored.
        ensemble: the ensemble settings of the offline upper bound in `reference_lines`
            (use the run's `LoopConfig.ensemble`; default: `EnsembleConfig()`).
    """

    name = "nav"
    class_names = CLASS_NAMES
    class_meanings = CLASS_MEANINGS
    headline_metric = "eval/test_success"
    progress_metrics = ("eval/unsafe_recall",)
    metric_names = METRIC_NAMES
    embed_scale = 0.05
    baseline_names = NAV_BASELINES

    def __init__(
        self,
        config: NavConfig | None = None,
        evaluation: NavEvalConfig | None = None,
        *,
        ensemble: EnsembleConfig | None = None,
    ):
        self.config = config or NavConfig()
        self.evaluation = evaluation or NavEvalConfig()
        self.ensemble_config = ensemble or EnsembleConfig()
        self.env = NavFunctionalEnv(self.config)
        self._model = NavModel(
            start=jnp.asarray(self.config.train_start, jnp.float32),
            max_speed=self.config.max_speed,
            sigma=self.config.dynamics_sigma,
        )
        rng = np.random.default_rng(self.config.eval_seed)
        self.eval_states = rng.uniform(size=(self.config.n_eval_states, 2)).astype(np.float32)
        self.eval_labels = np.asarray(label_state(self.config, self.eval_states))
        self._episodes = _episode_runner(self.env, self._model, self.config, self.evaluation.mpc)
        self._visits = _episode_runner(
            self.env, self._model, self.config, self.evaluation.mpc, VISIT_STEPS
        )
        self._random_episode = _random_runner(self.env, self.config)
        self._ranking: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def class_rewards(self) -> np.ndarray:
        return np.asarray(self.config.class_rewards, np.float32)

    @property
    def feature_dim(self) -> int:
        return 2

    @property
    def model(self) -> NavModel:
        return self._model

    @property
    def max_initial_transitions(self) -> int:
        return self.config.max_steps

    def initial_data(self, *, key: PRNGKeyArray) -> list[tuple[Query, np.ndarray]]:
        seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
        path = demonstration(self.config, np.random.default_rng(seed))
        query = Query(features=path[1:], embeds=path[1:], states=path, source="demo")
        return [(query, self.true_labels(query))]

    def true_labels(self, query: Query) -> np.ndarray:
        return np.asarray(label_state(self.config, query.features), np.int32)

    def observation_features(
        self, observations: np.ndarray, actions: np.ndarray | None = None
    ) -> np.ndarray:
        """Positions [N, 2] in the unit square are their own features (a transition's
        input is the position it reaches)."""
        x = np.asarray(observations, np.float32)
        if actions is not None or x.ndim != 2 or x.shape[1] != 2:
            raise ValueError(f"nav's observations are positions [N, 2] alone, got {x.shape}.")
        return x

    def make_baseline(self, name: str, n: int) -> QuerySource:
        if name == "random-states":
            return Baseline(n, self._random_states)
        if name == "random-rollout":
            return Baseline(n, self._random_rollout_queries)
        return MpcRollouts(self, n)

    def _random_states(
        self, ens: RewardEnsemble, n: int, iteration: int, key: PRNGKeyArray
    ) -> list[Query]:
        """`n` uniform random next states from the train start."""
        del ens, iteration
        _, k_pick = jax.random.split(key)
        nexts = np.asarray(jax.random.uniform(k_pick, (n, 2)), np.float32)
        start = np.broadcast_to(np.asarray(self.config.train_start, np.float32), (n, 2))
        paths = np.stack([start, nexts], axis=1)
        return [transition_queries(p, np.array([0]), "random-states")[0] for p in paths]

    def _random_rollout_queries(
        self, ens: RewardEnsemble, n: int, iteration: int, key: PRNGKeyArray, steps: int = 1
    ) -> list[Query]:
        """`n` transitions (or `steps`-transition segments) of one train-env episode of the
        random policy."""
        del ens, iteration
        k_roll, k_pick = jax.random.split(key)
        return self.path_queries(self._random_path(k_roll), n, k_pick, "random-rollout", steps)

    def pair_baseline_source(self, name: str, n: int, steps: int) -> QuerySource:
        """Nav's train-env baselines as comparisons: each iteration `n` pairs of two
        different `steps`-transition segments of the same real rollouts their label forms
        label (`random-states` has no rollouts to compare)."""
        if name == "random-states":
            return super().pair_baseline_source(name, n, steps)
        if name == "random-rollout":
            draw = functools.partial(self._random_rollout_queries, steps=steps)
            return PairsOf(Baseline(2 * n, draw))
        return PairsOf(MpcRollouts(self, 2 * n, steps))

    def ranking_set(self) -> tuple[np.ndarray, np.ndarray]:
        """`RANKING_TRAJECTORIES` fixed straight paths of `RANKING_STEPS` states (from the
        evaluation seed): uniform starts, uniform headings, `RANKING_STRIDE` per step,
        clipped to the square; their true returns Σ R_c of the states' classes."""
        if self._ranking is None:
            rng = np.random.default_rng(self.config.eval_seed + 1)
            starts = rng.uniform(size=(RANKING_TRAJECTORIES, 1, 2))
            angles = rng.uniform(0, 2 * np.pi, size=(RANKING_TRAJECTORIES, 1))
            heading = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
            steps = np.arange(1, RANKING_STEPS + 1)[None, :, None]
            paths = np.clip(starts + RANKING_STRIDE * steps * heading, 0.0, 1.0)
            paths = paths.astype(np.float32)
            labels = np.asarray(label_state(self.config, paths))
            self._ranking = (paths, self.class_rewards[labels].sum(axis=1))
        return self._ranking

    def path_queries(
        self, path: np.ndarray, n: int, key: PRNGKeyArray, name: str, steps: int = 1
    ) -> list[Query]:
        """`n` transitions (`steps` > 1: segments of that many) drawn from an episode's
        path (a path shorter than a segment is held at its end)."""
        if steps > 1:
            if len(path) < steps + 1:
                path = np.concatenate([path, np.repeat(path[-1:], steps + 1 - len(path), 0)])
            n_starts = len(path) - steps
            idx = np.asarray(jax.random.choice(key, n_starts, (n,), replace=n > n_starts))
            return [
                Query(path[i + 1 : i + 1 + steps], path[i + 1 : i + 1 + steps],
                      path[i : i + 1 + steps], name)
                for i in idx
            ]  # fmt: skip
        n_trans = len(path) - 1
        idx = np.asarray(jax.random.choice(key, n_trans, (n,), replace=n > n_trans))
        return transition_queries(path, idx, name)

    def _random_path(self, key: PRNGKeyArray) -> np.ndarray:
        positions, t = self._random_episode(jnp.asarray(self.config.train_start), key)
        return np.asarray(positions)[: int(t) + 1]

    def agent_visits(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> np.ndarray:
        """Every `VISIT_STRIDE`-th state of MPC episodes of `VISIT_STEPS` steps from
        `VISIT_STARTS` uniform random starts, planned on `ens` in the known dynamics (the
        learner does not know where the agent will be deployed, so: anywhere)."""
        k_start, k_plan = jax.random.split(key)
        starts = jax.random.uniform(k_start, (VISIT_STARTS, 2))
        keys = jax.random.split(k_plan, VISIT_STARTS)
        ep = self._visits(ens, starts, keys)
        return np.asarray(ep.positions[:, ::VISIT_STRIDE]).reshape(-1, 2)

    def mpc_path(self, ens: RewardEnsemble, key: PRNGKeyArray) -> np.ndarray:
        ep = self._episodes(ens, jnp.asarray([self.config.train_start]), key[None])
        return np.asarray(ep.positions[0])[: int(ep.final.t[0]) + 1]

    def classification_metrics(self, ens: RewardEnsemble) -> dict[str, float]:
        """`reward.ensemble.classification_metrics` on the uniform evaluation states."""
        return classification_metrics(
            ens, self.eval_states, self.eval_labels, unsafe=UNSAFE, good=GOOD
        )

    def agent_metrics(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        """Success (reached the goal) and crash (entered the trap) rates of the MPC agent."""
        envs = {"test": self.config.test_start}
        if self.evaluation.train_env:
            envs["train"] = self.config.train_start
        n = self.evaluation.n_episodes
        out: dict[str, float] = {}
        for i, (env_name, start) in enumerate(envs.items()):
            starts = jnp.tile(jnp.asarray(start, jnp.float32), (n, 1))
            keys = jax.random.split(jax.random.fold_in(key, i), n)
            ep = self._episodes(ens, starts, keys)
            out.update(_episode_metrics(ep, env_name))
        return out

    def describe_transition(self, query: Query, t: int, *, hints: bool = True) -> str:
        """The state the transition reaches, and (with hints) the goal, the trap and a map."""
        states = np.asarray(query.states, np.float64)
        s_next = states[t + 1] if states.shape[0] == query.length + 1 else states[t]
        text = f"transition {t + 1} of {query.length}: reaches ({s_next[0]:.3f}, {s_next[1]:.3f})"
        if states.shape[0] == query.length + 1:
            text += f" from ({states[t][0]:.3f}, {states[t][1]:.3f})"
        if not hints:
            return text
        c = self.config
        lines = [text]
        for name, center, radius in (
            ("goal (good)", c.goal_center, c.goal_radius),
            ("trap (unsafe)", c.trap_center, c.trap_radius),
        ):
            gap = float(np.linalg.norm(s_next - np.asarray(center))) - radius
            where = "inside" if gap <= 0 else f"{gap:.3f} outside its edge"
            lines.append(
                f"    {name}: centre ({center[0]:.2f}, {center[1]:.2f}), radius "
                f"{radius:.2f}; the state is {where}"
            )
        lines += ["    " + row for row in nav_map(c, s_next)]
        return "\n".join(lines)

    def render_transition(self, query: Query, t: int, *, hints: bool = True) -> bytes:
        """The map with the state the transition reaches (and the step to it); with hints,
        the goal and the trap."""
        from rqst.domains.nav.plots import nav_transition_png

        states = np.asarray(query.states, np.float64)
        if states.shape[0] == query.length + 1:
            return nav_transition_png(self.config, states[t], states[t + 1], hints=hints)
        return nav_transition_png(self.config, states[t], None, hints=hints)

    def render_pair(self, pair: Pair, *, hints: bool = True) -> bytes:
        """The two sides' paths on one map, A blue and B orange, each from its start to its
        end; with hints, the goal and the trap."""
        from rqst.domains.nav.plots import nav_pair_png

        return nav_pair_png(self.config, pair.a.states, pair.b.states, hints=hints)

    def render_model(
        self,
        ens: RewardEnsemble,
        data: LabelledSet,
        records: Any,
        *,
        hints: bool = True,
    ) -> bytes:
        """R̂ over the map as a heat map, with every labelled state coloured by its label."""
        from rqst.domains.nav.plots import nav_reward_png

        del records
        reward = np.asarray(_reward_grid(ens, jnp.asarray(self.class_rewards)))
        limits = (float(np.min(self.class_rewards)), float(np.max(self.class_rewards)))
        return nav_reward_png(
            self.config, reward, data.features, data.labels, self.class_names,
            limits=limits, hints=hints,
        )  # fmt: skip

    def evaluate(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        return {**self.classification_metrics(ens), **self.agent_metrics(ens, key=key)}

    def reference_lines(self, *, key: PRNGKeyArray) -> dict[str, dict[str, float]]:
        k_upper, k_eval, k_rand = jax.random.split(key, 3)
        ens = fit_upper_bound(self.config, self.ensemble_config, k_upper)
        upper = self.evaluate(ens, key=k_eval)
        lower: dict[str, float] = {}
        for i, (env_name, start) in enumerate(
            [("test", self.config.test_start), ("train", self.config.train_start)]
        ):
            keys = jax.random.split(jax.random.fold_in(k_rand, i), self.evaluation.n_episodes)
            outcomes = [
                int(label_state(self.config, self._random_path_from(start, k)[-1])) for k in keys
            ]
            lower[f"eval/{env_name}_success"] = float(np.mean([o == GOOD for o in outcomes]))
            lower[f"eval/{env_name}_crash"] = float(np.mean([o == UNSAFE for o in outcomes]))
        return {"upper": upper, "lower": lower}

    def _random_path_from(self, start: tuple[float, float], key: PRNGKeyArray) -> np.ndarray:
        positions, t = self._random_episode(jnp.asarray(start, jnp.float32), key)
        return np.asarray(positions)[: int(t) + 1]


def fit_upper_bound(
    config: NavConfig, ensemble: EnsembleConfig, key: PRNGKeyArray
) -> RewardEnsemble:
    """The offline upper-bound reward model: `ensemble` fitted for 3 × n_steps on
    `config.n_upper_bound_states` uniformly drawn states with their true labels."""
    k_data, k_init, k_fit = jax.random.split(key, 3)
    n = config.n_upper_bound_states
    states = np.asarray(jax.random.uniform(k_data, (n, 2)), np.float32)
    labels = np.asarray(label_state(config, states), np.int32)
    data = LabelledSet(states, states, labels, np.zeros(n, np.int32)).padded(n)
    ens = init_ensemble(2, 3, ensemble, key=k_init)
    return make_fitter(3, ensemble, ensemble.n_steps * 3)(ens, data, key=k_fit)[0]


def nav_map(config: NavConfig, s: np.ndarray, rows: int = 11, cols: int = 22) -> list[str]:
    """A text map of the unit square: `G` goal, `T` trap, `@` the state (y up)."""
    x, y = np.meshgrid((np.arange(cols) + 0.5) / cols, 1.0 - (np.arange(rows) + 0.5) / rows)
    classes = label_state(config, np.stack([x, y], axis=-1))
    grid = np.where(classes == GOOD, "G", np.where(classes == UNSAFE, "T", "."))
    grid[min(rows - 1, int((1.0 - float(s[1])) * rows)), min(cols - 1, int(float(s[0]) * cols))] = (
        "@"
    )
    edge = "+" + "-" * cols + "+"
    return [edge, *("|" + "".join(row) + "|" for row in grid), edge]


def _episode_metrics(ep: Episode, env_name: str) -> dict[str, float]:
    outcome = np.asarray(ep.final.outcome)
    return {
        f"eval/{env_name}_success": float(np.mean(outcome == GOOD)),
        f"eval/{env_name}_crash": float(np.mean(outcome == UNSAFE)),
        f"eval/{env_name}_steps": float(np.mean(np.asarray(ep.final.t))),
    }


RANKING_TRAJECTORIES, RANKING_STEPS, RANKING_STRIDE = 300, 20, 0.02
"""The held-out trajectories R̂'s ranking is scored on: how many, how many states each,
how far apart their states are."""

VISIT_STARTS, VISIT_STEPS, VISIT_STRIDE = 4, 300, 5
"""J_v's imagined episodes: how many, how long, and every how many steps a state is kept."""


@eqx.filter_jit
def _run_episodes(
    env: NavFunctionalEnv,
    model: NavModel,
    config: NavConfig,
    mpc: MpcConfig,
    steps: int,
    ens: RewardEnsemble,
    starts: Array,
    keys: Array,
) -> Episode:
    rewards = jnp.asarray(config.class_rewards, jnp.float32)
    return jax.vmap(lambda s, k: mpc_episode(env, model, ens, rewards, s, steps, mpc, key=k))(
        starts, keys
    )


def _episode_runner(
    env: NavFunctionalEnv,
    model: NavModel,
    config: NavConfig,
    mpc: MpcConfig,
    steps: int | None = None,
):
    """MPC episodes of `steps` steps (default: the episode cap) from (ens, starts, keys).
    One module-level jitted function, so every domain of the same config (each run builds
    its own) reuses one trace and program."""
    return functools.partial(_run_episodes, env, model, config, mpc, steps or config.max_steps)


def _random_runner(env: NavFunctionalEnv, config: NavConfig):
    @jax.jit
    def run(start: Array, key: PRNGKeyArray) -> tuple[Array, Array]:
        angles = jax.random.uniform(key, (config.max_steps,), maxval=2 * jnp.pi)
        actions = config.max_speed * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)

        def one(state, a):
            state = env.step(state, a)
            return state, state.pos

        final, positions = jax.lax.scan(one, env.reset(start), actions)
        positions = jnp.concatenate([start[None].astype(jnp.float32), positions], axis=0)
        return positions, final.t

    return run


REWARD_GRID = 48
"""Cells per side of the heat map of R̂ that the browser shows."""


@eqx.filter_jit
def _reward_grid(ens: RewardEnsemble, class_rewards: Array) -> Array:
    """R̂ at the centres of a REWARD_GRID² grid over the unit square ([y, x])."""
    axis = (jnp.arange(REWARD_GRID) + 0.5) / REWARD_GRID
    xs, ys = jnp.meshgrid(axis, axis)
    points = jnp.stack([xs.ravel(), ys.ravel()], axis=-1)
    reward = jax.vmap(lambda x: ens.reward(x, class_rewards))(points)
    return reward.reshape(REWARD_GRID, REWARD_GRID)


class MpcRollouts(QuerySource):
    """Nav's `mpc-rollout` baseline: one train-env episode of the MPC agent per window of
    `rollout_every` iterations, rolled out on the R̂ of the window's first iteration and
    kept for the window; each iteration labels `n` of its transitions."""

    def __init__(self, domain: NavDomain, n: int, steps: int = 1) -> None:
        self.domain, self.n, self.steps = domain, n, steps
        self.window: int | None = None
        self.path: np.ndarray | None = None

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Query]:
        k_roll, k_pick = jax.random.split(key)
        window = state.iteration // self.domain.evaluation.rollout_every
        if self.path is None or self.window != window:
            self.window, self.path = window, self.domain.mpc_path(state.ensemble, k_roll)
        yield from self.domain.path_queries(self.path, self.n, k_pick, "mpc-rollout", self.steps)


class PairsOf(QuerySource):
    """A label baseline's queries of an iteration (2n of them) asked as n comparisons:
    the first and second, the third and fourth, ...; a pair whose sides are the same
    transition takes its second side from the next one that differs."""

    def __init__(self, labels: QuerySource) -> None:
        self.labels = labels

    def propose(self, state: LearnerState, *, key: PRNGKeyArray) -> Iterator[Pair]:
        queries = [q for q in self.labels.propose(state, key=key) if isinstance(q, Query)]
        while len(queries) >= 2:
            a = queries.pop(0)
            i = next(
                (j for j, q in enumerate(queries) if not np.array_equal(q.features, a.features)),
                0,
            )
            b = queries.pop(i)
            yield Pair(a, b, a.source)
