"""common.sched.CpuLatency: a PM QoS request held while the object lives, or a stated reason."""

import os
import sys

import pytest

from common.sched import CPU_LATENCY_DEVICE, CpuLatency


def read_request(path: str) -> int:
    fd = os.open(path, os.O_RDONLY)
    try:
        return int.from_bytes(os.read(fd, 4), sys.byteorder, signed=True)
    finally:
        os.close(fd)


def test_not_requested_holds_nothing():
    q = CpuLatency(None)
    assert not q.held and q.state == "not requested"
    q.release()  # harmless


def test_writes_the_request_as_a_32_bit_integer(tmp_path):
    dev = tmp_path / "dev"
    dev.touch()
    q = CpuLatency(25, device=str(dev))
    assert q.held and q.state == "25 us"
    assert int.from_bytes(dev.read_bytes(), sys.byteorder, signed=True) == 25
    q.release()
    assert not q.held
    q.release()  # idempotent


def test_a_missing_device_is_a_stated_reason_not_an_error(tmp_path):
    q = CpuLatency(0, device=str(tmp_path / "no-such-device"))
    assert not q.held and q.state.startswith("not held (") and "No such file" in q.state


@pytest.mark.skipif(not os.access(CPU_LATENCY_DEVICE, os.W_OK), reason="needs write access to /dev/cpu_dma_latency")
def test_the_kernel_applies_it_while_held_and_drops_it_on_release():
    before = read_request(CPU_LATENCY_DEVICE)
    q = CpuLatency(0)
    try:
        assert q.held and read_request(CPU_LATENCY_DEVICE) == 0
    finally:
        q.release()
    assert read_request(CPU_LATENCY_DEVICE) == before
