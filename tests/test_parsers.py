"""Parsers against outputs of a real LIGGGHTS 3.8.0 run (tests/fixtures/parsers/make_fixtures.sh).

The fixture deck inserts 100 spheres, then an over-full second batch (83 more, with a WARNING
printed between thermo rows), in three thermo styles over four runs; dt = 5e-5 s.
"""
from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from regomech.errors import ParseError
from regomech.io import (
    DumpFrame,
    TruncatedOutputWarning,
    iter_dump_frames,
    read_ave_time,
    read_dump,
    read_fix_print,
    read_log,
)

FIX = Path(__file__).parent / "fixtures" / "parsers"
LOG = FIX / "fixture.log"
ERROR_LOG = FIX / "error.log"
AVETIME = FIX / "avetime.txt"
PRINT = FIX / "print.txt"
BED = FIX / "bed.dump"  # all atoms, id type x y z, every 500 steps
PROBE = FIX / "probe.dump"  # 12 atoms, every per-atom column, every 200 steps
PROBE_BIN = FIX / "probe.bin"  # the same frames in LIGGGHTS' binary format, unsorted
DT = 5e-5


def _lines(path: Path) -> list[str]:
    return path.read_text().split("\n")


# ----------------------------------------------------------------------------------- log


def test_log_has_one_table_per_run_with_loop_statistics() -> None:
    log = read_log(LOG)
    assert log.version == "LIGGGHTS-PUBLIC 3.8.0"
    assert len(log.runs) == 4
    assert log.n_steps == [1, 999, 1000, 1000]
    assert log.n_procs == [2, 2, 2, 2]
    assert log.n_atoms == [100, 100, 183, 183]
    assert all(isinstance(t, float) and 0 < t < 60 for t in log.loop_time_s)
    # independent reading of the same lines: builds are the engine's counts, in run order
    text = LOG.read_text()
    assert log.neighbor_builds == [int(n) for n in re.findall(r"Neighbor list builds = (\d+)", text)]
    assert log.dangerous_builds == [0, 0, 0, 0]
    assert log.errors == []


def test_log_columns_follow_each_thermo_style() -> None:
    runs = read_log(LOG).runs
    assert list(runs[0].columns) == ["step", "atoms", "ke_J", "rke", "zmax", "cpu_s"]
    assert list(runs[1].columns) == list(runs[0].columns)
    # f_avg[3] is printed as avg[3], v_zmax as zmax
    assert list(runs[2].columns) == ["step", "time_s", "atoms", "ke_J", "volume_m3", "avg[3]", "zmax"]
    assert list(runs[3].columns) == ["step", "atoms", "ke_J", "cpu_s"]  # thermo_style one
    assert runs[1]["step"].tolist() == [1, 200, 400, 600, 800, 1000]
    assert runs[1]["step"].dtype == np.int64 and runs[1]["atoms"].dtype == np.int64
    # physics of the columns: time = step * dt, box volume 0.1 x 0.1 x 0.2 m
    np.testing.assert_allclose(runs[2]["time_s"], runs[2]["step"] * DT)
    np.testing.assert_allclose(runs[2]["volume_m3"], 0.002)
    # each run starts with its setup step, which is the previous run's last step
    for prev, nxt in zip(runs, runs[1:]):
        assert nxt["step"].iloc[0] == prev["step"].iloc[-1]


def test_log_skips_info_and_warning_lines_inside_a_thermo_block() -> None:
    log = read_log(LOG)
    block_text = LOG.read_text().split("Step           Time")[1].split("Loop time")[0]
    assert "WARNING: Particle insertion: Less insertions than requested" in block_text
    assert "INFO: Particle insertion ins2" in block_text
    run = log.runs[2]
    assert run["step"].tolist() == [1000, 1250, 1500, 1750, 2000]
    assert run["atoms"].tolist() == [100, 183, 183, 183, 183]
    assert any("Less insertions than requested" in w for w in log.warnings)
    assert any("New thermo_style command" in w for w in log.warnings)


def test_log_thermo_concatenates_runs() -> None:
    log = read_log(LOG)
    all_rows = log.thermo()
    assert len(all_rows) == sum(len(r) for r in log.runs)
    assert all_rows.columns[0] == "run_index"
    assert all_rows["run_index"].tolist() == [i for i, r in enumerate(log.runs) for _ in range(len(r))]
    assert all_rows.loc[all_rows["run_index"] == 3, "time_s"].isna().all()  # not in that style
    deduped = log.thermo(drop_setup_rows=True)
    assert len(deduped) == len(all_rows) - len(log.runs)
    assert deduped["step"].is_monotonic_increasing and deduped["step"].is_unique


