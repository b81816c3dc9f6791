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


def setting_type(setting):
    """argparse type of one schema setting (``services.settings``): its own parser, its message."""
    from .services.settings import SettingError

    def parse(text: str):
        try:
            return setting.parse(text)
        except SettingError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = setting.kind
    return parse


def add_settings(parser: argparse.ArgumentParser, surface: str, for_rows: bool = False) -> None:
    """The schema's settings of ``surface`` as flags, all defaulting to None (so that the
    option checks see what was given; ``services.settings.default`` fills the rest).
    ``for_rows``: batch's flags, the defaults of rows that leave a column empty."""
    from .services import settings as schema

    for s in schema.on(surface):
        default = schema.default(s)
        shown = ",".join(default) if isinstance(default, tuple) else default
        help_text = s.help + (f" ({s.unit})" if s.unit else "") + (
            "; for rows that leave it empty" if for_rows else "") + (f"; default {shown}" if shown not in (None, "")
                                                                    and s.kind != "bool" else "")
        help_text = help_text.replace("%", "%%")
        if s.kind == "bool":
            parser.add_argument(s.flag, action="store_true", default=None, help=help_text)
        else:
            metavar = "{" + ",".join(s.choices) + "}" if s.kind == "choice" else s.name.upper()
            parser.add_argument(s.flag, type=setting_type(s), metavar=metavar, help=help_text)
        if s.alias is not None:
            alias, value = s.alias
            parser.add_argument("--" + alias.replace("_", "-"), dest=s.name, action="store_const", const=value,
                                help=f"the same as {s.flag} {','.join(value) if value else 'none'}" if isinstance(
                                    value, tuple) else f"turn {s.flag} off")


def _add_demo(sub) -> None:
    d = sub.add_parser("demo", help="synthetic scan of the embedded body -> registered, rigged result")
    d.add_argument("--out", required=True, help="output folder (result.blend, result.glb, preview.png, report.json)")
    d.add_argument("--seed", type=number(0, integer=True), default=0)
    d.add_argument("--scan-triangles", type=number(1000, 5_000_000, integer=True), default=200_000)
    d.add_argument("--no-fit", action="store_true", help="use the scan's true body parameters instead of fitting")
    d.add_argument("--overwrite", action="store_true", help="replace the demo files already in the folder")


def _add_register(sub) -> None:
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
    r.add_argument("--body-params", help="body parameters matched to the scan (.json, .npz, .pkl); "
                   "without them the body is fitted automatically (--fit auto)")
    r.add_argument("--landmarks", help="fitting: JSON {bone name: [x, y, z]} in the scan's coordinates")
    r.add_argument("--report", help="write a JSON report here ('-': only the JSON printed on stdout)")
    r.add_argument("--preview", metavar="PNG", help="draw the scan, the result and the scan coloured by its distance "
                   "to the result, front and back, into this PNG")
    r.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    add_settings(r, "register")


def _add_fit(sub) -> None:
    f = sub.add_parser("fit", help="fit the body model to a scan and save its parameters")
    f.add_argument("scan")
    f.add_argument("--out", required=True, help="parameters: .json (or .npz / .pkl for SMPL-X)")
    f.add_argument("--landmarks", help="JSON {bone name: [x, y, z]} in the scan's coordinates")
    f.add_argument("--overwrite", action="store_true")
    add_settings(f, "fit")


def _add_result_commands(sub) -> None:
    """swap-parts, animate, export: commands on a result .blend."""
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


def _add_texture(sub) -> None:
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


def _add_batch(sub) -> None:
    bt = sub.add_parser("batch", help="register every scan of a manifest (CSV / JSONL): resumable, on worker "
                        "processes or a Ray cluster; summary CSV and PNG")
    bt.add_argument("manifest", help="CSV (header row) or JSONL: a 'scan' column, optional id, params, format and "
                    "every setting of register (README: Batch) per row")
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
    bt.add_argument("--format", choices=("glb", "blend", "obj", "fbx", "gltf"),
                    help="result file type for rows that leave it empty (default glb)")
    add_settings(bt, "batch", for_rows=True)


def _add_residual_tail(t) -> None:
    """train completion-residual's sixth-pass flags (issue 24: the completion's tail)."""
    t.add_argument("--tail", type=number(0, 100), default=0.0,
                   help="completion-residual --recipe cuts: weight of the tail loss (the mean error of each "
                   "batch's worst 10 %%) beside the Huber loss (default 0)")
    t.add_argument("--feature-set", choices=("v2", "v3"), default="v2",
                   help="completion-residual --recipe cuts: v2 (default) or v3 (v2 plus the hole's inradius "
                   "and each vertex's place in it)")
    t.add_argument("--val-subjects", default="10,4", metavar="D,R",
                   help="completion-residual --recipe cuts: the last D dressed and R realistic subjects validate "
                   "(default 10,4)")


