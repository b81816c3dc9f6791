"""``register`` on files: a scan file (or an SDF grid, a mesh as an SDF, an ECON / ICON
folder) in, a rigged result file out, with the fitted parameters, landmarks, a report and a
preview beside it. ``register_file(RegisterRequest)`` runs it in named steps: outputs
checked, the run's file plan checked (no output may be an input), the inputs read, the body
fitted or its parameters loaded, the registration, the Blender objects, the report, and the
files written last, all or none. The command line, the batch runner and the tests build a
request; every setting's spelling and default come from ``settings``."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..core.body import BodyModel
from ..core.inputs.io_guard import FilePlan, protecting
from ..core.inputs.params import BodyParams, load_body_params, save_body_params
from ..core.inputs.scan import ScanData
from ..core.inputs.scan_checks import ScanError
from ..core.inputs.scan_orientation import orientation_problem
from ..core.inputs.scan_sidecars import read_scan_inputs
from ..core.metrics.measures import target_index
from ..core.metrics.picture import write_png
from ..core.metrics.preview import result_picture
from ..core.registration.garments import DETECT
from ..core.registration.pipeline import DEFAULT_T_CONNECT, CoverageError
from ..core.registration.subtemplate import SubTemplate
from ..core.registration.targets import index_builds
from . import inputs, settings
from .errors import UsageError
from .files import (OUTPUT_SUFFIXES, check_output_file, check_preview_file, load_scan, output_sidecars,
                    prepare_body, read_scan_file, smplx_inputs, write_all)
from .fitting import fit_scan_arrays
from .landmark_files import (check_landmark_names, check_landmarks_near, landmarks_output, landmarks_writer,
                             load_landmarks)
from .progress import console_progress
from .registration import METRIC_SAMPLES, Registered, build_report, fit_report, register_scan
from .result_file import result_content

REFIT_ROUNDS = 2  # fit <-> SNS rounds after an automatic fit (docs/benchmarks.md: the realistic family)


@dataclass
class RegisterRequest:
    """One run: the target (exactly one of ``scan``, ``sdf``, ``econ``; ``sdf_mesh``: the scan
    turned into an SDF grid of ``sdf_voxel`` metres), the outputs, and ``options``: the
    schema's settings by name (``settings.SETTINGS``; left out or None: their defaults)."""

    out: Path
    scan: Path | None = None
    sdf: Path | None = None
    sdf_mesh: bool = False
    sdf_voxel: float = inputs.DEFAULT_SDF_VOXEL
    econ: Path | None = None
    econ_name: str | None = None
    body_params: Path | None = None
    landmarks: Path | None = None
    report: Path | None = None
    preview: Path | None = None
    overwrite: bool = False
    options: dict = field(default_factory=dict)

    def option(self, name: str):
        """A setting's value: given, else its default (``settings.default``)."""
        value = self.options.get(name)
        return settings.default(name) if value is None else value

    @property
    def fitting(self) -> bool:
        """The body is fitted here (no parameters given, no ECON folder)."""
        return self.body_params is None and self.econ is None

    def registration_settings(self):
        """The method's settings (``RegistrationSettings``), the rounds' default decided here."""
        out = settings.to_registration({k: v for k, v in self.options.items() if k in settings.BY_NAME})
        refit = self.options.get("refit")
        out.refit_rounds = (REFIT_ROUNDS if self.fitting else 0) if refit is None else int(refit)
        return out


@dataclass
class Outputs:
    """Where a run writes: the result, and when they are written the fitted parameters, the
    detected landmarks, the report and the preview (None: not written)."""

    out: Path
    params: Path | None = None
    landmarks: Path | None = None
    report: Path | None = None
    preview: Path | None = None


@dataclass
class Target:
    """What was read: the scan in metres / Z up, the body parameters, the name the result
    takes (the scan file's stem), the fit (when fitted here), the scan file's raw arrays, the
    SDF grid and the ECON source (when given)."""

    scan: ScanData
    params: BodyParams
    name: str
    fit: object = None
    raw: dict | None = None
    grid: object = None
    source: object = None
    import_s: float = 0.0  # seconds reading the scan file (Blender's importer and the checks)


