"""The processes and their drivers: the agent, the agent host, the injector and the
supervisor (each a small asyncio loop around its engine), spawning and the fork server, the
live Foxglove view, the intrusion drill's rogue and the ad-hoc injection tool. The entry
points the user runs stay in the top-level ``agents/`` and ``injector/`` packages.
"""