def _add_learned(sub) -> None:
    """train and learned-bench (source checkout only)."""
    t = sub.add_parser("train", help="train a learned stage on virtual-scanner subjects (+ your results)")
    t.add_argument("network", choices=("completion", "refinement", "completion-residual", "refinement-residual"),
                   help="completion-residual: the learned correction to the biharmonic fill (dressed family, "
                   "devkit/residual_train.py; --subjects, --steps, --seed, --threads, --cache apply); "
                   "refinement-residual: the learned correction on top of smoothing (dressed family, "
                   "devkit/refine_residual_train.py; the same options, --out a .npz)")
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
    t.add_argument("--ensemble", type=number(1, 16, integer=True), default=1,
                   help="completion-residual: average this many MLPs (seeds seed..seed+K-1) into one")
    t.add_argument("--drop-features", default="", help="completion-residual --recipe whole: comma-separated "
                   "features the model must not use (names: core/learned/residual_fill.py FEATURES)")
    t.add_argument("--recipe", choices=("cuts", "whole"), default="cuts",
                   help="completion-residual: cuts (default: holes cut out of the scan and registered again, "
                   "dressed + realistic development subjects) or whole (masks on the whole scan's SNS output, "
                   "issue 24 next pass)")
    t.add_argument("--realistic", type=number(0, 999, integer=True),
                   help="completion-residual --recipe cuts: realistic subjects (seeds 1000..; default 20)")
    t.add_argument("--extra-sets", type=number(0, 30, integer=True), default=0,
                   help="completion-residual --recipe cuts: more cut sets per training subject (default 0)")
    _add_residual_tail(t)
    t.add_argument("--family", choices=("mixed", "dressed"), default="mixed",
                   help="completion: mixed (tight + realistic subjects) or dressed (the dressed family's "
                   "development split)")
    lb = sub.add_parser("learned-bench", help="held-out benchmark of the completion fills (zero, harmonic, "
                        "biharmonic, learned) or, with --stage refinement, of the refinement")
    lb.add_argument("--stage", choices=("completion", "refinement"), default="completion")
    lb.add_argument("--weights", help="weights of that stage (default: the shipped ones)")
    lb.add_argument("--subjects", type=number(2, 500, integer=True), help="held-out subjects (default 24 "
                    "for completion, 8 for refinement: each scanned with 3 degradations)")
    lb.add_argument("--json", help="write the figures here")
    lb.add_argument("--plot", help="write a PNG bar chart here")
    lb.add_argument("--scans", metavar="DIR", help="cut-hole benchmark of the fills on DIR/<name>.<ply|obj|glb> "
                    "with DIR/<name>.json body parameters (devkit/cut_holes.py)")
    lb.add_argument("--family", choices=("dressed", "realistic"), help="with --scans: first write --n subjects of "
                    "this family (true parameters) into DIR; with --stage refinement: dressed benchmarks the "
                    "dressed family's held-out subjects (default: tight + realistic)")
    lb.add_argument("--split", choices=("dev", "heldout"), default="heldout", help="dressed family's split")
    lb.add_argument("--n", type=number(1, 500, integer=True), default=6, help="subjects --family writes")
    lb.add_argument("--seed", type=number(0, integer=True), help="first subject seed (default: the split's "
                    "first; realistic 3000)")
    lb.add_argument("--scan-triangles", type=number(1000, integer=True), default=60_000)
    lb.add_argument("--sizes", default="5,9,15", help="patch sizes across, cm (comma-separated)")
    lb.add_argument("--patches", type=number(1, 20, integer=True), default=3, help="patches per size and scan")
    lb.add_argument("--residual-weights", help="with --scans: the learned biharmonic correction's weights "
                    "(default: the shipped assets/completion_residual.npz when present); with --stage "
                    "refinement: the learned correction on top of smoothing's (default: the shipped "
                    "assets/refinement_residual.npz when present)")


def _add_tools(sub) -> None:
    """walkthrough, info, bench."""
    w = sub.add_parser("walkthrough", help="render the README's walkthrough images")
    w.add_argument("--out", default="docs/images")
    w.add_argument("--seed", type=number(0, integer=True), default=0)
    sub.add_parser("info", help="what this installation bundles (packages, versions, licences) and which features "
                   "are available here, as JSON")
    b = sub.add_parser("bench", help="time SNS and registration on a >=500k-triangle synthetic scan, or "
                       "(--end-to-end) the whole register command on 10k / 300k-vertex clothed scans")
    b.add_argument("--json", help="write the figures here")
    b.add_argument("--scan-triangles", type=number(1000, 5_000_000, integer=True), default=520_000)
    b.add_argument("--end-to-end", action="store_true", help="fit + register + texture + file as fresh processes, "
                   "a table per stage, against Shrinkwrap in the same run")
    b.add_argument("--runs", type=number(1, 20, integer=True), default=3, help="--end-to-end: runs per size")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="shert", description="SHERT: register a human scan to a parametric body's "
                "subdivided topology (rigged, UV-mapped result).")
    sub = p.add_subparsers(dest="command", required=True)
    for add in (_add_demo, _add_register, _add_fit, _add_result_commands, _add_texture, _add_tools, _add_batch,
                _add_learned):
        add(sub)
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


