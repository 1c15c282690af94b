"""A LeRobot 0.7.1 remote-inference front end for the policy service: ``lerobot-rollout --inference.type=remote``
drives an arm through AtlasVLA with no code of ours on the robot side.

    python -m atlasvla_client.envs.lerobot.remote --target HOST:PORT --calibration CAL.json --urdf ARM.urdf \\
        --workspace XMIN YMIN ZMIN XMAX YMAX ZMAX [--gripper NAME] [--listen tcp/127.0.0.1:7447] [...]

LeRobot's protocol (``lerobot.remote_inference``: Zenoh key expressions under ``lerobot/inference/v1/``, MessagePack
envelopes from ``lerobot.transport.protocol.codec``) is spoken by LeRobot's own server classes: this process runs
:class:`lerobot.remote_inference.PolicyServer` and :class:`~lerobot.remote_inference.SessionWorker` (discovery,
exclusive admission, generations, presence, close, the codec and its limits) around :class:`AtlasVLARunner`, which
takes the place of LeRobot's ``PolicyRunner`` and forwards to the gRPC service. The flow:

    robot: DESCRIBE  -> descriptor: our features (the wrist camera, observation.state = the arm joints' and the
                        gripper's .pos), action = the same .pos joint targets, execution_steps, action interval
    robot: OPEN      -> SessionWorker admits one session; runner.reset(full=True): the next observation starts
                        an AtlasVLA episode (StartEpisode with the observation's task, the calibration's
                        intrinsics and T_h2e)
    robot: OBSERVATION (one per chunk request, at the robot's refill time)
         observation.images.<camera> (RGB uint8)        -> wrist RGB
         observation.state (<joint>.pos ..., <gripper>.pos, robot units)
             -> ee pose = forward kinematics (URDF, ee_frame), gripper state (GripperMapping), joints (rad)
         -> Step (step_index = this episode's 0, 1, 2, ...) -> 16 DELTA_EE actions
         -> the first execution_steps of them (ActionChunkExecutor, open loop), each in turn, from the MEASURED
            joints: Cartesian step limit -> workspace box -> inverse kinematics -> joint step limit
            (the bridge's safety.safe_target_pose / limit_joint_step), the gripper open or closed
         -> ACTION: canonical_actions float32 [execution_steps, joints + gripper] joint targets, robot units
    robot: CONTROL reset at a later generation (a new episode) / CONTROL close / the robot gone (presence)
         -> runner.reset(full=True): EndEpisode (success unknown: the protocol has no outcome)
    robot: a new task (task_version) -> EndEpisode, then StartEpisode with the new instruction

**What the protocol cannot carry** (LeRobot 0.7.1's ``FeatureSpec`` and ``RemoteClient.admit`` / ``_observation_body``,
see docs/lerobot.md): the camera intrinsics and hand-to-camera transform, and the URDF (no field for either: given
here on the command line); depth (every camera feature becomes an ``rgb`` FeatureSpec, which must be uint8 with 3
channels, and uint16 is no FeatureSpec dtype: the robot keeps its ``<camera>_depth`` map for recording only, and
the service estimates depth); the end-effector pose (not sent: computed here by forward kinematics from the joints);
the frames between chunk requests (the robot sends an observation only when it wants a chunk, so AtlasVLA's memories
see one frame per request, and its step index counts requests, not control steps); the episode's outcome.

Pickle-free: every Zenoh payload is decoded by LeRobot's bounded MessagePack codec; a payload it cannot decode is
refused before LeRobot's server sees it (:class:`CheckedTransport`): a query gets an ``error`` envelope saying
why (a pickle is named as one), a publication is logged and dropped, and the front end keeps serving.

Importing this module imports neither lerobot, zenoh nor torch; :func:`main` imports them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from atlasvla_client.errors import AtlasVLAClientError
from atlasvla_client.requests import StepInput

from .calibration import CameraCalibration
from .errors import BridgeInputError
from .kinematics import ArmKinematics
from .options import add_arm_options, add_safety_options, arm_kinematics, chain_joints, client_options, safety_limits
from .safety import GripperMapping, SafetyEvents, SafetyLimits, limit_joint_step, safe_target_pose

if TYPE_CHECKING:
    from atlasvla_client.client import PolicyClient, StreamSession
    from atlasvla_client.executor import ActionChunkExecutor

__all__ = [
    "AtlasVLARunner",
    "CheckedTransport",
    "RemoteLayout",
    "feature_contract",
    "joint_chunk",
    "main",
    "observation_step",
    "rejection",
    "remote_layout",
]

log = logging.getLogger("atlasvla_client.envs.lerobot.remote")

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT = 0, 1, 2
STATE = "observation.state"
IMAGES = "observation.images."
DEFAULT_SEMANTICS = "atlasvla-joint-position-v1"
DEFAULT_DEPLOYMENT = "atlasvla"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"  # lerobot-rollout's default --inference.endpoint


def emit(event: str, **values: Any) -> None:
    """One JSON line on stdout: what the front end did (ready, episode_started, episode_ended, rejected, stopped)."""
    print(json.dumps({"event": event, **values}, default=str), flush=True)


# -- the robot's layout, as this front end declares it to LeRobot ---------------------------------------------


@dataclass(frozen=True)
class RemoteLayout:
    """The features this front end declares: the wrist ``camera`` (``observation.images.<camera>``, ``image_size``
    (height, width)), the arm ``joints`` (URDF names, their features ``<joint>.pos``) and the ``gripper`` feature
    (``<name>.pos``). ``state_names`` and ``action_names`` are both ``[<joint>.pos ..., <gripper>.pos]``: LeRobot's
    robot side reorders its own motors into this order when the sets match (``_align_to_checkpoint_order``)."""

    camera: str
    image_size: Tuple[int, int]
    joints: List[str]
    gripper: str

    @property
    def image_key(self) -> str:
        return IMAGES + self.camera

    @property
    def state_names(self) -> List[str]:
        return [f"{j}.pos" for j in self.joints] + [self.gripper]

    @property
    def action_names(self) -> List[str]:
        return self.state_names


def remote_layout(calibration: CameraCalibration, joints: Sequence[str], gripper: str) -> RemoteLayout:
    """The layout of a robot whose wrist camera is the calibration's and whose arm ``joints`` (URDF names, checked
    against the URDF by the caller) and gripper joint ``gripper`` (a name, feature ``<gripper>.pos``) are given."""
    arm = [str(j) for j in joints]
    if not arm:
        raise BridgeInputError("joints", "no arm joints")
    if gripper in arm:
        raise BridgeInputError("gripper", f"{gripper!r} is one of the arm joints {arm}")
    if len(set(arm)) != len(arm):
        raise BridgeInputError("joints", f"repeated joint names in {arm}")
    K = calibration.intrinsics
    return RemoteLayout(calibration.camera, (int(K.height), int(K.width)), arm, f"{gripper}.pos")


def feature_contract(layout: RemoteLayout, semantics: str) -> Tuple[Tuple[Any, ...], Any]:
    """LeRobot ``FeatureSpec``s of the observation features and of the action, exactly as
    ``lerobot.rollout.context._feature_spec`` builds the robot side's (kind, dtype, names), so admission matches."""
    from lerobot.inference import FeatureSpec

    h, w = layout.image_size
    features = (
        FeatureSpec(name=layout.image_key, shape=(h, w, 3), dtype="uint8", kind="rgb", semantics=semantics),
        FeatureSpec(
            name=STATE,
            shape=(len(layout.state_names),),
            dtype="float32",
            kind="tensor",
            names=tuple(layout.state_names),
            semantics=semantics,
        ),
    )
    action = FeatureSpec(
        name="action",
        shape=(len(layout.action_names),),
        dtype="float32",
        kind="tensor",
        names=tuple(layout.action_names),
        semantics=semantics,
    )
    return features, action


