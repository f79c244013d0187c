"""The VQA probe (paper §4.9, Table 9): does the policy's language model still answer questions?

``python -m divla_drake.eval vqa --policy CKPT`` renders sorting-station scenes (the robot's own
cameras, at the home pose), asks the policy a question in place of the instruction and scores the
generated text against the simulator's ground truth:

* ``object``: "What is the object?" on a scene with one object. Correct when the first object
  the answer names is of the object's category (a "bunny" is a stuffed toy).
* ``color``: "What is the object's color?" on the same scene. Correct when the first colour word
  of the answer is the object's colour.
* ``describe``: "Describe the scene." on a scene with two objects, side by side or one on top of
  the other. Scored twice: ``describe_objects`` (the categories named are exactly those on the
  table; places such as "the toy car sector" do not count as objects) and ``describe_relations``
  (every true relation is stated, none is wrong). Left and right are as seen by the ``front``
  camera; "on top of" holds for the stacked pair.

The answer is whatever the policy's ``infer(obs)`` returns as ``reasoning`` for that question:
for DiVLA, the greedy output of the reasoning generator. No answer is ever edited. The probe is
zero-shot, as in the paper: collection adds no question-answer pairs.

Outputs in ``--out``: ``answers.jsonl`` (one record per question, written as it is answered),
``summary.json``, ``examples.md`` (the Table 9 layout: image, question, answer, correct) and
``images/`` (the three views of each scene side by side).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from divla_drake.objects import BY_NAME, CATEGORIES, CATEGORY_NAMES, LIBRARY, ObjectSpec
from divla_drake.results import wilson_interval

QUESTIONS = {"object": "What is the object?", "color": "What is the object's color?",
             "describe": "Describe the scene."}
SCORES = ("object", "color", "describe_objects", "describe_relations")
RELATIONS = ("left of", "right of", "on top of")

# Nouns that name an object, longest first when matched; built from the library's display names
# (the colour word dropped), the category names and common synonyms.
_SYNONYMS = {"car": "toy_car", "truck": "toy_car", "glove": "knit_glove", "mitten": "knit_glove",
             "bear": "stuffed_toy", "teddy": "stuffed_toy", "rabbit": "stuffed_toy",
             "plush": "stuffed_toy", "key": "hex_key", "allen key": "hex_key", "wrench": "hex_key"}
_COLOR_WORDS = {"red": "red", "blue": "blue", "yellow": "yellow", "white": "white", "grey": "grey",
                "gray": "grey", "brown": "brown", "pink": "pink", "silver": "silver", "black": "black",
                "dark": "black", "green": "green", "orange": "orange", "purple": "purple"}
_PLACE_WORDS = ("sector", "area", "region", "corner", "bin", "box")


def _noun_table() -> dict[str, str]:
    nouns = dict(_SYNONYMS)
    for cat, name in CATEGORY_NAMES.items():
        nouns[name] = cat
    for spec in LIBRARY:
        words = spec.display.split()
        if words[0] in _COLOR_WORDS:
            words = words[1:]
        nouns[" ".join(words)] = spec.category
        nouns[words[-1]] = nouns.get(words[-1], spec.category)
    return nouns


NOUNS = _noun_table()
_NOUN_RE = re.compile(r"\b(" + "|".join(sorted(map(re.escape, NOUNS), key=len, reverse=True)) + r")\b")
_COLOR_RE = re.compile(r"\b(" + "|".join(_COLOR_WORDS) + r")\b")
_REL_RE = re.compile(r"\b(left of|right of|on top of|on)\b")


@dataclass(frozen=True)
class Mention:
    """An object named in an answer: its category, colour word (if any) and character span."""

    category: str
    color: str | None
    start: int
    end: int
    is_place: bool = False  # "the toy car sector": a place, not an object on the table


def mentions(text: str) -> list[Mention]:
    """The object phrases of ``text`` in order, e.g. "the red toy car" -> (toy_car, red)."""
    text = text.lower()
    out = []
    for m in _NOUN_RE.finditer(text):
        before = text[max(0, m.start() - 24):m.start()].split()
        color = _COLOR_WORDS.get(before[-1]) if before else None
        after = text[m.end():m.end() + 12].split()
        place = bool(after) and after[0].strip(".,") in _PLACE_WORDS
        out.append(Mention(NOUNS[m.group(1)], color, m.start(), m.end(), place))
    return out


def score_object(answer: str, spec: ObjectSpec) -> bool:
    named = [m for m in mentions(answer) if not m.is_place]
    return bool(named) and named[0].category == spec.category


def score_color(answer: str, spec: ObjectSpec) -> bool:
    m = _COLOR_RE.search(answer.lower())
    return m is not None and _COLOR_WORDS[m.group(1)] == spec.color


def stated_relations(answer: str, specs: list[ObjectSpec]) -> list[tuple[int, str, int]]:
    """Relations "A <rel> B" between consecutive object mentions, as (index, rel, index) into
    ``specs``; a mention resolves to the scene object of its category (and colour, if that
    breaks a tie). Mentions that match no scene object are skipped."""
    text = answer.lower()
    named = [m for m in mentions(text) if not m.is_place]
    out = []
    for a, b in zip(named, named[1:]):
        rel = _REL_RE.findall(text[a.end:b.start])
        ia, ib = _resolve(a, specs), _resolve(b, specs)
        if rel and ia is not None and ib is not None and ia != ib:
            out.append((ia, "on top of" if rel[-1] == "on" else rel[-1], ib))
    return out


def _resolve(m: Mention, specs: list[ObjectSpec]) -> int | None:
    hits = [i for i, s in enumerate(specs) if s.category == m.category]
    if len(hits) > 1 and m.color is not None:
        hits = [i for i in hits if specs[i].color == m.color] or hits
    return hits[0] if hits else None


def _canonical(rel: tuple[int, str, int]) -> tuple[int, str, int]:
    a, r, b = rel
    return (b, "left of", a) if r == "right of" else (a, r, b)


def score_describe(answer: str, specs: list[ObjectSpec], relations: list[tuple[int, str, int]]) -> dict:
    """``objects``: the named categories equal the scene's; ``relations``: every true relation
    stated and no false one (A right of B is B left of A)."""
    named = {m.category for m in mentions(answer) if not m.is_place}
    truth = {_canonical(r) for r in relations}
    stated = {_canonical(r) for r in stated_relations(answer, specs)}
    return {"objects": named == {s.category for s in specs},
            "relations": bool(truth) and stated == truth, "stated": sorted(stated)}


# ----------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class VQAScene:
    """One probe scene: ``kind`` "single", "pair" (side by side) or "stack"."""

    seed: int
    kind: str
    layout: object  # scene.layout.Layout
    relations: tuple[tuple[int, str, int], ...] = ()

    @property
    def specs(self) -> list[ObjectSpec]:
        return [p.spec for p in self.layout.objects]


def _camera_frame(scenario, name: str = "front"):
    from divla_drake.perception.camera import camera_pose

    (spec,) = [c for c in scenario.cameras if c.name == name]
    return camera_pose(spec)


def make_scene(scenario, seed: int, kind: str) -> VQAScene:
    """A deterministic scene of ``kind`` from ``seed`` (objects from the whole sorting library)."""
    from divla_drake.scene.fixtures import place_apart
    from divla_drake.scene.layout import Layout, PlacedObject
    from divla_drake.scene.table import TABLE_TOP_Z
    from divla_drake.tasks.base import rng_for

    kinds = ("single", "pair", "stack")
    if kind not in kinds:
        raise ValueError(f"unknown scene kind {kind!r}; one of {', '.join(kinds)}")
    rng = rng_for(seed, 31, kinds.index(kind))
    pool = list(LIBRARY)
    if kind == "single":
        spec = pool[int(rng.integers(len(pool)))]
        ((xyz, yaw),) = place_apart(rng, [spec], scenario.area_x, scenario.area_y, TABLE_TOP_Z)
        return VQAScene(seed, kind, Layout("vqa", seed, (PlacedObject(spec, f"{spec.name}_0", xyz, yaw),)))
    if kind == "stack":
        # A flat key on a car or glove: both visible, the relation unambiguous.
        lower = [s for s in pool if s.category in ("toy_car", "knit_glove")]
        upper = [s for s in pool if s.category == "hex_key" and s.name != "screwdriver"]
        a, b = lower[int(rng.integers(len(lower)))], upper[int(rng.integers(len(upper)))]
        ((xyz, yaw),) = place_apart(rng, [a], scenario.area_x, scenario.area_y, TABLE_TOP_Z)
        top = (xyz[0], xyz[1], TABLE_TOP_Z + a.height + 0.001)
        objs = (PlacedObject(a, f"{a.name}_0", xyz, yaw), PlacedObject(b, f"{b.name}_1", top, yaw + 0.4))
        return VQAScene(seed, kind, Layout("vqa", seed, objs), ((1, "on top of", 0),))
    X_CW = _camera_frame(scenario).inverse()
    cats = rng.choice(len(CATEGORIES), size=2, replace=False)  # two categories: no ambiguity
    specs = []
    for c in cats:
        cands = [s for s in pool if s.category == CATEGORIES[c]]
        specs.append(cands[int(rng.integers(len(cands)))])
    for _ in range(100):
        poses = place_apart(rng, specs, scenario.area_x, scenario.area_y, TABLE_TOP_Z, gap=0.03)
        x_img = [(X_CW @ np.asarray(p, float))[0] for p, _ in poses]
        if abs(x_img[0] - x_img[1]) > 0.06:  # clearly apart in the image, not one behind the other
            break
    objs = tuple(PlacedObject(s, f"{s.name}_{i}", xyz, yaw) for i, (s, (xyz, yaw)) in enumerate(zip(specs, poses)))
    left, right = (0, 1) if x_img[0] < x_img[1] else (1, 0)
    return VQAScene(seed, kind, Layout("vqa", seed, objs), ((left, "left of", right),))


def render(scenario, scene: VQAScene) -> dict[str, np.ndarray]:
    """The scenario's camera images (H, W, 3) uint8 of ``scene``, robot at home, no simulation."""
    from divla_drake.station import make_station

    station = make_station(scenario, scene.layout, "expert")
    try:
        context = station.diagram.CreateDefaultContext()
        station.initialize(context)
        return {c.name: np.array(station.diagram.GetOutputPort(f"{c.name}_image").Eval(context).data)[..., :3]
                for c in scenario.cameras}
    finally:
        station.release()  # a probe renders hundreds of scenes: free each (systems/lifetime.py)


