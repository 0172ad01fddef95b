"""SkillLibrary: the paper's D = {(s_i, phi_i, c_i, m_i)} on disk, with retrieval and the duplicate gate.

Layout of a library directory::

    index.json                         written last, atomically; names every live file with its sha256
    skills/<id>/r<rev>/adapter.safetensors     phi_i: the caller's tensors (LoRA + LocHead + critic ...)
    skills/<id>/r<rev>/descriptor.safetensors  c_i ('centroid', (d,)) and the K description embeddings ((K, d))
    skills/<id>/r<rev>/texts.json              the K description texts
    skills/<id>/r<rev>/metadata.json           m_i: task spec, team size, training stats, backbone hash,
                                               parent skill, history of updates
    .lock                              advisory lock held by writers

Writes: every file goes to a temp name, is fsynced, `os.replace`d into place and its directory fsynced. An update
writes a NEW revision directory and only then the index, so a process killed at any moment leaves either the old
index (old revision intact) or the new one (new revision complete); unreferenced revision directories are removed
by the next writer. Every file's sha256 is in the index and the index carries a checksum of itself, so a flipped
byte or a hand edit is reported with the file's name. Loading reads JSON and safetensors only; nothing is
unpickled or executed.

Retrieval is ``argmin_i ||q - c_i||_2`` (optionally among entries whose facts match ``where``); the update rule
updates the nearest entry when its distance is below the duplicate gate tau and inserts a new entry otherwise.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "conquer-skill-library"
VERSION = 1
INDEX = "index.json"
FILES = ("adapter.safetensors", "descriptor.safetensors", "texts.json", "metadata.json")

MINILM_TAU = 0.15
"""Duplicate gate for all-MiniLM-L6-v2 descriptors (L2 between centroids), calibrated in docs/library.md: above the
largest centroid distance between two independent K=16 re-descriptions of one task, below the smallest centroid
distance between two different canonical tasks (flat vs rough twins)."""
DEFAULT_TAU = {
    "sentence-transformers/all-MiniLM-L6-v2": MINILM_TAU,
    "Qwen/Qwen3-Embedding-0.6B": 0.125,  # the paper's value for its embedder
}
FACT_KEYS = ("num_robots", "shape", "terrain")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class LibraryError(RuntimeError):
    """A library operation cannot proceed; the message names the value or file and the fix."""


class LibraryCorruptError(LibraryError):
    """A library file does not match its recorded checksum, or cannot be parsed."""

    def __init__(self, file: str | os.PathLike, why: str):
        self.file = str(file)
        super().__init__(f"skill library file {self.file}: {why}. The library refuses to load it; restore the file "
                         "from a backup, or open with verify=False and remove the entry (SkillLibrary.remove)")


class EmbedderMismatchError(LibraryError):
    """Descriptors of different embedders (or dimensions) would be mixed in one library."""


# ----------------------------------------------------------------------------------------------------------
# Atomic file helpers
# ----------------------------------------------------------------------------------------------------------

def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> str:
    """Write `data` to `path` atomically (temp + fsync + replace + dir fsync); returns its sha256."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return hashlib.sha256(data).hexdigest()


def _json_bytes(obj, where: str) -> bytes:
    try:
        return json.dumps(obj, indent=1, sort_keys=True, allow_nan=False).encode()
    except (TypeError, ValueError) as e:
        raise LibraryError(f"{where} is not plain JSON ({e}); use str/int/float/bool/list/dict values, finite "
                           "numbers, and convert tensors or numpy values with .tolist()") from None


def _index_checksum(body: dict) -> str:
    body = {k: v for k, v in body.items() if k != "checksum"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode()).hexdigest()


def facts_from_metadata(metadata: dict) -> dict:
    """Routing facts (robot count, shape, terrain) from metadata keys or from a `TaskSpec.to_dict()` under 'task'."""
    out = {k: metadata[k] for k in FACT_KEYS if k in metadata}
    task = metadata.get("task")
    if isinstance(task, dict):
        if "num_robots" not in out and "num_robots" in task:
            out["num_robots"] = task["num_robots"]
        if "shape" not in out and isinstance(task.get("object"), dict) and "shape" in task["object"]:
            out["shape"] = task["object"]["shape"]
        if "terrain" not in out and isinstance(task.get("terrain"), dict) and "kind" in task["terrain"]:
            out["terrain"] = task["terrain"]["kind"]
    return out


