"""Measured-data format (regomech.calibration.measured): shipped files load, bad files are refused clearly.

No engine needed: every check happens before anything runs.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from regomech.errors import ConfigError
from regomech.calibration.measured import load_measured, read_measured_csv, toml_dumps, write_sidecar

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
@pytest.mark.parametrize("name", ["wheel_plain", "wheel_rig_torque", "wheel_compaction", "wheel_cohesion", "wheel_rolling",
                                  "triax_rolling", "triax_plain", "triax_cohesion"])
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


def test_noise_declared_or_estimated_and_said_so() -> None:
    declared = load_measured(MEASURED / "wheel_rig_torque.toml")
    assert declared.noise == {"torque_Nm": 0.01, "sinkage_m": 0.0002}
    assert set(declared.noise_source.values()) == {"declared"}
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
