"""The Blender extension, tested the way it is used: build the zip with Blender's extension CLI,
install and enable it in a fresh user repository (headless bpy, user resources in a temp dir),
then drive it through its operators in subprocesses (tests/bl/*.py)."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCEN = os.path.join(ROOT, "tests", "bl")


def run_py(args, env, timeout=900, check=True):
    env = dict(env, PYTHONFAULTHANDLER="1")  # a crash prints every thread's Python stack
    p = subprocess.run([sys.executable, *args], env=env, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(args)} exited {p.returncode}\n--- stdout\n{p.stdout[-6000:]}\n--- stderr\n{p.stderr[-6000:]}")
    return p


PLATFORM_WHEEL_TAGS = {"linux-x64": "manylinux_2_28_x86_64", "linux-arm64": "manylinux_2_28_aarch64",
                       "windows-x64": "win_amd64", "windows-arm64": "win_arm64", "macos-arm64": "macosx_14_0_arm64"}


@pytest.fixture(scope="session")
def ext_zips():
    """{platform: zip} built by `make extension`'s script (Blender's CLI, --split-platforms)."""
    run_py([os.path.join(ROOT, "scripts", "build_extension.py")], dict(os.environ))
    import tomllib

    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        m = tomllib.load(fh)
    zips = {p: os.path.join(ROOT, "dist", f"{m['id']}-{m['version']}-{p.replace('-', '_')}.zip") for p in m["platforms"]}
    assert all(os.path.isfile(z) for z in zips.values()), zips
    return zips


@pytest.fixture(scope="session")
def ext_zip(ext_zips):
    """The zip of this machine's platform (the tests install it)."""
    return ext_zips["linux-x64"]


@pytest.fixture(scope="session")
def blender_env(ext_zip, tmp_path_factory):
    user = tmp_path_factory.mktemp("blender_user")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user), PYTHONPATH=SCEN)
    p = run_py([os.path.join(SCEN, "install.py"), ext_zip], env)
    assert "INSTALLED" in p.stdout
    return env


def scenario(name, env, *args, **kw):
    return run_py([os.path.join(SCEN, name), *map(str, args)], env, **kw)


def test_one_zip_per_platform_with_only_its_wheels(ext_zips):
    """Each zip validates (the build runs Blender's `validate` on it), declares its own platform
    only and holds onnxruntime for CPython 3.11 and 3.13 of that platform, the pure-Python
    dependencies, the add-on and the default bundle; nothing of the other platforms."""
    import tomllib
    import zipfile

    assert set(ext_zips) == set(PLATFORM_WHEEL_TAGS)
    for platform, path in ext_zips.items():
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            m = tomllib.loads(z.read("blender_manifest.toml").decode())
        m.update(m["build"]["generated"])  # what Blender's split build says this zip holds (it overrides the source's)
        assert m["platforms"] == [platform] and m["blender_version_min"] == "4.2.0"
        assert "__init__.py" in names and "models/cape-anny-default/decoder.onnx" in names
        wheels = sorted(os.path.basename(w) for w in m["wheels"])
        assert sorted(os.path.basename(n) for n in names if n.endswith(".whl")) == wheels
        ort = [w for w in wheels if w.startswith("onnxruntime-")]
        tag = PLATFORM_WHEEL_TAGS[platform]
        assert sorted(ort) == [f"onnxruntime-1.32.0-cp311-cp311-{tag}.whl", f"onnxruntime-1.32.0-cp313-cp313-{tag}.whl"], ort
        assert all(w.endswith("-none-any.whl") for w in wheels if not w.startswith("onnxruntime-"))
        assert "network" not in m.get("permissions", {}) and "files" in m["permissions"]
        assert not any("__pycache__" in n for n in names)


def test_workflow_dress_resample_outfit_live_bake_alembic_clear(blender_env, tmp_path):
    p = scenario("workflow.py", blender_env, tmp_path)
    assert "WORKFLOW OK" in p.stdout, p.stdout[-3000:]
    # reload in a new process: bake and settings intact
    p = scenario("reload.py", blender_env, tmp_path)
    assert "RELOAD OK" in p.stdout, p.stdout[-3000:]


def test_a_file_saved_with_live_preview_plays_its_bake_without_the_extension(blender_env, tmp_path):
    assert "SAVED PREVIEW OK" in scenario("saved_preview.py", blender_env, "save", tmp_path).stdout
    plain = dict(blender_env, BLENDER_USER_RESOURCES=str(tmp_path / "no_extension"))
    assert "PLAIN PLAYS THE BAKE OK" in scenario("saved_preview.py", plain, "plain", tmp_path).stdout
    assert "EXT LIVE AGAIN OK" in scenario("saved_preview.py", blender_env, "ext", tmp_path).stdout
    assert "ENABLED AFTER OPENING OK" in scenario("saved_preview.py", blender_env, "enable_after", tmp_path).stdout


