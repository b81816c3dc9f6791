"""Command line: ``python -m shert_addon <command>`` (bpy module) or
``blender -b -P shert_addon/cli.py -- <command>``. Same arguments, same pipeline."""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time

EXIT_ERROR = 2
TRAIN_COMPLETION_DEFAULTS = {"steps": 900, "batch": 8, "n_subjects": 176}  # train completion (README: Training)
BENCH_SUBJECTS = {"completion": 24, "refinement": 8}  # learned-bench's held-out subjects per stage


class OptionError(ValueError):
    """A command-line argument is wrong (argparse's message, one line)."""


class _Parser(argparse.ArgumentParser):
    """Raises OptionError instead of printing usage and exiting, so every error is one line."""

    def error(self, message):
        raise OptionError(f"{message} (see: {self.prog} --help)")


def number(low: float | None = None, high: float | None = None, integer: bool = False, above: bool = False):
    """argparse type: a finite number (an integer if ``integer``) >= ``low`` (> if ``above``)
    and <= ``high``; the message says the expected form."""
    kind = "an integer" if integer else "a number"
    show = lambda x: str(int(x)) if float(x).is_integer() else f"{x:.6g}"  # noqa: E731
    form = kind + ("" if low is None else f" {'>' if above else '>='} {show(low)}") + (
        "" if high is None else f"{' and' if low is not None else ''} <= {show(high)}")

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}") from None
        if not math.isfinite(value) or (low is not None and (value <= low if above else value < low)) or (
                high is not None and value > high):
            raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}")
        return value

    parse.__name__ = kind
    return parse


