"""Every command's options checked together before any work: one function per command
(``check_<command>``) that refuses a value or a combination of options that cannot mean
what the user wants, naming the option. Values of one option (ranges, choices) are checked
by the parser's types; what is checked here needs several options at once, or a default
that the user did not give (options left out are None). Takes any object with the
options as attributes (an ``argparse.Namespace``)."""
from __future__ import annotations

from .errors import UsageError
from .inputs import DEFAULT_SDF_VOXEL

SWAP_PARTS = ("face", "hands")
DEVICES = ("auto", "cpu", "cuda")


def _given(opts, *names) -> list[str]:
    """The flags (``--name``) of the options the user gave (not None / False)."""
    return [f"--{n.replace('_', '-')}" for n in names if getattr(opts, n, None) not in (None, False)]


def _refuse_without(given: list[str], needed: str) -> None:
    if given:
        raise UsageError(f"{given[0]} needs {needed}")


def check_register(opts) -> None:
    """``register``: fitting options only where the body is fitted, learned-stage weights only
    with their stage, the SDF and ECON options only with their target, SMPL-X files only for
    SMPL-X."""
    fitted = opts.body_params is None and opts.econ is None and (opts.fit or "auto") == "auto"
    if not fitted:
        why = "--body-params" if opts.body_params else "--econ" if opts.econ else "--fit none"
        given = _given(opts, "facing", "landmarks", "keypoints")
        if given:
            raise UsageError(f"{given[0]} is a fitting option, but with {why} the body is not fitted: drop it")
    if opts.completion_weights is not None and opts.completion != "learned":
        raise UsageError("--completion-weights needs --completion learned (the weights are the learned fill's)")
    if opts.refine_weights is not None and not opts.refine:
        raise UsageError("--refine-weights needs --refine N (N >= 1 refinement passes)")
    _refuse_without(_given(opts, "econ_name"), "--econ FOLDER")
    if opts.sdf_mesh is None and opts.sdf_voxel is not None:
        raise UsageError("--sdf-voxel needs --sdf-mesh MESH (it is the spacing of the grid made from the mesh)")
    _check_smplx(opts)
    if opts.refit_always and opts.refit == 0:
        raise UsageError("--refit-always with --refit 0: there are no rounds to run; drop one of them")


def _check_smplx(opts) -> None:
    if opts.body != "smplx" and opts.smplx_model is not None:
        raise UsageError("--smplx-model needs --body smplx (the default body, anny, is embedded)")


def check_fit(opts) -> None:
    """``fit``: SMPL-X files only for SMPL-X, and a parameters format the body can be saved as."""
    _check_smplx(opts)
    suffix = str(opts.out).lower().rsplit(".", 1)[-1]
    if suffix in ("npz", "pkl") and opts.body != "smplx":
        raise UsageError(f"--out {opts.out}: {opts.body or 'anny'} parameters are saved as .json (.npz / .pkl hold SMPL-X "
                         "keys: --body smplx)")


def check_texture(opts) -> None:
    """``texture``: --images with their cameras, the diffusion options with --inpaint diffusion."""
    if opts.cameras is None:
        _refuse_without(_given(opts, "images"), "--cameras CAMERAS.json (their intrinsics and extrinsics)")
    if opts.inpaint != "diffusion":
        _refuse_without(_given(opts, "prompt", "negative_prompt", "seed", "steps", "strength", "weights"),
                        "--inpaint diffusion")
        if opts.repaint != "unseen":
            raise UsageError("--repaint all (text-only repaint) needs --inpaint diffusion")


def check_batch(opts) -> None:
    """``batch``: the Ray options with --ray, local workers without it."""
    if opts.ray is not None and opts.workers is not None:
        raise UsageError("give --workers or --ray, not both (a Ray cluster has its own workers)")
    if opts.ray is None:
        _refuse_without(_given(opts, "ray_cpus", "ray_memory_gb", "ray_transfer"), "--ray ADDRESS")


def check_swap_parts(opts) -> None:
    """``swap-parts``: --parts names face and / or hands."""
    parts = [p.strip() for p in opts.parts.split(",") if p.strip()]
    unknown = [p for p in parts if p not in SWAP_PARTS]
    if not parts or unknown:
        raise UsageError(f"--parts {opts.parts!r}: use face, hands or face,hands")


def check_train(opts) -> None:
    """``train``: a known device; --results only for completion."""
    if opts.device not in DEVICES:
        raise UsageError(f"--device {opts.device!r}: use one of {', '.join(DEVICES)}")
    if opts.network == "refinement" and opts.results is not None:
        raise UsageError("train refinement: --results is not supported (a result holds no clean ground truth)")
    if opts.network == "refinement" and getattr(opts, "family", "mixed") != "mixed":
        raise UsageError("train refinement: --family dressed is for completion only")


#: defaults of options the parser leaves None (so that the checks above see whether they were given)
IMPLIED = {
    "register": {"sdf_voxel": DEFAULT_SDF_VOXEL},  # the settings' own: services/settings.py
    "texture": {"prompt": "", "negative_prompt": "", "seed": 0, "steps": 30, "strength": 1.0},
    "batch": {"ray_cpus": 1.0, "ray_memory_gb": 3.0, "ray_transfer": "path"},
}

CHECKS = {"register": check_register, "fit": check_fit, "texture": check_texture, "batch": check_batch,
          "swap-parts": check_swap_parts, "train": check_train}


def check(command: str, opts) -> None:
    """Run ``command``'s option check (commands without combinations have none)."""
    if command in CHECKS:
        CHECKS[command](opts)


def with_defaults(command: str, opts):
    """``opts`` with the options left out set to their defaults (``IMPLIED``)."""
    for name, value in IMPLIED.get(command, {}).items():
        if getattr(opts, name, None) is None:
            setattr(opts, name, value)
    return opts
