"""The reliability audit's bad inputs as a table (../shared/reviews/reliability-audit.md).

Each row is an input the audit tried: a study snippet (over a ~200-grain fill-only base), a CLI
option, an environment variable, an output directory, or a corrupt output file given to a
parser. Study rows run through ``regomech run`` and, where the input can be judged without
running, ``regomech plan`` and ``render`` too. Every row asserts the exit code, that the message
names the field, file or line, that there is no traceback, and that no engine ran: the engine is
a guard program that answers the version probe like LIGGGHTS and leaves a marker file if it is
ever asked to run a deck. Runs in-process (``regomech.cli.main``), so the table is fast.
"""
from __future__ import annotations

import os
import random
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from regomech.cli.main import main
from regomech.errors import ParseError

from conftest import STUDIES

BASE_TEXT = (STUDIES / "sweep_tiny.toml").read_text().split("[sweep]")[0]
FIX = Path(__file__).parent / "fixtures" / "parsers"

GUARD = """#!/bin/sh
case " $* " in *" -h "*) echo "LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0, guard)"; exit 0 ;; esac
touch "$REGOMECH_TEST_GUARD"
exit 1
"""


@dataclass(frozen=True)
class Row:
    """One bad input: what to write, how to run it, what must come back."""

    id: str
    text: str = ""  # study TOML, after 'extends = "base.toml"' unless full=True
    needle: str = ""  # must appear in the message
    rc: int = 2
    commands: tuple[str, ...] = ("run", "plan", "render")
    full: bool = False  # text is the whole study file (no extends)
    args: tuple[str, ...] = ()
    env: dict[str, str] = field(default_factory=dict)
    path: str = "s.toml"  # the study argument, relative to the row's directory
    xfail: str = ""  # why this row does not pass yet (an issue-13 item not done in this change)


def _sweep(body: str, mode: str = "list") -> str:
    return f'[sweep]\nmode = "{mode}"\n[sweep.parameters]\n{body}\n'


_LAYERS2 = ('[[bed.layers]]\nname = "a"\nthickness_m = 0.01\n[[bed.layers]]\nname = "b"\nthickness_m = 0.01\n')
# a wheel step on the tiny base (its soft grains overlap more under the default wheel)
_WHEEL = 'steps = ["fill", "wheel"]\n[overlap]\nwarn_ratio = 0.4\nmax_ratio = 0.4\n'
# a testbed step on the tiny base (the free-spin checks come before the travel-fits-the-bed check)
_TESTBED = 'steps = ["fill", "testbed"]\n[overlap]\nmax_ratio = 0.12\n[testbed]\n'
RUN = ("run",)
RUN_RENDER = ("run", "render")

