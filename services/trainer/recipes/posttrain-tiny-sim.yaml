# Post-training egosteer-tiny from scratch on simulator demonstrations, on this 2-core CPU.
#   egosteer teleop collect --task T1,T2,... --episodes 100 --width 128 --height 96 --out runs/sim/demos
#   egosteer train posttrain -c services/trainer/recipes/posttrain-tiny-sim.yaml --shards 'runs/sim/demos/*.tar'
#
# Differs from posttrain-tiny.yaml in what the model sees, because the simulated robot always has both
# cameras and its own joint state (the paper's drop-outs are there for human video and a missing chest
# camera, which simulated data never has):
# - 128x96 images (the 64x64 default leaves a ball 2-4 px wide; in the chest view at 128x96 it is ~8 px),
#   paid for with a 2-frame history (t-1 s, t) instead of 4: the same step cost (25 vs 28 samples/s here);
# - the chest camera is never dropped, and proprio is masked on 20 % of frames instead of 75 %
#   (masked 75 %, the model did not use it: shuffling the states across a batch cost 1-3 mm);
# - the backbone learns at the expert's rate (it is randomly initialised, not a pretrained VLM);
# - world model off: offline its teacher is a random tiny DINOv3, whose features carry no information.
# The first two stages of the stack's checkpoint (SIM_RECIPE_V2, models/README.md): on 597 demonstrations
# of 6 tasks, 6000 steps (2026-12-16), then 7000 more on a fresh cosine from 2e-4 (2026-12-17; 22/120 on
# the 6 tasks x 20 trials), then a DAgger round and 3000 refinement steps with this file and
# `egosteer train dagger` (25/120); benchmarks/README.md, "Session 6" to "Session 8". SIM_RECIPE_V3 adds two
# more stages with this file (the act point, then a 0.1 s history: 30/120; "Session 23").
recipe: posttrain
run_dir: runs/posttrain-tiny-sim
seed: 0
model:
  name: egosteer-tiny
  overrides:
    inputs: {image_height: 96, image_width: 128, history_frames: 2, drop_camera_p: 0.0}
    backbone: {proprio_mask_p: 0.2}
    world_model: {enabled: false}
    action_expert: {hidden_size: 128, intermediate_size: 256, num_heads: 4}
init:
  checkpoint: null
  teacher: random
data:
  datasets:
    - name: robot
      shards: ["runs/sim/demos/*.tar"]
      weight: 1
  buffer_size: 2048
  window: 16
  keep_prob: 0.2
  streams: 1
  num_workers: 1
  norm_stats: compute
  norm_stats_samples: 4096
optim:
  steps: 6000
  batch_size: 16
  grad_accum: 1
  warmup_steps: 100
  backbone_warmup_steps: 100
  decay: cosine
  lr: {backbone: 3.0e-4, action_expert: 3.0e-4, world_model: 3.0e-4}
parallel:
  precision: auto
  gc_interval: 100
  cpu_threads: 1
checkpoint:
  every: 1000
  keep: 6
log:
  every: 20
