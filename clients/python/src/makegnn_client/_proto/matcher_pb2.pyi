from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Iterable as _Iterable, Mapping as _Mapping, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Image(_message.Message):
    __slots__ = ("keypoints", "width", "height", "f32_le", "f16_le", "scores", "sizes", "orientations")
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    F32_LE_FIELD_NUMBER: _ClassVar[int]
    F16_LE_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    SIZES_FIELD_NUMBER: _ClassVar[int]
    ORIENTATIONS_FIELD_NUMBER: _ClassVar[int]
    keypoints: _containers.RepeatedScalarFieldContainer[float]
    width: float
    height: float
    f32_le: bytes
    f16_le: bytes
    scores: _containers.RepeatedScalarFieldContainer[float]
    sizes: _containers.RepeatedScalarFieldContainer[float]
    orientations: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, keypoints: _Optional[_Iterable[float]] = ..., width: _Optional[float] = ..., height: _Optional[float] = ..., f32_le: _Optional[bytes] = ..., f16_le: _Optional[bytes] = ..., scores: _Optional[_Iterable[float]] = ..., sizes: _Optional[_Iterable[float]] = ..., orientations: _Optional[_Iterable[float]] = ...) -> None: ...

class MatchOptions(_message.Message):
    __slots__ = ("threshold", "sinkhorn_iterations", "sampling_ratio", "k", "return_sampled_indices", "sinkhorn_tolerance", "prune_threshold", "exit_confidence", "rescore")
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    SINKHORN_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    SAMPLING_RATIO_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    RETURN_SAMPLED_INDICES_FIELD_NUMBER: _ClassVar[int]
    SINKHORN_TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    PRUNE_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    EXIT_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    RESCORE_FIELD_NUMBER: _ClassVar[int]
    threshold: float
    sinkhorn_iterations: int
    sampling_ratio: float
    k: int
    return_sampled_indices: bool
    sinkhorn_tolerance: float
    prune_threshold: float
    exit_confidence: float
    rescore: bool
    def __init__(self, threshold: _Optional[float] = ..., sinkhorn_iterations: _Optional[int] = ..., sampling_ratio: _Optional[float] = ..., k: _Optional[int] = ..., return_sampled_indices: bool = ..., sinkhorn_tolerance: _Optional[float] = ..., prune_threshold: _Optional[float] = ..., exit_confidence: _Optional[float] = ..., rescore: bool = ...) -> None: ...

class MatchRequest(_message.Message):
    __slots__ = ("id", "image0", "image1", "options")
    ID_FIELD_NUMBER: _ClassVar[int]
    IMAGE0_FIELD_NUMBER: _ClassVar[int]
    IMAGE1_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    id: str
    image0: Image
    image1: Image
    options: MatchOptions
    def __init__(self, id: _Optional[str] = ..., image0: _Optional[_Union[Image, _Mapping]] = ..., image1: _Optional[_Union[Image, _Mapping]] = ..., options: _Optional[_Union[MatchOptions, _Mapping]] = ...) -> None: ...

