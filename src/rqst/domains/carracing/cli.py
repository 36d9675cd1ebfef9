"""`rqst carracing ...`: collect labelled episodes, and watch or score the scripted drivers.

rqst carracing prepare [--preset smoke|fast|paper] [--out DIR] [--prepare.* ...]
rqst carracing show [--preset ...] [--out DIR] [--png PATH] [--gif PATH]
rqst carracing collect [--preset smoke|fast|paper] [--out DIR] [--collect.n-episodes N ...]
rqst carracing fit-vae [--preset smoke|fast|paper] [--out DIR] [--prepare.vae.n-steps N ...]
rqst carracing fit-rnn [--preset smoke|fast|paper] [--out DIR] [--prepare.rnn.n-steps N ...]
rqst carracing fit-prior [--preset smoke|fast|paper] [--out DIR] [--prepare.prior.* ...]
rqst carracing drive --policy competent|cautious|random|noisy [--episodes N] [--gif PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from rqst.backends import ExecutionOptions, WorkerOptions
from rqst.domains.carracing.collect import EVAL_TRACK_SEEDS, CollectConfig
from rqst.domains.carracing.drivers import PolicyName
from rqst.domains.carracing.env import EnvConfig
from rqst.domains.carracing.prepare import PRESETS, PrepareConfig
from rqst.errors import ConfigError

USAGE = """usage: rqst carracing STEP [options]   (`rqst carracing STEP --help` lists them)

steps:
  prepare   all of collect, fit-vae, fit-rnn, fit-user and fit-prior, with the time
            of each
  collect   drive the scripted policies on fresh tracks in parallel processes and store
            each labelled episode (64×64 frames, actions, true labels); resumable
  fit-vae   fit the convolutional VAE on the collected frames (collecting them first
            if needed); held-out reconstruction figures; resumable
  fit-rnn   fit the MDN-RNN on the VAE latents of the episodes and their actions
            (fitting the VAE first if needed); held-out NLL; resumable
  fit-user  fit the simulated user (a classifier of labelled transitions from their
            frames' latents, with context); held-out accuracy per class
  fit-prior fit the behaviour prior π(a | z, h, c) the MPC driver proposes plans from,
            on every collected episode's actions (no labels, no reward, no driver
            names); held-out log-likelihood and action error per driver; resumable
  show      figures to judge the world model by eye: frames and reconstructions, a
            rollout beside its 50-step dream (PNG and GIF), frames of each class
  drive     score a scripted driver on the fixed evaluation tracks by the true reward,
            and write a GIF of its first episode
