# The embedded-simulator demo's recipe on top-down views instead of cameras (for comparison with
# sim_demo): the main view is an ego-up map of the road and the cars, the focus view its own
# zoomed render; everything else as sim_demo.
name: sim_bev
base: sim_demo
agent:
  focus_fov: 50.0        # the default (sim_demo's 40 is for its focus camera; no camera is drawn here)
sim:
  views: topdown
  main_range_m: 96.0     # 0.75 m/px: nearly all the cars the expert yields to are in view
  # the focus view (sim.focus_size 128 x 128, as sim_demo's) spans 32 m, 0.25 m/px: the lanes near the car
  # the other cars' last 0.6 s drawn behind them (3 boxes, darker): one frame shows who moves
  # and how fast, as Roach's BEV does for TCP's expert
  trail_s: 0.6
