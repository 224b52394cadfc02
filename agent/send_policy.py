"""When a robot sends its vector: every step (``always``, the paper's), or on an event.

``event:THRESH[:HEARTBEAT[:MAX_AGE]]``: the vector goes out when it has moved by more than THRESH
(its L2 change since the last one sent, relative to that one's norm) or when HEARTBEAT steps have
passed since then (default 8); on every other step the robot sends a 6-byte position beacon
(sender, step, node: what presumed sight and the team positions need). Receivers keep the last
vector heard from each team mate and hear it with a beacon, placed where the beacon says the
sender stands, while it is at most MAX_AGE steps old (default 0: a beacon alone is a position, as
a dropped vector is; measured, an older vector placed at the sender's new position misleads the
policy more than none: tools/send_policy_bench.py). Planners that send no vector are not affected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from comms.spec import SpecError


@dataclass(frozen=True)
class SendPolicy:
    kind: str = "always"
    threshold: float = 0.0  # relative L2 change of the vector that sends it
    heartbeat: int = 8  # steps: a vector at least this often
    max_age: int = 0  # steps a receiver keeps hearing a team mate's last vector with its beacons

    @classmethod
    def parse(cls, text: "str | SendPolicy | None") -> "SendPolicy":
        if isinstance(text, SendPolicy):
            return text
        if text is None or text == "always":
            return cls()
        parts = str(text).split(":")
        try:
            if parts[0] != "event" or not 2 <= len(parts) <= 4:
                raise ValueError
            thr = float(parts[1])
            beat = int(parts[2]) if len(parts) >= 3 else 8
            age = int(parts[3]) if len(parts) == 4 else 0
        except ValueError:
            raise SpecError(f"--send-policy must be always or event:THRESH[:HEARTBEAT[:MAX_AGE]], e.g. event:1.2:16; "
                            f"got {text!r}") from None
        if not (np.isfinite(thr) and thr >= 0) or beat < 1 or age < 0:
            raise SpecError(f"--send-policy event:THRESH:HEARTBEAT:MAX_AGE needs THRESH >= 0, HEARTBEAT >= 1 and "
                            f"MAX_AGE >= 0, got {text!r}")
        return cls("event", thr, beat, age)

    def __str__(self) -> str:
        return "always" if self.kind == "always" else f"event:{self.threshold:g}:{self.heartbeat}:{self.max_age}"


class Sender:
    """One robot's send decisions under a policy."""

    def __init__(self, policy: SendPolicy):
        self.policy = policy
        self.last: np.ndarray | None = None
        self.last_step = -10**9
        self.vectors = self.beacons = 0

    def send_vector(self, step: int, vec: np.ndarray) -> bool:
        p = self.policy
        if p.kind == "always":
            return True
        due = self.last is None or step - self.last_step >= p.heartbeat
        if not due:
            ref = float(np.linalg.norm(self.last)) or 1.0
            due = float(np.linalg.norm(vec - self.last)) > p.threshold * ref
        if due:
            self.last, self.last_step = np.array(vec, np.float32), step
            self.vectors += 1
        else:
            self.beacons += 1
        return due
