"""The network's interface, shared by the model, the ONNX exporter and the runtime: its input
and output names in order, and the metadata key under which an exported graph carries its
config. A module of its own so that the ONNX runtime path imports no torch."""

INPUT_NAMES = ("main", "focus", "speed", "target_point", "command")
OUTPUT_NAMES = (
    "waypoints",
    "alpha",
    "beta",
    "future_alpha",
    "future_beta",
    "pred_speed",
    "feature",
    "future_feature",
    "pred_loss_control",
    "pred_loss_waypoint",
    "prefer",
)
# what the network returns for training only (TCP's auxiliary targets); an exported graph, which
# returns OUTPUT_NAMES, leaves the heads behind them out
TRAINING_OUTPUTS = ("traj_feature", "value_traj", "value_ctrl")
CONFIG_METADATA_KEY = "efficientfuser_config"
