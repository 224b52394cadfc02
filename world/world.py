"""The world: true map, robot poses and motion, sensing, the episode clock, termination, metrics.

It never sees a belief. The team's explored area is tracked from the scans the world itself hands
out: a robot's belief is exactly the union of its scans, so the union of scans is the union of
beliefs. Both the in-process episode runner and the distributed world server drive this class.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from comms.spec import check_fields, opt
from world.geometry import ray_table, segment_free, visible_cells_from
from world.lattice import Lattice, LatticeSpec, node_free_mask
from world.maps import GridMap, MapError
from world.placement import place_nodes
from world.sensing import RangeSensor, Scan
from world.truth import TruthGraph

WORLD_VERSION = 6  # 2: nodes placed on the map (world.placement), theta of the explorable area, idle teams end;
# 3: only edges the sensor can see join the graph, door jambs under half wall given back;
# 4: jambs only beside a wall that stays (pillars kept), the team seeded from the start square's node;
# 5: start nodes in straight sight of the start cell first (``start_nodes``);
# 6: a node joins only where it and the node it joins see each other (``world.placement._sees``)
MAX_NODE_ID = 65535  # messages carry a node id as u16
IDLE_STEPS_DONE = 3  # steps in which every live robot chose to stay and nothing new was seen: the team is done


@dataclass(frozen=True)
class WorldConfig:
    sensor_range_m: float = 20.0
    node_spacing_m: float = 4.0
    utility_radius_m: float = 16.0  # 0.8 x sensor range
    speed_mps: float = 1.0  # travel speed for the simulated clock
    threshold: float = opt(0.95, flag="--threshold", lo=0, lo_open=True, hi=1,
                           help="Explored rate theta in (0, 1] (of the explorable area) at which the episode succeeds.")
    max_steps: int = opt(128, flag="--max-steps", lo=1, help="Decision steps before the episode is cut off (>= 1).")

    def __post_init__(self) -> None:
        check_fields(self)

    @property
    def lattice_spec(self) -> LatticeSpec:
        return LatticeSpec(self.node_spacing_m, self.utility_radius_m)


def placed_lattice(gmap: GridMap, spacing_m: float, sensor_range_m: float) -> Lattice:
    """The map's lattice with its nodes placed on free cells (``world.placement``), cached per map."""
    import hashlib

    content = hashlib.sha1(np.packbits(gmap.occupied).tobytes() + np.packbits(gmap.start_mask).tobytes()).hexdigest()
    key = (spacing_m, sensor_range_m, content)  # a map edited in place is placed anew
    cache = gmap.__dict__.setdefault("_placed_lattices", {})
    if key not in cache:
        plain = Lattice(gmap.shape, gmap.cell_size, spacing_m)
        cells = place_nodes(gmap.occupied, gmap.start_free_cell(), plain, sensor_range_m)
        cache[key] = Lattice.placed(gmap.shape, gmap.cell_size, spacing_m, cells)
    return cache[key]


@dataclass
class MoveReport:
    """What happened to each robot's requested waypoint in one step."""

    requested: list[int]
    granted: list[int]
    reason: list[str]  # "ok", "conflict", "invalid", "hold", "lost"
    step_distance_m: list[float]
    step_time_s: float