def facing(text: str) -> str:
    """argparse type of ``--facing`` (``services.options.facing_value``)."""
    from .services.options import facing_value

    try:
        return facing_value(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="shert", description="SHERT: register a human scan to a parametric body's "
                "subdivided topology (rigged, UV-mapped result).")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="synthetic scan of the embedded body -> registered, rigged result")
    d.add_argument("--out", required=True, help="output folder (result.blend, result.glb, preview.png, report.json)")
    d.add_argument("--seed", type=number(0, integer=True), default=0)
    d.add_argument("--scan-triangles", type=number(1000, 5_000_000, integer=True), default=200_000)
    d.add_argument("--no-fit", action="store_true", help="use the scan's true body parameters instead of fitting")
    d.add_argument("--overwrite", action="store_true", help="replace the demo files already in the folder")

    r = sub.add_parser("register", help="register a scan file (OBJ, PLY, GLB/GLTF, STL), an SDF grid or a mesh as an SDF")
    r.add_argument("scan", nargs="?", help="the scan mesh (or give --sdf / --sdf-mesh instead)")
    r.add_argument("--sdf", metavar="GRID.npz", help="target: a signed distance grid (values (X, Y, Z), bounds or "
                   "origin + voxel_size; metres, Z up, negative inside) instead of a scan mesh")
    r.add_argument("--sdf-mesh", metavar="MESH", help="target: this mesh file turned into a signed distance grid "
                   "(colours still come from the mesh)")
    r.add_argument("--sdf-voxel", type=number(0.0005, 0.05), help="--sdf-mesh grid spacing in metres (default 0.005)")
    r.add_argument("--econ", metavar="FOLDER", help="target: an ECON or ICON output folder (clothed mesh + SMPL-X "
                   "parameters; registered without fitting; needs --body smplx)")
    r.add_argument("--econ-name", help="--econ: which image's reconstruction when the folder holds several")
    r.add_argument("--out", required=True, help="result file: .blend, .glb, .gltf, .obj or .fbx")
    r.add_argument("--body", choices=("anny", "smplx"), default="anny")
    r.add_argument("--smplx-model", help="your SMPLX_NEUTRAL.npz (or its folder); never bundled")
    r.add_argument("--body-params", help="body parameters matched to the scan (.json, .npz, .pkl); "
                   "without them the body is fitted automatically (--fit auto)")
    r.add_argument("--fit", choices=("auto", "none"), default="auto",
                   help="fit the body to the scan when no --body-params are given (default auto)")
    r.add_argument("--facing", type=facing, help="fitting: direction the person faces (auto, -Y, +X, +Y, -X or "
                   "degrees about up; default auto)")
    r.add_argument("--landmarks", help="fitting: JSON {bone name: [x, y, z]} in the scan's coordinates")
    r.add_argument("--keypoints", choices=("auto", "mediapipe", "none"),
                   help="fitting: detect body keypoints on renders of the scan (default auto: when MediaPipe Pose's "
                   "model files are found)")
    r.add_argument("--garment", choices=("template", "follow"), default="template",
                   help="a detected skirt or dress: legs from the body model under it (template) or follow it")
    r.add_argument("--refit", type=number(0, 5, integer=True),
                   help="fit <-> SNS rounds: refit the body to the SNS pairs and sample again (default 2 when "
                        "the body is fitted here, 0 with --body-params / --econ)")
    r.add_argument("--refit-always", action="store_true",
                   help="run the fit <-> SNS rounds even when the first SNS covers >= 90%% of the body "
                        "(by default they are skipped there: the fit already matches the scan)")
    r.add_argument("--report", help="write a JSON report here ('-': only the JSON printed on stdout)")
    r.add_argument("--preview", metavar="PNG", help="draw the scan, the result and the scan coloured by its distance "
                   "to the result, front and back, into this PNG")
    r.add_argument("--units", choices=("auto", "m", "cm", "mm"), default="auto")
    r.add_argument("--up", choices=("auto", "Y", "Z"), default="auto")
    r.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    r.add_argument("--query-range", type=number(0, 1, above=True),
                   help="SNS query range as a fraction of body height (default 0.059)")
    r.add_argument("--t-angle", type=number(0, math.pi, above=True),
                   help="culling: max normal angle, radians (default 2)")
    r.add_argument("--t-area", type=number(1), help="culling: max area ratio (default 3)")
    r.add_argument("--t-edge", type=number(1), help="culling: max edge ratio (default 3)")
    r.add_argument("--t-connect", type=number(0, integer=True), help="culling: min faces per component (default 500)")
    r.add_argument("--no-replace", action="store_true", help="keep scan data on face, hands and feet")
    r.add_argument("--dilate", type=number(0, 50, integer=True), help="hole-mask dilation in vertex rings (default 2)")
    r.add_argument("--exclude-attribute", metavar="NAME", help="leave out scan faces whose vertices this attribute "
                   "marks (> 0.5): hair, props (PLY vertex property, glTF _NAME attribute, colour channel NAME.r)")
    # learned stages (issue 10): completion network, optional refinement
    r.add_argument("--completion", choices=("biharmonic", "harmonic", "learned"), default="biharmonic",
                   help="hole completion: classical biharmonic (default) / harmonic fill, or the UV U-Net "
                   "(run by torch where installed, else by numpy)")
    r.add_argument("--completion-weights", metavar="WEIGHTS.pt", help="--completion learned: weights file "
                   "(default: the shipped assets/completion_unet.pt)")
    r.add_argument("--refine", type=number(0, 10, integer=True), default=0, metavar="N",
                   help="learned refinement passes after completion (paper stage 4; default 0 = off)")
    r.add_argument("--refine-weights", metavar="WEIGHTS.pt", help="--refine: weights file "
                   "(default: the shipped assets/refinement_unet.pt)")

    f = sub.add_parser("fit", help="fit the body model to a scan and save its parameters")
    f.add_argument("scan")
    f.add_argument("--out", required=True, help="parameters: .json (or .npz / .pkl for SMPL-X)")
    f.add_argument("--body", choices=("anny", "smplx"), default="anny")
    f.add_argument("--smplx-model", help="your SMPLX_NEUTRAL.npz (or its folder)")
    f.add_argument("--units", choices=("auto", "m", "cm", "mm"), default="auto")
    f.add_argument("--up", choices=("auto", "Y", "Z"), default="auto")
    f.add_argument("--facing", type=facing, default="auto", help="auto, -Y, +X, +Y, -X or degrees about up")
    f.add_argument("--landmarks", help="JSON {bone name: [x, y, z]} in the scan's coordinates")
    f.add_argument("--keypoints", choices=("auto", "mediapipe", "none"), default="auto",
                   help="detect body keypoints on renders of the scan (auto: when MediaPipe Pose's model files are found)")
    f.add_argument("--overwrite", action="store_true")
    f.add_argument("--exclude-attribute", metavar="NAME", help="leave out scan faces whose vertices this attribute "
                   "marks (> 0.5)")

    sp = sub.add_parser("swap-parts", help="put the face and/or hands of one result onto another (same body model)")
    sp.add_argument("target", help="result .blend that receives the parts")
    sp.add_argument("donor", help="result .blend that gives them")
    sp.add_argument("--out", required=True, help="output: .blend, .glb, .gltf, .obj or .fbx")
    sp.add_argument("--parts", default="face", help="comma-separated: face, hands (default face)")
    sp.add_argument("--rings", type=number(0, 50, integer=True), default=6,
                    help="vertex rings the seam is blended over (default 6)")
    sp.add_argument("--overwrite", action="store_true")

    an = sub.add_parser("animate", help="key an AMASS-style SMPL-X motion on a result's armature")
    an.add_argument("result", help="result .blend")
    an.add_argument("motion", help="motion .npz: poses (T, 165) or split keys, trans, mocap_frame_rate")
    an.add_argument("--out", required=True, help="animated output: .blend, .glb, .gltf or .fbx")
    an.add_argument("--up", choices=("Z", "Y"), default="Z", help="the motion's world up axis (AMASS: Z)")
    an.add_argument("--overwrite", action="store_true")

    ex = sub.add_parser("export", help="write a result .blend for a game engine (unreal, unity, fbx-generic, gltf-web)")
    ex.add_argument("result", help="result .blend")
    ex.add_argument("--out", required=True, help="output: .fbx (unreal, unity, fbx-generic) or .glb (gltf-web)")
    ex.add_argument("--preset", required=True, choices=("unreal", "unity", "fbx-generic", "gltf-web"))
    ex.add_argument("--object", help="which result in the file (default: the one with most vertices)")
    ex.add_argument("--bake-pose-correctives", action="store_true",
                    help="SMPL-X: add the current pose's pose correctives as a shape key first")
    ex.add_argument("--overwrite", action="store_true")

    tx = sub.add_parser("texture", help="texture a result from photographs (calibrated cameras, occlusion-tested)")
    tx.add_argument("result", help="result .blend")
    tx.add_argument("--out", required=True, help="output: .blend, .glb, .gltf, .obj or .fbx (texture embedded)")
    tx.add_argument("--cameras", help="camera JSON (intrinsics and extrinsics, see README); default: the "
                    ".blend's cameras that carry a background image")
    tx.add_argument("--images", nargs="+", help="photographs in the JSON's camera order (else the JSON names them)")
    tx.add_argument("--inpaint", choices=("classical", "keep", "diffusion"), default="classical",
                    help="unseen texels: classical (seam-aware fill), keep (the result's existing texture) or "
                    "diffusion (the model in --weights repaints them)")
    tx.add_argument("--resolution", type=number(16, 8192, integer=True), default=1024)
    tx.add_argument("--repaint", choices=("unseen", "all"), default="unseen",
                    help="diffusion: repaint the unseen texels, or all (text-only; photographs optional)")
    tx.add_argument("--weights", help="local diffusers-layout folder: unet/ vae/ text_encoder/ tokenizer/ "
                    "controlnet/ (default $SHERT_DIFFUSION_WEIGHTS; nothing is downloaded)")
    tx.add_argument("--prompt", help="diffusion: the prompt (default empty)")
    tx.add_argument("--negative-prompt", help="diffusion: the negative prompt (default empty)")
    tx.add_argument("--seed", type=number(0, integer=True), help="diffusion: the noise seed (default 0)")
    tx.add_argument("--steps", type=number(1, 1000, integer=True), help="DDIM steps (default 30)")
    tx.add_argument("--strength", type=number(0, 1, above=True),
                    help="(0, 1]: 1 starts from noise, lower keeps more of the texture (default 1)")
    tx.add_argument("--overwrite", action="store_true")

    w = sub.add_parser("walkthrough", help="render the README's walkthrough images")
    w.add_argument("--out", default="docs/images")
    w.add_argument("--seed", type=number(0, integer=True), default=0)

    bt = sub.add_parser("batch", help="register every scan of a manifest (CSV / JSONL): resumable, on worker "
                        "processes or a Ray cluster; summary CSV and PNG")
    bt.add_argument("manifest", help="CSV (header row) or JSONL: a 'scan' column, optional id, params, body, "
                    "smplx_model, units, up, fit, format, texture and register's settings per row")
    bt.add_argument("--out", required=True, help="output folder: OUT/<id>/ per scan, summary.csv / .png / .json")
    bt.add_argument("--workers", type=number(1, 256, integer=True),
                    help="local worker processes (each loads the body model once; default 1)")
    bt.add_argument("--ray", metavar="ADDRESS", help="run the scans on this Ray cluster (auto or HOST:PORT) "
                    "instead of local workers (needs ray: requirements-batch.txt)")
    bt.add_argument("--ray-cpus", type=number(0, above=True), help="CPUs per scan task (default 1)")
    bt.add_argument("--ray-memory-gb", type=number(0, above=True), help="memory per scan task, GiB (default 3)")
    bt.add_argument("--ray-transfer", choices=("path", "object-store"),
                    help="inputs / outputs through the shared path (default) or Ray's object store")
    bt.add_argument("--retries", type=number(0, 10, integer=True), default=1,
                    help="retries of a scan whose worker died or failed unexpectedly (default 1)")
    bt.add_argument("--force", action="store_true", help="redo the scans already done")
    bt.add_argument("--retry-failed", action="store_true",
                    help="try again the scans that failed on bad input (by default skipped while unchanged)")
    for flag, choices in (("--body", ("anny", "smplx")), ("--units", ("auto", "m", "cm", "mm")),
                          ("--up", ("auto", "Y", "Z")), ("--fit", ("auto", "none")),
                          ("--format", ("glb", "blend", "obj", "fbx", "gltf")),
                          ("--keypoints", ("auto", "mediapipe", "none"))):
        bt.add_argument(flag, choices=choices, help="default for rows that leave it empty")
    bt.add_argument("--smplx-model", help="default SMPL-X model file or folder")
    bt.add_argument("--texture", type=number(64, 8192, integer=True), help="texture size (default 1024)")
    # learned stages (issue 10): training and the held-out benchmark (source checkout only)
    t = sub.add_parser("train", help="train a learned stage on virtual-scanner subjects (+ your results)")
    t.add_argument("network", choices=("completion", "refinement"))
    t.add_argument("--out", required=True, help="weights file (.pt); also writes .ckpt, .log.json, .loss.png")
    t.add_argument("--steps", type=number(1, integer=True), help="default 900 (completion), 600 (refinement)")
    t.add_argument("--batch", type=number(1, integer=True), help="default 8 (completion), 6 (refinement)")
    t.add_argument("--subjects", type=number(4, 9999, integer=True),
                   help="synthetic subjects (seeds 0..N-1; the last ones validate); default 176 (completion), "
                   "56 (refinement: one dense-noise and one low-resolution scan each)")
    t.add_argument("--resolution", type=number(16, 1024, integer=True), default=128, help="UV map size")
    t.add_argument("--width", type=number(4, 256, integer=True), default=16, help="U-Net base width")
    t.add_argument("--results", metavar="FOLDER", help="also train on the registered results (.blend/.glb) here")
    t.add_argument("--cache", help="dataset cache folder (default build/learned/completion_subjects)")
    t.add_argument("--no-resume", action="store_true", help="ignore an existing <out>.ckpt")
    t.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    t.add_argument("--threads", type=number(1, 256, integer=True), help="torch CPU threads")
    t.add_argument("--seed", type=number(0, integer=True), default=0)
    t.add_argument("--max-minutes", type=number(0, above=True), help="stop (resumably) after this long")
    lb = sub.add_parser("learned-bench", help="held-out benchmark of the completion fills (zero, harmonic, "
                        "biharmonic, learned) or, with --stage refinement, of the refinement")
    lb.add_argument("--stage", choices=("completion", "refinement"), default="completion")
    lb.add_argument("--weights", help="weights of that stage (default: the shipped ones)")
    lb.add_argument("--subjects", type=number(2, 500, integer=True), help="held-out subjects (default 24 "
                    "for completion, 8 for refinement: each scanned with 3 degradations)")
    lb.add_argument("--json", help="write the figures here")
    lb.add_argument("--plot", help="write a PNG bar chart here")

    sub.add_parser("info", help="what this installation bundles (packages, versions, licences) and which features "
                   "are available here, as JSON")

    b = sub.add_parser("bench", help="time SNS and registration on a >=500k-triangle synthetic scan")
    b.add_argument("--json", help="write the figures here")
    b.add_argument("--scan-triangles", type=number(1000, 5_000_000, integer=True), default=520_000)
    return p


