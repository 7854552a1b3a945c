"""HOT3D readers: a recording folder as released, and HOT3D-Clips ``clip-<ID>.tar`` files.

Both produce :class:`Episode` records in the project's convention: the trajectory is the pose of
the centre of the object's mesh bounding box (HOT3D's object origin shifted by the box centre, as
EgoScaler does), ``[p, r6]`` from ``T_world_object`` (translation in metres, quaternion **wxyz**),
resampled to ``fps`` (positions linearly, rotations by slerp), cut into clips of
``clip_seconds`` per object that moves at least ``min_displacement`` metres within the clip.
HOT3D has no fixture boxes: ``boxes`` is empty and ``points`` is empty, so such episodes are
scored with the trajectory metrics only (see ``docs/data-format.md``).

Recording folder (``dynamic_objects.csv``, ``headset_trajectory.csv``, ``metadata.json``,
``masks/*.csv``, ``object_library/instance.json`` + ``<uid>.glb``, the library possibly one or
two folders up): pose rows at timestamps that any pose-availability mask marks ``False`` are
dropped; resampled frames farther than ``max_gap`` seconds from a valid pose on either side are
invalid, and no clip spans an invalid frame.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tarfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

from ..checks import check_nonnegative, check_positive
from ..geometry import matrix_to_rot6d, quaternion_slerp, quaternion_to_matrix
from ..scene import Boxes
from .episode import PHASE_REST, PHASE_TRANSPORT, Episode
from .objects import CATEGORIES

__all__ = ["read_recording", "read_clip_tar", "load_object_library", "resample_poses", "MASKS_APPLIED"]

_POSE_COLUMNS = ["object_uid", "timestamp[ns]", "t_wo_x[m]", "t_wo_y[m]", "t_wo_z[m]", "q_wo_w", "q_wo_x", "q_wo_y", "q_wo_z"]
#: Mask files whose ``False`` rows remove object poses (others, e.g. visibility, are ignored).
MASKS_APPLIED = ("mask_object_pose_available.csv", "mask_qa_pass.csv")
_MM_THRESHOLD = 5.0  # a mesh larger than this many units is taken to be in millimetres


# ---------------------------------------------------------------------------------- object library
def load_object_library(folder: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """``{uid: {"name", "center" (3,), "size" (3,)}}`` from ``instance.json`` and ``<uid>.glb`` meshes.

    ``center``/``size``: the mesh's axis-aligned bounding box in the object frame, metres (a
    mesh whose extent exceeds 5 units is read as millimetres). Objects without a mesh get
    ``center = 0`` and ``size = 0`` (unknown).
    """
    folder = Path(folder)
    path = folder / "instance.json"
    try:
        instances = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the HOT3D object library ({exc})") from exc
    out = {}
    for uid, info in instances.items():
        entry = {"name": str(info.get("instance_name", uid)), "center": np.zeros(3), "size": np.zeros(3)}
        mesh_path = folder / f"{uid}.glb"
        if mesh_path.exists():
            import trimesh

            try:
                mesh = trimesh.load(mesh_path, force="mesh")
            except Exception as exc:
                raise ValueError(f"{mesh_path}: cannot load the object mesh ({exc})") from exc
            lo, hi = mesh.bounds
            scale = 1e-3 if float((hi - lo).max()) > _MM_THRESHOLD else 1.0
            entry["center"], entry["size"] = (lo + hi) / 2 * scale, (hi - lo) * scale
        out[str(uid)] = entry
    return out


def _find_library(recording: Path) -> Path | None:
    for base in (recording, recording.parent, recording.parent.parent):
        if (base / "object_library" / "instance.json").exists():
            return base / "object_library"
    return None


# ---------------------------------------------------------------------------------- resampling
def resample_poses(times: np.ndarray, positions: np.ndarray, quats: np.ndarray, fps: float, *, max_gap: float = 0.2
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample poses at ``times (N,)`` s (sorted) onto ``t0 + k / fps``.

    Returns ``positions (K, 3)`` (linear), ``quats (K, 4)`` wxyz (slerp via
    :func:`egoflow_warp.geometry.quaternion_slerp`) and ``valid (K,)``: ``False`` where the
    bracketing samples are more than ``max_gap`` s apart.
    """
    if len(times) < 2:
        return np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, dtype=bool)
    grid = times[0] + np.arange(int(np.floor((times[-1] - times[0]) * fps + 1e-9)) + 1) / fps
    hi = np.clip(np.searchsorted(times, grid, side="right"), 1, len(times) - 1)
    lo = hi - 1
    span = times[hi] - times[lo]
    w = np.clip((grid - times[lo]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    pos = positions[lo] * (1 - w[:, None]) + positions[hi] * w[:, None]
    q = quaternion_slerp(torch.from_numpy(quats[lo]), torch.from_numpy(quats[hi]), torch.from_numpy(w)).numpy()
    return pos, q, span <= max_gap + 1e-9


def _category(name: str) -> str:
    head = name.split("_")[0]
    return head if head in CATEGORIES else name


def _clips(uid: str, times: np.ndarray, pos: np.ndarray, quat: np.ndarray, *, library: dict[str, dict[str, Any]],
           scene_id: str, split: str, fps: float, clip_seconds: float, min_displacement: float, max_gap: float,
           history_fraction: float, source: str) -> list[Episode]:
    if not np.isfinite(pos).all() or not np.isfinite(quat).all():
        raise ValueError(f"object {uid}: non-finite poses")
    rp, rq, valid = resample_poses(times, pos, quat, fps, max_gap=max_gap)
    T = int(round(clip_seconds * fps))
    if T < 3:
        raise ValueError(f"clip_seconds: {clip_seconds} s at {fps} fps gives {T} frames; need at least 3")
    info = library.get(uid, {"name": uid, "center": np.zeros(3), "size": np.zeros(3)})
    out: list[Episode] = []
    start = 0
    while start + T <= len(rp):
        if not valid[start:start + T].all():
            start += int(np.argmin(valid[start:start + T])) + 1  # restart after the invalid frame
            continue
        p, q = rp[start:start + T], rq[start:start + T]
        if np.linalg.norm(p - p[0], axis=1).max() >= min_displacement:
            R = quaternion_to_matrix(torch.from_numpy(q))  # (T, 3, 3) object-to-world
            centre = torch.from_numpy(p) + R @ torch.from_numpy(np.asarray(info["center"], dtype=np.float64))
            traj = torch.cat([centre, matrix_to_rot6d(R)], dim=-1).float()
            speed = np.r_[0.0, np.linalg.norm(np.diff(centre.numpy(), axis=0), axis=1) * fps]
            phase = torch.from_numpy(np.where(speed > 0.02, PHASE_TRANSPORT, PHASE_REST).astype(np.uint8))
            name = str(info["name"])
            out.append(Episode(
                trajectory=traj, history_length=int(round(history_fraction * T)), fps=float(fps), boxes=Boxes.empty(),
                points=torch.zeros(0, 3), category=_category(name), prompt=f"move the {name.replace('_', ' ')}",
                object_size=torch.tensor(np.asarray(info["size"], dtype=np.float32)), scene_id=scene_id, split=split,
                phase=phase, mesh_id=f"hot3d/{uid}", episode_id=f"{scene_id}/{uid}/{len(out)}", source=source))
        start += T
    return out


# ---------------------------------------------------------------------------------- recordings
def _read_csv(path: Path, columns: list[str]) -> list[list[str]]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if not rows or [c.strip() for c in rows[0][: len(columns)]] != columns:
        raise ValueError(f"{path}: expected the header {columns}, got {rows[0] if rows else 'an empty file'}")
    return rows[1:]


def _masked_timestamps(recording: Path) -> set[int]:
    bad: set[int] = set()
    for name in MASKS_APPLIED:
        path = recording / "masks" / name
        if path.exists():
            for row in _read_csv(path, ["timestamp[ns]", "stream_id", "mask"]):
                if row[2].strip().lower() not in ("true", "1"):
                    bad.add(int(row[0]))
    return bad


def read_recording(path: str | os.PathLike, *, fps: float = 20.0, clip_seconds: float = 4.0, min_displacement: float = 0.05,
                   split: str = "test", object_library: str | os.PathLike | None = None, max_gap: float = 0.2,
                   history_fraction: float = 0.3) -> list[Episode]:
    """Episodes (one per clip of a moving object) of the HOT3D recording folder ``path``."""
    rec = Path(path)
    if not (rec / "dynamic_objects.csv").exists():
        raise ValueError(f"{rec}: not a HOT3D recording folder (no dynamic_objects.csv)")
    fps, clip_seconds = check_positive("fps", fps), check_positive("clip_seconds", clip_seconds)
    min_displacement, max_gap = check_nonnegative("min_displacement", min_displacement), check_nonnegative("max_gap", max_gap)
    if not 0 <= history_fraction <= 1:
        raise ValueError(f"history_fraction: expected a number in [0, 1], got {history_fraction!r}")
    try:
        meta = json.loads((rec / "metadata.json").read_text()) if (rec / "metadata.json").exists() else {}
    except json.JSONDecodeError as exc:
        raise ValueError(f"{rec / 'metadata.json'}: corrupt ({exc})") from exc
    scene_id = str(meta.get("recording_name", rec.name))
    lib_dir = Path(object_library) if object_library is not None else _find_library(rec)
    library = load_object_library(lib_dir) if lib_dir is not None else {}
    bad = _masked_timestamps(rec)
    per_object: dict[str, list[list[float]]] = {}
    csv_path = rec / "dynamic_objects.csv"
    for i, row in enumerate(_read_csv(csv_path, _POSE_COLUMNS)):
        try:
            ts = int(row[1])
            values = [float(v) for v in row[2:9]]
        except (ValueError, IndexError) as exc:
            raise ValueError(f"{csv_path}: malformed row {i + 2}: {row}") from exc
        if ts not in bad:
            per_object.setdefault(row[0].strip(), []).append([ts * 1e-9, *values])
    episodes: list[Episode] = []
    for uid in sorted(per_object):
        a = np.array(per_object[uid], dtype=np.float64)
        a = a[np.argsort(a[:, 0], kind="stable")]
        a = a[np.r_[True, np.diff(a[:, 0]) > 0]]  # one pose per timestamp
        episodes += _clips(uid, a[:, 0] - a[0, 0], a[:, 1:4], a[:, 4:8], library=library, scene_id=scene_id, split=split,
                           fps=fps, clip_seconds=clip_seconds, min_displacement=min_displacement, max_gap=max_gap,
                           history_fraction=history_fraction, source="hot3d")
    return episodes


# ---------------------------------------------------------------------------------- HOT3D-Clips
def _object_poses(objects: dict[str, Any], where: str) -> Iterable[tuple[str, np.ndarray, np.ndarray]]:
    for uid, ann in objects.items():
        ann = ann[0] if isinstance(ann, list) and ann else ann
        try:
            pose = ann["T_world_from_object"]
            t = np.asarray(pose["translation_xyz"], dtype=np.float64).reshape(3)
            q = np.asarray(pose["quaternion_wxyz"], dtype=np.float64).reshape(4)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where}: object {uid} has no valid T_world_from_object ({exc})") from exc
        yield str(uid), t, q


def _check_tar_complete(path: Path) -> None:
    """An uncompressed tar ends with two zero blocks; without them it was truncated (tarfile
    would silently return the members before the cut)."""
    try:
        with open(path, "rb") as f:
            head = f.read(6)
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(size - 1024, 0))
            tail = f.read()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if head[:2] == b"\x1f\x8b" or head[:3] == b"BZh" or head[:6] == b"\xfd7zXZ\x00":
        return  # compressed: the decompressor detects truncation
    if size % 512 or size < 1024 or tail.strip(b"\x00"):
        raise ValueError(f"{path}: truncated or corrupt tar (no end-of-archive marker)")


