"""The control daemon: the asyncio tick, console, flight log, sd_notify."""
