"""What Foxglove's 3D panel reads from a recorded MCAP: the real sorting station, 0.3 s recorded,
decoded with the generic mcap reader (no project code on the reading side)."""

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from pydrake.geometry import Role
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.analysis import Simulator

from divla_drake.foxglove_scene import _mesh_parts, body_frame_names
from divla_drake.perception.camera import camera_pose
from divla_drake.scenario import load_scenario
from divla_drake.station import make_station
from divla_drake.systems.mcap_recorder import McapRecorder, TfFrame, read_episode
from divla_drake.tasks import get_task

EPOCH_2020_NS = 1_577_836_800 * 10**9
START_NS = 1_766_000_000 * 10**9  # a fixed episode start, so the test does not read the clock


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    scenario = load_scenario("sorting").replace(setting="seen")
    station = make_station(scenario, get_task("sorting").sample_layout(scenario, 1), "expert",
                           record=True)
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize(context)
    plant_ctx = station.plant.GetMyContextFromRoot(context)
    X_W0 = {int(b): station.plant.EvalBodyPoseInWorld(plant_ctx, station.plant.get_body(BodyIndex(b)))
            for b in range(station.plant.num_bodies())}
    path = tmp_path_factory.mktemp("foxglove") / "episode.mcap"
    station.recorder.open(path, start_time_ns=START_NS)
    simulator.AdvanceTo(0.25)
    station.recorder.close()
    by_topic = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        log_times = [message.log_time for _, _, message in reader.iter_messages()]
        protobuf = [c.topic for c in reader.get_summary().channels.values()
                    if c.message_encoding == "protobuf"]
        for _, channel, _, decoded in reader.iter_decoded_messages(topics=protobuf, log_time_order=True):
            by_topic.setdefault(channel.topic, []).append(decoded)
    return station, by_topic, np.array(log_times), X_W0, path


def tf_tree(by_topic) -> dict[str, tuple[str, RigidTransform]]:
    """child -> (parent, X_parent_child) from the first message of each FrameTransforms topic."""
    tree = {}
    for topic in ("/tf", "/objects/poses"):
        for tf in by_topic[topic][0].transforms:
            q, p = tf.rotation, tf.translation
            X = RigidTransform(RotationMatrix(_quaternion(q)), [p.x, p.y, p.z])
            tree[tf.child_frame_id] = (tf.parent_frame_id, X)
    return tree


def _quaternion(q):
    from pydrake.common.eigen_geometry import Quaternion

    return Quaternion(q.w, q.x, q.y, q.z)


def world_pose(tree, frame: str) -> RigidTransform:
    X, seen = RigidTransform(), set()
    while frame != "world":
        assert frame not in seen, f"cycle through {frame}"
        seen.add(frame)
        parent, X_PF = tree[frame]
        X, frame = X_PF @ X, parent
    return X


def test_every_link_and_camera_is_in_a_tree_rooted_at_world(recorded):
    station, by_topic, _, X_W0, _ = recorded
    tree = tf_tree(by_topic)
    plant = station.plant
    names = body_frame_names(plant)
    links = [names[int(b)] for b in plant.GetBodyIndices(station.panda)]
    cameras = [c.name for c in station.scenario.cameras]
    assert set(links + cameras) <= set(tree)
    assert set(station.recorder.object_names) <= set(tree)
    for frame in tree:
        world_pose(tree, frame)  # raises on a frame whose chain does not reach the world
    assert tree["panda_link1"][0] == "panda_link0"  # the kinematic tree, not a star
    for link in links:  # chained /tf == the plant's pose at t = 0
        X = world_pose(tree, link)
        expected = X_W0[int(plant.GetBodyByName(link).index())]
        np.testing.assert_allclose(X.GetAsMatrix4(), expected.GetAsMatrix4(), atol=1e-9)
    for spec in station.scenario.cameras:
        X_WP = X_W0[0] if spec.parent == "world" else X_W0[int(plant.GetBodyByName(spec.parent).index())]
        X_WC = world_pose(tree, spec.name)
        np.testing.assert_allclose(X_WC.GetAsMatrix4(), (X_WP @ camera_pose(spec)).GetAsMatrix4(), atol=1e-9)
        if spec.parent == "world":  # the optical frame Foxglove projects with: +z looks at the target
            view = np.subtract(spec.look_at, spec.xyz)
            np.testing.assert_allclose(X_WC.rotation().matrix()[:, 2], view / np.linalg.norm(view), atol=1e-9)
    # Images name their camera's frame, so Foxglove can project them into the scene.
    assert {m.frame_id for m in by_topic["/camera/front/image"]} == {"front"}


