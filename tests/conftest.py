import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
os.environ.setdefault("ANNY_CACHE_DIR", os.path.join(ROOT, ".cache", "anny"))

BODY_PATH = os.path.join(ROOT, "models", "bodies", "anny_default.npz")

# ---- anny's cache: built once per machine (~3 min of one core, 790 MB), on first use. On a fresh
# clone the session builds it in the background from its start, in a folder of its own that is
# moved into place only when complete, and the tests that need anny run last (fixture anny_cache).
_WARMUP = None


def _cache_files(folder):
    import glob

    return glob.glob(os.path.join(folder, "**", "*.safetensors"), recursive=True)


def pytest_sessionstart(session):
    global _WARMUP
    import importlib.util
    import subprocess
    import tempfile

    cache = os.environ["ANNY_CACHE_DIR"]
    if _cache_files(cache) or importlib.util.find_spec("anny") is None:
        return
    os.makedirs(os.path.dirname(os.path.abspath(cache)), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="anny_warmup_", dir=os.path.dirname(os.path.abspath(cache)))
    code = "from capenet.body.anny_body import load_anny; load_anny()"
    env = dict(os.environ, ANNY_CACHE_DIR=tmp, PYTHONPATH=ROOT)
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _WARMUP = (proc, tmp, cache)


def _finish_warmup(wait: bool) -> None:
    """Wait for the background build (or stop it) and move a complete cache into place."""
    global _WARMUP
    import shutil

    if _WARMUP is None:
        return
    proc, tmp, cache = _WARMUP
    _WARMUP = None
    if not wait:
        proc.kill()
    if proc.wait() == 0 and wait:
        for f in _cache_files(tmp):
            dst = os.path.join(cache, os.path.relpath(f, tmp))
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            os.replace(f, dst)
    shutil.rmtree(tmp, ignore_errors=True)


def pytest_sessionfinish(session, exitstatus):
    _finish_warmup(wait=False)


def pytest_collection_modifyitems(session, config, items):
    late = [i for i in items if "anny_cache" in getattr(i, "fixturenames", ())]
    items[:] = [i for i in items if "anny_cache" not in getattr(i, "fixturenames", ())] + late


@pytest.fixture(scope="session")
def anny_cache():
    """anny's cache, complete (the session's background build finished and moved into place)."""
    _finish_warmup(wait=True)
    return os.environ["ANNY_CACHE_DIR"]


@pytest.fixture(scope="session")
def root():
    return ROOT


@pytest.fixture(scope="session")
def body():
    from cape_addon.core.body import Body

    return Body.load(BODY_PATH)


@pytest.fixture(scope="session")
def body_mesh(body):
    """(V (13718, 3) float64 metres, F (27420, 3) int64): the project's default body (anny).

    This is the only place that knows where the body mesh comes from.
    """
    return body.vertices, body.faces


@pytest.fixture(scope="session")
def body_hier(body_mesh):
    from capenet.mesh import build_hierarchy

    return build_hierarchy(*body_mesh, n_down=4)


@pytest.fixture(scope="session")
def dec_mesh(body_mesh):
    """The body decimated to 6,890 vertices (SMPL's count): (V (6890, 3), F (F', 3))."""
    from capenet.mesh import decimate_qem

    V, F = body_mesh
    keep, nf = decimate_qem(V, F, 6890)
    return V[keep], nf


@pytest.fixture(scope="session")
def dec_hier(dec_mesh):
    from capenet.mesh import build_hierarchy

    return build_hierarchy(*dec_mesh, n_down=4)
