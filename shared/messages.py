"""Wire messages, defined once.

Every message is an immutable pydantic model with a sim-time ``stamp`` (s) and a sequence number
``seq``. On the wire it is a msgpack map holding its fields plus ``schema`` (the type name) and
``version`` (the schema version). Decoding validates everything (types, finite floats, ranges,
array sizes, payload size, schema name and version) and raises only
:class:`shared.errors.DecodeError`, whose message names the bad field.

Frames follow REP-103: world frame x forward / y left / theta counter-clockwise; a velocity command
is in the robot's base frame.
"""

from __future__ import annotations

import reprlib
import typing
from typing import Annotated, Any, ClassVar, Literal

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from shared.errors import DecodeError

MAX_PAYLOAD_BYTES = 1 << 20
MAX_AGENTS = 256
MAX_PATH_POINTS = 2048
MAX_TEXT = 256

MAX_MAP_ENTRIES = 64

RejectionKind = Literal["oversize", "malformed", "too_long", "envelope", "wrong_type", "non_finite",
                        "out_of_range", "fields", "invalid"]
REJECTION_KINDS: tuple[str, ...] = typing.get_args(RejectionKind)
"""What a decoder can refuse a payload for (``DecodeError.kind``), counted per key on the status
keys: over the size limit (checked before any parsing), not msgpack (or too deeply nested, or an
extension type), an array, map or string longer than any message has (refused while parsing),
no message envelope (not a map, wrong schema or version), a field of the wrong type, a NaN or
infinity, a number out of its range, missing or unknown fields, anything else."""

MAX_COORD = 1.0e4
MAX_SPEED = 100.0
MAX_ANGULAR_SPEED = 1000.0
MAX_RADIUS = 100.0

Coord = Annotated[float, Field(ge=-MAX_COORD, le=MAX_COORD)]
Speed = Annotated[float, Field(ge=-MAX_SPEED, le=MAX_SPEED)]
AngularSpeed = Annotated[float, Field(ge=-MAX_ANGULAR_SPEED, le=MAX_ANGULAR_SPEED)]
Radius = Annotated[float, Field(gt=0.0, le=MAX_RADIUS)]
Sigma = Annotated[float, Field(ge=0.0, le=MAX_COORD)]
Text = Annotated[str, Field(max_length=MAX_TEXT)]
Vec2 = tuple[Coord, Coord]
Sigma2 = tuple[Sigma, Sigma]
AgentId = Annotated[int, Field(ge=0, le=2**31 - 1)]

_MODEL_CONFIG = ConfigDict(
    strict=True, extra="forbid", frozen=True, allow_inf_nan=False, validate_default=True
)


_SHOW = reprlib.Repr()
_SHOW.maxlevel, _SHOW.maxstring, _SHOW.maxother = 3, 80, 80


def shown(value: Any, width: int) -> str:
    """A short repr of a decoded value for an error message: bounded in depth (a hostile payload
    may nest thousands of levels, past Python's recursion limit) and in length."""
    return _SHOW.repr(value)[:width]


def _reject_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


class Record(BaseModel):
    """A nested value inside a message (no envelope of its own)."""

    model_config = _MODEL_CONFIG


