"""Wire messages: msgpack with a versioned, fixed schema.

Every byte counted by the channel and the benchmarks is the length of these encodings, so the
byte numbers in tables are the bytes a real radio would carry. Decoding validates everything and
raises :class:`MessageError`; callers drop and count, never crash.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

import msgpack
import numpy as np

SCHEMA_VERSION = 3  # 2: scan messages carry the lattice spec; 3: and, in a robot's first scan, the node placement
LEARNED_DIM = 64  # the learned planner's message: one 1 x 64 float32 vector
LEARNED_BYTES = LEARNED_DIM * 4  # one 1x64 float32 vector

# payload kinds
KIND_NONE = "none"  # position only
KIND_LEARNED = "learned"  # 64 float32, little endian
KIND_GOAL = "goal"  # int32 goal node (frontier baseline)
KIND_MAP = "map"  # belief, int8 per cell
KIND_MAP_Z = "map_z"  # belief, int8 per cell, zlib-compressed
KIND_MAP_LEARNED = "map_learned"  # 64 float32 then the belief, int8 per cell (the paper's global_map)
KIND_MAP_DELTA = "map_delta"  # a key frame (whole belief) or the cells changed since the last broadcast, deflated
KIND_MAP_DELTA_LEARNED = "map_delta_learned"  # 64 float32 then a map_delta key frame or delta (learned-global-delta)
KIND_MAP_DELTA_LEARNED_Q4 = "map_delta_learned_q4"  # the same with the vector as q4 (34 B, learned_q4's payload)
KIND_BEACON = "beacon"  # position only, 6 bytes: sender, step, node (receivers place the node on their lattice)
# the learned vector quantised, sent in the compact wire format (below): 64 x float16 (128 B), int8
# with a per-message float16 scale (66 B), 4-bit with a float16 scale (34 B)
KIND_F16, KIND_Q8, KIND_Q4 = "learned_f16", "learned_q8", "learned_q4"
QUANTISED = {KIND_F16: 2 * LEARNED_DIM, KIND_Q8: 2 + LEARNED_DIM, KIND_Q4: 2 + LEARNED_DIM // 2}  # payload bytes
MESSAGE_FORMATS = {"f32": KIND_LEARNED, "f16": KIND_F16, "q8": KIND_Q8, "q4": KIND_Q4}
DELTA_VECTOR_FORMATS = {"f32": KIND_MAP_DELTA_LEARNED, "q4": KIND_MAP_DELTA_LEARNED_Q4}  # learned-global-delta's kinds
KINDS = (KIND_NONE, KIND_LEARNED, KIND_GOAL, KIND_MAP, KIND_MAP_Z, KIND_MAP_LEARNED, KIND_F16, KIND_Q8, KIND_Q4,
         KIND_MAP_DELTA, KIND_BEACON, KIND_MAP_DELTA_LEARNED, KIND_MAP_DELTA_LEARNED_Q4)
# kinds whose ``belief()`` a receiver merges (a map_delta's is the changed cells on an unknown map)
MAP_KINDS = (KIND_MAP, KIND_MAP_Z, KIND_MAP_LEARNED, KIND_MAP_DELTA, KIND_MAP_DELTA_LEARNED, KIND_MAP_DELTA_LEARNED_Q4)
VECTOR_KINDS = (KIND_LEARNED, KIND_MAP_LEARNED, KIND_F16, KIND_Q8, KIND_Q4, KIND_MAP_DELTA_LEARNED,
                KIND_MAP_DELTA_LEARNED_Q4)
DELTA_KINDS = (KIND_MAP_DELTA, KIND_MAP_DELTA_LEARNED, KIND_MAP_DELTA_LEARNED_Q4)  # key frames or deltas
# map kinds whose payload starts with the vector: its bytes there
VECTOR_PREFIX_BYTES = {KIND_MAP_LEARNED: LEARNED_BYTES, KIND_MAP_DELTA_LEARNED: LEARNED_BYTES,
                       KIND_MAP_DELTA_LEARNED_Q4: QUANTISED[KIND_Q4]}

# Compact wire format of the quantised kinds, so a whole message fits one small radio frame (a q4
# message is 45 B: one LoRa frame at its slowest data rates carries 51 B; q8, 77 B, fits its 222 B):
#   magic 0xC1 (a byte msgpack never emits) | kind code | sender u8 | step u16 | node u16 | x, y f16 (m)
COMPACT_MAGIC = 0xC1
_COMPACT = struct.Struct("<BBBHHee")
_COMPACT_CODES = {KIND_F16: 1, KIND_Q8: 2, KIND_Q4: 3}
_COMPACT_KINDS = {v: k for k, v in _COMPACT_CODES.items()}
BEACON_MAGIC = 0xC2  # a position beacon: magic, sender, step (u16), node (u16): 6 bytes on the wire
_BEACON = struct.Struct("<BBHH")


def quantise(vec: np.ndarray, kind: str) -> bytes:
    """The payload of a quantised kind: |error| <= scale / 2 per value (scale = max|v| / 127 or / 7)."""
    v = np.asarray(vec, np.float32).ravel()
    if kind == KIND_F16:
        return v.astype("<f2").tobytes()
    levels = 127 if kind == KIND_Q8 else 7
    scale = np.float16(max(float(np.abs(v).max()) / levels, 6.2e-5))  # >= float16's smallest normal: never 0
    q = np.clip(np.round(v / np.float32(scale)), -levels, levels).astype(np.int8)
    if kind == KIND_Q8:
        return scale.astype("<f2").tobytes() + q.tobytes()
    nib = (q + 8).astype(np.uint8)  # 1..15
    return scale.astype("<f2").tobytes() + (nib[0::2] | (nib[1::2] << 4)).astype(np.uint8).tobytes()


def dequantise(payload: bytes, kind: str) -> np.ndarray:
    if kind == KIND_F16:
        return np.frombuffer(payload, "<f2").astype(np.float32)
    scale = np.float32(np.frombuffer(payload[:2], "<f2")[0])
    if kind == KIND_Q8:
        return np.frombuffer(payload[2:], np.int8).astype(np.float32) * scale
    b = np.frombuffer(payload[2:], np.uint8)
    q = np.empty(2 * len(b), np.int8)
    q[0::2], q[1::2] = (b & 0x0F).astype(np.int8) - 8, (b >> 4).astype(np.int8) - 8
    return q.astype(np.float32) * scale


class MessageError(ValueError):
    """A message that does not decode or breaks the schema."""


# ---- map deltas (the mtsp-delta planner): a key frame or the cells changed since the last broadcast
# Payload layout (integers are unsigned LEB128 varints of at most 5 bytes; "deflate" is raw DEFLATE,
# no zlib header or checksum: the schema checks every length and value):
#   flags u8 (bit 0: key frame; the other bits 0) | seq (the sender's broadcast counter) | then
#   key frame: deflate(the whole belief, int8 row-major, H*W bytes)
#   delta:     r0 | c0 | rows | cols (the box around the changed cells; rows = cols = 0 when nothing
#              changed, and no body follows) | deflate(the box, row-major, a byte a cell: 0 = nothing
#              to merge, 1 = free, 2 = occupied, i.e. belief + 1 with unknown as "no information").
#              The encoder fills the box with the changed cells only, or with the sender's whole belief
#              there, whichever deflates smaller; a receiver writes every known cell either way.
MAX_DELTA_CELLS = 1 << 24  # a map_delta's map may hold at most this many cells (its receiver allocates H*W)
_VARINT_MAX = 5  # bytes: values below 2**35
FLAG_KEY = 1


def _varints(values) -> bytes:
    """LEB128 of non-negative integers below 2**35."""
    out = bytearray()
    for v in values:
        v = int(v)
        if not 0 <= v < 1 << (7 * _VARINT_MAX):
            raise MessageError(f"varint {v} out of range")
        while v >= 0x80:
            out.append((v & 0x7F) | 0x80)
            v >>= 7
        out.append(v)
    return bytes(out)


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    value = 0
    for k in range(_VARINT_MAX):
        if pos + k >= len(data):
            raise MessageError("map_delta header is truncated")
        b = data[pos + k]
        value |= (b & 0x7F) << (7 * k)
        if b < 0x80:
            return value, pos + k + 1
    raise MessageError(f"map_delta varint longer than {_VARINT_MAX} bytes")


def _deflate(raw: bytes) -> bytes:
    c = zlib.compressobj(9, zlib.DEFLATED, -15, 9)
    return c.compress(raw) + c.flush()


def _inflate(body: bytes, size: int, what: str) -> bytes:
    """Exactly ``size`` bytes from a raw DEFLATE stream, never more (bounded like map_z), or MessageError."""
    try:
        d = zlib.decompressobj(-15)
        raw = d.decompress(body, size + 1)
    except zlib.error as exc:
        raise MessageError(f"{what} does not decompress: {exc}") from None
    if len(raw) != size or not d.eof or d.unused_data:
        raise MessageError(f"{what} does not decompress to its {size} bytes")
    return raw


@dataclass(frozen=True)
class MapDelta:
    """A decoded map_delta payload: a key frame (``values`` the whole belief) or a box of the map
    (``box`` = r0, c0, r1, c1; ``values`` its cells, -1 where the delta says nothing)."""

    key: bool
    seq: int
    shape: tuple[int, int]
    box: tuple[int, int, int, int]
    values: np.ndarray  # int8, (r1 - r0, c1 - c0)

    @property
    def empty(self) -> bool:
        return not self.key and self.values.size == 0

    def apply(self, grid: np.ndarray) -> None:
        """Write into a copy of the sender's map: a key frame replaces it, a delta writes its known cells."""
        if self.key:
            grid[...] = self.values
            return
        r0, c0, r1, c1 = self.box
        sub = grid[r0:r1, c0:c1]
        known = self.values != -1
        sub[known] = self.values[known]

    def dense(self) -> np.ndarray:
        """The belief this payload carries: the whole map for a key frame, else the delta's cells on
        an unknown (-1) map, which a receiver merges like any shared map (it fills unknown cells)."""
        if self.key:
            return self.values
        out = np.full(self.shape, -1, np.int8)
        self.apply(out)
        return out


