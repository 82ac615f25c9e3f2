"""GroundingDINO + SAM2 adapters on tiny randomly initialised models (plumbing and shapes, not accuracy)."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("transformers")
pytest.importorskip("torch")

from pipeline.objects import Prompt  # noqa: E402
from pipeline.objects.hf import (GroundingDinoDetector, HFConfig, HFObjects, ModelUnavailable,  # noqa: E402
                                 Sam2Segmenter)

VOCAB = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "a", "red", "box", "plate", "the"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    import torch
    from transformers import (BertTokenizer, GroundingDinoConfig, GroundingDinoForObjectDetection,
                              GroundingDinoImageProcessorPil, GroundingDinoProcessor, Sam2Config,
                              Sam2ImageProcessor, Sam2Model, Sam2Processor)

    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("hf")
    (root / "vocab.txt").write_text("\n".join(VOCAB))
    gd = root / "gd"
    GroundingDinoProcessor(image_processor=GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 96}),
                           tokenizer=BertTokenizer(str(root / "vocab.txt"))).save_pretrained(gd)
    cfg = GroundingDinoConfig(
        backbone_config={"model_type": "swin", "image_size": 64, "patch_size": 4, "embed_dim": 8,
                         "depths": [1, 1, 1, 1], "num_heads": [1, 1, 1, 1], "window_size": 2,
                         "out_features": ["stage2", "stage3", "stage4"]},
        text_config={"model_type": "bert", "vocab_size": len(VOCAB), "hidden_size": 32, "num_hidden_layers": 1,
                     "num_attention_heads": 2, "intermediate_size": 16},
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_attention_heads=2, decoder_attention_heads=2,
        encoder_ffn_dim=32, decoder_ffn_dim=32, num_queries=8, num_feature_levels=3, encoder_n_points=1,
        decoder_n_points=1, max_text_len=16)
    GroundingDinoForObjectDetection(cfg).save_pretrained(gd)
    sam = root / "sam2"
    try:
        Sam2Processor(image_processor=Sam2ImageProcessor(size={"height": 64, "width": 64})).save_pretrained(sam)
    except ImportError:  # no torchvision: the adapter's built-in SAM2 processing reads this config
        sam.mkdir(parents=True, exist_ok=True)
        (sam / "preprocessor_config.json").write_text(json.dumps({"size": {"height": 64, "width": 64}}))
    sc = Sam2Config(
        vision_config={"backbone_config": {"model_type": "sam2_hiera_det_model", "hidden_size": 8,
                                           "num_attention_heads": 1, "blocks_per_stage": [1, 1, 1, 1],
                                           "embed_dim_per_stage": [8, 16, 32, 64],
                                           "num_attention_heads_per_stage": [1, 1, 1, 1],
                                           "window_size_per_stage": [4, 4, 4, 4], "global_attention_blocks": [],
                                           "image_size": [64, 64]},
                       "backbone_channel_list": [64, 32, 16, 8], "fpn_hidden_size": 32,
                       "backbone_feature_sizes": [[16, 16], [8, 8], [4, 4]]},
        prompt_encoder_config={"hidden_size": 32, "image_size": 64, "patch_size": 16},
        mask_decoder_config={"hidden_size": 32, "num_attention_heads": 2, "mlp_dim": 32, "iou_head_hidden_dim": 32})
    Sam2Model(sc).save_pretrained(sam)
    return gd, sam


def _img(H=48, W=64):
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)


def test_grounding_dino_boxes_in_pixels(tiny):
    gd, _ = tiny
    det = GroundingDinoDetector(gd, box_threshold=0.0, text_threshold=0.0, device="cpu")
    found = det.detect_all(_img(), "red box")
    assert found and all(len(b) == 4 and 0 <= b[0] < b[2] <= 64 and 0 <= b[1] < b[3] <= 48 for b, _, _ in found)
    assert [s for _, s, _ in found] == sorted((s for _, s, _ in found), reverse=True)
    strict = GroundingDinoDetector(gd, box_threshold=1.01, device="cpu")
    with pytest.raises(Exception, match="found no"):
        strict.detect(_img(), "red box")


def test_sam2_box_prompt_masks_and_video_tracking(tiny):
    gd, sam = tiny
    seg = Sam2Segmenter(sam, device="cpu", mask_threshold=-1e9)  # random weights: take every pixel
    m, score = seg.segment(_img(), (10, 8, 40, 30))
    assert m.shape == (48, 64) and m.dtype == bool and np.isfinite(score)
    backend = HFObjects(HFConfig(dino=str(gd), box_threshold=0.0, text_threshold=0.0, device="cpu", min_area_px=1),
                        segmenter=seg)
    frames = [(_img(), None) for _ in range(3)]
    box_t, text_t, out_t = backend.track(iter(frames), [("box", Prompt(box=(10, 8, 40, 30))),
                                                        ("plate", Prompt(text="plate")),
                                                        ("ghost", Prompt(box=(900, 10, 950, 60)))])
    assert [x.shape for x in box_t.masks] == [(48, 64)] * 3 and box_t.backend == "hf"
    assert text_t.box is not None and all(x is not None for x in text_t.masks)
    assert all(x is None for x in out_t.masks) and "outside" in out_t.messages[0]


def test_missing_weights_are_a_clear_error(tmp_path):
    with pytest.raises(ModelUnavailable, match="nothing is downloaded"):
        Sam2Segmenter(tmp_path / "no-such-model", device="cpu")
