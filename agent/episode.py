"""In-process multi-robot episodes: the one step loop that sim, bench, the PettingZoo env, imitation
and SAC rollouts and the benchmarks all drive (the world server runs the same world-side phases
from ``world.core`` with robots behind Zenoh).

One decision step (see ``world.core`` for the world's side and ``agent.robot`` for the robot's):
  1. every live robot composes its message (from what it knew before this step's messages);
  2. the channel carries the messages (link model, simulated time), each decoded once;
  3. robots receive, build the step's one observation, and decide on it -- or a ``choose`` hook
     decides for them (an expert, a DAgger mix, a PettingZoo user's actions);
  4. the world moves robots; every live robot senses at its new node; ``on_step`` hooks run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from agent.graph import Observation
from agent.planners.base import Planner
from agent.robot import RobotAgent
from comms.link import LinkConfig
from comms.schema import RobotMessage
from world.core import StepRecord, WorldStep, summarize
from world.maps import GridMap
from world.world import WorldConfig

__all__ = ["Episode", "EpisodeConfig", "StepRecord", "Chooser"]


@dataclass(frozen=True)
class EpisodeConfig:
    n_robots: int = 4
    seed: int = 0
    world: WorldConfig = field(default_factory=WorldConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    decision_window_s: float = 1.0  # simulated time between publishing messages and deciding
    send_policy: str = "always"  # when vectors go out (agent.send_policy): always, or event:THRESH[:HEARTBEAT]


# (episode, robot -> this step's observation, robot -> newest message per team mate) -> robot -> lattice
# node; robots left out decide with their own planner.
Chooser = Callable[["Episode", dict[int, Observation], dict[int, list[RobotMessage]]], dict[int, int]]


class Episode:
    """A running episode; ``step()`` advances one decision step. See module docstring."""

    def __init__(self, gmap: GridMap, planner_factory: Callable[[int], Planner], config: EpisodeConfig,
                 on_step: Callable[["Episode", StepRecord], None] | None = None, batch_team: bool = True):
        self.gmap = gmap
        self.batch_team = batch_team  # one policy pass for the team (in-process only; same decisions)
        self.config = config
        self.core = WorldStep(gmap, config.n_robots, config.world, config.link, config.seed, config.decision_window_s)
        self.world, self.channel = self.core.world, self.core.channel
        spec = config.world.lattice_spec
        self.robots = [RobotAgent(i, config.n_robots, self.world.lattice, planner_factory(i), spec,
                                  seed=self.core.seeds.robot(i), send_policy=config.send_policy)
                       for i in range(config.n_robots)]
        self.on_step: list[Callable[[Episode, StepRecord], None]] = [on_step] if on_step else []
        self.history: list[StepRecord] = []
        self._sense(self.core.scans())

    def _sense(self, scans: dict) -> None:
        w = self.world
        for i, scan in scans.items():
            self.robots[i].sense(scan, w.nodes[i], w.step_count)

    @property
    def done(self) -> bool:
        return self.core.done

    def _prepare_team(self, alive: list[int]) -> None:
        """Planners that can work as a team in one process (``prepare_team``: the learned planner's
        one batched encoder pass) get every robot's observation of the step at once."""
        groups: dict = {}
        for i in alive:
            p = self.robots[i].planner
            if p.batches_team:
                groups.setdefault(type(p), []).append(i)
        for cls, idx in groups.items():
            cls.prepare_team([self.robots[i].planner for i in idx], [self.robots[i].observe() for i in idx])

    def step(self, choose: Chooser | None = None) -> StepRecord:
        alive = self.core.alive_robots()
        outgoing = {}
        for i in alive:
            msg = self.robots[i].compose()
            outgoing[i] = (msg.encode(), msg)
        delivered = self.core.deliver(outgoing)
        latest = {i: self.robots[i].receive([d.message for d in delivered.get(i, [])]) for i in alive}
        if self.batch_team:
            self._prepare_team(alive)  # builds each robot's observation (after receiving) and encodes them at once
        chosen = choose(self, {i: self.robots[i].observe() for i in alive}, latest) if choose else {}
        targets: list[int | None] = [None] * self.world.n_robots
        for i in alive:
            targets[i] = self.robots[i].follow(chosen[i]) if i in chosen else self.robots[i].decide(latest[i])
        rec, scans = self.core.move(targets)
        self._sense(scans)
        self.history.append(rec)
        for hook in self.on_step:
            hook(self, rec)
        return rec

    def run(self, progress: Callable[[int], None] | None = None, choose: Chooser | None = None) -> dict:
        while not self.done:
            self.step(choose)
            if progress:
                progress(self.world.step_count)
        return self.summary()

    def summary(self) -> dict:
        return summarize(self.core, [r.mean_planning_time_s() for r in self.robots],
                         [r.planner_events() for r in self.robots], planner=self.robots[0].planner.name)
