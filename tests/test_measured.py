"""Measured-data format (regomech.calibration.measured): shipped files load, bad files are refused clearly.

No engine needed: every check happens before anything runs.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from regomech.experiments import slip_curve

from regomech.errors import ConfigError
from regomech.calibration.measured import load_measured, read_measured_csv, toml_dumps, write_sidecar
from regomech.calibration.measured_slip import KEY, load_slip_curve

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

REPO = Path(__file__).resolve().parent.parent
MEASURED = REPO / "studies" / "measured"

WHEEL_CSV = "time_s,torque_Nm,sinkage_m\n" + "".join(
    f"{0.01 * i:.3f},{0.1 + 0.001 * i:.4f},{0.001 * i:.4f}\n" for i in range(20)
)
TRIAX_CSV = "sigma3_Pa,axial_strain,deviator_stress_Pa,volumetric_strain\n" + "".join(
    f"{s3:.1f},{0.01 * i:.3f},{s3 * 0.1 * i:.1f},{0.0005 * i:.5f}\n" for s3 in (2000.0, 6000.0) for i in range(8)
)
WHEEL_SIDECAR = """kind = "wheel"
data = "w.csv"
[conditions.wheel]
effective_mass_kg = 0.6
[conditions.wheel.geometry]
diameter_m = 0.08
width_m = 0.04
grouser_count = 10
grouser_height_m = 0.005
grouser_thickness_m = 0.003
mesh_size_m = 0.006
[noise]
torque_Nm = 0.01
[free]
"contact.friction" = [0.2, 0.9]
"""
TRIAX_SIDECAR = """kind = "triaxial"
data = "t.csv"
[conditions.triaxial]
confining_pressures_Pa = [2000.0, 6000.0]
[free]
"contact.friction" = [0.2, 0.9]
"""


def _write(tmp: Path, sidecar: str, csv: str, name: str) -> Path:
    (tmp / name).write_text(csv)
    p = tmp / (Path(name).stem + ".toml")
    p.write_text(sidecar)
    return p


def _wheel(tmp: Path, csv: str = WHEEL_CSV, sidecar: str = WHEEL_SIDECAR) -> Path:
    return _write(tmp, sidecar, csv, "w.csv")


def _triax(tmp: Path, csv: str = TRIAX_CSV, sidecar: str = TRIAX_SIDECAR) -> Path:
    return _write(tmp, sidecar, csv, "t.csv")


# ---------------------------------------------------------------- good files
SHIPPED = ["wheel_plain", "wheel_rig_torque", "wheel_compaction", "wheel_cohesion", "wheel_rolling", "wheel_crust",
           "triax_rolling", "triax_plain", "triax_cohesion", "pair_wheel", "pair_triax", "wheel_compaction_density"]
SHIPPED_SLIP = ["slip_plain"]
BASE_OF_KIND = {"wheel": "base_wheel.toml", "triaxial": "base_triaxial.toml", "slip_curve": "base_testbed.toml"}


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_datasets_load(name: str) -> None:
    m = load_measured(MEASURED / f"{name}.toml")
    assert m.name == name
    assert m.free == {"contact.friction": (0.3, 0.7)}
    assert len(m.frame) > 50
    if m.kind == "wheel":
        assert m.channels == ("torque_Nm", "sinkage_m")
        assert np.all(np.diff(m.frame["time_s"]) > 0)
        assert m.spin_start_s == pytest.approx(0.1)
    else:
        assert m.groups == [2000.0, 6000.0]
        assert m.channels == ("deviator_stress_Pa", "volumetric_strain")
    # the sidecar declares test conditions only: nothing of the injected effect (the loop never
    # looks at file names; the shipped ones are descriptive for people)
    side = tomllib.loads((MEASURED / f"{name}.toml").read_text())
    text = repr({k: side.get(k) for k in ("conditions", "noise", "free", "description")})
    for word in ("rig_", "pour_friction", "fill_friction", "rolling", "cohesion", "compaction", "consolidation_friction"):
        assert word not in text


def test_the_derived_dataset_is_its_sources_data_with_the_beds_measured_density() -> None:
    """wheel_compaction_density (make_datasets.py DERIVED): wheel_compaction's rows, plus the density of
    the bed that made them (its truth record) as a state with a 1 % sd."""
    src, der = load_measured(MEASURED / "wheel_compaction.toml"), load_measured(MEASURED / "wheel_compaction_density.toml")
    pd.testing.assert_frame_equal(src.frame, der.frame)
    truth = __import__("json").loads((MEASURED / "wheel_compaction.truth.json").read_text())
    (st,) = der.states
    assert st.name == "bed_bulk_density_kgm3" and st.value == round(truth["bed"]["bulk_density_kgm3"])
    assert st.sigma == pytest.approx(0.01 * st.value) and not src.states


@pytest.mark.parametrize("name", SHIPPED_SLIP)
def test_shipped_slip_curves_load(name: str) -> None:
    m = load_measured(MEASURED / f"{name}.toml")
    assert m.kind == "slip_curve" and m.name == name
    assert m.free == {"contact.friction": (0.3, 0.7)}
    assert m.study_path is not None and m.study_path.name == "base_testbed.toml"
    assert len(m.frame) >= 3 and set(m.channels) >= {"drawbar_pull_N", "sinkage_m"}
    side = tomllib.loads((MEASURED / f"{name}.toml").read_text())
    assert "slip" not in side["conditions"].get("testbed", {})
    assert all(spec.relative > 0 for spec in m.noise_spec.values())


def _declared_mass_mean_radius(size: dict) -> float:
    return float(sum(r * f for r, f in zip(size["radii_m"], size["mass_fractions"])))


@pytest.mark.parametrize("name", SHIPPED + SHIPPED_SLIP)
def test_shipped_datasets_are_not_the_models_realisation(name: str) -> None:
    """No inverse crime (issue #15 item 9): every dataset is poured at a bed seed other than its model's
    (and the loop's replicates, the model's + 1 .. + 3), from another grain realisation, and says so."""
    from regomech.study.load import read_study_dict, study_from_dict

    truth = __import__("json").loads((MEASURED / f"{name}.truth.json").read_text())
    side = tomllib.loads((MEASURED / f"{name}.toml").read_text())
    base = MEASURED / (side.get("study") or BASE_OF_KIND[truth["kind"]])
    model_seed = study_from_dict(read_study_dict(base)).bed.seed
    assert truth["inverse_crime"] is False
    assert truth["model_bed_seed"] == model_seed
    assert truth["data_bed_seed"] not in range(model_seed, model_seed + 4)  # the model's and its replicates'
    assert truth["study"]["bed"]["seed"] == truth["data_bed_seed"]  # the run that made the data
    assert "seed" not in side["conditions"].get("bed", {})  # never declared: the model keeps its own
    # another grain realisation: the declared size law's classes, not the declared sizes themselves,
    # with the same mass-weighted mean radius
    declared = side["conditions"]["grains"]["size"]
    poured = truth["study"]["grains"]["size"]
    assert truth["realisation"]["grains"]["size"] == poured
    assert sorted(poured["radii_m"]) != sorted(declared["radii_m"])
    assert _declared_mass_mean_radius(poured) == pytest.approx(_declared_mass_mean_radius(declared), rel=1e-6)
    # outputs hold relative paths only
    assert not Path(side["data"]).is_absolute() and not Path(side.get("study", "x")).is_absolute()
    assert str(REPO) not in (MEASURED / f"{name}.toml").read_text()


def test_synthetic_refuses_the_models_seed() -> None:
    from regomech.study.load import read_study_dict
    from regomech.testing.synthetic import check_realisation

    base = read_study_dict(MEASURED / "base_wheel.toml")
    for seed in (21, 22, 23, 24):  # the model's and its three default replicates'
        with pytest.raises(ConfigError, match="prove nothing"):
            check_realisation(base, {**base, "bed": {**base["bed"], "seed": seed}})
    assert check_realisation(base, {**base, "bed": {**base["bed"], "seed": 7001}}) == {"model_bed_seed": 21,
                                                                                        "data_bed_seed": 7001}


def test_noise_declared_or_estimated_and_said_so() -> None:
    declared = load_measured(MEASURED / "wheel_rig_torque.toml")
    # relative noise (issue #15 item 9): torque 5 mN m + 5 %, sinkage 0.1 mm + 1 %, as make_datasets.py declares
    assert declared.noise_spec["torque_Nm"].absolute == 0.005 and declared.noise_spec["torque_Nm"].relative == 0.05
    assert declared.noise_spec["sinkage_m"].absolute == 0.0001 and declared.noise_spec["sinkage_m"].relative == 0.01
    t = declared.frame["torque_Nm"].to_numpy()
    np.testing.assert_allclose(declared.noise_sigma("torque_Nm"), np.sqrt(0.005 ** 2 + (0.05 * t) ** 2))
    assert all(s.startswith("declared") and "relative" in s for s in declared.noise_source.values())
    est = load_measured(MEASURED / "wheel_plain.toml")
    assert all("estimated" in s for s in est.noise_source.values())
    assert 0 < est.noise["sinkage_m"] < 0.002 and 0 < est.noise["torque_Nm"] < 0.1


def test_minimal_files_and_comment_lines(tmp_path: Path) -> None:
    m = load_measured(_wheel(tmp_path, "# logger v2\n\n" + WHEEL_CSV))
    assert m.kind == "wheel" and len(m.frame) == 20 and m.lines[0] == 4
    t = load_measured(_triax(tmp_path))
    assert t.groups == [2000.0, 6000.0]


def test_sidecar_round_trip(tmp_path: Path) -> None:
    side = {"kind": "wheel", "data": "w.csv", "spin_start_s": 0.1,
            "conditions": {"gravity": 9.81, "wheel": {"effective_mass_kg": 0.6, "geometry": {"diameter_m": 0.08}}},
            "noise": {"torque_Nm": 0.01}, "free": {"contact.friction": [0.2, 0.9]}}
    path = write_sidecar(tmp_path / "x.toml", side, header="test")
    assert tomllib.loads(path.read_text()) == side
    assert toml_dumps({"a": {"b": [1.0, 2.0]}}).strip().startswith("[a]")


# ---------------------------------------------------------------- bad CSVs
def _refused(path: Path, *fragments: str) -> str:
    with pytest.raises(ConfigError) as info:
        load_measured(path)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, f"{f!r} not in: {msg}"
    return msg


def test_missing_column(tmp_path: Path) -> None:
    csv = "time_s,torque_Nm\n0,1\n0.1,1\n0.2,1\n0.3,1\n"
    _refused(_wheel(tmp_path, csv), "w.csv", "missing required column", "'sinkage_m'")


@pytest.mark.parametrize(
    "header, fragments",
    [
        ("time_s,torque_Nmm,sinkage_m", ("'torque_Nmm'", "'torque_Nm'", "multiply by 0.001")),
        ("time_s,torque_Nm,sinkage_mm", ("'sinkage_mm'", "'sinkage_m'", "multiply by 0.001")),
        ("time_ms,torque_Nm,sinkage_m", ("'time_ms'", "'time_s'")),
        ("time_s,Torque,sinkage_m", ("'Torque'", "'torque_Nm'")),
    ],
)
def test_wrong_units_in_column_names(tmp_path: Path, header: str, fragments: tuple[str, ...]) -> None:
    csv = header + "\n" + WHEEL_CSV.split("\n", 1)[1]
    _refused(_wheel(tmp_path, csv), "w.csv", *fragments)


def test_kpa_column_names_and_kpa_looking_stresses(tmp_path: Path) -> None:
    csv = TRIAX_CSV.replace("sigma3_Pa,", "sigma3_kPa,", 1)
    _refused(_triax(tmp_path, csv), "'sigma3_kPa'", "'sigma3_Pa'", "multiply by 1000")
    kpa = "sigma3_Pa,axial_strain,deviator_stress_Pa\n" + "".join(
        f"{s3},{0.01 * i:.3f},{s3 * 0.1 * i:.2f}\n" for s3 in (2.0, 6.0) for i in range(8))
    _refused(_triax(tmp_path, kpa), "t.csv", "'sigma3_Pa'", "kPa")
    # deviator in kPa against sigma3 in Pa: a factor 1000 between the columns
    mixed = "sigma3_Pa,axial_strain,deviator_stress_Pa\n" + "".join(
        f"{s3},{0.01 * i:.3f},{s3 * 1e-4 * i:.4f}\n" for s3 in (2000.0, 6000.0) for i in range(1, 8))
    _refused(_triax(tmp_path, mixed), "'deviator_stress_Pa'", "kPa")
    # pressures that match none of those declared (kPa hint when 1000 x smaller)
    other = TRIAX_CSV.replace("6000.0,", "6.0,")
    _refused(_triax(tmp_path, other), "t.csv", "sigma3_Pa", "6 Pa", "kPa")


def test_nan_empty_and_text_cells_name_column_row_and_line(tmp_path: Path) -> None:
    rows = WHEEL_CSV.splitlines()
    bad = rows.copy()
    bad[5] = "0.040,NaN,0.004"
    _refused(_wheel(tmp_path, "\n".join(bad) + "\n"), "w.csv", "'torque_Nm'", "NaN", "data row 5", "line 6")
    bad = rows.copy()
    bad[3] = "0.020,0.102,"
    _refused(_wheel(tmp_path, "\n".join(bad) + "\n"), "'sinkage_m'", "empty", "data row 3")
    bad = rows.copy()
    bad[7] = "0.060,abc,0.006"
    _refused(_wheel(tmp_path, "\n".join(bad) + "\n"), "'torque_Nm'", "'abc'", "data row 7")


def test_time_must_increase(tmp_path: Path) -> None:
    rows = WHEEL_CSV.splitlines()
    rows[10], rows[11] = rows[11], rows[10]
    _refused(_wheel(tmp_path, "\n".join(rows) + "\n"), "w.csv", "'time_s'", "not strictly increasing", "data row 11")


def test_strain_must_not_decrease_within_a_test(tmp_path: Path) -> None:
    rows = TRIAX_CSV.splitlines()
    rows[4], rows[5] = rows[5], rows[4]
    _refused(_triax(tmp_path, "\n".join(rows) + "\n"), "t.csv", "'axial_strain'", "decreases", "sigma3_Pa = 2000",
             "data row 5")


def test_percent_strain_and_mm_sinkage(tmp_path: Path) -> None:
    pct = TRIAX_CSV.splitlines()
    pct = [pct[0]] + [",".join([r.split(",")[0], str(float(r.split(",")[1]) * 100), *r.split(",")[2:]]) for r in pct[1:]]
    _refused(_triax(tmp_path, "\n".join(pct) + "\n"), "'axial_strain'", "percent")
    mm = "time_s,torque_Nm,sinkage_m\n" + "".join(f"{0.01 * i:.3f},0.1,{0.5 * i:.2f}\n" for i in range(10))
    _refused(_wheel(tmp_path, mm), "'sinkage_m'", "mm")
    # larger than the wheel (0.08 m) but below a metre: caught against the declared geometry
    cm = "time_s,torque_Nm,sinkage_m\n" + "".join(f"{0.01 * i:.3f},0.1,{0.02 * i:.2f}\n" for i in range(10))
    _refused(_wheel(tmp_path, cm), "'sinkage_m'", "wheel diameter")


def test_data_file_missing(tmp_path: Path) -> None:
    p = tmp_path / "x.toml"
    p.write_text(WHEEL_SIDECAR.replace("w.csv", "nothere.csv"))
    _refused(p, "nothere.csv", "not found")


# ---------------------------------------------------------------- bad sidecars
@pytest.mark.parametrize(
    "edit, fragments",
    [
        (lambda s: s.replace('kind = "wheel"', 'kind = "rover"'), ("kind",)),
        (lambda s: "colour = 3\n" + s, ("colour", "unknown key")),
        (lambda s: s.replace("[0.2, 0.9]", "[0.9, 0.2]"), ("free", "low < high")),
        (lambda s: s.replace('"contact.friction"', '"contact.frction"'), ("contact.frction", "did you mean")),
        (lambda s: s.replace("[noise]\ntorque_Nm = 0.01", "[noise]\ntorque_Nm = -1.0"), ("noise", "positive")),
        (lambda s: s.replace("[noise]\ntorque_Nm = 0.01", "[noise]\nforce_z_N = 1.0"), ("force_z_N",)),
        (lambda s: s.replace("effective_mass_kg = 0.6", "effective_mass_kg = -1.0"), ("effective_mass_kg", "conditions")),
        (lambda s: 'steps = ["fill"]\n' + s.replace('kind = "wheel"\n', 'kind = "wheel"\n'), ("unknown key",)),
        (lambda s: s.replace("[conditions.wheel]", "[conditions]\nsteps = [\"fill\"]\n[conditions.wheel]"),
         ("may not set steps",)),
        (lambda s: s.replace("[conditions.wheel]", "[conditions.contact]\nfriction = 0.5\n[conditions.wheel]"),
         ("both a known condition and a free parameter",)),
        (lambda s: s + "[compare]\nchannels = [\"force_z_N\"]\n", ("compare.channels", "force_z_N")),
        (lambda s: s.replace("[conditions.wheel]", "spin_start_s = 5.0\n[conditions.wheel]"), ("before spin_start_s",)),
    ],
)
def test_bad_sidecars_refused(tmp_path: Path, edit, fragments: tuple[str, ...]) -> None:  # type: ignore[no-untyped-def]
    _refused(_wheel(tmp_path, sidecar=edit(WHEEL_SIDECAR)), *fragments)


def test_not_toml(tmp_path: Path) -> None:
    _refused(_wheel(tmp_path, sidecar="kind = = 3"), "w.toml", "not valid TOML")


def test_read_csv_directly_names_the_file(tmp_path: Path) -> None:
    p = tmp_path / "a.csv"
    p.write_text("time_s,torque_Nm,sinkage_m\n")
    with pytest.raises(ConfigError, match="a.csv: no data rows"):
        read_measured_csv(p, "wheel")


def test_relative_noise_on_a_wheel(tmp_path: Path) -> None:
    side = WHEEL_SIDECAR.replace("[noise]\ntorque_Nm = 0.01", '[noise]\ntorque_Nm = "5%"\nsinkage_m = { absolute = 1e-4, relative = "2%" }')
    m = load_measured(_wheel(tmp_path, sidecar=side))
    t = m.frame["torque_Nm"].to_numpy()
    np.testing.assert_allclose(m.noise_sigma("torque_Nm"), 0.05 * np.abs(t))
    s = m.frame["sinkage_m"].to_numpy()
    np.testing.assert_allclose(m.noise_sigma("sinkage_m"), np.sqrt(1e-4 ** 2 + (0.02 * s) ** 2))
    assert m.noise["torque_Nm"] == pytest.approx(0.05 * np.median(np.abs(t)))
    assert "5 %" in m.noise_source["torque_Nm"] and "relative" in m.noise_source["torque_Nm"]
    absolute = load_measured(_wheel(tmp_path))
    np.testing.assert_allclose(absolute.noise_sigma("torque_Nm"), 0.01)


@pytest.mark.parametrize(
    "value, fragments",
    [('"150%"', ("noise.torque_Nm", "between 0 and 100 %")), ('"abc"', ("noise.torque_Nm", '"5%"')),
     ("0.0", ("noise.torque_Nm", "positive")), ("[1, 2]", ("noise.torque_Nm", "positive number")),
     ('{ absolute = 0.1, rel = "5%" }', ("noise.torque_Nm", "absolute and relative only")),
     ('{ absolute = -0.1 }', ("noise.torque_Nm.absolute", "non-negative"))],
)
def test_bad_noise_declarations(tmp_path: Path, value: str, fragments: tuple[str, ...]) -> None:
    _refused(_wheel(tmp_path, sidecar=WHEEL_SIDECAR.replace("torque_Nm = 0.01", f"torque_Nm = {value}")), *fragments)


# ---------------------------------------------------------------- slip curves
FIXTURES = Path(__file__).parent / "fixtures" / "measured"
REFERENCE_SLIP_CURVE = REPO / "studies" / "reference_results" / "single_wheel_testbed_slip_curve.csv"
SLIP_CSV = "slip,slip_angle_deg,drawbar_pull_N,drawbar_pull_N_se,torque_Nm\n-0.5,0,-9,0.4,0.1\n0.2,0,-1,0.3,0.6\n0.5,30,1,0.5,0.8\n"


def test_slip_channels_are_the_testbeds() -> None:
    """The reader's channels are those ``collect`` writes; every column it writes is known."""
    from regomech.calibration import measured_slip
    from regomech.experiments import testbed

    assert measured_slip.CHANNELS == testbed.CHANNELS
    assert set(slip_curve.SLIP_CURVE_COLUMNS) <= measured_slip._wanted()


def test_collect_table_on_record_is_read_as_is() -> None:
    points, rec = load_slip_curve(REFERENCE_SLIP_CURVE)
    raw = pd.read_csv(REFERENCE_SLIP_CURVE)
    n = len(raw)  # 10 points since the three missing beta = 30 deg ones were run
    assert rec.channels == ("drawbar_pull_N", "side_force_N", "normal_load_N", "torque_Nm", "sinkage_m")
    assert rec.n_points == rec.n_rows == n and rec.replicated_points == 0
    assert rec.slip_angles_deg == (0.0, 30.0) and rec.has_slip_angle
    assert {"case_id", "slip_measured", "tractive_efficiency", "load_N"} <= set(rec.ignored_columns)
    # the table's steady = False rows, said, not dropped
    assert rec.unsteady_rows == tuple(int(i) + 1 for i in np.flatnonzero(~raw["steady"].astype(bool).to_numpy()))
    assert rec.unsteady_rows
    assert not points.duplicated(list(KEY)).any()
    assert list(points["slip_angle_deg"]) == sorted(points["slip_angle_deg"])
    merged = points.merge(raw, on=list(KEY), suffixes=("", "_raw"))
    assert len(merged) == n
    for c in rec.channels:
        np.testing.assert_allclose(merged[c], merged[c + "_raw"])
        np.testing.assert_allclose(merged[c + "_se"], merged[c + "_se_raw"])
        np.testing.assert_allclose(merged[c + "_sigma"], merged[c + "_se_raw"])  # no noise declared
        assert (merged[c + "_n"] == 1).all()
    assert "table" in rec.uncertainty["torque_Nm"]


def test_collect_writer_output_is_accepted(tmp_path: Path) -> None:
    """What ``regomech collect`` writes for a 3-point testbed sweep (slip_curve.write_slip_curve on
    a results table) loads, and as a slip_curve measurement too."""
    from regomech.experiments.slip_curve import SLIP_CURVE_CSV, write_slip_curve
    from regomech.experiments.testbed import CHANNELS

    slips = [-0.2, 0.2, 0.5]
    results = pd.DataFrame({"case_id": [f"c-{i}" for i in range(3)], "state": "done",
                            "testbed.slip_commanded": slips, "testbed.slip_angle_deg": 0.0,
                            "testbed.slip_measured": slips, "testbed.load_N": 25.0, "testbed.slip_radius_m": 0.058,
                            "testbed.steady": [True, True, False], "testbed.tractive_efficiency": [np.nan, 0.3, 0.5],
                            "testbed.drive": ["slip", "slip", "towed"], "testbed.drive_torque_Nm": np.nan,
                            "testbed.slip_steady_se": [np.nan, np.nan, 0.01]})
    for k, c in enumerate(CHANNELS):
        results[f"testbed.{c}"] = [25.0 if c == "normal_load_N" else 0.01 * (k + 1) * (i + 1) for i in range(3)]
        results[f"testbed.{c}_se"] = 0.001 * (k + 1)
    assert write_slip_curve(results, tmp_path) == tmp_path / SLIP_CURVE_CSV
    points, rec = load_slip_curve(tmp_path / SLIP_CURVE_CSV)
    assert list(points["slip"]) == slips and rec.channels == CHANNELS and rec.unsteady_rows == (3,)
    assert {"case_id", "slip_measured", "load_N", "slip_radius_m"} <= set(rec.ignored_columns)  # read past
    (tmp_path / "m.toml").write_text(f'kind = "slip_curve"\ndata = "{SLIP_CURVE_CSV}"\n[conditions.testbed]\n'
                                     'normal_load_N = 25.0\n[free]\n"contact.friction" = [0.3, 0.8]\n')
    m = load_measured(tmp_path / "m.toml")
    assert m.kind == "slip_curve" and m.channels == CHANNELS and m.x_column == "slip" and m.groups == [0.0]


def test_slip_trials_fixture_replicates_and_noise() -> None:
    m = load_measured(FIXTURES / "slip_trials.toml")
    assert m.slip is not None and m.kind == "slip_curve"
    assert m.channels == ("drawbar_pull_N", "side_force_N", "torque_Nm", "sinkage_m")  # only those present
    assert m.slip.n_rows == 9 and m.slip.n_points == 6 and m.slip.replicated_points == 2
    f = m.frame.set_index(list(KEY))
    # slip 0.2 (0.199, 0.2, 0.201 within slip_tol): mean, sd of the mean from the scatter
    p = f.loc[(0.2, 0.0)]
    assert p["n_rows"] == 3 and p["drawbar_pull_N"] == pytest.approx(-2.0)
    assert p["drawbar_pull_N_se"] == pytest.approx(1.0 / np.sqrt(3))
    assert p["side_force_N"] == pytest.approx(0.2) and p["side_force_N_n"] == 2  # one trial had no side force
    # slip 0.5: two rows of n = 2 trials with sd 0.7: pooled within + between
    q = f.loc[(0.5, 0.0)]
    assert q["drawbar_pull_N_n"] == 4 and q["drawbar_pull_N"] == pytest.approx(2.0)
    assert q["drawbar_pull_N_se"] == pytest.approx(np.sqrt((2 * 0.49 + 2 * 2 * 0.25) / 3 / 4))
    # single rows without an sd take the pooled replicate scatter (torque: 0.02 N m)
    assert f.loc[(-0.3, 0.0), "torque_Nm_se"] == pytest.approx(0.02)
    assert np.isnan(f.loc[(-0.3, 0.0), "side_force_N"]) and f.loc[(-0.3, 0.0), "side_force_N_n"] == 0
    # sigma = se (+) declared noise: absolute 0.2 N + 5 % for drawbar pull, 10 % side force
    r = f.loc[(0.2, 30.0)]
    assert r["drawbar_pull_N_sigma"] == pytest.approx(np.sqrt(0.9 ** 2 + 0.2 ** 2 + (0.05 * 4.5) ** 2))
    assert r["side_force_N_sigma"] == pytest.approx(np.sqrt(f["side_force_N_se"].loc[(0.2, 30.0)] ** 2 + 0.98 ** 2))
    np.testing.assert_allclose(m.noise_sigma("sinkage_m"), m.frame["sinkage_m_sigma"])
    assert m.groups == [0.0, 30.0] and m.lines[0] == 5
    assert m.summary()["slip_curve"]["replicated_points"] == 2


def test_replicate_tolerance_from_the_sidecar(tmp_path: Path) -> None:
    csv = "slip,drawbar_pull_N,drawbar_pull_N_se\n0.20,1.0,0.1\n0.21,2.0,0.1\n0.5,3.0,0.1\n"
    (tmp_path / "s.csv").write_text(csv)
    side = 'kind = "slip_curve"\ndata = "s.csv"\n[free]\n"contact.friction" = [0.3, 0.8]\n'
    (tmp_path / "s.toml").write_text(side)
    assert len(load_measured(tmp_path / "s.toml").frame) == 3  # default slip_tol 0.005
    (tmp_path / "s.toml").write_text(side + "[compare]\nslip_tol = 0.02\n")
    m = load_measured(tmp_path / "s.toml")
    assert len(m.frame) == 2 and m.frame["slip"].iloc[0] == pytest.approx(0.205)
    assert m.frame["slip_angle_deg"].eq(0.0).all() and not m.slip.has_slip_angle  # type: ignore[union-attr]


def _slip_refused(tmp_path: Path, csv: str, *fragments: str, sidecar: str = "") -> None:
    (tmp_path / "s.csv").write_text(csv)
    (tmp_path / "s.toml").write_text('kind = "slip_curve"\ndata = "s.csv"\n' + sidecar + '[free]\n"contact.friction" = [0.3, 0.8]\n')
    msg = _refused(tmp_path / "s.toml", *fragments)
    assert "s.csv" in msg or "s.toml" in msg


def _edit(csv: str, row: int, col: str, value: str) -> str:
    lines = csv.splitlines()
    head = lines[0].split(",")
    cells = lines[row].split(",")
    cells[head.index(col)] = value
    lines[row] = ",".join(cells)
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "make, fragments",
    [
        (lambda c: _edit(c, 2, "drawbar_pull_N", "NaN"), ("'drawbar_pull_N'", "NaN", "data row 2", "line 3")),
        (lambda c: _edit(c, 2, "torque_Nm", "abc"), ("'torque_Nm'", "'abc'", "data row 2")),
        (lambda c: _edit(c, 3, "slip", "1.5"), ("'slip'", "1.5", "data row 3", "[-1, 1]")),
        (lambda c: c.replace("-0.5,", "-50,").replace("0.2,", "20,").replace("\n0.5,", "\n50,"), ("'slip'", "percent")),
        (lambda c: _edit(c, 1, "slip", ""), ("'slip'", "empty", "data row 1")),
        (lambda c: _edit(c, 3, "slip_angle_deg", "120"), ("'slip_angle_deg'", "120", "[0, 90]")),
        (lambda c: _edit(c, 3, "slip_angle_deg", "-30"), ("'slip_angle_deg'", "[0, 90]", "magnitude")),
        (lambda c: _edit(c, 1, "drawbar_pull_N_se", "-0.4"), ("'drawbar_pull_N_se'", "negative", "data row 1")),
        (lambda c: c.replace("drawbar_pull_N,drawbar_pull_N_se,", "x,drawbar_pull_N_se,"),
         ("'drawbar_pull_N_se'", "no channel column 'drawbar_pull_N'")),
        (lambda c: c.replace("drawbar_pull_N,drawbar_pull_N_se,", "x,y,"), ("at least one force or sinkage", "torque_Nm")),
        (lambda c: c.replace("slip,slip_angle", "slp,slip_angle"), ("missing required column 'slip'",)),
        (lambda c: c.replace("drawbar_pull_N,", "drawbar_pull_kN,"), ("'drawbar_pull_kN'", "'drawbar_pull_N'", "multiply by 1000")),
        (lambda c: c.replace("slip_angle_deg", "slip_angle_rad"), ("'slip_angle_rad'", "'slip_angle_deg'", "57.29")),
        (lambda c: c.replace("torque_Nm\n", "torque_Nmm\n"), ("'torque_Nmm'", "multiply by 0.001")),
        (lambda c: c.replace("torque_Nm\n", "sinkage_m\n").replace(",0.6\n", ",60\n"), ("'sinkage_m'", "mm")),
        (lambda c: c.replace("torque_Nm\n", "normal_load_N\n").replace(",0.6\n", ",-25\n"), ("'normal_load_N'", "positive")),
        (lambda c: c.replace("torque_Nm\n", "torque_Nm,n\n").replace("\n-0.5,0,-9,0.4,0.1\n", "\n-0.5,0,-9,0.4,0.1,2.5\n")
         .replace(",0.6\n", ",0.6,1\n").replace(",0.8\n", ",0.8,1\n"), ("'n'", "2.5", "whole number")),
        (lambda c: c.replace("drawbar_pull_N_se,", "drawbar_pull_N_se,drawbar_pull_N_sd,").replace(",0.4,", ",0.4,0.4,")
         .replace(",0.3,", ",0.3,0.3,").replace(",0.5,0.8", ",0.5,0.5,0.8"), ("give one of them",)),
        (lambda c: _edit(_edit(c, 2, "drawbar_pull_N", ""), 2, "torque_Nm", ""), ("data row 2", "no channel value")),
        (lambda c: c.replace(",0.1\n", ",\n").replace(",0.6\n", ",\n").replace(",0.8\n", ",\n"),
         ("'torque_Nm'", "empty in every row")),
        (lambda c: c, ("'torque_Nm'", "no uncertainty", "slip = -0.5", "line 2", "[noise] torque_Nm")),
    ],
)
def test_bad_slip_curves_refused(tmp_path: Path, make, fragments: tuple[str, ...]) -> None:  # type: ignore[no-untyped-def]
    csv = SLIP_CSV.replace("torque_Nm\n", "torque_Nm\n")
    noise = "" if "no uncertainty" in fragments else "[noise]\ntorque_Nm = 0.01\n"
    _slip_refused(tmp_path, make(csv), *fragments, sidecar=noise)


