"""What the sessions report to their adapters, through ``next_event()``."""

from __future__ import annotations

from dataclasses import dataclass

from sgi.transport.streaming import Manifest

#: A peer's UDP address, ``(host, port)``.
Address = tuple[str, int]


@dataclass(frozen=True)
class Event:
    """Base class of every event."""


@dataclass(frozen=True)
class SessionStarted(Event):
    """Server: a client's echo validated its address and a session now serves it."""

    connection_id: int
    address: Address
    model: str


@dataclass(frozen=True)
class SessionClosed(Event):
    """Server, one per session when it is forgotten: what the log line says.

    ``bytes_sent``/``packets_sent`` count every datagram of the session,
    ``duration`` is in seconds, ``reported_loss``/``reported_burst`` are the
    client's last report, ``reason`` why it closed, ``rounds`` the repair
    rounds after the first pass, ``early_repairs`` units sent again during a
    pass on the client's report that it lost them.
    """

    connection_id: int
    address: Address
    model: str
    bytes_sent: int
    packets_sent: int
    duration: float
    reported_loss: float
    reported_burst: float
    reason: str
    rounds: int
    early_repairs: int = 0


@dataclass(frozen=True)
class ManifestReceived(Event):
    """Client: the manifest is whole; units can be decoded from now on."""

    manifest: Manifest


@dataclass(frozen=True)
class UnitsRecovered(Event):
    """Client: units newly recovered; ``layers_complete`` counts complete layers from the base."""

    unit_ids: tuple[int, ...]
    layers_complete: int


@dataclass(frozen=True)
class StreamClosed(Event):
    """Client: the stream is closed, for ``reason``, and whether the close was acknowledged."""

    reason: str
    acknowledged: bool


@dataclass(frozen=True)
class ServerError(Event):
    """Client: the server refused the request; ``code`` is a ``wire.ErrorCode``."""

    code: int
    message: str
