"""Why a Car Racing agent does or does not drive: the diagnostics of a prepared world model
and of the upper bound's agent on it, as one table.

    python benchmarks/carracing_diagnostics.py --prepared DIR --preset fast \
        [--tracks 5] [--steps 500] [--first-track 100] [--horizon 50] [--replan-every 4]
        [--proposals prior|candidates] [--search candidates|cem] [--dreams N] [--smoke]

Prints, for the world model: the held-out R² of a linear probe of the car's speed from the
reward model's input ([z, c, h], h alone, z alone); the action response from a standstill
(latent distance moved in 50 held steps, real against dream); the open-loop dream error at
10 and 50 steps against holding still. For the upper bound (an ensemble fitted offline on
balanced real labelled transitions): its predicted 50-step return Σ R̂ of a car standing at
the start, of the cautious and of the competent driver on the evaluation tracks (a reward
model an agent can drive on ranks them standing < cautious < competent); then its MPC
agent's true reward, unsafe and good steps per episode on `--tracks` × `--steps`, with the
wall time. `--no-drive` leaves the agent out.

The planner's view against the world's (`--exploit-tracks N`, default 3): from the reset of
the first N evaluation tracks, the driver's first plan and the competent driver's first
`--horizon` actions, each scored by Σ R̂ in the dream (with the ensemble members' spread),
by Σ R̂ on the real frames when executed open loop, and by the true reward; the speed
head's reading on those real states against the car's speed. A planner that exploits the
models shows a plan whose dream return is far above the competent driver's while its true
reward is below it. `--relabel-rounds N` adds, N times, the agent's own real transitions
(true labels; 4 tracks × `--steps` from track 400) to the upper bound's data and refits,
reporting the agent after each round.

The world models' disagreement against the dream's error (`--world-models N`, N ≥ 2: the
preset's MDN-RNN and ones fitted at seeds 1, …, N − 1 on the same latents): on each of
`--probe-tracks` tracks from `--probe-first-track`, after `--lead` steps of the competent
driver, the prior's `--probe-proposals` proposals are each scored in the dream (Σ R̂ and the models'
disagreement Σ u_t) and executed open loop from that state in the real env (Σ R̂ on the
real frames, and the true reward). It prints the rank correlations of the disagreement with
the dream's over-rating (dream − real Σ R̂) and of each score with the true reward, and,
for each κ_w of `--disagreement`, the true reward of the proposal the pick would take
against the prior-alone draw (the proposals' mean), the pick by Σ R̂ on the real frames (what
a faithful world model would pick) and the best proposal in hindsight; and each score's
rank correlation with the true reward within a track.

`--smoke` runs every part (one round of relabelling, two world models) at its smallest size
(one track of a few steps, a short horizon, few proposals): a check that it runs, on the
`smoke` preset; its figures mean nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def predicted_returns(domain, ens, tracks: list[int], steps: int = 50) -> dict[str, list[float]]:
    """Σ R̂ over the first `steps` real steps from the reset of each track, per driver:
    `standing` (no pedal, no steering), `cautious`, `competent`; the LSTM advanced on the
    real latents and actions, as the agent's is."""
    from rqst.domains.carracing.collect import drive
    from rqst.domains.carracing.model import real_states

    env = domain._env_batch(1, steps)[0]
    rewards = jnp.asarray(domain.class_rewards)
    score = jax.jit(lambda x: jnp.sum(jax.vmap(lambda f: ens.planning_reward(f, rewards))(x)))
    out: dict[str, list[float]] = {"standing": [], "cautious": [], "competent": []}
    for track in tracks:
        frame, _ = env.reset(seed=track)
        frames, actions = [frame], []
        for _ in range(steps):
            frames.append(env.step(np.zeros(3))[0])
            actions.append(np.zeros(3, np.float32))
        runs = {"standing": (np.stack(frames), np.stack(actions))}
        for policy in ("cautious", "competent"):
            ep = drive(env, policy, track, track, steps)
            runs[policy] = (ep.frames, ep.actions)
        for name, (f, a) in runs.items():
            z = domain._driver.encode_batch(jnp.asarray(f))
            feats, _ = real_states(domain.model.rnn, z, jnp.asarray(a))
            out[name].append(float(score(feats)))
    return out