@pytest.mark.parametrize(
    "sidecar, fragments",
    [
        ("[conditions.testbed]\nslip = 0.3\n[noise]\ntorque_Nm = 0.01\n", ("may not set testbed.slip", "rows give them")),
        ("[noise]\ntorque_Nm = 0.01\nsinkage_m = 0.001\n", ("noise.sinkage_m", "no column")),
        ('[noise]\ntorque_Nm = "5%"\n[compare]\nchannels = ["side_force_N"]\n', ("compare.channels", "side_force_N")),
        ("[noise]\ntorque_Nm = 0.01\n[compare]\nslip_tol = 0.5\n", ("compare.slip_tol",)),
        ("[noise]\ntorque_Nm = 0.01\n[conditions.testbed.geometry]\ndiameter_m = 0.116\n", ()),  # accepted
    ],
)
def test_bad_slip_sidecars_refused(tmp_path: Path, sidecar: str, fragments: tuple[str, ...]) -> None:
    if not fragments:
        (tmp_path / "s.csv").write_text(SLIP_CSV)
        (tmp_path / "s.toml").write_text('kind = "slip_curve"\ndata = "s.csv"\n' + sidecar)
        assert load_measured(tmp_path / "s.toml").noise_spec["torque_Nm"].absolute == 0.01
        return
    _slip_refused(tmp_path, SLIP_CSV, *fragments, sidecar=sidecar)


