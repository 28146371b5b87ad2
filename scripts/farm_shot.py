"""One shot of a shot list, baked by scripts/bake_anim.py: the task of farm/bake_shots.yaml.

    python scripts/farm_shot.py bake SHOTS N [--blender CMD] [--force yes] [--path-mapping RULES.json]
    python scripts/farm_shot.py count SHOTS     # check the whole list, print how many shots it has
    python scripts/farm_shot.py local SHOTS -- openjd run farm/bake_shots.yaml -p ProjectDir=... [more openjd options]

``bake`` reads the shot list (JSON or CSV, docs/farm.md), takes shot N (1-based), skips it when
its outputs are up to date (every output exists, is newer than every input: the blend file, the
pose file, the bone map, the files of the bundle when the shot names one; and the outputs were
baked with the same settings, recorded in ``<first output>.bake.json``), else runs bake_anim.py
under Blender (``blender -b FILE -P bake_anim.py -- ...``) or under a Python with the bpy
module (``python bake_anim.py --blend FILE ...``). A failing shot ends with one line
``farm_shot: error: shot N (name): reason`` and bake_anim's exit code.

``local`` runs the given ``openjd run`` command once per shot (adding ShotList, ShotCount and
``--task-param Shot=N``), each shot in a session of its own: ``openjd run`` ends a session at its
first failing task, a farm does not, and neither does this. It exits 1 when a shot failed.

Pure Python (no bpy): it runs on any Python 3.9+ a farm worker has.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import PurePosixPath, PureWindowsPath

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cape_cli import ROOT, Fail, run_main, script_log  # noqa: E402  (pure: no bpy at import)

if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
from cape_addon.core.atomic import replaced  # noqa: E402  (stdlib only: no numpy, no bpy)

log = script_log("farm_shot")

#: shot list fields: name -> kind
FIELDS = {
    "name": "text", "blend": "path", "object": "text", "outfit": "text", "seed": "int", "frames": "frames",
    "strength": "float", "dynamics": "float", "allow_inside": "bool", "materials": "bool", "refit": "bool", "bundle": "path",
    "pose_file": "path", "bone_map": "path", "alembic": "path", "usd": "path", "save": "path",
}
#: the shot's bake_anim.py options, in command-line order (booleans are flags)
OPTIONS = ("object", "bundle", "outfit", "seed", "strength", "dynamics", "allow_inside", "frames", "bone_map", "pose_file",
           "refit", "materials", "alembic", "usd", "save")
INPUTS = ("blend", "pose_file", "bone_map")  # files whose change makes the outputs stale (and the bundle's files)
OUTPUTS = ("alembic", "usd", "save")
TRUE, FALSE = {"true", "yes", "1", "on"}, {"false", "no", "0", "off", ""}
FRAMES = re.compile(r"^\s*(-?\d+)\s*-\s*(-?\d+)\s*$")
RECORD_SUFFIX = ".bake.json"


# --- the shot list -------------------------------------------------------------------------

def _entries(path: str) -> list[tuple[str, dict]]:
    """[(where, raw entry)] of a JSON or CSV shot list; ``where`` names the entry in messages."""
    name = os.path.basename(path)
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            text = fh.read()
    except OSError as exc:
        raise Fail(f"shot list {path}: cannot read it ({exc.strerror or exc})") from None
    if path.lower().endswith(".json"):
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise Fail(f"{name}: not valid JSON ({exc})") from None
        if isinstance(data, dict) and "shots" in data:
            extra = sorted(k for k in data if k not in ("shots", "comment"))
            if extra:
                raise Fail(f"{name}: unknown top-level key {extra[0]!r} (the object holds \"shots\" and, "
                           f"optionally, a \"comment\")")
            data = data["shots"]
        if not isinstance(data, list):
            raise Fail(f"{name}: must hold a list of shots (or an object {{\"shots\": [...]}})")
        out = []
        for i, e in enumerate(data, 1):
            if not isinstance(e, dict):
                raise Fail(f"{name} shot {i}: must be an object {{field: value}}, got {type(e).__name__}")
            out.append((f"{name} shot {i}", e))
        return out
    if path.lower().endswith(".csv"):
        rows = csv.reader(io.StringIO(text))
        header, out = None, []
        for row in rows:
            line = rows.line_num
            if not any(c.strip() for c in row) or row[0].lstrip().startswith("#"):
                continue  # blank lines and comments
            if header is None:
                header = [c.strip() for c in row]
                if "" in header:
                    raise Fail(f"{name} line {line}: a column without a name in the header")
                dup = sorted({c for c in header if header.count(c) > 1})
                if dup:
                    raise Fail(f"{name} line {line}: column {dup[0]!r} appears twice in the header")
                continue
            if len(row) > len(header):
                raise Fail(f"{name} line {line}: {len(row)} cells but the header names {len(header)} columns")
            entry = {k: v.strip() for k, v in zip(header, row) if v.strip()}
            out.append((f"{name} line {line} (shot {len(out) + 1})", entry))
        if header is None:
            raise Fail(f"{name}: empty (the first line must name the columns, e.g. blend,object,alembic)")
        return out
    raise Fail(f"shot list {path}: give a .json or a .csv file")


def _value(where: str, key: str, v, csv_text: bool):
    kind = FIELDS[key]
    if kind in ("text", "path"):
        if not isinstance(v, str) or not v.strip():
            raise Fail(f"{where}: {key} must be a non-empty text, got {v!r}")
        return v.strip()
    if kind == "int":
        if csv_text:
            try:
                return int(v)
            except ValueError:
                pass
        elif isinstance(v, int) and not isinstance(v, bool):
            return v
        raise Fail(f"{where}: {key} must be a whole number, got {v!r}")
    if kind == "float":
        try:
            x = float(v) if (csv_text or (isinstance(v, (int, float)) and not isinstance(v, bool))) else None
        except ValueError:
            x = None
        if x is None or not math.isfinite(x):
            raise Fail(f"{where}: {key} must be a number, got {v!r}")
        return x
    if kind == "bool":
        if isinstance(v, bool):
            return v
        if csv_text and v.lower() in TRUE | FALSE:
            return v.lower() in TRUE
        raise Fail(f"{where}: {key} must be true or false, got {v!r}")
    if kind == "frames":
        m = FRAMES.match(v) if isinstance(v, str) else None
        if m is None:
            raise Fail(f"{where}: frames must look like A-B (e.g. 1-120, or -10-20), got {v!r}")
        a, b = int(m.group(1)), int(m.group(2))
        if a > b:
            raise Fail(f"{where}: frames {v} end before they start")
        return f"{a}-{b}"
    raise AssertionError(kind)


def load_shots(path: str) -> list[tuple[str, dict]]:
    """[(where, raw entry)] of the shot list at ``path`` (structure checked, fields not yet)."""
    shots = _entries(path)
    if not shots:
        raise Fail(f"{os.path.basename(path)}: holds no shots")
    return shots


def parse_shot(where: str, raw: dict, csv_text: bool) -> dict:
    """The checked fields of one shot entry (values typed, paths as written)."""
    unknown = sorted(set(raw) - set(FIELDS))
    if unknown:
        raise Fail(f"{where}: unknown field {unknown[0]!r} (fields: {', '.join(FIELDS)})")
    shot = {k: _value(where, k, v, csv_text) for k, v in raw.items() if v is not None}
    if "blend" not in shot:
        raise Fail(f"{where}: no blend file (field blend)")
    if not any(k in shot for k in OUTPUTS):
        raise Fail(f"{where}: no output: give alembic, usd, save or several")
    return shot


# --- paths ---------------------------------------------------------------------------------

def read_path_mapping(path: str | None) -> list[tuple[str, str, str]]:
    """Rules (format, source, destination) of an Open Job Description path mapping file
    (``{{Session.PathMappingRulesFile}}``: ``{}`` without rules), longest source first."""
    if not path:
        return []
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError) as exc:
        raise Fail(f"path mapping rules {path}: not a readable JSON file ({exc})") from None
    rules = []
    try:
        for r in (data or {}).get("path_mapping_rules", []):
            fmt = str(r.get("source_path_format", "")).upper()
            if fmt in ("POSIX", "WINDOWS"):  # URI sources (s3://...) name no file of the shot list
                rules.append((fmt, str(r["source_path"]), str(r["destination_path"])))
    except (AttributeError, KeyError, TypeError) as exc:
        raise Fail(f"path mapping rules {path}: not a pathmapping-1.0 document ({exc.__class__.__name__}: {exc})") from None
    return sorted(rules, key=lambda r: -len(_rule_paths(r[0])(r[1]).parts))


def _rule_paths(fmt: str):
    return PureWindowsPath if fmt == "WINDOWS" else PurePosixPath


def map_path(p: str, rules) -> str | None:
    """``p`` through the first (longest) matching rule, or None where none matches."""
    for fmt, src, dst in rules:
        cls = _rule_paths(fmt)
        pp, sp = cls(p), cls(src)
        if not pp.is_absolute():
            continue
        fold = str.lower if fmt == "WINDOWS" else str
        a, b = pp.parts, sp.parts
        if len(a) >= len(b) and all(fold(x) == fold(y) for x, y in zip(a, b)):
            return os.path.join(dst, *a[len(b):])
    return None


def resolve(p: str, base: str, rules) -> str:
    """A shot list path on this machine: mapped by the session's rules, else relative to the
    shot list's folder."""
    mapped = map_path(p, rules)
    if mapped is not None:
        return os.path.normpath(mapped)
    p = os.path.expanduser(p)
    return os.path.normpath(p if os.path.isabs(p) else os.path.join(base, p))


