"""The data module: builds (or reuses) the cached rendered dataset a run's config names, and its splits.

A dataset is cached under a hash of the settings that change its bytes, behind a file lock,
so parallel runs of one sweep build it once.
"""

import contextlib
import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

from ..io.atomic import PathLike

log = logging.getLogger("cascade_torch.module")

# Bump when the meaning of a cached dataset changes without its config changing.
_CACHE_VERSION = 1
# Keys of the data config that do not change the frames: where they go, which split is read,
# and the builder's parallelism (its output is the same for any number of workers / threads).
_NOT_HASHED = ("path", "output", "protocol", "workers", "threads", "prefetch", "verify", "on_error")
# Keys added after datasets were cached, left out of the hash while they are off (null), so
# that the caches of configs that do not use them keep their names.
_HASHED_WHEN_SET = ("truncate", "mirror")


def _container(node: Any) -> Any:
    """A DictConfig / ListConfig / mapping as plain resolved containers."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(node, (DictConfig, ListConfig)):
            return OmegaConf.to_container(node, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    if isinstance(node, Mapping):
        return {str(k): _container(v) for k, v in node.items()}
    if isinstance(node, (list, tuple)):
        return [_container(v) for v in node]
    return node


def data_spec(data: Mapping[str, Any], camera: Optional[Mapping[str, Any]], body: Optional[Mapping[str, Any]],
              seed: int) -> Dict[str, Any]:
    """Everything that determines the frames of a built dataset, as plain JSON-able data."""
    d = {k: v for k, v in _container(data).items()
         if k not in _NOT_HASHED and not (k in _HASHED_WHEN_SET and v is None)}
    src = d.get("source")
    if isinstance(src, dict) and src.get("kind") == "mocap" and src.get("root") is None:
        from ..data.sources import shared_data_dir

        d["source"] = {**src, "root": str(shared_data_dir().resolve())}
    return {"version": _CACHE_VERSION, "data": d, "camera": _container(camera), "body": _container(body),
            "seed": int(seed)}


def spec_hash(spec: Mapping[str, Any]) -> str:
    """16 hex digits of the SHA-256 of the spec's canonical JSON."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:16]


