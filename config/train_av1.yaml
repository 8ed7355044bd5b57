# Recipe of the shipped model models/eqdrive_av1.pt (model card), cross-validated with
#   eqdrive-train --config config/train_av1.yaml --folds 5 --out runs/cv_goal      (make cv)
# then trained on every scene and given the selection chosen by cross-validation:
#   eqdrive-train --config config/train_av1.yaml --val-fraction 0 --out runs/eqdrive_all
#   eqdrive configure runs/eqdrive_all/best.pt --set goal_select_r=0.25 --set goal_cover_m=2.0 \
#       --set goal_select_temperature=1.25 --set goal_select_refine=2 --set goal_select_moves=64 \
#       --set goal_select_midpoints=true --set goal_select_centroid=1.0 --set goal_reach_m=30 \
#       --set goal_reach_speed_factor=1.5 \
#       -o models/eqdrive_av1.pt
# The short-history model models/eqdrive_av1_short.pt: the same with
#   --t0-shift 0 --epochs 20 --min-past-steps 2 (no time-shifted windows; the same configure).
# Paths are relative to the repository root; ../shared/data is the real Argoverse data.
data:
  - ../shared/data/argoverse1/forecasting
map: ../shared/data/argoverse1/hd_map
out: runs/eqdrive_av1
cache_dir: runs/cache
epochs: 12  # with t0_shifts every scene gives 2 samples: 1.2 x the compute of 20 epochs without
batch_size: 128
lr: 0.001
weight_decay: 0.01
warmup_epochs: 1.0
grad_clip: 5.0
seed: 0
val_fraction: 0.15
split: place
patience: 15
ema_decay: 0.998  # validate and ship the weight average (trainer.py)
t0_shifts: [5]  # each scene also trains on the window ending 0.5 s before its t0 (model card)
model:
  goal_decoder: true  # endpoint proposals + completion (eqdrive_ros/model/goal_decoder.py)
  goal_hidden: 128
  goal_lane_tokens: true
  goal_cover_m: 2.5  # training's greedy picks (the shipped checkpoint selects with 2.0 m: eqdrive configure above)
  goal_select_refine: 1  # inference only (1, 2 and 3 rounds measured within 0.01 m; 1 is the fastest)
  goal_select_miss_cost_m: 4.0  # what CV measured as the previous selection (r = 4 / 6.5); shipped: goal_select_r 0.5
  goal_select_moves: 64
  goal_max_candidates: 4  # inference only: bounds the node's cost at junctions (model card)
