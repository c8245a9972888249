"""Typed endpoints over a real Zenoh session pair on loopback."""

from __future__ import annotations

import logging
import threading
import time

import pytest
import zenoh

from shared_schema import messages as m
from shared_schema.errors import DeviceTimeoutError
from shared_schema.node import (
    Declarations,
    DecodeCounter,
    ServiceError,
    TypedPublisher,
    call,
    serve,
    serve_in_thread,
    subscribe,
    wait_for_tokens,
)


@pytest.mark.timeout(60)
def test_publisher_numbers_and_stamps_and_bad_payloads_are_counted(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    got: list[m.Fault] = []
    done = threading.Event()
    counter = DecodeCounter()

    def on_fault(msg: m.Fault) -> None:
        got.append(msg)
        if len(got) == 3:
            done.set()

    sub = subscribe(b, "test/node/fault", m.Fault, on_fault, counter)
    try:
        pub = TypedPublisher(a, "test/node/fault")
        for _ in range(100):  # the subscription needs a moment to propagate
            pub.put(m.Fault(rig_id="r", sender="t", source="s", code="c", text="x"))
            a.put("test/node/fault", b"not msgpack at all")
            if done.wait(0.1):
                break
        assert done.is_set()
        assert [g.seq for g in got[:3]] == sorted(g.seq for g in got[:3])
        assert all(g.stamp_ns > 0 for g in got)
        assert counter.count >= 1 and "MessagePack" in counter.last_error
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("threaded", [False, True])
def test_service_replies_and_errors(pair: tuple[zenoh.Session, zenoh.Session], threaded: bool) -> None:
    a, b = pair

    def handler(req: m.ScanAbort) -> m.Ack:
        if req.reason == "boom":
            raise ServiceError("refused: boom")
        return m.Ack(rig_id="r", sender="svc", ok=True, text=req.reason)

    q = (serve_in_thread if threaded else serve)(a, "test/node/svc", m.ScanAbort, handler)
    try:
        assert wait_for_tokens(b, [], 1.0) == []
        # until the queryable's declaration has reached the other session: a query before that finds nobody
        # and fails at once, so this waits by the clock (a loaded machine took longer than 50 quick tries)
        reply = None
        deadline = time.monotonic() + 30.0
        while reply is None and time.monotonic() < deadline:
            try:
                reply = call(b, "test/node/svc", m.ScanAbort(rig_id="r", sender="c", reason="hi"), m.Ack, 2.0)
            except DeviceTimeoutError:
                time.sleep(0.1)
        assert reply is not None and reply.ok and reply.text == "hi"
        with pytest.raises(ServiceError, match="boom"):
            call(b, "test/node/svc", m.ScanAbort(rig_id="r", sender="c", reason="boom"), m.Ack, 2.0)
        with pytest.raises(ServiceError, match="expected a ScanAbort"):
            call(b, "test/node/svc", m.EStop(rig_id="r", sender="c"), m.Ack, 2.0)
        with pytest.raises(DeviceTimeoutError):
            call(b, "test/node/nobody", m.EStop(rig_id="r", sender="c"), m.Ack, 0.5)
    finally:
        q.undeclare()  # type: ignore[no-untyped-call]


@pytest.mark.timeout(60)
def test_liveliness_wait(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    assert wait_for_tokens(b, ["test/node/alive/x"], 0.5) == ["test/node/alive/x"]
    tok = a.liveliness().declare_token("test/node/alive/x")
    try:
        assert wait_for_tokens(b, ["test/node/alive/x"], 10.0) == []
    finally:
        tok.undeclare()  # type: ignore[no-untyped-call]


@pytest.mark.timeout(60)
def test_declarations_undeclare_everything_last_first(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    got: list[m.Fault] = []
    order: list[str] = []

    class Recorded:
        """A real declaration that notes when it is undeclared."""

        def __init__(self, name: str, inner: zenoh.LivelinessToken) -> None:
            self.name, self.inner = name, inner

        def undeclare(self) -> None:
            order.append(self.name)
            self.inner.undeclare()  # type: ignore[no-untyped-call]

    pub = TypedPublisher(a, "test/node/decl")
    with Declarations(b, owner="test") as decls:
        sub = decls.add(subscribe(b, "test/node/decl", m.Fault, got.append))
        assert isinstance(sub, zenoh.Subscriber)
        decls.extend([Recorded("first", b.liveliness().declare_token("test/node/decl/alive/1")),
                      Recorded("second", b.liveliness().declare_token("test/node/decl/alive/2"))])
        assert len(decls) == 3
        assert wait_for_tokens(a, ["test/node/decl/alive/1", "test/node/decl/alive/2"], 10.0) == []
        for _ in range(100):  # the subscription needs a moment to propagate
            pub.put(m.Fault(rig_id="r", sender="t", source="s", code="c", text="x"))
            if got:
                break
            threading.Event().wait(0.1)
        assert got
    assert order == ["second", "first"] and len(decls) == 0
    # the tokens are gone for the other peer, and the subscriber no longer receives
    def gone(key: str) -> bool:
        return not any(r.ok is not None for r in a.liveliness().get(key, timeout=1.0))

    for _ in range(50):  # the undeclaration needs a moment to propagate
        if gone("test/node/decl/alive/1") and gone("test/node/decl/alive/2"):
            break
        threading.Event().wait(0.1)
    assert gone("test/node/decl/alive/1") and gone("test/node/decl/alive/2")
    # judged by the message itself: an "x" put before the subscription was seen may still arrive late
    # (ci34, a loaded machine: the second "x" came after the count was taken)
    pub.put(m.Fault(rig_id="r", sender="t", source="s", code="c", text="after"))
    threading.Event().wait(0.5)
    assert not [f for f in got if f.text == "after"]
    decls.close()  # twice is fine
    pub.undeclare()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("session_closed", [False, True])
def test_a_failed_undeclare_is_logged_at_debug_only_after_the_session_closed(
        caplog: pytest.LogCaptureFixture, session_closed: bool) -> None:
    from shared_schema.transport import close_session, make_config, open_session

    session = open_session(make_config())
    decls = Declarations(session, owner="late")
    token = decls.add(session.liveliness().declare_token("test/node/late"))
    token.undeclare()  # type: ignore[no-untyped-call]  # so Zenoh refuses the second undeclare
    decls.add(TypedPublisher(session, "test/node/late/pub"))
    if session_closed:
        close_session(session)
    try:
        with caplog.at_level(logging.DEBUG, logger="shared_schema.node"):
            decls.close()   # never raises
    finally:
        close_session(session)
    failures = [r for r in caplog.records if "late: undeclare LivelinessToken" in r.getMessage()]
    assert [r.levelno for r in failures] == [logging.DEBUG if session_closed else logging.WARNING]
    assert len(decls) == 0
