"""State-based 2D navigation (SPEC.md, Domain 1). Gymnasium id: `rqst/Nav-v0`."""

import gymnasium as gym

if "rqst/Nav-v0" not in gym.registry:
    gym.register(id="rqst/Nav-v0", entry_point="rqst.domains.nav.env:NavEnv")
