"""``--robot.type=atlasvla_panda``: the simulated Panda's LeRobot config (draccus, like LeRobot's own robots)."""

from dataclasses import dataclass

from lerobot.robots import RobotConfig

__all__ = ["AtlasvlaPandaConfig"]


@RobotConfig.register_subclass("atlasvla_panda")
@dataclass
class AtlasvlaPandaConfig(RobotConfig):
    """The simulated Panda (``--robot.<field>=...`` on the command line).

    task: the simulator task laid out on connect (``pick-place``, ``pick-place-order``, ``return-to-start``).
    seed: its layout seed (``atlasvla eval`` holds out layouts 100000 and up: the default is the first of them).
    image_size: wrist image side, pixels (the bundled checkpoint's 128). fov_deg: the wrist camera's vertical
    field of view, degrees. control_dt: simulated seconds per action (the training data's 0.1 s).
    urdf_path: the arm's URDF for forward / inverse kinematics; default (None) pybullet_data's
    ``franka_panda/panda.urdf``, the one the simulator loads, found at run time.
    """

    task: str = "pick-place"
    seed: int = 100000
    image_size: int = 128
    fov_deg: float = 60.0
    control_dt: float = 0.1
    urdf_path: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.image_size < 8:
            raise ValueError(f"robot.image_size must be >= 8 pixels, got {self.image_size}")
        if not 1.0 <= self.fov_deg < 179.0:
            raise ValueError(f"robot.fov_deg must be in [1, 179) degrees, got {self.fov_deg}")
        if not self.control_dt > 0:
            raise ValueError(f"robot.control_dt must be > 0 seconds, got {self.control_dt}")
