"""Two hosts on one machine: network namespaces joined by a veth pair, with faults at the link.

A "base" namespace (the router, controller, tracker, recorder and supervisor of a secure run)
and a "robot" namespace (the world and the drivers, joining with `flexform up --join`), each
with its own loopback and one end of a veth pair; addresses exist only inside them. The link's
faults are nftables rules in the robot namespace, on both directions of its veth end: loss
(``numgen random mod 100 < P drop``) and a partition (every packet dropped). This kernel has no
netem, so there is no delay at the link: the receive-side fault layer (common/faults.py) delays.

Needs root, ``ip`` (iproute2) and, for the faults, ``nft`` (nftables): ``missing()`` says what
is not there. Used by tests/integration/test_two_hosts.py; docs/security.md has the recipe for
real hosts.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess

BASE_ADDR, ROBOT_ADDR = "10.77.0.1", "10.77.0.2"
TABLE = "flexform_link"


def missing(faults: bool = True) -> str | None:
    """Why two namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs ip (iproute2)"
    if faults and shutil.which("nft") is None:
        return "needs nft (nftables; `make test` installs it as root on Debian)"
    return None


def _run(*argv: str) -> None:
    r = subprocess.run(argv, capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(f"{' '.join(argv)}: {r.stderr.strip() or r.returncode}")


class TwoHosts:
    """``with TwoHosts() as h:`` two namespaces and their veth; removed (with every rule) on exit.

    Processes run in one with ``h.base_cmd(argv)`` / ``h.robot_cmd(argv)`` (a prefix for Popen);
    closing the namespaces does not stop them: whoever started them stops them first.
    """

    def __init__(self, tag: str | None = None, rto_min_ms: int | None = None):
        """rto_min_ms: TCP's minimum retransmission timeout on the link's route, both ends
        (Linux's default is 200 ms: on a lossy link a lost segment stalls its stream that long)."""
        tag = tag or secrets.token_hex(3)
        self.rto_min_ms = rto_min_ms
        self.base, self.robot = f"ffb-{tag}", f"ffr-{tag}"
        self.veth_base, self.veth_robot = f"ffb{tag}", f"ffr{tag}"  # at most 15 characters
        self.made: list[str] = []

    def __enter__(self) -> TwoHosts:
        try:
            for ns in (self.base, self.robot):
                _run("ip", "netns", "add", ns)
                self.made.append(ns)
                _run("ip", "-n", ns, "link", "set", "lo", "up")
            _run("ip", "link", "add", self.veth_base, "netns", self.base, "type", "veth",
                 "peer", "name", self.veth_robot, "netns", self.robot)
            for ns, dev, addr in ((self.base, self.veth_base, BASE_ADDR), (self.robot, self.veth_robot, ROBOT_ADDR)):
                _run("ip", "-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
                _run("ip", "-n", ns, "link", "set", dev, "up")
                if self.rto_min_ms is not None:
                    _run("ip", "-n", ns, "route", "replace", "10.77.0.0/30", "dev", dev, "src", addr,
                         "rto_min", f"{self.rto_min_ms}ms")
        except Exception:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its veth end, the pair with it
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.made.clear()

    def base_cmd(self, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.base, *argv]

    def robot_cmd(self, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.robot, *argv]

    # -- faults at the link ------------------------------------------------------------
    def _rules(self, verdict: str) -> None:
        """Replace the link's rules: ``verdict`` on every packet in and out of the robot's veth."""
        ns = ["ip", "netns", "exec", self.robot, "nft"]
        subprocess.run([*ns, "delete", "table", "inet", TABLE], capture_output=True)  # none yet: fine
        if not verdict:
            return
        _run(*ns, "add", "table", "inet", TABLE)
        for chain, hook, dev in (("out", "output", "oifname"), ("in", "input", "iifname")):
            _run(*ns, "add", "chain", "inet", TABLE, chain, f"{{ type filter hook {hook} priority 0; }}")
            _run(*ns, "add", "rule", "inet", TABLE, chain, dev, self.veth_robot, *verdict.split())

    def loss(self, percent: float) -> None:
        """Drop each packet across the link with probability percent/100 (both directions)."""
        if not 0 < percent <= 100:
            raise ValueError(f"loss {percent} % outside (0, 100]")
        self._rules(f"numgen random mod 100 < {int(round(percent))} drop")

    def partition(self) -> None:
        """Drop every packet across the link (both directions) until heal()."""
        self._rules("drop")

    def heal(self) -> None:
        self._rules("")
