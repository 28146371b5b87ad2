"""Orchestration between Blender objects and the pure core: dressing, live preview, baking,
encoding, clearing, adding the default body."""
from __future__ import annotations

import hashlib
import json
import os
import time
import weakref
from contextlib import contextmanager

import bpy
import numpy as np

from ..core.atomic import replaced
from ..core.bonemap import auto_bone_map, required_joints
from ..core.bundle import BundleError, RuntimeMissing
from ..core.dressing import MAX_STRENGTH, Dresser, DressError, check_bone_map, frame_range, rest_pose_features
from ..core.runtime import bundle_to_zup, encode, outfit_one_hot, sample_z
from . import scene, state

#: errors that operators turn into a status-bar report
USER_ERRORS = (DressError, BundleError, RuntimeMissing, ValueError)

_MUTED: set[int] = set()  # objects whose z is being rewritten (one decode per change)
#: the bakes driving frame changes now (the live handler stands aside meanwhile); weak, so a job
#: dropped without cancel() (an error in a caller, a script that gave up) cannot leave the live
#: preview suspended
_BAKING: "weakref.WeakSet[BakeJob]" = weakref.WeakSet()


# ------------------------------------------------------------------ settings helpers
def bone_map_dict(settings) -> dict[str, str]:
    return {it.joint: it.bone for it in settings.bone_map if it.bone}


def set_bone_map(settings, mapping: dict[str, str], joints: list[str]) -> None:
    settings.bone_map.clear()
    for j in joints:
        it = settings.bone_map.add()
        it.joint = j
        it.bone = mapping.get(j, "")


def detect_bone_map(obj, overwrite: bool = False) -> list[str]:
    """Fill the object's bone map from bone names; returns the joints left unmapped."""
    arm = scene.armature_of(obj)
    bundle = state.bundle_for(obj, networks=False)
    joints = required_joints(bundle.condition_joints)
    current = {} if overwrite else bone_map_dict(obj.cape)
    found = auto_bone_map([b.name for b in arm.data.bones], joints)
    merged = {j: current.get(j) or found.get(j, "") for j in joints}
    set_bone_map(obj.cape, merged, joints)
    return [j for j in joints if not merged[j]]


def resolve_bone_map(obj, arm, joints: list[str]) -> tuple[dict[str, str], bool]:
    """(joint → bone, detected): the object's bone map, or, where it has none yet, one detected
    from the armature's bone names for ``joints`` (not stored: the caller stores it once the
    operation succeeded). Dress, Fit and Import Pose all resolve the map here."""
    if obj.cape.bone_map:
        return bone_map_dict(obj.cape), False
    return auto_bone_map([b.name for b in arm.data.bones], joints), True


def z_vector(settings, latent_size: int) -> np.ndarray:
    """The object's style code; (latent_size,) float32 (from the seed while z is unset)."""
    if len(settings.z) != latent_size:
        return sample_z(settings.seed, latent_size)
    return np.array([it.value for it in settings.z], np.float32)


@contextmanager
def quietly(obj):
    """Change ``obj``'s settings without their updates (no decode per change; the caller
    refreshes once)."""
    _MUTED.add(obj.as_pointer())
    try:
        yield obj.cape
    finally:
        _MUTED.discard(obj.as_pointer())


def set_z(obj, values: np.ndarray) -> None:
    """Write z without one decode per component (the caller refreshes once)."""
    with quietly(obj) as s:
        while len(s.z) > len(values):
            s.z.remove(len(s.z) - 1)
        while len(s.z) < len(values):
            s.z.add()
        for it, v in zip(s.z, values):
            it.value = float(v)


