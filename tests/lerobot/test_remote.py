"""The LeRobot remote-inference front end (``atlasvla_client.envs.lerobot.remote``).

In this environment (no LeRobot): the layout, the observation -> Step translation and the DELTA_EE chunk -> joint
targets chain, with the fake kinematics of conftest.py. In the LeRobot venv (subprocesses, see conftest.py): importing
the module pulls in neither lerobot, zenoh nor torch; bad inputs are refused before anything is served; a pickle and
other non-MessagePack queries get an ``error`` envelope and the front end keeps serving; and LeRobot's own
``lerobot-rollout --inference.type=remote`` drives the simulated Panda through the front end and a real
``atlasvla serve``, whose metrics show the episode started and ended. Zenoh stays on loopback: explicit
``tcp/127.0.0.1:<free port>`` endpoints, and LeRobot's ``ZenohConfig.build`` turns multicast and gossip scouting off
on both sides.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any, Dict, Iterator, List

import numpy as np
import pytest

from atlasvla_client.camera import CameraIntrinsics
from atlasvla_client.envs.lerobot.calibration import CameraCalibration
from atlasvla_client.envs.lerobot.errors import BridgeInputError
from atlasvla_client.envs.lerobot.remote import joint_chunk, observation_step, remote_layout
from atlasvla_client.envs.lerobot.safety import GripperMapping, SafetyEvents, SafetyLimits
from tests.lerobot.conftest import ROOT, FakeKinematics, lerobot_env
from tests.tooling import ServeProcess, free_port

SIM_WORKSPACE = ["--workspace", "0.2", "-0.5", "0.012", "0.8", "0.5", "0.65"]
TASK = "put the red cube in the tray"
DEPLOYMENT = "atlasvla"
SEMANTICS = "atlasvla-joint-position-v1"

# -- in-process: no LeRobot -----------------------------------------------------------------------------------


def _calibration(size: tuple = (8, 10)) -> CameraCalibration:
    h, w = size
    K = CameraIntrinsics(fx=10.0, fy=10.0, cx=w / 2, cy=h / 2, width=w, height=h)
    return CameraCalibration("wrist", "tool", K, np.eye(4))


def _limits(**kw: Any) -> SafetyLimits:
    base: Dict[str, Any] = dict(
        max_joint_step=10.0,
        max_translation_m=0.05,
        max_rotation_rad=0.25,
        workspace_low=(-1.0, -1.0, -1.0),
        workspace_high=(1.0, 1.0, 1.0),
    )
    base.update(kw)
    return SafetyLimits(**base)


def test_the_layout_declares_the_calibrations_camera_and_the_joints_then_the_gripper():
    layout = remote_layout(_calibration((8, 10)), FakeKinematics.joints, "gripper")
    assert layout.image_key == "observation.images.wrist" and layout.image_size == (8, 10)
    assert layout.state_names == ["j1.pos", "j2.pos", "j3.pos", "gripper.pos"] == layout.action_names
    with pytest.raises(BridgeInputError, match="gripper: 'j2' is one of the arm joints"):
        remote_layout(_calibration(), FakeKinematics.joints, "j2")


def test_an_observation_becomes_a_step_with_the_ee_pose_by_forward_kinematics():
    layout = remote_layout(_calibration((8, 10)), FakeKinematics.joints, "gripper")
    grip = GripperMapping("gripper.pos", 100.0, 0.0)
    rgb = np.full((8, 10, 3), 7, dtype=np.uint8)
    state = np.array([40.0, 0.0, 30.0, 25.0], dtype=np.float32)
    features = {"observation.images.wrist": rgb, "observation.state": state}
    inp, q = observation_step(features, layout, FakeKinematics(), grip, 3)
    assert inp.step_index == 3 and inp.depth is None and inp.rgb is rgb
    np.testing.assert_allclose(inp.ee_pose[:3, 3], [0.4, 0.0, 0.3])
    assert inp.gripper == pytest.approx(0.75)  # 25 of 100 open
    np.testing.assert_allclose(q, [40.0, 0.0, 30.0])
    with pytest.raises(BridgeInputError, match=r"observation.images.wrist: is uint8 \(8, 8, 3\)"):
        observation_step({**features, "observation.images.wrist": rgb[:, :8]}, layout, FakeKinematics(), grip, 0)
    with pytest.raises(BridgeInputError, match="observation.state: non-finite"):
        bad = {**features, "observation.state": np.array([np.nan, 0, 0, 0], dtype=np.float32)}
        observation_step(bad, layout, FakeKinematics(), grip, 0)
    with pytest.raises(BridgeInputError, match="observation.state: missing from the observation"):
        observation_step({"observation.images.wrist": rgb}, layout, FakeKinematics(), grip, 0)


def test_a_delta_ee_chunk_becomes_chained_joint_targets_within_the_bridges_limits():
    grip = GripperMapping("gripper.pos", 100.0, 0.0)
    events = SafetyEvents()
    actions = np.zeros((4, 7))
    actions[:, 0] = 0.02  # 2 cm along x each step: 2 joint units of the fake arm
    actions[2, 0] = 0.5  # 50 cm: clipped to the 5 cm step limit
    actions[3, 6] = 1.0  # close
    out = joint_chunk([40.0, 0.0, 30.0], actions, FakeKinematics(), _limits(), grip, events)
    assert out.dtype == np.float32 and out.shape == (4, 4)
    # each target moves on from the previous one: 42, 44, then +5 (clipped), then 51
    np.testing.assert_allclose(out[:, 0], [42.0, 44.0, 49.0, 51.0])
    np.testing.assert_allclose(out[:, 1:3], [[0.0, 30.0]] * 4)
    assert out[:, 3].tolist() == [100.0, 100.0, 100.0, 0.0]
    assert events.translation == 1 and events.joint_step == 0
    tight = SafetyEvents()
    out = joint_chunk([40.0, 0.0, 30.0], actions[:1] * 2.0, FakeKinematics(), _limits(max_joint_step=1.0), grip, tight)
    assert out[0, 0] == pytest.approx(41.0) and tight.joint_step == 1  # 4 units wanted, 1 allowed
    with pytest.raises(BridgeInputError, match="actions: expected finite DELTA_EE actions"):
        joint_chunk([0.0, 0.0, 0.0], np.zeros((2, 6)), FakeKinematics(), _limits(), grip, SafetyEvents())


# -- in the LeRobot venv --------------------------------------------------------------------------------------

PROBE = r"""
import json, pickle, sys
from lerobot.transport import Envelope, MessageType, ZenohConfig, ZenohTransport, decode_message, encode_message

