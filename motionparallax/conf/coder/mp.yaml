# Sparse coder: matching pursuit, one dictionary per scale (thesis sections 2.2 and 2.4.1).
n_atoms: 288
k: 10          # non-zero picks per patch
lr: 0.5        # η of the dictionary's gradient step on the reconstruction error (eq. 2.3)
backend: auto  # the native parts (C kernel, native step; CPU float32): native = always, torch = none (any device), auto = where they can
anneal_steps: 300   # τ: η_t = η/(1 + t/τ) — the dictionary settles while the policy learns; null = constant η (thesis)
scales:
  coarse: {window: 128, downsample: 8, stride: 1}   # 81 patches of 8x8
  fine: {window: 80, downsample: 2, stride: 4}      # 81 patches of 8x8