def test_log_of_a_failed_run_reports_the_engine_error() -> None:
    log = read_log(ERROR_LOG)  # ends with a line of non-UTF-8 garbage written by the engine
    assert log.errors == ["ERROR: Could not find thermo custom compute ID (./src/thermo.cpp:756)"]
    assert len(log.runs) == 2 and log.n_steps == [1, 999]
    assert log.runs[1]["step"].iloc[-1] == 1000


def test_truncated_log_keeps_partial_run_without_loop_line(tmp_path: Path) -> None:
    text = LOG.read_text()
    cut = text.index("    1750 ") + 20  # in the middle of a thermo row of the third run
    path = tmp_path / "cut.log"
    path.write_text(text[:cut])
    with pytest.warns(TruncatedOutputWarning, match=r"cut\.log:\d+"):
        log = read_log(path)
    assert len(log.runs) == 3
    assert log.runs[2]["step"].tolist() == [1000, 1250, 1500]  # the cut row is not used
    assert log.loop_time_s[2] is None and log.n_steps[2] is None and log.neighbor_builds[2] is None
    assert log.n_steps[:2] == [1, 999]


# ------------------------------------------------------------------------ ave/time, print


def test_ave_time_columns_and_values() -> None:
    df = read_ave_time(AVETIME)
    assert list(df.columns) == ["step", "zmax", "kea", "c_com_3", "f_avg_3"]
    assert df["step"].dtype == np.int64
    assert df["step"].tolist() == list(range(100, 3001, 100))
    # f_avg[3] is the centre of mass z sampled at the same steps: the two averages agree
    np.testing.assert_allclose(df["f_avg_3"], df["c_com_3"], rtol=1e-5)
    # The top sphere is above the centre of mass, except during the run in which the second
    # batch is inserted (steps 1001-2000): compute com keeps the group mass from the start of
    # the run, so it over-states z_com until the next run (an engine quirk, seen here).
    settled = (df["step"] <= 1000) | (df["step"] > 2000)
    assert (df.loc[settled, "zmax"] > df.loc[settled, "c_com_3"]).all()
    assert (df.loc[~settled, "c_com_3"] > df.loc[~settled, "zmax"]).all()
    first = _lines(AVETIME)[2].split()
    assert df.iloc[0].tolist() == pytest.approx([float(v) for v in first])


def test_ave_time_rename_by_engine_or_column_name() -> None:
    df = read_ave_time(AVETIME, rename={"v_zmax": "zmax_m", "kea": "ke_J"})
    assert list(df.columns) == ["step", "zmax_m", "ke_J", "c_com_3", "f_avg_3"]


def test_ave_time_truncated_and_corrupt(tmp_path: Path) -> None:
    text = AVETIME.read_text()
    cut = tmp_path / "cut.txt"
    cut.write_text(text[:-10])
    with pytest.warns(TruncatedOutputWarning):
        df = read_ave_time(cut)
    assert len(df) == 29 and df["step"].iloc[-1] == 2900
    lines = text.split("\n")
    lines[6] = lines[6].replace(" ", " oops ", 1)
    bad = tmp_path / "bad.txt"
    bad.write_text("\n".join(lines))
    with pytest.raises(ParseError, match=r"bad\.txt:7:"):
        read_ave_time(bad)
    vec = tmp_path / "vector.txt"
    vec.write_text(
        "# Time-averaged data for fix v\n# TimeStep Number-of-rows\n# Row c_x\n100 2\n1 0.5\n2 0.7\n"
    )
    with pytest.raises(ParseError, match="mode vector"):
        read_ave_time(vec)


def test_fix_print_uses_the_title_as_column_names() -> None:
    df = read_fix_print(PRINT)
    assert list(df.columns) == ["step", "zmax", "ke"]
    assert df["step"].dtype == np.int64
    assert df["step"].tolist() == list(range(100, 3001, 100))
    explicit = read_fix_print(PRINT, columns=["step", "top_m", "ke_J"])
    np.testing.assert_array_equal(explicit.to_numpy(), df.to_numpy())