def shot_label(i: int, shot: dict) -> str:
    name = shot.get("name") or os.path.splitext(os.path.basename(next(shot[k] for k in OUTPUTS if shot.get(k))))[0]
    return f"shot {i} ({name})"


def prepare(shots_path: str, index: int, rules=()) -> tuple[str, dict, list[str]]:
    """(label, shot with paths resolved, bake_anim options) of shot ``index`` (1-based)."""
    shots = load_shots(shots_path)
    if not 1 <= index <= len(shots):
        raise Fail(f"shot {index}: {os.path.basename(shots_path)} has {len(shots)} shots (1 to {len(shots)})")
    where, raw = shots[index - 1]
    shot = parse_shot(where, raw, shots_path.lower().endswith(".csv"))
    base = os.path.dirname(os.path.abspath(shots_path))
    for k, kind in FIELDS.items():
        if kind == "path" and k in shot:
            shot[k] = resolve(shot[k], base, rules)
    label = shot_label(index, shot)
    if shot.get("save") and shot["save"] == shot["blend"]:
        raise Fail(f"{label}: save is the shot's own blend file {shot['blend']}: a rerun would bake the baked file; give another path")
    args = []
    for k in OPTIONS:
        if k not in shot:
            continue
        v = shot[k]
        if FIELDS[k] == "bool":
            args += [f"--{k.replace('_', '-')}"] if v else []
        elif k == "frames":
            args += [f"--frames={v}"]  # "=": a range such as -10-20 starts with a dash
        else:
            args += [f"--{k.replace('_', '-')}", str(v)]
    return label, shot, args


