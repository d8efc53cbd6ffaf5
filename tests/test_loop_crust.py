"""The measured-data loop on a crusted bed (studies/measured/wheel_crust.toml), against the real engine.

Apart from tests/test_loop.py because it is the longest loop (about 10 min alone on 2 cores, its
contention's replicates included): as a file of its own it runs on another pytest-xdist worker
beside the other loops instead of after them. Its cache is its own; the base runs it shares with
test_loop.py's wheel loops (the reference and the star design) run once more here.
"""
from __future__ import annotations

from typing import Any

import pytest

from regomech.calibration.evaluator import Evaluator
from loop_cases import added, confounded_or_added, round1, run_case, truth


@pytest.fixture(scope="module")
def evaluator(tmp_path_factory: pytest.TempPathFactory, engine: Any) -> Evaluator:
    return Evaluator(tmp_path_factory.mktemp("loopcache"), jobs=2)


@pytest.fixture(scope="module")
def crust(evaluator: Evaluator, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return run_case("wheel_crust", "base_wheel.toml", tmp_path_factory.mktemp("crust"), evaluator,
                    ["crust", "cohesion", "rig_friction_torque"])


@pytest.mark.engine
@pytest.mark.slow
@pytest.mark.timeout(1800)  # its fixture runs the loop with the contention's replicates: 10 min alone on 2 cores
def test_crust_is_named_or_said_confounded(crust: dict[str, Any]) -> None:
    """A cohesive crust (top 2 cm) changes torque and sinkage; a rig torque is a constant offset of the
    torque alone. The loop names the crust, or says confounded naming the crust and adds neither.
    A crusted bed's torque scatters between bed seeds 5-12 x more than the plain bed's
    (bench/crust_noise.py): the three pass under the plain bed's scatter, so round 1 scores each under
    its own (regomech.calibration.contention), and what is added comes with intervals that hold the truth."""
    assert "rig_friction_torque" not in added(crust)
    rec = round1(crust).get("contention")
    assert rec and {"crust", "rig_friction_torque"} <= set(rec["contenders"]) and rec["replicate_runs"] > 0
    if confounded_or_added(crust, "crust", ("cohesion", "rig_friction_torque")):
        return
    t = truth("wheel_crust")
    own = {c["name"]: c for c in round1(crust)["candidates"]}
    assert own["crust"]["own_scatter"]["realisations"] >= 2
    for key, value in [("contact.friction", t["free"]["contact.friction"]),
                       *((f"crust:{k}", float(v)) for k, v in t["effects"]["crust"].items())]:
        u = crust["uncertainties"][key]
        lo, hi = u["interval"] if u.get("interval") else u["range"]
        assert lo <= value <= hi, (key, u)
    assert crust["final_error"] <= 0.5 * crust["baseline_error"]
