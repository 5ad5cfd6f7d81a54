"""``sgi-server``: the asyncio adapter that serves coded models over UDP."""
