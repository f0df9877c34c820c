"""Pydantic models that *document* the API in the OpenAPI schema.

The hot path never builds them: requests are checked by :mod:`rnrdp_server.validate`
on the decoded message, replies are plain dicts encoded once.  These models only give
``/openapi.json`` an exact description of both media types (msgpack and JSON), which is
what a schema fuzzer checks the server against.  :func:`fit_to_server` narrows the
generic schema to one server (its model names and observation size, its API keys), so
that what the schema admits is what that server accepts.
"""

from __future__ import annotations

from typing import Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field
from pydantic.json_schema import models_json_schema

from rnrdp_client.protocol import ERROR_CODES, ID_PATTERN, NAME_PATTERN
from rnrdp_client.wire import ALLOWED_DTYPES
from rnrdp_server.validate import OBS_ABS_MAX

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1

Seed = Optional[int]
_seed_field = dict(
    ge=INT64_MIN, le=INT64_MAX,
    description="Noise-stream seed of the session (default 0); an integer (a float is taken only when integral, e.g. 7.0)",
)
_OBS_NUMBER = {"type": "number", "minimum": -OBS_ABS_MAX, "maximum": OBS_ABS_MAX}

DTypeName = Literal[tuple(ALLOWED_DTYPES)]  # type: ignore[valid-type]


class NdArray(BaseModel):
    """An explicitly encoded ndarray (see the wire spec).  In msgpack ``data`` is a bin;
    in JSON it is base64 text."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    ndarray: Literal[True] = Field(alias="__ndarray__")
    dtype: DTypeName  # type: ignore[valid-type]
    shape: list[int] = Field(max_length=32, json_schema_extra={"items": {"type": "integer", "minimum": 0}})
    data: str = Field(
        description="raw little-endian C-order element bytes (msgpack bin; base64 in JSON); their number must be "
                    "exactly prod(shape) * itemsize(dtype) (e.g. shape [39], <f4: 156 bytes), else the body is refused",
        json_schema_extra={"contentEncoding": "base64", "pattern": "^[A-Za-z0-9+/]*={0,2}$"},
    )


Vector = Union[list[float], NdArray]


class ObsMap(BaseModel):
    """Named observation arrays; state policies read ``state`` (other keys, e.g. camera
    images, are accepted and ignored)."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={"additionalProperties": {"anyOf": [{"type": "array"}, {"$ref": "#/components/schemas/NdArray"}]}},
    )
    state: Vector


Obs = Union[list[float], NdArray, ObsMap]


class ActRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    obs: Obs = Field(description="The newest observation only: a (obs_dim,) vector or a map holding 'state' "
                                 "(and, for a visual model, one uint8/uint16 ndarray per camera in obs_spec)")
    model: Optional[str] = Field(None, description="Model name; needed when a new session is created on a multi-model server")
    seed: Seed = Field(None, **_seed_field)
    create: bool = Field(True, description="Create the session if the id is unknown (false: reply 404 unknown_session instead)")


class CreateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    session_id: Optional[str] = Field(None, pattern=ID_PATTERN, max_length=128, description="Id to use (a random one when absent)")
    model: Optional[str] = None
    seed: Seed = Field(None, **_seed_field)
    obs: Optional[Obs] = Field(None, description="First observation: ladder (RNR-DP) before the control loop starts")


class ResetRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seed: Seed = Field(None, **_seed_field)
    obs: Optional[Obs] = Field(None, description="First observation of the new episode (ladder now)")


class Timing(BaseModel):
    queue_ms: float = Field(description="Server: request handed to the model until its first forward")
    compute_ms: float = Field(description="Server: first forward until the action was ready")
    batch: int = Field(description="Largest number of sessions in a forward this request rode in")
    server_ms: Optional[float] = Field(None, description="Server: body received until the reply was ready")


class ActReply(BaseModel):
    session_id: str
    model: str
    action: Vector = Field(description="(action_dim,) float32 raw action: ndarray in msgpack, list in JSON")
    step: int = Field(description="Index of this action in the session's episode (0 for the first act)")
    nfe: int = Field(description="Network evaluations this request cost (RNR-DP: f first, then 1)")
    timing: Timing
    replica_id: str = Field(description="The replica that holds the session / sent this reply (rnrdp-serve --replica-id)")