@contextlib.contextmanager
def _file_lock(path: Path):
    """Exclusive advisory lock (released by the kernel if the process dies)."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


class DepthDataModule:
    """Builds or reuses a dataset and serves its splits (the LightningDataModule of the project).

    Args:
        data: the `data` config (conf/data/*.yaml); `data.path` (if set) is used as is.
        camera: the `camera` config (`_target_` dict) the frames are rendered with.
        body: the `body` config (`_target_` dict) of the sampled body shapes.
        seed: the build seed.
        cache_dir: folder of built datasets, one sub-folder per config hash.
        protocol: "clip" or "random_frame" split of the dataset folder.
    """

    def __init__(self, data: Mapping[str, Any], camera: Optional[Mapping[str, Any]] = None,
                 body: Optional[Mapping[str, Any]] = None, seed: int = 0,
                 cache_dir: PathLike = "outputs/datasets", protocol: Optional[str] = None) -> None:
        self.data_cfg = _container(data)
        self.camera_cfg = _container(camera) if camera is not None else None
        self.body_cfg = _container(body) if body is not None else None
        self.seed = int(seed)
        self.cache_dir = Path(cache_dir)
        self.protocol = protocol or self.data_cfg.get("protocol") or "clip"
        self.spec = data_spec(self.data_cfg, self.camera_cfg, self.body_cfg, self.seed)
        self.hash = spec_hash(self.spec)
        given = self.data_cfg.get("path")
        self.path = Path(given) if given else self.cache_dir / self.hash
        self.built_now = False
        self.rebuilt_damaged = False
        self._checked = False
        self.build_seconds = 0.0
        # the files were checked in prepare_data; the split readers need not hash them again
        self.verify = str(self.data_cfg.get("verify", "full"))
        self._datasets: Dict[str, Any] = {}

    @classmethod
    def from_config(cls, cfg: Any, protocol: Optional[str] = None) -> "DepthDataModule":
        """From a composed train/evaluate config (keys data, camera, body, seed, paths.dataset_cache)."""
        return cls(cfg.data, cfg.get("camera"), cfg.get("body"), int(cfg.get("seed", 0)),
                   cfg.paths.dataset_cache, protocol)

    def _verified(self) -> bool:
        """Whether the folder at `self.path` is a finished dataset whose files match its manifest.

        Raises:
            DatasetError: it is damaged and is the user's (`data.path`), not our cache.
        """
        from ..data.dataset import MANIFEST, DatasetError, verify_files

        if not (self.path / MANIFEST).is_file():
            return False
        if self._checked:
            return True
        try:
            try:
                manifest = json.loads((self.path / MANIFEST).read_text(encoding="utf-8"))
            except (OSError, ValueError) as e:
                raise DatasetError(f"{self.path} is damaged: its {MANIFEST} cannot be read ({e})") from None
            verify_files(self.path, manifest if isinstance(manifest, dict) else {}, self.verify)
        except DatasetError as e:
            if self.data_cfg.get("path"):
                raise DatasetError(f"data.path: {e}; rebuild it or pass another data.path") from None
            # our own cache: never train on it; move it aside and build it again
            log.warning("cached dataset %s is damaged (%s); rebuilding it", self.path, e)
            import os
            import shutil

            aside = self.path.with_name(f"{self.path.name}.damaged.partial-{os.getpid()}")
            os.replace(self.path, aside)
            shutil.rmtree(aside, ignore_errors=True)
            self.rebuilt_damaged = True
            return False
        self._checked = True
        return True

    def prepare_data(self, client: Optional[Any] = None) -> None:
        """Build the dataset into the cache unless it is there (or `data.path` is given).

        Args:
            client: a Dask `distributed.Client` whose workers render the frames
                (`trainer.backend=dask`); None renders as `data.workers` says. The bytes
                are the same either way.

        Either way the dataset's files are first compared with the checksums of its
        manifest (`data.verify`: full by default, once per run; quick; none): a damaged
        cache is rebuilt, a damaged `data.path` is refused.

        Raises:
            FileNotFoundError: `data.path` is not a finished dataset.
            DatasetError: `data.path` is damaged.
        """
        from ..data.dataset import MANIFEST

        if self.data_cfg.get("path"):
            if not self._verified():
                raise FileNotFoundError(f"data.path: {self.path} is not a finished dataset (no {MANIFEST})")
            return
        if (self.path / MANIFEST).is_file() and self._verified():
            return
        from ..io.atomic import clean_stale

        clean_stale(self.cache_dir)  # partial folders and temporary files of killed builds (dead PIDs only)
        # One builder per dataset, also across the parallel jobs of a sweep.
        with _file_lock(self.cache_dir / f".{self.hash}.lock"):
            if (self.path / MANIFEST).is_file() and self._verified():
                return
            from omegaconf import OmegaConf

            from ..data.build import build

            cfg = OmegaConf.create({
                "data": {**self.data_cfg, "output": str(self.path)},
                "camera": self.camera_cfg, "body": self.body_cfg, "seed": self.seed,
            })
            log.info("building dataset %s into %s", self.data_cfg.get("name", ""), self.path)
            t0 = time.perf_counter()
            summary = build(cfg, client=client)
            self.build_seconds = time.perf_counter() - t0
            self.built_now = True
            self._checked = True  # just written and renamed into place by this process
            log.info("dataset built: %s frames in %.1f s", summary.get("frames"), self.build_seconds)
            (self.cache_dir / f"{self.hash}.spec.json").write_text(json.dumps(self.spec, indent=1, sort_keys=True))

    def setup(self, stage: str) -> None:
        """Open the splits a stage needs: fit -> train + val, validate -> val, test -> test."""
        need = {"fit": ("train", "val"), "validate": ("val",), "val": ("val",), "test": ("test",),
                "train": ("train",)}.get(stage, (stage,))
        for split in need:
            self.dataset(split)

    def dataset(self, split: str):
        """The `DepthDataset` of `split` ("train", "val", "test"), opened once; None if empty."""
        from ..data.dataset import DepthDataset

        if split not in self._datasets:
            level = "none" if self._checked else "quick"  # checked whole in prepare_data already
            ds = DepthDataset(self.path, split=split, protocol=self.protocol, verify=level)
            self._datasets[split] = ds if len(ds) > 0 else None
        return self._datasets[split]

    @property
    def camera(self):
        """The camera of the dataset folder (what the frames were rendered with)."""
        for ds in self._datasets.values():
            if ds is not None:
                return ds.camera
        return self.dataset("train").camera

    def describe(self) -> Dict[str, Any]:
        """Path, hash, protocol and split sizes, for metrics.json."""
        out: Dict[str, Any] = {"path": str(self.path), "hash": self.hash, "protocol": self.protocol,
                               "built_now": self.built_now, "build_seconds": self.build_seconds}
        out["frames"] = {s: (len(d) if d is not None else 0) for s, d in self._datasets.items()}
        return out
