"""``fit`` on files: fit the body to a scan file and save its parameters (and the detected
landmarks beside them)."""
from __future__ import annotations

from pathlib import Path

from ..core.inputs.io_guard import FilePlan, protecting
from ..core.inputs.params import save_body_params
from ..core.inputs.scan_sidecars import read_scan_inputs
from .errors import UsageError
from .files import check_output_file, prepare_body, read_scan_file, smplx_inputs, write_all
from .fitting import fit_scan_arrays
from .landmark_files import check_landmark_names, check_landmarks_near, landmarks_output, landmarks_writer, load_landmarks
from .progress import console_progress
from .registration import fit_report


def fit_file(scan_path, out_path, body_kind: str = "anny", smplx_model=None, units: str = "auto", up: str = "auto",
             facing: str = "auto", landmarks_path=None, overwrite: bool = False, progress=console_progress,
             keypoints: str = "auto", exclude_attribute: str | None = None) -> dict:
    """Fit the body to a scan file and save the parameters (the formats Load Body Parameters
    reads) and, when keypoints are detected, ``<out>_landmarks.json`` beside them.
    ``exclude_attribute``: scan faces marked by that vertex attribute are not fitted. No
    output may be an input (``core.io_guard``), whatever ``overwrite`` says."""
    out_path = Path(out_path)
    suffix = out_path.suffix.lower()
    if suffix not in (".json", ".npz", ".pkl"):
        raise UsageError(f"parameters file {out_path.name}: use .json (or .npz / .pkl for SMPL-X)")
    if suffix != ".json" and body_kind != "smplx":
        raise UsageError(f"parameters file {out_path.name}: {body_kind} parameters are saved as .json "
                         "(.npz / .pkl hold SMPL-X keys: --body smplx)")
    check_output_file(out_path, overwrite, "parameters file")
    lm_path = landmarks_output(out_path, keypoints, overwrite)
    plan = read_scan_inputs(FilePlan(), scan_path).read("--landmarks", landmarks_path)
    plan.read("SMPL-X model file", *smplx_inputs(smplx_model))
    plan.write("--out", out_path).write("landmarks file", lm_path)
    plan.check()
    with protecting(plan):
        landmarks = load_landmarks(landmarks_path)
        body, _ = prepare_body(body_kind, smplx_model)
        check_landmark_names(landmarks, body, Path(landmarks_path).name if landmarks_path else "")
        data = read_scan_file(scan_path, exclude_attribute)
        check_landmarks_near(landmarks, data["vertices"], Path(landmarks_path).name if landmarks_path else "")
        fit = fit_scan_arrays(data["vertices"], data["faces"], body, units, up, facing, landmarks, progress,
                              keypoints, Path(scan_path).name)
        files = [(out_path, lambda p: save_body_params(p, fit.params, body))]
        if lm_path is not None:
            files.append((lm_path, landmarks_writer(fit, body)))
        write_all(None, files)
    out = {"params": str(out_path), "fit": fit_report(fit)}
    if exclude_attribute:
        out["excluded_faces"] = data["excluded_faces"]
    if lm_path is not None:
        out["landmarks"] = str(lm_path)
    return out
