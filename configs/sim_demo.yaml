# The embedded-simulator demo: the paper's network shape at 128x128 with 2 decoder layers, no
# ImageNet weights, trained on expert drives in highway-env. The sim views are the "cameras":
# the main view is the whole camera image, the focus view is its own zoomed render.
name: sim_demo
model:
  main_size: [128, 128]
  focus_size: [128, 128]
  decoder_depth: 2
  # stage 0's grid is 8x8 at 128 px: timm's 7x7 windows pad it to 14x14 (four windows, three
  # mostly padding); one 8x8 window attends over the grid itself (stages 1-2, 4x4 and 2x2, are
  # one window either way). Training steps 7-9 % faster, which pays for most of the demo's four
  # repetitions of sim-short (docs/sim_demo.md, runs 72-76 and 80-87)
  attention_window: 8
data:
  camera_size: [128, 128]
  focus_crop: 1.0
  waypoint_stride: 2     # frames are saved at 5 Hz; waypoints every 2nd frame: 0.4 s apart, 1.6 s ahead
  stationary_keep: 0.25  # a quarter of the frames standing at a junction: else "at rest, stay at rest"
agent:
  focus_camera: true
control:
  max_throttle: 0.75
  waypoint_dt: 0.4       # data.waypoint_stride x the 0.2 s step
  # TCP's turn PID is tuned for CARLA's 20 Hz ticks: its 40-step window is 2 s there, 8 s at
  # our 5 Hz. The same 2 s is 10 steps, the derivative per step is 4x larger (kd / 4), and the
  # sim's car wants more P, less I. TCP's fallback to the target point is off: a plan point 50 m
  # away across a roundabout pulls the car off the road. With the expert's own plan as
  # "waypoints" these settings drive sim-short at DS 100 (TCP's: 66; docs/sim_demo.md).
  turn_kp: 1.5
  turn_ki: 0.2
  turn_kd: 0.075
  turn_window: 10
  target_fallback: false
  # The sim expert gives actions, not TCP's Beta targets, so the control loss is the L1 on the
  # Beta mean: steer is decoded as that mean (TCP's rule snaps to full lock wherever one Beta
  # parameter is below 1: open-loop steer L1 0.141 against 0.033), acc by TCP's rule, whose
  # go/stop snap was the better of the two there too (docs/sim_demo.md)
  beta_decode: mean_steer
  # standing 10 s, creep 1.5 s (control/creep.py): a one-frame network cannot tell when the car
  # it waits for has gone; on the six demo models of runs 28-33 this lifted DS from 84.0 to
  # 87.8 on average (docs/sim_demo.md)
  creep_after_s: 10.0
train:
  epochs: 2              # then `efficientfuser demo` runs three rounds of takeovers + fine-tuning
  lr: 5.0e-4
  lr_second_phase: 1.0e-4
  second_phase_epoch: 2
  halve_every: 2
  batch_size: 32
  num_workers: 0         # samples read in the training process, which then gets both cores' torch
                         # threads: 1.91-1.95 it/s against 1.61-1.63 with one loader worker
  ema_decay: 0.98        # export an average of the last ~50 steps: the fine-tuning ends at a flat lr
  channels_last: true
sim:
  main_size: [128, 128]
  main_range_m: 96.0     # 0.75 m/px: 97 % of the cars the expert yields to are in view (64 m: 80 %)
  focus_size: [128, 128] # 32 m, 0.25 m/px: the lanes near the car
  # the other cars' last 0.6 s drawn behind them (3 boxes, darker): one frame shows who moves
  # and how fast, as Roach's BEV does for TCP's expert. Five seeds, four repetitions: DS
  # 92.0 against 89.6 without, every seed over 90 % of the expert (docs/sim_demo.md, runs 92-101)
  trail_s: 0.6
