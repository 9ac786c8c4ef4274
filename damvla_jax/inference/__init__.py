"""DAM-VLA inference (SPEC §1.7): trained params + dataset statistics + tokenizer -> actions.

  policy.py   Policy (numpy in, numpy out: serving, SimplerEnv, scripts), make_sim_policy (the
              jitted MJX rollout's), init_params (random params for a policy)
  program.py  InferenceFn: everything after tokenisation, one jitted function or four staged
              programs, cached per config and layout
  layout.py   the program of each backend and its layout, derived from the trained config, and
              the trained params converted to it (fp8, fused projections, per-layer params,
              casts, packing, staging)
  actions.py  the executed action: un-normalisation, CogACT's adaptive ensemble (on the host
              and inside the jitted rollout)
"""
