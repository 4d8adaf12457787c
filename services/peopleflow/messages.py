"""Messages: msgpack encoding checked against the JSON Schemas in `schemas/`.

`schemas/<kind>.json` is the one definition of each message kind, installed with the
code as the package `peopleflow.schemas` and read through importlib.resources (from the
checkout in an editable install, from site-packages otherwise); the recorder
writes the same text into MCAP files. Every message is a msgpack map with the
envelope `kind`, `v` (schema version), `source`, `seq` and `stamp_ns`.

Binary fields (`x-msgpack: bin` in the schema) are msgpack bin; JSON Schema has
no bytes type, so validation checks them for bytes and the rest with
fastjsonschema.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from importlib.resources import files
from typing import Any, TypeVar

import fastjsonschema
import msgspec
import numpy as np

SCHEMA_VERSION = 1
T = TypeVar("T")
SCHEMA_DIR = files("peopleflow.schemas")  # schemas/ of the repository (pyproject.toml maps it)


class MessageError(ValueError):
    """A message that does not decode or does not match its schema."""


@dataclass(frozen=True)
class Schema:
    kind: str
    text: str  # the JSON Schema as written in schemas/, byte for byte
    binary_fields: frozenset[str]
    validate: Any


@cache
def kinds() -> tuple[str, ...]:
    return tuple(sorted(p.name.removesuffix(".json") for p in SCHEMA_DIR.iterdir()
                        if p.name.endswith(".json") and p.is_file()))


@cache
def schema(kind: str) -> Schema:
    if kind not in kinds():
        raise MessageError(f"unknown message kind {kind!r}")
    text = SCHEMA_DIR.joinpath(f"{kind}.json").read_text(encoding="utf-8")
    doc = json.loads(text)
    binary = frozenset(k for k, v in doc.get("properties", {}).items() if v.get("x-msgpack") == "bin")
    return Schema(kind, text, binary, fastjsonschema.compile(doc))


def validate(msg: dict[str, Any]) -> dict[str, Any]:
    """Check a message against its kind's schema; returns it unchanged or raises MessageError."""
    if not isinstance(msg, dict):
        raise MessageError(f"message is a {type(msg).__name__}, not a map")
    kind = msg.get("kind")
    if not isinstance(kind, str):
        raise MessageError("message has no kind")
    sch = schema(kind)
    shallow = msg
    if sch.binary_fields:
        shallow = dict(msg)
        for f in sch.binary_fields:
            if f in shallow:
                if not isinstance(shallow[f], bytes | bytearray | memoryview):
                    raise MessageError(f"{kind}.{f} must be binary")
                shallow[f] = ""
    try:
        sch.validate(shallow)
    except fastjsonschema.JsonSchemaException as e:
        raise MessageError(f"{kind}: {e.message}") from None
    return msg


def make(kind: str, source: str, seq: int, stamp_ns: int, **fields: Any) -> dict[str, Any]:
    """Build a message with the envelope filled in."""
    return {"kind": kind, "v": SCHEMA_VERSION, "source": source, "seq": int(seq), "stamp_ns": int(stamp_ns), **fields}


# msgspec's MessagePack codec: the same wire format as the msgpack package, two to three
# times faster to encode and decode our messages (every stage decodes and encodes each one)
def _numpy_scalar(obj: Any) -> Any:
    if isinstance(obj, np.generic):  # a numpy float or int: its Python value
        return obj.item()
    raise TypeError(f"cannot encode objects of type {type(obj).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_numpy_scalar)
_DECODER = msgspec.msgpack.Decoder()


def typed_decoder(typ: type[T]) -> Callable[[bytes], T]:
    """A decoder straight into `typ`: a msgspec Struct or a TypedDict of the fields a stage
    reads, the rest of the message skipped unread. What does not fit (a field missing or
    of the wrong type, no msgpack at all) raises MessageError."""
    dec = msgspec.msgpack.Decoder(typ)

    def decode(data: bytes) -> T:
        try:
            return dec.decode(data)
        except msgspec.DecodeError as e:  # ValidationError included
            raise MessageError(str(e)) from None

    return decode


class _Envelope(msgspec.Struct):
    seq: int


_ENVELOPE_DECODER = msgspec.msgpack.Decoder(_Envelope)


def envelope_seq(data: bytes) -> int | None:
    """The `seq` of a message that may not decode otherwise (a field of the wrong type, one
    missing), the rest skipped unread; None when not even that can be read."""
    try:
        return _ENVELOPE_DECODER.decode(data).seq
    except msgspec.DecodeError:
        return None


def encode(msg: dict[str, Any], check: bool = True) -> bytes:
    if check:
        validate(msg)
    return _ENCODER.encode(msg)


def decode(data: bytes | bytearray | memoryview, check: bool = True) -> dict[str, Any]:
    try:
        msg = _DECODER.decode(data)
    except msgspec.DecodeError as e:
        raise MessageError(f"not msgpack: {e}") from None
    if check:
        validate(msg)
    return msg


# Arrays travel as little-endian bytes.

def f32_bytes(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def i32_bytes(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<i4").tobytes()


def f32_array(b: bytes) -> np.ndarray:
    return np.frombuffer(b, dtype="<f4")


def i32_array(b: bytes) -> np.ndarray:
    return np.frombuffer(b, dtype="<i4")


def points_bytes(xy: np.ndarray) -> bytes:
    """(N, 2) points as interleaved float32 x, y."""
    a = np.asarray(xy, dtype="<f4")
    if a.ndim != 2 or a.shape[-1] != 2:
        a = a.reshape(-1, 2)  # raises for what is not pairs
    return a.tobytes()


def points_array(b: bytes) -> np.ndarray:
    return f32_array(b).reshape(-1, 2)
