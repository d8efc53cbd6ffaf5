"""Small shared helpers: atomic writes, hashing, output directories, nested-dict access (one of each)."""
from __future__ import annotations

import copy
import json
import math
import os
import tempfile
from pathlib import Path
from collections.abc import Mapping
from typing import Any

from regomech.errors import ConfigError, OutputError

#: Below this much free space an output directory counts as full (a restart of a small bed
#: is about 0.1 MB; LIGGGHTS does not report failed writes itself).
MIN_FREE_BYTES = 8 << 20


def _clean(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf become None, numpy scalars become Python numbers."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        try:
            obj = obj.item()
        except (ValueError, AttributeError):
            pass
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _file_mode() -> int:
    """The mode a plain ``open()`` would give a new file (0666 less the umask), read without
    changing the process umask; mkstemp's 0600 would hide results from the user's group."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o644


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Write via a temporary file in the same directory, fsync and rename: never a torn file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: Path, obj: Any) -> Path:
    return write_bytes_atomic(path, (json.dumps(_clean(obj), indent=2, sort_keys=False) + "\n").encode())


def write_text_atomic(path: Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def save_figure_atomic(fig: Any, path: Path, dpi: int = 120) -> Path:
    """A matplotlib figure as PNG, written atomically like every other result file."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return write_bytes_atomic(Path(path), buf.getvalue())


def free_bytes(path: Path) -> int:
    """Free space (for unprivileged users) on the filesystem holding ``path``."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def ensure_output_dir(path: Path, min_free_bytes: int = MIN_FREE_BYTES) -> Path:
    """Create ``path`` (with parents) and check it can take outputs; OutputError otherwise.

    Refused: a path that exists but is not a directory, one that cannot be created, one that
    is read-only or not writable (checked by creating and removing a probe file), and one on
    a filesystem with less than ``min_free_bytes`` free.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"output directory {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"cannot create output directory {path}: {err.strerror}") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".regomech-probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise OutputError(f"output directory {path} is not writable: {err.strerror}") from None
    free = free_bytes(path)
    if free < min_free_bytes:
        raise OutputError(
            f"output directory {path} is on a full disk: {free / 1e6:.2f} MB free, at least "
            f"{min_free_bytes / 1e6:.0f} MB needed"
        )
    return path



# ---------------------------------------------------------------- nested dicts (study tables)
def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, table by table; neither input is changed (leaves are copied)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def get_dotted(data: Mapping[str, Any], name: str, default: Any = None) -> Any:
    """``data[a][b][c]`` for ``name = "a.b.c"`` (list indices allowed), or ``default`` if absent."""
    node: Any = data
    for part in name.split("."):
        if isinstance(node, Mapping) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            return default
    return node


def set_dotted(data: dict[str, Any], name: str, value: Any) -> None:
    """Set ``data[a][b][c] = value`` for ``name = "a.b.c"``, making missing tables (list indices
    allowed; an index past the end is a :class:`ConfigError`)."""
    parts = name.split(".")
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        if isinstance(node, list):
            idx = int(part)
            if not 0 <= idx < len(node):
                raise ConfigError(f"{'.'.join(parts[: i + 1])}: index {idx} out of range (the list has {len(node)})")
            node = node[idx]
            continue
        child = node.get(part)
        if child is None:
            child = [] if nxt.isdigit() else {}
            node[part] = child
        node = child
    last = parts[-1]
    if isinstance(node, list):
        idx = int(last)
        if not 0 <= idx < len(node):
            raise ConfigError(f"{name}: index {idx} out of range (the list has {len(node)})")
        node[idx] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ConfigError(f"{name}: {'.'.join(parts[:-1])} is not a table")
