"""In-process multi-robot episodes: the simulation core that training, tests, benchmarks and the
distributed runtime's equivalence check all share.

One decision step, in the order the distributed runtime follows:
  1. each robot gets its scan and pose (already done for step 0 at reset);
  2. robots compose messages; the channel carries them (link model, simulated time);
  3. robots decide on what was delivered by the decision deadline;
  4. the world moves robots (conflicts resolved, travel time on the clock) and scans again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable


from agent.planners.base import Planner
from agent.robot import RobotAgent
from comms.link import Channel, LinkConfig
from comms.schema import decode_message
from world.maps import GridMap
from world.world import MoveReport, World, WorldConfig


@dataclass
class EpisodeConfig:
    n_robots: int = 4
    seed: int = 0
    world: WorldConfig = field(default_factory=WorldConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    decision_window_s: float = 1.0  # simulated time between publishing messages and deciding


@dataclass
class StepRecord:
    step: int
    nodes: list[int]
    report: MoveReport
    explored_rate: float
    channel_events: list[dict]


class Episode:
    """A running episode; ``step()`` advances one decision step. See module docstring."""

    def __init__(self, gmap: GridMap, planner_factory: Callable[[int], Planner], config: EpisodeConfig,
                 on_step: Callable[["Episode", StepRecord], None] | None = None):
        self.gmap = gmap
        self.config = config
        self.world = World(gmap, config.n_robots, config.world, config.seed)
        self.channel = Channel(config.n_robots, config.link, seed=config.seed + 7919)
        self.robots = [
            RobotAgent(i, config.n_robots, self.world.lattice, planner_factory(i),
                       config.world.utility_radius_m, seed=config.seed * 1000 + i)
            for i in range(config.n_robots)
        ]
        self.on_step = on_step
        self.history: list[StepRecord] = []
        for i, r in enumerate(self.robots):
            r.sense(self.world.sense(i), self.world.nodes[i], 0)

    @property
    def done(self) -> bool:
        return self.world.done

    def exchange(self) -> dict[int, list]:
        """Phase 1 of a step: robots compose and broadcast; the channel delivers by the deadline.
        Returns receiver -> decoded messages."""
        w, ch = self.world, self.channel
        t = w.clock_s
        alive = [i for i in range(w.n_robots) if w.alive[i]]
        ch.set_positions({i: tuple(w.node_xy[w.nodes[i]]) for i in alive})
        for i in alive:
            ch.send(i, self.robots[i].compose().encode(), t)
        delivered = ch.advance(t + self.config.decision_window_s)
        inboxes: dict[int, list] = {}
        for i in alive:
            # the channel delivers only messages it decoded and validated
            inboxes[i] = [decode_message(data) for data in delivered.get(i, [])]
        return inboxes

    def advance(self, targets: list[int | None]) -> StepRecord:
        """Phase 2: the world moves robots to their waypoints, then every live robot senses."""
        w = self.world
        report = w.move(targets)
        for i in range(w.n_robots):
            if w.alive[i]:
                self.robots[i].sense(w.sense(i), w.nodes[i], w.step_count)
        rec = StepRecord(w.step_count, list(w.nodes), report, w.explored_rate, self.channel.drain_events())
        self.history.append(rec)
        if self.on_step is not None:
            self.on_step(self, rec)
        return rec

    def step(self) -> StepRecord:
        inboxes = self.exchange()
        targets: list[int | None] = [None] * self.world.n_robots
        for i, inbox in inboxes.items():
            targets[i] = self.robots[i].decide(inbox)
        return self.advance(targets)

    def run(self, progress: Callable[[int], None] | None = None) -> dict:
        while not self.done:
            self.step()
            if progress:
                progress(self.world.step_count)
        return self.summary()

    def summary(self) -> dict:
        m = self.world.metrics()
        c = self.channel.counters
        m.update(
            robots=self.config.n_robots,
            planner=getattr(self.robots[0].planner, "name", "?"),
            threshold=self.config.world.threshold,
            planning_time_s_per_robot=[round(r.planning_time_s / max(r.decisions, 1), 6) for r in self.robots],
            upload_bytes=[k.upload_bytes for k in c],
            download_bytes=[k.download_bytes for k in c],
            messages=self.channel.summary(),
            lost_robots=[i for i in range(self.config.n_robots) if not self.world.alive[i]],
            channel=self.config.link.describe(),
            trajectories=[list(map(int, t)) for t in self.world.trajectories],
        )
        return m


def run_episode(gmap: GridMap, planner_factory: Callable[[int], Planner], config: EpisodeConfig) -> dict:
    return Episode(gmap, planner_factory, config).run()
