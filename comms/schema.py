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

SCHEMA_VERSION = 2  # 2: scan messages carry the lattice spec
LEARNED_DIM = 64  # the learned planner's message: one 1 x 64 float32 vector
LEARNED_BYTES = LEARNED_DIM * 4  # one 1x64 float32 vector

# payload kinds
KIND_NONE = "none"  # position only
KIND_LEARNED = "learned"  # 64 float32, little endian
KIND_GOAL = "goal"  # int32 goal node (frontier baseline)
KIND_MAP = "map"  # belief, int8 per cell
KIND_MAP_Z = "map_z"  # belief, int8 per cell, zlib-compressed
KIND_MAP_LEARNED = "map_learned"  # 64 float32 then the belief, int8 per cell (the paper's global_map)
# the learned vector quantised, sent in the compact wire format (below): 64 x float16 (128 B), int8
# with a per-message float16 scale (66 B), 4-bit with a float16 scale (34 B)
KIND_F16, KIND_Q8, KIND_Q4 = "learned_f16", "learned_q8", "learned_q4"
QUANTISED = {KIND_F16: 2 * LEARNED_DIM, KIND_Q8: 2 + LEARNED_DIM, KIND_Q4: 2 + LEARNED_DIM // 2}  # payload bytes
MESSAGE_FORMATS = {"f32": KIND_LEARNED, "f16": KIND_F16, "q8": KIND_Q8, "q4": KIND_Q4}
KINDS = (KIND_NONE, KIND_LEARNED, KIND_GOAL, KIND_MAP, KIND_MAP_Z, KIND_MAP_LEARNED, KIND_F16, KIND_Q8, KIND_Q4)
MAP_KINDS = (KIND_MAP, KIND_MAP_Z, KIND_MAP_LEARNED)
VECTOR_KINDS = (KIND_LEARNED, KIND_MAP_LEARNED, KIND_F16, KIND_Q8, KIND_Q4)

# Compact wire format of the quantised kinds, so a whole message fits one small radio frame (a q4
# message is 45 B: one LoRa frame at its slowest data rates carries 51 B; q8, 77 B, fits its 222 B):
#   magic 0xC1 (a byte msgpack never emits) | kind code | sender u8 | step u16 | node u16 | x, y f16 (m)
COMPACT_MAGIC = 0xC1
_COMPACT = struct.Struct("<BBBHHee")
_COMPACT_CODES = {KIND_F16: 1, KIND_Q8: 2, KIND_Q4: 3}
_COMPACT_KINDS = {v: k for k, v in _COMPACT_CODES.items()}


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
        return np.frombuffer(self.payload[:LEARNED_BYTES], dtype="<f4").astype(np.float32)

    def belief(self) -> np.ndarray:
        if self.kind not in MAP_KINDS:
            raise MessageError(f"message from robot {self.sender} carries {self.kind!r}, not a map")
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
    if kind == KIND_MAP_LEARNED and len(payload) < LEARNED_BYTES:
        raise MessageError(f"map_learned payload must start with {LEARNED_BYTES} vector bytes")
    if kind in VECTOR_KINDS and not np.isfinite(msg.vector()).all():
        raise MessageError("learned vector holds NaN or infinity")
    if kind in MAP_KINDS:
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
                utility_radius_m: float, done: bool = False) -> bytes:
    """World -> robot: the robot's pose (lattice node), its scan window (int8, 1 byte a cell) and
    the lattice spec (node spacing, utility radius) the world's graph is built with."""
    w = np.ascontiguousarray(window, np.int8)
    return msgpack.packb([SCHEMA_VERSION, "s", int(robot), int(step), int(node), list(map(int, origin)),
                          list(map(int, cell)), list(w.shape), w.tobytes(), list(map(int, map_shape)),
                          float(cell_size), bool(done), float(spacing_m), float(utility_radius_m)], use_bin_type=True)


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


def decode_scan(data: bytes) -> ScanMessage:
    try:
        v = msgpack.unpackb(data, raw=False)
        if not isinstance(v, list) or len(v) < 2 or v[0] != SCHEMA_VERSION or v[1] != "s":
            raise MessageError("not a scan message of this schema version")
        ver, tag, robot, step, node, origin, cell, shape, raw, map_shape, cs, done, spacing, radius = v
        window = np.frombuffer(raw, np.int8).reshape(shape)
        return ScanMessage(robot, step, node, tuple(origin), tuple(cell), window, tuple(map_shape), cs, done,
                           spacing, radius)
    except MessageError:
        raise
    except Exception as exc:
        raise MessageError(f"malformed scan message: {exc}") from None


def encode_action(robot: int, step: int, node: int, planning_time_s: float = 0.0) -> bytes:
    """Robot -> world: the chosen waypoint, and the robot's mean planning time so far (for metrics)."""
    return msgpack.packb([SCHEMA_VERSION, "a", int(robot), int(step), int(node), float(planning_time_s)],
                         use_bin_type=True)


def decode_action(data: bytes) -> tuple[int, int, int, float]:
    try:
        ver, tag, robot, step, node, plan = msgpack.unpackb(data, raw=False)
    except Exception as exc:
        raise MessageError(f"malformed action: {exc}") from None
    if ver != SCHEMA_VERSION or tag != "a" or not all(isinstance(x, int) for x in (robot, step, node)):
        raise MessageError("malformed action")
    return robot, step, node, float(plan)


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
