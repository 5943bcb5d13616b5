# Table 3: 12 decoder layers instead of 8.
name: ablation_depth12
base: paper
summary: decoder depth 12
model:
  decoder_depth: 12