class Message(BaseModel):
    """Base of every top-level message: envelope fields, msgpack codec and JSON Schema."""

    model_config = _MODEL_CONFIG

    VERSION: ClassVar[int] = 1
    WIRE_NAME: ClassVar[str | None] = None
    """The type's name on the wire (schema ``socnav.<name>``) and in its JSON Schema, where it is
    not the class's: a class renamed in Python keeps its messages and recordings as they were."""

    stamp: Annotated[float, Field(ge=0.0, le=1.0e9)] = Field(
        description="Simulation time the message refers to, s."
    )
    seq: Annotated[int, Field(ge=0, le=2**63 - 1)] = Field(
        description="Per-publisher sequence number, starting at 0."
    )

    @classmethod
    def schema_name(cls) -> str:
        return f"socnav.{cls.WIRE_NAME or cls.__name__}"

    def to_dict(self) -> dict[str, Any]:
        """The wire map: fields plus the ``schema`` and ``version`` envelope."""
        body = self.model_dump(mode="python")
        body["schema"] = self.schema_name()
        body["version"] = self.VERSION
        return body

    def to_msgpack(self) -> bytes:
        return msgpack.packb(self.to_dict(), use_bin_type=True)

    @classmethod
    def from_dict(cls, data: Any) -> "Message":
        """Validate a wire map (as decoded from msgpack or JSON) into a message."""
        name = cls.__name__
        if not isinstance(data, dict):
            raise DecodeError(name, "payload", f"expected a map, got {type(data).__name__}", "envelope")
        body = dict(data)
        schema = body.pop("schema", None)
        if schema is None:
            raise DecodeError(name, "schema", "missing field", "envelope")
        if schema != cls.schema_name():
            raise DecodeError(name, "schema", f"expected {cls.schema_name()!r}, got {shown(schema, 80)}", "envelope")
        version = body.pop("version", None)
        if version is None:
            raise DecodeError(name, "version", "missing field", "envelope")
        if type(version) is not int or version != cls.VERSION:
            raise DecodeError(
                name, "version", f"unknown schema version {shown(version, 40)} (supported: {cls.VERSION})", "envelope"
            )
        try:
            return cls.model_validate(body)
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            field = ".".join(str(part) for part in first["loc"]) or "payload"
            raise DecodeError(name, field, _reason(first), _kind(first["type"])) from None
        except Exception as exc:  # noqa: BLE001 - a decoder lets nothing else out
            raise DecodeError(name, "payload", f"invalid ({type(exc).__name__})") from None

    @classmethod
    def from_msgpack(cls, payload: Any) -> "Message":
        """Decode and validate bytes; raises only :class:`DecodeError`."""
        return cls.from_dict(_unpack(cls.__name__, payload))

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON Schema (draft 2020-12) of the wire map, envelope included."""
        schema = cls.model_json_schema(mode="serialization")
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        schema["$id"] = f"{cls.schema_name()}/v{cls.VERSION}"
        schema["properties"]["schema"] = {"const": cls.schema_name()}
        schema["properties"]["version"] = {"const": cls.VERSION}
        schema["required"] = sorted(set(schema.get("required", [])) | {"schema", "version"})
        schema["additionalProperties"] = False
        return schema


def _kind(error_type: str) -> str:
    """The rejection kind of a pydantic error type."""
    if error_type == "finite_number":
        return "non_finite"
    if error_type in ("too_long", "too_short"):
        return "too_long"
    if error_type in ("missing", "extra_forbidden"):
        return "fields"
    if error_type.startswith(("greater_than", "less_than")) or error_type in ("value_error", "literal_error"):
        return "out_of_range"
    if error_type.endswith(("_type", "_parsing")) or error_type in ("is_instance_of", "model_attributes_type"):
        return "wrong_type"
    return "invalid"


def _reason(error: dict[str, Any]) -> str:
    if error["type"] == "missing":
        return "missing field"
    if error["type"] == "extra_forbidden":
        return "unknown field"
    if error["type"] == "too_long":
        return f"too long: {error['msg']}"
    return error["msg"].removeprefix("Value error, ")


class RobotState(Message):
    """Robot pose and velocity, world frame (velocity also in world frame)."""

    x: Coord
    y: Coord
    theta: Annotated[float, Field(ge=-10.0, le=10.0, description="Heading, rad, CCW from +x.")]
    vx: Speed
    vy: Speed
    omega: AngularSpeed
    wheel_speeds: tuple[AngularSpeed, AngularSpeed, AngularSpeed] = Field(
        default=(0.0, 0.0, 0.0), description="Omni-wheel angular speeds, rad/s."
    )


class VelocityCommand(Message):
    """Velocity command in the robot's base frame (REP-103 ``cmd_vel``)."""

    vx: Speed
    vy: Speed
    omega: AngularSpeed
    source: Text = Field(default="", description="Planner that produced it, e.g. 'sfm', 'cnp'.")
    reason: Text = Field(default="", description="Why a guard's expert drove this tick (the check that failed, "
                                                 "e.g. 'sigma', 'input_support', or 'hold' while it keeps the wheel); "
                                                 "empty when the learned planner drove or there is no guard.")


class Goal(Message):
    """Navigation goal in the world frame."""

    x: Coord
    y: Coord
    tolerance: Annotated[float, Field(gt=0.0, le=MAX_RADIUS)] = 0.2


class PlannedPath(Message):
    """Planned path: world-frame points and per-point standard deviation (sigma_x, sigma_y)."""

    # The docstring is the JSON Schema's description. On the wire and in its JSON Schema the type
    # keeps the name Path (schema socnav.Path), so recordings made before the class was named
    # apart from pathlib.Path read and replay as they did.
    model_config = ConfigDict(**_MODEL_CONFIG, title="Path")
    WIRE_NAME: ClassVar[str | None] = "Path"

    points: tuple[Vec2, ...] = Field(max_length=MAX_PATH_POINTS)
    sigmas: tuple[Sigma2, ...] = Field(max_length=MAX_PATH_POINTS)
    planner: Text = ""

    @field_validator("sigmas")
    @classmethod
    def _same_length(cls, sigmas: tuple, info: ValidationInfo) -> tuple:
        points = info.data.get("points")
        if points is not None and len(points) != len(sigmas):
            raise ValueError(f"has {len(sigmas)} entries but points has {len(points)}")
        return sigmas


class PedestrianState(Record):
    id: AgentId
    x: Coord
    y: Coord
    vx: Speed
    vy: Speed
    radius: Radius


class Pedestrians(Message):
    """Every pedestrian's state at ``stamp``."""

    pedestrians: tuple[PedestrianState, ...] = Field(max_length=MAX_AGENTS)


