import numpy as np
import pytest

from comms.link import Channel, ChannelConfigError, LinkConfig, parse_rate
from comms.schema import MessageError, RobotMessage, decode_message


def learned(sender, step=0):
    return RobotMessage.learned(sender, step, 1.0, 2.0, 3, np.arange(64, dtype=np.float32)).encode()


def invariant(ch):
    for i, c in enumerate(ch.counters):
        assert c.sent == c.delivered + sum(c.dropped.values()) + ch.in_flight(i)


def test_rates_parse():
    assert parse_rate("9.6kbps") == 9600 and parse_rate("2Mbps") == 2e6 and parse_rate("1kBps") == 8000
    assert parse_rate("none") is None
    with pytest.raises(ChannelConfigError):
        parse_rate("fast")
    with pytest.raises(ChannelConfigError):
        LinkConfig(loss=1.5).validate()


def test_learned_message_is_256_byte_payload_and_roundtrips():
    data = learned(2)
    m = decode_message(data)
    assert len(m.payload) == 256 and m.sender == 2 and np.allclose(m.vector(), np.arange(64))
    for bad in (b"\x00garbage", data[:-3], b""):
        with pytest.raises(MessageError):
            decode_message(bad)


def test_bandwidth_serialises_maps_while_small_messages_pass():
    ch = Channel(2, LinkConfig(bandwidth_bps=9600))
    big = RobotMessage.with_map(0, 0, 0.0, 0.0, 0, np.zeros((250, 250), np.int8)).encode()
    ch.send(0, big, 0.0)
    assert not ch.advance(51.0).get(1)  # 62.5 kB at 9.6 kbps holds the link for ~52 s
    got = ch.advance(53.0)[1]
    assert [d.data for d in got] == [big] and got[0].message.sender == 0  # decoded once, by the channel
    ch.send(1, learned(1), 0.0)
    assert ch.advance(0.3)[0]  # 270 bytes: 0.22 s
    invariant(ch)


def test_loss_and_bursts_are_counted_and_seeded():
    def run(seed):
        ch = Channel(4, LinkConfig(loss=0.3, gilbert=(0.1, 0.3)), seed=seed)
        for t in range(200):
            for i in range(4):
                ch.send(i, learned(i, t), float(t))
            ch.advance(t + 0.5)
        invariant(ch)
        return ch.summary()
    a, b = run(1), run(1)
    assert a == b
    assert 0.3 < (a["dropped"]["loss"] + a["dropped"]["burst"]) / a["sent"] < 0.7
    assert a["dropped"]["burst"] > 0 and a["dropped"]["loss"] > 0


def test_size_range_queue_malformed_and_spoofing():
    ch = Channel(3, LinkConfig(max_message_bytes=300, range_m=10.0, queue=1, latency_s=5.0))
    ch.set_positions({0: (0.0, 0.0), 1: (5.0, 0.0), 2: (50.0, 0.0)})
    big = RobotMessage.with_map(0, 0, 0.0, 0.0, 0, np.zeros((30, 30), np.int8)).encode()
    ch.send(0, big, 0.0)
    assert ch.counters[0].dropped["size"] == 2
    ch.send(0, learned(0), 0.0)
    assert ch.counters[0].dropped["range"] == 1  # robot 2 is 50 m away
    ch.send(0, learned(0), 0.1)
    assert ch.counters[0].dropped["queue"] == 1  # one already in flight to robot 1
    ch.send(1, learned(0), 0.0)  # robot 1 claims to be robot 0
    ch.send(1, b"\x93garbage", 0.0)
    assert ch.counters[1].dropped["malformed"] == 4
    invariant(ch)
    assert [d.data for d in ch.advance(10.0)[1]] == [learned(0)]
    invariant(ch)


def test_scenarios_load_and_flags_override(tmp_path):
    import json

    from clirun import cli  # sim in this process (the CLI the settings build)
    from launch.options import list_scenarios, load_scenario

    names = [n for n, _, _ in list_scenarios()]
    assert {"acoustic-modem", "subt-radio", "wifi"} <= set(names)
    for n, note, settings in list_scenarios():
        assert "Source" in note and settings
    assert load_scenario("subt-radio")["range"] == 40.0
    out = tmp_path / "s.json"
    r = cli("sim", "--generate", "1", "--max-steps", "5", "--scenario", "subt-radio", "--loss", "0.5",
            "--summary-json", out)
    assert r.returncode == 0, r.stderr
    ch = json.loads(out.read_text())["channel"]
    assert ch["range_m"] == 40.0 and ch["loss"] == 0.5  # file value, and the flag winning over it
    bad = tmp_path / "bad.toml"
    bad.write_text("lossy = 3\n")

    r = cli("sim", "--scenario", bad)
    assert r.returncode == 2 and "lossy" in r.stderr


