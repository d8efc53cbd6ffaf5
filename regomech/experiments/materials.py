"""Per-type material tables, seeds and domain decomposition for the decks.

Atom types: one per bed layer (1..n), then one for all walls, wheel and platens
(n+1). Mixed soil-soil pairs take the arithmetic mean of the two layers'
coefficients, except the cohesion of a pair listed in ``bed.pair_cohesion`` (e.g. a crust:
``"crust-crust"`` 3e5 J/m3, ``"crust-soil"`` 0); soil-wall pairs use ``contact.wall_friction``
and no cohesion (adhesion to the wheel is not modelled).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from regomech.study.soil import Contact
from regomech.study.models import Study


@dataclass(frozen=True)
class MaterialTables:
    """Flat tables in the order the LIGGGHTS ``property/global`` fixes expect."""

    n_types: int
    youngs_Pa: list[float]
    poisson: list[float]
    restitution: list[float]  # n_types x n_types, row major
    friction: list[float]
    rolling_friction: list[float]
    rolling_damping: list[float]
    cohesion_Jm3: list[float]
    rolling_model: str
    cohesion: bool
    rolling_stiffness_coeff: float = 1.0

    @property
    def wall_type(self) -> int:
        return self.n_types


def _pair_table(
    values: list[float], wall_values: list[float], wall_wall: float,
    pairs: dict[tuple[int, int], float] | None = None,
) -> list[float]:
    """Row-major n x n table (layers, then the wall type); ``pairs`` overrides soil-soil pairs (i, j)."""
    n = len(values) + 1
    pairs = pairs or {}
    out: list[float] = []
    for i in range(n):
        for j in range(n):
            if i < n - 1 and j < n - 1:
                out.append(pairs.get((i, j), 0.5 * (values[i] + values[j])))
            elif i == n - 1 and j == n - 1:
                out.append(wall_wall)
            else:
                out.append(wall_values[min(i, j)])
    return out


def material_tables(study: Study, friction_override: list[float] | None = None) -> MaterialTables:
    """Tables for the study's layers; ``friction_override`` replaces soil-soil friction per layer
    (used while pouring with ``fill_friction``)."""
    contacts: list[Contact] = study.layer_contacts()
    n = len(contacts) + 1
    mu = friction_override if friction_override is not None else [c.friction for c in contacts]
    base = study.contact
    coh_pairs = cohesion_pairs(study)
    cohesion = _pair_table([c.cohesion_energy_density_Jm3 for c in contacts], [0.0] * len(contacts), 0.0, coh_pairs)
    return MaterialTables(
        n_types=n,
        youngs_Pa=[base.youngs_modulus_Pa] * n,
        poisson=[base.poisson_ratio] * n,
        restitution=_pair_table([c.restitution for c in contacts], [c.restitution for c in contacts], base.restitution),
        friction=_pair_table(mu, [base.wall_friction] * len(contacts), 0.0),
        rolling_friction=_pair_table(
            [c.rolling_friction for c in contacts], [c.rolling_friction for c in contacts], 0.0
        ),
        rolling_damping=_pair_table(
            [base.rolling_viscous_damping] * len(contacts), [base.rolling_viscous_damping] * len(contacts), 0.0
        ),
        cohesion_Jm3=cohesion,
        rolling_model=base.rolling_model,
        rolling_stiffness_coeff=base.rolling_stiffness_coeff,
        cohesion=any(k > 0 for k in cohesion),
    )


def cohesion_pairs(study: Study) -> dict[tuple[int, int], float]:
    """``bed.pair_cohesion`` as 0-based (layer, layer) index pairs, both orders."""
    names = [layer.name for layer in study.bed.layers]
    out: dict[tuple[int, int], float] = {}
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            if i != j:
                v = study.bed.pair_cohesion_of(a, b)
                if v is not None:
                    out[(i, j)] = v
    return out


def _is_prime(n: int) -> bool:
    if n < 2:
        return False
    if n % 2 == 0:
        return n == 2
    f = 3
    while f * f <= n:
        if n % f == 0:
            return False
        f += 2
    return True


def seed_primes(seed: int, count: int) -> list[int]:
    """``count`` distinct primes > 10000 derived from ``seed`` (LIGGGHTS wants prime seeds)."""
    out: list[int] = []
    n = 10007 + (seed * 7919) % 10_000_000
    while len(out) < count:
        if _is_prime(n):
            out.append(n)
            n += 1000 + (seed % 97)
        n += 1
    return out


def processor_grid(ranks: int, lx: float, ly: float, lz: float = 0.0) -> tuple[int, int, int]:
    """Split ``ranks`` over x and y (never z: beds are shallow) to keep sub-domains square-ish."""
    best: tuple[float, tuple[int, int, int]] | None = None
    for px in range(1, ranks + 1):
        if ranks % px:
            continue
        py = ranks // px
        ax, ay = lx / px, ly / py
        score = max(ax, ay) / min(ax, ay)
        if best is None or score < best[0] - 1e-12:
            best = (score, (px, py, 1))
    assert best is not None
    return best[1]


def grain_mass_kg(radius_m: float, density_kgm3: float) -> float:
    return 4.0 / 3.0 * math.pi * radius_m**3 * density_kgm3
