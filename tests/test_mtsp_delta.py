"""mtsp-delta: mTSP with delta-compressed map sharing (key frames + changed cells)."""

import msgpack
import numpy as np
import pytest

from agent.episode import Episode, EpisodeConfig
from agent.planners import check_options, make_planner, message_bytes
from comms.link import LinkConfig
from comms.schema import (KIND_MAP_DELTA, MAX_DELTA_CELLS, SCHEMA_VERSION, MessageError, Payload, RobotMessage, _deflate,
                          _varints, decode_message)
from world.world import WorldConfig


def _episode(gmap, planner, n=3, link=LinkConfig(), max_steps=128, **kw):
    cfg = EpisodeConfig(n_robots=n, seed=2, world=WorldConfig(max_steps=max_steps), link=link)
    return Episode(gmap, lambda i: make_planner(planner, **kw), cfg)


def _zipped_upload(ep):
    """Per robot: what its full-map messages cost zlib-compressed (bench's UV_z count)."""
    zup = np.zeros(ep.config.n_robots, np.int64)

    def hook(ep, rec):
        for r in ep.robots:
            m = r.sent
            z = Payload.map(m.belief(), compress=True)
            zup[r.robot] += len(RobotMessage.of(m.sender, m.step, m.x, m.y, m.node, z).encode())

    ep.on_step.append(hook)
    return zup


def test_registered():
    check_options("mtsp-delta")
    p = make_planner("mtsp-delta", key_every=4)
    assert p.name == "mtsp-delta" and p.shares_map and p.stream.key_every == 4
    assert message_bytes("mtsp-delta", (250, 250)) < 200
    with pytest.raises(ValueError):
        make_planner("mtsp-delta", key_every=0)


