"""One Client shared by threads: publishers undeclared while another thread puts on them.

pyo3 refuses to undeclare a publisher another thread is putting on ("Already borrowed"),
and a put on one being undeclared ("Already mutably borrowed"). ``close()`` raised it
and left the session open (a second close did nothing), and a thread whose new obstacle
evicted a publisher in use got a RuntimeError, as did (session 13) a thread putting on
the publisher another one was undeclaring.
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


class _BeingUndeclared:
    """A publisher another thread evicted and is undeclaring right now: pyo3 refuses the
    put ("Already mutably borrowed"), the race the test above runs into now and then."""

    def __init__(self, client: Client, key: str, message: str) -> None:
        self.client, self.key, self.message = client, key, message

    def put(self, *args: object, **kwargs: object) -> None:
        self.client._publishers.pop(self.key, None)  # the evicting thread popped it first
        raise RuntimeError(self.message)


def test_a_put_refused_mid_undeclare_is_sent_on_a_fresh_publisher(service) -> None:
    with Client(connect=[service.endpoint], timeout=3.0) as c:
        wait_for(lambda: bool(c.replicas), what="the replica")
        c.observe(window("car", 1))
        key = c.keys.observation("car")
        c._publishers[key] = _BeingUndeclared(c, key, "Already mutably borrowed")
        assert c.observe(window("car", 1, t0=5.0)) == 1
        wait_for(lambda: c.tube("car").as_of == 5.0, what="the resent observation")
        # any other RuntimeError is not that race: it surfaces
        c._publishers[key] = _BeingUndeclared(c, key, "something else")
        try:
            c.observe(window("car", 1, t0=6.0))
        except RuntimeError as e:
            assert str(e) == "something else"
        else:
            raise AssertionError("expected the RuntimeError to surface")


def test_close_ends_a_retrying_call_on_a_session_the_client_was_given(session_pair) -> None:
    """With ``session=``, ``close`` leaves the session open, and a call in flight checked
    for ``close`` only before its first try: it went on retrying for its whole budget and
    raised ``Timeout`` instead of ``TransportError``."""
    import zenoh

    from tubecast.client import trajectories as tr
    from tubecast.schemas import CheckRequest, Keys

    a, b = session_pair
    token = a.liveliness().declare_token(Keys().replica("mute"))

    def mute(query: zenoh.Query) -> None:
        query.drop()  # an empty answer: the client retries

    queryable = a.declare_queryable(Keys().replica_check("mute"), mute)
    request = CheckRequest(trajectories=[tr.straight(0, 1, (0, 0), (1, 0))], safety_distance=1)
    out: dict[str, object] = {}
    client = Client(session=b, timeout=1.0, retries=40)

    def call() -> None:
        t = time.monotonic()
        try:
            client.check(request)
        except Exception as e:  # the type is the point
            out["error"] = e
        out["took"] = time.monotonic() - t

    try:
        wait_for(lambda: client.replicas == ["mute"], what="the fake replica")
        caller = threading.Thread(target=call)
        caller.start()
        time.sleep(0.3)
        client.close()
        caller.join(30)
        assert isinstance(out.get("error"), TransportError), out
        assert out["took"] < 5.0, out  # not the 41-try budget
    finally:
        queryable.undeclare()
        token.undeclare()
