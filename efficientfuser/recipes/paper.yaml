# EfficientFuser as the paper reports it (Table 1, first row): EfficientViT-M1 main view and
# M0 focus view at 256x256, cross attention after every stage, 8 decoder layers, learnable
# prediction tokens, dynamic mixing; the paper's training recipe. Every other field is the
# default of efficientfuser/config/.
name: paper
model:
  pretrained: timm-hub
