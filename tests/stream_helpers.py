"""Shared by the streaming tests: small coded models, and an explicit-clock network.

The protocol tests stream :func:`synthetic_container`, a bumpy ellipsoid coded
in memory in about a second; only the end-to-end tests encode Spot through the
command line (:func:`encode_spot`).
"""

from __future__ import annotations

import copy
import heapq
import itertools
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from conftest import SPOT

from sgi.transport.session.client import ClientSession, ClientState
from sgi.transport.session.server import ServerEndpoint

#: A 3-layer SGI of spot: 64/64/128 pixels, 32-pixel tiles, about 4 kB of layers.
SPOT_ENCODE = ["--res", "64", "64", "128", "--bpp", "2", "--split", "0.4", "0.3", "0.3"]
SPOT_ENCODE += ["--tile-size", "32", "--quiet"]
#: The file the streaming manifest reads: layer budget, raw side sections (issue 14).
SPOT_ENCODE += ["--connectivity", "raw", "--budget-scope", "layers"]


def encode_spot(out: Path) -> Path:
    """The small spot SGI, by the command line (the eigenpairs from the shared cache)."""
    path = out / "spot.sgi"
    proc = subprocess.run(
        [sys.executable, "-m", "sgi.tools.cli", "encode", str(SPOT), "-o", str(path), *SPOT_ENCODE],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    return path


def grid_only_copy(container):
    """``container`` without its side information: the grid-only file of the same layers.

    What ``to_container(..., grid_only=True)`` writes for the encoding (a file
    already grid-only is returned as it is).
    """
    from sgi.codec import model as codec
    from sgi.codec.container import GRID_ONLY_VERSION, Container
    from sgi.transport.streaming import side_section_names

    if codec.is_grid_only(container):
        return container
    side = set(side_section_names(container))
    layers = {k: v for k, v in container.sections.items() if k not in side}
    return Container({**container.header, "grid_only": True}, layers, GRID_ONLY_VERSION)


#: :func:`synthetic_container`'s one encoding per test process, and its containers.
_SYNTHETIC: dict = {}


def synthetic_container(cache_dir: Path, grid_only: bool = False):
    """A 3-layer SGI coded in memory, as :data:`SPOT_ENCODE` codes Spot.

    The shape is an ellipsoid with bumps of a few spherical-harmonic degrees
    (a 2,562-vertex icosphere), so each layer has content: 64/64/128 pixels,
    tolerances 0.04 and 0.01, 32-pixel tiles, 2 bits per top-layer pixel,
    split 0.4/0.3/0.3.  Returns the :class:`~sgi.codec.container.Container`,
    with the original connectivity's side information unless ``grid_only``.

    The encode is deterministic, so it runs once per test process (about 10 s
    of CPU; the first caller's ``cache_dir`` holds its eigenpairs) and each
    call gets its own deep copy of the container: no caller sees another's
    changes to it.
    """
    from sgi.codec import model as codec

    if "encoded" not in _SYNTHETIC:
        _SYNTHETIC["encoded"] = _encode_synthetic(cache_dir)
    if grid_only not in _SYNTHETIC:
        _SYNTHETIC[grid_only] = codec.to_container(_SYNTHETIC["encoded"], grid_only=grid_only)
    return copy.deepcopy(_SYNTHETIC[grid_only])


def _encode_synthetic(cache_dir: Path):
    """The :class:`~sgi.codec.model.EncodedModel` of :func:`synthetic_container`."""
    import numpy as np
    import trimesh

    from sgi.codec import model as codec
    from sgi.codec.mesh import mesh_from_arrays
    from sgi.codec.param import parameterize
    from sgi.codec.spectrum import manifold_harmonics

    sphere = trimesh.creation.icosphere(subdivisions=4)
    x, y, z = sphere.vertices.T
    bumps = 1 + 0.08 * np.sin(3 * np.arctan2(y, x)) * (1 - z**2) + 0.03 * np.cos(7 * z)
    vertices = sphere.vertices * bumps[:, None] * [1.0, 0.8, 0.6]
    mesh = mesh_from_arrays(vertices, sphere.faces)
    basis = manifold_harmonics(mesh, 300, cache_dir=cache_dir)
    param = parameterize(mesh.unit_vertices, mesh.faces)
    resolutions = [(64, 64), (64, 64), (128, 128)]
    prepared = codec.prepare_model(mesh, param, resolutions, basis, [0.04, 0.01])
    budget = codec.budget_bytes(prepared, bpp=2.0)
    return codec.encode_model(prepared, budget, 32, split=[0.4, 0.3, 0.3])


@dataclass
class Network:
    """Datagrams between one endpoint and clients, with a fixed delay and a loss rule.

    ``lose_down(i)`` / ``lose_up(i)`` decide the fate of the ``i``-th datagram
    server -> clients / clients -> server (all clients share the counters).
    Time only moves to the next timer or delivery: no sleeping, no sockets.
    """

    endpoint: ServerEndpoint
    clients: list[ClientSession]
    lose_down: Callable[[int], bool] | None = None
    lose_up: Callable[[int], bool] | None = None
    latency: float = 0.01
    now: float = 0.0
    client_events: dict = field(default_factory=dict)
    server_events: list = field(default_factory=list)
    sent_down: int = 0
    sent_up: int = 0
    bytes_down: int = 0

    def __post_init__(self):
        self.addresses = {id(c): (f"10.0.0.{i + 1}", 5000 + i) for i, c in enumerate(self.clients)}
        self.by_address = {self.addresses[id(c)]: c for c in self.clients}
        self.client_events = {id(c): [] for c in self.clients}
        self._queue: list = []
        self._order = itertools.count()

    def run(self, until: float = 60.0, max_steps: int = 200_000) -> float:
        for _ in range(max_steps):
            self._flush()
            done = all(c.state is ClientState.CLOSED for c in self.clients)
            if done and not self.endpoint.sessions and not self._queue:
                return self.now
            times = [self.endpoint.get_timer(), *(c.get_timer() for c in self.clients)]
            times = [t for t in times if t is not None]
            if self._queue:
                times.append(self._queue[0][0])
            if not times:
                return self.now
            self.now = max(self.now, min(times))
            if self.now > until:
                return self.now
            while self._queue and self._queue[0][0] <= self.now:
                _, _, dest, data, addr = heapq.heappop(self._queue)
                if dest == "client":
                    self.by_address[addr].receive_datagram(data, None, self.now)
                else:
                    self.endpoint.receive_datagram(data, addr, self.now)
            timer = self.endpoint.get_timer()
            if timer is not None and timer <= self.now:
                self.endpoint.handle_timer(self.now)
            for c in self.clients:
                timer = c.get_timer()
                if timer is not None and timer <= self.now:
                    c.handle_timer(self.now)
        raise AssertionError(f"no end after {max_steps} steps (t = {self.now})")

    def _send_down(self, now: float) -> None:
        """The endpoint's datagrams for the clients, each kept or lost by ``lose_down``."""
        for data, addr in self.endpoint.datagrams_to_send(now):
            i, self.sent_down = self.sent_down, self.sent_down + 1
            self.bytes_down += len(data)
            if self.lose_down is None or not self.lose_down(i):
                heapq.heappush(
                    self._queue, (now + self.latency, next(self._order), "client", data, addr)
                )

    def _flush(self) -> None:
        now = self.now
        self._send_down(now)
        for c in self.clients:
            for data in c.datagrams_to_send(now):
                i, self.sent_up = self.sent_up, self.sent_up + 1
                if self.lose_up is None or not self.lose_up(i):
                    item = (
                        now + self.latency,
                        next(self._order),
                        "server",
                        data,
                        self.addresses[id(c)],
                    )
                    heapq.heappush(self._queue, item)
        if self.endpoint.compute_wanted_blocks():
            self._send_down(now)
        for c in self.clients:
            while (event := c.next_event()) is not None:
                self.client_events[id(c)].append((now, event))
        while (event := self.endpoint.next_event()) is not None:
            self.server_events.append((now, event))
