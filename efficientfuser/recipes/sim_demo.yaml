# The embedded-simulator demo (`make demo`): the paper's network shape at 128x128 with 2 decoder
# layers, no ImageNet weights, trained on expert drives in highway-env, seen through the rig the
# CARLA agent would ask for: a front camera (TCP's mount and field of view) and a narrow focus
# camera on the same mount, for the traffic lights ahead.
name: sim_demo
model:
  main_size: [128, 128]
  focus_size: [128, 128]
  decoder_depth: 2
  # stage 0's grid is 8x8 at 128 px: timm's 7x7 windows pad it to 14x14 (four windows, three
  # mostly padding); one 8x8 window attends over the grid itself (stages 1-2, 4x4 and 2x2, are
  # one window either way), and the training steps are faster
  attention_window: 8
data:
  camera_size: [128, 128]
  focus_crop: 1.0
  waypoint_stride: 2     # frames are saved at 5 Hz; waypoints every 2nd frame: 0.4 s apart, 1.6 s ahead
  stationary_keep: 0.25  # a quarter of the frames standing at a junction: else "at rest, stay at rest"
agent:
  focus_camera: true
  camera_fov: 100.0      # TCP's; at 128 px wide the whole picture is the main view
  focus_fov: 40.0        # a 1 m light head 60 m away spans 3 of the focus camera's 128 pixels
control:
  max_throttle: 0.75
  waypoint_dt: 0.4       # data.waypoint_stride x the 0.2 s step
  # TCP's turn PID is tuned for CARLA's 20 Hz ticks: its 40-step window is 2 s there, 8 s at
  # our 5 Hz. The same 2 s is 10 steps, the derivative per step is 4x larger (kd / 4), and the
  # sim's car wants more P, less I. TCP's fallback to the target point is off: a plan point 50 m
  # away across a roundabout pulls the car off the road. With the expert's own plan as
  # "waypoints" (`evaluate --driver tracker`) these settings drive sim-short without a fault.
  turn_kp: 1.5
  turn_ki: 0.2
  turn_kd: 0.075
  turn_window: 10
  target_fallback: false
  # The sim expert gives actions, not TCP's Beta targets, so the control loss is the L1 on the
  # Beta mean: steer is decoded as that mean (TCP's rule snaps to full lock wherever one Beta
  # parameter is below 1), acc by TCP's rule, whose go/stop snap drives better than the mean
  beta_decode: mean_steer
  # standing 22 s, creep 1.5 s (control/creep.py): a one-frame network cannot tell when the car
  # it waits for has gone; 22 s is longer than a red light can last after its yellow
  # (sim.lights: at most 2 + 11 + 3 + 2 s of red after 3 s of yellow), so it never creeps
  # through a red one
  creep_after_s: 22.0
train:
  epochs: 2              # the first training; then the demo's rounds of takeovers + fine-tuning
  lr: 5.0e-4
  lr_second_phase: 1.0e-4
  second_phase_epoch: 2
  halve_every: 2
  batch_size: 32
  num_workers: 0         # samples read in the training process, which then gets both cores'
                         # torch threads: faster than one loader worker on 2 cores
  ema_decay: 0.98        # export an average of the last ~50 steps: the fine-tuning ends at a flat lr
  channels_last: true
sim:
  blocked_s: 30.0        # longer than the creep's wait (control.creep_after_s): a stall creeps first
  views: camera          # the rig above, drawn by sim/camera.py
demo:                    # what `efficientfuser demo` runs (config/demo.py says what each does):
                         # data and takeovers in the training towns, choices in the validation town
  episodes: 32
  waiting_episodes: 16
  intervention_rounds: 3
  intervention_episodes: 24
  intervention_waiting: 8
  finetune_epochs: 1
  last_finetune_epochs: 2
  calibration_episodes: 8   # expert drives in the validation town where eq. 4's k_c, k_w are chosen
  calibration_waiting: 4
  calibration_objective: branch_choice  # chosen on val-short (demo.calibration_objective: val
                            # drives it with each objective); docs/experiments.md has the figures
  suite: test-short         # reported: the test town, never trained or chosen on
  val_suite: val-short
  intervention_weight: 3.0
  expert_weight: 0.5
  repetitions: 3            # test-short's 32 routes x 3: 96 drives
  backend: onnx