@dataclass
class World:
    gmap: GridMap
    n_robots: int
    config: WorldConfig = field(default_factory=WorldConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_robots < 1:
            raise ValueError("need at least one robot")
        self.lattice = placed_lattice(self.gmap, self.config.node_spacing_m, self.config.sensor_range_m)
        if self.lattice.n_nodes > MAX_NODE_ID + 1:
            raise MapError(f"{self.gmap.name}: {self.lattice.n_nodes} waypoints exceed the message format's "
                           f"{MAX_NODE_ID + 1} node ids (a map over about 700 m a side at 4 m spacing): "
                           "use a larger node spacing or split the map")
        self.sensor = RangeSensor(self.config.sensor_range_m, self.gmap.cell_size)
        self.node_cells = self.lattice.node_cells()
        self.node_xy = self.lattice.node_xy()
        self.neighbours = self.lattice.neighbour_table()
        self._truth: TruthGraph | None = None
        self._explorable: np.ndarray | None = None
        self.grid = self.gmap.grid
        self.reset(self.seed)

    # ---------------------------------------------------------------- episode
    def reset(self, seed: int) -> None:
        self.seed = seed
        self.nodes = self.start_nodes(seed)
        self.distance_m = np.zeros(self.n_robots)
        self.trajectories: list[list[int]] = [[n] for n in self.nodes]
        self.alive = np.ones(self.n_robots, bool)
        self.explored = np.zeros(self.gmap.shape, bool)  # cells some scan saw free (so truly free)
        self._explored_count = 0  # explored.sum(), kept up to date by sense()
        self.step_count = 0
        self.clock_s = 0.0
        self.idle_steps = 0  # consecutive steps in which every live robot chose to stay and nothing new was seen
        self._idle_pending = False  # this step's robots all chose to stay (``move``), settled by ``note_sensed``

    def start_nodes(self, seed: int) -> list[int]:
        """Distinct free lattice nodes nearest the start region, connected on the true map.

        A 5 m start region holds only one or two 4 m lattice nodes, so robots take the nodes
        nearest its centre; the seed picks which of the closest ones each robot gets. Nodes in
        straight sight of the start cell come first: a start region that straddles a wall (a
        start beside an office's door) once put one robot in the corridor and three in a room
        whose door they could never see from inside (the edge through it is free, but its cells
        lie in the shadow of the jamb from the room's side), so three robots stayed all episode.
        """
        free = node_free_mask(self.grid, self.node_cells)
        centre = np.array(self.gmap.start_center_cell())
        d = np.linalg.norm(self.node_cells - centre, axis=1)
        if not free.any():
            raise MapError(f"{self.gmap.name}: no free waypoint on the map")
        # the start square's node: ``place_nodes`` joined the graph from it, and it sees the start cell
        square = self.lattice.square_at(self.gmap.start_free_cell())
        seed_node = square if free[square] else int(np.argmin(np.where(free, d, np.inf)))
        ok = free & self.truth.component(seed_node)
        sr, sc = self.gmap.start_free_cell()
        nearest = [int(i) for i in np.argsort(d, kind="stable") if ok[i]]
        in_sight = [segment_free(self.grid, int(self.node_cells[i][0]), int(self.node_cells[i][1]), sr, sc)
                    for i in nearest]
        seen = [i for i, s in zip(nearest, in_sight) if s]
        order = seen if len(seen) >= self.n_robots else seen + [i for i, s in zip(nearest, in_sight) if not s]
        if len(order) < self.n_robots:
            raise MapError(
                f"{self.gmap.name}: only {len(order)} free waypoints connected to the start region, "
                f"cannot place {self.n_robots} robots"
            )
        pool = order[: max(self.n_robots, int(np.ceil(1.5 * self.n_robots)))]
        rng = np.random.default_rng(seed)
        picked = rng.choice(len(pool), self.n_robots, replace=False)
        return [pool[i] for i in sorted(picked)]

    @property
    def truth(self) -> TruthGraph:
        if self._truth is None:
            self._truth = TruthGraph(self.gmap, self.lattice, self.config.utility_radius_m)
        return self._truth

    # ---------------------------------------------------------------- sensing
    def cell_of(self, i: int) -> tuple[int, int]:
        r, c = self.node_cells[self.nodes[i]]
        return int(r), int(c)

    def sense(self, i: int) -> Scan:
        return self.sense_cell(self.cell_of(i))

    def sense_cell(self, cell: tuple[int, int]) -> Scan:
        """A scan from any cell (continuous-time simulation: between nodes too), counted as explored."""
        scan = self.sensor.scan(self.gmap.occupied, cell)
        sub, sl = scan.clipped(self.gmap.shape)
        region = self.explored[sl]
        new = (sub == 0) & ~region
        self._explored_count += int(np.count_nonzero(new))
        region |= new
        return scan

    @property
    def explorable(self) -> np.ndarray:
        """(H, W) bool: the free cells a scan could reveal from some node the team can reach from its
        start nodes (sensor range and occlusion as in ``sense``): the denominator of the explored
        rate. A map's nooks that no reachable node sees, and free space walled off from the start,
        are not asked of the team. Computed once per world."""
        if self._explorable is None:
            t = self.truth
            reach = np.zeros(self.lattice.n_nodes, bool)
            for n in {traj[0] for traj in self.trajectories}:  # the start nodes (one component)
                reach |= t.component(n)
            offsets, lengths = ray_table(float(self.sensor.range_cells))
            h, w = self.gmap.shape
            stamp = np.full(h * w, -1, np.int64)
            buf = np.empty(h * w, np.int64)
            seen = np.zeros(h * w, bool)
            for i in np.flatnonzero(reach & t.node_free):
                r, c = self.node_cells[i]
                k = visible_cells_from(self.gmap.occupied, int(r), int(c), offsets, lengths, stamp, int(i), buf)
                seen[buf[:k]] = True
            self._explorable = seen.reshape(h, w)
            self._explorable_count = int(seen.sum())
        return self._explorable

    @property
    def explorable_count(self) -> int:
        self.explorable  # noqa: B018  (computes it once)
        return self._explorable_count

    @property
    def explored_rate(self) -> float:
        """Explored share of the explorable area (a scan reports a cell free only where the true map
        is free, and only from reachable nodes, so explored cells are explorable ones)."""
        return self._explored_count / max(1, self.explorable_count)

    @property
    def success(self) -> bool:
        return self.explored_rate >= self.config.threshold

    @property
    def done_reason(self) -> str | None:
        """Why the episode ended (None while it runs): ``theta`` (explored >= theta of explorable),
        ``nothing_left`` (every live robot stayed with nothing new seen for IDLE_STEPS_DONE steps:
        no planner has anything left it can reach), ``all_lost``, or ``max_steps``."""
        if self.success:
            return "theta"
        if not self.alive.any():
            return "all_lost"
        if self.idle_steps >= IDLE_STEPS_DONE:
            return "nothing_left"
        if self.step_count >= self.config.max_steps:
            return "max_steps"
        return None

    @property
    def done(self) -> bool:
        return self.done_reason is not None

    # ---------------------------------------------------------------- motion
    def valid_move(self, src: int, dst: int) -> bool:
        if dst == src:
            return True
        if not (0 <= dst < self.lattice.n_nodes) or dst not in self.neighbours[src] \
                or not self.lattice.node_exists()[dst]:
            return False  # only lattice-stencil neighbours are one step away
        (r0, c0), (r1, c1) = self.node_cells[src], self.node_cells[dst]
        return bool(segment_free(self.grid, int(r0), int(c0), int(r1), int(c1)))

    def move(self, requested: list[int | None]) -> MoveReport:
        """Move robots toward requested nodes (None = missed deadline, hold position).

        Two robots may not end on one node: robots are served in order of arrival (shorter travel
        first; staying robots arrive at once), and a later arrival takes its reachable free
        neighbour nearest the contested node, as in the paper; with none left, it holds.
        """
        n = self.n_robots
        req = [self.nodes[i] if (r is None or not self.alive[i]) else int(r) for i, r in enumerate(requested)]
        reason = ["ok"] * n
        for i, r in enumerate(requested):
            if not self.alive[i]:
                reason[i] = "lost"
            elif r is None:
                reason[i] = "hold"
            elif not self.valid_move(self.nodes[i], req[i]):
                reason[i] = "invalid"
                req[i] = self.nodes[i]
        travel = [float(np.linalg.norm(self.node_xy[req[i]] - self.node_xy[self.nodes[i]])) for i in range(n)]
        order = sorted(range(n), key=lambda i: (travel[i], i))
        claimed: set[int] = set()
        granted = list(self.nodes)
        for i in order:
            target = req[i]
            if target in claimed:
                reason[i] = "conflict" if reason[i] == "ok" else reason[i]
                src = self.nodes[i]
                cand = [
                    j for j in self._stencil_nodes(src) if j not in claimed and self.valid_move(src, j)
                ]
                if src not in claimed:
                    cand.append(src)
                if not cand:
                    target = src  # nowhere to go: share the node rather than teleport
                else:
                    target = min(cand, key=lambda j: (np.linalg.norm(self.node_xy[j] - self.node_xy[req[i]]), j))
            claimed.add(target)
            granted[i] = target
        dist = [float(np.linalg.norm(self.node_xy[granted[i]] - self.node_xy[self.nodes[i]])) for i in range(n)]
        for i in range(n):
            self.distance_m[i] += dist[i]
            self.nodes[i] = granted[i]
            self.trajectories[i].append(granted[i])
        step_time = max(dist) / self.config.speed_mps if dist else 0.0
        self.clock_s += step_time
        self.step_count += 1
        stayed = all(requested[i] is not None and req[i] == self.nodes[i] and dist[i] == 0.0
                     for i in range(n) if self.alive[i])
        self._idle_pending = stayed  # settled by ``note_sensed`` once the new scans are in
        return MoveReport(req, granted, reason, dist, step_time)

    def note_sensed(self, new_cells: int, in_flight: int = 0) -> None:
        """After a step's scans: count the step as idle when every live robot chose to stay, the
        scans added nothing and no message is still on its way (a map in a queue may yet show a
        robot somewhere to go); such a team is done: nothing it can still reach is left to see."""
        idle = self._idle_pending and new_cells == 0 and in_flight == 0
        self.idle_steps = self.idle_steps + 1 if idle else 0
        self._idle_pending = False

    def _stencil_nodes(self, node: int) -> list[int]:
        return [int(j) for j in self.neighbours[node] if j >= 0]

    def kill(self, i: int) -> None:
        self.alive[i] = False

    def revive(self, i: int) -> None:
        """A robot that was lost (e.g. out of contact) is back, where it stood."""
        self.alive[i] = True

    # ---------------------------------------------------------------- metrics
    def metrics(self) -> dict:
        cell_m2 = self.gmap.cell_size ** 2
        return {
            "success": bool(self.success),
            "done_reason": self.done_reason or "running",
            "explored_rate": round(self.explored_rate, 6),
            "free_area_m2": round(self.gmap.free_count * cell_m2, 2),
            "explorable_area_m2": round(self.explorable_count * cell_m2, 2),
            "explored_area_m2": round(self._explored_count * cell_m2, 2),
            "steps": int(self.step_count),
            "distance_max_m": round(float(self.distance_m.max()), 4),
            "distance_per_robot_m": [round(float(d), 4) for d in self.distance_m],
            "sim_time_s": round(self.clock_s, 4),
            "seed": self.seed,
            "map": self.gmap.name,
        }
