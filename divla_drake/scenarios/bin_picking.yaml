# Named bin-picking scenarios (BinPickingScenario in divla_drake/tasks/bin_picking.py).
bin_picking:
  task: bin_picking
  setting: unseen
  instruction: move any object on the right panel to the left basket
  objects_per_episode: 3
  cameras:
    - {name: front, parent: world, xyz: [1.0, 0.0, 0.6], look_at: [0.48, 0.0, 0.0]}
    - {name: side, parent: world, xyz: [0.5, -0.75, 0.55], look_at: [0.5, 0.0, 0.0]}
    - {name: wrist, parent: panda_hand, xyz: [0.06, 0.0, 0.03], rpy_deg: [0.0, -15.0, -90.0], fov_y_deg: 75.0}
  # --camera-shift: the external cameras from clearly different poses (paper Table 7).
  shifted_cameras:
    - {name: front, parent: world, xyz: [0.95, 0.55, 0.85], look_at: [0.45, 0.0, 0.0]}
    - {name: side, parent: world, xyz: [0.15, -0.8, 0.9], look_at: [0.5, 0.05, 0.0]}
  # --visual distractors: extra objects between the panel and the basket (visual only, so the
  # arm's path through them changes no physics).
  visual:
    distractor_area_x: [0.28, 0.72]
    distractor_area_y: [-0.04, 0.13]