def encode_map_delta(belief: np.ndarray, previous: np.ndarray | None, seq: int) -> bytes:
    """The map_delta payload: a key frame when ``previous`` is None, else belief's changes from it."""
    b = np.ascontiguousarray(belief, np.int8)
    head = _varints([seq])
    if previous is None:
        return bytes([FLAG_KEY]) + head + _deflate(b.tobytes())
    if previous.shape != b.shape:
        raise MessageError(f"map_delta base of shape {previous.shape} does not match {b.shape}")
    changed = b != previous
    rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
    if rows.size == 0:
        return bytes([0]) + head + _varints([0, 0, 0, 0])
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    whole = b[r0:r1, c0:c1] + np.int8(1)
    only = np.where(changed[r0:r1, c0:c1], whole, np.int8(0))
    body = min(_deflate(only.tobytes()), _deflate(whole.tobytes()), key=len)
    return bytes([0]) + head + _varints([r0, c0, r1 - r0, c1 - c0]) + body


def decode_map_delta(payload: bytes, shape: tuple[int, int]) -> MapDelta:
    """Decode and validate a map_delta payload against its map shape; raises only MessageError."""
    h, w = shape
    if h * w > MAX_DELTA_CELLS:
        raise MessageError(f"map_delta map of {h * w} cells exceeds {MAX_DELTA_CELLS}")
    if len(payload) < 2:
        raise MessageError("map_delta payload is shorter than its header")
    flags = payload[0]
    if flags & ~FLAG_KEY:
        raise MessageError(f"unknown map_delta flags {flags:#x}")
    seq, pos = _read_varint(payload, 1)
    if flags & FLAG_KEY:
        raw = _inflate(payload[pos:], h * w, "map_delta key frame")
        values = np.frombuffer(raw, np.int8).reshape(h, w)
        if ((values < -1) | (values > 1)).any():
            raise MessageError("map_delta key frame cells must be -1, 0 or 1")
        return MapDelta(True, seq, (h, w), (0, 0, h, w), values)
    box = []
    for _ in range(4):
        v, pos = _read_varint(payload, pos)
        box.append(v)
    r0, c0, nr, nc = box
    if nr * nc == 0:
        if (r0, c0, nr, nc) != (0, 0, 0, 0) or pos != len(payload):
            raise MessageError("an empty map_delta carries a box or a body")
        return MapDelta(False, seq, (h, w), (0, 0, 0, 0), np.zeros((0, 0), np.int8))
    if r0 + nr > h or c0 + nc > w:
        raise MessageError(f"map_delta box {box} reaches past the map's shape {shape}")
    raw = np.frombuffer(_inflate(payload[pos:], nr * nc, "map_delta box"), np.uint8)
    if (raw > 2).any():
        raise MessageError("map_delta box cells must be 0, 1 or 2")
    return MapDelta(False, seq, (h, w), (r0, c0, r0 + nr, c0 + nc), (raw.astype(np.int8) - 1).reshape(nr, nc))


