"""The wheel on its arm against the real engine (a ~1.2k-grain bed, digs of a fraction of a second).

Checks: force balance (static arm carries m g), the arm constraint, the sign and onset of
torque, a gravity trend, reproducibility across runs and rank counts, early refusal of bad input.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from regomech.experiments import wheel as wheel_step
from regomech.study.load import study_from_dict
from regomech.engine.liggghts import Engine
from regomech.errors import ConfigError
from regomech.experiments.fill import run_fill
from regomech.io import iter_dump_frames, read_dump

# engine tests are marked by the fixtures they use (conftest.pytest_collection_modifyitems)

BASE: dict[str, Any] = {
    "name": "wheeltest",
    "steps": ["fill", "wheel"],
    "grains": {"size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}},
    "bed": {"length_m": 0.24, "width_m": 0.08, "fill_height_m": 0.04, "box_height_m": 0.17, "seed": 21},
    # soft 5 MPa grains under a 1 kg, 4 cm wide wheel: about 6 % mean overlap (regomech.study.timestep)
    "overlap": {"max_ratio": 0.15},
    "wheel": {
        "effective_mass_kg": 1.0,
        "spin_rate_rads": 4.0,
        "settle_s": 0.15,
        "dig_s": 0.35,
        "output_every_s": 0.0025,
        "render": False,
        "geometry": {
            "diameter_m": 0.08, "width_m": 0.04, "grouser_count": 10, "grouser_height_m": 0.005,
            "grouser_thickness_m": 0.003, "mesh_size_m": 0.006,
        },
    },
}


def _study(**wheel: Any) -> Any:
    d = copy.deepcopy(BASE)
    g = wheel.pop("gravity", None)
    if g is not None:
        d["gravity"] = g
    d["wheel"].update(wheel)
    return study_from_dict(d)


@pytest.fixture(scope="module")
def bed_dir(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheelbed")
    report = run_fill(_study(), out, engine)
    assert report["lost_grains"] == 0
    return out / "fill"


def _dig(study: Any, engine: Engine, bed_dir: Path, out: Path) -> tuple[dict, pd.DataFrame]:
    summary = wheel_step.run(study, out, engine, None, bed_dir)
    ts = pd.read_csv(out / "wheel" / "timeseries.csv")
    return summary, ts


@pytest.fixture(scope="module")
def earth_dig(engine: Engine, bed_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, pd.DataFrame, Path]:
    out = tmp_path_factory.mktemp("earth")
    s, ts = _dig(_study(), engine, bed_dir, out)
    return s, ts, out


def test_outputs_written(earth_dig: tuple[dict, pd.DataFrame, Path]) -> None:
    summary, ts, out = earth_dig
    for col in ["time_s", "wheel_angle_rad", "arm_angle_rad", "sinkage_m", "centre_x_m", "centre_z_m",
                "torque_Nm", "force_x_N", "force_z_N"]:
        assert col in ts.columns
    assert (out / "wheel" / "summary.json").is_file()
    assert (out / "wheel" / "torque_sinkage.png").stat().st_size > 10_000
    assert (out / "wheel" / "torque_sinkage_angle.png").stat().st_size > 10_000
    bins = pd.read_csv(out / "wheel" / "angle_bins.csv")  # per eighth of a revolution, the dig's samples in all
    assert int(bins["samples"].sum()) == int((ts["phase"] == "dig").sum())
    assert np.all(np.diff(bins["revolution_from"]) > 0) and bins["revolution_from"].iloc[0] == 0.0
    assert summary["lost_grains"] == 0
    # the steady torque's standard error by block averaging: positive, and below the spread of the samples
    assert 0.0 < summary["steady_torque_se_Nm"] < summary["steady_torque_std_Nm"]
    assert summary["inertial_number"] > 0
    assert np.isfinite(summary["sinkage_per_revolution_m"])
    # the wheel angle follows the set spin rate once spinning
    dig = ts[ts["phase"] == "dig"]
    rate = np.polyfit(dig["time_s"], dig["wheel_angle_rad"], 1)[0]
    assert rate == pytest.approx(4.0, rel=1e-3)


def test_centre_stays_on_arm_circle(earth_dig: tuple[dict, pd.DataFrame, Path]) -> None:
    summary, ts, out = earth_dig
    # the pivot height as the deck sets it (the first time-series row is already a little lower:
    # the wheel drops onto the soil during the settle)
    deck = (out / "wheel" / "wheel.in").read_text().splitlines()
    pz = float(next(ln for ln in deck if ln.startswith("variable pz ")).split()[-1])
    r = np.hypot(ts["centre_x_m"] - ts["pivot_x_m"], ts["centre_z_m"] - pz)
    assert np.max(np.abs(r / 0.947 - 1.0)) < 1e-6
    assert summary["arm_radius_max_rel_error"] < 1e-6
    assert ts["sinkage_m"].iloc[-1] > 0.002  # it did dig in


def test_torque_opposes_spin_and_is_zero_out_of_contact(earth_dig: tuple[dict, pd.DataFrame, Path]) -> None:
    summary, ts, _ = earth_dig
    free = ts[~ts["in_contact"]]
    assert len(free) > 0, "the wheel should start out of contact"
    assert (free["torque_Nm"] == 0).all() and (free["force_z_N"] == 0).all()
    assert summary["steady_torque_mean_Nm"] > 0
    # soil torque about +y is negative for a positive spin about +y
    dig = ts[ts["phase"] == "dig"]
    assert dig["soil_torque_y_Nm"].tail(len(dig) // 2).mean() < 0


def test_static_arm_carries_the_weight(engine: Engine, bed_dir: Path, tmp_path: Path) -> None:
    study = _study(spin_rate_rads=0.0, settle_s=0.35, dig_s=0.15, arm_damping_Nsm=15.0, steady_window_fraction=1.0)
    summary, ts = _dig(study, engine, bed_dir, tmp_path)
    mg = 1.0 * 9.81
    late = ts[ts["time_s"] > 0.3]
    assert late["force_z_N"].mean() == pytest.approx(mg, rel=0.05)


def test_lower_gravity_less_sinkage_and_torque(
    engine: Engine, bed_dir: Path, earth_dig: tuple[dict, pd.DataFrame, Path], tmp_path: Path
) -> None:
    earth, _, _ = earth_dig
    moon, _ = _dig(_study(gravity="moon"), engine, bed_dir, tmp_path)
    assert moon["final_sinkage_m"] < earth["final_sinkage_m"]
    assert moon["steady_torque_mean_Nm"] < earth["steady_torque_mean_Nm"]


def test_same_seed_same_result(
    engine: Engine, bed_dir: Path, earth_dig: tuple[dict, pd.DataFrame, Path], tmp_path: Path
) -> None:
    _, ts1, _ = earth_dig
    _, ts2 = _dig(_study(), engine, bed_dir, tmp_path)
    pd.testing.assert_frame_equal(ts1, ts2)


RANK_TOLERANCE = 0.25  # DEM is chaotic: 1- and 2-rank digs diverge grain by grain, not in the mean


def test_two_ranks_agree_within_tolerance(
    engine: Engine, bed_dir: Path, earth_dig: tuple[dict, pd.DataFrame, Path], tmp_path: Path, mpi_available: bool
) -> None:
    if not mpi_available:
        pytest.skip("mpirun not installed")
    one, _, _ = earth_dig
    two, _ = _dig(_study(), Engine(executable=engine.executable, ranks=2), bed_dir, tmp_path)
    assert "on 2 procs" in (tmp_path / "wheel" / "log.liggghts").read_text()
    assert two["final_sinkage_m"] == pytest.approx(one["final_sinkage_m"], rel=RANK_TOLERANCE)
    assert two["steady_torque_mean_Nm"] == pytest.approx(one["steady_torque_mean_Nm"], rel=RANK_TOLERANCE)


def test_bad_wheel_parameter_refused_before_running() -> None:
    d = copy.deepcopy(BASE)
    d["wheel"]["geometry"]["grouser_height_m"] = 0.05  # taller than the 0.04 m radius
    with pytest.raises(ConfigError, match="grouser_height_m"):
        study_from_dict(d)


def test_wheel_too_big_for_box_is_refused(bed_dir: Path) -> None:
    d = copy.deepcopy(BASE)
    d["wheel"]["geometry"].update({"diameter_m": 0.26, "width_m": 0.06, "mesh_size_m": 0.02})
    with pytest.raises(ConfigError, match="bed.box_height_m|bed.length_m"):
        wheel_step.render(study_from_dict(d), bed_dir.parent / "bigwheel", 1, bed_dir)


def test_time_scaling_compares_rates_through_the_same_angle(engine: Engine, bed_dir: Path, tmp_path: Path) -> None:
    from regomech.experiments import time_scaling as timescale

    d = copy.deepcopy(BASE)
    d["steps"] = ["fill", "time_scaling"]
    d["wheel"].update({"spin_rate_rads": 2.0, "dig_s": 0.4})
    d["time_scaling"] = {"factors": [1.0, 2.0]}
    study = study_from_dict(d)
    comp = timescale.run(study, tmp_path, engine, None, bed_dir)
    assert (tmp_path / "time_scaling" / "comparison.json").is_file()
    assert (tmp_path / "time_scaling" / "comparison.png").is_file()
    one, two = comp["runs"]
    assert one["factor"] == 1.0 and one["torque_change"] == 0.0
    assert two["spin_rate_rads"] == pytest.approx(4.0)
    assert two["inertial_number"] == pytest.approx(2 * one["inertial_number"], rel=0.5)
    revs = []
    for k in ("x1", "x2"):
        ts = pd.read_csv(tmp_path / "time_scaling" / k / "wheel" / "timeseries.csv")
        revs.append(ts["wheel_angle_rad"].iloc[-1])
    assert revs[0] == pytest.approx(revs[1], rel=0.02)
    # per wheel angle: both runs fill every bin, k = 1 against itself changes nothing, and the
    # chosen factor is the largest safe one (k = 2 here only if its changes are within tolerance)
    bins = pd.read_csv(tmp_path / "time_scaling" / "per_angle.csv")
    assert set(bins["factor"]) == {1.0, 2.0} and set(bins["run"]) == {"x1", "x2", "twin1"}
    assert (bins.groupby("run")["bin"].nunique() == study.time_scaling.angle_bins).all()
    assert (bins["samples"] > 0).all()
    assert one["torque_per_angle_change"] == 0.0 and one["sinkage_per_angle_change"] == 0.0
    assert two["torque_per_angle_change"] > 0.0
    # the twin (k = 1, spin rate x (1 + 1e-6)) parts from k = 1: the dig is chaotic, and that
    # rerun's change is the noise floor against which k = 2 is judged
    floor = comp["noise_floor"]
    assert floor is not None and floor["torque_per_angle_change"] > 0.0
    assert comp["twins"][0]["torque_per_angle_change"] == pytest.approx(floor["torque_per_angle_change"])
    tol = study.time_scaling
    assert comp["resolved"] is (floor["torque_per_angle_change"] <= tol.torque_tolerance
                                and floor["sinkage_per_angle_change"] <= tol.sinkage_tolerance)
    expect_two = (two["torque_per_angle_change"] <= tol.torque_tolerance
                  and two["sinkage_per_angle_change"] <= tol.sinkage_tolerance)
    assert two["safe"] is expect_two and comp["largest_safe_factor"] == (2.0 if expect_two else 1.0)
    assert comp["chosen_factor"] == (comp["largest_safe_factor"] if comp["resolved"] else 1.0)
    # a second call (a resumed step) reads the finished runs back instead of running them again
    stamp = (tmp_path / "time_scaling" / "x2" / "wheel" / "timeseries.csv").stat().st_mtime_ns
    again = timescale.run(study, tmp_path, engine, None, bed_dir)
    assert (tmp_path / "time_scaling" / "x2" / "wheel" / "timeseries.csv").stat().st_mtime_ns == stamp
    assert again["runs"] == comp["runs"] and again["noise_floor"] == comp["noise_floor"]
    assert (tmp_path / "time_scaling" / "per_angle.png").is_file()


def test_time_scaling_at_factor_one_is_the_plain_dig(bed_dir: Path, tmp_path: Path) -> None:
    """k = 1 renders the very deck of the plain dig: the reference of the comparison is the
    study's own run, not an approximation of it."""
    from regomech.experiments import time_scaling as timescale

    study = _study(spin_rate_rads=2.0, dig_s=0.4)
    plain = wheel_step.render(study, tmp_path / "plain", 1, bed_dir)
    scaled = wheel_step.render(timescale.scaled_study(study, 1.0), tmp_path / "x1", 1, bed_dir)
    deck = next(p for p in plain if p.suffix == ".in")
    deck1 = next(p for p in scaled if p.suffix == ".in")
    assert deck.read_text() == deck1.read_text()
    twice = wheel_step.render(timescale.scaled_study(study, 2.0), tmp_path / "x2", 1, bed_dir)
    assert next(p for p in twice if p.suffix == ".in").read_text() != deck.read_text()
    # a twin differs from the plain deck in the spin rate alone, by 1e-6 of it
    twin = wheel_step.render(timescale.twin_study(study, 1), tmp_path / "twin1", 1, bed_dir)
    diff = [(a, b) for a, b in zip(deck.read_text().splitlines(), next(p for p in twin if p.suffix == ".in").read_text().splitlines())
            if a != b and "twin1" not in b]
    assert len(diff) == 1 and "wspin" in diff[0][0]


