import datetime

from google.protobuf import timestamp_pb2 as _timestamp_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Pose2D(_message.Message):
    __slots__ = ("x", "y", "yaw")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    yaw: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., yaw: _Optional[float] = ...) -> None: ...

class Bounds(_message.Message):
    __slots__ = ("min_x", "min_y", "min_z", "max_x", "max_y", "max_z")
    MIN_X_FIELD_NUMBER: _ClassVar[int]
    MIN_Y_FIELD_NUMBER: _ClassVar[int]
    MIN_Z_FIELD_NUMBER: _ClassVar[int]
    MAX_X_FIELD_NUMBER: _ClassVar[int]
    MAX_Y_FIELD_NUMBER: _ClassVar[int]
    MAX_Z_FIELD_NUMBER: _ClassVar[int]
    min_x: float
    min_y: float
    min_z: float
    max_x: float
    max_y: float
    max_z: float
    def __init__(self, min_x: _Optional[float] = ..., min_y: _Optional[float] = ..., min_z: _Optional[float] = ..., max_x: _Optional[float] = ..., max_y: _Optional[float] = ..., max_z: _Optional[float] = ...) -> None: ...

class Room(_message.Message):
    __slots__ = ("name", "polygon_xy", "area_m2", "explorable")
    NAME_FIELD_NUMBER: _ClassVar[int]
    POLYGON_XY_FIELD_NUMBER: _ClassVar[int]
    AREA_M2_FIELD_NUMBER: _ClassVar[int]
    EXPLORABLE_FIELD_NUMBER: _ClassVar[int]
    name: str
    polygon_xy: _containers.RepeatedScalarFieldContainer[float]
    area_m2: float
    explorable: bool
    def __init__(self, name: _Optional[str] = ..., polygon_xy: _Optional[_Iterable[float]] = ..., area_m2: _Optional[float] = ..., explorable: _Optional[bool] = ...) -> None: ...

class SceneInfo(_message.Message):
    __slots__ = ("timestamp", "name", "seed", "area_m2", "rooms", "bounds", "num_triangles", "extra_json")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    AREA_M2_FIELD_NUMBER: _ClassVar[int]
    ROOMS_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_FIELD_NUMBER: _ClassVar[int]
    NUM_TRIANGLES_FIELD_NUMBER: _ClassVar[int]
    EXTRA_JSON_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    name: str
    seed: int
    area_m2: float
    rooms: _containers.RepeatedCompositeFieldContainer[Room]
    bounds: Bounds
    num_triangles: int
    extra_json: str
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., name: _Optional[str] = ..., seed: _Optional[int] = ..., area_m2: _Optional[float] = ..., rooms: _Optional[_Iterable[_Union[Room, _Mapping]]] = ..., bounds: _Optional[_Union[Bounds, _Mapping]] = ..., num_triangles: _Optional[int] = ..., extra_json: _Optional[str] = ...) -> None: ...

class RobotState(_message.Message):
    __slots__ = ("timestamp", "step", "pose_gt", "odom", "v", "w", "segment")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    POSE_GT_FIELD_NUMBER: _ClassVar[int]
    ODOM_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    step: int
    pose_gt: Pose2D
    odom: Pose2D
    v: float
    w: float
    segment: int
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., step: _Optional[int] = ..., pose_gt: _Optional[_Union[Pose2D, _Mapping]] = ..., odom: _Optional[_Union[Pose2D, _Mapping]] = ..., v: _Optional[float] = ..., w: _Optional[float] = ..., segment: _Optional[int] = ...) -> None: ...

class Episode(_message.Message):
    __slots__ = ("timestamp", "index", "start", "goal", "geodesic_m", "euclidean_m")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    GEODESIC_M_FIELD_NUMBER: _ClassVar[int]
    EUCLIDEAN_M_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    index: int
    start: Pose2D
    goal: Pose2D
    geodesic_m: float
    euclidean_m: float
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., index: _Optional[int] = ..., start: _Optional[_Union[Pose2D, _Mapping]] = ..., goal: _Optional[_Union[Pose2D, _Mapping]] = ..., geodesic_m: _Optional[float] = ..., euclidean_m: _Optional[float] = ...) -> None: ...