# -- observation -> Step, DELTA_EE chunk -> joint targets (numpy; no LeRobot) ----------------------------------


def observation_step(
    features: Any, layout: RemoteLayout, kinematics: Any, gripper: GripperMapping, step_index: int
) -> Tuple[StepInput, np.ndarray]:
    """The Step input of one LeRobot observation (``features``: name -> array, as the codec decoded them) and the
    measured arm joints (robot units). Raises :class:`BridgeInputError` naming the bad feature."""
    if layout.image_key not in features:
        raise BridgeInputError(layout.image_key, f"missing from the observation; it has {sorted(features)}")
    if STATE not in features:
        raise BridgeInputError(STATE, f"missing from the observation; it has {sorted(features)}")
    rgb = np.asarray(features[layout.image_key])
    h, w = layout.image_size
    if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
        raise BridgeInputError(layout.image_key, f"is {rgb.dtype} {rgb.shape}, expected uint8 {(h, w, 3)}")
    state = np.asarray(features[STATE], dtype=np.float64).reshape(-1)
    if state.shape != (len(layout.state_names),):
        raise BridgeInputError(STATE, f"has {state.shape[0]} values, expected {len(layout.state_names)}")
    if not np.isfinite(state).all():
        raise BridgeInputError(STATE, f"non-finite joint readings {state.tolist()}")
    q = state[: len(layout.joints)]
    grip = float(state[len(layout.joints)])
    inp = StepInput(
        int(step_index),
        rgb,
        ee_pose=kinematics.fk(q),
        gripper=gripper.state(grip),
        depth=None,  # LeRobot 0.7.1's protocol carries no depth map (module docstring)
        joint_positions=[float(v) for v in kinematics.to_radians(q)],
        timestamp=time.time(),
    )
    return inp, q


