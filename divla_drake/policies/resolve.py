"""Resolving a --policy spec into a run-time policy: "expert", a policy server, or a checkpoint.

A checkpoint is a DiVLA one (models/divla/policy.py), a privileged-format slot policy
(divla_drake/policies/slot_policy.py; options as a query string), or a pipeline directory that
pairs a slot policy with the camera localizer it sees through (divla_drake/policies/localized.py).
Each is loaded once per process (the loaders are cached): workers reuse the network across their
episodes.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from divla_drake.perception.localizer import Localizer
from divla_drake.policies.localized import LocalizedPolicy
from divla_drake.policies.slot_policy import PrivilegedPolicy


class PolicyLoadError(ValueError):
    """A policy argument that is neither 'expert' nor a loadable checkpoint."""


@lru_cache(maxsize=4)
def _load_checkpoint_policy(path: str):
    # One load per process: workers reuse the network across their episodes.
    from divla_drake.models.divla.policy import DiVLAPolicy

    return DiVLAPolicy.from_checkpoint(path)


@lru_cache(maxsize=4)
def _load_privileged_policy(path: str, position_noise: float = 0.0, yaw_noise: float = 0.0,
                            localizer: str | None = None, track: float = 1.0, hold: float = 1.0,
                            encoder: str | None = None, ddim_steps: float | None = None):
    policy = PrivilegedPolicy.from_checkpoint(path, position_noise=position_noise, yaw_noise=yaw_noise,
                                              hold=hold, ddim_steps=ddim_steps)
    if policy.model.config.image_tokens is not None or encoder is not None:
        return _pixel_policy(path, policy, encoder, localizer, position_noise or yaw_noise)
    if localizer is None:
        if track != 1.0:
            raise ValueError("track applies to a localizer's estimates: pass localizer=LOC with it")
        return policy
    if position_noise or yaw_noise:
        raise ValueError("position_noise and yaw_noise simulate perception; with a localizer the "
                         "perception is real: pass one or the other")
    if not Path(localizer).exists():
        raise ValueError(f"localizer {localizer!r} does not exist; train one with python -m divla_drake.localizer")
    try:
        loaded = Localizer.load(localizer)
    except Exception as e:  # noqa: BLE001 - a cut or corrupt localizer.pt fails in torch.load's own way
        from divla_drake.models.common.checkpoint_files import one_line

        raise ValueError(f"localizer {localizer!r} is unreadable or damaged ({one_line(e)}); copy it "
                         f"again or retrain it with python -m divla_drake.localizer") from None
    return LocalizedPolicy(policy, loaded, track=bool(track))


def _pixel_policy(path: str, policy, encoder: str | None, localizer: str | None, noise: float):
    """The pixel DiVLA (divla_drake/policies/pixel.py): its checkpoint behind its frozen encoder."""
    from divla_drake.perception.category_encoder import FrozenEncoder
    from divla_drake.policies.pixel import PixelPolicy

    if policy.model.config.image_tokens is None:
        raise ValueError("encoder= applies to a checkpoint trained on image tokens (--tokens); this one "
                         "reads object slots: pass localizer=LOC instead")
    if encoder is None:
        raise ValueError(f"{path} reads image tokens: pass its encoder, PATH?encoder=DIR, or a pipeline "
                         f"directory naming both")
    if localizer is not None or noise:
        raise ValueError("a pixel DiVLA sees through its encoder only: localizer, position_noise and "
                         "yaw_noise do not apply")
    return PixelPolicy(policy, FrozenEncoder.load(encoder))


# Options a checkpoint path takes as a query string ("ckpt/x?position_noise=0.02"), per kind;
# all are numbers but the localizer and the encoder, paths.
PRIVILEGED_OPTIONS = ("position_noise", "yaw_noise", "localizer", "track", "hold", "encoder", "ddim_steps")
PATH_OPTIONS = ("localizer", "encoder")


# A directory that pairs a privileged-format policy with the localizer it was evaluated behind, so
# one path names a camera-only policy (the shipped sorting default): {"policy": DIR, "localizer": DIR},
# both relative to the file. Options given with the path override the pairing's.
PIPELINE_FILE = "pipeline.json"


def read_pipeline(path: Path, options: dict) -> tuple[Path, dict]:
    """The (policy directory, options) a pipeline directory names; given options override its own."""
    file = path / PIPELINE_FILE
    try:
        spec = json.loads(file.read_text())
        # A slot policy behind a localizer, or the pixel DiVLA behind its encoder.
        stage = "encoder" if "encoder" in spec else "localizer"
        policy, front = path / spec["policy"], path / spec[stage]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise PolicyLoadError(f"{file} is not a policy pipeline ({e}); it holds "
                              '{"policy": "DIR", "localizer": "DIR"} or {"policy": "DIR", "encoder": "DIR"}, '
                              "relative to it") from None
    for part in (policy, front):
        if not part.exists():
            raise PolicyLoadError(f"{file} names {part}, which does not exist")
    simulated = sorted({"position_noise", "yaw_noise"} & set(options))
    if simulated:
        raise PolicyLoadError(f"{path} sees through its {stage}; {', '.join(simulated)} simulate perception "
                              f"on the true poses: pass them to its policy alone, {policy}?{simulated[0]}=...")
    return policy, {stage: str(front.resolve()), **options}


def _split_options(spec: str) -> tuple[str, dict[str, float]]:
    """'PATH?key=value&...' -> (PATH, {key: float}); a path that exists as given has no options."""
    from urllib.parse import parse_qsl

    if "?" not in spec or Path(spec).exists():
        return spec, {}
    path, query = spec.rsplit("?", 1)
    options = {}
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
        if key not in PRIVILEGED_OPTIONS:
            raise PolicyLoadError(f"unknown policy option {key!r} in {spec!r}; a privileged checkpoint "
                                  f"takes {', '.join(PRIVILEGED_OPTIONS)} (e.g. {path}?position_noise=0.02)")
        if key in PATH_OPTIONS:
            options[key] = str(Path(value).resolve())  # resolved: one cache entry per checkpoint
            continue
        try:
            options[key] = float(value)
        except ValueError:
            raise PolicyLoadError(f"policy option {key}={value!r} in {spec!r} is not a number") from None
    return path, options


def resolve_policy(spec: str):
    """Turns a --policy value into what `make_sorting_diagram` takes.

    'expert' stays a string (the diagram builds the expert); 'ws://HOST:PORT[?timeout_s=N]'
    becomes a `RemotePolicy` client of `python -m divla_drake.serve` (it connects on first
    use), 'openpi://HOST:PORT[?timeout_s=N&n_action_steps=K]' an `OpenPIPolicy` client of an
    openpi-style server (`serve --protocol openpi`, or openpi's own); a path loads a DiVLA checkpoint (or a privileged-policy one, divla_drake/privileged.py,
    which takes ``PATH?position_noise=SIGMA&yaw_noise=SIGMA``: a perception error of SIGMA m per
    axis, and of SIGMA rad about the vertical, fixed per object and episode, on the object poses it
    sees; or ``PATH?localizer=LOC``: the poses estimated from the camera views by the localizer
    LOC, divla_drake/localizer.py, instead of the true ones, kept across queries unless
    ``&track=0``; ``&ddim_steps=K`` samples the chunk in K DDIM steps instead of the trained
    count, trading the decoder's time against its outputs). Anything else (an object with ``infer(obs)``, built in
    a notebook or a test) is passed on as it is.
    """
    if not isinstance(spec, (str, Path)):
        return spec
    spec = str(spec)
    if spec == "expert":
        return "expert"
    if spec.startswith(("ws://", "wss://", "openpi://")):
        try:
            if spec.startswith("openpi://"):
                from divla_drake.systems.openpi_protocol import shared_client
            else:
                from divla_drake.systems.remote_policy import shared_client

            return shared_client(spec)
        except (ValueError, ImportError) as e:
            raise PolicyLoadError(str(e)) from None
    spec, options = _split_options(spec)
    path = Path(spec)
    if not path.exists():
        raise PolicyLoadError(f"policy checkpoint {spec!r} does not exist; pass --policy expert or "
                              f"the directory of a trained checkpoint")
    if (path / PIPELINE_FILE).is_file():
        path, options = read_pipeline(path, options)
    from divla_drake.models.baselines.checkpoint import is_privileged_checkpoint

    if is_privileged_checkpoint(path):
        try:
            return _load_privileged_policy(str(path.resolve()), **options)
        except (ValueError, KeyError, OSError) as e:  # CheckpointError is both
            raise PolicyLoadError(f"{spec}: {_message(e)}") from None
    if options:
        raise PolicyLoadError(f"{spec} is a DiVLA checkpoint; the options {sorted(options)} apply to "
                              f"privileged checkpoints (python -m divla_drake.privileged) only")
    try:
        return _load_checkpoint_policy(str(path.resolve()))
    except (ValueError, KeyError, OSError) as e:  # CheckpointError, ConfigError, missing statistics
        raise PolicyLoadError(f"cannot load policy checkpoint {spec!r}: {_message(e)}") from None


def _message(e: BaseException) -> str:
    """One line: a KeyError's str() is the repr of its argument, with quotes."""
    from divla_drake.models.common.checkpoint_files import one_line

    text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
    return " ".join(str(text).split()) or one_line(e)

