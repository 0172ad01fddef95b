"""Text normalisation applied to every sentence before it is embedded (queries and skill descriptions alike).

MiniLM distances move by about 0.11 L2 for a trailing period alone (reference notes, section 4), close to the
0.18 L2 that separates a flat task from its rough twin, so case, punctuation and whitespace are removed first.
Hyphens and slashes become spaces ("triangular-prism" -> "triangular prism"); decimal points inside numbers are
kept ("2.5 m" stays "2.5 m").
"""

from __future__ import annotations

import re
import unicodedata

_DECIMAL = re.compile(r"(?<=\d)\.(?=\d)")
_PUNCT = re.compile(r"[^\w\s\u2024]", re.UNICODE)
_SPACE = re.compile(r"\s+")


def normalize_text(text: str) -> str:
    """Lowercase, strip punctuation (keeping decimal points of numbers), collapse whitespace."""
    if not isinstance(text, str):
        raise TypeError(f"normalize_text needs a str, got {type(text).__name__}: {text!r}")
    t = unicodedata.normalize("NFKC", text).lower()
    t = t.replace("_", " ")
    t = _DECIMAL.sub("\u2024", t)  # protect 2.5 -> 2\u20245
    t = _PUNCT.sub(" ", t)
    t = t.replace("\u2024", ".")
    return _SPACE.sub(" ", t).strip()


def strip_tag(text: str, tag: str) -> str:
    """Remove a leading ``[tag]`` marker (the paper's ``[instruction]`` / ``[description]``) if present."""
    m = re.match(r"^\s*\[\s*" + re.escape(tag) + r"\s*\]\s*:?\s*", text, flags=re.IGNORECASE)
    return text[m.end():] if m else text


# ----------------------------------------------------------------------------------------------------------
# Structured facts in free text (robot count, object shape, terrain), for fact-aware routing
# ----------------------------------------------------------------------------------------------------------
# The vocabularies are general English synonyms of the slot values, written with the parser; they are the same
# for every query file. A slot the text does not settle (no word, or words for two values) is left out.

_COUNT_WORDS = {
    "one": 1, "single": 1, "lone": 1, "solo": 1, "1": 1, "a": 1, "an": 1,
    "two": 2, "pair": 2, "duo": 2, "couple": 2, "both": 2, "2": 2, "twin": 2,
    "three": 3, "trio": 3, "triple": 3, "3": 3,
    "four": 4, "quartet": 4, "4": 4,
}
_ROBOT_NOUNS = {"dog", "dogs", "robot", "robots", "quadruped", "quadrupeds", "go2", "go2s", "unit", "units",
                "legged", "agent", "agents", "pusher", "pushers", "unitree"}
_SHAPE_WORDS = {
    "cube": "cube", "cubes": "cube", "cubic": "cube", "cubical": "cube", "square": "cube",
    "cuboid": "cuboid", "cuboids": "cuboid", "rectangular": "cuboid", "rectangle": "cuboid", "brick": "cuboid",
    "oblong": "cuboid",
    "triangular": "tri_prism", "triangle": "tri_prism", "prism": "tri_prism", "prisms": "tri_prism",
    "wedge": "tri_prism", "tri": "tri_prism",
}
_TERRAIN_WORDS = {
    "flat": "flat", "level": "flat", "smooth": "flat", "even": "flat", "planar": "flat",
    "rough": "rough", "uneven": "rough", "bumpy": "rough", "rocky": "rough", "rugged": "rough",
    "irregular": "rough", "broken": "rough", "hilly": "rough", "gravel": "rough",
}


def _single_value(votes: list) -> object | None:
    values = set(votes)
    return votes[0] if len(values) == 1 else None


def parse_task_facts(text: str) -> dict:
    """Robot count, object shape and terrain stated in a sentence; unsettled slots are absent.

    A count word counts only when a robot noun follows within four words ("three robot dogs", "a pair of Go2
    units", "1 quadruped"); the first such phrase wins, so "three-sided prism" is not a robot count.
    """
    words = normalize_text(text).split()
    out: dict = {}
    for i, w in enumerate(words):
        if w in _COUNT_WORDS and any(x in _ROBOT_NOUNS for x in words[i + 1:i + 5]):
            if w in ("a", "an"):  # "a robot dog pushes" is one robot; "a pair of robots" is decided by "pair"
                nxt = words[i + 1:i + 5]
                if any(x in _COUNT_WORDS and x not in ("a", "an") for x in nxt):
                    continue
                if not any(x in ("dog", "robot", "quadruped", "go2", "unit", "agent") for x in nxt[:3]):
                    continue
            out["num_robots"] = _COUNT_WORDS[w]
            break
    shapes = [_SHAPE_WORDS[w] for w in words if w in _SHAPE_WORDS]
    if "three" in words and "sided" in words:
        shapes.append("tri_prism")
    shape = _single_value(shapes) if shapes else None
    if shape is None and shapes and "cube" in shapes and "cuboid" in shapes and len(set(shapes)) == 2:
        shape = None
    if shape:
        out["shape"] = shape
    terrains = [_TERRAIN_WORDS[w] for w in words if w in _TERRAIN_WORDS]
    terrain = _single_value(terrains) if terrains else None
    if terrain:
        out["terrain"] = terrain
    return out
