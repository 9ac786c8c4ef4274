"""Import pretrained weights into DAM-VLA params (SPEC §1.1 vision, §1.2 LLM, §1.4 heads).

Sources (all local, nothing is downloaded):
  * Hugging Face `Dinov2WithRegistersModel`   -> vision/dino        (--dinov2 DIR)
  * Hugging Face `SiglipVisionModel` / the vision half of `SiglipModel` -> vision/siglip (--siglip DIR)
  * Hugging Face `LlamaForCausalLM`           -> llm                (--llama DIR)
    (single `model.safetensors` or sharded `model.safetensors.index.json`)
  * the CogACT release (.pt state dict)       -> vision, projector, llm and the DiT copied into
                                                 every action head  (--cogact FILE)
  * a DAM-VLA export in that layout (`python -m damvla_jax.export`) -> every leaf, each head
    from its own DiT, the router included (--cogact OUT/damvla.pt)

The result is a partial params tree (only the converted leaves) written as `DIR/params` plus
`DIR/convert.json`; training starts from it with `--config.init_from=DIR` (docs/weights.md).

  links.py       the torch <-> params name tables, walked here and by damvla_jax.export
  readers.py     checkpoints as {name: tensor} maps, read one tensor at a time
  writer.py      the configured model's params as the target; ParamWriter checks every leaf
  resampling.py  position-embedding grids resampled (bicubic, torch semantics)
  hf.py          the Hugging Face DINOv2-reg, SigLIP and LLaMA converters
  cogact.py      the CogACT release's converter (timm towers, projector, LLaMA, DiT)
  weights.py     convert_params / convert_to_dir: every given source into one params tree
  store.py       the directory: save_params (atomic), load_params (onto a model's shardings)
  __main__.py    the command line
"""