# ----------------------------------------------------------------------------- the probe


def scenes_for(scenario, n: int, seed: int) -> list[tuple[VQAScene, tuple[str, ...]]]:
    """``n`` single-object scenes (object and colour questions) and ``n`` two-object scenes
    (describe; every third one stacked), seeds ``seed..seed + n - 1``."""
    out = [(make_scene(scenario, seed + i, "single"), ("object", "color")) for i in range(n)]
    out += [(make_scene(scenario, seed + i, "stack" if i % 3 == 2 else "pair"), ("describe",))
            for i in range(n)]
    return out


def probe_obs(policy, images: dict, state: np.ndarray, question: str) -> dict:
    """The query of one rendered scene: views resized to the policy's input, state, question."""
    import cv2

    size = getattr(policy, "image_size", None)
    views = {c: (cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
                 if size and im.shape[:2] != (size, size) else im) for c, im in images.items()}
    return {"images": views, "state": state, "instruction": question}


def score(kind: str, answer: str, scene: VQAScene) -> dict[str, bool]:
    if kind == "object":
        return {"object": score_object(answer, scene.specs[0])}
    if kind == "color":
        return {"color": score_color(answer, scene.specs[0])}
    d = score_describe(answer, scene.specs, list(scene.relations))
    return {"describe_objects": d["objects"], "describe_relations": d["relations"]}


