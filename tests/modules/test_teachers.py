import importlib.util
import socket
import string

import pytest
import torch
from nsactor.modules.teachers import (
    CLIPImageTeacher,
    CLIPTextEncoder,
    FeatureTeacher,
    LanguageEncoder,
    MiniLMLanguageEncoder,
    SemanticLabelTeacher,
    StableDiffusionTeacher,
)


@pytest.fixture
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args!r}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)


@pytest.fixture(scope="module")
def minilm():
    with pytest.MonkeyPatch.context() as mp:
        # Loading must not need the network (the weights ship in the wheel).
        mp.setattr(socket.socket, "connect", lambda *a, **k: (_ for _ in ()).throw(AssertionError("network")))
        mp.setattr(socket, "getaddrinfo", lambda *a, **k: (_ for _ in ()).throw(AssertionError("network")))
        return MiniLMLanguageEncoder()


def test_minilm_encodes_offline_and_caches(minilm, no_network):
    assert isinstance(minilm, LanguageEncoder) and minilm.dim == 384
    before = minilm.num_encoded
    emb = minilm.encode(["open the top drawer", "close the red jar"])
    assert emb.shape == (2, 384) and emb.dtype == torch.float32
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(2), atol=1e-4, rtol=0)
    assert (emb[0] - emb[1]).norm() > 0.1  # different instructions, different vectors
    assert minilm.num_encoded == before + 2
    again = minilm.encode(["close the red jar", "open the top drawer", "close the red jar"])
    assert minilm.num_encoded == before + 2  # all from the cache
    torch.testing.assert_close(again, emb[[1, 0, 1]])
    # Similar sentences are closer than unrelated ones (a real sentence encoder, not noise).
    a, b, c = minilm.encode(["open the top drawer", "open the upper drawer", "stack three green blocks"])
    assert a @ b > a @ c
    with pytest.raises(TypeError, match="list of str"):
        minilm.encode("a single string")


def test_minilm_embedding_does_not_depend_on_the_strings_encoded_with_it(no_network):
    """Bitwise: a string's vector is the same whichever strings came in the same call (a resumed run meets its
    instructions in other batches than the run it continues)."""
    texts = ["put the phone on the base", "slide the block to the green target and then stop there", "turn tap"]
    first = MiniLMLanguageEncoder()
    together = first.encode(texts)
    for i, t in enumerate(texts):
        alone = MiniLMLanguageEncoder().encode([t])[0]
        assert torch.equal(alone, together[i]), t


class _FakeEncoder:
    """Deterministic stand-in: one-hot rows, so lookups are checkable exactly."""

    def __init__(self, dim):
        self.dim = dim

    def encode(self, texts):
        return torch.stack([torch.eye(self.dim)[int(t.split()[-1])] for t in texts])


def test_semantic_teacher_maps_ids_to_rows():
    teacher = SemanticLabelTeacher(["label 0", "label 1", "label 2"], _FakeEncoder(4))
    assert isinstance(teacher, FeatureTeacher) and teacher.dim == 4 and teacher.inputs == ("semantic_VHW",)
    ids = torch.tensor([[[0, 2], [-1, 1]], [[1, 1], [2, -1]]])  # [V=2, H=2, W=2]
    feat = teacher(semantic_VHW=ids)
    assert feat.shape == (2, 2, 2, 4)
    for v, y, x in torch.cartesian_prod(torch.arange(2), torch.arange(2), torch.arange(2)).tolist():
        i = ids[v, y, x].item()
        want = torch.zeros(4) if i == -1 else torch.eye(4)[i]
        torch.testing.assert_close(feat[v, y, x], want)
    with pytest.raises(ValueError, match=r"\[-1, 2\]"):
        teacher(semantic_VHW=torch.tensor([[3]]))
    with pytest.raises(ValueError, match="needs semantic"):
        teacher(rgb_VHW3=torch.zeros(1, 2, 2, 3))
    with pytest.raises(TypeError):
        teacher(semantic_VHW=torch.zeros(1, 2, 2))


def test_semantic_teacher_with_minilm(minilm):
    names = ["table", "red jar", "drawer handle"]
    teacher = SemanticLabelTeacher(names, minilm)
    torch.testing.assert_close(teacher.table, minilm.encode(names))
    feat = teacher(semantic_VHW=torch.tensor([[[1, -1]]]))
    torch.testing.assert_close(feat[0, 0, 0], minilm.encode(["red jar"])[0])
    assert feat[0, 0, 1].abs().sum() == 0