def _devkit():
    """The development tooling (demo, walkthrough, bench): in the source checkout, not in
    the extension zip."""
    import importlib.util

    if importlib.util.find_spec(f"{__package__}.devkit") is None:
        raise ValueError("demo, walkthrough and bench need the source checkout (shert_addon/devkit is not "
                         "part of the installed extension): run them from a clone, see the README")
    from . import devkit
    from .devkit import bench, demo  # noqa: F401

    return devkit


def _settings(args):
    from .services.settings import RegistrationSettings

    s = RegistrationSettings()
    for flag, attr in (("query_range", "query_range_rel"), ("t_angle", "t_angle"), ("t_area", "t_area"),
                       ("t_edge", "t_edge"), ("t_connect", "t_connect")):
        value = getattr(args, flag)
        if value is not None:
            setattr(s.sns, attr, value)
    s.garment = args.garment
    if getattr(args, "refit_always", False):
        s.refit_skip_coverage = None
    if args.no_replace:
        s.completion.replace = ()
    if args.dilate is not None:
        s.completion.dilate_rings = args.dilate
    s.completion.method = args.completion
    s.completion.weights = args.completion_weights
    s.refine_iterations = int(getattr(args, "refine", 0) or 0)
    s.refine_weights = getattr(args, "refine_weights", None)
    return s