def plan_against_world(domain, ens, tracks: list[int], horizon: int) -> list[dict]:
    """For each track from the reset: the driver's first plan and the competent driver's
    first `horizon` actions, scored in the dream, on the real frames, and by the env."""
    from rqst.domains.carracing.agent import plan, plan_prior
    from rqst.domains.carracing.collect import drive
    from rqst.domains.carracing.model import real_states, speed_of

    model, config = domain.model, domain.evaluation.driver
    rewards = jnp.asarray(domain.class_rewards)
    members = jax.jit(
        lambda x: jnp.sum(
            jax.vmap(lambda f: jax.nn.softmax(ens.logits(f) + ens.log_prior, -1) @ rewards)(x),
            0,
        )
    )
    speed = jax.jit(jax.vmap(lambda f: speed_of(model.rnn, f[-model.hidden :])))
    if config.proposals == "prior":
        prior = domain.world.prior
        first = jax.jit(lambda s, k: plan_prior(model, prior, ens, rewards, s, None, config, k)[0])
    else:
        first = jax.jit(lambda s, k: plan(model, ens, rewards, s, None, config, k)[0])
    env = domain._env_batch(1, horizon)[0]
    h0, c0 = model.rnn.initial_state()
    out = []
    for track in tracks:
        frame, _ = env.reset(seed=track)
        s0 = jnp.concatenate([domain._driver.encode_batch(jnp.asarray(frame[None]))[0], h0, c0])
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(0), track), 0)
        plans = {
            "plan": np.asarray(config.plan_actions(first(s0, key))),
            "competent": drive(env, "competent", track, track, horizon).actions,
        }
        for name, actions in plans.items():
            actions = actions.astype(np.float32)
            dream = np.asarray(members(model.rollout(s0, jnp.asarray(actions))))
            frame, _ = env.reset(seed=track)
            frames, true, speeds = [frame], 0.0, []
            for a in actions:
                frame, r, *_ = env.step(a.astype(np.float64))
                frames.append(frame)
                true += r
                speeds.append(env.speed())
            z = domain._driver.encode_batch(jnp.asarray(np.stack(frames)))
            feats, _ = real_states(model.rnn, z, jnp.asarray(actions))
            head = np.asarray(speed(feats)) if model.rnn.aux_head is not None else None
            out.append(
                {
                    "track": track,
                    "actions": name,
                    "dream_return": float(dream.mean()),
                    "dream_members_sd": float(dream.std()),
                    "real_return": float(np.asarray(members(feats)).mean()),
                    "true_reward": true,
                    "mean_abs_steer": float(np.abs(actions[:, 0]).mean()),
                    "speed": float(np.mean(speeds)),
                    "speed_head": None if head is None else float(head.mean()),
                }
            )
    return out