def _options(args, surface: str) -> dict:
    """The schema settings of ``surface`` given on the command line ({name: value})."""
    from .services import settings as schema

    return {s.name: getattr(args, s.name) for s in schema.on(surface) if getattr(args, s.name, None) is not None}


def _register(args) -> dict:
    from .services.register_command import RegisterRequest, register_file

    if sum(x is not None for x in (args.scan, args.sdf, args.sdf_mesh, args.econ)) != 1:
        raise ValueError("give exactly one target: a SCAN file, --sdf GRID.npz, --sdf-mesh MESH or --econ FOLDER")
    request = RegisterRequest(args.out, args.scan or args.sdf_mesh, sdf=args.sdf, sdf_mesh=args.sdf_mesh is not None,
                              sdf_voxel=args.sdf_voxel, econ=args.econ, econ_name=args.econ_name,
                              body_params=args.body_params, landmarks=args.landmarks,
                              report=None if args.report == "-" else args.report, preview=args.preview,
                              overwrite=args.overwrite, options=_options(args, "register"))
    return register_file(request)


def _fit(args) -> dict:
    from .services import settings as schema
    from .services.fit_command import fit_file

    o = {**{s.name: schema.default(s) for s in schema.on("fit")}, **_options(args, "fit")}
    return fit_file(args.scan, args.out, o["body"], o["smplx_model"], o["units"], o["up"], o["facing"],
                    args.landmarks, args.overwrite, keypoints=o["keypoints"], exclude_attribute=o["exclude_attribute"])


def _info(args) -> dict:
    from dataclasses import asdict

    from .services import capabilities

    return {"components": [asdict(c) for c in capabilities.components()],
            "features": [asdict(f) for f in capabilities.features()]}


def _batch(args) -> dict:
    from .services.batch import run_batch

    defaults = {**_options(args, "batch"), **({"format": args.format} if args.format else {})}
    return run_batch(args.manifest, args.out, args.workers or 1, args.ray, defaults, args.force, args.retries,
                     args.retry_failed, args.ray_cpus, args.ray_memory_gb, args.ray_transfer)


def _animate(args) -> dict:
    from .services import animation

    return animation.animate_file(args.result, args.motion, args.out, args.up, args.overwrite)


def _export(args) -> dict:
    from .services import engine_export

    return engine_export.export_file(args.result, args.out, args.preset, args.overwrite, args.object,
                                     args.bake_pose_correctives)


def _swap_parts(args) -> dict:
    from .services import part_swap

    return part_swap.swap_parts_files(args.target, args.donor, args.out,
                                      tuple(p.strip() for p in args.parts.split(",") if p.strip()),
                                      args.rings, args.overwrite)


def _texture(args) -> dict:
    from .services import photo_texturing
    from .services.progress import console_progress

    diffusion = dict(prompt=args.prompt, negative_prompt=args.negative_prompt, seed=args.seed, steps=args.steps,
                     strength=args.strength)
    return photo_texturing.texture_file(
        args.result, args.out, args.images, args.cameras, args.inpaint, args.resolution, args.overwrite,
        args.repaint, args.weights or os.environ.get("SHERT_DIFFUSION_WEIGHTS"), diffusion, console_progress)


