"""PettingZoo ``ParallelEnv`` over the simulation core, for MARL users.

Each agent ``robot_i`` observes its informative graph padded to a fixed node count (lattice nodes
plus one temporary node per other robot) and acts by picking an index into its current node's
neighbour list (0 = stay). Robots broadcast position-only messages through the channel model, so
other robots appear in observations exactly as far as the radio lets them, and so do the frontiers
a robot presumes they saw (``InformativeGraph.presume_seen``: no utility). Rewards are the
paper's (``agent.reward``) with the privileged r_o term computed on the true map.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from agent.episode import Episode, EpisodeConfig
from agent.graph import K_ACTIONS, N_FEATURES, Observation
from agent.planners.greedy import GreedyPlanner
from agent.reward import RewardConfig, TeamReward
from world.lattice import Lattice
from world.maps import GridMap, generate_dungeon


def pad_observation(obs: Observation, max_nodes: int) -> dict[str, np.ndarray]:
    """Fixed-size arrays of an observation (what a batched network consumes)."""
    n = obs.n_nodes
    feats = np.zeros((max_nodes, N_FEATURES), np.float32)
    feats[:n] = obs.features
    mask = np.zeros(max_nodes, np.int8)
    mask[:n] = 1
    neigh = np.full((max_nodes, K_ACTIONS), -1, np.int64)
    neigh[:n] = obs.neighbours
    act = obs.neighbours[obs.current]
    action_mask = (act >= 0).astype(np.int8)
    return {"nodes": feats, "node_mask": mask, "neighbours": neigh, "current": np.int64(obs.current),
            "action_mask": action_mask}


class ExplorationEnv(ParallelEnv):
    metadata = {"name": "bwexplore_v0", "render_modes": []}

    def __init__(self, n_robots: int = 4, gmap: GridMap | None = None, config: EpisodeConfig | None = None,
                 reward: RewardConfig | None = None, new_map_each_reset: bool = False):
        self.n_robots = n_robots
        self.fixed_map = gmap
        self.new_map_each_reset = new_map_each_reset
        self.config = replace(config or EpisodeConfig(), n_robots=n_robots)
        self.reward_cfg = reward or RewardConfig()
        self.possible_agents = [f"robot_{i}" for i in range(n_robots)]
        self.agents: list[str] = []
        self._seed = 0
        probe = gmap or generate_dungeon(0)
        # up to two nodes a lattice square (``world.placement``: buildings), plus team mates outside the graph
        self.max_nodes = 2 * Lattice(probe.shape, probe.cell_size, self.config.world.node_spacing_m).n_squares + n_robots

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Space:
        m = self.max_nodes
        return spaces.Dict({
            "nodes": spaces.Box(-np.inf, np.inf, (m, N_FEATURES), np.float32),
            "node_mask": spaces.MultiBinary(m),
            "neighbours": spaces.Box(-1, m - 1, (m, K_ACTIONS), np.int64),
            "current": spaces.Box(0, m - 1, (), np.int64),
            "action_mask": spaces.MultiBinary(K_ACTIONS),
        })

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(K_ACTIONS)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed = int(seed)
        else:
            self._seed += 1
        gmap = self.fixed_map
        if gmap is None or self.new_map_each_reset:
            gmap = generate_dungeon(self._seed)
        self.episode = Episode(gmap, lambda i: GreedyPlanner(), replace(self.config, seed=self._seed))
        self.reward = TeamReward(self.reward_cfg, self.n_robots)
        self.agents = list(self.possible_agents)
        obs = {a: self._obs(i) for i, a in enumerate(self.agents)}
        return obs, {a: {} for a in self.agents}

    def _obs(self, i: int) -> dict[str, np.ndarray]:
        # the step's observation: the one the next step's message and decision use
        return pad_observation(self.episode.robots[i].observe(), self.max_nodes)

    def step(self, actions: dict[str, int]):
        ep, w = self.episode, self.episode.world

        def choose(ep, obs, latest) -> dict[int, int]:
            self.reward.before_move(w)
            out = {}
            for i, o in obs.items():
                acts = o.action_nodes()
                a = int(actions.get(self.possible_agents[i], 0))
                j = acts[a] if 0 <= a < len(acts) else acts[0]  # out-of-mask actions mean "stay"
                node = int(o.node_ids[j])
                out[i] = node if node >= 0 else int(o.node_ids[o.current])
            return out

        rec = ep.step(choose)
        rew = self.reward.after_move(w, rec)
        term = w.success
        trunc = (not term) and w.step_count >= self.config.world.max_steps
        agents = list(self.agents)
        obs = {a: self._obs(i) for i, a in enumerate(self.possible_agents) if a in agents}
        rewards = {a: float(rew[i]) for i, a in enumerate(self.possible_agents) if a in agents}
        terms = {a: bool(term) for a in agents}
        truncs = {a: bool(trunc) for a in agents}
        infos = {a: {"explored_rate": rec.explored_rate, "move": rec.report.reason[i]}
                 for i, a in enumerate(self.possible_agents) if a in agents}
        if term or trunc:
            self.agents = []
        return obs, rewards, terms, truncs, infos
