"""Simulated multi-traversal world: a procedural street loop driven under many conditions.

Entry points (import them from their modules; this package imports nothing heavy):

- :func:`app.sim.presets.simulate_bundle` and ``SIM_PRESETS`` (``paper``, ``demo``,
  ``tiny``): write a whole map bundle through :mod:`app.storage.bundle`.
- :func:`app.sim.corruptions.choose_segments`, :func:`~app.sim.corruptions.corrupt_frames`
  (the paper's blur-80 and salt-and-pepper-0.5 corruptions).
- :func:`app.sim.contact.contact_sheet`: one place under every condition, as a PNG.
- :func:`app.sim.traversal.render_pose` with :func:`app.sim.world.build_world`: any
  frame at any pose, e.g. for tests.

Pipeline: ``route`` (filleted polygon) -> ``layout`` (what stands where) -> ``world``
(textures in one atlas, ground raster) -> ``render`` + ``texmap`` (2.5-D column ray
casting into a geometry buffer) -> ``conditions`` + ``effects`` (light, weather,
sensor) -> JPEG. ``trajectory`` and ``movers`` make each traversal's motion and
occluders. Everything random is seeded by (seed, purpose, index), so frames are pure
functions of their inputs and can be rendered in any process, in any order.
"""