@dataclass(frozen=True)
class Payload:
    """What a planner adds to its robot's message; the robot owns the header (sender, step, pose)."""

    kind: str = KIND_NONE
    data: bytes = b""
    shape: tuple[int, int] = (0, 0)  # map payloads: (H, W)

    @classmethod
    def vector(cls, vec: np.ndarray, fmt: str = "f32") -> "Payload":
        """The learned planner's 64-float message, as float32 or quantised (``fmt``: f32 f16 q8 q4)."""
        v = np.asarray(vec, dtype="<f4").ravel()
        if v.size != LEARNED_DIM:
            raise MessageError(f"learned message must be {LEARNED_DIM} floats, got {v.size}")
        if fmt not in MESSAGE_FORMATS:
            raise MessageError(f"message format must be one of {', '.join(MESSAGE_FORMATS)}, got {fmt!r}")
        kind = MESSAGE_FORMATS[fmt]
        return cls(kind, v.tobytes() if kind == KIND_LEARNED else quantise(v, kind))

    @classmethod
    def map(cls, belief: np.ndarray, compress: bool = False) -> "Payload":
        raw = np.ascontiguousarray(belief, np.int8).tobytes()
        return cls(KIND_MAP_Z, zlib.compress(raw, 6), tuple(belief.shape)) if compress else \
            cls(KIND_MAP, raw, tuple(belief.shape))

    @classmethod
    def map_and_vector(cls, belief: np.ndarray, vec: np.ndarray) -> "Payload":
        v = cls.vector(vec).data
        raw = np.ascontiguousarray(belief, np.int8).tobytes()
        return cls(KIND_MAP_LEARNED, v + raw, tuple(belief.shape))

    @classmethod
    def map_delta(cls, belief: np.ndarray, previous: np.ndarray | None = None, seq: int = 0) -> "Payload":
        """A key frame of ``belief`` (``previous`` None) or its cells changed since ``previous``."""
        return cls(KIND_MAP_DELTA, encode_map_delta(belief, previous, seq), tuple(belief.shape))

    @classmethod
    def map_delta_and_vector(cls, belief: np.ndarray, previous: np.ndarray | None, seq: int,
                             vec: np.ndarray, fmt: str = "f32") -> "Payload":
        """learned-global over deltas: the 64-float vector (float32, or q4 with ``fmt``) then
        ``map_delta``'s bytes."""
        if fmt not in DELTA_VECTOR_FORMATS:
            raise MessageError(f"a map delta carries its vector as {' or '.join(DELTA_VECTOR_FORMATS)}, got {fmt!r}")
        return cls(DELTA_VECTOR_FORMATS[fmt], cls.vector(vec, fmt).data + encode_map_delta(belief, previous, seq),
                   tuple(belief.shape))

    @classmethod
    def beacon(cls) -> "Payload":
        """Position only, in 6 bytes (``agent.send_policy``: what goes out on a step the vector does not)."""
        return cls(KIND_BEACON)

    @classmethod
    def goal(cls, node: int) -> "Payload":
        return cls(KIND_GOAL, np.array([node], "<i4").tobytes())


