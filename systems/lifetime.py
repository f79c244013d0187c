"""Freeing a diagram's Python LeafSystems once its episode is over (pydrake 1.51.1, CPython 3.11).

Measured here (tests/systems/test_lifetime.py): the garbage collector never frees an instance of
a Python subclass of `LeafSystem` that is part of a reference cycle; a plain `LeafSystem()` in
the same cycle, or a `DiagramBuilder`, is freed. The cause is below pydrake's Python code: the
traversal of such an instance visits its `__dict__` twice (`gc.get_referents` lists the same dict
twice: CPython 3.11 visits a subclass's managed dict, and pybind11's traverse of the base visits
it again, pybind/pybind11#4092), which corrupts the collector's count, so it takes the cycle for
one referenced from outside. (Drake 1.51.1's own `event_gc_test.py` fails 2 of 3 cases here.)
pydrake builds such cycles on purpose and leaves them to the collector (its `ref_cycle` call
policy, RobotLocomotion/drake#22515): `AddSystem` links builder and system, every port a system
returns links port and system, every event callback is linked to its system (a bound method
closes the loop). So each episode's whole diagram (plant, scene graph, renderer, meshes: 10 MB
built, ~16 MB after an episode) stayed in the process for good.

Two things break the cycles:

- `weak_method(self._calc)` for output-port calculations: pydrake 1.51 keeps those callables in a
  C++ `std::function` (fixed upstream in drake 1.56, #24852), a strong reference to `self` that
  no Python code can drop; a weak one leaves the system's lifetime to its diagram.
- `release_python_systems(diagram)` after the episode: it empties the instance dict of every
  Python-defined system it reaches through pydrake's ref-cycle links, which drops the links and
  bound methods that close the cycles, and drops the links of the rest (builder, ports); reference
  counting then frees diagram and systems as soon as the caller lets go of them, with no
  collector pass.
"""

from __future__ import annotations

import sys
import weakref

from pydrake.systems.framework import LeafSystem

# Where pydrake's ref_cycle/ref-link bookkeeping keeps an object's peers (common/ref_cycle_pybind.cc).
_PEERS = "_pydrake_internal_ref_cycle_peers"


def weak_method(method):
    """`method` (a bound method) as a callable that does not keep its object alive.

    For `DeclareVectorOutputPort`/`DeclareAbstractOutputPort` calcs (module docstring). The
    system outlives every call: its diagram keeps it alive while anything can evaluate its ports.
    """
    ref = weakref.WeakMethod(method)

    def call(*args):
        return ref()(*args)

    return call


def _python_defined(system) -> bool:
    """A LeafSystem whose class is written in Python (not one of pydrake's compiled classes)."""
    module = sys.modules.get(type(system).__module__)
    return isinstance(system, LeafSystem) and str(getattr(module, "__file__", "")).endswith(".py")


def release_python_systems(diagram) -> int:
    """Breaks the reference cycles that keep `diagram` and its Python systems alive; returns how
    many Python systems it released.

    Call it when nothing will run the diagram again (a Simulator or Context of it must not be
    used afterwards): the released systems lose their attributes. Walks pydrake's ref-cycle links
    from the diagram (builder, systems, ports), so it finds systems nested in subdiagrams too.
    """
    seen: dict[int, object] = {}
    stack = [diagram]
    while stack:
        obj = stack.pop()
        if id(obj) not in seen:
            seen[id(obj)] = obj
            stack.extend(getattr(obj, "__dict__", {}).get(_PEERS, ()))
    released = 0
    for obj in seen.values():
        if _python_defined(obj):
            obj.__dict__.clear()
            released += 1
        elif _PEERS in getattr(obj, "__dict__", {}):
            # The diagram, its builder, ports, contexts: their cycles are collectable, but only
            # when the collector runs; dropping the links frees them as soon as they go out of use.
            del obj.__dict__[_PEERS]
    return released
