"""The Foxglove view as a daemon service (``viewer``, ``amrd/services/viewer.py``); ``amrd view``
is the same bridge in its own process (preferred on the robot: nothing of it on the daemon's loop)."""

from __future__ import annotations

from .base import Field, Section


class ViewerConfig(Section):
    host: str = Field("127.0.0.1", min_length=1, description="address the Foxglove WebSocket server listens on (0.0.0.0: every interface)")
    port: int = Field(8765, ge=1, le=65535, description="WebSocket port (Foxglove's default 8765)")
    message_backlog_messages: int = Field(64, ge=1, le=10000, description="messages queued per viewer; beyond, a slow viewer's frames are dropped")