def test_ideal_link_same_exploration_as_mtsp_for_a_fraction_of_the_bytes(dungeon):
    a = _episode(dungeon, "mtsp")
    zup = _zipped_upload(a)
    sa = a.run()
    b = _episode(dungeon, "mtsp-delta")
    sizes = {True: [], False: []}

    def sizes_hook(ep, rec):
        for r in ep.robots:
            d = r.sent.map_delta()
            assert d.key == r.planner.stream.is_key_frame(d.seq) and d.seq == rec.step - 1
            sizes[d.key].append(len(r.sent.encode()))

    b.on_step.append(sizes_hook)
    sb = b.run()
    assert sa["success"] and sb["success"]
    assert sa["trajectories"] == sb["trajectories"]  # the same decisions, step by step
    for ra, rb in zip(a.robots, b.robots):
        assert (ra.belief.grid == rb.belief.grid).all()
    assert a.robots[0].planner.last_routes == b.robots[0].planner.last_routes
    up = np.array(sb["upload_bytes"])
    assert (up < 0.3 * zup).all(), (up, zup)  # vs mtsp's map zlib-compressed every step
    assert up.sum() < sum(sa["upload_bytes"]) / 100  # vs what mtsp sends (raw maps)
    zmean = zup.sum() / (sa["steps"] * 3)
    assert np.median(sizes[False]) < 0.25 * zmean  # a typical delta vs a compressed map
    assert len(sizes[True]) >= 3 * (sb["steps"] // 10)  # key frames: every 10th broadcast, staggered
    assert [p.stream.key_phase for p in (r.planner for r in b.robots)] == [0, 3, 6]
    # relaying merged cells between key frames: the same beliefs too, for more bytes
    c = _episode(dungeon, "mtsp-delta", relay=True)
    sc = c.run()
    assert sc["trajectories"] == sa["trajectories"]
    assert sum(sb["upload_bytes"]) < sum(sc["upload_bytes"])


def test_lossy_link_still_succeeds(dungeon):
    ep = _episode(dungeon, "mtsp-delta", link=LinkConfig(loss=0.3))
    s = ep.run()
    assert s["success"]
    assert sum(c.dropped["loss"] for c in ep.channel.counters) > 10


def test_a_lost_delta_is_healed_by_the_next_key_frame(dungeon):
    """Codec level: a receiver's copy of the sender's map misses a lost delta's cells until the
    sender's next key frame, then equals the sender's belief; a stale delta is harmless."""
    ep = _episode(dungeon, "mtsp-delta", n=2, max_steps=25, key_every=8)
    sent: list[tuple[RobotMessage, np.ndarray]] = []
    ep.on_step.append(lambda ep, rec: sent.append((ep.robots[0].sent, ep.robots[0].planner.stream.last_sent.copy())))
    ep.run()
    msgs = [(decode_message(m.encode()), b) for m, b in sent]
    keys = [i for i, (m, _) in enumerate(msgs) if m.map_delta().key]
    assert keys[:3] == [0, 8, 16]
    lost = 3
    assert not msgs[lost][0].map_delta().empty
    copy = np.full(dungeon.shape, -1, np.int8)
    stale = None
    for i, (m, belief) in enumerate(msgs[: keys[2] + 1]):
        if i == lost:
            stale = m
            continue
        m.map_delta().apply(copy)
        if lost < i < keys[1]:
            assert (copy != belief).any()  # the lost cells are still missing
        if i == keys[1]:
            assert (copy == belief).all()  # the key frame repaired the copy
    # a stale delta (older than the key frames since) only rewrites known cells with the same values
    before = copy.copy()
    stale.map_delta().apply(copy)
    assert (copy == before).all()


def test_a_lost_delta_is_healed_in_the_team_belief(dungeon):
    """Episode level: robot 1 never hears robot 0's delta of step 3; robot 0's next key frame brings
    robot 1 everything robot 0 knew."""
    ep = _episode(dungeon, "mtsp-delta", n=2, max_steps=20, key_every=8)
    drop_step = 3
    deliver = ep.core.deliver

    def lossy(outgoing):
        got = deliver(outgoing)
        if ep.world.step_count == drop_step:
            got[1] = [d for d in got.get(1, []) if d.message.sender != 0]
        return got

    ep.core.deliver = lossy
    p0 = ep.robots[0].planner
    while not ep.done and ep.world.step_count < drop_step:
        ep.step()
    ep.step()  # robot 0's delta at step 3 is lost to robot 1
    dropped = ep.robots[0].sent.map_delta()
    assert not dropped.key and not dropped.empty
    assert ((dropped.dense() != -1) & (ep.robots[1].belief.grid == -1)).any()  # robot 1 misses those cells
    while not ep.done and not ep.robots[0].sent.map_delta().key:
        ep.step()
    assert ep.robots[0].sent.map_delta().key and not ep.done
    known = p0.stream.last_sent != -1  # robot 0's belief when it composed the key frame
    assert (ep.robots[1].belief.grid[known] == p0.stream.last_sent[known]).all()


def _packed(payload: bytes, shape=(4, 5), kind=KIND_MAP_DELTA) -> bytes:
    return msgpack.packb([SCHEMA_VERSION, "m", 1, 0, 0.0, 0.0, 0, kind, payload, list(shape)])


def test_roundtrip_and_hostile_bytes_raise_only_message_errors():
    rng = np.random.default_rng(0)
    prev = rng.integers(-1, 2, (4, 5)).astype(np.int8)
    new = prev.copy()
    new[1:3, 2:4] = 1
    new[0, 0] = 0
    for base, p in ((prev, Payload.map_delta(new, prev, 7)), (prev, Payload.map_delta(new, None, 8)),
                    (new, Payload.map_delta(new, new, 9))):
        m = decode_message(RobotMessage.of(1, 2, 0.0, 0.0, 0, p).encode())
        d = m.map_delta()
        copy = base.copy()
        d.apply(copy)
        assert (copy == new).all() and d.seq == p.data[1]
        merged = m.belief()
        assert merged.shape == new.shape and ((merged == -1) | (merged == new)).all()
    with pytest.raises(MessageError):
        RobotMessage.of(1, 2, 0.0, 0.0, 0, Payload.map(new)).map_delta()
    delta = Payload.map_delta(new, prev, 7).data
    key = Payload.map_delta(new, None, 7).data
    bad = [
        b"", b"\x00", b"\x02\x00", b"\x00\x80\x80\x80\x80\x80\x00",  # flags, truncated / too-long varint
        b"\x00\x00\x00\x00\x00",  # box truncated
        b"\x00\x00" + _varints([0, 0, 0, 0]) + b"x",  # empty delta with a body
        b"\x00\x00" + _varints([1, 0, 0, 3]) + b"",  # empty box with an origin
        b"\x00\x00" + _varints([3, 0, 2, 2]) + _deflate(bytes(4)),  # box past the map
        b"\x00\x00" + _varints([0, 0, 2, 2]) + _deflate(bytes([3, 0, 0, 0])),  # cell value 3
        b"\x00\x00" + _varints([0, 0, 2, 2]) + _deflate(bytes(5)),  # too many cells
        b"\x00\x00" + _varints([0, 0, 2, 2]) + b"garbage",
        b"\x01\x00" + _deflate(bytes(10**6)),  # a decompression bomb for a 4 x 5 key frame
        b"\x01\x00" + _deflate(bytes([7]) * 20),  # key frame cell 7
        b"\x01\x00" + _deflate(bytes(20)) + b"trailing",
        delta[:-1], key[:-2], delta + b"\x00",
    ]
    for payload in bad:
        with pytest.raises(MessageError):
            decode_message(_packed(payload))
    with pytest.raises(MessageError):
        decode_message(_packed(delta, shape=(MAX_DELTA_CELLS, 2)))  # a receiver would allocate the map
    with pytest.raises(MessageError):
        decode_message(_packed(delta, shape=(2, 2)))
    for base in (delta, key):  # fuzz: truncations and random byte flips decode or raise MessageError only
        for _ in range(300):
            b = bytearray(base)
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(len(b)))] = int(rng.integers(256))
            b = bytes(b[: int(rng.integers(len(b) + 1))]) if rng.random() < 0.3 else bytes(b)
            try:
                m = decode_message(_packed(b))
            except MessageError:
                continue
            assert m.belief().shape == (4, 5)


