"""A TCP relay on loopback that can cut a node off its router and heal again (partition
tests and ``stmpc bench fleet --partition A:B``).

``CutRelay(target_port, delay_s=D)`` listens on a free loopback port and relays every
connection to ``127.0.0.1:target_port``, each chunk ``D`` seconds later in each direction (a
slow link: the order kept, the bytes unchanged). ``cut()`` closes every relayed connection and, until ``heal()``,
closes each new one as soon as it is accepted: the node behind it sees its router go away
(as a cable pulled or a site cut off would look after Zenoh noticed), and the router sees the
node go. Threads, no asyncio; nothing leaves loopback.
"""

from __future__ import annotations

import collections
import socket
import threading
import time

__all__ = ["CutRelay"]


class CutRelay:
    def __init__(self, target_port: int, delay_s: float = 0.0) -> None:
        self.target = ("127.0.0.1", target_port)
        self.delay_s = delay_s
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", 0))
        self._srv.listen(16)
        self.port = self._srv.getsockname()[1]
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._cut = False
        self._closed = False
        self.cuts = 0
        threading.Thread(target=self._accept, name="relay", daemon=True).start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                a, _ = self._srv.accept()
            except OSError:
                return
            with self._lock:
                if self._cut or self._closed:
                    a.close()
                    continue
            try:
                b = socket.create_connection(self.target, timeout=5)
            except OSError:
                a.close()
                continue
            with self._lock:
                self._socks += [a, b]
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        if self.delay_s > 0:
            self._pump_delayed(src, dst)
        else:
            try:
                while True:
                    data = src.recv(65536)
                    if not data:
                        break
                    dst.sendall(data)
            except OSError:
                pass
        self._close_pair(src, dst)

    def _pump_delayed(self, src: socket.socket, dst: socket.socket) -> None:
        """Read as it comes; a second thread writes each chunk delay_s after it came."""
        q: collections.deque[tuple[float, bytes]] = collections.deque()
        cv = threading.Condition()
        done = [False]

        def writer() -> None:
            while True:
                with cv:
                    while not q and not done[0]:
                        cv.wait()
                    if not q:
                        return
                    due, data = q[0]
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)  # the link's delay
                with cv:
                    q.popleft()
                try:
                    dst.sendall(data)
                except OSError:
                    return

        t = threading.Thread(target=writer, daemon=True)
        t.start()
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                with cv:
                    q.append((time.monotonic() + self.delay_s, data))
                    cv.notify()
        except OSError:
            pass
        with cv:
            done[0] = True
            cv.notify()
        t.join(timeout=self.delay_s + 5)

    @staticmethod
    def _close_pair(src: socket.socket, dst: socket.socket) -> None:
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        with self._lock:
            self._cut = True
            self.cuts += 1
            socks, self._socks = self._socks, []
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
                s.close()
            except OSError:
                pass

    def heal(self) -> None:
        with self._lock:
            self._cut = False

    def close(self) -> None:
        self._closed = True
        self.cut()
        self._srv.close()