class SessionSummary(BaseModel):
    session_id: str
    model: str
    seed: int
    step: int = Field(description="Actions returned since creation or reset")
    nfe_total: int
    phase: Literal["fresh", "laddering", "relaying", "chunk"]
    busy: bool
    created_at: float
    idle_s: float
    state_bytes: int
    obs_horizon: int
    replica_id: str = Field(description="The replica that holds the session / sent this reply (rnrdp-serve --replica-id)")
    warmup_left: Optional[int] = None
    queue_left: Optional[int] = None
    denoise_step: Optional[int] = None
    nfe: Optional[int] = Field(None, description="create/reset: NFEs spent laddering on the given obs")
    timing: Optional[Timing] = None


class SessionList(BaseModel):
    sessions: list[SessionSummary] = Field(description="The caller's sessions (every session on a server without API keys)")


class DeleteReply(BaseModel):
    session_id: str
    model: str
    deleted: bool
    step: int
    replica_id: str = Field(description="The replica that holds the session / sent this reply (rnrdp-serve --replica-id)")


class ObsKeySpec(BaseModel):
    shape: list[int]
    dtype: str


class ModelInfo(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str = Field(pattern=NAME_PATTERN)
    kind: Literal["rnrdp", "dp", "sdp", "cp", "edm"]
    description: str = Field("", description="What the model is and what an action costs, in one line")
    task: Optional[str] = None
    env_id: Optional[str] = None
    control_mode: Optional[str] = None
    obs_dim: int
    action_dim: int
    obs_horizon: int
    buffer_size: Optional[int] = Field(None, description="f (RNR-DP)")
    pred_horizon: Optional[int] = Field(None, description="T_p (DP, CP, DP-EDM; SDP's buffer)")
    action_horizon: int = Field(description="T_a (DP, CP, DP-EDM; SDP's chunk; 1 for RNR-DP)")
    nfe_per_action: float
    execution: Optional[str] = Field(
        None, description="relay | pipelined (RNR-DP), sync | async | rtc (DP): how actions are executed (docs: realtime)"
    )
    sampler: Optional[str] = None
    num_inference_steps: Optional[int] = None
    init: Optional[str] = None
    first_act_nfe: int
    max_episode_steps: Optional[int] = None
    control_hz: Optional[float] = None
    obs_keys: list[str] = Field(description="Every key an obs map takes: 'state', then the camera images (visual models)")
    obs_spec: dict[str, ObsKeySpec] = Field(
        description="Per obs key, one frame's shape and dtype: 'state' (obs_dim,) float32; '<camera>_rgb' (H, W, 3) "
        "uint8; '<camera>_depth' (H, W, 1) uint16 millimetres.  Images must match exactly (no resizing)"
    )
    device: str
    compiled: bool = Field(False, description="forwards run through the network's frozen TorchScript graph")
    precision: Literal["fp32", "bf16", "mixed"] = Field(
        "fp32", description="what forwards run in: fp32, bf16, or mixed (bf16 from bf16_from_batch rows on, fp32 below)"
    )
    bf16_from_batch: Optional[int] = Field(None, description="the batch size from which forwards run in bf16 (None: never)")
    cuda_graphs: bool = Field(False, description="RNR-DP on CUDA: relay steps replayed as CUDA graphs per batch bucket")
    checkpoint: Optional[str] = None
    replica_id: Optional[str] = Field(None, description="The replica that serves it")


class ModelList(BaseModel):
    models: list[ModelInfo]
    default: Optional[str] = Field(None, description="The model used when a request names none (only with one model)")
    replica_id: str = Field(description="The replica that holds the session / sent this reply (rnrdp-serve --replica-id)")


class Health(BaseModel):
    status: Literal["ok", "stopping"]
    instance: str
    replica_id: str = Field(description="The replica that holds the session / sent this reply (rnrdp-serve --replica-id)")
    uptime_s: float
    models: list[str]
    sessions: int
    busy_sessions: int
    max_sessions: int
    forwards: dict[str, int]
    background_jobs: dict[str, int] = Field(
        default_factory=dict,
        description="Per model with background work (DP async / rtc, RNR-DP pipelined): sessions whose owed forwards run between acts",
    )


class ErrorInfo(BaseModel):
    status: int
    code: Literal[tuple(ERROR_CODES)]  # type: ignore[valid-type]
    message: str


class ErrorResponse(BaseModel):
    error: ErrorInfo
    replica_id: Optional[str] = Field(None, description="Zenoh: the replica that refused (HTTP names it in X-Rnrdp-Replica)")


COMPONENTS = [
    NdArray,
    ObsMap,
    ActRequest,
    CreateRequest,
    ResetRequest,
    Timing,
    ActReply,
    SessionSummary,
    SessionList,
    DeleteReply,
    ModelInfo,
    ModelList,
    Health,
    ErrorInfo,
    ErrorResponse,
]


def component_schemas() -> dict:
    """JSON schemas of :data:`COMPONENTS` for ``#/components/schemas``."""
    _, top = models_json_schema([(m, "validation") for m in COMPONENTS], ref_template="#/components/schemas/{model}")
    return top.get("$defs", {})


def ref(name: str) -> dict:
    return {"$ref": f"#/components/schemas/{name}"}


def _obs_arrays(prop: dict):
    """The plain-list alternatives of an ``obs`` / ``state`` property."""
    return [alt for alt in prop.get("anyOf", [prop]) if alt.get("type") == "array"]


def fit_to_server(doc: dict, models: list[dict], secured: bool = False, open_paths: tuple[str, ...] = ()) -> None:
    """Narrow the OpenAPI document ``doc`` in place to a server serving ``models`` (its
    ``/models`` entries):

    * ``model`` is one of the served names.  Creating a session needs it when several are
      served (``model_required``); an act may leave it out, or null, as the session it acts
      on may exist already, so there it stays optional and nullable;
    * list observations hold numbers within ``OBS_ABS_MAX``, and exactly ``obs_dim`` of them
      when every model has the same ``obs_dim``;
    * ``secured`` (API keys): a bearer scheme on every operation but ``open_paths``, which
      may then answer 401.
    """
    comps = doc["components"]["schemas"]
    names = [m["name"] for m in models]
    one = len(names) == 1
    named = {"type": "string", "enum": names}
    for req in ("ActRequest", "CreateRequest"):
        sch = comps[req]
        desc = sch["properties"]["model"].get("description", "Model name")
        if one or req == "ActRequest":
            sch["properties"]["model"] = {"anyOf": [named, {"type": "null"}], "default": None, "description": desc}
        else:
            sch["properties"]["model"] = {**named, "description": desc + " (required: this server serves several)"}
            sch.setdefault("required", []).append("model")
    dims = {m["obs_dim"] for m in models}
    props = [comps[r]["properties"]["obs"] for r in ("ActRequest", "CreateRequest", "ResetRequest")]
    props.append(comps["ObsMap"]["properties"]["state"])
    for prop in props:
        for arr in _obs_arrays(prop):
            arr["items"] = dict(_OBS_NUMBER)
            if len(dims) == 1:
                arr["minItems"] = arr["maxItems"] = next(iter(dims))
    if not secured:
        return
    doc["components"].setdefault("securitySchemes", {})["bearer"] = {
        "type": "http", "scheme": "bearer", "description": "An API key of the server's --api-keys file",
    }
    unauthorized = {
        "description": "Error: unauthorized (missing or unknown API key)",
        "content": {t: {"schema": ref("ErrorResponse")} for t in ("application/msgpack", "application/json")},
    }
    for path, ops in doc.get("paths", {}).items():
        for op in ops.values():
            if path in open_paths:
                op["security"] = []
            else:
                op["security"] = [{"bearer": []}]
                op.setdefault("responses", {})["401"] = unauthorized
