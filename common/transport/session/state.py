"""The states of both ends of a stream, and the one table of moves between them.

As h11's ``_state.py`` and aioquic's ``QuicConnectionState``: a session holds
one state variable, and every change of it goes through :func:`transition`,
which checks the move against the side's table.  A move not in the table is
a bug in the session (no datagram a peer sends can ask for one), so it raises
:class:`IllegalTransition`, which is not an :class:`~sgi.errors.SGIError`: the
receive path, which drops datagrams that raise those, does not hide it.

Server session (:class:`~sgi.transport.session.server.ServerSession`)::

    SENDING --pass sent--> AWAITING_REPORT --report: all there--> DELIVERED
       ^                     |       ^                              |
       +--repair round-------+       +--------(later report)--------+
    any of those --rounds exhausted / server stopping--> CLOSING --ack--> CLOSED
    any state but CLOSED --peer's CLOSE / idle timeout / no progress--> CLOSED

Client session (:class:`~sgi.transport.session.client.ClientSession`)::

    REQUESTING --CHALLENGE--> VALIDATING --first chunk or DATA--> MANIFEST
    MANIFEST --manifest complete--> STREAMING
    any state but CLOSED --close() (complete, deadline, adapter)--> CLOSING --ack--> CLOSED
    any state but CLOSED --server's CLOSE--> CLOSED
    REQUESTING, VALIDATING --ERROR / no answer--> CLOSED
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum


class ServerState(Enum):
    """Where a server session is in its stream."""

    #: Manifest chunks and blocks of a pass (the first, or a repair round) are going out.
    SENDING = "sending"
    #: The pass is sent; a report that saw its end decides what comes next.
    AWAITING_REPORT = "awaiting report"
    #: The client reported every unit; it will close (or the idle timeout will).
    DELIVERED = "delivered"
    #: Our CLOSE is sent, waiting for its CLOSE_ACK (sent again a few times).
    CLOSING = "closing"
    #: Over: nothing more is sent but a CLOSE_ACK already queued.
    CLOSED = "closed"


class ClientState(Enum):
    """Where a client session is in its stream."""

    #: REQUEST sent (and sent again), waiting for the CHALLENGE.
    REQUESTING = "requesting"
    #: ECHO sent, waiting for the first manifest chunk or data packet.
    VALIDATING = "validating"
    #: Validated: manifest chunks arriving (data packets buffered until it is whole).
    MANIFEST = "manifest"
    #: The manifest is whole: blocks are decoded as they arrive, reports go out.
    STREAMING = "streaming"
    #: Our CLOSE is sent, waiting for its CLOSE_ACK (sent again a few times).
    CLOSING = "closing"
    #: Over.
    CLOSED = "closed"


_S = ServerState
_C = ClientState

#: Every move a server session may make: state -> the states it may go to.
SERVER_TRANSITIONS: Mapping[ServerState, frozenset[ServerState]] = {
    _S.SENDING: frozenset({_S.AWAITING_REPORT, _S.CLOSING, _S.CLOSED}),
    _S.AWAITING_REPORT: frozenset({_S.SENDING, _S.DELIVERED, _S.CLOSING, _S.CLOSED}),
    _S.DELIVERED: frozenset({_S.SENDING, _S.AWAITING_REPORT, _S.CLOSING, _S.CLOSED}),
    _S.CLOSING: frozenset({_S.CLOSED}),
    _S.CLOSED: frozenset(),
}

#: Every move a client session may make: state -> the states it may go to.
CLIENT_TRANSITIONS: Mapping[ClientState, frozenset[ClientState]] = {
    _C.REQUESTING: frozenset({_C.VALIDATING, _C.CLOSING, _C.CLOSED}),
    _C.VALIDATING: frozenset({_C.MANIFEST, _C.CLOSING, _C.CLOSED}),
    _C.MANIFEST: frozenset({_C.STREAMING, _C.CLOSING, _C.CLOSED}),
    _C.STREAMING: frozenset({_C.CLOSING, _C.CLOSED}),
    _C.CLOSING: frozenset({_C.CLOSED}),
    _C.CLOSED: frozenset(),
}


class IllegalTransition(RuntimeError):
    """A session tried a move its table does not have (a bug, never a peer's doing)."""


def transition(table: Mapping[Enum, frozenset], current: Enum, new: Enum) -> Enum:
    """``new``, if ``table`` allows the move from ``current`` to it; raises otherwise.

    The sessions assign the result: ``self.state = transition(TABLE, self.state, X)``.
    Staying in a state is not a move and is refused as well, so that every
    call marks a real change.
    """
    if new not in table[current]:
        raise IllegalTransition(f"{type(current).__name__}: {current.name} -> {new.name}")
    return new
