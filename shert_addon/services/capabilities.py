"""What this installation carries and can do: the runtime packages with their versions and
licences, and each feature with whether it is available here and why not (what the
preferences panel and ``python -m shert_addon info`` show). Nothing here imports torch or a
network package: it only looks (``importlib.util.find_spec`` / ``importlib.metadata``)."""
from __future__ import annotations

import importlib.metadata
import importlib.util
from dataclasses import dataclass

# runtime packages the extension zips bundle (build.py WHEELS), with the licence of each
BUNDLED = {
    "scipy": "BSD-3-Clause",
    "embreex": "MIT (Embree: Apache-2.0)",
    "qdldl": "Apache-2.0 (AMD ordering: BSD-3-Clause)",
    "xatlas": "MIT",
}
OPTIONAL = {  # installed by the user (never in the zip): what each adds
    "torch": "runs the learned networks with PyTorch (numpy runs them otherwise); training",
    "diffusers": "diffusion inpainting and repaint of textures (with torch and local weights)",
}


@dataclass(frozen=True)
class Component:
    """A package or data file of the runtime: name, version ('' when absent), licence, present."""

    name: str
    version: str
    licence: str
    present: bool


@dataclass(frozen=True)
class Feature:
    """A user-facing feature: available here, and how it runs or why it cannot (one line)."""

    name: str
    available: bool
    note: str


def _version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return ""


def components() -> list[Component]:
    """The bundled packages, the keypoint model, and the optional packages, as found here."""
    from ..core.fitting.pose.model_files import MEDIAPIPE_PIN, find_model_files

    out = [Component(name, _version(name), licence, importlib.util.find_spec(name) is not None)
           for name, licence in BUNDLED.items()]
    found = find_model_files() is not None  # build.py checks the files against the pinned wheel
    out.append(Component("MediaPipe Pose models", MEDIAPIPE_PIN.split("==")[1] if found else "",
                         "Apache-2.0 (Google)", found))
    out += [Component(name, _version(name), "", importlib.util.find_spec(name) is not None) for name in OPTIONAL]
    return out


def features(smplx_folder: str = "", diffusion_folder: str = "") -> list[Feature]:
    """Every feature with its availability here (``smplx_folder`` / ``diffusion_folder``: the
    user's settings, '' when unset)."""
    from ..core.fitting import keypoints
    from . import learned

    torch = importlib.util.find_spec("torch") is not None
    runner = "PyTorch" if torch else "numpy"
    out = [Feature("Register (SNS, completion, texture)", True, "numpy / SciPy / Embree"),
           Feature("Fit Body to Scan", True, "numpy (exact gradients, no PyTorch needed)")]
    found = keypoints.detector_available()
    out.append(Feature("Keypoint detector", found, "MediaPipe Pose's models, run with numpy" if found
                       else keypoints.INSTALL_HINT))
    for name, unavailable in (("Learned completion", learned.learned_unavailable()),
                              ("Learned refinement", learned.learned_unavailable(network="refinement"))):
        out.append(Feature(name, unavailable is None, unavailable or f"shipped weights, run with {runner}"))
    out.append(Feature("SMPL-X bodies", bool(smplx_folder),
                       smplx_folder or "set your SMPL-X folder (your own licensed files; never bundled)"))
    diffusion = importlib.util.find_spec("diffusers") is not None and torch
    out.append(Feature("Diffusion inpainting", diffusion and bool(diffusion_folder),
                       "local weights: " + diffusion_folder if diffusion and diffusion_folder else
                       ("set the diffusion weights folder" if diffusion else
                        "needs diffusers and PyTorch in Blender's Python (not bundled: see the README)")))
    return out


__all__ = ["BUNDLED", "Component", "Feature", "components", "features"]
