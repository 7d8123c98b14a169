"""Who is controlled: per robot, whether the controller's commands are being applied (pure).

A robot whose commands are not applied brakes on its own (its driver's watchdog, or the
world's onboard one when the driver is gone), so the controller must plan around it,
not for it (issue 18). Each computed tick K the controller node hands `ControlStatus`,
per robot:

- `alive`: the driver's liveliness token is present;
- `heard`: the tick of the newest state that crossed Zenoh (delivered, or withheld by
  the fault layer: a withheld state still proves the driver is running);
- `state_tick`, `cmd_tick`: the tick of the newest state the node holds and that
  state's acknowledgement (State.cmd_tick: the command the driver's last actuation
  applied, -1 when it braked on its watchdog or has not actuated yet);

and, once it has published the tick's commands (to every robot), `sent(K)`.

Rules, with T = cmd_timeout (the drivers' watchdog, in control periods):

- `no_driver`: the liveliness token is absent (killed, crashed, restarting).
- `stale_state`: K - heard >= S (S = stale_after, T by default: the node keeps T, see
  services/controller/node.py for why not the onboard watchdog's 3 periods). Nothing has crossed from the driver for S periods: a
  process that is frozen (SIGSTOP) or wedged keeps its token but stops reporting. Ages
  are in ticks against K in both modes; in realtime a tick is a wall period, so this is
  the wall age of the newest state. States dropped or delayed by the fault layer do not
  count: they crossed, the driver is alive, and the command path decides.
- `no_ack`: more than T of the commands sent for ticks before `state_tick` are newer
  than its `cmd_tick` (-1 is older than every command): the driver has not been
  applying what it was sent, a dropped or delayed command path (its watchdog brakes).
  Counted in commands, not tick values, so a controller that skips ticks in realtime, or
  one that has just (re)started, is judged only on what it really sent.

A robot is uncontrolled from the first tick on which one of these holds until the first
tick on which none does *and* its newest state acknowledges a command sent at or after
the stretch began (cmd_tick >= since): its driver is back and applying commands again.
The stretch keeps the reason that opened it (the first that held, in the order above);
a restarted driver, for example, stays `no_driver` until it acknowledges.

Why a normal run never flags anyone:

- lockstep: K is computed once state(K) of every live driver has crossed (heard = K),
  and state(K) acknowledges cmd(K - 1) (its actuation(K - 1)): no command is newer.
  At start-up cmd_tick = -1 with no command sent before it (tick 0), then cmd(0) ...
- realtime: states cross every period (K - heard <= 1); state(k) acknowledges the
  command that reached the driver before odom(k), a period or two behind at most; at
  start-up only the first command or two can precede the first acknowledgement.

False alarms are safe by construction: an uncontrolled robot is commanded to brake, as
the controller predicts it does. Missing a real loss of control is what must not happen.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

REASONS = ("no_driver", "stale_state", "no_ack")  # checked in this order


@dataclass(frozen=True)
class Verdict:
    """One robot's status: controlled, or uncontrolled since tick `since` for `why`."""

    controlled: bool
    why: str | None = None
    since: int | None = None


CONTROLLED = Verdict(True)


class ControlStatus:
    """Per robot of `n`: controlled or not, from presence, state age and acknowledgements."""

    def __init__(self, n: int, cmd_timeout: int, history: int = 1024, stale_after: int | None = None):
        """stale_after: periods without a state before `stale_state` (default cmd_timeout)."""
        if cmd_timeout < 1:
            raise ValueError(f"cmd_timeout must be >= 1 control period, got {cmd_timeout!r}")
        self.n, self.T = int(n), int(cmd_timeout)
        self.S = self.T if stale_after is None else int(stale_after)
        if self.S < 1:
            raise ValueError(f"stale_after must be >= 1 control period, got {stale_after!r}")
        self._sent: deque[int] = deque(maxlen=max(history, 2 * self.T + 2))  # ascending ticks
        self._verdicts = [CONTROLLED] * self.n
        self.mask = np.zeros(self.n, bool)  # True: uncontrolled (what Controller.step takes)
        self.changes: list[tuple[int, Verdict]] = []  # (robot, new verdict) of the last update

    def sent(self, tick: int) -> None:
        """The controller published commands for `tick` (to every robot)."""
        if not self._sent or tick > self._sent[-1]:
            self._sent.append(int(tick))

    def unacked(self, state_tick: int, cmd_tick: int) -> int:
        """How many commands sent for ticks before state_tick are newer than cmd_tick (capped
        at T + 1: past T the answer is the same)."""
        count = 0
        for c in reversed(self._sent):  # newest first; normally 0-2 steps
            if c >= state_tick:
                continue
            if c <= cmd_tick or count > self.T:
                break
            count += 1
        return count

    def reason(self, K: int, alive: bool, heard: int, state_tick: int, cmd_tick: int) -> str | None:
        """The first rule that holds for one robot at tick K, or None."""
        if not alive:
            return "no_driver"
        if K - heard >= self.S:
            return "stale_state"
        if self.unacked(state_tick, cmd_tick) > self.T:
            return "no_ack"
        return None

    def update(self, K: int, alive: Sequence[bool], state_tick: Sequence[int], cmd_tick: Sequence[int],
               heard: Sequence[int] | None = None) -> np.ndarray:
        """Tick K's verdicts; returns a copy of the (N,) bool mask of uncontrolled robots.

        heard defaults to state_tick (every state that crossed was delivered)."""
        heard = state_tick if heard is None else heard
        self.changes = []
        newest = self._sent[-1] if self._sent else -1
        S = self.S
        for i in range(self.n):
            s_i, c_i = state_tick[i], cmd_tick[i]
            if alive[i] and K - max(heard[i], s_i) < S and newest <= c_i:
                why = None  # the usual case, decided without the scan: nothing sent after the ack
            else:
                why = self.reason(K, bool(alive[i]), max(int(heard[i]), int(s_i)), int(s_i), int(c_i))
            old = self._verdicts[i]
            if old.controlled:
                new = old if why is None else Verdict(False, why, int(K))
            else:
                new = CONTROLLED if (why is None and c_i >= old.since) else old
            if new is not old:
                self._verdicts[i] = new
                self.mask[i] = not new.controlled
                self.changes.append((i, new))
        return self.mask.copy()

    def log_changes(self, log, K: int, state_tick: Sequence[int], cmd_tick: Sequence[int]) -> None:
        """The last update's changes, one log line each (event=controlled / event=uncontrolled)."""
        for i, v in self.changes:
            if v.controlled:
                log.info("event=controlled tick=%d robot=%d", K, i)
            else:
                log.warning("event=uncontrolled tick=%d robot=%d why=%s state_tick=%d cmd_tick=%d", K, i, v.why,
                            state_tick[i], cmd_tick[i])

    def verdict(self, i: int) -> Verdict:
        return self._verdicts[i]

    @property
    def uncontrolled(self) -> list[tuple[int, str]]:
        """[(robot, why)] of the robots uncontrolled now, for ControllerStatus.uncontrolled."""
        return [(i, v.why) for i, v in enumerate(self._verdicts) if not v.controlled]
