from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    DTYPE_UINT8: _ClassVar[DType]
    DTYPE_UINT16: _ClassVar[DType]
    DTYPE_INT32: _ClassVar[DType]
    DTYPE_INT64: _ClassVar[DType]
    DTYPE_FLOAT32: _ClassVar[DType]
    DTYPE_FLOAT64: _ClassVar[DType]

class ActionMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ACTION_MODE_UNSPECIFIED: _ClassVar[ActionMode]
    ACTION_MODE_DELTA_EE: _ClassVar[ActionMode]
    ACTION_MODE_ABSOLUTE_EE: _ClassVar[ActionMode]
DTYPE_UNSPECIFIED: DType
DTYPE_UINT8: DType
DTYPE_UINT16: DType
DTYPE_INT32: DType
DTYPE_INT64: DType
DTYPE_FLOAT32: DType
DTYPE_FLOAT64: DType
ACTION_MODE_UNSPECIFIED: ActionMode
ACTION_MODE_DELTA_EE: ActionMode
ACTION_MODE_ABSOLUTE_EE: ActionMode

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: DType
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[_Union[DType, str]] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Matrix4x4(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class Intrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("jpeg", "png", "raw")
    JPEG_FIELD_NUMBER: _ClassVar[int]
    PNG_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    jpeg: bytes
    png: bytes
    raw: Tensor
    def __init__(self, jpeg: _Optional[bytes] = ..., png: _Optional[bytes] = ..., raw: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class Proprio(_message.Message):
    __slots__ = ("ee_pose", "gripper", "joint_positions")
    EE_POSE_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    JOINT_POSITIONS_FIELD_NUMBER: _ClassVar[int]
    ee_pose: Matrix4x4
    gripper: float
    joint_positions: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, ee_pose: _Optional[_Union[Matrix4x4, _Mapping]] = ..., gripper: _Optional[float] = ..., joint_positions: _Optional[_Iterable[float]] = ...) -> None: ...

class ActionSpace(_message.Message):
    __slots__ = ("dimension_names", "mode", "frame", "rotation", "gripper_convention", "low", "high")
    DIMENSION_NAMES_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_CONVENTION_FIELD_NUMBER: _ClassVar[int]
    LOW_FIELD_NUMBER: _ClassVar[int]
    HIGH_FIELD_NUMBER: _ClassVar[int]
    dimension_names: _containers.RepeatedScalarFieldContainer[str]
    mode: ActionMode
    frame: str
    rotation: str
    gripper_convention: str
    low: _containers.RepeatedScalarFieldContainer[float]
    high: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, dimension_names: _Optional[_Iterable[str]] = ..., mode: _Optional[_Union[ActionMode, str]] = ..., frame: _Optional[str] = ..., rotation: _Optional[str] = ..., gripper_convention: _Optional[str] = ..., low: _Optional[_Iterable[float]] = ..., high: _Optional[_Iterable[float]] = ...) -> None: ...

class GetServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("server_version", "preset", "checkpoint_id", "action_space", "chunk_length", "image_height", "image_width", "max_episodes", "max_message_bytes", "image_encodings", "uses_sensor_depth", "world_capacity", "voxel_size", "ego_capacity", "ddim_steps", "cfg_scale", "ablations", "execute_steps", "noise_scale", "runtime", "precision")
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_ID_FIELD_NUMBER: _ClassVar[int]
    ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    CHUNK_LENGTH_FIELD_NUMBER: _ClassVar[int]
    IMAGE_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    IMAGE_WIDTH_FIELD_NUMBER: _ClassVar[int]
    MAX_EPISODES_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ENCODINGS_FIELD_NUMBER: _ClassVar[int]
    USES_SENSOR_DEPTH_FIELD_NUMBER: _ClassVar[int]
    WORLD_CAPACITY_FIELD_NUMBER: _ClassVar[int]
    VOXEL_SIZE_FIELD_NUMBER: _ClassVar[int]
    EGO_CAPACITY_FIELD_NUMBER: _ClassVar[int]
    DDIM_STEPS_FIELD_NUMBER: _ClassVar[int]
    CFG_SCALE_FIELD_NUMBER: _ClassVar[int]
    ABLATIONS_FIELD_NUMBER: _ClassVar[int]
    EXECUTE_STEPS_FIELD_NUMBER: _ClassVar[int]
    NOISE_SCALE_FIELD_NUMBER: _ClassVar[int]
    RUNTIME_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    server_version: str
    preset: str
    checkpoint_id: str
    action_space: ActionSpace
    chunk_length: int
    image_height: int
    image_width: int
    max_episodes: int
    max_message_bytes: int
    image_encodings: _containers.RepeatedScalarFieldContainer[str]
    uses_sensor_depth: bool
    world_capacity: int
    voxel_size: float
    ego_capacity: int
    ddim_steps: int
    cfg_scale: float
    ablations: _containers.RepeatedScalarFieldContainer[str]
    execute_steps: int
    noise_scale: float
    runtime: str
    precision: str
    def __init__(self, server_version: _Optional[str] = ..., preset: _Optional[str] = ..., checkpoint_id: _Optional[str] = ..., action_space: _Optional[_Union[ActionSpace, _Mapping]] = ..., chunk_length: _Optional[int] = ..., image_height: _Optional[int] = ..., image_width: _Optional[int] = ..., max_episodes: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., image_encodings: _Optional[_Iterable[str]] = ..., uses_sensor_depth: _Optional[bool] = ..., world_capacity: _Optional[int] = ..., voxel_size: _Optional[float] = ..., ego_capacity: _Optional[int] = ..., ddim_steps: _Optional[int] = ..., cfg_scale: _Optional[float] = ..., ablations: _Optional[_Iterable[str]] = ..., execute_steps: _Optional[int] = ..., noise_scale: _Optional[float] = ..., runtime: _Optional[str] = ..., precision: _Optional[str] = ...) -> None: ...

class StartEpisodeRequest(_message.Message):
    __slots__ = ("instruction", "intrinsics", "hand_to_camera", "robot_id", "seed")
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    HAND_TO_CAMERA_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    instruction: str
    intrinsics: Intrinsics
    hand_to_camera: Matrix4x4
    robot_id: str
    seed: int
    def __init__(self, instruction: _Optional[str] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., hand_to_camera: _Optional[_Union[Matrix4x4, _Mapping]] = ..., robot_id: _Optional[str] = ..., seed: _Optional[int] = ...) -> None: ...

class StartEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "server", "idle_timeout_s")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SERVER_FIELD_NUMBER: _ClassVar[int]
    IDLE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    server: ServerInfo
    idle_timeout_s: float
    def __init__(self, episode_id: _Optional[str] = ..., server: _Optional[_Union[ServerInfo, _Mapping]] = ..., idle_timeout_s: _Optional[float] = ...) -> None: ...

class StepRequest(_message.Message):
    __slots__ = ("episode_id", "step_index", "wrist_rgb", "depth", "proprio", "timestamp", "memory_only")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    WRIST_RGB_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    PROPRIO_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    MEMORY_ONLY_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step_index: int
    wrist_rgb: Image
    depth: Tensor
    proprio: Proprio
    timestamp: float
    memory_only: bool
    def __init__(self, episode_id: _Optional[str] = ..., step_index: _Optional[int] = ..., wrist_rgb: _Optional[_Union[Image, _Mapping]] = ..., depth: _Optional[_Union[Tensor, _Mapping]] = ..., proprio: _Optional[_Union[Proprio, _Mapping]] = ..., timestamp: _Optional[float] = ..., memory_only: _Optional[bool] = ...) -> None: ...

class Action(_message.Message):
    __slots__ = ("step_index", "values")
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    step_index: int
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, step_index: _Optional[int] = ..., values: _Optional[_Iterable[float]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "preprocess_ms", "model_ms", "total_ms", "batch_size")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    PREPROCESS_MS_FIELD_NUMBER: _ClassVar[int]
    MODEL_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    preprocess_ms: float
    model_ms: float
    total_ms: float
    batch_size: int
    def __init__(self, queue_ms: _Optional[float] = ..., preprocess_ms: _Optional[float] = ..., model_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., batch_size: _Optional[int] = ...) -> None: ...

