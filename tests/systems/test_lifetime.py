"""Each episode's diagram and Python systems are freed (issue #38: flat worker memory).

Built from the project's own systems: a Ruckig interpolator feeding a policy adapter, simulated a
little, then dropped. Without `release_python_systems` they stay alive after a full collection
(pydrake 1.51.1's reference cycles through Python LeafSystems; systems/lifetime.py); with it they
are gone at once.
"""

import gc
import weakref

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from divla_drake.systems.commanded_action import CommandedActionSystem
from divla_drake.systems.lifetime import release_python_systems, weak_method
from divla_drake.systems.ruckig_interpolator import RuckigInterpolator

N = 3


def _episode(release: bool) -> dict:
    """Builds and runs a tiny diagram; returns weak references to its parts, all else dropped."""
    builder = DiagramBuilder()
    interp = builder.AddNamedSystem("interp", RuckigInterpolator(
        q_lower=-np.ones(N), q_upper=np.ones(N), v_max=np.ones(N), a_max=np.full(N, 10.0),
        j_max=np.full(N, 100.0)))
    policy = builder.AddNamedSystem("policy", CommandedActionSystem(
        camera_names=[], state_dim=2 * N, action_lower=-np.ones(N), action_upper=np.ones(N),
        initial_action=np.zeros(N), period=0.1, start_time=0.0))
    builder.Connect(policy.GetOutputPort("action"), interp.GetInputPort("target"))
    builder.Connect(interp.GetOutputPort("desired_state"), policy.GetInputPort("joint_state"))
    builder.ExportInput(policy.GetInputPort("commanded_action"), "commanded_action")
    builder.ExportInput(policy.GetInputPort("instruction"), "instruction")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.GetInputPort("commanded_action").FixValue(context, np.full(N, 0.5))
    diagram.GetInputPort("instruction").FixValue(context, "go")
    interp.set_initial_position(interp.GetMyMutableContextFromRoot(context), np.zeros(N))
    simulator.AdvanceTo(0.5)
    # It ran: the interpolator moved toward the commanded 0.5.
    assert interp.GetOutputPort("desired_state").Eval(interp.GetMyContextFromRoot(context))[0] > 0.0
    refs = {"diagram": weakref.ref(diagram), "interpolator": weakref.ref(interp), "policy": weakref.ref(policy)}
    if release:
        assert release_python_systems(diagram) == 2
    return refs


def test_release_frees_the_diagram_and_its_python_systems_without_a_collection():
    was_enabled = gc.isenabled()
    gc.disable()  # freed by reference counting alone, as soon as the episode lets go
    try:
        refs = _episode(release=True)
        assert {name: ref() is None for name, ref in refs.items()} == dict.fromkeys(refs, True)
    finally:
        if was_enabled:
            gc.enable()


def test_without_release_the_diagram_outlives_a_full_collection():
    """The leak the release fixes (if this fails, pydrake frees such diagrams itself now and the
    release is merely harmless: see systems/lifetime.py)."""
    refs = _episode(release=False)
    gc.collect()
    assert refs["diagram"]() is not None and refs["policy"]() is not None, (
        "pydrake now frees diagrams of Python systems by itself: release_python_systems is no longer "
        "needed (keep it or drop it, and update systems/lifetime.py and this test)")


def test_weak_method_calls_through_and_does_not_keep_its_object_alive():
    class Box:
        def value(self, x):
            return 2 * x

    box = Box()
    call = weak_method(box.value)
    assert call(21) == 42
    ref = weakref.ref(box)
    del box
    assert ref() is None  # no collection needed: the callable holds no strong reference