def test_quasi_static_arm_carries_the_weight(engine: Engine, bed_dir: Path, tmp_path: Path) -> None:
    # gain x L^2 x soil stiffness x dt must stay well below 1, or the controller chatters
    study = _study(arm_model="quasi_static", spin_rate_rads=0.0, settle_s=0.5, dig_s=0.1,
                   quasi_static_gain_radsNm=1.5e-2, max_arm_rate_rads=0.1)
    _, ts = _dig(study, engine, bed_dir, tmp_path)
    late = ts[ts["time_s"] > 0.45]
    assert late["force_z_N"].mean() == pytest.approx(1.0 * 9.81, rel=0.05)


def test_carriage_moves_the_pivot_and_keeps_the_arm(engine: Engine, bed_dir: Path, tmp_path: Path) -> None:
    study = _study(carriage_speed_ms=0.02, dig_s=0.25)
    summary, ts = _dig(study, engine, bed_dir, tmp_path)
    # the pivot advances at the carriage speed; the centre stays on the (moving) arm circle
    slope = np.polyfit(ts["time_s"], ts["pivot_x_m"], 1)[0]
    assert slope == pytest.approx(0.02, rel=1e-6)
    assert summary["arm_radius_max_rel_error"] < 1e-6
    assert ts["centre_x_m"].iloc[-1] - ts["centre_x_m"].iloc[0] == pytest.approx(0.02 * ts["time_s"].iloc[-1], abs=0.005)


