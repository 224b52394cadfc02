"""`learned-global-delta`: the map-sharing learned-global planner with the map sharing of mtsp-delta.

The policy and the observation are learned-global's (the union of shared maps); only the message
differs: instead of its whole belief every step, a robot sends its 64-float vector with a key
frame or a delta of its belief (``agent.planners.mtsp_delta.DeltaStream``, payload kind
``map_delta_learned``). Merging is monotone and order-free, so on an ideal link every robot's merged
belief is at every step the one learned-global builds, and the two decide identically (tested),
for the bytes of mtsp-delta plus the vector (256 B as float32; 34 B with ``--message-format q4``).
"""

from __future__ import annotations

from agent.planners.learned import LearnedPlanner
from agent.planners.mtsp_delta import KEY_EVERY, DeltaStream
from comms.schema import Payload


class LearnedGlobalDeltaPlanner(LearnedPlanner):
    def __init__(self, key_every: int = KEY_EVERY, relay: bool = False, **kw):
        super().__init__(share_map=True, **kw)
        self.name = "learned-global-delta"
        self.stream = DeltaStream(key_every, relay)

    def reset(self, robot: int, n_robots: int, seed: int) -> None:
        super().reset(robot, n_robots, seed)
        self.stream.reset(robot, n_robots)

    def compose(self, view) -> Payload:
        """Before the first decision the map alone (as learned-global sends), then vector + map."""
        part = self.stream.next(view.belief)
        if self._last_mu is None:
            return Payload.map_delta(*part)
        return Payload.map_delta_and_vector(*part, self._last_mu, self.message_format)

    def decide(self, obs, inbox, view) -> int:
        self.stream.decided(view.belief)
        return super().decide(obs, inbox, view)