def check_all(shots_path: str) -> int:
    """Check every shot of the list (fields, distinct outputs); the number of shots."""
    n = len(load_shots(shots_path))
    written = {}
    for i in range(1, n + 1):
        label, shot, _ = prepare(shots_path, i)
        for k in OUTPUTS:
            if k in shot:
                if shot[k] in written:
                    raise Fail(f"{label} and {written[shot[k]]} both write {shot[k]}")
                written[shot[k]] = label
    return n


# --- skip or run ---------------------------------------------------------------------------

def inputs_of(shot: dict) -> list[str]:
    files = [shot[k] for k in INPUTS if k in shot]
    if "bundle" in shot:
        for folder, _, names in os.walk(shot["bundle"]):
            files += [os.path.join(folder, n) for n in names if not n.startswith(".")]
    return files


def record_path(shot: dict) -> str:
    return next(shot[k] for k in OUTPUTS if k in shot) + RECORD_SUFFIX


def stale_reason(shot: dict, args: list[str]) -> str | None:
    """Why the shot must be baked, or None when its outputs are up to date."""
    outs = [shot[k] for k in OUTPUTS if k in shot]
    missing = [p for p in outs if not os.path.isfile(p)]
    if missing:
        return f"no {missing[0]} yet"
    try:
        with open(record_path(shot), encoding="utf-8") as fh:
            if json.load(fh).get("args") != args:
                return "the shot's settings changed since its last bake"
    except (OSError, ValueError, AttributeError):
        return f"no record of the last bake ({os.path.basename(record_path(shot))})"
    oldest = min(outs, key=lambda p: os.stat(p).st_mtime_ns)
    t_out = os.stat(oldest).st_mtime_ns
    for p in inputs_of(shot):
        if os.stat(p).st_mtime_ns >= t_out:
            return f"{p} is newer than {oldest}"
    return None


