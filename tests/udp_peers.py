"""Plain UDP peers for tests that run in other processes or namespaces.

``python tests/udp_peers.py echo HOST:PORT`` echoes every datagram back and, on
SIGTERM, prints ``{"received": [[seq, "peer-host"], ...]}``.

``python tests/udp_peers.py send HOST:PORT N`` sends datagrams numbered 0..N-1
(paced, so no kernel buffer overflows), waits for the echoes to stop and prints
``{"echoed": [seq, ...], "local": "host:port"}``.
"""

from __future__ import annotations

import json
import signal
import socket
import sys
import time


def _address(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


def echo(address: tuple[str, int]) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(address)
    received = []

    def finish(*_):
        print(json.dumps({"received": received}), flush=True)
        sys.exit(0)

    signal.signal(signal.SIGTERM, finish)
    print(json.dumps({"ready": True}), flush=True)
    while True:
        data, peer = sock.recvfrom(65536)
        received.append([int.from_bytes(data[:4], "big"), peer[0]])
        sock.sendto(data, peer)


def send(address: tuple[str, int], count: int, quiet_for: float = 1.0) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.connect(address)
    echoed = []
    sock.settimeout(0.0)
    for i in range(count):
        sock.send(i.to_bytes(4, "big") + bytes(60))
        if i % 50 == 49:
            time.sleep(0.002)
        try:
            while True:
                echoed.append(int.from_bytes(sock.recv(65536)[:4], "big"))
        except (BlockingIOError, ConnectionRefusedError):
            pass
    sock.settimeout(quiet_for)
    try:
        while True:
            echoed.append(int.from_bytes(sock.recv(65536)[:4], "big"))
    except (TimeoutError, ConnectionRefusedError):
        pass
    host, port = sock.getsockname()
    print(json.dumps({"echoed": echoed, "local": f"{host}:{port}"}), flush=True)


if __name__ == "__main__":
    mode, where = sys.argv[1], _address(sys.argv[2])
    if mode == "echo":
        echo(where)
    else:
        send(where, int(sys.argv[3]))
