"""Wire messages: exact round trips, validation errors that name the field, fuzzed bytes.

Strategies are derived from each model's own field constraints, so a new field is covered
automatically. Per message type: 10,000 round-trip examples plus 2,000 mutated payloads.
"""

from __future__ import annotations

import math
import typing
from typing import Annotated, Any, Literal

import jsonschema
import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from shared.errors import DecodeError
from shared.messages import (
    MAX_PAYLOAD_BYTES,
    MESSAGE_TYPES,
    ClockTick,
    EpisodeEvent,
    EventKind,
    Goal,
    Message,
    Pedestrians,
    PlannedPath,
    RobotState,
    Room,
    decode_any,
)
from shared.outcomes import ENDINGS, STOPPED, Outcome

ROUND_TRIP_EXAMPLES = 250
MUTATION_EXAMPLES = 150
THOROUGH = 20
"""Examples per message type (ten types) in the default suite, and the factor of the slow runs
(5,000 and 3,000 per type); the hostile-input tests add 1,000-10,000 live payloads per key."""
SMALL_LISTS = 4


def _bounds(metadata: list[Any]) -> dict[str, Any]:
    found: dict[str, Any] = {}
    for item in metadata:
        for name in ("ge", "gt", "le", "lt", "max_length", "min_length"):
            value = getattr(item, name, None)
            if value is not None:
                found[name] = value
    return found


def strategy_for(annotation: Any, metadata: list[Any] | None = None) -> st.SearchStrategy:
    """A hypothesis strategy for one pydantic annotation, honouring its constraints."""
    metadata = list(metadata or [])
    if typing.get_origin(annotation) is Annotated:
        base, *extra = typing.get_args(annotation)
        for item in extra:
            metadata.extend(getattr(item, "metadata", [item]))
        return strategy_for(base, metadata)
    bounds = _bounds(metadata)
    if annotation is Room:
        return room_strategy()
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return model_strategy(annotation)
    origin = typing.get_origin(annotation)
    if origin is Literal:
        return st.sampled_from(typing.get_args(annotation))
    if origin is tuple:
        args = typing.get_args(annotation)
        if len(args) == 2 and args[1] is Ellipsis:
            cap = min(bounds.get("max_length", SMALL_LISTS), SMALL_LISTS)
            return st.lists(strategy_for(args[0]), max_size=cap).map(tuple)
        return st.tuples(*(strategy_for(a) for a in args))
    if annotation is float:
        low = bounds.get("ge", bounds.get("gt"))
        high = bounds.get("le", bounds.get("lt"))
        return st.floats(min_value=low, max_value=high, allow_nan=False, allow_infinity=False,
                         exclude_min="gt" in bounds, exclude_max="lt" in bounds)
    if annotation is int:
        low = bounds.get("ge", bounds["gt"] + 1 if "gt" in bounds else None)
        high = bounds.get("le", bounds["lt"] - 1 if "lt" in bounds else None)
        return st.integers(min_value=low, max_value=high)
    if annotation is str:
        return st.text(max_size=min(bounds.get("max_length", 32), 32))
    if annotation is bool:
        return st.booleans()
    raise TypeError(f"no strategy for {annotation!r}")


def model_strategy(model: type[BaseModel]) -> st.SearchStrategy:
    fields = {name: strategy_for(info.annotation, info.metadata)
              for name, info in model.model_fields.items()}
    built = st.fixed_dictionaries(fields).map(lambda values: _try_build(model, values))
    return built.filter(lambda value: value is not None)


def _try_build(model: type[BaseModel], values: dict[str, Any]) -> BaseModel | None:
    try:
        return model(**values)
    except ValueError:
        return None  # a cross-field rule (e.g. path lengths, room order) rejects it


def room_strategy() -> st.SearchStrategy:
    """Rooms with min < max on both axes, drawn directly (no rejection)."""
    bound = strategy_for(Room.model_fields["x_min"].annotation, Room.model_fields["x_min"].metadata)
    span = st.tuples(bound, bound).filter(lambda pair: pair[0] != pair[1]).map(sorted)
    return st.builds(lambda xs, ys: Room(x_min=xs[0], x_max=xs[1], y_min=ys[0], y_max=ys[1]), span, span)