def truth_text(kind: str, scene: VQAScene) -> str:
    specs = scene.specs
    if kind == "object":
        return f"{CATEGORY_NAMES[specs[0].category]} ({specs[0].display})"
    if kind == "color":
        return specs[0].color
    rel = "; ".join(f"{specs[a].display} {r} {specs[b].display}" for a, r, b in scene.relations)
    return rel


def run(policy_spec: str, *, episodes: int = 20, seed: int = 0, out: str | Path = "out/vqa",
        scenario=None, progress: bool = True, quiet: bool = False) -> dict:
    """Runs the probe on ``episodes`` scenes of each kind; returns the summary (module docstring)."""
    import cv2
    from tqdm import tqdm

    from divla_drake.cli import UsageError, check_out_dir
    from divla_drake.policies.resolve import resolve_policy
    from divla_drake.scenario import load_scenario
    from divla_drake.station import home_action

    if policy_spec == "expert":
        raise UsageError("the scripted expert has no language model; pass --policy CKPT (a DiVLA "
                         "checkpoint directory) or --policy ws://HOST:PORT")
    if episodes < 1:
        raise UsageError(f"--episodes must be >= 1, got {episodes}")
    if seed < 0:
        raise UsageError(f"--seed must be >= 0, got {seed}")
    policy = resolve_policy(policy_spec)
    scenario = scenario or load_scenario("sorting")
    names = tuple(getattr(policy, "camera_names", ()) or ())
    if names and names != tuple(c.name for c in scenario.cameras):
        raise UsageError(f"the policy's cameras {list(names)} are not the sorting station's "
                         f"{[c.name for c in scenario.cameras]}; the probe renders that station")
    out = Path(out)
    check_out_dir(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    jsonl = out / "answers.jsonl"
    jsonl.write_text("")
    records, state = [], home_action()
    jobs = scenes_for(scenario, episodes, seed)
    for scene, kinds in tqdm(jobs, desc="vqa", unit="scene", disable=not progress):
        images = render(scenario, scene)
        image_file = f"images/{scene.kind}_{scene.seed}.jpg"
        strip = np.concatenate([images[c.name] for c in scenario.cameras], axis=1)
        cv2.imwrite(str(out / image_file), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        for kind in kinds:
            if hasattr(policy, "reset"):
                policy.reset(scene.seed)
            answer = str(policy.infer(probe_obs(policy, images, state, QUESTIONS[kind]))["reasoning"])
            rec = {"question_type": kind, "question": QUESTIONS[kind], "scene": scene.kind,
                   "seed": scene.seed, "objects": [s.name for s in scene.specs],
                   "truth": truth_text(kind, scene), "answer": answer, "image": image_file,
                   "scores": score(kind, answer, scene)}
            records.append(rec)
            with jsonl.open("a") as f:
                f.write(json.dumps(rec) + "\n")
    summary = summarize(records)
    meta = {"policy": str(policy_spec), "seed": seed, "scenes_per_kind": episodes}
    (out / "summary.json").write_text(json.dumps({**meta, **summary}, indent=1) + "\n")
    (out / "examples.md").write_text(examples_markdown(records))
    if not quiet:
        print(format_summary(summary, title=f"VQA probe: policy={policy_spec}, seeds {seed}.."
                                             f"{seed + episodes - 1}"))
        print(f"answers: {jsonl}; examples: {out / 'examples.md'}")
    return summary


def summarize(records: list[dict]) -> dict:
    rows = []
    for key in SCORES:
        hits = [r["scores"][key] for r in records if key in r["scores"]]
        if hits:
            k = int(sum(hits))
            rows.append({"score": key, "correct": k, "questions": len(hits), "accuracy": k / len(hits),
                         "wilson95": list(wilson_interval(k, len(hits)))})
    return {"rows": rows}


def format_summary(summary: dict, *, title: str) -> str:
    lines = [title, f"{'score':<20}{'correct':>9}{'accuracy':>10}  95% Wilson"]
    for r in summary["rows"]:
        lo, hi = r["wilson95"]
        lines.append(f"{r['score']:<20}{r['correct']:>4}/{r['questions']:<4}{100 * r['accuracy']:>9.1f}%"
                     f"  [{100 * lo:.1f}, {100 * hi:.1f}]")
    return "\n".join(lines)


def examples_markdown(records: list[dict], per_type: int = 4) -> str:
    """Table 9's layout: the first ``per_type`` questions of each type."""
    lines = ["| image | question | answer | truth | correct |", "|---|---|---|---|---|"]
    for kind in QUESTIONS:
        for r in [r for r in records if r["question_type"] == kind][:per_type]:
            ok = ", ".join(f"{k}: {'yes' if v else 'no'}" for k, v in r["scores"].items())
            lines.append(f"| ![]({r['image']}) | {r['question']} | {r['answer'] or '(empty)'} | "
                         f"{r['truth']} | {ok} |")
    return "\n".join(lines) + "\n"


def spec(name: str) -> ObjectSpec:
    """A library object by name (for tests and notebooks)."""
    return BY_NAME[name]