def test_the_motion_window_scrubs_bakes_and_falls_back_like_the_preview(blender_env, motion_bundle):
    out = scenario("motion.py", blender_env, motion_bundle[1]).stdout
    for tag in ("SCRUB OK", "DYNAMICS OK", "KEYFRAME OK", "BAKE OK", "FALLBACK OK"):
        assert tag in out, out[-3000:]


def test_the_sessions_are_released_at_exit_after_the_worker(blender_env, motion_bundle):
    out = scenario("exit_release.py", blender_env, motion_bundle[1]).stdout
    assert "QUEUED AHEAD AT EXIT" in out and "RELEASED AT EXIT OK" in out, out[-3000:]


def test_the_frame_cache_replays_frames_and_is_never_stale(blender_env, motion_bundle):
    out = scenario("framecache.py", blender_env, motion_bundle[1]).stdout
    assert "CACHE HITS OK" in out and "DECODE AHEAD OK" in out and "AHEAD FRESH AFTER A KEYFRAME OK" in out, out[-3000:]
    for what in ("an earlier keyframe", "the current keyframe", "the bone map", "the outfit", "the seed", "a z component",
                 "the strength", "the dynamics", "the frame rate", "keep outside", "the bundle", "the rest position shown",
                 "the pose position again"):
        assert f"FRESH AFTER {what} OK" in out, (what, out[-3000:])


def test_live_preview_follows_an_edited_bone_map(blender_env):
    out = scenario("dresser_cache.py", blender_env).stdout
    assert "DRESSER CACHE OK" in out and "DROPPED JOB OK" in out


def test_a_quad_mesh_is_fitted_and_dressed_as_it_is(blender_env):
    assert "QUADS OK" in scenario("quads.py", blender_env).stdout


def test_garments_as_materials(blender_env):
    assert "MATERIALS OK" in scenario("materials.py", blender_env).stdout


def test_every_panel_draws_for_undressed_dressed_and_fitted_objects(blender_env):
    assert "PANELS OK" in scenario("panels.py", blender_env).stdout


def test_the_bake_operator_steps_modally_and_esc_cancels(blender_env):
    assert "MODAL BAKE OK" in scenario("modal_bake.py", blender_env).stdout


def test_user_shape_keys_survive_dress_bake_clear(blender_env):
    p = scenario("user_keys.py", blender_env)
    assert "USER KEYS OK" in p.stdout


def test_displacements_ignore_object_transform_bone_roll_and_unit_scale(blender_env):
    p = scenario("invariance.py", blender_env)
    assert "INVARIANCE OK" in p.stdout, p.stdout[-3000:]


def test_bad_inputs_give_one_clear_message_and_change_nothing(blender_env, tmp_path):
    p = scenario("bad_inputs.py", blender_env, tmp_path)
    assert "BAD INPUTS OK" in p.stdout, p.stdout[-3000:]


def test_encode_finds_the_code_of_a_decoded_mesh(blender_env):
    p = scenario("encode.py", blender_env, os.path.join(ROOT, "models", "cape-anny-default"))
    assert "ENCODE OK" in p.stdout, p.stdout[-3000:]


def test_a_bug_is_reported_as_an_internal_error_with_a_report_file(blender_env):
    p = scenario("internal_error.py", blender_env, os.path.join(ROOT, "models", "cape-anny-default"))
    assert "INTERNAL ERROR OK" in p.stdout, p.stdout[-3000:] + p.stderr[-3000:]


def test_a_linked_duplicate_sharing_the_mesh_is_never_changed(blender_env):
    p = scenario("shared_mesh.py", blender_env, os.path.join(ROOT, "models", "cape-anny-default"))
    assert "SHARED MESH OK" in p.stdout, p.stdout[-3000:]


def test_missing_onnxruntime_is_reported_and_changes_nothing(blender_env):
    p = scenario("no_onnxruntime.py", blender_env)
    assert "NO ORT OK" in p.stdout, p.stdout[-3000:]