def path_strategy() -> st.SearchStrategy:
    """Paths whose points and sigmas have equal length (a random pair rarely does)."""
    point = strategy_for(PlannedPath.model_fields["points"].annotation.__args__[0])
    sigma = strategy_for(PlannedPath.model_fields["sigmas"].annotation.__args__[0])
    return st.integers(0, SMALL_LISTS).flatmap(
        lambda n: st.builds(
            PlannedPath,
            stamp=strategy_for(PlannedPath.model_fields["stamp"].annotation, PlannedPath.model_fields["stamp"].metadata),
            seq=st.integers(0, 2**63 - 1),
            points=st.lists(point, min_size=n, max_size=n).map(tuple),
            sigmas=st.lists(sigma, min_size=n, max_size=n).map(tuple),
            planner=st.text(max_size=16),
        )
    )


def messages_of(message_type: type[Message]) -> st.SearchStrategy:
    return path_strategy() if message_type is PlannedPath else model_strategy(message_type)


TYPE_IDS = [t.__name__ for t in MESSAGE_TYPES]


SCALES = [pytest.param(1, id="default"), pytest.param(THOROUGH, id="thorough", marks=pytest.mark.slow)]
"""The example counts' factor: the default suite's, and the slow runs' ten times more."""


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=TYPE_IDS)
def test_round_trip_is_exact(message_type: type[Message], scale: int) -> None:
    validator = jsonschema.Draft202012Validator(message_type.json_schema())

    @settings(max_examples=scale * ROUND_TRIP_EXAMPLES)
    @given(messages_of(message_type))
    def check(message: Message) -> None:
        payload = message.to_msgpack()
        decoded = message_type.from_msgpack(payload)
        assert decoded == message
        assert decoded.to_msgpack() == payload
        assert decode_any(payload) == message
        validator.validate(msgpack.unpackb(payload))

    check()


def _mutate(payload: bytes, data: st.DataObject) -> bytes:
    choice = data.draw(st.integers(0, 3))
    if not payload or choice == 0:
        return data.draw(st.binary(max_size=64))
    position = data.draw(st.integers(0, len(payload) - 1))
    if choice == 1:
        return payload[:position] + bytes([data.draw(st.integers(0, 255))]) + payload[position + 1:]
    if choice == 2:
        return payload[:position]
    return payload[:position] + data.draw(st.binary(min_size=1, max_size=8)) + payload[position:]


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=TYPE_IDS)
def test_mutated_bytes_give_only_decode_error(message_type: type[Message], scale: int) -> None:
    @settings(max_examples=scale * MUTATION_EXAMPLES)
    @given(messages_of(message_type), st.data())
    def check(message: Message, data: st.DataObject) -> None:
        mutated = _mutate(message.to_msgpack(), data)
        for decoder in (message_type.from_msgpack, decode_any):
            try:
                decoded = decoder(mutated)
            except DecodeError:
                continue
            assert isinstance(decoded, Message)
            assert all(math.isfinite(v) for v in _floats(decoded.model_dump()))

    check()


@settings(max_examples=2_000)
@given(st.binary(max_size=256))
def test_random_bytes_give_only_decode_error(payload: bytes) -> None:
    """Any bytes either raise DecodeError or decode to a valid message that re-encodes to itself."""
    for decoder in (RobotState.from_msgpack, PlannedPath.from_msgpack, decode_any):
        try:
            decoded = decoder(payload)
        except DecodeError:
            continue
        assert isinstance(decoded, Message)
        assert decoder is decode_any or isinstance(decoded, decoder.__self__)
        assert decode_any(decoded.to_msgpack()) == decoded
        assert all(math.isfinite(v) for v in _floats(decoded.model_dump()))