def _train(args) -> dict:
    from .devkit import learned_train

    given = {k: v for k, v in (("steps", args.steps), ("batch", args.batch), ("n_subjects", args.subjects))
             if v is not None}
    common = dict(resolution=args.resolution, width=args.width, seed=args.seed, results=args.results,
                  cache=args.cache, resume=not args.no_resume, device=args.device, threads=args.threads,
                  max_minutes=args.max_minutes)
    if args.network == "completion-residual":
        from .devkit import residual_train

        keep = {k: v for k, v in (("steps", args.steps), ("cache", args.cache), ("threads", args.threads))
                if v is not None}
        if args.recipe == "whole":
            return residual_train.train_residual(args.out, seed=args.seed, ensemble=args.ensemble, **keep,
                                                 drop=tuple(f for f in args.drop_features.split(",") if f),
                                                 **({"n_subjects": args.subjects} if args.subjects else {}))
        return residual_train.train_residual_cuts(args.out, seed=args.seed, extra_sets=args.extra_sets, **keep,
                                                  tail=args.tail, feature_set=args.feature_set,
                                                  **dict(zip(("n_val", "n_val_realistic"),
                                                             (int(v) for v in args.val_subjects.split(",")))),
                                                  **({"n_dressed": args.subjects} if args.subjects else {}),
                                                  **({"n_realistic": args.realistic} if args.realistic is not None
                                                     else {}))
    if args.network == "refinement-residual":
        from .devkit import refine_residual_train

        keep = {k: v for k, v in (("steps", args.steps), ("cache", args.cache), ("threads", args.threads),
                                  ("n_dressed", args.subjects)) if v is not None}
        return refine_residual_train.train_refine_residual(args.out, seed=args.seed, **keep)
    if args.network != "completion":
        return learned_train.train_refinement(args.out, **given, **common)
    return learned_train.train_completion(args.out, **{**TRAIN_COMPLETION_DEFAULTS, **given}, **common,
                                          family=args.family)


def _learned_bench(args) -> dict:
    from .devkit import learned_bench

    if args.scans:
        from .devkit import cut_holes

        if args.family:
            cut_holes.write_family_folder(args.scans, args.family, args.split, args.n, args.seed, args.scan_triangles)
        sizes = tuple(float(v) for v in args.sizes.split(","))
        return cut_holes.cut_hole_bench(args.scans, sizes, args.patches, args.weights, json_path=args.json,
                                        residual=args.residual_weights)
    if args.stage == "refinement":
        return learned_bench.refinement_bench(args.weights, args.subjects or BENCH_SUBJECTS["refinement"],
                                              args.json, args.plot, residual_weights=args.residual_weights,
                                              family="dressed" if args.family == "dressed" else "mixed")
    return learned_bench.completion_bench(args.weights, args.subjects or BENCH_SUBJECTS["completion"], args.json,
                                          args.plot)


def _demo(args) -> dict:
    return _devkit().demo.demo(args.out, seed=args.seed, scan_triangles=args.scan_triangles, fit=not args.no_fit,
                               overwrite=args.overwrite)


def _walkthrough(args) -> dict:
    return _devkit().demo.walkthrough(args.out, seed=args.seed)


def _bench(args) -> dict:
    if args.end_to_end:
        from .devkit.e2e_bench import end_to_end_bench
        from .services.progress import console_progress

        return end_to_end_bench(args.json, runs=args.runs, progress=console_progress)
    return _devkit().bench.bench(args.json, scan_triangles=args.scan_triangles)


COMMANDS = {"register": _register, "fit": _fit, "info": _info, "batch": _batch, "animate": _animate,
            "export": _export, "swap-parts": _swap_parts, "texture": _texture}
DEVKIT_COMMANDS = {"train": _train, "learned-bench": _learned_bench, "demo": _demo, "walkthrough": _walkthrough,
                   "bench": _bench}


def _dispatch(args) -> dict:
    if args.command in COMMANDS:
        return COMMANDS[args.command](args)
    _check_devkit_files(args)
    _devkit()
    return DEVKIT_COMMANDS[args.command](args)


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
        residual = [("--residual-weights", w) for w in (args.residual_weights or "").split(",") if w]
        check_files([("--weights", args.weights), *residual], [("--json", args.json), ("--plot", args.plot)])


QUICK_EXIT = ("register", "fit")  # commands whose every file is written, closed and renamed when run() returns


def main() -> None:
    argv = command_line(sys.argv)
    code = run(argv)
    watched = sys.getprofile() is not None or sys.gettrace() is not None  # cProfile / coverage write at exit
    if code == 0 and argv[:1] and argv[0] in QUICK_EXIT and _bpy_module() and not watched:
        quick_exit(code)
    sys.exit(code)


def _bpy_module() -> bool:
    """Blender's Python module (``python -m shert_addon``), not a Blender binary running this script."""
    bpy = sys.modules.get("bpy")
    return bpy is None or not bpy.app.binary_path


def quick_exit(code: int) -> None:
    """End the process without the interpreter's teardown (bpy's and the large arrays':
    0.5-1 s of a 10k capture's register): stdout and stderr are flushed and Blender's session
    temp folder is removed, as its own exit would; the command's files are already closed."""
    import logging
    import shutil

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    bpy = sys.modules.get("bpy")
    tmp = bpy.app.tempdir.rstrip("/\\") if bpy is not None else ""
    if tmp and os.path.basename(tmp).startswith("blender_"):
        shutil.rmtree(tmp, ignore_errors=True)
    os._exit(code)


if __name__ == "__main__":
    if __package__ in (None, ""):  # run as a script by Blender: make the package importable
        from pathlib import Path

        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from shert_addon.cli import main as _main

        _main()
    else:
        main()
