# Named bussing scenarios (BussingScenario in divla_drake/tasks/bussing.py): the bimanual ALOHA
# station (robot: aloha, a 14-D action) of paper §4.7.
bussing:
  task: bussing
  setting: seen
  robot: aloha
  aloha_base_x: 0.40
  instruction: Put the tableware on the panel and throw the trash into the bin
  # gym-aloha's high camera over the table, and one camera on each wrist ("instance/body").
  cameras:
    - {name: high, parent: world, xyz: [0.0, 0.05, 0.85], look_at: [0.0, 0.5, 0.0], fov_y_deg: 60.0}
    - {name: left_wrist, parent: aloha_left/gripper_link, xyz: [-0.1, 0.0, 0.16], rpy_deg: [-120.96, 0.0, -90.0], fov_y_deg: 70.0}
    - {name: right_wrist, parent: aloha_right/gripper_link, xyz: [-0.1, 0.0, 0.16], rpy_deg: [-120.96, 0.0, -90.0], fov_y_deg: 70.0}
  # --camera-shift: the high camera from the side (paper Table 7).
  shifted_cameras:
    - {name: high, parent: world, xyz: [0.45, 0.0, 0.8], look_at: [0.0, 0.5, 0.0], fov_y_deg: 60.0}
  # --visual distractors: beyond the arms' far side (visual only).
  visual:
    distractor_area_x: [-0.2, 0.2]
    distractor_area_y: [0.78, 0.95]
