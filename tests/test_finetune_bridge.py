"""The fine-tune path end to end on the real Bridge shard (docs/training.md, "Fine-tune on your
robot's data"): convert weights, a few LoRA steps from them, merge, serve one request."""

import json
import warnings

import numpy as np
import pytest

from damvla_jax import client as client_lib, lora, serve
from damvla_jax.inference import policy as P

from train_harness import metrics, run_train

transformers = pytest.importorskip("transformers")
torch = pytest.importorskip("torch")


def tiny_llama(path):
  """A random LlamaForCausalLM of the debug config's LLM widths (vocab 600: padded to 1024)."""
  cfg = transformers.LlamaConfig(
      vocab_size=600, hidden_size=64, intermediate_size=160, num_hidden_layers=3,
      num_attention_heads=4, num_key_value_heads=2, rms_norm_eps=1e-5,
      max_position_embeddings=128, tie_word_embeddings=False, attn_implementation="eager")
  torch.manual_seed(0)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    transformers.LlamaForCausalLM(cfg).eval().save_pretrained(path)
  return path


@pytest.mark.slow
def test_convert_lora_finetune_merge_and_serve(oxe_debug_dir, tmp_path):
  from damvla_jax.convert import __main__ as convert_cli
  converted = tmp_path / "converted"
  assert convert_cli.main(["--config=debug", f"--out={converted}",
                           f"--llama={tiny_llama(tmp_path / 'hf_llama')}"]) == 0
  run = tmp_path / "run"
  run_train(run, "--config.data.name=bridge", f"--config.data.data_dir={oxe_debug_dir}",
            f"--config.data.cache_dir={tmp_path / 'cache'}", "--config.data.shuffle_buffer=64",
            f"--config.init_from={converted}", "--config.lora.rank=4", "--config.num_steps=3",
            "--config.checkpoint_every=3")
  rows = metrics(run)
  assert [r["step"] for r in rows] == [1, 2, 3] and all(np.isfinite(r["loss"]) for r in rows)
  stored = json.loads((run / "checkpoints" / "3" / "assets" / "config.json").read_text())
  assert stored["init_from"] == str(converted) and stored["lora"]["rank"] == 4
  merged = tmp_path / "merged"
  lora.write_merged(str(run), str(merged))
  policy = P.Policy.from_checkpoint(str(merged))  # the run's corpus tokenizer, Bridge statistics
  assert policy.unnorm_key == "bridge_dataset" and policy.tokenizer is not None
  srv, stop = serve.start_in_thread(policy, host="127.0.0.1", port=0, buckets=(1,), batch_wait_ms=10)
  try:
    with client_lib.PolicyClient("127.0.0.1", srv.port) as c:
      image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
      out = c.act(image, "put the spoon on the towel", id="one")
  finally:
    stop()
  assert out["type"] == "result" and out["id"] == "one"
  assert out["actions"].shape == (16, 7) and np.all(np.isfinite(out["actions"]))
  assert set(np.unique(out["actions"][:, 6])) <= {0.0, 1.0}