@dataclass(frozen=True)
class RobotMessage:
    """What one robot broadcasts per step: small state plus one payload."""

    sender: int
    step: int
    x: float  # metres
    y: float
    node: int  # lattice node id the robot stands on
    kind: str = KIND_NONE
    payload: bytes = b""
    shape: tuple[int, int] = field(default=(0, 0))  # map payloads: (H, W)

    def encode(self) -> bytes:
        if self.kind not in KINDS:
            raise MessageError(f"unknown payload kind {self.kind!r}")
        if self.kind == KIND_BEACON:
            if not (0 <= self.sender < 256 and 0 <= self.node < 65536):
                raise MessageError("a beacon holds senders < 256 and nodes < 65536")
            return _BEACON.pack(BEACON_MAGIC, self.sender, self.step & 0xFFFF, self.node)
        if self.kind in _COMPACT_CODES:
            if not (0 <= self.sender < 256 and 0 <= self.node < 65536):
                raise MessageError("the compact format holds senders < 256 and nodes < 65536")
            if not (abs(self.x) <= 65504 and abs(self.y) <= 65504):
                raise MessageError("the compact format holds positions within +-65504 m")
            return _COMPACT.pack(COMPACT_MAGIC, _COMPACT_CODES[self.kind], self.sender, self.step & 0xFFFF, self.node,
                                 self.x, self.y) + bytes(self.payload)
        return msgpack.packb(
            [SCHEMA_VERSION, "m", int(self.sender), int(self.step), float(self.x), float(self.y),
             int(self.node), self.kind, bytes(self.payload), list(self.shape)],
            use_bin_type=True,
        )

    # ---- building from a header and a planner's payload
    @classmethod
    def of(cls, sender: int, step: int, x: float, y: float, node: int, payload: Payload) -> "RobotMessage":
        return cls(sender, step, x, y, node, payload.kind, payload.data, payload.shape)

    @classmethod
    def learned(cls, sender: int, step: int, x: float, y: float, node: int, vec: np.ndarray) -> "RobotMessage":
        return cls.of(sender, step, x, y, node, Payload.vector(vec))

    @classmethod
    def with_map(cls, sender: int, step: int, x: float, y: float, node: int, belief: np.ndarray,
                 compress: bool = False) -> "RobotMessage":
        return cls.of(sender, step, x, y, node, Payload.map(belief, compress))

    def vector(self) -> np.ndarray:
        """The 64 floats, whatever format they travelled in."""
        if self.kind not in VECTOR_KINDS:
            raise MessageError(f"message from robot {self.sender} carries {self.kind!r}, not a learned vector")
        if self.kind in QUANTISED:
            return dequantise(self.payload, self.kind)
        if self.kind == KIND_MAP_DELTA_LEARNED_Q4:
            return dequantise(self.payload[:VECTOR_PREFIX_BYTES[self.kind]], KIND_Q4)
        return np.frombuffer(self.payload[:LEARNED_BYTES], dtype="<f4").astype(np.float32)

    def belief(self) -> np.ndarray:
        if self.kind not in MAP_KINDS:
            raise MessageError(f"message from robot {self.sender} carries {self.kind!r}, not a map")
        if self.kind in DELTA_KINDS:
            return self.map_delta().dense()
        if self.kind == KIND_MAP_Z:
            raw = zlib.decompress(self.payload)
        elif self.kind == KIND_MAP_LEARNED:
            raw = self.payload[LEARNED_BYTES:]
        else:
            raw = self.payload
        h, w = self.shape
        if len(raw) != h * w:
            raise MessageError(f"map payload of {len(raw)} bytes does not match shape {self.shape}")
        return np.frombuffer(raw, np.int8).reshape(h, w)

    def map_delta(self) -> MapDelta:
        """The key frame or delta of a map_delta message (flags, sequence number, cells)."""
        if self.kind not in DELTA_KINDS:
            raise MessageError(f"message from robot {self.sender} carries {self.kind!r}, not a map delta")
        return decode_map_delta(self._delta_bytes(), self.shape)

    def _delta_bytes(self) -> bytes:
        return self.payload[VECTOR_PREFIX_BYTES.get(self.kind, 0):]

    def goal(self) -> int:
        if self.kind != KIND_GOAL:
            raise MessageError(f"message from robot {self.sender} carries {self.kind!r}, not a goal")
        return int(np.frombuffer(self.payload, "<i4")[0])


