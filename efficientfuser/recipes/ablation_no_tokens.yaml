# Table 3 ("no learnable vector"): no learnable prediction tokens; the heads read the mean of
# the sensor tokens.
name: ablation_no_tokens
base: paper
summary: no learnable task tokens (heads read the mean token)
model:
  learnable_tokens: false