"""


@dataclass(frozen=True)
class CollectArgs(ExecutionOptions):
    """Collect labelled episodes under OUT (cached by their config: a finished collection
    is reused, a killed one is finished, never repeated)."""

    out: Path = Path("carracing")
    """The preparation directory; episodes go to OUT/collect-<hash>/."""
    collect: CollectConfig = field(default_factory=lambda: PRESETS["fast"].collect)
    """Which episodes (the preset's, unless set here)."""
    progress: bool = True
    """Show the progress bar."""


@dataclass(frozen=True)
class PrepareArgs(ExecutionOptions):
    """One step of preparing the world model under OUT (each step is cached by its config
    and its inputs, and resumes after a kill)."""

    out: Path = Path("carracing")
    """The preparation directory."""
    prepare: PrepareConfig = field(default_factory=lambda: PRESETS["fast"])
    """Data, models and their training (the preset's, unless set here)."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class ShowArgs(PrepareArgs):
    """Figures to judge the prepared world model by eye (preparing what is missing)."""

    png: Path = Path("world-model.png")
    """Real frames over VAE reconstructions, a real rollout over its 50-step dream, and
    frames of each label class."""
    gif: Path = Path("dream.gif")
    """The real rollout beside the dream, as an animation."""
    temperature: float = 1.0
    """τ of the dream."""


@dataclass(frozen=True)
class DriveArgs(WorkerOptions):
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


def _preset(args: list[str]) -> tuple[str, list[str]]:
    """`--preset` (by default the one the `--out` directory holds, else fast), and the
    other arguments."""
    from rqst.domains.carracing.prepared import default_preset

    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None)
    ns, rest = parser.parse_known_args(args)
    out = argparse.ArgumentParser(add_help=False)
    out.add_argument("--out", type=Path, default=Path("carracing"))
    where, _ = out.parse_known_args(rest)
    return ns.preset or default_preset(where.out), rest


def _note(preset: str) -> None:
    """Says what the smoke preset's figures are worth, beside them."""
    from rqst.domains.carracing.config import SMOKE_NOTE

    if preset == "smoke":
        print(f"note: {SMOKE_NOTE}")


def _announce(step: str, preset: str, root: Path, needed: list[Path]) -> None:
    """Says, before a step that must prepare first, what it prepares and how long it takes."""
    from rqst.domains.carracing.prepared import announce_preparing

    missing = [d.name for d in needed if not (d / "metrics.json").exists()]
    if missing:
        print(f"{step}: " + announce_preparing(root, preset, missing), file=sys.stderr, flush=True)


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
    result = collect(
        opts.collect, opts.out, workers=opts.workers, progress=opts.progress,
        backend=opts.backend, ray_address=opts.ray_address,
    )  # fmt: skip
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


def _prepare_args(step: str, args: list[str], cls: type = PrepareArgs) -> tuple[str, Any]:
    preset, rest = _preset(args)
    return preset, tyro.cli(
        cls,
        args=rest,
        default=cls(prepare=PRESETS[preset]),
        prog=f"rqst carracing {step}",
        description=(cls.__doc__ or "")
        + f" --preset {'|'.join(PRESETS)} picks the defaults (now: {preset}).",
    )


def cmd_prepare(args: list[str]) -> int:
    import time

    from rqst.domains.carracing.collect import collect
    from rqst.domains.carracing.prepare import (
        fit_prior_step,
        fit_rnn_step,
        fit_user_step,
        fit_vae_step,
        prior_dir,
        rnn_dir,
        user_dir,
        vae_dir,
    )

    preset, opts = _prepare_args("prepare", args)
    config, root = opts.prepare, opts.out
    steps = [
        vae_dir(root, config),
        rnn_dir(root, config),
        user_dir(root, config),
        prior_dir(root, config),
    ]
    _announce("prepare", preset, root, steps)
    t0 = time.perf_counter()
    collection = collect(
        config.collect, root, workers=opts.workers, progress=opts.progress,
        backend=opts.backend, ray_address=opts.ray_address,
    )  # fmt: skip
    t1 = time.perf_counter()
    vae = fit_vae_step(config, root, progress=opts.progress)
    t2 = time.perf_counter()
    rnn = fit_rnn_step(config, root, progress=opts.progress)
    t3 = time.perf_counter()
    user = fit_user_step(config, root, progress=opts.progress)
    t4 = time.perf_counter()
    prior = fit_prior_step(config, root, progress=opts.progress)
    t5 = time.perf_counter()
    rows = [
        ("collect", t1 - t0, collection.newly_collected == 0, collection.directory),
        ("fit-vae", t2 - t1, vae.reused, vae.directory),
        ("fit-rnn", t3 - t2, rnn.reused, rnn.directory),
        ("fit-user", t4 - t3, user.reused, user.directory),
        ("fit-prior", t5 - t4, prior.reused, prior.directory),
    ]
    print(f"\nprepared under {root}:")
    for name, seconds, cached, directory in rows:
        state = "cached" if cached else f"{seconds:.0f} s"
        print(f"  {name:<9} {state:>8}   {directory.name}")
    print(f"  total     {t5 - t0:>6.0f} s")
    vh, rh = vae.metrics["held_out"], rnn.metrics["held_out"]
    print(f"VAE held-out: mean absolute pixel error {vh['pixel_mae']:.3f}, −ELBO {vh['loss']:.1f}")
    print(f"MDN-RNN held-out: NLL {rh['nll']:.3f} nats/dim (copy-last {rh['nll_copy']:.3f})")
    print(f"MDN-RNN held-out open loop: {_dream_line(rh)}")
    print(f"MDN-RNN action response: {_response_line(rnn.metrics.get('action_response'))}")
    print(f"speed from the reward model's input: {_probe_line(rnn.metrics.get('speed_probe'))}")
    print(f"simulated user held-out accuracy: {_per_class(user.metrics['held_out_accuracy'])}")
    for line in _prior_lines(prior.metrics):
        print(line)
    _note(preset)
    summary = {
        "steps": {n: {"seconds": s, "cached": c, "directory": d.name} for n, s, c, d in rows},
        "vae": vae.metrics,
        "rnn": rnn.metrics,
        "user": user.metrics,
        "prior": prior.metrics,
    }
    (Path(root) / "prepare.json").write_text(json.dumps(summary, indent=2))
    return 0


def cmd_show(args: list[str]) -> int:
    from rqst.domains.carracing.plots import dream_gif, world_model_figure
    from rqst.domains.carracing.prepare import (
        collected,
        encode_episodes,
        fit_prior_step,
        fit_rnn_step,
        fit_vae_step,
        prior_dir,
        rnn_dir,
        split,
        vae_dir,
    )

    preset, opts = _prepare_args("show", args, ShowArgs)
    config = opts.prepare
    needed = [vae_dir(opts.out, config), rnn_dir(opts.out, config), prior_dir(opts.out, config)]
    _announce("show", preset, opts.out, needed)
    rnn = fit_rnn_step(config, opts.out, progress=opts.progress)
    for line in _prior_lines(fit_prior_step(config, opts.out, progress=opts.progress).metrics):
        print(line)
    vae = fit_vae_step(config, opts.out, progress=False)
    collection = collected(config, opts.out)
    latents, _ = encode_episodes(vae.model, collection, vae.directory)
    _, held = split(config)
    episodes = list(collection.episodes(held))
    mu = latents.mu[held]
    print(
        world_model_figure(
            vae.model, rnn.model, episodes, mu, opts.png, temperature=opts.temperature
        )
    )
    print(
        dream_gif(vae.model, rnn.model, episodes[0], mu[0], opts.gif, temperature=opts.temperature)
    )
    _note(preset)
    return 0


def cmd_fit_vae(args: list[str]) -> int:
    from rqst.domains.carracing.prepare import fit_vae_step, vae_dir

    preset, opts = _prepare_args("fit-vae", args)
    _announce("fit-vae", preset, opts.out, [vae_dir(opts.out, opts.prepare)])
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
    _note(preset)
    return 0


def _num(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def _per_class(values: dict[str, float | None]) -> str:
    return ", ".join(f"{c} {_num(v)}" for c, v in values.items())


def _dream_line(held: dict[str, Any]) -> str:
    """The open-loop figures of `evaluate_mdnrnn`, as one line."""
    h = held["horizon"]
    parts = [
        f"{t} steps ahead, dream {held[f'dream_mse_{t}']:.3f} vs holding still "
        f"{held[f'hold_mse_{t}']:.3f}"
        for t in sorted({min(10, h), h})
    ]
    return "squared error " + "; ".join(parts)


def _response_line(response: dict[str, dict[str, float]] | None) -> str:
    """`action_response` as one line: how far the latents move, real vs dreamed."""
    if response is None:
        return "not measured (an MDN-RNN fitted before this check)"
    parts = [f"{name} {r['real']:.2f} vs {r['dream']:.2f}" for name, r in response.items()]
    return "latent distance moved in 50 held steps from a reset, real vs dream: " + ", ".join(parts)


def _probe_line(probe: dict[str, float] | None) -> str:
    """`speed_probe` as one line: held-out R² of a linear read-out of the car's speed."""
    if probe is None:
        return "not measured (an MDN-RNN fitted before this check)"
    return (
        f"held-out R² of a linear probe: [z, c, h] {probe['zch']:.2f}, h {probe['h']:.2f}, "
        f"z alone {probe['z']:.2f}"
    )


def cmd_fit_rnn(args: list[str]) -> int:
    from rqst.domains.carracing.prepare import fit_rnn_step, rnn_dir

    preset, opts = _prepare_args("fit-rnn", args)
    _announce("fit-rnn", preset, opts.out, [rnn_dir(opts.out, opts.prepare)])
    result = fit_rnn_step(opts.prepare, opts.out, progress=opts.progress)
    m, held = result.metrics, result.metrics["held_out"]
    print(f"mdn-rnn: {result.directory}" + (" (cached)" if result.reused else ""))
    print(
        f"held-out episodes ({m['held_out_episodes']}), next latent: NLL {held['nll']:.3f} "
        f"nats/dim (copy-last Gaussian {held['nll_copy']:.3f}); squared error of the "
        f"mixture mean {held['mse_mean']:.4f}, of τ → 0 {held['mse_mode']:.4f}, of copying "
        f"the last latent {held['mse_copy']:.4f}"
    )
    print(f"open loop from real starts: {_dream_line(held)}")
    print(f"action response: {_response_line(m.get('action_response'))}")
    print(f"speed from the reward model's input: {_probe_line(m.get('speed_probe'))}")
    sec = m["seconds"]
    print(
        f"time: encoding frames {sec['encode']:.0f} s, fit {sec['fit']:.0f} s, "
        f"evaluation {sec['evaluate']:.0f} s"
    )
    _note(preset)
    return 0


def cmd_fit_user(args: list[str]) -> int:
    from rqst.domains.carracing.prepare import fit_user_step, user_dir

    preset, opts = _prepare_args("fit-user", args)
    _announce("fit-user", preset, opts.out, [user_dir(opts.out, opts.prepare)])
    result = fit_user_step(opts.prepare, opts.out, progress=opts.progress)
    m = result.metrics
    print(f"simulated user: {result.directory}" + (" (cached)" if result.reused else ""))
    held = m["held_out"]
    print(f"held-out accuracy per class, most probable class: {_per_class(held['accuracy'])}")
    print(
        f"  labels drawn from its probabilities (expected): {_per_class(held['accuracy_sampled'])}"
    )
    print(f"  on its own training transitions, most probable: {_per_class(m['train_accuracy'])}")
    conf = m["held_out_confusion"]
    print("confusion (rows: true, columns: most probable " + " / ".join(conf["classes"]) + "):")
    for name, row in zip(conf["classes"], conf["rows_true_cols_predicted"], strict=True):
        print(f"  {name:<8} " + " ".join(f"{v:>7d}" for v in row))
    freq = held["frequency"]
    for kind in ("true", "sampled", "most_probable"):
        print(f"class shares, {kind.replace('_', ' '):<13}: {_per_class(freq[kind])}")
    w = held["window"]
    if w["n"]:
        print(
            f"true reward of {w['n']} held-out {w['steps']}-step pieces: "
            f"mean {w['true_mean']:.1f}; "
            f"the user's, drawn: error {w['mae_sampled']:.1f}, correlation "
            f"{_num(w['corr_sampled'])}; most probable: error {w['mae_most_probable']:.1f}, "
            f"correlation {_num(w['corr_most_probable'])}"
        )
    if held.get("still_good_probability") is not None:
        print(
            "probability of good for a held-out frame held still (a car that does not move): "
            f"{held['still_good_probability']:.3f}"
        )
    print(f"time: fit {m['seconds']['fit']:.0f} s on {m['train_transitions']} transitions")
    _note(preset)
    return 0


def _prior_lines(m: dict[str, Any]) -> list[str]:
    """The behaviour prior's held-out figures: −log π per transition and the mean absolute
    error of its mean action (steer, gas, brake), overall and per driver."""

    def figures(h: dict[str, Any]) -> str:
        mae = " / ".join(f"{v:.3f}" for v in h["action_mae"])
        return f"NLL {h['nll']:.2f}, action error (steer / gas / brake) {mae}"

    without = f", without {' and '.join(m['without'])}" if m.get("without") else ""
    lines = [
        f"behaviour prior held-out ({m['held_out']['transitions']} transitions; fitted on "
        f"{m['train_transitions']}{without}): {figures(m['held_out'])}"
    ]
    for name, h in m["held_out_per_driver"].items():
        lines.append(f"  {name:<10} {figures(h)}")
    return lines


def cmd_fit_prior(args: list[str]) -> int:
    from rqst.domains.carracing.prepare import fit_prior_step, prior_dir

    preset, opts = _prepare_args("fit-prior", args)
    _announce("fit-prior", preset, opts.out, [prior_dir(opts.out, opts.prepare)])
    result = fit_prior_step(opts.prepare, opts.out, progress=opts.progress)
    print(f"behaviour prior: {result.directory}" + (" (cached)" if result.reused else ""))
    for line in _prior_lines(result.metrics):
        print(line)
    sec = result.metrics["seconds"]
    print(f"time: states {sec['data']:.0f} s, fit {sec['fit']:.0f} s")
    _note(preset)
    return 0


def cmd_drive(args: list[str]) -> int:
    from rqst.domains.carracing.collect import score_driver
    from rqst.domains.carracing.plots import step_captions, write_gif
    from rqst.progress import plural

    opts = tyro.cli(DriveArgs, args=args, prog="rqst carracing drive")
    if not 1 <= opts.episodes <= len(EVAL_TRACK_SEEDS):
        raise ConfigError(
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
        f"over {plural(len(rewards), 'evaluation track')} ({opts.steps} steps each)"
    )
    print("per track: " + ", ".join(f"{r:.0f}" for r in rewards))
    print("labels: " + json.dumps(score.label_counts))
    if opts.gif is not None:
        first = score.first
        what = f"{opts.policy} driver, real, track {first.track_seed}"
        captions = step_captions(first.labels, what)
        print(f"gif: {write_gif(first.frames, opts.gif, captions=captions)}")
    return 0


STEPS = {
    "prepare": cmd_prepare,
    "collect": cmd_collect,
    "fit-vae": cmd_fit_vae,
    "fit-rnn": cmd_fit_rnn,
    "fit-user": cmd_fit_user,
    "fit-prior": cmd_fit_prior,
    "show": cmd_show,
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
