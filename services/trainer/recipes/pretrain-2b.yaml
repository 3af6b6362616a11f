# Paper pre-training (table tab:training-config): 128 A800, global batch 4608 (accumulation 2),
# 175K steps, lr 1e-4 / 3e-4 / 3e-4, backbone frozen for 5000 steps, warm-ups of 2000, d = 0.
#   torchrun --nnodes 16 --nproc-per-node 8 --rdzv-backend c10d --rdzv-endpoint $HEAD:29500 \
#       -m services.trainer.cli pretrain -c services/trainer/recipes/pretrain-2b.yaml
recipe: pretrain
run_dir: runs/pretrain-2b
seed: 0
model:
  name: egosteer-2b            # head camera at 384x384 (the chest camera is absent in human data)
init:
  backbone_weights: /models/Qwen3-VL-2B-Instruct     # local directory, never downloaded
  tokenizer: /models/Qwen3-VL-2B-Instruct/tokenizer.json
  teacher: /models/dinov3-vitl16-pretrain-lvd1689m   # local DINOv3 ViT-L/16
data:
  datasets:                    # one entry per curated corpus; weight = the quality score w_i (1..10)
    - {name: egodex, shards: ["/data/egosmith/egodex/*.tar"], weight: 8}
    - {name: ego4d_hands, shards: ["/data/egosmith/ego4d/*.tar"], weight: 4}
    - {name: hot3d, shards: ["@/data/egosmith/hot3d.txt"], weight: 10}
  buffer_size: 16384
  window: 64
  keep_prob: 0.2
  streams: 8
  num_workers: 8
  norm_stats: compute
  norm_stats_samples: 100000
vlm:
  path: /data/vlm/cotrain      # FineVision, RefSpatial, RoboPoint, ... exported to data.jsonl + images
  batch_size: 4
  max_tokens: 2048
optim:
  steps: 175000
  batch_size: 4608
  grad_accum: 2
  decay: constant
parallel:
  shard_size: 8                # HSDP: shard inside a node, replicate across the 16 nodes
  precision: bf16
  activation_checkpointing: true
  compile: true
  flex_attention: true
  gc_interval: 100
checkpoint:
  every: 1000
  keep: 3
log:
  every: 10
