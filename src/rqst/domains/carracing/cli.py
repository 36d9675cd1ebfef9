"""`rqst carracing ...`: collect labelled episodes, and watch or score the scripted drivers.

rqst carracing collect [--preset smoke|fast|paper] [--out DIR] [--collect.n-episodes N ...]
rqst carracing fit-vae [--preset smoke|fast|paper] [--out DIR] [--prepare.vae.n-steps N ...]
rqst carracing fit-rnn [--preset smoke|fast|paper] [--out DIR] [--prepare.rnn.n-steps N ...]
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
from rqst.domains.carracing.prepare import PRESETS, PrepareConfig

PresetName = Literal["smoke", "fast", "paper"]

USAGE = """usage: rqst carracing STEP [options]   (`rqst carracing STEP --help` lists them)

steps:
  collect   drive the scripted policies on fresh tracks in parallel processes and store
            each labelled episode (64×64 frames, actions, true labels); resumable
  fit-vae   fit the convolutional VAE on the collected frames (collecting them first
            if needed); held-out reconstruction figures; resumable
  fit-rnn   fit the MDN-RNN on the VAE latents of the episodes and their actions
            (fitting the VAE first if needed); held-out NLL; resumable
  drive     score a scripted driver on the fixed evaluation tracks by the true reward,
            and write a GIF of its first episode
"""


@dataclass(frozen=True)
class CollectArgs:
    """Collect labelled episodes under OUT (cached by their config: a finished collection
    is reused, a killed one is finished, never repeated)."""

    out: Path = Path("carracing")
    """The preparation directory; episodes go to OUT/collect-<hash>/."""
    collect: CollectConfig = field(default_factory=lambda: PRESETS["fast"].collect)
    """Which episodes (the preset's, unless set here)."""
    workers: int = 0
    """Processes, one env each (0: one per core)."""
    progress: bool = True
    """Show the progress bar."""


@dataclass(frozen=True)
class PrepareArgs:
    """One step of preparing the world model under OUT (each step is cached by its config
    and its inputs, and resumes after a kill)."""

    out: Path = Path("carracing")
    """The preparation directory."""
    prepare: PrepareConfig = field(default_factory=lambda: PRESETS["fast"])
    """Data, models and their training (the preset's, unless set here)."""
    progress: bool = True
    """Show progress bars."""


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
        default=CollectArgs(collect=PRESETS[preset].collect),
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


def _prepare_args(step: str, args: list[str]) -> PrepareArgs:
    preset, rest = _preset(args)
    return tyro.cli(
        PrepareArgs,
        args=rest,
        default=PrepareArgs(prepare=PRESETS[preset]),
        prog=f"rqst carracing {step}",
        description=(PrepareArgs.__doc__ or "")
        + f" --preset {'|'.join(PRESETS)} picks the defaults (now: {preset}).",
    )


def cmd_fit_vae(args: list[str]) -> int:
    from rqst.domains.carracing.prepare import fit_vae_step

    opts = _prepare_args("fit-vae", args)
    result = fit_vae_step(opts.prepare, opts.out, progress=opts.progress)
    m = result.metrics
    held = m["held_out"]
    print(f"vae: {result.directory}" + (" (cached)" if result.reused else ""))
    print(
        f"held-out frames ({m['held_out_frames']}): −ELBO {held['loss']:.1f} nats "
        f"(reconstruction {held['recon']:.1f}, KL {held['kl']:.1f}), "
        f"mean absolute pixel error {held['pixel_mae']:.3f}"
    )
    sec = m["seconds"]
    print(
        f"time: loading frames {sec['load_frames']:.0f} s, fit {sec['fit']:.0f} s "
        f"({m['train_frames']} training frames), evaluation {sec['evaluate']:.0f} s"
    )
    return 0


def cmd_fit_rnn(args: list[str]) -> int:
    from rqst.domains.carracing.prepare import fit_rnn_step

    opts = _prepare_args("fit-rnn", args)
    result = fit_rnn_step(opts.prepare, opts.out, progress=opts.progress)
    m, held = result.metrics, result.metrics["held_out"]
    print(f"mdn-rnn: {result.directory}" + (" (cached)" if result.reused else ""))
    print(
        f"held-out episodes ({m['held_out_episodes']}), next latent: NLL {held['nll']:.3f} "
        f"nats/dim (copy-last Gaussian {held['nll_copy']:.3f}); squared error of the "
        f"mixture mean {held['mse_mean']:.4f}, of τ → 0 {held['mse_mode']:.4f}, of copying "
        f"the last latent {held['mse_copy']:.4f}"
    )
    sec = m["seconds"]
    print(
        f"time: encoding frames {sec['encode']:.0f} s, fit {sec['fit']:.0f} s, "
        f"evaluation {sec['evaluate']:.0f} s"
    )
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


STEPS = {
    "collect": cmd_collect,
    "fit-vae": cmd_fit_vae,
    "fit-rnn": cmd_fit_rnn,
    "drive": cmd_drive,
}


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