def proposals_against_world(
    domain, ens, others, tracks: list[int], lead: int, n: int, weights: list[float]
) -> dict:
    """Each track's proposals after `lead` competent steps, scored in the dream and in the
    world (see the module's docstring)."""
    import dataclasses

    from scipy.stats import spearmanr

    from rqst.domains.carracing.agent import prior_proposals, reward_sum, world_disagreement
    from rqst.domains.carracing.collect import drive
    from rqst.domains.carracing.model import real_states

    model, prior = domain.model, domain.world.prior
    config = dataclasses.replace(domain.evaluation.driver, proposals="prior", n_proposals=n)
    h = config.horizon
    rewards = jnp.asarray(domain.class_rewards)
    env = domain._env_batch(1, lead + h)[0]
    states = jax.jit(real_states)
    score = jax.jit(lambda f: reward_sum(ens, rewards, f))
    spread = jax.jit(
        jax.vmap(lambda a, f, o: world_disagreement(model, a, f, o), in_axes=(0, 0, None))
    )
    rows = []
    for track in tracks:
        lead_ep = drive(env, "competent", track, track, lead)
        z = domain._driver.encode_batch(jnp.asarray(lead_ep.frames))
        a = jnp.asarray(lead_ep.actions)
        s0 = states(model.rnn, z, a)[1][-1]
        starts = tuple((m, states(m.rnn, z, a)[1][-1]) for m in others)
        key = jax.random.fold_in(jax.random.key(0), track)
        actions, feats = prior_proposals(model, prior, s0, config, key)
        dream = np.asarray(jax.vmap(score)(feats))
        u = np.asarray(spread(actions, feats, starts))
        real, true = [], []
        for plan in np.asarray(actions):
            env.reset(seed=track)
            for act in lead_ep.actions:
                env.step(act.astype(np.float64))
            frames, total = [], 0.0
            for act in plan:
                frame, r, *_ = env.step(act.astype(np.float64))
                frames.append(frame)
                total += r
            zp = domain._driver.encode_batch(jnp.asarray(np.stack([lead_ep.frames[-1], *frames])))
            # The LSTM from the lead's end state, on the real latents and the plan's actions.
            f, _ = states(model.rnn, jnp.concatenate([z[:-1], zp]), jnp.concatenate([a, plan]))
            real.append(float(score(f[lead:])))
            true.append(total)
        rows.append(
            {"track": track, "dream": dream, "u": u, "real": np.array(real), "true": np.array(true)}
        )
    dream = np.concatenate([r["dream"] for r in rows])
    u = np.concatenate([r["u"] for r in rows])
    real = np.concatenate([r["real"] for r in rows])
    true = np.concatenate([r["true"] for r in rows])
    out = {
        "proposals": len(dream),
        "mean_dream": float(dream.mean()),
        "mean_real": float(real.mean()),
        "mean_u": float(u.mean()),
        "rho_u_overrating": float(spearmanr(u, dream - real)[0]),
        "rho_dream_true": float(spearmanr(dream, true)[0]),
        "rho_real_true": float(spearmanr(real, true)[0]),
        "rho_u_true": float(spearmanr(u, true)[0]),
        "picks": {},
        "rho_within_track": {},
    }

    def within(score) -> float:
        """The rank correlation of a score with the true reward within each track, meaned."""
        return float(np.mean([spearmanr(score(r), r["true"])[0] for r in rows]))

    for w in [0.0, *weights]:
        out["picks"][f"{w:g}"] = float(
            np.mean([r["true"][np.argmax(r["dream"] - w * r["u"])] for r in rows])
        )
        out["rho_within_track"][f"{w:g}"] = within(lambda r, w=w: r["dream"] - w * r["u"])
    out["rho_within_track"]["real"] = within(lambda r: r["real"])
    out["faithful"] = float(np.mean([r["true"][np.argmax(r["real"])] for r in rows]))
    out["random"] = float(np.mean([r["true"].mean() for r in rows]))
    out["hindsight"] = float(np.mean([r["true"].max() for r in rows]))
    out["per_track"] = [{k: np.asarray(v).tolist() for k, v in r.items()} for r in rows]
    return out


def relabelled(domain, rounds: int, steps: int, seed: int) -> list[dict]:
    """The upper bound refitted after each of `rounds` rounds of adding its agent's own
    real transitions (true labels, 4 tracks from track 400) to its data; its agent on the
    evaluation tracks after each."""
    x, y = domain.upper_bound_data()
    n0, out = len(y), []
    for r in range(rounds + 1):
        ens = domain.fit_offline(x, y, key=jax.random.key(seed))
        rolls = domain.drive(ens)
        true = [roll.true_reward for roll in rolls]
        unsafe = [int(np.sum(roll.labels == 0)) for roll in rolls]
        out.append({"round": r, "added": len(y) - n0, "true_reward": true, "unsafe": unsafe})
        print(
            f"  round {r}: {len(y) - n0} own transitions added; true reward "
            f"{np.mean(true):.0f} ({' '.join(f'{v:.0f}' for v in true)}), unsafe steps per "
            f"episode {np.mean(unsafe):.0f}"
        )
        if r < rounds:
            tracks = [400 + 4 * r + k for k in range(4)]
            envs = domain._env_batch(len(tracks), steps)
            for roll in domain._driver.drive_batch(envs, ens, domain.class_rewards, tracks):
                x = np.concatenate([x, roll.features])
                y = np.concatenate([y, roll.labels.astype(np.int32)])
    return out


SMOKE = {
    "tracks": 1,
    "steps": 10,
    "horizon": 8,
    "cem_samples": 8,
    "cem_iters": 1,
    "exploit_tracks": 1,
    "relabel_rounds": 1,
    "world_models": 2,
    "lead": 5,
    "probe_tracks": 2,
    "probe_proposals": 4,
    "disagreement": [1.0],
}
"""`--smoke`'s sizes (argument defaults)."""