def test_bake_anim_script_demo_writes_a_readable_alembic(blender_env, tmp_path):
    abc, blend = tmp_path / "demo.abc", tmp_path / "demo.blend"
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "30", "--outfit", "longlong",
                "--seed", "4", "--materials", "--alembic", str(abc), "--save", str(blend)], blender_env)
    assert "CAPE add-on from bl_ext.user_default.cape_clothing" in p.stdout  # the installed extension
    assert "100%" in p.stdout and abc.is_file() and blend.is_file()
    p = scenario("check_alembic.py", blender_env, abc, blend)
    assert "ALEMBIC OK" in p.stdout, p.stdout[-3000:]


def test_bake_anim_writes_usd_beside_alembic(blender_env, tmp_path):
    """--usd writes the dressed mesh as USD: a time sample per baked frame at the scene's rate, Z
    up, the garments' face subsets; its points equal the Alembic's within 0.01 mm."""
    pxr = pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom
    import numpy as np

    abc, usd = tmp_path / "shot=1.abc", tmp_path / "shot.usdc"
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "12", "--materials",
                "--alembic", str(abc), "--usd", str(usd)], blender_env)
    assert f"wrote {usd}" in p.stdout and usd.is_file(), p.stdout[-2000:]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")], os.listdir(tmp_path)  # no temporaries left
    stage = Usd.Stage.Open(str(usd))
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and stage.GetTimeCodesPerSecond() == 24
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1, 12)
    mesh = next(UsdGeom.Mesh(q) for q in stage.Traverse() if q.IsA(UsdGeom.Mesh))
    subsets = {s.GetPrim().GetName() for s in UsdGeom.Subset.GetAllGeomSubsets(mesh)}
    assert {"CAPE_top", "CAPE_bottom"} <= subsets, subsets
    xf = UsdGeom.Xformable(mesh.GetPrim())
    pts = mesh.GetPointsAttr()
    assert len(pts.GetTimeSamples()) == 12
    out = tmp_path / "abc.npz"
    q = scenario("abc_points.py", blender_env, abc, out, "2,6,11")
    assert "ABC POINTS OK" in q.stdout
    ref = np.load(out)
    for f in (2, 6, 11):
        M = np.array(xf.ComputeLocalToWorldTransform(f)).T  # USD matrices are row-vector
        P = np.array(pts.Get(f), np.float64) @ M[:3, :3].T + M[:3, 3]
        assert P.shape == ref[f"f{f}"].shape
        d = np.abs(P - ref[f"f{f}"]).max()
        assert d < 1e-5, f"frame {f}: USD {d * 1000:.4f} mm from the Alembic"
    moved = np.abs(np.array(pts.Get(2)) - np.array(pts.Get(11))).max()
    assert moved > 0.01  # the points are animated, not one frame repeated


def test_bake_anim_refuses_a_bundle_declaring_a_huge_latent_before_allocating(blender_env, tmp_path):
    """A manifest's latent_size of 10^9 once grew bake_anim --seed 5 to 12 GB: it is refused as
    the manifest is read, with the bundle named, and the process stays small."""
    import json
    import resource
    import shutil

    bad = tmp_path / "huge"
    shutil.copytree(os.path.join(ROOT, "models", "cape-anny-default"), bad)
    m = json.loads((bad / "bundle.json").read_text())
    m["latent_size"] = 10**9
    (bad / "bundle.json").write_text(json.dumps(m))
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "4", "--bundle", str(bad),
                "--seed", "5"], blender_env, check=False)
    assert p.returncode == 1, p.stderr[-2000:]
    assert f"bundle {str(bad)!r}" in p.stderr and "latent_size is 1,000,000,000, beyond the 4,096" in p.stderr, p.stderr[-2000:]
    assert resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss < 3 * 2**20  # KiB: well under 3 GB


def test_bake_anim_names_the_pose_file_and_key_it_cannot_use(blender_env, tmp_path):
    """A string 'poses' entry and a header declaring a petabyte: one line naming the file, the
    key and what was expected (no traceback, no conversion error), exit 1, before the bake."""
    import numpy as np

    from test_posefile import _huge_npz

    np.savez(tmp_path / "words.npz", poses=np.array(["1 2 3 4"]))
    cases = {"words.npz": "words.npz: 'poses' must hold numbers ((frames, ≥72) axis-angle values), got <U7 values",
             "huge.npz": "huge.npz: 'poses' declares (1000000000000, 156) float64 values"}
    _huge_npz(tmp_path / "huge.npz")
    for name, fragment in cases.items():
        p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "4", "--pose-file",
                    str(tmp_path / name)], blender_env, check=False)
        lines = [l for l in p.stderr.strip().splitlines() if l.startswith("bake_anim: error:")]
        assert p.returncode == 1 and len(lines) == 1 and fragment in lines[0], (p.returncode, p.stderr[-2000:])
        assert "Traceback" not in p.stderr and "bake_anim: baking" not in p.stdout


