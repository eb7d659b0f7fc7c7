"""The bus: key expressions (`keys`), the binary message schema (`schema`), zenoh sessions (`session`).

See docs/bus.md for the wire contract (keys, layouts, frames, units, rates).
"""

from . import keys, schema
from .schema import (
    Camera, Clock, Event, EventCode, Formation, Level, Message, Metrics, MsgType, Range,
    SchemaError, Share, State, decode,
)

__all__ = [
    "keys", "schema", "Camera", "Clock", "Event", "EventCode", "Formation", "Level", "Message",
    "Metrics", "MsgType", "Range", "SchemaError", "Share", "State", "decode",
]
