"""The injector process: ``python -m injector`` or ``dat-mesh-injector``."""
