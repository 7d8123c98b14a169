"""common.dataflow.Node over real Zenoh sessions in one process: the tick barrier waits for
every live owner's message of the tick, and only for live ones."""

from __future__ import annotations

import time

from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import Actuation

from .test_bus import WAIT, free_port, wait_until

PLANT = Ports("plant", inputs={"actuation": In("actuation", Actuation, Role.TICK, owner="driver", wake=True)})
DRIVER = Ports("driver", per_robot=True, outputs={"actuation": Out("actuation", Actuation, own=True)})


def act(k: int, i: int) -> Actuation:
    return Actuation(tick=k, t=0.01 * k, robot=i, u=(0.0, 0.0), braking=False)


def test_the_barrier_waits_for_each_live_owner_and_forgets_a_dead_one():
    ns, ep = f"t-df-{time.monotonic_ns() % 10**9}", f"tcp/127.0.0.1:{free_port()}"
    with Bus("plant", ns, listen=[ep]) as rx:
        plant = Node(PLANT, rx, n=2)
        plant.announce()
        d0, d1 = Bus("driver-0", ns, connect=[ep]), Bus("driver-1", ns, connect=[ep])
        try:
            drivers = [Node(DRIVER, b, n=2, robot=i) for i, b in enumerate((d0, d1))]
            for b in (d0, d1):
                b.announce()
            assert plant.wait_alive(["driver-0", "driver-1"], WAIT)
            assert all(d.publisher("actuation").wait_matched(WAIT) for d in drivers)
            assert plant.missing(0, "actuation") == ["driver-0", "driver-1"]
            got = []
            drivers[0].publish("actuation", act(0, 0))
            t0 = time.monotonic()
            miss = plant.wait(0, "actuation", deadline=t0 + 0.3, take=got.extend)
            assert miss == ["driver-1"] and time.monotonic() - t0 >= 0.3  # held to the deadline
            assert [(p, m.robot) for p, m in got] == [("actuation", 0)]
            assert plant.missing(0, "actuation", among={"driver-0"}) == []  # only who was sent to
            drivers[1].publish("actuation", act(0, 1))
            assert plant.wait(0, "actuation", deadline=time.monotonic() + WAIT, take=got.extend) == []
            assert plant.heard(0, "actuation")
            drivers[0].publish("actuation", act(1, 0))
            d1.close()  # driver-1's token goes: tick 1 no longer waits for it
            assert wait_until(lambda: "driver-1" not in plant.alive())
            assert plant.wait(1, "actuation", deadline=time.monotonic() + WAIT, take=got.extend) == []
            assert not plant.heard(1, "actuation")  # robot 1's actuation(1) never came
            assert [m.tick for _, m in got] == [0, 0, 1]
            assert set(plant.hops.summary()) == {"driver->plant"}
        finally:
            d0.close()
            d1.close()
