"""``python -m atlasvla_client.envs.libero``: see :mod:`atlasvla_client.envs.libero.cli`."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
