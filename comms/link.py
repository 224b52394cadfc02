"""The radio medium's link model: plain code fed with messages and a simulated clock.

No Zenoh here, so the in-process episode runner, the benchmarks and the distributed channel
process all apply the very same model with the same settings and the same seed.

Model, per message from sender s at simulated time t:
  1. size cap (drop "size"), schema check and sender check (drop "malformed");
  2. the sender's transmitter serialises it: a token bucket of ``burst_bytes`` refilled at
     ``bandwidth_bps`` (netem ``rate`` when the burst is 0): a 62.5 kB map at 9.6 kbps holds the
     transmitter for 52 s;
  3. then per directed link s -> r (a broadcast reaches every other live robot): range (drop
     "range"), Gilbert-Elliott burst loss (drop "burst"), independent loss (drop "loss"), bounded
     in-flight queue (tail drop "queue"), and arrival at departure + latency + jitter.
Upload bytes count each broadcast once; download bytes count each delivered copy.
"""

from __future__ import annotations

import heapq
import math
import re
from dataclasses import asdict, dataclass, field

import numpy as np

from comms.schema import MessageError, RobotMessage, decode_message
from comms.spec import SpecError, check_fields, opt

DROP_CAUSES = ("size", "malformed", "range", "burst", "loss", "queue", "receiver_lost")


class ChannelConfigError(SpecError):
    """A link setting that cannot be used (the message says which and what is allowed)."""


_RATE_RE = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*([kmg]?)(bps|bit/s|b/s|Bps|B/s)?\s*$", re.IGNORECASE)


def parse_rate(text: str | float | int | None) -> float | None:
    """'9.6kbps' -> 9600.0 bits per second; 'none'/'inf'/None -> unlimited (None)."""
    if text is None:
        return None
    if isinstance(text, (int, float)):
        if not (text > 0 and math.isfinite(text)):
            raise ChannelConfigError(f"--bandwidth must be positive, finite bits/s, got {text}")
        return float(text)
    t = text.strip()
    if t.lower() in ("", "none", "inf", "unlimited"):
        return None
    m = _RATE_RE.match(t)
    if not m:
        raise ChannelConfigError(f"cannot parse bandwidth {text!r}: use e.g. 9.6kbps, 100kbps, 2Mbps (bits per second)")
    value = float(m.group(1)) * {"": 1, "k": 1e3, "m": 1e6, "g": 1e9}[m.group(2).lower()]
    unit = m.group(3) or "bps"
    if unit in ("Bps", "B/s"):
        value *= 8
    if value <= 0:
        raise ChannelConfigError(f"--bandwidth must be positive, got {text!r}")
    return value


def parse_gilbert(text) -> tuple[float, float] | None:
    """'P_GB,P_BG' -> (p good->bad, p bad->good); 'none'/'off'/None -> no burst loss."""
    if text is None or (isinstance(text, (tuple, list)) and not text):
        return None
    if isinstance(text, (tuple, list)):
        return tuple(float(v) for v in text)
    if str(text).strip().lower() in ("", "none", "off"):
        return None
    try:
        a, b = (float(v) for v in str(text).split(","))
    except ValueError:
        raise ChannelConfigError(f"--gilbert takes two probabilities 'P_GB,P_BG', got {text!r}") from None
    return a, b


def _ms(ms):
    return None if ms is None else float(ms) / 1e3


def _to_ms(s):
    return s * 1e3


def _rate_text(bps):
    return f"{bps:g}bps"


