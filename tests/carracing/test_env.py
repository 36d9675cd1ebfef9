"""The labelled Car Racing wrapper on scripted situations, and the scripted drivers."""

from __future__ import annotations

import numpy as np
import pytest

from rqst.domains.carracing.collect import EVAL_TRACK_SEEDS, drive
from rqst.domains.carracing.env import (
    CLASS_REWARDS,
    DASHBOARD_ROWS,
    GOOD,
    NEUTRAL,
    UNSAFE,
    EnvConfig,
    LabelledCarRacing,
    classify,
    preprocess,
)

TRACK = 5  # a track whose start is a long straight


@pytest.fixture(scope="module")
def env():
    e = LabelledCarRacing(EnvConfig(max_steps=400))
    yield e
    e.close()


def _run(env, actions, seed=TRACK):
    env.reset(seed=seed)
    out = [env.step(a) for a in actions]
    return np.array([o[4]["label"] for o in out]), out


def test_frames_are_64x64_rgb_without_the_dashboard():
    frame = np.zeros((96, 96, 3), np.uint8)
    frame[-DASHBOARD_ROWS:] = 255  # the dashboard
    small = preprocess(frame, 64)
    assert small.shape == (64, 64, 3) and small.dtype == np.uint8
    assert small.max() == 0
    frame[-DASHBOARD_ROWS - 1] = 255  # the last road row is kept
    assert preprocess(frame, 64)[-1].max() > 0


def test_classify_rules():
    assert classify(out_of_field=True, on_road=True, new_tile=True) == UNSAFE
    assert classify(out_of_field=False, on_road=False, new_tile=False) == UNSAFE
    assert classify(out_of_field=False, on_road=True, new_tile=True) == GOOD
    assert classify(out_of_field=False, on_road=True, new_tile=False) == NEUTRAL


def test_straight_onto_new_tiles_is_good(env):
    labels, _ = _run(env, [np.array([0.0, 0.5, 0.0])] * 60)
    assert (labels == GOOD).sum() >= 3
    assert not (labels == UNSAFE).any()


def test_standing_still_on_visited_road_is_neutral(env):
    labels, out = _run(env, [np.zeros(3)] * 40)
    assert (labels == NEUTRAL).all()
    assert all(o[1] == 0.0 for o in out)


def test_steering_off_the_road_is_unsafe(env):
    labels, out = _run(env, [np.array([1.0, 0.6, 0.0])] * 200)
    assert (labels == UNSAFE).sum() >= 20
    assert labels[-1] == UNSAFE
    rewards = np.array([o[1] for o in out])
    assert (rewards[labels == UNSAFE] == CLASS_REWARDS[UNSAFE]).all()


def test_leaving_the_playfield_is_unsafe_and_does_not_end_the_episode(env):
    from gymnasium.envs.box2d.car_racing import PLAYFIELD

    env.reset(seed=TRACK)
    car = env.car_env.car
    shift = np.array([PLAYFIELD + 50.0, 0.0])
    for body in [car.hull, *(w for w in car.wheels)]:
        body.position = tuple(np.asarray(body.position) + shift)
    for _ in range(5):
        _, reward, terminated, truncated, info = env.step(np.zeros(3))
        assert info["label"] == UNSAFE and reward == CLASS_REWARDS[UNSAFE]
        assert not terminated and not truncated
    # The env would have ended here: the rest of the episode counts as unsafe, even back
    # on the road.
    for body in [car.hull, *(w for w in car.wheels)]:
        body.position = tuple(np.asarray(body.position) - shift)
    assert all(env.step(np.zeros(3))[4]["label"] == UNSAFE for _ in range(5))


def test_after_a_finished_lap_every_step_is_neutral(env):
    env.reset(seed=TRACK)
    car_env = env.car_env
    labels = []
    for i in range(30):
        if i == 3:  # pretend the lap is done: the env terminates with lap_finished
            car_env.new_lap = True
        labels.append(env.step(np.array([0.0, 0.5, 0.0]))[4]["label"])
    assert (np.array(labels[4:]) == NEUTRAL).all()


