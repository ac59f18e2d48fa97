"""Synthetic training data: pose sources, the dataset builder and the on-disk dataset reader.

`sources.py` reads clips (mocap folders through `cascade_torch.mocap`, or the
embedded procedural motion of `procedural.py`); `build.py` places, shapes and
renders their poses into a dataset folder (`python -m cascade_torch.data.build
+data=NAME`); `dataset.py` defines that folder's compact memory-mapped format and
`DepthDataset`, the reader with the clip-held-out and random-frame splits.
"""

from .clips import Clip, ClipSource
from .dataset import DatasetError, DatasetWriter, DepthDataset, clip_split, random_frame_split
from .procedural import ProceduralSource, body_bounds, generate_clip
from .sources import MocapFolderSource, make_source, shared_data_dir

__all__ = [
    "Clip",
    "ClipSource",
    "DatasetError",
    "DatasetWriter",
    "DepthDataset",
    "MocapFolderSource",
    "ProceduralSource",
    "body_bounds",
    "clip_split",
    "generate_clip",
    "make_source",
    "random_frame_split",
    "shared_data_dir",
]
