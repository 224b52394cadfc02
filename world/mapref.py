"""A map named by a string: a file path (PNG, NPY, map_server YAML), or ``generated:SEED`` for a
seeded dungeon. The one parser of that string (benchmark records, sweeps, run headers use it)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

PREFIX = "generated:"


@dataclass(frozen=True)
class MapRef:
    text: str

    @classmethod
    def generated(cls, seed: int) -> "MapRef":
        return cls(f"{PREFIX}{int(seed)}")

    @property
    def seed(self) -> int | None:
        """The dungeon seed of a generated map; None for a file."""
        return int(self.text[len(PREFIX):]) if self.text.startswith(PREFIX) else None

    @property
    def label(self) -> str:
        """The name in records and tables: ``generated:SEED`` or the file's stem."""
        return self.text if self.seed is not None else Path(self.text).stem

    @property
    def stem(self) -> str:
        """A short file-name-safe name: ``genSEED`` or the file's stem."""
        return f"gen{self.seed}" if self.seed is not None else Path(self.text).stem

    def load(self, cell_size: float | None = None, start_xy=None):
        from world.maps import generate_dungeon, load_map

        if self.seed is not None:
            return generate_dungeon(self.seed)
        return load_map(self.text, cell_size, start_xy)

    def digest(self) -> str | None:
        """A map file's content (with a YAML's image): a map edited in place is a new map. None for
        a generated one (its seed is its content)."""
        if self.seed is not None:
            return None
        p = Path(self.text)
        h = hashlib.sha256(p.read_bytes())
        if p.suffix.lower() in (".yaml", ".yml"):
            from world.rosmap import read_meta

            h.update(read_meta(p).image.read_bytes())
        return h.hexdigest()[:16]
