"""What happens to a decoded message on its way to a node loop (used by common.bus).

``TickGuard``: plausible ticks. A tick older than the newest valid one on its key
is a replay or a duplicate; one more than MAX_TICKS_AHEAD past the newest tick
seen on any key (or the lockstep clock) is a bug or an attack. After REANCHOR_S
without any valid message the "newest tick" is forgotten, so a node that heard
nothing for a while (its peers restarted) accepts the world's tick again.

``NodeFaults``: the node's fault layer (common.faults) as the bus runs it: built
from FLEXFORM_FAULTS (a faults TOML) and FLEXFORM_SEED, changed live by
admin/faults messages (``apply``), and reported in <run>/faults/<service>.json
(FLEXFORM_RUN_DIR) whenever it changes, which is what `flexform faults show` reads.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import msgspec

from common.env import ENV_FAULTS, ENV_RUN_DIR, ENV_SEED
from common.faults import FaultLayer, check_key, load_faults, make_policy
from common.messages import FaultPolicyMsg, MessageError
from common.toml_fields import ConfigError
from common.topics import relative

log = logging.getLogger("flexform.bus")

MAX_TICKS_AHEAD = 1000
REANCHOR_S = 2.0


class TickGuard:
    def __init__(self):
        self.last_tick: dict[str, int] = {}  # newest valid tick per key, delivered or not
        self.newest: int | None = None  # newest valid tick on any clocked key
        self.newest_at = 0.0

    def check(self, key: str, tick: int, clock: float | None) -> None:
        """MessageError unless tick is plausible on key; clock: the lockstep tick, if set."""
        last = self.last_tick.get(key)
        if last is not None and tick < last:
            raise MessageError(f"old tick {tick} < newest {last} on this key")
        ref = clock
        if self.newest is not None and time.monotonic() - self.newest_at < REANCHOR_S:
            ref = self.newest if ref is None else max(ref, self.newest)
        if ref is not None and tick > ref + MAX_TICKS_AHEAD:
            raise MessageError(f"tick {tick} implausibly far ahead of {int(ref)}")

    def arrived(self, key: str, tick: int, clocked: bool) -> None:
        if tick > self.last_tick.get(key, -1):
            self.last_tick[key] = tick
        if clocked and (self.newest is None or tick >= self.newest):
            self.newest, self.newest_at = tick, time.monotonic()


class NodeFaults(FaultLayer):
    def __init__(self, service: str, mode: str | None, names: tuple[str, ...] | None = None):
        """names: what the process is on the bus (a driver host: each robot's driver-<i>); its
        policy file is written under each, so `flexform faults` finds a confirmation for every
        token it sees."""
        path = os.environ.get(ENV_FAULTS)
        seed = os.environ.get(ENV_SEED, "0")
        if not seed.lstrip("-").isdigit():
            raise ValueError(f"{ENV_SEED} must be an integer, got {seed!r}")
        super().__init__(load_faults(path) if path else (), int(seed))
        self.service, self.mode = service, mode
        self.names = names or (service,)

    @property
    def snapshot_counts(self) -> dict[str, dict[str, int]]:
        return {k: dict(v) for k, v in self.counts.items()}

    def apply(self, msg: FaultPolicyMsg) -> None:
        """One admin/faults message; ConfigError if its key or parameters are bad."""
        source = f"{relative('faults')} seq {msg.seq}"
        if msg.op == "set":
            pol = make_policy(msg.key_expr, msg.params, source)
            if self.set(pol):  # False: a repeat (the CLI resends until every node confirms)
                log.info("service=%s event=faults_set policy=%r", self.service, pol.describe())
        else:
            expr = check_key(msg.key_expr, source, "key_expr")
            if msg.params:
                raise ConfigError(source, "params", "clear takes no parameters")
            if n := self.clear(expr):
                log.info("service=%s event=faults_clear key=%s removed=%d", self.service, expr, n)
        self.write_policy()  # also when nothing changed: the file's updated_ns is the CLI's receipt

    def write_policy(self) -> None:
        """<run>/faults/<service>.json: this node's policy table now."""
        run = os.environ.get(ENV_RUN_DIR)
        if not run:
            return
        data = {"service": self.service, "mode": self.mode, "seed": self.seed,
                "policies": self.snapshot(), "updated_ns": time.time_ns()}
        try:
            for name in self.names:
                path = Path(run) / "faults" / f"{name}.json"
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp")
                tmp.write_text(msgspec.json.encode(data).decode())
                tmp.replace(path)
        except OSError as e:  # reporting only: never stop a node over it
            log.warning("service=%s event=faults_file_failed error=%s", self.service, e)