def test_a_blend_path_with_semicolon_or_equals_exports_alembic(blender_env, tmp_path):
    """Blender's Alembic exporter aborts the process on a .blend path holding ';' or '='
    (shot=010.blend): the N-panel operator, bake_anim.py and a farm shot export from such a file,
    with the points of the same bake exported from a plainly named file, and leave no temporary."""
    import json
    import shutil

    import numpy as np

    unsafe = tmp_path / "shot=010;v2.blend"
    run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "6", "--save", str(unsafe)],
           blender_env)
    out = tmp_path / "op"
    out.mkdir()
    p = scenario("unsafe_blend_path.py", blender_env, unsafe, out)
    assert "UNSAFE PATH EXPORTED" in p.stdout, p.stdout[-3000:]
    shutil.copy(unsafe, tmp_path / "plain.blend")
    bake = [os.path.join(ROOT, "scripts", "bake_anim.py"), "--frames", "1-4", "--seed", "2"]
    p = run_py(bake + ["--blend", str(unsafe), "--alembic", str(tmp_path / "script.abc"), "--save",
                       str(tmp_path / "saved.blend")], blender_env)
    assert (tmp_path / "saved.blend").is_file(), p.stdout[-2000:]
    run_py(bake + ["--blend", str(tmp_path / "plain.blend"), "--alembic", str(tmp_path / "plain_script.abc")], blender_env)
    shots = tmp_path / "shots.json"
    shots.write_text(json.dumps([{"name": "sh=1", "blend": str(unsafe), "frames": "1-4", "seed": 2,
                                  "alembic": str(tmp_path / "farm.abc")}]))
    f = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "farm_shot.py"), "bake", str(shots), "1",
                        "--blender", sys.executable], env=blender_env, capture_output=True, text=True, timeout=600)
    assert f.returncode == 0, f.stdout[-2000:] + f.stderr[-2000:]
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".")], os.listdir(tmp_path)
    pts = {}
    for name, d in (("op", out), ("plain", out), ("script", tmp_path), ("plain_script", tmp_path), ("farm", tmp_path)):
        q = scenario("abc_points.py", blender_env, d / f"{name}.abc", tmp_path / f"{name}.npz", "1,4")
        assert "ABC POINTS OK" in q.stdout
        pts[name] = np.load(tmp_path / f"{name}.npz")
    for a, b in (("op", "plain"), ("script", "plain_script"), ("farm", "plain_script")):
        for k in ("f1", "f4"):
            assert np.abs(pts[a][k] - pts[b][k]).max() < 1e-6, (a, b, k)
    assert np.abs(pts["op"]["f4"] - pts["op"]["f1"]).max() > 1e-3  # animated


