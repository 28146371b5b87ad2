"""Bundle licences: the manifest's ``licence`` and ``redistributable``, decided at export from the
provenance and the body; ``make extension`` refuses a bundle that is not redistributable.

(The export of a bundle trained on a fake CAPE release, on SMPL topology, and the extension
dressing a user's SMPL rig with it: tests/test_extension.py.)"""
import importlib.util
import json
import os
import shutil

import numpy as np
import pytest

from cape_addon.core.body import Body
from cape_addon.core.bundle import BundleError, load_bundle, read_manifest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUNDLE = os.path.join(ROOT, "models", "cape-anny-default")


def refused_by_build_extension(bundle, tmp_path, monkeypatch) -> str:
    """Run ``scripts/build_extension.py --bundle BUNDLE`` (its main, in this process), staging into
    ``tmp_path``, with the wheel download and Blender's CLI replaced by failures (a build that
    does not refuse fails at once, downloading and running nothing). Returns the refusal message;
    asserts that nothing was staged or written."""
    spec = importlib.util.spec_from_file_location("build_extension_under_test", os.path.join(ROOT, "scripts", "build_extension.py"))
    be = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(be)
    stage, out = tmp_path / "stage", tmp_path / "dist"

    def went_on(*a, **k):
        raise AssertionError(f"build_extension went on to package {bundle}, which is not redistributable")

    monkeypatch.setattr(be, "STAGE", str(stage))
    for name in ("fetch_wheel", "blender_ext", "stage"):
        monkeypatch.setattr(be, name, went_on)
    with pytest.raises(SystemExit) as exc:
        be.main(["--bundle", str(bundle), "--out", str(out)])
    assert not stage.exists() and not out.exists()
    return str(exc.value)