def test_movie_dump_is_binary_and_keeps_every_grain(engine: Engine, bed_dir: Path, tmp_path: Path) -> None:
    """output.dump_every_s writes a binary time series (the default format) read back frame by
    frame; every frame holds every grain."""
    d = copy.deepcopy(BASE)
    d["wheel"]["dig_s"] = 0.1
    d["output"] = {"dump_every_s": 0.05}
    study = study_from_dict(d)
    wheel_step.run(study, tmp_path, engine, None, bed_dir)
    run_dir = tmp_path / "wheel"
    movie = run_dir / wheel_step.MOVIE_DUMP["binary"]
    assert (run_dir / (wheel_step.MOVIE_DUMP["binary"] + ".columns")).read_text().split() == list(
        wheel_step.MOVIE_COLUMNS
    )
    frames = list(iter_dump_frames(movie))
    final = read_dump(run_dir / wheel_step.DUMP_NAME)
    steps = np.array([f.step for f in frames])
    assert len(frames) >= 4 and np.all(np.diff(steps) == steps[1] - steps[0])
    ids = np.sort(final["id"].to_numpy())
    for f in frames:  # no grain lost or duplicated at any time
        assert np.array_equal(np.sort(f.atoms["id"].to_numpy()), ids)
    every = steps[1] - steps[0]
    assert 0 <= final["step"].iloc[0] - steps[-1] < every  # frames run to the end of the dig
    # grains move between frames (the wheel digs), but not by more than the bed is deep
    first = frames[0].atoms.sort_values("id")
    last = frames[-1].atoms.sort_values("id")
    moved = np.hypot(last["x_m"].to_numpy() - first["x_m"].to_numpy(), last["z_m"].to_numpy() - first["z_m"].to_numpy())
    assert 0.0 < moved.max() < study.bed.fill_height_m


