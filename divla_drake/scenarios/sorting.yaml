# Named sorting scenarios. Each top-level key is one scenario (SortingScenario in
# divla_drake/scenario.py); they share parts through YAML anchors.
sorting: &sorting
  task: sorting
  setting: seen
  instruction: Sort all items into corresponding areas
  physics:
    time_step: 0.002
    sap_near_rigid_threshold: 0.1
  cameras: &cameras
    - {name: front, parent: world, xyz: [1.0, 0.05, 0.55], look_at: [0.48, -0.05, 0.0]}
    - {name: side, parent: world, xyz: [0.5, 0.72, 0.55], look_at: [0.5, -0.02, 0.0]}
    - {name: wrist, parent: panda_hand, xyz: [0.06, 0.0, 0.03], rpy_deg: [0.0, -15.0, -90.0], fov_y_deg: 75.0}
  policy_rate_hz: 10.0

# The external cameras moved to clearly different poses (paper appendix, view shift).
sorting_camera_shift:
  <<: *sorting
  cameras:
    - {name: front, parent: world, xyz: [1.0, -0.6, 0.8], look_at: [0.45, -0.05, 0.0]}
    - {name: side, parent: world, xyz: [0.2, 0.8, 0.9], look_at: [0.5, -0.1, 0.0]}
    - {name: wrist, parent: panda_hand, xyz: [0.06, 0.0, 0.03], rpy_deg: [0.0, -15.0, -90.0], fov_y_deg: 75.0}