def test_read_measured_csv_slip_curve(tmp_path: Path) -> None:
    (tmp_path / "s.csv").write_text("# a comment\n" + SLIP_CSV)
    frame, lines = read_measured_csv(tmp_path / "s.csv", "slip_curve")
    assert list(frame["slip"]) == [-0.5, 0.2, 0.5] and list(lines) == [3, 4, 5]
    with pytest.raises(ConfigError, match="unknown kind 'rover'"):
        read_measured_csv(tmp_path / "s.csv", "rover")


# ---------------------------------------------------------------- scalar states as data
def test_scalar_states_as_data(tmp_path: Path) -> None:
    side = (TRIAX_SIDECAR + '[states.consolidated_void_ratio]\n"2000" = { value = 0.71, sd = 0.01 }\n'
            '"6000.0" = { value = 0.69, sd = "2%" }\n')
    m = load_measured(_triax(tmp_path, sidecar=side))
    assert [(s.name, s.sigma3_Pa, s.value) for s in m.states] == [("consolidated_void_ratio", 2000.0, 0.71),
                                                                  ("consolidated_void_ratio", 6000.0, 0.69)]
    assert m.states[0].sigma == pytest.approx(0.01) and m.states[1].sigma == pytest.approx(0.02 * 0.69)
    assert m.summary()["states"][1]["sigma3_Pa"] == 6000.0
    w = load_measured(_wheel(tmp_path, sidecar=WHEEL_SIDECAR + "[states]\nstatic_sinkage_m = { value = 0.004, sd = 3e-4 }\n"))
    assert w.states[0].model_field == "sinkage_at_spin_start_m" and w.states[0].sigma == pytest.approx(3e-4)
    slip = FIXTURES / "slip_trials.toml"
    (tmp_path / "slip_trials.csv").write_text((FIXTURES / "slip_trials.csv").read_text())
    (tmp_path / "st.toml").write_text(slip.read_text() + "\n[states]\nstatic_sinkage_m = { value = 0.02, sd = \"5%\" }\n")
    assert load_measured(tmp_path / "st.toml").states[0].sigma == pytest.approx(0.001)


