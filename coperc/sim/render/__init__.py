"""RGB camera images of a world frame, as one connected vehicle's rig sees it.

Two kinds of geometry, both exact for a pinhole camera:

* `ground`: the flat ground (z = 0), whose vehicle-frame point under every pixel is fixed per
  rig, textured from a clipmap of cached windows (`ground_texture`) that depends on the frame
  alone, never on what was rendered before.
* `boxes`: vehicles and buildings, ray cast inside each box's projected screen rectangle; the
  nearest hit wins, so whatever a building or a vehicle hides is absent from the image and from
  `RenderedViews.vehicle_ids`.

Appearance (materials, lighting, haze, rain, sensor noise) is kept apart from the geometry, in
`looks`, `ground_texture` and `shading`; `renderer` composes them. All randomness is seeded by
the renderer's seed, the frame index and the vehicle id, so a dataset export is reproducible.
"""

from coperc.sim.render.renderer import (
    BUILDING,
    LANE,
    OTHER,
    PIXEL_CLASSES,
    ROAD,
    VEHICLE,
    RenderedViews,
    Renderer,
)

__all__ = ["BUILDING", "LANE", "OTHER", "PIXEL_CLASSES", "ROAD", "VEHICLE", "RenderedViews", "Renderer"]
