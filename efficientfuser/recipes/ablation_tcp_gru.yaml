# TCP's control GRU (waypoint-guided attention over the image tokens) for the future control
# steps instead of one linear layer a step.
name: ablation_tcp_gru
base: paper
summary: TCP's future-control GRU head
model:
  future_head: tcp_gru