def test_movie_dump_text_format_on_request(bed_dir: Path, tmp_path: Path) -> None:
    d = copy.deepcopy(BASE)
    d["output"] = {"dump_every_s": 0.05, "dump_format": "text"}
    deck = wheel_step.render(study_from_dict(d), tmp_path, 1, bed_dir)[0].read_text()
    assert f"{wheel_step.MOVIE_DUMP['text']} id type x y z" in deck and ".bin" not in deck


def test_block_standard_error_of_a_correlated_series() -> None:
    """Block averaging sees what a sample standard error misses: for white noise both agree; for
    a slow random walk of the same spread the block estimate is several times larger."""
    from regomech.analysis.steady_state import block_se

    rng = np.random.default_rng(7)
    white = rng.normal(0.0, 1.0, 8000)
    naive = white.std(ddof=1) / np.sqrt(len(white))
    assert block_se(white, wheel_step.SE_BLOCKS) == pytest.approx(naive, rel=0.6)
    walk = np.cumsum(rng.normal(0.0, 1.0, 8000))
    walk = (walk - walk.mean()) / walk.std()
    assert block_se(walk, wheel_step.SE_BLOCKS) > 5 * walk.std(ddof=1) / np.sqrt(len(walk))
    assert np.isnan(block_se(np.ones(10), wheel_step.SE_BLOCKS))


