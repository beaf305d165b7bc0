"""One Client shared by threads: publishers undeclared while another thread puts on them.

pyo3 refuses to undeclare a publisher another thread is putting on ("Already borrowed").
``close()`` raised it and left the session open (a second close did nothing), and a
thread whose new obstacle evicted a publisher in use got a RuntimeError.
"""

from __future__ import annotations

import threading
import time

from tests.conftest import wait_for
from tubecast.client import Client
from tubecast.client import client as client_module
from tubecast.schemas import Observation, TransportError


def window(name: str, n: int, t0: float = 0.0) -> list[Observation]:
    return [
        Observation(obstacle=name, t=t0 + 1e-3 * i, position=(0.0, 0.0), velocity=(0.0, 0.0))
        for i in range(n)
    ]


def test_close_while_another_thread_publishes_closes_the_session(service) -> None:
    for _ in range(3):  # the race is won most of the time; three rounds make it sure
        c = Client(connect=[service.endpoint], timeout=3.0)
        wait_for(lambda: bool(c.replicas), what="the replica")  # noqa: B023
        c.observe(window("car", 1))
        ended: list[BaseException | None] = []

        def publish() -> None:
            t0 = 1.0
            try:
                while True:
                    c.observe(window("car", 500, t0))  # noqa: B023
                    t0 += 1.0
            except TransportError as e:
                ended.append(e)  # noqa: B023
            except BaseException as e:  # anything else is the defect
                ended.append(e)  # noqa: B023

        th = threading.Thread(target=publish)
        th.start()
        time.sleep(0.2)
        c.close()
        th.join(10)
        assert c.session.is_closed()
        assert len(ended) == 1 and isinstance(ended[0], TransportError), ended


def test_a_publisher_evicted_while_in_use_fails_no_thread(service, monkeypatch) -> None:
    monkeypatch.setattr(client_module, "MAX_PUBLISHERS", 4)
    with Client(connect=[service.endpoint], timeout=3.0) as c:
        wait_for(lambda: bool(c.replicas), what="the replica")
        stop = time.monotonic() + 2.0
        failures: list[BaseException] = []
        sent = [0]

        def long_batches() -> None:
            t0 = 0.0
            try:
                while time.monotonic() < stop:
                    sent[0] += c.observe(window("car", 300, t0))
                    t0 += 1.0
            except BaseException as e:
                failures.append(e)

        def new_obstacles() -> None:
            i = 0
            try:
                while time.monotonic() < stop:  # each a new publisher: "car" is evicted
                    c.observe(window(f"o{i}", 1))
                    i += 1
            except BaseException as e:
                failures.append(e)

        threads = [threading.Thread(target=f) for f in (long_batches, new_obstacles)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(15)
        assert failures == [] and sent[0] > 0