def decode_message(data: bytes, max_bytes: int | None = None) -> RobotMessage:
    """Decode and validate; raises MessageError naming what was wrong (and nothing else)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"a message is bytes, got {type(data).__name__}")
    data = bytes(data)
    if max_bytes is not None and len(data) > max_bytes:
        raise MessageError(f"message of {len(data)} bytes exceeds the {max_bytes}-byte cap")
    if data[:1] == bytes([COMPACT_MAGIC]):
        return _decode_compact(data)
    if data[:1] == bytes([BEACON_MAGIC]):
        if len(data) != _BEACON.size:
            raise MessageError(f"a beacon is {_BEACON.size} bytes, got {len(data)}")
        _, sender, step, node = _BEACON.unpack(data)
        return RobotMessage(sender, step, 0.0, 0.0, node, KIND_BEACON)
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several exception types on garbage
        raise MessageError(f"not msgpack: {exc}") from None
    if not isinstance(obj, list) or len(obj) != 10:
        raise MessageError("message is not a 10-field array")
    ver, tag, sender, step, x, y, node, kind, payload, shape = obj
    if ver != SCHEMA_VERSION:
        raise MessageError(f"schema version {ver!r}, expected {SCHEMA_VERSION}")
    if tag != "m":
        raise MessageError(f"wrong message tag {tag!r}")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (sender, step, node)):
        raise MessageError("sender, step and node must be integers")
    if not all(isinstance(v, (int, float)) for v in (x, y)) or not np.isfinite([x, y]).all():
        raise MessageError("position must be finite numbers")
    if kind not in KINDS:
        raise MessageError(f"unknown payload kind {kind!r}")
    if not isinstance(payload, bytes):
        raise MessageError("payload must be bytes")
    if kind == KIND_LEARNED and len(payload) != LEARNED_BYTES:
        raise MessageError(f"learned payload must be {LEARNED_BYTES} bytes, got {len(payload)}")
    if kind == KIND_GOAL and len(payload) != 4:
        raise MessageError(f"goal payload must be 4 bytes, got {len(payload)}")
    if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(s, int) and s >= 0 for s in shape)):
        raise MessageError("shape must be two non-negative integers")
    if kind in QUANTISED:
        raise MessageError(f"{kind} travels in the compact format only")
    msg = RobotMessage(sender, step, float(x), float(y), node, kind, payload, (shape[0], shape[1]))
    if kind in VECTOR_PREFIX_BYTES and len(payload) < VECTOR_PREFIX_BYTES[kind]:
        raise MessageError(f"{kind} payload must start with {VECTOR_PREFIX_BYTES[kind]} vector bytes")
    if kind in VECTOR_KINDS and not np.isfinite(msg.vector()).all():
        raise MessageError("learned vector holds NaN or infinity")
    if kind in DELTA_KINDS:
        decode_map_delta(msg._delta_bytes(), msg.shape)
    elif kind in MAP_KINDS:
        h, w = shape
        if kind == KIND_MAP_Z:
            try:
                d = zlib.decompressobj()
                raw = d.decompress(payload, h * w + 1)  # never more than the map can hold
            except zlib.error as exc:
                raise MessageError(f"map_z payload does not decompress: {exc}") from None
        else:
            raw = payload[LEARNED_BYTES:] if kind == KIND_MAP_LEARNED else payload
        if len(raw) != h * w:
            raise MessageError(f"map payload of {len(raw)} bytes does not match shape {shape}")
    return msg


def _decode_compact(data: bytes) -> RobotMessage:
    if len(data) < _COMPACT.size:
        raise MessageError(f"compact message of {len(data)} bytes is shorter than its {_COMPACT.size}-byte header")
    _, code, sender, step, node, x, y = _COMPACT.unpack_from(data)
    kind = _COMPACT_KINDS.get(code)
    if kind is None:
        raise MessageError(f"unknown compact kind code {code}")
    payload = bytes(data[_COMPACT.size:])
    if len(payload) != QUANTISED[kind]:
        raise MessageError(f"{kind} payload must be {QUANTISED[kind]} bytes, got {len(payload)}")
    if not np.isfinite([x, y]).all():
        raise MessageError("position must be finite numbers")
    msg = RobotMessage(sender, step, float(x), float(y), node, kind, payload)
    if not np.isfinite(msg.vector()).all():
        raise MessageError("learned vector holds NaN or infinity")
    return msg


# ----------------------------------------------------------------------------- world <-> robot
def encode_scan(robot: int, step: int, node: int, origin: tuple[int, int], cell: tuple[int, int],
                window: np.ndarray, map_shape: tuple[int, int], cell_size: float, *, spacing_m: float,
                utility_radius_m: float, done: bool = False, node_cells: np.ndarray | None = None) -> bytes:
    """World -> robot: the robot's pose (lattice node), its scan window (int8, 1 byte a cell), the
    lattice spec (node spacing, utility radius) the world's graph is built with and, in a robot's
    first scan, where the lattice's nodes stand on this map ((n, 2) cells, int32, row -1: no node; empty after)."""
    w = np.ascontiguousarray(window, np.int8)
    cells = b"" if node_cells is None else np.ascontiguousarray(node_cells, "<i4").tobytes()
    return msgpack.packb([SCHEMA_VERSION, "s", int(robot), int(step), int(node), list(map(int, origin)),
                          list(map(int, cell)), list(w.shape), w.tobytes(), list(map(int, map_shape)),
                          float(cell_size), bool(done), float(spacing_m), float(utility_radius_m), cells],
                         use_bin_type=True)


