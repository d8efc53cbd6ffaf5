"""STL meshes (wheel and wall surfaces), read through meshio.

One reader for every STL the package reads back (user wheels, the yawed testbed wheel, the
engine's ``dump mesh/stl`` frames): meshio probes an ASCII file for the binary layout with
uint32 arithmetic that overflows, and numpy warns about it on every read.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import meshio


def read_stl(path: str | Path) -> "meshio.Mesh":
    """The STL at ``path`` as a meshio mesh (ASCII or binary); meshio's own errors pass through."""
    import meshio

    with np.errstate(over="ignore"):
        return meshio.read(Path(path), file_format="stl")
