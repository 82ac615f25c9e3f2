"""GroundingDINO + SAM2 through ``transformers`` (the paper's object models), CPU or GPU.

- :class:`GroundingDinoDetector`: text prompt -> box on a frame (``GroundingDinoProcessor`` ->
  ``GroundingDinoForObjectDetection`` -> ``post_process_grounded_object_detection`` with a box
  and a text threshold; the best-scoring box is the object's).
- :class:`Sam2Segmenter`: box -> mask (``Sam2Processor`` -> ``Sam2Model`` with ``input_boxes``
  -> ``post_process_masks`` to the frame's size; of SAM2's candidate masks the one with the best
  predicted IoU).
- :class:`HFObjects`: the backend: each object's box (its box prompt, or GroundingDINO from its
  text) on the first frame, then through the video by re-prompting SAM2 on every frame with the
  box of the previous frame's mask (grown by ``box_margin``). transformers 5 also has a SAM2
  *video* model (``Sam2VideoModel`` with memory attention); this adapter uses the image model's
  box re-prompting, which needs no video session and works frame by frame.

Weights come from a local folder or the Hugging Face cache, never the network
(``local_files_only=True``); a missing model is a :class:`ModelUnavailable` naming what to put
where. Defaults: ``IDEA-Research/grounding-dino-tiny`` and ``facebook/sam2.1-hiera-tiny``.
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from ..errors import HRT1Error, InputError
from .types import ObjectTrack, Prompt, mask_box

log = logging.getLogger(__name__)

DEFAULT_DINO = "IDEA-Research/grounding-dino-tiny"
DEFAULT_SAM2 = "facebook/sam2.1-hiera-tiny"


class ModelUnavailable(HRT1Error):
    """transformers or the model weights are not installed here."""


def _transformers():
    try:
        import torch  # noqa: F401
        import transformers
    except ImportError as exc:
        raise ModelUnavailable("the GroundingDINO + SAM2 backend needs transformers and torch "
                               f"(.ci/setup installs them): {exc}") from exc
    return transformers


def _load(cls, source: str | Path, what: str, device: str | None = None):
    src = str(source)
    try:
        obj = cls.from_pretrained(src, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise ModelUnavailable(
            f"{what}: no weights at {src!r} (a local folder, or a model id in the Hugging Face cache; "
            "nothing is downloaded: fetch it once on a machine with internet, e.g. "
            f"`huggingface-cli download {src}`, and copy the folder or the cache over): {exc}") from exc
    if device is not None and hasattr(obj, "to"):
        obj = obj.to(device)
    return obj.eval() if hasattr(obj, "eval") else obj


def _device(device: str | None) -> str:
    if device:
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class GroundingDinoDetector:
    """Text -> boxes with GroundingDINO (``model``: a local folder or a cached model id)."""

    def __init__(self, model: str | Path = DEFAULT_DINO, box_threshold: float = 0.35,
                 text_threshold: float = 0.25, device: str | None = None):
        tf = _transformers()
        self.device = _device(device)
        self.processor = _load(tf.AutoProcessor, model, "GroundingDINO processor")
        self.model = _load(tf.GroundingDinoForObjectDetection, model, "GroundingDINO model", self.device)
        self.box_threshold, self.text_threshold = float(box_threshold), float(text_threshold)

    def detect_all(self, rgb: np.ndarray, text: str) -> list[tuple[tuple[float, float, float, float], float, str]]:
        """Every box above the thresholds: [((x0, y0, x1, y1) px, score, label)], best first."""
        import torch

        if not text or not text.strip():
            raise InputError("GroundingDINO needs a text prompt")
        t = text.strip().lower()
        t = t if t.endswith(".") else t + "."  # GroundingDINO's phrase separator
        H, W = rgb.shape[:2]
        inputs = self.processor(images=rgb, text=t, return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.model(**inputs)
        res = self.processor.post_process_grounded_object_detection(
            out, inputs["input_ids"], threshold=self.box_threshold, text_threshold=self.text_threshold,
            target_sizes=[(H, W)])[0]
        boxes = res["boxes"].detach().cpu().numpy().reshape(-1, 4)
        scores = res["scores"].detach().cpu().numpy().reshape(-1)
        labels = list(res.get("text_labels", res.get("labels", [""] * len(scores))))
        order = np.argsort(-scores)
        out_list = []
        for k in order:
            x0, y0, x1, y1 = np.clip(boxes[k], 0, [W, H, W, H]).tolist()
            if x1 > x0 and y1 > y0:
                out_list.append(((x0, y0, x1, y1), float(scores[k]), str(labels[k])))
        return out_list

    def detect(self, rgb: np.ndarray, text: str) -> tuple[float, float, float, float]:
        found = self.detect_all(rgb, text)
        if not found:
            raise InputError(f"GroundingDINO found no {text!r} (box threshold {self.box_threshold}, "
                             f"text threshold {self.text_threshold})")
        return found[0][0]


class Sam2Segmenter:
    """Box -> mask with SAM2 (``model``: a local folder or a cached model id)."""

    def __init__(self, model: str | Path = DEFAULT_SAM2, device: str | None = None, mask_threshold: float = 0.0):
        tf = _transformers()
        self.device = _device(device)
        self.model = _load(tf.Sam2Model, model, "SAM2 model", self.device)
        self.mask_threshold = float(mask_threshold)
        from transformers.utils import is_torchvision_available

        if is_torchvision_available():
            self.processor = _load(tf.Sam2Processor, model, "SAM2 processor")
        else:  # transformers' Sam2ImageProcessor needs torchvision (whose wheel would pull a CUDA torch)
            self.processor = None
            self._pre = _sam2_preprocessor_config(model)
            log.info("SAM2: torchvision absent, using the built-in SAM2 pre-/post-processing")

    def segment(self, rgb: np.ndarray, box) -> tuple[np.ndarray, float]:
        """(H, W) bool mask of the object in ``box`` (x0, y0, x1, y1) px and SAM2's IoU score."""
        import torch

        H, W = rgb.shape[:2]
        b = [float(v) for v in box]
        if self.processor is None:
            return self._segment_builtin(rgb, b)
        inputs = self.processor(images=rgb, input_boxes=[[b]], return_tensors="pt").to(self.device)
        with torch.no_grad():
            out = self.model(**inputs, multimask_output=True)
        masks = self.processor.post_process_masks(out.pred_masks.cpu(), inputs["original_sizes"].cpu(),
                                                  mask_threshold=self.mask_threshold, binarize=True)[0]
        masks = masks.reshape(-1, *masks.shape[-2:]).numpy().astype(bool)  # (candidates, H, W)
        iou = out.iou_scores.detach().cpu().numpy().reshape(-1)[: len(masks)]
        k = int(np.argmax(iou)) if len(iou) else 0
        m = masks[k]
        if m.shape != (H, W):
            raise HRT1Error(f"SAM2 returned a {m.shape} mask for a {(H, W)} image")
        return m, float(iou[k]) if len(iou) else 0.0


    def _segment_builtin(self, rgb: np.ndarray, b: list[float]) -> tuple[np.ndarray, float]:
        """Sam2Processor's steps without torchvision: resize to the model's square input (no
        padding), rescale 1/255, normalise, boxes scaled to the input; masks (low-res logits)
        resized bilinearly to the frame and thresholded."""
        import cv2
        import torch

        H, W = rgb.shape[:2]
        p = self._pre
        h, w = p["height"], p["width"]
        x = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        x = (x - np.asarray(p["mean"], np.float32)) / np.asarray(p["std"], np.float32)
        pix = torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None].to(self.device)
        sb = torch.tensor([[[b[0] * w / W, b[1] * h / H, b[2] * w / W, b[3] * h / H]]], dtype=torch.float32)
        with torch.no_grad():
            out = self.model(pixel_values=pix, input_boxes=sb.to(self.device), multimask_output=True)
        logits = out.pred_masks.detach().cpu().float()
        logits = logits.reshape(-1, 1, *logits.shape[-2:])
        up = torch.nn.functional.interpolate(logits, size=(H, W), mode="bilinear", align_corners=False)[:, 0]
        masks = (up > self.mask_threshold).numpy()
        iou = out.iou_scores.detach().cpu().numpy().reshape(-1)[: len(masks)]
        k = int(np.argmax(iou)) if len(iou) else 0
        return masks[k], float(iou[k]) if len(iou) else 0.0


