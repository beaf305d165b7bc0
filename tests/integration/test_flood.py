"""A flood of distinct obstacle ids stays within the configured cap (memory measured)."""

from __future__ import annotations

import os
import time

from tests.conftest import wait_for
from tubecast.client import Client
from tubecast.schemas import Observation, codec

FLOOD = int(os.environ.get("TUBECAST_FLOOD", "1000000"))
CAP = 2000


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_million_ids_stay_under_the_cap(spawn, open_session) -> None:
    svc = spawn("--max-obstacles", str(CAP), "--log-level", "ERROR")
    s = open_session(connect=[svc.endpoint])
    with Client(connect=[svc.endpoint], timeout=5.0) as c:
        wait_for(lambda: bool(c.replicas), what="the service")
        base = rss_mb(svc.process.pid)
        payload = codec.encode(Observation(t=0.0, position=(1.0, 2.0), velocity=(0.0, 0.0)))
        start = time.monotonic()
        peak = base
        for i in range(FLOOD):
            s.put(f"tubecast/@v1/obstacles/flood-{i}/observation", payload)
            if i % 100_000 == 0:
                peak = max(peak, rss_mb(svc.process.pid))
        sent = time.monotonic() - start

        # zenoh sheds what the subscriber cannot keep up with (puts are best effort);
        # wait until the service has processed everything that reached it
        seen = [-1, time.monotonic()]

        def drained() -> bool:
            st = c.status()[0]
            n = st.counters.get("observations.accepted", 0) + st.counters.get(
                "observations.rejected", 0
            )
            if n != seen[0]:
                seen[:] = [n, time.monotonic()]
            return time.monotonic() - seen[1] > 1.5

        wait_for(drained, timeout=300, what="the flood to be processed")
        st = c.status()[0]
        peak = max(peak, rss_mb(svc.process.pid))
    accepted = st.counters.get("observations.accepted", 0)
    print(
        f"\n[flood] {FLOOD} ids put in {sent:.1f} s; accepted {accepted}; tracked "
        f"{st.obstacles} (cap {CAP}); refused {st.counters['obstacles.refused']}; "
        f"RSS {base:.0f} → peak {peak:.0f} MB"
    )
    # the first CAP ids are tracked, every later one refused (the cap evicts nothing)
    assert st.obstacles == CAP == accepted
    assert st.counters["evictions"] == 0
    assert st.counters["obstacles.refused"] == st.counters["observations.rejected"] > 0
    assert peak - base < 150, "memory must not grow with the number of ids seen"
