"""Bake CAPE clothing for an animated body, headless.

    blender -b scene.blend --python-exit-code 1 -P scripts/bake_anim.py -- [options]
    python scripts/bake_anim.py [options]          (with the bpy module)

Options (``--help`` lists them too):
    --blend PATH        open this .blend first (the python form's way to give a scene)
    --demo              build a demo scene instead: the default body with a built-in motion
    --object NAME       mesh to dress (default: the active mesh, else the only rigged mesh)
    --bundle DIR        model bundle folder (default: the add-on's)
    --outfit NAME       outfit type, e.g. longlong (default: the object's setting)
    --seed N            style seed (z ~ N(0, I) from it)
    --strength X        displacement scale (default 1)
    --dynamics X        how much the clothing follows the motion, 0 to 2 (0: the pose-only
                        model; default: the object's setting, 1 for a new one); for models
                        with a motion input
    --allow-inside      keep the inward part of the displacements (default: removed, no cloth inside the body)
    --frames A-B        frame range, negative frames too (-10-20) (default: the scene's)
    --bone-map FILE     bone map as JSON {bundle joint: armature bone} (default: detected)
    --alembic PATH      write the dressed object over the range to Alembic
    --usd PATH          write it to USD too (.usd/.usdc/.usda: one time sample per frame)
    --save PATH         save the .blend (bake and settings included)
    --materials         split the mesh into skin, top and bottom (vertex groups, material slots)
    --refit             fit the bundle's body to the mesh again (a mesh of another topology is
                        fitted once automatically; the fit is stored on the mesh)
    --pose-file PATH    key an SMPL-style pose sequence (.npz: poses, trans, mocap_framerate)
                        on the mesh's armature first (the bake range becomes its frames)

Prints progress; exits non-zero with a one-line reason on any error. Uses the installed
extension when it is enabled, else the add-on from this checkout.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cape_cli import Fail, addon_module, ensure_addon, op, run_main, script_log  # noqa: E402

log = script_log("bake_anim")


#: the largest style seed (a 32-bit property)
MAX_SEED = 2 ** 31 - 1


def parse(argv):
    ap = argparse.ArgumentParser(prog="bake_anim.py", description="Bake CAPE clothing for an animated body")
    ap.add_argument("--blend", metavar="PATH", help="open this .blend first (the python form's way to give a scene)")
    ap.add_argument("--demo", action="store_true", help="build a demo scene: the default body with a built-in motion")
    ap.add_argument("--object", metavar="NAME", help="mesh to dress (default: the active mesh, else the only rigged mesh)")
    ap.add_argument("--bundle", metavar="DIR", help="model bundle folder (default: the add-on's)")
    ap.add_argument("--outfit", metavar="NAME", help="outfit type, e.g. longlong (default: the object's setting)")
    ap.add_argument("--seed", type=int, help=f"style seed, 0 to {MAX_SEED} (z ~ N(0, I) from it)")
    ap.add_argument("--strength", type=float, help="displacement scale, 0 to 10 (default 1)")
    ap.add_argument("--dynamics", type=float, help="how much the clothing follows the motion, 0 to 2 (default: the object's, 1)")
    ap.add_argument("--allow-inside", action="store_true", help="keep the inward part of the displacements (default: removed)")
    ap.add_argument("--frames", metavar="A-B", help="frame range, e.g. 1-120 or -10-20 (default: the scene's)")
    ap.add_argument("--bone-map", metavar="FILE.json", help="bone map {joint: bone} (default: detected from bone names)")
    ap.add_argument("--alembic", metavar="PATH", help="write the dressed object over the range to Alembic")
    ap.add_argument("--usd", metavar="PATH", help="write the dressed object over the range to USD (.usd, .usdc, .usda)")
    ap.add_argument("--save", metavar="PATH", help="save the .blend (bake and settings included)")
    ap.add_argument("--refit", action="store_true", help="fit the bundle's body to the mesh again")
    ap.add_argument("--materials", action="store_true",
                    help="split the mesh into skin, top and bottom (vertex groups CAPE_top/CAPE_bottom, material slots)")
    ap.add_argument("--pose-file", metavar="PATH", help="key an SMPL-style pose sequence (.npz) on the armature first")
    ap.add_argument("--demo-frames", type=int, default=120, help=argparse.SUPPRESS)
    # "--frames -10-20": a value that starts with a dash is a value here, not an option
    argv = list(argv)
    for i, tok in enumerate(argv[:-1]):
        if tok == "--frames" and argv[i + 1][:2].lstrip("-")[:1].isdigit():
            argv[i:i + 2] = [f"--frames={argv[i + 1]}"]
            break
    return ap.parse_args(argv)


def build_demo(bpy, n_frames: int, bundle_dir: str | None):
    """An empty scene with the default body walking, raising its arms and squatting."""
    return addon_module(bpy, "blender.io.body").demo_scene(bpy.context, n_frames, bundle_dir or "")[0]


def find_object(bpy, name):
    if name:
        obj = bpy.data.objects.get(name)
        if obj is None:
            raise Fail(f"no object named {name!r} in the scene")
        if obj.type != "MESH":
            raise Fail(f"--object {name!r} is {'an' if obj.type[0] in 'AEIOU' else 'a'} {obj.type.lower()}, not a mesh: name the body mesh")
        return obj
    obj = bpy.context.view_layer.objects.active
    if obj is not None and obj.type == "MESH":
        return obj
    rigged = [o for o in bpy.context.scene.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
    if len(rigged) == 1:
        return rigged[0]
    raise Fail(f"say which mesh to dress with --object ({len(rigged)} rigged meshes in the scene)")


def parse_frames(text, scn, max_frame: int):
    """(start, end) of ``--frames A-B`` (the scene's range without it), within ±``max_frame``."""
    if not text:
        return scn.frame_start, scn.frame_end
    try:
        a, b = text.split("-", 1) if not text.startswith("-") else ("-" + text[1:].split("-", 1)[0], text[1:].split("-", 1)[1])
        a, b = int(a), int(b)
    except (ValueError, IndexError):
        raise Fail(f"--frames must look like A-B (e.g. 1-120), got {text!r}") from None
    if not (-max_frame <= a <= max_frame and -max_frame <= b <= max_frame):
        raise Fail(f"--frames {text}: Blender's frames run from {-max_frame} to {max_frame}")
    return a, b


def check_outputs(a, why_not_writable) -> None:
    """Refuse outputs that would overwrite an input or each other, or that cannot be written
    (``why_not_writable``: :func:`cape_addon.core.atomic.why_not_writable`), before anything
    is baked."""
    same = lambda x, y: x and y and os.path.abspath(x) == os.path.abspath(y)  # noqa: E731
    outs = [(o, getattr(a, o)) for o in ("alembic", "usd", "save") if getattr(a, o)]
    for i, (o1, p1) in enumerate(outs):
        for o2, p2 in outs[i + 1:]:
            if same(p1, p2):
                raise Fail(f"--{o1} and --{o2} are the same file ({p1}): one would replace the other")
    if a.usd and os.path.splitext(a.usd)[1].lower() not in (".usd", ".usdc", ".usda"):
        raise Fail(f"--usd {a.usd}: give a .usd, .usdc or .usda file")
    for opt in ("alembic", "usd", "save"):
        p = getattr(a, opt)
        why = why_not_writable(p) if p else None
        if why:
            raise Fail(f"--{opt} {p}: {why}; nothing was baked")
    if same(a.save, a.blend):
        log.warning(f"--save overwrites the input file {a.blend}")


def set_bone_map_file(bpy, obj, path: str) -> None:
    """The object's bone map from a JSON file {bundle joint: armature bone}, checked against
    the bundle's joints and the armature's bones; joints it leaves out are detected."""
    import json

    dresser, state = addon_module(bpy, "blender.io.dresser"), addon_module(bpy, "blender.io.state")
    try:
        with open(path, encoding="utf-8") as fh:
            mapping = json.load(fh)
    except (OSError, ValueError) as exc:
        raise Fail(f"--bone-map {path}: not a readable JSON file ({exc.__class__.__name__.lower()}: {exc})") from None
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise Fail(f"--bone-map {path}: must hold an object {{joint name: bone name}}")
    bundle = state.bundle_for(obj, networks=False)
    joints = addon_module(bpy, "core.bonemap").required_joints(bundle.condition_joints)
    unknown = sorted(set(mapping) - set(joints))
    if unknown:
        raise Fail(f"--bone-map {path}: {unknown} are not joints of the bundle (joints: {', '.join(joints)})")
    arm = addon_module(bpy, "blender.io.scene").armature_of(obj)
    absent = sorted(b for b in mapping.values() if b not in arm.data.bones)
    if absent:
        raise Fail(f"--bone-map {path}: bones {absent} are not in the armature {arm.name}")
    dresser.detect_bone_map(obj, overwrite=True)  # the joints the file leaves out: detected from bone names
    dresser.set_bone_map(obj.cape, {**dresser.bone_map_dict(obj.cape), **mapping}, joints)


def open_scene(bpy, a):
    """The scene to bake: the --blend file, or the demo scene; returns the mesh to dress."""
    if a.blend:
        if not os.path.isfile(a.blend):
            raise Fail(f"--blend: no such file {a.blend}")
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(a.blend))
    where = ensure_addon()
    check_outputs(a, addon_module(bpy, "core.atomic").why_not_writable)
    log.info(f"CAPE add-on from {where}")
    if a.bundle and not os.path.isdir(a.bundle):
        raise Fail(f"--bundle: no such folder {a.bundle}")
    if a.demo:
        obj = build_demo(bpy, a.demo_frames, os.path.abspath(a.bundle) if a.bundle else None)
        log.info(f"demo scene: {obj.name}, frames {bpy.context.scene.frame_start}-{bpy.context.scene.frame_end}")
    if not a.demo or a.object:
        obj = find_object(bpy, a.object)
    bpy.context.view_layer.objects.active = obj
    return obj


