"""The farm templates (farm/*.yaml, Open Job Description) and the shot-list bake of issue 15
(farm/bake_shots.yaml, scripts/farm_shot.py, `make farm-bake`): every template passes
`openjd check`; shot lists in JSON and CSV read the same and their mistakes are one-line errors;
`make farm-bake` bakes each shot in a task of its own through `openjd run`, the same Alembic as
a plain bake_anim.py run, a bad shot fails alone, and a rerun skips what is up to date."""
import glob
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = os.path.join(ROOT, "scripts")
FARM_SHOT = os.path.join(SCRIPTS, "farm_shot.py")
OPENJD = os.path.join(os.path.dirname(sys.executable), "openjd")
if SCRIPTS not in sys.path:
    sys.path.insert(0, SCRIPTS)

import farm_shot  # noqa: E402


def test_every_farm_template_passes_openjd_check():
    templates = sorted(glob.glob(os.path.join(ROOT, "farm", "*.yaml")) + glob.glob(os.path.join(ROOT, "farm", "*.yml"))
                       + glob.glob(os.path.join(ROOT, "farm", "*.json")))
    assert {"bake_shots.yaml", "simdata.yaml"} <= {os.path.basename(t) for t in templates}, templates
    for t in templates:
        p = subprocess.run([OPENJD, "check", t], capture_output=True, text=True)
        assert p.returncode == 0 and "passes validation" in p.stdout, (t, p.stdout + p.stderr)


SHOTS = [
    {"name": "sh010", "blend": "scenes/a.blend", "outfit": "longlong", "seed": 3, "frames": "1-24",
     "alembic": "out/sh010.abc", "save": "out/sh010.blend"},
    {"blend": "/abs/b.blend", "object": "Hero", "bundle": "bundles/mine", "strength": 0.5, "allow_inside": True,
     "materials": False, "refit": True, "frames": "-10-20", "pose_file": "motion.npz", "bone_map": "map.json",
     "alembic": "out/sh020.abc"},
]
CSV = """# the same two shots as SHOTS
name,blend,object,outfit,seed,frames,strength,allow_inside,materials,refit,bundle,pose_file,bone_map,alembic,save
sh010,scenes/a.blend,,longlong,3,1-24,,,,,,,,out/sh010.abc,out/sh010.blend

,/abs/b.blend,Hero,,,-10-20,0.5,yes,no,TRUE,bundles/mine,motion.npz,map.json,out/sh020.abc,
"""