def write_record(shot: dict, args: list[str]) -> None:
    """The bake's settings beside its first output, written under a temporary name and renamed."""
    with replaced(record_path(shot), "bake record") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        json.dump({"shot": shot.get("name"), "args": args}, fh, indent=1)


def bake_command(blender: str, blend: str, args: list[str], project: str) -> list[str]:
    """bake_anim.py's command line under ``blender``: a Blender executable (``-b FILE -P``) or
    a Python with the bpy module (its program's name starts with "python"). A relative
    program path is taken from the project folder (the default, .venv/bin/python)."""
    cmd = shlex.split(blender, posix=os.name != "nt")
    if not cmd:
        raise Fail("the Blender command is empty")
    prog = cmd[0]
    if not os.path.isabs(prog) and (os.sep in prog or "/" in prog):
        cmd[0] = prog = os.path.normpath(os.path.join(project, prog))
    script = os.path.join(project, "scripts", "bake_anim.py")
    if re.match(r"python[\d.]*w?(\.exe)?$", os.path.basename(prog).lower()):
        return [*cmd, "-u", script, "--blend", blend, *args]
    return [*cmd, "-b", blend, "--python-exit-code", "1", "-P", script, "--", *args]


def run_echoed(cmd: list[str], cannot: str, watch) -> int:
    """Run ``cmd``, echo its output (stdout and stderr) line by line and hand each line to
    ``watch``; its exit code. ``cannot``: the start of the one-line error if it cannot start."""
    try:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, errors="replace", bufsize=1)
    except OSError as exc:
        raise Fail(f"{cannot} {cmd[0]} ({exc.strerror or exc})") from None
    for line in p.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        watch(line)
    return p.wait()


def bake(a) -> int:
    rules = read_path_mapping(a.path_mapping)
    label, shot, args = prepare(a.shots, a.index, rules)
    if "bundle" in shot and not os.path.isdir(shot["bundle"]):
        raise Fail(f"{label}: no such bundle folder {shot['bundle']}")
    for p in inputs_of(shot):
        if not os.path.isfile(p):
            raise Fail(f"{label}: no such file {p}")
    why = "forced" if a.force == "yes" else stale_reason(shot, args)
    if why is None:
        outs = ", ".join(shot[k] for k in OUTPUTS if k in shot)
        log.info(f"{label}: up to date, skipped ({outs} newer than the shot's inputs)")
        return 0
    cmd = bake_command(a.blender, shot["blend"], args, a.project)
    log.info(f"{label}: baking ({why}): {shlex.join(cmd)}")
    if os.path.exists(record_path(shot)):
        os.remove(record_path(shot))  # a bake that fails half-way leaves no record: the next run bakes again
    t0 = time.perf_counter()
    said = []

    def watch(line):
        if line.startswith("bake_anim: error:"):
            said.append(line.split("bake_anim: error:", 1)[1].strip())

    code = run_echoed(cmd, f"{label}: cannot run the Blender command", watch)
    if code != 0:
        reason = said[-1] if said else None
        if reason is None:
            reason = f"{os.path.basename(cmd[0])} exited {code} without a reason (see the lines above)"
        log.error("%s: %s", label, reason)
        return code if code > 0 else 2
    missing = [shot[k] for k in OUTPUTS if k in shot and not os.path.isfile(shot[k])]
    if missing:
        raise Fail(f"{label}: bake_anim.py finished but wrote no {missing[0]}")
    write_record(shot, args)
    log.info(f"{label}: baked in {time.perf_counter() - t0:.1f} s")
    return 0


