"""A two-stage camera policy: the heatmap localizer (divla_drake/perception/localizer.py) feeding
the slot policy (divla_drake/policies/slot_policy.py) the poses it estimates from the views.

Not DiVLA on pixels. The slot policy sorts from the objects' true poses; this replaces those
poses by estimates from the camera views, so the pair is a policy that sees what DiVLA sees (the
views and the joint state) and tells how far a perception stage good to a few millimetres gets.
"""

from __future__ import annotations

import copy
from collections import Counter

import numpy as np

from divla_drake.perception.localizer import Localizer

DUPLICATE_RADIUS = 0.03  # m: two identities found closer than this are one object seen twice


class LocalizedPolicy:
    """The privileged policy fed by a localizer instead of the plant: an ``infer(obs)`` policy on
    the views and the joint state alone (a plain PolicySystem renders the cameras for it).

    With ``track`` (the default) it keeps what a scene cannot change between queries: objects do
    not appear or vanish, so an identity counts as in the scene while more than half of this
    episode's queries found it (one view's false detection, in ~3% of the views of an absent
    identity on held-out episodes, would otherwise show the policy a phantom in a quarter of the
    frames), one hidden for a query (the arm in front of it) stays where it was last seen, and two
    identities found within DUPLICATE_RADIUS of each other are one object.
    """

    observes_object_poses = False

    def __init__(self, policy, localizer: Localizer, *, track: bool = True):
        unknown = sorted(set(policy.model.config.identities) - set(localizer.identities))
        if unknown:
            raise ValueError(f"the localizer does not know the identities {unknown} the policy observes; "
                             "train it on the policy's data")
        self.policy, self.localizer, self.track = policy, localizer, track
        self.reset(0)

    @property
    def n_action_steps(self) -> int:
        return self.policy.n_action_steps

    def fork(self) -> LocalizedPolicy:
        """The same networks with episode state of its own (a policy server gives each connection
        one): the tracks, the slot policy's generator, and the calibration `use_cameras` sets."""
        # A shallow copy of the localizer: use_cameras and each query rebind its per-query fields.
        return LocalizedPolicy(self.policy.fork(), copy.copy(self.localizer), track=self.track)

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self.last_poses: dict[str, np.ndarray] = {}  # what the policy saw at the last query
        self.detected: dict[str, np.ndarray] = {}  # what the localizer found at the last query
        self._found: Counter[str] = Counter()  # queries that found each identity
        self._queries = 0
        self._memory: dict[str, np.ndarray] = {}

    def use_cameras(self, cameras) -> None:
        """The station's camera specs (divla_drake.episode passes them before each episode)."""
        self.localizer.use_cameras(cameras)

    def infer(self, obs: dict) -> dict:
        found = self.localizer(obs["images"], np.asarray(obs["state"], float)[:8])
        if self.track:
            # One object found as two identities (the white glove also as the white lamb): the one
            # this episode has found more often, then the surer one, explains the other away.
            conf = getattr(self.localizer, "confidence", {})
            self.detected = {}
            for k in sorted(found, key=lambda k: (-self._found[k], -conf.get(k, 0.0), k)):
                if all(np.linalg.norm(found[k][:3, 3] - X[:3, 3]) > DUPLICATE_RADIUS for X in self.detected.values()):
                    self.detected[k] = found[k]
            self._queries += 1
            for name in self.detected:
                self._found[name] += 1
            self._memory.update(self.detected)
            self.last_poses = {k: X for k, X in self._memory.items() if 2 * self._found[k] > self._queries}
        else:
            self.detected, self.last_poses = found, dict(found)
        return self.policy.infer({**obs, "object_poses": self.last_poses})

