"""Datasets: the synthetic kitchen benchmark, the on-disk format, torch datasets, HOT3D.

Public names load lazily so ``import egoflow_warp.data`` stays light (trimesh, warp and the
HOT3D reader load only when used):

* :class:`Episode`, :func:`read_episodes`, :func:`read_scenes`, :class:`DatasetWriter`,
  :func:`write_dataset` — the versioned on-disk format (``docs/data-format.md``);
* :class:`TrajectoryDataset`, :func:`collate` — model inputs for training/evaluation;
* :class:`Normalizer` — per-channel trajectory normalisation saved with checkpoints;
* :func:`generate_room`, :func:`generate_episodes`, :func:`synthesize` — the procedural kitchens;
* :mod:`hot3d` — the HOT3D recording and HOT3D-Clips readers.
"""

from __future__ import annotations

from ..lazy import lazy_exports

_LAZY = {
    "Episode": "episode",
    "Scene": "episode",
    "PHASES": "episode",
    "read_episodes": "format",
    "read_scenes": "format",
    "read_manifest": "format",
    "DatasetWriter": "format",
    "write_dataset": "format",
    "FORMAT_VERSION": "format",
    "TrajectoryDataset": "dataset",
    "collate": "dataset",
    "Normalizer": "normalizer",
    "generate_room": "synthetic",
    "generate_episodes": "synthetic",
    "synthesize": "synthetic",
}
_SUBMODULES = {"hot3d", "synthetic", "format", "dataset", "normalizer", "episode", "stats", "cli", "pointcloud",
               "kitchen_layout", "kitchen_parts", "planner", "tasks", "objects", "boxcheck", "trajectory"}

__all__ = [*_LAZY, "hot3d"]


__getattr__, __dir__ = lazy_exports(__name__, globals(), _LAZY, _SUBMODULES)
