"""The Car Racing planner measured: the upper bound's agent under each planner setting,
against the prior-alone control, the part-3 planner and the prior's ablations, as one table.

    python benchmarks/carracing_planner.py --prepared DIR [--preset fast] [--tracks 5]
        [--steps 500] [--first-track 100] [--fit-seeds 0 1 2] [--control-seeds 0 1 2]
        [--only NAME ...] [--driver FIELD=VALUE ...] [--world-models 3]
        [--disagreement 1 ...] [--json FILE] [--smoke]

Every row drives the evaluation tracks (`--tracks` × `--steps` from `--first-track`, in
lockstep) and reports the mean true reward ± its standard error over the episodes (over
the runs, where a row has several fit or control seeds), the unsafe and good steps per
episode and the wall time. The rows:

- `prior-best`: the default planner (prior proposals, the best by Σ R̂) on the upper
  bound's reward model (fitted offline on balanced true labels), one run per fit seed;
- `prior-mppi`, `refine-b0`, `refine-b0.1`, `refine-b1`: the MPPI-weighted pick, and Adam
  from the best proposals under −β Σ log π_β at β = 0 (free), 0.1 and 1 (fit seed 0);
- `control`: the prior-alone control (the same proposals, one drawn at random, R̂ never
  read), one run per control seed;
- `candidates`: the earlier planner (constant and random candidate plans + Adam);
- `no-competent`, `no-competent-cautious`: the default planner with the prior fitted
  without the competent driver's episodes (and without the cautious demonstrator's too),
  each ablated prior fitted here once and cached beside the preset's, one run per fit
  seed;
- `demo-only`: the default planner on a deliberately poor reward model, fitted on the
  demonstration episode alone (the 0-query model's data), which should fall towards the
  control;
- `disagreement`: the default planner with the world models' disagreement penalty
  (`DriverConfig.disagreement`, each κ_w of `--disagreement`) over `--world-models`
  MDN-RNNs (the preset's and ones fitted here at seeds 1, 2, … on the same latents,
  cached beside it), one run per fit seed: a step outside the one-world-model design.

This is also the learning check the slow tier cannot afford (no world model that drives
fits it): the upper bound's agent, on true labels, must beat the control by more than
their standard errors combined.

`--smoke` runs every row at its smallest size (one track of a few steps, one seed, a short
horizon, few proposals, two world models): a check that it runs, on the `smoke` preset; its
figures mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROWS = (
    "prior-best",
    "prior-mppi",
    "refine-b0",
    "refine-b0.1",
    "refine-b1",
    "control",
    "candidates",
    "no-competent",
    "no-competent-cautious",
    "demo-only",
    "disagreement",
)


SMOKE = {
    "tracks": 1,
    "steps": 10,
    "fit_seeds": [0],
    "control_seeds": [0],
    "driver": ["horizon=8", "n_proposals=4"],
    "world_models": 2,
}
"""`--smoke`'s sizes (argument defaults)."""


def summary(rolls_per_run: list[list]) -> dict:
    """Mean true reward ± s.e. (over episodes for one run, over runs' means for several),
    unsafe and good steps per episode."""
    means = [float(np.mean([r.true_reward for r in rolls])) for rolls in rolls_per_run]
    episodes = [r for rolls in rolls_per_run for r in rolls]
    values = means if len(means) > 1 else [r.true_reward for r in episodes]
    labels = np.concatenate([r.labels for r in episodes])
    counts = np.bincount(labels, minlength=3) / len(episodes)
    return {
        "true_reward": float(np.mean(values)),
        "se": float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0,
        "per_run": means,
        "per_track": [float(r.true_reward) for r in episodes],
        "unsafe_steps": float(counts[0]),
        "good_steps": float(counts[2]),
    }


