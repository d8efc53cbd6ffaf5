"""[sweep] expansion and validation: list/grid/zip/lhs, stable case IDs, clear errors, `plan`."""
from __future__ import annotations

import copy
import itertools
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from regomech.cli.main import main
from regomech.study.load import study_from_dict
from regomech.errors import ConfigError
from regomech.experiments.fill import fill_key
from regomech.study.sweep import case_id, load_sweep, plan_sweep

from conftest import STUDIES

BASE: dict[str, Any] = {
    "name": "sw",
    "grains": {"size": {"kind": "discrete", "radii_m": [0.004, 0.005], "mass_fractions": [0.5, 0.5]}},
    "bed": {"length_m": 0.08, "width_m": 0.06, "fill_height_m": 0.025, "box_height_m": 0.09},
}
ID_RE = re.compile(r"^c-[0-9a-f]{12}$")


def _plan(sweep: dict[str, Any], **top: Any):  # type: ignore[no-untyped-def]
    d = copy.deepcopy(BASE) | top
    d["sweep"] = sweep
    return plan_sweep(study_from_dict(d), source="t.toml")


# ---------------------------------------------------------------- modes
def test_list_mode() -> None:
    plan = _plan({"mode": "list", "parameters": {"contact.friction": [0.2, 0.4, 0.6]}})
    assert [c.params for c in plan.cases] == [{"contact.friction": v} for v in (0.2, 0.4, 0.6)]
    assert [c.study.contact.friction for c in plan.cases] == [0.2, 0.4, 0.6]
    assert [c.index for c in plan.cases] == [0, 1, 2]
    assert all(ID_RE.match(c.case_id) for c in plan.cases)
    assert all(c.study.sweep is None for c in plan.cases)


def test_list_mode_needs_one_parameter() -> None:
    with pytest.raises(ConfigError, match="one parameter"):
        _plan({"mode": "list", "parameters": {"contact.friction": [0.2], "gravity": [1.0]}})


def test_grid_is_full_product() -> None:
    fr, g = [0.3, 0.5], ["earth", "mars", "moon"]
    plan = _plan({"mode": "grid", "parameters": {"contact.friction": fr, "gravity": g}})
    assert len(plan.cases) == 6
    assert [(c.params["contact.friction"], c.params["gravity"]) for c in plan.cases] == list(itertools.product(fr, g))
    assert {c.study.gravity_ms2 for c in plan.cases} == {9.81, 3.71, 1.62}
    assert len({c.case_id for c in plan.cases}) == 6
    # friction and gravity are fill inputs: six beds
    assert len(plan.beds()) == 6


def test_zip_varies_together_and_needs_equal_lengths() -> None:
    plan = _plan({"mode": "zip", "parameters": {"contact.friction": [0.3, 0.5], "bed.seed": [11, 22]}})
    assert [c.params for c in plan.cases] == [
        {"contact.friction": 0.3, "bed.seed": 11}, {"contact.friction": 0.5, "bed.seed": 22}]
    assert [c.study.bed.seed for c in plan.cases] == [11, 22]
    with pytest.raises(ConfigError, match="equal length"):
        _plan({"mode": "zip", "parameters": {"contact.friction": [0.3, 0.5], "bed.seed": [1]}})


def test_nested_field_names() -> None:
    plan = _plan({"mode": "grid", "parameters": {
        "wheel.geometry.grouser_height_m": [0.005, 0.01], "triaxial.max_axial_strain": [0.1]}},
        steps=["fill", "wheel", "triaxial"], overlap={"warn_ratio": 0.4, "max_ratio": 0.4})
    assert [c.study.wheel.geometry.grouser_height_m for c in plan.cases] == [0.005, 0.01]
    assert all(c.study.triaxial.max_axial_strain == 0.1 for c in plan.cases)


def test_a_field_no_step_reads_is_refused() -> None:
    """A fill-only study swept over a wheel field would run one study twice (a case ID hashes only
    the tables of the study's steps)."""
    with pytest.raises(ConfigError, match=r"'wheel.geometry.grouser_height_m' is in \[wheel\], which none of the "
                                          r"study's steps \(fill\) runs"):
        _plan({"mode": "grid", "parameters": {"wheel.geometry.grouser_height_m": [0.005, 0.01]}})


def test_case_id_ignores_the_tables_of_rigs_not_run() -> None:
    """A testbed default changed once moved every case ID; now only the tables of the steps count."""
    fill_only = study_from_dict(copy.deepcopy(BASE))
    other_testbed = study_from_dict(copy.deepcopy(BASE) | {"testbed": {"travel_m": 0.05}})
    assert case_id(fill_only) == case_id(other_testbed)
    wheel = dict(copy.deepcopy(BASE), steps=["fill", "wheel"], overlap={"warn_ratio": 0.4, "max_ratio": 0.4})
    assert case_id(study_from_dict(copy.deepcopy(wheel))) == case_id(study_from_dict(wheel | {"testbed": {"travel_m": 0.05}}))
    assert case_id(study_from_dict(copy.deepcopy(wheel))) != case_id(fill_only)
    assert case_id(study_from_dict(wheel | {"wheel": {"spin_rate_rads": 0.5}})) != case_id(study_from_dict(copy.deepcopy(wheel)))


