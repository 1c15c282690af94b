"""``python -m atlasvla_client.libero``: see :mod:`atlasvla_client.libero.cli`."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