def main(argv: list[str] | None = None) -> int:
    from rqst.domains.carracing.agent import MpcDriver
    from rqst.domains.carracing.config import CarEvalConfig, CarRacingConfig
    from rqst.domains.carracing.domain import CarRacingDomain
    from rqst.domains.carracing.prepare import PRESETS, fit_prior_step, fit_rnn_seeds
    from rqst.optimize import OptimConfig

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--prepared", type=Path, required=True)
    parser.add_argument("--preset", default="fast", choices=sorted(PRESETS))
    parser.add_argument("--tracks", type=int, default=5)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--first-track", type=int, default=100)
    parser.add_argument("--fit-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--control-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--only", nargs="+", choices=ROWS, help="these rows alone")
    parser.add_argument(
        "--driver",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="DriverConfig fields every row starts from, e.g. noise_scales='(0, 0.5)'",
    )
    parser.add_argument(
        "--world-models", type=int, default=3, help="MDN-RNNs of the disagreement row"
    )
    parser.add_argument(
        "--disagreement", type=float, nargs="+", default=[1.0], help="its weights κ_w"
    )
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--smoke", action="store_true", help="every row, at the smallest sizes")
    args = parser.parse_args(argv)
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(**SMOKE)
        args = parser.parse_args(argv)
    rows = args.only or list(ROWS)
    import ast

    from rqst.domains.carracing.agent import DriverConfig

    fields = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.driver)}
    evaluation = CarEvalConfig(
        n_tracks=args.tracks,
        steps=args.steps,
        first_track=args.first_track,
        driver=DriverConfig(**{"proposals": "prior", **fields}),
    )
    config = CarRacingConfig(prepared=args.prepared, preset=args.preset, prepare_missing=False)
    domain = CarRacingDomain(config, evaluation, progress=False)
    base = evaluation.driver
    prep = PRESETS[args.preset]
    vae, model = domain.world.vae, domain._model

    def driver(prior=None, **changes) -> MpcDriver:
        return MpcDriver(
            vae, model, dataclasses.replace(base, **changes), prior or domain.world.prior
        )

    uppers: dict[int, object] = {}

    def upper(seed: int):
        if seed not in uppers:
            uppers[seed] = domain.fit_upper_bound(key=jax.random.key(seed))
        return uppers[seed]

    report: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "rows": {}}
    print(
        f"Car Racing planner on {args.tracks} tracks × {args.steps} steps from track "
        f"{args.first_track} ({args.preset} world model under {args.prepared})"
    )

    def measure(name: str, runs: list[tuple]) -> None:
        t0 = time.perf_counter()
        rolled = [domain.drive(ens, driver=d, seed=s) for d, ens, s in runs]
        row = summary(rolled) | {"seconds": time.perf_counter() - t0, "runs": len(runs)}
        report["rows"][name] = row
        print(
            f"  {name:<22} {row['true_reward']:7.0f} ± {row['se']:4.0f}  unsafe "
            f"{row['unsafe_steps']:5.1f}  good {row['good_steps']:5.1f}  "
            f"({row['runs']} run(s), {row['seconds']:.0f} s)  per "
            + ("run" if len(runs) > 1 else "track")
            + " "
            + " ".join(f"{v:.0f}" for v in (row["per_run"] if len(runs) > 1 else row["per_track"])),
            flush=True,
        )

    default = driver()
    if "prior-best" in rows:
        measure("prior-best", [(default, upper(s), 0) for s in args.fit_seeds])
    if "prior-mppi" in rows:
        measure("prior-mppi", [(driver(pick="mppi"), upper(0), 0)])
    few = OptimConfig(lr=5e-2, max_steps=20, patience=20)
    for beta in (0.0, 0.1, 1.0):
        name = f"refine-b{beta:g}"
        if name in rows:
            refine = driver(prior_refine=True, prior_weight=beta, first=few, replan=few)
            measure(name, [(refine, upper(0), 0)])
    if "control" in rows:
        control = driver(pick="random")
        measure("control", [(control, None, s) for s in args.control_seeds])
    if "candidates" in rows:
        measure("candidates", [(driver(proposals="candidates"), upper(0), 0)])
    for name, without in (
        ("no-competent", ("competent",)),
        ("no-competent-cautious", ("competent", "cautious")),
    ):
        if name in rows:
            ablated = fit_prior_step(
                dataclasses.replace(prep, prior_without=without), args.prepared, progress=True
            )
            report.setdefault("ablated_priors", {})[name] = ablated.metrics["held_out"]
            measure(name, [(driver(prior=ablated.model), upper(s), 0) for s in args.fit_seeds])
    if "demo-only" in rows:
        query, labels = domain.initial_data(key=jax.random.key(0))[0]
        poor = domain.fit_offline(np.asarray(query.features), labels, key=jax.random.key(0))
        measure("demo-only", [(default, poor, 0)])
    if "disagreement" in rows:
        fitted = fit_rnn_seeds(prep, args.prepared, range(1, args.world_models))
        others = [domain.world_model_of(f.model) for f in fitted]
        report["world_models"] = {k + 1: f.metrics["held_out"] for k, f in enumerate(fitted)}
        for weight in args.disagreement:
            wary = MpcDriver(
                vae,
                model,
                dataclasses.replace(base, disagreement=weight),
                domain.world.prior,
                others=tuple(others),
            )
            measure(f"disagreement-k{weight:g}", [(wary, upper(s), 0) for s in args.fit_seeds])
    if "prior-best" in rows and "control" in rows:
        a, c = report["rows"]["prior-best"], report["rows"]["control"]
        margin = a["true_reward"] - c["true_reward"]
        combined = a["se"] + c["se"]
        report["learning_check"] = {"margin": margin, "combined_se": combined}
        verdict = "passes" if margin > combined else "FAILS"
        print(
            f"learning check {verdict}: the upper bound's agent beats the prior-alone control "
            f"by {margin:.0f} (standard errors combined {combined:.0f})"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