STUDY_ROWS: list[Row] = [
    # unknown keys
    Row("unknown-top", "gravty = 9.81\n", "gravty: unknown key"),
    Row("unknown-nested", "[contact]\nfrction = 0.5\n", "contact.frction: unknown key"),
    Row("unknown-table", "[wheeel]\ndig_s = 1.0\n", "wheeel: unknown key"),
    Row("unknown-engine-key", "[engine]\nthreads = 4\n", "engine.threads: unknown key"),
    # wrong types
    Row("type-str-float", '[bed]\nlength_m = "long"\n', "bed.length_m"),
    Row("type-float-int", "[bed]\nseed = 1.5\n", "bed.seed"),
    Row("type-steps-str", 'steps = "fill"\n', "steps"),
    Row("type-ranks-str", '[engine]\nranks = "two"\n', "engine.ranks"),
    Row("type-ranks-float", "[engine]\nranks = 1.5\n", "engine.ranks"),
    Row("type-bool-num", "[contact]\nfriction = true\n", "contact.friction: a boolean (true) where a number is expected"),
    Row("type-bool-int", "[bed]\nseed = true\n", "bed.seed: a boolean"),
    Row("type-bool-wheel", "[wheel.geometry]\ndiameter_m = false\n", "wheel.geometry.diameter_m: a boolean"),
    Row("type-table-for-number", "[bed]\nlength_m = { a = 1 }\n", "bed.length_m"),
    Row("type-list-for-number", "[contact]\nfriction = [0.5]\n", "contact.friction"),
    # ranges
    Row("neg-length", "[bed]\nlength_m = -0.1\n", "bed.length_m"),
    Row("zero-density", "[grains]\ndensity_kgm3 = 0\n", "grains.density_kgm3"),
    Row("neg-poisson", "[contact]\npoisson_ratio = -0.2\n", "contact.poisson_ratio"),
    Row("restitution-gt-1", "[contact]\nrestitution = 1.5\n", "contact.restitution"),
    Row("friction-gt-2", "[contact]\nfriction = 3.0\n", "contact.friction"),
    Row("neg-gravity", "gravity = -9.81\n", "gravity"),
    Row("zero-seed", "[bed]\nseed = 0\n", "bed.seed"),
    Row("huge-seed", "[bed]\nseed = 4294967296\n", "bed.seed"),
    Row("zero-thermo", "[output]\nthermo_every = 0\n", "output.thermo_every"),
    Row("zero-ranks", "[engine]\nranks = 0\n", "engine.ranks"),
    Row("huge-ranks", "[engine]\nranks = 100000\n", "engine.ranks"),
    Row("zero-walltime", "[engine]\nwalltime_s = 0\n", "engine.walltime_s"),
    Row("neg-settle", "[bed]\nsettle_max_s = -1.0\n", "bed.settle_max_s"),
    # NaN / inf
    Row("nan-friction", "[contact]\nfriction = nan\n", "contact.friction"),
    Row("inf-settle", "[bed]\nsettle_max_s = inf\n", "bed.settle_max_s"),
    Row("nan-gravity", "gravity = nan\n", "gravity"),
    Row("inf-gravity", "gravity = inf\n", "gravity"),
    Row("inf-youngs", "[contact]\nyoungs_modulus_Pa = inf\n", "contact.youngs_modulus_Pa"),
    Row("nan-radius", '[grains]\nsize = { kind = "discrete", radii_m = [nan, 0.005], mass_fractions = [0.5, 0.5] }\n',
        "grains.size.radii_m"),
    Row("nan-walltime", "[engine]\nwalltime_s = nan\n", "engine.walltime_s"),
    Row("nan-density", "[grains]\ndensity_kgm3 = nan\n", "grains.density_kgm3"),
    Row("nan-length", "[bed]\nlength_m = nan\n", "bed.length_m"),
    # inconsistent
    Row("fill-gt-box", "[bed]\nfill_height_m = 0.1\nbox_height_m = 0.09\n", "box_height_m"),
    Row("fractions-sum", '[grains]\nsize = { kind = "discrete", radii_m = [0.004, 0.005], mass_fractions = [0.5, 0.6] }\n',
        "mass_fractions"),
    Row("fractions-len", '[grains]\nsize = { kind = "discrete", radii_m = [0.004, 0.005, 0.006], mass_fractions = [0.5, 0.5] }\n',
        "radii_m has 3"),
    Row("dt-too-large", '[timestep]\nmode = "explicit"\ndt_s = 1e-3\n', "dt_s"),
    Row("dt-with-auto", '[timestep]\nmode = "auto"\ndt_s = 1e-5\n', "dt_s"),
    Row("rayleigh-0.5", "[timestep]\nrayleigh_fraction = 0.5\n", "timestep.rayleigh_fraction"),
    Row("bed-too-small", "[bed]\nlength_m = 0.01\n", "bed.length_m", commands=RUN_RENDER),
    Row("target-too-dense", '[[bed.layers]]\nname = "soil"\nthickness_m = 0.025\ntarget_bulk_density_kgm3 = 2500.0\n',
        "target bulk density", commands=RUN_RENDER),
    Row("layers-sum", _LAYERS2, "layer thicknesses"),
    Row("steps-no-fill", 'steps = ["wheel"]\n', "fill"),
    Row("steps-unknown", 'steps = ["fill", "dig"]\n', "dig"),
    Row("gravity-preset", 'gravity = "jupiter"\n', "gravity"),
    Row("rolling-off", '[contact]\nrolling_model = "off"\nrolling_friction = 0.1\n', "rolling_friction"),
    Row("cohesion-strong", "[contact]\ncohesion_energy_density_Jm3 = 1e7\n", "cohesion_energy_density_Jm3"),
    # exactly 1.5 x fill passes the Bed check (no float round-off in its message); the fill plan
    # refuses it for the pour (run, render), which `plan` (a listing of cases) does not make
    Row("box-too-low-pour", "[bed]\nfill_height_m = 0.025\nbox_height_m = 0.0375\n",
        "bed.box_height_m: the pour needs a domain at least", commands=RUN_RENDER),
    Row("box-below-1.5-fill", "[bed]\nfill_height_m = 0.025\nbox_height_m = 0.0374\n",
        "box_height_m = 0.0374 m must be at least 1.5 x fill_height_m = 0.0375 m"),
    # youngs_modulus_Pa in (1e9, 1e12) is no longer a bad input: the decks say hard_particles yes
    # (tests/test_engine_agreement.py runs a 2e9 Pa fill); 1e12 and above stay refused
    Row("youngs-1e12", "[contact]\nyoungs_modulus_Pa = 1e12\n", "contact.youngs_modulus_Pa"),
    # units
    Row("unit-radius-mm", '[grains]\nsize = { kind = "discrete", radii_m = [4.0, 5.0], mass_fractions = [0.5, 0.5] }\n',
        "grains.size.radii_m"),
    Row("unit-density-gcc", "[grains]\ndensity_kgm3 = 2.6\n", "grains.density_kgm3"),
    Row("unit-gravity-cms2", "gravity = 981.0\n", "gravity"),
    Row("unit-youngs-MPa", "[contact]\nyoungs_modulus_Pa = 5.0\n", "contact.youngs_modulus_Pa"),
    Row("unit-length-mm", "[bed]\nlength_m = 80.0\n", "bed.length_m"),
    # injection: names, layers, STL paths
    Row("inj-name-newline", 'name = "x\\nshell touch pwned"\n', "name"),
    Row("inj-name-dollar", 'name = "${HOME}"\n', "name"),
    Row("inj-name-space", 'name = "a b"\n', "name"),
    Row("inj-layer-name", '[[bed.layers]]\nname = "soil & shell id"\nthickness_m = 0.025\n', "bed.layers.0.name"),
    Row("inj-stl-chars", '[wheel]\nstl_file = "a;b.stl"\n', "wheel.stl_file"),
    Row("inj-stl-newline", '[wheel]\nstl_file = "a\\nshell id\\n.stl"\n', "wheel.stl_file"),
    # a study cannot choose which programs run
    Row("inj-exe-semicolon", '[engine]\nexecutable = "liggghts; touch x"\n', "engine.executable"),
    Row("inj-exe-any", '[engine]\nexecutable = "/usr/bin/touch"\n', "engine.executable"),
    Row("inj-exe-sh", '[engine]\nexecutable = "/bin/sh"\n', "REGOMECH_LIGGGHTS"),
    Row("inj-exe-relative", '[engine]\nexecutable = "./liggghts"\n', "engine.executable"),
    Row("inj-mpirun", '[engine]\nranks = 2\nmpirun = "/tmp/fake_mpirun"\n', "engine.mpirun"),
    Row("inj-mpirun-agent", '[engine]\nmpirun_args = ["--mca", "plm_rsh_agent=/tmp/x"]\n', "engine.mpirun_args"),
    Row("inj-mpirun-x", '[engine]\nmpirun_args = ["-x", "LD_PRELOAD=/tmp/x.so"]\n', "REGOMECH_MPIRUN_ARGS"),
    # extends and files
    Row("trav-extends", 'extends = "../../../../../../../../etc/passwd"\n', "/etc/passwd", full=True),
    Row("ext-self", 'extends = "s.toml"\n', "cycle", full=True),
    Row("ext-missing", 'extends = "nope.toml"\n', "nope.toml", full=True),
    Row("ext-type", "extends = 5\n", "extends must be a file name", full=True),
    Row("ext-list", 'extends = ["a.toml"]\n', "extends must be a file name", full=True),
    Row("study-missing", "", "nope.toml: cannot read study file", path="nope.toml"),
    Row("study-dir", "", "cannot read study file", path="."),
    Row("study-badtoml", "[bed\nlength_m = 1\n", "s.toml: not valid TOML", full=True),
    Row("study-garbage", "\x00\x8e\x91garbage", "s.toml: not valid TOML", full=True),
    Row("study-non-ascii-key", "gr\u00e4vity = 1\n", "s.toml: not valid TOML"),
    # runaway size and cost (refused by the cost caps before anything runs)
    Row("huge-grains", '[bed]\nlength_m = 10.0\nwidth_m = 10.0\nfill_height_m = 0.05\nbox_height_m = 0.1\n'
        '[grains]\nsize = { kind = "discrete", radii_m = [0.0005], mass_fractions = [1.0] }\n',
        "grains > max_grains", commands=RUN),
    Row("tiny-dt", '[timestep]\nmode = "explicit"\ndt_s = 1e-30\n', "steps > max_steps", commands=RUN),
    Row("huge-settle", '[timestep]\nmode = "explicit"\ndt_s = 1e-9\n[bed]\nsettle_max_s = 1000.0\n',
        "steps > max_steps", commands=RUN),
    Row("long-settle-walltime", "[bed]\nsettle_max_s = 1000.0\n[engine]\nwalltime_s = 10.0\n", "walltime_s",
        commands=RUN),
    # sweeps (refused by plan and sweep before any case runs)
    Row("sw-unknown-field", _sweep('"contact.frictoin" = [0.3]'), "contact.frictoin", commands=("plan", "sweep")),
    Row("sw-empty-list", _sweep('"contact.friction" = []'), "contact.friction", commands=("plan", "sweep")),
    Row("sw-empty-section", '[sweep]\nmode = "list"\n', "sweep.parameters", commands=("plan", "sweep")),
    Row("sw-bad-mode", _sweep('"contact.friction" = [0.3]', "random"), "sweep.mode", commands=("plan", "sweep")),
    Row("sw-zip-len", _sweep('"contact.friction" = [0.3, 0.5]\ngravity = ["earth"]', "zip"), "zip",
        commands=("plan", "sweep")),
    Row("sw-out-of-range", _sweep('"contact.friction" = [0.3, 5.0]'), "contact.friction", commands=("plan", "sweep")),
    Row("sw-duplicate", _sweep('"contact.friction" = [0.3, 0.3]'), "same study as case 0", commands=("plan", "sweep")),
    Row("sw-scalar", _sweep('"contact.friction" = 0.3'), "contact.friction", commands=("plan", "sweep")),
    Row("sw-self", _sweep('"sweep.mode" = ["grid"]'), "sweep", commands=("plan", "sweep")),
    Row("sw-index", _sweep('"bed.layers.5.thickness_m" = [0.01]'), "bed.layers.5", commands=("plan", "sweep")),
    Row("sw-lhs-nosamples", _sweep('"contact.friction" = [0.3, 0.6]', "lhs"), "samples", commands=("plan", "sweep")),
    Row("sw-nan", _sweep('"contact.friction" = [nan, 0.5]'), "contact.friction", commands=("plan", "sweep")),
    Row("sw-type-mix", _sweep('"contact.friction" = [0.3, "high"]'), "contact.friction", commands=("plan", "sweep")),
    Row("sw-exe", _sweep('"engine.executable" = ["/bin/sh"]'), "engine.executable", commands=("plan", "sweep")),
    Row("sw-mpirun", _sweep('"engine.mpirun" = ["/tmp/fake"]'), "engine.mpirun", commands=("plan", "sweep")),
    Row("sw-ranks", _sweep('"engine.ranks" = [1, 100000]'), "engine.ranks", commands=("plan", "sweep")),
    Row("huge-lhs", '[sweep]\nmode = "lhs"\nsamples = 100000\nseed = 1\n[sweep.parameters]\n"contact.friction" = [0.3, 0.6]\n',
        "100000 cases, above max_cases", commands=("plan", "sweep")),
    Row("huge-grid", _sweep('"contact.friction" = [' + ", ".join(f"{0.3 + i * 1e-3:.4f}" for i in range(100)) + "]\n"
                            '"bed.seed" = [' + ", ".join(str(i) for i in range(1, 101)) + "]", "grid"),
        "10000 cases, above max_cases", commands=("plan", "sweep")),
    Row("sw-tiny-dt-case", '[timestep]\nmode = "explicit"\ndt_s = 1e-30\n' + _sweep('"contact.friction" = [0.3]'),
        "steps > max_steps", commands=("sweep",)),
    # options and environment
    Row("cli-ranks-0", "", "--ranks", args=("--ranks", "0"), commands=RUN_RENDER),
    Row("cli-ranks-neg", "", "--ranks", args=("--ranks", "-3"), commands=RUN_RENDER),
    Row("cli-ranks-huge", "", "--ranks = 100000 is out of range: 1-4096", args=("--ranks", "100000"), commands=RUN_RENDER),
    Row("cli-jobs-0", "", "--jobs", args=("--jobs", "0"), commands=("sweep",)),
    Row("env-mpirun-agent", "", "REGOMECH_MPIRUN_ARGS", env={"REGOMECH_MPIRUN_ARGS": "--mca plm_rsh_agent /tmp/x"},
        commands=RUN),
    Row("env-mpirun-hostfile", "", "REGOMECH_MPIRUN_ARGS", env={"REGOMECH_MPIRUN_ARGS": "--hostfile /etc/hosts"},
        commands=RUN),
    Row("env-mpirun-unsplittable", "", "REGOMECH_MPIRUN_ARGS", env={"REGOMECH_MPIRUN_ARGS": "--bind-to 'core"},
        commands=RUN),
    Row("env-exe-with-args", "", "does not exist", rc=3, env={"REGOMECH_LIGGGHTS": "/bin/sh -c id"}, commands=RUN),
    Row("env-exe-false", "", "/bin/false is not LIGGGHTS", rc=3, env={"REGOMECH_LIGGGHTS": "/bin/false"}, commands=RUN),
    Row("env-exe-true", "", "/bin/true is not LIGGGHTS", rc=3, env={"REGOMECH_LIGGGHTS": "/bin/true"}, commands=RUN),
    Row("env-exe-missing", "", "does not exist", rc=3, env={"REGOMECH_LIGGGHTS": "/nonexistent/liggghts"}, commands=RUN),
    Row("env-exe-not-on-path", "", "not on PATH", rc=3, env={"REGOMECH_LIGGGHTS": "no-such-liggghts-xyz"}, commands=RUN),
    Row("env-max-grains", "", "REGOMECH_MAX_GRAINS", env={"REGOMECH_MAX_GRAINS": "-5"}, commands=RUN),
    Row("env-max-steps-text", "", "REGOMECH_MAX_STEPS", env={"REGOMECH_MAX_STEPS": "lots"}, commands=RUN),
    # geometry checked before the fill (issue 13 item 5; the STL defects in tests/test_geometry_checks.py)
    Row("stl-missing", _WHEEL + '[wheel]\nstl_file = "/nonexistent/wheel.stl"\n', "wheel.stl_file: mesh file",
        commands=RUN_RENDER),
    Row("trav-stl", _WHEEL + '[wheel]\nstl_file = "../../../../../../../../etc/passwd.stl"\n', "/etc/passwd.stl",
        commands=RUN_RENDER),
    Row("stl-relative-missing", _WHEEL + '[wheel]\nstl_file = "cube.stl"\n', "row/cube.stl", commands=RUN_RENDER),
    Row("wheel-gt-bed", _WHEEL + "[wheel.geometry]\ndiameter_m = 0.5\n", "is too large for bed.length_m",
        commands=RUN_RENDER),
    # the testbed's free spin (towed, prescribed torque)
    Row("tb-drive-unknown", _TESTBED + 'drive = "free"\n', "testbed.drive: Input should be 'slip', 'towed' or 'torque'"),
    Row("tb-torque-missing", _TESTBED + 'drive = "torque"\n', "testbed.drive = 'torque' needs testbed.drive_torque_Nm"),
    Row("tb-towed-with-torque", _TESTBED + 'drive = "towed"\ndrive_torque_Nm = 0.2\n',
        "testbed.drive_torque_Nm = 0.2 N m is used only with testbed.drive = 'torque'"),
    Row("tb-torque-Nmm", _TESTBED + 'drive = "torque"\ndrive_torque_Nm = 500.0\n',
        "testbed.drive_torque_Nm = 500 N m is out of range for this wheel: allowed -2.4 to 2.4 N m"),
    Row("tb-torque-huge", _TESTBED + 'drive = "torque"\ndrive_torque_Nm = 1e6\n', "testbed.drive_torque_Nm"),
    Row("tb-towed-with-slip", _TESTBED + 'drive = "towed"\nslip = 0.3\n',
        "testbed.slip = 0.3 is the commanded slip of testbed.drive = 'slip'"),
    Row("tb-inertia-neg", _TESTBED + 'drive = "towed"\nwheel_inertia_kgm2 = -1.0\n', "testbed.wheel_inertia_kgm2"),
    # per-pair cohesion between layers (bed.pair_cohesion)
    Row("pair-unknown-layer", _LAYERS2.replace("0.01\n", "0.0125\n") + '[bed.pair_cohesion]\n"a-mud" = 0.0\n',
        "bed.pair_cohesion.a-mud: 'mud' is not a layer of bed.layers (layers: a, b)"),
    Row("pair-bad-key", _LAYERS2.replace("0.01\n", "0.0125\n") + '[bed.pair_cohesion]\n"a_b" = 0.0\n',
        "bed.pair_cohesion: key 'a_b' must name two layers"),
    Row("pair-no-layers", '[bed.pair_cohesion]\n"a-b" = 0.0\n', "bed.pair_cohesion needs bed.layers"),
    Row("pair-negative", _LAYERS2.replace("0.01\n", "0.0125\n") + '[bed.pair_cohesion]\n"a-b" = -5.0\n',
        "bed.pair_cohesion.a-b"),
    Row("pair-above-own", _LAYERS2.replace("0.01\n", "0.0125\n") + '[bed.pair_cohesion]\n"a-b" = 1e4\n',
        "bed.pair_cohesion.a-b = 1e+04 J/m3 exceeds both layers' own cohesion (a: 0, b: 0 J/m3): allowed range [0, 0] J/m3"),
    Row("pair-same-layer-twice", _LAYERS2.replace("0.01\n", "0.0125\n").replace('name = "a"\n', 'name = "a"\ncontact = '
        '{ cohesion_energy_density_Jm3 = 2e4 }\n') + '[bed.pair_cohesion]\n"a-a" = 1e4\n', "a layer's own cohesion is given once"),
    Row("pair-too-strong", _LAYERS2.replace("0.01\n", "0.0125\n") + '[bed.pair_cohesion]\n"b-b" = 1e7\n',
        "cohesion_energy_density_Jm3 = 1e+07 J/m3 is too strong"),
]


