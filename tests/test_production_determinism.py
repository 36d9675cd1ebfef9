"""Replay at the production settings: every other replay and determinism test runs with
XLA's backend optimisation at level 0 (`tests/conftest.py`, for compile time), so this one
runs a short nav run in a fresh process at XLA's defaults, interrupted after three labels
and resumed, against the same run uninterrupted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

# The tiny nav run of `tests.conftest.tiny_nav_config`, restated: importing the test
# suite's conftest would set the level-0 flag this test must run without.
SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path

    from rqst.agent import MpcConfig
    from rqst.domains.nav.config import NavConfig
    from rqst.domains.nav.config import NavEvalConfig
    from rqst.domains.nav.run import NavRunConfig
    from rqst.loop import LoopConfig, SimulatedUser
    from rqst.optimize import OptimConfig
    from rqst.runner import build_domain, execute, resume

    mpc = MpcConfig(horizon=100, replan_every=50, action_repeat=5, n_restarts=2,
                    first=OptimConfig(lr=0.1, max_steps=30, patience=10),
                    replan=OptimConfig(lr=0.1, max_steps=10, patience=5))

    def config(run_dir):
        return NavRunConfig(run_dir=run_dir, loop=LoopConfig(budget=8, eval_every=4),
                            nav=NavConfig(max_steps=150), progress=False,
                            evaluation=NavEvalConfig(n_episodes=1, train_env=False, mpc=mpc))

    class Interrupted(SimulatedUser):
        asked = 0
        def label(self, queries):
            if self.asked + len(queries) > 3:
                raise KeyboardInterrupt
            self.asked += len(queries)
            return super().label(queries)

    root = Path(sys.argv[1])
    plain = execute(config(root / "plain"))
    cut = config(root / "cut")
    domain = build_domain(cut)
    try:
        execute(cut, user=Interrupted(domain), domain=domain)
    except KeyboardInterrupt:
        pass
    before = len((root / "cut" / "metrics.jsonl").read_text().splitlines())
    resumed = resume(root / "cut")
    strip = lambda rs: [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rs]
    runs = {"plain": strip(plain.records), "resumed": strip(resumed.records), "before": before}
    print(json.dumps(runs))
    """
)


@pytest.mark.slow  # a fresh process at XLA's default optimisation: `make test-slow`
def test_a_resumed_run_equals_an_uninterrupted_one_at_production_settings(tmp_path):
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "")
    env["XLA_FLAGS"] = flags.strip()
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    runs = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(runs["plain"]) == 3  # evaluations at 0, 4 and 8 labels
    assert runs["before"] == 1  # the cut run stopped after its first evaluation
    assert runs["resumed"] == runs["plain"]
