# A small recipe that trains on a tiny dataset on a laptop CPU in minutes: the paper's network
# shape at 128x128 input with 2 decoder layers, no ImageNet weights, a short schedule.
name: cpu_tiny
model:
  main_size: [128, 128]
  focus_size: [128, 128]
  decoder_depth: 2
data:
  camera_size: [128, 288]
train:
  epochs: 20
  lr: 5.0e-4
  lr_second_phase: 1.0e-4
  second_phase_epoch: 14
  halve_every: 7
  batch_size: 16
  num_workers: 0
