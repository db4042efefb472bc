"""Example messages: random ones for the fuzzer, typical ones for the size table and the bench.

Deterministic for a given ``random.Random``; no hypothesis here (tests have their own
strategies), so the fuzzer runs with the package's ordinary dependencies.
"""

from __future__ import annotations

import math
import random

import numpy as np

from .audit import plans_digest
from .messages import (
    MAX_SAMPLES_PER_FRAME,
    InputTrajectory,
    Message,
    Mode,
    Reason,
    TrajectoryFlags,
    VehicleState,
    VehicleStatus,
)
from .packing import quantize

__all__ = [
    "SEED_BOX",
    "SEED_NORM_MAX",
    "random_message",
    "typical_state",
    "typical_status",
    "typical_trajectory",
]

SEED_BOX = np.array([2.0, 2.0, 1.0])  # the seed scenario's [mu_bar, nu_bar, omega_bar]
SEED_NORM_MAX = 2.0  # the seed scenario's ||u|| bound


def _random_trajectory(rng: random.Random) -> InputTrajectory:
    count = rng.choice([0, 1, 2, 3, 5, 10, 30, rng.randint(0, MAX_SAMPLES_PER_FRAME)])
    period_ms = rng.choice([1000, 100, rng.randint(1, 0xFFFF)])
    start_ms = rng.randint(0, 0xFFFF_FFFF - max(count, 1) * period_ms)
    if count:
        next_ms = start_ms + rng.randint(1, count * period_ms)
    else:
        next_ms = start_ms
    inputs = np.array(
        [[rng.uniform(-1.0, 1.0) * b for b in SEED_BOX] for _ in range(count)]
    ).reshape(count, 3)
    return InputTrajectory(
        trajectory_id=rng.randint(1, 0xFFFF),
        start_ms=start_ms,
        period_ms=period_ms,
        next_trigger_ms=next_ms,
        flags=TrajectoryFlags(rng.randint(0, 3)),
        event_threshold_cm=rng.choice([0, 100, rng.randint(0, 0xFFFF)]),
        codes=quantize(inputs, SEED_BOX, SEED_NORM_MAX),
    )


def random_message(rng: random.Random) -> Message:
    """A valid message of a random type with random (valid) field values."""
    kind = rng.randrange(3)
    if kind == 0:
        return VehicleState(
            time_ms=rng.randint(0, 0xFFFF_FFFF),
            x_m=rng.uniform(-1e3, 1e3),
            y_m=rng.uniform(-1e3, 1e3),
            heading_rad=rng.uniform(-math.pi, math.pi),
            mode=rng.choice(list(Mode)),
            reason=rng.choice(list(Reason)),
            trajectory_id=rng.randint(0, 0xFFFF),
        )
    if kind == 1:
        return _random_trajectory(rng)
    return VehicleStatus(
        time_ms=rng.randint(0, 0xFFFF_FFFF),
        mode=rng.choice(list(Mode)),
        reason=rng.choice(list(Reason)),
        samples=rng.randint(0, 0xFFFF_FFFF),
        dry_samples=rng.randint(0, 0xFFFF_FFFF),
        refused_frames=rng.randint(0, 0xFFFF_FFFF),
        trajectories_accepted=rng.randint(0, 0xFFFF),
        trajectories_ignored=rng.randint(0, 0xFFFF),
    )


def typical_state() -> VehicleState:
    """A state from the middle of a seed run (every byte on the wire is used)."""
    return VehicleState(
        time_ms=12_000, x_m=-21.5, y_m=7.25, heading_rad=-0.31,
        mode=Mode.MPC, reason=Reason.TRIGGER, trajectory_id=9,
        run_id=0x5EED_0001, request_id=9, lead_ms=200,
        **VehicleState.current_fields((0.21, -0.08, 0.05), 0.03),
    )


def typical_status(audit: bool = True) -> VehicleStatus:
    """An end-of-run status of a seed run, with the vehicle's audit (its plans' digest) as an
    END status carries it; ``audit=False``: a status for another reason (LOCAL_ENTERED), whose
    audit fields are zero and cut."""
    if not audit:
        return VehicleStatus(
            time_ms=30_000, mode=Mode.LOCAL, reason=Reason.LOCAL_ENTERED, samples=30,
            dry_samples=0, refused_frames=0, trajectories_accepted=9, trajectories_ignored=0,
            run_id=0x5EED_0001)
    return VehicleStatus(
        time_ms=45_000, mode=Mode.LOCAL, reason=Reason.END, samples=45, dry_samples=0,
        refused_frames=0, trajectories_accepted=9, trajectories_ignored=0,
        run_id=0x5EED_0001, plans_accepted=9,
        plans_digest=plans_digest(bytes([i]) * 16 for i in range(1, 10)),
    )


def typical_trajectory(count: int) -> InputTrajectory:
    """A seed-scenario trajectory of ``count`` samples whose codes are all non-zero.

    Non-zero codes are the worst case for the wire size: trailing-zero truncation cannot cut
    anything, so sizes computed from these are upper bounds.
    """
    k = np.arange(count)
    inputs = np.column_stack(
        [1.2 + 0.5 * np.cos(0.3 * k), 0.6 * np.sin(0.3 * k) + 0.2, 0.3 * np.cos(0.2 * k) + 0.35]
    )
    codes = quantize(inputs, SEED_BOX, SEED_NORM_MAX)
    if 0 in codes:
        raise AssertionError("typical_trajectory must have non-zero codes")
    start_ms = 12_000
    return InputTrajectory(
        trajectory_id=9, start_ms=start_ms, period_ms=1000,
        next_trigger_ms=start_ms + max(count, 1) * 1000 if count else start_ms,
        flags=TrajectoryFlags.DUAL_MODE, event_threshold_cm=0, codes=codes,
        target_system=1, run_id=0x5EED_0001, request_id=9,
    )