def _sam2_preprocessor_config(model) -> dict:
    """Input size and normalisation from the model's preprocessor_config.json (SAM2's defaults:
    1024 x 1024, ImageNet mean / std)."""
    import json

    cfg: dict = {}
    folder = Path(str(model))
    path = folder / "preprocessor_config.json" if folder.is_dir() else None
    if path is None:
        try:
            from huggingface_hub import hf_hub_download

            path = Path(hf_hub_download(str(model), "preprocessor_config.json", local_files_only=True))
        except Exception:  # no cached config: SAM2's defaults
            path = None
    if path is not None and path.is_file():
        cfg = json.loads(path.read_text())
    size = cfg.get("size") or {}
    return {"height": int(size.get("height", 1024)), "width": int(size.get("width", 1024)),
            "mean": cfg.get("image_mean", [0.485, 0.456, 0.406]), "std": cfg.get("image_std", [0.229, 0.224, 0.225])}


@dataclasses.dataclass(frozen=True)
class HFConfig:
    dino: str = DEFAULT_DINO
    sam2: str = DEFAULT_SAM2
    box_threshold: float = 0.35
    text_threshold: float = 0.25
    box_margin: float = 0.1  # the previous mask's box is grown by this fraction before re-prompting
    min_area_px: int = 30
    device: str | None = None


