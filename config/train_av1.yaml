# Recipe of the shipped model models/eqdrive_av1.pt:  eqdrive-train --config config/train_av1.yaml
# Paths are relative to the repository root; ../shared/data is the real Argoverse data.
data:
  - ../shared/data/argoverse1/forecasting
map: ../shared/data/argoverse1/hd_map
out: runs/eqdrive_av1
cache_dir: runs/cache
epochs: 20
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
model:
  goal_decoder: true  # endpoint proposals + completion (eqdrive_ros/model/goal_decoder.py)
  goal_hidden: 128
  goal_lane_tokens: true
  goal_cover_m: 2.5  # selection (model card: chosen on the place split; the trade-off is tabled there)
  goal_select_refine: 1  # inference only (1, 2 and 3 rounds measured within 0.01 m; 1 is the fastest)
  goal_select_miss_cost_m: 4.0
  goal_select_moves: 64
  goal_max_candidates: 4  # inference only: bounds the node's cost at junctions (model card)
