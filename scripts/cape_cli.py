"""Shared by the command-line scripts: find the CAPE add-on, run its operators, fail in one line,
and their messages through :mod:`logging`: each script logs to ``cape.scripts.<its name>``
(:func:`script_log`), info on stdout as ``<name>: message``, warnings and errors on stderr as
``<name>: warning: message`` (``error: ``)."""
from __future__ import annotations

import logging
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.append(ROOT)  # the checkout's pure core (stdlib and numpy only), after any installed add-on
from cape_addon.core.console import Console  # noqa: E402


class Fail(Exception):
    """An error for the user: printed as one line, exit code 1."""


class Bug(Exception):
    """An operator's internal error (a bug, its traceback in the report file the line names):
    printed as one line, exit code 2."""


#: how an operator's error report of an internal error begins (:func:`report.internal_error`)
INTERNAL = "CAPE internal error in "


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
        raise (Bug if msg.startswith(INTERNAL) else Fail)(msg.splitlines()[0]) from None
    if "FINISHED" not in r:
        raise Fail(f"{fn.idname_py()} did not finish ({', '.join(r)})")


def script_log(prog: str, level: int = logging.INFO) -> logging.Logger:
    """The logger ``cape.scripts.<prog>``, set up once: records up to info go to stdout,
    warnings and errors to stderr, each one line prefixed with ``prog``."""
    log = logging.getLogger(f"cape.scripts.{prog}")
    if not log.handlers:
        out, err = Console(prog), Console(prog, err=True)
        out.addFilter(lambda r: r.levelno <= logging.INFO)
        err.setLevel(logging.WARNING)
        for h in (out, err):
            log.addHandler(h)
        log.propagate = False
    log.setLevel(level)
    return log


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


def _internal(exc: Exception, prog: str) -> str | None:
    """The add-on's internal-error line (its report file holds the traceback and versions), or
    None where the add-on is not importable (a pure-Python script such as farm_shot.py)."""
    try:
        import bpy

        return addon_module(bpy, "blender.io.report").internal_error(exc, prog)
    except Exception:  # noqa: BLE001
        return None


def run_main(main, prog: str, args: list[str] | None = None) -> None:
    """Run ``main(args)`` (default: :func:`script_args`) and exit with its code: a user error
    (:class:`Fail`, the add-on's own) is one ``<prog>: error:`` line and exit 1, anything else
    a bug, told in one line naming its report file, exit 2."""
    log = script_log(prog)
    try:
        code = main(script_args() if args is None else args)
    except Fail as exc:
        log.error("%s", exc)
        code = 1
    except Bug as exc:  # an operator's internal error: its line names the report file
        log.error("%s", exc)
        code = 2
    except Exception as exc:
        if _user_error(exc):  # the add-on's own user errors (a bad bundle, a body it cannot dress)
            log.error("%s", exc)
            code = 1
        else:  # a bug: still one line (the traceback in a report file), and exit 2
            line = _internal(exc, prog)
            if line is None:  # no report file to name: the traceback goes to stderr
                log.error("internal error (a bug, not your input): %s: %s", type(exc).__name__, exc, exc_info=exc)
            else:
                log.error("%s", line)
            code = 2
    sys.exit(code)
