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

from typing import Annotated, Any, ClassVar, Literal

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from shared.errors import DecodeError

MAX_PAYLOAD_BYTES = 1 << 20
MAX_AGENTS = 256
MAX_PATH_POINTS = 2048
MAX_TEXT = 256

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


def _reject_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


class Record(BaseModel):
    """A nested value inside a message (no envelope of its own)."""

    model_config = _MODEL_CONFIG


class Message(BaseModel):
    """Base of every top-level message: envelope fields, msgpack codec and JSON Schema."""

    model_config = _MODEL_CONFIG

    VERSION: ClassVar[int] = 1

    stamp: Annotated[float, Field(ge=0.0, le=1.0e9)] = Field(
        description="Simulation time the message refers to, s."
    )
    seq: Annotated[int, Field(ge=0, le=2**63 - 1)] = Field(
        description="Per-publisher sequence number, starting at 0."
    )

    @classmethod
    def schema_name(cls) -> str:
        return f"socnav.{cls.__name__}"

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
            raise DecodeError(name, "payload", f"expected a map, got {type(data).__name__}")
        body = dict(data)
        schema = body.pop("schema", None)
        if schema is None:
            raise DecodeError(name, "schema", "missing field")
        if schema != cls.schema_name():
            raise DecodeError(name, "schema", f"expected {cls.schema_name()!r}, got {schema!r:.80}")
        version = body.pop("version", None)
        if version is None:
            raise DecodeError(name, "version", "missing field")
        if type(version) is not int or version != cls.VERSION:
            raise DecodeError(
                name, "version", f"unknown schema version {version!r:.40} (supported: {cls.VERSION})"
            )
        try:
            return cls.model_validate(body)
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            field = ".".join(str(part) for part in first["loc"]) or "payload"
            raise DecodeError(name, field, _reason(first)) from None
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


class Goal(Message):
    """Navigation goal in the world frame."""

    x: Coord
    y: Coord
    tolerance: Annotated[float, Field(gt=0.0, le=MAX_RADIUS)] = 0.2


class Path(Message):
    """Planned path: world-frame points and per-point standard deviation (sigma_x, sigma_y)."""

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


MESSAGE_TYPES: tuple[type[Message], ...] = (
    RobotState,
    VelocityCommand,
    Goal,
    Path,
    Pedestrians,
    Obstacles,
    ClockTick,
    EpisodeEvent,
)
MESSAGE_TYPES_BY_SCHEMA: dict[str, type[Message]] = {t.schema_name(): t for t in MESSAGE_TYPES}


def _unpack(type_name: str, payload: Any) -> Any:
    """Bytes -> plain msgpack value, with size limits and no extension types."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise DecodeError(type_name, "payload", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError(
            type_name, "payload", f"{len(payload)} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}"
        )
    try:
        return msgpack.unpackb(
            payload,
            raw=False,
            use_list=False,
            strict_map_key=True,
            ext_hook=_reject_ext,
        )
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types
        reason = f"not valid msgpack ({type(exc).__name__}: {exc})"
        raise DecodeError(type_name, "payload", reason[:200]) from None


def decode_any(payload: Any) -> Message:
    """Decode a payload of any known type by its ``schema`` field; raises only DecodeError."""
    data = _unpack("Message", payload)
    schema = data.get("schema") if isinstance(data, dict) else None
    message_type = MESSAGE_TYPES_BY_SCHEMA.get(schema) if isinstance(schema, str) else None
    if message_type is None:
        raise DecodeError("Message", "schema", f"unknown message schema {str(schema)[:80]!r}")
    return message_type.from_dict(data)
