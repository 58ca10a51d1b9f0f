"""Files the project writes: atomic, strict and with the user's permissions.

Every file goes to a unique temporary name in its folder and is renamed into place,
so a reader (or a run killed mid-write) sees the old file or the new one, never part
of one. Temporaries carry the writer's process id: ``clean_stale_temporaries``
removes those whose process is gone, and leaves a live writer's alone. JSON is
strict (no NaN or Infinity: ``strict_json`` turns non-finite numbers into ``null``).
Claims (``claim``) are files created exclusively, so that processes sharing a folder
split work between them.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path

_TMP_SUFFIX = ".tmp"


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _tmp_prefix(path: Path) -> str:
    return f".{path.name}.{os.getpid()}."


def atomic_write(path: str | Path, write: Callable[[io.IOBase], None], binary: bool = False) -> Path:
    """Write ``path`` through ``write(file)`` into a unique temporary, then rename it
    into place (mode from the umask, as ``open`` would give)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_tmp_prefix(path), suffix=_TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def strict_json(value):
    """``value`` with every non-finite float replaced by ``None`` (JSON has no NaN),
    NumPy scalars and arrays turned into plain numbers and lists."""
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return strict_json(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | Path, data) -> Path:
    """Strict JSON, atomically (see ``strict_json``)."""
    text = json.dumps(strict_json(data), indent=1, allow_nan=False) + "\n"
    return atomic_write(path, lambda f: f.write(text))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove temporaries left in ``folder`` (and its subfolders) by writers that died."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for tmp in folder.rglob(f".*{_TMP_SUFFIX}"):
        parts = tmp.name.split(".")
        # .<name>.<pid>.<random>.tmp: the pid is third from the end
        try:
            pid = int(parts[-3])
        except (IndexError, ValueError):
            continue
        if not _pid_alive(pid):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            removed.append(tmp)
    return removed


def check_output_folder(folder: str | Path, name: str = "--out") -> Path:
    """Create ``folder`` if needed and check it can be written, before any work:
    ``ValueError`` naming the argument otherwise."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{name}: {folder} exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise ValueError(f"{name}: cannot write to {folder} ({e.strerror or e})") from None
    clean_stale_temporaries(folder)
    return folder


def _claim_owner() -> str:
    return f"{socket.gethostname()} {os.getpid()}"


def claim(path: str | Path) -> bool:
    """Take the claim ``path`` (created exclusively, holding host and pid): true if this
    process now holds it. A claim whose process died on this host is taken over."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, _umask_mode())
        except FileExistsError:
            if not _claim_abandoned(path):
                return False
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            continue
        with os.fdopen(fd, "w") as f:
            f.write(_claim_owner())
        return True
    return False


def _claim_abandoned(path: Path) -> bool:
    try:
        host, pid = path.read_text().split()
    except (FileNotFoundError, ValueError):
        return False  # being written, or gone: not ours to judge
    return host == socket.gethostname() and not _pid_alive(int(pid))


def release(path: str | Path) -> None:
    """Drop a claim this process holds."""
    with contextlib.suppress(FileNotFoundError):
        Path(path).unlink()
