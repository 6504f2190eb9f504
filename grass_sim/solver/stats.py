"""StepStats: what one solver step touched (counts of cells, blades, generations)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class StepStats:
    """What a step touched."""

    cells: int = 0
    """Cells whose blades can reach a vehicle's root box."""
    contact_blades: int = 0
    """Blades tested for collision (-1: not counted, the resident step)."""
    active_blades: int = 0
    """Blades deformed or springing back (-1: not counted, the resident step)."""
    generations: int = 0
    """Propagation generations launched."""
