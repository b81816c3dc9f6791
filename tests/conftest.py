"""Shared fixtures: the embedded body, its sub-template, a self-made SMPL-X file."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# keep test caches out of the user's home
os.environ.setdefault("SHERT_CACHE_DIR", str(Path(tempfile.gettempdir()) / "shert-test-cache"))


@pytest.fixture(scope="session")
def anny_body():
    from shert_addon.core.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="session")
def anny_subtemplate(anny_body):
    from shert_addon.core.registration.subtemplate import build_subtemplate

    return build_subtemplate(anny_body)


@pytest.fixture(scope="session")
def smplx_file(tmp_path_factory) -> Path:
    from smplx_fixture import make_smplx_file

    return make_smplx_file(tmp_path_factory.mktemp("smplx") / "SMPLX_NEUTRAL.npz")


@pytest.fixture(scope="session")
def smplx_expr_dir(tmp_path_factory) -> Path:
    """A folder with a self-made SMPL-X file that has expression columns and non-zero posedirs."""
    from smplx_fixture import make_smplx_file

    return make_smplx_file(tmp_path_factory.mktemp("smplx_expr") / "SMPLX_NEUTRAL.npz", expressions=10,
                           correctives=True).parent


@pytest.fixture(scope="session")
def smplx_body(smplx_file):
    from shert_addon.core.body import load_body_model

    return load_body_model("smplx", smplx_file.parent)


@pytest.fixture(scope="module")
def addon():
    """The add-on registered in the bpy module, on an empty scene (emptied again after the module)."""
    import shert_addon
    from shert_addon.blender.io import reset_scene

    reset_scene()
    shert_addon.register()
    yield
    shert_addon.unregister()
    reset_scene()