class Room(Record):
    x_min: Coord
    x_max: Coord
    y_min: Coord
    y_max: Coord

    @field_validator("x_max", "y_max")
    @classmethod
    def _above_min(cls, value: float, info: ValidationInfo) -> float:
        low = info.data.get(info.field_name.replace("max", "min"))
        if low is not None and not value > low:
            raise ValueError(f"must be greater than {info.field_name.replace('max', 'min')} ({low})")
        return value


class ObstacleState(Record):
    id: AgentId
    x: Coord
    y: Coord
    radius: Radius
    vx: Speed = 0.0
    vy: Speed = 0.0


class Obstacles(Message):
    """World geometry at ``stamp``: the room's walls and every circular obstacle."""

    room: Room
    obstacles: tuple[ObstacleState, ...] = Field(max_length=MAX_AGENTS)


class ClockTick(Message):
    """Simulation clock. In lockstep mode, tick k is answered by messages stamped ``stamp``."""

    tick: Annotated[int, Field(ge=0, le=2**63 - 1)]
    dt: Annotated[float, Field(gt=0.0, le=10.0)]
    mode: Literal["realtime", "lockstep"]


EventKind = Literal["started", "success", "collision", "timeout", "stopped"]


class EpisodeEvent(Message):
    """Episode lifecycle: start and the named outcome (with what was hit, for a collision)."""

    kind: EventKind
    scenario: Text = ""
    detail: Text = ""


NoticeKind = Literal["path_kept", "path_restored"]


class Notice(Message):
    """A service entering or leaving a degraded mode, for the operator and the recording (on
    ``socnav/<robot>/events/<service>``); never an episode outcome."""

    service: Text = Field(min_length=1, description="The service that says it.")
    kind: NoticeKind = Field(description="path_kept: the global planner is gone, its last path stays in use; "
                                         "path_restored: a new path arrived.")
    detail: Text = ""


Count = Annotated[int, Field(ge=0, le=2**63 - 1)]


class Rejections(Record):
    """How many payloads were refused for one reason."""

    kind: RejectionKind
    count: Count


class InputStatus(Record):
    """What one subscription of a service received and refused since the service started."""

    key: Text = Field(description="The key expression subscribed to.")
    received: Count
    decoded: Count
    rejected: Count
    handler_errors: Count = 0
    rejections: tuple[Rejections, ...] = Field(default=(), max_length=len(REJECTION_KINDS),
                                               description="The rejected payloads by kind.")


class ServiceStatus(Message):
    """A service's input counters, published every second on ``socnav/status/<service>``."""

    service: Text
    inputs: tuple[InputStatus, ...] = Field(max_length=MAX_AGENTS)
    error: Text = Field(default="", description="What stopped the service's work (the recorder's full disk); "
                                                "empty while it works.")


MESSAGE_TYPES: tuple[type[Message], ...] = (
    RobotState,
    VelocityCommand,
    Goal,
    PlannedPath,
    Pedestrians,
    Obstacles,
    ClockTick,
    EpisodeEvent,
    Notice,
    ServiceStatus,
)
MESSAGE_TYPES_BY_SCHEMA: dict[str, type[Message]] = {t.schema_name(): t for t in MESSAGE_TYPES}


def _unpack(type_name: str, payload: Any) -> Any:
    """Bytes -> plain msgpack value, with size limits and no extension types."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise DecodeError(type_name, "payload", f"expected bytes, got {type(payload).__name__}", "malformed")
    check_size(type_name, len(payload))
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            use_list=False,
            strict_map_key=True,
            ext_hook=_reject_ext,
            max_array_len=MAX_PATH_POINTS,
            max_map_len=MAX_MAP_ENTRIES,
            max_str_len=4 * MAX_TEXT,
            max_bin_len=4 * MAX_TEXT,
        )
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types
        detail = "nested too deeply" if isinstance(exc, msgpack.StackError) else exc
        reason = f"not valid msgpack ({type(exc).__name__}: {detail})"
        kind = "too_long" if type(exc) is ValueError and "exceeds max_" in str(exc) else "malformed"
        raise DecodeError(type_name, "payload", reason[:200], kind) from None


def check_size(type_name: str, size: int) -> None:
    """Refuse a payload over MAX_PAYLOAD_BYTES by its length alone, before it is copied or parsed."""
    if size > MAX_PAYLOAD_BYTES:
        raise DecodeError(type_name, "payload", f"{size} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}",
                          "oversize")


def decode_any(payload: Any) -> Message:
    """Decode a payload of any known type by its ``schema`` field; raises only DecodeError."""
    data = _unpack("Message", payload)
    schema = data.get("schema") if isinstance(data, dict) else None
    message_type = MESSAGE_TYPES_BY_SCHEMA.get(schema) if isinstance(schema, str) else None
    if message_type is None:
        raise DecodeError("Message", "schema", f"unknown message schema {shown(schema, 80)}", "envelope")
    return message_type.from_dict(data)