@pytest.mark.parametrize("args,fragment", [
    (["--blend", "/nonexistent/scene.blend"], "no such file"),
    (["--demo", "--demo-frames", "10", "--frames", "1-100000"], "at most 5000"),
    (["--demo", "--demo-frames", "10", "--outfit", "ballgown"], "not one of the bundle's outfits"),
    (["--demo", "--demo-frames", "10", "--frames", "ten-twenty"], "--frames must look like A-B"),
    (["--demo", "--demo-frames", "10", "--bundle", "/nonexistent/bundle"], "no such folder"),
    (["--demo", "--demo-frames", "10", "--strength", "nan"], "--strength must be a number from 0 to 10"),
    (["--demo", "--demo-frames", "10", "--outfit", ""], "--outfit is empty"),
    (["--demo", "--demo-frames", "10", "--dynamics", "3"], "--dynamics must be a number from 0 to 2"),
    (["--demo", "--demo-frames", "10", "--strength", "1e30"], "--strength must be a number from 0 to 10"),
    (["--demo", "--alembic", "/tmp/same.file", "--save", "/tmp/same.file"], "are the same file"),
    (["--demo", "--alembic", "/tmp/same.file", "--usd", "/tmp/same.file"], "are the same file"),
    (["--demo", "--usd", "/tmp/shot.abc"], "give a .usd, .usdc or .usda file"),
    (["--demo", "--alembic", "/tmp"], "is a folder"),
    (["--demo", "--save", os.path.abspath(__file__) + "/x.blend"], "lies under the file"),
    (["--demo", "--demo-frames", "10", "--seed", "99999999999"], "--seed must be from 0 to 2147483647"),
    (["--demo", "--demo-frames", "10", "--frames", "1-99999999999"], "Blender's frames run from -1048574 to 1048574"),
    (["--demo", "--demo-frames", "10", "--object", "CAPE Body Armature"], "is an armature, not a mesh"),
    (["--demo", "--demo-frames", "10", "--bone-map", "/nonexistent/map.json"], "not a readable JSON file"),
    # outputs that cannot be written: refused before the bake (at the 5,000-frame limit, minutes)
    (["--demo", "--demo-frames", "4", "--alembic", "/proc/cape.abc"], "--alembic /proc/cape.abc: cannot write in /proc"),
    (["--demo", "--demo-frames", "4", "--alembic", "/proc/version"], "--alembic /proc/version: cannot write in /proc"),
    (["--demo", "--demo-frames", "4", "--alembic", "/proc/cape/x.abc"], "--alembic /proc/cape/x.abc: cannot write in /proc"),
    (["--demo", "--demo-frames", "4", "--usd", "/proc/cape.usdc"], "--usd /proc/cape.usdc: cannot write in /proc"),
    (["--demo", "--demo-frames", "4", "--save", "/proc/cape.blend"], "--save /proc/cape.blend: cannot write in /proc"),
    (["--demo", "--demo-frames", "4", "--save", "/dev/null"], "--save /dev/null: /dev/null is not a regular file"),
])
def test_bake_anim_script_errors_exit_nonzero_with_one_line(blender_env, args, fragment):
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), *args], blender_env, check=False)
    assert p.returncode == 1, (p.returncode, p.stderr[-2000:])  # a user error, not a crash (2)
    lines = [l for l in p.stderr.strip().splitlines() if l.startswith("bake_anim: error:")]
    assert len(lines) == 1 and fragment in lines[0], p.stderr[-2000:]
    assert "Error:" not in lines[0] and "Exception" not in lines[0]  # no Python class names
    if args[-2] in ("--alembic", "--usd", "--save"):
        assert "bake_anim: baking" not in p.stdout  # an output refused before the bake, not after it


def test_bake_anim_writes_the_clothing_strength_inside_and_pose_files(blender_env, tmp_path):
    """The Alembic holds clothing (not the bare body): --strength 0.5 halves it, --allow-inside
    adds only inward motion; --pose-file at 120 fps drives a 30 fps scene (rotations, root)."""
    import numpy as np

    from cape_addon.core.motion import demo_motion

    bake = [os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "12", "--seed", "4", "--outfit", "longlong"]
    run_py(bake + ["--alembic", str(tmp_path / "full.abc"), "--save", str(tmp_path / "full.blend")], blender_env)
    run_py(bake + ["--strength", "0.5", "--alembic", str(tmp_path / "half.abc")], blender_env)
    run_py(bake + ["--allow-inside", "--alembic", str(tmp_path / "inside.abc")], blender_env)
    poses, transl = demo_motion(200, fps=120)
    transl = transl + np.linspace(0, 1, 200)[:, None] * [0.5, 0.0, 0.3]  # the root travels
    np.savez(tmp_path / "motion120.npz", poses=np.concatenate([poses, np.zeros((200, 84))], 1), trans=transl,
             mocap_framerate=np.array(120.0))
    make30 = ("import sys, bpy, _bl; _bl.enable(); _bl.addon('blender.io.body').demo_scene(bpy.context, 12, fps=30); "
              "bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])")
    run_py(["-c", make30, str(tmp_path / "scene30.blend")], blender_env)
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--blend", str(tmp_path / "scene30.blend"), "--pose-file",
                str(tmp_path / "motion120.npz"), "--save", str(tmp_path / "posed.blend")], blender_env)
    # the scene's range becomes the motion's (200 frames at 120 fps: 50 at 30), and says so
    assert "bake_anim: frames 1-50: the pose file's motion (the scene had 1-12;" in p.stdout, p.stdout[-2000:]
    assert "bake_anim: baking CAPE Body frames 1-50," in p.stdout
    # the add-on's own progress reaches a farm log through its logger (one line per 10 %, in order)
    progress = [l for l in p.stdout.splitlines() if l.startswith("CAPE: bake CAPE Body: ")]
    assert progress and progress[-1] == "CAPE: bake CAPE Body: 100% (done)", p.stdout[-2000:]
    assert "BAKE OUTPUTS OK" in scenario("bake_outputs.py", blender_env, tmp_path).stdout


