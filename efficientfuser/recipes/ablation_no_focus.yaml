# The focus view's ablation: the main camera alone (no focus backbone, no fusion, no focus
# tokens), and the agent asks for no focus camera.
name: ablation_no_focus
base: paper
summary: main camera only (no focus view, no fusion)
model:
  focus_view: false
agent:
  focus_camera: false