def test_fix_print_full_precision_matches_the_log() -> None:
    printed = read_fix_print(PRINT).set_index("step")
    thermo = read_log(LOG).thermo(drop_setup_rows=True).set_index("step")
    common = printed.index.intersection(thermo.index)
    with_zmax = printed.index.intersection(thermo["zmax"].dropna().index)  # not in style one
    assert len(common) == 9 and len(with_zmax) == 7
    # the log prints 8 significant digits, fix print's $(...) about 20
    np.testing.assert_allclose(printed.loc[with_zmax, "zmax"], thermo.loc[with_zmax, "zmax"], rtol=1e-7)
    np.testing.assert_allclose(printed.loc[common, "ke"], thermo.loc[common, "ke_J"], rtol=1e-7)
    assert len(_lines(PRINT)[1].split()[1]) > 17  # more digits than a float64 repr needs


def test_fix_print_default_title_needs_columns(tmp_path: Path) -> None:
    path = tmp_path / "p.txt"
    path.write_text("# Fix print output for fix pr\n100 0.5 1.5\n200 0.25 1.25\n")
    with pytest.raises(ParseError, match="pass columns"):
        read_fix_print(path)
    df = read_fix_print(path, columns=["step", "a", "b"])
    assert df["b"].tolist() == [1.5, 1.25]
    with pytest.raises(ParseError, match=r"p\.txt:2: 3 values per row but 2 column names"):
        read_fix_print(path, columns=["step", "a"])


# ----------------------------------------------------------------------------------- dump


def test_dump_frames_with_different_atom_counts() -> None:
    frames = list(iter_dump_frames(BED))
    assert [f.step for f in frames] == [0, 500, 1000, 1500, 2000, 2500, 3000]
    # the dump is written at setup, before the first insertion: a frame with no atoms
    assert [f.n_atoms for f in frames] == [0, 100, 100, 183, 183, 183, 183]
    assert all(len(f.atoms) == f.n_atoms for f in frames)
    assert list(frames[0].atoms.columns) == ["id", "type", "x_m", "y_m", "z_m"]
    np.testing.assert_array_equal(frames[3].box, [[-0.05, 0.05], [-0.05, 0.05], [0.0, 0.2]])
    assert frames[3].boundary == "ff ff ff" and frames[3].tilt is None
    for f in frames[1:]:  # dump_modify sort id: ids 1..n in order, inside the box
        assert f.atoms["id"].tolist() == list(range(1, f.n_atoms + 1))
        assert f.atoms["z_m"].between(0.0, 0.2).all()
    assert frames[-1].n_atoms == read_log(LOG).n_atoms[-1]


def test_read_dump_long_form() -> None:
    df = read_dump(BED)
    assert list(df.columns) == ["step", "id", "type", "x_m", "y_m", "z_m"]
    assert len(df) == 100 + 100 + 4 * 183
    sizes = df.groupby("step").size().to_dict()
    assert sizes == {500: 100, 1000: 100, 1500: 183, 2000: 183, 2500: 183, 3000: 183}
    assert {c: str(t) for c, t in df.dtypes.items()} == {
        "step": "int64", "id": "int64", "type": "int64", "x_m": "float64", "y_m": "float64", "z_m": "float64",
    }
    # the first data row as written in the file
    row = next(line for line in _lines(BED) if line.startswith("1 1 "))
    assert df.iloc[0, 1:].tolist() == pytest.approx([float(v) for v in row.split()])
    # the bed settles: the mean height at the end is below that after the second insertion
    zmean = df.groupby("step")["z_m"].mean()
    assert zmean[3000] < zmean[1500]


def test_dump_with_many_frames_and_every_column() -> None:
    df = read_dump(PROBE)
    assert df["step"].unique().tolist() == list(range(200, 3001, 200))
    assert df.groupby("step").size().eq(12).all()
    assert list(df.columns) == [
        "step", "id", "type", "x_m", "y_m", "z_m", "vx_ms", "vy_ms", "vz_ms", "fx_N", "fy_N", "fz_N",
        "omegax_rads", "omegay_rads", "omegaz_rads", "radius_m", "mass_kg", "density_kgm3",
    ]
    # the unit-suffixed columns are consistent with each other: m = rho * 4/3 pi r^3
    volume = 4 / 3 * math.pi * df["radius_m"] ** 3
    np.testing.assert_allclose(df["mass_kg"], df["density_kgm3"] * volume, rtol=1e-4)
    assert set(df["radius_m"]) <= {0.004, 0.005}
    # falling freely at the first frame (no contact yet for most): gravity is the only force
    first = df[df["step"] == 200]
    np.testing.assert_allclose(first["fz_N"].median(), -9.81 * first["mass_kg"].median(), rtol=1e-3)