@pytest.mark.parametrize("what,sig", [("alembic", "SIGKILL"), ("alembic", "SIGTERM"), ("usd", "SIGKILL")])
def test_killing_the_export_leaves_the_previous_file(blender_env, tmp_path, what, sig):
    """Killed while the Alembic or USD file is being written (its temporary name exists), the
    previous file is intact and nothing partial sits under its name."""
    import signal
    import time

    abc = tmp_path / ("shot.abc" if what == "alembic" else "shot.usdc")
    abc.write_bytes(b"the previous export")
    p = subprocess.Popen([sys.executable, os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "400",
                          f"--{what}", str(abc)], env=blender_env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while not any(f.name.startswith(".shot.") for f in tmp_path.iterdir()):
            assert p.poll() is None, "the export finished before it could be killed"
            assert time.time() - t0 < 600
            time.sleep(0.02)
        p.send_signal(getattr(signal, sig))
        p.wait(60)
    finally:
        if p.poll() is None:
            p.kill()
    assert abc.read_bytes() == b"the previous export"


def test_bake_anim_takes_negative_frames_and_a_bone_map_file(blender_env, tmp_path):
    import json

    bones = {"L_Knee": "R_Knee"}  # deliberately crossed; the other joints are detected
    (tmp_path / "map.json").write_text(json.dumps(bones))
    blend = tmp_path / "mapped.blend"
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "10", "--frames", "-2-3",
                "--bone-map", str(tmp_path / "map.json"), "--save", str(blend)], blender_env)
    assert "frames -2-3" in p.stdout
    check = ("import sys, bpy, _bl; _bl.enable(); bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); "
             "o = bpy.data.objects['CAPE Body']; m = {i.joint: i.bone for i in o.cape.bone_map}; "
             "assert m['L_Knee'] == 'R_Knee' and m['R_Knee'] == 'R_Knee' and m['Neck'] == 'Neck', m; "
             "keys = [k.name for k in o.data.shape_keys.key_blocks]; assert 'CAPE_bake_-2' in keys and 'CAPE_bake_3' in keys, keys; "
             "print('MAP OK')")
    assert "MAP OK" in run_py(["-c", check, str(blend)], blender_env).stdout
    (tmp_path / "bad.json").write_text(json.dumps({"L_Hip": "no such bone"}))
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "10",
                "--bone-map", str(tmp_path / "bad.json")], blender_env, check=False)
    assert p.returncode == 1 and "bones ['no such bone'] are not in the armature" in p.stderr
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--help"], blender_env)
    for opt in ("--bone-map", "--frames", "--strength", "--alembic", "--save", "--pose-file"):
        line = next(l for l in p.stdout.splitlines() if l.strip().startswith(opt))
        assert len(line.split()) > 2 or "default" in p.stdout, line  # every option has a description


def test_bake_anim_keys_a_pose_file_through_its_bone_map(blender_env, tmp_path):
    """--pose-file with --bone-map on a rig whose bone names no detection knows (b00, b01, ...):
    the pose file's motion is keyed on the mapped bones, and the bake follows it; --refit on a
    mesh that needs no fit only warns."""
    import numpy as np

    from cape_addon.core.motion import demo_motion

    setup = ("import sys, json, bpy, _bl; _bl.enable(); _bl.clean_scene(); assert bpy.ops.cape.add_body() == {'FINISHED'}; "
             "arm = next(o for o in bpy.data.objects if o.type == 'ARMATURE'); "
             "m = {b.name: f'b{i:02d}' for i, b in enumerate(arm.data.bones)}; "
             "[setattr(arm.data.bones[j], 'name', b) for j, b in m.items()]; "
             "open(sys.argv[2], 'w').write(json.dumps(m)); bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])")
    run_py(["-c", setup, str(tmp_path / "renamed.blend"), str(tmp_path / "map.json")], blender_env)
    with open(os.path.join(ROOT, "models", "cape-anny-default", "bundle.json")) as fh:
        joints = ["Pelvis", *json.load(fh)["condition_joints"]]  # the root and the conditioning joints
    m = {j: b for j, b in json.loads((tmp_path / "map.json").read_text()).items() if j in joints}  # what a bone map holds
    (tmp_path / "map.json").write_text(json.dumps(m))
    poses, transl = demo_motion(12, fps=30)
    np.savez(tmp_path / "motion.npz", poses=poses, trans=transl, mocap_framerate=np.array(30.0))
    out = tmp_path / "keyed.blend"
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--blend", str(tmp_path / "renamed.blend"),
                "--bone-map", str(tmp_path / "map.json"), "--pose-file", str(tmp_path / "motion.npz"), "--frames", "1-4",
                "--refit", "--save", str(out)], blender_env, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    # --refit (a shot list may give it to every shot) on the bundle's own topology: a warning, not a failure
    assert "bake_anim: warning: --refit: CAPE Body has the bundle body's own topology: no fit needed" in p.stderr, p.stderr
    want = [f'pose.bones["{m["L_Elbow"]}"].rotation_quaternion', f'pose.bones["{m["Pelvis"]}"].location']
    check = ("import sys, json, bpy, _bl; _bl.enable(); bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); "
             "arm = next(o for o in bpy.data.objects if o.type == 'ARMATURE'); "
             "paths = {fc[0] for fc in _bl.fcurves_of(arm)}; "
             "assert set(json.loads(sys.argv[2])) <= paths, sorted(paths)[:6]; "
             "o = bpy.data.objects['CAPE Body']; keys = [k.name for k in o.data.shape_keys.key_blocks]; "
             "assert keys[-4:] == [f'CAPE_bake_{f}' for f in range(1, 5)], keys; print('POSE FILE MAPPED OK')")
    assert "POSE FILE MAPPED OK" in run_py(["-c", check, str(out), json.dumps(want)], blender_env).stdout