endpoint, deployment = sys.argv[1], sys.argv[2]
key = f"lerobot/inference/v1/deployments/{deployment}/describe"
out = {}
with ZenohTransport(ZenohConfig(connect_endpoints=[endpoint], open_timeout_s=20.0)) as t:
    for name, payload in (
        ("pickle", pickle.dumps({"message_type": "describe", "body": {}})),
        ("garbage", bytes([0xC1]) + b"not msgpack"),
        ("json", json.dumps({"message_type": "describe"}).encode()),
    ):
        reply = decode_message(t.query(key, payload, 20.0)[0])
        out[name] = [str(reply.message_type), reply.body["code"], reply.body["message"]]
    reply = decode_message(t.query(key, encode_message(Envelope(MessageType.DESCRIBE, request_id="probe")), 20.0)[0])
    out["describe"] = {"type": str(reply.message_type), "ready": reply.body["ready"], "body": reply.body}
print(json.dumps(out, default=str))
"""


class FrontEnd:
    """``python -m atlasvla_client.envs.lerobot.remote ...`` in the lerobot venv; stdout's JSON events are read on
    a thread (``events``), stderr goes to a file."""

    def __init__(self, python: str, args: List[str], tmp: Path) -> None:
        self.stderr_path = tmp / "front-end.err"
        self._stderr = open(self.stderr_path, "w")
        cmd = [python, "-m", "atlasvla_client.envs.lerobot.remote", *args]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=self._stderr, stdin=subprocess.DEVNULL, text=True, env=lerobot_env(tmp)
        )
        self.events: List[Dict[str, Any]] = []
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, name="front-end-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("{"):
                self.events.append(json.loads(line))
                if self.events[-1]["event"] == "ready":
                    self._ready.set()
        self._ready.set()

    def stderr(self) -> str:
        return self.stderr_path.read_text()[-4000:]

    def wait_ready(self, timeout: float = 120.0) -> Dict[str, Any]:
        if not (self._ready.wait(timeout) and self.proc.poll() is None):
            pytest.fail(f"the front end did not become ready:\n{self.stderr()}")
        return next(e for e in self.events if e["event"] == "ready")

    def of(self, kind: str) -> List[Dict[str, Any]]:
        return [e for e in self.events if e["event"] == kind]

    def stop(self, timeout: float = 30.0) -> int:
        """SIGINT (LeRobot's server stops, the open episode ends), SIGKILL after ``timeout``; the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._reader.join(10)
        self._stderr.close()
        return int(self.proc.returncode)


def _metrics(port: int) -> Dict[str, float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        text = r.read().decode()
    out: Dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith("atlasvla_") and " " in line and "{" not in line:
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


@pytest.fixture(scope="module")
def metered_server() -> Iterator[ServeProcess]:
    srv = ServeProcess("--metrics-port", "0", name="remote-serve")
    try:
        srv.wait_ready(metrics=True)
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def sim_files(lerobot_python: str, tmp_path_factory: pytest.TempPathFactory) -> Dict[str, str]:
    """The simulated Panda's calibration (``sim-calibration``) and its URDF, from the lerobot venv."""
    tmp = tmp_path_factory.mktemp("remote-sim")
    cal = tmp / "atlasvla_panda.json"
    code = (
        "import sys\n"
        "from atlasvla_client.envs.lerobot.sim import panda_urdf_path, write_sim_calibration\n"
        "write_sim_calibration(sys.argv[1], 128, 60.0)\n"
        "print(panda_urdf_path())"
    )
    proc = subprocess.run(
        [lerobot_python, "-c", code, str(cal)],
        capture_output=True,
        text=True,
        env=lerobot_env(tmp),
        stdin=subprocess.DEVNULL,
        timeout=120,
        check=True,
    )
    return {"calibration": str(cal), "urdf": proc.stdout.strip().splitlines()[-1]}


@pytest.fixture(scope="module")
def front_end(
    lerobot_python: str,
    metered_server: ServeProcess,
    sim_files: Dict[str, str],
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[FrontEnd]:
    tmp = tmp_path_factory.mktemp("remote-front-end")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--target", metered_server.target, "--calibration", sim_files["calibration"], "--urdf", sim_files["urdf"]]
    fe = FrontEnd(lerobot_python, [*args, *SIM_WORKSPACE, "--listen", endpoint, "--deployment", DEPLOYMENT], tmp)
    fe.endpoint = endpoint  # type: ignore[attr-defined]
    try:
        fe.wait_ready()
        yield fe
    finally:
        fe.stop()


def test_the_front_end_refuses_joints_the_urdf_lacks_before_serving(
    lerobot_python: str, sim_files: Dict[str, str], tmp_path: Path
):
    nobody = f"127.0.0.1:{free_port()}"  # refused before the service is asked
    args = ["--target", nobody, "--calibration", sim_files["calibration"], "--urdf", sim_files["urdf"], *SIM_WORKSPACE]
    cmd = [lerobot_python, "-m", "atlasvla_client.envs.lerobot.remote", *args, "--joints", "panda_joint1,wrist_roll"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=lerobot_env(tmp_path), timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: urdf (") and ").joints: " in proc.stderr and "wrist_roll" in proc.stderr
    assert proc.stdout == ""  # never ready


def test_a_pickle_or_other_non_msgpack_query_gets_a_clear_error_and_the_front_end_keeps_serving(
    lerobot_python: str, front_end: FrontEnd, tmp_path: Path
):
    endpoint = front_end.endpoint  # type: ignore[attr-defined]
    proc = subprocess.run(
        [lerobot_python, "-c", PROBE, endpoint, DEPLOYMENT],
        capture_output=True,
        text=True,
        env=lerobot_env(tmp_path),
        stdin=subprocess.DEVNULL,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    kind, code, message = doc["pickle"]
    assert kind == "error" and code == "malformed"
    assert message.startswith("refused a Python pickle") and "never unpickles" in message
    for name in ("garbage", "json"):
        kind, code, message = doc[name]
        assert kind == "error" and code == "malformed" and "not a LeRobot MessagePack envelope" in message
    described = doc["describe"]  # still serving, and what it declares
    assert described["type"] == "descriptor" and described["ready"] is True
    caps = described["body"]["capabilities"]
    assert caps["execution_steps"] == 16 and caps["prediction_steps"] == 16 and caps["action_interval"] == 0.1
    joints = [f"panda_joint{i}.pos" for i in range(1, 8)]
    assert caps["action_feature"]["names"] == [*joints, "gripper.pos"]
    assert [f["name"] for f in caps["features"]] == ["observation.images.wrist", "observation.state"]
    assert (
        described["body"]["semantics"] == SEMANTICS and "chunk_alignment_v2" in described["body"]["execution_contracts"]
    )
    assert front_end.proc.poll() is None
    assert len(front_end.of("rejected")) >= 3
    assert "refused a Python pickle" in front_end.stderr()


def test_lerobot_rollout_drives_the_simulated_panda_through_the_front_end_and_the_service(
    lerobot_python: str, front_end: FrontEnd, metered_server: ServeProcess, tmp_path: Path
):
    before = _metrics(metered_server.metrics_port)
    rollout = str(Path(lerobot_python).parent / "lerobot-rollout")
    cmd = [
        rollout,
        "--robot.type=atlasvla_panda",
        "--inference.type=remote",
        f"--inference.endpoint={front_end.endpoint}",  # type: ignore[attr-defined]
        f"--inference.deployment={DEPLOYMENT}",
        f"--inference.semantics={SEMANTICS}",
        "--inference.handshake_timeout_s=30",
        "--fps=10",
        "--duration=6",
        "--play_sounds=false",
        "--return_to_initial_position=false",
        "--status_interval_s=0",
        f"--task={TASK}",
    ]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env=lerobot_env(tmp_path), stdin=subprocess.DEVNULL, timeout=240, cwd=ROOT
    )
    assert proc.returncode == 0, f"{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}\n{front_end.stderr()}"
    log = proc.stderr
    assert "Remote rollout admitted: deployment=atlasvla" in log
    assert "Remote session closed; server acknowledged session release" in log
    assert "Duration limit reached" in log
    # the close was acknowledged after the worker's reset, so the episode has ended by now
    deadline = time.monotonic() + 10
    while not front_end.of("session_closed") and time.monotonic() < deadline:
        time.sleep(0.1)
    (started,) = front_end.of("episode_started")
    (ended,) = front_end.of("episode_ended")
    (opened,) = front_end.of("session_opened")
    assert started["instruction"] == TASK and started["session"] == opened["session"] == ended["session"]
    assert ended["episode_id"] == started["episode_id"] and ended["errors"] == []
    assert ended["steps"] >= 2 and ended["server_steps"] == ended["steps"]  # one Step per chunk request
    assert ended["actions"] == 16 * ended["steps"] and ended["safety"]["max_ik_error_m"] < 0.005
    after = _metrics(metered_server.metrics_port)
    assert after["atlasvla_episodes_started_total"] - before.get("atlasvla_episodes_started_total", 0) == 1
    assert after["atlasvla_episodes_ended_total"] - before.get("atlasvla_episodes_ended_total", 0) == 1
    assert after["atlasvla_steps_total"] - before.get("atlasvla_steps_total", 0) == ended["steps"]
    assert after["atlasvla_active_episodes"] == 0
    # the robot side ran the chunks: LeRobot's cadence summary counts the policy actions sent to the robot
    sends = re.search(r"^\s+send\s.*?(\d+) calls$", log, re.MULTILINE)
    assert sends is not None and int(sends.group(1)) >= 20, log[-3000:]  # of 60 ticks (6 s at 10 Hz)
    assert front_end.stop() == 0
    (stopped,) = front_end.of("stopped")
    assert stopped["episodes"] == 1
