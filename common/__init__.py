"""Spectral Geometry Images (He et al., ACM MM 2009): a mesh streamed over lossy networks.

This folder (``common/``) is the package ``sgi`` and its sans-I/O core:
:mod:`sgi.codec` (mesh to layers, codestreams and a file, and back) and
:mod:`sgi.transport` (units, FEC blocks, datagrams, sessions), on a few
foundation modules (errors, files, records, quantities, progress, render).
Nothing here opens a socket, starts a process or a thread, or imports asyncio.
The adapters :mod:`sgi.server`, :mod:`sgi.client`, :mod:`sgi.netem` and the
``sgi`` tool :mod:`sgi.tools` install beside it from their own folders.
"""

__version__ = "0.1.0"
