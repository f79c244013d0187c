"""divla_drake/policies/: the adapter table picks each policy's LeafSystem, and the run-time side
loads neither torch (for the expert) nor a training module (for the shipped default)."""

import subprocess
import sys

import numpy as np
import pytest

from divla_drake.policies.adapters import make_policy_system
from divla_drake.station import action_limits, home_action
from divla_drake.systems.divla_policy_system import DiVLAPolicySystem
from divla_drake.systems.policy_system import PolicySystem
from divla_drake.systems.privileged_policy_system import PrivilegedPolicySystem


def _common(cameras=("front", "side", "wrist")):
    lower, upper = action_limits()
    return dict(camera_names=list(cameras), state_dim=16, action_lower=lower, action_upper=upper,
                initial_action=home_action(), period=0.1)


class _Infer:
    n_action_steps = 3

    def reset(self, seed):
        pass

    def infer(self, obs):
        return {"reasoning": "", "actions": np.tile(obs["state"], (4, 1))}


class _Poses(_Infer):
    observes_object_poses = True


def test_each_kind_of_policy_gets_its_adapter(tmp_path):
    from divla_drake.models.divla.policy import DiVLAPolicy
    from divla_drake.models.divla.testing import make_untrained_checkpoint

    plain = make_policy_system(_Infer(), bodies=[], n_action_steps=None, **_common())
    assert type(plain) is PolicySystem and plain.policy.n_action_steps == 3
    poses = make_policy_system(_Poses(), bodies=[], n_action_steps=2, **_common())
    assert isinstance(poses, PrivilegedPolicySystem) and poses.HasInputPort("body_poses")
    assert make_policy_system(plain, bodies=[], n_action_steps=None, **_common()) is plain
    make_untrained_checkpoint(tmp_path / "ckpt")
    divla = make_policy_system(DiVLAPolicy.from_checkpoint(tmp_path / "ckpt"), bodies=[], n_action_steps=None,
                               **_common())
    assert isinstance(divla, DiVLAPolicySystem)
    with pytest.raises(TypeError, match="infer"):
        make_policy_system(object(), bodies=[], n_action_steps=None, **_common())


def _modules_after(code: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.split()


def test_an_expert_station_imports_no_torch():
    loaded = _modules_after(
        "import sys\n"
        "from divla_drake.scenario import load_scenario\n"
        "from divla_drake.station import make_station\n"
        "from divla_drake.tasks import get_task\n"
        "s = load_scenario('sorting').replace(setting='seen')\n"
        "make_station(s, get_task('sorting').sample_layout(s, 0), 'expert')\n"
        "print(*sys.modules)\n")
    assert "torch" not in loaded


def test_the_shipped_default_loads_no_training_module():
    from divla_drake.eval import SORTING_CHECKPOINT

    loaded = _modules_after(
        "import sys\n"
        "import divla_drake.episode, divla_drake.eval, divla_drake.station\n"
        "from divla_drake.policies.resolve import resolve_policy\n"
        f"resolve_policy({str(SORTING_CHECKPOINT)!r})\n"
        "print(*sys.modules)\n")
    training = ("train", "privileged", "localizer", "pretrain_vision", "collect", "training", "data")
    assert not [m for m in loaded if m.split(".")[:2] in [["divla_drake", t] for t in training]]