class MemoryStats(_message.Message):
    __slots__ = ("world_tokens", "world_capacity", "world_anchored", "ego_entries", "ego_capacity")
    WORLD_TOKENS_FIELD_NUMBER: _ClassVar[int]
    WORLD_CAPACITY_FIELD_NUMBER: _ClassVar[int]
    WORLD_ANCHORED_FIELD_NUMBER: _ClassVar[int]
    EGO_ENTRIES_FIELD_NUMBER: _ClassVar[int]
    EGO_CAPACITY_FIELD_NUMBER: _ClassVar[int]
    world_tokens: int
    world_capacity: int
    world_anchored: int
    ego_entries: int
    ego_capacity: int
    def __init__(self, world_tokens: _Optional[int] = ..., world_capacity: _Optional[int] = ..., world_anchored: _Optional[int] = ..., ego_entries: _Optional[int] = ..., ego_capacity: _Optional[int] = ...) -> None: ...

class StepResponse(_message.Message):
    __slots__ = ("episode_id", "step_index", "actions", "timing", "memory", "replayed")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    MEMORY_FIELD_NUMBER: _ClassVar[int]
    REPLAYED_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step_index: int
    actions: _containers.RepeatedCompositeFieldContainer[Action]
    timing: Timing
    memory: MemoryStats
    replayed: bool
    def __init__(self, episode_id: _Optional[str] = ..., step_index: _Optional[int] = ..., actions: _Optional[_Iterable[_Union[Action, _Mapping]]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., memory: _Optional[_Union[MemoryStats, _Mapping]] = ..., replayed: _Optional[bool] = ...) -> None: ...

class LatencySummary(_message.Message):
    __slots__ = ("p50_ms", "p90_ms", "p99_ms", "mean_ms", "max_ms")
    P50_MS_FIELD_NUMBER: _ClassVar[int]
    P90_MS_FIELD_NUMBER: _ClassVar[int]
    P99_MS_FIELD_NUMBER: _ClassVar[int]
    MEAN_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_MS_FIELD_NUMBER: _ClassVar[int]
    p50_ms: float
    p90_ms: float
    p99_ms: float
    mean_ms: float
    max_ms: float
    def __init__(self, p50_ms: _Optional[float] = ..., p90_ms: _Optional[float] = ..., p99_ms: _Optional[float] = ..., mean_ms: _Optional[float] = ..., max_ms: _Optional[float] = ...) -> None: ...

class EndEpisodeRequest(_message.Message):
    __slots__ = ("episode_id", "success")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    success: bool
    def __init__(self, episode_id: _Optional[str] = ..., success: _Optional[bool] = ...) -> None: ...

class EndEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "steps", "duration_s", "latency", "success")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    LATENCY_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    steps: int
    duration_s: float
    latency: LatencySummary
    success: bool
    def __init__(self, episode_id: _Optional[str] = ..., steps: _Optional[int] = ..., duration_s: _Optional[float] = ..., latency: _Optional[_Union[LatencySummary, _Mapping]] = ..., success: _Optional[bool] = ...) -> None: ...

class GetWorldStateRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class WorldState(_message.Message):
    __slots__ = ("episode_id", "voxel_size", "step_index", "centers", "weights", "last_seen", "anchored", "capacity", "centroids")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    VOXEL_SIZE_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    CENTERS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    LAST_SEEN_FIELD_NUMBER: _ClassVar[int]
    ANCHORED_FIELD_NUMBER: _ClassVar[int]
    CAPACITY_FIELD_NUMBER: _ClassVar[int]
    CENTROIDS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    voxel_size: float
    step_index: int
    centers: Tensor
    weights: Tensor
    last_seen: Tensor
    anchored: Tensor
    capacity: int
    centroids: Tensor
    def __init__(self, episode_id: _Optional[str] = ..., voxel_size: _Optional[float] = ..., step_index: _Optional[int] = ..., centers: _Optional[_Union[Tensor, _Mapping]] = ..., weights: _Optional[_Union[Tensor, _Mapping]] = ..., last_seen: _Optional[_Union[Tensor, _Mapping]] = ..., anchored: _Optional[_Union[Tensor, _Mapping]] = ..., capacity: _Optional[int] = ..., centroids: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
