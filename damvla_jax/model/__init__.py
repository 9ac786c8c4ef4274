"""DAM-VLA model: one module per part of the paper.

  layers.py     Dense, Norm, rope, Attention, Mlp and the Block shared by the ViTs, the LLM and
                the DiT heads
  attention.py  attention back ends (XLA, cuDNN flash attention)
  stack.py      Stack: Blocks scanned over a `layers` axis, the remat policies
  quant.py      fp8 kernels and fused projections (the layouts inference converts params to)
  vision.py     §1.1 DINOv2-reg + SigLIP towers and the fused projector
  llm.py        §1.2 LLaMA-2 decoder, reasoning / cognition latents
  router.py     §1.3 action router
  dit.py        §1.4 one DiT action-head class (instantiated twice)
  damvla.py     the wiring of Figure 3: VLM -> router -> routed head
  layout.py     how a program lowers the model (training's, or the one inference derives)
  params.py     its params without data: abstract shapes, the init program, random init on a
                device, counts per module
"""
