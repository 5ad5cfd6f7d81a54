"""The streaming protocol as sans-I/O state machines: datagrams in, datagrams out, ``now`` given.

Like aioquic's ``QuicConnection``: nothing here touches a socket or a clock.
The adapters (``server/``, ``client/``) call

* ``receive_datagram(data, addr, now)`` for every datagram that arrives,
* ``datagrams_to_send(now)`` for what may leave now (paced); the server's
  ``batches_to_send(now)`` gives the same grouped by peer,
* ``get_timer()`` for the next time anything is due, ``handle_timer(now)`` then,
* ``next_event()`` for what happened (a layer decodable, a session closed, ...).

A stream (:class:`~.server.ServerEndpoint` and :class:`~.server.ServerSession`
on one side, :class:`~.client.ClientSession` on the other)::

    client                                 server
    REQUEST (padded to 1200 B)   ---->     stateless: at most 3x back
                                 <----     CHALLENGE (HMAC cookie over addr, cid, time)
    ECHO (cookie)                ---->     session created
                                 <----     MANIFEST chunks (reliable: NACKed in REPORTs)
                                 <----     DATA, block after block, paced by a token bucket
    REPORT every 250 ms          ---->     loss and burst -> protection of later blocks;
                                           missing units -> repair blocks after the pass
    CLOSE (complete / deadline)  ---->
                                 <----     CLOSE_ACK

Every length the peer controls is bounded (sessions, buffered packets and
blocks, manifest bytes), every datagram is parsed by :mod:`sgi.transport.wire`
and dropped (and counted) if it does not parse, so no peer can crash, hang or
grow either side.  "Close" is the one word for a stream's end: ``close()``
starts the handshake, the states ``CLOSING`` and ``CLOSED`` follow, and the
events are :class:`~.events.SessionClosed` and :class:`~.events.StreamClosed`.

Modules, import them directly (this package imports none of them, so that
:mod:`~.pacing` alone stays light for the link proxy):

* :mod:`~.events` -- what ``next_event()`` returns;
* :mod:`~.pacing` -- the token bucket (bytes, seconds);
* :mod:`~.state` -- both sides' states and the one table of their transitions;
* :mod:`~.server` -- ServerConfig, ServedModel, ServerSession, ServerEndpoint;
* :mod:`~.client` -- LossMeter, ClientSession.
"""