@dataclass
class ScanMessage:
    robot: int
    step: int
    node: int
    origin: tuple[int, int]
    cell: tuple[int, int]
    window: np.ndarray
    map_shape: tuple[int, int]
    cell_size: float
    done: bool
    spacing_m: float
    utility_radius_m: float
    node_cells: np.ndarray | None = None  # (n, 2) int32, in a robot's first scan only


def decode_scan(data: bytes) -> ScanMessage:
    try:
        v = msgpack.unpackb(data, raw=False)
        if not isinstance(v, list) or len(v) < 2 or v[0] != SCHEMA_VERSION or v[1] != "s":
            raise MessageError("not a scan message of this schema version")
        ver, tag, robot, step, node, origin, cell, shape, raw, map_shape, cs, done, spacing, radius, cells = v
        window = np.frombuffer(raw, np.int8).reshape(shape)
        node_cells = np.frombuffer(cells, "<i4").reshape(-1, 2).astype(np.int32) if cells else None
        return ScanMessage(robot, step, node, tuple(origin), tuple(cell), window, tuple(map_shape), cs, done,
                           spacing, radius, node_cells)
    except MessageError:
        raise
    except Exception as exc:
        raise MessageError(f"malformed scan message: {exc}") from None


def encode_action(robot: int, step: int, node: int, planning_time_s: float = 0.0,
                  events: dict[str, int] | None = None) -> bytes:
    """Robot -> world: the chosen waypoint, the robot's mean planning time so far and its planner's
    event counts so far (e.g. how often the learned planner's loop rules overrode the policy), for
    metrics."""
    return msgpack.packb([SCHEMA_VERSION, "a", int(robot), int(step), int(node), float(planning_time_s),
                          {str(k): int(v) for k, v in (events or {}).items()}], use_bin_type=True)