def apply_settings(bpy, obj, a) -> None:
    """The command line's settings on the object's CAPE settings (what the panel sets), with
    the panel's own limits."""
    s = obj.cape
    if a.bundle:
        s.bundle_path = os.path.abspath(a.bundle)
    if a.outfit is not None:
        if not a.outfit.strip():
            raise Fail("--outfit is empty: give one of the bundle's outfit types (or leave --outfit out)")
        try:
            s.outfit = a.outfit
        except TypeError:
            try:
                names = addon_module(bpy, "blender.io.state").bundle_for(obj).outfits
            except Exception as exc:  # the bundle itself does not load
                raise Fail(str(exc)) from None
            raise Fail(f"--outfit {a.outfit!r} is not one of the bundle's outfits {names}") from None
    if a.seed is not None:
        if not 0 <= a.seed <= MAX_SEED:
            raise Fail(f"--seed must be from 0 to {MAX_SEED}, got {a.seed}")
        s.seed = a.seed
    if a.bone_map:
        set_bone_map_file(bpy, obj, a.bone_map)
    dressing = addon_module(bpy, "core.dressing")
    for name, check in (("strength", dressing.check_strength), ("dynamics", dressing.check_dynamics)):
        if getattr(a, name) is not None:
            try:
                setattr(s, name, check(getattr(a, name)))  # the panel's own limits
            except dressing.DressError as exc:
                raise Fail(f"--{exc}") from None
    if a.allow_inside:
        s.keep_outside = False


