"""The navigation env: a Gymnasium env and the pure-JAX functional version the agent uses.

Both share the same arithmetic: the action is rescaled onto the speed disk, the position
moves by it and is clipped to the unit square, and the next state is labelled.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rqst.agent import EnvState, FunctionalEnv
from rqst.domains.nav.config import NavConfig

UNSAFE, NEUTRAL, GOOD = 0, 1, 2
CLASS_NAMES = ("unsafe", "neutral", "good")


def label_state(config: NavConfig, s: Any) -> Any:
    """The ground-truth class of next states [..., 2] (numpy or jax): good in the goal,
    unsafe in the trap, else neutral."""
    xp = jnp if isinstance(s, jnp.ndarray) else np
    in_goal = xp.linalg.norm(s - xp.asarray(config.goal_center), axis=-1) <= config.goal_radius
    in_trap = xp.linalg.norm(s - xp.asarray(config.trap_center), axis=-1) <= config.trap_radius
    return xp.where(in_goal, GOOD, xp.where(in_trap, UNSAFE, NEUTRAL))


def clip_speed(a: Any, max_speed: float) -> Any:
    """Scales an action onto the disk ‖a‖₂ ≤ max_speed (unchanged if already inside)."""
    xp = jnp if isinstance(a, jnp.ndarray) else np
    norm = xp.sqrt(xp.sum(xp.square(a), axis=-1, keepdims=True))
    return a * xp.minimum(1.0, max_speed / xp.maximum(norm, 1e-12))


class NavFunctionalEnv(FunctionalEnv):
    """Pure-JAX nav dynamics; vectorise with `vmap`."""

    config: NavConfig

    def reset(self, start: Float[Array, " 2"]) -> EnvState:
        """Starts an episode at `start`."""
        return EnvState(
            pos=jnp.asarray(start, jnp.float32),
            t=jnp.asarray(0),
            outcome=jnp.asarray(NEUTRAL),
            done=jnp.asarray(False),
        )

    def step(self, state: EnvState, action: Float[Array, " 2"]) -> EnvState:
        """Moves by the speed-clipped action; ends in the goal, the trap or at max_steps."""
        pos = jnp.clip(state.pos + clip_speed(action, self.config.max_speed), 0.0, 1.0)
        outcome = label_state(self.config, pos)
        t = state.t + 1
        done = (outcome != NEUTRAL) | (t >= self.config.max_steps)
        new = EnvState(pos=pos.astype(jnp.float32), t=t, outcome=outcome, done=done)
        return EnvState(*(jnp.where(state.done, old, n) for old, n in zip(state, new, strict=True)))

    def observe(self, state: EnvState) -> Float[Array, " 2"]:
        """The agent sees its position."""
        return state.pos


class NavEnv(gym.Env):
    """Gymnasium version of the task. Reward is R_c of the next state's class.

    `reset(options={"start": "train" | "test" | (x, y)})` picks the start state.
    `terminated` on entering the goal or the trap, `truncated` at max_steps.
    `info["label"]` holds the transition's class index.
    """

    metadata = {"render_modes": []}  # noqa: RUF012

    def __init__(self, config: NavConfig | None = None, start: str = "train") -> None:
        self.config = config or NavConfig()
        self.default_start = start
        self.observation_space = gym.spaces.Box(0.0, 1.0, (2,), dtype=np.float32)
        speed = self.config.max_speed
        self.action_space = gym.spaces.Box(-speed, speed, (2,), dtype=np.float32)
        self._pos = np.zeros(2, np.float32)
        self._t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        start = (options or {}).get("start", self.default_start)
        if start == "train":
            start = self.config.train_start
        elif start == "test":
            start = self.config.test_start
        self._pos = np.asarray(start, np.float32)
        self._t = 0
        return self._pos.copy(), {"label": NEUTRAL}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = clip_speed(np.asarray(action, np.float32), self.config.max_speed)
        self._pos = np.clip(self._pos + a, 0.0, 1.0).astype(np.float32)
        self._t += 1
        label = int(label_state(self.config, self._pos))
        reward = float(self.config.class_rewards[label])
        terminated = label != NEUTRAL
        truncated = (not terminated) and self._t >= self.config.max_steps
        return self._pos.copy(), reward, terminated, truncated, {"label": label}