@contextlib.contextmanager
def _stdout_to_stderr():
    """Send everything written to file descriptor 1 (Blender's importer and saver lines
    included) to stderr, so that stdout carries the JSON report alone."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
        os.dup2(2, 1)
    except OSError:  # no usable descriptors (e.g. an embedding host): leave them alone
        yield
        return
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _message(exc: Exception) -> str:
    """One line for the user: our errors carry it; OS errors give the file and the reason
    (no "[Errno N]"); anything else is an internal error to report."""
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror or type(exc).__name__}"
    if isinstance(exc, ValueError):  # our error types are ValueErrors with one-line messages
        return " ".join(str(exc).split()) or type(exc).__name__
    return f"internal error: {type(exc).__name__}: {' '.join(str(exc).split())[:200]} (please report)"


def _dash_values(argv: list[str]) -> list[str]:
    """``--facing -Y`` as ``--facing=-Y`` (argparse would take ``-Y`` for an option), up to a ``--``."""
    out, k = [], 0
    while k < len(argv):
        if argv[k] == "--":
            return out + argv[k:]
        if argv[k] == "--facing" and k + 1 < len(argv) and argv[k + 1].upper() in ("-X", "-Y"):
            out.append(f"--facing={argv[k + 1]}")
            k += 2
            continue
        out.append(argv[k])
        k += 1
    return out


def run(argv: list[str]) -> int:
    """Run one command; returns the exit code (0, or 2 after one ``shert: error:`` line).
    On success the report is printed as JSON, alone on stdout."""
    t = time.perf_counter()
    try:
        args = build_parser().parse_args(_dash_values(argv))
        from .services.options import check, with_defaults

        check(args.command, args)  # every combination of options, before any work
        with_defaults(args.command, args)
        with _stdout_to_stderr():
            report = _dispatch(args)
    except Exception as exc:  # noqa: BLE001 - every failure ends as one line and exit code 2
        print(f"shert: error: {_message(exc)}", file=sys.stderr)
        return EXIT_ERROR
    print(json.dumps(report, indent=1))
    sys.stdout.flush()
    print(f"shert: {args.command} done in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return 0


def _dispatch(args) -> dict:
    if args.command in ("register", "fit"):
        from .services import files

        if args.command == "register":
            if sum(x is not None for x in (args.scan, args.sdf, args.sdf_mesh, args.econ)) != 1:
                raise ValueError("give exactly one target: a SCAN file, --sdf GRID.npz, --sdf-mesh MESH or "
                                 "--econ FOLDER")
            return files.register_file(args.scan or args.sdf_mesh, args.out, args.body, args.smplx_model,
                                       args.body_params, None if args.report == "-" else args.report,
                                       _settings(args), args.units, args.up, args.overwrite, fit_mode=args.fit,
                                       facing=args.facing, landmarks=args.landmarks, keypoints=args.keypoints,
                                       sdf=args.sdf, sdf_mesh=args.sdf_mesh is not None, sdf_voxel=args.sdf_voxel,
                                       econ=args.econ, econ_name=args.econ_name, refit=args.refit,
                                       exclude_attribute=args.exclude_attribute, preview_path=args.preview)
        return files.fit_file(args.scan, args.out, args.body, args.smplx_model, args.units, args.up,
                              args.facing, args.landmarks, args.overwrite, keypoints=args.keypoints,
                              exclude_attribute=args.exclude_attribute)
    if args.command == "info":
        from dataclasses import asdict

        from .services import capabilities

        return {"components": [asdict(c) for c in capabilities.components()],
                "features": [asdict(f) for f in capabilities.features()]}
    if args.command == "batch":
        from .services.batch import run_batch

        defaults = {k: getattr(args, k) for k in ("body", "units", "up", "fit", "format", "keypoints", "smplx_model",
                                                  "texture")}
        return run_batch(args.manifest, args.out, args.workers or 1, args.ray, defaults, args.force, args.retries,
                         args.retry_failed, args.ray_cpus, args.ray_memory_gb, args.ray_transfer)
    if args.command == "animate":
        from .services import animation

        return animation.animate_file(args.result, args.motion, args.out, args.up, args.overwrite)
    if args.command == "export":
        from .services import engine_export

        return engine_export.export_file(args.result, args.out, args.preset, args.overwrite, args.object,
                                         args.bake_pose_correctives)
    if args.command == "swap-parts":
        from .services import part_swap

        return part_swap.swap_parts_files(args.target, args.donor, args.out,
                                          tuple(p.strip() for p in args.parts.split(",") if p.strip()),
                                          args.rings, args.overwrite)
    if args.command == "texture":
        from .services import photo_texturing

        from .services.progress import console_progress

        diffusion = dict(prompt=args.prompt, negative_prompt=args.negative_prompt, seed=args.seed, steps=args.steps,
                         strength=args.strength)
        return photo_texturing.texture_file(
            args.result, args.out, args.images, args.cameras, args.inpaint, args.resolution, args.overwrite,
            args.repaint, args.weights or os.environ.get("SHERT_DIFFUSION_WEIGHTS"), diffusion, console_progress)
    _check_devkit_files(args)
    devkit = _devkit()
    if args.command == "train":
        from .devkit import learned_train

        given = {k: v for k, v in (("steps", args.steps), ("batch", args.batch), ("n_subjects", args.subjects))
                 if v is not None}
        if args.network != "completion":
            return learned_train.train_refinement(args.out, **given, resolution=args.resolution, width=args.width,
                                                  seed=args.seed, results=args.results, cache=args.cache,
                                                  resume=not args.no_resume, device=args.device,
                                                  threads=args.threads, max_minutes=args.max_minutes)
        given = {**TRAIN_COMPLETION_DEFAULTS, **given}
        return learned_train.train_completion(args.out, **given,
                                              resolution=args.resolution, width=args.width, seed=args.seed,
                                              results=args.results, cache=args.cache, resume=not args.no_resume,
                                              device=args.device, threads=args.threads,
                                              max_minutes=args.max_minutes)
    if args.command == "learned-bench":
        from .devkit import learned_bench

        if args.stage == "refinement":
            return learned_bench.refinement_bench(args.weights, args.subjects or BENCH_SUBJECTS["refinement"],
                                                  args.json, args.plot)
        return learned_bench.completion_bench(args.weights, args.subjects or BENCH_SUBJECTS["completion"], args.json,
                                              args.plot)
    if args.command == "demo":
        return devkit.demo.demo(args.out, seed=args.seed, scan_triangles=args.scan_triangles, fit=not args.no_fit,
                                overwrite=args.overwrite)
    if args.command == "walkthrough":
        return devkit.demo.walkthrough(args.out, seed=args.seed)
    return devkit.bench.bench(args.json, scan_triangles=args.scan_triangles)


def command_line(argv: list[str]) -> list[str]:
    """The command's own arguments of ``sys.argv``: under Blender (``blender -b -P cli.py --
    <command> ...``) those after Blender's ``--``; otherwise all of them after the program, a
    ``--`` among them ending the options as usual (``register --out r.glb -- -scan.ply``)."""
    args = argv[1:]
    blender = "--" in args and (args[0] == "--" or any(
        a in ("-P", "--python", "-b", "--background") for a in args[:args.index("--")]))
    return args[args.index("--") + 1:] if blender else args


def _check_devkit_files(args) -> None:
    """The development commands' files: no output may be one of their inputs."""
    from .services.files import check_files

    if args.command == "train":
        out = args.out
        check_files([("--results", args.results)], [("--out", out), ("checkpoint", f"{out}.ckpt"),
                                                    ("log", os.path.splitext(out)[0] + ".log.json"),
                                                    ("loss plot", os.path.splitext(out)[0] + ".loss.png")])
    elif args.command == "learned-bench":
        check_files([("--weights", args.weights)], [("--json", args.json), ("--plot", args.plot)])


def main() -> None:
    sys.exit(run(command_line(sys.argv)))


if __name__ == "__main__":
    if __package__ in (None, ""):  # run as a script by Blender: make the package importable
        from pathlib import Path

        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from shert_addon.cli import main as _main

        _main()
    else:
        main()