def test_columns_rename() -> None:
    df = read_dump(PROBE, columns_rename={"radius": "r", "z_m": "height"})
    assert "r" in df.columns and "height" in df.columns and "radius_m" not in df.columns


def test_iter_dump_frames_matches_read_dump_across_chunks() -> None:
    whole = read_dump(PROBE)
    # tiny chunks force many separate parses: results must not depend on chunking
    frames = list(iter_dump_frames(PROBE, chunk_bytes=3000))
    assert all(isinstance(f, DumpFrame) for f in frames)
    rebuilt = pd.concat([f.atoms.assign(step=f.step) for f in frames], ignore_index=True)[whole.columns]
    pd.testing.assert_frame_equal(rebuilt, whole)


def test_frames_with_a_removed_row(tmp_path: Path) -> None:
    """Real frames re-assembled: the middle frame loses atom 5 and its count says 11."""
    lines = _lines(PROBE)
    starts = [i for i, line in enumerate(lines) if line == "ITEM: TIMESTEP"]
    frame = lines[starts[7] : starts[8]]
    assert frame[3] == "12"
    frame[3] = "11"
    del frame[9 + 4]  # rows start after the 9 header lines; the 5th row is atom 5
    edited = lines[: starts[7]] + frame + lines[starts[8] :]
    path = tmp_path / "edited.dump"
    path.write_text("\n".join(edited))
    df = read_dump(path)
    sizes = df.groupby("step").size()
    assert sizes[1600] == 11 and (sizes.drop(1600) == 12).all()
    assert 5 not in df.loc[df["step"] == 1600, "id"].tolist()
    original = read_dump(PROBE)
    keep = ~((original["step"] == 1600) & (original["id"] == 5))
    pd.testing.assert_frame_equal(df, original[keep].reset_index(drop=True))


def test_padded_columns_parse_the_same(tmp_path: Path) -> None:
    """Columns aligned with several spaces (a dump_modify format) take the whitespace path."""
    out = []
    for line in _lines(BED):
        fields = line.split()
        numeric = len(fields) == 5 and not line.startswith("ITEM")
        out.append("".join(f"{v:>14s}" for v in fields) if numeric else line)
    path = tmp_path / "padded.dump"
    path.write_text("\n".join(out))
    pd.testing.assert_frame_equal(read_dump(path), read_dump(BED))


@pytest.mark.parametrize("where", ["mid_row", "after_row", "in_header"])
def test_truncated_dump_drops_the_last_frame(tmp_path: Path, where: str) -> None:
    text = BED.read_text()
    last = text.rindex("ITEM: TIMESTEP")
    cut = {"mid_row": len(text) - 500, "after_row": text.rindex("\n", 0, len(text) - 500) + 1,
           "in_header": last + 30}[where]
    path = tmp_path / "cut.dump"
    path.write_text(text[:cut])
    with pytest.warns(TruncatedOutputWarning, match=r"cut\.dump:\d+: .*dropped"):
        df = read_dump(path)
    full = read_dump(BED)
    assert df["step"].max() == 2500
    pd.testing.assert_frame_equal(df, full[full["step"] < 3000].reset_index(drop=True))
    with pytest.warns(TruncatedOutputWarning):
        assert [f.step for f in iter_dump_frames(path)][-1] == 2500


def test_dump_cut_inside_the_next_header_keeps_the_complete_frame(tmp_path: Path) -> None:
    text = BED.read_text()
    path = tmp_path / "cut.dump"
    path.write_text(text[: text.rindex("ITEM: TIMESTEP") + 4])  # "ITEM" of the last frame
    with pytest.warns(TruncatedOutputWarning):
        df = read_dump(path)
    assert df["step"].max() == 2500 and (df["step"] == 2500).sum() == 183


