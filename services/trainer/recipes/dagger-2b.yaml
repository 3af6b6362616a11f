# DAgger refinement (paper section 6.2): the post-trained policy, robot data plus the intervention
# segments of each round (only frames marked in intervention.npy are training anchors).
recipe: dagger
run_dir: runs/dagger-2b-round1
model:
  overrides:
    inputs: {image_height: 480, image_width: 640}
init:
  checkpoint: runs/posttrain-2b/checkpoints/step_060000/policy
  teacher: /models/dinov3-vitl16-pretrain-lvd1689m
data:
  datasets:
    - {name: robot, shards: ["/data/robot/*.tar"], weight: 1}
    - {name: dagger, shards: ["/data/dagger/round1/*.tar"], weight: 10, segments: intervention}
  norm_stats: checkpoint       # keep the post-trained model's action normalisation
optim:
  steps: 5000
  batch_size: 384
parallel:
  shard_size: 8
  precision: bf16
  activation_checkpointing: true
