"""The single-wheel testbed against the real engine (a ~2.3k-grain bed of 4-5 mm grains, a
50 mm grousered wheel under 7 N, 80 mm of travel at 0.1 m/s: about a minute per point).

Checks: the slide carries the load at rest before anything moves, the commanded slip is the
one the mesh performs, drawbar pull and torque follow slip with the physical signs, the side
force follows the slip angle with the geometric sign, a travel longer than the bed is refused
before anything runs, and collect turns a slip sweep into the slip-curve table.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.experiments import testbed as tb_step
from regomech.experiments import slip_curve
from regomech.study.load import study_from_dict
from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError
from regomech.experiments.fill import run_fill
from regomech.analysis.steady_state import steady_state

BASE: dict[str, Any] = {
    "name": "testbedtest",
    "steps": ["fill", "testbed"],
    "grains": {"size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}},
    "bed": {"length_m": 0.24, "width_m": 0.13, "fill_height_m": 0.045, "box_height_m": 0.18, "seed": 21},
    "testbed": {
        "normal_load_N": 7.0,
        "carriage_speed_ms": 0.1,
        "travel_m": 0.08,
        "wall_margin_diameters": 2.0,
        "render": False,
        "geometry": {
            "diameter_m": 0.09, "width_m": 0.04, "grouser_count": 10, "grouser_height_m": 0.005,
            "grouser_thickness_m": 0.003, "mesh_size_m": 0.008,
        },
    },
}
W = 7.0


def _study_dict(**testbed: Any) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    d["testbed"].update(testbed)
    return d


def _study(**testbed: Any) -> Any:
    return study_from_dict(_study_dict(**testbed))


# ---------------------------------------------------------------- no engine
def test_spin_rate_and_slip_are_inverse() -> None:
    for slip in (-0.5, 0.0, 0.3, 0.75):
        for beta in (0.0, math.radians(30)):
            w = tb_step.spin_rate_for_slip(slip, 0.05, beta, 0.058)
            assert tb_step.slip_from(0.05, w, beta, 0.058) == pytest.approx(slip, abs=1e-12)
    # braked (negative slip) spins slower than rolling, driven faster
    roll = 0.05 / 0.058
    assert tb_step.spin_rate_for_slip(-0.5, 0.05, 0.0, 0.058) < roll < tb_step.spin_rate_for_slip(0.5, 0.05, 0.0, 0.058)


def test_heading_and_axle_frame() -> None:
    h, a = tb_step.heading_axle(math.radians(30))
    assert np.dot(h, a) == pytest.approx(0.0, abs=1e-15)
    assert np.cross(h, a) == pytest.approx([0, 0, 1])  # a is the wheel's left, z up
    h0, a0 = tb_step.heading_axle(0.0)
    assert h0 == pytest.approx([1, 0, 0]) and a0 == pytest.approx([0, 1, 0])


def test_travel_longer_than_bed_refused_at_validation() -> None:
    with pytest.raises(ConfigError) as err:
        _study(travel_m=0.5)
    msg = str(err.value)
    assert "testbed.travel_m" in msg and "bed.length_m" in msg and "0.5" in msg
    # and so is a yawed wheel that does not fit across the bed
    with pytest.raises(ConfigError, match="bed.width_m"):
        _study(slip_angle_deg=60.0)
    # the check concerns only studies that run the testbed
    d = _study_dict(travel_m=0.5)
    d["steps"] = ["fill"]
    study_from_dict(d)


def test_load_or_mass_not_both() -> None:
    with pytest.raises(ConfigError, match="normal_load_N or testbed.effective_mass_kg"):
        _study(effective_mass_kg=1.0)
    s = _study(normal_load_N=None, effective_mass_kg=0.5)
    assert s.testbed.load_N(9.81) == pytest.approx(4.905)
    assert s.testbed.mass_kg(9.81) == pytest.approx(0.5)


def test_free_spin_inputs_checked_at_validation() -> None:
    s = _study(drive="torque", drive_torque_Nm=0.1)
    assert s.testbed.spin_free and s.testbed.drive_torque_Nm == 0.1
    # default inertia: a uniform disc of the slide's mass (W / g) and the rim radius
    assert s.testbed.inertia_kgm2(9.81, 0.045) == pytest.approx(0.5 * (W / 9.81) * 0.045**2)
    assert _study(drive="towed", wheel_inertia_kgm2=2e-3).testbed.inertia_kgm2(9.81, 0.045) == 2e-3
    assert not _study().testbed.spin_free  # the default stays the prescribed slip
    with pytest.raises(ConfigError, match="testbed.drive = 'torque' needs testbed.drive_torque_Nm"):
        _study(drive="torque")
    with pytest.raises(ConfigError, match="testbed.drive_torque_Nm = 0.1 N m is used only with testbed.drive = 'torque'"):
        _study(drive="towed", drive_torque_Nm=0.1)
    with pytest.raises(ConfigError, match="testbed.drive_torque_Nm"):
        _study(drive_torque_Nm=0.1)  # drive = "slip"
    # 1.5 W r_tip = 1.5 x 7 N x 0.05 m = 0.525 N m
    with pytest.raises(ConfigError, match=r"allowed -0.525 to 0.525 N m"):
        _study(drive="torque", drive_torque_Nm=-0.6)
    with pytest.raises(ConfigError, match="testbed.wheel_inertia_kgm2"):
        _study(drive="towed", wheel_inertia_kgm2=0.0)
    with pytest.raises(ConfigError, match="testbed.drive"):
        _study(drive="free")
    # a free spin's slip is measured, not commanded: a slip given with it is refused
    with pytest.raises(ConfigError, match="testbed.slip = 0.3 is the commanded slip of testbed.drive = 'slip'"):
        _study(drive="towed", slip=0.3)


def test_free_spin_fields_and_case_ids() -> None:
    """The drive fields are part of a testbed case's identity, and of nothing else's: a case ID
    hashes only the rig tables its steps read (regomech.study.identity)."""
    from regomech.study.identity import case_id

    plain = _study()
    assert plain.model_dump(mode="json")["testbed"]["drive"] == "slip"
    assert case_id(_study(drive="slip")) == case_id(plain)
    towed = _study(drive="towed")
    assert case_id(towed) != case_id(plain)
    assert study_from_dict(towed.model_dump(mode="json")).testbed.drive == "towed"
    assert "slip" not in towed.model_dump(mode="json")["testbed"]  # an outcome of a free spin, not an input
    # a study that does not run the testbed keeps its ID whatever the testbed table says
    fill_only = plain.model_copy(update={"steps": ("fill",)})
    assert case_id(fill_only) == case_id(towed.model_copy(update={"steps": ("fill",)}))


def test_slip_curve_takes_measured_slip_of_free_spin_points() -> None:
    row = {f"testbed.{c}": 1.0 for c in tb_step.CHANNELS} | {f"testbed.{c}_se": 0.1 for c in tb_step.CHANNELS}
    results = pd.DataFrame([
        {"case_id": "c-slip", **row, "testbed.slip_commanded": 0.2, "testbed.slip_angle_deg": 0.0},
        {"case_id": "c-towed", **row, "testbed.slip_commanded": None, "testbed.slip_steady": -0.12,
         "testbed.slip_angle_deg": 0.0, "testbed.drive_torque_Nm": 0.0},
        {"case_id": "c-torque", **row, "testbed.slip_commanded": None, "testbed.slip_steady": 0.3,
         "testbed.slip_angle_deg": 0.0, "testbed.drive_torque_Nm": 0.1},
    ])
    curve = slip_curve.slip_curve_table(results)
    assert curve["case_id"].tolist() == ["c-towed", "c-slip", "c-torque"]
    assert curve["slip"].tolist() == [-0.12, 0.2, 0.3]
    assert curve["drive"].tolist() == ["towed", "slip", "torque"]


def test_steady_state_drift_test_on_synthetic_series() -> None:
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 400)
    flat = pd.DataFrame({"time_s": t, **{c: 1.0 + 0.05 * rng.standard_normal(t.size) for c in tb_step.CHANNELS}})
    # a transient over the first 30 % then flat: the window excludes it
    trans = flat.copy()
    trans["drawbar_pull_N"] = np.where(t < 0.3, -2.0 + 10.0 * t, 1.0) + 0.05 * rng.standard_normal(t.size)
    s = steady_state(trans, 10, 4, 2.0, tb_step.CHANNELS, tb_step.DRIFT_CHANNELS)
    assert s["steady"] and s["window_s"][0] >= 0.29
    assert s["channels"]["drawbar_pull_N"]["mean"] == pytest.approx(1.0, abs=0.03)
    # a channel that drifts all the way: no steady state, and it is named
    drift = flat.copy()
    drift["sinkage_m"] = 0.01 + 0.02 * t + 1e-4 * rng.standard_normal(t.size)
    s = steady_state(drift, 10, 4, 2.0, tb_step.CHANNELS, tb_step.DRIFT_CHANNELS)
    assert not s["steady"] and "sinkage_m" in s["no_steady_state"]


# ---------------------------------------------------------------- engine
@pytest.fixture(scope="module")
def bed_dir(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("testbedbed")
    report = run_fill(_study(), out, engine)
    assert report["lost_grains"] == 0
    return out / "fill"


_RUNS: dict[tuple[float, float], tuple[dict[str, Any], pd.DataFrame]] = {}


@pytest.fixture(scope="module")
def point(engine: Engine, bed_dir: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """A function running (once per module) the testbed at a slip and slip angle."""

    def get(slip: float, beta: float = 0.0) -> tuple[dict[str, Any], pd.DataFrame]:
        key = (slip, beta)
        if key not in _RUNS:
            out = tmp_path_factory.mktemp(f"tb_{slip:+.2f}_{beta:g}".replace(".", "p"))
            summary = tb_step.run(_study(slip=slip, slip_angle_deg=beta), out, engine, None, bed_dir)
            ts = pd.read_csv(out / "testbed" / "timeseries.csv")
            _RUNS[key] = (summary, ts)
        return _RUNS[key]

    return get


SLIPS = (-0.6, 0.0, 0.3, 0.6)
#: A short drive for the free-spin points (towed, prescribed torque): 50 mm, sampled every 2.5 ms.
FREE = {"travel_m": 0.05, "output_every_s": 0.0025, "n_blocks": 8}
DRIVE_TORQUE_NM = 0.12  # between the torques of slips 0 and 0.3 on this wheel


@pytest.fixture(scope="module")
def free_point(engine: Engine, bed_dir: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """A function running (once per module) the testbed with a free spin: towed or torque."""
    runs: dict[str, tuple[dict[str, Any], pd.DataFrame]] = {}

    def get(drive: str) -> tuple[dict[str, Any], pd.DataFrame]:
        if drive not in runs:
            out = tmp_path_factory.mktemp(f"tb_{drive}")
            extra = {"drive_torque_Nm": DRIVE_TORQUE_NM} if drive == "torque" else {}
            summary = tb_step.run(_study(drive=drive, **FREE, **extra), out, engine, None, bed_dir)
            runs[drive] = (summary, pd.read_csv(out / "testbed" / "timeseries.csv"))
        return runs[drive]

    return get


@pytest.mark.engine
@pytest.mark.slow
def test_slide_carries_load_at_rest_before_spin(point) -> None:  # type: ignore[no-untyped-def]
    summary, ts = point(0.3)
    settle = summary["settle"]
    assert summary["settled"]
    assert abs(settle["normal_load_mean_N"] / W - 1.0) < 0.05
    assert abs(settle["slide_speed_ms"]) < 0.002 and abs(settle["slide_speed_mean_ms"]) < 0.002
    # from the time series itself: nothing moves or spins before the drive starts ...
    before = ts[ts["phase"] == "settle"]
    assert len(before) > 10
    assert (before["spin_rate_rads"] == 0).all()
    assert np.ptp(before["centre_x_m"]) == 0.0
    # ... and over the last settle chunk the slide carries the load within 5 %
    chunk_s = 0.02
    last = before[before["time_s"] > before["time_s"].iloc[-1] - chunk_s]
    assert last["normal_load_N"].mean() == pytest.approx(W, rel=0.05)
    assert (ts[ts["phase"] == "drive"]["spin_rate_rads"] > 0).all()
    assert summary["drive_start_time_s"] == pytest.approx(settle["time_s"])
    assert summary["lost_grains"] == 0
    # the static sinkage (a state a slip curve may give) is the settled wheel's, before the drive digs it deeper
    assert summary["static_sinkage_m"] == pytest.approx(float(before["sinkage_m"].iloc[-1]))
    assert 0.0 < summary["static_sinkage_m"] < summary["channels"]["sinkage_m"]["mean"]


@pytest.mark.engine
@pytest.mark.slow
def test_measured_slip_equals_commanded(point) -> None:  # type: ignore[no-untyped-def]
    for slip in (-0.6, 0.3, 0.6):
        summary, ts = point(slip)
        assert summary["slip_measured"] == pytest.approx(slip, abs=0.01)
        assert summary["spin_fit_residual_m"] < 1e-4  # the final mesh is a rigid rotation of the first
        assert summary["carriage_speed_measured_ms"] == pytest.approx(0.1, rel=1e-3)
        # slip is commanded on the grouser-tip radius (default); the rim slip is recorded too:
        # (1 - i_rim) r_rim = (1 - i_tip) r_tip = v cos(beta) / omega
        assert summary["slip_radius"] == "grouser_tip"
        r_rim, r_tip = summary["rim_radius_m"], summary["grouser_tip_radius_m"]
        assert summary["slip_measured_grouser_tip"] == pytest.approx(slip, abs=0.01)
        assert summary["slip_measured_rim"] == pytest.approx(1 - (1 - slip) * r_tip / r_rim, abs=0.01)
        assert ts["travel_m"].iloc[-1] == pytest.approx(0.08, rel=0.01)


@pytest.mark.engine
@pytest.mark.slow
def test_drawbar_pull_and_torque_follow_slip(point) -> None:  # type: ignore[no-untyped-def]
    res = {s: point(s)[0] for s in SLIPS}
    dp = {s: r["drawbar_pull_N"] for s, r in res.items()}
    se = {s: r["drawbar_pull_N_se"] for s, r in res.items()}
    print("slip curve:", {s: {k: round(r[k], 4) for k in ("drawbar_pull_N", "drawbar_pull_N_se", "torque_Nm",
          "torque_Nm_se", "sinkage_m", "normal_load_N", "wall_s")} for s, r in res.items()})
    assert dp[0.0] < 0.0, f"motion resistance at zero slip: DP = {dp[0.0]:.3g} N"
    assert dp[0.0] < dp[0.3] < dp[0.6], f"DP should rise with slip: {dp}, se {se}"
    T = {s: r["torque_Nm"] for s, r in res.items()}
    assert T[0.6] > 3 * res[0.6]["torque_Nm_se"] and T[0.3] > 3 * res[0.3]["torque_Nm_se"], f"a driven wheel needs positive torque: {T}"
    assert T[-0.6] < -res[-0.6]["torque_Nm_se"], f"a braked wheel is driven by the soil: {T}"
    for r in res.values():
        assert r["drawbar_pull_coefficient"] == pytest.approx(r["drawbar_pull_N"] / W)
        assert abs(r["normal_load_N"] / W - 1.0) < 0.1  # the slide still carries the load


@pytest.mark.engine
@pytest.mark.slow
def test_side_force_follows_slip_angle(point) -> None:  # type: ignore[no-untyped-def]
    straight, _ = point(0.3, 0.0)
    yawed, _ = point(0.3, 30.0)
    fs0, se0 = straight["side_force_N"], straight["side_force_N_se"]
    fs30, se30 = yawed["side_force_N"], yawed["side_force_N_se"]
    print(f"side force: beta 0: {fs0:.4g} +- {se0:.3g} N, beta 30: {fs30:.4g} +- {se30:.3g} N")
    # the carriage drags a wheel yawed by +30 deg toward its right (-axle): the soil pushes it
    # back along +axle, so the side force F.a is positive
    assert fs30 > 3 * se30 and fs30 > 0.05 * W, f"side force at 30 deg: {fs30:.3g} +- {se30:.3g} N"
    assert abs(fs0) < 3 * se0 + 0.02 * W, f"side force at 0 deg: {fs0:.3g} +- {se0:.3g} N"
    assert fs30 > 3 * abs(fs0)


@pytest.mark.engine
@pytest.mark.slow
def test_outputs_and_plot(point, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    summary, ts = point(0.3)
    for col in ("time_s", "travel_m", "slip", "drawbar_pull_N", "side_force_N", "normal_load_N", "torque_Nm", "sinkage_m"):
        assert col in ts.columns
    drive = ts[ts["phase"] == "drive"]
    assert np.nanmedian(drive["slip"]) == pytest.approx(0.3, abs=0.01)
    assert summary["window_blocks"] >= 4 and "criterion" in summary
    for c in tb_step.CHANNELS:
        ch = summary["channels"][c]
        assert np.isfinite(ch["mean"]) and ch["se"] >= 0 and ch["spread_std"] >= 0
    if not summary["steady"]:
        assert summary["no_steady_state"]


@pytest.mark.engine
@pytest.mark.slow
def test_collect_on_slip_sweep_writes_slip_curve(engine: Engine, tmp_path: Path) -> None:
    from regomech.execution.local import run_local
    from regomech.execution.results import collect
    from regomech.study.sweep import plan_sweep

    d = _study_dict(travel_m=0.03, settle_min_s=0.05, n_blocks=6)
    d["sweep"] = {"mode": "list", "parameters": {"testbed.slip": [-0.2, 0.2, 0.5]}}
    plan = plan_sweep(study_from_dict(d))
    out = tmp_path / "sweep"
    outcome = run_local(plan, out, jobs=1)
    assert outcome.counts().get("done") == 3, outcome.states
    df, _, _ = collect(out)
    curve = pd.read_csv(out / slip_curve.SLIP_CURVE_CSV)
    assert list(curve.columns[1 : 1 + len(slip_curve.SLIP_CURVE_COLUMNS)]) == list(slip_curve.SLIP_CURVE_COLUMNS)
    assert curve["slip"].tolist() == [-0.2, 0.2, 0.5]
    assert (curve["slip_angle_deg"] == 0).all()
    assert curve[list(slip_curve.SLIP_CURVE_COLUMNS)].notna().all().all()
    assert (out / slip_curve.SLIP_CURVE_PNG).stat().st_size > 10_000


@pytest.mark.engine
@pytest.mark.slow
def test_paraview_export_one_frame_per_dump(engine: Engine, bed_dir: Path, tmp_path: Path) -> None:
    import meshio

    from regomech.cli.main import main
    from regomech.analysis.paraview import PVD_NAME

    d = _study_dict(travel_m=0.02, settle_min_s=0.05, n_blocks=4)
    d["output"] = {"dump_every_s": 0.05, "dump_format": "binary"}
    tb_step.run(study_from_dict(d), tmp_path, engine, None, bed_dir)
    run_dir = tmp_path / "testbed"
    assert main(["export-paraview", str(run_dir)]) == 0
    pv_dir = run_dir / "paraview"
    grains = sorted(pv_dir.glob("grains_*.vtu"))
    wheels = sorted(pv_dir.glob("wheel_*.vtu"))
    stls = sorted((run_dir / "movie").glob("wheel_*.stl"))
    assert len(grains) >= 4 and len(grains) == len(wheels) == len(stls)
    pvd = (pv_dir / PVD_NAME).read_text()
    assert pvd.count("<DataSet") == len(grains) + len(wheels)
    ts = pd.read_csv(run_dir / "timeseries.csv").set_index("step")
    for g, w in zip(grains, wheels):
        step = int(g.stem.split("_")[1])
        cloud = meshio.read(g)
        assert len(cloud.points) > 1000
        assert {"radius_m", "velocity_ms", "layer"} <= set(cloud.point_data)
        assert cloud.point_data["radius_m"].min() >= 0.004 - 1e-9
        # the wheel surface sits where the time series puts the wheel centre at that step
        centroid = meshio.read(w).points.mean(axis=0)
        row = ts.loc[step]
        assert centroid == pytest.approx([row["centre_x_m"], row["centre_y_m"], row["centre_z_m"]], abs=2e-4)


@pytest.mark.engine
@pytest.mark.slow
def test_towed_wheel_has_no_axle_torque_and_skids(free_point) -> None:  # type: ignore[no-untyped-def]
    summary, ts = free_point("towed")
    T, T_se = summary["torque_Nm"], summary["torque_Nm_se"]
    print("towed:", {k: summary[k] for k in ("torque_Nm", "torque_Nm_se", "slip_steady", "slip_steady_se", "slip_measured",
                                            "spin_rate_rads", "drawbar_pull_N", "drawbar_pull_N_se", "wall_s")})
    assert summary["drive"] == "towed" and summary["slip_commanded"] is None and summary["drive_torque_Nm"] == 0.0
    # no motor: the soil's mean torque about the axle is zero within its standard error
    assert abs(T) < 3 * T_se + 1e-3, f"towed wheel axle torque {T:.3g} +- {T_se:.2g} N m"
    # free rolling or skidding, never driven; the soil resists the towed wheel
    assert summary["slip_steady"] < 0.02 + 3 * summary["slip_steady_se"]
    assert summary["drawbar_pull_N"] < 0.0
    # the spin is free: it starts at the free-rolling rate and then follows the soil
    drive = ts[ts["phase"] == "drive"]
    assert drive["spin_rate_rads"].std() > 0.0
    assert np.isfinite(summary["slip_measured"]) and summary["spin_fit_residual_m"] < 1e-4
    assert (ts[ts["phase"] == "settle"]["spin_rate_rads"] == 0).all()
    assert "slip" in ts.columns and np.nanmedian(drive["slip"]) == pytest.approx(summary["slip_steady"], abs=0.1)


@pytest.mark.engine
@pytest.mark.slow
def test_prescribed_torque_balances_soil_torque(free_point) -> None:  # type: ignore[no-untyped-def]
    summary, _ = free_point("torque")
    towed, _ = free_point("towed")
    T, T_se = summary["torque_Nm"], summary["torque_Nm_se"]
    print("torque:", {k: summary[k] for k in ("torque_Nm", "torque_Nm_se", "torque_balance_Nm", "slip_steady",
                                             "slip_steady_se", "spin_rate_rads", "drawbar_pull_N", "wall_s")})
    # Newton about the axle: in the steady window the soil's torque is equal and opposite to the drive
    assert summary["drive_torque_Nm"] == DRIVE_TORQUE_NM
    assert abs(T - DRIVE_TORQUE_NM) < 3 * T_se + 0.05 * DRIVE_TORQUE_NM, f"{T:.4g} +- {T_se:.2g} N m vs {DRIVE_TORQUE_NM}"
    assert summary["torque_balance_Nm"] == pytest.approx(T - DRIVE_TORQUE_NM)
    # a driven wheel slips forward, more than the towed one, and pulls better
    se = math.hypot(summary["slip_steady_se"], towed["slip_steady_se"])
    assert summary["slip_steady"] > 0.0 and summary["slip_steady"] > towed["slip_steady"] + 3 * se
    assert summary["drawbar_pull_N"] > towed["drawbar_pull_N"]
    assert summary["spin_rate_rads"] > towed["spin_rate_rads"]
