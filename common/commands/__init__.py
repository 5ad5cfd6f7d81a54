"""Subcommands of ``sgi``; each module has ``register(subparsers)``."""
