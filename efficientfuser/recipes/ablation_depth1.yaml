# Table 3: 1 decoder layer instead of 8.
name: ablation_depth1
base: paper
summary: decoder depth 1
model:
  decoder_depth: 1
