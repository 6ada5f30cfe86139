"""What a forward pass returns, whichever backend computed it."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ForwardOutput:
    """vertices B×N×3 (None from `forward_kinematics`), joints B×K×3 (posed,
    translated), transforms B×K×3×4 (skinning transforms G'_k = [R | t] with the rest
    pose removed; `trans` is not included). Arrays of the inputs' library."""

    vertices: object
    joints: object
    transforms: object
