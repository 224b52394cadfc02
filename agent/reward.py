"""The paper's per-step reward r = r_o + lambda + xi + r_f - r_c (DESIGN.md section 3).

Scales are configuration; the defaults keep each term of order 1 on the paper's maps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RewardConfig:
    observe_scale: float = 1 / 500.0  # r_o: unexplored true free cells around the new viewpoint
    momentum: float = 0.1  # lambda weight on (previous unit move . current unit move)
    team_scale: float = 1 / 1000.0  # xi: team's newly explored cells this step
    finish_bonus: float = 10.0  # r_f when the threshold is reached
    distance_scale: float = 1 / 20.0  # r_c per metre travelled


def step_rewards(cfg: RewardConfig, observed_cells: np.ndarray, prev_moves: np.ndarray, moves: np.ndarray,
                 team_new_cells: int, finished: bool) -> np.ndarray:
    """Per-robot rewards; ``moves`` and ``prev_moves`` are (N, 2) displacement vectors in metres."""
    def unit(v: np.ndarray) -> np.ndarray:
        n = np.linalg.norm(v, axis=1, keepdims=True)
        return np.where(n > 0, v / np.maximum(n, 1e-9), 0.0)

    r_o = cfg.observe_scale * observed_cells
    lam = cfg.momentum * (unit(prev_moves) * unit(moves)).sum(1)
    xi = cfg.team_scale * team_new_cells
    r_f = cfg.finish_bonus if finished else 0.0
    r_c = cfg.distance_scale * np.linalg.norm(moves, axis=1)
    return (r_o + lam + xi + r_f - r_c).astype(np.float32)


class TeamReward:
    """The reward of each step of an episode, computed the same way wherever one is needed (the
    PettingZoo env, SAC rollouts): call ``before_move`` in the step's choose hook (it returns the
    true-map utility, which the privileged critic also uses), then ``after_move`` with the record."""

    def __init__(self, cfg: RewardConfig, n_robots: int):
        self.cfg = cfg
        self.prev_moves = np.zeros((n_robots, 2))
        self.util: np.ndarray | None = None

    def before_move(self, world) -> np.ndarray:
        self.util = world.truth.utility(world.explored)
        return self.util

    def after_move(self, world, rec) -> np.ndarray:
        if self.util is None:
            raise RuntimeError("TeamReward.after_move without before_move in the same step")
        rew = step_rewards(self.cfg, self.util[np.array(world.nodes)], self.prev_moves, rec.moves_xy,
                           rec.new_cells, world.success)
        self.prev_moves, self.util = rec.moves_xy, None
        return rew
