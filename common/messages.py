"""Every flexform message type (msgspec Structs, JSON on the wire) and the one codec.

Every message carries the header ``tick`` (k), ``t`` (sim s), ``stamp_ns`` (wall
clock at publish) and ``seq`` (per publisher); ``Publisher.put`` in common.bus
fills the last two. Vectors are ``[x, y]`` (tuples after decode); robot indices
are 0-based. ``decode`` raises ``MessageError`` for any bad payload: malformed JSON,
wrong or missing fields, unknown fields, non-finite or absurd (|x| > 1e6) numbers,
wrong array sizes, negative tick/seq, robot index outside [0, n_robots).
``encode`` refuses (MessageError) to produce bytes a receiver would reject, so a
NaN command can never be sent. JSON cannot carry NaN/Infinity (msgspec rejects the
tokens), and ``float | None`` fields say "undefined" instead.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec
import numpy as np

from common.topics import Kind, parse_key

LIMIT = 1e6  # |any float| above this is a bug or an attack, not a robot
MAX_INT = 2**53  # exact in every JSON reader
MAX_ITEMS = 100_000  # longest list in any message
MAX_PAYLOAD = 16 * 1024 * 1024

F = Annotated[float, msgspec.Meta(ge=-LIMIT, le=LIMIT)]  # finite, bounded
NonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=LIMIT)]
Vec2 = tuple[F, F]
Count = Annotated[int, msgspec.Meta(ge=0, le=MAX_INT)]
Index = Annotated[int, msgspec.Meta(ge=-1, le=MAX_INT)]  # -1 = "none"
RobotId = Annotated[int, msgspec.Meta(ge=0, le=100_000)]
Label = Annotated[str, msgspec.Meta(max_length=128)]
Text = Annotated[str, msgspec.Meta(max_length=8192)]
Vec2List = Annotated[list[Vec2], msgspec.Meta(max_length=MAX_ITEMS)]
FloatList = Annotated[list[F], msgspec.Meta(max_length=MAX_ITEMS)]
FloatDict = Annotated[dict[Label, F], msgspec.Meta(max_length=1024)]


class MessageError(ValueError):
    """A payload that must not reach a node: bad JSON, types, sizes or values."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