def test_angle_bins_average_the_dig_per_part_of_a_revolution() -> None:
    """1.5 revolutions at a constant rate, torque rising with the angle: per-quarter means are the
    mean angle's torque; the settle phase is left out; the last bin ends at the last angle."""
    n = 600
    angle = np.linspace(0.0, 3 * np.pi, n, endpoint=False)
    ts = pd.DataFrame({"phase": ["dig"] * n, "wheel_angle_rad": 1.0 + angle, "torque_Nm": 2.0 + angle,
                       "sinkage_m": 0.01 * angle})
    ts = pd.concat([pd.DataFrame({"phase": ["settle"] * 5, "wheel_angle_rad": 0.0, "torque_Nm": 99.0,
                                  "sinkage_m": 0.0}), ts], ignore_index=True)
    bins = wheel_step.angle_bins(ts, 4)
    assert bins["revolution_from"].tolist() == [0.0, 0.25, 0.5, 0.75, 1.0, 1.25]
    assert int(bins["samples"].sum()) == n
    centre = 2 * np.pi * (bins["revolution_from"] + 0.125)
    np.testing.assert_allclose(bins["torque_mean_Nm"], 2.0 + centre, atol=0.01)
    assert bins["revolution_to"].iloc[-1] == pytest.approx(angle[-1] / (2 * np.pi))
    with pytest.raises(ValueError, match="bins_per_revolution"):
        wheel_step.angle_bins(ts, 0)