# ----------------------------------------------------------------------------------------------------------
# Entries and results
# ----------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SkillEntry:
    """One library entry (s_i, c_i, m_i); phi_i is loaded on demand with `SkillLibrary.load_tensors`."""

    id: str
    revision: int
    dir: str
    """Revision directory relative to the library root."""
    task_id: str | None
    facts: dict
    centroid: np.ndarray
    """c_i: mean of the K description embeddings, (d,) float32 (not renormalised, as in the paper)."""
    num_descriptions: int
    files: dict
    """File name -> sha256."""
    metadata: dict
    created: float
    updated: float

    def summary(self) -> dict:
        return {"id": self.id, "task_id": self.task_id, "revision": self.revision, "facts": self.facts,
                "num_descriptions": self.num_descriptions, "updates": len(self.metadata.get("history", [])) - 1,
                "parent_skill": self.metadata.get("parent_skill")}


@dataclass(frozen=True)
class UpdateResult:
    action: str
    """'insert' or 'update'."""
    entry_id: str
    distance: float | None
    """L2 distance from the new descriptor to the nearest existing centroid (None for the first entry)."""
    nearest_id: str | None
    tau: float


# ----------------------------------------------------------------------------------------------------------
# The library
# ----------------------------------------------------------------------------------------------------------

