"""Training-sample files: the one contract between generation and training (Section 4.2).

Layout of a sample directory ``DIR``::

    DIR/meta.json              {"format": 1, "scene", "variant", "scene_digest", "collider",
                                "material", "subspace": {"n_handles", "n_dof"}, "sampling",
                                "solver", ...}
    DIR/samples/{index:06d}.npz one solved sample (arrays below)
    DIR/failed.jsonl           one JSON line per failed solve: {"index", "reason", ...}

Arrays of one sample (``SAMPLE_KEYS``):

    q (D,) float64               subspace state (object = world frame)
    R (3, 3) float64, t (3,)     collider pose in world: p_world = R p_collider + t
    depth () float               penetration depth [m]
    contact_node () int          surface node the collider was aimed at
    config_index () int          object configuration (validation is split by it)
    rotation_index () int        collider rotation sample
    r (n, 3) float32             target displacement at every tet node, COLLIDER frame
                                 (r = R^T d, d the null-space FEM displacement; Eq. 2)
    converged () bool, iterations () int, residual () float, seconds () float

Sample files are written to a temporary name and renamed, so a file that exists is
complete: an interrupted generation resumes from ``SampleSet(dir).indices()``.
"""
from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from ..errors import DataError

FORMAT = 1
# [m] a sample whose target displacement stays below this everywhere had no contact (a
# star's notch over the contact node): the report and the projected loss leave it out
NO_CONTACT = 1e-6
SAMPLE_KEYS = ("q", "R", "t", "depth", "contact_node", "config_index", "rotation_index",
               "r", "converged", "iterations", "residual", "seconds")
META_KEYS = ("format", "scene", "variant", "scene_digest", "collider", "subspace")


def sample_path(directory: str | Path, index: int) -> Path:
    return Path(directory) / "samples" / f"{int(index):06d}.npz"


def write_sample(directory: str | Path, index: int, **arrays) -> Path:
    """Write sample ``index`` atomically (tmp file + rename). Missing keys are an error."""
    missing = [k for k in SAMPLE_KEYS if k not in arrays]
    if missing:
        raise DataError(f"sample {index}: missing arrays {missing}; expected {list(SAMPLE_KEYS)}")
    out = {k: np.asarray(v) for k, v in arrays.items()}
    out["r"] = out["r"].astype(np.float32)
    if out["r"].ndim != 2 or out["r"].shape[1] != 3:
        raise DataError(f"sample {index}: r must be (n, 3), got {out['r'].shape}")
    if out["R"].shape != (3, 3) or out["t"].shape != (3,):
        raise DataError(f"sample {index}: R must be (3, 3) and t (3,), got "
                        f"{out['R'].shape} and {out['t'].shape}")
    path = sample_path(directory, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **out)
    os.replace(tmp, path)
    return path


def write_meta(directory: str | Path, meta: dict) -> Path:
    """Write DIR/meta.json (atomically). ``format`` is filled in when absent."""
    meta = dict(meta)
    meta.setdefault("format", FORMAT)
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise DataError(f"meta.json: missing keys {missing}; expected at least {list(META_KEYS)}")
    path = Path(directory) / "meta.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".meta.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True, default=_jsonable))
    os.replace(tmp, path)
    return path


def append_failed(directory: str | Path, index: int, reason: str, **extra) -> None:
    """Record a failed solve as one line of DIR/failed.jsonl (never dropped silently)."""
    path = Path(directory) / "failed.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = {"index": int(index), "reason": str(reason), **extra}
    with open(path, "a") as f:
        f.write(json.dumps(rec, default=_jsonable) + "\n")


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class SampleSet:
    """Read-only view of a sample directory.

    ``len(s)`` samples; ``s[i]`` the i-th (in index order) as a dict of arrays;
    ``s.load(index)`` by file index; ``s.indices()`` sorted (k,) int64 file indices;
    ``s.meta`` the meta.json mapping; ``s.failed()`` the failed-solve records.
    """

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        meta_path = self.directory / "meta.json"
        if not meta_path.is_file():
            raise DataError(f"{meta_path}: not found (expected a sample directory with meta.json)")
        try:
            self.meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{meta_path}: not valid JSON: {e}") from e
        if not isinstance(self.meta, dict) or self.meta.get("format") != FORMAT:
            found = self.meta.get("format") if isinstance(self.meta, dict) else type(self.meta).__name__
            raise DataError(f"{meta_path}: expected format {FORMAT}, found {found!r}")
        missing = [k for k in META_KEYS if k not in self.meta]
        if missing:
            raise DataError(f"{meta_path}: missing keys {missing}")
        self._indices = self._scan()

    def _scan(self) -> np.ndarray:
        d = self.directory / "samples"
        if not d.is_dir():
            return np.zeros(0, np.int64)
        idx = [int(p.stem) for p in d.glob("*.npz") if p.stem.isdigit()]
        return np.array(sorted(idx), dtype=np.int64)

    def refresh(self) -> None:
        self._indices = self._scan()

    def indices(self) -> np.ndarray:
        return self._indices.copy()

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample position {i} out of range for {len(self)} samples")
        return self.load(int(self._indices[i]))

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def load(self, index: int) -> dict:
        """Sample ``index`` as a dict of arrays (plus ``index``); DataError if unreadable."""
        path = sample_path(self.directory, index)
        try:
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
        except FileNotFoundError as e:
            raise DataError(f"{path}: not found") from e
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise DataError(f"{path}: unreadable sample file ({e})") from e
        missing = [k for k in SAMPLE_KEYS if k not in out]
        if missing:
            raise DataError(f"{path}: missing arrays {missing}")
        n_dof = self.meta["subspace"].get("n_dof")
        if n_dof is not None and out["q"].shape != (n_dof,):
            raise DataError(f"{path}: q must be ({n_dof},) per meta.json, got {out['q'].shape}")
        out["index"] = np.int64(index)
        return out

    def failed(self) -> list[dict]:
        path = self.directory / "failed.jsonl"
        if not path.is_file():
            return []
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