def settings_signature(obj, bundle) -> str:
    s = obj.cape
    d = {"bundle": bundle.path, "outfit": s.outfit, "z": [round(float(v), 6) for v in z_vector(s, bundle.latent_size)],
         "strength": round(s.strength, 6), "bones": sorted(bone_map_dict(s).items())}
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ the dresser
def make_dresser(obj, allow_fit: bool = False) -> tuple[Dresser, object]:
    """Check everything needed to dress ``obj`` and build its :class:`Dresser`.

    A mesh of another topology than the bundle's body is dressed through its stored fit; with
    ``allow_fit`` a missing fit is made now (and stored). Raises a USER_ERRORS exception with
    the reason, having changed nothing. An empty bone map is detected from bone names and
    stored only once dressing is possible."""
    from . import fitting

    arm = scene.armature_of(obj)
    bundle = state.bundle_for(obj)
    joints = required_joints(bundle.condition_joints)
    mapping, detected = resolve_bone_map(obj, arm, joints)
    fit = None
    if not fitting.same_topology(obj, bundle):
        fit = fitting.stored_fit(obj, bundle)
        if fit is None:
            if not allow_fit:
                n = len(obj.data.vertices)
                if n != bundle.vertex_count:
                    what = f"{n} vertices, the bundle's body {bundle.vertex_count}"
                elif scene.triangles(obj.data) is None:
                    what = f"{n} vertices as the bundle's body but faces that are not triangles"
                else:
                    what = f"{n} vertices as the bundle's body but a different triangle list"
                raise DressError(f"{obj.name} has another topology than the bundle's body ({what}): "
                                 "fit it first (CAPE ▸ Model ▸ Fit to Mesh)")
            check_bone_map(mapping, {b.name for b in arm.data.bones}, bundle.condition_joints)
            fit = fitting.fit_mesh(obj, bundle, mapping)
    tails = {b.name: np.array(b.tail_local) for b in arm.data.bones}
    # the exact triangle list decides the topology; a fitted mesh of any polygons gives its surface
    tris = scene.surface_triangles(obj.data) if fit is not None else scene.triangles(obj.data)
    d = Dresser(bundle, scene.rest_coords(obj), tris, mapping, scene.bone_rest(arm),
                scene.arm_to_mesh(obj, arm), threads=state.threads(), fit=fit, bone_tails=tails,
                skin=scene.skin_weights(obj, arm))
    if detected:
        set_bone_map(obj.cape, mapping, joints)
    _DRESSERS[obj.as_pointer()] = (_dresser_signature(obj, arm, bundle), d)
    return d, arm


#: object pointer → (signature, Dresser) of the last Dresser built for it (the live preview reuses
#: it on every frame change; reading the vertex-group weights alone takes tens of ms)
_DRESSERS: dict[int, tuple] = {}


def _dresser_signature(obj, arm, bundle) -> tuple:
    """Everything a Dresser is built from, cheaply: the bundle, settings, armature rest pose,
    transforms, rest coordinates and topology sizes, vertex-group names, fit (not the weight
    values: after repainting weights, Dress again)."""
    me = obj.data
    rest = np.ascontiguousarray(scene.rest_coords(obj))
    bones = np.stack([np.array(b.matrix_local) for b in arm.data.bones]) if len(arm.data.bones) else np.zeros(0)
    mod = scene.armature_modifier(obj)
    return (id(bundle), arm.as_pointer(), me.as_pointer(), len(me.vertices), len(me.polygons), len(me.loops),
            hash(rest.tobytes()), hash(bones.tobytes()), scene.arm_to_mesh(obj, arm).tobytes(),
            tuple(b.name for b in arm.data.bones), tuple(b.use_deform for b in arm.data.bones),
            tuple(g.name for g in obj.vertex_groups), tuple(sorted(bone_map_dict(obj.cape).items())), obj.cape.fit_info,
            state.threads(),
            (mod.use_vertex_groups, mod.use_bone_envelopes, mod.use_deform_preserve_volume, mod.use_multi_modifier,
             mod.vertex_group) if mod else None)