def test_learned_global_over_deltas_decides_as_learned_global_for_a_fraction_of_the_bytes(dungeon):
    """learned-global-delta: the vector with a key frame or a delta instead of the whole belief.
    On an ideal link every merged belief equals learned-global's, so the trajectories match; the
    messages carry the vector (256 B) and the delta, not 10 kB of belief a step."""
    runs = {}
    for name in ("learned-global", "learned-global-delta"):
        ep = _episode(dungeon, name, n=3, max_steps=40)
        runs[name] = (ep.run(), ep)
    full, delta = runs["learned-global"][0], runs["learned-global-delta"][0]
    assert delta["trajectories"] == full["trajectories"]
    assert sum(delta["upload_bytes"]) < 0.2 * sum(full["upload_bytes"])
    kinds = {m.kind for m in (r.sent for r in runs["learned-global-delta"][1].robots)}
    assert kinds == {"map_delta_learned"}
    m = runs["learned-global-delta"][1].robots[0].sent
    back = decode_message(m.encode())
    assert np.array_equal(back.vector(), m.vector()) and back.map_delta().seq == m.map_delta().seq


def test_learned_global_delta_sends_its_vector_as_q4_on_request(dungeon):
    """--message-format q4: the vector travels as learned_q4's 34 bytes before the map delta (220
    fewer a message than float32); it reads back as the quantised vector, the map delta is the same
    bytes, and a payload shorter than the vector is a MessageError. Other formats are refused."""
    from comms.schema import KIND_MAP_DELTA_LEARNED_Q4, KIND_Q4, dequantise, quantise

    runs = {}
    for fmt in ("f32", "q4"):
        ep = _episode(dungeon, "learned-global-delta", n=3, max_steps=12, message_format=fmt)
        sizes = []
        ep.on_step.append(lambda e, rec, sizes=sizes: sizes.append([len(r.sent.encode()) for r in e.robots]))
        runs[fmt] = (ep.run(), ep, sizes)
    q4 = runs["q4"][1].robots[0].sent
    assert q4.kind == KIND_MAP_DELTA_LEARNED_Q4
    back = decode_message(q4.encode())
    assert np.array_equal(back.vector(), dequantise(quantise(q4.vector(), KIND_Q4), KIND_Q4))
    assert back._delta_bytes() == q4._delta_bytes() and len(back.payload) == 34 + len(back._delta_bytes())
    assert back.map_delta().seq == q4.map_delta().seq
    first_f32, first_q4 = runs["f32"][2][1], runs["q4"][2][1]  # step 2: both send vector + the same delta
    # 222 payload bytes fewer, less 3 for the longer kind name, plus 1 for msgpack's shorter bin length
    assert [a - b for a, b in zip(first_f32, first_q4)] == [222 - 3 + 1] * 3
    with pytest.raises(MessageError):
        decode_message(_packed(b"\x00" * 20, kind=KIND_MAP_DELTA_LEARNED_Q4))
    with pytest.raises(ValueError):
        check_options("learned-global-delta", message_format="q8")
