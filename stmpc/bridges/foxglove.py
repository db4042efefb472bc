"""`stmpc foxglove`: a running system, live in Foxglove.

Subscribes on Zenoh ``stmpc/**`` (:func:`stmpc.bridges.follow.follow`, which publishes
nothing) and serves, over the Foxglove WebSocket protocol with the Foxglove SDK's own server,
the channels a recording holds besides the raw frames: the Foxglove view of
:mod:`logs.foxglove` (pose, plan, scene, transforms, mode log, in Foxglove's well-known
schemas) and the JSON mirrors (``stmpc/<vid>/<kind>/json``). The raw ``mavlink2`` channels are
not served: Foxglove has no decoder for them.

The server listens on 127.0.0.1 by default (``--host`` to change it). The SDK server keeps no
history: a client sees what is logged after it subscribed, so a vehicle's channels are
advertised as soon as it is seen (``--vehicle-id`` at once, any other vehicle when its
liveliness token appears, before its first frame), and ``--wait-client`` holds the
ready line until a client subscribes to the vehicle's pose (``stmpc demo --foxglove`` starts
the run only then).
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from typing import Any

from stmpc.bus.transport import Keys, TransportOptions
from stmpc.logs.foxglove import LOG_TOPIC, FoxgloveView, ViewMessage, view_channels
from stmpc.bridges.follow import follow
from stmpc.bridges.verify import MAX_PAYLOAD_BYTES, FrameGate

__all__ = ["FoxgloveBridge", "run_foxglove_bridge"]


class FoxgloveBridge:
    """The SDK server and its channels; :meth:`frame` is called from one thread."""

    def __init__(self, scenario: Any | None, *, host: str = "127.0.0.1", port: int = 8765,
                 name: str = "stmpc") -> None:
        import foxglove

        self._fox = foxglove
        self.ctx = foxglove.Context()
        self.subscribed: dict[str, threading.Event] = {}
        self.subscriptions: Counter[str] = Counter()
        bridge = self

        class Listener:
            def on_subscribe(self, client: Any, channel: Any) -> None:
                bridge.subscriptions[channel.topic] += 1
                bridge._event(channel.topic).set()

            def on_unsubscribe(self, client: Any, channel: Any) -> None:
                pass

        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx,
                                            server_listener=Listener())
        self._port = int(self.server.port)  # the property reads 0 once the server stopped
        self.view = FoxgloveView(scenario, mirrors=True, repeat_static=True)
        self.channels: dict[str, Any] = {}
        self.vehicles: set[str] = set()
        self.messages: Counter[str] = Counter()

    def _event(self, topic: str) -> threading.Event:
        return self.subscribed.setdefault(topic, threading.Event())

    @property
    def port(self) -> int:
        return self._port

    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def app_url(self) -> str:
        return str(self.server.app_url())

    def advertise(self, vehicle_id: str) -> None:
        """Create every channel of one vehicle now, so clients can subscribe before data."""
        if vehicle_id in self.vehicles:
            return
        self.vehicles.add(vehicle_id)
        for topic, encoding, schema in view_channels(vehicle_id):
            self._channel(topic, encoding, schema)

    def _channel(self, topic: str, encoding: str, schema: tuple[str, str, bytes]) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            name, schema_encoding, data = schema
            ch = self.channels[topic] = self._fox.Channel(
                topic, message_encoding=encoding, context=self.ctx,
                schema=self._fox.Schema(name=name, encoding=schema_encoding, data=data))
        return ch

    def frame(self, key: str, payload: bytes, log_time_ns: int) -> None:
        vid = key.split("/")[1]
        self.advertise(vid)
        for vm in self.view.feed(key, payload, log_time_ns):
            self._log(vm)

    def notice(self, text: str) -> None:
        """A warning line on the log channel for the operator (the refused counts)."""
        import time

        from foxglove.schemas import Log, LogLevel, Timestamp

        now_ns = time.time_ns()
        log = Log(timestamp=Timestamp(now_ns // 1_000_000_000, now_ns % 1_000_000_000),
                  level=LogLevel.Warning, name="stmpc foxglove", file="", line=0, message=text)
        s = Log.get_schema()
        self._log(ViewMessage(LOG_TOPIC, "protobuf", (s.name, s.encoding, bytes(s.data)),
                              log.encode(), now_ns))

    def _log(self, vm: ViewMessage) -> None:
        self._channel(vm.topic, vm.message_encoding, vm.schema).log(vm.data,
                                                                     log_time=vm.log_time_ns)
        self.messages[vm.topic] += 1

    def stop(self) -> None:
        self.server.stop()


def run_foxglove_bridge(transport: TransportOptions, keys: Keys, *, scenario: Any | None,
                        host: str = "127.0.0.1", port: int = 8765,
                        until_vehicle_leaves: bool = False, wait_client: bool = False,
                        stop: threading.Event | None = None,
                        on_listening: Callable[[FoxgloveBridge], None] | None = None,
                        on_ready: Callable[[], None] | None = None,
                        gate: FrameGate | None = None, report_s: float = 1.0
                        ) -> dict[str, Any]:
    """Serve until stopped (or the vehicle leaves); the summary: messages per topic, and what
    the gate let through (``gate``: :mod:`stmpc.bridges.verify`; None shows every frame).
    Refused frames are told on ``/log`` as a warning, at most once per ``report_s``.

    Rule: a token proves nothing, so with a verifying gate a vehicle is advertised when its
    first attested frame comes (``--vehicle-id`` at once), never on a token alone.

    on_listening : called once the server is bound (its port is known).
    on_ready : called once the bus is followed (with ``until_vehicle_leaves``: the vehicle was
        seen) and, with ``wait_client``, a client has subscribed to the vehicle's pose.
    """
    stop = stop or threading.Event()
    gate = gate or FrameGate(None)
    bridge = FoxgloveBridge(scenario, host=host, port=port)
    try:
        bridge.advertise(keys.vehicle_id)
        if on_listening is not None:
            on_listening(bridge)
        subscribed, seen = threading.Event(), threading.Event()
        pose = bridge._event(f"/{keys.vehicle_id}/pose")

        def announce() -> None:
            subscribed.wait()
            if until_vehicle_leaves:
                while not (seen.wait(0.2) or stop.is_set()):
                    pass
            if wait_client:
                while not (pose.wait(0.2) or stop.is_set()):
                    pass
            if not stop.is_set() and on_ready is not None:
                on_ready()

        threading.Thread(target=announce, daemon=True, name="foxglove-ready").start()
        def on_alive(vid: str, role: str, alive: bool) -> None:
            if alive and role == "vehicle" and gate.judge is None:  # a fleet: before its frame
                bridge.advertise(vid)

        def show(releases: list[Any]) -> bool:
            for r in releases:
                bridge.frame(r.key, r.data, r.log_time_ns)
            return bool(releases)

        def on_frame(key: str, payload: bytes, log_time_ns: int) -> bool:
            return show(gate.offer(key, payload, log_time_ns))

        def tick(final: bool = False) -> None:
            show(gate.expired(final))
            news = gate.news()
            if news is not None:
                bridge.notice(news)

        interrupted = follow(transport, keys, on_frame, on_alive=on_alive, stop=stop,
                             until_vehicle_leaves=until_vehicle_leaves, subscribed=subscribed,
                             vehicle_seen=seen, tick=tick, tick_s=report_s,
                             max_bytes=MAX_PAYLOAD_BYTES,
                             on_oversize=lambda key: gate.refuse("too_long"),
                             pending=gate.pending)
        tick(final=True)
    finally:
        bridge.stop()
    return {"port": bridge.port, "messages": dict(bridge.messages),
            "subscriptions": dict(bridge.subscriptions), "vehicles": sorted(bridge.vehicles),
            "gate": gate.summary(), "interrupted": interrupted}