@pytest.mark.parametrize(
    "states, fragments",
    [
        ("[states]\nstatic_sinkage_m = { value = 4.0, sd = 0.1 }\n", ("states.static_sinkage_m.value", "mm")),
        ("[states]\nstatic_sinkage_m = { value = 0.004 }\n", ("states.static_sinkage_m", "value = ..., sd = ...")),
        ("[states]\nstatic_sinkage_m = { value = 0.004, sd = -1.0 }\n", ("static_sinkage_m.sd", "positive")),
        ("[states]\nconsolidated_void_ratio = { value = 0.7, sd = 0.01 }\n", ("states.consolidated_void_ratio",
                                                                               "not a state of a wheel measurement")),
        ("[states]\nporosity = 0.4\n", ("states.porosity", "allowed: static_sinkage_m")),
    ],
)
def test_bad_scalar_states(tmp_path: Path, states: str, fragments: tuple[str, ...]) -> None:
    _refused(_wheel(tmp_path, sidecar=WHEEL_SIDECAR + states), *fragments)


def test_void_ratio_at_an_unknown_pressure(tmp_path: Path) -> None:
    side = TRIAX_SIDECAR + '[states.consolidated_void_ratio]\n"3000" = { value = 0.71, sd = 0.01 }\n'
    _refused(_triax(tmp_path, sidecar=side), "states.consolidated_void_ratio.3000", "none of the data's confining pressures")
