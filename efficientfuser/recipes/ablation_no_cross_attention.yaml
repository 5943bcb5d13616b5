# Table 2: no cross attention between the two views.
name: ablation_no_cross_attention
base: paper
summary: both views, not fused
model:
  cross_attention: false