def test_one_calibration_per_camera_with_the_rendered_intrinsics(recorded):
    station, by_topic, _, _, _ = recorded
    for spec in station.scenario.cameras:
        calibrations = by_topic[f"/camera/{spec.name}/calibration"]
        assert len(calibrations) == len(by_topic[f"/camera/{spec.name}/image"])
        c = calibrations[0]
        f = spec.height / 2 / np.tan(np.deg2rad(spec.fov_y_deg) / 2)  # square pixels: fx = fy
        assert (c.frame_id, c.width, c.height) == (spec.name, spec.width, spec.height)
        np.testing.assert_allclose(c.K, [f, 0, spec.width / 2 - 0.5, 0, f, spec.height / 2 - 0.5, 0, 0, 1])
        np.testing.assert_allclose(np.reshape(c.P, (3, 4))[:, :3], np.reshape(c.K, (3, 3)))


def test_scene_holds_table_box_objects_and_robot(recorded):
    station, by_topic, _, _, _ = recorded
    (update,) = by_topic["/scene"]
    entities = {e.id: e for e in update.entities}
    tree = tf_tree(by_topic)
    assert all(e.frame_locked and (e.frame_id == "world" or e.frame_id in tree) for e in entities.values())
    # The world body carries the table and the sorting box's floor and walls.
    world_boxes = station.scene_graph.model_inspector().GetGeometries(
        station.plant.GetBodyFrameIdOrThrow(BodyIndex(0)), Role.kIllustration)
    assert len(entities["world"].cubes) == len(world_boxes) >= 5
    table = max(entities["world"].cubes, key=lambda c: c.size.x * c.size.y)
    assert table.size.x > 0.5 and table.size.y > 0.5
    for name in station.recorder.object_names:
        e = entities[name]
        assert len(e.cubes) + len(e.spheres) + len(e.cylinders) + len(e.triangles) > 0, name
    hand = entities["panda_hand"].triangles
    assert hand and all(len(t.indices) % 3 == 0 and max(t.indices) < len(t.points) for t in hand)


def test_log_times_are_on_a_real_clock_and_readers_see_sim_time(recorded):
    _, _, log_times, _, path = recorded
    assert log_times.min() == START_NS >= EPOCH_2020_NS
    assert log_times.max() - START_NS == pytest.approx(0.25e9, abs=0.011e9)
    episode = read_episode(path, images=False)
    assert episode["metadata"]["recorder"]["log_time_offset_ns"] == START_NS
    np.testing.assert_allclose(episode["images"]["front"]["t"][:3], [0.0, 0.1, 0.2])
    assert episode["joint_state"]["t"][0] == 0.0


def test_panda_visual_meshes_stand_where_their_collision_hulls_are(recorded):
    """The glTF visuals are y-up on disk: wrongly turned, they would lie 90 deg off their hulls."""
    station = recorded[0]
    inspector = station.scene_graph.model_inspector()
    for link in ("panda_link2", "panda_link4", "panda_hand"):
        frame = station.plant.GetBodyFrameIdOrThrow(station.plant.GetBodyByName(link).index())
        centres = {}
        for role in (Role.kIllustration, Role.kProximity):
            g = inspector.GetGeometries(frame, role)[0]
            shape = inspector.GetShape(g)
            points = np.vstack([v for v, _, _ in _mesh_parts(str(shape.source().path()))])
            points = inspector.GetPoseInFrame(g).multiply(points.T * np.c_[shape.scale3()]).T
            centres[role] = (points.min(0) + points.max(0)) / 2
        np.testing.assert_allclose(centres[Role.kIllustration], centres[Role.kProximity], atol=0.02)


def test_a_frame_off_the_tree_is_refused():
    kw = dict(camera_names=[], joint_names=["j"], action_dim=1, object_names=["cube"])
    with pytest.raises(ValueError, match="'hand': its parent chain reaches 'arm'"):
        McapRecorder(frames=[TfFrame("hand", "arm", 2)], **kw)
    with pytest.raises(ValueError, match="cycle"):
        McapRecorder(frames=[TfFrame("a", "b", 1), TfFrame("b", "a", 2)], **kw)
    with pytest.raises(ValueError, match="unique"):
        McapRecorder(frames=[TfFrame("cube", "world", 1)], **kw)
    with pytest.raises(ValueError, match="not cameras"):
        McapRecorder(calibrations={"front": None}, **kw)