def cached_dresser(obj) -> tuple[Dresser, object]:
    """:func:`make_dresser`, reusing the last one built for ``obj`` while its signature holds."""
    arm = scene.armature_of(obj)
    bundle = state.bundle_for(obj)
    hit = _DRESSERS.get(obj.as_pointer())
    if hit is not None and hit[0] == _dresser_signature(obj, arm, bundle):
        return hit[1], arm
    return make_dresser(obj)


def forget_dressers() -> None:
    _DRESSERS.clear()


def outfit_vector(obj, bundle) -> np.ndarray:
    name = obj.cape.outfit
    if name not in bundle.outfits:
        raise DressError(f"outfit {name!r} is not one of the bundle's outfits {bundle.outfits}")
    return outfit_one_hot(bundle, name)


def decode_frames(obj, dresser, posed: np.ndarray, progress=None) -> np.ndarray:
    """(B, len(dresser.pose_bones), 4, 4) posed bone matrices → (B, V, 3) absolute shape-key
    coordinates."""
    s = obj.cape
    bundle = dresser.bundle
    feats = dresser.pose_features(posed)
    off = dresser.offsets(z_vector(s, bundle.latent_size), outfit_vector(obj, bundle), feats, s.strength, progress,
                          keep_outside=s.keep_outside, posed=posed)
    return dresser.rest_vertices.astype(np.float32)[None] + off


def current_pose(dresser, arm, depsgraph=None) -> np.ndarray:
    dg = depsgraph or bpy.context.evaluated_depsgraph_get()
    return scene.posed_bones(arm.evaluated_get(dg), dresser.pose_bones)[None]


# ------------------------------------------------------------------ preview
def has_preview(obj) -> bool:
    keys = obj.data.shape_keys
    return keys is not None and scene.PREVIEW_KEY in keys.key_blocks


def dress(obj, depsgraph=None, allow_fit: bool = False) -> Dresser:
    """Write the preview shape key for the current pose (creating Basis and key if needed).
    Validates first: on error nothing is changed (``allow_fit``: fit a mesh of another topology
    first if it has no fit yet)."""
    d, arm = make_dresser(obj, allow_fit=allow_fit)
    coords = decode_frames(obj, d, current_pose(d, arm, depsgraph))
    if len(obj.cape.z) != d.bundle.latent_size:
        set_z(obj, sample_z(obj.cape.seed, d.bundle.latent_size))
    scene.ensure_basis(obj, obj.cape)
    scene.write_key(obj, scene.PREVIEW_KEY, coords)
    split_garments(obj, d)
    mute_bake(obj, True)
    obj.cape.status = ""
    set_live(obj, True)
    return d


def split_garments(obj, dresser) -> None:
    """Garments as materials for this dressing (:mod:`.materials`)."""
    from . import materials

    bundle = dresser.bundle
    top, bottom = materials.garment_split(obj, dresser, z_vector(obj.cape, bundle.latent_size), outfit_vector(obj, bundle))
    materials.apply(obj, top, bottom)


def refresh_preview(obj, depsgraph=None) -> None:
    """Re-decode the preview key if the object has one (one decode)."""
    if not has_preview(obj):
        return
    try:
        d, arm = cached_dresser(obj)
        coords = decode_frames(obj, d, current_pose(d, arm, depsgraph))
        scene.write_key(obj, scene.PREVIEW_KEY, coords)
        obj.cape.status = ""
    except USER_ERRORS as exc:
        if obj.cape.status != str(exc):
            obj.cape.status = str(exc)
            print(f"CAPE: {obj.name}: {exc}")


def mute_bake(obj, mute: bool) -> None:
    keys = obj.data.shape_keys
    if keys is None:
        return
    for kb in keys.key_blocks:
        if kb.name.startswith(scene.BAKE_PREFIX):
            kb.mute = mute


def _baked(obj) -> bool:
    keys = obj.data.shape_keys
    return keys is not None and any(kb.name.startswith(scene.BAKE_PREFIX) for kb in keys.key_blocks)


