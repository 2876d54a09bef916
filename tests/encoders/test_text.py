import pytest
import torch

from finevln.core.config import ConfigError, from_dict
from finevln.encoders.text import MiniLMTextEncoder, TextEncoder, TextEncoderConfig, build_text_encoder, load_tokenizer, load_word_embeddings


@pytest.fixture(scope="module")
def encoder():
    torch.set_num_threads(1)
    return MiniLMTextEncoder()


def test_protocol_shape_dtype_and_no_grad(encoder):
    assert isinstance(encoder, TextEncoder)
    assert encoder.dim == 384
    out = encoder.encode(["the red box", "a wooden staircase", "the red box"])
    assert out.shape == (3, 384) and out.dtype == torch.float32
    assert not out.requires_grad
    assert torch.allclose(out.norm(dim=-1), torch.ones(3), atol=1e-5)
    assert torch.equal(out[0], out[2])
    assert encoder.cache_size >= 2
    assert encoder.encode([]).shape == (0, 384)
    assert all(not p.requires_grad for p in encoder.model.parameters())


def test_matches_sentence_transformers_and_is_semantic(encoder):
    from sentence_transformers import SentenceTransformer

    phrases = ["the dining table", "kitchen table", "the bathtub", "a flight of stairs"]
    ours = encoder.encode(phrases)
    st = SentenceTransformer(str(encoder.model_path), device="cpu", local_files_only=True)
    ref = torch.as_tensor(st.encode(phrases, normalize_embeddings=True))
    assert torch.allclose(ours, ref, atol=1e-4)
    # a real pretrained model: related phrases are closer than unrelated ones
    assert float(ours[0] @ ours[1]) > float(ours[0] @ ours[2]) + 0.1


def test_batching_and_cache_do_not_change_results(encoder):
    small = MiniLMTextEncoder(batch_size=1)
    phrases = ["the piano", "the oval door opening", "a plant"]
    assert torch.allclose(small.encode(phrases), encoder.encode(phrases), atol=1e-5)
    assert small.identity == encoder.identity and small.identity.startswith("minilm-l6-v2@")
    assert MiniLMTextEncoder(normalize=False).identity != encoder.identity


def test_bad_phrases_are_clear_errors(encoder):
    with pytest.raises(TypeError, match="list of phrases"):
        encoder.encode("the door")
    with pytest.raises(ValueError, match="phrase 1"):
        encoder.encode(["door", "  "])


def test_tokenizer_and_word_embeddings(encoder):
    tok = load_tokenizer()
    ids = tok("Walk past the piano")["input_ids"]
    assert ids[0] == tok.cls_token_id and ids[-1] == tok.sep_token_id
    table = load_word_embeddings()
    assert table.shape == (tok.vocab_size, 384) and not table.requires_grad
    assert torch.equal(table, encoder.word_embeddings())


def test_config_and_table(tmp_path):
    with pytest.raises(ConfigError, match="known text encoders: minilm"):
        from_dict(TextEncoderConfig, {"name": "clip"}, "text")
    with pytest.raises(ConfigError, match="text.batch_size: must be >= 1"):
        from_dict(TextEncoderConfig, {"batch_size": 0}, "text")
    with pytest.raises(FileNotFoundError, match="config.json"):
        build_text_encoder(TextEncoderConfig(model_path=str(tmp_path)))