# ---------------------------------------------------------------------------------------------
# CLIP loaders on a tiny random CLIP saved locally (the real loader code path, no download)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_clip_dir(tmp_path_factory):
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for suffix in ("", "</w>"):
        for ch in string.ascii_lowercase:
            vocab[ch + suffix] = len(vocab)
    tokenizer = CLIPTokenizer(vocab=vocab, merges=[])
    torch.manual_seed(0)
    config = CLIPConfig(
        text_config=dict(
            vocab_size=len(vocab),
            hidden_size=32,
            intermediate_size=37,
            num_hidden_layers=2,
            num_attention_heads=4,
            max_position_embeddings=32,
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=1,
        ),
        vision_config=dict(
            image_size=32,
            patch_size=8,
            hidden_size=32,
            intermediate_size=37,
            num_hidden_layers=2,
            num_attention_heads=4,
        ),
        projection_dim=24,
    )
    model = CLIPModel(config).eval()
    path = tmp_path_factory.mktemp("tiny_clip")
    model.save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path, model, tokenizer


def test_clip_text_encoder_loads_local_checkpoint(tiny_clip_dir, no_network):
    path, model, tokenizer = tiny_clip_dir
    enc = CLIPTextEncoder(path)
    assert isinstance(enc, LanguageEncoder) and enc.dim == 24
    emb = enc.encode(["open the drawer", "close jar"])
    assert emb.shape == (2, 24)
    with torch.no_grad():
        tok = tokenizer(["open the drawer", "close jar"], padding=True, return_tensors="pt")
        ref = model.get_text_features(**tok)
        ref = ref if isinstance(ref, torch.Tensor) else ref.pooler_output
    torch.testing.assert_close(emb, torch.nn.functional.normalize(ref, dim=-1), atol=1e-5, rtol=1e-4)
    enc.encode(["close jar"])
    assert enc.num_encoded == 2


def test_clip_image_teacher_loads_local_checkpoint(tiny_clip_dir, no_network):
    path, _, _ = tiny_clip_dir
    teacher = CLIPImageTeacher(path)
    assert teacher.dim == 24 and teacher.grid == 4
    rgb = torch.randint(0, 256, (2, 20, 28, 3), dtype=torch.uint8)
    feat = teacher(rgb_VHW3=rgb)
    assert feat.shape == (2, 20, 28, 24)
    torch.testing.assert_close(feat.norm(dim=-1), torch.ones(2, 20, 28), atol=1e-4, rtol=0)
    assert (feat[0] - feat[1]).abs().max() > 1e-3  # depends on the image
    with pytest.raises(ValueError, match="needs rgb"):
        teacher(semantic_VHW=torch.zeros(1, 2, 2, dtype=torch.long))


def test_missing_checkpoint_paths_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no local checkpoint folder"):
        CLIPTextEncoder(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        CLIPImageTeacher(tmp_path)


@pytest.mark.skipif(importlib.util.find_spec("diffusers") is not None, reason="diffusers is installed")
def test_stable_diffusion_teacher_without_diffusers_says_how_to_install(tmp_path):
    with pytest.raises(ImportError, match=r'pip install "nsactor\[sd\]"'):
        StableDiffusionTeacher(tmp_path)


@pytest.mark.skipif(importlib.util.find_spec("diffusers") is None, reason='needs the "sd" extra (diffusers)')
def test_stable_diffusion_teacher_on_a_tiny_local_pipeline(tmp_path, tiny_clip_dir, no_network):
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    _, _, tokenizer = tiny_clip_dir
    torch.manual_seed(0)
    text_cfg = CLIPTextConfig(
        vocab_size=len(tokenizer),
        hidden_size=16,
        intermediate_size=20,
        num_hidden_layers=1,
        num_attention_heads=2,
        max_position_embeddings=32,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    CLIPTextModel(text_cfg).save_pretrained(tmp_path / "text_encoder")
    tokenizer.model_max_length = 32
    tokenizer.save_pretrained(tmp_path / "tokenizer")
    AutoencoderKL(
        block_out_channels=(8, 16),
        down_block_types=("DownEncoderBlock2D",) * 2,
        up_block_types=("UpDecoderBlock2D",) * 2,
        latent_channels=4,
        norm_num_groups=4,
    ).save_pretrained(tmp_path / "vae")
    UNet2DConditionModel(
        sample_size=8,
        block_out_channels=(8, 16),
        layers_per_block=1,
        cross_attention_dim=16,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        attention_head_dim=4,
        norm_num_groups=4,
    ).save_pretrained(tmp_path / "unet")
    (tmp_path / "model_index.json").write_text("{}")
    teacher = StableDiffusionTeacher(tmp_path, up_block=0, resolution=16)
    assert teacher.dim == 16 and teacher.inputs == ("rgb_VHW3", "text")
    rgb = torch.rand(2, 12, 10, 3)
    feat = teacher(rgb_VHW3=rgb, text="open the drawer")
    assert feat.shape == (2, 12, 10, 16) and torch.isfinite(feat).all()
    other = teacher(rgb_VHW3=rgb, text="close the jar")
    assert (feat - other).abs().max() > 0  # caption conditions the features
