# Paper post-training: 96 A800, global batch 384, 60K steps, lr 1e-5 / 3e-5 / 3e-5, no freeze,
# warm-up 2000, d ~ U{0..5}, head and chest cameras at 640x480.
#   egosteer train posttrain -c services/trainer/recipes/posttrain-2b.yaml \
#       --checkpoint runs/pretrain-2b/checkpoints/step_175000/policy --shards 'robot=/data/robot/*.tar'
recipe: posttrain
run_dir: runs/posttrain-2b
model:
  overrides:
    inputs: {image_height: 480, image_width: 640}
init:
  checkpoint: runs/pretrain-2b/checkpoints/step_175000/policy
  teacher: /models/dinov3-vitl16-pretrain-lvd1689m
data:
  datasets:
    - {name: robot, shards: ["/data/robot/*.tar"], weight: 1}
  streams: 8
  num_workers: 8
  norm_stats: compute          # robot data has its own action distribution
vlm:
  path: /data/vlm/cotrain
  batch_size: 2
optim:
  steps: 60000
  batch_size: 384
  grad_accum: 1
parallel:
  shard_size: 8
  precision: bf16
  activation_checkpointing: true
  compile: true
  flex_attention: true
checkpoint:
  every: 2000