@dataclass(frozen=True)
class LinkConfig:
    """Per-link radio settings; every time is simulated seconds, every size bytes. Each field
    declares its flag (``comms.spec.opt``): adding a link setting here adds it to every episode
    command, to scenario files and to the finiteness checks."""

    bandwidth_bps: float | None = opt(None, flag="--bandwidth", unit="bit/s", cli_type=str, parse=parse_rate,
                                      show=_rate_text, lo=0, lo_open=True,
                                      help="Link rate in bits/s per sender, e.g. 9.6kbps, 100kbps, 2Mbps (default unlimited).")
    burst_bytes: int = opt(0, flag="--burst", unit="B", lo=0,
                           help="Token-bucket allowance in bytes sent at once before the rate applies.")
    latency_s: float = opt(0.0, flag="--latency", unit="ms", parse=_ms, show=_to_ms, lo=0,
                           help="One-way link latency in milliseconds (simulated time).")
    jitter_s: float = opt(0.0, flag="--jitter", unit="ms", parse=_ms, show=_to_ms, lo=0,
                          help="Uniform latency jitter +/- in milliseconds.")
    loss: float = opt(0.0, flag="--loss", lo=0, hi=1, help="Independent loss probability per message and link, in [0, 1].")
    gilbert: tuple[float, float] | None = opt(None, flag="--gilbert", cli_type=str, parse=parse_gilbert,
                                              show=lambda g: ",".join(f"{p:g}" for p in g), lo=0, hi=1,
                                              help="Bursty loss: 'P_GB,P_BG', Gilbert-Elliott good->bad and bad->good "
                                                   "probabilities per message.")
    range_m: float | None = opt(None, flag="--range", unit="m", lo=0, lo_open=True,
                                help="Communication range in metres (no link beyond it; default unlimited).")
    max_message_bytes: int | None = opt(None, flag="--max-message-bytes", unit="B", lo=1,
                                        help="Size cap per message in bytes; larger ones are dropped and counted (default: none).")
    queue: int | None = opt(None, flag="--queue", lo=1,
                            help="Messages in flight per directed link before tail drop (default unbounded).")

    def __post_init__(self) -> None:
        if self.gilbert is not None:
            object.__setattr__(self, "gilbert", tuple(self.gilbert))
            if len(self.gilbert) != 2:
                raise ChannelConfigError(f"--gilbert needs two probabilities P_GB,P_BG in [0, 1], got {self.gilbert}")
        check_fields(self, ChannelConfigError)

    def validate(self) -> "LinkConfig":
        """Checked on construction (``__post_init__``); kept so callers can chain it."""
        return self

    def describe(self) -> dict:
        d = asdict(self)
        d["gilbert"] = list(self.gilbert) if self.gilbert else None
        return d


@dataclass
class RobotCounters:
    """Per-robot traffic. ``sent``/``delivered``/``dropped`` count link copies (one per receiver)
    of this robot's messages, so sent = delivered + dropped + in flight holds exactly."""

    upload_bytes: int = 0
    upload_messages: int = 0
    sent: int = 0
    sent_bytes: int = 0
    delivered: int = 0
    delivered_bytes: int = 0
    dropped: dict[str, int] = field(default_factory=lambda: {c: 0 for c in DROP_CAUSES})
    download_bytes: int = 0
    download_messages: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Delivery:
    """One delivered copy: the wire bytes (what a radio carries on) and the message they decode
    to, decoded once when the channel validated it, so no receiver decodes it again."""

    data: bytes
    message: RobotMessage


@dataclass(order=True)
class _InFlight:
    arrival: float
    seq: int
    sender: int = field(compare=False)
    receiver: int = field(compare=False)
    delivery: Delivery = field(compare=False)


