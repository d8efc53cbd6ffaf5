"""Exception hierarchy: library code raises these; only the CLI turns them into exit codes."""
from __future__ import annotations


class RegomechError(Exception):
    """Base class of every error regomech raises on purpose."""


class ConfigError(RegomechError, ValueError):
    """A study or measured-data file is invalid; nothing has been run or written."""


class RenderError(RegomechError):
    """A deck could not be rendered (missing value, unsafe string, bad number)."""


class EngineError(RegomechError):
    """LIGGGHTS failed; ``excerpt`` carries the offending lines of its log and screen."""

    def __init__(self, message: str, excerpt: str = "", run_dir: str | None = None) -> None:
        self.excerpt = excerpt
        self.run_dir = run_dir
        full = message if not excerpt else f"{message}\n--- LIGGGHTS output ---\n{excerpt}"
        super().__init__(full)


class ParseError(RegomechError, ValueError):
    """An output file is corrupt; the message names the file and the line."""


class MeshError(RegomechError, ValueError):
    """A mesh is open, inconsistent or otherwise unusable."""


class FitError(RegomechError, ValueError):
    """A fit cannot be made from the given data (too few points, degenerate data)."""


class OutputError(RegomechError):
    """An output directory cannot be used: it is a file, read-only, unwritable or its disk is full."""


class ExecutorError(RegomechError):
    """A batch system (Slurm) or local pool failed to run cases."""