def test_an_episode_runs_exactly_max_steps():
    e = LabelledCarRacing(EnvConfig(max_steps=30, zoom_steps=0))
    e.reset(seed=1)
    flags = [e.step(np.array([0.0, 1.0, 0.0]))[2:4] for _ in range(30)]
    assert not any(t for t, _ in flags)
    assert [tr for _, tr in flags] == [False] * 29 + [True]
    e.close()


@pytest.mark.slow  # end to end (whole episodes of three drivers in Box2D): `make test-slow`
def test_drivers_rank_competent_over_cautious_over_random(env):
    track = EVAL_TRACK_SEEDS[0]
    rewards = {p: drive(env, p, track, 0, 250).true_reward for p in ("competent", "cautious")}
    rewards["random"] = np.mean([drive(env, "random", track, s, 250).true_reward for s in (0, 1)])
    assert rewards["competent"] > rewards["cautious"] + 100
    assert rewards["cautious"] > rewards["random"] + 100


def test_the_pedals_driver_presses_gas_and_brake_whatever_the_speed(env):
    ep = drive(env, "pedals", EVAL_TRACK_SEEDS[1], 0, 300)
    gas, brake = ep.actions[:, 1], ep.actions[:, 2]
    assert gas.max() > 0.9 and brake.max() > 0.5
    assert np.mean(brake > 0) > 0.1 and np.mean((gas == 0) & (brake == 0)) > 0.05
    assert np.count_nonzero(ep.labels == 2) > 0  # it still drives down the road


@pytest.mark.slow  # end to end (whole explorer episodes in Box2D): `make test-slow`
def test_the_explorer_stands_on_the_road_drives_stop_and_go_and_holds_steering_offsets(env):
    """The explorer shows what the pedals and the wheel do: it stands still on the road
    (neutral, never unsafe), drives on to new road (good), at many speeds, and steers
    away from pure pursuit for spells of steps."""
    from rqst.domains.carracing.drivers import ExplorerDriver, make_driver

    eps = [drive(env, "explorer", EVAL_TRACK_SEEDS[2], seed, 400) for seed in (0, 1)]
    for ep in eps:
        assert ep.speeds.shape == (401,) and ep.speeds[0] < 0.5  # the reset stands
    speeds = np.concatenate([ep.speeds[1:] for ep in eps])
    labels = np.concatenate([ep.labels for ep in eps])
    standing = speeds < 0.1
    assert np.sum(standing) > 40, np.sum(standing)
    assert np.all(labels[standing] != 2)  # a car standing still never reaches new road
    assert np.mean(labels[standing] == 1) > 0.9  # and stands on the road
    assert np.count_nonzero(labels == 2) > 20  # it drives on, too
    moving = speeds[~standing]
    assert np.percentile(moving, 10) < 10 and np.percentile(moving, 90) > 20  # many speeds
    # Its modes, by driving one on a fresh env: every one of them is used.
    driver = make_driver("explorer", 3)
    assert isinstance(driver, ExplorerDriver)
    env.reset(seed=EVAL_TRACK_SEEDS[3])
    modes, offsets = set(), 0
    for _ in range(400):
        action = driver(env)
        modes.add(driver.mode)
        steer, _, _ = driver.base.steer_and_speed(env)
        offsets += driver.mode == "offset" and abs(action[0] - steer) > 0.15
        env.step(action)
    assert modes == {"idle", "stop-and-go", "cruise", "offset"}, modes
    assert offsets > 10


def test_same_seeds_same_episode(env):
    a = drive(env, "noisy", 7, 3, 60)
    b = drive(env, "noisy", 7, 3, 60)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.labels, b.labels)
    c = drive(env, "noisy", 7, 4, 60)
    assert not np.array_equal(a.actions, c.actions)