class SfmStats(_message.Message):
    __slots__ = ("timestamp", "num_images", "num_registered", "num_points", "mean_reprojection_error_px", "scale", "sim3_rowmajor_3x4", "odometry_rmse_m", "pairing", "mapper", "ate_m", "rotation_error_deg", "scale_error_rel", "gt_sim3_rowmajor_3x4", "registered_fraction")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    NUM_IMAGES_FIELD_NUMBER: _ClassVar[int]
    NUM_REGISTERED_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    MEAN_REPROJECTION_ERROR_PX_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    SIM3_ROWMAJOR_3X4_FIELD_NUMBER: _ClassVar[int]
    ODOMETRY_RMSE_M_FIELD_NUMBER: _ClassVar[int]
    PAIRING_FIELD_NUMBER: _ClassVar[int]
    MAPPER_FIELD_NUMBER: _ClassVar[int]
    ATE_M_FIELD_NUMBER: _ClassVar[int]
    ROTATION_ERROR_DEG_FIELD_NUMBER: _ClassVar[int]
    SCALE_ERROR_REL_FIELD_NUMBER: _ClassVar[int]
    GT_SIM3_ROWMAJOR_3X4_FIELD_NUMBER: _ClassVar[int]
    REGISTERED_FRACTION_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    num_images: int
    num_registered: int
    num_points: int
    mean_reprojection_error_px: float
    scale: float
    sim3_rowmajor_3x4: _containers.RepeatedScalarFieldContainer[float]
    odometry_rmse_m: float
    pairing: str
    mapper: str
    ate_m: float
    rotation_error_deg: float
    scale_error_rel: float
    gt_sim3_rowmajor_3x4: _containers.RepeatedScalarFieldContainer[float]
    registered_fraction: float
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., num_images: _Optional[int] = ..., num_registered: _Optional[int] = ..., num_points: _Optional[int] = ..., mean_reprojection_error_px: _Optional[float] = ..., scale: _Optional[float] = ..., sim3_rowmajor_3x4: _Optional[_Iterable[float]] = ..., odometry_rmse_m: _Optional[float] = ..., pairing: _Optional[str] = ..., mapper: _Optional[str] = ..., ate_m: _Optional[float] = ..., rotation_error_deg: _Optional[float] = ..., scale_error_rel: _Optional[float] = ..., gt_sim3_rowmajor_3x4: _Optional[_Iterable[float]] = ..., registered_fraction: _Optional[float] = ...) -> None: ...

class Scalars(_message.Message):
    __slots__ = ("timestamp", "step", "values")
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    step: int
    values: _containers.ScalarMap[str, float]
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., step: _Optional[int] = ..., values: _Optional[_Mapping[str, float]] = ...) -> None: ...

class SplatInfo(_message.Message):
    __slots__ = ("timestamp", "num_gaussians", "sh_degree", "ply_sha256", "ply_bytes", "compact_bytes", "iterations", "heldout_psnr", "heldout_ssim", "heldout_perceptual", "backend")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    NUM_GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    SH_DEGREE_FIELD_NUMBER: _ClassVar[int]
    PLY_SHA256_FIELD_NUMBER: _ClassVar[int]
    PLY_BYTES_FIELD_NUMBER: _ClassVar[int]
    COMPACT_BYTES_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_PSNR_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_SSIM_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_PERCEPTUAL_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    num_gaussians: int
    sh_degree: int
    ply_sha256: str
    ply_bytes: int
    compact_bytes: int
    iterations: int
    heldout_psnr: float
    heldout_ssim: float
    heldout_perceptual: float
    backend: str
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., num_gaussians: _Optional[int] = ..., sh_degree: _Optional[int] = ..., ply_sha256: _Optional[str] = ..., ply_bytes: _Optional[int] = ..., compact_bytes: _Optional[int] = ..., iterations: _Optional[int] = ..., heldout_psnr: _Optional[float] = ..., heldout_ssim: _Optional[float] = ..., heldout_perceptual: _Optional[float] = ..., backend: _Optional[str] = ...) -> None: ...

