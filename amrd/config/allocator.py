"""The daemon's malloc policy (``amrd/allocator.py``): arenas, thresholds, the periodic trim."""

from __future__ import annotations

from .base import Field, Section


class AllocatorConfig(Section):
    # glibc's default is 8 x cores arenas (zenoh's Rust runtime runs about 40 threads): each keeps
    # what was freed in it. Python's main thread has the main arena; the others share these.
    arena_max: int = Field(2, ge=0, le=1024, description="most glibc malloc arenas in the daemon's process (0: glibc's default, 8 x cores); set before the bus opens, before zenoh's threads exist")
    # glibc's own threshold starts at 128 kB and rises to the largest mapped block freed (up to
    # 32 MB: one 5 MB message, and every buffer up to 5 MB is carved out of an arena from then on)
    mmap_threshold_kb: int = Field(256, ge=0, le=32768, description="blocks from this size up get their own mapping, unmapped when freed (kB; 0: glibc's dynamic threshold)")
    trim_threshold_kb: int = Field(1024, ge=0, le=1 << 20, description="free memory at the top of an arena beyond this is given back at once (kB; 0: glibc's default, twice the mmap threshold)")
    # between two trims 30 s apart the main arena kept up to 10 MB of freed holes in the soak; a
    # trim costs about 3 ms of the loop (9 ms at most), so every 10 s is 0.03 % of a core; in a
    # thread it cost the loop more, not less (README, bench trim), so it runs on the loop
    trim_period_s: float = Field(10.0, ge=0.0, le=3600.0, description="period of malloc_trim(0) in the daemon's health loop: free pages inside the arenas back to the system (s; 0: never)")
