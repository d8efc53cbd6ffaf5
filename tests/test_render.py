"""Deck rendering: strict templates, checked values, no command injection."""
from __future__ import annotations

from pathlib import Path

import pytest

from regomech.study.load import load_study
from regomech.errors import RenderError
from regomech.experiments.fill import plan_fill
from regomech.engine.render import make_environment, render_template

from conftest import STUDIES


def test_fill_deck_has_full_precision_numbers() -> None:
    study = load_study(STUDIES / "quickstart.toml")
    deck = plan_fill(study).deck
    assert f"timestep   {study.dt_s('fill')!r}" in deck.text
    assert "insert/pack" in deck.text and "write_restart bed.restart" in deck.text
    assert len(deck.sha256) == 64


@pytest.mark.parametrize(
    "template,value",
    [
        ("{{ v|path }}", "bed.restart\nshell rm -rf /"),
        ("{{ v|path }}", "a b"),
        ("{{ v|path }}", "../../etc/passwd"),
        ("{{ v|path }}", "x${y}"),
        ("{{ v|ident }}", "id; shell ls"),
        ("{{ v|word }}", "hertz & shell"),
        ("{{ v|num }}", "1.0 shell"),
        ("{{ v|num }}", float("nan")),
        ("{{ v|int }}", 1.5),
        ("{{ v }}", "raw string"),
        ("{{ v }}", 3.0),
    ],
)
def test_unsafe_values_refused(template: str, value: object) -> None:
    env = make_environment()
    with pytest.raises(RenderError):
        env.from_string(template).render(v=value)


def test_missing_value_fails_loudly(tmp_path: Path) -> None:
    with pytest.raises(RenderError, match="missing value"):
        render_template("fill.in.j2", {"deck_title": "fill"})


def test_layer_name_cannot_inject() -> None:
    from regomech.study.load import study_from_dict
    from regomech.errors import ConfigError

    with pytest.raises(ConfigError, match="bed.layers.0.name"):
        study_from_dict(
            {"bed": {"fill_height_m": 0.04, "layers": [{"name": "x\nshell touch /tmp/pwned", "thickness_m": 0.04}]}}
        )


def test_markers_round_trip_through_the_deck_environment() -> None:
    """Every protocol marker renders through the strict environment and parses back by the same object."""
    from regomech.engine.markers import MARKERS
    from regomech.engine.render import make_environment

    env = make_environment()
    for name, marker in MARKERS.items():
        text = env.from_string("{{ markers[name].render(tag='soil', threshold=1e-6) }}").render(name=name)
        assert text.split()[0] == marker.word
        # as the engine prints it: each expression replaced by a number
        printed = " ".join([marker.word, *(f"{k} 1.5" for k, _ in marker.fields)])
        parsed = marker.parse(printed)
        assert parsed is not None and set(parsed) == {k for k, _ in marker.fields}
        assert marker.parse("OTHER step 1") is None


def test_marker_missing_field_is_a_parse_error() -> None:
    from regomech.engine.markers import MARKERS
    from regomech.errors import ParseError

    with pytest.raises(ParseError, match="lacks"):
        MARKERS["consolidated"].parse("CONSOLIDATED step 10 H0 0.1")


def test_marker_value_is_checked() -> None:
    from regomech.engine.markers import MARKERS

    with pytest.raises(RenderError):
        MARKERS["settled"].render(tag="soil; shell rm -rf /")
