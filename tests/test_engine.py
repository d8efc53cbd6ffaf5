"""The engine runner against the real LIGGGHTS: version, provenance, failures with log excerpts."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from regomech.study.models import EngineConfig
from regomech.engine.liggghts import Engine
from regomech.errors import EngineError

TINY_DECK = """\
atom_style granular
atom_modify map array
boundary f f f
newton off
communicate single vel yes
units si
region domain block 0 0.1 0 0.1 0 0.1 units box
create_box 1 domain
neighbor 0.001 bin
fix m1 all property/global youngsModulus peratomtype 5e6
fix m2 all property/global poissonsRatio peratomtype 0.3
fix m3 all property/global coefficientRestitution peratomtypepair 1 0.3
fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
pair_style gran model hertz tangential history
pair_coeff * *
timestep 1e-5
create_atoms 1 single 0.05 0.05 0.05 units box
set atom 1 diameter 0.01 density 2600
fix integr all nve/sphere
fix gravi all gravity 9.81 vector 0 0 -1
thermo 100
run {steps}
"""


def _write(tmp_path: Path, text: str) -> Path:
    d = tmp_path / "run"
    d.mkdir()
    p = d / "deck.in"
    p.write_text(text)
    return p


def test_version_and_provenance(engine: Engine, tmp_path: Path) -> None:
    assert "3.8" in engine.version()
    deck = _write(tmp_path, TINY_DECK.format(steps=500))
    seen: list[tuple[int, int]] = []
    res = engine.run(deck, total_steps=500, progress=lambda d, t: seen.append((d, t)), inputs={"purpose": "test"})
    assert res.returncode == 0
    prov = json.loads((deck.parent / "provenance.json").read_text())
    assert prov["liggghts_version"] == engine.version()
    assert prov["deck_sha256"] == res.deck_sha256 and len(res.deck_sha256) == 64
    assert prov["inputs"] == {"purpose": "test"}
    assert (deck.parent / "log.liggghts").stat().st_size > 0
    assert seen and seen[-1][0] == 500


def test_broken_deck_surfaces_liggghts_error(engine: Engine, tmp_path: Path) -> None:
    deck = _write(tmp_path, TINY_DECK.format(steps=10).replace("pair_coeff * *", "pair_coeff * *\nfix bogus all no_such_style 1"))
    with pytest.raises(EngineError) as info:
        engine.run(deck)
    msg = str(info.value)
    assert "ERROR" in msg and "no_such_style" in msg or "Invalid fix style" in msg
    assert info.value.excerpt


def test_lost_atoms_are_a_failure(engine: Engine, tmp_path: Path) -> None:
    # an atom shot out of a fixed box is lost; LIGGGHTS stops with 'Lost atoms'
    text = TINY_DECK.format(steps=2000).replace("fix integr", "velocity all set 0 0 50 units box\nfix integr")
    text = text.replace("thermo 100", "thermo_style custom step atoms ke\nthermo_modify lost error\nthermo 100")
    deck = _write(tmp_path, text)
    with pytest.raises(EngineError, match="(?i)lost atoms"):
        engine.run(deck)


def test_walltime_limit_stops_the_run(engine: Engine, tmp_path: Path) -> None:
    deck = _write(tmp_path, TINY_DECK.format(steps=50_000_000))
    with pytest.raises(EngineError, match="wall-time limit"):
        engine.run(deck, walltime_s=2.0)


def test_missing_executable_is_explicit(tmp_path: Path) -> None:
    eng = Engine.from_config(EngineConfig(), environ={"REGOMECH_LIGGGHTS": "/nonexistent/liggghts"})
    with pytest.raises(EngineError, match="does not exist"):
        eng.version()
    eng = Engine.from_config(EngineConfig(), environ={"REGOMECH_LIGGGHTS": "no-such-liggghts-xyz"})
    with pytest.raises(EngineError, match="not on PATH"):
        eng.version()


def test_environment_overrides_user_config(tmp_path: Path) -> None:
    conf = tmp_path / "regomech" / "engine.toml"
    conf.parent.mkdir()
    conf.write_text('executable = "/opt/lig/bin/liggghts"\nmpirun = "/opt/mpi/bin/mpirun"\n')
    eng = Engine.from_config(EngineConfig(), environ={"XDG_CONFIG_HOME": str(tmp_path)})
    assert eng.executable == "/opt/lig/bin/liggghts" and eng.mpirun == "/opt/mpi/bin/mpirun"
    eng = Engine.from_config(EngineConfig(), environ={"XDG_CONFIG_HOME": str(tmp_path), "REGOMECH_LIGGGHTS": "/opt/lig/bin/lmp"})
    assert eng.executable == "/opt/lig/bin/lmp"
    eng = Engine.from_config(EngineConfig(ranks=2), ranks=1, environ={})
    assert eng.executable == "liggghts" and eng.ranks == 1


def test_two_ranks_run(engine: Engine, tmp_path: Path, mpi_available: bool) -> None:
    if not mpi_available:
        pytest.skip("mpirun not installed")
    eng = Engine(executable=engine.executable, ranks=2)
    deck = _write(tmp_path, TINY_DECK.format(steps=200).replace("units si", "units si\nprocessors 2 1 1"))
    res = eng.run(deck)
    assert "on 2 procs" in (deck.parent / "log.liggghts").read_text()
    assert res.returncode == 0


def _crashing_liggghts(tmp_path: Path, engine: Engine, crashes: int) -> Engine:
    """The real LIGGGHTS behind a wrapper whose first ``crashes`` deck runs die of SIGSEGV,
    as the rare crash of session 4's CI did (OpenMPI's report, then the signal)."""
    wrapper = tmp_path / "liggghts-segv"
    wrapper.write_text(
        "#!/bin/sh\n"
        'case " $* " in *" -in "*)\n'
        "  n=$(cat segv.count 2>/dev/null || echo 0)\n"
        f"  if [ \"$n\" -lt {crashes} ]; then\n"
        "    echo $((n + 1)) > segv.count\n"
        "    echo '[host:01] *** Process received signal ***'\n"
        "    echo '[host:01] Signal: Segmentation fault (11)'\n"
        "    kill -SEGV $$\n"
        "  fi;;\n"
        "esac\n"
        f'exec "{engine.resolved_executable()}" "$@"\n'
    )
    wrapper.chmod(0o755)
    return Engine(executable=str(wrapper))


def test_a_segfault_is_run_again_once_and_said(engine: Engine, tmp_path: Path) -> None:
    eng = _crashing_liggghts(tmp_path, engine, crashes=1)
    deck = _write(tmp_path, TINY_DECK.format(steps=200))
    res = eng.run(deck)
    assert res.returncode == 0
    assert (deck.parent / "segv.count").read_text().strip() == "1"
    assert any("segmentation fault" in w and "run again" in w for w in res.warnings)
    prov = json.loads((deck.parent / "provenance.json").read_text())
    (crash,) = prov["segfault_reruns"]
    assert crash["returncode"] == -11 and "Segmentation fault" in crash["excerpt"]
    assert (deck.parent / "screen.txt.segfault-1").read_text().count("Segmentation fault") == 1
    assert "Segmentation fault" not in (deck.parent / "screen.txt").read_text()  # the rerun's own screen
    assert "Loop time" in (deck.parent / "log.liggghts").read_text()


def test_a_second_segfault_is_a_failure(engine: Engine, tmp_path: Path) -> None:
    eng = _crashing_liggghts(tmp_path, engine, crashes=2)
    deck = _write(tmp_path, TINY_DECK.format(steps=200))
    with pytest.raises(EngineError, match=r"exit code -11") as info:
        eng.run(deck)
    assert "Segmentation fault" in (info.value.excerpt or "")
    prov = json.loads((deck.parent / "provenance.json").read_text())
    assert len(prov["segfault_reruns"]) == 1 and prov["returncode"] == -11


def _teardown_reporting_liggghts(tmp_path: Path, engine: Engine, report: str) -> Engine:
    """The real LIGGGHTS, then ``report`` printed as a helper process would at teardown, exit 0:
    what the rare crash of sessions 4 and 5 looked like (the deck had finished)."""
    wrapper = tmp_path / "liggghts-teardown"
    wrapper.write_text(
        "#!/bin/sh\n"
        'case " $* " in *" -in "*)\n'
        f'  "{engine.resolved_executable()}" "$@" || exit $?\n'
        f"  printf '%s\\n' {report}\n"
        "  exit 0;;\n"
        "esac\n"
        f'exec "{engine.resolved_executable()}" "$@"\n'
    )
    wrapper.chmod(0o755)
    return Engine(executable=str(wrapper))


OMPI_REPORT = ("'[vm:04207] *** Process received signal ***' '[vm:04207] Signal: Segmentation fault (11)' "
               "'[vm:04207] Signal code: Address not mapped (1)' '[vm:04207] *** End of error message ***'")


def test_a_crash_report_after_a_finished_deck_is_a_warning(engine: Engine, tmp_path: Path) -> None:
    eng = _teardown_reporting_liggghts(tmp_path, engine, OMPI_REPORT)
    deck = _write(tmp_path, TINY_DECK.format(steps=200))
    res = eng.run(deck)
    assert res.returncode == 0
    assert any("after LIGGGHTS finished its deck" in w for w in res.warnings)
    prov = json.loads((deck.parent / "provenance.json").read_text())
    assert any("Segmentation fault" in line for line in prov["teardown_crash"])


def test_a_crash_report_with_other_problems_still_fails(engine: Engine, tmp_path: Path) -> None:
    eng = _teardown_reporting_liggghts(tmp_path, engine, OMPI_REPORT + " 'Segmentation fault'")
    deck = _write(tmp_path, TINY_DECK.format(steps=200))
    with pytest.raises(EngineError, match="problems in its output"):
        eng.run(deck)
