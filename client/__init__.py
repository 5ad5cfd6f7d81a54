"""``sgi-client``: the asyncio adapter that receives, refines, renders and previews a model."""
