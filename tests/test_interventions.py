"""An intervention re-centres the car: the policy's next action must be chosen from the
re-centred car, its sensors must not fire on the teleport, and one crash is one intervention."""

import numpy as np

from gefu_sim.env.driving import GefuDrivingEnv

ZERO = np.zeros(1, np.float32)


def _first_intervention(env, steps: int = 200):
    """Drive zero steering until the first intervention; (its obs, its info, per-step DVS totals)."""
    totals = []
    for _ in range(steps):
        obs, _, _, _, info = env.step(ZERO)
        totals.append(int(obs["dvs"].astype(np.int64).sum()))
        if info["intervention"]:
            return obs, info, totals
    raise AssertionError("zero steering never needed an intervention")


def test_the_next_action_is_chosen_from_the_recentred_car():
    env = GefuDrivingEnv(scenario="day", intervention_offset_m=1.0, sensors=False)
    env.reset(seed=100)
    _, info, _ = _first_intervention(env)
    assert abs(info["lateral_offset_m"]) > 1.0 and info["departure"] == "offset"  # the step's outcome, scored
    # what the policy reads is the re-centred car's: the old code returned the offset-1 m state
    assert abs(float(info["state"][0])) < 1e-6 and abs(info["heading_error_rad"]) < 1e-6
    np.testing.assert_array_equal(info["expert_action"], env.expert_action())


def test_the_dvs_does_not_fire_on_the_teleport():
    env = GefuDrivingEnv(scenario="day", intervention_offset_m=1.0)
    env.reset(seed=100)
    obs, _, totals = _first_intervention(env)
    assert not obs["dvs"].any()  # the DVS restarts on the new view, as at an episode's start
    assert obs["aps"].any()
    after = [int(env.step(ZERO)[0]["dvs"].astype(np.int64).sum()) for _ in range(2)]
    # a 1 m jump within one sub-step fired 4-6x a step's usual events before
    assert max(after) < 2 * np.median(totals[5:-1]), (after, np.median(totals[5:-1]))


def test_one_crash_is_one_intervention():
    env = GefuDrivingEnv(scenario="day", intervention_offset_m=1.0, sensors=False)
    env.reset(seed=100)
    ego, lane, s = env.inner.vehicle, env.route.lane, env.route.s
    others = [v for v in env.inner.road.vehicles if v is not ego]
    other = others[0]  # beside the ego, in the next lane, where the ego is drifting
    other.position = np.asarray(lane.position(s + 2.0, -3.5))
    other.heading, other.speed, other.target_speed = lane.heading_at(s + 2.0), ego.speed, ego.speed
    for v in others[1:]:
        v.position = v.position + 1000.0
    ego.position, ego.heading = np.asarray(lane.position(s, -0.9)), lane.heading_at(s) - 0.17
    departures = [env.step(ZERO)[4]["departure"] for _ in range(6)]
    # highway-env keeps the collision's impact for the next sub-step: it crashed the car again
    assert departures[0] == "crash" and env.interventions == 1, departures


def test_a_recording_recentred_by_collect_has_no_teleport_burst():
    """`gefu-sim collect` calls recenter() itself (no intervention mode): the DVS restarts there too."""
    env = GefuDrivingEnv(scenario="day")
    env.reset(seed=100)
    totals = [int(env.step(ZERO)[0]["dvs"].astype(np.int64).sum()) for _ in range(10)]
    ego, lane, s = env.inner.vehicle, env.route.lane, env.route.s
    ego.position = np.asarray(lane.position(s, 1.0))  # off the centre, as before a re-centring
    for _ in range(5):
        env.step(ZERO)
    env.recenter()
    after = int(env.step(ZERO)[0]["dvs"].astype(np.int64).sum())
    assert after < 2 * np.median(totals[3:]), (after, totals)


def test_the_rollout_clears_what_a_policy_keeps_of_a_recentred_car():
    """A K-frame model's older frames and a time surface would carry the pre-intervention view
    into the re-centred car's first steps: the rollout tells the policy to forget them."""
    from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
    from gefu_sim.policies.base import StraightPolicy

    class Forgetful(StraightPolicy):
        cleared: list = []

        def clear(self, i: int) -> None:
            self.cleared.append(i)

    policy = Forgetful()
    r = evaluate_closed_loop(policy, ["day"], episodes=1, seconds=8, n_envs=1, out_dir=None, progress=False)
    interventions = r["per_episode"][0]["interventions"]
    assert interventions >= 1 and len(policy.cleared) == interventions and set(policy.cleared) == {0}


def test_a_rear_end_crash_is_one_intervention():
    """Re-centred at the same place, the ego was put back into the car it had hit, which stood
    there crashed: 59 interventions in 60 steps. That car is taken off the road."""
    env = GefuDrivingEnv(scenario="day", intervention_offset_m=1.0, sensors=False)
    _, info = env.reset(seed=100)
    ego, lane, s = env.inner.vehicle, env.route.lane, env.route.s
    others = [v for v in env.inner.road.vehicles if v is not ego]
    ahead = others[0]  # slower, just ahead in the ego's lane
    ahead.position = np.asarray(lane.position(s + 6.0, 0.0))
    ahead.heading, ahead.speed, ahead.target_speed = lane.heading_at(s + 6.0), ego.speed / 2, ego.speed / 2
    for v in others[1:]:
        v.position = v.position + 1000.0
    departures = []
    for _ in range(60):
        _, _, _, _, info = env.step(info["expert_action"])
        departures.append(info["departure"])
    assert departures.count("crash") == 1 and env.interventions == 1, departures
    assert ahead not in env.inner.road.vehicles
