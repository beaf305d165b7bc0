"""Holding the CPUs' wake-up latency low while a replica serves (``serve --cpu-latency``)."""

from __future__ import annotations

import os
import stat
import struct
from typing import BinaryIO

CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
"""Linux PM QoS: a limit written here holds, system-wide, while the file stays open."""


def hold_cpu_latency(us: int, device: str = CPU_LATENCY_DEVICE) -> BinaryIO:
    """Keep the CPUs' wake-up latency ≤ ``us`` µs until the returned file is closed.

    0 keeps idle cores polling instead of halting (what tuned's latency-performance
    profile and cyclictest do): wake-ups are most of a round trip on a virtual
    machine (docs/performance.md), at the price of the idle
    cores' power. The kernel drops the request when the file closes, also when
    the process dies. Only an existing character device is opened (never created).
    """
    check_latency(us)
    fd = os.open(device, os.O_WRONLY)
    try:
        if not stat.S_ISCHR(os.fstat(fd).st_mode):
            raise OSError(f"{device} is not a character device")
        os.write(fd, struct.pack("=i", us))
    except OSError:
        os.close(fd)
        raise
    return os.fdopen(fd, "wb", buffering=0)


def check_latency(us: int) -> None:
    """What the kernel takes: a signed 32-bit count of µs, not negative."""
    if not 0 <= us <= 2**31 - 1:
        raise ValueError(f"expected a latency from 0 to {2**31 - 1} µs, got {us}")
