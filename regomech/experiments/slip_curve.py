"""Slip curves from a testbed sweep (``regomech collect``): one row per point in the measured-data
format, and the plot."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from regomech.util import save_figure_atomic
from regomech.experiments.testbed import CHANNELS


# ---------------------------------------------------------------- slip curves (collect)
#: Columns of a slip-curve table: one row per point, each channel with its standard error.
SLIP_CURVE_COLUMNS = ("slip", "slip_angle_deg", *(c for ch in CHANNELS for c in (ch, ch + "_se")))
SLIP_CURVE_CSV = "slip_curve.csv"
SLIP_CURVE_PNG = "slip_curve.png"


def slip_curve_table(results: pd.DataFrame) -> pd.DataFrame:
    """The slip curve from a sweep's results table (regomech.execution.results.load_study): one row
    per finished testbed case, sorted by slip angle then slip. ``slip`` is the commanded
    slip, or with a free spin (towed, torque) the steady slip measured; the measured one, the
    coefficients and the steady flag follow the standard columns."""
    need = [f"testbed.{c}" for c in ("slip_angle_deg", *CHANNELS)]
    if any(c not in results.columns for c in need):
        return pd.DataFrame(columns=list(SLIP_CURVE_COLUMNS))
    slip = pd.Series(np.nan, index=results.index, dtype=float)
    for col in ("testbed.slip_steady", "testbed.slip_commanded"):  # commanded wins where there is one
        if col in results.columns:
            slip = pd.to_numeric(results[col], errors="coerce").where(lambda x: x.notna(), slip)
    done = results.assign(_slip=slip).dropna(subset=["_slip", "testbed.drawbar_pull_N"])
    out = pd.DataFrame({"slip": done["_slip"].astype(float),
                        "slip_angle_deg": done["testbed.slip_angle_deg"].astype(float)})
    for ch in CHANNELS:
        out[ch] = done[f"testbed.{ch}"].astype(float)
        out[ch + "_se"] = done[f"testbed.{ch}_se"].astype(float)
    extra = {
        "slip_measured": "testbed.slip_measured", "drawbar_pull_coefficient": "testbed.drawbar_pull_coefficient",
        "torque_coefficient": "testbed.torque_coefficient", "tractive_efficiency": "testbed.tractive_efficiency",
        "load_N": "testbed.load_N", "slip_radius_m": "testbed.slip_radius_m", "steady": "testbed.steady",
        "drive_torque_Nm": "testbed.drive_torque_Nm", "slip_steady_se": "testbed.slip_steady_se",
    }
    for name, col in extra.items():
        if col in done.columns:
            out[name] = done[col].to_numpy()
    # the results table keeps numbers only: the drive follows from which slip the point has
    commanded = (pd.to_numeric(done["testbed.slip_commanded"], errors="coerce").notna().to_numpy()
                 if "testbed.slip_commanded" in done else np.zeros(len(done), dtype=bool))
    torque = out.get("drive_torque_Nm", pd.Series(0.0, index=out.index)).fillna(0.0).to_numpy()
    out["drive"] = np.where(commanded, "slip", np.where(torque != 0.0, "torque", "towed"))
    out.insert(0, "case_id", done["case_id"].to_numpy())
    return out.sort_values(["slip_angle_deg", "slip"]).reset_index(drop=True)


def plot_slip_curve(curve: pd.DataFrame, path: Path) -> Path:
    """DP/W, T/(W r) and sinkage against slip, one line per slip angle, with 1-se bars."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5, 8), tight_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    for beta, grp in curve.groupby("slip_angle_deg"):
        W = grp["load_N"] if "load_N" in grp else 1.0
        r = grp["slip_radius_m"] if "slip_radius_m" in grp else 1.0
        label = f"beta = {beta:g} deg"
        axes[0].errorbar(grp["slip"], grp["drawbar_pull_N"] / W, yerr=grp["drawbar_pull_N_se"] / W, marker="o", capsize=3, label=label)
        axes[1].errorbar(grp["slip"], grp["torque_Nm"] / (W * r), yerr=grp["torque_Nm_se"] / (W * r), marker="o", capsize=3, label=label)
        axes[2].errorbar(grp["slip"], grp["sinkage_m"] * 1000, yerr=grp["sinkage_m_se"] * 1000, marker="o", capsize=3, label=label)
    for ax, lab in zip(axes, ("DP / W", "T / (W r)", "sinkage (mm)")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="0.6", lw=0.6)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("slip i = 1 - v cos(beta) / (omega r)")
    save_figure_atomic(fig, path, dpi=110)
    return path


def write_slip_curve(results: pd.DataFrame, out_dir: Path) -> Path | None:
    """``slip_curve.csv`` and ``slip_curve.png`` in ``out_dir`` if the sweep has testbed cases."""
    from regomech.util import write_text_atomic as _write

    curve = slip_curve_table(results)
    if curve.empty:
        return None
    path = _write(Path(out_dir) / SLIP_CURVE_CSV, curve.to_csv(index=False, float_format="%.10g"))
    plot_slip_curve(curve, Path(out_dir) / SLIP_CURVE_PNG)
    return path