def check_outputs(req: RegisterRequest) -> Outputs:
    """Every output checked before any work (suffix, existing file without --overwrite, folder)."""
    out = Path(req.out)
    if out.suffix.lower() not in OUTPUT_SUFFIXES:
        raise UsageError(f"output {out.name}: use one of {', '.join(OUTPUT_SUFFIXES)}")
    check_output_file(out, req.overwrite)
    if req.econ is not None and req.body_params is not None:
        raise UsageError("--econ brings its own SMPL-X parameters: drop --body-params")
    if req.options.get("exclude_attribute") is not None and (req.econ is not None or req.sdf is not None):
        raise UsageError("--exclude-attribute needs a scan mesh (SCAN or --sdf-mesh), not --sdf / --econ")
    if req.fitting and req.option("fit") != "auto":
        raise UsageError("no --body-params given and --fit none: pass body parameters matched to the scan")
    outputs = Outputs(out)
    if req.fitting:
        outputs.params = check_output_file(out.with_name(out.stem + "_params.json"), req.overwrite,
                                           "fitted parameters file")
        outputs.landmarks = landmarks_output(outputs.params, req.option("keypoints"), req.overwrite)
    if req.report is not None:
        outputs.report = check_output_file(req.report, req.overwrite, "report")
    if req.preview is not None:
        outputs.preview = check_preview_file(req.preview, req.overwrite)
    return outputs


def file_plan(req: RegisterRequest, outputs: Outputs) -> FilePlan:
    """What the run reads and writes (``core.inputs.io_guard``): refused before any work when
    an output is an input."""
    from ..core.inputs.econ import ReconstructionError, find_reconstruction

    plan = FilePlan()
    if req.scan is not None:
        read_scan_inputs(plan, req.scan)
    if req.econ is not None:
        try:
            found = find_reconstruction(req.econ, req.econ_name)
            plan.read("--econ file", found.mesh, found.params, found.body_mesh)
        except ReconstructionError:
            pass  # said when the folder is read
    plan.read("--sdf grid", req.sdf).read("--body-params", req.body_params).read("--landmarks", req.landmarks)
    plan.read("SMPL-X model file", *smplx_inputs(req.options.get("smplx_model")))
    plan.read("--completion-weights", req.options.get("completion_weights"))
    plan.read("--refine-weights", req.options.get("refine_weights"))
    texture = f"{Path(req.scan).stem}_shert_texture" if req.scan is not None else None
    plan.write("--out", outputs.out).write("--out's sidecar", *output_sidecars(outputs.out, texture))
    plan.write("fitted parameters file", outputs.params).write("landmarks file", outputs.landmarks)
    return plan.write("--report", outputs.report).write("--preview", outputs.preview)


def check_t_connect(t_connect: int | None, st: SubTemplate) -> None:
    """UsageError for a ``--t-connect`` (minimum sampled piece, in template faces) that no piece
    can reach: the template has fewer faces than that."""
    if t_connect is not None and t_connect >= len(st.faces):
        raise UsageError(f"--t-connect {t_connect}: the {st.body.name} template has only {len(st.faces):,} faces, so "
                         f"every sampled piece would be culled; use a value well below that (default "
                         f"{DEFAULT_T_CONNECT})")