class PoseEstimate(_message.Message):
    __slots__ = ("timestamp", "episode", "role", "estimate", "truth", "loss", "confidence", "position_error_m", "yaw_error_deg", "trials", "pe_success", "ambiguous")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    ESTIMATE_FIELD_NUMBER: _ClassVar[int]
    TRUTH_FIELD_NUMBER: _ClassVar[int]
    LOSS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    POSITION_ERROR_M_FIELD_NUMBER: _ClassVar[int]
    YAW_ERROR_DEG_FIELD_NUMBER: _ClassVar[int]
    TRIALS_FIELD_NUMBER: _ClassVar[int]
    PE_SUCCESS_FIELD_NUMBER: _ClassVar[int]
    AMBIGUOUS_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    episode: int
    role: str
    estimate: Pose2D
    truth: Pose2D
    loss: float
    confidence: float
    position_error_m: float
    yaw_error_deg: float
    trials: int
    pe_success: bool
    ambiguous: bool
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., episode: _Optional[int] = ..., role: _Optional[str] = ..., estimate: _Optional[_Union[Pose2D, _Mapping]] = ..., truth: _Optional[_Union[Pose2D, _Mapping]] = ..., loss: _Optional[float] = ..., confidence: _Optional[float] = ..., position_error_m: _Optional[float] = ..., yaw_error_deg: _Optional[float] = ..., trials: _Optional[int] = ..., pe_success: _Optional[bool] = ..., ambiguous: _Optional[bool] = ...) -> None: ...

class Plan(_message.Message):
    __slots__ = ("timestamp", "episode", "poses", "length_m", "ok", "reason", "method")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    POSES_FIELD_NUMBER: _ClassVar[int]
    LENGTH_M_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    episode: int
    poses: _containers.RepeatedCompositeFieldContainer[Pose2D]
    length_m: float
    ok: bool
    reason: str
    method: str
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., episode: _Optional[int] = ..., poses: _Optional[_Iterable[_Union[Pose2D, _Mapping]]] = ..., length_m: _Optional[float] = ..., ok: _Optional[bool] = ..., reason: _Optional[str] = ..., method: _Optional[str] = ...) -> None: ...

class Graph(_message.Message):
    __slots__ = ("timestamp", "nodes", "edge_from", "edge_to", "edge_weight", "threshold")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    EDGE_FROM_FIELD_NUMBER: _ClassVar[int]
    EDGE_TO_FIELD_NUMBER: _ClassVar[int]
    EDGE_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    nodes: _containers.RepeatedScalarFieldContainer[int]
    edge_from: _containers.RepeatedScalarFieldContainer[int]
    edge_to: _containers.RepeatedScalarFieldContainer[int]
    edge_weight: _containers.RepeatedScalarFieldContainer[float]
    threshold: float
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., nodes: _Optional[_Iterable[int]] = ..., edge_from: _Optional[_Iterable[int]] = ..., edge_to: _Optional[_Iterable[int]] = ..., edge_weight: _Optional[_Iterable[float]] = ..., threshold: _Optional[float] = ...) -> None: ...

