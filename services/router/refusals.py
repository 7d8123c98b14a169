"""What the router refused, as rate-limited log lines (pure: lines in, lines out).

Zenoh says why it refused something only in its own log: a denied message at TRACE
(``<zid> on ...+Username(driver-1)+... is unauthorized to Put (ingress) on <key>``, one line
per message, next to a line per *authorised* message), a link whose login matched no ACL
subject at INFO, a wrong password at DEBUG. The router runs Zenoh's log at those levels into a
pipe and passes each line through ``Refusals.take``: authorised lines are dropped, the first
refusal of each (identity, action, key) is logged at once and the rest counted, one line per
(identity, action, key) and period with the count (``flush``); anything else of warning level
or above passes once per distinct message text and period. A rogue sending 1000 messages costs
a few lines, not 1000.
"""

from __future__ import annotations

import re

ANSI = re.compile(r"\x1b\[[0-9;]*m")
# a decision: "<zid> on <subject> is (un)authorized to <action> (<flow>) on <key>", or the same read
# from the cache, "Using cached result: <zid> is ..."; the subject names the login
DECISION = re.compile(r"(?P<zid>[0-9a-f]{16,32})(?: on (?P<subject>\S+))? is (?P<verdict>un)?authorized to "
                      r"(?P<action>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)")
WHO = re.compile(r"(?:Username|CertCommonName)\(([^)]*)\)")
# Zenoh works out every action's permission for a key at once the first time it needs one, and
# logs each as a decision: those lines, after "caching permissions for `<key>`", are not refusals
CACHING = re.compile(r"ACL \((?P<flow>ingress|egress)\): caching permissions for `(?P<key>[^`]*)`")
THREAD = re.compile(r"ThreadId\((\d+)\)")
NO_SUBJECT = re.compile(r"(?P<zid>[0-9a-f]{16,32}) did not match any configured ACL subject")
BAD_LOGIN = re.compile(r"UsrPwd extension - Recv (?:OpenSyn|InitSyn)\. (?P<why>[^.]*)\.")
BAD_TLS = re.compile(r"zenoh_link_tls::unicast: (?P<why>[^.]+)")  # no, or a foreign, certificate
LOGIN_WHY = {"invalid password": "wrong_password", "expected extension": "no_credentials"}
LEVEL = re.compile(r"\b(TRACE|DEBUG|INFO|WARN|ERROR)\b")
MESSAGE = re.compile(r"\b([a-z_]+(?:::[a-z_0-9]+)+: .*)$")  # from the target on (not the thread's name)


class Refusals:
    def __init__(self, period_s: float = 1.0):
        self.period = period_s
        self.counts: dict[tuple[str, ...], int] = {}  # refusals not yet logged, per what
        self.seen: set[tuple[str, ...]] = set()  # logged once already
        self.passed: dict[str, float] = {}  # other warning text -> when last passed
        self.last_flush = None
        self.total = 0  # every refusal seen (the stats)
        self.who: dict[str, str] = {}  # zid -> login (from the decisions that name it)
        self.caching: dict[str, tuple[str, str]] = {}  # thread -> (flow, key) being cached

    def take(self, line: str, now: float) -> list[str]:
        """The log lines that this Zenoh log line gives now (often none)."""
        if not self.caching and " is authorized to " in line:
            # the common line, one or two per message routed (42 a lockstep tick of paper-s1): an
            # authorised decision outside a cache's working-out changes nothing here (a login is
            # learnt from the decisions that refuse it); the regexes below cost ~2.3 us a line
            return []
        line = ANSI.sub("", line).rstrip("\n")
        t = THREAD.search(line)
        thread = t.group(1) if t else ""
        if "authorized to " in line:
            m = DECISION.search(line)
            if m is None:
                return self._pass(line, now) if " is unauthorized to " in line else []  # a new format
            if m.group("subject") and (w := WHO.search(m.group("subject"))):
                self.who[m.group("zid")] = w.group(1)
            if m.group("subject") and self.caching.get(thread) == (m.group("flow"), m.group("key")):
                return []  # working out the cache, not a message
            self.caching.pop(thread, None)
            if not m.group("verdict"):
                return []
            who = self.who.get(m.group("zid"), f"zid:{m.group('zid')}")
            return self._count(("denied", who, m.group("action"), m.group("flow"), m.group("key")), now)
        m = CACHING.search(line)
        if m:
            self.caching[thread] = (m.group("flow"), m.group("key"))
            return []
        self.caching.pop(thread, None)
        m = NO_SUBJECT.search(line)
        if m:
            return self._count(("no_acl_subject", f"zid:{m.group('zid')}"), now)
        m = BAD_LOGIN.search(line)
        if m:
            why = m.group("why").strip().lower()
            return self._count(("login_refused", LOGIN_WHY.get(why, why.replace(" ", "_"))), now)
        m = BAD_TLS.search(line)
        if m:
            return self._count(("tls_refused", m.group("why").strip().lower().replace(" ", "_")), now)
        lv = LEVEL.search(line)
        if lv and lv.group(1) in ("WARN", "ERROR"):
            return self._pass(line, now)
        return []

    def _count(self, what: tuple[str, ...], now: float) -> list[str]:
        self.total += 1
        if what not in self.seen:
            self.seen.add(what)
            return [_line(what, 1)]
        self.counts[what] = self.counts.get(what, 0) + 1
        return self.flush(now)

    def _pass(self, line: str, now: float) -> list[str]:
        m = MESSAGE.search(line)
        text = m.group(1) if m else LEVEL.split(line, maxsplit=1)[-1].strip()
        last = self.passed.get(text)
        if last is not None and now - last < self.period:
            return []
        self.passed[text] = now
        return [f"event=zenoh {text}"]

    def flush(self, now: float, force: bool = False) -> list[str]:
        """One line per (identity, action, key) refused again since the last flush, at most once a period."""
        if self.last_flush is None:
            self.last_flush = now
        if not force and now - self.last_flush < self.period:
            return []
        self.last_flush = now
        out = [_line(what, n, again=True) for what, n in sorted(self.counts.items())]
        self.counts.clear()
        return out


def _line(what: tuple[str, ...], n: int, again: bool = False) -> str:
    kind, who, *rest = what
    detail = ""
    if kind == "denied":
        action, flow, key = rest
        detail = f" action={action.replace(' ', '_')!s} flow={flow} key={key}"
    return f"event=refused why={kind} who={who}{detail} n={n}{' more' if again else ''}"
