import numpy as np
import pytest
import torch

from finevln.core.config import ConfigError, from_dict
from finevln.prepare.detection import Box, DetectionFrame, Detector, DetectorConfig, GroundingDinoDetector, SimulatorDetector, build_caption, build_detector, match_entities, phrase_token_spans
from finevln.core.episodes import Demonstration, Episode
from finevln.core.actions import Observation

NAMES = ("red box", "blue box", "office chair", "plant")


def demo(T=3):
    ep = Episode("ep1", "t1", "house_0", "train", "Go to the red box.", (0, 0, 0), 0.0, (2, 0, 2), 1.0,
                 ((0, 0, 0), (2, 0, 2)), 2.8)  # fmt: skip
    boxes = np.zeros((T, 4, 4), np.float32)
    boxes[:, 0] = [10, 10, 20, 30]  # red box
    boxes[:, 1] = [40, 5, 60, 25]  # blue box (larger than the red one)
    boxes[:, 2] = [0, 0, 5, 5]  # office chair
    visible = np.ones((T, 4), bool)
    visible[1, 0] = False  # red box occluded in frame 1
    visible[:, 3] = False  # the plant is never seen
    return Demonstration(ep, np.zeros(T, np.int64), np.zeros((T, 3)), np.zeros(T), np.tile(np.eye(4), (T, 1, 1)),
                         np.eye(3), np.array([11, 12, 13, 14]), NAMES, boxes, visible,
                         _rgb=np.zeros((T, 32, 64, 3), np.uint8))  # fmt: skip


def test_entity_matching_rule():
    assert match_entities("the red box", NAMES) == [0]
    assert match_entities("Red Boxes", NAMES) == [0]
    assert match_entities("box", NAMES) == [0, 1]
    assert match_entities("a chair", NAMES) == [2]
    assert match_entities("wooden chair", NAMES) == []
    assert match_entities("piano", NAMES) == []


def test_simulator_detector_union_largest_and_visibility():
    d = demo()
    det = SimulatorDetector()
    assert isinstance(det, Detector)
    f0 = DetectionFrame.from_demonstration(d, 0)
    red, box, chair, plant, piano = det.detect(f0, ["the red box", "box", "office chair", "plant", "piano"])
    assert red == Box(10, 10, 20, 30, 1.0, (11,))
    assert (box.x0, box.y0, box.x1, box.y1) == (10, 5, 60, 30) and box.sources == (11, 12)  # union
    assert chair.area == 25 and plant is None and piano is None
    largest = SimulatorDetector(multiple="largest").detect(f0, ["box"])[0]
    assert largest.sources == (12,) and largest.area == 400
    f1 = DetectionFrame.from_demonstration(d, 1)
    assert det.detect(f1, ["red box"]) == [None]  # occluded
    assert det.detect(f1, ["box"])[0].sources == (12,)
    assert SimulatorDetector(min_area=30).detect(f0, ["office chair"]) == [None]
    batch = det.detect_batch([DetectionFrame.from_demonstration(d, t) for t in range(3)], ["red box"])
    assert [b[0] is None for b in batch] == [False, True, False]
    assert np.array_equal(red.as_array(), np.array([10, 10, 20, 30], np.float32))


def test_simulator_detector_from_observation_and_errors():
    obs = Observation(np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32), np.eye(4), np.eye(3),
                      np.zeros(3), 0.0, np.array([[1, 1, 4, 4]], np.float32), np.array([True]), np.array([13]))  # fmt: skip
    frame = DetectionFrame.from_observation(obs, {13: "office chair"})
    assert SimulatorDetector().detect(frame, ["chair"])[0].sources == (13,)
    # a real camera's observation has no instance boxes: the frame is image-only, nothing is found
    camera = Observation(obs.rgb, obs.depth, obs.pose, obs.intrinsics, obs.position, 0.0)
    assert not camera.has_instance_boxes and obs.has_instance_boxes
    assert SimulatorDetector().detect(DetectionFrame.from_observation(camera, {}), ["chair"]) == [None]
    with pytest.raises(KeyError, match=r"\[13\]"):
        DetectionFrame.from_observation(obs, {})
    with pytest.raises(ValueError, match="needs instance boxes"):
        SimulatorDetector().detect(DetectionFrame.from_image(np.zeros((4, 4, 3), np.uint8)), ["chair"])
    with pytest.raises(IndexError, match="episode ep1: frame 9"):
        DetectionFrame.from_demonstration(demo(), 9)
    bad = DetectionFrame(boxes=np.zeros((2, 4)), visible=np.ones(2, bool), entity_names=("a",), source="ep9 frame 0")
    with pytest.raises(ValueError, match="ep9 frame 0"):
        SimulatorDetector().detect(bad, ["a"])


def test_caption_and_spans():
    caption, spans = build_caption(["A red box", "plant."])
    assert caption == "a red box. plant."
    assert [caption[s:e] for s, e in spans] == ["a red box", "plant"]
    offsets = [(0, 0), (0, 1), (2, 5), (6, 9), (9, 10), (11, 16), (16, 17), (0, 0)]
    assert phrase_token_spans(offsets, spans) == [[1, 2, 3], [5]]
    with pytest.raises(ValueError, match="empty"):
        build_caption(["door", " "])


def test_config_and_table():
    assert isinstance(build_detector(), SimulatorDetector)
    with pytest.raises(ConfigError, match="known detectors: grounding_dino, simulator"):
        from_dict(DetectorConfig, {"name": "yolo"}, "detector")
    with pytest.raises(ConfigError, match="model_path"):
        build_detector(DetectorConfig(name="grounding_dino"))
    with pytest.raises(ConfigError, match="detector.box_threshold"):
        from_dict(DetectorConfig, {"box_threshold": 1.5}, "detector")