class RolloutStep(_message.Message):
    __slots__ = ("timestamp", "episode", "step", "pose_gt", "odom", "v", "w", "waypoints", "closest_node", "subgoal", "distances", "reached", "lost")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    POSE_GT_FIELD_NUMBER: _ClassVar[int]
    ODOM_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    WAYPOINTS_FIELD_NUMBER: _ClassVar[int]
    CLOSEST_NODE_FIELD_NUMBER: _ClassVar[int]
    SUBGOAL_FIELD_NUMBER: _ClassVar[int]
    DISTANCES_FIELD_NUMBER: _ClassVar[int]
    REACHED_FIELD_NUMBER: _ClassVar[int]
    LOST_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    episode: int
    step: int
    pose_gt: Pose2D
    odom: Pose2D
    v: float
    w: float
    waypoints: _containers.RepeatedScalarFieldContainer[float]
    closest_node: int
    subgoal: int
    distances: _containers.RepeatedScalarFieldContainer[float]
    reached: bool
    lost: bool
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., episode: _Optional[int] = ..., step: _Optional[int] = ..., pose_gt: _Optional[_Union[Pose2D, _Mapping]] = ..., odom: _Optional[_Union[Pose2D, _Mapping]] = ..., v: _Optional[float] = ..., w: _Optional[float] = ..., waypoints: _Optional[_Iterable[float]] = ..., closest_node: _Optional[int] = ..., subgoal: _Optional[int] = ..., distances: _Optional[_Iterable[float]] = ..., reached: _Optional[bool] = ..., lost: _Optional[bool] = ...) -> None: ...

class RolloutOutcome(_message.Message):
    __slots__ = ("timestamp", "episode", "method", "success", "steps", "path_length_m", "geodesic_m", "final_distance_m", "spl", "reason", "sim_time_s", "min_distance_m", "final_pose")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    PATH_LENGTH_M_FIELD_NUMBER: _ClassVar[int]
    GEODESIC_M_FIELD_NUMBER: _ClassVar[int]
    FINAL_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    SPL_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    MIN_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    FINAL_POSE_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    episode: int
    method: str
    success: bool
    steps: int
    path_length_m: float
    geodesic_m: float
    final_distance_m: float
    spl: float
    reason: str
    sim_time_s: float
    min_distance_m: float
    final_pose: Pose2D
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., episode: _Optional[int] = ..., method: _Optional[str] = ..., success: _Optional[bool] = ..., steps: _Optional[int] = ..., path_length_m: _Optional[float] = ..., geodesic_m: _Optional[float] = ..., final_distance_m: _Optional[float] = ..., spl: _Optional[float] = ..., reason: _Optional[str] = ..., sim_time_s: _Optional[float] = ..., min_distance_m: _Optional[float] = ..., final_pose: _Optional[_Union[Pose2D, _Mapping]] = ...) -> None: ...

class EvaluationRow(_message.Message):
    __slots__ = ("timestamp", "env", "db_size", "method", "episode", "success", "spl", "pe_success", "vf_success", "path_length_m", "steps", "sim_time_s", "storage_bytes", "final_distance_m", "reason", "min_distance_m")
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    ENV_FIELD_NUMBER: _ClassVar[int]
    DB_SIZE_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    SPL_FIELD_NUMBER: _ClassVar[int]
    PE_SUCCESS_FIELD_NUMBER: _ClassVar[int]
    VF_SUCCESS_FIELD_NUMBER: _ClassVar[int]
    PATH_LENGTH_M_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    STORAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    FINAL_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    MIN_DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    timestamp: _timestamp_pb2.Timestamp
    env: str
    db_size: int
    method: str
    episode: int
    success: bool
    spl: float
    pe_success: bool
    vf_success: bool
    path_length_m: float
    steps: int
    sim_time_s: float
    storage_bytes: int
    final_distance_m: float
    reason: str
    min_distance_m: float
    def __init__(self, timestamp: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., env: _Optional[str] = ..., db_size: _Optional[int] = ..., method: _Optional[str] = ..., episode: _Optional[int] = ..., success: _Optional[bool] = ..., spl: _Optional[float] = ..., pe_success: _Optional[bool] = ..., vf_success: _Optional[bool] = ..., path_length_m: _Optional[float] = ..., steps: _Optional[int] = ..., sim_time_s: _Optional[float] = ..., storage_bytes: _Optional[int] = ..., final_distance_m: _Optional[float] = ..., reason: _Optional[str] = ..., min_distance_m: _Optional[float] = ...) -> None: ...