def test_bake_anim_bad_bundle_is_a_user_error(blender_env, tmp_path):
    """A bundle whose manifest disagrees with its body: exit 1, one line, no Python class name."""
    import json
    import shutil

    b = tmp_path / "bundle"
    shutil.copytree(os.path.join(ROOT, "models", "cape-anny-default"), b)
    m = json.loads((b / "bundle.json").read_text())
    m["vertex_count"] = 6890
    (b / "bundle.json").write_text(json.dumps(m))
    for extra in ([], ["--outfit", "longlong"]):
        p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--demo", "--demo-frames", "4", "--bundle", str(b), *extra],
                   blender_env, check=False)
        lines = [l for l in p.stderr.splitlines() if l.startswith("bake_anim: error:")]
        assert p.returncode == 1 and len(lines) == 1 and "vertex count mismatch" in lines[0], p.stderr[-1500:]
        assert "BundleError" not in lines[0]


@pytest.fixture(scope="session")
def standins(tmp_path_factory, body, anny_cache):
    """Stand-in targets made without any licensed asset, and an AMASS-style pose file."""
    import json

    import numpy as np

    pytest.importorskip("anny")
    from capenet.body.anny_body import build_default_body
    from capenet.body.standins import remesh, smpl_fbx_names, smplx_names
    from cape_addon.core.motion import demo_motion

    tmp = tmp_path_factory.mktemp("standins")
    remesh(body, 6890).save(tmp / "standin_smpl.npz")
    remesh(build_default_body({"height": 0.75, "weight": 0.8}), 6890).save(tmp / "standin_smplx.npz")
    (tmp / "standins.json").write_text(json.dumps({"smpl": smpl_fbx_names(body.joint_names),
                                                    "smplx": smplx_names(body.joint_names)}))
    poses, transl = demo_motion(40, fps=30)
    np.savez(tmp / "motion.npz", poses=np.concatenate([poses, np.zeros((40, 84))], 1), trans=transl + [0, 0.9, 0],
             mocap_framerate=np.array(30.0), betas=np.zeros(16))
    return tmp


def test_other_topologies_through_the_fit_and_pose_files(blender_env, standins):
    p = scenario("other_topology.py", blender_env, standins)
    assert "OTHER TOPOLOGY OK" in p.stdout, p.stdout[-3000:]
    # the batch script fits a mesh of another topology by itself and drives it with a pose file
    abc = standins / "standin.abc"
    p = run_py([os.path.join(ROOT, "scripts", "bake_anim.py"), "--blend", str(standins / "standins.blend"),
                "--object", "smplx stand-in", "--refit", "--pose-file", str(standins / "motion.npz"), "--frames", "1-8",
                "--alembic", str(abc)], blender_env)
    assert "fitting the bundle's body to smplx stand-in" in p.stdout and abc.is_file()
    # issue 6: at most 0.5 % of the second body's clothed vertices > 1 mm inside its posed skin, every
    # baked frame (Keep Outside in the posed frame, through Blender's own Armature modifier); the
    # scenario above measured it (here, not in another test: each test stands alone)
    r = json.loads((standins / "inside.json").read_text())
    if r["trained"]:
        assert r["inside_max"] <= 0.005, r


