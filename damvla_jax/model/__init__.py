"""DAM-VLA model: one module per part of the paper.

  layers.py  the transformer block shared by the ViTs, the LLM and the DiT heads
  vision.py  §1.1 DINOv2-reg + SigLIP towers and the fused projector
  llm.py     §1.2 LLaMA-2 decoder, reasoning / cognition latents
  router.py  §1.3 action router
  dit.py     §1.4 one DiT action-head class (instantiated twice)
  damvla.py  the wiring of Figure 3: VLM -> router -> routed head
  layout.py  how a program lowers the model (training's, or the one inference derives)
"""
