"""The video-understanding stage: object masks and per-frame 3D hands of a demo.

``understand(demo, config, prompts)`` runs the hand backend over every frame (then depth
alignment, the paper's Eq. 1, and temporal handling) and the object backend over the video,
and writes

- ``<demo>/out/hands.npz``: ``keypoints_3d`` (F, 21, 3) [m] camera frame, NaN rows where no
  hand; ``keypoints_2d`` (F, 21, 2) [px]; ``side`` (F,) 'right' / 'left' / ''; ``confidence``
  (F,); ``valid`` (F,) bool; ``aligned`` (F,) bool; ``translation_before`` /
  ``translation_after`` (F, 3) [m] (the keypoints' mean before / after depth alignment);
  ``frame_ids`` (F,); optionally ``vertices`` (F, V, 3) + ``faces`` (mesh hands);
- ``<demo>/out/masks/<object>/NNNNNN.png``: uint8, 255 = object (frames without a mask have no file);
**Given masks are never overwritten.** An object whose ``out/masks/<object>/`` already holds
masks (the ground truth ``hrt1 synth`` writes, masks a user supplied, or an earlier run's) is
not segmented: those masks are its masks (backend ``given``, reported as a message), and the
other objects' segmentation treats them as occluders. With ``resegment=True``
(``--resegment``) the object is segmented anew, and the old folder is first moved, whole, to
``<demo>/out/masks.prev/<object>/<UTC timestamp>/`` (reported in ``written`` and the
messages), so ``out/masks/<object>/`` (what :meth:`Demo.mask` reads) always holds one
consistent set and nothing is lost.
- ``<demo>/out/understand.json``: parameters, timings and every per-frame message.

Bad input never loses the other frames: a frame without a hand, without depth, an object not
found at its prompt, a prompt outside the image, an unreadable frame: each is a message of that
frame in the result (``messages``), and the run goes on.

``hands="remote"``: a :class:`~pipeline.hands.remote.HandsWorker` on another machine estimates
the hands (``hands_connect`` endpoints, ``hands_prefix``, ``hands_timeout_s`` per frame); depth
alignment and temporal handling stay here. A frame the worker does not answer, or answers with
an error, is that frame's message. When no worker is reachable for the first frame's whole
timeout, or ``hands_max_misses`` frames in a row go unanswered, the hand stage stops asking
(the remaining frames would each cost a timeout): the objects still run and are written, and
``errors["hands"]`` (in the result, its summary and understand.json) names the key and the
endpoint; the CLI then exits 1 and a console job fails with it. Hands the worker did answer
before it was lost are kept and written.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .demo_store import Demo, encode_png, write_bytes_atomic, write_json_atomic, write_npz_atomic
from .errors import HRT1Error, InputError
from .hands.align import AlignConfig, align_hand, occluder_mask, rejected
from .hands.remote import DEFAULT_MAX_MISSES, DEFAULT_PREFIX, DEFAULT_TIMEOUT_S, HandsWorkerGone
from .hands.temporal import HandTrackResult, TemporalConfig, build_track
from .hands.types import HandObservation
from .objects.types import ObjectTrack, Prompt

log = logging.getLogger(__name__)

HANDS_FILE = "hands.npz"
SUMMARY_FILE = "understand.json"
PREV_MASKS_DIR = "masks.prev"  # under out/: masks replaced by --resegment, <object>/<timestamp>/
HAND_BACKENDS = ("mediapipe", "hamer", "oracle", "remote")
OBJECT_BACKENDS = ("classical", "hf", "oracle", "none")


@dataclasses.dataclass(frozen=True)
class UnderstandConfig:
    hands: str = "mediapipe"  # mediapipe | hamer | oracle | remote | none
    objects: str = "classical"  # classical | hf | oracle | none
    search_every: int = 4  # MediaPipe: while no hand is followed, the full tiled search every N frames
    hamer_dir: str | None = None  # HaMeR results folder (default: found in the demo)
    hand_occluders: bool = False  # give the hands' masks to the object stage as occluders
    hf_dino: str | None = None  # objects=hf: GroundingDINO folder / cached id (default grounding-dino-tiny)
    hf_sam2: str | None = None  # objects=hf: SAM2 folder / cached id (default sam2.1-hiera-tiny)
    resegment: bool = False  # segment objects that already have masks (the old ones are moved aside)
    # hands=remote: the worker's zenoh endpoints (default $HRT1_ZENOH_CONNECT, else
    # hands.remote.DEFAULT_ENDPOINT), its key prefix, the seconds one frame may take, and how many
    # frames in a row may go unanswered before the worker counts as lost
    hands_connect: tuple[str, ...] = ()
    hands_prefix: str = DEFAULT_PREFIX
    hands_timeout_s: float = DEFAULT_TIMEOUT_S
    hands_max_misses: int = DEFAULT_MAX_MISSES
    oracle_noise_px: float = 3.0
    oracle_depth_bias: tuple[float, float] = (0.10, 0.25)
    oracle_min_visible: int = 6  # oracle: a hand is reported when at least this many keypoints are visible
    align: AlignConfig = dataclasses.field(default_factory=AlignConfig)
    temporal: TemporalConfig = dataclasses.field(default_factory=TemporalConfig)

    def __post_init__(self):
        if self.hands not in HAND_BACKENDS + ("none",):
            raise InputError(f"hands backend must be one of {', '.join(HAND_BACKENDS)} or none, got {self.hands!r}")
        if self.objects not in OBJECT_BACKENDS:
            raise InputError(f"objects backend must be one of {', '.join(OBJECT_BACKENDS)}, got {self.objects!r}")
        if self.search_every < 1:
            raise InputError(f"search_every must be >= 1, got {self.search_every}")
        if isinstance(self.hands_connect, str):  # "tcp/a:1,tcp/b:2" from a job's parameters
            object.__setattr__(self, "hands_connect", tuple(e.strip() for e in self.hands_connect.split(",") if e.strip()))
        object.__setattr__(self, "hands_connect", tuple(self.hands_connect))
        if not self.hands_timeout_s > 0:
            raise InputError(f"hands_timeout_s must be > 0, got {self.hands_timeout_s}")
        if self.hands_max_misses < 1:
            raise InputError(f"hands_max_misses must be >= 1, got {self.hands_max_misses}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class UnderstandResult:
    frames: int
    frame_ids: list[str]
    hands: HandTrackResult | None
    objects: list[ObjectTrack]
    messages: list[dict]  # {"frame": i, "frame_id", "stage": "hands"|"objects:<name>"|"frame", "message"}
    seconds: dict[str, float]
    written: dict[str, str] = dataclasses.field(default_factory=dict)
    errors: dict[str, str] = dataclasses.field(default_factory=dict)  # stage -> why it stopped (module docstring)

    def summary(self) -> dict:
        hands = None
        if self.hands is not None:
            hands = {"valid_frames": int(self.hands.valid.sum()), "aligned_frames": int(self.hands.aligned.sum()),
                     "side": next((s for s in self.hands.side if s), "")}
        return {"frames": self.frames, "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
                "hands": hands,
                "objects": {t.name: {"frames_with_mask": int(sum(m is not None for m in t.masks)),
                                     "box": None if t.box is None else [round(float(b), 1) for b in t.box],
                                     "backend": t.backend} for t in self.objects},
                "messages": self.messages, "written": self.written, "errors": self.errors}


def prompts_from_meta(demo: Demo) -> dict[str, Prompt]:
    """Prompts kept in meta.json: ``"prompts": {"<object>": [x0, y0, x1, y1] | [u, v] | {...}}``;
    for a text-prompt backend the object names themselves (``objects``) are the texts."""
    out: dict[str, Prompt] = {}
    raw = demo.meta.extra.get("prompts") if isinstance(demo.meta.extra, Mapping) else None
    if isinstance(raw, Mapping):
        for name, value in raw.items():
            out[str(name)] = Prompt.parse(value)
    for role in ("manipulated", "secondary"):
        name = demo.meta.objects.get(role)
        if name and name not in out:
            out[name] = Prompt(text=name)
    return out


def _read_frame(demo: Demo, i: int, messages: list[dict], need_depth: bool = True):
    rgb = depth = None
    try:
        rgb = demo.rgb(i)
    except HRT1Error as exc:
        messages.append({"frame": i, "frame_id": demo.frame_ids[i], "stage": "frame", "message": str(exc)})
        return None, None
    if need_depth:
        try:
            depth = demo.depth_m(i)
        except HRT1Error as exc:
            messages.append({"frame": i, "frame_id": demo.frame_ids[i], "stage": "frame",
                             "message": f"missing depth ({exc}): hands not aligned, objects from colour only"})
            return rgb, None
        if not (depth > 0).any():
            messages.append({"frame": i, "frame_id": demo.frame_ids[i], "stage": "frame",
                             "message": "missing depth (no readings in this frame): hands not aligned, "
                                        "objects from colour only"})
            depth = None
    return rgb, depth


def make_hand_source(demo: Demo, config: UnderstandConfig, truth=None):
    """A callable (i, rgb, K, depth) -> [HandObservation] for the configured backend; one with a
    ``close()`` (remote: its zenoh session) is closed by :func:`understand`."""
    if config.hands == "remote":
        from .hands.remote import RemoteHandSource, client_zenoh_config

        return RemoteHandSource(client_zenoh_config(config.hands_connect), config.hands_prefix,
                                config.hands_timeout_s, config.hands_max_misses)
    if config.hands == "mediapipe":
        from .hands.mediapipe_backend import MediaPipeHands

        est = MediaPipeHands()

        def mp_source(i, rgb, K, depth=None):
            search = not est._last and (i % config.search_every == 0)
            return est.estimate(rgb, K, search=search or bool(est._last))

        return mp_source
    if config.hands == "hamer":
        from .hands.hamer import HamerResults, find_hamer_folder

        folder = Path(config.hamer_dir) if config.hamer_dir else find_hamer_folder(demo.root)
        if folder is None:
            raise InputError(f"{demo.root}: no HaMeR results (out/hamer/model/NNNNNN.npz or hamer_out/); "
                             "give the folder with --hamer-dir")
        src = HamerResults(folder)
        return lambda i, rgb, K, depth=None: src.estimate_frame(demo.frame_ids[i], K)
    if config.hands == "oracle":
        from .hands.oracle import OracleConfig, OracleHands

        if truth is None:
            raise InputError(f"{demo.root}: the oracle hand backend needs the synthetic scene's truth "
                             "(<scene>/truth next to the demo)")
        orc = OracleHands(truth, OracleConfig(noise_px=config.oracle_noise_px,
                                              depth_bias=tuple(config.oracle_depth_bias),
                                              min_visible=config.oracle_min_visible))
        return lambda i, rgb, K, depth=None: orc.estimate_frame(i, K)
    raise InputError(f"unknown hands backend {config.hands!r}")


def find_truth(demo: Demo):
    from .synth.truth import load_truth

    p = demo.root.parent / "truth"
    return load_truth(p) if (p / "truth.json").is_file() else None


def understand(demo: Demo, config: UnderstandConfig | None = None, prompts: Mapping[str, Prompt] | None = None,
               progress: Callable[[str, int, int], None] | None = None, write: bool = True,
               frames: range | None = None) -> UnderstandResult:
    """Run hands and objects over ``demo`` and (``write``) store the results (module docstring).

    ``prompts``: object name -> Prompt, in segmentation order (the object that ends on top
    first); default from meta.json. ``progress(stage, i, n)`` is called after each frame.
    """
    config = config or UnderstandConfig()
    idx = list(frames if frames is not None else range(demo.num_frames))
    F = len(idx)
    messages: list[dict] = []
    seconds: dict[str, float] = {}
    truth = find_truth(demo) if "oracle" in (config.hands, config.objects) else None

    # ---- hands
    hand_track = None
    errors: dict[str, str] = {}
    if config.hands != "none":
        hand_track = _hand_stage(demo, config, truth, idx, messages, seconds, errors, progress)

    # ---- objects
    tracks: list[ObjectTrack] = []
    if config.objects != "none":
        t0 = time.perf_counter()
        prompts = dict(prompts) if prompts is not None else prompts_from_meta(demo)
        if config.objects == "oracle" and not prompts:
            if truth is None:
                raise InputError(f"{demo.root}: the oracle object backend needs the synthetic scene's truth")
            prompts = {n: Prompt(text=n) for n in truth.object_names}
        given: dict[str, ObjectTrack] = {}
        if not config.resegment:  # given masks win: never segment (and overwrite) them
            for name in list(prompts):
                if has_given_masks(demo, name):
                    given[name] = given_track(demo, name, idx)
                    n_ok = sum(m is not None for m in given[name].masks)
                    messages.append({"frame": None, "frame_id": None, "stage": f"objects:{name}",
                                     "message": f"using the given masks in {demo.mask_dir(name)} ({n_ok}/{F} frames); "
                                                "not segmented (--resegment segments anew, keeping the old ones "
                                                f"in out/{PREV_MASKS_DIR}/)"})
            prompts = {n: p for n, p in prompts.items() if n not in given}
        if config.objects == "oracle":
            from .objects.oracle import oracle_tracks

            if truth is None:
                raise InputError(f"{demo.root}: the oracle object backend needs the synthetic scene's truth")
            tracks = oracle_tracks(truth, list(prompts))
            tracks = [dataclasses.replace(t, masks=[t.masks[i] for i in idx], messages=[t.messages[i] for i in idx],
                                          scores=t.scores[idx]) for t in tracks]
        elif prompts:
            tracks = _track_objects(demo, config, prompts, idx, hand_track, messages, progress,
                                    given={n: t for n, t in given.items()})
        elif given:
            tracks = []
        else:
            messages.append({"frame": None, "frame_id": None, "stage": "objects",
                             "message": "no object prompts (give --prompt NAME=x0,y0,x1,y1 or 'prompts' in meta.json)"})
        tracks = list(given.values()) + tracks
        for t in tracks:
            if t.backend == "given":
                continue
            for k, m in enumerate(t.messages):
                if m:
                    messages.append({"frame": idx[k], "frame_id": demo.frame_ids[idx[k]], "stage": f"objects:{t.name}",
                                     "message": m})
        seconds["objects"] = time.perf_counter() - t0

    result = UnderstandResult(F, [demo.frame_ids[i] for i in idx], hand_track, tracks, messages, seconds,
                              errors=errors)
    if write:
        t0 = time.perf_counter()
        write_results(demo, result, config)
        seconds["write"] = time.perf_counter() - t0
        write_json_atomic(demo.out_dir / SUMMARY_FILE, {"params": config.to_dict(), **result.summary()})
    return result


def _hand_stage(demo, config, truth, idx, messages, seconds, errors, progress) -> HandTrackResult | None:
    """Hands on every frame of ``idx``, depth-aligned, then the temporal track; None when the
    backend gave up before any frame (``errors["hands"]`` says why)."""
    K, F = demo.K, len(idx)
    t0 = time.perf_counter()
    per_frame: list[list[HandObservation]] = [[] for _ in range(F)]
    source = make_hand_source(demo, config, truth)
    t_det = t_align = 0.0
    try:
        for k, i in enumerate(idx):
            rgb, depth = _read_frame(demo, i, messages)
            if rgb is not None:
                ta = time.perf_counter()
                failed = False
                try:
                    obs = source(i, rgb, K, depth)
                except HandsWorkerGone as exc:  # asking on would cost a timeout per frame
                    errors["hands"] = str(exc)
                    messages.append({"frame": i, "frame_id": demo.frame_ids[i], "stage": "hands", "message": str(exc)})
                    messages.append({"frame": None, "frame_id": None, "stage": "hands",
                                     "message": f"hands stopped at frame {demo.frame_ids[i]}: it and the "
                                                f"{F - k - 1} frames after it not estimated"})
                    break
                except HRT1Error as exc:
                    messages.append({"frame": i, "frame_id": demo.frame_ids[i], "stage": "hands", "message": str(exc)})
                    obs, failed = [], True
                tb = time.perf_counter()
                t_det += tb - ta
                per_frame[k] = _align_frame(obs, depth, K, config, demo.frame_ids[i], i, messages)
                t_align += time.perf_counter() - tb
                if not obs and not failed:
                    messages.append({"frame": i, "frame_id": demo.frame_ids[i], "stage": "hands",
                                     "message": "no hand found"})
            if progress:
                progress("hands", k, F)
    finally:
        if hasattr(source, "close"):
            source.close()
    seconds["hands_detect"] = t_det
    seconds["hands_align"] = t_align
    seconds["hands"] = time.perf_counter() - t0
    if "hands" in errors and not getattr(source, "answered", 0):
        return None  # nothing estimated: no hands.npz rather than one that says "no hand anywhere"
    track = build_track(per_frame, demo.meta.hand_side if demo.has_meta else "", config.temporal)
    for k, f in enumerate(track.flags):
        for flag in f:
            if flag != "not_depth_aligned":
                messages.append({"frame": idx[k], "frame_id": demo.frame_ids[idx[k]], "stage": "hands",
                                 "message": flag})
    return track


def _align_frame(obs, depth, K, config, frame_id, i, messages) -> list[HandObservation]:
    aligned = []
    for o in obs:
        a = align_hand(o, depth, K, config.align)
        for note in a.notes:
            if not note.startswith("oracle"):
                messages.append({"frame": i, "frame_id": frame_id, "stage": "hands", "message": note})
        if rejected(a):  # the depth sees no hand there: a false detection is dropped, never a gripper pose
            u, v = np.nanmean(np.asarray(a.keypoints_2d, np.float64), axis=0)
            messages.append({"frame": i, "frame_id": frame_id, "stage": "hands",
                             "message": f"{a.side or 'a'} hand at ({u:.0f}, {v:.0f}) px dropped: the depth sees no hand there"})
            continue
        aligned.append(a)
    return aligned


def has_given_masks(demo: Demo, name: str) -> bool:
    """Whether ``out/masks/<name>/`` holds at least one mask file."""
    d = demo.mask_dir(name)
    return d.is_dir() and any(p.suffix.lower() == ".png" for p in d.iterdir())


def given_track(demo: Demo, name: str, idx: list[int]) -> ObjectTrack:
    """The masks in ``out/masks/<name>/`` as a track (None, with a message, where a frame has none)."""
    masks, msgs = [], []
    for i in idx:
        try:
            m = demo.mask(name, i)
            msgs.append("" if m is not None else "no given mask for this frame")
        except HRT1Error as exc:
            m = None
            msgs.append(f"given mask unreadable: {exc}")
        masks.append(m)
    scores = np.array([0.0 if m is None else 1.0 for m in masks])
    first = next((m for m in masks if m is not None), None)
    from .objects.types import mask_box

    return ObjectTrack(name, masks, scores, msgs, box=None if first is None else mask_box(first), backend="given")


def _track_objects(demo, config, prompts, idx, hand_track, messages, progress,
                   given: Mapping[str, ObjectTrack] | None = None) -> list[ObjectTrack]:
    K = demo.K
    items = list(prompts.items())
    shape = demo.image_size
    for name, p in items:
        why = p.outside(shape)
        if why:
            messages.append({"frame": idx[0], "frame_id": demo.frame_ids[idx[0]], "stage": f"objects:{name}",
                             "message": f"prompt outside the image: {why}"})

    def frames():
        for i in idx:
            rgb, depth = _read_frame(demo, i, [], need_depth=True)
            if rgb is None:
                rgb = np.zeros(shape + (3,), np.uint8)
            yield rgb, depth

    occ = None
    given = dict(given or {})
    if config.hand_occluders and hand_track is not None:
        from .hands.types import HandObservation as HO

        def occ(k):
            if not hand_track.valid[k]:
                return None
            o = HO(hand_track.keypoints_2d[k], hand_track.keypoints_3d[k], "", 1.0)
            try:
                depth = demo.depth_m(idx[k])
            except HRT1Error:
                return None
            return occluder_mask(o, depth, K, config.align)

    if given:  # the given objects' masks are occluders of the ones segmented here
        hand_occ = occ

        def occ(k):
            out = hand_occ(k) if hand_occ is not None else None
            for t in given.values():
                m = t.masks[k]
                if m is not None:
                    out = m.copy() if out is None else (out | m)
            return out

    if config.objects == "classical":
        from .objects.classical import ClassicalSegmenter

        seg = ClassicalSegmenter()
        return seg.track(frames(), items, K, occ,
                         progress=(lambda k: progress("objects", k, len(idx))) if progress else None)
    if config.objects == "hf":
        from .objects.hf import DEFAULT_DINO, DEFAULT_SAM2, HFConfig, HFObjects

        seg = HFObjects(HFConfig(dino=config.hf_dino or DEFAULT_DINO, sam2=config.hf_sam2 or DEFAULT_SAM2))
        return seg.track(frames(), items, K, occ,
                         progress=(lambda k: progress("objects", k, len(idx))) if progress else None)
    raise InputError(f"unknown objects backend {config.objects!r}")


def write_results(demo: Demo, result: UnderstandResult, config: UnderstandConfig) -> None:
    out = demo.out_dir
    out.mkdir(parents=True, exist_ok=True)
    if result.hands is not None:
        h = result.hands
        arrays = dict(keypoints_3d=h.keypoints_3d.astype(np.float64), keypoints_2d=h.keypoints_2d.astype(np.float64),
                      side=h.side.astype("U5"), confidence=h.confidence.astype(np.float64), valid=h.valid,
                      aligned=h.aligned, translation_before=h.translation_before.astype(np.float64),
                      translation_after=h.translation_after.astype(np.float64),
                      frame_ids=np.array(result.frame_ids, dtype="U16"),
                      flags=np.array([",".join(f) for f in h.flags], dtype="U128"),
                      backend=np.array(config.hands))
        if h.vertices is not None:
            arrays["vertices"] = h.vertices.astype(np.float64)
            if h.faces is not None:
                arrays["faces"] = np.asarray(h.faces, dtype=np.int64)
        write_npz_atomic(out / HANDS_FILE, **arrays)
        result.written["hands"] = str(out / HANDS_FILE)
    elif "hands" in result.errors and (out / HANDS_FILE).is_file():
        # kept (nothing stored is lost), but a later transfer must not take it for this run's
        when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime((out / HANDS_FILE).stat().st_mtime))
        result.errors["hands"] += f"; {out / HANDS_FILE} is an earlier run's hands (written {when}), kept"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for t in result.objects:
        d = demo.mask_dir(t.name)
        if t.backend == "given":  # read from there: nothing to write
            result.written[f"masks:{t.name}"] = str(d)
            continue
        if d.is_dir() and any(d.iterdir()):
            prev = out / PREV_MASKS_DIR / t.name / stamp
            k = 1
            while prev.exists():
                prev = out / PREV_MASKS_DIR / t.name / f"{stamp}-{k}"
                k += 1
            prev.parent.mkdir(parents=True, exist_ok=True)
            os.replace(d, prev)  # one rename: the old set is kept whole
            result.written[f"masks_prev:{t.name}"] = str(prev)
            result.messages.append({"frame": None, "frame_id": None, "stage": f"objects:{t.name}",
                                    "message": f"the earlier masks were moved to {prev}"})
        d.mkdir(parents=True, exist_ok=True)
        for fid, m in zip(result.frame_ids, t.masks):
            p = d / f"{fid}.png"
            if m is None:
                continue
            write_bytes_atomic(p, encode_png(m.astype(np.uint8) * 255))
        result.written[f"masks:{t.name}"] = str(d)