# measured data given to `regomech loop` (regomech.calibration.measured, measured_slip): refused on loading, before
# the loop plans a DEM run; the sidecar (the row's file) names a CSV in tests/fixtures/measured/
_MEASURED = Path(__file__).parent / "fixtures" / "measured"
_LOOP = ("loop",)
_LOOP_ARGS = ("--study", str(STUDIES / "sweep_tiny.toml"), "--dry-run")


def _slip_sidecar(csv: str, extra: str = "") -> str:
    return f'kind = "slip_curve"\ndata = "{_MEASURED / csv}"\n{extra}[free]\n"contact.friction" = [0.3, 0.8]\n'


MEASURED_ROWS: list[Row] = [
    Row("slip-nan", _slip_sidecar("bad_slip_nan.csv"), "column 'drawbar_pull_N' is NaN at data row 2 (line 3)",
        commands=_LOOP, args=_LOOP_ARGS, full=True),
    Row("slip-percent", _slip_sidecar("bad_slip_range.csv"),
        "column 'slip' is 20 at data row 2 (line 3), outside the allowed range [-1, 1]", commands=_LOOP,
        args=_LOOP_ARGS, full=True),
    Row("slip-angle-range", _slip_sidecar("bad_slip_angle.csv"), "column 'slip_angle_deg' is 95 at data row 2 (line 3), "
        "outside the allowed range [0, 90]", commands=_LOOP, args=_LOOP_ARGS, full=True),
    Row("slip-torque-only", _slip_sidecar("bad_slip_no_force.csv"), "needs at least one force or sinkage column",
        commands=_LOOP, args=_LOOP_ARGS, full=True),
    Row("slip-sd-negative", _slip_sidecar("bad_slip_negative_sd.csv"),
        "column 'drawbar_pull_N_sd' is negative (-0.3) at data row 2 (line 3)", commands=_LOOP, args=_LOOP_ARGS, full=True),
    Row("slip-no-uncertainty", _slip_sidecar("bad_slip_no_sigma.csv"), "channel 'drawbar_pull_N' has no uncertainty",
        commands=_LOOP, args=_LOOP_ARGS, full=True),
    Row("slip-noise-pct", _slip_sidecar("bad_slip_no_sigma.csv", '[noise]\ndrawbar_pull_N = "500%"\n'),
        "noise.drawbar_pull_N = '500%': a relative noise is between 0 and 100 %", commands=_LOOP, args=_LOOP_ARGS,
        full=True),
    Row("slip-condition", _slip_sidecar("bad_slip_no_sigma.csv", "[conditions.testbed]\nslip = 0.3\n"),
        "[conditions] may not set testbed.slip", commands=_LOOP, args=_LOOP_ARGS, full=True),
]