def test_corrupt_dump_names_file_and_line(tmp_path: Path) -> None:
    lines = _lines(BED)
    target = next(i for i, line in enumerate(lines) if line.startswith("42 1 "))
    lines[target] = lines[target].replace(" ", " x7 ", 2)
    path = tmp_path / "corrupt.dump"
    path.write_text("\n".join(lines))
    with pytest.raises(ParseError, match=rf"corrupt\.dump:{target + 1}: .*42 x7"):
        read_dump(path)
    # streaming hands out the good frames before the corrupt one, then raises
    got = []
    with pytest.raises(ParseError, match=rf"corrupt\.dump:{target + 1}:"):
        for frame in iter_dump_frames(path, chunk_bytes=1):
            got.append(frame.step)
    assert got == [0]


def test_dump_missing_item_line_mid_file(tmp_path: Path) -> None:
    lines = _lines(BED)
    natoms = [i for i, line in enumerate(lines) if line == "ITEM: NUMBER OF ATOMS"][4]
    del lines[natoms]
    path = tmp_path / "missing.dump"
    path.write_text("\n".join(lines))
    with pytest.raises(ParseError, match=rf"missing\.dump:{natoms + 1}: expected 'ITEM: NUMBER OF ATOMS'"):
        read_dump(path)
    lines = _lines(BED)
    timestep = [i for i, line in enumerate(lines) if line == "ITEM: TIMESTEP"][2]
    del lines[timestep]
    path.write_text("\n".join(lines))
    with pytest.raises(ParseError, match=rf"missing\.dump:{timestep + 1}: expected 'ITEM: TIMESTEP'"):
        read_dump(path)


def test_dump_row_count_mismatch_mid_file(tmp_path: Path) -> None:
    lines = _lines(BED)
    row = next(i for i, line in enumerate(lines) if line.startswith("7 1 "))
    del lines[row]
    path = tmp_path / "short.dump"
    path.write_text("\n".join(lines))
    expected = r"short\.dump:\d+: frame of step 500 .* 100 atoms but has only 99 rows"
    with pytest.raises(ParseError, match=expected):
        read_dump(path)


def test_empty_dump_gives_empty_frame_with_a_warning(tmp_path: Path) -> None:
    from regomech.io import EmptyOutputWarning

    path = tmp_path / "empty.dump"
    path.write_text("")
    with pytest.warns(EmptyOutputWarning, match="empty.dump: file is empty"):
        assert read_dump(path).empty
    with pytest.warns(EmptyOutputWarning):
        assert list(iter_dump_frames(path)) == []


def test_large_dump_chunked_parse(tmp_path: Path) -> None:
    """A dump of a few MB (real rows repeated) parses in several chunks without loss."""
    text = PROBE.read_text()
    path = tmp_path / "big.dump"
    path.write_text(text * 120)  # 1800 frames, about 3 MB
    df = read_dump(path)
    assert len(df) == 120 * 15 * 12
    frames = iter_dump_frames(path, chunk_bytes=64 << 10)
    assert sum(f.n_atoms for f in frames) == len(df)
    np.testing.assert_array_equal(df["id"].to_numpy().reshape(-1, 12)[-1], np.arange(1, 13))


# --------------------------------------------------------------------------------- engine


# ------------------------------------------------------------------------- binary dumps


def _sorted_frames(df: pd.DataFrame) -> pd.DataFrame:
    return df.sort_values(["step", "id"], kind="stable").reset_index(drop=True)


def test_binary_dump_holds_the_text_dumps_frames() -> None:
    """The same run's .bin and text dumps agree to the text's 6 significant digits."""
    text, binary = read_dump(PROBE), read_dump(PROBE_BIN)
    assert list(binary.columns) == list(text.columns)
    assert (binary.dtypes == text.dtypes).all()
    b = _sorted_frames(binary)  # the .bin is unsorted (one chunk per rank)
    assert b["step"].tolist() == text["step"].tolist() and b["id"].tolist() == text["id"].tolist()
    np.testing.assert_allclose(b.to_numpy(float), text.to_numpy(float), rtol=1e-5, atol=1e-12)
    frames = list(iter_dump_frames(PROBE_BIN))
    assert [f.step for f in frames] == list(range(200, 3001, 200))
    assert all(f.n_atoms == 12 and len(f.atoms) == 12 for f in frames)
    first_text = next(iter_dump_frames(PROBE))
    np.testing.assert_allclose(frames[0].box, first_text.box, rtol=1e-6)
    assert frames[0].boundary == first_text.boundary and frames[0].tilt is None