def test_unquoted_dotted_keys_equal_quoted() -> None:
    """TOML reads `contact.friction = [...]` as a nested table; both spellings mean the same."""
    quoted = _plan({"mode": "list", "parameters": {"contact.friction": [0.3, 0.4]}})
    nested = _plan({"mode": "list", "parameters": {"contact": {"friction": [0.3, 0.4]}}})
    assert [c.case_id for c in quoted.cases] == [c.case_id for c in nested.cases]


def test_study_without_sweep_is_one_case() -> None:
    plan = plan_sweep(study_from_dict(copy.deepcopy(BASE)))
    assert len(plan.cases) == 1 and plan.cases[0].params == {}


# ---------------------------------------------------------------- latin hypercube
def _lhs(n: int, seed: int, **extra: Any):  # type: ignore[no-untyped-def]
    params = {"contact.friction": [0.2, 0.8], "contact.youngs_modulus_Pa": [5e6, 5e8], "bed.seed": [1, 1000]}
    return _plan({"mode": "lhs", "samples": n, "seed": seed, "parameters": params, **extra})


def test_lhs_stratified_in_every_dimension() -> None:
    n = 12
    plan = _lhs(n, seed=7)
    assert len(plan.cases) == n
    fr = np.array([c.params["contact.friction"] for c in plan.cases])
    e = np.array([c.params["contact.youngs_modulus_Pa"] for c in plan.cases])
    for values, lo, hi in ((fr, 0.2, 0.8), (e, 5e6, 5e8)):
        assert ((values >= lo) & (values <= hi)).all()
        strata = np.floor((values - lo) / (hi - lo) * n).astype(int)
        assert sorted(strata) == list(range(n)), "one sample per stratum"
    seeds = [c.params["bed.seed"] for c in plan.cases]
    assert all(isinstance(s, int) and 1 <= s <= 1000 for s in seeds)  # integer bounds -> integers
    strata = sorted((s - 1) * n // 1000 for s in seeds)
    assert strata == list(range(n))


def test_lhs_log_scale_stratified_in_log() -> None:
    n = 8
    plan = _lhs(n, seed=3, log=["contact.youngs_modulus_Pa"])
    e = np.log10([c.params["contact.youngs_modulus_Pa"] for c in plan.cases])
    assert sorted(np.floor((e - np.log10(5e6)) / 2 * n).astype(int)) == list(range(n))


def test_lhs_seed_reproducible() -> None:
    a, b, c = _lhs(6, seed=1), _lhs(6, seed=1), _lhs(6, seed=2)
    assert [x.params for x in a.cases] == [x.params for x in b.cases]
    assert [x.case_id for x in a.cases] == [x.case_id for x in b.cases]
    assert [x.params for x in a.cases] != [x.params for x in c.cases]


@pytest.mark.parametrize(
    "sweep, message",
    [
        ({"mode": "lhs", "parameters": {"contact.friction": [0.2, 0.8]}}, "needs samples"),
        ({"mode": "lhs", "samples": 4, "parameters": {"contact.friction": [0.2, 0.5, 0.8]}}, r"\[low, high\]"),
        ({"mode": "lhs", "samples": 4, "parameters": {"contact.friction": [0.8, 0.2]}}, "must be below"),
        ({"mode": "grid", "samples": 4, "parameters": {"contact.friction": [0.2]}}, "only apply to mode 'lhs'"),
    ],
)
def test_lhs_shape_errors(sweep: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _plan(sweep)


# ---------------------------------------------------------------- stable IDs
def test_ids_stable_and_distinct() -> None:
    sweep = {"mode": "grid", "parameters": {"contact.friction": [0.3, 0.5], "bed.seed": [1, 2]}}
    a, b = _plan(sweep), _plan(copy.deepcopy(sweep))
    assert [c.case_id for c in a.cases] == [c.case_id for c in b.cases]
    assert len({c.case_id for c in a.cases}) == 4


def test_id_ignores_key_order_and_sweep() -> None:
    """Same resolved study -> same ID, whatever the key order or the sweep that made it."""
    swept = _plan({"mode": "list", "parameters": {"contact.friction": [0.3]}}).cases[0]
    plain = copy.deepcopy(BASE)
    plain["contact"] = {"friction": 0.3}
    reordered = dict(reversed(list(plain.items())))
    reordered["bed"] = dict(reversed(list(plain["bed"].items())))
    assert case_id(study_from_dict(plain)) == swept.case_id
    assert case_id(study_from_dict(reordered)) == swept.case_id
    other = copy.deepcopy(plain)
    other["contact"]["friction"] = 0.31
    assert case_id(study_from_dict(other)) != swept.case_id


# ---------------------------------------------------------------- errors
def test_unknown_field_is_clear() -> None:
    with pytest.raises(ConfigError) as err:
        _plan({"mode": "list", "parameters": {"contact.frictoin": [0.3]}})
    msg = str(err.value)
    assert "'contact.frictoin' is not a field of the study" in msg
    assert "did you mean 'contact.friction'" in msg
    with pytest.raises(ConfigError, match="'nosuch' is not a field of the study"):
        _plan({"mode": "list", "parameters": {"nosuch": [1]}})
    with pytest.raises(ConfigError, match="gravity has no sub-fields"):
        _plan({"mode": "list", "parameters": {"gravity.x": [1]}})


def test_unknown_sweep_key_and_mode() -> None:
    with pytest.raises(ConfigError, match=r"sweep\.valuez: unknown key"):
        _plan({"mode": "grid", "parameters": {"contact.friction": [0.3]}, "valuez": 1})
    with pytest.raises(ConfigError, match=r"sweep\.mode"):
        _plan({"mode": "random", "parameters": {"contact.friction": [0.3]}})


@pytest.mark.parametrize(
    "sweep, message",
    [
        ({}, r"\[sweep\] is empty"),
        ({"mode": "grid"}, r"sweep\.parameters: missing"),
        ({"mode": "grid", "parameters": {}}, "no parameters"),
        ({"mode": "grid", "parameters": {"contact.friction": []}}, "list of values is empty"),
        ({"mode": "grid", "parameters": {"contact.friction": 0.3}}, "expected a list"),
    ],
)
def test_empty_sweep_is_clear(sweep: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _plan(sweep)


def test_out_of_range_value_names_case_and_field() -> None:
    with pytest.raises(ConfigError) as err:
        _plan({"mode": "grid", "parameters": {"gravity": ["earth"], "contact.friction": [0.5, 3.0]}})
    msg = str(err.value)
    assert "sweep case 1 (gravity='earth', contact.friction=3.0)" in msg
    assert "contact.friction" in msg and "<= 2" in msg
    assert "case 0" not in msg


def test_invalid_combination_is_caught() -> None:
    """Re-validation as a whole study catches cross-field rules, not only ranges."""
    with pytest.raises(ConfigError, match=r"(?s)sweep case 0 .*rolling_friction must be 0"):
        _plan({"mode": "list", "parameters": {"contact.rolling_model": ["off"]}})


def test_repeated_values_are_refused() -> None:
    with pytest.raises(ConfigError, match="same study as case 0"):
        _plan({"mode": "list", "parameters": {"contact.friction": [0.3, 0.3]}})


# ---------------------------------------------------------------- beds, study files, plan CLI
def test_non_fill_parameter_shares_one_bed() -> None:
    plan = _plan({"mode": "list", "parameters": {"engine.walltime_s": [3600.0, 7200.0, 10800.0]}})
    assert len(plan.cases) == 3 and len(plan.beds()) == 1
    assert len({fill_key(c.study) for c in plan.cases}) == 1


def test_shipped_sweep_studies_plan() -> None:
    plan = load_sweep(STUDIES / "sweep_friction_gravity.toml")
    assert plan.spec is not None and plan.spec.mode == "grid"
    assert len(plan.cases) == 6 and len(plan.beds()) == 6
    assert {(c.study.contact.friction, c.study.gravity) for c in plan.cases} == set(
        itertools.product([0.3, 0.7], ["earth", "mars", "moon"]))
    assert all(c.study.steps == ("fill", "wheel") for c in plan.cases)
    tiny = load_sweep(STUDIES / "sweep_tiny.toml")
    assert len(tiny.cases) == 4


def test_plan_cli(capsys: pytest.CaptureFixture[str]) -> None:
    path = STUDIES / "sweep_tiny.toml"
    assert main(["plan", str(path)]) == 0
    out = capsys.readouterr().out
    plan = load_sweep(path)
    assert "4 case(s), 4 shared bed(s)" in out
    header = next(line for line in out.splitlines() if line.startswith("#"))
    assert "contact.friction" in header and "gravity" in header
    for c in plan.cases:
        row = next(line for line in out.splitlines() if c.case_id in line and not line.startswith(" "))
        assert f"{c.params['contact.friction']}" in row and c.params["gravity"] in row and c.fill_key in row
        assert f"  {c.fill_key}: 1 case(s): {c.case_id}" in out


def test_plan_cli_bad_sweep_exit_code(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[sweep]\nmode = "grid"\n[sweep.parameters]\n"contact.frictoin" = [0.3]\n')
    assert main(["plan", str(bad)]) == 2
    assert "contact.frictoin" in capsys.readouterr().err
