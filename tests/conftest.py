import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
os.environ.setdefault("ANNY_CACHE_DIR", os.path.join(ROOT, ".cache", "anny"))

BODY_PATH = os.path.join(ROOT, "models", "bodies", "anny_default.npz")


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