def test_binary_dump_columns_given_or_refused(tmp_path: Path) -> None:
    alone = tmp_path / "probe.bin"
    shutil.copyfile(PROBE_BIN, alone)  # without its .columns file
    with pytest.raises(ParseError, match=r"probe\.bin: a binary dump has no column names.*columns="):
        read_dump(alone)
    names = (FIX / "probe.bin.columns").read_text().split()
    given = read_dump(alone, columns=names, columns_rename={"radius": "r"})
    assert "r" in given.columns and len(given) == 15 * 12
    with pytest.raises(ParseError, match="has 17 columns, but 3 column names"):
        read_dump(alone, columns=["id", "x", "y"])
    with pytest.raises(ValueError, match="columns is for binary"):
        read_dump(PROBE, columns=names)


@pytest.mark.parametrize("cut", [5, 100, -8])
def test_truncated_binary_dump_drops_the_cut_frame(tmp_path: Path, cut: int) -> None:
    data = PROBE_BIN.read_bytes()
    frame_bytes = len(data) // 15  # every frame has 12 atoms and one header: equal sizes
    keep = 14 * frame_bytes + (cut if cut > 0 else frame_bytes + cut)
    path = tmp_path / "cut.bin"
    path.write_bytes(data[:keep])
    (tmp_path / "cut.bin.columns").write_text((FIX / "probe.bin.columns").read_text())
    with pytest.warns(TruncatedOutputWarning, match=r"cut\.bin: byte \d+: frame 14 cut"):
        df = read_dump(path)
    assert df["step"].max() == 2800 and len(df) == 14 * 12
    with pytest.warns(TruncatedOutputWarning):
        assert len(list(iter_dump_frames(path))) == 14


def test_text_file_named_bin_is_refused_clearly(tmp_path: Path) -> None:
    path = tmp_path / "text.bin"
    shutil.copyfile(PROBE, path)
    with pytest.raises(ParseError, match=r"text\.bin: byte 0 .*not a binary dump frame header"):
        read_dump(path, columns=["id"])


@pytest.mark.engine
def test_make_fixtures_script_reproduces_the_fixtures(tmp_path: Path) -> None:
    if shutil.which("liggghts") is None or shutil.which("mpirun") is None:
        pytest.skip("LIGGGHTS or mpirun not installed")
    script = FIX / "make_fixtures.sh"
    subprocess.run([str(script), str(tmp_path)], check=True, capture_output=True, timeout=120)
    new, old = read_log(tmp_path / "fixture.log"), read_log(LOG)
    assert [list(r.columns) for r in new.runs] == [list(r.columns) for r in old.runs]
    assert new.n_atoms == old.n_atoms
    for name in ("bed.dump", "probe.dump", "probe.bin"):
        a, b = read_dump(tmp_path / name), read_dump(FIX / name)
        assert list(a.columns) == list(b.columns)
        assert a.groupby("step").size().to_dict() == b.groupby("step").size().to_dict()
    assert read_log(tmp_path / "error.log").errors


# ------------------------------------------------------------------ large numeric blocks


def _rows_like_the_engine(n: int, trailing: bool) -> bytes:
    rng = np.random.default_rng(7)
    values = rng.normal(size=(n, 5)) * 10.0 ** rng.integers(-20, 3, size=(n, 5))
    end = " \n" if trailing else "\n"
    return "".join(f"{i + 1} " + " ".join(f"{v:g}" for v in row) + end for i, row in enumerate(values)).encode()


@pytest.mark.parametrize("trailing", [True, False], ids=["dump_rows", "column_file_rows"])
def test_big_blocks_parse_the_same_by_either_c_reader(monkeypatch: pytest.MonkeyPatch, trailing: bool) -> None:
    """Blocks big enough for the pyarrow reader give exactly what pandas' reader gives."""
    from regomech.io import _common

    buf = _rows_like_the_engine(5000, trailing)
    fast = _common.parse_numeric_block(buf, 6, 5000, "big.txt", 1)
    monkeypatch.setattr(_common, "_ARROW_MIN_ROWS", 10**9)
    slow = _common.parse_numeric_block(buf, 6, 5000, "big.txt", 1)
    np.testing.assert_array_equal(fast, slow)
    assert fast[-1, 0] == 5000
    # padded fields and a corrupt row still take the careful paths
    padded = buf.replace(b"\n1234 ", b"\n   1234  ", 1)
    np.testing.assert_array_equal(_common.parse_numeric_block(padded, 6, 5000, "big.txt", 1), slow)
    lines = buf.split(b"\n")
    lines[2499] = lines[2499].replace(b" ", b" x ", 1)
    with pytest.raises(ParseError, match=r"big\.txt:2500: "):
        _common.parse_numeric_block(b"\n".join(lines), 6, 5000, "big.txt", 1)


