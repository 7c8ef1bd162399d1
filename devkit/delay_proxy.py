"""A TCP proxy on 127.0.0.1 that delays what the server sends back: the e2e tests' and bench/robot_loop.py's
slow network."""

from __future__ import annotations

import queue
import socket
import threading
import time


class DelayProxy:
    """TCP proxy 127.0.0.1:<port> -> upstream; bytes from upstream to the client are delayed ``delay`` s."""

    def __init__(self, upstream_port: int, delay: float):
        self.upstream_port = upstream_port
        self.delay = delay
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.port = self.sock.getsockname()[1]
        self.closed = False
        self.conns: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while not self.closed:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            try:
                u = socket.create_connection(("127.0.0.1", self.upstream_port))
            except OSError:
                c.close()
                continue
            for s in (c, u):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.conns += [c, u]
            threading.Thread(target=self._pump, args=(c, u, 0.0), daemon=True).start()
            threading.Thread(target=self._pump, args=(u, c, self.delay), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket, delay: float):
        # each received piece is sent ``delay`` after it arrived (pieces keep their order and spacing)
        q: queue.Queue = queue.Queue()

        def sender():
            while True:
                t, data = q.get()
                if data is None:
                    break
                time.sleep(max(0.0, t + delay - time.monotonic()))
                try:
                    dst.sendall(data)
                except OSError:
                    break
            try:
                dst.shutdown(socket.SHUT_WR)
            except OSError:
                pass

        th = threading.Thread(target=sender, daemon=True)
        th.start()
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                data = b""
            q.put((time.monotonic(), data or None))
            if not data:
                break

    def close(self):
        self.closed = True
        self.sock.close()
        for s in self.conns:
            try:
                s.close()
            except OSError:
                pass
