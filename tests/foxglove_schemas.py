"""Test helper: decode a Foxglove message against its schema, as a Foxglove client does.

JSON messages are validated with `jsonschema` against the channel's JSON Schema;
protobuf messages are parsed with a message class built from the FileDescriptorSet
the schema carries (nothing of the SDK's own decoding is used).
"""

from __future__ import annotations

import json
from typing import Any

import jsonschema
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict

# The schema encodings Foxglove reads, with the message encoding each goes with.
FOXGLOVE_SCHEMA_ENCODINGS = {"jsonschema": "json", "protobuf": "protobuf",
                             "flatbuffer": "flatbuffer", "ros1msg": "ros1", "ros2msg": "cdr",
                             "ros2idl": "cdr", "omgidl": "cdr"}


class SchemaDecoder:
    """Decode (and validate) messages of one channel: `decode(bytes) -> dict`."""

    def __init__(self, name: str, encoding: str, data: bytes) -> None:
        self.name, self.encoding = name, encoding
        if encoding == "jsonschema":
            schema = json.loads(data)
            jsonschema.Draft202012Validator.check_schema(schema)
            self._validator = jsonschema.Draft202012Validator(schema)
        elif encoding == "protobuf":
            fds = descriptor_pb2.FileDescriptorSet.FromString(data)
            pool = descriptor_pool.DescriptorPool()
            pending = list(fds.file)
            while pending:  # dependencies first, in whatever order the set lists them
                added = [fd for fd in pending if all(
                    _has_file(pool, dep) for dep in fd.dependency)]
                assert added, f"{name}: unresolvable protobuf dependencies"
                for fd in added:
                    pool.Add(fd)
                    pending.remove(fd)
            self._cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        else:
            raise AssertionError(f"{name}: schema encoding {encoding!r} not handled here")

    def decode(self, payload: bytes) -> dict[str, Any]:
        if self.encoding == "jsonschema":
            obj = json.loads(payload)
            self._validator.validate(obj)
            assert isinstance(obj, dict)
            return obj
        msg = self._cls.FromString(payload)
        # every byte was understood: re-encoding gives the same message back
        assert self._cls.FromString(msg.SerializeToString()) == msg
        return MessageToDict(msg, preserving_proto_field_name=True,
                             always_print_fields_with_no_presence=True)


def _has_file(pool: descriptor_pool.DescriptorPool, name: str) -> bool:
    try:
        pool.FindFileByName(name)
        return True
    except KeyError:
        return False


def resolve_path(schema: dict[str, Any], path: str) -> bool:
    """True when a Foxglove message path's fields (`.a.b[3].c`) exist in a JSON Schema."""
    node = schema
    for part in path.split("."):
        name, _, index = part.partition("[")
        props = node.get("properties", {})
        if name not in props:
            return False
        node = props[name]
        if index:
            if node.get("type") != "array" or not index.rstrip("]").isdigit():
                return False
            if int(index.rstrip("]")) >= node.get("maxItems", 0):
                return False
            node = node["items"]
    return True