def store_for_save(objects) -> list[int]:
    """Before a save: where a live preview hides a bake, store the preview muted and the bake
    unmuted, so the file plays its bake in a Blender without the extension (a render farm, a
    colleague); :func:`restore_after_save` undoes it after the save and on load. Returns the
    pointers of the objects changed."""
    out = []
    for obj in objects:
        if obj.type == "MESH" and has_preview(obj) and _baked(obj):
            obj.data.shape_keys.key_blocks[scene.PREVIEW_KEY].mute = True
            mute_bake(obj, False)
            out.append(obj.as_pointer())
    return out


def restore_after_save(objects) -> None:
    """The live preview shows again over the bake (after a save, or a load of such a file)."""
    for obj in objects:
        if obj.type == "MESH" and has_preview(obj) and obj.cape.live:
            obj.data.shape_keys.key_blocks[scene.PREVIEW_KEY].mute = False
            mute_bake(obj, True)


def remove_preview(obj) -> None:
    if has_preview(obj):
        scene.remove_keys(obj, obj.cape, [scene.PREVIEW_KEY])
    mute_bake(obj, False)


def on_setting_changed(obj) -> None:
    if obj.as_pointer() in _MUTED:
        return
    refresh_preview(obj)


def on_seed_changed(obj) -> None:
    try:
        latent = state.bundle_for(obj, networks=False).latent_size
    except USER_ERRORS:
        return
    set_z(obj, sample_z(obj.cape.seed, latent))
    refresh_preview(obj)


def on_live_changed(obj) -> None:
    """Live on: dress now and follow frame changes (bake keys muted meanwhile). Live off:
    remove the preview key (the bake, if any, shows again)."""
    if obj.as_pointer() in _MUTED:
        return
    if obj.cape.live:
        try:
            dress(obj)
        except USER_ERRORS as exc:
            obj.cape.status = str(exc)
            print(f"CAPE: {obj.name}: {exc}")
            set_live(obj, False)
    else:
        remove_preview(obj)


def set_live(obj, value: bool) -> None:
    """Set the live flag without running its update (the caller has done the work)."""
    with quietly(obj) as s:
        s.live = value


def frame_changed(scn, depsgraph) -> None:
    """frame_change_post: re-dress every live object of the scene for its new pose."""
    if any(not job._released for job in list(_BAKING)):
        return
    for obj in scn.objects:
        if obj.type == "MESH" and obj.cape.live and has_preview(obj):
            refresh_preview(obj, depsgraph)