# ---------------------------------------------------------------- Grounding DINO, tiny random weights


@pytest.fixture(scope="module")
def tiny_dino(tmp_path_factory):
    from transformers import (
        BertConfig,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoProcessor,
        SwinConfig,
    )

    try:
        from transformers import GroundingDinoImageProcessorPil as ImageProcessor
    except ImportError:  # older transformers
        from transformers import GroundingDinoImageProcessor as ImageProcessor
    from finevln.encoders.text import load_tokenizer

    torch.manual_seed(0)
    torch.set_num_threads(1)
    swin = SwinConfig(embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4, image_size=64,
                      out_features=["stage2", "stage3", "stage4"])  # fmt: skip
    text = BertConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=37,
                      max_position_embeddings=128)  # fmt: skip
    cfg = GroundingDinoConfig(backbone_config=swin, text_config=text, d_model=32, encoder_layers=1,
                              decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32, encoder_attention_heads=2,
                              decoder_attention_heads=2, num_queries=30, encoder_n_points=1, decoder_n_points=1,
                              max_text_len=64)  # fmt: skip
    model = GroundingDinoForObjectDetection(cfg).eval()
    # the real uncased BERT WordPiece vocabulary Grounding DINO uses, from the MiniLM wheel
    processor = GroundingDinoProcessor(image_processor=ImageProcessor(size={"shortest_edge": 96, "longest_edge": 128}),
                                       tokenizer=load_tokenizer())  # fmt: skip
    path = tmp_path_factory.mktemp("tiny_grounding_dino")
    model.save_pretrained(path)
    processor.save_pretrained(path)
    return path


def frames(n=3):
    rng = np.random.default_rng(1)
    return [DetectionFrame.from_image(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), f"img{i}") for i in range(n)]


def test_grounding_dino_low_thresholds_give_boxes_per_phrase(tiny_dino):
    det = build_detector(DetectorConfig(name="grounding_dino", model_path=str(tiny_dino), box_threshold=0.0,
                                        text_threshold=0.0, batch_size=2))  # fmt: skip
    assert isinstance(det, GroundingDinoDetector) and isinstance(det, Detector)
    phrases = ["red box", "plant", "red box"]
    out = det.detect_batch(frames(3), phrases)
    assert len(out) == 3 and all(len(row) == 3 for row in out)
    for row in out:
        assert all(isinstance(b, Box) for b in row)
        assert row[0] == row[2]  # a repeated phrase gets the same box
        for b in row:
            assert 0 <= b.x0 <= b.x1 <= 64 + 1e-3 and 0 <= b.y0 <= b.y1 <= 48 + 1e-3
            assert 0.0 <= b.score <= 1.0 and len(b.sources) == 1
    assert det.detect(frames(1)[0], phrases) == out[0]  # batching does not change results
    union = GroundingDinoDetector(tiny_dino, box_threshold=0.0, text_threshold=0.0, multiple="union")
    u = union.detect(frames(1)[0], phrases)[0]
    best = out[0][0]
    assert u.x0 <= best.x0 and u.y0 <= best.y0 and u.x1 >= best.x1 and u.y1 >= best.y1
    assert det.identity.startswith("grounding-dino@") and det.detect(frames(1)[0], []) == []


def test_grounding_dino_labels_map_back_to_phrases(tiny_dino):
    det = GroundingDinoDetector(tiny_dino, box_threshold=0.0, text_threshold=0.0)
    img = frames(1)[0]
    caption, spans = build_caption(["red box", "plant"])
    enc = det.processor(images=[img.rgb], text=[caption], return_tensors="pt")
    with torch.no_grad():
        probs = det.model(**enc).logits.sigmoid()[0]  # (Q, L)
    toks = phrase_token_spans(det.processor.tokenizer(caption, return_offsets_mapping=True)["offset_mapping"], spans)
    box_red, box_plant = det.detect(img, ["red box", "plant"])
    per_phrase = torch.stack([probs[:, t].max(-1).values for t in toks], -1)  # (Q, 2)
    q = box_red.sources[0]
    assert int(per_phrase[q].argmax()) == 0 and box_red.score == pytest.approx(float(per_phrase[q, 0]), abs=1e-5)
    assert box_red.score == pytest.approx(float(per_phrase[per_phrase.argmax(-1) == 0][:, 0].max()), abs=1e-5)
    if box_plant is not None:
        assert int(per_phrase[box_plant.sources[0]].argmax()) == 1


def test_grounding_dino_impossible_thresholds_give_none(tiny_dino):
    det = GroundingDinoDetector(tiny_dino, box_threshold=1.0, text_threshold=0.0)
    assert det.detect(frames(1)[0], ["red box", "plant"]) == [None, None]
    det = GroundingDinoDetector(tiny_dino, box_threshold=0.0, text_threshold=1.0)
    assert det.detect(frames(1)[0], ["red box", "plant"]) == [None, None]


def test_grounding_dino_errors(tiny_dino, tmp_path):
    with pytest.raises(FileNotFoundError, match="detector.model_path"):
        GroundingDinoDetector(tmp_path)
    det = GroundingDinoDetector(tiny_dino)
    with pytest.raises(ValueError, match="img: Grounding DINO needs"):
        det.detect(DetectionFrame(source="img"), ["plant"])