def _cases() -> list[tuple[Row, str]]:
    out = []
    for row in STUDY_ROWS + MEASURED_ROWS:
        for command in row.commands:
            marks = [pytest.mark.xfail(reason=row.xfail, strict=False)] if row.xfail else []
            out.append(pytest.param(row, command, id=f"{row.id}-{command}", marks=marks))
    return out


@pytest.fixture(scope="module")
def guard_engine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    exe = tmp_path_factory.mktemp("guard") / "liggghts"
    exe.write_text(GUARD)
    exe.chmod(0o755)
    return exe


def _write_row(row: Row, where: Path) -> Path:
    where.mkdir(parents=True, exist_ok=True)
    (where / "base.toml").write_text(BASE_TEXT)
    text = row.text if row.full else f'extends = "base.toml"\n{row.text}'
    (where / "s.toml").write_bytes(text.encode("utf-8", "surrogateescape") if "\x00" not in text
                                   else b"\x00\x8e\x91garbage")
    return where / row.path


@pytest.mark.parametrize("row, command", _cases())
def test_bad_input_is_refused_before_any_engine_run(
    row: Row, command: str, guard_engine: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    marker = tmp_path / "ENGINE_RAN"
    monkeypatch.setenv("REGOMECH_LIGGGHTS", str(guard_engine))
    monkeypatch.setenv("REGOMECH_TEST_GUARD", str(marker))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))  # no user engine.toml
    for key, value in row.env.items():
        monkeypatch.setenv(key, value)
    study = _write_row(row, tmp_path / "row")
    out = tmp_path / "out"
    argv = [command, str(study)]
    if command != "plan":
        argv += ["--out", str(out)]
    if command in ("run", "sweep"):
        argv += ["-q"]
    if command == "sweep" and "--jobs" not in row.args:
        argv += ["--jobs", "1"]
    argv += list(row.args)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(argv)
    err = capsys.readouterr().err
    assert rc == row.rc, err
    assert "Traceback" not in err
    assert err.startswith("regomech: "), err
    assert row.needle in err, err
    assert not marker.exists(), "the engine ran before the input was refused"
    assert not (out / "fill" / "screen.txt").exists()


