# Named multi-task scenarios (MultitaskScenario in divla_drake/tasks/multitask.py): the paper's
# five multi-task tasks (§4.2, Table 4), one setting each; --task-id K picks the K-th setting.
multitask:
  task: multitask
  setting: select_by_intent
  cameras:
    - {name: front, parent: world, xyz: [1.0, 0.0, 0.6], look_at: [0.48, 0.0, 0.05]}
    - {name: side, parent: world, xyz: [0.5, -0.75, 0.55], look_at: [0.5, 0.0, 0.05]}
    - {name: wrist, parent: panda_hand, xyz: [0.06, 0.0, 0.03], rpy_deg: [0.0, -15.0, -90.0], fov_y_deg: 75.0}
  # --camera-shift: the external cameras from clearly different poses (paper Table 7).
  shifted_cameras:
    - {name: front, parent: world, xyz: [0.95, 0.55, 0.85], look_at: [0.45, 0.0, 0.05]}
    - {name: side, parent: world, xyz: [0.15, -0.8, 0.9], look_at: [0.5, 0.05, 0.05]}
  # Distractors (visual only) stand beyond every task's fixtures: the shelf and the open lid end
  # before x = 0.7.
  visual:
    distractor_area_x: [0.72, 0.98]
    distractor_area_y: [-0.6, 0.6]
