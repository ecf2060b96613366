"""Line of sight: oriented boxes, the shadows they cast from the ego, and who is hidden.

Everything here is numpy over whole ``(agents, steps)`` arrays, with shapely 2's
vectorized functions where polygons are made (the shadows a sample stores). The
fraction rule's areas are integrated about the ego (``fraction.py``).
The union of a sample's shadows is built from their polar envelope (``union.py``).
"""

from occsim.geometry.boxes import box_corners, box_polygons, in_box, in_range, to_box_frame
from occsim.geometry.shadows import (
    VisibilityRule,
    hidden_fraction,
    hidden_mask,
    hidden_masks,
    in_shadow,
    parse_visibility,
    shadow_polygons,
)
from occsim.geometry.union import shadow_union

__all__ = [
    "VisibilityRule",
    "box_corners",
    "box_polygons",
    "hidden_fraction",
    "hidden_mask",
    "hidden_masks",
    "in_box",
    "in_range",
    "in_shadow",
    "parse_visibility",
    "shadow_polygons",
    "shadow_union",
    "to_box_frame",
]
