# Named sorting scenarios. Each top-level key is one scenario (SortingScenario in
# divla_drake/scenario.py); they share parts through YAML anchors.
sorting: &sorting
  task: sorting
  setting: seen
  instruction: Sort all items into corresponding areas
  physics:
    # 5 ms steps (2 ms before 2026-12-24): a cluttered pile costs SAP per step, and the expert
    # sorts as well (docs/experiments/contact.md). The objects stand on feet (object_feet).
    time_step: 0.005
    sap_near_rigid_threshold: 0.1
  cameras: &cameras
    - {name: front, parent: world, xyz: [1.0, 0.05, 0.55], look_at: [0.48, -0.05, 0.0]}
    - {name: side, parent: world, xyz: [0.5, 0.72, 0.55], look_at: [0.5, -0.02, 0.0]}
    - {name: wrist, parent: panda_hand, xyz: [0.06, 0.0, 0.03], rpy_deg: [0.0, -15.0, -90.0], fov_y_deg: 75.0}
  policy_rate_hz: 10.0
  # --camera-shift: the external cameras from clearly different poses (paper appendix, Table 7).
  shifted_cameras: &shifted
    - {name: front, parent: world, xyz: [1.0, -0.6, 0.8], look_at: [0.45, -0.05, 0.0]}
    - {name: side, parent: world, xyz: [0.2, 0.8, 0.9], look_at: [0.5, -0.1, 0.0]}
  # --visual distractors: extra objects on the table's free strip left of the objects.
  visual:
    distractor_area_x: [0.25, 0.75]
    distractor_area_y: [0.38, 0.62]

# The view shift as a scenario of its own (the same as `eval sorting --camera-shift`).
sorting_camera_shift:
  <<: *sorting
  cameras:
    - {name: front, parent: world, xyz: [1.0, -0.6, 0.8], look_at: [0.45, -0.05, 0.0]}
    - {name: side, parent: world, xyz: [0.2, 0.8, 0.9], look_at: [0.5, -0.1, 0.0]}
    - {name: wrist, parent: panda_hand, xyz: [0.06, 0.0, 0.03], rpy_deg: [0.0, -15.0, -90.0], fov_y_deg: 75.0}

# The expert's pick order before 2026-12-14 (`highest` in every setting): reproduces the
# demonstrations of the checkpoints trained before then (`collect sorting --scenario ...`).
sorting_highest_first:
  <<: *sorting
  expert_order: highest

# Training data of the category-level encoder and the pixel DiVLA (issue #36): half the `seen`
# objects replaced by procedural instances of their category (divla_drake/scene/variety.py).
sorting_variety:
  <<: *sorting
  variety: 0.5

# Corrective demonstrations on the same layouts: each hover misses its object by 1.5-6 cm and the
# expert corrects on the way down (the error's ticks are not labels; docs/experiments/pixel_divla.md).
sorting_variety_corrective:
  <<: *sorting
  variety: 0.5
  expert_hover_error: [0.015, 0.06]

# The same with half the grasps erring, so that half the approaches stay labels (every approach of
# sorting_variety_corrective is a deliberate error, which made the first approach worse).
sorting_variety_corrective_half:
  <<: *sorting
  variety: 0.5
  expert_hover_error: [0.015, 0.06]
  expert_error_share: 0.5