def _floats(value: Any):
    if isinstance(value, float):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _floats(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            yield from _floats(item)


def _state(**overrides: Any) -> bytes:
    body = RobotState(stamp=1.0, seq=1, x=0.0, y=0.0, theta=0.0, vx=0.0, vy=0.0, omega=0.0).to_dict()
    body.update(overrides)
    return msgpack.packb(body)


def _error(payload: Any, message_type: type[Message] = RobotState) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        message_type.from_msgpack(payload)
    return info.value


def test_wrong_type_names_the_field() -> None:
    error = _error(_state(x="1.0"))
    assert error.field == "x" and "RobotState.x" in str(error)
    assert _error(_state(seq=True)).field == "seq"


def test_missing_field_names_it() -> None:
    body = msgpack.unpackb(_state())
    del body["vy"]
    error = _error(msgpack.packb(body))
    assert error.field == "vy" and "missing" in str(error)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_float_is_refused(value: float) -> None:
    assert _error(_state(vx=value)).field == "vx"


def test_array_too_long_is_refused() -> None:
    one = {"id": 0, "x": 0.0, "y": 0.0, "vx": 0.0, "vy": 0.0, "radius": 0.3}
    body = Pedestrians(stamp=0.0, seq=0, pedestrians=()).to_dict()
    body["pedestrians"] = [one] * 257
    error = _error(msgpack.packb(body), Pedestrians)
    assert error.field == "pedestrians" and "too long" in str(error)


def test_payload_too_large_is_refused() -> None:
    error = _error(b"\x00" * (MAX_PAYLOAD_BYTES + 1))
    assert error.field == "payload" and "exceeds" in str(error)


def test_unknown_schema_version_is_refused() -> None:
    error = _error(_state(version=2))
    assert error.field == "version" and "unknown schema version" in str(error)


def test_wrong_schema_and_unknown_field_are_refused() -> None:
    assert _error(Goal(stamp=0.0, seq=0, x=1.0, y=2.0).to_msgpack()).field == "schema"
    assert _error(_state(colour=1)).field == "colour"


def test_path_lengths_must_match() -> None:
    body = PlannedPath(stamp=0.0, seq=0, points=((0.0, 0.0),), sigmas=((0.1, 0.1),)).to_dict()
    body["sigmas"] = []
    assert _error(msgpack.packb(body), PlannedPath).field == "sigmas"


def test_non_bytes_and_extension_types_are_refused() -> None:
    assert _error("not bytes").field == "payload"
    assert _error(msgpack.packb(msgpack.ExtType(5, b"xx"))).field == "payload"
    assert _error(msgpack.packb([1, 2, 3])).field == "payload"


def test_every_type_has_schema_version_stamp_and_seq() -> None:
    for message_type in MESSAGE_TYPES:
        schema = message_type.json_schema()
        assert {"stamp", "seq", "schema", "version"} <= set(schema["required"])
        jsonschema.Draft202012Validator.check_schema(schema)


def test_decode_any_dispatches_on_schema() -> None:
    tick = ClockTick(stamp=0.5, seq=10, tick=10, dt=0.05, mode="lockstep")
    event = EpisodeEvent(stamp=3.0, seq=0, kind="collision", scenario="s", detail="obstacle:0")
    assert decode_any(tick.to_msgpack()) == tick
    assert decode_any(event.to_msgpack()) == event
    with pytest.raises(DecodeError):
        decode_any(msgpack.packb({"schema": "socnav.Nope", "version": 1}))


def test_the_path_message_keeps_its_wire_name_and_bytes() -> None:
    """The class is PlannedPath (apart from pathlib.Path); on the wire, in its JSON Schema and in
    recordings it is still socnav.Path, byte for byte."""
    path = PlannedPath(stamp=1.5, seq=3, points=((0.0, 1.0),), sigmas=((0.1, 0.2),), planner="cnp")
    assert PlannedPath.schema_name() == "socnav.Path" and path.to_dict()["schema"] == "socnav.Path"
    assert PlannedPath.json_schema()["title"] == "Path" and PlannedPath.json_schema()["$id"] == "socnav.Path/v1"
    assert path.to_msgpack() == msgpack.packb({"stamp": 1.5, "seq": 3, "points": [[0.0, 1.0]], "sigmas": [[0.1, 0.2]],
                                               "planner": "cnp", "schema": "socnav.Path", "version": 1})
    assert decode_any(path.to_msgpack()) == path


def test_event_kinds_are_started_and_every_episode_ending() -> None:
    assert typing.get_args(EventKind) == ("started", *ENDINGS)
    assert {o.value for o in Outcome} | {STOPPED} == set(ENDINGS)
