"""``python -m atlasvla_client.envs.lerobot``: see :mod:`atlasvla_client.envs.lerobot.cli`."""

import sys

from .cli import main

sys.exit(main())
