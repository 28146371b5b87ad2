"""CAPE Clothing: generated, pose-dependent clothing for rigged human bodies.

Blender extension entry point. The pure core (``core/``: bundles, body model, pose features,
decoding) has no bpy; the Blender layer (``blender/``) holds the reading and writing of Blender
data (``io/``), the live preview (``preview/``), the bake (``bake/``) and the interface (``ui/``).
"""


def register():
    from . import blender

    blender.register()


def unregister():
    from . import blender

    blender.unregister()
