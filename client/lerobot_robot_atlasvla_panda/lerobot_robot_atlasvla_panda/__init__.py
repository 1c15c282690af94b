"""A simulated LeRobot robot over this project's pybullet Franka Panda (``--robot.type=atlasvla_panda``).

Installed as a LeRobot plugin (its distribution name starts with ``lerobot_robot_``), so LeRobot's
``register_third_party_plugins()`` imports it, which registers the config, and ``make_robot_from_config`` finds
:class:`AtlasvlaPanda` beside :class:`AtlasvlaPandaConfig`.
"""

from .atlasvla_panda import AtlasvlaPanda
from .config_atlasvla_panda import AtlasvlaPandaConfig

__all__ = ["AtlasvlaPanda", "AtlasvlaPandaConfig"]