class Channel:
    """The radio medium between ``n`` robots. Feed it ``send`` and read ``receive``; clock in seconds."""

    def __init__(self, n: int, config: LinkConfig | None = None, seed: int = 0):
        self.n = n
        self.config = (config or LinkConfig()).validate()
        self.rng = np.random.default_rng(seed)
        self.counters = [RobotCounters() for _ in range(n)]
        self.alive = np.ones(n, bool)
        self.positions: dict[int, tuple[float, float]] = {}
        self._flight: list[_InFlight] = []
        self._seq = 0
        self._tokens = np.full(n, float(self.config.burst_bytes))
        self._tx_time = np.zeros(n)  # when each transmitter was last settled
        self._bad = np.zeros((n, n), bool)  # Gilbert-Elliott state per directed link
        self._in_flight = np.zeros((n, n), np.int64)
        self.events: list[dict] = []  # per-link outcomes since the last drain (for visualisation)

    # ------------------------------------------------------------------ inputs
    def set_positions(self, positions: dict[int, tuple[float, float]]) -> None:
        self.positions.update(positions)

    def set_alive(self, robot: int, alive: bool) -> None:
        self.alive[robot] = alive

    def _drop(self, s: int, r: int | None, cause: str, nbytes: int, copies: int = 1) -> None:
        c = self.counters[s]
        c.sent += copies
        c.sent_bytes += nbytes * copies
        c.dropped[cause] += copies
        self.events.append({"from": s, "to": r, "bytes": nbytes, "outcome": cause})

    def send(self, sender: int, data: bytes, t: float, message: RobotMessage | None = None) -> RobotMessage | None:
        """Sender broadcasts ``data`` at simulated time ``t`` to every other live robot.

        ``message``, when the caller already decoded ``data``, saves decoding it again. Returns the
        validated message, or None when the broadcast was dropped whole (size cap, malformed)."""
        cfg = self.config
        receivers = [r for r in range(self.n) if r != sender and self.alive[r]]
        size = len(data)
        c = self.counters[sender]
        if cfg.max_message_bytes is not None and size > cfg.max_message_bytes:
            for r in receivers:
                self._drop(sender, r, "size", size)
            return None
        try:
            msg = message if message is not None else decode_message(data)
            if msg.sender != sender:
                raise MessageError(f"claims sender {msg.sender}")
        except MessageError:
            for r in receivers:
                self._drop(sender, r, "malformed", size)
            return None
        delivery = Delivery(data, msg)
        # transmitter: token bucket / serialisation, once per broadcast
        depart = t
        if cfg.bandwidth_bps is not None:
            rate = cfg.bandwidth_bps / 8.0  # bytes per second
            now = max(t, self._tx_time[sender])
            tokens = min(float(cfg.burst_bytes), self._tokens[sender] + rate * (now - self._tx_time[sender]))
            if tokens >= size and cfg.burst_bytes > 0:
                tokens -= size
                depart = now
            else:
                depart = now + (size - max(tokens, 0.0)) / rate
                tokens = 0.0
            self._tokens[sender] = tokens
            self._tx_time[sender] = depart
        c.upload_bytes += size
        c.upload_messages += 1
        for r in receivers:
            if cfg.range_m is not None and not self._in_range(sender, r):
                self._drop(sender, r, "range", size)
                continue
            if cfg.gilbert is not None:
                p_gb, p_bg = cfg.gilbert
                if self._bad[sender, r]:
                    self._bad[sender, r] = self.rng.random() >= p_bg
                else:
                    self._bad[sender, r] = self.rng.random() < p_gb
                if self._bad[sender, r]:
                    self._drop(sender, r, "burst", size)
                    continue
            if cfg.loss > 0 and self.rng.random() < cfg.loss:
                self._drop(sender, r, "loss", size)
                continue
            if cfg.queue is not None and self._in_flight[sender, r] >= cfg.queue:
                self._drop(sender, r, "queue", size)
                continue
            jitter = self.rng.uniform(-cfg.jitter_s, cfg.jitter_s) if cfg.jitter_s > 0 else 0.0
            arrival = depart + max(0.0, cfg.latency_s + jitter)
            self._seq += 1
            heapq.heappush(self._flight, _InFlight(arrival, self._seq, sender, r, delivery))
            self._in_flight[sender, r] += 1
            c.sent += 1
            c.sent_bytes += size
        return msg

    def _in_range(self, s: int, r: int) -> bool:
        if s not in self.positions or r not in self.positions:
            return True
        (x0, y0), (x1, y1) = self.positions[s], self.positions[r]
        return math.hypot(x1 - x0, y1 - y0) <= self.config.range_m

    # ------------------------------------------------------------------ outputs
    def advance(self, t: float) -> dict[int, list[Delivery]]:
        """Deliver everything that has arrived by ``t``: receiver -> deliveries, in arrival order."""
        out: dict[int, list[Delivery]] = {}
        while self._flight and self._flight[0].arrival <= t:
            m = heapq.heappop(self._flight)
            self._in_flight[m.sender, m.receiver] -= 1
            if not self.alive[m.receiver]:
                self._drop_in_flight(m, "receiver_lost")
                continue
            size = len(m.delivery.data)
            cs, cr = self.counters[m.sender], self.counters[m.receiver]
            cs.delivered += 1
            cs.delivered_bytes += size
            cr.download_bytes += size
            cr.download_messages += 1
            out.setdefault(m.receiver, []).append(m.delivery)
            self.events.append({"from": m.sender, "to": m.receiver, "bytes": size, "outcome": "delivered"})
        return out

    def _drop_in_flight(self, m: _InFlight, cause: str) -> None:
        # a copy already counted as sent: move it to dropped
        self.counters[m.sender].dropped[cause] += 1
        self.events.append({"from": m.sender, "to": m.receiver, "bytes": len(m.delivery.data), "outcome": cause})

    def in_flight(self, sender: int | None = None) -> int:
        if sender is None:
            return int(self._in_flight.sum())
        return int(self._in_flight[sender].sum())

    def drain_events(self) -> list[dict]:
        ev, self.events = self.events, []
        return ev

    def summary(self) -> dict:
        drops = {c: sum(k.dropped[c] for k in self.counters) for c in DROP_CAUSES}
        return {
            "sent": sum(k.sent for k in self.counters),
            "delivered": sum(k.delivered for k in self.counters),
            "dropped": drops,
            "in_flight": self.in_flight(),
        }
