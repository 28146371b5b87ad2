"""Blender data in and out: the data path's stages (``scene``, ``poses``: the armature and its
poses read; ``dresser``: the decoder's inputs and the offsets through the core; ``shapekeys``:
the keys written) and the rest of what the extension reads and writes (the fit, the garments'
materials, a new body and its motion, Clear and Encode, the bundle in use, error reports).

Imports the core and ``io`` only: never ``preview``, ``bake`` or ``ui``."""
