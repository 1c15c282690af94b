"""The bridge's two failures: a bad input found before the arm moves, and a lost or slow service during an episode."""

from __future__ import annotations

from typing import Any

from atlasvla_client.errors import AtlasVLAClientError

__all__ = ["BridgeInputError", "ServerLostError"]


class BridgeInputError(AtlasVLAClientError, ValueError):
    """A bad input of the bridge (the calibration file, the robot's cameras or joints, the URDF, an option).

    Raised before the robot is connected, or before the first action, so no action is sent. Attributes:
    ``field``: what is wrong, e.g. ``"calibration.hand_to_camera"``, ``"camera"``, ``"urdf.joints"``;
    ``message``: why, without the field name.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")

    def __reduce__(self) -> Any:
        return (type(self), (self.field, self.message))


class ServerLostError(AtlasVLAClientError):
    """The service call of control step ``step`` failed or answered after the step deadline.

    The arm was held (see :meth:`atlasvla_client.envs.lerobot.bridge.LeRobotArmEnv.hold`) and no action of any chunk
    was sent at ``step`` or after. ``elapsed_s``: how long the call took, seconds."""

    def __init__(self, step: int, reason: str, elapsed_s: float) -> None:
        self.step = int(step)
        self.reason = reason
        self.elapsed_s = float(elapsed_s)
        super().__init__(f"service lost at step {step} after {elapsed_s:.3f} s: {reason}; the arm was held")

    def __reduce__(self) -> Any:
        return (type(self), (self.step, self.reason, self.elapsed_s))
