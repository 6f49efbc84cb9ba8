"""The agent process: ``python -m agents`` or ``dat-mesh-agent``."""
