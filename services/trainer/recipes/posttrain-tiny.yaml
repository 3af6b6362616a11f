# Post-training egosteer-tiny on this CPU: the paper's post-training schedule, scaled down.
#   egosteer train make-synthetic runs/synthetic          # or robot shards from `egosteer teleop collect`
#   egosteer train posttrain -c services/trainer/recipes/posttrain-tiny.yaml --shards 'runs/synthetic/*.tar'
recipe: posttrain
run_dir: runs/posttrain-tiny
seed: 0
model:
  name: egosteer-tiny          # ignored when init.checkpoint is set (its config is used)
  overrides: {}                # e.g. {inputs: {image_height: 96, image_width: 128}}
init:
  checkpoint: null             # a policy checkpoint directory to start from
  teacher: random              # tiny DINOv3 teacher, seeded
data:
  datasets:
    - name: robot
      shards: ["runs/synthetic/*.tar"]
      weight: 1
  buffer_size: 256
  window: 16
  keep_prob: 0.2
  streams: 2
  num_workers: 2
  norm_stats: compute
  norm_stats_samples: 2048
vlm:
  path: null                   # a directory with data.jsonl (egosteer train make-vlm-example DIR)
  batch_size: 2
optim:
  steps: 500
  batch_size: 16
  grad_accum: 1
  warmup_steps: 50
  backbone_warmup_steps: 50
  lr: {backbone: 1.0e-4, action_expert: 3.0e-4, world_model: 3.0e-4}   # tiny models like larger rates
parallel:
  precision: auto
  gc_interval: 100
checkpoint:
  every: 100
  keep: 2
log:
  every: 10
  bus_connect: null            # tcp/127.0.0.1:7447 publishes TrainerMetrics on <robot>/trainer/metrics
