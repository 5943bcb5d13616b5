# Table 3: 4 decoder layers instead of 8.
name: ablation_depth4
base: paper
summary: decoder depth 4
model:
  decoder_depth: 4
