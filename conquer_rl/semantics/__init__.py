"""Semantic descriptor interface: text normalisation, embedders, the paper's prompts, describers.

Importing this package is cheap: sentence-transformers loads only when an embedder first embeds.
"""

from .describer import (DescriberError, FactsDescriber, RolloutFacts, SkillDescriptions, TaskFacts, VLMDescriber,
                        default_describer, describe_skill)
from .embedder import Embedder, EmbedderError, HashEmbedder, MiniLMEmbedder, Qwen3Embedder, get_embedder
from .prompts import RETRIEVE_PROMPT, UPDATE_PROMPT
from .text import normalize_text, parse_task_facts

__all__ = ["DescriberError", "Embedder", "EmbedderError", "FactsDescriber", "HashEmbedder", "MiniLMEmbedder",
           "Qwen3Embedder", "RETRIEVE_PROMPT", "RolloutFacts", "SkillDescriptions", "TaskFacts", "UPDATE_PROMPT",
           "VLMDescriber", "default_describer", "describe_skill", "get_embedder", "normalize_text",
           "parse_task_facts"]
