# The paper's network on Bench2Drive's data (efficientfuser/data/bench2drive.py): the front camera
# (1600x900, 70 degrees, 0.80 m ahead, 1.60 m up, JPEG quality 20) resized to 512x288, the same
# 16:9 picture, so that the 256x256 main view spans about 39 degrees as on TCP's camera; frames
# at 10 Hz, so waypoints are every 5th frame (0.5 s); the expert's feature has 1536 numbers.
# Every other field is paper's.
name: b2d
base: paper
model:
  feature_dim: 1536
data:
  recorded_size: [900, 1600]
  camera_size: [288, 512]
  waypoint_stride: 5
agent:
  camera_x: 0.8
  camera_z: 1.6
  camera_fov: 70.0
  jpeg_quality: 20       # the agent's frames JPEG-encoded as the training images were
