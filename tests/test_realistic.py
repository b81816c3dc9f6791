"""The realistic synthetic family (loose garments, fists, hair): such scans are fitted and
registered with warnings, never refused; a skirt is detected, the legs under it come
from the body model and the skirt is kept as a garment mesh."""
import numpy as np
import pytest

from shert_addon.core.registration.garments import detect_skirt
from shert_addon.core.inputs.scan import ScanData
from shert_addon.devkit.realistic import make_realistic_subject
from shert_addon.devkit.subjects import make_subject

SKIRT_SEED = 2007  # draws hair and a knee-length skirt


@pytest.fixture(scope="module")
def skirted(anny_body):
    s = make_realistic_subject(anny_body, SKIRT_SEED, scan_triangles=30_000)
    assert "skirt" in s.tags
    return s


def test_skirts_are_detected_and_trousers_are_not(anny_body, skirted):
    band = detect_skirt(skirted.scan.vertices, skirted.scan.faces)
    assert band is not None and 0.3 < band.z_bottom < band.z_top < 1.2
    tight = make_subject(anny_body, seed=3, scan_triangles=30_000)
    assert detect_skirt(tight.scan.vertices, tight.scan.faces) is None


@pytest.mark.slow
def test_a_skirted_scan_is_fitted_and_registered_not_refused(anny_body, anny_subtemplate, skirted):
    from shert_addon.core.fitting import fit_body
    from shert_addon.services.registration import register_scan

    fit = fit_body(skirted.scan.vertices, skirted.scan.faces, anny_body, keypoints="none")
    assert any("skirt" in w for w in fit.warnings)
    assert fit.details["garment"] is not None  # the fit's detection, handed on (not detected twice)
    scan = ScanData(fit.frame.apply(skirted.scan.vertices), skirted.scan.faces)
    result = register_scan(scan, anny_subtemplate, fit.params, texture_resolution=None,
                           band=fit.details["garment"]).result
    assert result.garment == "skirt" and result.hole_fraction < 0.6
    # the skirt kept as a garment mesh: cut from the scan, posed back onto it by the rig
    g = result.garment_mesh
    assert g is not None and len(g.faces) > 1000
    np.testing.assert_array_equal(g.vertices, scan.vertices[np.unique(scan.faces[g.scan_faces])])
    skinning = anny_subtemplate.pose(result.params.shape, result.params.pose).skinning
    np.testing.assert_allclose(g.posed(skinning), g.vertices, atol=1e-6)
    # the legs under the skirt are the body's (holes completed), not pulled onto the skirt
    from shert_addon.core.body.limbs import limb_mask, vertex_limbs

    limbs, names = vertex_limbs(anny_body.bone_names, anny_subtemplate.skin_indices, anny_subtemplate.skin_weights)
    thighs = limb_mask(limbs, names, ("thigh",))
    assert result.hole_mask[thighs].mean() > 0.8 and np.abs(result.displacement[thighs]).max() < 0.05
