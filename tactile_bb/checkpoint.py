"""Checkpoints of long sampler runs, resumed bit for bit.

A checkpoint is two files in one folder: the run's arrays (a pytree's leaves,
written by equinox's ``tree_serialise_leaves``) under a name that carries the
progress, and a JSON record that names that file, its SHA-256, the progress and a
digest of everything that determined the run. Both are written atomically, the
arrays first, so a run killed at any moment leaves the previous checkpoint intact;
older array files go once the record points past them.

Reading one checks, in this order, that the record parses, that the digest is the
caller's (a checkpoint of another configuration is refused, never resumed), that
the array file exists, that its SHA-256 matches (a corrupt or partial file is named)
and that its leaves fit the expected pytree. Every failure is a ``CheckpointError``
naming the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import equinox as eqx
import numpy as np

from tactile_bb import __version__
from tactile_bb.files import atomic_write, write_json


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed: another run's, corrupt, partial or missing parts."""


def digest_of(*parts) -> str:
    """SHA-256 of JSON-able ``parts`` and of the bytes, shapes and dtypes of any arrays
    among them (NumPy or JAX), with the package version."""
    h = hashlib.sha256(__version__.encode())

    def feed(value):
        if isinstance(value, dict):
            for key in sorted(value):
                h.update(str(key).encode())
                feed(value[key])
        elif isinstance(value, (list, tuple)):
            h.update(f"[{len(value)}".encode())
            for item in value:
                feed(item)
        elif hasattr(value, "shape") and hasattr(value, "dtype"):
            array = np.ascontiguousarray(np.asarray(value))
            h.update(f"{array.dtype.str}{array.shape}".encode())
            h.update(array.tobytes())
        else:
            h.update(json.dumps(value, sort_keys=True).encode())

    for part in parts:
        feed(part)
    return h.hexdigest()


class Checkpoint:
    """The checkpoint ``name`` in ``folder`` of the run with ``digest``."""

    def __init__(self, folder: str | Path, name: str, digest: str):
        self.folder, self.name, self.digest = Path(folder), name, digest

    @property
    def record(self) -> Path:
        return self.folder / f"{self.name}.json"

    def save(self, tree, progress: int) -> Path:
        """Write ``tree``'s leaves as the state after ``progress`` (rounds, steps: the
        caller's unit), then the record that points to them."""
        buffer = io.BytesIO()
        eqx.tree_serialise_leaves(buffer, tree)
        data = buffer.getvalue()
        arrays = self.folder / f"{self.name}.{int(progress)}.eqx"
        atomic_write(arrays, lambda f: f.write(data), binary=True)
        write_json(self.record, {"digest": self.digest, "progress": int(progress), "arrays": arrays.name,
                                 "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
                                 "version": __version__})
        for old in self.folder.glob(f"{self.name}.*.eqx"):
            if old != arrays:
                old.unlink(missing_ok=True)
        return arrays

    def load(self, like):
        """``(tree, progress)`` from the checkpoint, or ``None`` where no record exists.
        ``like`` gives the structure, shapes and dtypes to read (its leaves may be
        ``jax.ShapeDtypeStruct``), or is a function of the progress that returns them
        (for runs that grow). Raises ``CheckpointError`` for anything that cannot be
        resumed."""
        if not self.record.exists():
            return None
        try:
            record = json.loads(self.record.read_text())
            arrays_name, sha, progress = record["arrays"], record["sha256"], int(record["progress"])
            digest = record["digest"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"checkpoint record {self.record} is unreadable ({err}); remove it to start afresh") from None
        if digest != self.digest:
            raise CheckpointError(f"checkpoint {self.record} belongs to another run (different arena, noise, seed, settings "
                                  "or version); remove it or write to another folder")
        arrays = self.folder / Path(arrays_name).name
        if not arrays.exists():
            raise CheckpointError(f"checkpoint arrays {arrays} are missing (named by {self.record})")
        data = arrays.read_bytes()
        if hashlib.sha256(data).hexdigest() != sha:
            raise CheckpointError(f"checkpoint arrays {arrays} are corrupt or partial: {len(data)} bytes whose SHA-256 "
                                  f"differs from the one {self.record} recorded")
        try:
            tree = eqx.tree_deserialise_leaves(io.BytesIO(data), like(progress) if callable(like) else like)
        except Exception as err:  # a file of the right hash but another structure: another version's, named
            raise CheckpointError(f"checkpoint arrays {arrays} do not fit the run's state (saved by another version "
                                  f"of tactile_bb?): {err}; run without resuming, or into another folder") from None
        return tree, progress
