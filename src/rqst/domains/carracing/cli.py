"""`rqst carracing ...`: collect labelled episodes, and watch or score the scripted drivers.

rqst carracing collect [--preset smoke|fast|paper] [--out DIR] [--collect.n-episodes N ...]
rqst carracing drive --policy competent|cautious|random|noisy [--episodes N] [--gif PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from rqst.domains.carracing.collect import EVAL_TRACK_SEEDS, CollectConfig
from rqst.domains.carracing.drivers import PolicyName
from rqst.domains.carracing.env import EnvConfig

PresetName = Literal["smoke", "fast", "paper"]

PRESETS: dict[str, CollectConfig] = {
    "smoke": CollectConfig(n_episodes=4, steps=50),
    "fast": CollectConfig(n_episodes=48, steps=500),
    "paper": CollectConfig(n_episodes=160, steps=1000),
}
"""The collection of each preset (episodes × steps; policies take turns)."""

USAGE = """usage: rqst carracing STEP [options]   (`rqst carracing STEP --help` lists them)

steps:
  collect   drive the scripted policies on fresh tracks in parallel processes and store
            each labelled episode (64×64 frames, actions, true labels); resumable
  drive     score a scripted driver on the fixed evaluation tracks by the true reward,
            and write a GIF of its first episode
"""


@dataclass(frozen=True)
class CollectArgs:
    """Collect labelled episodes under OUT (cached by their config: a finished collection
    is reused, a killed one is finished, never repeated)."""

    out: Path = Path("carracing")
    """The preparation directory; episodes go to OUT/collect-<hash>/."""
    collect: CollectConfig = field(default_factory=lambda: PRESETS["fast"])
    """Which episodes (the preset's, unless set here)."""
    workers: int = 0
    """Processes, one env each (0: one per core)."""
    progress: bool = True
    """Show the progress bar."""


@dataclass(frozen=True)
class DriveArgs:
    """Score a scripted driver on the evaluation tracks by the true reward Σ R(label)."""

    policy: PolicyName = "competent"
    """Which driver."""
    episodes: int = 5
    """Evaluation tracks to drive (at most the number of evaluation tracks)."""
    steps: int = 1000
    """Steps per episode."""
    gif: Path | None = Path("drive.gif")
    """Where the first episode's GIF goes (none with --gif None)."""
    seed: int = 0
    """The driver's noise (random and noisy drivers)."""
    workers: int = 0
    """Processes (0: one per core)."""


def _preset(args: list[str]) -> tuple[str, list[str]]:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="fast")
    ns, rest = parser.parse_known_args(args)
    return ns.preset, rest


def cmd_collect(args: list[str]) -> int:
    from rqst.domains.carracing.collect import collect

    preset, rest = _preset(args)
    opts = tyro.cli(
        CollectArgs,
        args=rest,
        default=CollectArgs(collect=PRESETS[preset]),
        prog="rqst carracing collect",
        description=(CollectArgs.__doc__ or "")
        + f" --preset {'|'.join(PRESETS)} picks the defaults (now: {preset}).",
    )
    result = collect(opts.collect, opts.out, workers=opts.workers, progress=opts.progress)
    summary = result.summary()
    print(
        f"episodes: {result.directory} ({summary['n_episodes']} episodes, "
        f"{summary['n_frames']} frames; {result.newly_collected} collected now)"
    )
    print("labels: " + json.dumps(summary["labels"]))
    for policy, counts in summary["labels_per_policy"].items():
        print(f"  {policy:<10} " + json.dumps(counts))
    if result.newly_collected:
        rate = result.newly_collected * opts.collect.steps / max(result.seconds, 1e-9)
        print(f"time: {result.seconds:.0f} s driving and rendering ({rate:.0f} frames/s)")
    return 0


def cmd_drive(args: list[str]) -> int:
    from rqst.domains.carracing.collect import score_driver
    from rqst.domains.carracing.plots import write_gif

    opts = tyro.cli(DriveArgs, args=args, prog="rqst carracing drive")
    if not 1 <= opts.episodes <= len(EVAL_TRACK_SEEDS):
        raise ValueError(
            f"--episodes must lie in [1, {len(EVAL_TRACK_SEEDS)}] (the evaluation tracks), "
            f"got {opts.episodes}."
        )
    score = score_driver(
        opts.policy,
        EVAL_TRACK_SEEDS[: opts.episodes],
        EnvConfig(max_steps=opts.steps),
        seed=opts.seed,
        workers=opts.workers,
    )
    rewards = np.asarray(score.rewards)
    stderr = rewards.std(ddof=1) / np.sqrt(len(rewards)) if len(rewards) > 1 else 0.0
    print(
        f"{opts.policy}: true reward {rewards.mean():.1f} ± {stderr:.1f} "
        f"over {len(rewards)} evaluation tracks ({opts.steps} steps each)"
    )
    print("per track: " + ", ".join(f"{r:.0f}" for r in rewards))
    print("labels: " + json.dumps(score.label_counts))
    if opts.gif is not None:
        print(f"gif: {write_gif(score.first.frames, opts.gif)}")
    return 0


STEPS = {"collect": cmd_collect, "drive": cmd_drive}


def main(args: list[str]) -> int:
    """`rqst carracing STEP ...`."""
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if args else 2
    step = STEPS.get(args[0])
    if step is None:
        print(
            f"rqst carracing: unknown step {args[0]!r}; choose one of {sorted(STEPS)}.\n\n" + USAGE,
            file=sys.stderr,
        )
        return 2
    return step(args[1:])
