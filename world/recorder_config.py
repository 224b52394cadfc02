"""Where a recording goes: a settings object apart from world.viz, so a process can be told to
record (and pass this on) without importing the Rerun SDK itself."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RecorderConfig:
    path: str | None = None  # write an .rrd here
    viewer_url: str | None = None  # stream to a viewer at this gRPC url
    spawn: bool = False  # spawn a local viewer
    recording_id: str = "bwexplore"
