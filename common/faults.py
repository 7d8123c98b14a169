"""Seeded receive-side faults: drop, burst loss, delay, jitter, reordering (pure).

A ``FaultPolicy`` applies to the keys its expression covers (relative to
``flexform/<ns>/``, Zenoh syntax: ``robot/*/state``, ``robot/**``). For every
message ``FaultLayer.decide(key, msg, now, lockstep)`` answers when the node sees
it: ``[]`` (dropped) or ``[(deliver_at, msg)]``. No Zenoh session, clock or
thread here: common.bus calls it on the node's thread.

Every random draw is a pure function of (seed, policy key, message key, seq):
uniforms come from blake2b of those four, so a lockstep run replays exactly and
every receiver of a key takes the same decision. Burst loss is a Gilbert-Elliott
chain over seq (good -> bad with p_enter, bad -> good with p_leave, loss in the
bad state); to stay pure and bounded the chain restarts every ``BLOCK`` seqs
from its stationary distribution, drawn from the hash of the block start.

Units: lockstep delays are ticks counted from the message's own tick
(deliver_at = tick + delay + jitter draw, fractions round up, jitter uniform over
the integers -J..J); realtime delays are milliseconds from arrival
(deliver_at = now + (delay + U(-jitter, jitter)) / 1000). ``from_tick``/``to_tick``
limit a policy to messages with from_tick <= tick < to_tick (both modes).
Several policies on one key compose: dropped if any drops, delays add.

Never faulted (PROTECTED): admin/faults (the policy channel itself), world/truth
and world/events (the observer's ground truth), controller/status and
supervisor/events (how the world learns that the run is over: it ends the run on
the status that holds the target, or on the supervisor's halt). Liveliness tokens
are not samples and never reach the layer.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import zenoh

from common.toml_fields import ConfigError, _Reader, read_toml
from common.topics import relative

# never faulted: the policy channel, the observers' ground truth, the run's end, the supervisor's
PROTECTED = tuple(relative(t) for t in ("faults", "truth", "events", "status", "supervisor_events"))
BLOCK = 4096  # Gilbert-Elliott chain restarts every BLOCK seqs (bounded, pure)
MAX_UNITS = 1e6  # longest delay, jitter or reorder step (ticks or ms)
MAX_TICK = 2**53

# Flat parameter name (FaultPolicyMsg.params, CLI name=value) -> (field, lo, hi, integer)
PARAMS: dict[str, tuple[str, float, float, bool]] = {
    "drop": ("drop", 0.0, 1.0, False),
    "delay": ("delay", 0.0, MAX_UNITS, False),
    "jitter": ("jitter", 0.0, MAX_UNITS, False),
    "reorder": ("reorder", 0.0, 1.0, False),
    "reorder_by": ("reorder_by", 0.0, MAX_UNITS, False),
    "burst.p_enter": ("burst_p_enter", 0.0, 1.0, False),
    "burst.p_leave": ("burst_p_leave", 0.0, 1.0, False),
    "burst.loss": ("burst_loss", 0.0, 1.0, False),
    "from_tick": ("from_tick", 0, MAX_TICK, True),
    "to_tick": ("to_tick", 0, MAX_TICK, True),
}
_U64 = float(2**64)


@dataclass(frozen=True)
class FaultPolicy:
    """What happens to the messages on the keys `key` covers."""

    key: str  # key expression relative to flexform/<ns>/
    drop: float = 0.0  # independent loss probability
    delay: float = 0.0  # ticks (lockstep) or ms (realtime)
    jitter: float = 0.0  # +- this much on top of delay, same unit
    reorder: float = 0.0  # probability a message is held back reorder_by more
    reorder_by: float = 2.0  # must exceed the spacing of messages to overtake the next one
    burst_p_enter: float = 0.0  # Gilbert-Elliott: good -> bad per message
    burst_p_leave: float = 1.0  # bad -> good per message
    burst_loss: float = 1.0  # loss probability in the bad state
    from_tick: int | None = None  # active for from_tick <= tick < to_tick
    to_tick: int | None = None

    @property
    def bursty(self) -> bool:
        return self.burst_p_enter > 0.0

    def params(self) -> dict[str, float]:
        """The non-default parameters by flat name (what FaultPolicyMsg carries)."""
        default, out = FaultPolicy(self.key), {}
        for name, (fld, *_rest) in PARAMS.items():
            v = getattr(self, fld)
            if v is not None and v != getattr(default, fld):
                out[name] = float(v)
        return out

    def describe(self) -> str:
        p = self.params()
        return f"{self.key} " + (" ".join(f"{k}={v:g}" for k, v in p.items()) or "(no effect)")


def make_policy(key: str, params: Mapping[str, object], source: str = "<faults>",
                prefix: str = "") -> FaultPolicy:
    """Validated policy from flat parameters; ConfigError names source and field."""
    key = check_key(key, source, f"{prefix}key")
    kwargs: dict[str, object] = {}
    for name, value in params.items():
        spec = PARAMS.get(name)
        if spec is None:
            raise ConfigError(source, f"{prefix}{name}",
                              f"unknown fault parameter (expected one of {', '.join(PARAMS)})")
        fld, lo, hi, integer = spec
        kwargs[fld] = _number(value, source, f"{prefix}{name}", lo, hi, integer)
    pol = FaultPolicy(key, **kwargs)
    if pol.from_tick is not None and pol.to_tick is not None and pol.to_tick <= pol.from_tick:
        raise ConfigError(source, f"{prefix}to_tick",
                          f"expected > from_tick ({pol.from_tick}), got {pol.to_tick}")
    return pol


def _number(v: object, source: str, fld: str, lo: float, hi: float, integer: bool) -> float | int:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(source, fld, f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise ConfigError(source, fld, f"expected a finite number, got {v!r}")
    if integer and not float(v).is_integer():
        raise ConfigError(source, fld, f"expected an integer tick, got {v!r}")
    if not lo <= v <= hi:
        raise ConfigError(source, fld, f"expected {lo:g} <= value <= {hi:g}, got {v!r}")
    return int(v) if integer else float(v)


def check_key(key: object, source: str = "<faults>", fld: str = "key") -> str:
    """A key expression relative to flexform/<ns>/, canonical; ConfigError otherwise."""
    if not isinstance(key, str) or not key:
        raise ConfigError(source, fld, f"expected a key expression like \"robot/*/state\", got {key!r}")
    if key.startswith("flexform/"):
        raise ConfigError(source, fld, f"expected a key relative to flexform/<ns>/ (e.g. "
                                       f"{key.split('/', 2)[-1]!r}), got {key!r}")
    try:
        ke = zenoh.KeyExpr(key)
    except Exception:  # zenoh.ZError: empty chunk, stray '/', ...
        raise ConfigError(source, fld, f"not a valid Zenoh key expression: {key!r}") from None
    for p in PROTECTED:
        if zenoh.KeyExpr(p).includes(ke):
            raise ConfigError(source, fld, f"{p} is never faulted (it is the observer's or the "
                                           f"fault channel); faultable: everything else")
    return str(ke)


# ---------------------------------------------------------------- files and the CLI syntax


def load_faults(path: str | Path) -> tuple[FaultPolicy, ...]:
    """A faults TOML file -> policies; ConfigError(file, field, problem) on any mistake.

        [[fault]]
        key = "robot/*/state"
        drop = 0.1
        delay = 3          # ticks in lockstep, ms in realtime
        jitter = 1
        burst = { p_enter = 0.01, p_leave = 0.2, loss = 1.0 }
        from_tick = 200    # optional window: from_tick <= tick < to_tick
        to_tick = 300
    """
    src = str(path)
    data = read_toml(path, "faults")
    return parse_faults(data, src)


def parse_faults(data: dict, source: str = "<faults>") -> tuple[FaultPolicy, ...]:
    r = _Reader(source, data)
    items = r.get("fault", [])
    r.check_unknown()
    if not isinstance(items, list):
        raise r.fail("fault", "expected an array of tables [[fault]]")
    out = []
    for k, item in enumerate(items):
        prefix = f"fault[{k}]."
        if not isinstance(item, dict):
            raise ConfigError(source, f"fault[{k}]", "expected a table")
        flat = {name: v for name, v in item.items() if name not in ("key", "burst")}
        burst = item.get("burst", {})
        if not isinstance(burst, dict):
            raise ConfigError(source, f"{prefix}burst", "expected a table {p_enter, p_leave, loss}")
        flat.update({f"burst.{name}": v for name, v in burst.items()})
        if "key" not in item:
            raise ConfigError(source, f"{prefix}key", "missing")
        out.append(make_policy(item["key"], flat, source, prefix))
    return tuple(out)


def parse_assignments(words: Iterable[str], source: str = "flexform faults set") -> dict[str, float]:
    """["drop=0.1", "delay=3", "burst.p_enter=0.01"] -> flat params (validated by make_policy)."""
    out: dict[str, float] = {}
    for w in words:
        name, eq, value = w.partition("=")
        if not eq or not name:
            raise ConfigError(source, w, "expected name=value, e.g. drop=0.1 delay=3")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(source, name, f"expected a number, got {value!r}") from None
    return out


# ---------------------------------------------------------------- the decisions


def uniforms(seed: int, policy_key: str, key: str, seq: int) -> tuple[float, ...]:
    """Five uniforms in [0, 1): drop, chain, burst loss, jitter, reorder."""
    h = hashlib.blake2b(f"{seed}|{policy_key}|{key}|{seq}".encode(), digest_size=40).digest()
    return tuple(x / _U64 for x in struct.unpack("<5Q", h))


class _Chain:
    """Gilbert-Elliott states of one (policy, key) by seq, computed once, block by block."""

    def __init__(self, seed: int, pol: FaultPolicy, key: str):
        self.seed, self.pol, self.key = seed, pol, key
        self.blocks: dict[int, bytearray] = {}

    def bad(self, seq: int) -> bool:
        b, i = divmod(seq, BLOCK)
        states = self.blocks.get(b)
        if states is None:
            if len(self.blocks) > 64:  # old blocks are never asked for again in a live run
                self.blocks.pop(min(self.blocks))
            states = self.blocks[b] = bytearray()
        pol, start = self.pol, b * BLOCK
        while len(states) <= i:
            s = start + len(states)
            u = uniforms(self.seed, pol.key, self.key, s)[1]
            if not states:  # block start: the stationary distribution
                pi_bad = pol.burst_p_enter / (pol.burst_p_enter + pol.burst_p_leave) \
                    if pol.burst_p_enter + pol.burst_p_leave > 0 else 0.0
                states.append(u < pi_bad)
            elif states[-1]:
                states.append(not (u < pol.burst_p_leave))
            else:
                states.append(u < pol.burst_p_enter)
        return bool(states[i])


class FaultLayer:
    """The policy table of one node plus its counters (see the module docstring)."""

    def __init__(self, policies: Iterable[FaultPolicy] = (), seed: int = 0):
        self.seed = int(seed)
        self.policies: list[FaultPolicy] = list(policies)
        self.counts: dict[str, dict[str, int]] = {}
        self._match: dict[str, tuple[FaultPolicy, ...]] = {}
        self._chains: dict[tuple[int, str], _Chain] = {}

    # -- the table ----------------------------------------------------------------------
    def set(self, pol: FaultPolicy) -> bool:
        """Add pol, or replace the policy with the same key expression; False if already so."""
        if pol in self.policies:
            return False
        self.policies = [p for p in self.policies if p.key != pol.key] + [pol]
        self._changed()
        return True

    def clear(self, key_expr: str = "**") -> int:
        """Remove every policy whose expression key_expr includes; returns how many."""
        cover = zenoh.KeyExpr(key_expr)
        keep = [p for p in self.policies if not cover.includes(zenoh.KeyExpr(p.key))]
        removed = len(self.policies) - len(keep)
        self.policies = keep
        self._changed()
        return removed

    def _changed(self) -> None:
        self._match.clear()
        self._chains.clear()

    def matching(self, key: str) -> tuple[FaultPolicy, ...]:
        got = self._match.get(key)
        if got is None:
            if any(key == p or key.startswith(p + "/") for p in PROTECTED):
                got = ()
            else:
                ke = zenoh.KeyExpr(key)
                got = tuple(p for p in self.policies if zenoh.KeyExpr(p.key).includes(ke))
            self._match[key] = got
        return got

    # -- one message --------------------------------------------------------------------
    def decide(self, key: str, msg, now: float, lockstep: bool) -> list[tuple[float, object]]:
        """[] or [(deliver_at, msg)] for msg (with .tick and .seq) arriving on key at now."""
        pols = self.matching(key)
        if not pols:
            return [(now, msg)]
        total = 0.0
        for pol in pols:
            if (pol.from_tick is not None and msg.tick < pol.from_tick) or \
                    (pol.to_tick is not None and msg.tick >= pol.to_tick):
                continue
            u_drop, _, u_loss, u_jit, u_re = uniforms(self.seed, pol.key, key, msg.seq)
            lost = u_drop < pol.drop
            if not lost and pol.bursty:
                lost = u_loss < pol.burst_loss and self._chain(pol, key).bad(msg.seq)
            if lost:
                self._count(key, "dropped")
                return []
            total += _delay(pol, u_jit, u_re, lockstep)
        at = msg.tick + total if lockstep else now + total / 1000.0
        if at > now:
            self._count(key, "delayed")
            return [(at, msg)]
        return [(now, msg)]

    def _chain(self, pol: FaultPolicy, key: str) -> _Chain:
        c = self._chains.get((id(pol), key))
        if c is None:
            c = self._chains[(id(pol), key)] = _Chain(self.seed, pol, key)
        return c

    def _count(self, key: str, what: str) -> None:
        c = self.counts.get(key)
        if c is None:
            c = self.counts[key] = {"dropped": 0, "delayed": 0}
        c[what] += 1

    def snapshot(self) -> list[dict]:
        return [asdict(p) for p in self.policies]


def _delay(pol: FaultPolicy, u_jit: float, u_re: float, lockstep: bool) -> float:
    extra = pol.reorder_by if u_re < pol.reorder else 0.0
    if lockstep:
        J = int(round(pol.jitter))
        jit = min(int(u_jit * (2 * J + 1)), 2 * J) - J if J else 0
        return float(max(0, math.ceil(pol.delay + jit + extra - 1e-9)))
    return max(0.0, pol.delay + pol.jitter * (2.0 * u_jit - 1.0) + extra)

