"""A prepared world model as a run loads it: which presets a directory holds, what is
missing and how long preparing it takes, and `load_prepared` (preparing what is missing)."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import cast

from rqst.configs import ConfigError
from rqst.domains.carracing.collect import (
    Collection,
    collection_dir,
)
from rqst.domains.carracing.config import (
    PREPARE_TIMES,
    SMOKE_NOTE,
    CarRacingConfig,
)
from rqst.domains.carracing.prepare import (
    PRESETS,
    Latents,
    PrepareConfig,
    PresetName,
    collected,
    encode_episodes,
    fit_prior_step,
    fit_rnn_step,
    fit_user_step,
    fit_vae_step,
    prior_dir,
    rnn_dir,
    user_dir,
    vae_dir,
)
from rqst.domains.carracing.user import UserModel
from rqst.generative.mdnrnn import MdnRnn
from rqst.generative.policy import BehaviourPrior
from rqst.generative.vae import Vae


@dataclass
class Prepared:
    """A prepared world model, loaded: VAE, MDN-RNN, simulated user, behaviour prior and
    the data."""

    config: PrepareConfig
    vae: Vae
    rnn: MdnRnn
    user: UserModel
    collection: Collection
    latents: Latents
    prior: BehaviourPrior


def presets_in(root: Path) -> dict[str, str]:
    """The presets whose world model the directory `root` holds: `complete` (its VAE,
    MDN-RNN and simulated user are fitted) or `partial` (begun, e.g. some episodes)."""
    held = {}
    for name, config in PRESETS.items():
        fitted = (vae_dir(root, config), rnn_dir(root, config), user_dir(root, config))
        if all((d / "metrics.json").exists() for d in fitted):
            held[name] = "complete"
        elif collection_dir(root, config.collect).exists():
            held[name] = "partial"
    return held


def default_preset(root: Path) -> str:
    """The preset a run of the directory `root` uses when none is named: the one whose
    world model it holds (`fast` among several), else the one it has begun, else `fast`."""
    held = presets_in(Path(root))
    for state in ("complete", "partial"):
        names = [n for n, s in held.items() if s == state]
        if names:
            return "fast" if "fast" in names else names[0]
    return "fast"


def _describe_held(held: dict[str, str]) -> str:
    complete = [n for n, s in held.items() if s == "complete"]
    partial = [n for n, s in held.items() if s == "partial"]
    parts = []
    if complete:
        parts.append(f"the world model of preset {' and '.join(complete)}")
    if partial:
        parts.append(f"an unfinished preparation of {' and '.join(partial)}")
    return ", and ".join(parts)


def check_prepared(root: Path, preset: str) -> None:
    """Refuses a directory that holds another preset's world model and none of this one.

    Raises:
        ConfigError: naming the preset(s) it holds (finished or not) and what to do.
    """
    root = Path(root)
    if not root.exists():
        return
    held = presets_in(root)
    if preset in held:
        return
    if held:
        first = next((n for n, s in held.items() if s == "complete"), next(iter(held)))
        raise ConfigError(
            f"{root} holds {_describe_held(held)}, not {preset!r}. Pass --preset {first} "
            f"(or leave --preset out), or prepare {preset!r} with `rqst carracing prepare "
            f"--preset {preset} --out {root}` (or pick another --prepared directory)."
        )


def announce_preparing(root: Path, preset: str, missing: list[str]) -> str:
    """The line said before a world model is prepared: what, where and how long."""
    where = (
        f"{root} does not exist (check the path if you meant an existing one): preparing"
        if not Path(root).exists()
        else f"{root} lacks the {preset!r} world model's {', '.join(missing)}: preparing"
    )
    return (
        f"{where} the {preset!r} world model there (collect episodes, fit the VAE, the "
        f"MDN-RNN, the simulated user and the behaviour prior; {PREPARE_TIMES[preset]} on 2 "
        "cores from nothing, under a minute for the behaviour prior alone on `fast`; "
        "resumable: Ctrl-C keeps every finished step)."
    )


def load_prepared(config: CarRacingConfig, *, progress: bool = True) -> Prepared:
    """The preset's world model under `config.prepared`, preparing what is missing when
    `config.prepare_missing` (each step is cached; a finished one is only loaded).

    Raises:
        ConfigError: another preset's directory, or missing steps with prepare_missing off.
        CheckpointError / EpisodeFileError: a corrupt file, naming it and the fix.
    """
    config = resolve_preset(config)
    preset = str(config.preset)
    root = Path(config.prepared)
    check_prepared(root, preset)
    prep = PRESETS[preset]
    steps = (vae_dir(root, prep), rnn_dir(root, prep), user_dir(root, prep), prior_dir(root, prep))
    missing = [d.name for d in steps if not (d / "metrics.json").exists()]
    if missing and not config.prepare_missing:
        if not root.exists():
            raise ConfigError(
                f"--prepared {root} does not exist. Check the path, or prepare a world "
                f"model there with `rqst carracing prepare --preset {preset} --out {root}` "
                "(or allow --carracing.prepare-missing)."
            )
        if missing == [prior_dir(root, prep).name]:
            raise ConfigError(
                f"{root} holds the {preset!r} world model but not its behaviour prior "
                f"({missing[0]}), which the prior-alone control and prior proposals need (a "
                f"directory prepared before it existed); run `rqst carracing fit-prior "
                f"--preset {preset} --out {root}` (24 s on `fast`; nothing else is refitted), or "
                "allow --carracing.prepare-missing."
            )
        raise ConfigError(
            f"{root} lacks the {preset!r} world model ({', '.join(missing)}); "
            f"run `rqst carracing prepare --preset {preset} --out {root}`, or "
            "allow --carracing.prepare-missing."
        )
    if missing:
        print(announce_preparing(root, preset, missing), file=sys.stderr, flush=True)
    elif progress:
        print(f"loading the {preset!r} world model from {root}", file=sys.stderr)
    if preset == "smoke":
        print(f"note: {SMOKE_NOTE}", file=sys.stderr)
    vae = fit_vae_step(prep, root, progress=progress)
    rnn = fit_rnn_step(prep, root, progress=progress).model
    user = fit_user_step(prep, root, progress=progress).model
    prior = fit_prior_step(prep, root, progress=progress).model
    collection = collected(prep, root)
    latents, _ = encode_episodes(vae.model, collection, vae.directory)
    return Prepared(prep, vae.model, rnn, user, collection, latents, prior)


def resolve_preset(config: CarRacingConfig) -> CarRacingConfig:
    """`config` with its preset named: the one `config.prepared` holds when none is given."""
    if config.preset is not None:
        return config
    return dataclasses.replace(config, preset=cast(PresetName, default_preset(config.prepared)))
