"""The transport: coded models cut into units, protected, and carried as datagrams.

Sans-I/O: state machines given bytes and ``now``; the sockets are in the
adapters (:mod:`sgi.server`, :mod:`sgi.client`, :mod:`sgi.netem`).  It may
import :mod:`sgi.codec`, never the reverse.
"""
