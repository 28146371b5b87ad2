"""Training data: one packed layout (:mod:`.layout`) for every source (synthetic garments on
the open body, Blender cloth simulation, the public CAPE dataset for licensed users)."""
