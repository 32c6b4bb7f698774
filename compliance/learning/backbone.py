"""VLM backbones for the compliance policies: a tiny offline SmolVLM, or SmolVLM2-500M from the local HF cache.

SmolVLA builds its VLM from ``vlm_model_name`` with ``AutoConfig`` / ``AutoProcessor`` (and, when
``load_vlm_weights`` is set, ``AutoModelForImageTextToText``). Both accept a local directory, so the
tiny backbone is a directory this module writes: a ``SmolVLMConfig`` (a one-layer vision tower and a
two-layer Llama text model) and a ``SmolVLMProcessor`` whose ``PreTrainedTokenizerFast`` is a
byte-level BPE trained on the instruction vocabulary and carries the SmolVLM special tokens
(fake image token, image token, global image token, end of utterance). Its weights are random; a
policy checkpoint stores them with the rest of the policy, so the directory only has to reproduce
the architecture and tokenizer, which it does deterministically.

The backbone is a config choice: ``"tiny"`` | ``"smolvlm2-500m"`` | a local directory path.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

SMOLVLM2_REPO_ID = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"
BACKBONE_CHOICES = ("tiny", "smolvlm2-500m")

# SmolVLM special tokens (names as in the released SmolVLM tokenizer).
FAKE_IMAGE_TOKEN = "<fake_token_around_image>"
IMAGE_TOKEN = "<image>"
GLOBAL_IMAGE_TOKEN = "<global-img>"
END_OF_UTTERANCE_TOKEN = "<end_of_utterance>"
PAD_TOKEN = "<|endoftext|>"
BOS_TOKEN = "<|im_start|>"
_SPECIAL_TOKENS = [PAD_TOKEN, BOS_TOKEN, FAKE_IMAGE_TOKEN, IMAGE_TOKEN, GLOBAL_IMAGE_TOKEN, END_OF_UTTERANCE_TOKEN]

# Words of the instruction grammar "wipe the {left,right} mark {normally,firmly}" plus common
# robot-task words, so the BPE merges give whole-word tokens for the instructions.
_CORPUS_WORDS = (
    "wipe the left right mark normally firmly gently softly hard board eraser ink clean push press "
    "move up down to a an and of on in with slowly quickly stop go pick place hold"
).split()


@dataclass(frozen=True)
class TinySmolVLMSpec:
    """Architecture of the tiny random SmolVLM (all sizes in units of features / tokens / pixels).

    ``image_size`` must be a multiple of ``patch_size`` and the patch grid side a multiple of
    ``scale_factor`` (SmolVLM's pixel-shuffle connector); tokens per image =
    (image_size / patch_size / scale_factor) ** 2.
    """

    image_size: int = 64
    patch_size: int = 16
    scale_factor: int = 2
    vision_hidden: int = 32
    vision_layers: int = 1
    vision_heads: int = 2
    text_hidden: int = 32
    text_layers: int = 2
    text_heads: int = 4
    text_kv_heads: int = 2
    bpe_vocab_size: int = 320
    max_position_embeddings: int = 512

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"TinySmolVLMSpec.{name}: expected a positive int, found {value!r}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"TinySmolVLMSpec.image_size: expected a multiple of patch_size={self.patch_size}, "
                f"found {self.image_size}"
            )
        if (self.image_size // self.patch_size) % self.scale_factor:
            raise ValueError(
                "TinySmolVLMSpec.scale_factor: the patch grid side "
                f"{self.image_size // self.patch_size} must be a multiple of it, found {self.scale_factor}"
            )
        if self.text_hidden % self.text_heads or self.text_heads % self.text_kv_heads:
            raise ValueError(
                "TinySmolVLMSpec.text_heads: text_hidden must divide by text_heads and text_heads by "
                f"text_kv_heads, found hidden={self.text_hidden}, heads={self.text_heads}, "
                f"kv_heads={self.text_kv_heads}"
            )
        if self.vision_hidden % self.vision_heads:
            raise ValueError(
                f"TinySmolVLMSpec.vision_heads: must divide vision_hidden={self.vision_hidden}, "
                f"found {self.vision_heads}"
            )

    @property
    def image_seq_len(self) -> int:
        return (self.image_size // self.patch_size // self.scale_factor) ** 2

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


def _build_tokenizer(spec: TinySmolVLMSpec):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=spec.bpe_vocab_size,
        special_tokens=_SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    # Word frequencies are all equal; repeating the sentence forms keeps merges stable across runs.
    corpus = [" ".join(_CORPUS_WORDS)] + [
        f"wipe the {r} mark {m}\n" for r in ("left", "right") for m in ("normally", "firmly")
    ]
    tok.train_from_iterator(corpus * 4, trainer=trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token=BOS_TOKEN,
        eos_token=END_OF_UTTERANCE_TOKEN,
        pad_token=PAD_TOKEN,
        unk_token=PAD_TOKEN,
        extra_special_tokens={
            "fake_image_token": FAKE_IMAGE_TOKEN,
            "image_token": IMAGE_TOKEN,
            "global_image_token": GLOBAL_IMAGE_TOKEN,
            "end_of_utterance_token": END_OF_UTTERANCE_TOKEN,
        },
    )


def write_tiny_backbone(directory: str | Path, spec: TinySmolVLMSpec | None = None) -> Path:
    """Write a tiny SmolVLM config + processor into ``directory`` (created; must not hold other files).

    Returns the directory. The contents depend only on ``spec`` (deterministic BPE training).
    """
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    spec = spec or TinySmolVLMSpec()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tokenizer = _build_tokenizer(spec)
    image_processor = SmolVLMImageProcessor(
        do_resize=True,
        size={"longest_edge": spec.image_size},
        max_image_size={"longest_edge": spec.image_size},
        do_image_splitting=False,
    )
    processor = SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=spec.image_seq_len,
    )
    config = SmolVLMConfig(
        vision_config=dict(
            hidden_size=spec.vision_hidden,
            intermediate_size=2 * spec.vision_hidden,
            num_hidden_layers=spec.vision_layers,
            num_attention_heads=spec.vision_heads,
            image_size=spec.image_size,
            patch_size=spec.patch_size,
        ),
        text_config=dict(
            model_type="llama",
            vocab_size=len(tokenizer),
            hidden_size=spec.text_hidden,
            intermediate_size=2 * spec.text_hidden,
            num_hidden_layers=spec.text_layers,
            num_attention_heads=spec.text_heads,
            num_key_value_heads=spec.text_kv_heads,
            head_dim=spec.text_hidden // spec.text_heads,
            max_position_embeddings=spec.max_position_embeddings,
            pad_token_id=tokenizer.pad_token_id,
        ),
        scale_factor=spec.scale_factor,
        image_token_id=tokenizer.convert_tokens_to_ids(IMAGE_TOKEN),
        pad_token_id=tokenizer.pad_token_id,
    )
    config.save_pretrained(directory)
    processor.save_pretrained(directory)
    (directory / "tiny_spec.json").write_text(json.dumps(asdict(spec), indent=2, sort_keys=True))
    return directory


def backbone_cache_dir() -> Path:
    """Where generated backbones live: ``$FREE_COMPLIANCE_CACHE`` or ``~/.cache/free_compliance``."""
    root = os.environ.get("FREE_COMPLIANCE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "free_compliance"


def ensure_tiny_backbone(spec: TinySmolVLMSpec | None = None) -> Path:
    """Return the directory of the tiny backbone for ``spec``, writing it atomically if absent."""
    spec = spec or TinySmolVLMSpec()
    target = backbone_cache_dir() / f"tiny-smolvlm-{spec.digest()}"
    if (target / "tiny_spec.json").is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tiny-", dir=target.parent))
    try:
        write_tiny_backbone(tmp, spec)
        try:
            os.replace(tmp, target)
        except OSError:
            # Another process won the race and wrote an identical directory.
            if not (target / "tiny_spec.json").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def find_smolvlm2_in_cache(repo_id: str = SMOLVLM2_REPO_ID) -> Path:
    """Return the local snapshot directory of ``repo_id`` in the Hugging Face cache (with weights).

    Raises FileNotFoundError naming how to obtain it when the config or the weights are missing.
    """
    from huggingface_hub import try_to_load_from_cache

    config_path = try_to_load_from_cache(repo_id, "config.json")
    snapshot = Path(config_path).parent if isinstance(config_path, str) else None
    has_weights = snapshot is not None and (
        any(snapshot.glob("*.safetensors")) or (snapshot / "model.safetensors.index.json").is_file()
    )
    if snapshot is None or not has_weights:
        raise FileNotFoundError(
            f"{repo_id} (config and safetensors weights) is not in the local Hugging Face cache "
            f"(HF_HOME / HF_HUB_CACHE). On a machine with network run `huggingface-cli download {repo_id}` "
            "(or `hf download ...`), then copy its hub cache folder "
            f"`models--{repo_id.replace('/', '--')}` into this machine's hub cache; or choose backbone='tiny'."
        )
    return snapshot


@dataclass(frozen=True)
class ResolvedBackbone:
    """What SmolVLA needs to build a backbone: model id or directory, whether to load weights, image side."""

    vlm_model_name: str
    load_vlm_weights: bool
    image_size: int
    num_text_layers: int


def _read_vlm_config(directory: Path) -> tuple[int, int]:
    cfg = json.loads((directory / "config.json").read_text())
    try:
        image_size = int(cfg["vision_config"]["image_size"])
        layers = int(cfg["text_config"]["num_hidden_layers"])
    except (KeyError, TypeError) as exc:
        raise ValueError(
            f"{directory / 'config.json'}: expected a SmolVLMConfig with vision_config.image_size and "
            f"text_config.num_hidden_layers, found keys {sorted(cfg)}"
        ) from exc
    return image_size, layers


def resolve_backbone(backbone: str, tiny_spec: TinySmolVLMSpec | None = None) -> ResolvedBackbone:
    """Map a backbone choice ("tiny" | "smolvlm2-500m" | a directory) to SmolVLA's settings.

    A directory is used as is; it loads weights when it holds safetensors (a copied checkpoint),
    else it is a config-only backbone with random weights.
    """
    if not isinstance(backbone, str) or not backbone:
        raise ValueError(f"backbone: expected 'tiny', 'smolvlm2-500m' or a directory, found {backbone!r}")
    if backbone == "tiny":
        directory = ensure_tiny_backbone(tiny_spec)
        image_size, layers = _read_vlm_config(directory)
        return ResolvedBackbone(str(directory), False, image_size, layers)
    if backbone == "smolvlm2-500m":
        directory = find_smolvlm2_in_cache()
        image_size, layers = _read_vlm_config(directory)
        return ResolvedBackbone(SMOLVLM2_REPO_ID, True, image_size, layers)
    directory = Path(backbone)
    if not (directory / "config.json").is_file():
        raise FileNotFoundError(
            f"backbone: {backbone!r} is neither one of {BACKBONE_CHOICES} nor a directory holding a "
            "SmolVLMConfig (config.json) and a SmolVLMProcessor"
        )
    image_size, layers = _read_vlm_config(directory)
    has_weights = any(directory.glob("*.safetensors"))
    return ResolvedBackbone(str(directory.resolve()), has_weights, image_size, layers)
