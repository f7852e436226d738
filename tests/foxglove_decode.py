"""Reading foxglove protobuf messages back in tests: the message class of a schema (an MCAP
schema, a WebSocket advertisement's, or an SDK message's ``get_schema()``: a name and a
FileDescriptorSet), and a SceneUpdate's entities by id."""

from __future__ import annotations

from typing import Any


def message_class(schema: Any) -> Any:
    """The protobuf class of ``schema`` (anything with ``name`` and ``data``)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def entities(update: Any) -> dict[str, Any]:
    """A foxglove SDK ``SceneUpdate``'s entities by id, decoded with its own schema."""
    cls = message_class(update.get_schema())
    return {e.id: e for e in cls.FromString(update.encode()).entities}
