"""Build the extension zips: ``python scripts/build_extension.py`` (``make extension``).

Stages ``build/extension/`` (the add-on package, the top-level ``blender_manifest.toml`` beside
its ``__init__.py``, the default model bundle under ``models/``, the wheels the manifest lists),
then runs Blender's own extension CLI (``blender_ext.py build --split-platforms`` and
``validate``) from the bpy package: one zip per platform of the manifest,
``dist/cape_clothing-<version>-<platform>.zip``, each with only its platform's wheels (the
CPython 3.11 and 3.13 ones; Blender installs the one of its own Python). Wheels are downloaded
once into ``.cache/wheels`` (pip, PyPI) and reused.

``--bundle PATH`` packages another bundle folder as the extension's default bundle (staged under
``models/cape-anny-default``, where the add-on looks). A bundle whose manifest is not
redistributable (one trained on the CAPE dataset, or on the user's SMPL mesh: licensed
non-commercial, not to be shared) is refused before anything is staged or written.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STAGE = os.path.join(ROOT, "build", "extension")
WHEEL_CACHE = os.path.join(ROOT, ".cache", "wheels")
#: the add-on's default bundle folder name (cape_addon/blender/io/state.py DEFAULT_BUNDLE_NAME)
DEFAULT_BUNDLE_NAME = "cape-anny-default"
BUNDLE = os.path.join(ROOT, "models", DEFAULT_BUNDLE_NAME)
PLATFORM_TAGS = {"manylinux": "manylinux_2_28_x86_64", "win_amd64": "win_amd64", "macosx": "macosx_14_0_arm64"}


def blender_ext() -> str:
    import importlib.util

    spec = importlib.util.find_spec("bpy")  # the CLI ships inside the bpy package (not imported)
    if spec is None or not spec.origin:
        raise SystemExit("the bpy package is not installed in this Python")
    base = os.path.dirname(spec.origin)
    for ver in sorted(os.listdir(base), reverse=True):
        p = os.path.join(base, ver, "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")
        if os.path.isfile(p):
            return p
    raise SystemExit("blender_ext.py not found inside the bpy package")


def fetch_wheel(filename: str) -> str:
    """Download one wheel named in the manifest (exact file name) into the cache."""
    path = os.path.join(WHEEL_CACHE, filename)
    if os.path.isfile(path):
        return path
    os.makedirs(WHEEL_CACHE, exist_ok=True)
    name, version = filename.split("-")[:2]
    m = re.search(r"-(cp\d+)-(cp\d+|abi3|none)-(.+)\.whl$", filename)
    py = f"{m.group(1)[2]}.{m.group(1)[3:]}" if m else "3.11"  # cp313 -> 3.13
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "-d", WHEEL_CACHE,
           f"{name}=={version}", "--python-version", py]
    if m:  # platform wheel
        plat = m.group(3).split(".")[-1]
        cmd += ["--platform", plat, "--implementation", "cp"]
    else:
        cmd += ["--platform", "any", "--implementation", "py"]
    subprocess.run(cmd, check=True)
    if not os.path.isfile(path):
        raise SystemExit(f"pip did not produce {filename} (got {sorted(os.listdir(WHEEL_CACHE))})")
    return path


def check_bundle(path: str) -> None:
    """Raise SystemExit naming the bundle and its licence unless it is a valid bundle that may be
    redistributed (``redistributable`` in its manifest, :func:`cape_addon.core.bundle.is_redistributable`)."""
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    from cape_addon.core.bundle import BundleError, load_bundle

    try:
        bundle = load_bundle(path, check_networks=False)
    except (BundleError, OSError) as exc:
        raise SystemExit(f"build_extension: cannot package {path}: {exc}") from exc
    if not bundle.redistributable:
        raise SystemExit(f"build_extension: refusing to package the bundle {bundle.name!r} ({path}): it is not "
                         f"redistributable (licence: {bundle.licence}). An extension zip is shared, so it may hold only "
                         f"a redistributable bundle (the default, {BUNDLE}); keep this one on your machine and choose it "
                         "in the add-on's preferences or the object's CAPE panel instead. Nothing was built.")


def stage(bundle: str = BUNDLE) -> dict:
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        manifest = tomllib.load(fh)
    if os.path.isdir(STAGE):
        shutil.rmtree(STAGE)
    shutil.copytree(os.path.join(ROOT, "cape_addon"), STAGE, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy2(os.path.join(ROOT, "blender_manifest.toml"), STAGE)
    shutil.copytree(bundle, os.path.join(STAGE, "models", DEFAULT_BUNDLE_NAME))
    os.makedirs(os.path.join(STAGE, "wheels"))
    for rel in manifest["wheels"]:
        shutil.copy2(fetch_wheel(os.path.basename(rel)), os.path.join(STAGE, rel))
    return manifest


def zip_paths(manifest: dict, out: str) -> dict[str, str]:
    """{platform: the zip Blender's CLI names for it} (``<id>-<version>-<platform>.zip``)."""
    return {p: os.path.join(out, f"{manifest['id']}-{manifest['version']}-{p.replace('-', '_')}.zip")
            for p in manifest["platforms"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "dist"))
    ap.add_argument("--bundle", default=BUNDLE, help="the model bundle folder to package as the default "
                    f"(default {os.path.relpath(BUNDLE, ROOT)}); it must be redistributable")
    a = ap.parse_args(argv)
    bundle = os.path.abspath(a.bundle)
    check_bundle(bundle)  # before anything is staged or written
    m = stage(bundle)
    os.makedirs(a.out, exist_ok=True)
    zips = zip_paths(m, a.out)
    for z in [*zips.values(), os.path.join(a.out, f"{m['id']}-{m['version']}.zip")]:  # (the one-zip build before)
        if os.path.exists(z):
            os.remove(z)
    cli = blender_ext()
    subprocess.run([sys.executable, cli, "build", "--source-dir", STAGE, "--output-dir", a.out, "--split-platforms"], check=True)
    for platform, z in zips.items():
        if not os.path.isfile(z):
            raise SystemExit(f"Blender's extension CLI did not write {z}")
        subprocess.run([sys.executable, cli, "validate", z], check=True)
        print(f"built {z} ({os.path.getsize(z) / 1e6:.1f} MB, {platform})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
