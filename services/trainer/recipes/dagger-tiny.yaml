# One DAgger round for egosteer-tiny on this CPU (the learning loop of issue 8 runs the same in process).
#   egosteer train dagger -c services/trainer/recipes/dagger-tiny.yaml \
#       --checkpoint runs/posttrain-tiny/checkpoints/step_000500/policy \
#       --shards 'robot=runs/demos/*.tar' --shards 'dagger=runs/dagger1/*.tar' --weight dagger=5 \
#       --segments dagger=intervention --run-dir runs/dagger-tiny-1
recipe: dagger
run_dir: runs/dagger-tiny
init:
  checkpoint: runs/posttrain-tiny/checkpoints/step_000500/policy
  teacher: random
data:
  datasets:
    - {name: robot, shards: ["runs/demos/*.tar"], weight: 1}
    - {name: dagger, shards: ["runs/dagger1/*.tar"], weight: 5, segments: intervention}
  buffer_size: 256
  window: 16
  streams: 2
  num_workers: 2
  norm_stats: checkpoint
optim:
  steps: 200
  batch_size: 16
  warmup_steps: 20
  backbone_warmup_steps: 20
  lr: {backbone: 5.0e-5, action_expert: 1.5e-4, world_model: 1.5e-4}
parallel:
  precision: auto
checkpoint:
  every: 100
log:
  every: 10
