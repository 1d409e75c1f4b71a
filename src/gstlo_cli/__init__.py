"""gstlo: grounding subgoals of temporal-logic tasks from image observations by online RL."""

__version__ = "0.1.0"