def test_scenario_precedence_types_and_bench(tmp_path):
    """Flags given on the command line (short or long) win over the file; file values are typed like
    flags; bench takes every link flag and --scenario."""
    import json

    from clirun import cli  # sim and bench run in this process (the CLI the settings build)

    f = tmp_path / "f.toml"
    f.write_text("robots = 2\nmax-steps = 2\n")
    for flag in ("-n", "--robots"):
        out = tmp_path / f"s{flag}.json"
        r = cli("sim", flag, "3", "--scenario", f, "--summary-json", out)
        assert r.returncode == 0, r.stderr
        s = json.loads(out.read_text())
        assert s["robots"] == 3 and s["steps"] <= 2  # the flag wins; the file's other value holds
    bad = tmp_path / "bad.toml"
    bad.write_text('robots = "abc"\n')

    r = cli("sim", "--scenario", bad)
    assert r.returncode == 2 and "robots = 'abc'" in r.stderr and "Traceback" not in r.stderr
    r = cli("bench", "--generate", "1", "--robots", "2", "--planners", "greedy", "--max-steps", "3", "--scenario", "wifi",
            "--jitter", "3", "--queue", "4", "--max-message-bytes", "300", "--burst", "100", "--workers", "1",
            "--no-oracle", "--out", tmp_path / "b")  # the oracle (a plan on the true map) has its own tests
    assert r.returncode == 0, r.stderr
    assert "mtsp" not in r.stderr_only  # greedy's messages fit the 300 B cap: no warning
    head = (tmp_path / "b" / "table.md").read_text().splitlines()[0]
    for part in ("bandwidth_bps=20000000.0", "jitter_s=0.003", "queue=4", "max_message_bytes=300", "burst_bytes=100"):
        assert part in head, head


def test_a_preset_whose_cap_drops_the_planners_messages_is_warned_about_before_the_run(tmp_path):
    """sim in this process (tests/clirun.py), its stderr read alone."""
    import json

    from clirun import cli

    out = tmp_path / "s.json"
    r = cli("sim", "--planner", "learned", "--scenario", "lora", "--generate", "2", "--robots", "2", "--max-steps", "3",
            "--summary-json", out)
    assert r.returncode == 0, r.stderr
    assert "warning" in r.stderr_only and "222 B" in r.stderr_only  # said before the run, with the cap
    s = json.loads(out.read_text())
    assert s["messages"]["delivered"] == 2 and s["messages"]["dropped"]["size"] > 0  # all but step 0 (positions only)
    r = cli("sim", "--planner", "frontier", "--scenario", "lora-sf12", "--generate", "2", "--robots", "2",
            "--max-steps", "3")
    assert r.returncode == 0 and "warning" not in r.stderr_only, r.stderr  # a 4-byte goal fits a 51-byte LoRa frame


@pytest.mark.parametrize("fmt,size", [("f32", 297), ("f16", 139), ("q8", 77), ("q4", 45)])
def test_quantised_messages_wire_sizes_and_error_bounds(fmt, size):
    from comms.schema import Payload, RobotMessage

    rng = np.random.default_rng(1)
    for scale in (1e-6, 0.3, 5.0):  # tiny vectors must not divide by a zero scale
        v = (rng.normal(size=64) * scale).astype(np.float32)
        data = RobotMessage.of(7, 300, 63.7, 12.25, 2047, Payload.vector(v, fmt)).encode()
        # the whole message, header included (msgpack's f32 header varies by a few bytes with the integers)
        assert len(data) == size if fmt != "f32" else abs(len(data) - size) <= 4
        m = decode_message(data)
        assert (m.sender, m.step, m.node) == (7, 300, 2047) and abs(m.x - 63.7) < 0.05 and abs(m.y - 12.25) < 0.05
        err = np.abs(m.vector() - v).max()
        bound = {"f32": 0.0, "f16": 1e-3 * np.abs(v).max() + 1e-7, "q8": np.abs(v).max() / 127 * 0.51 + 1e-4,
                 "q4": np.abs(v).max() / 7 * 0.51 + 1e-4}[fmt]
        assert err <= bound, (fmt, scale, err, bound)
    assert len(data) <= (51 if fmt == "q4" else 222 if fmt in ("q8", "f16") else 301)  # LoRa frames: slowest / fastest