MAX_EVENT_KINDS = 16  # a planner reports a few counters; more is garbage (it goes into the summary)


def decode_action(data: bytes) -> tuple[int, int, int, float, dict[str, int]]:
    """(robot, step, node, planning time, planner events); an action without events (a robot of
    the version before they were sent) reads as none."""
    try:
        ver, tag, robot, step, node, plan, *rest = msgpack.unpackb(data, raw=False)
    except Exception as exc:
        raise MessageError(f"malformed action: {exc}") from None
    events = rest[0] if rest else {}
    if ver != SCHEMA_VERSION or tag != "a" or len(rest) > 1 or not all(isinstance(x, int) for x in (robot, step, node)) \
            or isinstance(plan, bool) or not isinstance(plan, (int, float)) or not isinstance(events, dict) \
            or len(events) > MAX_EVENT_KINDS \
            or not all(isinstance(k, str) and len(k) <= 64 and type(v) is int for k, v in events.items()):
        raise MessageError("malformed action")
    return robot, step, node, float(plan), events


def encode_inbox(step: int, messages: list[bytes]) -> bytes:
    """Channel -> robot: everything delivered for this step's decision (possibly nothing)."""
    return msgpack.packb([SCHEMA_VERSION, "i", int(step), list(messages)], use_bin_type=True)


def decode_inbox(data: bytes) -> tuple[int, list[bytes]]:
    try:
        ver, tag, step, msgs = msgpack.unpackb(data, raw=False)
    except Exception as exc:
        raise MessageError(f"malformed inbox: {exc}") from None
    if ver != SCHEMA_VERSION or tag != "i" or not isinstance(step, int) or not isinstance(msgs, list) \
            or not all(isinstance(m, bytes) for m in msgs):
        raise MessageError("malformed inbox")
    return step, msgs
