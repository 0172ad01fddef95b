"""The paper's prompt templates (appendix table "Prompt templates used to build semantic retrieval queries and
stored skill descriptors"), verbatim; only the LaTeX ``\\texttt{...}`` markup is removed.

`RETRIEVE_PROMPT` (pre-adapt) turns a pre-execution frame + task instruction into one ``[instruction]`` sentence;
`UPDATE_PROMPT` (post-adapt) turns one rollout timestep (side-oblique + top views) into one ``[description]``
sentence. Both answers are at most 22 words (`MAX_WORDS`).
"""

from __future__ import annotations

MAX_WORDS = 22
INSTRUCTION_TAG = "instruction"
DESCRIPTION_TAG = "description"

RETRIEVE_PROMPT = (
    "Given robot-pushing image(s) and a task instruction, write one short retrieval instruction for the "
    "corresponding robot-dog object-pushing skill.\n"
    "Use a short plain-English sentence that explicitly states the robot count, terrain, object geometry, and "
    "intended pushing or moving action.\n"
    "This is a pre-execution instruction, so do not describe rollout outcomes such as sliding, tilting, or no clear "
    "motion.\n"
    "Use only the provided task/environment facts, preserve the robot count, terrain, and object geometry, and avoid "
    "difficulty words unless they appear in the task facts.\n"
    "Return [instruction] followed by one semi-formal sentence with at most 22 words."
)
"""Retrieve (pre-adapt) stage."""

UPDATE_PROMPT = (
    "Review one timestep from a robot-dog object-pushing rollout.\n"
    "Use the side oblique view first for object shape and terrain, and use the top bird's-eye view for the number "
    "of distinct robot bodies and the contact layout.\n"
    "Then use a short plain-English sentence that explicitly states the robot count, terrain, object geometry, and "
    "intended pushing or moving action.\n"
    "Return [description] followed by one semi-formal sentence with at most 22 words."
)
"""Update (post-adapt) stage."""


def retrieve_user_text(instruction: str, facts: str | None = None) -> str:
    """The text part of a retrieve request: the task instruction and, optionally, the task/environment facts."""
    parts = [f"Task instruction: {instruction}"]
    if facts:
        parts.append(f"Task/environment facts: {facts}")
    return "\n".join(parts)


def update_user_text(view_names: list[str]) -> str:
    """The text part of an update request, naming the attached views in order."""
    return "Attached views, in order: " + ", ".join(view_names) + "."