# ------------------------------------------------------------------ bake
class BakeJob:
    """Bake a frame range to one shape key per frame, in steps (so a modal operator can show
    progress and cancel). Nothing is written before the last step; :meth:`cancel` (or any error)
    leaves the object and the current frame exactly as they were.

    Phases: ``pose`` (frame by frame: set the frame, read the mapped bones), ``decode``
    (batched), ``write`` (shape keys and keyframes, at once). ``timings`` holds seconds per phase
    (``keep_outside``, the posed-frame Keep Outside done during ``decode``, counted apart).
    """

    def __init__(self, context, obj, start: int, end: int):
        self.scene = context.scene
        self.obj = obj
        self.frames = frame_range(start, end)
        self.dresser, self.arm = make_dresser(obj)
        outfit_vector(obj, self.dresser.bundle)  # fail now, not after posing every frame
        self.names = self.dresser.pose_bones
        self.frame0 = (self.scene.frame_current, self.scene.frame_subframe)
        self.posed = np.empty((len(self.frames), len(self.names), 4, 4))
        self.coords = None
        self.i = 0
        self.phase = "pose"
        self.timings = {"pose": 0.0, "decode": 0.0, "keep_outside": 0.0, "write": 0.0}
        self.done = False
        self._released = False
        _BAKING.add(self)

    @property
    def progress(self) -> float:
        n = len(self.frames)
        if self.phase == "pose":
            return 0.45 * self.i / n
        if self.phase == "decode":
            return 0.45 + 0.5 * self.i / n
        return 0.95 if not self.done else 1.0

    def _release(self):
        if not self._released:
            self._released = True
            _BAKING.discard(self)
            self.scene.frame_set(self.frame0[0], subframe=self.frame0[1])

    def step(self, budget_s: float = 0.1) -> bool:
        """Work for about ``budget_s`` seconds; returns True when the bake is complete."""
        t0 = time.perf_counter()
        try:
            if self.phase == "pose":
                while self.i < len(self.frames):  # at least one frame per step
                    self.scene.frame_set(self.frames[self.i])
                    dg = bpy.context.evaluated_depsgraph_get()
                    self.posed[self.i] = scene.posed_bones(self.arm.evaluated_get(dg), self.names)
                    self.i += 1
                    if time.perf_counter() - t0 >= budget_s:
                        break
                self.timings["pose"] += time.perf_counter() - t0
                if self.i == len(self.frames):
                    self.phase, self.i = "decode", 0
                    self.coords = np.empty((len(self.frames), len(self.dresser.rest_vertices), 3), np.float32)
            elif self.phase == "decode":
                B = self.dresser.decoder.max_batch
                k0 = self.dresser.timings["keep_outside"]
                while self.i < len(self.frames):  # at least one batch per step
                    e = min(len(self.frames), self.i + B)
                    self.coords[self.i:e] = decode_frames(self.obj, self.dresser, self.posed[self.i:e])
                    self.i = e
                    if time.perf_counter() - t0 >= budget_s:
                        break
                k = self.dresser.timings["keep_outside"] - k0  # posed-frame Keep Outside, apart
                self.timings["keep_outside"] += k
                self.timings["decode"] += time.perf_counter() - t0 - k
                if self.i == len(self.frames):
                    self.phase = "write"
            elif self.phase == "write":
                self._release()
                self._write()
                self.timings["write"] += time.perf_counter() - t0
                self.done = True
        except BaseException:
            self._release()
            raise
        return self.done

    def _write(self):
        obj, s = self.obj, self.obj.cape
        # replace the previous bake and the preview; then the new keys
        set_live(obj, False)
        scene.remove_keys(obj, s, scene.our_keys(obj))
        scene.ensure_basis(obj, s)
        scene.key_per_frame(obj, s, self.frames, self.coords)
        s.baked, s.baked_start, s.baked_end = True, self.frames[0], self.frames[-1]
        s.baked_settings = settings_signature(obj, self.dresser.bundle)
        if len(s.z) != self.dresser.bundle.latent_size:
            set_z(obj, z_vector(s, self.dresser.bundle.latent_size))

    def cancel(self):
        self._release()

    def run(self, report=None) -> dict:
        """Run to completion (scripts, background mode); ``report(fraction, phase)`` per step."""
        while not self.step(0.5):
            if report is not None:
                report(self.progress, self.phase)
        if report is not None:
            report(1.0, "done")
        return self.timings


def bake(context, obj, start: int, end: int, report=None) -> dict:
    return BakeJob(context, obj, start, end).run(report)


# ------------------------------------------------------------------ clear / encode
def clear(obj) -> None:
    """Remove every shape key, keyframe and setting-driven effect the extension made."""
    from . import fitting, materials

    s = obj.cape
    set_live(obj, False)
    scene.remove_keys(obj, s, scene.our_keys(obj))
    fitting.clear_fit(obj)
    materials.clear(obj)
    s.baked, s.baked_start, s.baked_end, s.baked_settings, s.status = False, 0, -1, "", ""


