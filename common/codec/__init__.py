"""The codec: a closed genus-0 mesh to SGI layers, JPEG 2000 and a file, and back.

Pure computation and files; it never imports :mod:`sgi.transport`.
"""
