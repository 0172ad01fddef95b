"""Continual task stream: metrics of the task-performance matrix (`metrics`) and result reports (`report`)."""