# ---------------------------------------------------------------- refusing what cannot be read
def test_nan_row_in_a_dump_is_refused_with_its_line(tmp_path: Path) -> None:
    lines = PROBE.read_text().splitlines(keepends=True)
    i = next(k for k, ln in enumerate(lines) if ln.startswith("ITEM: ATOMS")) + 3  # third atom row
    ncols = len(lines[i].split())
    lines[i] = " ".join(["nan"] * ncols) + " \n"
    path = tmp_path / "nan.dump"
    path.write_text("".join(lines))
    with pytest.raises(ParseError, match=rf"nan.dump:{i + 1}: non-finite value nan in column"):
        read_dump(path)
    with pytest.raises(ParseError, match=rf"nan.dump:{i + 1}:"):
        list(iter_dump_frames(path))


def test_inf_in_a_dump_is_refused(tmp_path: Path) -> None:
    lines = PROBE.read_text().splitlines(keepends=True)
    i = next(k for k, ln in enumerate(lines) if ln.startswith("ITEM: ATOMS")) + 1
    tokens = lines[i].split()
    tokens[-1] = "inf"
    lines[i] = " ".join(tokens) + " \n"
    path = tmp_path / "inf.dump"
    path.write_text("".join(lines))
    with pytest.raises(ParseError, match=rf"inf.dump:{i + 1}: non-finite value inf"):
        read_dump(path)


def test_random_bytes_are_not_a_log(tmp_path: Path) -> None:
    import random

    path = tmp_path / "log.liggghts"
    rng = random.Random(1)
    path.write_bytes(bytes(rng.randrange(256) for _ in range(6000)))
    with pytest.raises(ParseError, match=r"log.liggghts:\d+: not a LIGGGHTS log"):
        read_log(path)


def test_corrupt_thermo_number_is_refused_with_its_line(tmp_path: Path) -> None:
    lines = LOG.read_text().splitlines(keepends=True)
    rows = [k for k, ln in enumerate(lines) if re.match(r"^\s*\d+\s+\d+\s+[-+0-9.eE]+", ln)]
    i = rows[len(rows) // 2]
    tokens = lines[i].split()
    tokens[2] = "1.2.3"
    lines[i] = "   " + " ".join(tokens) + "\n"
    path = tmp_path / "bad.log"
    path.write_text("".join(lines))
    with pytest.raises(ParseError, match=rf"bad.log:{i + 1}: corrupt thermo row"):
        read_log(path)


def test_short_thermo_row_is_refused(tmp_path: Path) -> None:
    lines = LOG.read_text().splitlines(keepends=True)
    rows = [k for k, ln in enumerate(lines) if re.match(r"^\s*\d+\s+\d+\s+[-+0-9.eE]+", ln)]
    i = rows[1]
    lines[i] = " ".join(lines[i].split()[:-1]) + "\n"
    path = tmp_path / "short.log"
    path.write_text("".join(lines))
    with pytest.raises(ParseError, match=rf"short.log:{i + 1}:"):
        read_log(path)


def test_empty_log_and_binary_dump_warn(tmp_path: Path) -> None:
    from regomech.io import EmptyOutputWarning

    log = tmp_path / "log.liggghts"
    log.write_bytes(b"")
    with pytest.warns(EmptyOutputWarning, match="log.liggghts: file is empty"):
        assert read_log(log).runs == []
    binary = tmp_path / "x.bin"
    binary.write_bytes(b"")
    with pytest.warns(EmptyOutputWarning, match="x.bin: file is empty"):
        assert read_dump(binary, columns=["id", "type", "x"]).empty


def test_stray_bytes_in_an_error_line_are_still_a_log(tmp_path: Path) -> None:
    """LIGGGHTS sometimes echoes a few bytes of garbage in an ERROR line: that log must still parse."""
    raw = ERROR_LOG.read_bytes().rstrip(b"\n") + b"\n \xec\xbd\xe6U\x05 (./src/thermo.cpp:756)\n"
    path = tmp_path / "error.log"
    path.write_bytes(raw)
    log = read_log(path)
    assert log.errors
