"""The LLaMA-2 tokenizer path (SPEC §1.2 prompt): a tiny SentencePiece model
trained here with LLaMA-2's trainer options gives the same ids through our Tokenizer as through
SentencePiece itself (what the slow, sentencepiece-based LlamaTokenizer did: BOS + sp.encode)
and through transformers' LlamaTokenizer loaded from the same `tokenizer.model`."""

from __future__ import annotations

import io
import json

import pytest

spm = pytest.importorskip("sentencepiece")
transformers = pytest.importorskip("transformers")
tokenizer_lib = pytest.importorskip("damvla_jax.tokenizer")

INSTRUCTIONS = ["Put the carrot on the plate", "put eggplant into yellow basket",
                "stack the green block on the yellow block", "Open the top drawer 12 times",
                "  move  the Spoon\tonto the towel ", "place ☃ on the Übertopf"]


@pytest.fixture(scope="module")
def llama_style_model(tmp_path_factory):
  """A SentencePiece BPE model with LLaMA-2's options (byte fallback, digits split, dummy
  prefix, identity normalisation, unk/BOS/EOS = 0/1/2, no pad), saved as an HF tokenizer dir."""
  corpus = [tokenizer_lib.format_prompt(t) for t in INSTRUCTIONS] + [
      "pick up the red cup and put it in the sink", "wipe the table with the sponge"]
  buf = io.BytesIO()
  spm.SentencePieceTrainer.train(
      sentence_iterator=iter(corpus * 4), model_writer=buf, vocab_size=320, model_type="bpe",
      byte_fallback=True, split_digits=True, add_dummy_prefix=True,
      normalization_rule_name="identity", remove_extra_whitespaces=False,
      allow_whitespace_only_pieces=True, unk_id=0, bos_id=1, eos_id=2, pad_id=-1,
      character_coverage=1.0, num_threads=1, hard_vocab_limit=False, minloglevel=2)
  d = tmp_path_factory.mktemp("tok")
  (d / "tokenizer.model").write_bytes(buf.getvalue())
  # Llama-2-7b-hf's tokenizer_config.json settings that matter for ids.
  (d / "tokenizer_config.json").write_text(json.dumps(dict(
      add_bos_token=True, add_eos_token=False, bos_token="<s>", eos_token="</s>",
      unk_token="<unk>", tokenizer_class="LlamaTokenizer")))
  return d


@pytest.mark.parametrize("legacy", [True, False])
def test_prompt_ids_match_sentencepiece_and_hf_llama_tokenizer(llama_style_model, legacy):
  path = llama_style_model / "tokenizer.model"
  ours = tokenizer_lib.Tokenizer.load(path)
  sp = spm.SentencePieceProcessor(model_file=str(path))
  hf = transformers.LlamaTokenizer.from_pretrained(str(llama_style_model), legacy=legacy)
  assert (ours.bos_id, ours.eos_id) == (1, 2)
  assert ours.pad_id == sp.get_piece_size()  # LLaMA-2: <PAD> = 32000, the first padded row
  for ins in INSTRUCTIONS:
    prompt = "In: What action should the robot take to " + ins.strip().lower() + "?\nOut: "
    ids = ours.encode_prompt(ins)
    assert ids == [1] + sp.encode(prompt), ins
    assert ids == hf(prompt)["input_ids"], (ins, legacy)
