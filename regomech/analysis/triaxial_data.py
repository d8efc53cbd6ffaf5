"""The triaxial-curves data convention and its one validator, for measured files and DEM frames.

Tidy, long form, compression positive: one row per sample of a test, the test identified by its
nominal confining pressure ``sigma3_Pa``; ``axial_strain`` (a fraction, not %),
``deviator_stress_Pa`` (sigma1 - sigma3); optional ``volumetric_strain`` (contraction positive),
``sigma1_Pa``, ``sigma3_meas_Pa``, ``mean_stress_Pa``, ``void_ratio``.

:func:`validate_triaxial_curves` is the only rule set: :mod:`regomech.analysis.mohr_coulomb` (lab CSVs
and DEM results) and :mod:`regomech.calibration.measured` (the loop's measurements) both call it. Each
failure is a ConfigError naming the source, the column and the data row (and file line when
known):

- a required column missing, or a required cell empty, NaN, non-numeric or infinite; an
  optional column may have empty cells (missing), never text;
- ``sigma3_Pa`` negative, or peaking below ``MIN_SIGMA3_PA`` (50 Pa: no DEM cell is modelled
  there, and such values are pressures typed in kPa); between 50 Pa and 1 kPa a UserWarning
  hints at kPa when asked (``warn_units``: genuine low-stress tests exist);
- strains above 1 (percent typed as fractions) or an axial strain below -1e-3;
- a test with fewer than 3 rows, or whose axial strain decreases (loading order);
- a deviator whose peak is over 1000 x or under 1/1000 of its sigma3 (one stress column in kPa).
"""
from __future__ import annotations

import warnings

import numpy as np
import pandas as pd

from regomech.errors import ConfigError
from regomech.io.tables import numeric_column

__all__ = ["REQUIRED_COLUMNS", "OPTIONAL_COLUMNS", "MIN_SIGMA3_PA", "KPA_HINT_PA", "validate_triaxial_curves"]

REQUIRED_COLUMNS: tuple[str, ...] = ("sigma3_Pa", "axial_strain", "deviator_stress_Pa")
OPTIONAL_COLUMNS: tuple[str, ...] = ("volumetric_strain", "sigma1_Pa", "sigma3_meas_Pa", "mean_stress_Pa", "void_ratio")
# Below this a confining pressure cannot be modelled (triaxial.confining_pressures_Pa >= 50 Pa):
# such values are pressures typed in kPa.
MIN_SIGMA3_PA = 50.0
# Below this largest confining pressure a file in Pa is suspicious; lunar low-stress tests can
# legitimately get there, so it is only a warning.
KPA_HINT_PA = 1000.0
MIN_ROWS_PER_TEST = 3


def _at(row: int, lines: np.ndarray | None) -> str:
    return f"data row {row + 1}" + (f" (line {int(lines[row])})" if lines is not None else "")


def validate_triaxial_curves(curves: pd.DataFrame, source: str = "curves", *, lines: np.ndarray | None = None,
                             warn_units: bool = False) -> pd.DataFrame:
    """Check a curves frame (text cells or numbers) against the convention; return a float copy.

    ``source`` names the data in messages; ``lines`` (the file line of each row) adds lines to
    them. Columns outside the convention are kept as they are.
    """
    if not isinstance(curves, pd.DataFrame):
        raise ConfigError(f"{source}: expected a pandas DataFrame, got {type(curves).__name__}")
    missing = [c for c in REQUIRED_COLUMNS if c not in curves.columns]
    if missing:
        raise ConfigError(
            f"{source}: missing required column(s) {', '.join(repr(c) for c in missing)} "
            f"(have {', '.join(repr(str(c)) for c in curves.columns)}; required {', '.join(REQUIRED_COLUMNS)}, "
            f"optional {', '.join(OPTIONAL_COLUMNS)})"
        )
    if len(curves) == 0:
        raise ConfigError(f"{source}: no data rows")
    out = curves.copy()
    out.index = pd.RangeIndex(len(out))
    for col in REQUIRED_COLUMNS + OPTIONAL_COLUMNS:
        if col in out.columns:
            out[col] = numeric_column(out[col], col, source, lines, allow_empty=col not in REQUIRED_COLUMNS)
    s3 = out["sigma3_Pa"].to_numpy()
    if (s3 < 0).any():
        row = int(np.flatnonzero(s3 < 0)[0])
        raise ConfigError(f"{source}: column 'sigma3_Pa' is negative ({s3[row]:g} Pa) at {_at(row, lines)}; "
                          "compression is positive")
    top = int(np.argmax(s3))
    if s3[top] < MIN_SIGMA3_PA:
        raise ConfigError(
            f"{source}: column 'sigma3_Pa' peaks at {s3[top]:g} Pa ({_at(top, lines)}), below {MIN_SIGMA3_PA:g} Pa: "
            "these look like kPa; give pascals (multiply by 1000)"
        )
    if warn_units and s3[top] < KPA_HINT_PA:
        warnings.warn(
            f"{source}: column 'sigma3_Pa' peaks at {s3[top]:g} Pa (< 1 kPa); if these values are in kPa, "
            "multiply stress columns by 1000 (ignore for genuine low-stress tests)",
            UserWarning,
            stacklevel=3,
        )
    for col in ("axial_strain", "volumetric_strain"):
        if col in out.columns:
            e = np.nan_to_num(out[col].to_numpy(), nan=0.0)
            if np.max(np.abs(e)) > 1.0:
                row = int(np.argmax(np.abs(e)))
                raise ConfigError(f"{source}: column {col!r} reaches {e[row]:g} at {_at(row, lines)}: strains are "
                                  "fractions; these look like percent (multiply by 0.01)")
    eps = out["axial_strain"].to_numpy()
    if (eps < -1e-3).any():
        row = int(np.flatnonzero(eps < -1e-3)[0])
        raise ConfigError(f"{source}: column 'axial_strain' is negative ({eps[row]:g}) at {_at(row, lines)}; "
                          "compression is positive")
    q = out["deviator_stress_Pa"].to_numpy()
    for value in np.unique(s3):
        idx = np.flatnonzero(s3 == value)
        if len(idx) < MIN_ROWS_PER_TEST:
            raise ConfigError(f"{source}: the test at sigma3_Pa = {value:g} has {len(idx)} row(s) "
                              f"(first at {_at(int(idx[0]), lines)}); at least {MIN_ROWS_PER_TEST} are needed")
        drops = np.flatnonzero(np.diff(eps[idx]) < 0)
        if drops.size:
            row = int(idx[drops[0] + 1])
            raise ConfigError(
                f"{source}: column 'axial_strain' decreases within sigma3_Pa = {value:g} "
                f"({eps[idx[drops[0]]]:g} -> {eps[row]:g}) at {_at(row, lines)}; each test must be in loading order"
            )
        qmax = float(np.max(np.abs(q[idx])))
        if value > 0 and qmax > 0 and (qmax > 1000.0 * value or qmax < 1e-3 * value):
            row = int(idx[np.argmax(np.abs(q[idx]))])
            raise ConfigError(
                f"{source}: column 'deviator_stress_Pa' reaches {qmax:g} Pa in the test at sigma3_Pa = {value:g} "
                f"({_at(row, lines)}): a factor of ~1000 between the stress columns; is one of them in kPa?"
            )
    return out
