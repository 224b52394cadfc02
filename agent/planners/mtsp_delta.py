"""`mtsp-delta`: the mTSP baseline with the map sharing an engineer would deploy.

The planner is :class:`agent.planners.mtsp.MTSPPlanner` unchanged (viewpoint cover + min-max
mTSP on the merged belief); only the message differs. Instead of the whole belief every step, a
robot broadcasts (payload kind ``map_delta``, see ``comms.schema``):
  * a key frame, the whole belief raw-DEFLATE-compressed, every ``key_every`` broadcasts (robot
    r's first one at broadcast ``K - phase``, phase = r * K // N; robot 0's at its first);
  * otherwise a delta: the bounding box of the cells of its belief that changed since its previous
    broadcast (only the changed cells, or its whole belief in the box, whichever compresses
    smaller), raw-DEFLATE-compressed; before a robot's first key frame, a delta against an
    all-unknown map. A step that learned nothing sends a header of a few bytes.
Receivers merge either into their belief like any shared map: the robot's merge fills unknown
cells only, and a delta's ``belief()`` is its changed cells on an unknown map. Team mates' key
frames are staggered over the period (robot r's phase is r * K // N), so on average one arrives
every K / N steps.

What a delta holds. By default (``relay=False``) the cells the robot's own scans added since its
previous broadcast: the belief at this compose against the belief at the last decision (after
merging that step's messages), so what it merged from team mates is not echoed back. Team
mates' knowledge is relayed by key frames only (a key frame is the whole merged belief). With
``relay=True`` a delta is every change of the merged belief since the previous broadcast, own
scans and merged cells alike: each cell is then re-sent once by every robot that merges it
(about twice the bytes at N = 4), which heals a lost delta a step later through another robot
and carries knowledge over multi-hop (range-limited) teams between key frames. A robot whose
waypoint was chosen for it (``RobotAgent.follow``: no ``decide`` this step) sends every change,
as with relay.

Loss, order and staleness. The world is static and every belief cell, once known, reads the
truth, so merging is monotone (it only adds knowledge), idempotent and commutative: a
duplicated, late, out-of-order or pre-key-frame delta can only fill cells with their true
values, never undo anything. So receivers apply everything they get and need no ordering; the
sequence number (the sender's broadcast counter, 0 = its first broadcast) is carried for gap
detection and diagnostics, not for rejecting messages. A lost delta leaves its cells unknown at
that receiver until a key frame that holds them arrives: the sender's, or any team mate's that
merged them (with relay, also a team mate's next delta).

On an ideal link every robot's merged belief is, at every step, the very map ``mtsp`` robots
build (each cell some robot knows reaches every other robot at the same step), so the two
planners decide identically, for a fraction of the bytes.
"""

from __future__ import annotations

import numpy as np

from agent.planners.mtsp import SAFETY_LIMIT_S, MTSPPlanner
from comms.schema import Payload
from world.geometry import UNKNOWN

KEY_EVERY = 10  # broadcasts between key frames


class DeltaStream:
    """The sender's side of map sharing by deltas (module docstring), apart from any planner:
    ``mtsp-delta`` and ``learned-global-delta`` both broadcast through one of these."""

    def __init__(self, key_every: int = KEY_EVERY, relay: bool = False):
        if int(key_every) < 1:
            raise ValueError(f"key_every must be >= 1 broadcasts, got {key_every}")
        self.key_every = int(key_every)
        self.relay = bool(relay)
        self.reset(0, 1)

    def reset(self, robot: int, n_robots: int) -> None:
        self.seq = 0  # broadcasts composed so far
        # team mates' key frames are staggered over the period, so one of them comes every K/N steps
        self.key_phase = (robot * self.key_every) // max(n_robots, 1)
        self.last_sent: np.ndarray | None = None  # the belief at the previous broadcast
        self.at_decision: np.ndarray | None = None  # the belief when deciding (after merging), relay=False

    def is_key_frame(self, seq: int) -> bool:
        return (seq + self.key_phase) % self.key_every == 0

    def next(self, belief: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, int]:
        """(belief, base, seq) of this broadcast: base None for a key frame, else what the delta is
        taken against."""
        if self.is_key_frame(self.seq):
            base = None
        else:
            base = self.last_sent if self.last_sent is not None else np.full(belief.shape, UNKNOWN, np.int8)
            if not self.relay and self.at_decision is not None:
                base = self.at_decision  # what changed since then is this robot's own scans
        seq = self.seq
        self.last_sent = belief.copy()
        self.at_decision = None
        self.seq += 1
        return belief, base, seq

    def decided(self, belief: np.ndarray) -> None:
        """The robot decided on this (merged) belief: without relay, the next delta leaves it out."""
        if not self.relay:
            self.at_decision = belief.copy()


class MTSPDeltaPlanner(MTSPPlanner):
    name = "mtsp-delta"
    shares_map = True

    def __init__(self, key_every: int = KEY_EVERY, relay: bool = False, max_viewpoints: int = 40,
                 time_limit_s: float = SAFETY_LIMIT_S):
        self.stream = DeltaStream(key_every, relay)
        super().__init__(max_viewpoints=max_viewpoints, time_limit_s=time_limit_s)

    def reset(self, robot: int, n_robots: int, seed: int) -> None:
        super().reset(robot, n_robots, seed)
        self.stream.reset(robot, n_robots)

    def compose(self, view) -> Payload:
        return Payload.map_delta(*self.stream.next(view.belief))

    def decide(self, obs, inbox, view) -> int:
        self.stream.decided(view.belief)
        return super().decide(obs, inbox, view)
