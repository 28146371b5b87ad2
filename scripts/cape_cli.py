"""Shared by the command-line scripts: find the CAPE add-on, run its operators, fail in one line."""
from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Fail(Exception):
    """An error for the user: printed as one line, exit code 1."""


def ensure_addon() -> str:
    """Register the CAPE operators: the installed extension if present, else this checkout's.
    Returns where the add-on came from."""
    import bpy

    if getattr(bpy.types, "CAPE_OT_bake", None) is not None:
        return bpy.types.CAPE_OT_bake.__module__.rsplit(".blender", 1)[0]
    import addon_utils

    for mod in addon_utils.modules(refresh=False):
        if mod.__name__.endswith(".cape_clothing"):
            addon_utils.enable(mod.__name__, default_set=False)
            if getattr(bpy.types, "CAPE_OT_bake", None) is not None:
                return mod.__name__
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    import cape_addon

    cape_addon.register()
    return "checkout " + os.path.join(ROOT, "cape_addon")


def addon_module(bpy, name: str):
    """A submodule of the registered add-on (installed extension or checkout)."""
    from importlib import import_module

    pkg = bpy.types.CAPE_OT_bake.__module__.rsplit(".blender", 1)[0]
    return import_module(f"{pkg}.{name}")


def op(fn, **kw):
    """Run an operator; turn its error report into Fail(message)."""
    try:
        r = fn(**kw)
    except RuntimeError as exc:
        msg = str(exc).strip()
        for prefix in ("Error: ", "Warning: "):
            if msg.startswith(prefix):
                msg = msg[len(prefix):]
        raise Fail(msg.splitlines()[0]) from None
    if "FINISHED" not in r:
        raise Fail(f"{fn.idname_py()} did not finish ({', '.join(r)})")


def script_args() -> list[str]:
    """Arguments after ``--`` (Blender) or after the script name (python)."""
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


def _user_error(exc: Exception) -> bool:
    """Whether ``exc`` is one of the registered add-on's user errors (``blender.io.report.USER_ERRORS``)."""
    try:
        import bpy

        return isinstance(exc, addon_module(bpy, "blender.io.report").USER_ERRORS)
    except Exception:
        return False


def _internal(exc: Exception, prog: str) -> str:
    """The add-on's internal-error line (its report file holds the traceback and versions), or
    the exception itself where the add-on is not importable."""
    try:
        import bpy

        return addon_module(bpy, "blender.io.report").internal_error(exc, prog)
    except Exception:  # noqa: BLE001
        return f"{exc.__class__.__name__}: {exc}"


def run_main(main, prog: str) -> None:
    try:
        code = main(script_args())
    except Fail as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr, flush=True)
        code = 1
    except Exception as exc:
        if _user_error(exc):  # the add-on's own user errors (a bad bundle, a body it cannot dress)
            print(f"{prog}: error: {exc}", file=sys.stderr, flush=True)
            code = 1
        else:  # a bug: still one line (the traceback in a report file), and exit 2
            print(f"{prog}: error: {_internal(exc, prog)}", file=sys.stderr, flush=True)
            code = 2
    sys.exit(code)