# --- local runs through openjd -------------------------------------------------------------

def local(a) -> int:
    cmd = list(a.openjd)
    if cmd[:1] == ["--"]:
        cmd = cmd[1:]
    if not cmd:
        raise Fail("give the openjd command after --, e.g. -- openjd run farm/bake_shots.yaml -p ProjectDir=$PWD")
    shots = os.path.abspath(a.shots)
    n = check_all(shots)
    baked, skipped, failed = [], [], []
    for i in range(1, n + 1):
        run = [*cmd, "-p", f"ShotList={shots}", "-p", f"ShotCount={n}", "--task-param", f"Shot={i}"]
        log.info(f"shot {i} of {n}: {shlex.join(run)}")
        seen = {"up_to_date": False, "reason": None}

        def watch(line):
            if "farm_shot: " in line:
                msg = line[line.index("farm_shot: ") + len("farm_shot: "):].strip()
                seen["up_to_date"] |= ": up to date, skipped" in msg
                if msg.startswith("error: "):
                    seen["reason"] = msg[len("error: "):]

        code = run_echoed(run, "cannot run", watch)
        if code != 0:
            failed.append(seen["reason"] or f"shot {i}: openjd run exited {code} (see its log above)")
        else:
            (skipped if seen["up_to_date"] else baked).append(i)
    log.info(f"{n} shots: {len(baked)} baked, {len(skipped)} up to date, {len(failed)} failed")
    for r in failed:
        log.info(f"failed: {r}")
    return 1 if failed else 0


# --- command line --------------------------------------------------------------------------

def parse(argv):
    ap = argparse.ArgumentParser(prog="farm_shot.py", description="One shot of a shot list, baked by bake_anim.py")
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("bake", help="bake one shot (the task of farm/bake_shots.yaml)")
    b.add_argument("shots", help="the shot list (.json or .csv)")
    b.add_argument("index", type=int, help="which shot, from 1")
    b.add_argument("--blender", default=".venv/bin/python",
                   help="Blender executable, or a Python with the bpy module (a relative path: in the project folder)")
    b.add_argument("--project", default=ROOT, help="the project checkout (holds scripts/bake_anim.py)")
    b.add_argument("--force", choices=("no", "yes"), default="no", help="bake even when the outputs are up to date")
    b.add_argument("--path-mapping", metavar="RULES.json", help="Open Job Description path mapping rules for the list's paths")
    c = sub.add_parser("count", help="check the whole shot list; print its number of shots")
    c.add_argument("shots")
    loc = sub.add_parser("local", help="run an `openjd run` command once per shot, each in its own session")
    loc.add_argument("shots")
    loc.add_argument("openjd", nargs=argparse.REMAINDER, help="-- openjd run farm/bake_shots.yaml -p ...")
    return ap.parse_args(argv)


def main(argv) -> int:
    a = parse(argv)
    if a.cmd == "count":
        print(check_all(a.shots))
        return 0
    if a.cmd == "local":
        return local(a)
    a.project = os.path.abspath(a.project)
    return bake(a)


if __name__ == "__main__":
    run_main(main, "farm_shot", sys.argv[1:])  # its own arguments hold a "--" (local)