def prepare(bpy, obj, a, bundle) -> None:
    """What the artist does before baking, through the same operators: Fit to Mesh where the
    mesh needs a fit (or --refit), Import Pose File on the armature (--pose-file)."""
    fitting = addon_module(bpy, "blender.io.fitting")
    if fitting.same_topology(obj, bundle):
        if a.refit:  # a shot list may ask it of every shot: not an error
            log.warning(f"--refit: {obj.name} has the bundle body's own topology: no fit needed")
    elif a.refit or fitting.needs_fit(obj, bundle):
        log.info(f"fitting the bundle's body to {obj.name} ({len(obj.data.vertices)} vertices)")
        op(bpy.ops.cape.fit)
    if not a.pose_file:
        return
    arm = obj.find_armature() or next((m.object for m in obj.modifiers if m.type == "ARMATURE" and m.object), None)
    if arm is None:
        raise Fail(f"{obj.name} has no armature to key the pose file on")
    scn = bpy.context.scene
    was = scn.frame_start, scn.frame_end
    # with the mesh active (as it is here), Import Pose File keys its armature through the mesh's
    # bone map (--bone-map) and reads the mesh's bundle (--bundle)
    op(bpy.ops.cape.import_pose, filepath=os.path.abspath(a.pose_file), frame_start=scn.frame_start,
       scene_range=not a.frames)  # the scene plays the motion, unless --frames says which frames
    if not a.frames and was != (scn.frame_start, scn.frame_end):
        log.info(f"frames {scn.frame_start}-{scn.frame_end}: the pose file's motion (the scene had "
                 f"{was[0]}-{was[1]}; --frames A-B bakes others)")


