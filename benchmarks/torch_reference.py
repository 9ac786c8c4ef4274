"""The PyTorch reference for benchmarks/train_throughput.py: the same shapes in
PyTorch + transformers, the stack CogACT users train with today.

  DINOv2-reg   transformers Dinov2WithRegistersModel (the blocks up to the feature layer)
  SigLIP       transformers SiglipVisionModel (same, no MAP head)
  projector    Linear-GELU-Linear-GELU-Linear on the 256 fused patch tokens
  LLM          transformers LlamaModel over [BOS, f_vis, prompt, <rea>, <cog>]
  router       Linear(D -> 1), BCE
  heads        CogACT's DiT in plain torch (timestep MLP + condition Linear as the first
               token, visual tokens, action tokens, pre-LN blocks with qkv-bias attention and
               tanh-GELU MLP, final LayerNorm + Linear), run on B x repeated_steps noisy chunks
All built from our config with random weights (fp32 master weights), bf16 autocast, SDPA
attention, fused AdamW after global-norm clipping at 1.0.

Modes: eager | eager_ckpt (activation checkpointing on the LLM layers, CogACT/Prismatic's
FSDP setting) | compile (torch.compile of the forward + loss, no checkpointing) | compile_ckpt
| compile_regional (each transformer block compiled on its own: far shorter compile) |
compile_regional_ckpt (the same with the LLM layers checkpointed: what fits an 80 GB card).

  python benchmarks/torch_reference.py --config=bridge --config.model.llm.depth=8 --batch 32 \\
      --mode compile --steps 20 --warmup 3

The last line printed is `RESULT {json}` (benchmarks/run.py reads it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # our config / FLOP code imports jax: keep it off the GPU

import torch  # noqa: E402
import torch.nn as tnn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import transformers  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from damvla_jax import config as config_lib  # noqa: E402
from damvla_jax import flops as flops_lib  # noqa: E402
from damvla_jax.model.vision import tower_blocks  # noqa: E402

GIB = 1024 ** 3


# ----------------------------------------------------------------------------------------
# CogACT's DiT (action_model/models.py), plain torch.
# ----------------------------------------------------------------------------------------
class Attention(tnn.Module):
  def __init__(self, dim, heads):
    super().__init__()
    self.heads = heads
    self.qkv = tnn.Linear(dim, 3 * dim, bias=True)
    self.proj = tnn.Linear(dim, dim)

  def forward(self, x):
    b, t, d = x.shape
    q, k, v = self.qkv(x).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
    x = F.scaled_dot_product_attention(q, k, v)
    return self.proj(x.transpose(1, 2).reshape(b, t, d))


class DiTBlock(tnn.Module):
  def __init__(self, dim, heads, mlp_ratio):
    super().__init__()
    self.norm1 = tnn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
    self.attn = Attention(dim, heads)
    self.norm2 = tnn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
    self.fc1 = tnn.Linear(dim, mlp_ratio * dim)
    self.fc2 = tnn.Linear(mlp_ratio * dim, dim)

  def forward(self, x):
    x = x + self.attn(self.norm1(x))
    return x + self.fc2(F.gelu(self.fc1(self.norm2(x)), approximate="tanh"))


def timestep_embedding(t, dim=256, max_period=10000.0):
  half = dim // 2
  freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
  args = t.float()[:, None] * freqs[None]
  return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class DiT(tnn.Module):
  def __init__(self, width, depth, heads, mlp_ratio, cond_dim, vis_dim, num_vis, action_dim, horizon):
    super().__init__()
    self.horizon = horizon
    self.t_mlp = tnn.Sequential(tnn.Linear(256, width), tnn.SiLU(), tnn.Linear(width, width))
    self.cond_proj = tnn.Linear(cond_dim, width)
    self.null_cond = tnn.Parameter(torch.randn(cond_dim) * 0.02)
    self.vis_proj = tnn.Linear(vis_dim, width) if num_vis else None
    self.action_proj = tnn.Linear(action_dim, width)
    self.pos_embed = tnn.Parameter(torch.randn(1, 1 + num_vis + horizon, width) * 0.02)
    self.blocks = tnn.ModuleList(DiTBlock(width, heads, mlp_ratio) for _ in range(depth))
    self.final_norm = tnn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
    self.final_proj = tnn.Linear(width, action_dim)

  def forward(self, x_t, t, f_cog, vis, drop):
    f_cog = torch.where(drop[:, None], self.null_cond[None].to(f_cog.dtype), f_cog)
    tokens = [(self.t_mlp(timestep_embedding(t)) + self.cond_proj(f_cog))[:, None]]
    if self.vis_proj is not None:
      tokens.append(self.vis_proj(vis))
    tokens.append(self.action_proj(x_t))
    x = torch.cat(tokens, dim=1) + self.pos_embed
    for blk in self.blocks:
      x = blk(x)
    return self.final_proj(self.final_norm(x))[:, -self.horizon:].float()


# ----------------------------------------------------------------------------------------
# The VLA.
# ----------------------------------------------------------------------------------------
def _alphas_cumprod(steps: int) -> torch.Tensor:
  """squaredcos_cap_v2 (the schedule CogACT and our diffusion.py use)."""
  f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
  betas = [min(1 - f((i + 1) / steps) / f(i / steps), 0.999) for i in range(steps)]
  return torch.cumprod(1 - torch.tensor(betas, dtype=torch.float64), 0).float()


class TorchDAMVLA(tnn.Module):
  def __init__(self, config):
    super().__init__()
    m = config.model
    self.cfg = config
    d, s = m.dino, m.siglip
    if d.mlp_dim % d.width:
      raise ValueError(f"model.dino.mlp_dim={d.mlp_dim} is not a multiple of width={d.width} (HF mlp_ratio)")
    self.dino = transformers.Dinov2WithRegistersModel(transformers.Dinov2WithRegistersConfig(
        hidden_size=d.width, num_hidden_layers=tower_blocks(d.depth, m.vision_feature_layer),
        num_attention_heads=d.heads, mlp_ratio=d.mlp_dim // d.width, hidden_act="gelu",
        layer_norm_eps=d.norm_eps, image_size=m.image_size, patch_size=d.patch_size,
        num_register_tokens=d.num_registers, layerscale_value=1.0, attn_implementation="sdpa"))
    self.siglip = transformers.SiglipVisionModel(transformers.SiglipVisionConfig(
        hidden_size=s.width, intermediate_size=s.mlp_dim,
        num_hidden_layers=tower_blocks(s.depth, m.vision_feature_layer),
        num_attention_heads=s.heads, image_size=m.image_size, patch_size=s.patch_size,
        layer_norm_eps=s.norm_eps, vision_use_head=False, attn_implementation="sdpa"))
    dims = [d.width + s.width, *m.projector_hidden, m.llm.width]
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
      layers += [tnn.Linear(a, b)] + ([tnn.GELU()] if i < len(dims) - 2 else [])
    self.projector = tnn.Sequential(*layers)
    l = m.llm
    self.llm = transformers.LlamaModel(transformers.LlamaConfig(
        vocab_size=l.vocab_size, hidden_size=l.width, intermediate_size=l.mlp_dim,
        num_hidden_layers=l.depth, num_attention_heads=l.heads, num_key_value_heads=l.kv_heads,
        rms_norm_eps=l.norm_eps, rope_theta=l.rope_theta, max_position_embeddings=4096,
        use_cache=False, attn_implementation="sdpa"))
    self.reasoning_token = tnn.Parameter(torch.randn(l.width) * 0.02)
    self.cognition_token = tnn.Parameter(torch.randn(l.width) * 0.02)
    self.router = tnn.Linear(l.width, 1)
    h = m.head
    mk = lambda nv: DiT(h.width, h.depth, h.heads, h.mlp_ratio, l.width, d.width, nv,
                        m.action_dim, m.horizon)
    self.arm_head, self.gripper_head = mk(1), mk(d.num_registers)
    self.register_buffer("alphas_cumprod", _alphas_cumprod(m.diffusion.train_steps), persistent=False)
    for name, tower in (("dino", d), ("siglip", s)):
      self.register_buffer(f"{name}_mean", torch.tensor(tower.mean).view(1, 3, 1, 1), persistent=False)
      self.register_buffer(f"{name}_std", torch.tensor(tower.std).view(1, 3, 1, 1), persistent=False)

  def forward(self, image, tokens, token_mask, actions, traj_weight, router_label, t, noise, drop):
    """image uint8 [B, S, S, 3] ... -> scalar loss (both heads' weighted MSE + router BCE)."""
    x = image.permute(0, 3, 1, 2).float() / 255.0
    n_reg = self.dino.config.num_register_tokens
    dino = self.dino(pixel_values=(x - self.dino_mean) / self.dino_std).last_hidden_state
    f_cls, f_reg, dino_patches = dino[:, :1], dino[:, 1:1 + n_reg], dino[:, 1 + n_reg:]
    sig = self.siglip(pixel_values=(x - self.siglip_mean) / self.siglip_std).last_hidden_state
    f_vis = self.projector(torch.cat([dino_patches, sig], dim=-1))
    # [BOS, f_vis, text[1:], <rea>, <cog>, pad] with per-example latent positions.
    emb = self.llm.embed_tokens(tokens)
    b, v = f_vis.shape[:2]
    seq = torch.cat([emb[:, :1], f_vis.to(emb.dtype), emb[:, 1:], emb.new_zeros(b, 2, emb.shape[-1])], 1)
    p_rea = v + token_mask.sum(1)
    p_cog = p_rea + 1
    pos = torch.arange(seq.shape[1], device=seq.device)[None, :, None]
    seq = torch.where(pos == p_rea[:, None, None], self.reasoning_token.to(seq.dtype), seq)
    seq = torch.where(pos == p_cog[:, None, None], self.cognition_token.to(seq.dtype), seq)
    out = self.llm(inputs_embeds=seq, output_hidden_states=True)
    rows = torch.arange(b, device=seq.device)
    f_rea = out.hidden_states[self.cfg.model.llm.reasoning_layer][rows, p_rea].float()
    f_cog = out.last_hidden_state[rows, p_cog].float()
    logit = self.router(f_rea)[:, 0]
    loss = 1e-4 * F.binary_cross_entropy_with_logits(logit.float(), router_label.float())
    # Heads: R noisy copies of the chunk each, weighted MSE on the noise.
    r = t.shape[1]
    ab = self.alphas_cumprod[t][..., None, None]  # [B, R, 1, 1]
    x_t = ab.sqrt() * actions[:, None] + (1 - ab).sqrt() * noise
    rep = lambda z: z.repeat_interleave(r, dim=0)
    w_mani = traj_weight
    for head, vis, w in ((self.arm_head, f_cls, 1 - w_mani), (self.gripper_head, f_reg, w_mani)):
      eps = head(x_t.flatten(0, 1), t.flatten(), rep(f_cog), rep(vis), rep(drop))
      se = (eps.view_as(noise) - noise).square().mean(-1)  # [B, R, H]
      ww = w[:, None].expand_as(se)
      loss = loss + (ww * se).sum() / ww.sum().clamp_min(1e-8)
    return loss


def repeated_blocks(model: TorchDAMVLA) -> list[tnn.Module]:
  """Every transformer block (the children of each layer ModuleList) and the projector.

  Found by structure, not attribute paths, which move between transformers versions."""
  lists = [m for m in model.modules() if isinstance(m, tnn.ModuleList)]
  return [blk for ml in lists for blk in ml] + [model.projector]


def fake_inputs(config, b, device, seed=0):
  g = torch.Generator(device="cpu").manual_seed(seed)
  m = config.model
  L, h, a = config.data.max_text_len, m.horizon, m.action_dim
  lengths = torch.randint(max(2, L // 3), L + 1, (b,), generator=g)
  mask = torch.arange(L)[None] < lengths[:, None]
  tokens = torch.randint(3, min(m.llm.vocab_size, 32000), (b, L), generator=g)
  tokens[:, 0] = 1
  return dict(image=torch.randint(0, 256, (b, m.image_size, m.image_size, 3), generator=g, dtype=torch.uint8),
              tokens=torch.where(mask, tokens, 0), token_mask=mask,
              actions=torch.rand(b, h, a, generator=g) * 2 - 1,
              traj_weight=torch.rand(b, h, generator=g),
              router_label=torch.randint(0, 2, (b,), generator=g))


def measure_matmul_tflops(n=8192, reps=10, trials=7) -> float:
  a = torch.randn(n, n, device="cuda", dtype=torch.bfloat16)
  b = torch.randn(n, n, device="cuda", dtype=torch.bfloat16)
  a @ b
  torch.cuda.synchronize()
  rates = []
  for _ in range(trials):
    t0 = time.perf_counter()
    for _ in range(reps):
      a @ b
    torch.cuda.synchronize()
    rates.append(2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e12)
  return statistics.median(rates)


def parse(argv):
  name, overrides, rest = config_lib.split_argv(argv)
  p = argparse.ArgumentParser(prog="benchmarks/torch_reference.py", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--batch", type=int, default=None)
  p.add_argument("--steps", type=int, default=20)
  p.add_argument("--warmup", type=int, default=3)
  p.add_argument("--mode", default="eager",
                 choices=("eager", "eager_ckpt", "compile", "compile_ckpt", "compile_regional",
                          "compile_regional_ckpt"))
  p.add_argument("--ckpt", default="llm", choices=("llm", "all"),
                 help="what *_ckpt checkpoints: the LLM layers (CogACT) or every tower too")
  p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
  p.add_argument("--json", default=None)
  p.add_argument("--label", default="")
  args = p.parse_args(rest)
  if name is None:
    p.error("--config=NAME is required")
  return name, overrides, args


def run(name, overrides, args) -> dict:
  config = config_lib.load_config(name, overrides)
  if args.batch is not None:
    with config.unlocked():
      config.batch_size = args.batch
  b, dev = config.batch_size, torch.device(args.device)
  torch.backends.cuda.matmul.allow_tf32 = True
  torch.backends.cudnn.allow_tf32 = True
  result = dict(label=args.label or f"torch_{args.mode}", config=name, overrides=overrides, batch=b,
                mode=args.mode, torch=torch.__version__, transformers=transformers.__version__,
                device=torch.cuda.get_device_name() if dev.type == "cuda" else "cpu")
  print(f"== torch {args.mode} {' '.join(overrides)} batch={b} on {result['device']} "
        f"(torch {torch.__version__}, transformers {transformers.__version__})", flush=True)
  torch.manual_seed(0)
  with torch.device(dev):
    model = TorchDAMVLA(config)
  model.train()
  n_params = sum(p.numel() for p in model.parameters())
  result["params"] = n_params
  print(f"params {n_params / 1e9:.3f}B", flush=True)
  if args.mode.endswith("_ckpt"):
    kw = dict(gradient_checkpointing_kwargs={"use_reentrant": False})
    model.llm.gradient_checkpointing_enable(**kw)
    if args.ckpt == "all":
      model.dino.gradient_checkpointing_enable(**kw)
      model.siglip.gradient_checkpointing_enable(**kw)
  opt = torch.optim.AdamW(model.parameters(), lr=config.optim.lr, betas=(config.optim.b1, config.optim.b2),
                          eps=config.optim.eps, weight_decay=config.optim.weight_decay,
                          fused=dev.type == "cuda")
  fwd = model
  if args.mode.startswith("compile_regional"):  # each transformer block compiled once, reused by all layers
    for block in repeated_blocks(model):
      block.compile()
  elif args.mode.startswith("compile"):
    fwd = torch.compile(model)
  d, m = config.model.diffusion, config.model
  batches = []
  for s in range(2):
    inp = {k: v.to(dev) for k, v in fake_inputs(config, b, dev, seed=s).items()}
    batches.append(inp)

  def train_step(inp):
    r = d.repeated_steps
    t = torch.randint(0, d.train_steps, (b, r), device=dev)
    noise = torch.randn(b, r, m.horizon, m.action_dim, device=dev)
    drop = torch.rand(b, device=dev) < d.cfg_dropout
    with torch.autocast(dev.type, dtype=torch.bfloat16):
      loss = fwd(**inp, t=t, noise=noise, drop=drop)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip, foreach=True)
    opt.step()
    opt.zero_grad(set_to_none=True)
    return loss.detach()

  sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
  if dev.type == "cuda":
    result["peak_tflops"] = measure_matmul_tflops()
    print(f"peak bf16 matmul (torch): {result['peak_tflops']:.1f} TFLOP/s", flush=True)
    torch.cuda.reset_peak_memory_stats()
  t0 = time.perf_counter()
  first = float(train_step(batches[0]))
  sync()
  result["first_step_s"] = time.perf_counter() - t0
  print(f"first step (incl. compile) {result['first_step_s']:.1f}s, loss {first:.4f}", flush=True)
  for i in range(args.warmup):
    train_step(batches[i % 2])
  sync()
  times = []
  for i in range(args.steps):
    t0 = time.perf_counter()
    loss = train_step(batches[i % 2])
    sync()
    times.append(time.perf_counter() - t0)
  # Pipelined: the same steps issued back to back, one wait at the end (as a training loop
  # runs; train_throughput.py measures the JAX step the same way).
  t0 = time.perf_counter()
  for i in range(args.steps):
    loss = train_step(batches[i % 2])
  sync()
  pipelined = (time.perf_counter() - t0) / args.steps
  last = float(loss)
  med = statistics.median(times)
  step_flops = flops_lib.train_step_flops(config)
  result.update(status="ok" if math.isfinite(last) else "nonfinite", step_s=med,
                step_s_min=min(times), step_s_max=max(times), step_s_pipelined=pipelined,
                samples_per_s_pipelined=b / pipelined, samples_per_s=b / med,
                tokens_per_s=flops_lib.llm_tokens_per_step(config) / med,
                achieved_tflops=step_flops / med / 1e12, model_tflops_per_step=step_flops / 1e12,
                peak_bytes=torch.cuda.max_memory_allocated() if dev.type == "cuda" else None,
                first_loss=first, last_loss=last)
  if "peak_tflops" in result:
    result["mfu"] = result["achieved_tflops"] / result["peak_tflops"]
  print(f"step {med * 1e3:.1f} ms (median of {args.steps}; min {min(times) * 1e3:.1f}, max "
        f"{max(times) * 1e3:.1f}; pipelined {pipelined * 1e3:.1f}) | {b / med:.1f} samples/s | {result['achieved_tflops']:.1f} TFLOP/s"
        + (f" = {100 * result['mfu']:.1f}% MFU" if "mfu" in result else "")
        + f" | peak mem {(result['peak_bytes'] or 0) / GIB:.2f} GiB | loss {first:.4f} -> {last:.4f}",
        flush=True)
  return result


def main(argv=None):
  name, overrides, args = parse(sys.argv[1:] if argv is None else argv)
  try:
    result = run(name, overrides, args)
  except Exception as e:
    oom = isinstance(e, torch.OutOfMemoryError) or "out of memory" in str(e).lower()
    result = dict(label=args.label or f"torch_{args.mode}", mode=args.mode, config=name,
                  overrides=overrides, status="oom" if oom else "error",
                  error=f"{type(e).__name__}: {str(e)[:1500]}")
    print(f"RESULT {json.dumps(result)}", flush=True)
    raise
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
  print(f"RESULT {json.dumps(result)}", flush=True)
  return result


if __name__ == "__main__":
  main()
