"""What a pose source yields: `Clip` (one motion on our skeleton) and the `ClipSource` interface."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, Optional

from torch import Tensor


@dataclass
class Clip:
    """One motion clip on our skeleton.

    Attributes:
        id: unique, stable name (the file path relative to the data folder for
            mocap, `procedural/<seed>/<k>` for the procedural source).
        q: (T, 38) float32 joint coordinates, radians (root translation metres,
            camera frame: y down).
        fps: frames per second of `q`.
        bones: (n_bones,) float32 lengths and radii of the subject `q` was made
            for, or None for the skeleton's default bones.
        floor_y: camera-frame y of the floor under the clip (metres, +y down),
            None when unknown (the builder then estimates it from the feet).
        meta: free-form description (what the clip shows, where it came from).
    """

    id: str
    q: Tensor
    fps: float = 30.0
    bones: Optional[Tensor] = None
    floor_y: Optional[float] = None
    meta: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.q.dim() != 2 or self.q.shape[1] != 38:
            raise ValueError(f"clip {self.id!r}: q must have shape (T, 38), got {list(self.q.shape)}")

    def __len__(self) -> int:
        return int(self.q.shape[0])


class ClipSource:
    """Base of the pose sources: `len(src)`, `src.ids`, `src.load(k) -> Clip`, iteration."""

    @property
    def ids(self) -> List[str]:
        raise NotImplementedError

    def load(self, k: int) -> Clip:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.ids)

    def __iter__(self) -> Iterator[Clip]:
        for k in range(len(self)):
            yield self.load(k)