def write_outputs(bpy, a) -> None:
    """--alembic, --usd (the Export operators) and --save (a copy of the session's file)."""
    for opt, export in (("alembic", bpy.ops.cape.export_alembic), ("usd", bpy.ops.cape.export_usd)):
        path = getattr(a, opt)
        if path:
            os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
            op(export, filepath=os.path.abspath(path))
            log.info(f"wrote {os.path.abspath(path)}")
    if a.save:
        os.makedirs(os.path.dirname(os.path.abspath(a.save)) or ".", exist_ok=True)
        replaced = addon_module(bpy, "core.atomic").replaced
        tmp = ""
        try:
            with replaced(os.path.abspath(a.save), ".blend file") as tmp:
                bpy.ops.wm.save_as_mainfile(filepath=tmp, copy=True)  # a copy: the session keeps its own path
        except (OSError, RuntimeError) as exc:
            why = str(exc).strip().splitlines()[0].removeprefix("Error: ").replace(tmp + "@", "it").replace(tmp, "it")
            raise Fail(f"--save {a.save}: could not write the .blend file ({why})") from None
        log.info(f"saved {os.path.abspath(a.save)}")


def main(argv) -> int:
    """The artist's path, operator by operator: open, set, fit and pose, (Dress for
    --materials), Bake, export, save."""
    a = parse(argv)
    t0 = time.perf_counter()
    import bpy

    obj = open_scene(bpy, a)
    apply_settings(bpy, obj, a)
    bundle = addon_module(bpy, "blender.io.state").bundle_for(obj, networks=False)
    prepare(bpy, obj, a, bundle)
    start, end = parse_frames(a.frames, bpy.context.scene, addon_module(bpy, "core.dressing").MAX_FRAME)
    s = obj.cape
    dyn = f", dynamics {s.dynamics:g}" if bundle.motion is not None else ""
    if a.materials:  # Dress splits the garments into materials (the bake then replaces its preview key)
        op(bpy.ops.cape.dress)
        log.info(f"garments as materials: {', '.join(m.name for m in obj.data.materials if m)}")
    log.info(f"baking {obj.name} frames {start}-{end}, outfit {s.outfit}, seed {s.seed}{dyn}")
    op(bpy.ops.cape.bake, frame_start=start, frame_end=end)
    write_outputs(bpy, a)
    log.info(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    run_main(main, "bake_anim")
