# Recipe of the shipped model models/eqdrive_av1.pt:  eqdrive-train --config config/train_av1.yaml
# Paths are relative to the repository root; ../shared/data is the real Argoverse data.
data:
  - ../shared/data/argoverse1/forecasting
map: ../shared/data/argoverse1/hd_map
out: runs/eqdrive_av1
cache_dir: runs/cache
epochs: 60
batch_size: 128
lr: 0.001
weight_decay: 0.01
warmup_epochs: 1.0
grad_clip: 5.0
seed: 0
val_fraction: 0.15
split: place
patience: 15
model:
  goal_decoder: true  # endpoint proposals + completion (eqdrive_ros/model/goal_decoder.py)
