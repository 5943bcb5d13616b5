# Table 2: larger backbones, EfficientViT-M5 on the main view and M4 on the focus view.
name: ablation_m5_m4
base: paper
summary: larger backbones (EfficientViT-M5 main, M4 focus)
model:
  main_backbone: efficientvit_m5
  focus_backbone: efficientvit_m4
