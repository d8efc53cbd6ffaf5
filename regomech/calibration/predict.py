"""The loop's prediction of the other test (wheel <-> triaxial) from the calibrated soil."""
from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Mapping
from typing import Any

from regomech.calibration.compare import Comparison, model_frame
from regomech.calibration.evaluator import Evaluator
from regomech.calibration.measured import Measured
from regomech.calibration.model import model_study_dict
from regomech.errors import ConfigError, RegomechError
from regomech.util import deep_merge

__all__ = ["OTHER_TEST", "predict_other", "measured_figures"]

#: the test a calibration on each kind predicts (none for a slip curve: its soil is the testbed's bed)
OTHER_TEST: dict[str, str] = {"wheel": "triaxial", "triaxial": "wheel"}
#: summary figures of the predicted test
PREDICTED: dict[str, tuple[str, ...]] = {
    "triaxial": ("friction_angle_peak_deg", "cohesion_peak_Pa", "friction_angle_critical_deg", "cohesion_critical_Pa"),
    "wheel": ("steady_torque_mean_Nm", "final_sinkage_m", "sinkage_at_spin_start_m"),
}
NO_RENDER: dict[str, dict[str, Any]] = {"wheel": {"render": False}, "testbed": {"render": False}}


def predict_other(soil: Mapping[str, Any], other_kind: str, other_base: Mapping[str, Any], evaluator: Evaluator,
                  other: Measured | None, log: Callable[[str], None]) -> dict[str, Any]:
    """Run the other test with the calibrated soil; compare with its measurement if given."""
    if other is not None:
        d = model_study_dict(other_base, other)
    else:
        d = deep_merge(dict(other_base), {})
        d.pop("sweep", None)
        d["steps"] = ["fill", other_kind]
        if other_kind in NO_RENDER:
            d.setdefault(other_kind, {}).update(NO_RENDER[other_kind])
    d = deep_merge(d, soil)
    if "contact" in soil:
        d["contact"] = copy.deepcopy(soil["contact"])
    log(f"prediction: running the {other_kind} test with the calibrated soil")
    try:
        (run,) = evaluator.evaluate([({}, d, f"predict:{other_kind}")])
    except ConfigError as err:
        return {"kind": other_kind, "ok": False, "reason": str(err)}
    out: dict[str, Any] = {"kind": other_kind, "ok": run.ok, "run": run.case_id, "soil": soil}
    if not run.ok:
        out["reason"] = run.reason
        return out
    s = run.summary
    out["predicted"] = {k: s.get(k) for k in PREDICTED[other_kind]}
    if other is not None:
        comp = Comparison(other)
        y = comp.bins_of(model_frame(run, other))
        out["error"] = comp.errors(y)
        out["measured_file"] = str(other.sidecar_path)
        out["measured"] = measured_figures(other)
        out["_plot"] = (comp, y, run)
    return out


def measured_figures(m: Measured) -> dict[str, Any]:
    """The measurement's own headline numbers (Mohr-Coulomb fit, or torque and sinkage; none for other kinds)."""
    figures = FIGURES.get(m.kind)
    return figures(m) if figures is not None else {}


def _triaxial_figures(m: Measured) -> dict[str, Any]:
    from regomech.analysis.mohr_coulomb import strength_summary

    if len(m.groups) < 2:
        return {}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = strength_summary(m.frame)
    except RegomechError as err:
        return {"fit_error": str(err)}
    return {"friction_angle_peak_deg": s["peak"]["friction_angle_deg"], "cohesion_peak_Pa": s["peak"]["cohesion_Pa"],
            "friction_angle_critical_deg": s["critical"]["friction_angle_deg"], "cohesion_critical_Pa": s["critical"]["cohesion_Pa"]}


def _wheel_figures(m: Measured) -> dict[str, Any]:
    df = m.frame[m.frame["time_s"] >= m.spin_start_s]
    t = df["time_s"].to_numpy()
    late = df[t >= t[0] + 0.5 * (t[-1] - t[0])]
    return {"steady_torque_mean_Nm": float(late["torque_Nm"].mean()), "final_sinkage_m": float(df["sinkage_m"].iloc[-10:].mean())}


FIGURES: dict[str, Callable[[Measured], dict[str, Any]]] = {"triaxial": _triaxial_figures, "wheel": _wheel_figures}
