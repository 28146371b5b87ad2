"""Install the built zip into a fresh user repository and enable it (the way a user does)."""
import os
import sys

import bpy

zip_path = sys.argv[-1]
r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
assert r == {"FINISHED"}, r
import addon_utils  # noqa: E402

name = "bl_ext.user_default.cape_clothing"
enabled = {m.__name__ for m in addon_utils.modules() if addon_utils.check(m.__name__)[1]}
assert name in enabled, sorted(enabled)
assert getattr(bpy.types, "CAPE_OT_bake", None) is not None
assert getattr(bpy.types, "CAPE_PT_main", None) is not None and bpy.types.CAPE_PT_main.bl_category == "CAPE"
user = os.environ["BLENDER_USER_RESOURCES"]
mod = sys.modules[name]
root = os.path.dirname(mod.__file__)
assert os.path.realpath(root).startswith(os.path.realpath(user)), root
# the default bundle came along, and the linux wheel of onnxruntime was unpacked for this platform
assert os.path.isfile(os.path.join(root, "models", "cape-anny-default", "bundle.json"))
site = [os.path.join(d, "onnxruntime") for d, subdirs, _ in os.walk(user)
        if d.endswith("site-packages") and os.path.isfile(os.path.join(d, "onnxruntime", "__init__.py"))]
assert site, "onnxruntime wheel not unpacked into the extension's site-packages"
bpy.ops.wm.save_userpref()
print("INSTALLED", root, site[0])
