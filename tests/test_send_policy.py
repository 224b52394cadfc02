"""Send policies: when a learned robot's vector goes out, and what a beacon carries."""

from __future__ import annotations

import pytest

from agent.episode import Episode, EpisodeConfig
from agent.planners import make_planner
from agent.send_policy import SendPolicy
from comms.schema import KIND_BEACON, Payload, RobotMessage, decode_message
from comms.spec import SpecError
from world.maps import generate_dungeon


def _run(policy: str, fmt: str = "q4", gen: int = 7, n: int = 4, max_steps: int = 128) -> dict:
    from world.world import WorldConfig

    return Episode(generate_dungeon(gen), lambda i: make_planner("learned", None, None, fmt),
                   EpisodeConfig(n_robots=n, seed=0, world=WorldConfig(max_steps=max_steps), send_policy=policy)).run()


def test_a_beacon_is_six_bytes_and_carries_sender_step_and_node():
    data = RobotMessage.of(3, 70000, 1.0, 2.0, 4242, Payload.beacon()).encode()
    assert len(data) == 6
    m = decode_message(data)
    assert (m.kind, m.sender, m.step, m.node) == (KIND_BEACON, 3, 70000 & 0xFFFF, 4242)


@pytest.mark.parametrize("text", ["sometimes", "event", "event:x", "event:-1", "event:1:0", "event:1:2:-1", "event:nan"])
def test_bad_policies_are_one_line_errors(text):
    with pytest.raises(SpecError, match="--send-policy"):
        SendPolicy.parse(text)


def test_a_policy_that_always_fires_is_always():
    """Threshold 0 or a heartbeat of 1: every vector goes, so the episode is the same; only the first
    message (position only, before any decision) is a 6-byte beacon instead of a msgpack header."""
    a = _run("always", max_steps=25)
    for p in ("event:0:8", "event:100:1"):
        b = _run(p, max_steps=25)
        assert b["trajectories"] == a["trajectories"], p
        saved = [x - y for x, y in zip(a["upload_bytes"], b["upload_bytes"])]
        assert len(set(saved)) == 1 and 20 <= saved[0] <= 40, (p, saved)  # one ~35-byte header less 6


def test_event_sending_cuts_the_bytes_and_still_explores():
    a, b = _run("always"), _run("event:100:16")
    per_step = lambda s: sum(s["upload_bytes"]) / len(s["upload_bytes"]) / s["steps"]  # noqa: E731
    assert per_step(a) > 40 and per_step(b) < 12, (per_step(a), per_step(b))
    assert b["success"]
