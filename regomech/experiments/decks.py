"""Context shared by every step deck: header, contact model, materials, walls, gravity.

A restart fixes the contact model and the wall fix IDs, so every deck that runs
on one bed gets these pieces from here, computed once from the study.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from regomech import __version__
from regomech.study.models import Study
from regomech.errors import ConfigError
from regomech.experiments.materials import MaterialTables, material_tables, processor_grid


def gran_model_words(mat: MaterialTables) -> list[str]:
    """The ``model ...`` keywords of pair gran and wall/gran.

    SJKR cohesion uses ``tangential_reduce on``: the Coulomb limit then uses the
    contact (not the cohesive) normal force, which gives the Mohr-Coulomb
    intercept one expects of a cohesive soil rather than an apparent friction
    increase (field notes, LIGGGHTS 3.8).
    """
    words = ["model", "hertz", "tangential", "history"]
    if mat.cohesion:
        words += ["cohesion", "sjkr"]
    if mat.rolling_model != "off":
        words += ["rolling_friction", mat.rolling_model]
    if mat.cohesion:
        words += ["tangential_reduce", "on"]
    return words


MODEL_SETTINGS = frozenset({"tangential_reduce"})


def split_model_settings(words: list[str]) -> tuple[list[str], list[str]]:
    """Split ``model ...`` words into the model part and its ``key value`` settings:
    LIGGGHTS 3.8's wall/gran rejects settings such as ``tangential_reduce on`` before the
    geometry keywords (pair gran accepts them inline), so wall decks put them last."""
    model: list[str] = []
    settings: list[str] = []
    it = iter(words)
    for w in it:
        if w in MODEL_SETTINGS:
            settings += [w, next(it)]
        else:
            model.append(w)
    return model, settings


@dataclass(frozen=True)
class BoxGeometry:
    """The bed box: x in [-L/2, L/2], y in [-W/2, W/2], floor at z = 0."""

    xlo: float
    xhi: float
    ylo: float
    yhi: float
    ztop: float
    margin_m: float

    @property
    def ins_xlo(self) -> float:
        return self.xlo + self.margin_m

    @property
    def ins_xhi(self) -> float:
        return self.xhi - self.margin_m

    @property
    def ins_ylo(self) -> float:
        return self.ylo + self.margin_m

    @property
    def ins_yhi(self) -> float:
        return self.yhi - self.margin_m


def bed_box(study: Study) -> BoxGeometry:
    b = study.bed
    rmax = max(g.max_radius_m() for g in study.layer_grains())
    return BoxGeometry(
        xlo=-b.length_m / 2, xhi=b.length_m / 2, ylo=-b.width_m / 2, yhi=b.width_m / 2,
        ztop=b.domain_height_m, margin_m=1.05 * rmax,
    )


#: Above this Young's modulus (Pa) LIGGGHTS needs ``hard_particles yes`` (fix property/global check).
HARD_PARTICLES_ABOVE_PA = 1e9


def neighbor_skin_m(study: Study) -> float:
    """Skin of half the smallest grain radius: builds stay rare, lists stay short."""
    return 0.5 * min(g.min_radius_m() for g in study.layer_grains())


def common_context(study: Study, ranks: int, deck_title: str) -> dict[str, Any]:
    """The shared deck context; ``deck_title`` is the experiment, whose stress sets the step."""
    if study.grains.shape.kind == "multisphere" and ranks > 1:
        raise ConfigError(
            f"grains.shape: multisphere clumps run on 1 MPI rank only in LIGGGHTS-PUBLIC "
            f"(correctness across sub-domains is unverified); got {ranks} ranks"
        )
    mat = material_tables(study)
    box = bed_box(study)
    return {
        "deck_title": deck_title,
        "regomech_version": __version__,
        "study_name": study.name,
        "proc_grid": processor_grid(ranks, box.xhi - box.xlo, box.yhi - box.ylo),
        "mat": mat,
        "gran_model": gran_model_words(mat),
        "wall_model": split_model_settings(gran_model_words(mat))[0],
        "wall_settings": split_model_settings(gran_model_words(mat))[1],
        "dt_s": study.dt_s(deck_title),
        "skin_m": neighbor_skin_m(study),
        "gravity_ms2": study.gravity_ms2,
        "box": box,
        "wall_group": "all",
        "thermo_every": study.output.thermo_every,
        "shape": {"kind": study.grains.shape.kind},
        # LIGGGHTS refuses youngsModulus > 1e9 in SI units unless told the grains are hard
        "hard_particles": max(mat.youngs_Pa) > HARD_PARTICLES_ABOVE_PA,
    }