def test_json_and_csv_shot_lists_give_the_same_bake_commands(tmp_path):
    (tmp_path / "shots.json").write_text(json.dumps({"shots": SHOTS}))
    (tmp_path / "shots.csv").write_text(CSV)
    (tmp_path / "list.json").write_text(json.dumps(SHOTS))  # a bare list works too
    got = {f: [farm_shot.prepare(str(tmp_path / f), i) for i in (1, 2)] for f in ("shots.json", "shots.csv", "list.json")}
    assert got["shots.json"] == got["shots.csv"] == got["list.json"]
    (label1, shot1, args1), (label2, shot2, args2) = got["shots.json"]
    assert (label1, label2) == ("shot 1 (sh010)", "shot 2 (sh020)")  # a shot without a name: its output's
    t = str(tmp_path)
    assert shot1["blend"] == os.path.join(t, "scenes", "a.blend") and shot2["blend"] == "/abs/b.blend"  # relative: to the list
    assert args1 == ["--outfit", "longlong", "--seed", "3", "--frames=1-24", "--alembic", os.path.join(t, "out", "sh010.abc"),
                     "--save", os.path.join(t, "out", "sh010.blend")]
    assert args2 == ["--object", "Hero", "--bundle", os.path.join(t, "bundles", "mine"), "--strength", "0.5", "--allow-inside",
                     "--frames=-10-20", "--bone-map", os.path.join(t, "map.json"), "--pose-file", os.path.join(t, "motion.npz"),
                     "--refit", "--alembic", os.path.join(t, "out", "sh020.abc")]
    # under a Python with the bpy module (the default: the project's), or under Blender
    py = farm_shot.bake_command(".venv/bin/python", "/s/a.blend", ["--seed", "3"], "/proj")
    assert py == ["/proj/.venv/bin/python", "-u", "/proj/scripts/bake_anim.py", "--blend", "/s/a.blend", "--seed", "3"]
    bl = farm_shot.bake_command("/opt/blender-5.0/blender --factory-startup", "/s/a.blend", ["--seed", "3"], "/proj")
    assert bl == ["/opt/blender-5.0/blender", "--factory-startup", "-b", "/s/a.blend", "--python-exit-code", "1", "-P",
                  "/proj/scripts/bake_anim.py", "--", "--seed", "3"]
    p = subprocess.run([sys.executable, FARM_SHOT, "count", str(tmp_path / "shots.csv")], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "2", p.stderr


BAD_LISTS = [
    ("shots.json", '{"shots": [{"blend": "a.blend",}]}', "shots.json: not valid JSON"),
    ("shots.json", '{"blend": "a.blend"}', "shots.json: must hold a list of shots"),
    ("shots.json", "[]", "shots.json: holds no shots"),
    ("shots.json", '{"shots": [{"blend": "a.blend", "alembic": "a.abc"}], "defaults": {"seed": 3}}',
     "shots.json: unknown top-level key 'defaults'"),
    ("shots.csv", "blend,dynamics,alembic\na.blend,fast,a.abc\n", "dynamics must be a number"),
    ("shots.json", '[{"blend": "a.blend", "sead": 3, "alembic": "a.abc"}]', "shots.json shot 1: unknown field 'sead'"),
    ("shots.json", '[{"blend": "a.blend", "seed": "3", "alembic": "a.abc"}]', "shots.json shot 1: seed must be a whole number"),
    ("shots.json", '[{"blend": "a.blend", "alembic": "a.abc"}, {"alembic": "b.abc"}]', "shots.json shot 2: no blend file"),
    ("shots.json", '[{"blend": "a.blend"}]', "shots.json shot 1: no output: give alembic, usd, save or several"),
    ("shots.json", '[{"blend": "a.blend", "save": "a.blend"}]', "save is the shot's own blend file"),
    ("shots.json", '[{"blend": "a.blend", "alembic": "x.abc"}, {"blend": "b.blend", "alembic": "x.abc"}]', "both write"),
    ("shots.csv", "blend,frames,alembic\na.blend,1..5,a.abc\n", "shots.csv line 2 (shot 1): frames must look like A-B"),
    ("shots.csv", "blend,frames,alembic\na.blend,9-2,a.abc\n", "frames 9-2 end before they start"),
    ("shots.csv", "blend,alembic,allow_inside\na.blend,a.abc,maybe\n", "allow_inside must be true or false"),
    ("shots.csv", "blend,strength,alembic\na.blend,nan,a.abc\n", "strength must be a number"),
    ("shots.csv", "blend,alembic\na.blend,a.abc,extra\n", "shots.csv line 2: 3 cells but the header names 2 columns"),
    ("shots.csv", "blend,alembic,blend\n", "column 'blend' appears twice"),
    ("shots.csv", "# only a comment\n", "shots.csv: empty"),
    ("shots.txt", "blend\n", "give a .json or a .csv file"),
]


@pytest.mark.parametrize("name,text,fragment", BAD_LISTS)
def test_shot_list_mistakes_are_one_line_errors(tmp_path, name, text, fragment):
    (tmp_path / name).write_text(text)
    p = subprocess.run([sys.executable, FARM_SHOT, "count", str(tmp_path / name)], capture_output=True, text=True)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 1 and len(lines) == 1 and lines[0].startswith("farm_shot: error: "), p.stderr
    assert fragment in lines[0] and "Traceback" not in p.stderr, lines[0]


def test_a_task_names_its_shot_when_it_fails_before_blender(tmp_path):
    (tmp_path / "here.blend").write_bytes(b"BLENDER")
    (tmp_path / "shots.json").write_text(json.dumps({"comment": "two shots", "shots": [
        {"name": "sh010", "blend": "gone.blend", "alembic": "a.abc"},
        {"name": "sh020", "blend": "here.blend", "bundle": "no_bundle", "alembic": "b.abc"}]}))
    for index, fragment in ((1, f"shot 1 (sh010): no such file {tmp_path / 'gone.blend'}"),
                            (2, f"shot 2 (sh020): no such bundle folder {tmp_path / 'no_bundle'}"),
                            (4, "shot 4: shots.json has 2 shots")):
        p = subprocess.run([sys.executable, FARM_SHOT, "bake", str(tmp_path / "shots.json"), str(index)], capture_output=True,
                           text=True)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 1 and len(lines) == 1 and fragment in lines[0], p.stderr


def _touch(path, t):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if not os.path.exists(path):
        open(path, "w").close()
    os.utime(path, ns=(t, t))


def test_outputs_are_up_to_date_only_when_newer_than_every_input_and_baked_with_the_same_settings(tmp_path):
    s = 10 ** 9
    shot = {"blend": str(tmp_path / "a.blend"), "pose_file": str(tmp_path / "m.npz"), "bone_map": str(tmp_path / "map.json"),
            "bundle": str(tmp_path / "bundle"), "alembic": str(tmp_path / "out" / "a.abc"), "save": str(tmp_path / "out" / "a.blend")}
    args = ["--seed", "3"]
    for k in ("blend", "pose_file", "bone_map"):
        _touch(shot[k], 100 * s)
    _touch(os.path.join(shot["bundle"], "onnx", "decoder.onnx"), 100 * s)
    assert "no " in farm_shot.stale_reason(shot, args)  # nothing baked yet
    _touch(shot["alembic"], 200 * s)
    assert farm_shot.stale_reason(shot, args) == f"no {shot['save']} yet"  # the saved blend asked for, not there
    _touch(shot["save"], 200 * s)
    assert "no record of the last bake" in farm_shot.stale_reason(shot, args)
    farm_shot.write_record(shot, args)
    assert os.path.isfile(shot["alembic"] + ".bake.json")
    assert farm_shot.stale_reason(shot, args) is None  # up to date
    assert farm_shot.stale_reason(shot, ["--seed", "4"]) == "the shot's settings changed since its last bake"
    for k in ("blend", "pose_file", "bone_map"):
        _touch(shot[k], 300 * s)
        assert farm_shot.stale_reason(shot, args) == f"{shot[k]} is newer than {shot['alembic']}", k
        _touch(shot[k], 100 * s)
    _touch(os.path.join(shot["bundle"], "onnx", "decoder.onnx"), 300 * s)  # a file deep in the bundle counts
    assert "decoder.onnx is newer" in farm_shot.stale_reason(shot, args)
    _touch(os.path.join(shot["bundle"], "onnx", "decoder.onnx"), 100 * s)
    _touch(shot["save"], 150 * s)  # the oldest output is what counts
    _touch(shot["blend"], 170 * s)
    assert farm_shot.stale_reason(shot, args) == f"{shot['blend']} is newer than {shot['save']}"


def test_shot_list_paths_follow_the_sessions_path_mapping_rules(tmp_path):
    """On a farm the worker sees the artist's paths elsewhere: absolute paths in the list go
    through the session's rules (longest source first, Windows sources case-blind), relative
    ones stay relative to the (already mapped) shot list."""
    rules = tmp_path / "rules.json"
    rules.write_text(json.dumps({"version": "pathmapping-1.0", "path_mapping_rules": [
        {"source_path_format": "POSIX", "source_path": "/studio", "destination_path": "/mnt/studio"},
        {"source_path_format": "POSIX", "source_path": "/studio/shots", "destination_path": str(tmp_path / "shots")},
        {"source_path_format": "WINDOWS", "source_path": "Z:\\Shots", "destination_path": str(tmp_path / "win")}]}))
    (tmp_path / "shots.json").write_text(json.dumps([
        {"blend": "/studio/shots/sh010/a.blend", "pose_file": "/studio/mocap/m.npz", "bone_map": "z:\\shots\\maps\\m.json",
         "bundle": "/elsewhere/bundle", "alembic": "out/a.abc"}]))
    _, shot, _ = farm_shot.prepare(str(tmp_path / "shots.json"), 1, farm_shot.read_path_mapping(str(rules)))
    assert shot["blend"] == str(tmp_path / "shots" / "sh010" / "a.blend")
    assert shot["pose_file"] == "/mnt/studio/mocap/m.npz"
    assert shot["bone_map"] == str(tmp_path / "win" / "maps" / "m.json")
    assert shot["bundle"] == "/elsewhere/bundle" and shot["alembic"] == str(tmp_path / "out" / "a.abc")
    (tmp_path / "none.json").write_text("{}")  # what a session without rules writes
    assert farm_shot.read_path_mapping(str(tmp_path / "none.json")) == []


MAKE_SCENES = """
import sys, bpy
sys.path.insert(0, sys.argv[1])
from cape_cli import addon_module, ensure_addon
ensure_addon()
obj = addon_module(bpy, "blender.io.body").demo_scene(bpy.context, 5, "")[0]
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
obj.name = "Hero"
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[3])
"""


def _run(args, env, check=True, **kw):
    p = subprocess.run(args, env=env, cwd=ROOT, capture_output=True, text=True, timeout=600, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"{args} exited {p.returncode}\n{p.stdout[-4000:]}\n{p.stderr[-3000:]}")
    return p


def test_make_farm_bake_bakes_each_shot_alone_and_a_rerun_skips_the_finished_ones(tmp_path):
    """Three shots through `make farm-bake` (farm/bake_shots.yaml under `openjd run`, a session
    per shot): the two good ones give the Alembic files of plain bake_anim.py runs, the bad one
    (shot 2, between them) fails alone with bake_anim's one-line reason. A rerun skips the two
    (outputs untouched); after one shot's blend file changes, a rerun bakes only that one."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))  # no installed extension: the checkout's add-on
    _run([sys.executable, "-c", MAKE_SCENES, SCRIPTS, str(tmp_path / "a.blend"), str(tmp_path / "b.blend")], env)
    shots = [
        {"name": "sh010", "blend": "a.blend", "outfit": "longlong", "seed": 3, "frames": "1-3", "alembic": "out/sh010.abc",
         "save": "out/sh010.blend"},
        {"name": "broken", "blend": "a.blend", "object": "Nobody", "alembic": "out/broken.abc"},
        {"name": "sh020", "blend": "b.blend", "object": "Hero", "outfit": "shortshort", "seed": 7, "frames": "2-4",
         "alembic": "out/sh020.abc"},
    ]
    (tmp_path / "shots.json").write_text(json.dumps({"shots": shots}, indent=1))
    make = ["make", "--no-print-directory", "-o", ".venv/.installed", "farm-bake", f"SHOTS={tmp_path / 'shots.json'}"]
    reason = "shot 2 (broken): no object named 'Nobody' in the scene"

    p = _run(make, env, check=False)
    out = p.stdout + p.stderr
    assert p.returncode != 0, out[-3000:]  # a shot failed
    assert out.count("--task-param Shot=") == 3 and out.count("Running job 'CAPE bake shots'") == 3  # a session each
    assert f"farm_shot: error: {reason}" in out and f"farm_shot: failed: {reason}" in out, out[-4000:]
    assert "farm_shot: 3 shots: 2 baked, 0 up to date, 1 failed" in out, out[-4000:]
    o = tmp_path / "out"
    assert sorted(os.listdir(o)) == ["sh010.abc", "sh010.abc.bake.json", "sh010.blend", "sh020.abc", "sh020.abc.bake.json"]
    # the same bakes as bake_anim.py by hand (no temporary files left above either: outputs are renamed into place)
    plain = ([os.path.join(SCRIPTS, "bake_anim.py"), "--outfit", "longlong", "--seed", "3", "--frames", "1-3", "--blend",
              str(tmp_path / "a.blend"), "--alembic", str(tmp_path / "plain010.abc")],
             [os.path.join(SCRIPTS, "bake_anim.py"), "--object", "Hero", "--outfit", "shortshort", "--seed", "7", "--frames",
              "2-4", "--blend", str(tmp_path / "b.blend"), "--alembic", str(tmp_path / "plain020.abc")])
    for args in plain:
        _run([sys.executable, *args], env)
    p = _run([sys.executable, os.path.join(ROOT, "tests", "bl", "farm_alembic.py"), str(o / "sh010.abc"),
              str(tmp_path / "plain010.abc"), "1", "3", str(o / "sh020.abc"), str(tmp_path / "plain020.abc"), "2", "4"], env)
    assert "FARM ALEMBIC OK" in p.stdout, p.stdout[-3000:]

    def mtimes():
        return {f: os.stat(o / f).st_mtime_ns for f in os.listdir(o)}

    before = mtimes()
    p = _run(make, env, check=False)
    out = p.stdout + p.stderr
    assert p.returncode != 0 and f"farm_shot: failed: {reason}" in out, out[-4000:]
    assert "farm_shot: shot 1 (sh010): up to date, skipped" in out and "farm_shot: shot 3 (sh020): up to date, skipped" in out
    assert "farm_shot: 3 shots: 0 baked, 2 up to date, 1 failed" in out, out[-4000:]
    assert mtimes() == before

    # the artist's absolute paths, seen here through the session's path mapping rules (what a farm
    # gives each task), in a plain `openjd run`: the same shot, still up to date
    studio = "/studio/show"
    artist = [dict(shots[0], blend=f"{studio}/a.blend", alembic=f"{studio}/out/sh010.abc", save=f"{studio}/out/sh010.blend")]
    (tmp_path / "artist").mkdir()
    (tmp_path / "artist" / "shots.json").write_text(json.dumps(artist))
    rules = {"version": "pathmapping-1.0", "path_mapping_rules": [
        {"source_path_format": "POSIX", "source_path": studio, "destination_path": str(tmp_path)}]}
    p = _run([OPENJD, "run", os.path.join(ROOT, "farm", "bake_shots.yaml"), "-p", f"ProjectDir={ROOT}", "-p",
              f"ShotList={tmp_path / 'artist' / 'shots.json'}", "-p", "ShotCount=1", "-p", f"Python={sys.executable}",
              "--path-mapping-rules", json.dumps(rules)], env)
    assert "farm_shot: shot 1 (sh010): up to date, skipped" in p.stdout, p.stdout[-3000:]
    assert mtimes() == before

    os.utime(tmp_path / "b.blend")  # sh020's scene changed
    p = _run(make, env, check=False)
    out = p.stdout + p.stderr
    assert "farm_shot: shot 1 (sh010): up to date, skipped" in out, out[-4000:]
    assert f"farm_shot: shot 3 (sh020): baking ({tmp_path / 'b.blend'} is newer than {o / 'sh020.abc'})" in out, out[-4000:]
    assert "farm_shot: 3 shots: 1 baked, 1 up to date, 1 failed" in out, out[-4000:]
    after = mtimes()
    assert {f for f in after if after[f] != before[f]} == {"sh020.abc", "sh020.abc.bake.json"}