def joint_chunk(
    q_measured: Any,
    actions: Any,
    kinematics: Any,
    limits: SafetyLimits,
    gripper: GripperMapping,
    events: SafetyEvents,
    first_step: int = 0,
) -> np.ndarray:
    """Joint targets (float32 ``[n, joints + 1]``, robot units, the gripper last) for ``n`` DELTA_EE ``actions``
    executed in turn from ``q_measured``: action ``i`` moves the end effector from where target ``i - 1`` puts it
    (the measured pose for ``i = 0``), through the bridge's limits (Cartesian step, workspace box, inverse
    kinematics from the previous joints, joint step against them), so every target is within the limits of its
    predecessor and the first of the arm as measured. Clips are counted in ``events``."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 7 or not np.isfinite(a).all():
        raise BridgeInputError("actions", f"expected finite DELTA_EE actions [n, 7], got {a.shape}")
    q = np.asarray(q_measured, dtype=np.float64).reshape(-1)
    out = np.zeros((a.shape[0], q.shape[0] + 1), dtype=np.float32)
    for i, act in enumerate(a):
        step = first_step + i
        target = safe_target_pose(kinematics.fk(q), act, limits, events, step)
        q_ik, err = kinematics.ik(q, target)
        events.max_ik_error_m = max(events.max_ik_error_m, float(err))
        q = limit_joint_step(q, q_ik, limits.max_joint_step, events, step)
        out[i, :-1] = q
        out[i, -1] = gripper.command(float(act[6]))
    return out


# -- the runner LeRobot's SessionWorker drives -----------------------------------------------------------------


@dataclass
class _Episode:
    episode_id: str
    instruction: str
    task_version: int
    session: "StreamSession"
    executor: "ActionChunkExecutor"
    session_id: str
    steps: int = 0
    actions: int = 0
    events: SafetyEvents = field(default_factory=SafetyEvents)
    latencies_ms: List[float] = field(default_factory=list)
    started_at: float = field(default_factory=time.perf_counter)


class AtlasVLARunner:
    """Takes the place of LeRobot's ``PolicyRunner`` in ``SessionWorker`` (``capabilities``, ``predict``,
    ``reset``, ``query``), all called on the worker's one thread. One AtlasVLA episode per admitted session (and
    per task within it): started by the first observation after ``reset(full=True)``, ended by the next
    ``reset(full=True)`` (close, a later reset, the client gone) or a new task.

    ``client``: StartEpisode / EndEpisode (its timeout); ``step_client``: the step stream (its timeout is a step's
    deadline). ``execute_steps``: the actions of each 16-action chunk returned (LeRobot's execution_steps)."""

    def __init__(
        self,
        client: "PolicyClient",
        step_client: "PolicyClient",
        info: Any,
        calibration: CameraCalibration,
        kinematics: ArmKinematics,
        limits: SafetyLimits,
        gripper: GripperMapping,
        layout: RemoteLayout,
        *,
        fps: float,
        semantics: str,
        execute_steps: Optional[int] = None,
        seed: int = 0,
        robot_id: str = "",
        session_id: Callable[[], Optional[str]] = lambda: None,
    ) -> None:
        from lerobot.inference import ExecutionMode, PolicyCapabilities

        from atlasvla_client.executor import server_execute_steps

        if not (math.isfinite(fps) and fps > 0):
            raise BridgeInputError("fps", f"must be finite and > 0, got {fps}")
        names = list(info.action_space.dimension_names)
        if int(info.action_space.mode) != 1 or len(names) != 7:  # ACTION_MODE_DELTA_EE, dx dy dz drx dry drz g
            raise BridgeInputError("target", f"the service's actions are not DELTA_EE x 7: mode {info.action_space}")
        chunk = int(info.chunk_length)
        steps = server_execute_steps(info) if execute_steps is None else int(execute_steps)
        if not 1 <= steps <= chunk:
            raise BridgeInputError("execute_steps", f"must be in 1..{chunk} (the chunk length), got {steps}")
        if gripper.key != layout.gripper:
            raise BridgeInputError("gripper", f"mapping for {gripper.key!r}, the layout's gripper is {layout.gripper}")
        self._client, self._step_client, self.info = client, step_client, info
        self.calibration, self.kinematics, self.limits, self.gripper = calibration, kinematics, limits, gripper
        self.layout, self.seed, self.robot_id, self._session_id = layout, int(seed), robot_id, session_id
        self.execute_steps = steps
        features, action = feature_contract(layout, semantics)
        self.capabilities = PolicyCapabilities(
            modes=(ExecutionMode.CHUNK,),
            prediction_steps=chunk,
            execution_steps=steps,
            action_interval=1.0 / float(fps),
            features=features,
            action_feature=action,
            language=False,
            retains_session_state=True,
        )
        self._lock = threading.Lock()
        self._episode: Optional[_Episode] = None
        self.finished: List[Dict[str, Any]] = []  # every ended episode's summary, in order

    # -- the PolicyRunner surface ------------------------------------------------------------------

    def predict(
        self,
        observation: Any,
        *,
        mode: Any = None,
        inference_delay: int = 0,
        model_continuation: Any = None,
        canonical_continuation: Any = None,
        provenance: Any = None,
    ) -> Any:
        """One LeRobot observation -> one AtlasVLA Step -> an ActionChunk of ``execute_steps`` joint targets."""
        import torch
        from lerobot.inference import ActionChunk, ActionProvenance, ExecutionMode

        if mode is not None and ExecutionMode(mode) is not ExecutionMode.CHUNK:
            raise BridgeInputError("mode", f"only chunk execution is served, got {mode}")
        started = time.perf_counter()
        with self._lock:
            ep = self._episode_for(str(observation.task), int(observation.task_version))
            inp, q = observation_step(observation.features, self.layout, self.kinematics, self.gripper, ep.steps)
            prepared = time.perf_counter()
            reply = ep.session.step(inp)
            answered = time.perf_counter()
            ep.latencies_ms.append((answered - prepared) * 1e3)
            ep.executor.add_chunk(np.asarray(reply.action_steps), np.asarray(reply.actions, dtype=np.float64))
            delta = np.stack([ep.executor.action_for(ep.steps + i) for i in range(self.execute_steps)])
            targets = joint_chunk(q, delta, self.kinematics, self.limits, self.gripper, ep.events, ep.actions)
            ep.steps += 1
            ep.actions += len(targets)
        finished = time.perf_counter()
        return ActionChunk(
            model_actions=None,
            canonical_actions=torch.from_numpy(targets),
            provenance=provenance
            or ActionProvenance(
                capture_time=observation.capture_time,
                task=observation.task,
                task_version=observation.task_version,
                observation_id=observation.observation_id,
            ),
            execution_steps=len(targets),
            server_durations={
                "preprocessing": prepared - started,
                "policy": answered - prepared,
                "postprocessing": finished - answered,
            },
        )

    def reset(self, *, full: bool = True) -> None:
        """``full``: the session was opened, reset or closed: end the AtlasVLA episode (the next observation starts
        one). Not ``full`` (LeRobot's motion invalidation): nothing, the episode and its memories go on."""
        if full:
            with self._lock:
                self._end_episode("session opened, reset or closed")

    def query(self, observation: Any, *, kind: str, text: str) -> str:
        raise ValueError("AtlasVLA answers no text queries (the deployment advertises language=false)")

    def close(self) -> None:
        """End the episode still open (the process is stopping)."""
        with self._lock:
            self._end_episode("front end stopped")

    # -- episodes ----------------------------------------------------------------------------------

    def _episode_for(self, task: str, task_version: int) -> _Episode:
        from atlasvla_client.executor import ActionChunkExecutor

        ep = self._episode
        if ep is not None and (task != ep.instruction or task_version != ep.task_version):
            self._end_episode(f"new task (version {task_version})")
            ep = None
        if ep is not None:
            return ep
        if not task.strip():
            raise BridgeInputError("task", "the observation has no task: give lerobot-rollout --task")
        session_id = self._session_id() or ""
        robot_id = self.robot_id or f"lerobot-remote-{session_id[:12] or 'session'}"
        handle = self._client.start_episode(
            task,
            self.calibration.intrinsics.as_dict(),
            self.calibration.hand_to_camera,
            robot_id=robot_id,
            seed=self.seed,
        )
        executor = ActionChunkExecutor.for_server(self.info, "open_loop", open_loop_steps=self.execute_steps)
        stream = self._step_client.stream(str(handle.episode_id))
        ep = _Episode(str(handle.episode_id), task, task_version, stream, executor, session_id)
        self._episode = ep
        log.info("session %s: AtlasVLA episode %s started: %r", session_id, ep.episode_id, task)
        emit("episode_started", session=session_id, episode_id=ep.episode_id, instruction=task, robot_id=robot_id)
        return ep

    def _end_episode(self, reason: str) -> None:
        """Close the step stream and EndEpisode. A failure of either (e.g. the episode already expired on the
        service) is logged and reported in the ``episode_ended`` event, not raised: raised from ``reset``, LeRobot's
        SessionWorker would mark the whole deployment failed until a restart."""
        ep, self._episode = self._episode, None
        if ep is None:
            return
        errors: List[str] = []
        server_steps = -1
        try:
            ep.session.close()
        except AtlasVLAClientError as exc:
            log.exception("session %s: closing the step stream of %s failed", ep.session_id, ep.episode_id)
            errors.append(f"stream close: {type(exc).__name__}: {exc}")
        try:
            summary = self._client.end_episode(ep.episode_id, success=None)  # the protocol carries no outcome
            server_steps = int(getattr(summary, "steps", -1))
        except AtlasVLAClientError as exc:
            log.exception("session %s: EndEpisode of %s failed", ep.session_id, ep.episode_id)
            errors.append(f"EndEpisode: {type(exc).__name__}: {exc}")
        doc = {
            "session": ep.session_id,
            "episode_id": ep.episode_id,
            "reason": reason,
            "steps": ep.steps,
            "actions": ep.actions,
            "server_steps": server_steps,
            "latency_ms_max": round(max(ep.latencies_ms), 3) if ep.latencies_ms else None,
            "safety": ep.events.as_dict(),
            "wall_s": round(time.perf_counter() - ep.started_at, 3),
            "errors": errors,
        }
        self.finished.append(doc)
        log.info("session %s: AtlasVLA episode %s ended (%s)", ep.session_id, ep.episode_id, reason)
        emit("episode_ended", **doc)


# -- pickle-free: refuse what LeRobot's MessagePack codec cannot decode ----------------------------------------


def rejection(payload: bytes) -> Optional[str]:
    """None when ``payload`` decodes as a LeRobot remote-inference envelope (MessagePack, LeRobot's bounded codec),
    else why not, for the peer and the log."""
    from lerobot.transport import ProtocolError, decode_message

    try:
        decode_message(payload)
    except ProtocolError as exc:
        head = bytes(payload[:2])
        what = (
            "a Python pickle"
            if len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5
            else f"{len(payload)} bytes that are not a LeRobot MessagePack envelope"
        )
        return (
            f"refused {what} ({exc.code}: {exc}): this AtlasVLA front end accepts LeRobot remote-inference "
            "MessagePack envelopes only and never unpickles"
        )
    return None


class _CheckedQueryable:
    """A ``BoundedQueryable`` whose ``get`` answers undecodable queries itself, with an ``error`` envelope."""

    def __init__(self, inner: Any, key: str, on_reject: Callable[[str, str], None]) -> None:
        self._inner, self._key, self._on_reject = inner, key, on_reject

    def get(self, timeout: Optional[float] = 0) -> Any:
        from lerobot.transport import Envelope, ErrorCode, MessageType, encode_message

        while True:
            pending = self._inner.get(timeout)
            why = rejection(pending.payload)
            if why is None:
                return pending
            self._on_reject(self._key, why)
            body = {"code": str(ErrorCode.MALFORMED), "message": why}
            pending.reply(encode_message(Envelope(MessageType.ERROR, body=body)))
            timeout = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class _CheckedSubscriber:
    """A ``BoundedSubscriber`` of raw payloads whose ``get`` logs and drops undecodable ones."""

    def __init__(self, inner: Any, key: str, on_reject: Callable[[str, str], None]) -> None:
        self._inner, self._key, self._on_reject = inner, key, on_reject

    def get(self, timeout: Optional[float] = 0) -> Any:
        while True:
            payload = self._inner.get(timeout)
            why = rejection(payload)
            if why is None:
                return payload
            self._on_reject(self._key, why)
            timeout = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class CheckedTransport:
    """LeRobot's ``ZenohTransport`` with every query endpoint and data subscription behind :func:`rejection`
    (liveliness channels carry no payload). ``rejected``: how many payloads were refused."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.rejected = 0

    def _reject(self, key: str, why: str) -> None:
        self.rejected += 1
        log.warning("%s: %s", key, why)
        emit("rejected", key=key, reason=why)

    def declare_queryable(self, key: str, capacity: int = 8, reply_timeout: float = 30.0) -> Any:
        return _CheckedQueryable(self._inner.declare_queryable(key, capacity, reply_timeout), key, self._reject)

    def subscribe(self, key: str, capacity: int = 2) -> Any:
        return _CheckedSubscriber(self._inner.subscribe(key, capacity), key, self._reject)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


# -- the process -----------------------------------------------------------------------------------------------


def _artifact_identity(info: Any, calibration: CameraCalibration, urdf: str, layout: RemoteLayout, extra: Any) -> str:
    """What a robot may pin with ``--inference.expected_artifact``: the checkpoint and everything that turns its
    actions into joint targets (calibration, URDF contents, layout, limits, chunk settings)."""
    digest = hashlib.sha256()
    with open(urdf, "rb") as f:
        digest.update(f.read())
    doc = {
        "checkpoint": str(info.checkpoint_id),
        "calibration": calibration.to_json(),
        "layout": [layout.camera, list(layout.image_size), layout.joints, layout.gripper],
        "settings": extra,
    }
    digest.update(json.dumps(doc, sort_keys=True, default=str).encode())
    return "atlasvla:sha256:" + digest.hexdigest()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m atlasvla_client.envs.lerobot.remote",
        description="Serve the AtlasVLA policy service to lerobot-rollout --inference.type=remote (LeRobot 0.7.1).",
    )
    ap.add_argument("--target", required=True, help="policy service address, host:port")
    ap.add_argument("--calibration", required=True, help="the wrist camera's calibration JSON (docs/lerobot.md)")
    ap.add_argument("--urdf", required=True, help="the arm's URDF (forward / inverse kinematics)")
    add_arm_options(ap, joints_default="the URDF chain to the calibration's ee_frame")
    add_safety_options(ap)
    ap.add_argument("--fps", type=float, default=10.0, help="the action rate; lerobot-rollout --fps must match (10)")
    ap.add_argument("--execute-steps", type=int, default=None, help="actions per chunk (ServerInfo.execute_steps)")
    ap.add_argument("--seed", type=int, default=0, help="the service's action-noise seed (0)")
    ap.add_argument("--robot-id", default="", help="robot id sent to the service (default: from the session)")
    ap.add_argument("--step-deadline", type=float, default=2.0, help="seconds one Step may take (2)")
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds GetServerInfo/Start/EndEpisode may take")
    ap.add_argument("--token", default=None, help="bearer token of the service")
    ap.add_argument("--tls-root-cert", default=None, help="PEM file of the service's CA (enables TLS)")
    ap.add_argument(
        "--resize-to-model",
        action="store_true",
        help="resize frames to the model's input size before sending (the service's filters): less to send and decode",
    )
    ap.add_argument("--deployment", default=DEFAULT_DEPLOYMENT, help="--inference.deployment (atlasvla)")
    ap.add_argument("--semantics", default=DEFAULT_SEMANTICS, help=f"--inference.semantics ({DEFAULT_SEMANTICS})")
    ap.add_argument("--listen", action="append", default=None, help=f"Zenoh listen endpoint ({DEFAULT_LISTEN})")
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to (a router)")
    ap.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer", help="peer (default) or client")
    ap.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 file (TLS, ACLs; endpoints set here win)")
    ap.add_argument("--action-deadline", type=float, default=5.0, help="LeRobot's execution.action_deadline_s (5)")
    ap.add_argument("--idle-timeout", type=float, default=10.0, help="seconds an absent robot keeps its session")
    ap.add_argument("--max-sessions", type=int, default=0, help="stop after this many sessions closed (0: never)")
    return ap


def _positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise BridgeInputError(name, f"must be finite and > 0, got {value}")
    return float(value)


def _serve(args: argparse.Namespace) -> int:
    from .calibration import load_calibration

    for name in ("fps", "step_deadline", "timeout", "action_deadline", "idle_timeout"):
        _positive(name, getattr(args, name))
    if args.max_sessions < 0:
        raise BridgeInputError("max_sessions", f"must be >= 0, got {args.max_sessions}")
    limits = safety_limits(args)
    calibration = load_calibration(args.calibration)
    joints = chain_joints(args.urdf, calibration, args.joints)
    layout = remote_layout(calibration, joints, args.gripper)
    gripper = GripperMapping(layout.gripper, args.gripper_open, args.gripper_closed)
    listen = args.listen if args.listen is not None else ([] if args.connect else [DEFAULT_LISTEN])

    # LeRobot (and with it torch, zenoh) from here on
    from lerobot.remote_inference import PolicyServer, SessionWorker
    from lerobot.transport import ZenohConfig, ZenohTransport

    from atlasvla_client.client import PolicyClient

    zenoh_config = ZenohConfig(
        mode=args.zenoh_mode,
        connect_endpoints=list(args.connect),
        listen_endpoints=listen,
        config_file=args.zenoh_config,
    )
    try:
        zenoh_config.validate()
    except ValueError as exc:
        raise BridgeInputError("zenoh", str(exc)) from exc
    kin = arm_kinematics(args, args.urdf, calibration, joints)
    kw = client_options(args)
    with PolicyClient(args.target, timeout_s=args.timeout, **kw) as client:
        with PolicyClient(args.target, timeout_s=args.step_deadline, **kw) as step_client:
            info = client.server_info()  # the service answers before any robot is admitted
            holder: Dict[str, Any] = {}
            runner = AtlasVLARunner(
                client,
                step_client,
                info,
                calibration,
                kin,
                limits,
                gripper,
                layout,
                fps=args.fps,
                semantics=args.semantics,
                execute_steps=args.execute_steps,
                seed=args.seed,
                robot_id=args.robot_id,
                session_id=lambda: holder["worker"].session_id if "worker" in holder else None,
            )
            settings: Dict[str, Any] = {"limits": limits.as_dict(), "gripper": [gripper.open_pos, gripper.closed_pos]}
            settings.update(fps=args.fps, execute_steps=runner.execute_steps, units=args.joint_units)
            identity = _artifact_identity(info, calibration, args.urdf, layout, settings)
            worker = SessionWorker(
                runner,  # duck-typed: LeRobot's PolicyRunner surface (AtlasVLARunner's docstring)
                deployment=args.deployment,
                artifact_identity=identity,
                semantics=args.semantics,
                action_deadline_s=args.action_deadline,
                idle_timeout_s=args.idle_timeout,
            )
            holder["worker"] = worker
            transport = CheckedTransport(ZenohTransport(zenoh_config))
            server = PolicyServer(worker, transport)  # CheckedTransport: a ZenohTransport in all but its checks
            watcher = threading.Thread(
                target=_watch_sessions, args=(worker, server, args.max_sessions), name="sessions", daemon=True
            )
            handlers = {
                sig: signal.signal(sig, lambda signum, _: server.stop(reason=signal.Signals(signum).name))
                for sig in (signal.SIGTERM, signal.SIGINT)
            }
            emit(
                "ready",
                deployment=args.deployment,
                instance=worker.instance_id,
                listen=listen,
                connect=list(args.connect),
                semantics=args.semantics,
                artifact_identity=identity,
                target=args.target,
                execute_steps=runner.execute_steps,
                state_names=layout.state_names,
                camera=layout.image_key,
            )
            watcher.start()
            try:
                server.serve()
            finally:
                for sig, handler in handlers.items():
                    signal.signal(sig, handler)
                runner.close()
            emit("stopped", episodes=len(runner.finished), rejected=transport.rejected)
    return EXIT_OK


def _watch_sessions(worker: Any, server: Any, max_sessions: int) -> None:
    """Log each admitted session and its release; stop the server after ``max_sessions`` releases (0: never)."""
    current: Optional[str] = None
    closed = 0
    while True:
        session = worker.session_id
        if session != current:
            if current is not None:
                closed += 1
                emit("session_closed", session=current)
            if session is not None:
                emit("session_opened", session=session)
            current = session
            if max_sessions and closed >= max_sessions:
                server.stop(reason=f"{closed} session(s) closed (--max-sessions)")
                return
        time.sleep(0.05)


def main(argv: Optional[Sequence[str]] = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return _serve(args)
    except BridgeInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (AtlasVLAClientError, OSError, ValueError, RuntimeError) as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
