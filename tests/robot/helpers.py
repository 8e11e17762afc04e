"""Test helpers for the Dobot protocol tests: loopback addresses and fake controllers."""

from __future__ import annotations

import itertools
import socket
import threading

_ADDRESSES = (f"127.0.0.{i}" for i in itertools.cycle(range(2, 255)))


def free_host(ports=(29999, 30004)) -> str:
    """The next loopback address whose fixed ports can be bound right now."""
    for _ in range(253):
        host = next(_ADDRESSES)
        try:
            for port in ports:
                with socket.socket() as s:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    s.bind((host, port))
            return host
        except OSError:
            continue
    raise RuntimeError("no free 127.0.0.x address for ports 29999/30004")


class FakeController:
    """A one-port TCP server answering each connection with `behaviour(conn)` in a thread."""

    def __init__(self, host: str, port: int, behaviour):
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(4)
        self.sock.settimeout(0.1)
        self.behaviour = behaviour
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            conn.settimeout(0.1)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn):
        try:
            self.behaviour(conn, self.stop)
        except OSError:
            pass
        finally:
            conn.close()

    def close(self):
        self.stop.set()
        self.thread.join(2.0)
        self.sock.close()


def read_request(conn, stop) -> bytes:
    """Wait for some request bytes (b'' when the peer closed or the server stops)."""
    while not stop.is_set():
        try:
            return conn.recv(4096)
        except socket.timeout:
            continue
    return b""
