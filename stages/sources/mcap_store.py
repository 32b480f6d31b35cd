"""Message types of an MCAP file: the rosbags typestore built from its schemas, CDR / ROS 1 / Foxglove
protobuf decoding, header stamps from a message's first bytes, and which channels are light (decoded in the
index pass) or heavy (images and clouds, read for keyframes)."""
from __future__ import annotations

from schemas.errors import InputError
from stages.sources import decode as dec
from stages.sources import topics as tp
from stages.sources.foxglove import ProtobufSchemas

# bytes of a heavy message's data that hold its header stamp (and, for ROS messages, its frame_id)
PREFIX_LEN = 96


class McapTypes:
    """Mixin for a reader with ``schemas`` / ``channels`` (``mcap.records`` types) and a ``name``."""

    schemas: dict
    channels: dict
    name: str
    _typestores: dict | None = None
    _protobuf: ProtobufSchemas | None = None

    def _store(self, ros1: bool = False):
        """The typestore for a channel's encoding: ROS 2 Humble's types for CDR, ROS 1 Noetic's for ROS 1
        (``mcap convert`` of a bag): the two differ in layout (ROS 1 headers carry ``seq``), so a ROS 1
        message must never be read through a ROS 2 definition of the same name. Types the base store
        lacks come from the file's own schemas."""
        if self._typestores is None:
            self._typestores = {}
        if ros1 not in self._typestores:
            from rosbags.typesys import Stores, TypesysError, get_typestore, get_types_from_idl, get_types_from_msg

            store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
            for s in self.schemas.values():
                name = dec.normalize_msgtype(s.name)
                if name in store.fielddefs or (ros1 and s.encoding != "ros1msg"):
                    continue
                try:
                    text = s.data.decode("utf-8")
                    if s.encoding in ("ros2msg", "ros1msg"):
                        store.register(get_types_from_msg(text, name))
                    elif s.encoding == "ros2idl":
                        sep = "=" * 80 + "\n"
                        for part in (text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]):
                            store.register(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
                # rosbags compiles a schema into Python: a mangled one also gives SyntaxError. An exotic or
                # broken schema only matters if its topic is used (then deserialising it names the topic).
                except (TypesysError, SyntaxError, UnicodeDecodeError, IndexError):
                    pass
            self._typestores[ros1] = store
        return self._typestores[ros1]

    def msgtype(self, channel_id: int) -> str:
        """Normalised message type name of a channel ('' when it has no schema)."""
        s = self.schemas.get(self.channels[channel_id].schema_id)
        return dec.normalize_msgtype(s.name) if s else ""

    def role_type(self, channel_id: int) -> str:
        """The ROS type whose role and decoder a channel takes (its own for ROS types, the counterpart of
        a Foxglove schema or an old alias)."""
        mt = self.msgtype(channel_id)
        return tp.ALIASES.get(mt, mt)

    def kind(self, channel_id: int) -> str | None:
        """'light' (decoded in the index pass), 'heavy' (image / cloud) or None, by message type."""
        mt = self.role_type(channel_id)
        return "light" if mt in tp.LIGHT_TYPES else "heavy" if mt in tp.HEAVY_TYPES else None

    def _deserialize(self, channel_id: int, data: bytes, log_time: int):
        from rosbags.serde import SerdeError

        ch = self.channels[channel_id]
        mt = self.msgtype(channel_id)
        try:
            if ch.message_encoding == "ros1":
                return self._store(ros1=True).deserialize_ros1(data, mt)
            if ch.message_encoding == "protobuf":
                return self._protobuf_schemas().decode(self._schema(channel_id), ch.topic, data, log_time)
            self._check_encoding(ch)
            return self._store().deserialize_cdr(data, mt)
        except (SerdeError, KeyError) as exc:  # bad bytes; KeyError: a type no schema in the file defines
            raise InputError(f"{self.name}: cannot deserialise {mt} on {ch.topic} at log time {log_time} ns "
                             f"({type(exc).__name__}: {exc}); the message or its schema is corrupt") from None

    def _check_encoding(self, ch) -> None:
        if ch.message_encoding not in ("cdr", "ros1", "protobuf"):
            raise InputError(f"{self.name}: topic {ch.topic} has message encoding {ch.message_encoding!r}; "
                             "modalink reads ROS 2 CDR, ROS 1 and protobuf (Foxglove schemas) MCAP channels")

    def _schema(self, channel_id: int):
        ch = self.channels[channel_id]
        s = self.schemas.get(ch.schema_id)
        if s is None:
            raise InputError(f"{self.name}: topic {ch.topic} has no schema (schema id {ch.schema_id}); "
                             "the file's schema record is missing or corrupt")
        return s

    def _protobuf_schemas(self) -> ProtobufSchemas:
        if self._protobuf is None:
            self._protobuf = ProtobufSchemas(self.name)
        return self._protobuf

    def heavy_stamp(self, channel_id: int, data: bytes, log_time: int) -> tuple[int, str]:
        """(stamp ns, frame_id) of an image or cloud from its serialised bytes, without decoding its pixels or
        points: the header stamp from the first PREFIX_LEN bytes (the log time when unset), the frame id
        ('' when ``data`` is a prefix that ends before it)."""
        ch = self.channels[channel_id]
        self._check_encoding(ch)  # refused before its bytes are taken for a ROS header
        if ch.message_encoding == "protobuf":
            stamp, frame = self._protobuf_schemas().stamp_and_frame(self._schema(channel_id), ch.topic, data, PREFIX_LEN)
            return (stamp if stamp > 0 else int(log_time)), frame
        return dec.prefix_stamp(data[:PREFIX_LEN], log_time, ros1=ch.message_encoding == "ros1")
