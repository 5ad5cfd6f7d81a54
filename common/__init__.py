"""Codec core of the Spectral Geometry Image (SGI) streaming system.

Everything in this package is pure computation: no sockets, no event loop.
The server, the client, the studies and the tests all share it.
"""

__version__ = "0.1.0"
