"""damvla_jax.tokenizer: the SPEC §1.2 prompt through SentencePiece."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from damvla_jax.tokenizer import Tokenizer, format_prompt

CORPUS = ["put carrot on plate", "turn lever vertical to front",
          "put cup from counter or drying rack into sink", "Put eggplant into pot or pan"]


def test_prompt_format():
  assert format_prompt("  Put Carrot on plate ") == (
      "In: What action should the robot take to put carrot on plate?\nOut: ")


def test_train_from_corpus_deterministic_small_vocab_and_exact_round_trip(tmp_path):
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # the tiny corpus cannot support 512 pieces: size is lowered
    a = Tokenizer.train_from_corpus(CORPUS, 512, tmp_path / "a.model")
    b = Tokenizer.train_from_corpus(list(reversed(CORPUS)), 512, tmp_path / "b.model")
  assert a.model_proto == b.model_proto  # deterministic, order independent
  assert a.vocab_size <= 512 and (a.bos_id, a.eos_id, a.pad_id) == (1, 2, 3)
  ids = a.encode_prompt("Put carrot on plate")
  assert ids[0] == a.bos_id and a.pad_id not in ids
  assert a.decode(ids) == format_prompt("Put carrot on plate")  # the text survives, newline included
  assert len(ids) <= 32  # fits the debug config's max_text_len
  c = Tokenizer.load(tmp_path / "a.model")
  assert c.encode_prompt("turn lever vertical to front") == a.encode_prompt("turn lever vertical to front")


def test_tokenize_batch_right_pads_and_truncates_with_warning(tmp_path):
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    tok = Tokenizer.train_from_corpus(CORPUS, 512, tmp_path / "t.model")
  tokens, mask = tok.tokenize_batch(["put carrot on plate", "put cup from counter or drying rack into sink"], 40)
  assert tokens.dtype == np.int32 and mask.dtype == np.bool_ and tokens.shape == (2, 40)
  for i, text in enumerate(["put carrot on plate", "put cup from counter or drying rack into sink"]):
    ids = tok.encode_prompt(text)
    n = int(mask[i].sum())
    assert n == len(ids) and mask[i, :n].all() and not mask[i, n:].any()
    assert tokens[i, :n].tolist() == ids and (tokens[i, n:] == tok.pad_id).all()
  with pytest.warns(UserWarning, match="truncated to 5"):
    t2, m2 = tok.tokenize_batch(["put carrot on plate"], 5)
  assert m2.all() and t2[0].tolist() == tok.encode_prompt("put carrot on plate")[:5]


def test_load_errors(tmp_path):
  with pytest.raises(FileNotFoundError, match="nope.model"):
    Tokenizer.load(tmp_path / "nope.model")
  (tmp_path / "bad.model").write_bytes(b"not a model")
  with pytest.raises(ValueError, match="bad.model"):
    Tokenizer.load(tmp_path / "bad.model")