@pytest.fixture(scope="module")
def cape_smpl_bundle(tmp_path_factory):
    """A bundle on SMPL topology, made as a CAPE user makes one: a fake CAPE release (one subject,
    three sequences of 6 frames) whose "SMPL model" is a made-up rig on a 6,890-vertex capsule
    (SMPL's vertex count; nothing of SMPL or CAPE), converted and trained for three steps of a
    tiny network in one command (`make train DATA=<release> SMPL_MODEL=...`), then exported
    (`python -m capenet.export --checkpoint ... --body <conversion>/body.npz`). The model's
    template is the subject's minimal body, which the conversion averages into the body, so a
    rig made from the model has the bundle body's vertices. Returns the folder holding
    SMPL_FAKE.npz and bundle/."""
    import numpy as np

    import tests.fixtures_cape as fx
    from capenet.export import main as export_main
    from capenet.train import main as train_main
    from tests.test_train import TINY

    tmp = tmp_path_factory.mktemp("cape_smpl")
    verts, faces = fx.capsule(83, 84)
    assert len(verts) == 6890
    with pytest.MonkeyPatch.context() as mp:  # the release's mesh: this capsule
        mp.setattr(fx, "capsule", lambda: (verts, faces))
        truth = fx.write_raw_release(str(tmp / "release"), {"00032": fx.RAW_SEQUENCES["00032"]}, n_frames=6)
    np.savez(tmp / "SMPL_FAKE.npz", **fx.fake_smpl_model(truth["minimal"]["00032"], faces))
    cfg = tmp / "tiny.toml"
    # offsets in centimetres as the shipped config has them (a fresh network's are metre-sized)
    cfg.write_text(TINY.replace("[optim]", "dec_output_scale = 0.01\nenc_input_scale = 100.0\n[optim]")
                   .replace("epochs = 3", "epochs = 1").replace("batch_size = 8", "batch_size = 1"))
    train_main(["--config", str(cfg), "--data", str(tmp / "release"), "--run", str(tmp / "run"), "--smpl-model",
                str(tmp / "SMPL_FAKE.npz"), "--cape-out", str(tmp / "converted"), "--log-every", "1", "--max-steps", "3"])
    export_main(["--checkpoint", str(tmp / "run" / "best.pt"), "--body", str(tmp / "converted" / "release" / "body.npz"),
                 "--out", str(tmp / "bundle")])
    return tmp


def test_a_bundle_trained_on_a_cape_release_is_smpl_topology_and_licence_restricted(cape_smpl_bundle, tmp_path, monkeypatch):
    """Its manifest says non-commercial and not redistributable, its ATTRIBUTION.md names SMPL and
    CAPE (not anny), its frame is SMPL's; `make extension` refuses to package it."""
    from cape_addon.core.bundle import load_bundle
    from capenet.export import CAPE_LICENCE
    from tests.test_licence import refused_by_build_extension

    b = load_bundle(cape_smpl_bundle / "bundle")
    m = b.manifest
    assert m["vertex_count"] == 6890 and m["trained"] and m["provenance"]["data"]["source"] == "cape"
    assert m["licence"] == CAPE_LICENCE and m["redistributable"] is False and not b.redistributable
    assert (m["up_axis"], m["forward_axis"]) == ("Y", "+Z")
    att = (cape_smpl_bundle / "bundle" / "ATTRIBUTION.md").read_text()
    assert "NOT redistributable" in att and "SMPL body model" in att and "They were trained on the CAPE dataset" in att
    assert "anny" not in att.replace("Nothing of the project's open anny body is in this bundle.", "")
    msg = refused_by_build_extension(cape_smpl_bundle / "bundle", tmp_path, monkeypatch)
    assert f"refusing to package the bundle {m['name']!r}" in msg and CAPE_LICENCE in msg
    # nor is it exported into the repository's models/ (tracked, packaged), as `make bundle` would
    import shutil

    from capenet.export import main as export_main

    into = os.path.join(ROOT, "models", "cape-refused-by-test")
    try:
        with pytest.raises(SystemExit, match="not redistributable"):
            export_main(["--checkpoint", str(cape_smpl_bundle / "run" / "best.pt"), "--body",
                         str(cape_smpl_bundle / "converted" / "release" / "body.npz"), "--out", into])
        assert not os.path.exists(into)
    finally:
        shutil.rmtree(into, ignore_errors=True)


def test_an_smpl_rig_is_dressed_by_the_smpl_topology_bundle_without_a_fit(blender_env, cape_smpl_bundle):
    p = scenario("smpl_topology.py", blender_env, cape_smpl_bundle)
    assert "SMPL TOPOLOGY OK" in p.stdout, p.stdout[-3000:]
