# Named novel-instruction scenarios (NovelInstructionsScenario in divla_drake/tasks/novel_instructions.py).
novel_instructions:
  task: novel_instructions
  setting: single
  cameras:
    - {name: front, parent: world, xyz: [1.0, 0.0, 0.6], look_at: [0.48, 0.0, 0.0]}
    - {name: side, parent: world, xyz: [0.5, -0.75, 0.55], look_at: [0.5, 0.0, 0.0]}
    - {name: wrist, parent: panda_hand, xyz: [0.06, 0.0, 0.03], rpy_deg: [0.0, -15.0, -90.0], fov_y_deg: 75.0}
  # --camera-shift: the external cameras from clearly different poses (paper Table 7).
  shifted_cameras:
    - {name: front, parent: world, xyz: [0.95, 0.55, 0.85], look_at: [0.45, 0.0, 0.0]}
    - {name: side, parent: world, xyz: [0.15, -0.8, 0.9], look_at: [0.5, 0.05, 0.0]}
  # --visual distractors: a strip on the robot's right, beside the objects (visual only).
  visual:
    distractor_area_x: [0.3, 0.7]
    distractor_area_y: [-0.55, -0.36]
