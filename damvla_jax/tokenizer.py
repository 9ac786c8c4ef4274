"""The instruction tokenizer (SPEC §1.2): SentencePiece, LLaMA-2's model when given.

The prompt is `"In: What action should the robot take to {instruction lowercased}?\\nOut: "`,
tokenised as [BOS] + pieces and right padded. With a user's LLaMA-2 `tokenizer.model`, ids match
LLaMA-2 (BOS 1, EOS 2) and padding uses the `<PAD>` id 32000 that the padded vocabulary (32064)
reserves. Without one (tests, the debug model), a small SentencePiece model is trained from the
dataset's instruction corpus: deterministic (sorted unique corpus, one thread) and with
unk 0, BOS 1, EOS 2, PAD 3.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import sentencepiece as spm

from damvla_jax.fileio import atomic_write

PROMPT = "In: What action should the robot take to {instruction}?\nOut: "


def format_prompt(instruction: str) -> str:
  return PROMPT.format(instruction=str(instruction).strip().lower())


class Tokenizer:
  """A SentencePiece model plus the prompt format and padding rules."""

  def __init__(self, model_proto: bytes, path: str | None = None):
    self.model_proto = bytes(model_proto)
    self.path = path
    self._sp = spm.SentencePieceProcessor(model_proto=self.model_proto)

  def __getstate__(self):
    return {"model_proto": self.model_proto, "path": self.path}

  def __setstate__(self, state):
    self.__init__(state["model_proto"], state["path"])

  # -- construction ---------------------------------------------------------------------
  @classmethod
  def load(cls, path: str | os.PathLike) -> "Tokenizer":
    """Loads a SentencePiece `.model` file (e.g. LLaMA-2's `tokenizer.model`)."""
    p = Path(path)
    if not p.exists():
      raise FileNotFoundError(f"tokenizer model {p} not found (config.data.tokenizer)")
    try:
      return cls(p.read_bytes(), str(p))
    except Exception as e:
      raise ValueError(f"{p}: not a SentencePiece model: {e}") from e

  @classmethod
  def train_from_corpus(cls, texts: Iterable[str], vocab_size: int, out_path: str | os.PathLike) -> "Tokenizer":
    """Trains a BPE SentencePiece model on the prompts of `texts`; writes `out_path`.

    If the corpus cannot support `vocab_size` pieces, retries with the largest size SentencePiece
    reports as possible (and warns).
    """
    corpus = sorted({format_prompt(t) for t in texts if str(t).strip()})
    if not corpus:
      raise ValueError("train_from_corpus: empty instruction corpus")
    size = int(vocab_size)
    for _ in range(4):
      buf = io.BytesIO()
      try:
        spm.SentencePieceTrainer.train(
            sentence_iterator=iter(corpus), model_writer=buf, vocab_size=size, model_type="bpe",
            character_coverage=1.0, unk_id=0, bos_id=1, eos_id=2, pad_id=3, num_threads=1,
            shuffle_input_sentence=False, input_sentence_size=0, hard_vocab_limit=True,
            split_digits=True, byte_fallback=False, normalization_rule_name="identity",
            remove_extra_whitespaces=False, user_defined_symbols=["\n"], minloglevel=2)
        break
      except RuntimeError as e:
        m = re.search(r"value <= (\d+)", str(e))
        if not m:
          raise
        new = int(m.group(1))
        warnings.warn(f"SentencePiece: vocab_size {size} too large for the corpus; using {new}")
        size = new
    else:
      raise RuntimeError(f"SentencePiece training did not converge on a vocab size (last {size})")
    out = atomic_write(out_path, buf.getvalue())
    return cls(buf.getvalue(), str(out))

  @classmethod
  def from_corpus_cached(cls, texts: Sequence[str], vocab_size: int, cache_dir: str | os.PathLike) -> "Tokenizer":
    """`train_from_corpus` cached under `cache_dir/tokenizer-<hash of corpus + size>.model`."""
    h = hashlib.sha256(("\n".join(sorted(set(texts))) + f"|{vocab_size}").encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"tokenizer-{h}.model"
    if path.exists():
      return cls.load(path)
    return cls.train_from_corpus(texts, vocab_size, path)

  # -- ids ------------------------------------------------------------------------------
  @property
  def vocab_size(self) -> int:
    """Number of ids the model can produce (pad included)."""
    return max(self._sp.get_piece_size(), self.pad_id + 1)

  @property
  def bos_id(self) -> int:
    return int(self._sp.bos_id())

  @property
  def eos_id(self) -> int:
    return int(self._sp.eos_id())

  @property
  def pad_id(self) -> int:
    p = int(self._sp.pad_id())
    return p if p >= 0 else int(self._sp.get_piece_size())  # LLaMA-2: <PAD> = 32000

  def encode_prompt(self, instruction: str) -> list[int]:
    """[BOS] + the pieces of the SPEC §1.2 prompt around the lowercased instruction."""
    return [self.bos_id] + list(self._sp.encode(format_prompt(instruction)))

  def check_prompt(self, instruction: str, max_len: int) -> int:
    """The prompt's length in tokens (BOS included); ValueError naming the instruction field
    and the limit when it does not fit a text field of `max_len` tokens (tokenize_batch would
    cut it)."""
    n = len(self.encode_prompt(instruction))
    if n > max_len:
      raise ValueError(f"instruction: {n} tokens with the prompt around it, over the model's text "
                       f"field of {max_len} tokens (config.data.max_text_len)")
    return n

  def decode(self, ids: Sequence[int]) -> str:
    return self._sp.decode([int(i) for i in ids if int(i) not in (self.pad_id, self.bos_id)])

  def tokenize_batch(self, instructions: Sequence[str], max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (int32[B, max_len] tokens, bool[B, max_len] mask), right padded with pad_id.

    Prompts longer than max_len are truncated (with a warning naming the instruction).
    """
    tokens = np.full((len(instructions), max_len), self.pad_id, np.int32)
    mask = np.zeros((len(instructions), max_len), np.bool_)
    for i, text in enumerate(instructions):
      ids = self.encode_prompt(text)
      if len(ids) > max_len:
        warnings.warn(f"tokenize_batch: prompt for {text!r} has {len(ids)} tokens, truncated to "
                      f"{max_len} (config.data.max_text_len)")
        ids = ids[:max_len]
      tokens[i, :len(ids)] = ids
      mask[i, :len(ids)] = True
    return tokens, mask


def tokenize_batch(tokenizer: Tokenizer, instructions: Sequence[str], max_len: int) -> tuple[np.ndarray, np.ndarray]:
  """Module-level form of `Tokenizer.tokenize_batch`."""
  return tokenizer.tokenize_batch(instructions, max_len)