@pytest.fixture
def copy(tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(BUNDLE, dst)
    return dst


def edit_manifest(path, drop=(), **changes):
    m = json.loads((path / "bundle.json").read_text())
    m.update(changes)
    for k in drop:
        del m[k]
    (path / "bundle.json").write_text(json.dumps(m))


def test_the_shipped_bundle_is_redistributable():
    b = load_bundle(BUNDLE, check_networks=False)
    assert b.manifest["redistributable"] is True and b.redistributable and b.licence == "Apache-2.0"


@pytest.mark.parametrize("value", ["yes", 1, None, "false"])
def test_redistributable_must_be_a_bool(copy, value):
    edit_manifest(copy, redistributable=value)
    with pytest.raises(BundleError, match="redistributable must be true or false") as err:
        read_manifest(str(copy))
    assert str(copy) in str(err.value)


@pytest.mark.parametrize("licence,redistributable,expect", [
    ("Apache-2.0", False, False),  # the key decides where it is there
    ("Non-commercial research only", True, True),
    ("Apache-2.0", None, True),  # an older bundle without the key: the open licence only
    ("Non-commercial research only", None, False),
])
def test_redistributable_from_the_manifest_or_an_open_licence(copy, licence, redistributable, expect):
    if redistributable is None:
        edit_manifest(copy, drop=["redistributable"], licence=licence)
    else:
        edit_manifest(copy, licence=licence, redistributable=redistributable)
    b = load_bundle(copy, check_networks=False)
    assert b.redistributable is expect and b.licence == licence


@pytest.fixture(scope="module")
def other_body():
    """A body that is not the open one, for the user's SMPL body: the fake CAPE release's capsule
    with its made-up SMPL rig (tests/fixtures_cape.py), in SMPL's frame."""
    import tests.fixtures_cape as fx
    from cape_addon.core.body import SMPL_JOINT_NAMES, SMPL_PARENTS

    V, F = fx.capsule()
    m = fx.fake_smpl_model(V, F)
    return Body(vertices=V, faces=F, joints=m["J_regressor"] @ V, parents=np.array(SMPL_PARENTS),
                joint_names=SMPL_JOINT_NAMES, weights=m["weights"], smpl_to_body=np.eye(3))


def test_the_licence_follows_the_provenance_and_the_body(body, other_body, tmp_path):
    """Open body and open data: Apache-2.0, redistributable, the anny attribution. Trained on a
    CAPE release, or a body read from a CAPE conversion (its meta.json): the non-commercial terms,
    not redistributable, an attribution naming SMPL (and CAPE) and not anny. Any other body: an
    unknown licence, not redistributable."""
    from capenet.export import CAPE_LICENCE, SMPL_LICENCE, UNKNOWN_LICENCE, bundle_licence

    sim = {"data": {"source": "blender-cloth-simulation", "path": "data/simulated"}}
    lic = bundle_licence(body, sim, os.path.join(ROOT, "models", "bodies", "anny_default.npz"))
    assert (lic["licence"], lic["redistributable"]) == ("Apache-2.0", True)
    assert "derived from the `anny`" in lic["attribution"] and "Licence of this bundle: Apache-2.0" in lic["attribution"]
    assert bundle_licence(body, {"data": "none"})["redistributable"] is True  # an untrained placeholder

    smpl = other_body
    conv = tmp_path / "cape" / "male"
    conv.mkdir(parents=True)
    smpl.save(conv / "body.npz")
    (conv / "meta.json").write_text(json.dumps({"source": "cape", "vertex_count": smpl.n_vertices}))
    cape = {"data": {"source": "cape", "path": "data/cape/male"}}
    for prov, path, licence in [(cape, str(conv / "body.npz"), CAPE_LICENCE), (cape, None, CAPE_LICENCE),
                                ({"data": "none"}, str(conv / "body.npz"), SMPL_LICENCE)]:
        lic = bundle_licence(smpl, prov, path)
        assert (lic["licence"], lic["redistributable"]) == (licence, False), (prov, path)
        att = lic["attribution"]
        assert "NOT redistributable" in att and "SMPL" in att and licence in att and "derived from the `anny`" not in att
        assert ("They were trained on the CAPE dataset" in att) == (licence == CAPE_LICENCE)
    # CAPE data on the open body's topology is still CAPE's
    assert bundle_licence(body, cape)["redistributable"] is False
    for text in (CAPE_LICENCE, SMPL_LICENCE):
        assert "Non-commercial" in text and "not redistributable" in text and "SMPL" in text
    assert "CAPE dataset" in CAPE_LICENCE
    # a body of unknown origin (not the open body's topology, no CAPE conversion beside it)
    smpl.save(tmp_path / "other.npz")
    lic = bundle_licence(smpl, sim, str(tmp_path / "other.npz"))
    assert (lic["licence"], lic["redistributable"]) == (UNKNOWN_LICENCE, False)
    assert "derived from the `anny`" not in lic["attribution"]


def test_export_writes_the_licence_and_the_frame_of_the_body(other_body, tmp_path):
    """write_bundle's manifest and ATTRIBUTION.md, for a body read from a CAPE conversion (SMPL's
    frame: Y up, facing +Z) and for the open body (Z up, facing -Y)."""
    import torch

    from capenet.config import load_config
    from capenet.export import SMPL_LICENCE, body_hierarchy, untrained_model, write_bundle

    from tests.test_train import TINY_NETWORK

    (tmp_path / "tiny.toml").write_text(TINY_NETWORK)
    cfg = load_config(str(tmp_path / "tiny.toml")).network
    smpl = other_body
    conv = tmp_path / "converted"
    conv.mkdir()
    smpl.save(conv / "body.npz")
    (conv / "meta.json").write_text(json.dumps({"source": "cape"}))
    torch.manual_seed(0)
    model = untrained_model(body_hierarchy(smpl), cfg)
    out = write_bundle(model, smpl, str(tmp_path / "b"), "b", trained=False, provenance={"data": "none"}, metrics={},
                       body_path=str(conv / "body.npz"))
    b = load_bundle(out)
    assert b.manifest["licence"] == SMPL_LICENCE and b.manifest["redistributable"] is False and not b.redistributable
    assert (b.manifest["up_axis"], b.manifest["forward_axis"]) == ("Y", "+Z")
    att = (tmp_path / "b" / "ATTRIBUTION.md").read_text()
    assert "is the SMPL body model of whoever exported" in att and "derived from the `anny`" not in att
    from cape_addon.core.runtime import bundle_to_zup

    assert np.allclose(bundle_to_zup(b) @ np.array([0.0, 1.0, 0.0]), [0, 0, 1])  # Add Body stands it up in Blender


def test_build_extension_refuses_a_bundle_that_is_not_redistributable(copy, tmp_path, monkeypatch):
    licence = "Non-commercial research only; not redistributable (a test licence)"
    edit_manifest(copy, redistributable=False, licence=licence, name="restricted-test")
    msg = refused_by_build_extension(copy, tmp_path, monkeypatch)
    assert "refusing to package the bundle 'restricted-test'" in msg and str(copy) in msg
    assert f"licence: {licence}" in msg and "not redistributable" in msg
    # an older manifest without the key, under a licence that is not open: refused too
    edit_manifest(copy, drop=["redistributable"])
    assert "refusing to package" in refused_by_build_extension(copy, tmp_path, monkeypatch)
    # a broken bundle is not packaged either
    os.remove(copy / "body.npz")
    assert "missing file body.npz" in refused_by_build_extension(copy, tmp_path, monkeypatch)