def read_target(req: RegisterRequest, body: BodyModel, landmark_points, progress) -> Target:
    """The scan (or grid, or reconstruction) and the body parameters: loaded, or fitted here."""
    grid = inputs.read_sdf_grid(req.sdf) if req.sdf is not None else None
    units, up = ("m", "Z") if grid is not None else (req.option("units"), req.option("up"))
    if req.econ is not None:
        progress(0.0, f"loading the reconstruction in {req.econ}")
        scan, params, source = inputs.read_reconstruction(req.econ, body, req.econ_name)
        return Target(scan, params, Path(source.mesh).stem, source=source)
    scan_path = req.scan or req.sdf
    params = None if req.body_params is None else load_body_params(req.body_params, body)
    progress(0.0, f"loading {Path(scan_path).name}")
    t = time.perf_counter()
    raw = read_scan_file(scan_path, req.options.get("exclude_attribute")) if grid is None \
        else inputs.sdf_scan_arrays(grid)
    import_s = time.perf_counter() - t
    check_landmarks_near(landmark_points, raw["vertices"], Path(req.landmarks).name if req.landmarks else "")
    if params is not None:
        return Target(load_scan(scan_path, units, up, raw), params, Path(scan_path).stem, raw=raw, grid=grid,
                      import_s=import_s)
    progress(0.01, "no --body-params: fitting the body to the scan")
    fit = fit_scan_arrays(raw["vertices"], raw["faces"], body, units, up, req.option("facing"), landmark_points,
                          progress, req.option("keypoints"), Path(scan_path).name)
    scan = ScanData.from_arrays({**raw, "vertices": fit.frame.apply(raw["vertices"])}, fit.frame)
    return Target(scan, fit.params, Path(scan_path).stem, fit=fit, raw=raw, grid=grid, import_s=import_s)


def register_target(req: RegisterRequest, body: BodyModel, st: SubTemplate, target: Target,
                    progress) -> tuple[Registered, object]:
    """The registration of the target (its texture made in the background), and the
    settings it ran with; a scan the fitted body does not cover is explained."""
    implicit = None
    if target.grid is not None or req.sdf_mesh:
        progress(0.03, "target: the SDF grid" if target.grid is not None
                 else f"target: the scan as an SDF ({req.sdf_voxel} m voxels)")
        implicit = inputs.implicit_target(target.grid, target.scan.vertices, target.scan.faces, req.sdf_voxel)
    run_settings = req.registration_settings()
    try:
        band = target.fit.details.get("garment", DETECT) if target.fit is not None else DETECT  # detected once
        registered = register_scan(target.scan, st, target.params, run_settings, int(req.option("texture")),
                                   progress, target=implicit, texture_async=True, band=band)  # made while objects are built
    except CoverageError as exc:
        if target.fit is None:
            raise
        problem = orientation_problem(body, target.scan.vertices, target.scan.faces, target.fit.frame)
        raise ScanError(problem or exc.explain("the fitted body does not match the scan: check the fit's warnings "
                                               "above (facing, limbs), or pass --landmarks or --body-params")
                        ) from None
    return registered, run_settings


def build_objects(req: RegisterRequest, registered: Registered, run_settings, out: Path, name: str):
    """The body armature posed by the (refined) parameters and the result bound to it, in a
    reset scene; the texture is applied when it is ready. Returns the armature."""
    from ..blender.io import reset_scene
    from . import scene

    params = registered.result.params  # refined by the fit <-> SNS rounds
    try:
        reset_scene()
        rig = scene.posed_body_rig(req.option("body"), str(req.options.get("smplx_model") or ""), params)
    except Exception:
        registered.discard()
        raise
    texture = scene.TextureOptions(int(req.option("texture")), pack=out.suffix.lower() != ".obj",
                                   directory=str(out.parent))
    scene.make_result_object(registered, rig, name, texture=texture, settings=run_settings)
    return rig


def make_report(req: RegisterRequest, registered: Registered, target: Target, index_before: int,
                run_settings) -> dict:
    """report.json: the registration's figures, what was read and fitted, and the settings."""
    scan = target.scan
    n_points = METRIC_SAMPLES[req.option("metrics")]
    on_mesh = target.grid is None and not req.sdf_mesh  # registered on the scan's mesh: its exact index is built
    report = build_report(registered.result, len(scan.faces), (scan.vertices, scan.faces), "scan", scan.frame,
                          n_points=n_points, repairs=scan.repairs, index_builds_before=index_before,
                          reference_index=target_index(scan.target) if n_points and on_mesh else None)
    report["target"] = "sdf_grid" if target.grid is not None else "mesh_as_sdf" if req.sdf_mesh else "mesh"
    report["settings"] = settings.record(run_settings)
    if req.options.get("exclude_attribute") is not None:
        report["excluded"] = {"attribute": req.options["exclude_attribute"], "faces": int(target.raw["excluded_faces"])}
    if target.source is not None:
        s = target.source
        report["reconstruction"] = {"kind": s.kind, "mesh": str(s.mesh), "params": str(s.params)}
    if target.params.notes:
        report["params_notes"] = list(target.params.notes)
    if target.fit is not None:
        report["fit"] = fit_report(target.fit)
    return report


