# Table 4: TCP's fixed mixing (alpha 0.3 with the turning status) instead of the loss
# estimator's dynamic Prefer. The network is the default one.
name: ablation_tcp_mixing
base: paper
summary: TCP's fixed mixing (alpha, turning status)
control:
  mixing: tcp