class SampledIndices(_message.Message):
    __slots__ = ("indices0", "indices1")
    INDICES0_FIELD_NUMBER: _ClassVar[int]
    INDICES1_FIELD_NUMBER: _ClassVar[int]
    indices0: _containers.RepeatedScalarFieldContainer[int]
    indices1: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, indices0: _Optional[_Iterable[int]] = ..., indices1: _Optional[_Iterable[int]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_us", "compute_us", "batch_size")
    QUEUE_US_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_US_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    queue_us: int
    compute_us: int
    batch_size: int
    def __init__(self, queue_us: _Optional[int] = ..., compute_us: _Optional[int] = ..., batch_size: _Optional[int] = ...) -> None: ...

class MatchResponse(_message.Message):
    __slots__ = ("id", "matches0", "matches1", "scores0", "scores1", "matchability0", "matchability1", "sampled", "timing", "sinkhorn_iterations", "layers_run", "rescored")
    ID_FIELD_NUMBER: _ClassVar[int]
    MATCHES0_FIELD_NUMBER: _ClassVar[int]
    MATCHES1_FIELD_NUMBER: _ClassVar[int]
    SCORES0_FIELD_NUMBER: _ClassVar[int]
    SCORES1_FIELD_NUMBER: _ClassVar[int]
    MATCHABILITY0_FIELD_NUMBER: _ClassVar[int]
    MATCHABILITY1_FIELD_NUMBER: _ClassVar[int]
    SAMPLED_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    SINKHORN_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    LAYERS_RUN_FIELD_NUMBER: _ClassVar[int]
    RESCORED_FIELD_NUMBER: _ClassVar[int]
    id: str
    matches0: _containers.RepeatedScalarFieldContainer[int]
    matches1: _containers.RepeatedScalarFieldContainer[int]
    scores0: _containers.RepeatedScalarFieldContainer[float]
    scores1: _containers.RepeatedScalarFieldContainer[float]
    matchability0: _containers.RepeatedScalarFieldContainer[float]
    matchability1: _containers.RepeatedScalarFieldContainer[float]
    sampled: _containers.RepeatedCompositeFieldContainer[SampledIndices]
    timing: Timing
    sinkhorn_iterations: int
    layers_run: int
    rescored: bool
    def __init__(self, id: _Optional[str] = ..., matches0: _Optional[_Iterable[int]] = ..., matches1: _Optional[_Iterable[int]] = ..., scores0: _Optional[_Iterable[float]] = ..., scores1: _Optional[_Iterable[float]] = ..., matchability0: _Optional[_Iterable[float]] = ..., matchability1: _Optional[_Iterable[float]] = ..., sampled: _Optional[_Iterable[_Union[SampledIndices, _Mapping]]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., sinkhorn_iterations: _Optional[int] = ..., layers_run: _Optional[int] = ..., rescored: bool = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class MatchStreamResponse(_message.Message):
    __slots__ = ("id", "response", "error")
    ID_FIELD_NUMBER: _ClassVar[int]
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    id: str
    response: MatchResponse
    error: Error
    def __init__(self, id: _Optional[str] = ..., response: _Optional[_Union[MatchResponse, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class OneToManyRequest(_message.Message):
    __slots__ = ("id", "query", "references", "options")
    ID_FIELD_NUMBER: _ClassVar[int]
    QUERY_FIELD_NUMBER: _ClassVar[int]
    REFERENCES_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    id: str
    query: Image
    references: _containers.RepeatedCompositeFieldContainer[Image]
    options: MatchOptions
    def __init__(self, id: _Optional[str] = ..., query: _Optional[_Union[Image, _Mapping]] = ..., references: _Optional[_Iterable[_Union[Image, _Mapping]]] = ..., options: _Optional[_Union[MatchOptions, _Mapping]] = ...) -> None: ...

class OneToManyResponse(_message.Message):
    __slots__ = ("id", "results")
    ID_FIELD_NUMBER: _ClassVar[int]
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    id: str
    results: _containers.RepeatedCompositeFieldContainer[MatchResponse]
    def __init__(self, id: _Optional[str] = ..., results: _Optional[_Iterable[_Union[MatchResponse, _Mapping]]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_keypoints_per_image", "max_batch_pairs", "max_batch_cost", "max_queued_keypoints", "max_queued_requests", "max_message_bytes", "workers", "threads_per_worker", "stream_window", "max_queue_delay_us", "max_sinkhorn_iterations", "max_references")
    MAX_KEYPOINTS_PER_IMAGE_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_PAIRS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_COST_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUED_KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUED_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    THREADS_PER_WORKER_FIELD_NUMBER: _ClassVar[int]
    STREAM_WINDOW_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUE_DELAY_US_FIELD_NUMBER: _ClassVar[int]
    MAX_SINKHORN_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_REFERENCES_FIELD_NUMBER: _ClassVar[int]
    max_keypoints_per_image: int
    max_batch_pairs: int
    max_batch_cost: int
    max_queued_keypoints: int
    max_queued_requests: int
    max_message_bytes: int
    workers: int
    threads_per_worker: int
    stream_window: int
    max_queue_delay_us: int
    max_sinkhorn_iterations: int
    max_references: int
    def __init__(self, max_keypoints_per_image: _Optional[int] = ..., max_batch_pairs: _Optional[int] = ..., max_batch_cost: _Optional[int] = ..., max_queued_keypoints: _Optional[int] = ..., max_queued_requests: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., workers: _Optional[int] = ..., threads_per_worker: _Optional[int] = ..., stream_window: _Optional[int] = ..., max_queue_delay_us: _Optional[int] = ..., max_sinkhorn_iterations: _Optional[int] = ..., max_references: _Optional[int] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "version", "content_sha256", "descriptor_dim", "heads", "ica_layers", "bcas_layers", "encoder_scores", "encoder_channels", "limits", "metadata", "default_threshold", "default_prune_threshold", "default_exit_confidence", "rescorer", "default_rescored_threshold")
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    CONTENT_SHA256_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_DIM_FIELD_NUMBER: _ClassVar[int]
    HEADS_FIELD_NUMBER: _ClassVar[int]
    ICA_LAYERS_FIELD_NUMBER: _ClassVar[int]
    BCAS_LAYERS_FIELD_NUMBER: _ClassVar[int]
    ENCODER_SCORES_FIELD_NUMBER: _ClassVar[int]
    ENCODER_CHANNELS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_PRUNE_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_EXIT_CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    RESCORER_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_RESCORED_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    content_sha256: str
    descriptor_dim: int
    heads: int
    ica_layers: int
    bcas_layers: int
    encoder_scores: bool
    encoder_channels: _containers.RepeatedScalarFieldContainer[int]
    limits: ServerLimits
    metadata: _containers.ScalarMap[str, str]
    default_threshold: float
    default_prune_threshold: float
    default_exit_confidence: float
    rescorer: bool
    default_rescored_threshold: float
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., content_sha256: _Optional[str] = ..., descriptor_dim: _Optional[int] = ..., heads: _Optional[int] = ..., ica_layers: _Optional[int] = ..., bcas_layers: _Optional[int] = ..., encoder_scores: bool = ..., encoder_channels: _Optional[_Iterable[int]] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., metadata: _Optional[_Mapping[str, str]] = ..., default_threshold: _Optional[float] = ..., default_prune_threshold: _Optional[float] = ..., default_exit_confidence: _Optional[float] = ..., rescorer: bool = ..., default_rescored_threshold: _Optional[float] = ...) -> None: ...