def write_outputs(outputs: Outputs, rig, registered: Registered, target: Target, body: BodyModel, report: dict,
                  progress) -> None:
    """Every file of the run, all or none (``write_all``): the result last of all."""
    from ..blender.io import export_objects

    params = registered.result.params
    others = []
    if outputs.params is not None:
        others.append((outputs.params, lambda p: save_body_params(p, params, body)))
    if outputs.landmarks is not None and target.fit is not None:
        others.append((outputs.landmarks, landmarks_writer(target.fit, body)))
    if outputs.report is not None:
        others.append((outputs.report, lambda p: p.write_text(json.dumps(report, indent=1))))
    if outputs.preview is not None:
        progress(0.98, f"drawing {outputs.preview.name}")
        picture = result_picture(target.scan.vertices, target.scan.faces, registered.result,
                                 report["metrics"] if "p2s_cm" in report["metrics"] else None,
                                 scan_target=target.scan.target)  # the scan's BVH (SNS built it)
        others.append((outputs.preview, lambda p: write_png(p, picture)))
    content = result_file_content(registered, rig.name, target.name, outputs.out)
    write_all((outputs.out, lambda p: export_objects([rig], p, content=content)), others)
    if outputs.params is not None:
        progress(1.0, f"fitted body parameters saved to {outputs.params.name}")


def result_file_content(registered: Registered, rig_name: str, name: str, out: Path):
    """The result's arrays for our own glTF writer (``services.result_file``) when ``out`` is a
    .glb / .gltf, else None (Blender's exporters)."""
    if out.suffix.lower() not in (".glb", ".gltf"):
        return None
    from ..blender.material import image_file_name

    texture = registered.wait_texture()
    return result_content(registered.result, rig_name, name, texture, image_file_name(f"{name}_shert_texture"))


class _Laps:
    """Seconds since the last call (or since made): the stages of report.json's ``stages_s``."""

    def __init__(self):
        self.t = time.perf_counter()

    def __call__(self) -> float:
        t, self.t = self.t, time.perf_counter()
        return self.t - t


def register_file(req: RegisterRequest, progress=console_progress) -> dict:
    """Run ``req`` (see the module docstring); returns the report. Nothing is written when
    any input or output is wrong; the files are written last, all or none."""
    outputs = check_outputs(req)
    plan = file_plan(req, outputs)
    plan.check()
    with protecting(plan):  # from here on no writer may replace an input
        lap = _Laps()
        landmark_points = load_landmarks(req.landmarks)
        if int(req.option("refine")) > 0:
            from .learned import make_refiner

            make_refiner(req.options.get("refine_weights"))  # a bad weights file fails here, before the fit
        index_before = index_builds()
        body, st = prepare_body(req.option("body"), req.options.get("smplx_model"))
        check_t_connect(req.options.get("t_connect"), st)
        check_landmark_names(landmark_points, body, Path(req.landmarks).name if req.landmarks else "")
        setup_s = lap()
        target = read_target(req, body, landmark_points, progress)
        target_s = lap()
        for note in target.params.notes + target.scan.frame.notes:
            progress(0.02, note)
        registered, run_settings = register_target(req, body, st, target, progress)
        register_s = lap()
        rig = build_objects(req, registered, run_settings, outputs.out, target.name)
        objects_s = lap()
        report = make_report(req, registered, target, index_before, run_settings)
        report["stages_s"] = {"setup_s": round(setup_s, 3), "scan_import_s": round(target.import_s, 3),
                              "target_s": round(target_s, 3),
                              "register_s": round(register_s, 3), "objects_s": round(objects_s, 3),
                              "report_s": round(lap(), 3)}
        write_outputs(outputs, rig, registered, target, body, report, progress)
        report["stages_s"]["write_s"] = round(lap(), 3)  # on stdout only: the file was written
        return report


__all__ = ["REFIT_ROUNDS", "Outputs", "RegisterRequest", "Target", "register_file"]
