"""``python -m atlasvla_client.lerobot``: see :mod:`atlasvla_client.lerobot.cli`."""

import sys

from .cli import main

sys.exit(main())
