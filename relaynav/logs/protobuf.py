"""Decode the protobuf messages of a log with the schema stored in the log itself.

The Foxglove SDK writes its well-known messages (``foxglove.CompressedImage``,
``foxglove.FrameTransforms``...) as protobuf, each channel's MCAP schema holding a
``FileDescriptorSet``. This module reads that descriptor set and the protobuf wire format
(no ``protobuf`` package needed): :func:`decode_message` turns a message into nested
dicts keyed by field name, as Foxglove shows them (``bytes`` fields stay bytes; enums are
their numbers; a ``google.protobuf.Timestamp`` is ``{"seconds", "nanos"}``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from relaynav.errors import LogError

__all__ = ["ProtoSchema", "decode_message", "parse_descriptor_set"]

# FieldDescriptorProto.Type
_DOUBLE, _FLOAT, _INT64, _UINT64, _INT32, _FIXED64, _FIXED32, _BOOL = 1, 2, 3, 4, 5, 6, 7, 8
_STRING, _GROUP, _MESSAGE, _BYTES, _UINT32, _ENUM = 9, 10, 11, 12, 13, 14
_SFIXED32, _SFIXED64, _SINT32, _SINT64 = 15, 16, 17, 18
_VARINT_TYPES = {_INT64, _UINT64, _INT32, _BOOL, _UINT32, _ENUM, _SINT32, _SINT64}
_REPEATED = 3


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise LogError("protobuf message cut off inside a varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


def _fields(buf: bytes):
    """Yield ``(field_number, wire_type, value)``: ints for varints, bytes otherwise."""
    pos, n = 0, len(buf)
    while pos < n:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + length], pos + length
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise LogError(f"unsupported protobuf wire type {wire} (field {number})")
        if pos > n:
            raise LogError(f"protobuf message cut off in field {number}")
        yield number, wire, value


@dataclass(frozen=True)
class _Field:
    name: str
    number: int
    repeated: bool
    type: int
    type_name: str


@dataclass(frozen=True)
class ProtoSchema:
    """Every message type of a ``FileDescriptorSet``, by fully qualified name."""

    messages: dict  # ".pkg.Name" -> {number: _Field}

    def decode(self, type_name: str, data: bytes) -> dict:
        return decode_message(self, type_name, data)


def parse_descriptor_set(data: bytes) -> ProtoSchema:
    """A :class:`ProtoSchema` from the bytes of a ``google.protobuf.FileDescriptorSet``."""
    messages: dict[str, dict[int, _Field]] = {}

    def add_message(prefix: str, buf: bytes) -> None:
        name, fields, nested = "", {}, []
        for number, _wire, value in _fields(buf):
            if number == 1:
                name = value.decode()
            elif number == 2:           # FieldDescriptorProto
                f = {"name": "", "number": 0, "label": 1, "type": 0, "type_name": ""}
                for n, _w, v in _fields(value):
                    if n == 1:
                        f["name"] = v.decode()
                    elif n == 3:
                        f["number"] = v
                    elif n == 4:
                        f["label"] = v
                    elif n == 5:
                        f["type"] = v
                    elif n == 6:
                        f["type_name"] = v.decode()
                fields[f["number"]] = _Field(f["name"], f["number"], f["label"] == _REPEATED,
                                             f["type"], f["type_name"])
            elif number == 3:           # nested DescriptorProto
                nested.append(value)
        full = f"{prefix}.{name}"
        messages[full] = fields
        for buf_nested in nested:
            add_message(full, buf_nested)

    for number, _wire, file_buf in _fields(data):
        if number != 1:
            continue
        package, types = "", []
        for n, _w, v in _fields(file_buf):
            if n == 2:
                package = v.decode()
            elif n == 4:
                types.append(v)
        for buf in types:
            add_message(f".{package}" if package else "", buf)
    return ProtoSchema(messages)


def _scalar(ftype: int, wire: int, value):
    if ftype == _DOUBLE:
        return struct.unpack("<d", value)[0]
    if ftype == _FLOAT:
        return struct.unpack("<f", value)[0]
    if ftype in (_FIXED64, _SFIXED64):
        return struct.unpack("<q" if ftype == _SFIXED64 else "<Q", value)[0]
    if ftype in (_FIXED32, _SFIXED32):
        return struct.unpack("<i" if ftype == _SFIXED32 else "<I", value)[0]
    if ftype == _BOOL:
        return bool(value)
    if ftype in (_SINT32, _SINT64):
        return (value >> 1) ^ -(value & 1)
    if ftype in (_INT32, _INT64):
        return value - (1 << 64) if value >= 1 << 63 else value
    if ftype == _STRING:
        return value.decode("utf-8", errors="replace")
    return value  # uint, enum, bytes


def _packed(ftype: int, buf: bytes) -> list:
    if ftype in (_DOUBLE, _FIXED64, _SFIXED64):
        return [_scalar(ftype, 1, buf[i:i + 8]) for i in range(0, len(buf), 8)]
    if ftype in (_FLOAT, _FIXED32, _SFIXED32):
        return [_scalar(ftype, 5, buf[i:i + 4]) for i in range(0, len(buf), 4)]
    out, pos = [], 0
    while pos < len(buf):
        v, pos = _varint(buf, pos)
        out.append(_scalar(ftype, 0, v))
    return out


def _default(ftype: int):
    """proto3 leaves default values out of the wire: put them back."""
    if ftype in (_DOUBLE, _FLOAT):
        return 0.0
    if ftype == _BOOL:
        return False
    if ftype == _STRING:
        return ""
    if ftype == _BYTES:
        return b""
    return 0


def decode_message(schema: ProtoSchema, type_name: str, data: bytes) -> dict:
    """Decode ``data`` as the message ``type_name`` (``foxglove.X`` or ``.foxglove.X``)."""
    full = type_name if type_name.startswith(".") else f".{type_name}"
    fields = schema.messages.get(full)
    if fields is None:
        raise LogError(f"protobuf type {type_name!r} is not in the log's schema")
    out: dict = {f.name: ([] if f.repeated else _default(f.type)) for f in fields.values()
                 if f.repeated or f.type != _MESSAGE}
    for number, wire, value in _fields(data):
        f = fields.get(number)
        if f is None:
            continue   # unknown field (newer schema): skip
        if f.type == _MESSAGE:
            item = decode_message(schema, f.type_name, value)
        elif wire == 2 and f.repeated and f.type not in (_STRING, _BYTES):
            out[f.name].extend(_packed(f.type, value))
            continue
        else:
            item = _scalar(f.type, wire, value)
        if f.repeated:
            out[f.name].append(item)
        else:
            out[f.name] = item
    return out
