"""The paper's scenarios (section V) with coordinates of our choosing (the paper gives none).

Common: t_a = 0, t_b = 1, t_I = 3, n = 10 observations on (0, 1), θ_f = 10,
θ_v = 30, τ = 11. Lanes are 3.5 m wide; the agent drives along +x.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tubecast.schemas import BernsteinTrajectory, Intention, Observation

T_B, T_I, N_OBS = 1.0, 3.0, 10


@dataclass(frozen=True)
class Scenario:
    """One experiment: the obstacle's truth, its noise, its intention and two candidates."""

    name: str
    title: str
    delta: float
    truth: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    """t → (positions (n, 2), velocities (n, 2)) of the real obstacle."""
    noise_position: tuple[float, float]
    noise_velocity: tuple[float, float]
    intention: Intention
    candidates: tuple[BernsteinTrajectory, BernsteinTrajectory]
    expected_safe: tuple[bool, bool]
    seed: int

    def observations(self, obstacle: str | None = None) -> list[Observation]:
        """The noisy measurements the simulated sensor publishes (fixed seed)."""
        rng = np.random.default_rng(self.seed)
        t = np.linspace(0.0, T_B, N_OBS)
        pos, vel = self.truth(t)
        sp, sv = np.sqrt(self.noise_position), np.sqrt(self.noise_velocity)
        pos = pos + rng.normal(size=pos.shape) * sp
        vel = vel + rng.normal(size=vel.shape) * sv
        return [
            Observation(
                obstacle=obstacle or self.name,
                t=float(t[i]),
                position=tuple(pos[i]),
                velocity=tuple(vel[i]),
                position_variance=self.noise_position,
                velocity_variance=self.noise_velocity,
            )
            for i in range(N_OBS)
        ]


def _merging_truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # overtakes in the left lane at 16 m/s, then merges into the agent's lane (y = 0)
    x = 2.0 + 16.0 * t
    y = 3.5 - 3.5 * np.clip((t - 0.6) / 2.4, 0, 1) ** 2
    vy = -3.5 * 2 * np.clip((t - 0.6) / 2.4, 0, 1) / 2.4
    return np.c_[x, y], np.c_[np.full_like(t, 16.0), vy]


def _crossing_truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # crosses the agent's road from y = −12 to +12 at x = 20, 8 m/s
    y = -16.0 + 8.0 * t
    return np.c_[np.full_like(t, 20.0), y], np.c_[np.zeros_like(t), np.full_like(t, 8.0)]


MERGING = Scenario(
    name="merging",
    title="Merging with speed adjustment",
    delta=2.0,
    truth=_merging_truth,
    noise_position=(0.25, 0.01),
    noise_velocity=(0.25, 0.01),
    intention=Intention(
        obstacle="merging",
        t=T_I,
        position=(50.0, 0.0),
        velocity=(16.0, 0.0),
        position_variance=(1.0, 0.0625),
        velocity_variance=(1.0, 0.0625),
    ),
    candidates=(
        # the agent is at x = 10 m doing 14 m/s at t_b
        BernsteinTrajectory(
            name="constant speed", t0=T_B, t1=T_I, control_points=[(10.0, 0.0), (38.0, 0.0)]
        ),
        BernsteinTrajectory(
            name="slow down",
            t0=T_B,
            t1=T_I,
            control_points=[(10.0, 0.0), (10.0 + 14.0 * 2 / 3, 0.0), (20.0, 0.0), (22.0, 0.0)],
        ),
    ),
    expected_safe=(False, True),
    seed=2019,
)

CROSSING = Scenario(
    name="crossing",
    title="Perpendicular crossing with path re-planning",
    delta=5.0,
    truth=_crossing_truth,
    noise_position=(1.0, 1.0),
    noise_velocity=(4.0, 4.0),
    intention=Intention(
        obstacle="crossing",
        t=T_I,
        position=(20.0, 8.0),
        velocity=(0.0, 8.0),
        position_variance=(4.0, 4.0),
        velocity_variance=(16.0, 16.0),
    ),
    candidates=(
        # the agent is at x = 15 m doing 6 m/s at t_b, just short of the crossing
        BernsteinTrajectory(
            name="hold course",
            t0=T_B,
            t1=T_I,
            control_points=[(15.0, 0.0), (21.0, 0.0), (27.0, 0.0)],
        ),
        # re-planned: turn left and keep ahead of the crossing obstacle
        BernsteinTrajectory(
            name="re-plan", t0=T_B, t1=T_I, control_points=[(15.0, 0.0), (18.0, 12.0), (20.0, 23.0)]
        ),
    ),
    expected_safe=(False, True),
    seed=1904,
)

SCENARIOS = {s.name: s for s in (MERGING, CROSSING)}
