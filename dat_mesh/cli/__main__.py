"""``python -m dat_mesh.cli``: the ``dat-mesh`` command."""

import sys

from dat_mesh.cli.main import main

sys.exit(main())
