# Table 1, "wider view": both views 768x256 (W x H), the camera orientation unchanged.
name: wider_view
base: paper
model:
  main_size: [256, 768]
  focus_size: [256, 768]