def main(argv: list[str] | None = None) -> int:
    from rqst.domains.carracing.agent import DriverConfig
    from rqst.domains.carracing.config import CarEvalConfig, CarRacingConfig
    from rqst.domains.carracing.domain import CarRacingDomain
    from rqst.domains.carracing.prepare import PRESETS, rnn_dir

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--prepared", type=Path, required=True)
    parser.add_argument("--preset", default="fast", choices=sorted(PRESETS))
    parser.add_argument("--tracks", type=int, default=5)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--first-track", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=50)
    parser.add_argument("--replan-every", type=int, default=4)
    parser.add_argument("--proposals", default="prior", choices=["prior", "candidates"])
    parser.add_argument("--search", default="candidates", choices=["candidates", "cem"])
    parser.add_argument("--dreams", type=int, default=1)
    parser.add_argument("--cem-samples", type=int, default=64)
    parser.add_argument("--cem-iters", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="the upper bound's fit")
    parser.add_argument("--exploit-tracks", type=int, default=3)
    parser.add_argument("--relabel-rounds", type=int, default=0)
    parser.add_argument("--world-models", type=int, default=1)
    parser.add_argument("--lead", type=int, default=60)
    parser.add_argument("--probe-tracks", type=int, default=4)
    parser.add_argument("--probe-first-track", type=int, default=100)
    parser.add_argument("--probe-proposals", type=int, default=32)
    parser.add_argument("--disagreement", type=float, nargs="+", default=[1.0, 3.0, 10.0])
    parser.add_argument("--no-drive", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--smoke", action="store_true", help="every part, at the smallest sizes")
    args = parser.parse_args(argv)
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(**SMOKE)
        args = parser.parse_args(argv)

    candidates = (
        {
            "search": args.search,
            "dreams": args.dreams,
            "cem_samples": args.cem_samples,
            "cem_iters": args.cem_iters,
        }
        if args.proposals == "candidates"
        else {}
    )
    driver = DriverConfig(
        horizon=args.horizon,
        replan_every=args.replan_every,
        proposals=args.proposals,
        **candidates,
    )
    evaluation = CarEvalConfig(
        n_tracks=args.tracks, steps=args.steps, first_track=args.first_track, driver=driver
    )
    config = CarRacingConfig(prepared=args.prepared, preset=args.preset, prepare_missing=False)
    domain = CarRacingDomain(config, evaluation, progress=False)
    metrics = json.loads(
        (rnn_dir(args.prepared, PRESETS[args.preset]) / "metrics.json").read_text()
    )
    held = metrics["held_out"]
    horizon = int(held["horizon"])
    report: dict = {
        "speed_probe_r2": metrics.get("speed_probe"),
        "action_response": metrics.get("action_response"),
        "dream": {
            "10": [held["dream_mse_10"], held["hold_mse_10"]],
            str(horizon): [held[f"dream_mse_{horizon}"], held[f"hold_mse_{horizon}"]],
        },
    }
    print("world model", domain.describe()["preset"], "under", args.prepared)
    probe = report["speed_probe_r2"] or {}
    print("  speed probe R² (held out):", ", ".join(f"{k} {v:.2f}" for k, v in probe.items()))
    for name, r in (report["action_response"] or {}).items():
        print(f"  action response {name:<6} real {r['real']:.2f}  dream {r['dream']:.2f}")
    for t, (d, h) in report["dream"].items():
        print(f"  dream error {t:>3} steps: {d:.3f} (holding still {h:.3f})")

    t0 = time.perf_counter()
    ens = domain.fit_upper_bound(key=jax.random.key(args.seed))
    tracks = evaluation.tracks
    returns = predicted_returns(domain, ens, tracks)
    report["upper_bound_predicted_50_step_return"] = {
        k: float(np.mean(v)) for k, v in returns.items()
    }
    report["upper_bound_fit_s"] = time.perf_counter() - t0
    print("upper bound's predicted 50-step return from the reset (mean over tracks):")
    for name, values in returns.items():
        print(
            f"  {name:<9} {np.mean(values):8.1f}   per track "
            + " ".join(f"{v:.0f}" for v in values)
        )
    if args.exploit_tracks:
        rows = plan_against_world(
            ens=ens, domain=domain, tracks=tracks[: args.exploit_tracks], horizon=args.horizon
        )
        report["plan_against_world"] = rows
        print(f"first plan against the competent driver, {args.horizon} steps from the reset:")
        for row in rows:
            head = "" if row["speed_head"] is None else f" (speed head {row['speed_head']:.1f})"
            print(
                f"  track {row['track']} {row['actions']:<9} dream Σ R̂ {row['dream_return']:6.1f} "
                f"(members' sd {row['dream_members_sd']:4.1f}), on the real frames "
                f"{row['real_return']:6.1f}, true {row['true_reward']:5.1f}; |steer| "
                f"{row['mean_abs_steer']:.2f}, speed {row['speed']:.1f}{head}"
            )
    if args.world_models > 1:
        from rqst.domains.carracing.prepare import fit_rnn_seeds

        fitted = fit_rnn_seeds(PRESETS[args.preset], args.prepared, range(1, args.world_models))
        others = [domain.world_model_of(f.model) for f in fitted]
        tracks_probed = list(
            range(args.probe_first_track, args.probe_first_track + args.probe_tracks)
        )
        probe = proposals_against_world(
            domain, ens, others, tracks_probed, args.lead, args.probe_proposals, args.disagreement
        )
        report["proposals_against_world"] = probe
        print(
            f"{probe['proposals']} prior proposals after {args.lead} competent steps on "
            f"{len(tracks_probed)} tracks, {args.world_models} world models: dream Σ R̂ "
            f"{probe['mean_dream']:.1f}, on the real frames {probe['mean_real']:.1f}, "
            f"disagreement Σ u {probe['mean_u']:.2f}"
        )
        print(
            f"  rank correlations: disagreement ~ over-rating {probe['rho_u_overrating']:.2f}; "
            f"with the true reward: dream {probe['rho_dream_true']:.2f}, real frames "
            f"{probe['rho_real_true']:.2f}, disagreement {probe['rho_u_true']:.2f}"
        )
        print(
            "  true reward of the pick by κ_w: "
            + ", ".join(f"{k} → {v:.1f}" for k, v in probe["picks"].items())
            + f"; by Σ R̂ on the real frames (a faithful world model) {probe['faithful']:.1f}; "
            f"a random proposal {probe['random']:.1f}; the best in hindsight "
            f"{probe['hindsight']:.1f}"
        )
        print(
            "  rank correlation with the true reward within a track, by κ_w: "
            + ", ".join(f"{k} → {v:.2f}" for k, v in probe["rho_within_track"].items())
        )
    if args.relabel_rounds:
        print("upper bound with its agent's own transitions added, each round:")
        report["relabelled"] = relabelled(domain, args.relabel_rounds, args.steps, args.seed)
    if not args.no_drive:
        t1 = time.perf_counter()
        rolls = domain.drive(ens)
        seconds = time.perf_counter() - t1
        true = np.array([r.true_reward for r in rolls])
        labels = np.concatenate([r.labels for r in rolls])
        counts = np.bincount(labels, minlength=3) / len(rolls)
        gas = float(np.mean(np.concatenate([r.actions[:, 1] for r in rolls])))
        report["upper_bound_agent"] = {
            "true_reward": float(true.mean()),
            "true_reward_se": float(true.std(ddof=1) / np.sqrt(len(true)))
            if len(true) > 1
            else 0.0,
            "per_track": true.tolist(),
            "unsafe_steps": float(counts[0]),
            "good_steps": float(counts[2]),
            "mean_gas": gas,
            "seconds": seconds,
        }
        a = report["upper_bound_agent"]
        print(
            f"upper bound's agent on {len(tracks)} tracks × {args.steps} steps (first "
            f"{tracks[0]}): true reward {a['true_reward']:.0f} ± {a['true_reward_se']:.0f} "
            "(per track "
            + " ".join(f"{v:.0f}" for v in true)
            + f"), unsafe steps {a['unsafe_steps']:.0f}, good steps {a['good_steps']:.0f}, "
            f"mean gas {gas:.2f}; {seconds:.0f} s"
        )
    if args.json is not None:
        args.json.write_text(
            json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, **report}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
