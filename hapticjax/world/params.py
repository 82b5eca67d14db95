"""SimParams: every simulation constant that changes the glance table's content (it is hashed into the
cache key), in one frozen dataclass."""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class SimParams:
    timestep: float = 0.005        # s; 0.5 mm of descent per step at `speed` (>= 2 steps per contact timeconst)
    speed: float = 0.1             # m/s, constant lowering speed of the mocap target
    taxels: int = 16               # taxels per side (Myrmex: 16 x 16)
    pitch: float = 0.005           # m between taxel centres: 8 cm pad
    pad_half_thickness: float = 0.005
    skin: float = 0.003            # m, compliant layer thickness L (= the pad's contact margin)
    threshold: float = 8.0         # summed pressure (taxel units) that ends a glance
    block_lag: float = 0.005       # m the pad may lag its target before the glance counts as blocked
    # composite set: heights of the skin surface at the start and at the lower limit
    z_start: float = 0.045         # 5 mm above the tallest feature (4 cm)
    z_limit: float = 0.010         # 5 mm below the lowest feature top (1.5 cm), 1 cm above the base
    extent: float = 0.15           # exploration area x, y in [-extent, extent]
    # HAM set: glance line offset x in [-ham_x, ham_x], tilt phi about y in [-ham_phi, ham_phi]
    ham_x: float = 0.04
    ham_phi_deg: float = 90.0
    ham_start: float = 0.06        # skin distance from the pivot along the pad normal at the start
    ham_limit: float = -0.03       # ... and at the lower limit (past the pivot: a miss)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(v):
                raise ValueError(f"SimParams.{f.name} must be finite, got {v}")
        if self.z_start <= self.z_limit or self.ham_start <= self.ham_limit:
            raise ValueError("SimParams: the start must lie above the lower limit")
        if self.timestep <= 0 or self.speed <= 0 or self.skin <= 0 or self.threshold <= 0:
            raise ValueError("SimParams: timestep, speed, skin and threshold must be positive")

    @property
    def half_width(self) -> float:
        return self.taxels * self.pitch / 2.0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)