def encode_from(obj, src) -> tuple[np.ndarray, float]:
    """Set z (and strength) so the decoder reproduces the garment of ``src`` (same topology,
    rest pose). Returns (z, strength)."""
    if src is None or src.type != "MESH":
        raise DressError("pick a source mesh (a clothed registration in the rest pose)")
    if src == obj:
        raise DressError("the source must be another mesh than the dressed body")
    d, _ = make_dresser(obj)
    if len(src.data.vertices) != d.bundle.vertex_count:
        raise DressError(f"source {src.name} has {len(src.data.vertices)} vertices, the bundle needs {d.bundle.vertex_count}")
    tri = scene.triangles(src.data)
    if tri is None or not np.array_equal(tri, scene.triangles(obj.data)):
        raise DressError(f"source {src.name} does not have the body's triangle list (topology)")
    disp_mesh = scene.rest_coords(src).astype(np.float64) - d.rest_vertices
    disp = d.to_bundle(disp_mesh)[None].astype(np.float32)
    mean, _ = encode(d.bundle, disp, threads=state.threads())
    z = mean[0]
    onehot = outfit_vector(obj, d.bundle)
    rec = d.decoder.decode(z, rest_pose_features(len(d.bundle.condition_joints)), onehot)[0]
    denom = float((rec * rec).sum())
    strength = float(np.clip((rec * disp[0]).sum() / denom, 0.0, MAX_STRENGTH)) if denom > 0 else 1.0
    set_z(obj, z)
    with quietly(obj) as s:
        s.strength = strength
    refresh_preview(obj)
    return z, strength


# ------------------------------------------------------------------ add body
def _bone_tail(j, joints, parents, names):
    children = [c for c in range(len(joints)) if parents[c] == j]
    head = joints[j]
    if children:
        # the child on the body's midline above (spine), else the only/first one (limbs)
        c = min(children, key=lambda c: (abs(joints[c][0]) > 1e-3, -joints[c][2] + head[2] if abs(joints[c][0]) < 1e-3 else 0))
        tail = joints[c]
    else:
        p = parents[j]
        d = head - joints[p]
        tail = head + d / max(np.linalg.norm(d), 1e-6) * max(0.5 * np.linalg.norm(d), 0.05)
    if np.linalg.norm(tail - head) < 0.01:
        tail = head + np.array([0.0, 0.0, 0.05])
    return tail


def add_body(context, bundle):
    """Create the bundle's body: an armature (one bone per joint, rest = the body's T-pose) and
    the skinned mesh parented to it with an Armature modifier. Returns (mesh_obj, arm_obj)."""
    obj, arm = create_rigged_body(context, bundle.body, list(bundle.body.joint_names), "CAPE Body",
                                  bundle_to_zup(bundle))
    joints = required_joints(bundle.condition_joints)
    set_bone_map(obj.cape, {j: j for j in joints}, joints)
    set_z(obj, sample_z(obj.cape.seed, bundle.latent_size))
    return obj, arm


def demo_scene(context, n_frames: int, bundle_path: str = "", fps: int = 24):
    """The demo: a scene holding only the bundle's body (Add Body) with the built-in motion keyed
    over frames 1..n_frames at ``fps``. Returns (mesh object, armature object, bundle)."""
    from . import animate

    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    scn = context.scene
    scn.render.fps = fps
    bundle = state.get_bundle(bundle_path or state.bundle_dir_for(None), networks=False)
    obj, arm = add_body(context, bundle)
    if bundle_path:
        obj.cape.bundle_path = bundle_path
    animate.key_demo_motion(obj, arm, bundle, n_frames, fps=fps)
    scn.frame_start, scn.frame_end = 1, n_frames
    scn.frame_set(1)
    return obj, arm, bundle


