"""LeRobot tests: the parts that need LeRobot run in its own venv (``scripts/lerobot_venv.sh``: LeRobot 0.7.1 needs
Python 3.12 and brings torch), as subprocesses of this test environment; the tests check what those print or write.
The bridge's own logic (calibration, safety limits, the hold on a lost service, the feature checks) imports no
LeRobot and is tested here in-process, with a fake robot and fake kinematics (``FakeArm``, ``FakeKinematics``).

Without the venv the venv tests skip, unless ``ATLASVLA_LEROBOT_TESTS=1``: then a missing venv is a failure, so a
run that means to test LeRobot never skips it silently. ``ATLASVLA_LEROBOT_VENV`` points at a venv elsewhere
(default ``.venv-lerobot`` at the repository root).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
REQUIRED = os.environ.get("ATLASVLA_LEROBOT_TESTS") == "1"
SETUP = "scripts/lerobot_venv.sh (make lerobot-venv)"


def missing(reason: str) -> None:
    """Skip the test, or fail it when the LeRobot tests are required (``ATLASVLA_LEROBOT_TESTS=1``)."""
    if REQUIRED:
        pytest.fail(f"ATLASVLA_LEROBOT_TESTS=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def _venv() -> Path:
    return Path(os.environ.get("ATLASVLA_LEROBOT_VENV", ROOT / ".venv-lerobot"))


def lerobot_env(tmp: Optional[Path] = None) -> Dict[str, str]:
    """The environment of a process in the lerobot venv (LeRobot's calibration folder under ``tmp``)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("PYTHONPATH", None)  # the lerobot venv has its own site-packages, the client installed editable
    if tmp is not None:
        env["HF_LEROBOT_HOME"] = str(tmp / "hf-lerobot")
    return env


@pytest.fixture(scope="session")
def lerobot_python() -> str:
    """The lerobot venv's interpreter, checked to import LeRobot, placo, the plugin and this checkout's client."""
    python = _venv() / "bin" / "python"
    if not python.exists():
        missing(f"no LeRobot venv at {_venv()}; create it with {SETUP}")
    probe = subprocess.run(
        [
            str(python),
            "-c",
            "import lerobot, placo, lerobot_robot_atlasvla_panda\n"
            "import atlasvla_client.envs.lerobot.bridge as m; print(m.__file__)",
        ],
        capture_output=True,
        text=True,
        env=lerobot_env(),
        stdin=subprocess.DEVNULL,
        timeout=300,
    )
    if probe.returncode != 0:
        missing(f"the LeRobot venv {_venv()} cannot import LeRobot: {probe.stderr.strip()[-500:]}")
    here = (ROOT / "client" / "atlasvla_client" / "envs" / "lerobot").resolve()
    if Path(probe.stdout.strip().splitlines()[-1]).resolve().parent != here:
        missing(f"the LeRobot venv {_venv()} imports another atlasvla_client; recreate it with {SETUP}")
    return str(python)


@pytest.fixture(scope="session")
def run_lerobot(
    lerobot_python: str, tmp_path_factory: pytest.TempPathFactory
) -> Callable[..., subprocess.CompletedProcess]:
    """``run_lerobot(*args, expect=0, timeout=...)``: ``python -m atlasvla_client.envs.lerobot ARGS`` in the lerobot
    venv; fails the test (with its output) unless it exits ``expect``."""
    tmp = tmp_path_factory.mktemp("lerobot-home")

    def run(*args: str, expect: int = 0, timeout: float = 600.0) -> subprocess.CompletedProcess:
        cmd = [lerobot_python, "-m", "atlasvla_client.envs.lerobot", *args]
        proc = subprocess.run(
            cmd, capture_output=True, text=True, env=lerobot_env(tmp), stdin=subprocess.DEVNULL, timeout=timeout
        )
        if proc.returncode != expect:
            pytest.fail(
                f"{' '.join(cmd)} exited {proc.returncode}, not {expect}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
            )
        return proc

    return run


# -- in-process fakes (no LeRobot) ----------------------------------------------------------------------------


class FakeKinematics:
    """A 3-joint Cartesian 'arm': ``fk(q)`` puts the end effector at ``0.01 * q`` metres (1 joint unit = 1 cm along
    x, y, z), orientation fixed, so inverse kinematics is exact and every limit is easy to read in joint units."""

    joints = ["j1", "j2", "j3"]

    def fk(self, q: Any) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = 0.01 * np.asarray(q, dtype=np.float64)
        return T

    def to_radians(self, q: Any) -> np.ndarray:
        return np.deg2rad(np.asarray(q, dtype=np.float64))

    def ik(self, q_now: Any, target: Any) -> tuple:
        return 100.0 * np.asarray(target, dtype=np.float64)[:3, 3], 0.0


class FakeArm:
    """A LeRobot-shaped robot (features, ``get_observation``, ``send_action``) that records what it was sent and
    moves its joints to every action's targets. ``cameras``: image feature shapes; ``depth``: add ``wrist_depth``."""

    name = "fake_arm"
    id = None

    def __init__(self, size: tuple = (8, 10), depth: bool = True, cameras: Optional[Dict[str, tuple]] = None):
        self.size = size
        self.cameras = {"wrist": (*size, 3)} if cameras is None else cameras
        self.depth = depth
        self.q = np.array([40.0, 0.0, 30.0])
        self.grip = 100.0
        self.sent: List[Dict[str, float]] = []
        self.observations = 0

    @property
    def observation_features(self) -> Dict[str, Any]:
        f: Dict[str, Any] = {f"{j}.pos": float for j in FakeKinematics.joints}
        f["gripper.pos"] = float
        f.update(self.cameras)
        if self.depth:
            f["wrist_depth"] = (*self.size, 1)
        return f

    @property
    def action_features(self) -> Dict[str, Any]:
        return {**{f"{j}.pos": float for j in FakeKinematics.joints}, "gripper.pos": float}

    def get_observation(self) -> Dict[str, Any]:
        self.observations += 1
        obs: Dict[str, Any] = {f"{j}.pos": float(v) for j, v in zip(FakeKinematics.joints, self.q)}
        obs["gripper.pos"] = self.grip
        for key, shape in self.cameras.items():
            obs[key] = np.full(shape, 100, dtype=np.uint8)
        if self.depth:
            obs["wrist_depth"] = np.full((*self.size, 1), 500, dtype=np.uint16)
        return obs

    def send_action(self, action: Dict[str, float]) -> Dict[str, float]:
        self.sent.append(dict(action))
        self.q = np.array([action[f"{j}.pos"] for j in FakeKinematics.joints])
        self.grip = action["gripper.pos"]
        return action


@pytest.fixture(scope="module")
def server(request: pytest.FixtureRequest) -> Iterator[Any]:
    """A real ``atlasvla serve`` (bundled checkpoint, port 0, no metrics) for the module's tests."""
    from tests.tooling import ServeProcess

    srv = ServeProcess("--metrics-port", "-1", name=f"lerobot-{request.module.__name__.rsplit('.', 1)[-1]}")
    srv.wait_ready()
    yield srv
    srv.stop()
