"""The daemon's flight recorder (service ``recorder``, ``amrd/services/recorder.py``): the bus
to rotating MCAP files in a folder, stopping above a free-disk-space floor."""

from __future__ import annotations

from typing import Literal

from pydantic import field_validator

from .base import Field, Section


class RecorderConfig(Section):
    topics: list[str] = Field(default_factory=lambda: ["**"], description="relative topic patterns to record (zenoh wildcards)")
    folder: str = Field("recordings", min_length=1, description="folder of the recordings (created if missing; relative to the working directory)")
    file_prefix: str = Field("amrd", pattern=r"^[A-Za-z0-9_.-]+$", description="file names: <prefix>_<UTC date-time>.mcap")
    compression: Literal["zstd", "lz4", "none"] = Field("zstd", description="chunk compression")
    chunk_period_s: float = Field(1.0, gt=0, le=60, description="a chunk is closed at least this often: what a crash can lose (s)")
    chunk_size_kib: int = Field(1024, ge=16, le=65536, description="uncompressed chunk size (KiB)")
    rotate_size_mb: float = Field(256.0, gt=0, description="start a new file when the current one passes this size (MB)")
    rotate_period_s: float = Field(600.0, gt=0, description="start a new file after this long (s)")
    max_files: int = Field(0, ge=0, description="keep at most this many recordings of this prefix, deleting the oldest (0: keep all)")
    min_free_mb: float = Field(500.0, ge=0, description="stop recording (health degraded) while the folder's disk has less free space (MB)")
    disk_check_period_s: float = Field(2.0, gt=0, le=60, description="how often the free space is checked (s)")
    ros_views: bool = Field(True, description="also write the ROS 2 views (/scan, /map, /tf, ...) beside the raw channels")
    nice: int = Field(10, ge=0, le=19, description="CPU priority of the recorder process below the daemon's (nice increment): under load the control path gets the CPU first")

    @field_validator("topics")
    @classmethod
    def _patterns(cls, topics: list[str]) -> list[str]:
        from amrd.record.topics import TopicPatternError, check_patterns

        try:
            return check_patterns(topics)
        except TopicPatternError as exc:
            raise ValueError(str(exc)) from None
