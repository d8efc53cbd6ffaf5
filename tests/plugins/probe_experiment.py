"""A test experiment registered by the test session (tests/test_experiments.py), to show that an
experiment that is not shipped runs through the same registry, runner, executor and results
paths as the real ones. It reads the bed restart, lets it rest under gravity for a short time
and reports the grain count before and after (mass conservation) and the kinetic energy."""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from regomech.study.models import Study
from regomech.experiments.decks import common_context
from regomech.engine.liggghts import Engine, ProgressCallback
from regomech.errors import EngineError
from regomech.experiments.fill import RESTART_NAME, link_bed_restart, load_bed
from regomech.engine.render import RenderedDeck, render_template
from regomech.util import write_json_atomic

HERE = Path(__file__).resolve().parent
REST_S = 0.02


def plan(study: Study, ranks: int) -> tuple[RenderedDeck, int]:
    ctx = common_context(study, ranks, "fill")
    steps = max(1, int(round(REST_S / ctx["dt_s"])))
    ctx.update({"bed_restart": RESTART_NAME, "rest_steps": steps})
    return render_template("probe.in.j2", ctx, deck_name="probe.in", extra_dirs=[HERE]), steps


def _write(study: Study, out_dir: Path, ranks: int, bed_dir: Path) -> tuple[Path, int]:
    deck, steps = plan(study, ranks)
    run_dir = Path(out_dir) / "probe"
    run_dir.mkdir(parents=True, exist_ok=True)
    link_bed_restart(run_dir, bed_dir)
    return deck.write(run_dir), steps


def render(study: Study, out_dir: Path, ranks: int, bed_dir: Path) -> list[Path]:
    return [_write(study, out_dir, ranks, bed_dir)[0]]


def run(study: Study, out_dir: Path, engine: Engine, progress: ProgressCallback | None, bed_dir: Path) -> dict[str, Any]:
    bed = load_bed(bed_dir)
    deck, steps = _write(study, out_dir, engine.ranks, bed_dir)
    result = engine.run(deck, total_steps=steps, progress=progress, inputs={"step": "probe"})
    text = result.screen.read_text(errors="replace")
    found = re.findall(r"^PROBE (\w+) n (\d+) ke (\S+)", text, flags=re.M)
    if len(found) != 2:
        raise EngineError(f"{result.screen}: expected two PROBE lines, found {len(found)}")
    summary = {"n_before": int(found[0][1]), "n_after": int(found[1][1]), "ke_after_J": float(found[1][2]),
               "n_bed": int(bed["n_grains"]), "rest_s": REST_S}
    write_json_atomic(Path(out_dir) / "probe" / "summary.json", summary)
    return summary
