"""The world side of one decision step, written once for the in-process episode and the world server.

A step, in the order both drivers follow (robots are driven in between, in-process or over Zenoh):
  1. ``scans()``: every live robot gets its pose and scan (step 0 right after reset);
  2. robots compose messages; ``deliver(outgoing)`` hands them to the channel's link model at the
     world clock and returns what arrived by the decision time (``decision_window_s`` later);
  3. robots decide on what was delivered; ``move(targets)`` moves them (conflicts resolved, travel
     time on the clock), scans every live robot at its new node (the next step's phase 1), and
     drains the step's channel events into the returned record.
``summarize`` is the one run summary. Seeds for every random source of a run come from
``seeds_for``, so the two drivers cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comms.link import Channel, Delivery, LinkConfig
from comms.schema import RobotMessage
from world.maps import GridMap
from world.sensing import Scan
from world.world import MoveReport, World, WorldConfig


@dataclass(frozen=True)
class RunSeeds:
    """Every random stream of one run, derived from the run's seed in one place."""

    world: int  # start nodes
    channel: int  # loss, bursts, jitter
    robots: tuple[int, ...]  # per-robot planner randomness

    def robot(self, i: int) -> int:
        return self.robots[i]


def seeds_for(seed: int, n_robots: int) -> RunSeeds:
    return RunSeeds(world=seed, channel=seed + 7919, robots=tuple(seed * 1000 + i for i in range(n_robots)))


@dataclass(frozen=True)
class StepRecord:
    """What one step did: the world's answer to the team's targets."""

    step: int  # step count after the move
    nodes: list[int]
    report: MoveReport
    explored_rate: float
    new_cells: int  # team's newly explored cells (true free or wall) this step
    moves_xy: np.ndarray  # (N, 2) displacement of each robot, metres
    channel_events: list[dict]


class WorldStep:
    """True world + radio medium for one run; the drivers call the three phases in order."""

    def __init__(self, gmap: GridMap, n_robots: int, world: WorldConfig, link: LinkConfig, seed: int,
                 decision_window_s: float = 1.0):
        self.seeds = seeds_for(seed, n_robots)
        self.world = World(gmap, n_robots, world, self.seeds.world)
        self.channel = Channel(n_robots, link, seed=self.seeds.channel)
        self.link = self.channel.config
        self.decision_window_s = decision_window_s

    @property
    def n(self) -> int:
        return self.world.n_robots

    def alive_robots(self) -> list[int]:
        return [i for i in range(self.world.n_robots) if self.world.alive[i]]

    # ------------------------------------------------------------------ phase 1
    def scans(self) -> dict[int, Scan]:
        """Pose + scan of every live robot at the current step (this also grows the explored area)."""
        return {i: self.world.sense(i) for i in self.alive_robots()}

    # ------------------------------------------------------------------ phase 2
    def deliver(self, outgoing: dict[int, tuple[bytes, RobotMessage | None]]) -> dict[int, list[Delivery]]:
        """Broadcast each robot's encoded message (with its decoded form, when the caller has it)
        at the world clock; returns receiver -> deliveries that arrived by the decision time."""
        w, ch = self.world, self.channel
        t = w.clock_s
        ch.set_positions({i: tuple(w.node_xy[w.nodes[i]]) for i in self.alive_robots()})
        for i in sorted(outgoing):
            data, msg = outgoing[i]
            ch.send(i, data, t, msg)
        return ch.advance(t + self.decision_window_s)

    # ------------------------------------------------------------------ phase 3
    def move(self, targets: list[int | None]) -> tuple[StepRecord, dict[int, Scan]]:
        """Move, then scan at the new nodes; returns the step's record and the new scans."""
        w = self.world
        before = int(w.explored.sum())
        start = w.node_xy[w.nodes].copy()
        report = w.move(targets)
        scans = self.scans()
        new_cells = int(w.explored.sum()) - before
        w.note_sensed(new_cells, self.channel.in_flight())
        rec = StepRecord(w.step_count, list(w.nodes), report, w.explored_rate, new_cells,
                         w.node_xy[w.nodes] - start, self.channel.drain_events())
        return rec, scans

    def lose(self, i: int) -> None:
        """Robot i is gone (killed, or its liveliness lapsed): the world holds it, the radio skips it."""
        self.world.kill(i)
        self.channel.set_alive(i, False)

    def rejoin(self, i: int) -> None:
        """Robot i is back (a stall longer than the liveliness lease, a robot returning to contact):
        it rejoins where it stood, and the radio carries its traffic again."""
        self.world.revive(i)
        self.channel.set_alive(i, True)

    @property
    def done(self) -> bool:
        return self.world.done


def progress(core: WorldStep, missed_deadlines: int = 0) -> dict:
    """The few numbers a live progress line shows (the world server sends them with each step)."""
    m = core.channel.summary()
    return {"explored": round(core.world.explored_rate, 4), "delivered": m["delivered"],
            "dropped": sum(m["dropped"].values()), "missed": missed_deadlines}


def summarize(core: WorldStep, planning_time_s_per_robot: list[float], planner_events_per_robot: list[dict],
              **extra: object) -> dict:
    """The one run summary: world metrics, traffic per robot, trajectories, the link settings, and
    what each robot's planner counted (its rules' overrides: ``Planner.events``)."""
    w, ch = core.world, core.channel
    m = w.metrics()
    c = ch.counters
    m.update(
        robots=w.n_robots,
        threshold=w.config.threshold,
        max_steps=w.config.max_steps,
        planning_time_s_per_robot=[round(float(p), 6) for p in planning_time_s_per_robot],
        planner_events_per_robot=[dict(e) for e in planner_events_per_robot],
        upload_bytes=[k.upload_bytes for k in c],
        download_bytes=[k.download_bytes for k in c],
        messages=ch.summary(),
        messages_per_robot=[k.to_dict() for k in c],
        drops_per_robot=[sum(k.dropped.values()) for k in c],
        lost_robots=[i for i in range(w.n_robots) if not w.alive[i]],
        channel=core.link.describe(),
        trajectories=[list(map(int, t)) for t in w.trajectories],
        missed_deadlines=[0] * w.n_robots,  # in-process robots never miss; the world server counts its own
    )
    m.update(extra)
    return m