def read_clip_tar(path: str | os.PathLike, *, fps: float = 20.0, source_fps: float = 30.0, clip_seconds: float | None = None,
                  min_displacement: float = 0.05, split: str = "test", object_library: str | os.PathLike | None = None,
                  history_fraction: float = 0.3) -> list[Episode]:
    """Episodes of one HOT3D-Clips ``clip-<ID>.tar`` (``<FRAME>.objects.json`` per frame).

    Frame ``k`` is at ``k / source_fps`` s unless ``<FRAME>.info.json`` gives ``timestamp_ns``.
    ``clip_seconds=None`` makes one episode per moving object spanning the whole clip.
    """
    path = Path(path)
    fps, source_fps = check_positive("fps", fps), check_positive("source_fps", source_fps)
    if clip_seconds is not None:
        clip_seconds = check_positive("clip_seconds", clip_seconds)
    min_displacement = check_nonnegative("min_displacement", min_displacement)
    if not 0 <= history_fraction <= 1:
        raise ValueError(f"history_fraction: expected a number in [0, 1], got {history_fraction!r}")
    _check_tar_complete(path)
    frames: dict[int, dict[str, Any]] = {}
    try:
        with tarfile.open(path, "r") as tar:
            for member in tar.getmembers():
                name = Path(member.name).name
                stem, _, kind = name.partition(".")
                if kind not in ("objects.json", "info.json") or not stem.isdigit():
                    continue
                data = tar.extractfile(member)
                if data is None:
                    continue
                try:
                    frames.setdefault(int(stem), {})[kind] = json.load(io.TextIOWrapper(data, encoding="utf-8"))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}: member {member.name} is not valid JSON ({exc})") from exc
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise ValueError(f"{path}: corrupt, truncated or unreadable HOT3D-Clips tar ({type(exc).__name__}: {exc})") from exc
    order = sorted(k for k in frames if "objects.json" in frames[k])
    if len(order) < 2:
        raise ValueError(f"{path}: expected at least 2 frames with <FRAME>.objects.json, found {len(order)}")
    library = load_object_library(object_library) if object_library is not None else {}
    tracks: dict[str, list[list[float]]] = {}
    for k in order:
        info = frames[k].get("info.json", {})
        t = float(info["timestamp_ns"]) * 1e-9 if "timestamp_ns" in info else k / source_fps
        for uid, trans, quat in _object_poses(frames[k]["objects.json"], f"{path}:{k:06d}.objects.json"):
            tracks.setdefault(uid, []).append([t, *trans, *quat])
    scene_id = path.stem
    episodes: list[Episode] = []
    for uid in sorted(tracks):
        a = np.array(tracks[uid], dtype=np.float64)
        a = a[np.argsort(a[:, 0], kind="stable")]
        times = a[:, 0] - a[0, 0]
        seconds = clip_seconds if clip_seconds is not None else np.floor(times[-1] * fps + 1e-9) / fps + 1.0 / fps
        episodes += _clips(uid, times, a[:, 1:4], a[:, 4:8], library=library, scene_id=scene_id, split=split, fps=fps,
                           clip_seconds=float(seconds), min_displacement=min_displacement, max_gap=max(0.2, 2.5 / source_fps),
                           history_fraction=history_fraction, source="hot3d_clips")
    return episodes