# ---------------------------------------------------------------- output directories
@pytest.mark.parametrize("command", ["run", "render", "sweep"])
@pytest.mark.parametrize("shape", ["file", "below-file"])
def test_bad_output_directory(command: str, shape: str, guard_engine: Path, tmp_path: Path,
                              monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "ENGINE_RAN"
    monkeypatch.setenv("REGOMECH_LIGGGHTS", str(guard_engine))
    monkeypatch.setenv("REGOMECH_TEST_GUARD", str(marker))
    study = _write_row(Row("base"), tmp_path / "row")
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = afile if shape == "file" else afile / "sub"
    rc = main([command, str(study), "--out", str(out)] + (["-q"] if command != "render" else []))
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and str(out) in err and "Traceback" not in err
    assert not marker.exists()


# ---------------------------------------------------------------- parsers
def _probe_lines() -> list[str]:
    return (FIX / "probe.dump").read_text().splitlines(keepends=True)


def _atom_row(lines: list[str], k: int = 1) -> int:
    return next(i for i, ln in enumerate(lines) if ln.startswith("ITEM: ATOMS")) + k


def _dump_with(edit: str) -> bytes:
    lines = _probe_lines()
    i = _atom_row(lines, 3)
    tokens = lines[i].split()
    if edit == "nan":
        lines[i] = " ".join(["nan"] * len(tokens)) + " \n"
    elif edit == "text":
        tokens[2] = "abc"
        lines[i] = " ".join(tokens) + " \n"
    elif edit == "short":
        lines[i] = " ".join(tokens[:-1]) + " \n"
    elif edit == "neg-count":
        j = next(k for k, ln in enumerate(lines) if ln.startswith("ITEM: NUMBER OF ATOMS")) + 1
        lines[j] = "-5\n"
    elif edit == "big-count":
        j = next(k for k, ln in enumerate(lines) if ln.startswith("ITEM: NUMBER OF ATOMS")) + 1
        lines[j] = "999999\n"
    return "".join(lines).encode()


def _log_with(edit: str) -> bytes:
    import re

    lines = (FIX / "fixture.log").read_text().splitlines(keepends=True)
    rows = [k for k, ln in enumerate(lines) if re.match(r"^\s*\d+\s+\d+\s+[-+0-9.eE]+", ln)]
    i = rows[len(rows) // 2]
    tokens = lines[i].split()
    if edit == "bad-number":
        tokens[2] = "1.2.3"
    elif edit == "short":
        tokens = tokens[:-1]
    elif edit == "text":
        tokens[2] = "abc"
    lines[i] = "   " + " ".join(tokens) + "\n"
    return "".join(lines).encode()


def _garbage(n: int) -> bytes:
    rng = random.Random(7)
    return bytes(rng.randrange(256) for _ in range(n))


PARSER_ROWS = [
    ("dump-garbage", "garbage.dump", lambda: _garbage(5000), "read_dump", r"garbage.dump:1:"),
    ("dump-text-cell", "cell.dump", lambda: _dump_with("text"), "read_dump", r"cell.dump:\d+: non-numeric"),
    ("dump-neg-count", "neg.dump", lambda: _dump_with("neg-count"), "read_dump", r"neg.dump:\d+:"),
    ("dump-count-too-big", "big.dump", lambda: _dump_with("big-count"), "read_dump", r"big.dump:\d+:"),
    ("dump-nan", "nan.dump", lambda: _dump_with("nan"), "read_dump", r"nan.dump:\d+: non-finite value nan"),
    ("dump-short-row", "short.dump", lambda: _dump_with("short"), "read_dump", r"short.dump:\d+: expected"),
    ("dump-utf16", "u16.dump", lambda: (FIX / "probe.dump").read_text().encode("utf-16"), "read_dump", r"u16.dump:1:"),
    ("bin-garbage", "garbage.bin", lambda: _garbage(4000), "read_dump_bin", r"garbage.bin: byte 0"),
    ("log-garbage", "garbage.log", lambda: _garbage(6000), "read_log", r"garbage.log:\d+: not a LIGGGHTS log"),
    ("log-bad-thermo", "bad.log", lambda: _log_with("bad-number"), "read_log", r"bad.log:\d+: corrupt thermo row"),
    ("log-short-thermo", "short.log", lambda: _log_with("short"), "read_log", r"short.log:\d+: corrupt thermo row"),
    ("log-text-thermo", "text.log", lambda: _log_with("text"), "read_log", r"text.log:\d+: corrupt thermo row"),
    ("ave-empty", "ave.txt", lambda: b"", "read_ave_time", r"ave.txt"),
    ("ave-garbage", "ave.txt", lambda: _garbage(3000), "read_ave_time", r"ave.txt"),
    ("print-empty", "print.txt", lambda: b"", "read_fix_print", r"print.txt"),
    ("print-garbage", "print.txt", lambda: _garbage(3000), "read_fix_print", r"print.txt"),
]


def _reader(name: str):  # type: ignore[no-untyped-def]
    from regomech import io

    if name == "read_dump_bin":
        return lambda p: io.read_dump(p, columns=["id", "type", "x", "y", "z"])
    return getattr(io, name)


@pytest.mark.parametrize("rid, fname, make, reader, pattern", PARSER_ROWS, ids=[r[0] for r in PARSER_ROWS])
def test_corrupt_output_is_refused_naming_file_and_line(
    rid: str, fname: str, make, reader: str, pattern: str, tmp_path: Path  # type: ignore[no-untyped-def]
) -> None:
    path = tmp_path / fname
    path.write_bytes(make())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ParseError, match=pattern):
            _reader(reader)(path)


@pytest.mark.parametrize("fname, reader", [("empty.dump", "read_dump"), ("empty.bin", "read_dump_bin"),
                                           ("log.liggghts", "read_log")])
def test_empty_output_gives_a_warning(fname: str, reader: str, tmp_path: Path) -> None:
    from regomech.io import EmptyOutputWarning

    path = tmp_path / fname
    path.write_bytes(b"")
    with pytest.warns(EmptyOutputWarning, match=f"{fname}: file is empty"):
        _reader(reader)(path)


@pytest.mark.parametrize("reader", ["read_dump", "read_log", "read_ave_time"])
@pytest.mark.parametrize("what", ["missing", "directory"])
def test_missing_or_directory_output_names_the_path(reader: str, what: str, tmp_path: Path) -> None:
    path = tmp_path / "x.out"
    if what == "directory":
        path.mkdir()
    with pytest.raises((OSError, ParseError), match="x.out"):
        _reader(reader)(path)


def test_the_table_is_large() -> None:
    """The corpus covers the audit: at least 160 refused inputs across CLI, API, parsers, directories."""
    n = sum(len(r.commands) for r in STUDY_ROWS if not r.xfail) + 6 + len(PARSER_ROWS) + 3 + 6
    assert n >= 160, n
    assert os.path.isfile(FIX / "probe.dump")