class Message(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Header of every message. stamp_ns/seq default to -1 = "not stamped yet"."""

    tick: Count
    t: NonNeg
    stamp_ns: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)] = -1
    seq: Count = -1

    def check(self, n_robots: int | None) -> str | None:
        """What msgspec constraints cannot say; returns the problem or None."""
        if self.stamp_ns < 0 or self.seq < 0:
            return "stamp_ns/seq missing (message was never stamped by a publisher)"
        robot = getattr(self, "robot", None)
        if robot is not None and n_robots is not None and robot >= n_robots:
            return f"robot {robot} outside [0, {n_robots})"
        return None


class Clock(Message):
    dt: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)]


class Odom(Message):
    robot: RobotId
    p: Vec2
    v: Vec2


class Actuation(Message):
    robot: RobotId
    u: Vec2
    braking: bool


class Detection(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    id: Count
    p: Vec2
    r: NonNeg


class Detections(Message):
    obstacles: Annotated[list[Detection], msgspec.Meta(max_length=MAX_ITEMS)]


class Sheet(Message):
    nx: Annotated[int, msgspec.Meta(ge=1, le=1000)]
    ny: Annotated[int, msgspec.Meta(ge=1, le=1000)]
    positions: Vec2List  # row-major, nx * ny particles (a mesh: nx = particles, ny = 1)
    strain_max: F  # largest entry of strains
    strains: FloatList  # one per spring, the world's spring order
    # A meshed sheet's springs as particle index pairs; empty: the nx x ny grid's structural
    # and shear springs (services/world/sheet.py grid_edges), which need not be sent.
    springs: Annotated[list[tuple[Count, Count]], msgspec.Meta(max_length=MAX_ITEMS)] = []

    def check(self, n_robots: int | None) -> str | None:
        if len(self.positions) != self.nx * self.ny:
            return f"positions has {len(self.positions)} entries, nx*ny = {self.nx * self.ny}"
        if self.springs:
            k = len(self.positions)
            if any(a >= k or b >= k for a, b in self.springs):
                return f"springs name a particle past the {k} positions"
            if len(self.strains) != len(self.springs):
                return f"strains has {len(self.strains)} entries, springs {len(self.springs)}"
        return super().check(n_robots)


class Event(Message):
    kind: Annotated[str, msgspec.Meta(min_length=1, max_length=128)]  # contact|overstretch|done|...
    detail: Text
    data: FloatDict = {}


class Truth(Message):
    """Per-tick ground truth from the world. Distances are None when undefined (< 2 bodies)."""

    min_dist_agent_agent: NonNeg | None
    min_dist_agent_obstacle: NonNeg | None
    max_pair_dist: NonNeg | None
    contact_agent_agent: Count  # contacts this tick
    contact_agent_obstacle: Count
    contact_object_obstacle: Count
    max_strain: F
    robots: Vec2List  # true positions, robot order
    obstacles: Vec2List  # true centres, scenario order

    def check(self, n_robots: int | None) -> str | None:
        if n_robots is not None and len(self.robots) != n_robots:
            return f"robots has {len(self.robots)} entries, expected {n_robots}"
        return super().check(n_robots)


class State(Message):
    robot: RobotId
    p: Vec2
    v: Vec2
    # The driver's acknowledgement: the tick of the command behind the newest actuation it sent
    # before this state (lockstep: actuation(tick - 1)). -1: no actuation yet, or that actuation
    # was its watchdog's brake (no fresh command). Default -1 keeps older recordings decodable.
    cmd_tick: Index = -1


class Cmd(Message):
    robot: RobotId
    u: Vec2
    fallback: Label = ""  # controller's fallback label, "" when the QP answer is used


class Track(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    id: Count
    p: Vec2
    v: Vec2
    r: NonNeg
    cov: Annotated[list[F], msgspec.Meta(min_length=16, max_length=16)]  # 4x4 (x,y,vx,vy) row-major
    age: NonNeg  # s since last seen


class Tracks(Message):
    tracks: Annotated[list[Track], msgspec.Meta(max_length=MAX_ITEMS)]


class ControllerStatus(Message):
    gamma: F
    e_s: F
    e_theta: F
    e_g: Vec2
    e_g_norm: NonNeg
    min_h: FloatDict  # smallest barrier value per constraint family
    qp_ms: NonNeg
    tick_ms: NonNeg
    slack: F
    fallback: Label
    infeasible: bool
    active: Annotated[list[tuple[Label, Index, Index]], msgspec.Meta(max_length=MAX_ITEMS)]
    reached: bool
    mode: Label
    # Robots the controller planned around as uncontrolled on this tick (braking on their own
    # watchdog), as [robot, why]: why in services/controller/control_status.py REASONS.
    uncontrolled: Annotated[list[tuple[RobotId, Label]], msgspec.Meta(max_length=MAX_ITEMS)] = []

    def check(self, n_robots: int | None) -> str | None:
        if n_robots is not None and any(r >= n_robots for r, _ in self.uncontrolled):
            return f"uncontrolled names a robot outside [0, {n_robots})"
        return super().check(n_robots)


class Target(Message):
    P_d: Annotated[list[Vec2], msgspec.Meta(min_length=1, max_length=MAX_ITEMS)]  # absolute
    s_d: Annotated[float, msgspec.Meta(gt=0.0, le=LIMIT)]
    theta_d: F  # rad

    def check(self, n_robots: int | None) -> str | None:
        if n_robots is not None and len(self.P_d) != n_robots:
            return f"P_d has {len(self.P_d)} entries, expected {n_robots}"
        return super().check(n_robots)


class FaultPolicyMsg(Message):
    op: Literal["set", "clear"]
    key_expr: Annotated[str, msgspec.Meta(min_length=1, max_length=512)]
    params: FloatDict = {}


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (Clock, Odom, Actuation, Detections, Sheet, Event, Truth, State, Cmd, Tracks,
                ControllerStatus, Target, FaultPolicyMsg)
}

TYPE_BY_KIND: dict[Kind, type[Message]] = {
    Kind.CLOCK: Clock,
    Kind.ODOM: Odom,
    Kind.ACTUATION: Actuation,
    Kind.DETECTIONS: Detections,
    Kind.SHEET: Sheet,
    Kind.EVENTS: Event,
    Kind.TRUTH: Truth,
    Kind.STATE: State,
    Kind.CMD: Cmd,
    Kind.TRACKS: Tracks,
    Kind.STATUS: ControllerStatus,
    Kind.TARGET: Target,
    Kind.FAULTS: FaultPolicyMsg,
}


def type_for_key(key: str) -> type[Message] | None:
    """Message type carried by a concrete flexform key; None for alive/ or foreign keys."""
    try:
        return TYPE_BY_KIND.get(parse_key(key).kind)
    except ValueError:
        return None


def _enc_hook(obj: Any) -> Any:
    # Let cores hand numpy straight in: arrays -> lists, numpy scalars -> Python numbers.
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)
_DECODERS = {cls: msgspec.json.Decoder(cls) for cls in MESSAGE_TYPES.values()}


def decode(msg_type: type[Message], payload: bytes, *, n_robots: int | None = None) -> Message:
    """Bytes -> validated message; MessageError(reason) for anything bad."""
    decoder = _DECODERS.get(msg_type)
    if decoder is None:
        raise TypeError(f"{msg_type!r} is not a registered message type")
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageError(f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD:
        raise MessageError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    try:
        msg = decoder.decode(payload)
    except msgspec.DecodeError as e:  # includes ValidationError
        raise MessageError(str(e)) from None
    except Exception as e:  # the contract is "only MessageError", whatever msgspec trips on
        raise MessageError(f"{type(e).__name__}: {e}") from None
    problem = msg.check(n_robots)
    if problem:
        raise MessageError(problem)
    return msg


def encode(msg: Message, *, check: bool = True) -> bytes:
    """Message -> JSON bytes. With check, MessageError if a receiver would reject them."""
    try:
        data = _ENCODER.encode(msg)
    except (TypeError, OverflowError) as e:  # unsupported type (enc_hook), huge int
        raise MessageError(f"cannot encode {type(msg).__name__}: {e}") from None
    if check:
        try:
            decode(type(msg), data)
        except MessageError as e:
            hint = " (NaN/inf encode as null)" if "got `null`" in e.reason else ""
            raise MessageError(f"refusing to encode {type(msg).__name__}: {e.reason}{hint}") from None
    return data


def schema(msg_type: type[Message]) -> dict[str, Any]:
    """JSON Schema of a message type (for the recorder's MCAP channels)."""
    return msgspec.json.schema(msg_type)
