"""The stage machine of appendix D.3 on scripted facts, the team reward, and the E.3 expert's rules."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from wtfg.tasks.pressure_plate.expert import DOOR, GOAL, PLATE_LEFT, PLATE_RIGHT, assign
from wtfg.tasks.pressure_plate.stage import (
    COMPLETION_BONUS,
    GOAL_REWARD,
    HOLD_REWARD,
    TIME_PENALTY,
    StageMachine,
    StepFacts,
    team_reward,
)


def facts(on_left=(0, 0, 0), on_right=(0, 0, 0), crossed=(0, 0, 0), at_goal=(0, 0, 0)):
    return StepFacts(*(np.array(a, dtype=bool) for a in (on_left, on_right, crossed, at_goal)))


def test_stage_0_to_1_needs_the_left_plate_pressed_and_every_other_robot_across():
    m = StageMachine(3)
    assert m.update(facts(on_left=(1, 0, 0), crossed=(0, 1, 0)), 1) == 0  # robot 2 still left
    assert m.update(facts(crossed=(0, 1, 1)), 2) == 0  # nobody on the left plate
    assert m.update(facts(on_left=(0, 1, 0), crossed=(0, 0, 1)), 3) == 0  # robot 1 presses, robot 0 not across
    assert m.update(facts(on_left=(1, 0, 0), crossed=(0, 1, 1)), 4) == 1
    assert m.left_robot == 0 and m.entered_at == [4, -1, -1]


def test_stage_1_to_2_needs_the_right_plate_pressed_and_the_left_plate_robot_across():
    m = StageMachine(3)
    m.update(facts(on_left=(0, 0, 1), crossed=(1, 1, 0)), 1)
    assert m.stage == 1 and m.left_robot == 2
    assert m.update(facts(crossed=(1, 1, 1)), 2) == 1  # across, but the right plate was never pressed
    m2 = StageMachine(3)
    m2.update(facts(on_left=(0, 0, 1), crossed=(1, 1, 0)), 1)
    assert m2.update(facts(on_right=(1, 0, 0), crossed=(1, 1, 0)), 2) == 1  # pressed, not across yet
    assert m2.update(facts(crossed=(1, 1, 1)), 3) == 2  # pressed earlier in stage 1, now across
    assert m2.update(facts(crossed=(1, 1, 1), at_goal=(1, 1, 0)), 4) == 2
    assert m2.update(facts(crossed=(1, 1, 1), at_goal=(1, 1, 1)), 5) == 3
    assert m2.entered_at == [1, 3, 5] and m2.fraction == 1.0


def test_the_stage_machine_never_skips_a_stage():
    """Everything true at once moves one stage per step; random facts never jump or go back."""
    m = StageMachine(2)
    everything = facts((1, 1), (1, 1), (1, 1), (1, 1))
    assert [m.update(StepFacts(np.array([True, False]), np.array([True, True]), np.array([False, True]),
                               np.array([True, True])), 1)] == [1]
    assert [m.update(everything, t) for t in (2, 3, 4)] == [2, 3, 3]
    rng = np.random.default_rng(0)
    for _ in range(200):
        m = StageMachine(3)
        prev = 0
        for t in range(30):
            f = StepFacts(*(rng.random(3) < 0.5 for _ in range(4)))
            s = m.update(f, t)
            assert s - prev in (0, 1)
            prev = s


def test_one_robot_reaches_stage_1_but_can_never_have_the_door_held_for_it():
    m = StageMachine(1)
    assert m.update(StepFacts(np.array([True]), np.array([False]), np.array([False]), np.array([False])), 1) == 1
    assert m.update(StepFacts(np.array([False]), np.array([False]), np.array([True]), np.array([False])), 2) == 1


def test_bad_facts_are_rejected():
    with pytest.raises(ValueError, match="one entry per robot"):
        StageMachine(3).update(facts(on_left=(1, 0)), 1)
    with pytest.raises(ValueError, match="at least one robot"):
        StageMachine(0)


def test_team_reward_terms():
    f = facts(on_left=(1, 0, 0), on_right=(0, 1, 0))
    assert team_reward(0, f, 0) == pytest.approx(TIME_PENALTY + HOLD_REWARD)  # stage 0: the left plate pays
    assert team_reward(1, f, 0) == pytest.approx(TIME_PENALTY + HOLD_REWARD)  # stage 1: the right plate pays
    assert team_reward(2, f, 0) == pytest.approx(TIME_PENALTY)
    assert team_reward(2, facts(at_goal=(1, 1, 0)), 2) == pytest.approx(TIME_PENALTY + 2 * GOAL_REWARD)
    assert team_reward(2, facts(at_goal=(1, 1, 1)), 1) == pytest.approx(TIME_PENALTY + GOAL_REWARD + COMPLETION_BONUS)


def test_the_paper_pays_every_pressing_robot_the_budget_one_robot_for_a_few_steps():
    two = facts(on_left=(1, 1, 0))
    assert team_reward(0, two, 0) == pytest.approx(TIME_PENALTY + 2 * HOLD_REWARD)  # the paper: per robot
    assert team_reward(0, two, 0, hold_steps=20, held=0) == pytest.approx(TIME_PENALTY + HOLD_REWARD)
    assert team_reward(0, two, 0, hold_steps=20, held=19) == pytest.approx(TIME_PENALTY + HOLD_REWARD)
    assert team_reward(0, two, 0, hold_steps=20, held=20) == pytest.approx(TIME_PENALTY)  # budget spent
    assert team_reward(0, two, 0, hold_steps=0) == pytest.approx(TIME_PENALTY)
    assert team_reward(1, two, 0, hold_steps=20) == pytest.approx(TIME_PENALTY)  # stage 1 asks for the right plate
    with pytest.raises(ValueError, match="hold_steps"):
        team_reward(0, two, 0, hold_steps=-2)


# -- the expert (appendix E.3) on constructed states -----------------------------------------

PL, PR = np.array([-1.0, 1.0]), np.array([1.0, -1.0])


def test_expert_all_right_everyone_to_the_goal():
    pos = [[0.5, 0.0], [1.0, -1.0], [1.5, 1.0]]
    assert list(assign(pos, PL, PR, [False, True, False])) == [GOAL] * 3
    assert list(assign(pos, PL, PR, [False] * 3)) == [GOAL] * 3


def test_expert_all_left_door_closed_the_closest_holds_the_left_plate_the_others_go_to_the_door():
    pos = [[-1.5, -1.0], [-0.9, 0.7], [-0.3, 0.0]]
    assert list(assign(pos, PL, PR, [False] * 3)) == [DOOR, PLATE_LEFT, DOOR]


def test_expert_all_left_door_open():
    # held open by the robot the rule puts on the left plate: that press is what opens the door, it keeps holding
    pos = [[-1.5, -1.0], [-1.0, 1.0], [-0.3, 0.0]]
    assert list(assign(pos, PL, PR, [False, True, False])) == [DOOR, PLATE_LEFT, DOOR]
    # held open by another robot too (two on the left plate): everyone goes through the door
    pos = [[-1.05, 1.0], [-1.0, 1.0], [-0.3, 0.0]]
    assert list(assign(pos, PL, PR, [True, True, False])) == [DOOR, DOOR, DOOR]


def test_expert_mixed_door_closed():
    pos = [[-1.2, 1.1], [0.6, -0.6], [1.7, 1.5], [-0.5, -1.0]]
    # right: robot 1 is closest to the right plate; left: robot 0 is closest to the left plate
    assert list(assign(pos, PL, PR, [False] * 4)) == [PLATE_LEFT, PLATE_RIGHT, GOAL, DOOR]
    # the left holder presses (the door is open because of it alone): nothing changes
    pos[0] = list(PL)
    assert list(assign(pos, PL, PR, [True, False, False, False])) == [PLATE_LEFT, PLATE_RIGHT, GOAL, DOOR]


def test_expert_mixed_door_open_from_the_right_the_left_robots_cross():
    pos = [[-1.0, 1.0], list(PR), [1.7, 1.5], [-0.5, -1.0]]
    assert list(assign(pos, PL, PR, [True, True, False, False])) == [DOOR, PLATE_RIGHT, GOAL, DOOR]
    assert list(assign(pos, PL, PR, [False, True, False, False])) == [DOOR, PLATE_RIGHT, GOAL, DOOR]


def test_expert_rules_against_an_independent_enumeration():
    """Brute force over small random states: the labels follow E.3 stated role by role."""
    rng = np.random.default_rng(1)
    for n, _ in itertools.product(range(1, 6), range(60)):
        pos = rng.uniform(-2, 2, (n, 2))
        pressing = rng.random(n) < 0.3
        lab = assign(pos, PL, PR, pressing)
        right = pos[:, 0] > 0
        assert (lab[right] != DOOR).all() and (lab[right] != PLATE_LEFT).all()
        assert (lab[~right] != GOAL).all() and (lab[~right] != PLATE_RIGHT).all()
        if right.all():
            assert (lab == GOAL).all()
            continue
        if right.any():
            r = np.flatnonzero(right)
            assert (lab == PLATE_RIGHT).sum() == 1
            assert np.linalg.norm(pos[lab == PLATE_RIGHT][0] - PR) == pytest.approx(
                np.linalg.norm(pos[r] - PR, axis=1).min())
        else:
            assert (lab == PLATE_RIGHT).sum() == 0
        left = np.flatnonzero(~right)
        holder = left[np.argmin(np.linalg.norm(pos[left] - PL, axis=1))]
        open_by_others = np.delete(pressing, holder).any()
        assert (lab == PLATE_LEFT).sum() == (0 if open_by_others else 1)
        if not open_by_others:
            assert lab[holder] == PLATE_LEFT


def test_expert_rejects_mismatched_inputs():
    with pytest.raises(ValueError, match="pressing"):
        assign([[0.0, 0.0], [1.0, 0.0]], PL, PR, [False])