class HFObjects:
    """The GroundingDINO + SAM2 backend: ``track(frames, prompts, K)`` like the classical one."""

    name = "hf"

    def __init__(self, config: HFConfig | None = None, detector: GroundingDinoDetector | None = None,
                 segmenter: Sam2Segmenter | None = None):
        self.config = c = config or HFConfig()
        self._detector = detector
        self.segmenter = segmenter or Sam2Segmenter(c.sam2, c.device)

    @property
    def detector(self) -> GroundingDinoDetector:
        if self._detector is None:  # only text prompts need it
            c = self.config
            self._detector = GroundingDinoDetector(c.dino, c.box_threshold, c.text_threshold, c.device)
        return self._detector

    def detect(self, rgb: np.ndarray, prompt: Prompt, depth_m=None, K=None) -> tuple[float, float, float, float]:
        H, W = rgb.shape[:2]
        box = prompt.box_in_image((H, W))
        if box is not None:
            return box
        if prompt.text:
            return self.detector.detect(rgb, prompt.text)
        u, v = prompt.point
        return max(u - 40, 0.0), max(v - 40, 0.0), min(u + 40, float(W)), min(v + 40, float(H))

    def _grow(self, box, shape):
        H, W = shape
        x0, y0, x1, y1 = box
        mx, my = self.config.box_margin * (x1 - x0), self.config.box_margin * (y1 - y0)
        return max(x0 - mx, 0.0), max(y0 - my, 0.0), min(x1 + mx, float(W)), min(y1 + my, float(H))

    def track(self, frames: Iterable[tuple[np.ndarray, np.ndarray | None]], prompts: Sequence[tuple[str, Prompt]],
              K=None, occluders: Callable[[int], np.ndarray | None] | None = None,
              progress: Callable[[int], None] | None = None) -> list[ObjectTrack]:
        c = self.config
        names = [n for n, _ in prompts]
        tracks = {n: ObjectTrack(n, [], np.zeros(0), [], backend=self.name) for n in names}
        scores: dict[str, list[float]] = {n: [] for n in names}
        box: dict[str, tuple | None] = {n: None for n in names}
        for i, (rgb, _depth) in enumerate(frames):
            occ = occluders(i) if occluders is not None else None
            for name, prompt in prompts:
                mask, msg, score = None, "", 0.0
                try:
                    if box[name] is None:
                        if i == 0 or tracks[name].box is None:
                            b = self.detect(rgb, prompt)
                            tracks[name].box = b
                        else:
                            raise InputError("lost: no mask since an earlier frame")
                    else:
                        b = self._grow(box[name], rgb.shape[:2])
                    mask, score = self.segmenter.segment(rgb, b)
                    if occ is not None:
                        mask &= ~occ
                    if mask.sum() < c.min_area_px:
                        msg = f"no object found in the box {[round(v, 1) for v in b]}"
                        mask, score = None, 0.0
                except InputError as exc:
                    msg = str(exc)
                if mask is not None:
                    box[name] = mask_box(mask)
                tracks[name].masks.append(mask)
                tracks[name].messages.append(msg)
                scores[name].append(score)
            if progress is not None:
                progress(i)
        for n in names:
            tracks[n].scores = np.asarray(scores[n])
        return [tracks[n] for n in names]