def test_receivers_cope_with_mixed_message_formats():
    """A team whose senders use different formats: the channel validates each, the learned planner
    reads every vector the same way."""
    from comms.schema import Payload, RobotMessage

    v = np.linspace(-2, 2, 64).astype(np.float32)
    ch = Channel(4, LinkConfig(max_message_bytes=200))
    for i, fmt in enumerate(("f32", "f16", "q8", "q4")):
        ch.send(i, RobotMessage.of(i, 0, 1.0, 2.0, 3, Payload.vector(v, fmt)).encode(), 0.0)
    got = ch.advance(1.0)
    heard = {d.message.kind: d.message.vector() for d in got[0]}
    assert set(heard) == {"learned_f16", "learned_q8", "learned_q4"}  # f32 (297 B) is over the 200 B cap
    assert ch.counters[0].dropped["size"] == 3
    for kind, vec in heard.items():
        assert np.abs(vec - v).max() < 0.2, kind
    for bad in (bytes([0xC1, 9]) + bytes(20), bytes([0xC1, 2, 0, 0, 0]), bytes([0xC1, 2]) + bytes(9) + bytes(10)):
        with pytest.raises(MessageError):
            decode_message(bad)


def test_hostile_bytes_raise_only_message_errors():
    """No input makes decoding raise anything but MessageError (the world and robots drop and count)."""
    import zlib

    import msgpack

    from comms.schema import decode_inbox

    from comms.schema import SCHEMA_VERSION

    head = [SCHEMA_VERSION, "m", 1, 0, 0.0, 0.0, 0]
    bad = [msgpack.packb(head + ["learned_q8", b"", [0, 0]]), msgpack.packb(head + ["learned_f16", b"abc", [0, 0]]),
           msgpack.packb(head + ["map_z", b"garbage", [2, 2]]), msgpack.packb(head + ["map", b"abc", [2, 2]]),
           msgpack.packb(head + ["map_z", zlib.compress(bytes(10_000)), [2, 2]]), 5, None, b"\xc1", b"\xc1\x07" + bytes(20)]
    for data in bad:
        with pytest.raises(MessageError):
            decode_message(data)
    for data in (msgpack.packb([SCHEMA_VERSION, "i", 0, [1, 2]]), msgpack.packb([SCHEMA_VERSION, "i", "x", []]), b"\x00"):
        with pytest.raises(MessageError):
            decode_inbox(data)
    ok = decode_message(msgpack.packb(head + ["map_z", zlib.compress(bytes(4)), [2, 2]]))
    assert ok.belief().shape == (2, 2)


def test_actions_carry_planner_events_and_refuse_garbage():
    import msgpack

    from comms.schema import SCHEMA_VERSION, decode_action, encode_action

    assert decode_action(encode_action(2, 5, 17, 0.004, {"cycles_broken": 3})) == (2, 5, 17, 0.004, {"cycles_broken": 3})
    old = msgpack.packb([SCHEMA_VERSION, "a", 2, 5, 17, 0.004])  # a robot from before events were sent
    assert decode_action(old) == (2, 5, 17, 0.004, {})
    head = [SCHEMA_VERSION, "a", 2, 5, 17]
    for bad in (head + [None, {}], head + [True, {}], head + [0.1, {"k": "v"}], head + [0.1, {"k": 1.5}],
                head + [0.1, {f"k{j}": 1 for j in range(17)}], head + [0.1, {}, 0], head + [0.1, []]):
        with pytest.raises(MessageError):
            decode_action(msgpack.packb(bad))


def test_a_scenario_value_outside_its_bounds_names_the_file_and_the_key(tmp_path):
    """A value of the right type but out of bounds (loss = 1.5, latency = nan) is refused by the
    settings; the one-line error still says which file and which key."""
    from clirun import cli

    for text, key in (("loss = 1.5\n", "loss = 1.5"), ("latency = nan\n", "latency = nan")):
        f = tmp_path / "s.toml"
        f.write_text(text)
        r = cli("sim", "--generate", "1", "--scenario", f)
        assert r.returncode == 2 and str(f) in r.stderr and key in r.stderr and len(r.stderr.strip().splitlines()) == 1, \
            r.stderr