class SkillLibrary:
    """A directory of skills with a JSON index. See the module docstring for layout and guarantees.

    ``SkillLibrary(path, embedder_name)`` opens an existing library (checking that it was built with that
    embedder) or creates an empty one. ``dim`` and ``tau`` apply at creation; tau defaults to the calibrated
    value for known embedders (`DEFAULT_TAU`).
    """

    def __init__(self, path: str | os.PathLike, embedder_name: str | None = None, *, dim: int | None = None,
                 tau: float | None = None, create: bool = True, verify: bool = True):
        self.path = Path(path)
        self._write_hook = None  # tests: called as hook(stage) between the steps of a write
        index = self.path / INDEX
        if index.exists():
            self._load(verify=verify)
            if embedder_name is not None and embedder_name != self.embedder_name:
                raise EmbedderMismatchError(
                    f"library {self.path} holds descriptors of embedder {self.embedder_name!r} (dim {self.dim}); "
                    f"got {embedder_name!r}. Embedders never mix in one library: use {self.embedder_name!r} or "
                    "another library directory")
            if dim is not None and self.dim is not None and dim != self.dim:
                raise EmbedderMismatchError(f"library {self.path} has dim {self.dim}, got dim={dim}")
            return
        if not create:
            raise LibraryError(f"no skill library at {self.path} (no {INDEX}); create one with "
                               f"SkillLibrary.create(path, embedder_name) or pass an existing directory")
        if not embedder_name:
            raise LibraryError(f"creating a library at {self.path} needs embedder_name (e.g. the embedder's .name)")
        if tau is None:
            if embedder_name not in DEFAULT_TAU:
                raise LibraryError(f"no calibrated duplicate gate for embedder {embedder_name!r}; pass tau= "
                                   f"(known: {DEFAULT_TAU})")
            tau = DEFAULT_TAU[embedder_name]
        self._check_tau(tau)
        if self.path.exists() and any(p.name != ".lock" for p in self.path.iterdir()):
            raise LibraryError(f"{self.path} exists, is not empty and has no {INDEX}; choose an empty or new directory")
        self.path.mkdir(parents=True, exist_ok=True)
        now = time.time()
        self._index = {"format": FORMAT, "version": VERSION, "embedder": {"name": embedder_name, "dim": dim},
                       "tau": float(tau), "next_id": 1, "generation": 0, "created": now, "entries": []}
        self._entries: dict[str, SkillEntry] = {}
        with self._lock():
            self._write_index()

    # ---- construction helpers ------------------------------------------------------------------------
    @classmethod
    def create(cls, path, embedder_name: str, dim: int | None = None, tau: float | None = None) -> "SkillLibrary":
        if (Path(path) / INDEX).exists():
            raise LibraryError(f"a skill library already exists at {path}; open it with SkillLibrary.open")
        return cls(path, embedder_name, dim=dim, tau=tau, create=True)

    @classmethod
    def open(cls, path, embedder_name: str | None = None, verify: bool = True) -> "SkillLibrary":
        return cls(path, embedder_name, create=False, verify=verify)

    @staticmethod
    def _check_tau(tau) -> None:
        if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0):
            raise LibraryError(f"tau={tau!r}: the duplicate gate must be a positive L2 distance")

    @property
    def embedder_name(self) -> str:
        return self._index["embedder"]["name"]

    @property
    def dim(self) -> int | None:
        return self._index["embedder"]["dim"]

    @property
    def tau(self) -> float:
        return float(self._index["tau"])

    # ---- reading -------------------------------------------------------------------------------------
    def _read_verified(self, rel: str, sha: str | None, verify: bool = True) -> bytes:
        p = self.path / rel
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise LibraryCorruptError(p, "is missing") from None
        if verify and sha is not None and hashlib.sha256(data).hexdigest() != sha:
            raise LibraryCorruptError(p, "does not match the sha256 recorded in index.json (flipped bytes or a "
                                         "hand edit)")
        return data

    def _load(self, verify: bool = True) -> None:
        ip = self.path / INDEX
        try:
            index = json.loads(ip.read_bytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise LibraryCorruptError(ip, f"is not valid JSON ({e})") from None
        if not isinstance(index, dict) or index.get("format") != FORMAT:
            raise LibraryCorruptError(ip, f"is not a {FORMAT} index")
        if index.get("version") != VERSION:
            raise LibraryError(f"{ip} has format version {index.get('version')!r}; this code reads version {VERSION}")
        if verify and index.get("checksum") != _index_checksum(index):
            raise LibraryCorruptError(ip, "does not match its own checksum (hand edited?)")
        from safetensors.numpy import load as st_load

        entries = {}
        for e in index["entries"]:
            files = e["files"]
            meta = json.loads(self._read_verified(f"{e['dir']}/metadata.json", files["metadata.json"], verify))
            desc = st_load(self._read_verified(f"{e['dir']}/descriptor.safetensors", files["descriptor.safetensors"],
                                               verify))
            if verify:
                self._read_verified(f"{e['dir']}/texts.json", files["texts.json"], verify)
                self._read_verified(f"{e['dir']}/adapter.safetensors", files["adapter.safetensors"], verify)
            entries[e["id"]] = SkillEntry(
                id=e["id"], revision=e["revision"], dir=e["dir"], task_id=e.get("task_id"), facts=e.get("facts", {}),
                centroid=desc["centroid"].astype(np.float32), num_descriptions=int(desc["embeddings"].shape[0]),
                files=dict(files), metadata=meta, created=e["created"], updated=e["updated"])
        self._index = index
        self._entries = entries

    def entries(self) -> list[SkillEntry]:
        return list(self._entries.values())

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, skill_id) -> bool:
        return skill_id in self._entries

    def get(self, skill_id: str) -> SkillEntry:
        try:
            return self._entries[skill_id]
        except KeyError:
            raise KeyError(f"no skill {skill_id!r} in library {self.path}; ids: {sorted(self._entries)}") from None

    def load_tensors(self, skill_id: str) -> dict:
        """phi_i as dict[str, torch.Tensor] (checksum verified; safetensors, no code executed)."""
        e = self.get(skill_id)
        data = self._read_verified(f"{e.dir}/adapter.safetensors", e.files["adapter.safetensors"])
        from safetensors.torch import load as st_load

        return st_load(data)

    def load_embeddings(self, skill_id: str) -> np.ndarray:
        """The K description embeddings (K, d)."""
        e = self.get(skill_id)
        from safetensors.numpy import load as st_load

        return st_load(self._read_verified(f"{e.dir}/descriptor.safetensors", e.files["descriptor.safetensors"]))[
            "embeddings"]

    def load_texts(self, skill_id: str) -> list[str]:
        e = self.get(skill_id)
        return json.loads(self._read_verified(f"{e.dir}/texts.json", e.files["texts.json"]))

    def verify(self) -> int:
        """Check every file against the index; returns the number of files checked, raises on the first bad one."""
        self._load(verify=True)
        return 1 + len(FILES) * len(self._entries)

    # ---- retrieval -----------------------------------------------------------------------------------
    def _query(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float32)
        if q.ndim == 2 and q.shape[0] == 1:
            q = q[0]
        if q.ndim != 1:
            raise LibraryError(f"query descriptor has shape {q.shape}; pass one (d,) vector")
        if self.dim is not None and q.shape[0] != self.dim:
            raise EmbedderMismatchError(f"query has dim {q.shape[0]} but library {self.path} holds {self.dim}-d "
                                        f"descriptors of {self.embedder_name!r}; embed the query with that embedder")
        if not np.all(np.isfinite(q)):
            raise LibraryError("query descriptor has NaN or inf values")
        return q

    def _candidates(self, where: dict | None) -> list[SkillEntry]:
        entries = self.entries()
        if where:
            entries = [e for e in entries if all(e.facts.get(k) == v for k, v in where.items())]
        return entries

    def rank(self, q, where: dict | None = None) -> list[tuple[SkillEntry, float]]:
        """All (candidate) entries sorted by L2 distance from q to their centroid."""
        q = self._query(q)
        cands = self._candidates(where)
        if not cands:
            return []
        C = np.stack([e.centroid for e in cands])
        d = np.linalg.norm(C - q[None], axis=1)
        order = np.argsort(d, kind="stable")
        return [(cands[i], float(d[i])) for i in order]

    def retrieve(self, q, where: dict | None = None) -> tuple[SkillEntry, float]:
        """i* = argmin_i ||q - c_i||_2 and that distance; `where` restricts to entries whose facts match."""
        if not self._entries:
            raise LibraryError(f"library {self.path} is empty; nothing to retrieve (insert a skill first)")
        ranked = self.rank(q, where)
        if not ranked:
            raise LibraryError(f"no entry of {self.path} has facts {where}; entries have "
                               f"{sorted({json.dumps(e.facts, sort_keys=True) for e in self.entries()})}")
        return ranked[0]

    def _check_embedder(self, embedder) -> None:
        if embedder.name != self.embedder_name:
            raise EmbedderMismatchError(f"embedder {embedder.name!r} cannot be used with library {self.path}, which "
                                        f"holds {self.embedder_name!r} descriptors")

    # ---- writing -------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _lock(self):
        """Exclusive advisory lock on <library>/.lock for one write (re-entrant within this object)."""
        import fcntl

        if getattr(self, "_lock_depth", 0):
            self._lock_depth += 1
            try:
                yield
            finally:
                self._lock_depth -= 1
            return
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.path / ".lock", "a+b") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            self._lock_depth = 1
            try:
                yield
            finally:
                self._lock_depth = 0
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def _hook(self, stage: str) -> None:
        if self._write_hook is not None:
            self._write_hook(stage)

    def _write_index(self) -> None:
        self._index["generation"] = int(self._index.get("generation", 0)) + 1
        self._index["checksum"] = _index_checksum(self._index)
        atomic_write_bytes(self.path / INDEX, _json_bytes(self._index, "index"))

    def _gc(self) -> None:
        """Remove revision directories and temp files no index entry references (left by a killed writer)."""
        live = {e["dir"] for e in self._index["entries"]}
        skills = self.path / "skills"
        if not skills.is_dir():
            return
        for sdir in skills.iterdir():
            if not sdir.is_dir():
                continue
            for rdir in sdir.iterdir():
                rel = f"skills/{sdir.name}/{rdir.name}"
                if rel not in live:
                    shutil.rmtree(rdir, ignore_errors=True) if rdir.is_dir() else rdir.unlink(missing_ok=True)
            if not any(sdir.iterdir()):
                sdir.rmdir()
        for tmp in self.path.glob(f".{INDEX}.*.tmp"):
            tmp.unlink(missing_ok=True)

    def _validate(self, tensors, metadata, embeddings, texts) -> tuple[np.ndarray, list[str]]:
        emb = np.asarray(embeddings, dtype=np.float32)
        if emb.ndim != 2 or emb.shape[0] < 1:
            raise LibraryError(f"embeddings have shape {emb.shape}; pass the K description embeddings as (K, d)")
        if self.dim is not None and emb.shape[1] != self.dim:
            raise EmbedderMismatchError(f"embeddings have dim {emb.shape[1]} but library {self.path} holds "
                                        f"{self.dim}-d descriptors of {self.embedder_name!r}")
        if not np.all(np.isfinite(emb)):
            raise LibraryError("embeddings contain NaN or inf")
        texts = list(texts)
        if len(texts) != emb.shape[0] or not all(isinstance(t, str) for t in texts):
            raise LibraryError(f"texts: need {emb.shape[0]} strings (one per embedding row), got {len(texts)}")
        if not isinstance(metadata, dict):
            raise LibraryError(f"metadata must be a dict, got {type(metadata).__name__}")
        if not isinstance(tensors, dict) or not tensors:
            raise LibraryError("tensors must be a non-empty dict[str, torch.Tensor] (the skill's adapter)")
        import torch

        for k, v in tensors.items():
            if not isinstance(k, str) or not isinstance(v, torch.Tensor):
                raise LibraryError(f"tensors[{k!r}] is {type(v).__name__}; every value must be a torch.Tensor")
        _json_bytes(metadata, "metadata")
        return emb, texts

    def _write_revision(self, skill_id: str, revision: int, tensors, metadata, emb, texts) -> tuple[str, dict]:
        from safetensors.numpy import save as np_save
        from safetensors.torch import save as torch_save

        rel = f"skills/{skill_id}/r{revision:04d}"
        rdir = self.path / rel
        if rdir.exists():  # a half-written revision of a killed writer
            shutil.rmtree(rdir)
        rdir.mkdir(parents=True)
        _fsync_dir(rdir.parent)
        _fsync_dir(self.path / "skills")
        flat = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
        centroid = emb.mean(axis=0).astype(np.float32)
        files = {}
        files["adapter.safetensors"] = atomic_write_bytes(rdir / "adapter.safetensors", torch_save(flat))
        self._hook("adapter")
        files["descriptor.safetensors"] = atomic_write_bytes(
            rdir / "descriptor.safetensors", np_save({"centroid": centroid, "embeddings": np.ascontiguousarray(emb)}))
        self._hook("descriptor")
        files["texts.json"] = atomic_write_bytes(rdir / "texts.json", _json_bytes(texts, "texts"))
        files["metadata.json"] = atomic_write_bytes(rdir / "metadata.json", _json_bytes(metadata, "metadata"))
        self._hook("files")
        _fsync_dir(rdir)
        return rel, files

    def _new_id(self, metadata: dict, skill_id: str | None) -> str:
        if skill_id is None:
            skill_id = f"s{int(self._index['next_id']):04d}"
        if not _ID_RE.match(skill_id):
            raise LibraryError(f"skill id {skill_id!r}: use 1-64 letters, digits, '_', '-' or '.'")
        if skill_id in self._entries:
            raise LibraryError(f"skill id {skill_id!r} already exists in {self.path}")
        return skill_id

    def _commit_entry(self, skill_id, revision, rel, files, metadata, emb, created) -> SkillEntry:
        now = time.time()
        rec = {"id": skill_id, "revision": revision, "dir": rel, "task_id": metadata.get("task_id"),
               "facts": facts_from_metadata(metadata), "files": files, "created": created, "updated": now}
        ids = [e["id"] for e in self._index["entries"]]
        if skill_id in ids:  # an update keeps the entry's place
            self._index["entries"][ids.index(skill_id)] = rec
        else:
            self._index["entries"].append(rec)
        if self.dim is None:
            self._index["embedder"]["dim"] = int(emb.shape[1])
        self._hook("index")
        self._write_index()
        self._hook("committed")
        entry = SkillEntry(id=skill_id, revision=revision, dir=rel, task_id=rec["task_id"], facts=rec["facts"],
                           centroid=emb.mean(axis=0).astype(np.float32), num_descriptions=int(emb.shape[0]),
                           files=files, metadata=metadata, created=created, updated=now)
        self._entries[skill_id] = entry
        return entry

    def insert(self, tensors: dict, metadata: dict, embeddings, texts, *, skill_id: str | None = None,
               distance: float | None = None, nearest_id: str | None = None) -> SkillEntry:
        """Add a new entry (no gate)."""
        with self._lock():
            self._load(verify=False)
            emb, texts = self._validate(tensors, metadata, embeddings, texts)
            skill_id = self._new_id(metadata, skill_id)
            meta = copy.deepcopy(metadata)
            meta["history"] = list(meta.get("history", [])) + [
                {"action": "insert", "at": time.time(), "task_id": meta.get("task_id"), "distance": distance,
                 "nearest_id": nearest_id}]
            self._gc()
            rel, files = self._write_revision(skill_id, 1, tensors, meta, emb, texts)
            if skill_id == f"s{int(self._index['next_id']):04d}":
                self._index["next_id"] = int(self._index["next_id"]) + 1
            return self._commit_entry(skill_id, 1, rel, files, meta, emb, time.time())

    def update(self, skill_id: str, tensors: dict, metadata: dict, embeddings, texts, *,
               distance: float | None = None) -> SkillEntry:
        """Replace entry `skill_id`'s (phi, c, m) with the new skill's, keeping its id and history."""
        with self._lock():
            self._load(verify=False)
            old = self.get(skill_id)
            emb, texts = self._validate(tensors, metadata, embeddings, texts)
            meta = copy.deepcopy(metadata)
            meta["history"] = list(old.metadata.get("history", [])) + [
                {"action": "update", "at": time.time(), "task_id": meta.get("task_id"), "distance": distance,
                 "replaced_revision": old.revision, "replaced_task_id": old.task_id,
                 "replaced_training": old.metadata.get("training")}]
            self._gc()
            rel, files = self._write_revision(skill_id, old.revision + 1, tensors, meta, emb, texts)
            entry = self._commit_entry(skill_id, old.revision + 1, rel, files, meta, emb, old.created)
            self._gc()  # the old revision is no longer referenced
            return entry

    def update_or_insert(self, tensors: dict, metadata: dict, embeddings, texts, tau: float | None = None, *,
                         skill_id: str | None = None) -> UpdateResult:
        """The paper's library update: c = mean(embeddings); update the nearest entry if ||c - c_j*|| < tau."""
        with self._lock():  # the gate decision and the write see the same library state
            self._load(verify=False)
            return self._update_or_insert(tensors, metadata, embeddings, texts, tau, skill_id)

    def _update_or_insert(self, tensors, metadata, embeddings, texts, tau, skill_id) -> UpdateResult:
        tau = self.tau if tau is None else tau
        self._check_tau(tau)
        emb = np.asarray(embeddings, dtype=np.float32)
        if not self._entries:
            e = self.insert(tensors, metadata, emb, texts, skill_id=skill_id)
            return UpdateResult("insert", e.id, None, None, float(tau))
        if emb.ndim != 2:
            raise LibraryError(f"embeddings have shape {emb.shape}; pass (K, d)")
        nearest, d = self.retrieve(emb.mean(axis=0))
        if d < tau:
            e = self.update(nearest.id, tensors, metadata, emb, texts, distance=d)
            return UpdateResult("update", e.id, d, nearest.id, float(tau))
        e = self.insert(tensors, metadata, emb, texts, skill_id=skill_id, distance=d, nearest_id=nearest.id)
        return UpdateResult("insert", e.id, d, nearest.id, float(tau))

    def remove(self, skill_id: str) -> None:
        with self._lock():
            self._load(verify=False)
            self.get(skill_id)
            self._index["entries"] = [e for e in self._index["entries"] if e["id"] != skill_id]
            self._write_index()
            self._entries.pop(skill_id, None)
            self._gc()

    # ---- text-level conveniences ---------------------------------------------------------------------
    def update_or_insert_texts(self, embedder, tensors: dict, metadata: dict, texts: list[str],
                               tau: float | None = None) -> UpdateResult:
        """Embed the K description texts with `embedder` (must be the library's) and apply the update rule."""
        self._check_embedder(embedder)
        return self.update_or_insert(tensors, metadata, embedder.embed(list(texts)), texts, tau)
