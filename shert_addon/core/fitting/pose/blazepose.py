"""MediaPipe Pose's static-image pipeline (``Pose(static_image_mode=True,
model_complexity=1)``) on the numpy TFLite runtime: letterboxed person detection, the
first detection after weighted NMS -> rotated region of interest -> 256x256 crop ->
landmarks refined by the heatmap -> back to image pixels. No mediapipe, opencv or
protobuf needed: only the two model files (``model_files``).
"""
from __future__ import annotations

import numpy as np

from . import detection as det
from . import landmarks as lms
from .image_crop import NormalizedRect, crop_to_tensor
from .interpreter import Interpreter
from .model_files import PoseModelFiles, require_model_files
from .tflite_model import ModelError, TFLiteModel, load_model

N_BODY_LANDMARKS = 33


def _output_named(model: TFLiteModel, test, what: str) -> str:
    """The name of the one model output whose shape passes ``test``."""
    names = [model.tensors[i].name for i in model.outputs if test(model.tensors[i].shape)]
    if len(names) != 1:
        raise ModelError(f"the pose model has {len(names)} outputs that look like the {what}")
    return names[0]


class BlazePose:
    """``BlazePose()(image)``: (33, 3) (column px, row px, visibility 0..1) of the most
    prominent person in an (H, W, 3) uint8 RGB image, or None; as MediaPipe Pose's legacy
    solution with its default confidences (detection 0.5, presence 0.5). An instance reuses
    its buffers from call to call (about 85 MB): one per thread."""

    def __init__(self, files: PoseModelFiles | None = None, min_detection_confidence: float = 0.5,
                 min_presence: float = 0.5):
        files = files or require_model_files()
        self.min_detection_confidence, self.min_presence = min_detection_confidence, min_presence
        landmark_model = load_model(files.landmark)
        self._landmark_names = (
            _output_named(landmark_model, lambda s: int(np.prod(s)) == 5 * lms.N_LANDMARKS, "landmarks"),
            _output_named(landmark_model, lambda s: int(np.prod(s)) == 1, "presence flag"),
            _output_named(landmark_model, lambda s: len(s) == 4 and s[-1] == lms.N_LANDMARKS, "heatmap"))
        # only what the landmarks need: the segmentation and world-landmark heads are left out
        self.landmarker = Interpreter(landmark_model, outputs=list(self._landmark_names))
        detection_model = load_model(files.detection)
        self._box_name = _output_named(detection_model, lambda s: len(s) == 3 and s[-1] == 12, "detection boxes")
        self._score_name = _output_named(detection_model, lambda s: len(s) == 3 and s[-1] == 1, "detection scores")
        self.detector = Interpreter(detection_model)
        self.anchors = det.ssd_anchors()
        boxes = detection_model.tensors[detection_model.tensor_index(self._box_name)].shape
        if boxes[1] != len(self.anchors):
            raise ModelError(f"the detection model has {boxes[1]} boxes, not one per anchor ({len(self.anchors)})")

    def detect(self, image: np.ndarray) -> list[det.Detection]:
        """People in ``image`` (normalized to it), best first."""
        full = NormalizedRect(0.5, 0.5, 1.0, 1.0)
        tensor, padding = crop_to_tensor(image, full, (det.INPUT_SIZE, det.INPUT_SIZE), (-1.0, 1.0), "zero")
        out = self.detector.run(tensor)
        found = det.decode(out[self._box_name][0], out[self._score_name][0, :, 0], self.anchors,
                           self.min_detection_confidence)
        return [det.remove_letterbox(d, padding) for d in det.weighted_nms(found)]

    def landmarks(self, image: np.ndarray, roi: NormalizedRect) -> np.ndarray | None:
        """(39, 4) landmarks (x, y normalized to the image, z, visibility) in ``roi``, or
        None when the model says no person is there."""
        size = (lms.INPUT_SIZE, lms.INPUT_SIZE)
        tensor, padding = crop_to_tensor(image, roi, size, (0.0, 1.0), "replicate")
        out = self.landmarker.run(tensor)
        raw, flag, heatmap = (out[n] for n in self._landmark_names)
        if not float(flag.ravel()[0]) > self.min_presence:
            return None
        points = lms.refine_from_heatmap(lms.decode(raw.ravel()), heatmap[0])
        return lms.project(lms.remove_letterbox(points, padding), roi)

    def __call__(self, image: np.ndarray) -> np.ndarray | None:
        """(33, 3) keypoints (column px, row px, visibility) of one person, or None."""
        image = _checked(image)
        return self.keypoints(image, self.detect(image))

    def keypoints(self, image: np.ndarray, found: list[det.Detection]) -> np.ndarray | None:
        """The second half of ``__call__``: the keypoints (33, 3) of the first of ``found``
        (``detect(image)``'s people), or None. ``detect`` and this use separate interpreters: one
        thread may detect the next image while another runs this on the last (``core.fitting.keypoints``)."""
        image = _checked(image)
        if not found:
            return None
        h, w = image.shape[:2]
        points = self.landmarks(image, det.detection_to_roi(found[0], (w, h)))
        if points is None:
            return None
        return np.stack([points[:N_BODY_LANDMARKS, 0] * w, points[:N_BODY_LANDMARKS, 1] * h,
                         points[:N_BODY_LANDMARKS, 3]], 1)


def _checked(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    return image
