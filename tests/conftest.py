import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
os.environ.setdefault("ANNY_CACHE_DIR", os.path.join(ROOT, ".cache", "anny"))
# Under pytest-xdist (make test) the workers share the cores: torch (OpenMP) in each worker and in
# the processes it starts takes its share of them, not all of them (two workers of two spinning
# OpenMP threads each on two cores made the training tests 4 times slower)
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))))

BODY_PATH = os.path.join(ROOT, "models", "bodies", "anny_default.npz")

# ---- anny's cache: built once per machine (~3 min of one core, 790 MB), on first use. On a fresh
# clone the session builds it in the background from its start, in a folder of its own that is
# moved into place only when complete, and the tests that need anny run last (fixture anny_cache).
# The build holds an exclusive lock on ANNY_CACHE_DIR + ".lock" for as long as it runs; the
# fixture takes the lock shared, so it waits for the build in any process (pytest-xdist workers).
_WARMUP = None

_BUILD = """import os, shutil, sys
from capenet.body.anny_body import load_anny
load_anny()  # into ANNY_CACHE_DIR = the temporary folder
tmp, cache = sys.argv[1], sys.argv[2]
os.makedirs(cache, exist_ok=True)
for name in os.listdir(tmp):  # one rename per top-level folder: the cache appears whole
    if not os.path.exists(os.path.join(cache, name)):
        os.rename(os.path.join(tmp, name), os.path.join(cache, name))
shutil.rmtree(tmp, ignore_errors=True)
"""


def _cache_files(folder):
    import glob

    return glob.glob(os.path.join(folder, "**", "*.safetensors"), recursive=True)


def _lock_path():
    return os.path.abspath(os.environ["ANNY_CACHE_DIR"]) + ".lock"


def pytest_sessionstart(session):
    global _WARMUP
    import fcntl
    import importlib.util
    import subprocess
    import tempfile

    if hasattr(session.config, "workerinput"):
        return  # a pytest-xdist worker: the controlling process started the build
    cache = os.path.abspath(os.environ["ANNY_CACHE_DIR"])
    if _cache_files(cache) or importlib.util.find_spec("anny") is None:
        return
    os.makedirs(os.path.dirname(cache), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="anny_warmup_", dir=os.path.dirname(cache))
    lock = open(_lock_path(), "w")
    fcntl.flock(lock, fcntl.LOCK_EX)
    env = dict(os.environ, ANNY_CACHE_DIR=tmp, PYTHONPATH=ROOT)
    with open(cache + ".build.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", _BUILD, tmp, cache], env=env, pass_fds=(lock.fileno(),),
                                stdout=log, stderr=subprocess.STDOUT)
    lock.close()  # the build keeps the lock until it exits
    _WARMUP = (proc, tmp)


def pytest_sessionfinish(session, exitstatus):
    import shutil

    if _WARMUP is not None:  # a build no test waited for: stopped, its partial folder removed
        proc, tmp = _WARMUP
        proc.kill()
        proc.wait()
        shutil.rmtree(tmp, ignore_errors=True)


#: the slowest modules (several minutes between them), started first so that pytest-xdist's
#: ``--dist loadfile`` workers finish together; the others follow in their own order
SLOW_FIRST = ("test_simulated.py", "test_extension.py", "test_train.py", "test_ddp.py")


def pytest_collection_modifyitems(session, config, items):
    def key(item):
        name = os.path.basename(str(item.fspath))
        rank = SLOW_FIRST.index(name) if name in SLOW_FIRST else len(SLOW_FIRST)
        return "anny_cache" in getattr(item, "fixturenames", ()), rank

    items.sort(key=key)  # stable: each module keeps its own order


@pytest.fixture(scope="session")
def anny_cache():
    """anny's cache, complete: waits for the session's background build (in whichever process)."""
    import fcntl

    with open(_lock_path(), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_SH)
    cache = os.path.abspath(os.environ["ANNY_CACHE_DIR"])
    if not _cache_files(cache):  # the background build failed: say why, rather than build it in every worker
        try:
            with open(cache + ".build.log") as fh:
                why = fh.read()[-2000:]
        except OSError:
            why = "no build was started (is anny installed?)"
        pytest.fail(f"anny's cache {cache} could not be built:\n{why}")
    return cache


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
    from capenet.mesh import HIERARCHY_CACHE, cached_hierarchy  # the one training and export use

    return cached_hierarchy(*body_mesh, HIERARCHY_CACHE, n_down=4)


@pytest.fixture(scope="session")
def dec_mesh(body_mesh):
    """The body decimated to 6,890 vertices (SMPL's count): (V (6890, 3), F (F', 3))."""
    from capenet.mesh import DECIMATION_CACHE, cached_decimation

    V, F = body_mesh
    keep, nf = cached_decimation(V, F, 6890, DECIMATION_CACHE)
    return V[keep], nf


@pytest.fixture(scope="session")
def dec_hier(dec_mesh):
    from capenet.mesh import HIERARCHY_CACHE, cached_hierarchy

    return cached_hierarchy(*dec_mesh, HIERARCHY_CACHE, n_down=4)


def write_motion_bundle(out: str, body, hier, window_s: float = 0.6, dynamic_std: float = 0.3, seed: int = 5):
    """An untrained motion model (default config with a motion window; the dynamic head's last
    layer random, so that the motion visibly moves the clothing) exported as a bundle at ``out``;
    returns the model."""
    import torch

    from capenet.config import load_config
    from capenet.export import untrained_model, write_bundle

    torch.manual_seed(seed)
    cfg = load_config(os.path.join(ROOT, "configs", "default.toml"))
    cfg.network.dec_output_scale = 0.5  # clothing-sized offsets from an untrained network
    cfg.network.motion_window_s, cfg.network.motion_rate = window_s, 15.0
    model = untrained_model(hier, cfg.network)
    with torch.no_grad():
        torch.nn.init.normal_(model.decoder.dynamic.mlp[-1].weight, std=dynamic_std)
    write_bundle(model, body, out, "motion-test", trained=False, provenance={"data": "none"}, metrics={})
    return model


@pytest.fixture(scope="session")
def motion_bundle(tmp_path_factory, body, body_hier):
    """(model, bundle folder) of :func:`write_motion_bundle`."""
    out = str(tmp_path_factory.mktemp("motion") / "bundle")
    return write_motion_bundle(out, body, body_hier), out