def create_rigged_body(context, body, bone_names: list[str], name: str, to_blender=None):
    """A skinned body as Blender objects: an armature with one bone per joint (named
    ``bone_names``, T-pose rest from the body's joints) and the mesh, parented to it, with one
    vertex group per bone and an Armature modifier; at the 3D cursor, in scene units.

    Args:
        body: a :class:`cape_addon.core.body.Body`.
        to_blender: (3, 3) rotation from the body's frame to Blender's (default identity).
    Returns:
        (mesh object, armature object).
    """
    unit = context.scene.unit_settings.scale_length or 1.0
    C = (np.eye(3) if to_blender is None else np.asarray(to_blender)) / unit  # body metres → scene units
    V = body.vertices @ C.T
    J = body.joints @ C.T
    coll = context.collection or context.scene.collection
    arm_data = bpy.data.armatures.new(f"{name} Armature")
    arm = bpy.data.objects.new(f"{name} Armature", arm_data)
    arm.location = context.scene.cursor.location
    coll.objects.link(arm)
    view_layer = context.view_layer
    for o in view_layer.objects:
        if o is not None:  # a view layer can list objects removed this update as None
            o.select_set(False)
    view_layer.objects.active = arm
    arm.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = []
    for j, bname in enumerate(bone_names):
        eb = arm_data.edit_bones.new(bname)
        eb.head = J[j]
        eb.tail = _bone_tail(j, J, body.parents, body.joint_names)
        ebs.append(eb)
    for j, p in enumerate(body.parents):
        if p >= 0:
            ebs[j].parent = ebs[p]
    bpy.ops.object.mode_set(mode="OBJECT")
    me = bpy.data.meshes.new(name)
    me.from_pydata(V.tolist(), [], np.asarray(body.faces).tolist())
    me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), bool))
    me.update()
    obj = bpy.data.objects.new(name, me)
    coll.objects.link(obj)
    obj.parent = arm
    W = body.weights
    for j, bname in enumerate(bone_names):
        vg = obj.vertex_groups.new(name=bname)
        for i in np.flatnonzero(W[:, j] > 1e-6):
            vg.add([int(i)], float(W[i, j]), "REPLACE")
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    mod.use_vertex_groups = True
    arm.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj
    return obj, arm


# ------------------------------------------------------------------ alembic
def alembic_target(filepath: str) -> str:
    """The absolute file an Alembic path means: relative to the .blend (``//``), or, in a file
    never saved, to the user's home folder (not the process's current folder)."""
    if filepath.startswith("//") and not bpy.data.filepath:
        return os.path.join(os.path.expanduser("~"), filepath[2:])
    return os.path.abspath(bpy.path.abspath(filepath))


def export_alembic(context, obj, filepath: str) -> tuple[int, int]:
    """Write the dressed object over its baked range to an Alembic file."""
    s = obj.cape
    if not s.baked:
        raise DressError(f"{obj.name} has no bake: bake a frame range first")
    if not filepath:
        raise DressError("choose an Alembic file path")
    path = alembic_target(filepath)
    if os.path.isdir(path):
        raise DressError(f"the Alembic path {path} is a folder: give a file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise DressError(f"the Alembic file's folder {folder} does not exist")
    view_layer = context.view_layer
    selected = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    try:
        for o in selected:
            o.select_set(False)
        obj.select_set(True)
        view_layer.objects.active = obj
        # written under a temporary name and renamed when complete: a failed or killed export
        # leaves the previous file as it was (and no partial .abc under the real name)
        with replaced(path, "Alembic file") as tmp:
            bpy.ops.wm.alembic_export(filepath=tmp, start=s.baked_start, end=s.baked_end, selected=True, flatten=False,
                                      uvs=True, normals=True, face_sets=True, apply_subdiv=False, export_hair=False,
                                      export_particles=False, as_background_job=False, evaluation_mode="RENDER")
    except (OSError, RuntimeError) as exc:  # the exporter's own errors (unwritable path, ...) too
        raise DressError(f"Alembic export failed: {exc}") from None
    finally:
        obj.select_set(False)
        for o in selected:
            o.select_set(True)
        view_layer.objects.active = active
    return s.baked_start, s.baked_end
