"""Parsers for LIGGGHTS output files, one small module per format (meshio-style).

- :func:`read_log` (``log.py``): thermo blocks and loop statistics of every ``run``.
- :func:`read_ave_time`, :func:`read_fix_print` (``avetime.py``): deck-written column files.
- :func:`read_dump`, :func:`iter_dump_frames` (``dump.py``): ``dump custom`` snapshots, text
  or, for a ``*.bin`` file, LIGGGHTS' binary format (``bindump.py``).

Columns get SI unit suffixes where the engine quantity is known (``x`` -> ``x_m``,
``KinEng`` -> ``ke_J``). Corrupt files raise :class:`regomech.errors.ParseError` naming the
file and the 1-based line; a record cut at the end of a file (engine killed or still writing)
is dropped with a :class:`TruncatedOutputWarning`. An empty (0-byte) dump or log gives an empty
result with an :class:`EmptyOutputWarning`. A dump row holding nan or inf (the engine's state
blew up) and a log that is not text raise ParseError too.
"""
from __future__ import annotations

from regomech.io._common import EmptyOutputWarning, TruncatedOutputWarning
from regomech.io.avetime import read_ave_time, read_fix_print
from regomech.io.dump import DUMP_COLUMN_UNITS, DumpFrame, iter_dump_frames, read_dump
from regomech.io.log import LOG_COLUMN_UNITS, LogData, read_log

__all__ = [
    "DUMP_COLUMN_UNITS",
    "LOG_COLUMN_UNITS",
    "DumpFrame",
    "EmptyOutputWarning",
    "LogData",
    "TruncatedOutputWarning",
    "iter_dump_frames",
    "read_ave_time",
    "read_dump",
    "read_fix_print",
    "read_log",
]
