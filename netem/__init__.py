"""``sgi-netem``: the asyncio adapter of the lossy-link proxy."""
