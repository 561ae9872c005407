"""Driving a planned leg under the speed and turn limits: step counts and poses at dt = 1 s.

A leg's polyline is driven segment by segment: at each corner the robot turns in place by at
most ``turn_step`` rad per step (the last turning step already moves along the new heading),
then moves along the segment in equal steps of at most ``step`` m. The expert planner
schedules visits with :func:`travel_steps` and builds the trajectory with :func:`drive`; both
count the same steps, so a schedule's arrival times are those of its trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from datagen.roadmap import Leg
from schemas.geometry import wrap_angle

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LegMotion:
    """Step counts of driving one leg; used both to schedule and to build poses."""

    headings: FloatArray  # [K-1] heading of each segment
    move_steps: tuple[int, ...]  # steps per segment
    points: FloatArray  # [K, 2] waypoints


def leg_motion(leg: Leg, step: float) -> LegMotion:
    """The segments of ``leg`` (zero-length ones dropped) and their step counts.

    Args:
        leg: The planned leg.
        step: The longest step the robot takes (m), e.g. ``speed_fraction · d_max``.
    """
    pts = leg.waypoints
    delta = np.diff(pts, axis=0)
    lengths = np.hypot(delta[:, 0], delta[:, 1])
    keep = lengths > 1e-9
    headings = np.arctan2(delta[keep, 1], delta[keep, 0])
    steps = tuple(int(math.ceil(L / step - 1e-9)) for L in lengths[keep])
    pts = np.concatenate([pts[:1], pts[1:][keep]])
    return LegMotion(headings, steps, pts)


def turn_steps(dyaw: float, turn_step: float) -> int:
    """Steps to turn by ``dyaw`` at most ``turn_step`` rad a step, the last of which moves
    along the new heading."""
    return int(math.ceil(abs(dyaw) / turn_step - 1e-9))


def travel_steps(motion: LegMotion, yaw: float, turn_step: float) -> tuple[int, float]:
    """(steps, final yaw) of driving ``motion`` starting with heading ``yaw``."""
    total = 0
    for heading, n in zip(motion.headings, motion.move_steps, strict=True):
        turn = turn_steps(float(wrap_angle(heading - yaw)), turn_step)
        total += max(turn - 1, 0) + n
        yaw = float(heading)
    return total, yaw


def drive(motion: LegMotion, pose: FloatArray, turn_step: float) -> list[FloatArray]:
    """Poses after ``pose`` along ``motion``: turn in place where needed, then move."""
    out: list[FloatArray] = []
    yaw = float(pose[2])
    for k, (heading, n) in enumerate(zip(motion.headings, motion.move_steps, strict=True)):
        dyaw = float(wrap_angle(heading - yaw))
        turns = turn_steps(dyaw, turn_step)
        p0, p1 = motion.points[k], motion.points[k + 1]
        for m in range(1, turns):
            out.append(np.array([p0[0], p0[1], yaw + dyaw * m / turns]))
        for m in range(1, n + 1):
            p = p0 + (p1 - p0) * (m / n)
            out.append(np.array([p[0], p[1], heading]))
        yaw = float(heading)
    return out
