"""Text tokenizers for the backbone: a tiny byte-level BPE trained locally, or Qwen's from a local dir.

Why a locally trained tokenizer: the tiny configuration must run with no download, and a vocabulary
of a few hundred tokens keeps its embedding table small. Byte-level BPE encodes any string (no
unknown tokens), so instructions outside the training corpus still work. The placeholder tokens of
:data:`~services.policy.model.config.SPECIAL_TOKENS` come first, so their ids are fixed (0..7) and the
tiny config can name them before any tokenizer exists. The tokenizer is saved in every checkpoint.
"""

from __future__ import annotations

import functools
import itertools
from pathlib import Path

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from services.policy.model.config import PROPRIO_TOKEN, SPECIAL_TOKENS

TINY_VOCAB_SIZE = 512

_VERBS = (
    "pick up", "place", "put", "stack", "open", "close", "flip", "pour", "push", "pull", "lift",
    "move", "grasp", "rotate", "insert", "remove", "wipe", "fold", "unfold", "hand over", "press",
    "turn", "slide", "hang", "drop", "sort", "unbox", "cover", "uncover", "shake",
)
_OBJECTS = (
    "cup", "mug", "plate", "bowl", "bottle", "lid", "box", "laptop", "phone", "stand", "block",
    "sponge", "towel", "cloth", "spoon", "fork", "knife", "pan", "pot", "drawer", "door", "bag",
    "toy", "ball", "can", "jar", "tray", "basket", "cake", "book", "pen", "marker", "cube", "tableware",
)
_PLACES = ("on the table", "into the box", "on the stand", "in the basket", "to the left", "to the right",
           "on the plate", "into the drawer", "next to the cup", "on top of the block")
_HANDS = ("with the left hand", "with the right hand", "with both hands", "")


def _corpus() -> list[str]:
    """Deterministic training text: instruction templates, prompt scaffolding and numbers."""
    lines = []
    for v, o, p, h in itertools.product(_VERBS, _OBJECTS, _PLACES[:4], _HANDS):
        lines.append(f"{v} the {o} {p} {h}".strip())
    for v, o, p in itertools.product(_VERBS[:8], _OBJECTS, _PLACES):
        lines.append(f"{v.capitalize()} the {o} {p}.")
    for cam in ("head", "chest"):
        for f in range(0, 1000, 7):
            lines.append(f"{cam} camera fx {f}.5 fy {f + 1}.0 cx {f // 2}.0 cy {f // 3}.5")
    for t in range(0, 200):
        lines.append(f"<{t / 2:.1f} seconds>")
    lines += ["user", "assistant", "state:", "instruction:", "\n"] * 50
    return lines


@functools.lru_cache(maxsize=1)
def _trained_tiny_json() -> str:
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=TINY_VOCAB_SIZE,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_corpus(), trainer=trainer)
    return tok.to_str()


def train_tiny_tokenizer() -> Tokenizer:
    """A fresh byte-level BPE tokenizer (<= 512 tokens) trained on the built-in corpus, deterministic."""
    tok = Tokenizer.from_str(_trained_tiny_json())
    ids = special_token_ids(tok)
    expect = special_token_ids_tiny()
    if ids != expect:  # pragma: no cover - guards a change in the tokenizers library
        raise RuntimeError(f"tiny tokenizer special ids {ids} != {expect}")
    return tok


def special_token_ids_tiny() -> dict[str, int]:
    """Special tokens are added first by the trainer, so their ids are their positions."""
    return {t: i for i, t in enumerate(SPECIAL_TOKENS)}


def special_token_ids(tok: Tokenizer) -> dict[str, int]:
    out = {}
    for t in SPECIAL_TOKENS:
        i = tok.token_to_id(t)
        if i is None:
            raise ValueError(f"tokenizer lacks special token {t!r}")
        out[t] = i
    return out


def load_tokenizer(path: str | Path) -> Tokenizer:
    """Load ``tokenizer.json`` from a local file or directory; adds ``<|proprio_pad|>`` to Qwen's."""
    p = Path(path)
    if p.is_dir():
        p = p / "tokenizer.json"
    if not p.is_file():
        raise FileNotFoundError(f"no tokenizer.json at {p}")
    tok = Tokenizer.from_file(str(p))
    if tok.token_to_id(PROPRIO_TOKEN) is None:
        tok.add_special_tokens([PROPRIO_TOKEN])
    special_token_ids(tok)  # raises if the Qwen placeholders are missing
    return tok
